"""Sweep reports: ``results.csv``, ``summary.md`` (mean ± std over seeds, grouped by axis) and plots.

Plots are drawn on :class:`matplotlib.figure.Figure` with the Agg canvas (no pyplot state).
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
    ("est_error", "est. error RMS (converge_on)"),
    ("time_to_converge", "time to converge [s]"),
    ("collisions", "collisions"),
    ("min_true_h", "min true h"),
    ("goal_error", "goal error"),
    ("sim_wall_time_s", "simulation time [s]"),
)
"""The summary's columns: ``(key, header)``; ``est_error`` is the error ``converge_on`` selects."""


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
    headers = [h if k != "est_error" else f"{h} ({err_label})" for k, h in SUMMARY_METRICS]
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


def plot_axis(sweep: Sweep, rows: Sequence[Mapping[str, Any]], axis: str, path: str | Path) -> Path:
    """A PNG of every summary metric against ``axis`` (mean ± std error bars over the other axes and seeds)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ok = [r for r in rows if r.get("status") == "ok"]
    groups = group_rows(ok, [axis])
    labels = [_label(values[axis]) for values, _ in groups]
    fig = Figure(figsize=(12, 6.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3)
    for ax, (key, header) in zip(axes.flat, SUMMARY_METRICS, strict=True):
        means, stds, xs = [], [], []
        for x, (_, group) in enumerate(groups):
            known = [v for r in group if (v := metric_value(r, key, sweep.converge_on)) is not None]
            if known:
                mean, std = mean_std(known)
                xs.append(x)
                means.append(mean)
                stds.append(std)
        ax.errorbar(xs, means, yerr=stds, fmt="o", capsize=4)
        ax.set_xticks(range(len(labels)), labels, rotation=30 if max(map(len, labels or [""])) > 6 else 0)
        ax.set_title(header)
        ax.set_xlabel(axis)
        ax.grid(alpha=0.3)
    fig.suptitle(f"sweep {sweep.name}: metrics by {axis} (mean ± std)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    return path


def write_reports(sweep: Sweep, rows: Sequence[Mapping[str, Any]], out_dir: str | Path) -> dict[str, Path]:
    """Write ``results.csv``, ``summary.md`` and ``plots/<axis>.png`` under ``out_dir``; returns the paths.

    One plot per swept axis (the seeds are what the error bars run over; a sweep of seeds alone gets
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
