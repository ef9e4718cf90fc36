"""Decentralized swarms: M controlled agents, each with its own observers, law and QP, no communication.

Agent ``i`` sees every other agent ``j`` only through its output ``y_j = C z_j`` and runs the
single-agent machinery on it: its own observer bank of the ``N = M - 1 + K`` others (the other
controlled agents first, in index order, then the ``K`` uncontrolled external agents), its own
learning law, its own rows and CLF-CBF QP over its own input. The ``(B, M)`` controlled agents are
the batch of that machinery: one :class:`~aicbf_torch.observers.bank.ObserverBank` of batch ``B M``
(weights per (scenario, observer, observed) pair), one
:class:`~aicbf_torch.control.controller.SafetyController` whose single ``solve`` per step holds the
``B M`` QPs (with ``solver = "auto"`` the batched torch solver from
``control.backends.AUTO_BATCH_THRESHOLD`` problems on), and
:func:`~aicbf_torch.sim.closed_loop.control_step` for the step itself. With ``M = 1`` the swarm is the
single-agent simulator.

What the swarm adds, since the observed agents are not (all) :class:`~aicbf_torch.dynamics.ExternalUAVs`:

- :class:`NeighbourDynamics`: the rate ``z'`` of every observed agent as the oracle (mode ``oracle``)
  knows it: a controlled neighbour's true velocity and the acceleration its model gives under *its
  input of the previous step* (its current input is decided in the same instant, so no agent can know
  it; the oracle's ``z''`` holds that input too); external agents their true dynamics. Only the oracle
  and the output-derivative estimators that read the true rate see it.
- :class:`SwarmPlant`: the true integration of every controlled agent (its own input held), the
  external agents and the observers (each seeing the continuous outputs of its neighbours), RK4 as in
  :class:`~aicbf_torch.sim.step.Plant`.
- :class:`SwarmController`: the controller with responsibility sharing (``swarm.sharing``,
  :data:`~aicbf_torch.scenarios.swarm.SHARING`): ``none`` keeps every row whole; ``half`` halves the
  input-free part of the rows against controlled neighbours; ``reciprocal`` splits the position rows exactly
  (the oracle then reads the true states through :class:`~aicbf_torch.sim.robust.TrueStateSource`).
- the deadlock-breaking choices: the right-hand detour ``swarm.detour_angle`` (on by default): a blocked
  agent aims at its goal turned clockwise about itself; ``swarm.unstick`` (off by default): a seeded random
  nominal input while an agent is at rest away from its goal.

Safety and success are judged on the true states (:mod:`aicbf_torch.sim.swarm_metrics`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import torch
from torch import nn

from ..barriers.base import Barrier
from ..barriers.lie import BarrierRows
from ..control.controller import SafetyController
from ..control.nominal import PDNominal
from ..control.qp import QPResult
from ..dynamics.external import ExternalUAVs
from ..dynamics.local import LOCAL_MODELS
from ..exceptions import ConfigError, ShapeError
from ..laws.base import ObserverLaw
from ..modes import ROBUST_MODES
from ..observers.bank import ObserverBank
from ..resources import check_resources
from .closed_loop import ControlStep, Simulation, build_sensor, control_step, differing_setting, prepare, read_outputs
from .integrators import INTEGRATORS
from .robust import TrueStateSource
from .swarm_metrics import SwarmMetrics, SwarmRecord

if TYPE_CHECKING:
    from ..scenarios.swarm import SwarmConfig

_EXTERNAL_GAINS = ("kp", "kv", "drag", "swirl", "maneuver_amp", "maneuver_freq", "maneuver_phase")
_PER_SCENARIO_KEYS = ("name", "description", "seed", "x0", "x_goal", "swarm", "external", "T")


def neighbour_index(m: int) -> torch.Tensor:
    """``(M, M - 1)`` long: row ``i`` lists the controlled agents agent ``i`` observes, ``j != i`` in order."""
    idx = torch.arange(m)
    return torch.stack([torch.cat([idx[:i], idx[i + 1:]]) for i in range(m)]) if m > 1 else idx.new_zeros(m, 0)


def gather_neighbours(x: torch.Tensor, e: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Every agent's observed agents ``(B M, N, n)`` from the controlled states ``x (B M, n)`` (agent-major per
    scenario), the external states ``e (B, K, n)`` and :func:`neighbour_index` ``(M, M - 1)``."""
    b, k, n = e.shape
    m = index.shape[0]
    ctrl = x.reshape(b, m, n)[:, index]  # (B, M, M-1, n)
    ext = e[:, None].expand(b, m, k, n)  # (B, M, K, n)
    return torch.cat([ctrl, ext], dim=-2).reshape(b * m, m - 1 + k, n)


class NeighbourDynamics(nn.Module):
    """``z' (B M, N, n)`` of every agent's observed agents (see the module docstring): controlled neighbours
    under their previous input ``held (B M, m)`` (set by the loop), external agents by ``external``.

    Args:
        local: the controlled agents' model.
        external: the external agents' dynamics over batch ``B M`` (``None`` without external agents).
        index: :func:`neighbour_index` ``(M, M - 1)``.
        batch: ``B``.
        input_dim: ``m``.
    """

    def __init__(self, local: nn.Module, external: nn.Module | None, index: torch.Tensor, batch: int,
                 input_dim: int, like: torch.Tensor) -> None:
        super().__init__()
        self.local, self.external = local, external
        self.register_buffer("index", index)
        self.batch, self.m = batch, index.shape[0]
        self.register_buffer("held", like.new_zeros(batch * self.m, input_dim))

    def forward(self, z: torch.Tensor, t: float | torch.Tensor = 0.0) -> torch.Tensor:
        c = self.m - 1
        parts = []
        if c > 0:
            n, mi = z.shape[-1], self.held.shape[-1]
            u = self.held.reshape(self.batch, self.m, mi)[:, self.index].reshape(-1, mi)  # (B M (M-1), m)
            parts.append(self.local(z[:, :c].reshape(-1, n), u).reshape(z.shape[0], c, n))
        if self.external is not None:
            parts.append(self.external(z[:, c:], t))
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-2)


class SwarmPlant(nn.Module):
    """The controlled agents ``x (B M, n)``, the external agents ``e (B, K, n)`` and the observers
    ``zhat (B M, N, n)``: ``forward`` is one held-input step (each observer sees its neighbours'
    continuous outputs inside the step)."""

    def __init__(self, local: nn.Module, external: nn.Module | None, bank: nn.Module, index: torch.Tensor,
                 integrator: str, dt: float) -> None:
        super().__init__()
        self.local, self.external, self.bank = local, external, bank
        self.register_buffer("index", index)
        self.step_fn = INTEGRATORS.get(integrator)
        self.dt = float(dt)

    def external_rate(self, e: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.external(e, t) if self.external is not None else torch.zeros_like(e)

    def field(self, t: torch.Tensor, state: tuple[torch.Tensor, ...], u: torch.Tensor,
              y_held: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        x, e, zhat = state
        y = gather_neighbours(x, e, self.index) @ self.bank.C.T if y_held is None else y_held
        return self.local(x, u), self.external_rate(e, t), self.bank.field(zhat, y)

    def forward(self, x: torch.Tensor, e: torch.Tensor, zhat: torch.Tensor, u: torch.Tensor, t: torch.Tensor,
                e_dot: torch.Tensor, zhat_dot: torch.Tensor,
                y_held: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """One step; ``y_held (B M, N, p)`` the sample the observers hold (``None``: the continuous outputs)."""
        k1 = (self.local(x, u), e_dot, zhat_dot)

        def fn(tt: torch.Tensor, state: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
            return self.field(tt, state, u, y_held)

        return self.step_fn(fn, t, (x, e, zhat), self.dt, k1=k1)


class SwarmController(SafetyController):
    """:class:`SafetyController` with responsibility sharing between controlled agents (``swarm.sharing``):
    ``share (B M, N)`` scales the input-free part of the rows before every QP (``Lg_h u + share * drift >= 0``,
    ``half``); with ``reciprocal`` the robust rows (and the oracle's) split exactly on the pairs the inherited
    ``reciprocal (B M, N)`` marks (:func:`~aicbf_torch.barriers.robust.robust_position_rows`). ``None``
    leaves the rows whole."""

    share: torch.Tensor | None = None

    def _solve(self, x: torch.Tensor, rows: BarrierRows, clf_terms, u_nom: torch.Tensor | None,
               checked: bool = False) -> QPResult:
        s = self.share
        if s is not None and rows.num_rows:
            s = s.repeat_interleave(rows.vertices, dim=-1) if rows.vertices > 1 else s
            rows = BarrierRows(rows.h, rows.Lf_h * s, rows.Lg_h, rows.LF_h * s, rows.margin_term * s,
                               rows.class_k_term * s, rows.psi, rows.vertices)
        return super()._solve(x, rows, clf_terms, u_nom, checked)


@dataclass
class Swarm:
    """A built swarm run; :func:`build_swarm` makes one, :func:`run_swarm` runs it.

    Attributes:
        config: the (batched) swarm config.
        sim: the single-agent parts over the batch ``B M`` (bank, law, controller, ...).
        plant: the :class:`SwarmPlant`.
        neighbours: the :class:`NeighbourDynamics` (the oracle's rates).
        index: :func:`neighbour_index`.
        x0: ``(B M, n)`` controlled starts; x_goal: ``(B M, n)`` their goals; e0: ``(B, K, n)`` external starts.
        configs: the per-scenario configs of a batch of distinct scenarios (else ``None``).
    """

    config: SwarmConfig
    sim: Simulation
    plant: SwarmPlant
    neighbours: NeighbourDynamics
    index: torch.Tensor
    x0: torch.Tensor
    x_goal: torch.Tensor
    e0: torch.Tensor
    configs: list[SwarmConfig] | None = None

    @property
    def batch(self) -> int:
        return self.e0.shape[0]

    @property
    def m(self) -> int:
        return self.index.shape[0]

    def run(self, progress: bool = False, *, record_estimates: bool = False,
            on_samples: Callable[[list[float], dict[str, list[torch.Tensor]]], None] | None = None,
            samples_every: int = 100) -> SwarmResult:
        """Run to ``T`` (:meth:`SwarmLoop.run`)."""
        return SwarmLoop(self, record_estimates=record_estimates).run(progress=progress, on_samples=on_samples,
                                                                      samples_every=samples_every)


def batch_swarms(scenarios: Sequence[SwarmConfig]) -> SwarmConfig:
    """The config of one batched run of distinct swarm scenarios (the same settings, own geometry each).

    Raises:
        ConfigError: the list is empty, holds a batched or a non-swarm scenario, or two scenarios differ in
            a setting other than their geometry (the one named), or in their number of agents.
    """
    scenarios = list(scenarios)
    if not scenarios:
        raise ConfigError("batch_swarms needs at least one scenario")
    first = scenarios[0]
    for s in scenarios:
        if getattr(s, "swarm", None) is None or s.batch != 1:
            raise ConfigError(f"scenario {s.name!r} is not a swarm scenario of batch 1; batch swarm scenarios only")
        if (s.n_controlled, s.n_agents) != (first.n_controlled, first.n_agents):
            raise ConfigError(f"scenario {s.name!r} has {s.n_controlled} controlled and {s.n_agents} external agents, "
                              f"{first.name!r} {first.n_controlled} and {first.n_agents}; a batch needs the same")
        key = differing_setting(first, s, _PER_SCENARIO_KEYS)
        if key is not None:
            raise ConfigError(f"scenario {s.name!r} (seed {s.seed}) differs from {first.name!r} in {key!r}; "
                              "a batch of distinct swarm scenarios may differ only in its geometry")
        other_swarm = {k: v for k, v in s.to_dict()["swarm"].items() if k not in ("starts", "goals")}
        first_swarm = {k: v for k, v in first.to_dict()["swarm"].items() if k not in ("starts", "goals")}
        if other_swarm != first_swarm:
            raise ConfigError(f"scenario {s.name!r} differs from {first.name!r} in its swarm settings; a batch may "
                              "differ only in swarm.starts and swarm.goals")
    return first.replace(batch=len(scenarios), batch_jitter=0.0)


def build_swarm(config: SwarmConfig, *, network: nn.Module | None = None,
                barrier: Barrier | Callable[..., torch.Tensor] | None = None, bank: ObserverBank | None = None,
                scenarios: Sequence[SwarmConfig] | None = None) -> Swarm:
    """Build every part of a swarm run (``config.batch`` copies, or one batch entry per ``scenarios``).

    ``network`` and ``barrier`` are those of :func:`~aicbf_torch.sim.closed_loop.build_simulation`: a user
    approximator for every agent's observers (one copy of its weights per (scenario, agent, observed agent)),
    and a user one-pair barrier for every agent's rows against each agent it observes (modes ``aicbf``,
    ``cbf`` and ``oracle``; the summary's ``min_true_h`` reads it on the true states). ``bank``: every agent's
    observers warm-started (:meth:`~aicbf_torch.scenarios.swarm.SwarmConfig.build_observers`' shape
    ``(B M, M - 1 + K)``, e.g. the trained bank of an earlier run of this swarm, ``result.bank``, or one loaded from
    its checkpoint); its estimates are reset to the scenario's."""
    from .closed_loop import barriers_of, check_arguments, check_start_stability, check_user_barrier

    check_arguments(config, network=network, bank=bank, scenarios=scenarios)
    if getattr(config, "swarm", None) is None:
        raise ConfigError(f"scenario {config.name!r} is not a swarm scenario; run it with aicbf_torch.sim.simulate")
    check_user_barrier(config, barrier)
    if barrier is not None and config.swarm.sharing == "reciprocal" and config.mode != "none":
        raise ConfigError("swarm.sharing = 'reciprocal' splits the shipped position rows exactly and takes no user "
                          "barrier; use swarm.sharing='half' or 'none' with a barrier of your own")
    if scenarios is not None:
        batch_swarms([config.replace(batch=1), *scenarios])
        config = batch_swarms(scenarios)
    check_resources(config)
    cfg = config
    dtype, device = cfg.torch_dtype, torch.device(cfg.device)
    tensor = dict(dtype=dtype, device=device)
    B, M, K = cfg.batch, cfg.n_controlled, cfg.n_agents
    listed = list(scenarios) if scenarios is not None else [cfg] * B
    starts = torch.stack([torch.as_tensor(s.swarm.starts, **tensor) for s in listed])  # (B, M, n)
    goals = torch.stack([torch.as_tensor(s.swarm.goals, **tensor) for s in listed])  # (B, M, n)
    n = starts.shape[-1]
    if cfg.batch_jitter > 0 and B > 1 and scenarios is None:
        gen = torch.Generator().manual_seed(cfg.seed)
        noise = (torch.rand(B, M, 2, generator=gen, dtype=torch.float64) * 2 - 1) * cfg.batch_jitter
        noise[0] = 0.0
        starts = starts.clone()
        starts[..., :2] += noise.to(**tensor)
    local = LOCAL_MODELS.get(cfg.local_model)().to(**tensor)
    external_true = external_rows = None
    e0 = starts.new_zeros(B, K, n)
    e_offsets = starts.new_zeros(B, K, n)
    if K > 0:
        ext = cfg.external
        if scenarios is not None:
            e0 = torch.stack([torch.as_tensor(s.external.z0, **tensor) for s in listed])
            e_offsets = torch.stack([torch.as_tensor(s.external.estimate_offset, **tensor).expand(K, n)
                                     for s in listed])
            per = {k: torch.stack([torch.as_tensor(getattr(s.external, k), dtype=torch.float64).expand(K)
                                   for s in listed]) for k in _EXTERNAL_GAINS}
            ext_goals = torch.stack([torch.as_tensor(s.external.goals, dtype=torch.float64) for s in listed])
        else:
            e0 = torch.as_tensor(ext.z0, **tensor).expand(B, K, n).clone()
            e_offsets = torch.as_tensor(ext.estimate_offset, **tensor).expand(B, K, n)
            per = {k: getattr(ext, k) for k in _EXTERNAL_GAINS}
            ext_goals = ext.goals
        external_true = ExternalUAVs(goals=ext_goals, **per).to(**tensor)
        if M == 1:
            external_rows = external_true
        else:  # the same dynamics over the batch B M of the observers' rows
            each = scenarios is not None
            repeat = {k: _repeat(getattr(external_true, k), M, each) for k in _EXTERNAL_GAINS}
            external_rows = ExternalUAVs(goals=_repeat(external_true.goals, M, each), **repeat).to(**tensor)
    index = neighbour_index(M).to(device)
    x0 = starts.reshape(B * M, n)
    x_goal = goals.reshape(B * M, n)
    offset = torch.as_tensor(cfg.swarm.estimate_offset, **tensor)
    z0 = gather_neighbours(x0, e0, index)  # (B M, N, n)
    zhat0 = gather_neighbours(x0 + offset, e0 + e_offsets, index)
    flat = cfg.replace(batch=B * M)
    if bank is None:
        bank = cfg.observer.build(B * M, M - 1 + K, zhat0=zhat0, dtype=dtype, device=device, module=network)
        if network is not None:
            check_start_stability(bank, agents_per_scenario=M)
    else:
        bank = bank.to(**tensor)
        if (bank.batch, bank.n_agents) != (B * M, M - 1 + K):
            raise ShapeError(f"the given observer bank is for (B, N) = {(bank.batch, bank.n_agents)}; every agent of "
                             f"this swarm observes its {M - 1 + K} others, so the swarm needs (B M, M - 1 + K) = "
                             f"{(B * M, M - 1 + K)}: build it with config.build_observers() or warm-start it from a "
                             "checkpoint of this swarm")
        bank.reset(zhat0)
    law, derivative = cfg.law.build(bank, cfg.dt)
    distinct = bool((x_goal != x_goal[:1]).any()) or (M > 1 and cfg.swarm.detour_angle > 0)
    nominal = PDNominal(x_goal if distinct else x_goal[0], kp=cfg.nominal_kp, kv=cfg.nominal_kv).to(**tensor)
    controller_cfg = cfg.controller_config()
    rows_barrier, safety_barrier = barriers_of(cfg, controller_cfg, barrier)
    controller = SwarmController(local, nominal, controller_cfg, barrier=rows_barrier)
    if cfg.swarm.sharing != "none" and M > 1:
        share = torch.ones(B * M, M - 1 + K, **tensor)
        share[:, : M - 1] = 0.5
        if reciprocal_rows(cfg):
            controller.reciprocal = share < 1.0
        elif cfg.mode != "oracle":  # under half the oracle, which reads the others' accelerations, splits nothing
            controller.share = share
    neighbours = NeighbourDynamics(local, external_rows, index, B, local.input_dim, x0).to(**tensor)
    sim = Simulation(config=flat, local=local, external=neighbours, bank=bank, law=law if cfg.learning else None,
                     derivative=derivative, controller=controller, safety_barrier=safety_barrier, x0=x0, z0=z0,
                     x_goal=x_goal, drop_margin=cfg.drops_margin,
                     sensor=build_sensor(cfg, scenarios, like=x0, batch=B))
    plant = SwarmPlant(local, external_true, bank, index, cfg.integrator, cfg.dt)
    return Swarm(config=cfg, sim=sim, plant=plant, neighbours=neighbours, index=index, x0=x0, x_goal=x_goal, e0=e0,
                 configs=list(scenarios) if scenarios is not None else None)


def reciprocal_rows(config: SwarmConfig) -> bool:
    """Whether the swarm's rows against controlled neighbours use the exact reciprocal split
    (``swarm.sharing = "reciprocal"``, :data:`~aicbf_torch.scenarios.swarm.SHARING`).

    Raises:
        ConfigError: ``reciprocal`` in a mode whose rows are not the position rows (``cbf``, ``aicbf``, or the
            oracle on another barrier than ``position_hocbf``).
    """
    if config.swarm.sharing != "reciprocal" or config.mode == "none":
        return False
    barrier = config.controller_config().barrier
    if config.mode in ROBUST_MODES or (config.mode == "oracle" and barrier == "position_hocbf"):
        return True
    raise ConfigError(f"swarm.sharing = 'reciprocal' splits the position rows exactly, in modes raicbf, rcbf and "
                      f"oracle (on position_hocbf); mode {config.mode!r} with barrier {barrier!r} has other rows: "
                      "use swarm.sharing='half' or 'none'")


def _repeat(t: torch.Tensor, m: int, per_scenario: bool) -> torch.Tensor:
    """A per-scenario buffer ``(B, ...)`` repeated for each of the ``M`` agents of its scenario (``(B M, ...)``)."""
    return t.repeat_interleave(m, dim=0) if per_scenario else t


@dataclass
class SwarmResult:
    """A finished swarm run: its record, one summary per batch entry, the wall time, and every agent's trained
    observer bank and law (``bank`` of batch ``B M``: ``save_observer(result.bank, path)`` checkpoints it)."""

    config: SwarmConfig
    record: SwarmRecord
    summaries: list[dict]
    wall_time_s: float
    bank: ObserverBank | None = None
    law: ObserverLaw | None = None

    @property
    def summary(self) -> dict:
        return self.summaries[0]


class SwarmLoop:
    """A swarm run step by step: :meth:`control` measures and decides every agent's input at the current
    sample (:class:`~aicbf_torch.sim.closed_loop.ControlStep` over the batch ``B M``), :meth:`advance`
    integrates one step with those inputs held; :meth:`run` does both to ``T``. ``x (B M, n)`` and
    ``e (B, K, n)`` are the true states between the calls.

    ``record_estimates`` keeps every agent's estimates of its neighbours in the record (``(K, B, M, N, n)``,
    for the animation).
    """

    def __init__(self, swarm: Swarm, *, record_estimates: bool = False) -> None:
        self.swarm, cfg, sim = swarm, swarm.config, swarm.sim
        self.parts = prepare(sim)
        ccfg = sim.controller.config
        if cfg.mode == "oracle" and sim.controller.reciprocal is not None:
            self.parts = replace(self.parts, robust=TrueStateSource(position_indices=ccfg.position_indices,
                                                                    velocity_indices=ccfg.velocity_indices))
        angle = math.radians(cfg.swarm.detour_angle) if swarm.m > 1 else 0.0  # planar (checked by SwarmConfig)
        self.turn = (math.cos(angle), math.sin(angle)) if angle > 0 else None
        self.pos = list(ccfg.position_indices)
        swarm.neighbours.held.zero_()
        self.x, self.e = swarm.x0.clone(), swarm.e0.clone()
        self.metrics = SwarmMetrics(cfg, x_goal=swarm.x_goal, like=self.x, batch=swarm.batch,
                                    record_estimates=record_estimates)
        self.gen = torch.Generator().manual_seed(cfg.seed) if cfg.swarm.unstick > 0 else None
        self.history: tuple = (None, None)
        self.held: torch.Tensor | None = None  # the sample the observers hold over the step (a real sensor's)
        self.k, self.t = 0, 0.0
        self.last: ControlStep | None = None

    @torch.no_grad()
    def control(self) -> ControlStep:
        """Every agent's measurement, observers' law, rows and QP at the current sample (folded into the metrics)."""
        swarm, sim = self.swarm, self.swarm.sim
        bank, controller, x = sim.bank, sim.controller, self.x
        tt = torch.tensor(self.t, dtype=x.dtype, device=x.device)
        z = gather_neighbours(x, self.e, swarm.index)  # (B M, N, n): every agent's observed agents
        z_dot = swarm.neighbours(z, tt)
        reading, y_dot = read_outputs(sim, self.k, z @ bank.C.T, z_dot @ bank.C.T, scenarios=swarm.batch)
        y = reading.y
        self.held = None if reading.stamp is None else y
        if self.turn is not None:
            self._aim(x)
        u_nom = None
        if self.gen is not None:
            at_rest = self.metrics.stuck_mask(x)  # (B M,) at rest away from the goal
            if bool(at_rest.any()):
                kick = (torch.rand(x.shape[0], controller.dynamics.input_dim, generator=self.gen,
                                   dtype=torch.float64) * 2 - 1).to(x) * swarm.config.swarm.unstick
                u_nom = controller.nominal(x) + kick * at_rest[:, None].to(x)
        step, self.history = control_step(sim, self.parts, x, z, z_dot, y, y_dot, tt, self.history, u_nom=u_nom,
                                          reading=reading, k=self.k)
        self.metrics.update(k=self.k, t=self.t, x=x, e=self.e, z=z, zhat=step.zhat, result=step.result,
                            own_barrier=controller.barrier, h_true=step.h_true)
        self.last = step
        return step

    def _aim(self, x: torch.Tensor) -> None:
        """The right-hand detour (``swarm.detour_angle``): point the nominal controller and the CLF of every
        blocked agent (its last input off its nominal input by more than ``swarm.detour_threshold`` of the
        nominal's size) at its goal turned clockwise about the agent, the others at their goals."""
        controller, goal = self.swarm.sim.controller, self.swarm.x_goal  # goal (B M, n)
        if self.last is None:
            aim = goal
        else:
            u_goal = controller.nominal.law(x, goal)  # (B M, m)
            off = torch.linalg.vector_norm(self.last.result.u - u_goal, dim=-1)
            blocked = off > self.swarm.config.swarm.detour_threshold * torch.linalg.vector_norm(u_goal, dim=-1)
            c, s = self.turn
            d = goal[:, self.pos] - x[:, self.pos]  # (B M, 2)
            turned = goal.clone()
            turned[:, self.pos] = x[:, self.pos] + torch.stack([c * d[:, 0] + s * d[:, 1],
                                                                c * d[:, 1] - s * d[:, 0]], -1)
            aim = torch.where(blocked[:, None], turned, goal)
        controller.nominal.destination.copy_(aim)
        controller.clf.destination.copy_(aim)

    @torch.no_grad()
    def advance(self) -> None:
        """Integrate one step ``dt`` with the inputs of the last :meth:`control` held."""
        swarm, bank, step = self.swarm, self.swarm.sim.bank, self.last
        plant, u = swarm.plant, step.result.u
        tt = torch.tensor(self.t, dtype=self.x.dtype, device=self.x.device)
        x0, e0 = self.x, self.e
        e_dot = plant.external_rate(e0, tt)
        self.x, self.e, zhat_next = plant(x0, e0, bank.zhat, u, tt, e_dot, step.zhat_dot, self.held)
        bank.zhat.copy_(zhat_next)
        swarm.neighbours.held.copy_(u)
        t_next = torch.tensor(self.t + swarm.config.dt, dtype=self.x.dtype, device=self.x.device)
        self.metrics.update_inside(x0, self.x, plant.local(x0, u), plant.local(self.x, u), e0, self.e, e_dot,
                                   plant.external_rate(self.e, t_next), self.t)
        self.k += 1
        self.t = self.k * swarm.config.dt

    def run(self, progress: bool = False, *,
            on_samples: Callable[[list[float], dict[str, list[torch.Tensor]]], None] | None = None,
            samples_every: int = 100) -> SwarmResult:
        """Run to ``T`` and return the result. ``on_samples(times, samples)`` is called every ``samples_every``
        steps and after the last one with the samples recorded so far (``times`` [s], ``{field: [(B, ...)]}``,
        both growing; e.g. :class:`aicbf_torch.logging.swarm_figures.LiveSwarmEvents`)."""
        cfg = self.swarm.config
        steps = cfg.steps
        iterator = range(self.k, steps + 1)
        if progress:
            from tqdm.auto import tqdm

            iterator = tqdm(iterator, desc=cfg.name, unit="step", leave=False)
        started = time.perf_counter()
        for k in iterator:
            self.control()
            if on_samples is not None and (k % samples_every == 0 or k == steps):
                on_samples(self.metrics.sample_t, self.metrics.samples)
            if k == steps:
                break
            self.advance()
        wall = time.perf_counter() - started
        summaries = self.metrics.summaries(wall_time_s=wall, configs=self.swarm.configs)
        sim = self.swarm.sim
        return SwarmResult(cfg, self.metrics.record(), summaries, wall, bank=sim.bank, law=sim.law)


def run_swarm(swarm: Swarm, *, record_estimates: bool = False, progress: bool = False) -> SwarmResult:
    """Run ``swarm`` for ``config.T`` seconds (:class:`SwarmLoop`)."""
    return SwarmLoop(swarm, record_estimates=record_estimates).run(progress=progress)


def simulate_swarm(config: SwarmConfig, *, network: nn.Module | None = None,
                   barrier: Barrier | Callable[..., torch.Tensor] | None = None, bank: ObserverBank | None = None,
                   scenarios: Sequence[SwarmConfig] | None = None, record_estimates: bool = False,
                   progress: bool = False) -> SwarmResult:
    """Build and run a swarm scenario (see :func:`build_swarm`, :func:`run_swarm`)."""
    return run_swarm(build_swarm(config, network=network, barrier=barrier, bank=bank, scenarios=scenarios),
                     record_estimates=record_estimates, progress=progress)


__all__ = ["NeighbourDynamics", "Swarm", "SwarmController", "SwarmLoop", "SwarmPlant", "SwarmResult", "batch_swarms",
           "build_swarm", "gather_neighbours", "neighbour_index", "run_swarm", "simulate_swarm"]
