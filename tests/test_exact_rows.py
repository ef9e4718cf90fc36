"""Exact barrier rows: closed form = autograd, JVP = finite differences, forward invariance on runs."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from aicbf_torch import FunctionBarrier, get_scenario, simulate
from aicbf_torch.barriers.class_k import LinearClassK
from aicbf_torch.barriers.library import PositionHOCBF
from aicbf_torch.barriers.lie import barrier_rows
from aicbf_torch.dynamics.local import PlanarUAV
from aicbf_torch.sim.closed_loop import build_simulation
from aicbf_torch.sim.metrics import OWN_BARRIER_TOL
from aicbf_torch.sim.signals import observer_acceleration, sampled_rates, true_acceleration

F64 = torch.float64


def _random_inputs(B: int = 5, N: int = 3, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(B, 4, generator=gen, dtype=F64) * 2
    zhat = torch.randn(B, N, 4, generator=gen, dtype=F64) * 2
    zhat_dot = torch.randn(B, N, 4, generator=gen, dtype=F64)
    zhat_ddot = torch.randn(B, N, 4, generator=gen, dtype=F64)
    margin = torch.rand(B, N, generator=gen, dtype=F64)
    margin_dot = torch.randn(B, N, generator=gen, dtype=F64)
    margin_ddot = torch.randn(B, N, generator=gen, dtype=F64)
    return x, zhat, zhat_dot, zhat_ddot, margin, margin_dot, margin_ddot


@pytest.mark.parametrize("gain", [1.0, 2.5])
def test_closed_form_hocbf_rows_equal_autograd_rows(gain):
    """The shipped position HOCBF's hand derivation (with margin' and margin'') = autograd of the same h."""
    local = PlanarUAV().double()
    x, zhat, zd, zdd, m, md, mdd = _random_inputs()
    shipped = PositionHOCBF(0.5, alpha1=LinearClassK(gain))

    def same_h(xi, zi, mi):
        return torch.sqrt(((xi[:2] - zi[:2]) ** 2).sum()) - mi - 0.5

    user = FunctionBarrier(same_h, relative_degree=2, alpha1=LinearClassK(gain))
    f, g = local.f(x), local.g(x)
    common = dict(f_fn=local.f, zhat_ddot=zdd, margin_ddot=mdd, class_k=LinearClassK(1.3))
    closed = barrier_rows(shipped, x, f, g, zhat, zd, m, md, f_jacobian=local.f_jacobian, **common)
    auto = barrier_rows(user, x, f, g, zhat, zd, m, md, **common)
    for name in ("h", "Lf_h", "Lg_h", "LF_h", "margin_term", "class_k_term", "psi"):
        torch.testing.assert_close(getattr(closed, name), getattr(auto, name), atol=1e-10, rtol=1e-10, msg=name)
    # the margin's second derivative enters with dpsi/dmargin' = -1
    without = barrier_rows(shipped, x, f, g, zhat, zd, m, md, f_jacobian=local.f_jacobian, f_fn=local.f,
                           zhat_ddot=zdd, class_k=LinearClassK(1.3))
    torch.testing.assert_close(closed.margin_term - without.margin_term, -mdd, atol=1e-12, rtol=0)


def test_hocbf_row_is_the_time_derivative_of_psi():
    """Along a smooth trajectory of every signal, psi' + a(psi) from the row equals the finite difference of psi."""
    local = PlanarUAV().double()
    barrier = PositionHOCBF(0.5)
    x, zhat, zd, zdd, m, md, mdd = _random_inputs(seed=3)
    u = torch.randn(x.shape[0], 2, dtype=F64)
    f, g = local.f(x), local.g(x)
    rows = barrier_rows(barrier, x, f, g, zhat, zd, m, md, f_fn=local.f, zhat_ddot=zdd, margin_ddot=mdd,
                        f_jacobian=local.f_jacobian)
    eps = 1e-6

    def psi_at(s: float) -> torch.Tensor:
        xs = x + s * (f + torch.einsum("bnm,bm->bn", g, u))
        r = barrier_rows(barrier, xs, local.f(xs), local.g(xs), zhat + s * zd, zd + s * zdd, m + s * md,
                         md + s * mdd, f_fn=local.f, f_jacobian=local.f_jacobian)
        return r.psi

    numeric = (psi_at(eps) - psi_at(-eps)) / (2 * eps)
    predicted = rows.residual(u) - rows.class_k_term
    torch.testing.assert_close(predicted, numeric, atol=1e-5, rtol=1e-6)


@pytest.mark.parametrize("network", ["linear_in_w", "mlp", "user"])
def test_observer_acceleration_equals_finite_difference(network):
    """zhat'' through the observer's field (any network, weights moving at the law's rate) = central differences."""
    cfg = get_scenario("fig11/full-output", T=0.05)
    torch.manual_seed(0)
    module = None
    if network == "user":
        module = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 4)).double()
    elif network == "mlp":
        cfg = cfg.with_overrides({"observer.network": "mlp", "observer.depth": 2})
    bank = build_simulation(cfg, network=module).bank
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in bank.approximator.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=F64) * 0.3)
    zhat = bank.zhat + 0.2
    y = zhat @ bank.C.T + 0.1
    zd = torch.randn(zhat.shape, generator=gen, dtype=F64)
    yd = torch.randn(y.shape, generator=gen, dtype=F64)
    named = dict(bank.approximator.named_parameters())
    rates = {k: torch.randn(p.shape, generator=gen, dtype=F64) for k, p in named.items()}
    with torch.no_grad():
        got = observer_acceleration(bank, zhat, y, zd, yd, rates)
        eps = 1e-6
        base = {k: p.detach().clone() for k, p in named.items()}

        def at(s: float) -> torch.Tensor:
            for k, p in named.items():
                p.copy_(base[k] + s * rates[k])
            return bank.rates(zhat + s * zd, y + s * yd)

        numeric = (at(eps) - at(-eps)) / (2 * eps)
        at(0.0)
    torch.testing.assert_close(got, numeric, atol=1e-6, rtol=1e-6)


def test_true_acceleration_includes_the_time_varying_maneuver():
    cfg = get_scenario("maneuver/full-output", T=0.05)
    sim = build_simulation(cfg)
    z, t = sim.z0 + 0.3, 0.7
    with torch.no_grad():
        zd = sim.external(z, t)
        got = true_acceleration(sim.external, z, zd, t)
        eps = 1e-6
        numeric = (sim.external(z + eps * zd, t + eps) - sim.external(z - eps * zd, t - eps)) / (2 * eps)
    torch.testing.assert_close(got, numeric, atol=1e-6, rtol=1e-6)


def test_sampled_rates_are_backward_differences():
    values = [torch.tensor([1.0, 2.0]), torch.tensor([1.5, 1.0]), torch.tensor([2.5, 1.0])]
    history, outs = (None, None), []
    for v in values:
        rate, second, history = sampled_rates(v, history, 0.1)
        outs.append((rate, second))
    assert torch.equal(outs[0][0], torch.zeros(2)) and torch.equal(outs[1][1], torch.zeros(2))
    torch.testing.assert_close(outs[1][0], torch.tensor([5.0, -10.0]))
    torch.testing.assert_close(outs[2][0], torch.tensor([10.0, 0.0]))
    torch.testing.assert_close(outs[2][1], torch.tensor([50.0, 100.0]))


SHIPPED = ["paper", "paper/full-output", "fig11", "fig11/full-output", "paper-same-goal",
           "paper-same-goal/full-output", "paper-static", "paper-static/full-output"]


@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED)
def test_oracle_keeps_its_barrier_and_never_collides(name):
    """Forward invariance with exact rows: the oracle's own barrier (on the true states) stays >= -tol."""
    s = simulate(get_scenario(name, mode="oracle")).summary
    assert s["cbf_relaxed_steps"] == 0 and s["qp_failures"] == 0
    assert s["own_barrier_negative_steps"] == 0, s["min_est_h"]
    assert s["min_est_h"] >= -OWN_BARRIER_TOL and s["min_true_h"] == s["min_est_h"]
    assert s["collisions"] == []


@pytest.mark.slow
def test_forward_invariance_on_a_random_batch():
    """On a batch of unseen random scenarios (oracle and aicbf): wherever no QP needed relaxation or a
    fallback and the second-order barrier psi never left its set, the controller's own barrier stays >= -tol."""
    seeds = list(range(100, 112))
    for mode in ("oracle", "aicbf", "cbf"):
        configs = [get_scenario("random", seed=s, mode=mode, T=8.0, record_every=10) for s in seeds]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = simulate(configs[0], scenarios=configs)
        checked = 0
        for s in result.summaries:
            if s["cbf_relaxed_steps"] == 0 and s["qp_failures"] == 0 and s["psi_negative_steps"] == 0:
                checked += 1
                assert s["own_barrier_negative_steps"] == 0, (mode, s["seed"], s["min_est_h"])
        assert checked >= len(seeds) // 2, (mode, checked)
        if mode == "oracle":
            assert checked == len(seeds) and all(s["collisions"] == [] for s in result.summaries)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "claim: with exact rows and no relaxation the estimate-based controller's own barrier stays >= -tol on every "
    "shipped scenario. Not met on paper-same-goal (both outputs) and fig11 in cbf mode: psi starts negative "
    "(fig11: the estimates start 1.3 m off, psi(0) = -2.2) or drifts below zero where the learned weights jump at "
    "every sample (paper-same-goal/full-output: psi' predicted +0.005, realised -0.15 per s); "
    "see docs/reproduction.md"))
def test_estimate_modes_keep_their_own_barrier_on_every_shipped_scenario():
    bad = []
    for name in SHIPPED:
        for mode in ("cbf", "aicbf"):
            s = simulate(get_scenario(name, mode=mode)).summary
            if s["cbf_relaxed_steps"] == 0 and s["own_barrier_negative_steps"] > 0:
                bad.append((name, mode, s["own_barrier_negative_steps"]))
    assert not bad, bad


def test_psi_negative_counts_are_reported():
    s = simulate(get_scenario("fig11", mode="cbf", T=0.5)).summary
    assert s["psi_negative_steps"] > 0 and math.isfinite(s["min_est_h"])
