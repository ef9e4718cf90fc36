"""The shipped scenarios, a registry name -> factory of :class:`ScenarioConfig`.

Every scenario exists for both output cases: ``NAME`` measures positions only
(``C = [I 0]``, the paper's setting) and ``NAME/full-output`` the full state (``C = I``, the case
where law (19) is exact).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..control.config import ControllerConfig
from ..exceptions import ConfigError, UnknownNameError
from ..laws.config import LawConfig
from ..observers.config import FULL_STATE_C, POSITIONS_C, ObserverConfig
from ..registry import Registry
from .config import ExternalConfig, ScenarioConfig
from .families import family_patterns, parse_family, register_family
from .swarm import SWARM_FAMILIES, swarm_scenario

SCENARIOS: Registry[Callable[[], ScenarioConfig]] = Registry("scenario")

# The paper's Sect. 5 starts; the goals and gains are the project's [choice] (docs/paper-mapping.md).
PAPER_Z0 = [[10.2, 4.0, 0.0, 0.0], [8.5, 6.0, 0.0, 0.0], [14.0, 7.0, 0.0, 0.0], [9.5, 8.5, 0.0, 0.0]]
PAPER_GOALS = [[11.2, 9.5], [13.5, 4.0], [9.0, 5.0], [12.5, 6.0]]
PAPER_SWIRL = [0.15, -0.1, 0.1, -0.15]
# The scenarios' barrier: the paper's margin on a position-only barrier of relative degree 2 [choice]
# (the paper's full-state norm, barrier "aicbf", does not keep positions apart; docs/paper-mapping.md).
DEFAULT_BARRIER = "position_hocbf"
# The observers' linear model is centred at their initial estimates [choice] (docs/paper-mapping.md).
OBSERVER_REFERENCE = "initial_estimate"
# The observers' input normalisation for the paper's arena (x in [8, 14], y in [3, 10]).
ARENA_OFFSET = [11.0, 6.5, 0.0, 0.0]
ARENA_SCALE = [3.0, 3.5, 1.5, 1.5]


def _observer(full_output: bool) -> ObserverConfig:
    return ObserverConfig(
        C=[row[:] for row in (FULL_STATE_C if full_output else POSITIONS_C)],
        input_offset=ARENA_OFFSET[:],
        input_scale=ARENA_SCALE[:],
        reference=OBSERVER_REFERENCE,
    )


def paper(full_output: bool = False) -> ScenarioConfig:
    """The paper's Sect. 5: the local UAV from (9, 3) to (12.2, 9) among 4 external UAVs."""
    return ScenarioConfig(
        name="paper" + ("/full-output" if full_output else ""),
        description="Figs. 4-10: local UAV to its destination among 4 external UAVs of unknown dynamics",
        external=ExternalConfig(
            z0=[row[:] for row in PAPER_Z0],
            goals=[row[:] for row in PAPER_GOALS],
            swirl=PAPER_SWIRL[:],
            estimate_offset=[0.3, -0.3, 0.0, 0.0],
        ),
        observer=_observer(full_output),
        law=LawConfig(),
        controller=ControllerConfig(barrier=DEFAULT_BARRIER),
    )


def paper_static(full_output: bool = False) -> ScenarioConfig:
    """Fig. 6b: the same agents standing still (goal = start, no swirl)."""
    cfg = paper(full_output)
    cfg.name = "paper-static" + ("/full-output" if full_output else "")
    cfg.description = "Fig. 6b: static external UAVs; the path should barely deviate"
    cfg.external.goals = [row[:2] for row in PAPER_Z0]
    cfg.external.swirl = 0.0
    return cfg


def paper_same_goal(full_output: bool = False) -> ScenarioConfig:
    """Fig. 6c: UAV-1 and UAV-2 only, UAV-2 flies to (almost) the local destination."""
    cfg = paper(full_output)
    cfg.name = "paper-same-goal" + ("/full-output" if full_output else "")
    cfg.description = "Fig. 6c: UAV-2's destination next to the local one; safety should win over the goal"
    cfg.external.z0 = [row[:] for row in PAPER_Z0[:2]]
    cfg.external.goals = [PAPER_GOALS[0][:], [12.3, 9.1]]
    cfg.external.swirl = PAPER_SWIRL[:2]
    return cfg


def fig11(full_output: bool = False) -> ScenarioConfig:
    """Fig. 11: the paper's UAV-1 and UAV-2 starts; UAV-1 flies left across the local path at once
    (t < 1 s), UAV-2 right across it later; the observers start 1.3 m and 0.7 m off."""
    cfg = paper(full_output)
    cfg.name = "fig11" + ("/full-output" if full_output else "")
    cfg.description = (
        "Fig. 11: UAV-1 crosses the local UAV's path early while the observers still learn from a poor "
        "initial estimate; UAV-2 crosses later"
    )
    cfg.external = ExternalConfig(
        z0=[row[:] for row in PAPER_Z0[:2]],
        goals=[[7.5, 3.6], [13.0, 7.5]],
        swirl=PAPER_SWIRL[:2],
        estimate_offset=[[1.0, -0.8, 0.0, 0.0], [0.5, -0.5, 0.0, 0.0]],
    )
    return cfg


MIN_GOAL_CLEARANCE = 1.5
"""Every external goal of the random families lies at least this far [m] from the local destination, so
no external UAV parks where the local one must arrive."""
ARENA_LOW, ARENA_HIGH = [8.0, 3.0], [14.0, 10.0]
MAX_RANDOM_AGENTS = 70
"""The most external UAVs a ``random-N`` or ``maneuver-N`` scenario places: random sequential placement 0.6 m apart
in the arena jams near 85 agents; up to 70 every seed tried (0 to 39) places them within 2000 draws."""
MAX_PLACEMENT_DRAWS = 100_000
"""The random draws a scenario's placement may take before it is refused (every placement loop is bounded)."""


def random_scenario(n_agents: int = 4, seed: int = 0, full_output: bool = False,
                    maneuver: bool = False) -> ScenarioConfig:
    """``n_agents`` external UAVs with seeded random starts, goals and swirl around the local path.

    Starts lie in the paper's arena, more than 1.2 m from the local start and 0.6 m from each
    other; goals at least :data:`MIN_GOAL_CLEARANCE` from the local destination. With ``maneuver``
    each UAV also flies a seeded time-varying acceleration ``a(t)`` (amplitude 0.3-0.8 m/s^2,
    frequency 0.5-2 rad/s, any phase) that no ``phi(z)`` can represent. The local UAV's start and
    destination are the paper's.
    """
    if int(n_agents) != n_agents or n_agents < 1:
        raise ConfigError(f"n_agents must be a positive integer, got {n_agents!r}")
    if n_agents > MAX_RANDOM_AGENTS:
        family = "maneuver" if maneuver else "random"
        raise ConfigError(f"{family}-{n_agents}: the arena ({ARENA_HIGH[0] - ARENA_LOW[0]:g} x "
                          f"{ARENA_HIGH[1] - ARENA_LOW[1]:g} m) holds at most {MAX_RANDOM_AGENTS} external UAVs "
                          f"placed 0.6 m apart at random; use {family}-N with N <= {MAX_RANDOM_AGENTS}")
    if int(seed) != seed or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    cfg = paper(full_output)
    family = "maneuver" if maneuver else "random"
    cfg.name = f"{family}-{n_agents}" + ("/full-output" if full_output else "")
    cfg.description = (f"{n_agents} external UAVs with random starts and goals"
                       + (" and time-varying maneuvers" if maneuver else "") + f" (seed {seed})")
    cfg.seed = int(seed)
    starts, goals = [], []
    local_start, local_goal = np.array(cfg.x0[:2]), np.array(cfg.x_goal[:2])
    draws = 0
    while len(starts) < n_agents:
        draws += 1
        if draws > MAX_PLACEMENT_DRAWS:
            raise ConfigError(f"could place only {len(starts)} of {n_agents} external UAVs 0.6 m apart in "
                              f"{MAX_PLACEMENT_DRAWS} random draws (seed {seed}); use fewer agents")
        s = rng.uniform(ARENA_LOW, ARENA_HIGH)
        if np.linalg.norm(s - local_start) > 1.2 and all(np.linalg.norm(s - np.array(o[:2])) > 0.6 for o in starts):
            starts.append([float(s[0]), float(s[1]), 0.0, 0.0])
            g = rng.uniform(ARENA_LOW, ARENA_HIGH)
            while np.linalg.norm(g - local_goal) < MIN_GOAL_CLEARANCE and draws <= MAX_PLACEMENT_DRAWS:
                draws += 1
                g = rng.uniform(ARENA_LOW, ARENA_HIGH)
            goals.append([float(g[0]), float(g[1])])
    cfg.external = ExternalConfig(
        z0=starts,
        goals=goals,
        swirl=rng.uniform(-0.15, 0.15, size=n_agents).round(4).tolist(),
        estimate_offset=[0.3, -0.3, 0.0, 0.0],
    )
    if maneuver:
        cfg.external.maneuver_amp = rng.uniform(0.3, 0.8, size=n_agents).round(4).tolist()
        cfg.external.maneuver_freq = rng.uniform(0.5, 2.0, size=n_agents).round(4).tolist()
        cfg.external.maneuver_phase = rng.uniform(0.0, 2 * np.pi, size=n_agents).round(4).tolist()
    return cfg


def family_of(name: str) -> tuple[str, int, bool] | None:
    """``(family, n_agents, full_output)`` of a family scenario name (a family of
    :data:`~aicbf_torch.scenarios.families.FAMILIES`), or ``None`` for a fixed scenario; for a swarm family
    (``swarm-circle-M`` etc.) ``n_agents`` is the number M of controlled agents."""
    parsed = parse_family(name)
    return None if parsed is None else (parsed[0].name, parsed[1], parsed[2])


register_family("random", lambda n, seed, full: random_scenario(n, seed=seed, full_output=full),
                "N external UAVs with seeded random starts and goals (--seed S)", default_size=4)
register_family("maneuver", lambda n, seed, full: random_scenario(n, seed=seed, full_output=full, maneuver=True),
                "the same with seeded time-varying maneuvers (--seed S)", default_size=4)
for _family, _text in zip(SWARM_FAMILIES, ("M controlled UAVs on a circle swap to the antipodal points (--seed S)",
                                           "M controlled UAVs in two flows crossing at right angles (--seed S)",
                                           "M controlled UAVs with random starts and goals (--seed S)"), strict=True):
    register_family(_family, lambda m, seed, full, f=_family: swarm_scenario(f, m, seed=seed, full_output=full),
                    _text, swarm=True)


for _name, _factory in (
    ("paper", paper),
    ("paper-static", paper_static),
    ("paper-same-goal", paper_same_goal),
    ("fig11", fig11),
):
    SCENARIOS.add(_name, lambda f=_factory: f(False))
    SCENARIOS.add(_name + "/full-output", lambda f=_factory: f(True))
SCENARIOS.add("random", lambda: random_scenario())
SCENARIOS.add("random/full-output", lambda: random_scenario(full_output=True))
SCENARIOS.add("maneuver", lambda: random_scenario(maneuver=True))
SCENARIOS.add("maneuver/full-output", lambda: random_scenario(full_output=True, maneuver=True))


def get_scenario(name: str, /, **overrides: object) -> ScenarioConfig:
    """A fresh config of scenario ``name``; ``overrides`` are dotted keys, e.g. ``{"law.alpha": 2.0}``.

    ``random-N`` / ``maneuver-N`` (and every registered family, :func:`~aicbf_torch.scenarios.families.register_family`)
    give the seeded families with ``N`` agents; for a family,
    ``seed=S`` draws its geometry from seed ``S`` (for a fixed scenario it only sets ``config.seed``).
    """
    overrides = dict(overrides)
    family = parse_family(name)
    if family is not None:
        kind, n_agents, full_output = family
        seed = overrides.pop("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
        cfg = kind.build(n_agents, seed, full_output)
    elif name in SCENARIOS:
        cfg = SCENARIOS.get(name)()
    else:
        raise UnknownNameError(
            f"unknown scenario {name!r}; valid scenarios: {', '.join(SCENARIOS.names())}, "
            f"and the seeded families {family_patterns()} (N external or M controlled UAVs)"
        )
    return cfg.with_overrides(overrides) if overrides else cfg
