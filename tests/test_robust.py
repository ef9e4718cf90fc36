"""The robust modes: rows that lower-bound the true psi', bounds valid on the true states, a covered
estimate error that does not break safety, observer stability and the laws' modifications."""

from __future__ import annotations

import warnings

import pytest
import torch

from aicbf_torch import get_scenario, simulate
from aicbf_torch.barriers.class_k import LinearClassK
from aicbf_torch.barriers.robust import robust_position_rows
from aicbf_torch.dynamics.local import PlanarUAV
from aicbf_torch.exceptions import ConfigError
from aicbf_torch.sim import robust as robust_module

F64 = torch.float64


def _true_psi(x, f, g, u, p, v, a, k1):
    """``(distance, psi, psi')`` of the true pair barrier of a planar UAV ``x (B, 4)`` under ``u (B, 2)`` and
    external agents at ``p``, ``v``, ``a (B, N, 2)`` (``r_min = 0.5``, inner gain ``k1``)."""
    d = x[:, None, :2] - p
    dist = d.norm(dim=-1)
    nu = d / dist.unsqueeze(-1)
    r = x[:, None, 2:] - v
    acc = (f + torch.einsum("bnm,bm->bn", g, u))[:, None, 2:]
    tangential = r - nu * (nu * r).sum(-1, keepdim=True)
    psi = (nu * r).sum(-1) + k1 * (dist - 0.5)
    psi_dot = tangential.square().sum(-1) / dist + (nu * (acc - a)).sum(-1) + k1 * (nu * r).sum(-1)
    return dist, psi, psi_dot


def test_robust_row_lower_bounds_the_true_derivative_of_psi():
    """For any true (v, a) within the bounds, the robust row's value is <= the true psi' + a(psi)."""
    gen = torch.Generator().manual_seed(0)
    local = PlanarUAV().double()
    B, N = 64, 3
    x = torch.randn(B, 4, generator=gen, dtype=F64) * 2
    p = torch.randn(B, N, 2, generator=gen, dtype=F64) * 2
    v_hat = torch.randn(B, N, 2, generator=gen, dtype=F64)
    a_hat = torch.randn(B, N, 2, generator=gen, dtype=F64)
    eps_v = torch.rand(B, N, generator=gen, dtype=F64) * 0.5
    eps_a = torch.rand(B, N, generator=gen, dtype=F64)
    u = torch.randn(B, 2, generator=gen, dtype=F64) * 3
    k1, k = 1.7, 1.3
    f, g = local.f(x), local.g(x)
    rows = robust_position_rows(x, f, g, local.f_jacobian(x), p, v_hat, a_hat, eps_v, eps_a, position_indices=(0, 1),
                                r_min=0.5, alpha1=LinearClassK(k1), class_k=LinearClassK(k))
    for _ in range(20):  # true velocities and accelerations anywhere inside the bounds
        dv = torch.randn(B, N, 2, generator=gen, dtype=F64)
        dv = dv / dv.norm(dim=-1, keepdim=True) * eps_v.unsqueeze(-1) * torch.rand(B, N, 1, generator=gen, dtype=F64)
        da = torch.randn(B, N, 2, generator=gen, dtype=F64)
        da = da / da.norm(dim=-1, keepdim=True) * eps_a.unsqueeze(-1) * torch.rand(B, N, 1, generator=gen, dtype=F64)
        v, a = v_hat + dv, a_hat + da
        _, psi, psi_dot = _true_psi(x, f, g, u, p, v, a, k1)
        assert bool((rows.psi <= psi + 1e-12).all())
        assert bool((rows.residual(u) <= psi_dot + k * psi + 1e-9).all())


def test_robust_modes_need_measured_positions():
    cfg = get_scenario("paper", mode="raicbf", T=0.05, **{"observer.C": [[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0],
                                                                        [1.0, 1.0, 0.0, 0.0]]})
    with pytest.raises(ConfigError, match="does not measure them"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        simulate(cfg)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", "paper/full-output", "fig11", "fig11/full-output", "paper-same-goal",
                                  "paper-same-goal/full-output"])
def test_raicbf_is_safe_on_the_shipped_scenarios_with_valid_bounds(name):
    s = simulate(get_scenario(name, mode="raicbf")).summary
    assert s["collisions"] == [] and s["own_barrier_negative_steps"] == 0
    assert s["cbf_relaxed_steps"] == 0 and s["qp_failures"] == 0
    assert s["bound_validity"] >= 0.99
    if name.startswith("paper/"):
        assert s["reached_goal"]


def test_an_estimate_error_the_bound_covers_does_not_make_raicbf_collide(monkeypatch):
    """fig11: plain CBF on the (1.3 m off) estimates collides with UAV-1; raicbf, with a deliberately wrong
    velocity estimate (0.4 m/s off) whose bound is widened to cover it, does not."""
    cbf = simulate(get_scenario("fig11", mode="cbf", T=4.0)).summary
    assert 0 in cbf["collisions"]
    original = robust_module.RobustSource.__call__

    def wrong(self, y, z=None, z_dot=None, **kwargs):
        out = original(self, y, z, z_dot, **kwargs)
        offset = torch.zeros_like(out.v_hat)
        offset[..., 0] = 0.4
        return robust_module.RobustSignals(out.p, out.v_hat + offset, out.a_hat, out.eps_v + 0.4, out.eps_a,
                                           out.model_predictor)

    monkeypatch.setattr(robust_module.RobustSource, "__call__", wrong)
    s = simulate(get_scenario("fig11", mode="raicbf", T=4.0)).summary
    assert s["collisions"] == [] and s["min_true_distance"] > 0.5
    assert s["bound_validity"] == 1.0


def test_rcbf_uses_the_fixed_bound_and_no_learning():
    s = simulate(get_scenario("fig11/full-output", mode="rcbf", T=0.5, **{"robust.a_max": 2.0})).summary
    assert s["model_predictor_fraction"] == [0.0, 0.0]
    with pytest.raises(ConfigError, match="a_max"):
        get_scenario("paper", **{"robust.a_max": -1.0})


def test_observer_stability_is_reported_and_the_laws_can_bound_the_weights():
    base = simulate(get_scenario("paper-same-goal/full-output", T=2.0)).summary
    assert len(base["observer_max_real_eig"]) == 2 and all(v < 0 for v in base["observer_max_real_eig"])
    projected = simulate(get_scenario("paper-same-goal/full-output", T=2.0, **{"law.w_max": 5.0})).summary
    assert max(projected["final_weight_norm"]) <= 5.0 + 1e-9 < max(base["final_weight_norm"])
    leaky = simulate(get_scenario("paper-same-goal/full-output", T=2.0, **{"law.sigma": 2.0})).summary
    assert max(leaky["final_weight_norm"]) < max(base["final_weight_norm"])
    with pytest.raises(ConfigError, match="sigma"):
        simulate(get_scenario("paper", T=0.05, **{"law.sigma": -1.0}))


def test_an_unstable_observer_is_named_in_the_summary_and_in_one_line_of_the_run():
    from torch import nn

    from aicbf_torch.cli import health_lines

    net = nn.Linear(4, 4).double()
    with torch.no_grad():  # N(zhat) = 10 zhat: A_c + dN/dzhat has eigenvalues near +7 /s
        net.weight.copy_(10.0 * torch.eye(4, dtype=torch.float64))
        net.bias.zero_()
    cfg = get_scenario("paper/full-output", T=0.1, **{"law.alpha": 1e-6})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # given as network=, such an observer is refused before the run (test_user_observers.py); a ready bank
        # (a checkpoint, a bank trained elsewhere) runs, and the run names it
        summary = simulate(cfg, bank=cfg.build_observers(module=net)).summary
    assert summary["unstable_observers"] == ["UAV-1", "UAV-2", "UAV-3", "UAV-4"]
    assert min(summary["observer_max_real_eig"]) > 0
    (line,) = [x for x in health_lines(summary) if x.startswith("unstable observer")]
    assert "UAV-1, UAV-2, UAV-3, UAV-4" in line and "law.alpha" in line
    calm = simulate(get_scenario("paper/full-output", T=0.1)).summary
    assert calm["unstable_observers"] == [] and not [x for x in health_lines(calm) if "unstable" in x]


def test_robust_settings_that_cannot_work_are_refused():
    from aicbf_torch import FunctionBarrier

    with pytest.raises(ConfigError, match="warmup"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        simulate(get_scenario("paper", mode="raicbf", T=0.05, **{"robust.window": 0.05}))
    with pytest.raises(ConfigError, match="sigma \\* dt"):
        simulate(get_scenario("paper", T=0.05, **{"law.sigma": 200.0}))
    with pytest.raises(ConfigError, match="takes no user barrier"):
        simulate(get_scenario("paper", mode="rcbf", T=0.05),
                 barrier=FunctionBarrier(lambda x, z, m: (x[:2] - z[:2]).norm() - 0.5, relative_degree=2))


def test_bounds_and_robust_terms_reach_figures_and_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from aicbf_torch.experiment import run_experiment

    out = tmp_path / "raicbf"
    result = run_experiment(get_scenario("fig11/full-output", mode="raicbf", T=0.3), out)
    assert (out / "fig_bounds.png").stat().st_size > 0
    rec = result.record
    assert bool(torch.isfinite(rec.robust_term).all()) and bool((rec.robust_term >= rec.bound_a).all())
    acc = EventAccumulator(str(out / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for group in ("bound_velocity", "error_velocity", "bound_acceleration", "error_acceleration",
                  "row_worst_case_term"):
        assert f"robust/{group}/UAV-1" in tags, group


def test_rows_with_estimated_positions_lower_bound_the_true_derivative_of_psi():
    """With positions known only within eps_p (a real sensor), each agent's three vertex rows: for any input, the
    least of them is <= the true psi' + a(psi), the rows' h and psi are <= the true ones, for every true state
    (position, velocity, acceleration) inside the bounds."""
    gen = torch.Generator().manual_seed(1)
    local = PlanarUAV().double()
    B, N = 64, 3
    x = torch.randn(B, 4, generator=gen, dtype=F64) * 2
    p_hat = x[:, None, :2] + torch.randn(B, N, 2, generator=gen, dtype=F64) * 1.5
    v_hat = torch.randn(B, N, 2, generator=gen, dtype=F64)
    a_hat = torch.randn(B, N, 2, generator=gen, dtype=F64)
    dist_hat = (x[:, None, :2] - p_hat).norm(dim=-1)
    eps_p = torch.rand(B, N, generator=gen, dtype=F64) * 0.5 * dist_hat  # up to half the distance
    eps_v = torch.rand(B, N, generator=gen, dtype=F64) * 0.5
    eps_a = torch.rand(B, N, generator=gen, dtype=F64)
    k1, k = 1.7, 1.3
    f, g = local.f(x), local.g(x)
    rows = robust_position_rows(x, f, g, local.f_jacobian(x), p_hat, v_hat, a_hat, eps_v, eps_a,
                                position_indices=(0, 1), r_min=0.5, alpha1=LinearClassK(k1), class_k=LinearClassK(k),
                                eps_p=eps_p)
    assert rows.vertices == 3 and tuple(rows.Lg_h.shape) == (B, 3 * N, 2)

    def inside(eps: torch.Tensor) -> torch.Tensor:
        d = torch.randn(B, N, 2, generator=gen, dtype=F64)
        return d / d.norm(dim=-1, keepdim=True) * eps.unsqueeze(-1) * torch.rand(B, N, 1, generator=gen, dtype=F64)

    for _ in range(30):
        p, v, a = p_hat + inside(eps_p), v_hat + inside(eps_v), a_hat + inside(eps_a)
        u = torch.randn(B, 2, generator=gen, dtype=F64) * 3
        dist, psi, psi_dot = _true_psi(x, f, g, u, p, v, a, k1)
        least = rows.residual(u).reshape(B, N, 3).amin(-1)
        assert bool((rows.per_agent(rows.h) <= dist - 0.5 + 1e-12).all())
        assert bool((rows.per_agent(rows.psi) <= psi + 1e-12).all())
        assert bool((least <= psi_dot + k * psi + 1e-9).all())


def test_rows_with_zero_position_error_are_the_measured_position_rows():
    """eps_p = 0 gives three copies of the rows of measured positions."""
    gen = torch.Generator().manual_seed(2)
    local = PlanarUAV().double()
    B, N = 8, 2
    x = torch.randn(B, 4, generator=gen, dtype=F64) * 2
    p = torch.randn(B, N, 2, generator=gen, dtype=F64) * 2
    v_hat, a_hat = torch.randn(B, N, 2, generator=gen, dtype=F64), torch.randn(B, N, 2, generator=gen, dtype=F64)
    eps_v, eps_a = torch.rand(B, N, generator=gen, dtype=F64), torch.rand(B, N, generator=gen, dtype=F64)
    args = (x, local.f(x), local.g(x), local.f_jacobian(x), p, v_hat, a_hat, eps_v, eps_a)
    exact = robust_position_rows(*args, position_indices=(0, 1), r_min=0.5)
    tripled = robust_position_rows(*args, position_indices=(0, 1), r_min=0.5, eps_p=torch.zeros(B, N, dtype=F64))
    u = torch.randn(B, 2, generator=gen, dtype=F64)
    residual = tripled.residual(u).reshape(B, N, 3)
    torch.testing.assert_close(residual, exact.residual(u).unsqueeze(-1).expand(B, N, 3))
    torch.testing.assert_close(tripled.per_agent(tripled.psi), exact.psi)
