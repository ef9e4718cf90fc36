"""Pictures of a swarm run: a snapshot figure, an animated GIF and TensorBoard scalars aggregated over agents.

- :func:`swarm_snapshots`: the true paths of every controlled agent with its start and goal, the agents
  at four times (safety discs of radius ``safety_radius / 2``: two discs overlap exactly when a pair
  collides), and the smallest pair distance over time against ``safety_radius``.
- :func:`save_swarm_animation`: a GIF (matplotlib's ``PillowWriter``) of the true agents (filled) with
  every other agent's estimate of each of them drawn beside it (small rings of the same colour); needs a
  record with estimates (``record_estimates=True``).
- :class:`LiveSwarmEvents` (while the run goes on) and :func:`write_swarm_tensorboard` (from a finished
  record): scalars ``swarm/min_pair_distance``, ``swarm/colliding_pairs`` (pairs
  closer than ``safety_radius`` at the sample) and ``swarm/mean_estimation_error`` (mean position error
  over agents and neighbours) per sample of scenario ``b`` (of a batch, scenario 0 by default), at steps of
  simulated milliseconds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from ..exceptions import ConfigError
from ..sim.swarm import neighbour_index
from ..sim.swarm_metrics import SwarmRecord

__all__ = ["LiveSwarmEvents", "save_swarm_animation", "save_swarm_snapshots", "swarm_snapshots",
           "write_swarm_tensorboard"]


def _colors(m: int) -> list:
    import matplotlib

    cmap = matplotlib.colormaps["hsv"]
    return [cmap(i / max(m, 1)) for i in range(m)]


def _positions(record: SwarmRecord, b: int) -> np.ndarray:
    return record.x[:, b][..., list(record.position_indices)].detach().cpu().numpy()  # (K, M, 2)


def _limits(p: np.ndarray, goals: np.ndarray, pad: float = 1.0) -> tuple[tuple[float, float], tuple[float, float]]:
    allp = np.concatenate([p.reshape(-1, 2), goals.reshape(-1, 2)])
    lo, hi = allp.min(0) - pad, allp.max(0) + pad
    return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))


def swarm_snapshots(record: SwarmRecord, b: int = 0, title: str | None = None) -> Figure:
    """The snapshot figure of scenario ``b`` (see the module docstring)."""
    p = _positions(record, b)
    goals = record.x_goal[b].detach().cpu().numpy()
    t = record.t.cpu().numpy()
    m = p.shape[1]
    r = float(record.meta.get("safety_radius", 0.5))
    colors = _colors(m)
    fig = Figure(figsize=(10, 4.2))
    FigureCanvasAgg(fig)
    ax, ax_d = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    xlim, ylim = _limits(p, goals)
    for i in range(m):
        ax.plot(p[:, i, 0], p[:, i, 1], color=colors[i], lw=0.8, alpha=0.7)
        ax.plot(*p[0, i], "o", color=colors[i], ms=3)
        ax.plot(*goals[i], "x", color=colors[i], ms=5)
    for frac, alpha in ((0.25, 0.25), (0.5, 0.45), (0.75, 0.7)):
        k = int(round(frac * (len(t) - 1)))
        for i in range(m):
            ax.add_patch(Circle(tuple(p[k, i]), r / 2, color=colors[i], alpha=alpha, lw=0))
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("paths (o start, x goal; discs at T/4, T/2, 3T/4)", fontsize=9)
    d = record.min_pair_distance[:, b].cpu().numpy()
    ax_d.plot(t, d, color="#4C72B0", label="min pair distance (true)")
    ax_d.axhline(r, color="r", ls="--", lw=1, label=f"safety radius {r:g} m")
    ax_d.set_xlabel("t [s]")
    ax_d.set_ylabel("distance [m]")
    ax_d.set_ylim(bottom=0)
    ax_d.legend(fontsize=8)
    ax_d.grid(alpha=0.3)
    meta = record.meta
    fig.suptitle(title or f"{meta.get('scenario', 'swarm')} [{meta.get('mode', '')}], {m} agents", fontsize=10)
    fig.tight_layout()
    return fig


def save_swarm_snapshots(record: SwarmRecord, path: str | Path, b: int = 0, title: str | None = None,
                         dpi: int = 110) -> Path:
    """Write :func:`swarm_snapshots` as a PNG; returns the path."""
    path = Path(path)
    swarm_snapshots(record, b, title).savefig(path, dpi=dpi)
    return path


def save_swarm_animation(record: SwarmRecord, path: str | Path, b: int = 0, *, frames: int = 40, fps: int = 8,
                         dpi: int = 90) -> Path:
    """Write a GIF of scenario ``b`` (see the module docstring) with at most ``frames`` frames; returns the path.

    Raises:
        ConfigError: the record holds no estimates (run with ``record_estimates=True``, ``--animate``).
    """
    from matplotlib.animation import FuncAnimation, PillowWriter

    if record.zhat is None:
        raise ConfigError("the record holds no estimates to animate; run the swarm with record_estimates=True "
                          "(aicbf run ... --animate)")
    p = _positions(record, b)
    goals = record.x_goal[b].detach().cpu().numpy()
    pos = list(record.position_indices)
    zhat = record.zhat[:, b][..., pos].detach().cpu().numpy()  # (K, M, N, 2)
    k_all, m = p.shape[:2]
    index = neighbour_index(m).numpy()  # (M, M-1): which agent each slot observes
    owner = index  # slot (i, s) of the estimates is agent i's estimate of agent index[i, s]
    colors = np.array(_colors(m))
    r = float(record.meta.get("safety_radius", 0.5))
    t = record.t.cpu().numpy()
    ks = np.unique(np.linspace(0, k_all - 1, min(frames, k_all)).round().astype(int))
    side = 5.6  # inches: 504 px at the default dpi, with ticks one can read
    fig = Figure(figsize=(side, side))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    xlim, ylim = _limits(p, goals)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=8)
    ax.set_xlabel("x [m]", fontsize=9)
    ax.set_ylabel("y [m]", fontsize=9)
    ax.grid(alpha=0.3)
    ax.scatter(goals[:, 0], goals[:, 1], marker="x", c=colors, s=12, lw=0.8)
    est_colors = colors[owner.reshape(-1)] if m > 1 else colors[:0]
    est = ax.scatter(np.zeros((0, 2))[:, 0], np.zeros((0, 2))[:, 1], s=14, facecolors="none", edgecolors=est_colors,
                     lw=0.7, alpha=0.9, zorder=3)
    size = (r / 2 * 72 * side * 0.8 / (xlim[1] - xlim[0])) ** 2 * 3.1416  # a disc of radius r / 2 in points^2
    true = ax.scatter(p[0, :, 0], p[0, :, 1], s=max(size, 4.0), c=colors, alpha=0.8, lw=0)
    label = ax.set_title("", fontsize=9)
    meta = record.meta

    def draw(frame: int):
        k = ks[frame]
        true.set_offsets(p[k])
        if m > 1:
            est.set_offsets(zhat[k, :, : m - 1].reshape(-1, 2))
        label.set_text(f"{meta.get('scenario', '')} [{meta.get('mode', '')}]  t = {t[k]:.1f} s  "
                       f"min pair {record.min_pair_distance[k, b]:.2f} m")
        return true, est, label

    anim = FuncAnimation(fig, draw, frames=len(ks), blit=False)
    path = Path(path)
    anim.save(str(path), writer=PillowWriter(fps=fps), dpi=dpi)
    return path


class LiveSwarmEvents:
    """A swarm's TensorBoard scalars (see the module docstring) written while the run goes on: pass an instance as
    ``on_samples`` to :meth:`aicbf_torch.sim.swarm.SwarmLoop.run` with ``samples_every = flush_every``; every call
    writes the samples recorded since the last one for scenario ``b`` and flushes them; :meth:`close` ends the file.

    Args:
        log_dir: the event folder.
        safety_radius: the distance below which a pair counts as colliding [m].
        position_indices: the position entries of the state.
        flush_every: control steps between two writes (:data:`~aicbf_torch.logging.tensorboard.FLUSH_EVERY`).
        b: the scenario of the batch to log.
    """

    def __init__(self, log_dir: str | Path, safety_radius: float, position_indices: Sequence[int],
                 flush_every: int | None = None, b: int = 0) -> None:
        from torch.utils.tensorboard import SummaryWriter

        from .tensorboard import FLUSH_EVERY, checked_flush_every

        self.flush_every = checked_flush_every(FLUSH_EVERY if flush_every is None else flush_every)
        self.radius, self.b = float(safety_radius), b
        self.position_indices = list(position_indices)
        self.log_dir = Path(log_dir)
        self.writer = SummaryWriter(str(self.log_dir))
        self.written = 0

    def __call__(self, times: Sequence[float], samples: Mapping[str, Sequence[torch.Tensor]]) -> None:
        """Write the samples ``written:`` of ``times`` [s] and ``samples`` (``{"x": [(B, M, n)], "min_pair": [(B,)],
        "err": [(B,)], ...}`` per sample, as :class:`~aicbf_torch.sim.swarm_metrics.SwarmMetrics` keeps them), at
        TensorBoard steps of simulated milliseconds as a single agent's events
        (:func:`~aicbf_torch.logging.tensorboard.time_step`)."""
        from .tensorboard import time_step

        b, writer = self.b, self.writer
        for k in range(self.written, len(times)):
            step = time_step(times[k])
            p = samples["x"][k][b][..., self.position_indices]  # (M, 2)
            iu = torch.triu_indices(p.shape[0], p.shape[0], 1)
            colliding = int((torch.cdist(p, p)[iu[0], iu[1]] < self.radius).sum())
            writer.add_scalar("swarm/min_pair_distance", float(samples["min_pair"][k][b]), step)
            writer.add_scalar("swarm/colliding_pairs", colliding, step)
            writer.add_scalar("swarm/mean_estimation_error", float(samples["err"][k][b]), step)
        writer.flush()
        self.written = len(times)

    def close(self) -> None:
        self.writer.close()


def write_swarm_tensorboard(record: SwarmRecord, log_dir: str | Path, b: int = 0) -> Path:
    """Scalars aggregated over agents per sample of scenario ``b`` of a finished run (see the module docstring);
    returns the dir."""
    events = LiveSwarmEvents(log_dir, float(record.meta.get("safety_radius", 0.5)), record.position_indices, b=b)
    try:
        events(list(record.t.tolist()), {"x": list(record.x), "min_pair": list(record.min_pair_distance),
                                         "err": list(record.est_error)})
    finally:
        events.close()
    return events.log_dir
