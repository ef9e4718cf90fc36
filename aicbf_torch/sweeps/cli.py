"""``aicbf ablate SWEEP.toml --out DIR [--workers K] [--backend local|ray]``.

:func:`add_ablate_command` adds the sub-command to an ``argparse`` sub-parser set; its
``func`` returns the exit code: 0 all runs finished, 1 some failed, 2 a bad sweep file or
option, ``128 + signal`` when SIGTERM / SIGINT stopped the sweep (finished runs are kept; run
the same command again to resume).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..exceptions import AicbfError
from ..scenarios import parse_value
from .runner import BACKENDS, run_sweep
from .spec import load_sweep


def _parse_sets(items: list[str]) -> dict[str, object]:
    overrides: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise AicbfError(f"--set expects key=value (e.g. --set T=2.0), got {item!r}")
        overrides[key.strip()] = parse_value(value.strip())
    return overrides


def cmd_ablate(args: argparse.Namespace) -> int:
    """Validate the sweep file, run what is not finished yet, write the reports; returns the exit code."""
    try:
        sweep = load_sweep(args.sweep, base_overrides=_parse_sets(args.set or []))
        if args.dry_run:
            print(f"sweep {sweep.name}: {len(sweep.runs)} valid runs of scenario {sweep.scenario} "
                  f"(axes: {', '.join(sweep.axis_names)})")
            for run in sweep.runs:
                print(f"  {run.index:4d} {run.run_id} {run.params}")
            return 0
        outcome = run_sweep(
            sweep,
            args.out,
            workers=args.workers,
            backend=args.backend,
            address=args.address,
            tensorboard=False if args.no_tensorboard else None,
            checkpoints=True if args.checkpoints else None,
            retry_failed=args.retry_failed,
            progress=not args.quiet,
        )
    except AicbfError as exc:
        print(f"aicbf ablate: error: {exc}", file=sys.stderr)
        return 2
    done = len(outcome.rows)
    print(f"sweep {sweep.name}: {done}/{len(sweep.runs)} runs in {outcome.out_dir}/results.jsonl "
          f"(ran {outcome.ran}, skipped {outcome.skipped} finished, {outcome.failed} failed)")
    if outcome.files:
        print(f"wrote {outcome.out_dir}/results.csv, summary.md and plots/")
    if outcome.interrupted is not None:
        print(f"stopped by signal {outcome.interrupted}: {outcome.pending} runs pending; run the same command "
              "again to resume", file=sys.stderr)
        return 128 + outcome.interrupted
    return 1 if outcome.failed else 0


def add_ablate_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``ablate`` to ``subparsers`` (from ``parser.add_subparsers()``); returns its parser."""
    p = subparsers.add_parser(
        "ablate",
        help="run a sweep file (grid or random axes) locally or on Ray; resumable",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("sweep", type=Path, help="the sweep file (TOML), e.g. notebooks/sweeps/activation_width.toml")
    p.add_argument("--out", type=Path, required=True, help="sweep folder: results.jsonl, results.csv, summary.md, "
                   "plots/, tb/, checkpoints/")
    p.add_argument("--workers", type=int, help="parallel runs (default: the CPU count)")
    p.add_argument("--backend", choices=BACKENDS, default="local", help="local processes (default) or Ray tasks")
    p.add_argument("--address", help="Ray cluster address (default: start a local Ray instance)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a [base] setting, e.g. --set T=2.0 (changes the run ids)")
    p.add_argument("--checkpoints", action="store_true", help="save every trained observer bank")
    p.add_argument("--no-tensorboard", action="store_true", help="skip the per-run TensorBoard events")
    p.add_argument("--retry-failed", action="store_true", help="redo the runs recorded as failed")
    p.add_argument("--dry-run", action="store_true", help="validate the sweep file and list its runs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_ablate)
    return p


def main(argv: list[str] | None = None) -> int:
    """``python -m aicbf_torch.sweeps SWEEP.toml --out DIR ...`` (the same as ``aicbf ablate``)."""
    parser = argparse.ArgumentParser(prog="python -m aicbf_torch.sweeps")
    sub = parser.add_subparsers(dest="command")
    ablate = add_ablate_command(sub)
    args = ablate.parse_args(argv)
    return args.func(args)
