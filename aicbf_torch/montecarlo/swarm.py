"""The Monte Carlo of the swarm families (``swarm-circle-M`` etc.): batched chunks and the swarm tables.

A chunk runs its seeds as one batched swarm run (``B`` scenarios of ``M`` agents: ``B M`` QPs per step
in one solve). Its rows carry the metric keys every Monte Carlo row has (``collisions`` holds the
colliding pairs, ``reached_goal`` the swarm's success, ``time_to_goal`` the last agent's arrival,
``min_true_distance`` the smallest distance of any two agents) and the swarm's own ones; the reports are
``montecarlo.json``, ``montecarlo.md`` and ``montecarlo.png`` as for single agents, with the swarm's
columns (colliding pairs, agents at goal, deadlocks, the time to goal against the oracle's).
"""

from __future__ import annotations

import statistics

from ..scenarios.swarm import swarm_family_of
from .report import _fmt
from .stats import aggregate, wilson_interval

SWARM_ROW_KEYS = (
    "scenario", "seed", "collisions", "collision_names", "pair_collisions", "external_collisions", "collision_steps",
    "first_collision_time", "min_pair_distance", "min_true_distance", "reached_goal", "agents_at_goal",
    "agents_reached", "agent_time_to_goal", "time_to_goal", "median_agent_time_to_goal", "goal_error", "deadlock",
    "deadlocked_agents", "est_error_mean", "qp_failures", "cbf_relaxed_steps", "nonfinite_rows_steps",
    "own_barrier_negative_steps", "max_delta", "collision_causes", "goal_blocked_by", "bound_validity",
)
"""The summary keys kept per (seed, mode) of a swarm family in ``results.jsonl``."""


def is_swarm_family(name: str) -> bool:
    """Whether ``name`` is a scenario of a registered swarm family."""
    return swarm_family_of(name) is not None


def swarm_aggregate(rows: list[dict]) -> dict:
    """The per-mode figures of a swarm family: :func:`~aicbf_torch.montecarlo.stats.aggregate` and the swarm's."""
    a = aggregate(rows)
    n = len(rows)
    agents = sum(len(r["metrics"]["agent_time_to_goal"]) for r in rows)
    arrivals = [t for r in rows for t in r["metrics"]["agent_time_to_goal"] if t is not None]
    deadlocked = sum(1 for r in rows if r["metrics"]["deadlock"])
    a.update(
        colliding_pairs=sum(r["metrics"]["pair_collisions"] for r in rows),
        agents=agents,
        agents_at_goal_rate=sum(r["metrics"]["agents_at_goal"] for r in rows) / agents if agents else 0.0,
        median_agent_time_to_goal=statistics.median(arrivals) if arrivals else None,
        deadlocks=deadlocked,
        deadlock_rate=deadlocked / n if n else 0.0,
        deadlock_ci95=list(wilson_interval(deadlocked, n)),
        min_pair_distance_median=_median([r["metrics"]["min_pair_distance"] for r in rows]),
    )
    return a


def _median(values: list) -> float | None:
    known = [v for v in values if v is not None]
    return statistics.median(known) if known else None


def summarise_swarm(rows: list[dict], modes: list[str]) -> dict:
    """``{"modes": {MODE: swarm_aggregate}, "versus_oracle": {MODE: time-to-goal ratios}}`` of swarm rows."""
    by_mode: dict[str, list[dict]] = {m: [] for m in modes}
    for row in rows:
        by_mode.setdefault(row["mode"], []).append(row)
    doc: dict = {"kind": "swarm", "modes": {m: swarm_aggregate(sorted(by_mode[m], key=lambda r: r["seed"]))
                                            for m in modes if by_mode.get(m)}}
    oracle = {r["seed"]: r["metrics"]["time_to_goal"] for r in by_mode.get("oracle", [])}
    if oracle:
        versus = {}
        for m in modes:
            if m == "oracle" or not by_mode.get(m):
                continue
            ratios = [r["metrics"]["time_to_goal"] / oracle[r["seed"]] for r in by_mode[m]
                      if r["metrics"]["time_to_goal"] is not None and oracle.get(r["seed"])]
            om, mm = doc["modes"]["oracle"]["median_time_to_goal"], doc["modes"][m]["median_time_to_goal"]
            versus[m] = dict(paired_scenarios=len(ratios), median_time_ratio=_median(ratios),
                             ratio_of_medians=mm / om if om and mm is not None else None)
        doc["versus_oracle"] = versus
    return doc


def swarm_markdown(doc: dict, title: str, command: str) -> str:
    """The swarm Monte Carlo table as markdown (one row per mode)."""
    lines = [f"### {title}", "", f"`{command}`", "",
             "A scenario collides when any pair of agents comes closer than the safety radius on the true states; "
             "success: every agent within the goal tolerance at T; time to goal: the last agent's first arrival "
             "(successful scenarios); ratio: its median over the scenarios both this mode and the oracle finished, "
             "of this mode's time over the oracle's.", "",
             "| mode | scenarios | collision rate [95% CI] | colliding pairs | success [95% CI] | agents at goal | "
             "median time to goal [s] | vs oracle | deadlock scenarios | min pair distance q05 / median [m] | "
             "relaxed steps | QP failures |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    versus = doc.get("versus_oracle", {})
    for mode, a in doc["modes"].items():
        lo, hi = a["collision_ci95"]
        glo, ghi = a["goal_ci95"]
        q = a["min_distance_quantiles"] or {}
        ratio = versus.get(mode, {}).get("median_time_ratio")
        lines.append(
            f"| {mode} | {a['scenarios']} | {100 * a['collision_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] | "
            f"{a['colliding_pairs']} | {100 * a['goal_rate']:.1f} % [{100 * glo:.1f}, {100 * ghi:.1f}] | "
            f"{100 * a['agents_at_goal_rate']:.1f} % | {_fmt(a['median_time_to_goal'])} | "
            f"{'-' if ratio is None else f'{ratio:.2f}x'} | {a['deadlocks']} | {_fmt(q.get('q05'))} / "
            f"{_fmt(q.get('median'))} | {a['relaxed_steps']} | {a['qp_failures']} |")
    return "\n".join(lines) + "\n"


__all__ = ["SWARM_ROW_KEYS", "is_swarm_family", "summarise_swarm", "swarm_aggregate",
           "swarm_markdown"]
