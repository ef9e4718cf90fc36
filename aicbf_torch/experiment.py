"""One call from a scenario to its outputs: summary.json, the paper's figures, TensorBoard events."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import nn

from .atomic import atomic_write_bytes
from .barriers.base import Barrier
from .jsonsafe import dumps
from .observers.bank import ObserverBank
from .scenarios.config import ScenarioConfig
from .sim.closed_loop import SimulationResult, build_simulation, run_simulation
from .sim.swarm import SwarmResult

if TYPE_CHECKING:
    from .logging.swarm_figures import LiveSwarmEvents
    from .logging.tensorboard import LiveEvents

MAX_EVENT_SCENARIOS = 16
"""A batch writes TensorBoard events for its first this many scenarios (``tb/scenario_<b>``); every scenario's
summary is in ``summary.json`` either way."""
AGENT_INDEX_NOTE = "0-based; UAV-k is index k-1"
"""The ``agent_index`` note of ``summary.json``: how its lists and keys of external agents (``collisions``,
``first_collision_time``, ``*_per_agent``; the same in ``comparison.json``, ``claims.json`` and the result rows)
number the agents a person reads as UAV-k."""

COMPARE_MODES = ("none", "cbf", "aicbf", "raicbf", "oracle")
"""The modes :func:`compare_modes` runs by default: the paper's three of Fig. 11, the robust AI-CBF and the oracle."""


def write_json(path: str | Path, data: object) -> Path:
    """Write ``data`` as indented strict JSON (NaN and Inf as ``null``) atomically
    (:func:`aicbf_torch.atomic.atomic_write_bytes`)."""
    text = dumps(data, indent=2, sort_keys=True) + "\n"
    return atomic_write_bytes(path, text.encode())


def is_swarm(config: object) -> bool:
    """Whether ``config`` is a swarm scenario (controlled agents besides the local one,
    :class:`~aicbf_torch.scenarios.swarm.SwarmConfig`)."""
    return getattr(config, "swarm", None) is not None


def summary_document(result: SimulationResult | SwarmResult, timing_s: dict[str, float] | None = None) -> dict:
    """The ``summary.json`` content: scenario 0's summary, every scenario's under ``batch`` when B > 1, the
    ``agent_index`` note of a single-agent run (:data:`AGENT_INDEX_NOTE`; a swarm's summary names its agents),
    ``observer_checkpoint`` (the checkpoint the observers were warm-started from, the bank's ``loaded_from``, or
    ``null``) and, with ``timing_s``, the compute time of each stage [s]."""
    doc = dict(result.summary)
    if len(result.summaries) > 1:
        doc["batch"] = result.summaries
    if not is_swarm(result.config):
        doc["agent_index"] = AGENT_INDEX_NOTE
    loaded = getattr(getattr(result, "bank", None), "loaded_from", None)
    doc["observer_checkpoint"] = dict(loaded) if loaded else None  # the checkpoint a warm start read
    if timing_s is not None:
        doc["timing_s"] = dict(timing_s)
    doc["config"] = result.config.to_dict()
    return doc


def captions_from_summary(summary: dict) -> dict[str, str]:
    """Captions that state what the figures really show, measured on the true states (lengths in metres)."""
    collided = summary["collisions"]
    safety = (
        f"collisions on true states (distance < {summary['safety_radius']} m): "
        + (", ".join(f"UAV-{i + 1}" for i in collided) if collided else "none")
        + f"; min true distance {summary['min_true_distance']:.3f} m"
    )
    goal = f"goal error {summary['goal_error']:.3f} m ({'reached' if summary['reached_goal'] else 'NOT reached'})"
    est = ", ".join(f"UAV-{i + 1} {e:.3f}" for i, e in enumerate(summary["final_est_error"]))
    from .barriers.library import barrier_unit

    unit = f" {barrier_unit(summary.get('barrier'))}".rstrip()
    return {
        "fig4_snapshots": f"{summary['scenario']} [{summary['mode']}]: {goal}; {safety}",
        "fig5_trajectories": f"{goal}; {safety}",
        "fig6a_estimates": f"final |z - zhat| per agent (norm over positions [m] and velocities [m/s]): {est}; "
        f"margin bounds |z - zhat| in {100 * summary['margin_validity']:.1f}% of steps",
        "fig7_weights": "final |W_i| (the norm of the adapted weights): " + ", ".join(
            f"UAV-{i + 1} {w:.2f}" for i, w in enumerate(summary["final_weight_norm"])),
        "fig8_tracking": goal,
        "fig9_barriers": f"min h (controller, estimates) {summary['min_est_h']:.3f}{unit}; "
        f"min h on true states (no margin) {summary['min_true_h']:.3f}{unit}",
        "fig10_delta": f"max delta {summary['max_delta']:.3g} (in the CLF row's units, those of dV/dt); relaxed CBF "
        f"steps {summary['cbf_relaxed_steps']}, QP failures {summary['qp_failures']}",
        "fig_distances": safety,
    }


def batch_caption(summaries: list[dict]) -> str:
    """What a batch's figures show, measured on the true states: collisions and goals over its scenarios."""
    hit = [f"{s['batch_index']} ({', '.join(s['collided_with'])})" for s in summaries if s["collided_with"]]
    reached = sum(1 for s in summaries if s["reached_goal"])
    closest = min(s["min_true_distance"] for s in summaries)
    return (f"{len(summaries)} scenarios: " + (f"collisions in {', '.join(hit)}" if hit else "no collision")
            + f"; goal reached in {reached}; smallest true distance {closest:.3f} m")


def event_dirs(out_dir: str | Path, batch: int) -> list[Path]:
    """Where :func:`run_experiment` writes TensorBoard events: ``tb`` for one scenario, ``tb/scenario_<b>`` for
    the first :data:`MAX_EVENT_SCENARIOS` scenarios of a batch (``b`` the summary's ``batch_index``)."""
    tb = Path(out_dir) / "tb"
    return [tb] if batch == 1 else [tb / f"scenario_{b}" for b in range(min(batch, MAX_EVENT_SCENARIOS))]


def run_experiment(
    config: ScenarioConfig,
    out_dir: str | Path | None = None,
    *,
    network: nn.Module | None = None,
    barrier: Barrier | Callable[..., torch.Tensor] | None = None,
    bank: ObserverBank | None = None,
    figures: bool = True,
    tensorboard: bool = True,
    animate: bool = False,
    progress: bool = False,
    flush_every: int | None = None,
    report: Callable[[str], None] | None = None,
) -> SimulationResult | SwarmResult:
    """Run ``config`` (a single-agent or a swarm scenario); with ``out_dir``, write ``summary.json``, PNG figures
    and ``tb/`` events there.

    A single-agent run writes the paper's figures and streams its events while the run goes on, flushed every
    ``flush_every`` control steps (default :data:`aicbf_torch.logging.tensorboard.FLUSH_EVERY`), so TensorBoard
    shows a long run as it progresses; a batch logs its first :data:`MAX_EVENT_SCENARIOS` scenarios
    (:func:`event_dirs`). A swarm streams its scalars the same way (scenario 0's,
    :class:`~aicbf_torch.logging.swarm_figures.LiveSwarmEvents`) and writes ``swarm_snapshots.png``, with
    ``animate`` also ``swarm.gif``. ``report`` receives one line per stage (simulate, figures, animation, events)
    with its compute time; ``summary.json`` keeps them under ``timing_s`` (``build``, ``simulate``, ``figures``,
    ``animation``, ``events`` [s of compute time]).
    """
    from .exceptions import ConfigError

    swarm = is_swarm(config)
    if animate and not swarm:
        raise ConfigError("animate draws swarm runs (swarm-circle-M, swarm-crossing-M, swarm-random-M); drop it for "
                          "a single-agent scenario")
    say = report or (lambda line: None)
    started = time.perf_counter()
    sim = build_simulation(config, network=network, barrier=barrier, bank=bank)
    timing = {"build": time.perf_counter() - started}
    live = None
    if out_dir is not None and tensorboard:
        from .logging.tensorboard import FLUSH_EVERY, LiveEvents

        flush_every = FLUSH_EVERY if flush_every is None else flush_every
        if swarm:
            from .logging.swarm_figures import LiveSwarmEvents

            live = LiveSwarmEvents(Path(out_dir) / "tb", config.safety_radius, sim.sim.local.position_indices,
                                   flush_every)
        else:
            live = LiveEvents(event_dirs(out_dir, config.batch), sim.x_goal, sim.local.position_indices, flush_every,
                              measurements=not config.sensor.perfect)
    what = f"{config.name} [{config.mode}]" + (f", {config.batch} scenarios" if config.batch > 1 else "")
    crowd = f"{config.n_controlled} controlled UAVs, " if swarm else ""
    say(f"simulating {what}: {crowd}{config.T:g} s of simulated time, {config.steps} steps"
        + (f"; events stream to {Path(out_dir) / 'tb'} every {live.flush_every} steps" if live else ""))
    started = time.perf_counter()
    try:
        if swarm:
            result = sim.run(progress=progress, record_estimates=animate, on_samples=live,
                             samples_every=live.flush_every if live else config.steps + 1)
        else:
            result = run_simulation(sim, progress=progress, on_samples=live,
                                    samples_every=live.flush_every if live else config.steps + 1)
    except BaseException:
        if live is not None:
            live.close()
        raise
    timing["simulate"] = time.perf_counter() - started
    say(f"simulated in {timing['simulate']:.2f} s (building the observers, controller and plant took "
        f"{timing['build']:.2f} s)")
    if out_dir is None:
        return result
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    outputs = _swarm_outputs if swarm else _single_agent_outputs
    try:
        outputs(result, out, live, timing, say, figures=figures, tensorboard=tensorboard, animate=animate)
    except BaseException:
        if live is not None:
            live.close()
        raise
    write_json(out / "summary.json", summary_document(result, timing))
    return result


def _single_agent_outputs(result: SimulationResult, out: Path, live: LiveEvents | None, timing: dict[str, float],
                          say: Callable[[str], None], *, figures: bool, tensorboard: bool, animate: bool) -> None:
    """The paper's figures and the end of the streamed events of a single-agent run (:func:`run_experiment`)."""
    config = result.config
    if len(result.summaries) > 1:
        result.record.meta.setdefault("seeds", [s["seed"] for s in result.summaries])
    paths = {}
    if figures:
        started = time.perf_counter()
        from .logging.figures import save_figures

        captions = captions_from_summary(result.summary)
        if len(result.summaries) > 1:
            captions = {name: f"scenario 0 of {len(result.summaries)} (the _batch figures show all): {text}"
                        for name, text in captions.items()}
            captions.update(dict.fromkeys(("fig5_trajectories_batch", "fig_distances_batch"),
                                          batch_caption(result.summaries)))
        paths = save_figures(result.record, out, captions=captions)
        timing["figures"] = time.perf_counter() - started
        say(f"figures: {len(paths)} PNG in {timing['figures']:.2f} s")
    if live is not None:
        started = time.perf_counter()
        live.finish(result.record, figures=paths)
        timing["events"] = time.perf_counter() - started
        more = (f" (the first {len(live.logs)} of {config.batch} scenarios; summary.json holds every one)"
                if len(live.logs) < config.batch else "")
        say(f"events: finished {len(live.logs)} TensorBoard run(s) in {timing['events']:.2f} s{more}")


def _swarm_outputs(result: SwarmResult, out: Path, live: LiveSwarmEvents | None, timing: dict[str, float],
                   say: Callable[[str], None], *,
                   figures: bool, tensorboard: bool, animate: bool) -> None:
    """The snapshot figure, the animation and the TensorBoard scalars of a swarm run (:func:`run_experiment`)."""
    from .logging.swarm_figures import save_swarm_animation, save_swarm_snapshots

    record = result.record
    stages = ((figures, "figures", "swarm_snapshots.png",
               lambda: save_swarm_snapshots(record, out / "swarm_snapshots.png")),
              (animate, "animation", "swarm.gif", lambda: save_swarm_animation(record, out / "swarm.gif")))
    for wanted, stage, what, write in stages:
        if wanted:
            started = time.perf_counter()
            write()
            timing[stage] = time.perf_counter() - started
            say(f"{stage}: {what} in {timing[stage]:.2f} s")
    if live is not None:
        started = time.perf_counter()
        live.close()
        timing["events"] = time.perf_counter() - started
        say(f"events: finished the TensorBoard scalars in {timing['events']:.2f} s")


def compare_modes(
    config: ScenarioConfig,
    out_dir: str | Path | None = None,
    *,
    modes: tuple[str, ...] = COMPARE_MODES,
    figures: bool = True,
    tensorboard: bool = True,
    progress: bool = False,
    flush_every: int | None = None,
    report: Callable[[str], None] | None = None,
) -> dict[str, SimulationResult | SwarmResult]:
    """Run ``config`` in each mode (the paper's Fig. 11, plus ``raicbf`` and the ``oracle``) and draw the comparison.

    Each mode's outputs go to ``out_dir/<mode>`` (see :func:`run_experiment`); ``comparison.json`` holds the
    summaries by mode (numbered as ``summary.json``); ``fig11_comparison.png`` draws a single-agent scenario's
    modes side by side (a swarm's each have their ``swarm_snapshots.png``)."""
    results = {}
    for mode in modes:
        sub = None if out_dir is None else Path(out_dir) / mode
        results[mode] = run_experiment(
            config.replace(mode=mode), sub, figures=figures, tensorboard=tensorboard, progress=progress,
            flush_every=flush_every, report=report,
        )
    if out_dir is not None:
        out = Path(out_dir)
        if figures and not is_swarm(config):
            from .logging.figures import save_comparison

            save_comparison({m: r.record for m, r in results.items()}, out)
        write_json(out / "comparison.json", {m: r.summary for m, r in results.items()})
    return results
