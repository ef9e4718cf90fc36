"""Closed-loop ablations: every configuration of a sweep run as a batched Monte Carlo over a scenario family.

A sweep file with a ``[montecarlo]`` table (see :data:`~aicbf_torch.sweeps.spec.MONTECARLO_KEYS`)::

    [sweep]
    name = "activation-width-random"

    [montecarlo]
    family = "random"
    seeds = "0:200"
    modes = ["aicbf", "raicbf"]

    [axes]
    activation = ["tanh", "sin"]
    width = [16, 32, 64]

runs each configuration of the axes on the family's seeds, each seed a distinct scenario, through the Monte
Carlo engine (:func:`~aicbf_torch.montecarlo.run_montecarlo`): one ``results.jsonl`` holds the rows of every
configuration (a row's run id names its settings, so a stopped ablation resumes where it stopped), and
:func:`ranking` ranks the (configuration, mode) pairs by collision rate, then goal rate, then median time to goal,
with the 95 % Wilson intervals of both rates, the velocity and acceleration RMSE of the estimates the rows read on
the true states, the implausible-input steps and the compute time (``ranking.md``, ``ranking.json``,
``ranking.png``).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..atomic import atomic_write_bytes
from ..jsonsafe import dumps
from .spec import RunSpec, Sweep

RANKING_FILES = ("ranking.md", "ranking.json", "ranking.png")
"""The reports a closed-loop ablation writes beside ``results.jsonl`` and ``sweep.json``."""


def configuration_settings(run: RunSpec) -> dict[str, Any]:
    """The dotted settings of ``run``'s configuration for the Monte Carlo (``[base]`` and the axis values; the seed
    is the Monte Carlo's)."""
    return {k: v for k, v in run.overrides.items() if k != "seed"}


def configuration_label(run: RunSpec) -> str:
    """``activation=sin, width=32``: the axis values of ``run`` (``base`` for a sweep without axes)."""
    params = {k: v for k, v in run.params.items() if k != "seed"}
    return ", ".join(f"{k}={v}" for k, v in params.items()) or "base"


def run_closed_loop_sweep(sweep: Sweep, out_dir: str | Path, *, workers: int = 1, backend: str = "local",
                          progress: bool = True,
                          report: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run every configuration of ``sweep`` (which has a ``[montecarlo]`` table) as a Monte Carlo into ``out_dir``
    and write the ranking; returns the ranking's JSON document.

    Raises:
        ValueError: ``sweep`` has no ``[montecarlo]`` table (run it with :func:`~aicbf_torch.sweeps.run_sweep`).
        Interrupted: SIGTERM or SIGINT stopped it; the finished rows are kept and the ranking of what finished is
            written (marked partial), so the same call resumes.
        AicbfError: a configuration could not run; the ranking of the finished ones is written first.
    """
    from ..exceptions import AicbfError, Interrupted
    from ..montecarlo import run_montecarlo

    mc = sweep.montecarlo
    if mc is None:
        raise ValueError(f"sweep {sweep.name!r} has no [montecarlo] table; run it with run_sweep")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "sweep.json", (json.dumps(sweep.describe(), indent=2, default=str) + "\n").encode())
    say = report or ((lambda line: print(line, file=sys.stderr, flush=True)) if progress else (lambda line: None))
    results: list[tuple[str, dict[str, Any], list[dict]]] = []
    try:
        for i, run in enumerate(sweep.runs, 1):
            label = configuration_label(run)
            settings = configuration_settings(run)
            say(f"configuration {i}/{len(sweep.runs)} ({label}): {len(mc.seeds)} scenarios of {mc.family} in "
                f"{', '.join(mc.modes)}")
            try:
                rows = run_montecarlo(mc.family, mc.seeds, mc.modes, out, T=mc.T, overrides=settings,
                                      workers=workers, backend=backend, reports=False)
            except Interrupted as stop:
                results.append((label, settings, list(stop.rows)))
                raise
            results.append((label, settings, rows))
    except (Interrupted, AicbfError):
        write_ranking(sweep, results, out)
        raise
    return write_ranking(sweep, results, out)


def _entry(label: str, settings: dict[str, Any], mode: str, rows: list[dict]) -> dict[str, Any]:
    from ..montecarlo.stats import aggregate

    a = aggregate(rows)
    compute = sum(float(r.get("batch_wall_time_s") or 0.0) / max(int(r.get("batch_size") or 1), 1) for r in rows)
    implausible = sum(int(r["metrics"].get("implausible_input_steps") or 0) for r in rows)
    return {"configuration": label, "settings": settings, "mode": mode, "scenarios": a["scenarios"],
            "collisions": a["collisions"], "collision_rate": a["collision_rate"], "collision_ci95": a["collision_ci95"],
            "goal_rate": a["goal_rate"], "goal_ci95": a["goal_ci95"], "median_time_to_goal": a["median_time_to_goal"],
            "bound_validity": a["bound_validity"], "bound_validity_min": a["bound_validity_min"],
            "median_velocity_rmse": a["median_velocity_rmse"],
            "median_acceleration_rmse": a["median_acceleration_rmse"],
            "implausible_input_steps": implausible,
            "scenarios_with_implausible_inputs": a["scenarios_with_implausible_inputs"],
            "scenarios_held_by_fallback": a["scenarios_held_by_fallback"],
            "compute_s": compute, "compute_s_per_scenario": compute / a["scenarios"] if a["scenarios"] else None}


def _rank_key(e: dict[str, Any]) -> tuple:
    time = e["median_time_to_goal"]
    return (e["collision_rate"], -e["goal_rate"], math.inf if time is None else time)


def ranking(sweep: Sweep, results: list[tuple[str, dict[str, Any], list[dict]]]) -> dict[str, Any]:
    """The ranking document: one entry per (configuration, mode), best first (fewest collisions, then the most
    goals, then the shortest median time to goal)."""
    mc = sweep.montecarlo
    entries = []
    for label, settings, rows in results:
        for mode in mc.modes:
            mine = [r for r in rows if r.get("mode") == mode]
            if mine:
                entries.append(_entry(label, settings, mode, mine))
    entries.sort(key=_rank_key)
    for rank, e in enumerate(entries, 1):
        e["rank"] = rank
    from ..montecarlo.runner import seeds_text

    complete = len(results) == len(sweep.runs) and all(e["scenarios"] == len(mc.seeds) for e in entries) and \
        len(entries) == len(sweep.runs) * len(mc.modes)
    return {"sweep": sweep.name, "family": mc.family, "seeds": seeds_text(mc.seeds), "modes": mc.modes, "T": mc.T,
            "axes": sweep.axes, "base": sweep.base, "configurations": len(sweep.runs), "complete": complete,
            "entries": entries}


def _pct(rate: float, ci: list[float]) -> str:
    return f"{100 * rate:.1f} % [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def _validity(e: dict[str, Any]) -> str:
    """The bound validity (of the bounds a mode's rows read) as ``mean (min)``, ``-`` where they read none."""
    if e["bound_validity"] is None:
        return "-"
    return f"{100 * e['bound_validity']:.2f} % ({100 * e['bound_validity_min']:.2f} %)"


def _num(v: Any, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}g}"


def ranking_markdown(doc: dict[str, Any], command: str) -> str:
    """The ranked table as markdown."""
    partial = "" if doc["complete"] else (" (**partial**: stopped before every configuration ran every seed; run "
                                          "the command again to finish)")
    lines = [f"### {doc['sweep']}: {doc['configurations']} configurations on {doc['family']}, seeds {doc['seeds']}, "
             f"T = {doc['T']:g} s{partial}", "", f"`{command}`", "",
             "Shared settings: " + (", ".join(f"`{k} = {v}`" for k, v in doc["base"].items()) or "the family's") + ".",
             "",
             "Ranked by collision rate, then goal rate, then median time to goal. Intervals: 95 % Wilson. Bound "
             "validity: per scenario the least fraction of steps a bound the rows read held on the true states (the "
             "margin for `aicbf`). RMSE: of "
             "the velocity and acceleration estimates the rows read, on the true states, median over the scenarios. "
             "Implausible: QP inputs beyond `controller.u_plausible` (scenario-steps, and the scenarios held by the "
             "brake for them). Compute: the seconds of simulation per scenario.", "",
             "| rank | configuration | mode | scenarios | collision rate [95% CI] | goal rate [95% CI] | median time "
             "to goal [s] | bound validity: mean (min) | velocity RMSE [m/s] | acceleration RMSE [m/s²] | "
             "implausible steps (held) | compute [s/scenario] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in doc["entries"]:
        lines.append(
            f"| {e['rank']} | {e['configuration']} | {e['mode']} | {e['scenarios']} | "
            f"{_pct(e['collision_rate'], e['collision_ci95'])} "
            f"| {_pct(e['goal_rate'], e['goal_ci95'])} | {_num(e['median_time_to_goal'])} | {_validity(e)} | "
            f"{_num(e['median_velocity_rmse'])} | {_num(e['median_acceleration_rmse'])} | "
            f"{e['implausible_input_steps']} ({e['scenarios_held_by_fallback']}) | "
            f"{_num(e['compute_s_per_scenario'])} |")
    return "\n".join(lines) + "\n"


def ranking_plot(doc: dict[str, Any], path: Path) -> Path:
    """Collision and goal rates of every (configuration, mode) with their 95 % Wilson intervals, in rank order."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..logging.figures import png_bytes

    entries = doc["entries"]
    labels = [f"{e['configuration']} [{e['mode']}]" for e in entries]
    fig = Figure(figsize=(12, 1.2 + 0.32 * max(len(entries), 1)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharey=True)
    ys = list(range(len(entries)))[::-1]
    for ax, key, ci, title in ((axes[0], "collision_rate", "collision_ci95", "scenarios with a collision [%]"),
                               (axes[1], "goal_rate", "goal_ci95", "scenarios that reach the goal [%]")):
        vals = [100 * e[key] for e in entries]
        err = [[max(0.0, v - 100 * e[ci][0]) for v, e in zip(vals, entries, strict=True)],
               [max(0.0, 100 * e[ci][1] - v) for v, e in zip(vals, entries, strict=True)]]
        ax.errorbar(vals, ys, xerr=err, fmt="o", color="#4C72B0", ecolor="#4C72B0", capsize=3)
        ax.set_xlim(-2, 102)
        ax.set_xlabel(title)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(ys, labels, fontsize=8)
    fig.suptitle(f"{doc['sweep']}: {doc['family']}, seeds {doc['seeds']}, T = {doc['T']:g} s "
                 "(rank order, top first; 95% Wilson intervals)", fontsize=10)
    return atomic_write_bytes(path, png_bytes(fig, dpi=110))


def closed_loop_command(sweep: Sweep) -> str:
    """The command that runs (and resumes) ``sweep``: a shipped sweep by its name, another by its path."""
    from ..data import shipped_file

    source = Path(sweep.source) if sweep.source else None
    if source is None:
        name = f"{sweep.name}.toml"
    else:
        shipped = shipped_file("sweeps", source.name)
        name = source.stem if shipped is not None and source.exists() and shipped.samefile(source) else str(source)
    from ..montecarlo.runner import seeds_text

    mc = sweep.montecarlo
    return (f"aicbf ablate {name} --family {mc.family} --seeds {seeds_text(mc.seeds)} --modes {','.join(mc.modes)} "
            "--out DIR --workers 2")


def write_ranking(sweep: Sweep, results: list[tuple[str, dict[str, Any], list[dict]]], out_dir: str | Path
                  ) -> dict[str, Any]:
    """Write ``ranking.json``, ``ranking.md`` and ``ranking.png`` into ``out_dir``; return the JSON document."""
    out = Path(out_dir)
    doc = ranking(sweep, results)
    command = closed_loop_command(sweep)
    doc["command"] = command
    atomic_write_bytes(out / "ranking.json", (dumps(doc, indent=2) + "\n").encode())
    atomic_write_bytes(out / "ranking.md", ranking_markdown(doc, command).encode())
    if doc["entries"]:
        ranking_plot(doc, out / "ranking.png")
    return doc


__all__ = ["RANKING_FILES", "configuration_label", "configuration_settings", "ranking", "ranking_markdown",
           "ranking_plot", "run_closed_loop_sweep", "write_ranking"]
