"""Ablation sweeps: TOML sweep files, local and Ray backends, resumable results, reports.

>>> from aicbf_torch.sweeps import load_sweep, run_sweep, read_rows
>>> sweep = load_sweep("notebooks/sweeps/activation_width.toml")  # doctest: +SKIP
>>> outcome = run_sweep(sweep, "runs/sweep", workers=2)  # doctest: +SKIP
>>> rows = read_rows("runs/sweep/results.jsonl")  # doctest: +SKIP

The command line is ``aicbf ablate SWEEP.toml --out DIR`` (:func:`add_ablate_command`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .._lazy import lazy_exports

_LAZY: dict[str, str] = {
    "add_ablate_command": ".cli",
    "cmd_ablate": ".cli",
    "plot_axis": ".report",
    "summary_markdown": ".report",
    "write_reports": ".report",
    "VOLATILE_FIELDS": ".results",
    "ResultStore": ".results",
    "comparable_row": ".results",
    "latest_rows": ".results",
    "read_rows": ".results",
    "rows_to_csv": ".results",
    "BACKENDS": "..parallel",
    "RunTask": ".runner",
    "SweepOutcome": ".runner",
    "execute_run": ".runner",
    "run_metrics": ".runner",
    "run_sweep": ".runner",
    "time_to_converge": ".runner",
    "AXIS_KEYS": ".spec",
    "MONTECARLO_KEYS": ".spec",
    "MonteCarloSpec": ".spec",
    "ranking": ".closed_loop",
    "run_closed_loop_sweep": ".closed_loop",
    "RunSpec": ".spec",
    "Sweep": ".spec",
    "config_hash": ".spec",
    "dry_build": ".spec",
    "load_sweep": ".spec",
    "parse_sweep": ".spec",
}
"""Each public name and the submodule it comes from (imported on first use, so that a light submodule
such as the command line's parser builder imports no torch)."""

if TYPE_CHECKING:
    from ..parallel import BACKENDS
    from .cli import add_ablate_command, cmd_ablate
    from .closed_loop import ranking, run_closed_loop_sweep
    from .report import plot_axis, summary_markdown, write_reports
    from .results import VOLATILE_FIELDS, ResultStore, comparable_row, latest_rows, read_rows, rows_to_csv
    from .runner import RunTask, SweepOutcome, execute_run, run_metrics, run_sweep, time_to_converge
    from .spec import (
        AXIS_KEYS,
        MONTECARLO_KEYS,
        MonteCarloSpec,
        RunSpec,
        Sweep,
        config_hash,
        dry_build,
        load_sweep,
        parse_sweep,
    )

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = [
    "AXIS_KEYS",
    "BACKENDS",
    "MONTECARLO_KEYS",
    "MonteCarloSpec",
    "VOLATILE_FIELDS",
    "ResultStore",
    "RunSpec",
    "RunTask",
    "Sweep",
    "SweepOutcome",
    "add_ablate_command",
    "cmd_ablate",
    "comparable_row",
    "config_hash",
    "dry_build",
    "execute_run",
    "latest_rows",
    "load_sweep",
    "parse_sweep",
    "plot_axis",
    "ranking",
    "read_rows",
    "rows_to_csv",
    "run_closed_loop_sweep",
    "run_metrics",
    "run_sweep",
    "summary_markdown",
    "time_to_converge",
    "write_reports",
]
