"""TensorBoard event files of a closed-loop run, through ``torch.utils.tensorboard``.

:func:`write_tensorboard` logs scenario ``b`` of a
:class:`~aicbf_torch.sim.record.SimulationRecord` with ``global_step`` = sample index
``k`` (``record.t[k]`` is its time). Agent indices ``i`` in tags are **1-based**, as in
the paper (``agent_1`` is UAV-1); input components ``j`` are 1-based too (``u/1`` is
``u_1``). Tags (stable):

Scalars, one value per sample:

==================================  ==========================================================
``estimation_error/agent_{i}``      ``|z_i - zhat_i|``, full state
``estimation_error_position/agent_{i}``  ``|p_i - phat_i|``, positions only
``weight_norm/agent_{i}``           ``|W_i|`` (Frobenius norm of the adaptive weights)
``barrier_est/agent_{i}``           ``h_i`` the controller used (estimates and margin)
``barrier_true/agent_{i}``          ``h_i`` on true states (margin 0)
``margin/agent_{i}``                estimation margin ``|ytilde_i| / sqrt(gamma)``
``distance/agent_{i}``              true local-external position distance
``delta``                           CLF relaxation
``u/{j}``, ``u_nom/{j}``            applied and nominal input components
``tracking_error/x``, ``/y``        local position minus destination, per axis
``tracking_error/norm``             norm of the position tracking error
``qp_status``                       :class:`aicbf_torch.control.QPStatus` code (0 = optimal)
==================================  ==========================================================

Histograms ``weights/agent_{i}``: the flattened adaptive parameters of observer ``i`` at
each ``record.weight_t`` snapshot (step = nearest sample index).

Images ``figures/<name>``: the PNG files passed in ``figures`` (``{name: path}``, e.g.
the return value of :func:`aicbf_torch.logging.save_figures`), at step 0.

Text ``run/meta``: ``record.meta`` as JSON, at step 0.

HParams: with ``hparams``, :meth:`SummaryWriter.add_hparams` writes into the same log
dir (``run_name="."``), so the HParams dashboard lists the run; ``metrics`` keys become
scalar tags of their own at step 0 and must not repeat a tag above (e.g. use
``summary/min_true_distance``).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from tensorboard.compat.proto.summary_pb2 import Summary
from torch.utils.tensorboard import SummaryWriter

from ..exceptions import ConfigError
from ..sim.record import SimulationRecord
from .figures import _check_record

__all__ = ["scalar_tags", "write_tensorboard"]

_PER_AGENT = (
    "estimation_error",
    "estimation_error_position",
    "weight_norm",
    "barrier_est",
    "barrier_true",
    "margin",
    "distance",
)


def scalar_tags(n_agents: int, n_inputs: int = 2) -> list[str]:
    """The scalar tags :func:`write_tensorboard` writes for ``n_agents`` agents and ``n_inputs`` inputs."""
    tags = [f"{group}/agent_{i + 1}" for group in _PER_AGENT for i in range(n_agents)]
    tags.append("delta")
    tags += [f"u/{j + 1}" for j in range(n_inputs)]
    tags += [f"u_nom/{j + 1}" for j in range(n_inputs)]
    tags += ["tracking_error/x", "tracking_error/y", "tracking_error/norm", "qp_status"]
    return tags


def _scalar_columns(record: SimulationRecord, b: int) -> dict[str, torch.Tensor]:
    """``{tag: (K,) float64 tensor}`` for scenario ``b``, in the order of :func:`scalar_tags`."""
    ix = list(record.position_indices[:2])

    def f64(value: torch.Tensor) -> torch.Tensor:
        return value.detach().to("cpu", torch.float64)

    z, zhat = f64(record.z[:, b]), f64(record.zhat[:, b])
    per_agent = {
        "estimation_error": torch.linalg.vector_norm(z - zhat, dim=-1),
        "estimation_error_position": torch.linalg.vector_norm(z[..., ix] - zhat[..., ix], dim=-1),
        "weight_norm": f64(record.weight_norm[:, b]),
        "barrier_est": f64(record.h_est[:, b]),
        "barrier_true": f64(record.h_true[:, b]),
        "margin": f64(record.margin[:, b]),
        "distance": f64(record.distance[:, b]),
    }
    columns: dict[str, torch.Tensor] = {}
    for group in _PER_AGENT:
        values = per_agent[group]
        for i in range(values.shape[1]):
            columns[f"{group}/agent_{i + 1}"] = values[:, i]
    columns["delta"] = f64(record.delta[:, b])
    u, u_nom = f64(record.u[:, b]), f64(record.u_nom[:, b])
    for j in range(u.shape[1]):
        columns[f"u/{j + 1}"] = u[:, j]
    if u_nom.shape == u.shape:
        for j in range(u_nom.shape[1]):
            columns[f"u_nom/{j + 1}"] = u_nom[:, j]
    err = f64(record.x[:, b, ix]) - f64(record.x_goal[b, ix])
    columns["tracking_error/x"] = err[:, 0]
    columns["tracking_error/y"] = err[:, 1]
    columns["tracking_error/norm"] = torch.linalg.vector_norm(err, dim=-1)
    columns["qp_status"] = f64(record.qp_status[:, b])
    if record.bound_v is not None and bool(torch.isfinite(record.bound_a[:, b]).any()):
        for group, values in (("bound_velocity", record.bound_v), ("error_velocity", record.error_v),
                              ("bound_acceleration", record.bound_a), ("error_acceleration", record.error_a),
                              ("row_worst_case_term", record.robust_term)):
            v = f64(values[:, b])
            for i in range(v.shape[1]):
                columns[f"robust/{group}/agent_{i + 1}"] = v[:, i]
    return columns


def _read_png(path: Path) -> np.ndarray:
    """``(H, W, 3)`` uint8 pixels of a PNG file."""
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"), dtype=np.uint8)


def _hparam_value(value: object) -> bool | int | float | str:
    if isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        return value.item()
    return json.dumps(value, default=str) if isinstance(value, (list, tuple, dict)) else str(value)


def _metric_values(metrics: Mapping[str, object]) -> dict[str, float]:
    out: dict[str, float] = {}
    for key, value in metrics.items():
        if isinstance(value, torch.Tensor) and value.numel() == 1:
            value = value.item()
        if isinstance(value, (bool, int, float)) and math.isfinite(float(value)):
            out[str(key)] = float(value)
        else:
            warnings.warn(f"hparams metric {key!r} = {value!r} is not a finite number and is left out",
                          stacklevel=3)
    return out


def write_tensorboard(
    record: SimulationRecord,
    log_dir: str | Path,
    figures: Mapping[str, str | Path] | None = None,
    scenario: int = 0,
    hparams: dict | None = None,
    metrics: dict | None = None,
) -> Path:
    """Write scenario ``scenario`` of ``record`` as TensorBoard events under ``log_dir``.

    Args:
        record: the run (``K`` samples, ``B`` scenarios, ``N`` agents; see the module
            docstring for the tags).
        log_dir: event-file folder (created); ``tensorboard --logdir`` on it or a parent.
        figures: ``{name: png_path}`` logged as images ``figures/<name>`` (HWC, RGB).
        scenario: which of the ``B`` scenarios to log.
        hparams: hyper-parameters for the HParams dashboard (values: bool, int, float,
            str; others are stored as strings).
        metrics: ``{tag: number}`` shown next to ``hparams``; used only with ``hparams``.

    Returns:
        ``log_dir`` as a :class:`~pathlib.Path`.

    Raises:
        ShapeError: ``scenario`` out of range or inconsistent record shapes.
        ConfigError: a figure file is missing.
    """
    _check_record(record, scenario)
    if figures:
        missing = [str(p) for p in figures.values() if not Path(p).is_file()]
        if missing:
            raise ConfigError(f"figure files not found: {missing}; pass the paths written by save_figures")
    if metrics is not None and hparams is None:
        warnings.warn("metrics without hparams are not written; pass hparams too", stacklevel=2)
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    columns = _scalar_columns(record, scenario)
    tags = list(columns)
    table = torch.stack(list(columns.values()), dim=1).tolist()
    with SummaryWriter(log_dir=str(log_dir)) as writer:
        file_writer = writer.file_writer
        for k, row in enumerate(table):
            values = [Summary.Value(tag=tag, simple_value=v) for tag, v in zip(tags, row, strict=True)]
            file_writer.add_summary(Summary(value=values), k)
        _write_histograms(writer, record, scenario)
        for name, path in (figures or {}).items():
            writer.add_image(f"figures/{name}", _read_png(Path(path)), global_step=0, dataformats="HWC")
        if record.meta:
            writer.add_text("run/meta", "```\n" + json.dumps(record.meta, indent=2, default=str) + "\n```", 0)
        if hparams is not None:
            writer.add_hparams(
                {str(k): _hparam_value(v) for k, v in hparams.items()},
                _metric_values(metrics or {}),
                run_name=".",
                global_step=0,
            )
        writer.flush()
    return log_dir


def _write_histograms(writer: SummaryWriter, record: SimulationRecord, b: int) -> None:
    weights = record.weights
    if weights.ndim != 4 or weights.shape[0] == 0 or weights.shape[-1] == 0:
        return
    if weights.shape[1] != record.batch or weights.shape[2] != record.n_agents:
        warnings.warn(f"record.weights has shape {tuple(weights.shape)}, not (S, B={record.batch}, "
                      f"N={record.n_agents}, P); weight histograms are left out", stacklevel=3)
        return
    t = record.t.detach().to("cpu", torch.float64)
    wt = record.weight_t.detach().to("cpu", torch.float64).reshape(-1)
    if wt.shape[0] != weights.shape[0]:
        warnings.warn(f"record.weight_t has {wt.shape[0]} times for {weights.shape[0]} weight snapshots; "
                      "weight histograms are left out", stacklevel=3)
        return
    hi = torch.searchsorted(t, wt).clamp(0, t.shape[0] - 1)
    lo = (hi - 1).clamp(min=0)
    steps = torch.where((wt - t[lo]).abs() <= (t[hi] - wt).abs(), lo, hi).tolist()
    w = weights[:, b].detach().to("cpu", torch.float64).numpy()
    for s, step in enumerate(steps):
        for i in range(w.shape[1]):
            values = w[s, i]
            values = values[np.isfinite(values)]
            if values.size:
                writer.add_histogram(f"weights/agent_{i + 1}", values, global_step=int(step))
