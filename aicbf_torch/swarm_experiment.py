"""One call from a swarm scenario to its outputs: summary.json, the snapshot figure, a GIF, TensorBoard scalars."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from .experiment import write_json
from .scenarios.swarm import SwarmConfig
from .sim.swarm import SwarmResult, simulate_swarm

SUMMARY_KEYS = ("scenario", "mode", "n_agents", "pair_collisions", "collision_names", "min_pair_distance",
                "reached_goal", "agents_at_goal", "time_to_goal", "deadlock", "deadlocked_agents", "qp_failures",
                "cbf_relaxed_steps", "wall_time_s")
"""The summary keys ``aicbf run`` prints for a swarm."""


def swarm_summary_document(result: SwarmResult, timing_s: dict[str, float] | None = None) -> dict:
    """The ``summary.json`` content: scenario 0's summary, every scenario's under ``batch`` when B > 1 and, with
    ``timing_s``, the compute time of each stage [s]."""
    doc = dict(result.summary)
    if len(result.summaries) > 1:
        doc["batch"] = result.summaries
    if timing_s is not None:
        doc["timing_s"] = dict(timing_s)
    doc["config"] = result.config.to_dict()
    return doc


def run_swarm_experiment(config: SwarmConfig, out_dir: str | Path | None = None, *, figures: bool = True,
                         tensorboard: bool = True, animate: bool = False, progress: bool = False,
                         report: Callable[[str], None] | None = None) -> SwarmResult:
    """Run a swarm; with ``out_dir`` write ``summary.json``, ``swarm_snapshots.png``, ``swarm.gif`` (``animate``)
    and ``tb/`` scalars there. ``report`` receives one line per stage (simulate, figures, animation, events) with
    its compute time, which ``summary.json`` keeps under ``timing_s`` [s]."""
    say = report or (lambda line: None)
    say(f"simulating {config.name} [{config.mode}]: {len(config.swarm.starts)} controlled UAVs, {config.T:g} s of "
        f"simulated time, {config.steps} steps")
    started = time.perf_counter()
    result = simulate_swarm(config, record_estimates=animate, progress=progress)
    timing = {"simulate": time.perf_counter() - started}
    say(f"simulated in {timing['simulate']:.2f} s")
    if out_dir is None:
        return result
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if figures or animate:
        from .logging.swarm_figures import save_swarm_animation, save_swarm_snapshots

        if figures:
            started = time.perf_counter()
            save_swarm_snapshots(result.record, out / "swarm_snapshots.png")
            timing["figures"] = time.perf_counter() - started
            say(f"figures: swarm_snapshots.png in {timing['figures']:.2f} s")
        if animate:
            started = time.perf_counter()
            save_swarm_animation(result.record, out / "swarm.gif")
            timing["animation"] = time.perf_counter() - started
            say(f"animation: swarm.gif in {timing['animation']:.2f} s")
    if tensorboard:
        from .logging.swarm_figures import write_swarm_tensorboard

        started = time.perf_counter()
        write_swarm_tensorboard(result.record, out / "tb")
        timing["events"] = time.perf_counter() - started
        say(f"events: TensorBoard scalars in {timing['events']:.2f} s")
    write_json(out / "summary.json", swarm_summary_document(result, timing))
    return result


def print_swarm_summary(summary: dict) -> None:
    print(json.dumps({k: summary[k] for k in SUMMARY_KEYS}, indent=2))




def cmd_run_swarm(args, cfg: SwarmConfig) -> int:
    """``aicbf run`` of a swarm scenario (the command line's ``args``; ``cfg`` built from them)."""
    from .exceptions import ConfigError
    from .incomplete import prepare_run_dir, run_key, run_until_done
    from .resources import check_free_space, check_resources, estimate_output_bytes

    if getattr(args, "observer_checkpoint", None) is not None:
        raise ConfigError(f"--observer-checkpoint warm-starts the observers of a single-agent scenario; the swarm "
                          f"{cfg.name} builds each agent's observers of the others itself: drop the option")
    check_resources(cfg)
    default = Path("runs") / args.scenario.replace("/", "_") / cfg.mode
    animate = bool(getattr(args, "animate", False))
    key = run_key("run", {"config": cfg.to_dict(), "outputs": [args.no_figures, args.no_tensorboard, animate]})
    out = prepare_run_dir(default if args.out is None else args.out, key, overwrite=args.overwrite)
    from .cli import _stage_printer

    check_free_space(out, estimate_output_bytes(cfg, figures=not args.no_figures, tensorboard=not args.no_tensorboard))
    with run_until_done(out, key, f"aicbf run {args.scenario}"):
        result = run_swarm_experiment(cfg, out, figures=not args.no_figures, tensorboard=not args.no_tensorboard,
                                      animate=animate, progress=not args.quiet, report=_stage_printer(args))
    print_swarm_summary(result.summary)
    wrote = ["summary.json"] + ([] if args.no_figures else ["swarm_snapshots.png"]) + (["swarm.gif"] if animate else [])
    events = "" if args.no_tensorboard else f", TensorBoard events in {out}/tb"
    print(f"wrote {out}/" + f", {out}/".join(wrote) + events)
    return 0


def cmd_compare_swarm(args, cfg: SwarmConfig) -> int:
    """``aicbf compare`` of a swarm scenario: every mode of :data:`~aicbf_torch.experiment.COMPARE_MODES` into
    ``OUT/MODE`` and ``OUT/comparison.json`` (each mode's summary)."""
    from .experiment import COMPARE_MODES
    from .incomplete import prepare_run_dir, run_key, run_until_done
    from .resources import check_free_space, check_resources, estimate_output_bytes

    check_resources(cfg)
    default = Path("runs") / args.scenario.replace("/", "_") / "compare"
    key = run_key("compare", {"config": cfg.to_dict(), "outputs": [args.no_figures, args.no_tensorboard]})
    out = prepare_run_dir(default if args.out is None else args.out, key, overwrite=args.overwrite)
    summaries = {}
    check_free_space(out, len(COMPARE_MODES) * estimate_output_bytes(cfg, figures=not args.no_figures,
                                                                     tensorboard=not args.no_tensorboard),
                     what="the comparison")
    with run_until_done(out, key, f"aicbf compare {args.scenario}"):
        for mode in COMPARE_MODES:
            result = run_swarm_experiment(cfg.replace(mode=mode), out / mode, figures=not args.no_figures,
                                          tensorboard=not args.no_tensorboard, progress=not args.quiet)
            s = summaries[mode] = result.summary
            distance = s["min_pair_distance"]
            print(f"{mode:6s} colliding_pairs={s['pair_collisions']} min_pair_distance="
                  f"{'-' if distance is None else f'{distance:.3f}'} agents_at_goal="
                  f"{s['agents_at_goal']}/{s['n_agents']}")
        write_json(out / "comparison.json", summaries)
    print(f"wrote {out}/comparison.json and one folder per mode")
    return 0


__all__ = ["cmd_compare_swarm", "cmd_run_swarm", "print_swarm_summary", "run_swarm_experiment",
           "swarm_summary_document"]
