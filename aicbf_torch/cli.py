"""The ``aicbf`` command line: list, run, compare, montecarlo, train-observer, claims, ablate, bench."""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from .exceptions import AicbfError
from .scenarios import SCENARIOS, get_scenario, parse_value
from .scenarios.config import MODES, ScenarioConfig


def _default_out(scenario: str, mode: str | None = None) -> Path:
    base = Path("runs") / scenario.replace("/", "_")
    return base / mode if mode else base


def _parse_sets(items: list[str]) -> dict[str, object]:
    overrides = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise AicbfError(f"--set expects key=value (e.g. --set law.alpha=2.0), got {item!r}")
        overrides[key.strip()] = parse_value(value.strip())
    return overrides


def _config(args: argparse.Namespace) -> ScenarioConfig:
    overrides = _parse_sets(args.set or [])
    for flag in ("T", "dt", "seed", "mode", "batch"):
        value = getattr(args, flag, None)
        if value is not None:
            overrides[flag] = value
    return get_scenario(args.scenario, **overrides)


def _add_scenario(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario name (see `aicbf list`)")
    p.add_argument("--T", type=float, help="duration [s]")
    p.add_argument("--dt", type=float, help="control step [s]")
    p.add_argument("--seed", type=int, help="seed of the random scenario families' geometry and the batch jitter")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a setting by dotted key, e.g. --set law.alpha=2 --set controller.r_min=0.4")


def _add_common(p: argparse.ArgumentParser, default_out: str) -> None:
    _add_scenario(p)
    p.add_argument("--out", type=Path, help=f"output folder (default {default_out})")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-tensorboard", action="store_true", help="skip the TensorBoard events")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def cmd_list(args: argparse.Namespace) -> int:
    for name in SCENARIOS.names():
        print(f"{name:28s} {SCENARIOS.get(name)().description}")
    print(f"{'random-N[/full-output]':28s} N external UAVs with seeded random starts and goals (--seed S)")
    print(f"{'maneuver-N[/full-output]':28s} the same with seeded time-varying maneuvers (--seed S)")
    return 0


def _print_summary(summary: dict) -> None:
    keys = ("scenario", "mode", "goal_error", "reached_goal", "min_true_distance", "collisions", "min_true_h",
            "min_est_h", "margin_validity", "qp_failures", "cbf_relaxed_steps", "wall_time_s")
    print(json.dumps({k: summary[k] for k in keys}, indent=2))


def cmd_run(args: argparse.Namespace) -> int:
    from .experiment import run_experiment

    cfg = _config(args)
    out = args.out or _default_out(args.scenario, cfg.mode)
    bank = None
    if args.observer_checkpoint is not None:
        from .checkpoints import warm_start_bank

        bank = warm_start_bank(cfg, args.observer_checkpoint)
    result = run_experiment(cfg, out, bank=bank, figures=not args.no_figures, tensorboard=not args.no_tensorboard,
                            progress=not args.quiet)
    _print_summary(result.summary)
    print(f"wrote {out}/summary.json" + ("" if args.no_figures else ", figures") +
          ("" if args.no_tensorboard else f", TensorBoard events in {out}/tb"))
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from .experiment import compare_modes

    cfg = _config(args)
    out = args.out or _default_out(args.scenario, "compare")
    results = compare_modes(cfg, out, figures=not args.no_figures, tensorboard=not args.no_tensorboard,
                            progress=not args.quiet)
    for mode, result in results.items():
        s = result.summary
        print(f"{mode:6s} collisions={s['collisions']} min_true_distance={s['min_true_distance']:.3f} "
              f"goal_error={s['goal_error']:.3f}")
    print(f"wrote {out}/comparison.json" + ("" if args.no_figures else f" and {out}/fig11_comparison.png"))
    return 0


def cmd_train_observer(args: argparse.Namespace) -> int:
    from .checkpoints import train_observer

    cfg = _config(args)
    summary = train_observer(cfg, args.out, progress=not args.quiet)

    print(f"saved the trained observers of {cfg.name} to {args.out} "
          f"(final |z - zhat| per agent: {[round(e, 4) for e in summary['final_est_error']]})")
    return 0


def cmd_claims(args: argparse.Namespace) -> int:
    from .claims import evaluate, markdown_table, run_all, update_document
    from .experiment import write_json

    rows = evaluate(run_all())
    table = markdown_table(rows)
    print(table)
    if args.update is not None:
        update_document(args.update, table)
        print(f"updated the claims table of {args.update}")
    if args.json is not None:
        write_json(args.json, rows)
    return 0


def cmd_montecarlo(args: argparse.Namespace) -> int:
    from .montecarlo import parse_seeds, run_montecarlo, write_reports

    seeds = parse_seeds(args.seeds)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    out = args.out or Path("runs") / "montecarlo" / args.family.replace("/", "_")
    overrides = _parse_sets(args.set or [])
    total = len(seeds) * len(modes)
    done = [0]

    def progress(chunk, rows) -> None:
        done[0] += len(rows)
        if not args.quiet:
            print(f"  {chunk.mode}: seeds {chunk.seeds[0]}..{chunk.seeds[-1]} done "
                  f"({rows[0]['batch_wall_time_s']:.1f} s), {done[0]}/{total}", file=sys.stderr)

    rows = run_montecarlo(args.family, seeds, modes, out, T=args.T, overrides=overrides, workers=args.workers,
                          backend=args.backend, chunk_size=args.chunk, on_chunk=progress)
    command = (f"aicbf montecarlo {args.family} --seeds {args.seeds} --modes {args.modes} --T {args.T:g}"
               + "".join(f" --set {item}" for item in args.set or []))
    doc = write_reports(rows, modes, out, args.family, command)
    if args.update is not None:
        from .claims import update_document
        from .montecarlo import markdown

        start, end = f"<!-- montecarlo:{args.family}:start -->", f"<!-- montecarlo:{args.family}:end -->"
        update_document(args.update, markdown(doc, args.family, command), start=start, end=end)
        print(f"updated the {args.family} table of {args.update}")
    for mode, a in doc["modes"].items():
        lo, hi = a["collision_ci95"]
        t_goal = a["median_time_to_goal"]
        print(f"{mode:8s} scenarios={a['scenarios']} collision_rate={100 * a['collision_rate']:.1f}% "
              f"[{100 * lo:.1f}, {100 * hi:.1f}] goal_rate={100 * a['goal_rate']:.1f}% "
              f"median_time_to_goal={'-' if t_goal is None else f'{t_goal:.3g} s'}")
    print(f"wrote {out}/results.jsonl, montecarlo.json, montecarlo.md, montecarlo.png")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="aicbf", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the scenarios").set_defaults(func=cmd_list)

    run = sub.add_parser("run", help="run a scenario: summary.json, figures, TensorBoard events")
    _add_common(run, "runs/<scenario>/<mode>")
    run.add_argument("--mode", choices=MODES, help="barrier mode: none, cbf, aicbf (Fig. 11), oracle, raicbf, rcbf")
    run.add_argument("--batch", type=int, help="run B copies of the scenario in one batched computation")
    run.add_argument("--observer-checkpoint", type=Path, help="warm-start the observers from this checkpoint")
    run.set_defaults(func=cmd_run)

    compare = sub.add_parser("compare", help="run none, cbf, aicbf, raicbf and oracle; draw the Fig. 11 comparison")
    _add_common(compare, "runs/<scenario>/compare")
    compare.set_defaults(func=cmd_compare)

    claims = sub.add_parser("claims", help="measure the paper's claims on the shipped scenarios (table)")
    claims.add_argument("--update", type=Path, help="rewrite the claims table of this markdown file")
    claims.add_argument("--json", type=Path, help="also write the rows as JSON")
    claims.set_defaults(func=cmd_claims)

    mc = sub.add_parser("montecarlo", help="seeded scenarios of a family in every mode, against the oracle")
    mc.add_argument("family", help="random, random-N, maneuver, maneuver-N (each also /full-output)")
    mc.add_argument("--seeds", default="0:100",
                    help="A:B (A to B-1), A-B (A to B inclusive) or a comma list (default 0:100)")
    mc.add_argument("--modes", default=",".join(MODES), help=f"comma list (default {','.join(MODES)})")
    mc.add_argument("--T", type=float, default=15.0, help="duration of every run [s] (default 15)")
    mc.add_argument("--out", type=Path, help="output folder (default runs/montecarlo/<family>)")
    mc.add_argument("--set", action="append", metavar="KEY=VALUE", help="a setting for every scenario")
    mc.add_argument("--workers", type=int, default=1, help="processes (local) or Ray tasks (default 1)")
    mc.add_argument("--backend", choices=("local", "ray"), default="local")
    mc.add_argument("--chunk", type=int, help="scenarios per batched run (default: seeds / workers, at most 250)")
    mc.add_argument("--quiet", action="store_true", help="no progress lines")
    mc.add_argument("--update", type=Path, help="rewrite this family's table between its markers in a markdown "
                    "file (<!-- montecarlo:FAMILY:start --> ... end -->)")
    mc.set_defaults(func=cmd_montecarlo)

    from .bench import add_bench_command
    from .sweeps import add_ablate_command

    add_ablate_command(sub)
    add_bench_command(sub)

    train = sub.add_parser("train-observer", help="run a scenario and save its trained observers")
    _add_scenario(train)
    train.add_argument("--out", type=Path, required=True, help="checkpoint file (.safetensors)")
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.set_defaults(func=cmd_train_observer)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except AicbfError as exc:
        print(f"aicbf: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    warnings.simplefilter("default")
    sys.exit(main())
