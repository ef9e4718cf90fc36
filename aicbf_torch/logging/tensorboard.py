"""TensorBoard event files of a closed-loop run, through ``torch.utils.tensorboard``.

**Time axis.** Every event's ``step`` is the **simulated time in milliseconds**
(``step = round(1000 t)``, :func:`time_step`), so TensorBoard's *Step* axis reads simulated
milliseconds (10 ms apart at ``dt = 0.01``); every event's wall time is the run's start plus
the simulated time, so the *Relative* axis reads simulated seconds.

**Live.** :class:`LiveEvents` writes the samples while the run goes on (the closed loop calls it
every ``flush_every`` steps, default :data:`FLUSH_EVERY`) and flushes them to disk, so
``tensorboard --logdir`` shows a long run as it progresses; :func:`write_tensorboard` writes a
finished record at once.

External agents are **UAV-1 ... UAV-N** in tags (``distance/UAV-1`` is the first external
agent, index 0 of ``summary.json``'s lists); input components ``j`` are 1-based (``u/1`` is
``u_1``). Tags (stable):

Scalars, one value per recorded sample:

==================================  ==========================================================
``estimation_error/UAV-{i}``        ``|z_i - zhat_i|``, full state
``estimation_error_position/UAV-{i}``  ``|p_i - phat_i|``, positions only
``weight_norm/UAV-{i}``             ``|W_i|`` (Frobenius norm of the adaptive weights)
``barrier_est/UAV-{i}``             ``h_i`` the controller used (estimates and margin)
``barrier_true/UAV-{i}``            ``h_i`` on true states (margin 0)
``margin/UAV-{i}``                  estimation margin ``|ytilde_i| / sqrt(gamma)``
``distance/UAV-{i}``                true local-external position distance [m]
``delta``                           CLF relaxation
``u/{j}``, ``u_nom/{j}``            applied and nominal input components
``tracking_error/x``, ``/y``        local position minus destination, per axis [m]
``tracking_error/norm``             norm of the position tracking error [m]
``qp_status``                       :class:`aicbf_torch.control.QPStatus` code (0 = optimal)
==================================  ==========================================================

The robust modes add ``robust/<bound>/UAV-{i}``.

Histograms ``weights/UAV-{i}``: the flattened adaptive parameters of observer ``i`` at each
``record.weight_t`` snapshot.

Images ``figures/<name>``: the PNG files passed in ``figures`` (``{name: path}``, e.g. the
return value of :func:`aicbf_torch.logging.save_figures`), stored as they are, at step 0.

Text ``run/meta``: ``record.meta`` as JSON, at step 0.

HParams: with ``hparams``, the HParams dashboard lists the run (written into the same log dir).
TensorBoard keeps numeric hparams as 64-bit floats (an integer would read ``64.000``), so
integers and booleans are written as text (``64``, ``true``); floats stay numbers. ``metrics``
keys become scalar tags of their own at step 0 and must not repeat a tag above (e.g. use
``summary/min_true_distance``).
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from ..exceptions import ConfigError
from ..sim.record import SimulationRecord
from .figures import _check_record

__all__ = ["FLUSH_EVERY", "EventLog", "LiveEvents", "scalar_tags", "time_step", "write_tensorboard"]

FLUSH_EVERY = 100
"""Default number of control steps between two writes (and flushes) of the live events (1 s at ``dt = 0.01``)."""

_PER_AGENT = (
    "estimation_error",
    "estimation_error_position",
    "weight_norm",
    "barrier_est",
    "barrier_true",
    "margin",
    "distance",
)


def checked_flush_every(flush_every: object) -> int:
    """``flush_every`` (control steps between two writes of live events), refused unless a positive integer."""
    if isinstance(flush_every, bool) or not isinstance(flush_every, int) or flush_every < 1:
        raise ConfigError(f"the TensorBoard flush interval must be a positive number of steps, got "
                          f"{flush_every!r}; e.g. {FLUSH_EVERY}")
    return flush_every


def time_step(t: float) -> int:
    """The TensorBoard ``step`` of simulated time ``t`` [s]: ``round(1000 t)``, simulated milliseconds."""
    return int(round(1000.0 * float(t)))


def _agent(i: int) -> str:
    return f"UAV-{i + 1}"


def scalar_tags(n_agents: int, n_inputs: int = 2) -> list[str]:
    """The scalar tags :func:`write_tensorboard` writes for ``n_agents`` agents and ``n_inputs`` inputs."""
    tags = [f"{group}/{_agent(i)}" for group in _PER_AGENT for i in range(n_agents)]
    tags.append("delta")
    tags += [f"u/{j + 1}" for j in range(n_inputs)]
    tags += [f"u_nom/{j + 1}" for j in range(n_inputs)]
    tags += ["tracking_error/x", "tracking_error/y", "tracking_error/norm", "qp_status"]
    return tags


def _scalar_columns(record: SimulationRecord | SimpleNamespace, b: int,
                    measurements: bool = False) -> dict[str, torch.Tensor]:
    """``{tag: (K,) float64 tensor}`` for scenario ``b``, in the order of :func:`scalar_tags` (then the sensor's
    tags where ``measurements``: ``sensor/measured/UAV-i/y<j>`` the held samples, ``sensor/true/UAV-i/y<j>`` the
    true outputs ``C z``; and, in the robust modes with a real sensor, ``robust/bound_position``,
    ``robust/error_position``, ``robust/estimate/UAV-i/<axis>`` and the other estimators' bounds and errors).

    ``record`` is a :class:`SimulationRecord` or any object with its per-sample fields
    (``(K, B, ...)``), ``x_goal`` and ``position_indices``."""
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
            columns[f"{group}/{_agent(i)}"] = values[:, i]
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
    bound_v = getattr(record, "bound_v", None)
    if bound_v is not None and bool(torch.isfinite(record.bound_a[:, b]).any()):
        for group, values in (("bound_velocity", bound_v), ("error_velocity", record.error_v),
                              ("bound_acceleration", record.bound_a), ("error_acceleration", record.error_a),
                              ("row_worst_case_term", record.robust_term)):
            v = f64(values[:, b])
            for i in range(v.shape[1]):
                columns[f"robust/{group}/{_agent(i)}"] = v[:, i]
    y = getattr(record, "y", None)
    if measurements and y is not None:
        held = f64(y[:, b])  # (K, N, p)
        C = (getattr(record, "meta", None) or {}).get("C")
        true_y = z @ torch.tensor(C, dtype=torch.float64).T if C is not None else z[..., ix]
        for i in range(held.shape[1]):
            for j in range(held.shape[2]):
                columns[f"sensor/measured/{_agent(i)}/y{j + 1}"] = held[:, i, j]
            for j in range(true_y.shape[2]):
                columns[f"sensor/true/{_agent(i)}/y{j + 1}"] = true_y[:, i, j]
    bound_p = getattr(record, "bound_p", None)
    if bound_p is not None and bool(torch.isfinite(bound_p[:, b]).any()):
        for group, values in (("bound_position", bound_p), ("error_position", record.error_p)):
            v = f64(values[:, b])
            for i in range(v.shape[1]):
                columns[f"robust/{group}/{_agent(i)}"] = v[:, i]
        p_hat = f64(record.p_hat[:, b])
        for i in range(p_hat.shape[1]):
            for j, axis in enumerate("xy"[: p_hat.shape[2]]):
                columns[f"robust/estimate/{_agent(i)}/{axis}"] = p_hat[:, i, j]
        vel = [j for j in range(z.shape[-1]) if j not in ix]
        for name, fields in (getattr(record, "estimators", None) or {}).items():
            for quantity, truth in (("position", z[..., ix]), ("velocity", z[..., vel])):
                key = {"position": "p_hat", "velocity": "v_hat"}[quantity]
                err = torch.linalg.vector_norm(f64(fields[key][:, b]) - truth, dim=-1)
                bound = f64(fields[f"bound_{quantity[0]}"][:, b])
                for i in range(err.shape[1]):
                    columns[f"estimators/{name}/error_{quantity}/{_agent(i)}"] = err[:, i]
                    columns[f"estimators/{name}/bound_{quantity}/{_agent(i)}"] = bound[:, i]
    return columns


def _real_sensor(record: SimulationRecord) -> bool:
    return (record.meta or {}).get("sensor", "perfect sensor") != "perfect sensor"


def _hparam_value(value: object) -> bool | int | float | str:
    """What TensorBoard's HParams keeps of ``value``: integers and booleans as text (TensorBoard's numbers are
    floats: 64 would read 64.000), floats as numbers, lists and dicts as JSON."""
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, (float, str)):
        return value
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


class EventLog:
    """One run's event file under ``log_dir``, open until :meth:`close` (one writer for every event).

    ``origin``: the wall time [s since the epoch] of simulated time 0 (default: now); an event at simulated
    time ``t`` carries wall time ``origin + t`` and step :func:`time_step` ``(t)``.
    """

    def __init__(self, log_dir: str | Path, origin: float | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.origin = time.time() if origin is None else float(origin)
        self.writer = SummaryWriter(log_dir=str(self.log_dir), max_queue=1000, flush_secs=3600)
        self.last_step = -1

    def scalars(self, times: Sequence[float], columns: Mapping[str, torch.Tensor]) -> None:
        """Write ``columns`` (``{tag: (K,)}``) at the simulated ``times`` (``K`` values) [s]."""
        from tensorboard.compat.proto.summary_pb2 import Summary

        tags = list(columns)
        if not tags or not len(times):
            return
        table = torch.stack([columns[tag] for tag in tags], dim=1).tolist()
        file_writer = self.writer.file_writer
        for t, row in zip(times, table, strict=True):
            step = time_step(t)
            values = [Summary.Value(tag=tag, simple_value=v) for tag, v in zip(tags, row, strict=True)]
            file_writer.add_summary(Summary(value=values), step, self.origin + float(t))
            self.last_step = step

    def histograms(self, record: SimulationRecord, b: int) -> None:
        """The weight snapshots of scenario ``b`` as histograms ``weights/UAV-{i}``."""
        weights = record.weights
        if weights.ndim != 4 or weights.shape[0] == 0 or weights.shape[-1] == 0:
            return
        if weights.shape[1] != record.batch or weights.shape[2] != record.n_agents:
            warnings.warn(f"record.weights has shape {tuple(weights.shape)}, not (S, B={record.batch}, "
                          f"N={record.n_agents}, P); weight histograms are left out", stacklevel=3)
            return
        wt = record.weight_t.detach().to("cpu", torch.float64).reshape(-1).tolist()
        if len(wt) != weights.shape[0]:
            warnings.warn(f"record.weight_t has {len(wt)} times for {weights.shape[0]} weight snapshots; "
                          "weight histograms are left out", stacklevel=3)
            return
        w = weights[:, b].detach().to("cpu", torch.float64).numpy()
        for s, t in enumerate(wt):
            for i in range(w.shape[1]):
                values = w[s, i]
                values = values[np.isfinite(values)]
                if values.size:
                    self.writer.add_histogram(f"weights/{_agent(i)}", values, global_step=time_step(t),
                                              walltime=self.origin + t)

    def images(self, figures: Mapping[str, str | Path]) -> None:
        """The PNG files ``{name: path}`` as images ``figures/<name>`` at step 0, their bytes as they are."""
        from PIL import Image
        from tensorboard.compat.proto.summary_pb2 import Summary

        for name, path in figures.items():
            data = Path(path).read_bytes()
            with Image.open(path) as image:
                width, height = image.size
            png = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=data)
            self.writer.file_writer.add_summary(Summary(value=[Summary.Value(tag=f"figures/{name}", image=png)]),
                                                0, self.origin)

    def meta(self, meta: Mapping[str, object]) -> None:
        """``meta`` as JSON text ``run/meta`` at step 0."""
        if meta:
            self.writer.add_text("run/meta", "```\n" + json.dumps(meta, indent=2, default=str) + "\n```", 0,
                                 walltime=self.origin)

    def hparams(self, hparams: Mapping[str, object], metrics: Mapping[str, object] | None = None) -> None:
        """``hparams`` (and ``metrics``) for the HParams dashboard, into this log dir."""
        from torch.utils.tensorboard.summary import hparams as hparams_summary

        values = _metric_values(metrics or {})
        exp, ssi, sei = hparams_summary({str(k): _hparam_value(v) for k, v in hparams.items()}, values)
        file_writer = self.writer.file_writer
        for summary in (exp, ssi, sei):
            file_writer.add_summary(summary, 0, self.origin)
        for key, value in values.items():
            self.writer.add_scalar(key, value, 0, walltime=self.origin)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()


def _check_inputs(figures: Mapping[str, str | Path] | None, hparams: dict | None, metrics: dict | None) -> None:
    if figures:
        missing = [str(p) for p in figures.values() if not Path(p).is_file()]
        if missing:
            raise ConfigError(f"figure files not found: {missing}; pass the paths written by save_figures")
    if metrics is not None and hparams is None:
        warnings.warn("metrics without hparams are not written; pass hparams too", stacklevel=3)


def _finish(log: EventLog, record: SimulationRecord, b: int, figures: Mapping[str, str | Path] | None,
            hparams: dict | None, metrics: dict | None) -> None:
    log.histograms(record, b)
    log.images(figures or {})
    log.meta(record.meta or {})
    if hparams is not None:
        log.hparams(hparams, metrics)


def write_tensorboard(
    record: SimulationRecord,
    log_dir: str | Path,
    figures: Mapping[str, str | Path] | None = None,
    scenario: int = 0,
    hparams: dict | None = None,
    metrics: dict | None = None,
) -> Path:
    """Write scenario ``scenario`` of a finished ``record`` as TensorBoard events under ``log_dir``.

    Args:
        record: the run (``K`` samples, ``B`` scenarios, ``N`` agents; see the module
            docstring for the tags and the time axis).
        log_dir: event-file folder (created); ``tensorboard --logdir`` on it or a parent.
        figures: ``{name: png_path}`` logged as images ``figures/<name>``.
        scenario: which of the ``B`` scenarios to log.
        hparams: hyper-parameters for the HParams dashboard (integers and booleans are
            written as text, floats as numbers, others as strings).
        metrics: ``{tag: number}`` shown next to ``hparams``; used only with ``hparams``.

    Returns:
        ``log_dir`` as a :class:`~pathlib.Path`.

    Raises:
        ShapeError: ``scenario`` out of range or inconsistent record shapes.
        ConfigError: a figure file is missing.
    """
    _check_record(record, scenario)
    _check_inputs(figures, hparams, metrics)
    log = EventLog(log_dir)
    try:
        log.scalars(record.t.detach().to("cpu", torch.float64).tolist(),
                    _scalar_columns(record, scenario, measurements=_real_sensor(record)))
        _finish(log, record, scenario, figures, hparams, metrics)
    finally:
        log.close()
    return log.log_dir


class LiveEvents:
    """The events of a run written while it goes on: the closed loop's sample hook.

    Pass an instance as ``on_samples`` to :func:`aicbf_torch.sim.closed_loop.run_simulation` with
    ``samples_every = flush_every``: every call writes the samples recorded since the last one (scenario
    ``b`` into ``log_dirs[b]``) and flushes them to disk; :meth:`finish` adds the weight histograms, the
    figures, ``run/meta`` and the hparams from the finished record and closes the files.

    Args:
        log_dirs: one event folder per logged scenario (scenario ``b`` of the batch into ``log_dirs[b]``).
        x_goal: ``(B, n)`` destinations; ``position_indices``: the position entries of the state.
        flush_every: control steps between two writes (see :data:`FLUSH_EVERY`).
    """

    def __init__(self, log_dirs: Sequence[str | Path], x_goal: torch.Tensor, position_indices: Sequence[int],
                 flush_every: int = FLUSH_EVERY, measurements: bool = False) -> None:
        self.flush_every = checked_flush_every(flush_every)
        origin = time.time()
        self.logs = [EventLog(d, origin=origin) for d in log_dirs]
        self.x_goal = x_goal
        self.position_indices = tuple(position_indices)
        self.measurements = measurements
        self.written = 0

    def __call__(self, times: Sequence[float], samples: Mapping[str, Sequence[torch.Tensor]]) -> None:
        """Write the samples ``written:`` of ``times`` and ``samples`` (``{field: [(B, ...) per sample]}``)."""
        new = len(times) - self.written
        if new <= 0:
            return
        part = {name: torch.stack(list(values[self.written:])) for name, values in samples.items()}
        view = SimpleNamespace(**part, x_goal=self.x_goal, position_indices=self.position_indices)
        for b, log in enumerate(self.logs):
            log.scalars(times[self.written:], _scalar_columns(view, b, measurements=self.measurements))
            log.flush()
        self.written = len(times)

    def finish(self, record: SimulationRecord, figures: Mapping[str, str | Path] | None = None,
               hparams: dict | None = None, metrics: dict | None = None) -> list[Path]:
        """Write what the run did not stream (samples left, histograms, figures, meta, hparams); close the files."""
        _check_inputs(figures, hparams, metrics)
        try:
            if record.t.shape[0] > self.written:
                rest = slice(self.written, None)
                view = SimpleNamespace(**{name: getattr(record, name)[rest] for name in _SAMPLE_FIELDS
                                          if getattr(record, name) is not None},
                                       x_goal=self.x_goal, position_indices=self.position_indices)
                times = record.t[rest].tolist()
                for b, log in enumerate(self.logs):
                    log.scalars(times, _scalar_columns(view, b, measurements=self.measurements))
                self.written = record.t.shape[0]
            if record.estimators:  # the estimators run beside the rows' one exist only in the finished record
                for b, log in enumerate(self.logs):
                    columns = {k: v for k, v in _scalar_columns(record, b).items() if k.startswith("estimators/")}
                    log.scalars(record.t.tolist(), columns)
            for b, log in enumerate(self.logs):
                _finish(log, record, b, figures if b == 0 else None, hparams, metrics)
        finally:
            self.close()
        return [log.log_dir for log in self.logs]

    def close(self) -> None:
        for log in self.logs:
            log.close()


_SAMPLE_FIELDS = ("x", "z", "zhat", "weight_norm", "h_true", "h_est", "margin", "distance", "delta", "u", "u_nom",
                  "qp_status", "bound_v", "bound_a", "error_v", "error_a", "robust_term", "bound_p", "error_p", "y",
                  "p_hat")
