"""One call from a scenario to its outputs: summary.json, the paper's figures, TensorBoard events."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from .atomic import atomic_write_bytes
from .barriers.base import Barrier
from .jsonsafe import dumps
from .observers.bank import ObserverBank
from .scenarios.config import ScenarioConfig
from .sim.closed_loop import SimulationResult, simulate

COMPARE_MODES = ("none", "cbf", "aicbf", "raicbf", "oracle")
"""The modes :func:`compare_modes` runs by default: the paper's three of Fig. 11, the robust AI-CBF and the oracle."""


def write_json(path: str | Path, data: object) -> Path:
    """Write ``data`` as indented strict JSON (NaN and Inf as ``null``) atomically
    (:func:`aicbf_torch.atomic.atomic_write_bytes`)."""
    text = dumps(data, indent=2, sort_keys=True) + "\n"
    return atomic_write_bytes(path, text.encode())


def summary_document(result: SimulationResult) -> dict:
    """The ``summary.json`` content: scenario 0's summary, every scenario's under ``batch`` when B > 1."""
    doc = dict(result.summary)
    if len(result.summaries) > 1:
        doc["batch"] = result.summaries
    doc["config"] = result.config.to_dict()
    return doc


def captions_from_summary(summary: dict) -> dict[str, str]:
    """Captions that state what the figures really show, measured on the true states."""
    collided = summary["collisions"]
    safety = (
        f"collisions on true states (distance < {summary['safety_radius']}): "
        + (", ".join(f"UAV-{i + 1}" for i in collided) if collided else "none")
        + f"; min true distance {summary['min_true_distance']:.3f}"
    )
    goal = f"goal error {summary['goal_error']:.3f} ({'reached' if summary['reached_goal'] else 'NOT reached'})"
    est = ", ".join(f"{e:.3f}" for e in summary["final_est_error"])
    return {
        "fig4_snapshots": f"{summary['scenario']} [{summary['mode']}]: {goal}; {safety}",
        "fig5_trajectories": f"{goal}; {safety}",
        "fig6a_estimates": f"final |z - zhat| per agent: {est}; margin bounds |z - zhat| in "
        f"{100 * summary['margin_validity']:.1f}% of steps",
        "fig7_weights": "final |W_i|: " + ", ".join(f"{w:.2f}" for w in summary["final_weight_norm"]),
        "fig8_tracking": goal,
        "fig9_barriers": f"min h (controller, estimates) {summary['min_est_h']:.3f}; "
        f"min h on true states (no margin) {summary['min_true_h']:.3f}",
        "fig10_delta": f"max delta {summary['max_delta']:.3g}; relaxed CBF steps {summary['cbf_relaxed_steps']}, "
        f"QP failures {summary['qp_failures']}",
        "fig_distances": safety,
    }


def run_experiment(
    config: ScenarioConfig,
    out_dir: str | Path | None = None,
    *,
    network: nn.Module | None = None,
    barrier: Barrier | Callable[..., torch.Tensor] | None = None,
    bank: ObserverBank | None = None,
    figures: bool = True,
    tensorboard: bool = True,
    progress: bool = False,
) -> SimulationResult:
    """Run ``config``; with ``out_dir``, write ``summary.json``, PNG figures and ``tb/`` events there (a swarm
    scenario runs through :func:`aicbf_torch.swarm_experiment.run_swarm_experiment` and returns its result)."""
    if getattr(config, "swarm", None) is not None:
        from .swarm_experiment import run_swarm_experiment

        return run_swarm_experiment(config, out_dir, figures=figures, tensorboard=tensorboard, progress=progress)
    result = simulate(config, network=network, barrier=barrier, bank=bank, progress=progress)
    if out_dir is None:
        return result
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    if figures:
        from .logging.figures import save_figures

        paths = save_figures(result.record, out, captions=captions_from_summary(result.summary))
    if tensorboard:
        from .logging.tensorboard import write_tensorboard

        write_tensorboard(result.record, out / "tb", figures=paths)
    write_json(out / "summary.json", summary_document(result))
    return result


def compare_modes(
    config: ScenarioConfig,
    out_dir: str | Path | None = None,
    *,
    modes: tuple[str, ...] = COMPARE_MODES,
    figures: bool = True,
    tensorboard: bool = True,
    progress: bool = False,
) -> dict[str, SimulationResult]:
    """Run ``config`` in each mode (the paper's Fig. 11, plus ``raicbf`` and the ``oracle``) and draw the comparison."""
    results = {}
    for mode in modes:
        sub = None if out_dir is None else Path(out_dir) / mode
        results[mode] = run_experiment(
            config.replace(mode=mode), sub, figures=figures, tensorboard=tensorboard, progress=progress
        )
    if out_dir is not None:
        out = Path(out_dir)
        if figures:
            from .logging.figures import save_comparison

            save_comparison({m: r.record for m, r in results.items()}, out)
        write_json(out / "comparison.json", {m: r.summary for m, r in results.items()})
    return results
