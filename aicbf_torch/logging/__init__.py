"""Figures (PNG) and TensorBoard events of closed-loop runs.

See :mod:`aicbf_torch.logging.figures` for the figure names and
:mod:`aicbf_torch.logging.tensorboard` for the TensorBoard tags.
"""

from __future__ import annotations

from .figures import (
    COMPARISON_NAME,
    DPI,
    FIGURE_NAMES,
    SNAPSHOT_TIMES,
    agent_names,
    collided_agents,
    fig4_snapshots,
    fig5_trajectories,
    fig5_trajectories_batch,
    fig6a_estimates,
    fig7_weights,
    fig8_tracking,
    fig9_barriers,
    fig10_delta,
    fig11_comparison,
    fig_distances,
    fig_distances_batch,
    safety_radius,
    save_comparison,
    save_figure,
    save_figures,
)
from .tensorboard import FLUSH_EVERY, LiveEvents, scalar_tags, time_step, write_tensorboard

__all__ = [
    "COMPARISON_NAME",
    "DPI",
    "FLUSH_EVERY",
    "FIGURE_NAMES",
    "LiveEvents",
    "SNAPSHOT_TIMES",
    "agent_names",
    "collided_agents",
    "fig4_snapshots",
    "fig5_trajectories",
    "fig6a_estimates",
    "fig7_weights",
    "fig8_tracking",
    "fig9_barriers",
    "fig10_delta",
    "fig5_trajectories_batch",
    "fig11_comparison",
    "fig_distances",
    "fig_distances_batch",
    "safety_radius",
    "save_comparison",
    "save_figure",
    "save_figures",
    "scalar_tags",
    "time_step",
    "write_tensorboard",
]
