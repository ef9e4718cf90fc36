"""The closed-loop simulator: observers + learning law + AI-CBF QP + plant, sampled-data.

Each control step of length ``dt``:

1. measures ``y = C z`` of every external agent through the sensor (:mod:`aicbf_torch.sensing`: noise, sample
   rate, delay, dropouts; checked: shape, NaN, Inf);
2. estimates ``y'`` and runs the observers' law (Algorithm 1's inner loop included);
3. builds the barrier rows from the estimates and the margin ``|ytilde| / sqrt(gamma)`` and solves
   the CLF-CBF QP (eq. 38), one per scenario;
4. holds ``u`` and the weights, and integrates local agent, external agents and observers
   jointly with RK4 (with the perfect sensor the observers see the continuous output ``C z(t)`` inside the
   step and start from the configured estimates; with a real one they see the held sample and start from
   the first one).

Safety is judged on the true states: the record holds the true position distances and the
barrier evaluated on the true states with no margin (``h_true``).
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import nn

from ..barriers.base import Barrier, as_barrier
from ..barriers.class_k import make_class_k
from ..barriers.library import make_barrier
from ..barriers.lie import BarrierRows
from ..barriers.margin import estimation_margin
from ..barriers.validation import check_all_finite
from ..compiling import compiled
from ..control.clf import CLFTerms
from ..control.controller import SafetyController
from ..control.nominal import PDNominal
from ..control.qp import QPResult, QPStatus
from ..control.rows import RowsAndCLF
from ..dynamics.external import ExternalUAVs
from ..dynamics.local import LOCAL_MODELS
from ..exceptions import ConfigError, MeasurementError, ShapeError
from ..exporting import exported
from ..laws.base import ObserverLaw, viewable
from ..laws.derivatives import OutputDerivative
from ..modes import ESTIMATE_MODES, ROBUST_MODES
from ..observers.bank import ObserverBank, largest_eigenvalue
from ..resources import check_resources
from ..sensing import Reading, Sensor, stream_seed
from .metrics import RunningMetrics
from .record import SimulationRecord
from .robust import RobustSignals, RobustSource, TrueStateSource
from .signals import SignalSource
from .step import ControlHalf, Plant, PlantWithInside, true_pair_values

if TYPE_CHECKING:
    from ..control.config import ControllerConfig
    from ..scenarios.config import ScenarioConfig
    from .swarm import Swarm, SwarmResult


@dataclass
class Simulation:
    """The objects a scenario builds; :func:`build_simulation` makes one, :meth:`run` runs it."""

    config: ScenarioConfig
    local: nn.Module
    external: ExternalUAVs
    bank: ObserverBank
    law: ObserverLaw | None
    derivative: OutputDerivative
    controller: SafetyController
    safety_barrier: Barrier
    x0: torch.Tensor  # (B, n)
    z0: torch.Tensor  # (B, N, n)
    x_goal: torch.Tensor  # (B, n)
    drop_margin: bool = False
    configs: list[ScenarioConfig] | None = None  # per-scenario configs of a batch of distinct scenarios
    sensor: Sensor | None = None  # what the controller reads of the outputs (None: the perfect sensor)

    def run(self, progress: bool = False) -> SimulationResult:
        return run_simulation(self, progress=progress)


@dataclass
class SimulationResult:
    """A finished run: its record, per-scenario summaries and the trained observer bank."""

    config: ScenarioConfig
    record: SimulationRecord
    summaries: list[dict]
    bank: ObserverBank
    law: ObserverLaw | None
    wall_time_s: float

    @property
    def summary(self) -> dict:
        """The summary of scenario 0 (the only one unless ``batch > 1``)."""
        return self.summaries[0]


def check_arguments(config: object, *, network: object = None, bank: object = None, scenarios: object = None) -> None:
    """Raise :class:`ConfigError` naming what is expected where an argument of :func:`simulate` or
    :func:`build_simulation` has the wrong type (a scenario's name instead of its config, a dict, ``None``)."""
    def is_config(value: object) -> bool:  # a ScenarioConfig (the scenarios layer sits above this one)
        return all(hasattr(value, name) for name in ("build_observers", "controller_config", "with_overrides"))

    def kind(value: object) -> str:
        return f"{type(value).__name__} {value!r}" if isinstance(value, (str, int, float)) else type(value).__name__

    if not is_config(config):
        hint = (f"build it with get_scenario({config!r})" if isinstance(config, str) else
                "build it with get_scenario(name, **overrides), e.g. get_scenario('paper', T=4.0)")
        raise ConfigError(f"config must be a ScenarioConfig, got a {kind(config)}: {hint}")
    if network is not None and not isinstance(network, nn.Module):
        raise ConfigError(f"network must be a torch.nn.Module mapping (..., n) to (..., n), got a {kind(network)}")
    if bank is not None and not isinstance(bank, ObserverBank):
        hint = (f"warm-start it with aicbf_torch.training.warm_start_bank(config, {bank!r}), which builds the bank "
                "the scenario needs (load_observer(path)[0] reads a checkpoint as saved)" if isinstance(bank, str)
                else "build one with config.build_observers() or warm-start one with warm_start_bank(config, path) "
                "(load_observer(path)[0] reads a checkpoint as saved)")
        raise ConfigError(f"bank must be an ObserverBank, got a {kind(bank)}: {hint}")
    if network is not None and bank is not None:
        raise ConfigError("network= and bank= both give the observers' network; pass the bank alone, built with "
                          "your network (warm_start_bank(config, path, module=network) or "
                          "config.build_observers(module=network))")
    if scenarios is not None:
        if isinstance(scenarios, (str, bytes)) or is_config(scenarios) or not isinstance(scenarios, Sequence):
            raise ConfigError(f"scenarios must be a list of ScenarioConfig, got a {kind(scenarios)}")
        wrong = [i for i, s in enumerate(scenarios) if not is_config(s)]
        if wrong:
            raise ConfigError(f"scenarios[{wrong[0]}] is a {kind(scenarios[wrong[0]])}, not a ScenarioConfig; build "
                              "each with get_scenario(family, seed=s)")


def check_start_stability(bank: ObserverBank, agents_per_scenario: int = 1) -> None:
    """Refuse a user network whose observer is unstable at the initial estimates: the largest real part of the
    eigenvalues of its linearisation ``A_c + dN/dzhat`` is positive, so the estimates run away before any
    learning (an untrained network should start at or near ``N = 0``). ``agents_per_scenario``: a swarm's ``M``
    (its bank's batch is ``B M``), for the message."""
    jac = bank.field_jacobian(bank.zhat).detach()
    if not bool(torch.isfinite(jac).all()):
        raise ConfigError("the user network's Jacobian dN/dzhat at the initial estimates holds NaN or Inf; check its "
                          "forward at the scenario's states")
    eig = largest_eigenvalue(jac)  # (B, N)
    worst = float(eig.amax())
    if worst > 0:
        b, i = divmod(int(eig.argmax()), eig.shape[1])
        network = getattr(bank.approximator, "user_class", type(bank.approximator).__name__)
        where = (f"scenario {b}, agent {i}" if agents_per_scenario == 1 else
                 f"scenario {b // agents_per_scenario}, agent {b % agents_per_scenario}'s observer of its agent {i}")
        raise ConfigError(f"the observer with network {network} is unstable at its initial estimates: A_c + "
                          f"dN/dzhat has an eigenvalue with real part {worst:.3g} 1/s > 0 ({where}), "
                          "so its estimates run away before any learning; start the network at N = 0 (zero its "
                          "last layer, as the README's recipe does) or scale its output down")


def build_simulation(
    config: ScenarioConfig,
    *,
    network: nn.Module | None = None,
    barrier: Barrier | Callable[..., torch.Tensor] | None = None,
    bank: ObserverBank | None = None,
    scenarios: Sequence[ScenarioConfig] | None = None,
) -> Simulation | Swarm:
    """Build every part of ``config``'s run (a swarm scenario's: :func:`aicbf_torch.sim.swarm.build_swarm`).

    Args:
        network: a user approximator ``(..., n) -> (..., n)`` replacing ``config.observer.network``.
        barrier: a user barrier (one-pair torch function or :class:`Barrier`) replacing the
            configured one in ``aicbf`` and ``cbf`` modes; ``h_true`` then uses it too, margin 0.
        bank: a ready observer bank (e.g. loaded from a checkpoint) whose weights warm-start the
            run; its estimates are reset to the scenario's initial estimates.
        scenarios: a batch of distinct scenarios (see :func:`batch_scenarios`), one per batch entry,
            that differ from ``config`` only in their geometry and external dynamics (checked).
    """
    check_arguments(config, network=network, bank=bank, scenarios=scenarios)
    if getattr(config, "swarm", None) is not None:
        from .swarm import build_swarm

        return build_swarm(config, network=network, barrier=barrier, bank=bank, scenarios=scenarios)
    if scenarios is not None:
        batch_scenarios([config.replace(batch=1), *scenarios])  # the settings must agree with config's
        config = batch_scenarios(scenarios)
    check_resources(config)
    check_user_barrier(config, barrier)
    dtype, device = config.torch_dtype, torch.device(config.device)
    B, N = config.batch, config.n_agents
    ext_cfg = config.external
    tensor = dict(dtype=dtype, device=device)
    if scenarios is not None:
        z0 = torch.stack([torch.as_tensor(s.external.z0, **tensor) for s in scenarios])  # (B, N, 4)
        offsets = torch.stack([torch.as_tensor(s.external.estimate_offset, **tensor).expand(N, 4) for s in scenarios])
        per = {name: torch.stack([torch.as_tensor(getattr(s.external, name), dtype=torch.float64).expand(N)
                                  for s in scenarios]) for name in _EXTERNAL_GAINS}  # each (B, N)
        goals = torch.stack([torch.as_tensor(s.external.goals, dtype=torch.float64) for s in scenarios])  # (B, N, 2)
    else:
        z0 = torch.as_tensor(ext_cfg.z0, **tensor).expand(B, N, 4).clone()
        offsets = torch.as_tensor(ext_cfg.estimate_offset, **tensor)
        per = {name: getattr(ext_cfg, name) for name in _EXTERNAL_GAINS}
        goals = ext_cfg.goals
    if config.batch_jitter > 0 and B > 1 and scenarios is None:
        gen = torch.Generator().manual_seed(config.seed)
        noise = (torch.rand(B, N, 2, generator=gen, dtype=torch.float64) * 2 - 1) * config.batch_jitter
        noise[0] = 0.0
        z0[..., :2] += noise.to(**tensor)
    external = ExternalUAVs(goals=goals, **per).to(**tensor)
    zhat0 = z0 + offsets
    if bank is None:
        bank = config.build_observers(zhat0=zhat0, module=network)
        if network is not None:
            check_start_stability(bank)
    else:
        bank = bank.to(**tensor)
        if (bank.batch, bank.n_agents) != (B, N):
            raise ShapeError(
                f"the given observer bank is for (B, N) = {(bank.batch, bank.n_agents)}, the scenario needs "
                f"{(B, N)}; build the bank for this scenario's batch and agent count"
            )
        bank.reset(zhat0)
    law, derivative = config.law.build(bank, config.dt)
    local = LOCAL_MODELS.get(config.local_model)().to(**tensor)
    if scenarios is not None:
        x0 = torch.stack([torch.as_tensor(s.x0, **tensor) for s in scenarios])  # (B, n)
        x_goal = torch.stack([torch.as_tensor(s.x_goal, **tensor) for s in scenarios])  # (B, n)
    else:
        x0 = torch.as_tensor(config.x0, **tensor).expand(B, -1).clone()
        x_goal = torch.as_tensor(config.x_goal, **tensor).expand(B, -1).clone()
    distinct_goals = scenarios is not None and bool((x_goal != x_goal[:1]).any())
    nominal = PDNominal(x_goal if distinct_goals else x_goal[0], kp=config.nominal_kp,
                        kv=config.nominal_kv).to(**tensor)
    controller_cfg = config.controller_config()
    rows_barrier, safety_barrier = barriers_of(config, controller_cfg, barrier)
    controller = SafetyController(local, nominal, controller_cfg, barrier=rows_barrier)
    return Simulation(
        config=config,
        local=local,
        external=external,
        bank=bank,
        law=law if config.learning else None,
        derivative=derivative,
        controller=controller,
        safety_barrier=safety_barrier,
        x0=x0,
        z0=z0,
        x_goal=x_goal,
        drop_margin=config.drops_margin,
        configs=list(scenarios) if scenarios is not None else None,
        sensor=build_sensor(config, scenarios, like=x0),
    )


UserBarrier = Barrier | Callable[..., torch.Tensor]
"""A barrier of the user's: a :class:`~aicbf_torch.barriers.base.Barrier` or a one-pair torch function."""


def check_user_barrier(config: ScenarioConfig, barrier: UserBarrier | None) -> None:
    """Refuse a user barrier in a robust mode, whose rows are its own robust position rows."""
    if barrier is not None and config.mode in ROBUST_MODES:
        raise ConfigError(f"mode {config.mode!r} builds its own robust position rows and takes no user barrier; "
                          "pass the barrier with mode 'aicbf', 'cbf' or 'oracle'")


def barriers_of(config: ScenarioConfig, controller_cfg: ControllerConfig, barrier: UserBarrier | None
                ) -> tuple[UserBarrier | None, Barrier]:
    """``(rows, safety)``: the user barrier the controller's rows use (``None``: the configured one; mode ``none``
    has no rows), and the safety barrier the true-state metrics read (the user's, else the scenario's
    ``safety_barrier_name``)."""
    if barrier is not None:
        return (barrier if config.mode != "none" else None), as_barrier(barrier)
    return None, make_barrier(config.safety_barrier_name, options=config.safety_barrier_options,
                              r_min=controller_cfg.r_min,
                              alpha1=make_class_k(controller_cfg.hocbf_class_k, controller_cfg.hocbf_gain),
                              position_indices=controller_cfg.position_indices,
                              velocity_indices=controller_cfg.velocity_indices)


def build_sensor(config: ScenarioConfig, scenarios: Sequence[ScenarioConfig] | None, like: torch.Tensor,
                 batch: int | None = None) -> Sensor:
    """The run's :class:`~aicbf_torch.sensing.Sensor`: one noise stream per scenario, seeded by ``sensor.seed``
    and the scenario's seed (and its copy index among ``batch`` copies of one scenario)."""
    if scenarios is not None:
        seeds = [stream_seed(config.sensor.seed, s.seed, 0) for s in scenarios]
    else:
        seeds = [stream_seed(config.sensor.seed, config.seed, b) for b in range(batch or config.batch)]
    return Sensor(config.sensor, config.dt, seeds, like=like)


def read_outputs(sim: Simulation, k: int, y_true: torch.Tensor, y_rate: torch.Tensor | None,
                 scenarios: int | None = None) -> tuple[Reading, torch.Tensor | None]:
    """What the controller reads at step ``k``: the sensor's :class:`~aicbf_torch.sensing.Reading` of the true
    outputs ``y_true (B, N, p)`` (checked for shape, NaN and Inf) and the law's output-derivative estimate
    (``y_rate`` the true ``C z'``, read only by the ``exact`` estimator). With a real sensor, the first reading
    also sets the observers' initial estimates, ``zhat(0) = C^+ y(0)``. ``scenarios``: the sensor's batch when
    the outputs' leading dimension holds several observers per scenario (a swarm)."""
    bank = sim.bank
    if sim.sensor is None:
        reading = Reading(y_true)
    elif scenarios is not None and scenarios != y_true.shape[0]:
        folded = sim.sensor.read(k, y_true.reshape(scenarios, -1, *y_true.shape[1:]))
        reading = Reading(folded.y.reshape(y_true.shape),
                          None if folded.stamp is None else folded.stamp.reshape(y_true.shape[:-1]),
                          None if folded.fresh is None else folded.fresh.reshape(y_true.shape[:-1]))
    else:
        reading = sim.sensor.read(k, y_true)
    y = reading.y
    bank.check_measurement(y)
    if k == 0 and reading.stamp is not None:
        bank.reset(y @ bank.C_pinv.T)
    y_dot = sim.derivative.update(y, y_rate, stamp=reading.stamp) if sim.derivative is not None else None
    if y_dot is not None:
        bank.check_finite("output derivative y_dot", y_dot)
    return reading, y_dot


_EXTERNAL_GAINS = ("kp", "kv", "drag", "swirl", "maneuver_amp", "maneuver_freq", "maneuver_phase")
_PER_SCENARIO_KEYS = ("name", "description", "seed", "x0", "x_goal", "external", "batch")


def batch_scenarios(scenarios: Sequence[ScenarioConfig]) -> ScenarioConfig:
    """The config of one batched run of ``scenarios`` (``batch = len(scenarios)``): the first one's
    settings, with each scenario's own starts, goals and external dynamics kept per batch entry (swarm
    scenarios: :func:`aicbf_torch.sim.swarm.batch_swarms`).

    Raises:
        ConfigError: the list is empty, a scenario is itself batched, or two scenarios differ in a
            setting other than ``name, description, seed, x0, x_goal, external`` (the one named).
    """
    scenarios = list(scenarios)
    if not scenarios:
        raise ConfigError("batch_scenarios needs at least one scenario")
    first = scenarios[0]
    if getattr(first, "swarm", None) is not None:
        from .swarm import batch_swarms

        return batch_swarms(scenarios)
    for s in scenarios:
        if getattr(s, "swarm", None) is not None:
            raise ConfigError(f"scenario {s.name!r} is a swarm and {first.name!r} is not; batch scenarios of one kind")
        if s.batch != 1:
            raise ConfigError(f"scenario {s.name!r} (seed {s.seed}) has batch = {s.batch}; batch distinct "
                              "scenarios of batch 1 each")
        if s.n_agents != first.n_agents:
            raise ConfigError(f"scenario {s.name!r} has {s.n_agents} external agents, {first.name!r} has "
                              f"{first.n_agents}; a batch needs the same number in every scenario")
        key = differing_setting(first, s, _PER_SCENARIO_KEYS)
        if key is not None:
            raise ConfigError(f"scenario {s.name!r} (seed {s.seed}) differs from {first.name!r} in {key!r}; "
                              "a batch of distinct scenarios may differ only in geometry and external dynamics")
    return first.replace(batch=len(scenarios), batch_jitter=0.0)


def differing_setting(first: ScenarioConfig, other: ScenarioConfig, per_scenario: Sequence[str]) -> str | None:
    """The first top-level setting, outside ``per_scenario``, in which ``other`` differs from ``first``
    (``None`` when they agree): what keeps two scenarios out of one batched run."""
    ref, got = first.to_dict(), other.to_dict()
    return next((k for k in ref if k not in per_scenario and got[k] != ref[k]), None)


def barrier_values(barrier: Barrier, x: torch.Tensor, z: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
    """``h`` of every pair: ``x (B, n)``, ``z (B, N, n)``, ``margin (B, N)`` -> ``(B, N)``."""
    return barrier.values(x, z, margin)


@dataclass
class LoopParts:
    """What :func:`prepare` builds once per run: the two halves of a step (eager or compiled) and the
    constants the loop reads.

    Attributes:
        integrate: the integration step with the least true pair distance inside it
            (:class:`~aicbf_torch.sim.step.PlantWithInside`) or its compiled or exported forward.
        control: the control half (:class:`~aicbf_torch.sim.step.ControlHalf`) of the estimate and oracle
            modes, eager (``None`` in the robust modes).
        control_steady: ``control`` or its compiled forward, used once the output derivative exists and,
            where the signals read it, the margin's history (the first one or two samples run ``control``
            eagerly).
        robust: the robust modes' :class:`~aicbf_torch.sim.robust.RobustSource` (a swarm's oracle under
            reciprocal sharing: :class:`~aicbf_torch.sim.robust.TrueStateSource`; else ``None``).
        uses_margin: whether the controller's rows read an estimation margin.
        error_entries: the state entries whose estimation error the barrier's margin covers (``None``: all).
        position: the local state's position entries.
    """

    integrate: Callable[..., tuple[torch.Tensor, ...]]
    control: ControlHalf | None
    control_steady: Callable[..., tuple[dict, tuple]] | None
    robust: RobustSource | TrueStateSource | None
    uses_margin: bool
    error_entries: list[int] | None
    position: list[int]


def prepare(sim: Simulation) -> LoopParts:
    """Build the run's step halves once (compiled when ``config.compile``: one compile per structure and
    process, :func:`aicbf_torch.compiling.compiled`) and reset the controller and the derivative."""
    cfg = sim.config
    bank, controller, local, external = sim.bank, sim.controller, sim.local, sim.external
    controller.reset()
    if sim.derivative is not None:
        sim.derivative.reset()
    if sim.sensor is not None:
        sim.sensor.reset()
    plant = PlantWithInside(Plant(local, external, bank, cfg.integrator, cfg.dt), list(local.position_indices))
    barrier = controller.barrier
    uses_margin = barrier.produces_rows and barrier.uses_margin and not sim.drop_margin
    error_entries = getattr(barrier, "error_indices", None)
    control = robust = None
    if cfg.mode in ROBUST_MODES:
        robust = RobustSource(mode=cfg.mode, bank=bank, settings=cfg.robust,
                              position_indices=controller.config.position_indices,
                              velocity_indices=controller.config.velocity_indices, dt=cfg.dt,
                              sensor=cfg.sensor, config=cfg)
        uses_margin = False
    else:
        signals = SignalSource(mode=cfg.mode, bank=bank, external=external, relative_degree=barrier.relative_degree,
                               gamma=controller.config.gamma, dt=cfg.dt, use_margin=uses_margin,
                               margin_rate=controller.config.margin_rate, held_input=not cfg.sensor.perfect)
        needs_rates = sim.law is not None and barrier.relative_degree == 2 and cfg.mode != "oracle"
        control = ControlHalf(bank=bank, law=sim.law, signals=signals, rows=controller.rows_module(),
                              nominal=controller.nominal, safety_barrier=sim.safety_barrier,
                              position_indices=list(local.position_indices), needs_rates=needs_rates,
                              optimizer_step=sim.law is not None and sim.law.has_hooks())
    compile_control = (cfg.compile and control is not None and not control.optimizer_step
                       and (sim.law is None or (sim.law._extra_takes_params
                                                and (cfg.compile_backend == "aoti" or viewable(sim.law)))))
    if compile_control and cfg.compile_backend == "inductor":
        control.use_view()
    build = exported if cfg.compile_backend == "aoti" else compiled
    return LoopParts(
        integrate=build(plant) if cfg.compile else plant,
        control=control,
        control_steady=build(control) if compile_control else control,
        robust=robust,
        uses_margin=uses_margin,
        error_entries=None if error_entries is None else list(error_entries),
        position=list(local.position_indices),
    )


class StepTimer:
    """Wall time per section of the loop's steps (``measure``, ``control``, ``qp``, ``metrics``,
    ``integrate``), for :func:`run_simulation`'s ``timer``: ``totals[name]`` in seconds over the run."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}
        self._name: str | None = None
        self._started = 0.0

    def __call__(self, name: str) -> StepTimer:
        self._name = name
        return self

    def __enter__(self) -> None:
        _sync()
        self._started = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        _sync()
        self.totals[self._name] = self.totals.get(self._name, 0.0) + time.perf_counter() - self._started

    def on_qp(self, rows: BarrierRows, clf_terms: CLFTerms, u_nom: torch.Tensor, clf_rate: float) -> None:
        """Called with every step's QP inputs (estimate and oracle modes); a hook for subclasses."""


def _sync() -> None:
    """Wait for queued GPU work, so that a section's time is its own."""
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


class _NoTimer:
    def __call__(self, name: str) -> contextlib.nullcontext:
        return _NULL


_NULL = contextlib.nullcontext()


@dataclass
class ControlStep:
    """What one control step decided, for ``B`` scenarios and ``N`` external agents.

    Attributes:
        result: the QP's :class:`~aicbf_torch.control.qp.QPResult` (``u`` ``(B, m)`` to apply).
        zhat: the estimates the rows used ``(B, N, n)``; zhat_dot: the observers' rates ``(B, N, n)``.
        margin: the estimation margin ``(B, N)``; objective: the law's objective before its update ``(B, N)``.
        h_true: the safety barrier on the true states ``(B, N)``; distance: the true pair distances ``(B, N)``.
        robust: the robust modes' signals (bounded velocity and acceleration estimates), else ``None``.
    """

    result: QPResult
    zhat: torch.Tensor
    zhat_dot: torch.Tensor
    margin: torch.Tensor
    objective: torch.Tensor
    h_true: torch.Tensor
    distance: torch.Tensor
    robust: RobustSignals | None = None


def control_step(
    sim: Simulation,
    parts: LoopParts,
    x: torch.Tensor,
    z: torch.Tensor,
    z_dot: torch.Tensor,
    y: torch.Tensor,
    y_dot: torch.Tensor | None,
    t: torch.Tensor,
    history: tuple,
    *,
    u_nom: torch.Tensor | None = None,
    section: StepTimer | _NoTimer | None = None,
    timer: StepTimer | None = None,
    reading: Reading | None = None,
    k: int = 0,
) -> tuple[ControlStep, tuple]:
    """One control step of the run: the law's update, the observers' rates, the rows and the QP.

    Args:
        sim: the run.
        parts: the halves :func:`prepare` built for it.
        x: local states ``(B, n)``.
        z: external states ``(B, N, n)`` (read only by the oracle and the true-state values).
        z_dot: their rates ``(B, N, n)`` (the oracle's).
        y: outputs ``(B, N, p)``.
        y_dot: their derivative estimate (``None`` before the estimator has one).
        t: the time, a 0-d tensor.
        history: the margin's sample history, ``(None, None)`` at the start, passed back each step.
        u_nom: nominal inputs ``(B, m)`` replacing the controller's (a policy's action through a safety filter).
        section: the loop's step timer (sections ``control`` and ``qp``).
        timer: the step timer whose QP hook sees every QP's inputs.
        reading: the sensor's reading ``y`` came from (its samples' times, for the robust estimators).
        k: the step's index.

    Returns:
        the :class:`ControlStep` and the history for the next step.
    """
    section = section if section is not None else _NoTimer()
    controller, bank = sim.controller, sim.bank
    if parts.robust is None:
        needs_history = parts.control.signals.needs_history
        steady = y_dot is not None and (history[1] is not None or not needs_history)
        with section("control"):
            out, history = (parts.control_steady if steady else parts.control)(x, z, z_dot, y, y_dot, t, history)
        with section("qp"):
            rows, clf_terms, f, g = RowsAndCLF.unpack(out["rows"])
            check_all_finite([("f(x)", f), ("g(x)", g)])
            u_in = out["u_nom"] if u_nom is None else u_nom
            result = controller.solve(x, rows, clf_terms, u_in)
        if timer is not None:
            timer.on_qp(rows, clf_terms, u_in, controller.config.clf_rate)
        step = ControlStep(result, out["zhat"], out["zhat_dot"], out["margin"], out["objective"], out["h_true"],
                           out["distance"])
        return step, history
    law_result = sim.law.checked_step(y, y_dot) if sim.law is not None else None
    zhat_dot = law_result.rates if law_result is not None and law_result.rates is not None else None
    if zhat_dot is None:
        zhat_dot = bank.rates(bank.zhat, y)  # (B, N, n)
    zhat = bank.zhat.clone()
    rsig = parts.robust(y, z, z_dot, reading=reading, t=float(t), k=k)
    result = controller.step_robust(x, rsig, u_nom=u_nom)
    margin = estimation_margin(y - zhat @ bank.C.T, controller.config.gamma)  # (B, N)
    objective = law_result.objective_before if law_result is not None else torch.zeros_like(margin)
    h_true, distance = true_pair_values(sim.safety_barrier, x, z, parts.position)
    return ControlStep(result, zhat, zhat_dot, margin, objective, h_true, distance, rsig), history


@torch.no_grad()
def run_simulation(sim: Simulation, progress: bool = False, timer: StepTimer | None = None,
                   on_samples: Callable[[list[float], dict[str, list[torch.Tensor]]], None] | None = None,
                   samples_every: int = 100) -> SimulationResult:
    """Run ``sim`` for ``config.T`` seconds; see the module docstring for one step. ``timer`` collects the
    wall time of each section of the steps. ``on_samples(times, samples)`` is called every ``samples_every``
    steps and after the last one with the samples recorded so far (``times`` [s], ``{field: [(B, ...)]}``,
    both growing; e.g. :class:`aicbf_torch.logging.tensorboard.LiveEvents`). A built swarm
    (:class:`~aicbf_torch.sim.swarm.Swarm`) runs its own loop, :meth:`~aicbf_torch.sim.swarm.SwarmLoop.run`."""
    if not isinstance(sim, Simulation):
        if timer is not None:
            raise ConfigError("the step timer times the single-agent loop's sections; run a swarm without timer=")
        return sim.run(progress=progress, on_samples=on_samples, samples_every=samples_every)
    cfg = sim.config
    parts = prepare(sim)
    section = timer if timer is not None else _NoTimer()
    bank, controller, external = sim.bank, sim.controller, sim.external
    CT = bank.C.T
    pos = parts.position
    x, z = sim.x0.clone(), sim.z0.clone()
    steps = cfg.steps
    metrics = RunningMetrics(cfg.batch, cfg.n_agents, like=x, safety_radius=cfg.safety_radius)
    rec: dict[str, list[torch.Tensor]] = {k: [] for k in RECORDED_TENSORS}
    rec_t: list[float] = []
    weight_t: list[float] = []
    weights: list[torch.Tensor] = []
    iterator = range(steps + 1)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc=f"{cfg.name} [{cfg.mode}]", unit="step", leave=False)
    vel_sel = list(controller.config.velocity_indices)
    unbounded = x.new_full((cfg.batch, cfg.n_agents), math.nan)  # (B, N): no robust bound in this mode
    bounds = (unbounded,) * 7
    k_pos = len(controller.config.position_indices)
    no_estimate = x.new_full((cfg.batch, cfg.n_agents, k_pos), math.nan)
    estimates = (no_estimate,) * 3
    shadows: dict[str, dict[str, list[torch.Tensor]]] = {}
    history: tuple = (None, None)
    per_scenario_nonfinite = torch.zeros(cfg.batch, dtype=torch.long)
    implausible = torch.zeros(cfg.batch, dtype=torch.long, device=x.device)  # (B,) steps with |u_i| > u_plausible
    held_steps = torch.zeros(cfg.batch, dtype=torch.long, device=x.device)  # (B,) steps held by the brake since
    u_plausible = controller.config.u_plausible
    started = time.perf_counter()
    t = 0.0
    diverged = False  # the observers' estimates have left the finite numbers (reported once)
    for k in iterator:
        with section("measure"):
            tt = torch.tensor(t, dtype=x.dtype, device=x.device)
            z_dot = external(z, tt)
            reading, y_dot = read_outputs(sim, k, z @ CT, z_dot @ CT)
            y = reading.y  # (B, N, p)
            held = None if reading.stamp is None else y
        try:
            step, history = control_step(sim, parts, x, z, z_dot, y, y_dot, tt, history, section=section,
                                         timer=timer, reading=reading, k=k)
        except MeasurementError as exc:
            problem = bank.nonfinite_problem()
            if problem is None:
                raise
            raise MeasurementError(f"at t = {t:.3g} s (step {k}) {problem}; or set controller.on_nonfinite="
                                   "'fallback' to apply the fallback input where the rows are not finite "
                                   "(counted)") from exc
        result, zhat, zhat_dot = step.result, step.zhat, step.zhat_dot
        margin, objective, h_true, distance = step.margin, step.objective, step.h_true, step.distance
        if step.robust is not None:
            rsig = step.robust
            err_p = torch.linalg.vector_norm(z[..., pos] - rsig.p, dim=-1)  # (B, N)
            err_v = torch.linalg.vector_norm(z[..., vel_sel] - rsig.v_hat, dim=-1)  # (B, N)
            err_a = torch.linalg.vector_norm(z_dot[..., vel_sel] - rsig.a_hat, dim=-1)  # (B, N)
            metrics.update_bounds(err_v <= rsig.eps_v + 1e-9, err_a <= rsig.eps_a + 1e-9, rsig.model_predictor,
                                  None if rsig.eps_p is None else err_p <= rsig.eps_p + 1e-9)
            # the rows' worst-case terms: -eps_a in psi' and -eps_v (psi) and -k1 eps_v (psi') through a(psi)
            gains = controller.alpha1.gain + getattr(controller.class_k, "gain", 1.0)
            bounds = (rsig.eps_v, rsig.eps_a, err_v, err_a, rsig.eps_a + gains * rsig.eps_v,
                      unbounded if rsig.eps_p is None else rsig.eps_p, unbounded if rsig.eps_p is None else err_p)
            estimates = (rsig.p, rsig.v_hat, rsig.a_hat)
        elif cfg.mode == "oracle":  # its rows read the true states
            err_p = err_v = err_a = torch.zeros_like(distance)
        else:
            err_p = torch.linalg.vector_norm(z[..., pos] - zhat[..., pos], dim=-1)
            err_v = torch.linalg.vector_norm(z[..., vel_sel] - zhat[..., vel_sel], dim=-1)
            err_a = torch.linalg.vector_norm(z_dot[..., vel_sel] - zhat_dot[..., vel_sel], dim=-1)
        metrics.update_estimates(torch.stack([err_p, err_v, err_a]))
        with section("metrics"):
            u = result.u
            h_est = result.h if controller.barrier.produces_rows and result.h is not None else h_true
            status = result.status_code.to(x.device)
            if result.nonfinite is not None:
                per_scenario_nonfinite += result.nonfinite.cpu()
            implausible += result.implausible if result.implausible is not None else u.abs().amax(-1) > u_plausible
            if result.held is not None:
                held_steps += result.held
            metrics.update(z=z, zhat=zhat, margin=margin, h_true=h_true, h_est=h_est, distance=distance,
                           status=result.status_code, pos=pos,
                           delta=result.delta, t=t, error_entries=parts.error_entries,
                           psi=controller.last_rows.psi if controller.last_rows is not None else None,
                           own_barrier=controller.barrier.produces_rows)
            if k % cfg.record_every == 0 or k == steps:
                # every tensor here is fresh this step and never written to afterwards: no copies needed
                sample = dict(
                    x=x,
                    z=z,
                    zhat=zhat,
                    weight_norm=bank.weight_norms(),
                    h_true=h_true,
                    h_est=h_est,
                    margin=margin,
                    distance=distance,
                    delta=result.delta.to(x.dtype),
                    u=u,
                    u_nom=result.u_nom,
                    qp_status=status,
                    objective=objective,
                    bound_v=bounds[0],
                    bound_a=bounds[1],
                    error_v=bounds[2],
                    error_a=bounds[3],
                    robust_term=bounds[4],
                    bound_p=bounds[5],
                    error_p=bounds[6],
                    y=y,
                    p_hat=estimates[0],
                    v_hat=estimates[1],
                    a_hat=estimates[2],
                    a_true=z_dot[..., vel_sel],
                )
                for name in RECORDED_TENSORS:
                    rec[name].append(sample[name])
                rec_t.append(t)
                if step.robust is not None:
                    for name, other in step.robust.others.items():
                        store = shadows.setdefault(name, {q: [] for q in SHADOW_FIELDS})
                        for q, value in zip(SHADOW_FIELDS, (other.p, other.v_hat, other.a_hat, other.eps_p,
                                                            other.eps_v, other.eps_a), strict=True):
                            store[q].append(value)
            if on_samples is not None and (k % samples_every == 0 or k == steps):
                on_samples(rec_t, rec)
            if k % cfg.weight_snapshot_every == 0 or k == steps:
                metrics.update_stability(bank.field_jacobian(zhat))
                weight_t.append(t)
                flat_w = [p.detach().reshape(cfg.batch, cfg.n_agents, -1) for p in bank.approximator.parameters()]
                weights.append(torch.cat(flat_w, dim=-1).clone())
            if k == steps:
                break
        with section("integrate"):
            t_next = torch.tensor(t + cfg.dt, dtype=x.dtype, device=x.device)
            x_next, z_next, zhat_next, inside = parts.integrate(x, z, bank.zhat, u, tt, t_next, z_dot, zhat_dot,
                                                                held)
            bank.zhat.copy_(zhat_next)
            if not diverged and not bool(torch.isfinite(zhat_next).all()):
                problem = (f"at t = {t + cfg.dt:.3g} s (step {k + 1}) "
                           f"{bank.nonfinite_problem() or 'the observer estimates hold NaN or Inf'}")
                if controller.config.on_nonfinite == "raise" and cfg.mode in ESTIMATE_MODES:
                    raise MeasurementError(f"{problem}; or set controller.on_nonfinite='fallback' to run on "
                                           "(the fallback input where the rows are not finite, counted)")
                reason = ("controller.on_nonfinite='fallback'" if cfg.mode in ESTIMATE_MODES else
                          f"the rows of mode {cfg.mode!r} do not read these estimates")
                warnings.warn(f"{problem}; the run goes on ({reason}) and its estimation errors are NaN",
                              RuntimeWarning, stacklevel=2)
                diverged = True
        with section("metrics"):
            metrics.update_inside(inside, t)
        x, z = x_next, z_next
        t = (k + 1) * cfg.dt
    wall = time.perf_counter() - started
    record = SimulationRecord(
        t=torch.tensor(rec_t, dtype=x.dtype, device=x.device),
        **{name: torch.stack(values) for name, values in rec.items()},
        weight_t=torch.tensor(weight_t, dtype=x.dtype, device=x.device),
        weights=torch.stack(weights),
        x_goal=sim.x_goal.clone(),
        position_indices=tuple(pos),
        estimators={name: {q: torch.stack(v) for q, v in store.items()} for name, store in shadows.items()},
        meta=dict(
            scenario=cfg.name,
            mode=cfg.mode,
            barrier=controller.barrier.name,
            safety_radius=cfg.safety_radius,
            r_min=controller.config.r_min,
            sensor=cfg.sensor.describe(),
            C=bank.C.detach().cpu().double().tolist(),
            estimator=cfg.robust.resolved_estimator(cfg.mode) if cfg.mode in ROBUST_MODES else None,
            dt=cfg.dt,
            T=cfg.T,
            agent_names=cfg.external.names or [f"UAV-{i + 1}" for i in range(cfg.n_agents)],
        ),
    )
    summaries = metrics.summaries(cfg, record, wall_time_s=wall, configs=sim.configs, uses_margin=parts.uses_margin)
    handled = controller.config.on_implausible == "fallback"
    for summary, count, wild, held in zip(summaries, per_scenario_nonfinite.tolist(), implausible.tolist(),
                                          held_steps.tolist(), strict=True):
        summary["nonfinite_rows_steps"] = int(count)
        summary["implausible_input_steps"] = int(wild)
        summary["implausible_fallback_steps"] = int(held)
    laws = {"observer": sim.law}
    if parts.robust is not None:
        laws["model"] = getattr(getattr(getattr(parts.robust, "path", None), "estimator", None), "law", None)
    normalised = {name: law for name, law in laws.items()
                  if law is not None and getattr(law, "max_step_gain", None) is not None}
    for b, summary in enumerate(summaries):
        if normalised:
            summary["law_step_gain"] = {
                name: {"alpha": law.param_groups[0]["alpha"], "max_step_gain": law.max_step_gain,
                       "largest_step_gain": float(law.step_gain[b]), "least_scale": float(law.least_scale[b]),
                       "stopped_steps": int(law.stopped_steps[b])}
                for name, law in normalised.items()}
    if parts.robust is not None and getattr(parts.robust, "sampled", False):
        checked = {name: rate.nanmean(-1).tolist() for name, rate in parts.robust.path.calibrator.miss_rate().items()}
        for b, summary in enumerate(summaries):
            summary["checked_miss_rate"] = {name: rates[b] for name, rates in checked.items()}
    if bool((implausible > 0).any()) and handled:
        warnings.warn(
            f"the QP's input exceeded controller.u_plausible = {u_plausible:g} in {int(implausible.sum())} "
            f"scenario-step(s); {int((held_steps > 0).sum())} scenario(s) are held by the brake from then on "
            "(controller.on_implausible = 'fallback'; implausible_fallback_steps in the summary): the rows asked for "
            "inputs no vehicle has, "
            "typically an observer driven by sensor noise (lower law.alpha, law.derivative='filtered', "
            "law.sigma or law.w_max hold it)",
            RuntimeWarning,
            stacklevel=3,
        )
    elif bool((implausible > 0).any()):
        warnings.warn(
            f"the QP's input exceeded controller.u_plausible = {u_plausible:g} in "
            f"{int(implausible.sum())} scenario-step(s) (implausible_input_steps in the summary); without an "
            "input box (controller.u_min, controller.u_max) the rows may ask for any input, e.g. with a tiny "
            "controller.gamma or a barrier that nearly loses relative degree",
            RuntimeWarning,
            stacklevel=3,
        )
    return SimulationResult(cfg, record, summaries, bank, sim.law, wall)


RECORDED = (
    "t",
    "x",
    "z",
    "zhat",
    "weight_norm",
    "h_true",
    "h_est",
    "margin",
    "distance",
    "delta",
    "u",
    "u_nom",
    "qp_status",
    "objective",
    "bound_v",
    "bound_a",
    "error_v",
    "error_a",
    "robust_term",
    "bound_p",
    "error_p",
    "y",
    "p_hat",
    "v_hat",
    "a_hat",
    "a_true",
)
RECORDED_TENSORS = RECORDED[1:]
SHADOW_FIELDS = ("p_hat", "v_hat", "a_hat", "bound_p", "bound_v", "bound_a")
"""What the record keeps of each estimator run beside the rows' one (:attr:`SimulationRecord.estimators`)."""


def simulate(
    config: ScenarioConfig,
    *,
    network: nn.Module | None = None,
    barrier: Barrier | Callable[..., torch.Tensor] | None = None,
    bank: ObserverBank | None = None,
    progress: bool = False,
    scenarios: Sequence[ScenarioConfig] | None = None,
) -> SimulationResult | SwarmResult:
    """Build and run ``config`` (see :func:`build_simulation` for the optional parts); a swarm scenario returns
    its :class:`~aicbf_torch.sim.swarm.SwarmResult`."""
    return build_simulation(config, network=network, barrier=barrier, bank=bank,
                            scenarios=scenarios).run(progress=progress)


__all__ = ["QPStatus", "Simulation", "SimulationResult", "barrier_values", "batch_scenarios", "build_simulation",
           "run_simulation", "simulate"]
