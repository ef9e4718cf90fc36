"""Every kind of extension added in this one file, by name and options, and run in a single-agent scenario and
a swarm: a network, a learning law, a barrier, a QP backend and a scenario family (single-agent and swarm)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch
from torch import nn

from aicbf_torch.barriers.base import BARRIERS
from aicbf_torch.barriers.library import PositionHOCBF
from aicbf_torch.control.backends import QP_BACKENDS
from aicbf_torch.control.backends.piqp_dense import PiqpDenseBackend
from aicbf_torch.exceptions import ConfigError
from aicbf_torch.laws import LAWS, PaperLaw
from aicbf_torch.montecarlo.runner import run_montecarlo
from aicbf_torch.observers.approximators import APPROXIMATORS, Approximator
from aicbf_torch.scenarios import FAMILIES, get_scenario, random_scenario, register_family
from aicbf_torch.scenarios.swarm import swarm_scenario
from aicbf_torch.sim.closed_loop import build_simulation, simulate
from aicbf_torch.sim.swarm import build_swarm, simulate_swarm

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")


class GaussianRBF(Approximator):
    """``W^T phi(zhat)`` with Gaussian features around fixed random centres; ``length_scale`` is its own option."""

    def __init__(self, batch: int, n_agents: int, state_dim: int, width: int = 32,
                 input_offset: list[float] | None = None, input_scale: list[float] | None = None, seed: int = 0,
                 length_scale: float = 1.0) -> None:
        super().__init__(batch, n_agents, state_dim)
        if not length_scale > 0:
            raise ConfigError(f"length_scale must be > 0, got {length_scale!r}")
        gen = torch.Generator().manual_seed(seed)
        self.length_scale = float(length_scale)
        self.register_buffer("centres", torch.randn(width, state_dim, generator=gen, dtype=torch.float64))
        self.register_buffer("offset", torch.tensor(input_offset or [0.0] * state_dim, dtype=torch.float64))
        self.register_buffer("scale", torch.tensor(input_scale or [1.0] * state_dim, dtype=torch.float64))
        self.W = nn.Parameter(torch.zeros(batch, n_agents, width, state_dim, dtype=torch.float64))

    def forward(self, zhat: torch.Tensor) -> torch.Tensor:
        s = (zhat - self.offset) / self.scale  # (B, N, n)
        d2 = (s[..., None, :] - self.centres).square().sum(-1)  # (B, N, l)
        phi = torch.exp(-d2 / (2 * self.length_scale ** 2))
        return torch.matmul(phi.unsqueeze(-2), self.W).squeeze(-2)

    def architecture(self) -> dict:
        return {"network": "ext-rbf", "length_scale": self.length_scale}


class LeakyPaperLaw(PaperLaw):
    """Law (19) with its own leak ``theta <- (1 - leak dt) theta`` on the agents it updates."""

    def __init__(self, bank, alpha: float, dt: float, leak: float = 0.0, **kwargs: object) -> None:
        super().__init__(bank, alpha, dt, **kwargs)
        self.leak = float(leak)

    def extra_update(self, y, mask, params) -> None:
        dt = self.param_groups[0]["dt"]
        for p in params:
            p.mul_(1.0 - self.leak * dt * mask.reshape(*mask.shape, *([1] * (p.ndim - 2))).to(p.dtype))


class WidenedHOCBF(PositionHOCBF):
    """The position barrier with its radius widened by its own option ``widen``."""

    def __init__(self, r_min: float = 0.5, *, widen: float = 0.0, **kwargs: object) -> None:
        super().__init__(r_min + widen, **kwargs)


class CountingPIQP(PiqpDenseBackend):
    """PIQP that counts the problems it solved."""

    name = "ext-counting"

    def __init__(self, options) -> None:
        super().__init__(options)
        self.solved = 0

    def solve_one(self, P, q, G, h):
        self.solved += 1
        return super().solve_one(P, q, G, h)


@pytest.fixture(scope="module", autouse=True)
def extensions():
    """The extensions, registered for this module and removed after it."""
    APPROXIMATORS.add("ext-rbf", GaussianRBF)
    LAWS.add("ext-leaky", LeakyPaperLaw)
    BARRIERS.add("ext-widened", WidenedHOCBF)
    QP_BACKENDS.add("ext-counting", CountingPIQP)
    register_family("ext-line", lambda n, seed, full: _line(n, seed, full), "N external UAVs crossing in a line")
    register_family("ext-pair", lambda m, seed, full: swarm_scenario("swarm-crossing", m, seed=seed,
                                                                      full_output=full).replace(name=f"ext-pair-{m}"),
                    "M controlled UAVs, the crossing flows under another name", swarm=True)
    yield
    for registry, name in ((APPROXIMATORS, "ext-rbf"), (LAWS, "ext-leaky"), (BARRIERS, "ext-widened"),
                           (QP_BACKENDS, "ext-counting"), (FAMILIES, "ext-line"), (FAMILIES, "ext-pair")):
        registry.remove(name)


def _line(n: int, seed: int, full_output: bool):
    cfg = random_scenario(n, seed=seed, full_output=full_output)
    rng = np.random.default_rng(seed)
    cfg.external.z0 = [[8.5 + 5.0 * k / max(n - 1, 1), 6.0 + 0.2 * rng.standard_normal(), 0.0, 0.0] for k in range(n)]
    cfg.external.goals = [[8.5 + 5.0 * k / max(n - 1, 1), 4.0] for k in range(n)]
    cfg.name = f"ext-line-{n}" + ("/full-output" if full_output else "")
    return cfg


SETTINGS = {
    "mode": "aicbf",
    "observer.network": "ext-rbf",
    "observer.options": {"length_scale": 0.7},
    "law.name": "ext-leaky",
    "law.options": {"leak": 0.5},
    "controller.barrier": "ext-widened",
    "controller.barrier_options": {"widen": 0.1},
    "controller.solver": "ext-counting",
}


def _check_parts(bank, law, barrier, backend, r_min):
    assert isinstance(bank.approximator, GaussianRBF) and bank.approximator.length_scale == 0.7
    assert isinstance(law, LeakyPaperLaw) and law.leak == 0.5
    assert isinstance(barrier, WidenedHOCBF) and barrier.r_min == pytest.approx(r_min + 0.1)
    assert isinstance(backend, CountingPIQP)


def test_each_extension_runs_in_a_single_agent_scenario():
    cfg = get_scenario("paper/full-output", T=1.0).with_overrides(SETTINGS)
    sim = build_simulation(cfg)
    _check_parts(sim.bank, sim.law, sim.controller.barrier, sim.controller.qp.backend_for(1), cfg.controller.r_min)
    result = sim.run()
    assert sim.controller.qp.backend_for(1).solved >= cfg.steps
    assert float(result.record.weight_norm[-1].max()) > 0  # the leaky law learned
    plain = simulate(cfg.with_overrides({"law.options": {"leak": 0.0}}))
    assert float(result.record.weight_norm[-1].max()) < float(plain.record.weight_norm[-1].max())  # and leaked


def test_each_extension_runs_in_a_swarm():
    cfg = get_scenario("swarm-crossing-2", T=1.0).with_overrides(SETTINGS)
    sim = build_swarm(cfg).sim  # the single-agent parts over the batch of controlled agents
    _check_parts(sim.bank, sim.law, sim.controller.barrier, sim.controller.qp.backend_for(2), cfg.controller.r_min)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = simulate_swarm(cfg)
    assert np.isfinite(result.summary["min_pair_distance"])


def test_an_option_a_class_does_not_declare_is_refused_with_its_options():
    base = get_scenario("paper", T=0.1)
    with pytest.raises(ConfigError, match=r"'length' is not an option of network 'ext-rbf' \(its options: "
                                          r"length_scale, seed, width\)"):
        build_simulation(base.with_overrides({"observer.network": "ext-rbf", "observer.options": {"length": 1.0}}))
    with pytest.raises(ConfigError, match=r"observer.depth = 3 is not an option of network 'ext-rbf'"):
        build_simulation(base.with_overrides({"observer.network": "ext-rbf", "observer.depth": 3}))
    with pytest.raises(ConfigError, match=r"'leak' is not an option of law 'paper'"):
        build_simulation(base.with_overrides({"law.options": {"leak": 0.1}}))
    with pytest.raises(ConfigError, match=r"'widen' is not an option of barrier 'position_hocbf'"):
        build_simulation(base.with_overrides({"controller.barrier_options": {"widen": 0.1}}))
    with pytest.raises(ConfigError, match="length_scale must be > 0"):
        build_simulation(base.with_overrides({"observer.network": "ext-rbf", "observer.options": {"length_scale": 0}}))


def test_a_registered_family_runs_everywhere_a_shipped_one_does(tmp_path):
    a, b = get_scenario("ext-line-3", seed=1), get_scenario("ext-line-3/full-output", seed=1)
    assert (a.name, a.n_agents, len(b.observer.C)) == ("ext-line-3", 3, 4)
    assert get_scenario("ext-pair-2", seed=0).n_controlled == 2
    for family, key in (("ext-line-2", "min_true_distance"), ("ext-pair-2", "min_pair_distance")):
        rows = run_montecarlo(family, [0, 1], ["none"], tmp_path / family, T=0.5)
        assert [r["seed"] for r in rows] == [0, 1]
        assert all(np.isfinite(r["metrics"][key]) for r in rows)
        stored = [json.loads(line) for line in (tmp_path / family / "results.jsonl").read_text().splitlines()]
        assert {r["family"] for r in stored} == {family}
    with pytest.raises(ConfigError, match="registered in this process .*run it with workers=1"):
        run_montecarlo("ext-line-2", [0, 1], ["none"], tmp_path / "workers", T=0.5, workers=2)
    assert not (tmp_path / "workers").exists()
