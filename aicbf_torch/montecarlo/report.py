"""The Monte Carlo outputs: ``montecarlo.json``, ``montecarlo.md`` and ``montecarlo.png``."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from ..jsonsafe import dumps
from .stats import aggregate


def summarise(rows: list[dict], modes: list[str]) -> dict:
    """``{"modes": {MODE: aggregate}, "versus_oracle": {...}}`` of the rows (one per seed and mode)."""
    by_mode: dict[str, list[dict]] = defaultdict(list)
    for row in rows:
        by_mode[row["mode"]].append(row)
    doc: dict = {"modes": {m: aggregate(sorted(by_mode[m], key=lambda r: r["seed"])) for m in modes if by_mode[m]}}
    if "oracle" in by_mode:
        oracle_safe = {r["seed"] for r in by_mode["oracle"] if not r["metrics"]["collisions"]}
        doc["versus_oracle"] = {
            m: _beyond_oracle(by_mode[m], oracle_safe) for m in modes if m != "oracle" and by_mode[m]
        }
    return doc


def _beyond_oracle(rows: list[dict], oracle_safe: set[int]) -> dict:
    """Collisions of a mode in scenarios the oracle ran and passed safely, with the estimate errors at the collision."""
    cases = []
    for r in rows:
        if r["metrics"]["collisions"] and r["seed"] in oracle_safe:
            for cause in r["metrics"]["collision_causes"]:
                cases.append(dict(seed=r["seed"], **cause))
    pos = sorted(c["position_error"] for c in cases if c["position_error"] is not None)
    vel = sorted(c["velocity_error"] for c in cases if c["velocity_error"] is not None)
    covered = sum(1 for c in cases if "velocity_bound" not in c and _le(c["position_error"], c["margin"]))
    return {
        "scenarios": len({c["seed"] for c in cases}),
        "collisions": len(cases),
        "median_position_error_at_collision": pos[len(pos) // 2] if pos else None,
        "median_velocity_error_at_collision": vel[len(vel) // 2] if vel else None,
        "margin_covered_position_error": covered,
        "bounds_held": sum(1 for c in cases if "velocity_bound" in c and _le(c["velocity_error"], c["velocity_bound"])
                           and _le(c["acceleration_error"], c["acceleration_bound"])),
        "cases": cases,
    }


def _le(a: float | None, b: float | None) -> bool:
    """``a <= b``; False when either is unknown (a non-finite value stored as null)."""
    return a is not None and b is not None and a <= b


def _fmt(v: object, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 1e4 else f"{v:.3e}"
    return str(v)


def _validity(a: dict) -> str:
    if a["bound_validity"] is None:
        return "-"
    return f"{100 * a['bound_validity']:.2f} % (min {100 * a['bound_validity_min']:.2f} %)"


def markdown(doc: dict, title: str, command: str) -> str:
    """The Monte Carlo table as markdown (one row per mode)."""
    if doc.get("kind") == "swarm":
        from .swarm import swarm_markdown

        return swarm_markdown(doc, title, command)
    lines = [f"### {title}", "", f"`{command}`", "",
             "Bound validity: the fraction of steps where the error bound a mode's rows rely on held on the true "
             "states (the margin for `aicbf`, the velocity and acceleration bounds for `raicbf` and `rcbf`; "
             "`-` where the rows rely on none).", "",
             "| mode | scenarios | collision rate [95% CI] | goal rate | median time to goal [s] | "
             "min distance q05 / median [m] | own barrier < -tol (scenarios) | QP failures | relaxed steps | "
             "bound validity: mean (min) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for mode, a in doc["modes"].items():
        lo, hi = a["collision_ci95"]
        q = a["min_distance_quantiles"] or {}
        lines.append(
            f"| {mode} | {a['scenarios']} | {100 * a['collision_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] | "
            f"{100 * a['goal_rate']:.1f} % | {_fmt(a['median_time_to_goal'])} | {_fmt(q.get('q05'))} / "
            f"{_fmt(q.get('median'))} | {'-' if mode == 'none' else a['scenarios_with_own_barrier_negative']} | "
            f"{a['qp_failures']} | "
            f"{a['relaxed_steps']} | {_validity(a)} |")
    vs = doc.get("versus_oracle")
    if vs:
        lines += ["", "Collisions where the oracle is collision-free, with the estimate errors at the first collision:",
                  "", "| mode | scenarios | collisions | median position error [m] | median velocity error [m/s] | "
                  "margin >= position error |", "|---|---|---|---|---|---|"]
        for mode, v in vs.items():
            robust = mode in ("raicbf", "rcbf")
            covered = ("-" if mode == "none" else
                       f"bounds held: {v['bounds_held']}" if robust else str(v["margin_covered_position_error"]))
            lines.append(f"| {mode} | {v['scenarios']} | {v['collisions']} | "
                         f"{'0 (measured)' if robust else _fmt(v['median_position_error_at_collision'])} | "
                         f"{_fmt(v['median_velocity_error_at_collision'])} | {covered} |")
    return "\n".join(lines) + "\n"


def plot(doc: dict, path: Path, title: str) -> Path:
    """Collision and goal rates per mode with their 95 % Wilson intervals, and each mode's smallest true distance
    over its scenarios as a quantile box (box q25 to q75, median, whiskers q05 and max)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    modes = list(doc["modes"])
    fig = Figure(figsize=(13, 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    for ax, key, ci, label in ((axes[0], "collision_rate", "collision_ci95", "scenarios with a collision [%]"),
                               (axes[1], "goal_rate", "goal_ci95", "scenarios that reach the goal [%]")):
        vals = [100 * doc["modes"][m][key] for m in modes]
        lo = [100 * doc["modes"][m][ci][0] for m in modes]
        hi = [100 * doc["modes"][m][ci][1] for m in modes]
        err = [[max(0.0, v - a) for v, a in zip(vals, lo, strict=True)],
               [max(0.0, b - v) for v, b in zip(vals, hi, strict=True)]]
        ax.bar(modes, vals, yerr=err, capsize=4, color="#4C72B0")
        ax.set_ylabel(label)
        ax.set_xlabel("mode")
        ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
    stats, positions = [], []
    for x, m in enumerate(modes):
        q = doc["modes"][m].get("min_distance_quantiles")
        if q:
            stats.append({"label": m, "whislo": q["q05"], "q1": q["q25"], "med": q["median"], "q3": q["q75"],
                          "whishi": q["max"], "fliers": []})
            positions.append(x)
    if stats:
        axes[2].bxp(stats, positions=positions, widths=0.5, medianprops={"color": "tab:red"})
    axes[2].set_xticks(range(len(modes)), modes)
    axes[2].set_ylim(bottom=0.0)
    axes[2].set_ylabel("smallest true distance in a scenario [m]")
    axes[2].set_xlabel("mode (box q25-q75, whiskers q05 and max)")
    axes[2].grid(axis="y", alpha=0.3)
    n = max(a["scenarios"] for a in doc["modes"].values())
    fig.suptitle(f"{title} ({n} scenarios per mode, 95% Wilson intervals)", fontsize=10)
    from ..atomic import atomic_write_bytes
    from ..logging.figures import png_bytes

    return atomic_write_bytes(path, png_bytes(fig, dpi=110))


def write_reports(rows: list[dict], modes: list[str], out_dir: str | Path, title: str, command: str) -> dict:
    """Write ``montecarlo.json``, ``montecarlo.md`` and ``montecarlo.png`` into ``out_dir``; return the JSON."""
    from ..atomic import atomic_write_bytes

    out = Path(out_dir)
    from .swarm import is_swarm_family, summarise_swarm

    doc = summarise_swarm(rows, modes) if is_swarm_family(title) else summarise(rows, modes)
    doc["family"] = title
    doc["command"] = command
    atomic_write_bytes(out / "montecarlo.json", (dumps(doc, indent=2) + "\n").encode())
    atomic_write_bytes(out / "montecarlo.md", markdown(doc, title, command).encode())
    plot(doc, out / "montecarlo.png", title)
    return doc


def sensors_markdown(docs: dict[str, dict], levels: dict[str, dict], family: str, command: str) -> str:
    """One table of a family's Monte Carlo under several sensors (``docs``: ``montecarlo.json`` per sensor name;
    ``levels``: the ``sensor.*`` settings each ran with): a row per (sensor, mode), the time to goal also as a ratio
    to the oracle's under the same sensor."""
    from ..sensing.config import SensorConfig

    lines = [f"### {family} under real sensors", "", f"`{command}`", "",
             "Bound validity: per scenario, the least over its agents and bounds (position, velocity, acceleration; "
             "the margin for `aicbf`) of the fraction of steps at which the bound held on the true states. "
             "RMSE: the root-mean-square "
             "error on the true states of the velocity and acceleration estimates the rows read (the observers' in the "
             "estimate modes), median over the scenarios. Held: scenarios whose QP asked for an input beyond "
             "`controller.u_plausible`, held by the fallback input from then on. Farthest: the largest distance of "
             "the local UAV from its destination in any scenario (it starts 6.8 m from it).", "",
             "| sensor | mode | collision rate [95% CI] | goal rate | median time to goal [s] | vs oracle | "
             "bound validity: mean (min) | velocity RMSE [m/s] | acceleration RMSE [m/s²] | held | farthest [m] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, doc in docs.items():
        sensor = SensorConfig(**{k.split(".", 1)[1]: v for k, v in levels[name].items()})
        oracle = doc["modes"].get("oracle", {}).get("median_time_to_goal")
        for mode, a in doc["modes"].items():
            lo, hi = a["collision_ci95"]
            t = a["median_time_to_goal"]
            ratio = "-" if mode == "oracle" or t is None or not oracle else f"{t / oracle:.2f}x"
            lines.append(
                f"| {name} ({sensor.describe()}) | {mode} | {100 * a['collision_rate']:.1f} % [{100 * lo:.1f}, "
                f"{100 * hi:.1f}] | {100 * a['goal_rate']:.1f} % | {_fmt(t)} | {ratio} | {_validity(a)} | "
                f"{_fmt(a.get('median_velocity_rmse'))} | {_fmt(a.get('median_acceleration_rmse'))} | "
                f"{a.get('scenarios_held_by_fallback', 0)} | {_fmt(a.get('max_goal_distance'))} |")
    return "\n".join(lines) + "\n"
