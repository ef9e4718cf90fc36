"""A scenario: the local agent, the external agents, the observers, the law and the controller."""

from __future__ import annotations

import copy
import dataclasses
import json
import typing
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from ..control.config import ControllerConfig, RobustConfig
from ..exceptions import ConfigError
from ..laws.config import LawConfig
from ..modes import MODES, PAPER_MODES, ROBUST_MODES
from ..observers.bank import ObserverBank
from ..observers.config import ObserverConfig
from ..sensing.config import SensorConfig
from .coerce import coerce_setting, describe

__all__ = ["MODES", "PAPER_MODES", "ROBUST_MODES", "ExternalConfig", "ScenarioConfig", "parse_value"]

@dataclass
class ExternalConfig:
    """The external agents' true dynamics (:class:`~aicbf_torch.dynamics.ExternalUAVs`) and starts.

    ``z0`` ``(N, 4)``, ``goals`` ``(N, 2)``; the gains are scalars or one value per agent.
    ``estimate_offset`` ``(N, 4)`` or ``(4,)`` is added to ``z0`` to give the observers' initial
    estimates (a poor initial estimate is part of the Fig. 11 scenario).

    Attributes:
        z0: the external agents' true initial states ``[px, py, vx, vy]``, one row per agent ``(N, 4)``.
        goals: each agent's goal position ``[px, py]`` ``(N, 2)``.
        kp: gain of each agent's pull towards its goal [1/s^2] (one value, or one per agent).
        kv: each agent's linear velocity damping [1/s].
        drag: each agent's quadratic drag coefficient [1/m] (``-drag v |v|``).
        swirl: rate of each agent's rotation about its goal [1/s^2] (autonomous; 0 for none).
        maneuver_amp: amplitude of the time-varying maneuver ``a(t)`` [m/s^2] (0: no maneuver).
        maneuver_freq: its angular frequency [rad/s].
        maneuver_phase: its phase [rad].
        estimate_offset: added to ``z0`` to give the observers' initial estimates, ``(N, 4)`` or ``(4,)``.
        names: display names of the agents (default ``UAV-1`` ... ``UAV-N``).
    """

    z0: list[list[float]] = field(default_factory=list)
    goals: list[list[float]] = field(default_factory=list)
    kp: float | list[float] = 0.6
    kv: float | list[float] = 1.0
    drag: float | list[float] = 0.2
    swirl: float | list[float] = 0.0
    maneuver_amp: float | list[float] = 0.0
    maneuver_freq: float | list[float] = 1.0
    maneuver_phase: float | list[float] = 0.0
    estimate_offset: list[float] | list[list[float]] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    names: list[str] | None = None


@dataclass
class ScenarioConfig:
    """Everything a closed-loop run needs; :func:`aicbf_torch.sim.simulate` runs it.

    ``mode`` selects the barrier of the paper's Fig. 11 (``none``: nominal control only,
    ``cbf``: barrier on the estimates without margin, ``aicbf``: with the estimation margin) or
    ``oracle`` (the barrier on the true external states and dynamics, margin zero: what no estimator
    can beat), and overrides ``controller.barrier`` when that is one of the paper's three; another
    barrier (e.g. ``position_hocbf`` or a user barrier) is used as is in ``aicbf`` mode, with its
    margin set to zero in ``cbf`` and ``oracle`` modes (:attr:`drops_margin`) and not at all in
    ``none`` mode. ``seed`` draws the random scenario families' geometry and the batch jitter;
    ``observer.seed`` draws the observers' random features.
    ``safety_radius`` is the true position distance below which the simulator counts a collision.
    ``batch`` runs that many copies; with ``batch_jitter > 0`` each copy's external starts are
    shifted by seeded uniform noise of that size (copy 0 unshifted). ``compile`` runs the step's two
    torch halves (:class:`~aicbf_torch.sim.step.ControlHalf`, :class:`~aicbf_torch.sim.step.PlantWithInside`)
    through ``torch.compile`` (built once per structure in a process) or, with ``compile_backend = "aoti"``,
    as pure exported programs built by AOTInductor and cached on disk; either gives the eager trajectories to
    round-off. ``record_every`` keeps every k-th step in the record (the summary's metrics still fold
    in every step).

    Attributes:
        name: the scenario's name (a name of ``aicbf list``, or ``custom``).
        description: one line on what the scenario shows.
        T: duration of the run [s].
        dt: control step [s]: the input and the learned weights are held over it (zero-order hold).
        integrator: ``rk4`` (default) or ``euler``, for the local agent, the external agents and the observers.
        compile: run the step's two torch halves compiled (``compile_backend``).
        compile_backend: ``inductor`` (``torch.compile``, built once per structure and process) or ``aoti``
            (each half exported as a pure function of its inputs and weights with ``torch.export``, built by
            AOTInductor and cached on disk, :mod:`aicbf_torch.exporting`).
        record_every: keep every k-th step in the record (the summary's metrics still see every step).
        weight_snapshot_every: steps between the snapshots of the observers' weights (figures, stability).
        seed: draws the random families' geometry and the batch jitter.
        batch: number of scenario copies run in one batched computation.
        batch_jitter: size [m] of the seeded uniform shift of each copy's external starts (copy 0 unshifted).
        dtype: ``float64`` (default) or ``float32``.
        device: the torch device, ``cpu``, ``cuda``, ``cuda:I`` or ``mps``.
        local_model: the local agent's model: ``planar_uav``, ``double_integrator`` or ``paper_printed``.
        x0: the local agent's initial state (planar UAV: ``[px, py, vx, vy]``).
        x_goal: its destination ``x_d``, a full state.
        nominal_kp: position gain of the nominal PD controller ``u_nom`` [1/s^2].
        nominal_kv: its velocity gain [1/s].
        goal_tolerance: distance [m] to the destination within which the goal counts as reached.
        safety_radius: true position distance [m] below which a collision is counted.
        mode: ``none``, ``cbf``, ``aicbf``, ``oracle``, ``raicbf`` or ``rcbf`` (see :data:`MODES`).
        external: the external agents (:class:`ExternalConfig`).
        observer: the observer bank (:class:`~aicbf_torch.observers.config.ObserverConfig`).
        law: the learning law (:class:`~aicbf_torch.laws.config.LawConfig`).
        learning: train the observers online (false: they run with their initial weights).
        controller: the safety controller (:class:`~aicbf_torch.control.config.ControllerConfig`).
        robust: the bounds of the robust modes (:class:`~aicbf_torch.control.config.RobustConfig`).
        sensor: what the controller reads of the external outputs (:class:`~aicbf_torch.sensing.SensorConfig`;
            the defaults are the perfect sensor).
    """

    name: str = "custom"
    description: str = ""
    T: float = 10.0
    dt: float = 0.01
    integrator: str = "rk4"
    compile: bool = False
    compile_backend: str = "inductor"
    record_every: int = 1
    weight_snapshot_every: int = 50
    seed: int = 0
    batch: int = 1
    batch_jitter: float = 0.0
    dtype: str = "float64"
    device: str = "cpu"
    local_model: str = "planar_uav"
    x0: list[float] = field(default_factory=lambda: [9.0, 3.0, 0.0, 0.0])
    x_goal: list[float] = field(default_factory=lambda: [12.2, 9.0, 0.0, 0.0])
    nominal_kp: float = 1.5
    nominal_kv: float = 2.5
    goal_tolerance: float = 0.2
    safety_radius: float = 0.5
    mode: str = "aicbf"
    external: ExternalConfig = field(default_factory=ExternalConfig)
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    law: LawConfig = field(default_factory=LawConfig)
    learning: bool = True
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    robust: RobustConfig = field(default_factory=RobustConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode {self.mode!r} is unknown; valid modes: {', '.join(MODES)}")
        for name in ("T", "dt", "safety_radius", "goal_tolerance"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.dt > self.T:
            raise ConfigError(f"dt = {self.dt} exceeds T = {self.T}")
        for name in ("record_every", "weight_snapshot_every", "batch"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        for name, value in (("seed", self.seed), ("observer.seed", self.observer.seed)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ConfigError(f"{name} must be a non-negative integer, got {value!r}")
        if self.compile_backend not in COMPILE_BACKENDS:
            raise ConfigError(f"compile_backend {self.compile_backend!r} is unknown; "
                              f"valid: {', '.join(COMPILE_BACKENDS)}")
        if self.dtype not in ("float32", "float64"):
            raise ConfigError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        _check_device_name(self.device)
        self._check_local_state()
        self._check_external()
        self.sensor.steps(self.dt)
        self.sensor.check_channels(len(self.observer.C))

    def _check_external(self) -> None:
        """At least one external agent, with one goal each (a swarm config allows none)."""
        n = len(self.external.z0)
        if n == 0 or len(self.external.goals) != n:
            raise ConfigError(
                f"external.z0 lists {n} agents and external.goals {len(self.external.goals)}; "
                "give one start (4 values) and one goal (2 values) per external agent"
            )
        self._check_per_agent(n)

    def _check_per_agent(self, n: int) -> None:
        """Each per-agent gain of :class:`ExternalConfig` is one number or one per agent (``n``)."""
        for name in ("kp", "kv", "drag", "swirl", "maneuver_amp", "maneuver_freq", "maneuver_phase"):
            value = getattr(self.external, name)
            if isinstance(value, (list, tuple)) and len(value) not in (1, n):
                raise ConfigError(f"external.{name} lists {len(value)} values for {n} external agents; give one "
                                  f"number for all or one per agent (set external.{name} with the agents' new "
                                  "count, as external.z0 and external.goals)")

    def _check_local_state(self) -> None:
        """``x0`` and ``x_goal`` must hold one value per state of the local model."""
        from ..dynamics.local import LOCAL_MODELS

        model = LOCAL_MODELS.get(self.local_model)
        n = getattr(model, "state_dim", None)
        if n is None:
            return
        for name in ("x0", "x_goal"):
            value = getattr(self, name)
            if len(value) != n:
                example = "[" + ", ".join(["0.0"] * n) + "]"
                raise ConfigError(f"{name} = {value!r} has {len(value)} values; the local model {self.local_model!r} "
                                  f"has {n} states, so give {n} values (e.g. --set {name}={example})")

    @property
    def n_agents(self) -> int:
        return len(self.external.z0)

    @property
    def steps(self) -> int:
        return int(round(self.T / self.dt))

    @property
    def torch_dtype(self) -> torch.dtype:
        return {"float32": torch.float32, "float64": torch.float64}[self.dtype]

    def build_observers(self, zhat0: torch.Tensor | None = None, module: nn.Module | None = None) -> ObserverBank:
        """The scenario's observer bank (``batch`` x agents, its dtype and device; features from ``observer.seed``).

        ``module``: a user network ``(..., n) -> (..., n)`` replacing ``observer.network``.
        """
        return self.observer.build(self.batch, self.n_agents, zhat0=zhat0, dtype=self.torch_dtype,
                              device=self.device, module=module)

    def controller_config(self) -> ControllerConfig:
        """The controller settings with the barrier the mode selects and the ``auto`` settings resolved
        (``on_implausible``, ``hold_margin``: by the sensor and the mode)."""
        barrier = self.controller.barrier
        if self.mode in ROBUST_MODES:
            barrier = "position_hocbf"
        elif barrier in PAPER_MODES or self.mode == "none":
            barrier = "cbf" if self.mode == "oracle" else self.mode
        perfect = self.sensor.perfect
        implausible, hold = self.controller.on_implausible, self.controller.hold_margin
        if implausible == "auto":
            implausible = "warn" if perfect else "fallback"
        if hold == "auto":
            hold = "on" if self.mode == "oracle" and not perfect else "off"
        options = self.controller.barrier_options if barrier == self.controller.barrier else {}
        return dataclasses.replace(self.controller, barrier=barrier, barrier_options=options,
                                   on_implausible=implausible, hold_margin=hold)

    @property
    def safety_barrier_name(self) -> str:
        """The barrier that judges safety on the true states in every mode: the configured one, or the
        paper's full-state barrier (``aicbf``, margin zero) when the configuration names a mode."""
        barrier = self.controller.barrier
        return "aicbf" if barrier in PAPER_MODES else barrier

    @property
    def safety_barrier_options(self) -> dict:
        """``controller.barrier_options`` where :attr:`safety_barrier_name` is the configured barrier, else none."""
        return self.controller.barrier_options if self.safety_barrier_name == self.controller.barrier else {}

    @property
    def drops_margin(self) -> bool:
        """``cbf`` or ``oracle`` mode: the controller's barrier gets a zero margin."""
        return self.mode in ("cbf", "oracle")

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self), default=_json_default))

    def replace(self, **changes: Any) -> ScenarioConfig:
        """A copy with top-level fields changed."""
        return dataclasses.replace(copy.deepcopy(self), **changes)

    def coerced(self, key: str, value: Any) -> Any:
        """``value`` coerced to the declared type of the dotted setting ``key`` (as :meth:`with_overrides`
        sets it), or :class:`ConfigError` naming the key."""
        _, _, hint = self._setting(key)
        return coerce_setting(key, hint, value)

    def _setting(self, key: str) -> tuple[Any, str, Any]:
        """``(section object, field name, declared type)`` of the dotted setting ``key``."""
        target: Any = self
        parts = key.split(".")
        for depth, part in enumerate(parts[:-1]):
            if not dataclasses.is_dataclass(target) or part not in _field_names(target):
                where = ".".join(parts[:depth]) or "the scenario"
                raise ConfigError(f"unknown setting {key!r}: {part!r} is not a section of {where}; sections "
                                  f"there: {', '.join(_sections(target)) or 'none'}")
            parent, target = target, getattr(target, part)
            if not dataclasses.is_dataclass(target):
                name = ".".join(parts[:depth + 1])
                kind = describe(typing.get_type_hints(type(parent))[part])
                raise ConfigError(f"unknown setting {key!r}: {name!r} is a setting, not a section: {name} takes "
                                  f"{kind}, so it has no keys below it; set it as a whole, e.g. --set {name}=...")
        leaf = parts[-1]
        if not dataclasses.is_dataclass(target) or leaf not in _field_names(target):
            valid = ", ".join(sorted(_field_names(target))) if dataclasses.is_dataclass(target) else ""
            raise ConfigError(f"unknown setting {key!r}; valid keys here: {valid}")
        return target, leaf, typing.get_type_hints(type(target))[leaf]

    def with_overrides(self, overrides: dict[str, Any]) -> ScenarioConfig:
        """A copy with dotted keys set, e.g. ``{"law.alpha": 2.0, "controller.r_min": 0.4}``.

        Unknown keys are refused with the key named; each value is coerced to its field's declared
        type (:func:`~aicbf_torch.scenarios.coerce.coerce_setting`: finite numbers, per-agent lists where
        the field allows them) and then checked by the dataclasses.
        """
        cfg = copy.deepcopy(self)
        for key, value in overrides.items():
            target, leaf, hint = cfg._setting(key)
            setattr(target, leaf, coerce_setting(key, hint, value))
        return _revalidate(cfg)


DEVICE_TYPES = ("cpu", "cuda", "mps")
"""The torch device types a scenario may name (``cuda`` and ``cuda:I`` for one GPU)."""
COMPILE_BACKENDS = ("inductor", "aoti")
"""What ``ScenarioConfig.compile`` compiles with: ``torch.compile`` or ``torch.export`` + AOTInductor."""


def _check_device_name(device: Any) -> None:
    """Raise :class:`ConfigError` unless ``device`` is a device name such as ``cpu`` or ``cuda:0``."""
    try:
        parsed = torch.device(device) if isinstance(device, (str, torch.device)) else None
    except (RuntimeError, ValueError, TypeError):
        parsed = None
    if parsed is None or parsed.type not in DEVICE_TYPES:
        raise ConfigError(f"device {device!r} is not a torch device name; use cpu, cuda, cuda:I or mps")


def _field_names(obj: Any) -> set[str]:
    return {f.name for f in dataclasses.fields(obj)}


def _sections(obj: Any) -> list[str]:
    """The names of ``obj``'s fields that are themselves config sections (dataclasses)."""
    if not dataclasses.is_dataclass(obj):
        return []
    return sorted(f.name for f in dataclasses.fields(obj) if dataclasses.is_dataclass(getattr(obj, f.name)))


def _revalidate(cfg: ScenarioConfig) -> ScenarioConfig:
    """Re-run the dataclasses' validation after in-place edits."""
    controller = ControllerConfig(**dataclasses.asdict(cfg.controller))
    robust = RobustConfig(**dataclasses.asdict(cfg.robust))
    sensor = SensorConfig(**dataclasses.asdict(cfg.sensor))
    return dataclasses.replace(cfg, controller=controller, robust=robust, sensor=sensor)


def _json_default(value: Any) -> Any:
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, float):
        return value
    raise TypeError(f"not JSON-serialisable: {value!r}")


def parse_value(text: str) -> Any:
    """A ``--set key=value`` value: JSON when it parses (numbers, lists, true/false), else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text
    except RecursionError:
        raise ConfigError(f"the value {text[:40]!r}... nests lists too deeply; give a flat value") from None
