"""The ``aicbf`` command line: list, config, run, compare, montecarlo, train-observer, checkpoint, claims, ablate,
bench."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from .exceptions import AicbfError, ConfigError
from .modes import MODES, ROBUST_MODES
from .outputs import Owner, check_output_file, output_path, prepare_output_dir

if TYPE_CHECKING:
    from collections.abc import Iterator

    from .scenarios.config import ScenarioConfig


ERROR_CHARS = 2000
"""The longest error line the command line prints (a value echoed in a message is cut, not a megabyte long)."""


def report_error(problem: BaseException | str) -> int:
    """Print ``aicbf: error: <problem>`` as one line on stderr (argparse's style) and return the exit code 2."""
    text = " ".join(str(problem).split())
    if len(text) > ERROR_CHARS:
        text = f"{text[:ERROR_CHARS]}... ({len(text) - ERROR_CHARS} more characters cut)"
    print(f"aicbf: error: {text}", file=sys.stderr)
    return 2


def _os_problem(exc: OSError) -> str:
    where = f" ({exc.filename})" if exc.filename else ""
    return f"{exc.strerror or exc}{where}; check the path, its permissions and the free space"


def _default_out(scenario: str, mode: str | None = None) -> Path:
    base = Path("runs") / scenario.replace("/", "_")
    return base / mode if mode else base


def _parse_sets(items: list[str]) -> dict[str, object]:
    from .scenarios import parse_value

    overrides = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects key=value (e.g. --set law.alpha=2.0), got {item!r}")
        overrides[key.strip()] = parse_value(value.strip())
    return overrides


def _settings_file(path: str) -> dict[str, object]:
    """The ``[base]`` table of a settings file (the TOML ``aicbf config`` prints, or a sweep file's)."""
    import tomllib

    try:
        doc = tomllib.loads(Path(path).read_bytes().decode("utf-8"))
    except OSError as exc:
        raise ConfigError(f"--config {path}: {exc.strerror or exc}; check the path") from exc
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"--config {path} is not a TOML file ({exc}); write it as `aicbf config SCENARIO` prints "
                          "it") from exc
    base = doc.get("base")
    if not isinstance(base, dict):
        raise ConfigError(f"--config {path} has no [base] table of settings; start from `aicbf config SCENARIO > "
                          f"{Path(path).name}`")
    return dict(base)


def _config(args: argparse.Namespace) -> ScenarioConfig:
    from .scenarios import get_scenario

    settings: dict[str, object] = {}
    if getattr(args, "config", None) is not None:
        settings = _settings_file(args.config)
        named = settings.get("name")
        if (args.scenario is not None and named is not None and named != args.scenario
                and get_scenario(args.scenario).name != named):
            raise ConfigError(f"--config {args.config} holds the settings of scenario {named!r}, not "
                              f"{args.scenario!r}; drop the scenario argument or edit the file's name")
        args.scenario = args.scenario or named
    if args.scenario is None:
        raise ConfigError("name a scenario (see `aicbf list`) or give --config FILE.toml with its name in [base]")
    overrides = {**settings, **_parse_sets(args.set or [])}
    for flag in ("T", "dt", "seed", "mode", "batch", "record_every", "compile", "compile_backend", "device"):
        value = getattr(args, flag, None)
        if value is not None:
            overrides[flag] = value
    if getattr(args, "compile_backend", None) is not None and getattr(args, "compile", None) is None:
        overrides["compile"] = True
    return get_scenario(args.scenario, **overrides)


def _add_scenario(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="scenario name (see `aicbf list`); optional with --config")
    p.add_argument("--config", metavar="FILE.toml", help="the settings of a file's [base] table, e.g. one `aicbf "
                   "config SCENARIO` printed and you edited (its name picks the scenario); --set and the flags "
                   "below apply on top")
    p.add_argument("--T", type=float, help="duration [s]")
    p.add_argument("--dt", type=float, help="control step [s]")
    p.add_argument("--seed", type=int, help="seed of the random scenario families' geometry and the batch jitter")
    p.add_argument("--record-every", type=int, metavar="K", help="record every K-th step (less memory for long runs)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                   help="run the step's torch parts through torch.compile (the scenario's setting by default, off "
                        "in the shipped ones): the same trajectories to round-off, faster per step, a one-off "
                        "compile of seconds per structure and process, cached on disk for later processes")
    p.add_argument("--compile-backend", choices=("inductor", "aoti"), default=None,
                   help="what --compile uses (implies it): inductor (torch.compile, the default) or aoti (the step's "
                        "halves exported as pure functions with torch.export and built by AOTInductor, cached on "
                        "disk in $AICBF_CACHE_DIR or ~/.cache/aicbf-torch: a build of about a minute once per "
                        "structure, seconds in later runs)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)


def _add_common(p: argparse.ArgumentParser, default_out: str) -> None:
    _add_scenario(p)
    p.add_argument("--out", help=f"output folder (default {default_out}); it must be empty or new unless --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace the contents of a non-empty output folder")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-tensorboard", action="store_true", help="skip the TensorBoard events")
    p.add_argument("--tb-flush-every", type=int, metavar="K", help="write and flush the TensorBoard events every K "
                   "control steps while the run goes on (default 100: 1 s of simulated time at dt = 0.01)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or stage lines")
    _add_device(p)


def _add_device(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", metavar="DEVICE",
                   help="torch device of the run: cpu (the default), cuda, cuda:I or mps (the same as --set device=...)"
                   "; a device this machine lacks is refused before the run")


def cmd_list(args: argparse.Namespace) -> int:
    from .scenarios import FAMILIES, SCENARIOS

    patterns = {name: FAMILIES.get(name).pattern() for name in FAMILIES}
    width = max(len(name) for name in [*SCENARIOS.names(), *patterns.values()])
    for name in SCENARIOS.names():
        print(f"{name:{width}s} {SCENARIOS.get(name)().description}")
    for name in FAMILIES.in_order():
        print(f"{patterns[name]:{width}s} {FAMILIES.get(name).description}")
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    from .scenarios.describe import config_toml

    print(config_toml(_config(args)), end="")
    return 0


def _print_compile(cfg: ScenarioConfig) -> None:
    if not cfg.compile:
        return
    if cfg.compile_backend == "aoti":
        from .exporting import export_records

        for record in export_records():
            if record.failed:
                print(f"exporting {record.name} failed, it ran eagerly: {record.failed}")
            elif record.paths:
                how = f"built in {record.build_s:.1f} s" if record.built else "read from the cache"
                print(f"exported {record.name} in {record.export_s:.1f} s, AOTInductor package {how}: "
                      + ", ".join(str(p) for p in record.paths))
        return
    from .compiling import compile_failures, compile_seconds

    spent = compile_seconds()
    print(f"compiled the step in {sum(spent.values()):.1f} s ("
          + ", ".join(f"{name} {sec:.1f} s" for name, sec in spent.items()) + "); a second run of this structure "
          "in the process compiles nothing")
    for name, why in compile_failures().items():
        print(f"torch.compile failed on {name}, which ran eagerly: {why}")


def _names(summary: dict) -> list[str]:
    """The external agents a scenario collided with, as UAV-k (``collisions`` holds their 0-based indices)."""
    names = summary.get("collided_with")
    return list(names) if names is not None else [f"UAV-{i + 1}" for i in summary.get("collisions", [])]


def _print_summary(summary: dict) -> None:
    keys = ("scenario", "mode", "goal_error", "reached_goal", "min_true_distance", "collided_with", "min_true_h",
            "min_est_h", "margin_validity", "qp_failures", "cbf_relaxed_steps", "wall_time_s")
    shown = {k: summary[k] for k in keys if k in summary}
    shown["collided_with"] = _names(summary)
    print(json.dumps(shown, indent=2))
    for line in health_lines(summary):
        print(line)


def health_lines(summary: dict) -> list[str]:
    """One line per way a run went wrong that its numbers alone do not say: observers that lost stability, inputs
    no vehicle has, failed QPs (each with the summary field that counts it and a setting that helps)."""
    lines = []
    unstable = summary.get("unstable_observers") or []
    if unstable:
        worst = max(summary.get("observer_max_real_eig") or [0.0])
        lines.append(f"unstable observer(s) {', '.join(unstable)}: the linearisation A_c + dN/dzhat reached a real "
                     f"eigenvalue of {worst:.3g} /s, so their estimates can run away (unstable_observers, "
                     "observer_max_real_eig); a smaller law.alpha or bounded weights (law.sigma, law.w_max) hold them")
    wild = summary.get("implausible_input_steps") or 0
    if wild:
        held = summary.get("implausible_fallback_steps") or 0
        lines.append(f"the QP asked for inputs beyond controller.u_plausible in {wild} step(s) "
                     f"(implausible_input_steps)" + (f"; held by the brake for {held} step(s)" if held else "")
                     + ": the rows read estimates no vehicle could follow")
    failed = summary.get("qp_failures") or 0
    if failed:
        lines.append(f"the QP failed in {failed} step(s) and the fallback input was applied (qp_failures)")
    return lines


def batch_table(summaries: list[dict]) -> str:
    """One row per scenario of a batch (``batch_index``, seed, goal error, collisions as UAV-k, ...)."""
    header = ("scenario", "seed", "goal error [m]", "reached", "min distance [m]", "collided with", "min true h",
              "QP failures", "relaxed steps")
    rows = [(str(s.get("batch_index", b)), str(s.get("seed")), f"{s['goal_error']:.3f}",
             "yes" if s["reached_goal"] else "no", f"{s['min_true_distance']:.3f}", ", ".join(_names(s)) or "none",
             f"{s['min_true_h']:.3f}", str(s["qp_failures"]), str(s["cbf_relaxed_steps"]))
            for b, s in enumerate(summaries)]
    widths = [max(len(h), *(len(r[j]) for r in rows)) for j, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    collided = sum(1 for s in summaries if _names(s))
    reached = sum(1 for s in summaries if s["reached_goal"])
    lines.append(f"{len(summaries)} scenarios: {collided} with a collision, {reached} reached the goal")
    unstable = sum(1 for s in summaries if s.get("unstable_observers"))
    wild = sum(1 for s in summaries if s.get("implausible_input_steps"))
    if unstable or wild:
        lines.append(f"{unstable} with an unstable observer (unstable_observers), {wild} with inputs beyond "
                     "controller.u_plausible (implausible_input_steps)")
    return "\n".join(lines)


def _stage_printer(args: argparse.Namespace):
    """Stage lines (simulate, figures, events with their times) on stderr, none with --quiet."""
    if args.quiet:
        return None
    return lambda line: print(line, file=sys.stderr, flush=True)


def _check_flush(args: argparse.Namespace) -> None:
    every = args.tb_flush_every
    if every is not None and every < 1:
        raise ConfigError(f"--tb-flush-every must be a positive number of control steps, got {every}; e.g. 100")


@contextlib.contextmanager
def _run_folder(args: argparse.Namespace, cfg: ScenarioConfig, kind: str, key_parts: dict,
                outputs: list[bool], *, copies: int = 1, what: str = "the run") -> Iterator[Path]:
    """The folder of an ``aicbf run`` or ``aicbf compare`` (``kind``): the folder prepared under the run's key
    (``key_parts`` and the ``outputs`` flags; refused when it holds another run, see
    :func:`aicbf_torch.incomplete.prepare_run_dir`), its free space checked against ``copies`` runs' outputs
    (``what`` names them in the message), and the folder marked incomplete until the body ends."""
    from .incomplete import prepare_run_dir, run_key, run_until_done
    from .resources import check_free_space, estimate_output_bytes

    key = run_key(kind, {"config": cfg.to_dict(), **key_parts, "outputs": outputs})
    default = _default_out(args.scenario, cfg.mode if kind == "run" else kind)
    out = prepare_run_dir(default if args.out is None else args.out, key, overwrite=args.overwrite)
    need = copies * estimate_output_bytes(cfg, figures=not args.no_figures, tensorboard=not args.no_tensorboard)
    check_free_space(out, need, what=what)
    with run_until_done(out, key, f"aicbf {kind} {args.scenario}"):
        yield out


SWARM_SUMMARY_KEYS = ("scenario", "mode", "n_agents", "pair_collisions", "collision_names", "min_pair_distance",
                      "reached_goal", "agents_at_goal", "time_to_goal", "deadlock", "deadlocked_agents", "qp_failures",
                      "cbf_relaxed_steps", "wall_time_s")
"""The summary keys ``aicbf run`` prints for a swarm."""


def cmd_run(args: argparse.Namespace) -> int:
    from .experiment import is_swarm, run_experiment
    from .resources import check_resources

    _check_flush(args)
    cfg = _config(args)
    swarm = is_swarm(cfg)
    if args.animate and not swarm:
        raise ConfigError("--animate draws swarm runs (swarm-circle-M, swarm-crossing-M, swarm-random-M); "
                          "drop it for a single-agent scenario")
    if (not swarm and cfg.mode in ROBUST_MODES and not cfg.sensor.perfect
            and not any(item.split("=", 1)[0].strip() == "robust.compare_estimators" for item in args.set or [])):
        cfg = cfg.with_overrides({"robust.compare_estimators": True})  # fig_sensor shows every estimator
    check_resources(cfg)  # sizes that cannot run are refused before any bank or folder is built
    bank = None
    if args.observer_checkpoint is not None:
        from .training import warm_start_bank

        bank = warm_start_bank(cfg, args.observer_checkpoint)  # a damaged checkpoint is refused before any folder
    key = {"checkpoint": args.observer_checkpoint} if not swarm or bank is not None else {}
    outputs = [args.no_figures, args.no_tensorboard] + ([args.animate] if swarm else [])
    with _run_folder(args, cfg, "run", key, outputs) as out:
        result = run_experiment(cfg, out, bank=bank, figures=not args.no_figures,
                                tensorboard=not args.no_tensorboard, animate=args.animate, progress=not args.quiet,
                                flush_every=args.tb_flush_every, report=_stage_printer(args))
    summaries = getattr(result, "summaries", None) or [result.summary]
    if swarm:
        print(json.dumps({k: result.summary[k] for k in SWARM_SUMMARY_KEYS}, indent=2))
        if len(summaries) > 1:
            print(f"scenario 0 of {len(summaries)}; summary.json holds every one under 'batch'")
    elif len(summaries) > 1:
        print(batch_table(summaries))
    else:
        _print_summary(result.summary)
    _print_compile(cfg)
    if bank is not None and bank.loaded_from:
        source = bank.loaded_from
        print(f"observers warm-started from {source['path']} (trained on {source['trained_on'] or 'an unnamed run'}; "
              "summary.json: observer_checkpoint)")
    if swarm:
        wrote = ["summary.json"] + ([] if args.no_figures else ["swarm_snapshots.png"]) + (
            ["swarm.gif"] if args.animate else [])
        print(f"wrote {out}/" + f", {out}/".join(wrote) + ("" if args.no_tensorboard else
                                                            f", TensorBoard events in {out}/tb"))
    else:
        print(f"wrote {out}/summary.json" + ("" if args.no_figures else ", figures") +
              ("" if args.no_tensorboard else f", TensorBoard events in {out}/tb"))
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from .experiment import COMPARE_MODES, compare_modes, is_swarm
    from .resources import check_resources

    _check_flush(args)
    cfg = _config(args)
    swarm = is_swarm(cfg)
    check_resources(cfg)
    with _run_folder(args, cfg, "compare", {}, [args.no_figures, args.no_tensorboard], copies=len(COMPARE_MODES),
                     what="the comparison") as out:
        results = compare_modes(cfg, out, figures=not args.no_figures, tensorboard=not args.no_tensorboard,
                                progress=not args.quiet, flush_every=args.tb_flush_every,
                                report=_stage_printer(args))
    _print_compile(cfg)
    for mode, result in results.items():
        s = result.summary
        if swarm:
            distance = s["min_pair_distance"]
            print(f"{mode:6s} colliding_pairs={s['pair_collisions']} min_pair_distance="
                  f"{'-' if distance is None else f'{distance:.3f}'} agents_at_goal={s['agents_at_goal']}/"
                  f"{s['n_agents']}")
        else:
            print(f"{mode:6s} collided with: {', '.join(_names(s)) or 'none'}; min_true_distance="
                  f"{s['min_true_distance']:.3f} m, goal_error={s['goal_error']:.3f} m")
    if swarm:
        print(f"wrote {out}/comparison.json and one folder per mode")
    else:
        print(f"wrote {out}/comparison.json" + ("" if args.no_figures else f" and {out}/fig11_comparison.png"))
    return 0


def cmd_train_observer(args: argparse.Namespace) -> int:
    from .resources import check_resources
    from .training import train_observer

    cfg = _config(args)
    check_resources(cfg)
    out = check_output_file(args.out, "--out")
    summary = train_observer(cfg, out, progress=not args.quiet)

    if "final_est_error" in summary:
        errors = ", ".join(f"UAV-{i + 1} {e:.4f}" for i, e in enumerate(summary["final_est_error"]))
        print(f"saved the trained observers of {cfg.name} to {args.out} (final |z - zhat|: {errors})")
    else:  # a swarm: every agent's observers of the others
        print(f"saved every agent's trained observers of the swarm {cfg.name} to {args.out} (mean position error "
              f"|p - phat| over the run {summary['est_error_mean']:.4f} m)")
    return 0


def cmd_claims(args: argparse.Namespace) -> int:
    from .claims import check_document, evaluate, markdown_table, run_all, update_document
    from .experiment import write_json

    if args.update is not None:
        check_document(args.update)
    if args.json is not None:
        check_output_file(args.json, "--json")
    rows = evaluate(run_all(progress=not args.quiet))
    table = markdown_table(rows)
    print(table)
    if args.update is not None:
        update_document(args.update, table)
        print(f"updated the claims table of {args.update}")
    if args.json is not None:
        write_json(args.json, rows)
    return 0


def cmd_montecarlo(args: argparse.Namespace) -> int:
    from .montecarlo import default_T, parse_seeds
    from .montecarlo.runner import coerce_overrides

    seeds = parse_seeds(args.seeds)
    modes = list(dict.fromkeys(m.strip() for m in args.modes.split(",") if m.strip()))  # each mode once
    overrides = coerce_overrides(args.family, _parse_sets(args.set or []))  # law.alpha=2 and =2.0 are one run
    if args.device is not None:
        overrides["device"] = args.device
    if args.T is None:
        args.T = default_T(args.family)
    levels = None
    if args.sensors:
        from .sensing.levels import sensor_level

        levels = {name.strip(): sensor_level(name.strip()) for name in args.sensors.split(",") if name.strip()}
        clash = sorted({k for level in levels.values() for k in level if k in overrides})
        if clash:
            raise ConfigError(f"--sensors sets {clash[0]!r} itself; drop --set {clash[0]}=... or the named sensors")
    for level in (levels or {"": {}}).values():
        _montecarlo_preflight(args, seeds, modes, {**overrides, **level})
    default = Path("runs") / "montecarlo" / args.family.replace("/", "_")
    out = output_path(default if args.out is None else args.out)
    if levels is None:
        doc, command = _montecarlo_run(args, seeds, modes, overrides, out)
        if args.update is not None:
            from .claims import update_document
            from .montecarlo import markdown

            start, end = _montecarlo_markers(args.family)
            update_document(args.update, markdown(doc, args.family, command), start=start, end=end)
            print(f"updated the {args.family} table of {args.update}")
        print(f"wrote {out}/results.jsonl, montecarlo.json, montecarlo.md, montecarlo.png")
        return 0
    from .atomic import atomic_write_bytes
    from .jsonsafe import dumps
    from .montecarlo.report import sensors_markdown

    out.mkdir(parents=True, exist_ok=True)
    docs = {}
    for name, level in levels.items():
        print(f"sensor {name}:", file=sys.stderr)
        docs[name], _ = _montecarlo_run(args, seeds, modes, {**overrides, **level}, out / f"sensor-{name}")
    command = (f"aicbf montecarlo {args.family} --seeds {args.seeds} --modes {args.modes} --T {args.T:g} "
               f"--sensors {','.join(levels)}" + "".join(f" --set {item}" for item in args.set or []))
    settings = {name: {**level, **{k: v for k, v in overrides.items() if k.startswith("sensor.")}}
                for name, level in levels.items()}
    table = sensors_markdown(docs, settings, args.family, command)
    atomic_write_bytes(out / "sensors.md", table.encode())
    atomic_write_bytes(out / "sensors.json", (dumps({"family": args.family, "command": command, "sensors": levels,
                                                     "tables": docs}, indent=2) + "\n").encode())
    if args.update is not None:
        from .claims import update_document

        start, end = _sensor_markers(args.family)
        update_document(args.update, table, start=start, end=end)
        print(f"updated the {args.family} sensor table of {args.update}")
    print(f"wrote {out}/sensors.md, sensors.json and a Monte Carlo folder per sensor")
    return 0


def _montecarlo_run(args: argparse.Namespace, seeds: list[int], modes: list[str], overrides: dict[str, object],
                    out: Path) -> tuple[dict, str]:
    """One Monte Carlo of ``args.family`` with ``overrides`` into ``out``: ``(montecarlo.json's document, command)``."""
    from .montecarlo import run_montecarlo, write_reports

    _check_unlocked(out)
    out = prepare_output_dir(out, overwrite=args.overwrite, owner=_montecarlo_owner(args.family, args.T, overrides))
    total = len(seeds) * len(modes)
    done = [0]

    def progress(chunk, rows) -> None:
        done[0] += len(rows)
        if not args.quiet:
            print(f"  {chunk.mode}: seeds {chunk.seeds[0]}..{chunk.seeds[-1]} done "
                  f"({rows[0]['batch_wall_time_s']:.1f} s), {done[0]}/{total}", file=sys.stderr)

    rows = run_montecarlo(args.family, seeds, modes, out, T=args.T, overrides=overrides, workers=args.workers,
                          backend=args.backend, chunk_size=args.chunk, on_chunk=progress)
    sets = [f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in overrides.items() if k != "device"]
    command = (f"aicbf montecarlo {args.family} --seeds {args.seeds} --modes {args.modes} --T {args.T:g}"
               + "".join(f" --set {item}" for item in sets)
               + ("" if args.device is None else f" --device {args.device}"))
    doc = write_reports(rows, modes, out, args.family, command)
    for mode, a in doc["modes"].items():
        lo, hi = a["collision_ci95"]
        t_goal = a["median_time_to_goal"]
        print(f"{mode:8s} scenarios={a['scenarios']} collision_rate={100 * a['collision_rate']:.1f}% "
              f"[{100 * lo:.1f}, {100 * hi:.1f}] goal_rate={100 * a['goal_rate']:.1f}% "
              f"median_time_to_goal={'-' if t_goal is None else f'{t_goal:.3g} s'}")
    return doc, command


def _sensor_markers(family: str) -> tuple[str, str]:
    return f"<!-- sensors:{family}:start -->", f"<!-- sensors:{family}:end -->"


def _montecarlo_markers(family: str) -> tuple[str, str]:
    return f"<!-- montecarlo:{family}:start -->", f"<!-- montecarlo:{family}:end -->"


MONTECARLO_FILES = frozenset({"results.jsonl", "montecarlo.json", "montecarlo.md", "montecarlo.png"})
"""The outputs a Monte Carlo folder holds (besides hidden lock and temporary files)."""


def _montecarlo_preflight(args: argparse.Namespace, seeds: list[int], modes: list[str],
                          overrides: dict[str, object]) -> None:
    """Refuse bad settings, a device or a batch that cannot run, and a --update file without markers, up front."""
    from .montecarlo.runner import MONTECARLO_DEFAULTS, RESERVED
    from .resources import check_resources
    from .scenarios import get_scenario
    from .scenarios.families import require_family

    require_family(args.family)
    reserved = sorted(set(overrides) & set(RESERVED))
    if reserved:
        raise ConfigError(f"setting(s) {reserved} are set by the Monte Carlo itself; use --seeds, --modes and --T")
    from .modes import split_mode

    if not modes:
        raise ConfigError(f"--modes {args.modes!r} names no mode; valid modes: {', '.join(MODES)}")
    if args.backend == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise ConfigError("--backend ray needs Ray, which is not installed: pip install 'aicbf-torch[ray]' (or run "
                              "with --backend local)")
    for m in modes:
        split_mode(m)
    if args.workers is None or isinstance(args.workers, bool) or args.workers < 1:
        raise ConfigError(f"--workers must be a positive integer, got {args.workers!r}")
    if args.chunk is not None and args.chunk < 1:
        raise ConfigError(f"--chunk must be a positive integer, got {args.chunk!r}")
    settings = {**MONTECARLO_DEFAULTS, **overrides}
    cfg = get_scenario(args.family, seed=seeds[0], mode=split_mode(modes[0])[0], T=args.T, record_every=5, **settings)
    size = args.chunk or max(1, min(250, -(-len(seeds) // args.workers)))
    parallel = min(args.workers, len(modes) * -(-len(seeds) // size))
    check_resources(cfg.replace(batch=min(size, len(seeds)) * parallel), what="the Monte Carlo's concurrent batches",
                    fix="run fewer seeds per batch (--chunk N) or fewer --workers, or a shorter --T")
    if args.update is not None:
        from .claims import check_document

        markers = _sensor_markers(args.family) if getattr(args, "sensors", None) else _montecarlo_markers(args.family)
        check_document(args.update, *markers)


def _montecarlo_owner(family: str, T: float, overrides: dict[str, object]) -> Owner:
    """The :data:`~aicbf_torch.outputs.Owner` of a Monte Carlo folder: rows of the same family, ``T`` and
    settings may be resumed; anything else is another run's."""
    from .montecarlo.runner import MONTECARLO_DEFAULTS, run_id
    from .sweeps.results import RESULTS_NAME, folder_rows

    digest = run_id(family, T, {**MONTECARLO_DEFAULTS, **overrides}, "mode", 0).rsplit("/", 1)[-1]

    def owner(folder: Path) -> str | None:
        foreign, rows = folder_rows(folder, MONTECARLO_FILES, "a Monte Carlo's")
        if foreign:
            return foreign
        other = [r for r in rows if r.get("family") != family or str(r.get("run_id", "")).rsplit("/", 1)[-1] != digest]
        if not other:
            return None
        r = other[0]
        if "family" not in r:
            return f"rows of the sweep {r.get('sweep')!r} in {RESULTS_NAME}"
        return (f"the Monte Carlo rows of another run (family {r.get('family')!r}, T {r.get('T')!r}, settings "
                f"{r.get('settings')!r}); only the same family, --T and --set resume there")

    return owner


def _check_unlocked(folder: Path) -> None:
    """Refuse a folder whose result store another process is writing (its ``.results.lock`` is held)."""
    from .sweeps.cli import check_unlocked

    check_unlocked(folder)


DESCRIPTION = ("Learning-based safe control of multi-agent systems: NN adaptive observers estimate the external "
               "agents' states, and a CLF-CBF QP keeps the local agent safe. `aicbf COMMAND --help` describes each "
               "command; docs/method.md describes the method.")
"""What ``aicbf --help`` says above the list of commands."""

DESCRIPTIONS = {
    "list": "List the shipped scenarios and the seeded scenario families, one line each.",
    "run": "Run a scenario in one mode and write summary.json, the paper's figures (PNG) and TensorBoard events "
           "into the output folder. The scenario's barrier is position_hocbf (a position barrier of relative "
           "degree 2 with the estimation margin) unless --set controller.barrier=... names another; see "
           "docs/method.md.",
    "compare": "Run a scenario in the modes none, cbf, aicbf, raicbf and oracle, print each run's collisions, "
               "minimum distance and goal error, and draw the comparison of the paper's Fig. 11.",
    "claims": "Run the shipped scenarios the paper's claims need (about twenty 10 s runs) and print the table of "
              "each claim, what was measured and whether it is reproduced; --update rewrites the table in a "
              "markdown file.",
    "montecarlo": "Run many seeded scenarios of a family in every mode as batched computations and write the "
                  "collision and goal rates with 95 % Wilson intervals (results.jsonl, montecarlo.json, "
                  "montecarlo.md, montecarlo.png). A folder of the same family, --T and --set resumes.",
    "train-observer": "Run a scenario with learning on and save its trained observer bank as a safetensors "
                      "checkpoint, which `aicbf run --observer-checkpoint PATH` warm-starts from.",
    "bench": "Measure the per-step cost of the closed loop, eager and compiled, against the JAX peer and a "
             "numpy + cvxpy reference; prints a table and writes the figures as JSON with --out.",
}
"""The description each command's ``--help`` prints (the ones its parser does not set itself)."""

SET_HELP = ("override a setting by dotted key, e.g. --set law.alpha=2 --set controller.r_min=0.4; "
            "`aicbf config SCENARIO` lists every key with its value and doc")


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one ``aicbf: error:`` line naming the command and its ``--help``."""

    def error(self, message: str) -> NoReturn:
        where = "" if self.prog == "aicbf" else f"{self.prog}: "
        self.exit(2, f"aicbf: error: {where}{message}; see {self.prog} --help\n")


def _value_options(parser: argparse.ArgumentParser) -> set[str]:
    """The long options of ``parser`` and its subcommands that take a value (``--T``, ``--seeds``, ...)."""
    found: set[str] = set()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                found |= _value_options(child)
        elif action.option_strings and action.nargs != 0:
            found |= {option for option in action.option_strings if option.startswith("--")}
    return found


def _join_dash_values(argv: list[str], options: set[str]) -> list[str]:
    """``--seeds -1:3`` as ``--seeds=-1:3``: argparse takes a value that starts with a single ``-`` and is no plain
    negative number for an option, and would say that ``--seeds`` expects an argument instead of what is wrong
    with it. A token starting with ``--`` is never joined (it is an option, or a mistake argparse names)."""
    joined: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        after = argv[i + 1] if i + 1 < len(argv) else None
        if (token in options and after is not None and after.startswith("-") and not after.startswith("--")
                and after not in ("-", "-h")):
            joined.append(f"{token}={after}")
            i += 2
            continue
        joined.append(token)
        i += 1
    return joined


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="aicbf", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the scenarios").set_defaults(func=cmd_list)

    config = sub.add_parser(
        "config", help="print a scenario's settings as TOML, one line of doc per key",
        description="Print every setting of SCENARIO as a TOML [base] table with a comment line of doc above "
                    "each key: the keys --set takes (e.g. --set law.alpha=2) and a sweep file's [base] table "
                    "holds (docs/sweeps.md). Unset settings are printed commented out.")
    _add_scenario(config)
    config.set_defaults(func=cmd_config)

    run = sub.add_parser("run", help="run a scenario: summary.json, figures, TensorBoard events")
    _add_common(run, "runs/<scenario>/<mode>")
    run.add_argument("--mode", choices=MODES, help="barrier mode: none, cbf, aicbf (Fig. 11), oracle, raicbf, rcbf")
    run.add_argument("--batch", type=int, help="run B copies of the scenario in one batched computation")
    run.add_argument("--observer-checkpoint", type=Path, help="warm-start the observers from this checkpoint")
    run.add_argument("--animate", action="store_true", help="swarm scenarios: also write swarm.gif, the true agents "
                     "with every other agent's estimates of them")
    run.set_defaults(func=cmd_run)

    compare = sub.add_parser("compare", help="run none, cbf, aicbf, raicbf and oracle; draw the Fig. 11 comparison")
    _add_common(compare, "runs/<scenario>/compare")
    compare.set_defaults(func=cmd_compare)

    claims = sub.add_parser("claims", help="measure the paper's claims on the shipped scenarios (table)")
    claims.add_argument("--update", type=Path, help="rewrite the claims table of this markdown file (between "
                        "<!-- claims:start --> and <!-- claims:end -->)")
    claims.add_argument("--json", help="also write the rows as JSON")
    claims.add_argument("--quiet", action="store_true", help="no progress bar")
    claims.set_defaults(func=cmd_claims)

    mc = sub.add_parser("montecarlo", help="seeded scenarios of a family in every mode, against the oracle")
    mc.add_argument("family", help="random, random-N, maneuver, maneuver-N, swarm-circle-M, swarm-crossing-M, "
                    "swarm-random-M (each also /full-output)")
    mc.add_argument("--seeds", default="0:100",
                    help="A:B (A to B-1), A-B (A to B inclusive) or a comma list (default 0:100)")
    mc.add_argument("--modes", default=",".join(MODES), help=f"comma list (default {','.join(MODES)})")
    mc.add_argument("--T", type=float, help="duration of every run [s] (default 15; a swarm family's own T)")
    mc.add_argument("--out", help="output folder (default runs/montecarlo/<family>); a folder of the same family, "
                    "--T and --set resumes, another run's is refused unless --overwrite")
    mc.add_argument("--overwrite", action="store_true", help="replace the contents of a non-empty output folder")
    mc.add_argument("--set", action="append", metavar="KEY=VALUE", help="a setting for every scenario by dotted "
                    "key, e.g. --set law.alpha=2; `aicbf config FAMILY` lists every key with its value and doc")
    mc.add_argument("--workers", type=int, default=1, help="processes (local) or Ray tasks (default 1)")
    mc.add_argument("--backend", choices=("local", "ray"), default="local")
    mc.add_argument("--chunk", type=int, help="scenarios per batched run (default: seeds / workers, at most 250)")
    mc.add_argument("--quiet", action="store_true", help="no progress lines")
    _add_device(mc)
    mc.add_argument("--sensors", help="a comma list of named sensors (perfect, 1mm, 5mm, 20mm-20hz, 50mm-10hz): one "
                    "Monte Carlo per sensor in OUT/sensor-NAME and one table of all in OUT/sensors.md")
    mc.add_argument("--update", type=Path, help="rewrite this family's table between its markers in a markdown "
                    "file (<!-- montecarlo:FAMILY:start --> ... end -->; with --sensors <!-- sensors:FAMILY:start -->)")
    mc.set_defaults(func=cmd_montecarlo)

    from .bench_cli import add_bench_command
    from .checkpoints.cli import add_checkpoint_command
    from .sweeps import add_ablate_command

    add_ablate_command(sub)
    add_bench_command(sub)
    add_checkpoint_command(sub)

    train = sub.add_parser("train-observer", help="run a scenario and save its trained observers")
    _add_scenario(train)
    train.add_argument("--out", required=True, help="checkpoint file (.safetensors)")
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.set_defaults(func=cmd_train_observer)
    for name, command in sub.choices.items():
        if not command.description and name in DESCRIPTIONS:
            command.description = DESCRIPTIONS[name]
    return parser


def _quiet_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush cannot fail on a closed pipe."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (2 with one ``aicbf: error:`` line for bad input).

    A closed stdout (``aicbf list | head``) ends the command quietly with ``128 + SIGPIPE``, as Unix tools do.
    """
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(_join_dash_values(argv, _value_options(parser)))
    try:
        code = args.func(args)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        _quiet_stdout()
        return 128 + int(getattr(signal, "SIGPIPE", 13))
    except AicbfError as exc:
        return report_error(exc)
    except OSError as exc:
        return report_error(_os_problem(exc))


if __name__ == "__main__":
    warnings.simplefilter("default")
    warnings.simplefilter("ignore", ResourceWarning)  # a file an interrupted import left open says nothing to a user
    sys.exit(main())
