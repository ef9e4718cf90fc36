"""User observer networks: the law's gradient scale, its normalised step, the start's stability check, the robust
estimator learning with the user's network, and the Monte Carlo of a user network."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from aicbf_torch.exceptions import ConfigError, MeasurementError
from aicbf_torch.montecarlo.runner import run_montecarlo
from aicbf_torch.scenarios import get_scenario
from aicbf_torch.sim.closed_loop import build_simulation, simulate

pytestmark = pytest.mark.filterwarnings("ignore:C of shape", "ignore:the QP's input exceeded",
                                        "ignore:hard CBF rows infeasible")


def linear_net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Linear(4, 4).double()


def silu_net() -> nn.Module:
    """The 2 x 64 SiLU MLP on the raw state, last layer zeroed: its gradients are large where the agents are."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 64), nn.SiLU(), nn.Linear(64, 64), nn.SiLU(), nn.Linear(64, 4)).double()
    nn.init.zeros_(net[4].weight)
    nn.init.zeros_(net[4].bias)
    return net


def test_the_law_gain_of_a_linear_network_is_its_closed_form():
    """For ``N = W z + b`` and ``C = I`` the output gradient's Gram matrix is ``(|z|^2 + 1) I``."""
    cfg = get_scenario("paper/full-output")
    bank = build_simulation(cfg, network=linear_net()).bank
    expected = bank.zhat.square().sum(-1) + 1.0
    torch.testing.assert_close(bank.law_gain(), expected)


def test_one_law_step_shrinks_the_error_as_the_gain_says():
    """A gradient step of rate ``r`` on ``J = |e|^2 / 2`` with ``e`` linear in the weights moves the network's output
    by ``r (dN/dtheta)(dN/dtheta)^T C^T e``: along the Gram matrix's top direction that is ``r law_gain e``."""
    cfg = get_scenario("paper/full-output")
    bank = build_simulation(cfg, network=linear_net()).bank
    zhat = bank.zhat.detach()
    v = torch.randn(zhat.shape, dtype=zhat.dtype, generator=torch.Generator().manual_seed(1))
    before = bank.approximator(zhat).detach()
    grads = bank.approximator.vjp(zhat, v)
    rate = 1e-4
    with torch.no_grad():
        for p, g in zip(bank.approximator.parameters(), grads, strict=True):
            p.add_(rate * g)
    moved = bank.approximator(zhat).detach() - before
    torch.testing.assert_close(moved, rate * bank.law_gain().unsqueeze(-1) * v)


def test_the_normalised_step_never_exceeds_the_declared_gain():
    cfg = get_scenario("random", mode="aicbf")
    sim = build_simulation(cfg, network=silu_net())
    law = sim.law
    rate = law.param_groups[0]["alpha"] * law.param_groups[0]["dt"]
    raw = rate * sim.bank.law_gain()
    scale = law.step_scale(rate)
    assert float(raw.amax()) > 5.0  # this network's raw step would diverge at law.alpha = 5
    assert float((raw * scale).amax()) <= law.max_step_gain * (1 + 1e-9)
    torch.testing.assert_close(scale[raw <= law.max_step_gain], torch.ones_like(scale[raw <= law.max_step_gain]))


def test_a_user_network_that_diverges_at_the_raw_rate_stays_finite_with_the_normalised_law():
    cfg = get_scenario("random", seed=3, mode="aicbf", T=0.5)
    with pytest.raises(MeasurementError, match="the observer.s (estimates|weights) .* hold NaN or Inf"):
        simulate(cfg.with_overrides({"law.max_step_gain": None}), network=silu_net())
    s = simulate(cfg, network=silu_net()).summary
    assert all(torch.isfinite(torch.tensor(s["est_error_rms"]["full_state"])))
    gain = s["law_step_gain"]["observer"]
    assert gain["largest_step_gain"] > 1.0 and gain["least_scale"] < 1.0 and gain["max_step_gain"] == 1.0


def test_registered_networks_keep_their_rate():
    sim = build_simulation(get_scenario("random", mode="aicbf"))
    assert sim.law.max_step_gain is None
    assert "law_step_gain" not in simulate(get_scenario("paper", T=0.05)).summary


def test_a_user_network_unstable_at_its_start_is_refused_with_the_fix():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 32), nn.Tanh(), nn.Linear(32, 4)).double()
    with torch.no_grad():
        net[2].weight.mul_(30.0)
    with pytest.raises(ConfigError, match=r"unstable at its initial estimates.*zero its last layer"):
        simulate(get_scenario("paper", T=0.05), network=net)


def test_the_robust_estimator_learns_with_the_user_network():
    """The learned observer estimator of the robust rows builds its own bank: from the user's network (whose
    normalised law reports itself as ``model``), not from ``observer.network``."""
    cfg = get_scenario("random", mode="raicbf", T=0.3, **{"sensor.sigma": 0.02, "sensor.rate": 20.0})
    s = simulate(cfg, network=silu_net()).summary
    assert set(s["law_step_gain"]) == {"observer", "model"}
    assert "law_step_gain" not in simulate(cfg).summary


def test_a_montecarlo_of_a_user_network_runs_in_process_and_keeps_its_rows_apart(tmp_path):
    out = tmp_path / "mc"
    rows = run_montecarlo("random-2", [0, 1], ["aicbf"], out, T=0.1, network=linear_net)
    assert len(rows) == 2
    tags = {r["settings"]["observer.user_network"] for r in rows}
    assert len(tags) == 1 and next(iter(tags)).startswith("torch.nn.modules.linear.Linear:")
    shipped = run_montecarlo("random-2", [0, 1], ["aicbf"], out, T=0.1)
    assert {r["run_id"] for r in shipped}.isdisjoint({r["run_id"] for r in rows})
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 4 and all(json.loads(line)["metrics"] for line in lines)
    with pytest.raises(ConfigError, match="workers=1"):
        run_montecarlo("random-2", [0, 1], ["aicbf"], tmp_path / "w", T=0.1, network=linear_net, workers=2)


def test_every_batch_of_a_user_network_starts_from_the_same_weights(tmp_path):
    """The factory is called once (an unseeded one, as the README's make_net seeded outside it, is fine) and each
    batch starts from a copy of that module; the rows carry its weights' tag."""
    unseeded = lambda: nn.Linear(4, 4).double()  # noqa: E731
    one = run_montecarlo("random-2", [0, 1], ["aicbf"], tmp_path / "a", T=0.1, network=unseeded, chunk_size=2)
    tag = one[0]["settings"]["observer.user_network"]
    from aicbf_torch.montecarlo.runner import network_tag

    assert network_tag(nn.Linear(4, 4).double()) != tag  # other weights, another tag


def test_the_tag_of_a_user_network_follows_its_weights():
    from aicbf_torch.montecarlo.runner import network_tag

    zeroed = linear_net()
    nn.init.zeros_(zeroed.weight)
    assert network_tag(linear_net()) == network_tag(linear_net()) != network_tag(zeroed)
    assert network_tag(linear_net().to(torch.bfloat16))  # dtypes numpy cannot read are hashed too
