"""Sweep reports: ``results.csv``, ``summary.md`` (mean ± std over seeds, grouped by axis, outliers named) and
box plots.

Two times are kept apart everywhere: the **simulated time** (``T``, the duration a run simulates, and the time
to converge, both in seconds of the scenario's clock) and the **compute time** (the wall-clock seconds the
simulation took). Plots are drawn on :class:`matplotlib.figure.Figure` with the Agg canvas (no pyplot state).
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .results import rows_to_csv, write_text_atomic
from .spec import Sweep

SUMMARY_METRICS: tuple[tuple[str, str], ...] = (
    ("est_error", "est. error RMS"),
    ("time_to_converge", "time to converge [s simulated]"),
    ("collisions", "collisions [UAVs hit]"),
    ("min_true_h", "min true h [m]"),
    ("goal_error", "goal error [m]"),
    ("sim_wall_time_s", "compute time of the simulation [s]"),
)
"""The summary's columns: ``(key, header)``; ``est_error`` is the error ``converge_on`` selects (its unit
follows it: :func:`error_header`)."""

OUTLIER_FENCE = 3.0
"""A value lies far out when it is more than this many interquartile ranges beyond the quartiles of its metric
over every finished run of the sweep (Tukey's far-out fence)."""
MAX_OUTLIERS = 20
"""At most this many outliers are named per metric in ``summary.md``."""


def error_header(converge_on: str) -> str:
    """The estimation-error column's header with its unit."""
    if converge_on == "position":
        return "est. error RMS (position) [m]"
    return "est. error RMS (full state) [norm of m and m/s]"


def _header(key: str, header: str, converge_on: str) -> str:
    return error_header(converge_on) if key == "est_error" else header


def metric_value(row: Mapping[str, Any], key: str, converge_on: str = "position") -> float | None:
    """The number a summary column shows for ``row`` (``None``: missing, failed or not converged)."""
    if key in ("wall_time_s", "sim_wall_time_s"):
        value = (row.get("timing") or {}).get(key)
    else:
        metrics = row.get("metrics") or {}
        if key == "est_error":
            key = "est_error_rms_position" if converge_on == "position" else "est_error_rms"
        value = metrics.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return float(value)


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for one value) of ``values`` (non-empty)."""
    mean = statistics.fmean(values)
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return mean, std


def format_cell(values: Sequence[float | None], total: int | None = None) -> str:
    """``mean ± std`` of the known values; ``(k/n)`` appended when only ``k`` of ``n`` are known."""
    known = [v for v in values if v is not None]
    n = len(values) if total is None else total
    if not known:
        return f"— (0/{n})"
    mean, std = mean_std(known)
    text = f"{mean:.4g} ± {std:.2g}" if len(known) > 1 else f"{mean:.4g}"
    return text if len(known) == n else f"{text} ({len(known)}/{n})"


def _key(value: Any) -> str:
    return json.dumps(value, sort_keys=True)


def _label(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value)


def group_rows(rows: Sequence[Mapping[str, Any]], names: Sequence[str]) -> list[tuple[dict[str, Any], list]]:
    """Rows grouped by their values of ``names`` (first-appearance order): ``[(values, rows)]``."""
    groups: dict[str, tuple[dict[str, Any], list]] = {}
    for row in rows:
        params = row.get("params", {})
        values = {n: params.get(n) for n in names}
        groups.setdefault(_key(values), (values, []))[1].append(row)
    return list(groups.values())


def _table(header: Sequence[str], lines: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c).replace("|", "\\|") for c in line) + " |" for line in lines]
    return out


def summary_markdown(sweep: Sweep, rows: Sequence[Mapping[str, Any]]) -> str:
    """The ``summary.md`` text: per configuration (mean ± std over seeds) and per axis value."""
    ok = [r for r in rows if r.get("status") == "ok"]
    failed = [r for r in rows if r.get("status") != "ok"]
    axes = [a for a in sweep.axis_names if a != "seed"]
    err_label = "position" if sweep.converge_on == "position" else "full state"
    headers = [_header(k, h, sweep.converge_on) for k, h in SUMMARY_METRICS]
    simulated = sorted({r["overrides"]["T"] for r in rows if isinstance((r.get("overrides") or {}).get("T"), (int,
                                                                                                        float))})
    base_t = sweep.base.get("T")
    t_text = (", ".join(f"{t:g}" for t in simulated) + " s" if simulated else
              f"{base_t:g} s" if isinstance(base_t, (int, float)) else "the scenario's T")
    lines = [
        f"# Sweep `{sweep.name}`",
        "",
        f"Scenario `{sweep.scenario}`, method `{sweep.method}`, {len(sweep.runs)} runs "
        f"({len(ok)} finished, {len(failed)} failed, {len(sweep.runs) - len(rows)} pending); "
        f"seeds {sweep.seeds}.",
        f"Base settings: `{json.dumps(sweep.base, sort_keys=True)}`.",
        f"Time to converge: first time after which the mean over agents of the {err_label} estimation error "
        f"stays at or below {sweep.converge_threshold:g}; `(k/n)` marks groups where only k of n runs converged.",
        "Cells: mean ± sample std over the runs of the group.",
        f"Simulated time per run: {t_text} (the scenario's clock); the compute time column is the wall-clock "
        "time the simulation took.",
        "",
    ]

    def metric_cells(group: Sequence[Mapping[str, Any]]) -> list[str]:
        return [format_cell([metric_value(r, k, sweep.converge_on) for r in group]) for k, _ in SUMMARY_METRICS]

    lines += ["## By configuration (over seeds)", ""]
    table = []
    for values, group in group_rows(ok, axes):
        table.append([_label(values[a]) for a in axes] + [str(len(group))] + metric_cells(group))
    lines += _table([*axes, "seeds"] + headers, table) if table else ["No finished runs yet."]
    lines.append("")
    for axis in axes:
        lines += [f"## By `{axis}` (over every other axis and the seeds)", ""]
        table = [[_label(values[axis]), str(len(group))] + metric_cells(group)
                 for values, group in group_rows(ok, [axis])]
        lines += _table([axis, "runs"] + headers, table) if table else ["No finished runs yet."]
        lines.append("")
    lines += outlier_lines(ok, sweep.converge_on)
    if failed:
        lines += ["## Failed runs", ""]
        lines += _table(["run", *sweep.axis_names, "error"],
                        [[r["run_id"]] + [_label(r.get("params", {}).get(a)) for a in sweep.axis_names]
                         + [str(r.get("error"))] for r in failed])
        lines.append("")
    messages = sorted({m for r in rows for m in r.get("warnings") or []})
    if messages:
        lines += ["## Warnings raised by the runs", ""] + [f"- {m}" for m in messages] + [""]
    if sweep.dropped:
        lines += ["## Dropped combinations (skip_invalid)", ""]
        lines += [f"- `{json.dumps({k: v for k, v in d.items() if k != 'reason'})}`: {d['reason']}"
                  for d in sweep.dropped] + [""]
    return "\n".join(lines)


def quartiles(values: Sequence[float]) -> tuple[float, float, float]:
    """The first quartile, median and third quartile of ``values`` (non-empty; linear interpolation)."""
    ordered = sorted(values)

    def at(q: float) -> float:
        pos = q * (len(ordered) - 1)
        lo = math.floor(pos)
        hi = min(lo + 1, len(ordered) - 1)
        return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)

    return at(0.25), at(0.5), at(0.75)


def find_outliers(rows: Sequence[Mapping[str, Any]], key: str, converge_on: str = "position") -> list[tuple[Mapping,
                                                                                                             float]]:
    """The rows whose ``key`` value is far out (:data:`OUTLIER_FENCE`) against every row's, farthest first;
    none with fewer than 4 known values."""
    known = [(r, v) for r in rows if (v := metric_value(r, key, converge_on)) is not None]
    if len(known) < 4:
        return []
    q1, median, q3 = quartiles([v for _, v in known])
    spread = max(q3 - q1, 1e-9 * max(1.0, abs(median)))
    lo, hi = q1 - OUTLIER_FENCE * spread, q3 + OUTLIER_FENCE * spread
    far = [(r, v) for r, v in known if v < lo or v > hi]
    return sorted(far, key=lambda item: -abs(item[1] - median))


def outlier_lines(rows: Sequence[Mapping[str, Any]], converge_on: str = "position") -> list[str]:
    """The ``## Outliers`` section of ``summary.md``: each far-out run named by its settings, with its value
    and the sweep's median and quartiles of that metric (empty when no value is far out)."""
    from .runner import run_name

    table = []
    for key, header in SUMMARY_METRICS:
        far = find_outliers(rows, key, converge_on)
        if not far:
            continue
        q1, median, q3 = quartiles([v for r in rows if (v := metric_value(r, key, converge_on)) is not None])
        for row, value in far[:MAX_OUTLIERS]:
            name = run_name(row.get("params", {}), str(row.get("run_id", "")))
            table.append([f"`{name}`", _header(key, header, converge_on), f"{value:.4g}",
                          f"{median:.4g} [{q1:.4g}, {q3:.4g}]"])
        if len(far) > MAX_OUTLIERS:
            table.append(["…", _header(key, header, converge_on), f"{len(far) - MAX_OUTLIERS} more", ""])
    if not table:
        return []
    return (["## Outliers", "",
             f"Runs more than {OUTLIER_FENCE:g} interquartile ranges beyond the quartiles of a metric over every "
             "finished run (a mean ± std cell above hides them):", ""]
            + _table(["run", "metric", "value", "sweep median [q1, q3]"], table) + [""])


def plot_axis(sweep: Sweep, rows: Sequence[Mapping[str, Any]], axis: str, path: str | Path) -> Path:
    """A PNG of every summary metric against ``axis``: one box per axis value (quartiles, whiskers to the last
    value within 1.5 IQR, every run drawn as a dot, far-out runs named), over the other axes and the seeds."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from .runner import run_name

    ok = [r for r in rows if r.get("status") == "ok"]
    groups = group_rows(ok, [axis])
    labels = [_label(values[axis]) for values, _ in groups]
    fig = Figure(figsize=(12, 7.0), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3)
    for ax, (key, header) in zip(axes.flat, SUMMARY_METRICS, strict=True):
        data, xs = [], []
        for x, (_, group) in enumerate(groups):
            known = [v for r in group if (v := metric_value(r, key, sweep.converge_on)) is not None]
            if known:
                data.append(known)
                xs.append(x)
        if data:
            ax.boxplot(data, positions=xs, widths=0.5, showfliers=False, medianprops={"color": "tab:red"})
            for x, known in zip(xs, data, strict=True):
                offsets = [x + 0.12 * ((j % 5) - 2) / 2 for j in range(len(known))]
                ax.plot(offsets, known, "o", color="tab:blue", alpha=0.6, markersize=3)
        if key == "collisions":
            ax.set_ylim(bottom=0)
        positions = {_key(values[axis]): x for x, (values, _) in enumerate(groups)}
        for row, value in find_outliers(ok, key, sweep.converge_on)[:3]:
            x = positions[_key(row.get("params", {}).get(axis))]
            ax.annotate(run_name(row.get("params", {}), str(row.get("run_id", ""))), (x, value), fontsize=6,
                        xytext=(4, 0), textcoords="offset points", va="center", color="tab:red")
        ax.set_xticks(range(len(labels)), labels, rotation=30 if max(map(len, labels or [""])) > 6 else 0)
        ax.set_xlim(-0.6, len(labels) - 0.4)
        full = _header(key, header, sweep.converge_on)
        ax.set_title(full.split(" [")[0], fontsize=9)
        ax.set_ylabel(full, fontsize=8)
        ax.set_xlabel(f"{axis} (swept setting)")
        ax.grid(alpha=0.3)
    fig.suptitle(f"sweep {sweep.name}: metrics by {axis} (boxes: quartiles and median over the runs; dots: runs)")
    from ..logging.figures import save_figure

    return save_figure(fig, path, dpi=90)


def write_reports(sweep: Sweep, rows: Sequence[Mapping[str, Any]], out_dir: str | Path) -> dict[str, Path]:
    """Write ``results.csv``, ``summary.md`` and ``plots/<axis>.png`` under ``out_dir``; returns the paths.

    One plot per swept axis (the seeds are what the boxes run over; a sweep of seeds alone gets
    ``plots/seed.png``).
    """
    out = Path(out_dir)
    files = {
        "csv": write_text_atomic(out / "results.csv", rows_to_csv(rows, sweep.axis_names)),
        "summary": write_text_atomic(out / "summary.md", summary_markdown(sweep, rows)),
    }
    if any(r.get("status") == "ok" for r in rows):
        for axis in [a for a in sweep.axis_names if a != "seed"] or ["seed"]:
            files[f"plot:{axis}"] = plot_axis(sweep, rows, axis, out / "plots" / f"{axis}.png")
    return files
