"""Statistics of a Monte Carlo table: Wilson intervals and per-mode aggregates."""

from __future__ import annotations

import math
import statistics


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval (95 % by default) of a binomial rate; ``(0, 1)`` for no trials."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


def _quantiles(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    v = sorted(values)

    def q(p: float) -> float:
        k = p * (len(v) - 1)
        lo, hi = math.floor(k), math.ceil(k)
        return v[lo] + (v[hi] - v[lo]) * (k - lo)

    return {"min": v[0], "q05": q(0.05), "q25": q(0.25), "median": q(0.5), "q75": q(0.75), "max": v[-1]}


def aggregate(rows: list[dict]) -> dict:
    """The per-mode figures of ``montecarlo.json`` from result rows of one mode (one row per scenario); a scenario
    collides when its ``collisions`` (a swarm's: pairs of controlled agents) or, in a swarm, its
    ``external_collisions`` (an agent and an uncontrolled agent) are not empty."""
    n = len(rows)
    collided = sum(1 for r in rows if r["metrics"]["collisions"] or r["metrics"].get("external_collisions"))
    reached = sum(1 for r in rows if r["metrics"]["reached_goal"])
    times = [r["metrics"]["time_to_goal"] for r in rows if r["metrics"]["time_to_goal"] is not None]
    validity = [r["metrics"]["bound_validity"] for r in rows if r["metrics"]["bound_validity"] is not None]
    v_rmse = [r["metrics"]["velocity_rmse"] for r in rows if r["metrics"].get("velocity_rmse") is not None]
    a_rmse = [r["metrics"]["acceleration_rmse"] for r in rows if r["metrics"].get("acceleration_rmse") is not None]
    return {
        "scenarios": n,
        "collisions": collided,
        "collision_rate": collided / n if n else 0.0,
        "collision_ci95": list(wilson_interval(collided, n)),
        "goal_rate": reached / n if n else 0.0,
        "goal_ci95": list(wilson_interval(reached, n)),
        "median_time_to_goal": statistics.median(times) if times else None,
        "min_distance_quantiles": _quantiles([r["metrics"]["min_true_distance"] for r in rows
                                              if r["metrics"]["min_true_distance"] is not None]),
        "bound_validity": statistics.fmean(validity) if validity else None,
        "bound_validity_min": min(validity) if validity else None,
        "scenarios_bound_below_99": sum(1 for v in validity if v < 0.99),
        "own_barrier_negative_steps": sum(r["metrics"]["own_barrier_negative_steps"] for r in rows),
        "scenarios_with_own_barrier_negative": sum(1 for r in rows if r["metrics"]["own_barrier_negative_steps"]),
        "qp_failures": sum(r["metrics"]["qp_failures"] for r in rows),
        "relaxed_steps": sum(r["metrics"]["cbf_relaxed_steps"] for r in rows),
        "blocked_goals": sum(1 for r in rows if r["metrics"]["goal_blocked_by"]),
        "median_velocity_rmse": statistics.median(v_rmse) if v_rmse else None,
        "median_acceleration_rmse": statistics.median(a_rmse) if a_rmse else None,
        "scenarios_held_by_fallback": sum(1 for r in rows if r["metrics"].get("implausible_fallback_steps")),
        "max_goal_distance": max((r["metrics"]["max_goal_distance"] for r in rows
                                  if r["metrics"].get("max_goal_distance") is not None), default=None),
        "scenarios_with_implausible_inputs": sum(1 for r in rows if r["metrics"].get("implausible_input_steps")),
    }
