"""``aicbf ablate SWEEP.toml --out DIR [--workers K] [--backend local|ray] [--overwrite]``.

:func:`add_ablate_command` adds the sub-command to an ``argparse`` sub-parser set; its
``func`` returns the exit code: 0 all runs finished, 1 some failed, 2 a bad sweep file or
option (one ``aicbf: error:`` line), ``128 + signal`` when SIGTERM / SIGINT stopped the sweep
(finished runs are kept; run the same command again to resume). ``--out`` may be new, empty or
hold the same sweep (resumed); a folder of another sweep or of something else is refused unless
``--overwrite``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from ..data import resolve
from ..exceptions import AicbfError, ConfigError, SweepError
from ..outputs import Owner, output_path, prepare_output_dir
from ..parallel import BACKENDS
from .results import RESULTS_NAME, folder_rows

if TYPE_CHECKING:
    from .spec import Sweep

SWEEP_FILES = frozenset({RESULTS_NAME, "results.csv", "summary.md", "plots", "tb", "checkpoints", "sweep.json",
                         "ranking.md", "ranking.json", "ranking.png"})
"""The outputs of a sweep folder (besides hidden lock and temporary files)."""


def _parse_sets(items: list[str]) -> dict[str, object]:
    from ..scenarios import parse_value

    overrides: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set expects key=value (e.g. --set T=2.0), got {item!r}")
        overrides[key.strip()] = parse_value(value.strip())
    return overrides


def check_unlocked(folder: Path) -> None:
    """Raise :class:`SweepError` when another process holds the result-store lock of ``folder``."""
    lock = folder / ".results.lock"
    if not lock.is_file():
        return
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        return
    try:
        fd = os.open(lock, os.O_RDWR)
    except OSError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
    except OSError as exc:
        raise SweepError(f"another process is writing to {folder}; wait for it to finish or use another --out") from exc
    finally:
        os.close(fd)


def sweep_owner(sweep: Sweep) -> Owner:
    """The :data:`~aicbf_torch.outputs.Owner` of a sweep folder: the same sweep (name and scenario in its
    ``sweep.json``, or only its rows) is resumed; another sweep or other files are refused."""

    def owner(folder: Path) -> str | None:
        described = None
        try:
            described = json.loads((folder / "sweep.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            pass
        if isinstance(described, dict):
            mine = None if sweep.montecarlo is None else dataclasses.asdict(sweep.montecarlo)
            if (described.get("name") == sweep.name and described.get("scenario") == sweep.scenario
                    and described.get("montecarlo") == mine):
                return None
            kind = "closed-loop ablation" if described.get("montecarlo") else "sweep"
            return (f"the {kind} {described.get('name')!r} of scenario {described.get('scenario')!r} with other "
                    "settings (sweep.json)")
        foreign, rows = folder_rows(folder, SWEEP_FILES, "a sweep's")
        if foreign:
            return foreign
        other = [r for r in rows if r.get("sweep") != sweep.name or "family" in r]
        if not other:
            return None
        if "family" in other[0]:
            return f"Monte Carlo rows of family {other[0]['family']!r} in {RESULTS_NAME}"
        return f"rows of the sweep {other[0].get('sweep')!r} in {RESULTS_NAME}"

    return owner


def _dry_run(sweep: Sweep) -> int:
    from .spec import check_runs

    problems = check_runs(sweep)
    if problems:
        raise SweepError(f"sweep file {sweep.source}: {len(problems)} of {len(sweep.runs)} runs cannot be built: "
                         + "; ".join(problems))
    mc = sweep.montecarlo
    if mc is not None:
        print(f"sweep {sweep.name}: {len(sweep.runs)} valid configurations, each a Monte Carlo of {len(mc.seeds)} "
              f"scenarios of {mc.family} in {', '.join(mc.modes)} (T = {mc.T:g} s)")
        for run in sweep.runs:
            print(f"  {run.index:4d} {({k: v for k, v in run.params.items() if k != 'seed'})}")
        return 0
    print(f"sweep {sweep.name}: {len(sweep.runs)} valid runs of scenario {sweep.scenario} "
          f"(axes: {', '.join(sweep.axis_names)})")
    for run in sweep.runs:
        print(f"  {run.index:4d} {run.run_id} {run.params}")
    return 0


def cmd_ablate(args: argparse.Namespace) -> int:
    """Validate the sweep file, run what is not finished yet, write the reports; returns the exit code."""
    from ..cli import report_error
    from .runner import run_sweep
    from .spec import load_sweep

    try:
        out = output_path(args.out)
        montecarlo = {"family": getattr(args, "family", None), "seeds": getattr(args, "seeds", None),
                      "modes": getattr(args, "modes", None)}
        sweep = load_sweep(resolve("sweeps", args.sweep), base_overrides=_parse_sets(args.set or []),
                           report_all=args.dry_run, montecarlo=montecarlo)
        if args.dry_run:
            return _dry_run(sweep)
        if args.workers is not None and args.workers < 1:
            raise SweepError(f"--workers must be a positive integer, got {args.workers}")
        if sweep.montecarlo is not None:
            _refuse_plain_sweep_flags(args)
        check_unlocked(out)
        out = prepare_output_dir(out, overwrite=getattr(args, "overwrite", False), owner=sweep_owner(sweep))
        if sweep.montecarlo is not None:
            return _closed_loop(sweep, out, args)
        outcome = run_sweep(
            sweep,
            out,
            workers=args.workers,
            backend=args.backend,
            address=args.address,
            tensorboard=False if args.no_tensorboard else None,
            checkpoints=True if args.checkpoints else None,
            retry_failed=args.retry_failed,
            progress=not args.quiet,
        )
    except AicbfError as exc:
        return report_error(exc)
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


def _refuse_plain_sweep_flags(args: argparse.Namespace) -> None:
    """Refuse the flags a closed-loop ablation has no use for, before any folder is made."""
    ignored = [flag for flag, given in (("--address", args.address), ("--checkpoints", args.checkpoints),
                                         ("--no-tensorboard", args.no_tensorboard),
                                         ("--retry-failed", args.retry_failed)) if given]
    if ignored:
        raise SweepError(f"{', '.join(ignored)} apply to a plain sweep, not to a closed-loop ablation (which writes no "
                         "events or checkpoints, reruns nothing finished and runs Ray on a local instance); drop them")


def _closed_loop(sweep: Sweep, out: Path, args: argparse.Namespace) -> int:
    """Run a closed-loop ablation (a sweep with ``[montecarlo]``) and print where its ranking is."""
    from ..exceptions import Interrupted
    from .closed_loop import run_closed_loop_sweep

    mc = sweep.montecarlo
    workers = args.workers or os.cpu_count() or 1
    try:
        doc = run_closed_loop_sweep(sweep, out, workers=workers, backend=args.backend, progress=not args.quiet)
    except Interrupted as stop:
        print(f"stopped by signal {stop.signum}; the finished rows are kept and ranked in {out}/ranking.md: run "
              "the same command again to resume", file=sys.stderr)
        return stop.code
    best = doc["entries"][0] if doc["entries"] else None
    print(f"sweep {sweep.name}: {len(sweep.runs)} configurations x {len(mc.modes)} modes on {mc.family}, "
          f"{len(mc.seeds)} seeds each, rows in {out}/{RESULTS_NAME}")
    if best is not None:
        print(f"best: {best['configuration']} [{best['mode']}]: collisions {100 * best['collision_rate']:.1f} %, "
              f"goals {100 * best['goal_rate']:.1f} %")
    print(f"wrote {out}/ranking.md, ranking.json and ranking.png")
    return 0


ABLATE_DESCRIPTION = """\
Run every configuration of a sweep file (a TOML file of [sweep], [base] and [axes] tables, see
docs/sweeps.md) on local processes or Ray tasks, and write one row per run to DIR/results.jsonl,
then results.csv, summary.md and plots/ (TensorBoard events under DIR/tb, with --checkpoints the
trained observers under DIR/checkpoints).

Every configuration is built before anything runs, so a bad key or value is refused up front
(--dry-run only checks the file and lists its runs). `aicbf config SCENARIO` prints every
setting the [base] and [axes] tables can set.

Resuming: --out may be new, empty or hold the same sweep, whose finished runs are skipped
(--retry-failed redoes the failed ones); another sweep's folder is refused unless --overwrite.
A stopped sweep keeps its finished runs: run the same command again to go on.

Exit codes: 0 every run finished, 1 some runs failed, 2 a bad sweep file or option,
128 + the signal when SIGTERM or SIGINT stopped the sweep.
"""
"""What ``aicbf ablate --help`` prints above the options."""


def add_ablate_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``ablate`` to ``subparsers`` (from ``parser.add_subparsers()``); returns its parser."""
    p = subparsers.add_parser(
        "ablate",
        help="run a sweep file (grid or random axes) locally or on Ray; resumable",
        description=ABLATE_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("sweep", type=Path, help="the sweep file (TOML), e.g. notebooks/sweeps/activation_width.toml; "
                   "from any folder a shipped sweep by name, e.g. quick or activation_width")
    p.add_argument("--out", required=True, help="sweep folder: results.jsonl, results.csv, summary.md, plots/, "
                   "tb/, checkpoints/; a folder of the same sweep resumes, another is refused unless --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace the contents of a non-empty --out folder")
    p.add_argument("--workers", type=int, help="parallel runs (default: the CPU count)")
    p.add_argument("--backend", choices=BACKENDS, default="local", help="local processes (default) or Ray tasks")
    p.add_argument("--address", help="Ray cluster address (default: start a local Ray instance)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a [base] setting by dotted key, e.g. --set T=2.0 (changes the run ids); "
                   "`aicbf config SCENARIO` lists every key with its value and doc")
    p.add_argument("--family", help="run every configuration as a Monte Carlo of this seeded family (a closed-loop "
                   "ablation; sets montecarlo.family), e.g. random")
    p.add_argument("--seeds", help='the closed-loop ablation\'s seeds, "A:B" (sets montecarlo.seeds), e.g. 0:200')
    p.add_argument("--modes", help="the closed-loop ablation's modes, comma-separated (sets montecarlo.modes), "
                   "e.g. raicbf,aicbf")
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
