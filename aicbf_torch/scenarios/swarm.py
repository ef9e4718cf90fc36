"""Swarm scenarios: M controlled agents, each with its own observers, law and QP, and no communication.

:class:`SwarmConfig` is a :class:`~aicbf_torch.scenarios.config.ScenarioConfig` whose settings (the
observers, the law, the controller, the robust bounds, ``T``, ``dt``, the mode, ...) apply to every
controlled agent, plus a :class:`SwarmSettings` section with the agents' starts and goals. The
``external`` section may list uncontrolled agents besides (none in the shipped swarm families); ``x0``
and ``x_goal`` mirror agent 0's start and goal.

The seeded families (``get_scenario(name, seed=S)``), each also ``/full-output`` (``C = I``):

- ``swarm-circle-M``: M agents on a circle swap to the antipodal points of the evenly spaced circle;
  each start is shifted by seeded uniform noise of up to :data:`START_JITTER` per coordinate, so no two
  paths cross the centre exactly at once.
- ``swarm-crossing-M``: two flows (``ceil(M/2)`` moving in +x, the rest in +y) crossing at right angles,
  each a block of lanes :data:`SPACING` apart, starts jittered as above, every agent's goal its start
  moved across the centre.
- ``swarm-random-M``: starts and goals drawn uniformly in a square, at least :data:`MIN_SEPARATION`
  apart among the starts and among the goals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..control.config import ControllerConfig
from ..exceptions import ConfigError
from ..laws.config import LawConfig
from ..observers.config import FULL_STATE_C, POSITIONS_C, ObserverConfig
from .config import ExternalConfig, ScenarioConfig

if TYPE_CHECKING:
    import torch
    from torch import nn

    from ..observers.bank import ObserverBank

SHARING = ("half", "reciprocal", "none")
"""How an agent shares a row with another controlled agent (no agent hears from another; the split assumes that
the other runs the same rule):

- ``half`` (the default): the split of Wang, Ames and Egerstedt (IEEE T-RO 2017) applied to the rows as they
  are: the rows against controlled neighbours keep half their input-free part, ``Lg_h u_i >= -drift / 2``,
  including the agent's own drift and its bound or estimate of the other's acceleration. Pairwise safety is not
  proved for these rows; it is measured. The oracle, which reads the other's acceleration (under its input of
  the previous step), keeps its rows whole.
- ``reciprocal``: the exact split of the position rows, which makes the pair's true barrier forward invariant
  while both agents' rows hold: the own acceleration whole, no term of the other's acceleration, half of the
  rest (:func:`aicbf_torch.barriers.robust.robust_position_rows`); modes ``raicbf``, ``rcbf`` and ``oracle``
  (on ``position_hocbf``, its true-state rows) only. In crowds a squeezed agent's rows can conflict, and a
  relaxed row breaks the pair's guarantee.
- ``none``: the full row, as against an uncontrolled agent; the oracle then reads the other's acceleration
  under its input of the previous step.
"""
SWARM_FAMILIES = ("swarm-circle", "swarm-crossing", "swarm-random")
"""The seeded swarm families; ``NAME-M`` has M controlled agents."""
SPACING = 1.5
"""Smallest distance [m] between neighbouring starts of the circle and the crossing flows."""
START_JITTER = 0.25
"""Largest seeded shift [m] of each start coordinate (circle and crossing)."""
MIN_SEPARATION = 1.2
"""Smallest distance [m] among the random family's starts and among its goals."""


@dataclass
class SwarmSettings:
    """The controlled agents of a swarm.

    Attributes:
        starts: each agent's initial state ``(M, n)`` (planar UAV: ``[px, py, vx, vy]``).
        goals: each agent's destination, a full state ``(M, n)``.
        estimate_offset: added to a neighbour's true initial state to give every agent's initial
            estimate of it ``(n,)``.
        sharing: ``half``, ``reciprocal`` or ``none`` (:data:`SHARING`): the rows between two controlled agents.
        rest_speed: speed [m/s] below which an agent counts as at rest.
        deadlock_time: an agent at rest farther than ``goal_tolerance`` from its goal for this long [s]
            counts as deadlocked.
        detour_angle: the deadlock-breaking choice, a right-hand detour [deg]: while an agent is blocked
            (its input of the last step differs from its nominal input by more than ``detour_threshold``
            times the nominal input's size), its nominal controller and its CLF aim at its goal turned by
            this angle clockwise about the agent; 0 switches it off.
        detour_threshold: the blocked test's fraction (see ``detour_angle``).
        unstick: a second deadlock-breaking choice: amplitude [m/s^2] of a seeded random nominal input added
            to an agent's nominal input while it is at rest away from its goal (redrawn every step from
            ``seed``; 0 switches it off, the default).
        names: display names (default ``UAV-1`` ... ``UAV-M``).
    """

    starts: list[list[float]] = field(default_factory=list)
    goals: list[list[float]] = field(default_factory=list)
    estimate_offset: list[float] = field(default_factory=lambda: [0.3, -0.3, 0.0, 0.0])
    sharing: str = "half"
    rest_speed: float = 0.05
    deadlock_time: float = 2.0
    detour_angle: float = 45.0
    detour_threshold: float = 0.5
    unstick: float = 0.0
    names: list[str] | None = None


@dataclass
class SwarmConfig(ScenarioConfig):
    """A swarm scenario (see the module docstring); :func:`aicbf_torch.sim.swarm.simulate_swarm` runs it.

    Attributes:
        swarm: the controlled agents (:class:`SwarmSettings`).
    """

    swarm: SwarmSettings = field(default_factory=SwarmSettings)

    def __post_init__(self) -> None:
        super().__post_init__()
        s = self.swarm
        m = len(s.starts)
        if m == 0 or len(s.goals) != m:
            raise ConfigError(f"swarm.starts lists {m} agents and swarm.goals {len(s.goals)}; give one start and "
                              "one goal (full states) per controlled agent")
        n = len(self.x0)
        for name, rows in (("swarm.starts", s.starts), ("swarm.goals", s.goals)):
            bad = [i for i, row in enumerate(rows) if len(row) != n]
            if bad:
                raise ConfigError(f"{name}[{bad[0]}] has {len(rows[bad[0]])} values; the local model has {n} "
                                  "states, give one full state per agent")
        if len(s.estimate_offset) != n:
            raise ConfigError(f"swarm.estimate_offset has {len(s.estimate_offset)} values; give {n} (one per state)")
        if s.sharing not in SHARING:
            raise ConfigError(f"swarm.sharing = {s.sharing!r} is unknown; valid: {', '.join(SHARING)}")
        for name in ("rest_speed", "deadlock_time", "detour_threshold"):
            value = getattr(s, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"swarm.{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(s.detour_angle, (int, float)) and 0 <= s.detour_angle < 180):
            raise ConfigError(f"swarm.detour_angle must be an angle in [0, 180) degrees (0: off), "
                              f"got {s.detour_angle!r}")
        position = self.controller.position_indices
        if s.detour_angle > 0 and m > 1 and len(position) != 2:
            raise ConfigError(f"swarm.detour_angle turns goals in the plane; the agents have {len(position)} "
                              "position entries: set swarm.detour_angle=0")
        if not (isinstance(s.unstick, (int, float)) and math.isfinite(s.unstick) and s.unstick >= 0):
            raise ConfigError(f"swarm.unstick must be a finite number >= 0 (0: off), got {s.unstick!r}")
        if s.names is not None and len(s.names) != m:
            raise ConfigError(f"swarm.names lists {len(s.names)} names for {m} agents; give one per agent or none")

    def _check_external(self) -> None:
        n = len(self.external.z0)
        if len(self.external.goals) != n:
            raise ConfigError(f"external.z0 lists {n} agents and external.goals {len(self.external.goals)}; give "
                              "one goal per external agent (a swarm may have none)")

    @property
    def n_controlled(self) -> int:
        """M, the number of controlled agents."""
        return len(self.swarm.starts)

    @property
    def agent_names(self) -> list[str]:
        return self.swarm.names or [f"UAV-{i + 1}" for i in range(self.n_controlled)]

    def build_observers(self, zhat0: torch.Tensor | None = None, module: nn.Module | None = None) -> ObserverBank:
        """Every agent's observer bank of the others: ``batch M`` banks (agent-major per scenario) of the
        ``M - 1 + K`` agents each observes (:func:`~aicbf_torch.sim.swarm.gather_neighbours`); ``zhat0`` broadcasts to
        ``(batch M, M - 1 + K, n)``."""
        m = self.n_controlled
        return self.observer.build(self.batch * m, m - 1 + self.n_agents, zhat0=zhat0, dtype=self.torch_dtype,
                                   device=self.device, module=module)


def swarm_family_of(name: str) -> tuple[str, int, bool] | None:
    """``(family, M, full_output)`` of a swarm family name such as ``swarm-circle-16/full-output`` (any registered
    swarm family, :mod:`aicbf_torch.scenarios.families`), else ``None``."""
    from .families import parse_family

    parsed = parse_family(name)
    return None if parsed is None or not parsed[0].swarm else (parsed[0].name, parsed[1], parsed[2])


def _state(p: np.ndarray) -> list[float]:
    return [float(p[0]), float(p[1]), 0.0, 0.0]


def _circle(m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    radius = max(3.0, SPACING * m / (2 * math.pi))
    angle = 2 * math.pi * np.arange(m) / m
    ring = radius * np.stack([np.cos(angle), np.sin(angle)], -1)  # (M, 2)
    starts = ring + rng.uniform(-START_JITTER, START_JITTER, size=(m, 2))
    return starts, -ring, radius


def _crossing(m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    flows = [(m + 1) // 2, m // 2]
    starts, goals, reach = [], [], 3.0
    for axis, count in enumerate(flows):
        if count == 0:
            continue
        lanes = math.ceil(math.sqrt(count))
        depth = math.ceil(count / lanes)
        front = 2.0 + SPACING * lanes / 2  # the front row's distance to the centre, clear of the other flow
        reach = max(reach, front + SPACING * depth)
        for k in range(count):
            lane, row = k % lanes, k // lanes
            across = SPACING * (lane - (lanes - 1) / 2)
            along = -(front + SPACING * row)
            start = np.array([along, across]) if axis == 0 else np.array([across, along])
            goal = start.copy()
            goal[axis] = -along  # mirrored across the centre: the flow keeps its order
            starts.append(start + rng.uniform(-START_JITTER, START_JITTER, size=2))
            goals.append(goal)
    return np.array(starts), np.array(goals), reach


def _random(m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    half = 1.0 + 1.1 * math.sqrt(m)

    def draw() -> np.ndarray:
        points: list[np.ndarray] = []
        while len(points) < m:
            p = rng.uniform(-half, half, size=2)
            if all(np.linalg.norm(p - q) > MIN_SEPARATION for q in points):
                points.append(p)
        return np.array(points)

    return draw(), draw(), half


_GEOMETRY = {"swarm-circle": _circle, "swarm-crossing": _crossing, "swarm-random": _random}
_LONGEST = {"swarm-circle": 2.0, "swarm-crossing": 2.0, "swarm-random": 2.0 * math.sqrt(2.0)}
"""The family's longest unjittered path over its size (circle: the radius; crossing: the reach; random: half the
square's side), the basis of ``T``."""
_DESCRIPTION = {
    "swarm-circle": "{m} controlled UAVs on a circle swap to the antipodal points (starts jittered, seed {seed})",
    "swarm-crossing": "{m} controlled UAVs in two flows crossing at right angles (starts jittered, seed {seed})",
    "swarm-random": "{m} controlled UAVs with random starts and goals (seed {seed})",
}


def swarm_scenario(family: str, m: int, seed: int = 0, full_output: bool = False) -> SwarmConfig:
    """The swarm family ``family`` (:data:`SWARM_FAMILIES`) with ``m`` controlled agents, drawn from ``seed``.

    Every agent measures the others through ``C = [I 0]`` (positions) or ``C = I`` (``full_output``); its
    observers' inputs are normalised to the arena, their linear model centred at the initial estimates;
    the QPs of a step are solved as one batch (``controller.solver = "auto"``). ``T`` is twice the time the
    nominal closed loop needs for the family's longest path (unjittered), plus one second per agent for the
    crowd to pass, rounded up to 5 s: the same for every seed.
    """
    if family not in _GEOMETRY:
        raise ConfigError(f"swarm family {family!r} is unknown; valid: {', '.join(SWARM_FAMILIES)}")
    if int(m) != m or m < 1:
        raise ConfigError(f"the number of agents must be a positive integer, got {m!r}")
    if m < 2:
        raise ConfigError(f"{family}-{m}: a swarm needs at least 2 controlled UAVs (each observes the others); for one "
                          "UAV among external agents use random-N or maneuver-N")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    starts, goals, half = _GEOMETRY[family](int(m), rng)
    T = 5.0 * math.ceil((2 * _nominal_time(_LONGEST[family] * half) + m) / 5.0)
    suffix = "/full-output" if full_output else ""
    observer = ObserverConfig(C=[row[:] for row in (FULL_STATE_C if full_output else POSITIONS_C)],
                              input_offset=[0.0, 0.0, 0.0, 0.0], input_scale=[half, half, 1.5, 1.5],
                              reference="initial_estimate")
    start_rows, goal_rows = [_state(p) for p in starts], [_state(g) for g in goals]
    return SwarmConfig(
        name=f"{family}-{m}{suffix}",
        description=_DESCRIPTION[family].format(m=m, seed=seed),
        seed=int(seed),
        T=T,
        x0=start_rows[0][:],
        x_goal=goal_rows[0][:],
        external=ExternalConfig(z0=[], goals=[]),
        observer=observer,
        law=LawConfig(),
        controller=ControllerConfig(barrier="position_hocbf", solver="auto"),
        swarm=SwarmSettings(starts=start_rows, goals=goal_rows),
    )


def _nominal_time(distance: float, kp: float = 1.5, kv: float = 2.5, drag: float = 0.4, tol: float = 0.2) -> float:
    """The time [s] the nominal PD loop (planar UAV) needs to come within ``tol`` of a goal ``distance`` away
    (its slow mode), the basis of a swarm scenario's ``T``."""
    damping = kv + drag
    slow = (damping - math.sqrt(max(damping * damping - 4 * kp, 0.0))) / 2
    return math.log(max(distance, tol) / tol) / slow + 1.0


__all__ = ["SHARING", "SWARM_FAMILIES", "SwarmConfig", "SwarmSettings", "swarm_family_of", "swarm_scenario"]
