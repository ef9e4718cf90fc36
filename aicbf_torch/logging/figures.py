"""Matplotlib figures of a closed-loop run, named after the paper's figures.

Every function builds a :class:`matplotlib.figure.Figure` attached to its own
:class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`; pyplot and the global
backend are never touched, so the module is safe in threads, worker processes
and sessions that already chose another backend.

Figures of one run (scenario ``b`` of a :class:`~aicbf_torch.sim.record.SimulationRecord`),
written by :func:`save_figures` as ``<name>.png``:

=====================  ==============================================================
``fig4_snapshots``     positions at t = 0, 3, 7, 10 s with the safety circle (Fig. 4)
``fig5_trajectories``  full trajectories, start/end markers, destination (Fig. 5)
``fig6a_estimates``    true (solid) vs estimated (dashed) external positions (Fig. 6a)
``fig7_weights``       observer weight norms ``|W_i|`` (Fig. 7)
``fig8_tracking``      local position vs destination (Fig. 8)
``fig9_barriers``      controller barrier ``h_est`` and true barrier ``h_true`` (Fig. 9)
``fig10_delta``        CLF relaxation ``delta`` (Fig. 10)
``fig_distances``      true distance per agent against the safety radius
``fig_bounds``         robust modes only: the error bounds beside the true errors
``fig_sensor``         robust modes with a real sensor: the samples, each estimator's estimate and
                       the rows' bounds beside the true position, velocity and acceleration
=====================  ==============================================================

A run of ``B > 1`` scenarios (``aicbf run --batch B``) adds two figures of the whole batch, written by
:func:`save_figures` as well:

===========================  ========================================================
``fig5_trajectories_batch``  one trajectory panel per scenario (the first
                             :data:`MAX_FACETS`), collisions named in the panel title
``fig_distances_batch``      every scenario's smallest true distance to any external
                             UAV over time, overlaid, against the safety radius
===========================  ========================================================

The three-mode comparison of Fig. 11 is :func:`fig11_comparison`, written by
:func:`save_comparison` as ``fig11_comparison.png``.

External agents are named ``UAV-1 ... UAV-N`` (or ``meta["agent_names"]``); the
collision test is on **true** states: distance below ``meta["safety_radius"]``
(``meta["r_min"]`` when absent, ``h_true < 0`` when neither is known).
"""

from __future__ import annotations

import io
import math
import textwrap
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from matplotlib.ticker import FuncFormatter

from ..exceptions import ConfigError, ShapeError
from ..sim.record import SimulationRecord

__all__ = [
    "COMPARISON_NAME",
    "DPI",
    "FIGURE_NAMES",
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
    "fig11_comparison",
    "fig5_trajectories_batch",
    "fig_distances",
    "fig_distances_batch",
    "fig_sensor",
    "safety_radius",
    "save_comparison",
    "save_figure",
    "save_figures",
]

DPI = 110
MAX_FACETS = 16
"""At most this many scenarios get a panel of their own in :func:`fig5_trajectories_batch`."""
SNAPSHOT_TIMES: tuple[float, ...] = (0.0, 3.0, 7.0, 10.0)
COMPARISON_NAME = "fig11_comparison"
LOCAL_COLOR = "tab:red"
AGENT_COLORS = (
    "tab:blue",
    "tab:green",
    "tab:orange",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:gray",
    "tab:olive",
    "tab:cyan",
)
MODE_LABELS = {"none": "No CBF", "cbf": "CBF", "aicbf": "AI-CBF", "raicbf": "robust AI-CBF", "rcbf": "robust CBF",
               "oracle": "oracle (true states)"}


def _np(value: torch.Tensor) -> np.ndarray:
    return value.detach().to("cpu", torch.float64).numpy()


def _agent_color(i: int) -> str:
    return AGENT_COLORS[i % len(AGENT_COLORS)]


def _check_record(record: SimulationRecord, scenario: int) -> None:
    """Raise :class:`ShapeError` when ``record`` cannot be drawn for ``scenario``."""
    if not isinstance(record, SimulationRecord):
        raise ShapeError(f"expected a SimulationRecord, got {type(record).__name__}")
    if record.t.ndim != 1 or record.t.shape[0] == 0:
        raise ShapeError(f"record.t must have shape (K,) with K >= 1, got {tuple(record.t.shape)}")
    K = record.t.shape[0]
    if record.x.ndim != 3 or record.x.shape[0] != K:
        raise ShapeError(f"record.x must have shape (K={K}, B, n), got {tuple(record.x.shape)}")
    B = record.x.shape[1]
    if record.z.ndim != 4 or record.z.shape[:2] != (K, B):
        raise ShapeError(f"record.z must have shape (K={K}, B={B}, N, n), got {tuple(record.z.shape)}")
    N = record.z.shape[2]
    if record.zhat.shape != record.z.shape:
        raise ShapeError(
            f"record.zhat must have the shape of record.z {tuple(record.z.shape)}, got {tuple(record.zhat.shape)}"
        )
    for name in ("weight_norm", "h_true", "h_est", "margin", "distance"):
        shape = tuple(getattr(record, name).shape)
        if shape != (K, B, N):
            raise ShapeError(f"record.{name} must have shape (K={K}, B={B}, N={N}), got {shape}")
    for name in ("delta", "qp_status"):
        shape = tuple(getattr(record, name).shape)
        if shape != (K, B):
            raise ShapeError(f"record.{name} must have shape (K={K}, B={B}), got {shape}")
    if record.u.ndim != 3 or record.u.shape[:2] != (K, B):
        raise ShapeError(f"record.u must have shape (K={K}, B={B}, m), got {tuple(record.u.shape)}")
    if record.x_goal.shape != (B, record.x.shape[2]):
        raise ShapeError(
            f"record.x_goal must have shape (B={B}, n={record.x.shape[2]}), got {tuple(record.x_goal.shape)}"
        )
    if len(record.position_indices) < 2:
        raise ShapeError(f"position_indices must name two state entries, got {record.position_indices}")
    if isinstance(scenario, bool) or not isinstance(scenario, int) or not 0 <= scenario < B:
        raise ShapeError(f"scenario index {scenario!r} is out of range for a record of B={B} scenarios (0..{B - 1})")


def agent_names(record: SimulationRecord) -> list[str]:
    """Display names of the ``N`` external agents: ``meta["agent_names"]`` or ``UAV-1 ... UAV-N``."""
    n = record.z.shape[2]
    names = record.meta.get("agent_names") if record.meta else None
    if isinstance(names, Sequence) and not isinstance(names, str) and len(names) == n:
        return [str(name) for name in names]
    return [f"UAV-{i + 1}" for i in range(n)]


def safety_radius(record: SimulationRecord) -> float | None:
    """``meta["safety_radius"]`` (else ``meta["r_min"]``) as a float, ``None`` when unknown."""
    meta = record.meta or {}
    for key in ("safety_radius", "r_min"):
        value = meta.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
    return None


def _collision_mask(record: SimulationRecord, scenario: int) -> np.ndarray:
    """``(K, N)`` boolean: true-state collision of each agent at each sample."""
    radius = safety_radius(record)
    if radius is not None:
        return _np(record.distance[:, scenario]) < radius
    return _np(record.h_true[:, scenario]) < 0.0


def collided_agents(record: SimulationRecord, scenario: int = 0) -> list[int]:
    """0-based indices of the external agents that collide with the local UAV in ``scenario``.

    A collision is a sample where the **true** distance is below the safety radius
    (:func:`safety_radius`); without a known radius, a sample with ``h_true < 0``.
    """
    _check_record(record, scenario)
    mask = _collision_mask(record, scenario)
    return [int(i) for i in np.flatnonzero(mask.any(axis=0))]


def _new_figure(figsize: tuple[float, float]) -> Figure:
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _add_caption(fig: Figure, caption: str | None) -> None:
    """Draw ``caption`` in a reserved band below the axes."""
    if not caption:
        return
    width_in, height_in = fig.get_size_inches()
    chars = max(40, int(width_in * 15))
    lines = []
    for paragraph in str(caption).splitlines() or [""]:
        lines.extend(textwrap.wrap(paragraph, chars) or [""])
    band_in = 0.08 + 0.16 * len(lines)
    band = min(0.45, band_in / height_in)
    engine = fig.get_layout_engine()
    if engine is not None and hasattr(engine, "set"):
        engine.set(rect=(0.0, band, 1.0, 1.0 - band))
    else:
        fig.subplots_adjust(bottom=band + 0.08)
    fig.text(0.5, band / 2, "\n".join(lines), ha="center", va="center", fontsize=8, style="italic")


def _positions(record: SimulationRecord, scenario: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local ``(K, 2)``, external ``(K, N, 2)`` and destination ``(2,)`` positions."""
    ix = list(record.position_indices[:2])
    local = _np(record.x[:, scenario, ix])
    external = _np(record.z[:, scenario][..., ix])
    goal = _np(record.x_goal[scenario, ix])
    return local, external, goal


def _finish(fig: Figure, title: str, record: SimulationRecord, caption: str | None) -> Figure:
    """Title ``fig`` with ``title`` and the run's scenario, mode and barrier, add ``caption``; return it."""
    meta = record.meta or {}
    parts = [str(meta[k]) for k in ("scenario", "mode") if meta.get(k) is not None]
    if meta.get("barrier") not in (None, meta.get("mode")):
        parts.append(f"barrier {meta['barrier']}")
    fig.suptitle(f"{title} ({', '.join(parts)})" if parts else title)
    _add_caption(fig, caption)
    return fig


def _plain_ticks(ax: Axes) -> None:
    """Plain-text labels (``1e+03``) on a log axis's ticks: mathtext labels (``10^3``) cost a parse each."""
    ax.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))


def _mark_destination(ax: Axes, goal: np.ndarray, label: str | None = "destination") -> None:
    ax.plot(goal[0], goal[1], "o", markersize=10, markerfacecolor="none", markeredgecolor="black",
            markeredgewidth=2, label=label, zorder=5)


def fig4_snapshots(
    record: SimulationRecord,
    scenario: int = 0,
    times: Sequence[float] = SNAPSHOT_TIMES,
    caption: str | None = None,
) -> Figure:
    """Fig. 4: positions of all UAVs at the snapshot ``times`` [s] (nearest samples).

    Times beyond the run are dropped; the traces up to each snapshot are drawn faintly,
    the local UAV (red) carries its safety-radius circle, the destination is a black circle.
    """
    _check_record(record, scenario)
    t = _np(record.t)
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    kept = [float(s) for s in times if t[0] - step / 2 - 1e-12 <= s <= t[-1] + step / 2 + 1e-12]
    if not kept:
        warnings.warn(f"no snapshot time of {tuple(times)} lies in the run [{t[0]:g}, {t[-1]:g}] s; "
                      "drawing the first sample", stacklevel=2)
        kept = [float(t[0])]
    local, external, goal = _positions(record, scenario)
    names = agent_names(record)
    radius = safety_radius(record)
    n = len(kept)
    rows, cols = (1, n) if n <= 2 else (2, 2) if n <= 4 else (math.ceil(n / 3), 3)
    fig = _new_figure((4.2 * cols, 3.8 * rows + 0.4))
    axes = fig.subplots(rows, cols, squeeze=False, sharex=True, sharey=True).ravel()
    all_xy = np.concatenate([local, external.reshape(-1, 2), goal[None]], axis=0)
    finite = all_xy[np.isfinite(all_xy).all(axis=1)]
    lo, hi = (finite.min(axis=0), finite.max(axis=0)) if finite.size else (np.zeros(2), np.ones(2))
    pad = max(0.5, 0.08 * float(np.max(hi - lo)), radius or 0.0)
    for ax, s in zip(axes, kept, strict=False):
        k = int(np.argmin(np.abs(t - s)))
        ax.plot(local[: k + 1, 0], local[: k + 1, 1], color=LOCAL_COLOR, alpha=0.3, lw=1)
        ax.plot(local[k, 0], local[k, 1], "o", color=LOCAL_COLOR, markersize=7, label="local UAV")
        if radius is not None:
            ax.add_patch(Circle((local[k, 0], local[k, 1]), radius, fill=False, ls="--", color=LOCAL_COLOR,
                                lw=1, label=f"safety radius {radius:g} m"))
        for i, name in enumerate(names):
            c = _agent_color(i)
            ax.plot(external[: k + 1, i, 0], external[: k + 1, i, 1], color=c, alpha=0.3, lw=1)
            ax.plot(external[k, i, 0], external[k, i, 1], "s", color=c, markersize=6, label=name)
        _mark_destination(ax, goal)
        ax.set_title(f"t = {t[k]:.2f} s")
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7, loc="best")
    return _finish(fig, "Snapshots of the local and external UAVs", record, caption)


def fig5_trajectories(record: SimulationRecord, scenario: int = 0, caption: str | None = None) -> Figure:
    """Fig. 5: full planar trajectories (start ``^``, end ``o``), local UAV red, destination black."""
    _check_record(record, scenario)
    local, external, goal = _positions(record, scenario)
    fig = _new_figure((6.4, 5.6))
    ax = fig.add_subplot()
    ax.plot(local[:, 0], local[:, 1], color=LOCAL_COLOR, lw=2, label="local UAV")
    ax.plot(local[0, 0], local[0, 1], "^", color=LOCAL_COLOR, markersize=8)
    ax.plot(local[-1, 0], local[-1, 1], "o", color=LOCAL_COLOR, markersize=7)
    for i, name in enumerate(agent_names(record)):
        c = _agent_color(i)
        ax.plot(external[:, i, 0], external[:, i, 1], color=c, lw=1.5, label=name)
        ax.plot(external[0, i, 0], external[0, i, 1], "^", color=c, markersize=7)
        ax.plot(external[-1, i, 0], external[-1, i, 1], "o", color=c, markersize=6)
    _mark_destination(ax, goal)
    ax.plot([], [], "^", color="black", label="start")
    ax.plot([], [], "o", color="black", label="end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _finish(fig, "Trajectories", record, caption)


def fig6a_estimates(record: SimulationRecord, scenario: int = 0, caption: str | None = None) -> Figure:
    """Fig. 6a: true (solid) and estimated (dashed) ``x(t)``, ``y(t)`` of each external agent."""
    _check_record(record, scenario)
    t = _np(record.t)
    ix = list(record.position_indices[:2])
    z = _np(record.z[:, scenario][..., ix])
    zhat = _np(record.zhat[:, scenario][..., ix])
    names = agent_names(record)
    n = len(names)
    fig = _new_figure((9.0, 1.9 * n + 1.0))
    axes = fig.subplots(n, 2, squeeze=False, sharex=True)
    for i, name in enumerate(names):
        c = _agent_color(i)
        for j, axis in enumerate("xy"):
            ax = axes[i, j]
            ax.plot(t, z[:, i, j], color=c, lw=1.5, label="true")
            ax.plot(t, zhat[:, i, j], color=c, lw=1.5, ls="--", label="estimate")
            ax.set_ylabel(f"{name} {axis} [m]")
            ax.grid(alpha=0.3)
        if i == 0:
            axes[0, 0].legend(fontsize=7, loc="best")  # the same solid / dashed key for every row
    for j in range(2):
        axes[-1, j].set_xlabel("t [s]")
    axes[0, 0].set_title("x position")
    axes[0, 1].set_title("y position")
    return _finish(fig, "True vs estimated external positions", record, caption)


def _per_agent_plot(
    record: SimulationRecord,
    scenario: int,
    values: torch.Tensor,
    title: str,
    ylabel: str,
    caption: str | None,
    extra: Callable[[Axes], None] | None = None,
) -> Figure:
    t = _np(record.t)
    v = _np(values[:, scenario])
    fig = _new_figure((7.0, 4.2))
    ax = fig.add_subplot()
    for i, name in enumerate(agent_names(record)):
        ax.plot(t, v[:, i], color=_agent_color(i), lw=1.5, label=name)
    if extra is not None:
        extra(ax)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _finish(fig, title, record, caption)


def fig7_weights(record: SimulationRecord, scenario: int = 0, caption: str | None = None) -> Figure:
    """Fig. 7: Frobenius norm ``|W_i|`` of each observer's adaptive weights over time."""
    _check_record(record, scenario)
    return _per_agent_plot(record, scenario, record.weight_norm, "Observer weight norms", "|W_i| [-]", caption)


def fig8_tracking(record: SimulationRecord, scenario: int = 0, caption: str | None = None) -> Figure:
    """Fig. 8: local position ``x(t)``, ``y(t)`` (solid) and the desired values (dashed)."""
    _check_record(record, scenario)
    t = _np(record.t)
    local, _, goal = _positions(record, scenario)
    fig = _new_figure((7.0, 5.2))
    axes = fig.subplots(2, 1, sharex=True)
    for j, axis in enumerate("xy"):
        ax = axes[j]
        ax.plot(t, local[:, j], color=LOCAL_COLOR, lw=1.8, label=f"{axis} (local UAV)")
        ax.axhline(goal[j], color="black", ls="--", lw=1.2, label=f"{axis}_d (destination)")
        ax.set_ylabel(f"{axis} [m]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        ax.set_title(f"final error {local[-1, j] - goal[j]:+.3g} m", fontsize=9)
    axes[-1].set_xlabel("t [s]")
    return _finish(fig, "Tracking of the destination", record, caption)


def fig9_barriers(record: SimulationRecord, scenario: int = 0, caption: str | None = None) -> Figure:
    """Fig. 9: controller barrier ``h_est`` (estimates, margin) and true barrier ``h_true``."""
    _check_record(record, scenario)
    t = _np(record.t)
    h_est = _np(record.h_est[:, scenario])
    h_true = _np(record.h_true[:, scenario])
    fig = _new_figure((7.0, 5.6))
    axes = fig.subplots(2, 1, sharex=True)
    from ..barriers.library import barrier_unit

    unit = barrier_unit((record.meta or {}).get("barrier"))
    unit = f" [{unit}]" if unit else ""  # a distance for the position barriers; the full-state norms mix units
    for ax, h, label in (
        (axes[0], h_est, "controller barrier h_i (estimates and margin)"),
        (axes[1], h_true, "true barrier h_i (true states)"),
    ):
        for i, name in enumerate(agent_names(record)):
            ax.plot(t, h[:, i], color=_agent_color(i), lw=1.5, label=name)
        ax.axhline(0.0, color="black", lw=1.0)
        finite = h[np.isfinite(h)]
        low = f"min {finite.min():.3g}" if finite.size else "no finite value"
        ax.set_title(f"{label}: {low}", fontsize=9)
        ax.set_ylabel(f"h_i{unit}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("t [s]")
    return _finish(fig, "Barrier functions", record, caption)


def fig10_delta(record: SimulationRecord, scenario: int = 0, caption: str | None = None) -> Figure:
    """Fig. 10: CLF relaxation ``delta`` over time."""
    _check_record(record, scenario)
    t = _np(record.t)
    delta = _np(record.delta[:, scenario])
    fig = _new_figure((7.0, 3.8))
    ax = fig.add_subplot()
    ax.plot(t, delta, color="tab:blue", lw=1.5, label="delta")
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xlabel("t [s]")
    finite = np.abs(delta[np.isfinite(delta)])
    positive = finite[finite > 0]
    if positive.size and finite.max() > 100 * np.median(positive):
        ax.set_yscale("symlog", linthresh=max(float(np.median(positive)), 1e-6))
        _plain_ticks(ax)
        top = 2.0 * float(finite.max())  # room above the largest spike (autoscale clips it on a symlog axis)
        if float(np.nanmin(delta)) >= -1e-9 * float(finite.max()):
            ax.set_ylim(0.0, top)  # delta >= 0 up to round-off: no empty negative decades
        else:
            ax.set_ylim(top=top)
        ax.set_ylabel("delta [units of dV/dt]\n(symmetric log scale)")
    else:
        ax.set_ylabel("delta [units of dV/dt]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _finish(fig, "CLF relaxation", record, caption)


def fig_distances(record: SimulationRecord, scenario: int = 0, caption: str | None = None) -> Figure:
    """True local-external distance per agent against the safety radius (the collision check)."""
    _check_record(record, scenario)
    radius = safety_radius(record)
    d = _np(record.distance[:, scenario])
    hit = [agent_names(record)[i] for i in collided_agents(record, scenario)]

    def extra(ax: Axes) -> None:
        if radius is not None:
            ax.axhline(radius, color="black", ls="--", lw=1.2, label=f"safety radius {radius:g} m")
        ax.set_ylim(bottom=0.0)
        finite = d[np.isfinite(d)]
        verdict = f"collides with {', '.join(hit)}" if hit else "no collision"
        low = f"min {finite.min():.3g} m" if finite.size else "no finite distance"
        ax.set_title(f"{low}: {verdict}", fontsize=9)

    return _per_agent_plot(record, scenario, record.distance, "True distances to the external UAVs",
                           "distance [m]", caption, extra)


def _scenario_label(record: SimulationRecord, b: int) -> str:
    seeds = (record.meta or {}).get("seeds")
    seed = f", seed {seeds[b]}" if isinstance(seeds, Sequence) and len(seeds) == record.batch else ""
    return f"scenario {b}{seed}"


def fig5_trajectories_batch(record: SimulationRecord, caption: str | None = None) -> Figure:
    """Fig. 5 for every scenario of the batch: one trajectory panel per scenario (the first :data:`MAX_FACETS`),
    the panel title naming the scenario (``batch_index``) and the UAVs it collides with on the true states."""
    _check_record(record, 0)
    shown = min(record.batch, MAX_FACETS)
    cols = min(4, shown)
    rows = math.ceil(shown / cols)
    fig = _new_figure((3.4 * cols, 3.2 * rows + 0.6))
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    names = agent_names(record)
    for b, ax in enumerate(axes[:shown]):
        local, external, goal = _positions(record, b)
        ax.plot(local[:, 0], local[:, 1], color=LOCAL_COLOR, lw=1.6, label="local UAV")
        ax.plot(local[0, 0], local[0, 1], "^", color=LOCAL_COLOR, markersize=6)
        for i, name in enumerate(names):
            ax.plot(external[:, i, 0], external[:, i, 1], color=_agent_color(i), lw=1.0, label=name)
            ax.plot(external[0, i, 0], external[0, i, 1], "^", color=_agent_color(i), markersize=5)
        _mark_destination(ax, goal)
        hit = [names[i] for i in collided_agents(record, b)]
        ax.set_title(f"{_scenario_label(record, b)}: " + (f"collides with {', '.join(hit)}" if hit else
                                                          "no collision"), fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
    for ax in axes[shown:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=6, loc="best")
    more = f", the first {shown} of {record.batch} scenarios" if shown < record.batch else ""
    return _finish(fig, f"Trajectories of the batch ({record.batch} scenarios{more})", record, caption)


def fig_distances_batch(record: SimulationRecord, caption: str | None = None) -> Figure:
    """Every scenario's smallest true distance to any external UAV over time (one line per scenario), against
    the safety radius; the scenarios that collide are named in the title."""
    _check_record(record, 0)
    t = _np(record.t)
    d = _np(record.distance)  # (K, B, N)
    closest = np.min(np.where(np.isfinite(d), d, np.inf), axis=2)  # (K, B)
    radius = safety_radius(record)
    fig = _new_figure((7.0, 4.2))
    ax = fig.add_subplot()
    cmap = ["tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:gray", "tab:olive",
            "tab:cyan", "tab:red"]
    for b in range(record.batch):
        label = _scenario_label(record, b) if record.batch <= 10 else None
        ax.plot(t, closest[:, b], color=cmap[b % len(cmap)], lw=1.0, alpha=0.8, label=label)
    if radius is not None:
        ax.axhline(radius, color="black", ls="--", lw=1.2, label=f"safety radius {radius:g} m")
    ax.set_ylim(bottom=0.0)
    hit = [b for b in range(record.batch) if collided_agents(record, b)]
    verdict = (f"{len(hit)} of {record.batch} scenarios collide: " + ", ".join(str(b) for b in hit[:12])
               + (" ..." if len(hit) > 12 else "")) if hit else f"none of the {record.batch} scenarios collides"
    ax.set_title(verdict, fontsize=9)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("smallest true distance to an external UAV [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _finish(fig, "True distances of the batch", record, caption)


BATCH_FIGURES: dict[str, Callable[..., Figure]] = {
    "fig5_trajectories_batch": fig5_trajectories_batch,
    "fig_distances_batch": fig_distances_batch,
}


def has_bounds(record: SimulationRecord) -> bool:
    """Whether the run recorded the robust modes' error bounds (``raicbf``, ``rcbf``)."""
    return record.bound_v is not None and bool(torch.isfinite(record.bound_a).any())


def fig_bounds(record: SimulationRecord, scenario: int = 0, caption: str | None = None) -> Figure:
    """The robust modes' error bounds beside the true errors they bound, per agent: external velocity
    (``|v - vhat|`` against ``eps_v``) and acceleration (``|a - ahat|`` against ``eps_a``)."""
    _check_record(record, scenario)
    if not has_bounds(record):
        raise ValueError("this run recorded no error bounds (only modes raicbf and rcbf do)")
    t = _np(record.t)
    fig = _new_figure((8.0, 5.6))
    axes = fig.subplots(2, 1, sharex=True)
    for ax, bound, err, label in ((axes[0], record.bound_v, record.error_v, "velocity error [m/s]"),
                                  (axes[1], record.bound_a, record.error_a, "acceleration error [m/s^2]")):
        b, e = _np(bound[:, scenario]), _np(err[:, scenario])
        for i, name in enumerate(agent_names(record)):
            ax.plot(t, b[:, i], color=_agent_color(i), lw=1.4, label=f"{name} bound")
            ax.plot(t, e[:, i], color=_agent_color(i), lw=0.9, ls=":", label=f"{name} true error")
        held = float(np.mean(e <= b + 1e-9))
        ax.set_ylabel(label)
        ax.set_yscale("symlog", linthresh=1e-3)
        _plain_ticks(ax)
        ax.grid(alpha=0.3)
        ax.set_title(f"bound holds in {100 * held:.2f}% of the recorded samples", fontsize=9)
    axes[0].legend(fontsize=6, ncol=2, loc="upper right")
    axes[1].set_xlabel("t [s]")
    return _finish(fig, "Error bounds of the robust rows against the true errors", record, caption)


def has_sensor_estimates(record: SimulationRecord) -> bool:
    """Whether the run recorded the robust rows' estimated positions (a robust mode with a real sensor)."""
    return record.bound_p is not None and bool(torch.isfinite(record.bound_p).any())


ESTIMATOR_COLORS = {"difference": "tab:orange", "kalman": "tab:green", "observer": "tab:blue"}


def _measured_positions(record: SimulationRecord, b: int, i: int) -> np.ndarray | None:
    """``(K, k)`` the positions the held samples of agent ``i`` in scenario ``b`` measure (``M y`` with
    ``M C`` the position rows of the identity); ``None`` when nothing was recorded or ``C`` does not measure them."""
    if record.y is None:
        return None
    y = _np(record.y[:, b, i])
    C = (record.meta or {}).get("C")
    pos = list(record.position_indices)
    if C is None:
        return y[:, : len(pos)]
    C = np.asarray(C, dtype=float)
    E = np.eye(C.shape[1])[pos]
    M = E @ np.linalg.pinv(C)
    return y @ M.T if np.allclose(M @ C, E, atol=1e-9) else None


def fig_sensor(record: SimulationRecord, scenario: int = 0, caption: str | None = None,
               agent: int | None = None) -> Figure:
    """The external agent that came closest to the local one (or ``agent``): its true position, velocity and
    acceleration (x and y), the samples the controller held, each recorded estimator's estimate, and the band of
    the rows' bound around the rows' estimate (``+- eps`` on each coordinate encloses the true value wherever the
    bound on the vector held)."""
    _check_record(record, scenario)
    if not has_sensor_estimates(record):
        raise ValueError("this run recorded no estimated positions (a robust mode with a real sensor records them)")
    b = scenario
    i = int(np.argmin(_np(record.distance[:, b]).min(0))) if agent is None else int(agent)
    name = agent_names(record)[i]
    t = _np(record.t)
    pos = list(record.position_indices)
    vel = [j for j in range(record.z.shape[-1]) if j not in pos]
    meta = record.meta or {}
    rows_name = meta.get("estimator") or "rows"
    truth = {"position": _np(record.z[:, b, i][:, pos]), "velocity": _np(record.z[:, b, i][:, vel]),
             "acceleration": _np(record.a_true[:, b, i])}
    estimates = {rows_name: {"position": record.p_hat, "velocity": record.v_hat, "acceleration": record.a_hat}}
    for other, fields in record.estimators.items():
        estimates[other] = {"position": fields["p_hat"], "velocity": fields["v_hat"], "acceleration": fields["a_hat"]}
    bounds = {"position": record.bound_p, "velocity": record.bound_v, "acceleration": record.bound_a}
    units = {"position": "m", "velocity": "m/s", "acceleration": "m/s^2"}
    measured = _measured_positions(record, b, i)
    fig = _new_figure((11.0, 7.6))
    axes = fig.subplots(3, 2, sharex=True)
    for row, quantity in enumerate(("position", "velocity", "acceleration")):
        band = _np(bounds[quantity][:, b, i])
        mid = _np(estimates[rows_name][quantity][:, b, i])
        for col, axis in enumerate("xy"):
            ax = axes[row, col]
            ax.fill_between(t, mid[:, col] - band, mid[:, col] + band, color="tab:blue", alpha=0.15, lw=0,
                            label=f"{rows_name} +- bound")
            if quantity == "position" and measured is not None:
                ax.plot(t, measured[:, col], ".", color="0.55", ms=1.5, label="held samples")
            ax.plot(t, truth[quantity][:, col], color="black", lw=1.2, label="true")
            for est, values in estimates.items():
                ax.plot(t, _np(values[quantity][:, b, i])[:, col], lw=0.9, color=ESTIMATOR_COLORS.get(est, "tab:red"),
                        ls="-" if est == rows_name else "--", label=est)
            ax.set_ylabel(f"{quantity} {axis} [{units[quantity]}]")
            ax.grid(alpha=0.3)
    held = {q: float(np.mean(_np(getattr(record, f"error_{q[0]}")[:, b, i]) <= _np(bounds[q][:, b, i]) + 1e-9))
            for q in bounds}
    axes[0, 0].set_title(f"{name}; bounds held in " + ", ".join(f"{100 * v:.1f} % ({q})" for q, v in held.items())
                         + " of the recorded samples", fontsize=8, loc="left")
    axes[0, 1].legend(fontsize=6, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    sensor = meta.get("sensor")
    return _finish(fig, "Samples, estimates and bounds" + (f" ({sensor})" if sensor else ""), record,
                   caption)


FIGURES: dict[str, Callable[..., Figure]] = {
    "fig4_snapshots": fig4_snapshots,
    "fig5_trajectories": fig5_trajectories,
    "fig6a_estimates": fig6a_estimates,
    "fig7_weights": fig7_weights,
    "fig8_tracking": fig8_tracking,
    "fig9_barriers": fig9_barriers,
    "fig10_delta": fig10_delta,
    "fig_distances": fig_distances,
}
FIGURE_NAMES: tuple[str, ...] = tuple(FIGURES)


def _mode_label(mode: str) -> str:
    return MODE_LABELS.get(mode, mode)


def fig11_comparison(
    records: Mapping[str, SimulationRecord],
    scenario: int = 0,
    caption: str | None = None,
) -> Figure:
    """Fig. 11: one column per mode (``records`` key, e.g. ``none``, ``cbf``, ``aicbf``).

    Rows: ``x(t)`` and ``y(t)`` of the local UAV (red) and the external UAVs, the
    destination dashed; ``x`` markers and a shaded band where the **true** distance is
    below the safety radius. Column titles state the outcome from the record
    (``collides with UAV-1`` or ``no collision``).
    """
    if not isinstance(records, Mapping) or not records:
        raise ConfigError("fig11_comparison needs a non-empty dict mode -> SimulationRecord")
    for record in records.values():
        _check_record(record, scenario)
    cols = len(records)
    fig = _new_figure((4.4 * cols, 6.0))
    axes = fig.subplots(2, cols, squeeze=False, sharex="col", sharey="row")
    for c, (mode, record) in enumerate(records.items()):
        t = _np(record.t)
        local, external, goal = _positions(record, scenario)
        names = agent_names(record)
        mask = _collision_mask(record, scenario)
        hit = [names[i] for i in np.flatnonzero(mask.any(axis=0))]
        any_hit = mask.any(axis=1)
        for j, axis in enumerate("xy"):
            ax = axes[j, c]
            ax.plot(t, local[:, j], color=LOCAL_COLOR, lw=1.8, label="local UAV")
            for i, name in enumerate(names):
                ax.plot(t, external[:, i, j], color=_agent_color(i), lw=1.2, label=name)
                if mask[:, i].any():
                    ax.plot(t[mask[:, i]], external[mask[:, i], i, j], "x", color="black", markersize=5)
            if any_hit.any():
                ax.plot(t[any_hit], local[any_hit, j], "x", color="black", markersize=5)
                edges = np.flatnonzero(np.diff(np.concatenate([[0], any_hit.astype(np.int8), [0]])))
                for start, stop in zip(edges[::2], edges[1::2], strict=True):
                    ax.axvspan(t[start], t[min(stop, len(t) - 1)], color="tab:red", alpha=0.12, lw=0)
            ax.axhline(goal[j], color="black", ls="--", lw=1.0, label=f"{axis}_d (destination)")
            ax.set_ylabel(f"{axis} [m]")
            ax.grid(alpha=0.3)
        axes[-1, c].set_xlabel("t [s]")
        verdict = f"collides with {', '.join(hit)}" if hit else "no collision"
        axes[0, c].set_title(f"{_mode_label(str(mode))}: {verdict}", fontsize=10)
    axes[0, 0].plot([], [], "x", color="black", label="collision (true distance)")
    axes[0, 0].legend(fontsize=7, loc="best")
    first = next(iter(records.values()))
    scenario_name = (first.meta or {}).get("scenario")
    fig.suptitle(f"Comparison of the modes ({scenario_name})" if scenario_name else "Comparison of the modes")
    _add_caption(fig, caption)
    return fig


PNG_COMPRESS_LEVEL = 1
"""zlib level of the PNG files: the fastest, files within a few per cent of the default level's size."""


def png_bytes(fig: Figure, dpi: int = DPI) -> bytes:
    """``fig`` as PNG bytes (RGB): drawn once on its Agg canvas, the layout included, then encoded.

    The same pixels as ``fig.savefig(..., format="png")``, which draws the figure twice (once to lay it out,
    once to render) and compresses harder."""
    from PIL import Image

    fig.set_dpi(dpi)
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    buffer = io.BytesIO()
    Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3]).save(buffer, format="png",
                                                                     compress_level=PNG_COMPRESS_LEVEL)
    return buffer.getvalue()


def save_figure(fig: Figure, path: str | Path, dpi: int = DPI) -> Path:
    """Write ``fig`` as a PNG at ``path`` (parent folders created; :func:`png_bytes`) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(png_bytes(fig, dpi))
    return path


def save_figures(
    record: SimulationRecord,
    out_dir: str | Path,
    scenario: int = 0,
    captions: dict[str, str] | None = None,
) -> dict[str, Path]:
    """Write every single-run figure of :data:`FIGURE_NAMES` as ``out_dir/<name>.png``.

    Args:
        record: the run; ``scenario`` selects which of its ``B`` scenarios is drawn.
        out_dir: output folder (created).
        captions: optional caption per figure name (e.g. ``{"fig9_barriers": "..."}``);
            a ``fig11_comparison`` entry is accepted and left to :func:`save_comparison`.

    Returns:
        ``{name: path}`` in the order of :data:`FIGURE_NAMES` (then ``fig_bounds`` for the robust modes and
        the batch figures when ``B > 1``).
    """
    _check_record(record, scenario)
    captions = dict(captions or {})
    unknown = sorted(set(captions) - set(FIGURE_NAMES) - set(BATCH_FIGURES) - {COMPARISON_NAME, "fig_bounds",
                                                                                 "fig_sensor"})
    if unknown:
        warnings.warn(f"captions for unknown figures {unknown} are ignored; known: {list(FIGURE_NAMES)}",
                      stacklevel=2)
    out_dir = Path(out_dir)
    paths: dict[str, Path] = {}
    for name, build in FIGURES.items():
        fig = build(record, scenario, caption=captions.get(name))
        paths[name] = save_figure(fig, out_dir / f"{name}.png")
    if has_bounds(record):
        paths["fig_bounds"] = save_figure(fig_bounds(record, scenario, caption=captions.get("fig_bounds")),
                                          out_dir / "fig_bounds.png")
    if has_sensor_estimates(record):
        paths["fig_sensor"] = save_figure(fig_sensor(record, scenario, caption=captions.get("fig_sensor")),
                                          out_dir / "fig_sensor.png")
    if record.batch > 1:
        for name, build in BATCH_FIGURES.items():
            paths[name] = save_figure(build(record, caption=captions.get(name)), out_dir / f"{name}.png")
    return paths


def save_comparison(
    records: Mapping[str, SimulationRecord],
    out_dir: str | Path,
    scenario: int = 0,
    caption: str | None = None,
) -> Path:
    """Write :func:`fig11_comparison` as ``out_dir/fig11_comparison.png`` and return the path."""
    fig = fig11_comparison(records, scenario, caption=caption)
    return save_figure(fig, Path(out_dir) / f"{COMPARISON_NAME}.png")
