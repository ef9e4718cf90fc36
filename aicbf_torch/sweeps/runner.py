"""Run a sweep: one closed-loop simulation per configuration, on local processes or Ray tasks.

Workers (:func:`execute_run`) simulate, write the per-run TensorBoard events and checkpoint, and
return a row; only the parent process appends rows to ``DIR/results.jsonl`` (see
:mod:`aicbf_torch.sweeps.results`). Finished runs are skipped on a re-run, so a sweep stopped by
SIGTERM or Ctrl-C resumes where it stopped.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import multiprocessing
import os
import shutil
import signal
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..exceptions import Interrupted, SweepError
from ..parallel import BACKENDS
from .results import ResultStore, json_clean, latest_rows, rows_to_csv, write_text_atomic
from .spec import RunSpec, Sweep


@dataclass(frozen=True)
class RunTask:
    """What a worker needs for one run (picklable; paths are strings)."""

    run_id: str
    index: int
    sweep: str
    scenario: str
    params: dict[str, Any]
    overrides: dict[str, Any]
    out_dir: str
    tensorboard: bool
    checkpoint: bool
    converge_threshold: float
    converge_on: str
    name: str = ""  # the run's folder name under tb/ (run_name); the run_id when empty


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did.

    ``rows``: the latest row of every run of the sweep that has one, in sweep order;
    ``ran``: how many runs this call executed; ``skipped``: finished before this call;
    ``interrupted``: the signal number that stopped the sweep (``None`` if it completed).
    """

    out_dir: Path
    rows: list[dict[str, Any]]
    ran: int
    skipped: int
    pending: int
    failed: int
    interrupted: int | None = None
    files: dict[str, Path] = field(default_factory=dict)


def time_to_converge(t: torch.Tensor, error: torch.Tensor, threshold: float) -> float | None:
    """The first time after which ``error`` stays at or below ``threshold``; ``None`` if it ends above.

    Args:
        t: ``(K,)`` sample times.
        error: ``(K,)`` estimation error (e.g. mean over agents of ``|p - phat|``).
        threshold: the convergence level.
    """
    above = (~(error <= threshold)).nonzero()
    if len(above) == 0:
        return float(t[0])
    last = int(above[-1, 0])
    if last == len(t) - 1:
        return None
    return float(t[last + 1])


def run_metrics(result: Any, threshold: float, converge_on: str = "position") -> dict[str, Any]:
    """The metrics of scenario 0 of a :class:`~aicbf_torch.sim.closed_loop.SimulationResult`.

    ``est_error_rms`` (full state) and ``est_error_rms_position`` are RMS over time, mean over
    agents; ``time_to_converge`` uses the mean over agents of the ``converge_on`` error
    (``record.z``, ``record.zhat`` ``(K, B, N, n)``).
    """
    s = result.summary
    record = result.record
    z, zhat = record.z[:, 0].double(), record.zhat[:, 0].double()  # (K, N, n)
    if converge_on == "position":
        ix = list(record.position_indices[:2])
        z, zhat = z[..., ix], zhat[..., ix]
    error = (z - zhat).norm(dim=-1).mean(dim=-1)  # (K,)
    ttc = time_to_converge(record.t.double(), error, threshold)
    full = s["est_error_rms"]["full_state"]
    pos = s["est_error_rms"]["position"]
    return json_clean(
        {
            "est_error_rms": sum(full) / len(full),
            "est_error_rms_position": sum(pos) / len(pos),
            "final_est_error": sum(s["final_est_error"]) / len(s["final_est_error"]),
            "time_to_converge": ttc,
            "converged": ttc is not None,
            "collisions": len(s["collisions"]),
            "collided_agents": list(s["collisions"]),
            "min_true_distance": s["min_true_distance"],
            "min_true_h": s["min_true_h"],
            "min_est_h": s["min_est_h"],
            "goal_error": s["goal_error"],
            "reached_goal": bool(s["reached_goal"]),
            "margin_validity": s["margin_validity"],
            "qp_failures": s["qp_failures"],
            "cbf_relaxed_steps": s["cbf_relaxed_steps"],
            "nonfinite_rows_steps": s.get("nonfinite_rows_steps", 0),
            "max_delta": s["max_delta"],
        }
    )


def _hparams(task: RunTask, cfg: Any) -> dict[str, Any]:
    hp: dict[str, Any] = {"scenario": task.scenario, "mode": cfg.mode}
    for key, value in task.params.items():
        hp[key] = value if isinstance(value, (bool, int, float, str)) else str(value)
    return hp


def _hparam_metrics(metrics: dict[str, Any]) -> dict[str, float]:
    out = {}
    for key in ("est_error_rms", "est_error_rms_position", "time_to_converge", "collisions", "min_true_h",
                "goal_error"):
        value = metrics.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            out[f"summary/{key}"] = float(value)
    return out


def execute_run(task: RunTask) -> dict[str, Any]:
    """Run one configuration and return its row (never raises for a failing run: status ``failed``).

    Writes ``<out_dir>/tb/<name>/`` (TensorBoard scalars + hparams; ``name`` from :func:`run_name`) and
    ``<out_dir>/checkpoints/<run_id>.safetensors`` when the task asks for them; a partial
    folder left by a killed worker is replaced.
    """
    from ..scenarios import get_scenario
    from ..sim.closed_loop import simulate

    torch.set_num_threads(1)
    start = time.perf_counter()
    out = Path(task.out_dir)
    row: dict[str, Any] = {
        "run_id": task.run_id,
        "index": task.index,
        "sweep": task.sweep,
        "scenario": task.scenario,
        "params": task.params,
        "overrides": task.overrides,
        "status": "ok",
        "error": None,
        "metrics": None,
        "artifacts": {"tensorboard": None, "checkpoint": None},
    }
    sim_time = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            cfg = get_scenario(task.scenario, **task.overrides)
            result = simulate(cfg)
            sim_time = result.wall_time_s
            metrics = run_metrics(result, task.converge_threshold, task.converge_on)
            row["metrics"] = metrics
            if task.tensorboard:
                from ..logging.tensorboard import write_tensorboard

                rel = Path("tb") / (task.name or task.run_id)
                shutil.rmtree(out / rel, ignore_errors=True)
                write_tensorboard(result.record, out / rel, hparams=_hparams(task, cfg),
                                  metrics=_hparam_metrics(metrics))
                row["artifacts"]["tensorboard"] = rel.as_posix()
            if task.checkpoint:
                from ..checkpoints import save_observer

                rel = Path("checkpoints") / f"{task.run_id}.safetensors"
                save_observer(result.bank, out / rel, law_config=cfg.law,
                              provenance={"scenario": cfg.name, "sweep": task.sweep, "run_id": task.run_id,
                                          "params": task.params, "seed": cfg.seed, "T": cfg.T, "dt": cfg.dt,
                                          "mode": cfg.mode, "scenario_config": cfg.to_dict()})
                row["artifacts"]["checkpoint"] = rel.as_posix()
        except Exception as exc:  # a failing run becomes a failed row, the sweep goes on
            row["status"] = "failed"
            row["error"] = f"{type(exc).__name__}: {exc}"
            row["traceback"] = traceback.format_exc(limit=8)
    messages = sorted({f"{w.category.__name__}: {w.message}" for w in caught})
    row["timing"] = {"wall_time_s": time.perf_counter() - start, "sim_wall_time_s": sim_time,
                     "pid": os.getpid()}
    row["warnings"] = messages
    return json_clean(row)


PR_SET_PDEATHSIG = 1
"""``prctl`` option (Linux): the signal a process receives when its parent dies."""
WATCHDOG_POLL_S = 0.5
"""How often a worker's watchdog thread checks that its parent process still exists [s]."""


def die_with_parent(parent_pid: int | None = None, poll_s: float = WATCHDOG_POLL_S) -> None:
    """Make this (worker) process end as soon as its parent process does, even after ``kill -9``.

    On Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` asks the kernel to kill this process when its
    parent dies; on every platform a daemon thread also polls ``os.getppid()`` every ``poll_s``
    seconds and kills this process once it changes (the parent died, the process was re-parented).
    ``parent_pid`` is the expected parent (default: the current one); if it is already gone, this
    process exits at once.
    """
    parent = os.getppid() if parent_pid is None else int(parent_pid)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the watchdog below still covers it
    if os.getppid() != parent:
        _end_now()  # the parent died before the death signal was armed
    threading.Thread(target=_watch_parent, args=(parent, poll_s), name="aicbf-parent-watchdog", daemon=True).start()


def _watch_parent(parent: int, poll_s: float) -> None:
    """Return only by ending the process, once the parent ``parent`` is gone.

    Waits on the multiprocessing parent sentinel where there is one (it becomes ready when the
    parent exits, on every platform) and checks ``os.getppid()`` every ``poll_s`` seconds.
    """
    from multiprocessing.connection import wait as wait_ready

    holder = multiprocessing.parent_process()
    sentinel = getattr(holder, "sentinel", None)
    while True:
        if sentinel is not None:
            try:
                if wait_ready([sentinel], timeout=poll_s):
                    break
            except (OSError, ValueError):
                sentinel = None
        else:
            time.sleep(poll_s)
        if os.getppid() != parent:
            break
    _end_now()


def _end_now() -> None:
    """End this process at once, as the kernel's parent-death signal would (no cleanup, no atexit)."""
    try:
        if hasattr(signal, "SIGKILL"):
            os.kill(os.getpid(), signal.SIGKILL)
    finally:
        os._exit(1)


def _init_worker(parent_pid: int | None = None) -> None:
    """Process-pool initializer: one torch thread, Ctrl-C left to the parent, death with the parent."""
    die_with_parent(parent_pid)
    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


_Stopped = Interrupted
"""Raised in the parent by the SIGTERM / SIGINT handler of :func:`stop_on_signals`."""

_STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
RAY_POLL_S = 0.5
"""How long a Ray backend waits for a result before it checks for a stop signal [s]."""


class _SignalState:
    """What the handler of :func:`stop_on_signals` has seen (one run at a time per process)."""

    active = False
    deferred = False
    signum: int | None = None


def _raise_stopped(signum: int, frame: object) -> None:
    """Signal handler: the first SIGTERM / SIGINT raises :class:`Interrupted` (or, while deferred, is recorded
    for :func:`raise_if_stopped`); later ones are ignored (SIGTERM) or force a ``KeyboardInterrupt`` (a second
    Ctrl-C), so the cleanup of the first one completes."""
    if _SignalState.signum is not None:
        if signum == signal.SIGINT and not _SignalState.deferred:
            raise KeyboardInterrupt
        return
    _SignalState.signum = signum
    if not _SignalState.deferred:
        raise Interrupted(signum)


def raise_if_stopped() -> None:
    """Raise :class:`~aicbf_torch.exceptions.Interrupted` if a stop signal arrived while signals were deferred."""
    if _SignalState.signum is not None:
        raise Interrupted(_SignalState.signum)


@contextmanager
def deferred_signals() -> Iterator[None]:
    """Inside the block the stop signals are only recorded; call :func:`raise_if_stopped` to act on them.

    For code that blocks in foreign C calls which swallow or rewrite exceptions raised by signal
    handlers (``ray.wait`` turns them into ``SystemExit(1)`` or a bare ``KeyboardInterrupt``).
    """
    before = _SignalState.deferred
    _SignalState.deferred = True
    try:
        yield
    finally:
        _SignalState.deferred = before


def reclaim_signals() -> None:
    """Re-install the handler of :func:`stop_on_signals` (e.g. after ``ray.init`` installed Ray's own)."""
    if _SignalState.active and threading.current_thread() is threading.main_thread():
        for s in _STOP_SIGNALS:
            signal.signal(s, _raise_stopped)


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """Inside the block SIGTERM and SIGINT raise :class:`~aicbf_torch.exceptions.Interrupted` (main thread only).

    The previous handlers are restored on exit. A second SIGTERM while the run is being stopped is
    ignored, so the cleanup (workers stopped, reports written, Ray shut down) completes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _raise_stopped) for s in _STOP_SIGNALS}
    _SignalState.signum, _SignalState.deferred, _SignalState.active = None, False, True
    try:
        yield
    finally:
        _SignalState.active = False
        for s, h in previous.items():
            signal.signal(s, h)
        _SignalState.signum, _SignalState.deferred = None, False


_stop_on_signals = stop_on_signals


RUN_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._=,+-")
"""The characters a run name keeps (others become ``_``): safe in a folder name on every file system."""


def run_name(params: dict[str, Any], run_id: str, max_len: int = 120) -> str:
    """A run's readable name from its settings, e.g. ``alpha=0.5,network=mlp,seed=0`` (filesystem-safe; a name
    longer than ``max_len`` is cut and ends in the first 8 characters of the ``run_id`` hash)."""
    parts = [f"{k}={v if isinstance(v, str) else json.dumps(v, separators=(',', ':'))}" for k, v in params.items()]
    name = "".join(c if c in RUN_NAME_CHARS else "_" for c in ",".join(parts)) or run_id
    name = name.lstrip(".") or run_id
    return name if len(name) <= max_len else f"{name[:max_len - 9]}-{run_id.rsplit('/', 1)[-1][:8]}"


def run_names(runs: list[RunSpec]) -> dict[str, str]:
    """``{run_id: name}`` of :func:`run_name`, unique within the sweep (a repeated name gets its hash)."""
    names: dict[str, str] = {}
    seen: set[str] = set()
    for r in runs:
        name = run_name(r.params, r.run_id)
        if name in seen:
            name = f"{name}-{r.run_id.rsplit('/', 1)[-1][:8]}"
        seen.add(name)
        names[r.run_id] = name
    return names


def _tasks(sweep: Sweep, runs: list[RunSpec], out_dir: Path, tensorboard: bool, checkpoints: bool) -> list[RunTask]:
    names = run_names(sweep.runs)
    return [
        RunTask(run_id=r.run_id, index=r.index, sweep=sweep.name, scenario=sweep.scenario, params=r.params,
                overrides=r.overrides, out_dir=str(out_dir), tensorboard=tensorboard, checkpoint=checkpoints,
                converge_threshold=sweep.converge_threshold, converge_on=sweep.converge_on,
                name=names.get(r.run_id, r.run_id))
        for r in runs
    ]


def _run_inline(tasks: list[RunTask], on_row: Callable[[dict], None]) -> None:
    threads = torch.get_num_threads()
    try:
        for task in tasks:
            on_row(execute_run(task))
    finally:
        torch.set_num_threads(threads)


def run_on_processes(fn: Callable[[Any], Any], items: list[Any], workers: int,
                     on_done: Callable[[Any, Any], None], broken: str, error: type[Exception] = SweepError) -> None:
    """``fn(item)`` for every item on ``workers`` spawned processes that die with this one; ``on_done(item,
    result)`` as each finishes. On any exit other than completion the pending work is cancelled and the
    workers terminated; a worker that died raises ``error(broken)``."""
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                               initargs=(os.getpid(),))
    futures: dict[Future, Any] = {}
    clean = False
    try:
        futures = {pool.submit(fn, item): item for item in items}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                on_done(futures[fut], fut.result())
        clean = True
    except BrokenProcessPool as exc:
        raise error(broken) from exc
    finally:
        if not clean:
            for fut in futures:
                fut.cancel()
            for process in list(getattr(pool, "_processes", {}).values()):
                if process.is_alive():
                    process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)


def _run_local(tasks: list[RunTask], workers: int, on_row: Callable[[dict], None]) -> None:
    run_on_processes(execute_run, tasks, workers, lambda task, row: on_row(row),
                     "a sweep worker process died (killed, out of memory, or the calling script re-ran itself: guard "
                     "a script that calls run_sweep with `if __name__ == \"__main__\":`); finished runs are kept, "
                     "run the sweep again to resume")


def _run_ray(tasks: list[RunTask], workers: int | None, address: str | None, on_row: Callable[[dict], None]) -> None:
    try:
        import ray
    except ImportError as exc:
        raise SweepError("backend 'ray' needs Ray: pip install 'aicbf-torch[ray]' (or use --backend local)") from exc
    started = False
    if not ray.is_initialized():
        options: dict[str, Any] = {"log_to_driver": False}
        if address is None:
            options.update(include_dashboard=False, num_cpus=workers or os.cpu_count() or 1)
        try:
            ray.init(address=address, **options)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise SweepError(
                f"cannot start or reach Ray (address {address!r}): {exc}; check --address, or omit it for a local "
                "instance"
            ) from exc
        started = True
    reclaim_signals()  # Ray's own SIGTERM handler would end the driver without reports
    remote = ray.remote(num_cpus=1, max_retries=0)(execute_run)
    limit = workers or len(tasks)
    queue = list(tasks)
    inflight: list[Any] = []
    clean = False
    try:
        with deferred_signals():  # ray.wait rewrites exceptions raised by signal handlers
            while queue or inflight:
                while queue and len(inflight) < limit:
                    inflight.append(remote.remote(queue.pop(0)))
                done, inflight = ray.wait(inflight, num_returns=1, timeout=RAY_POLL_S)
                raise_if_stopped()
                for ref in done:
                    on_row(ray.get(ref))
                raise_if_stopped()
        clean = True
    finally:
        if not clean:
            for ref in inflight:
                try:
                    ray.cancel(ref, force=True)
                except Exception as exc:  # cancelling is best effort while stopping
                    warnings.warn(f"could not cancel a Ray task: {exc}", stacklevel=2)
        if started:
            ray.shutdown()
            reclaim_signals()


def run_sweep(
    sweep: Sweep,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    tensorboard: bool | None = None,
    checkpoints: bool | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    report: bool = True,
) -> SweepOutcome:
    """Run every configuration of ``sweep`` that ``out_dir/results.jsonl`` does not hold yet.

    Args:
        sweep: from :func:`~aicbf_torch.sweeps.load_sweep`.
        out_dir: the sweep folder; ``results.jsonl``, ``results.csv``, ``summary.md``, ``plots/``,
            ``tb/<run_id>/`` and ``checkpoints/`` go there.
        workers: parallel runs (default: the CPU count, at most the pending runs). ``local`` with
            one worker runs in this process.
        backend: ``local`` (spawned processes) or ``ray`` (tasks of a Ray cluster).
        address: ``ray`` only: the cluster address (default: start a local instance unless Ray is
            initialised already). Output paths must be on a file system the Ray workers share.
        tensorboard: override the sweep file's ``tensorboard`` setting.
        checkpoints: override the sweep file's ``checkpoints`` setting.
        retry_failed: also redo runs whose row has status ``failed``.
        progress: a tqdm progress bar with ETA on stderr.
        report: write ``results.csv``, ``summary.md`` and ``plots/`` afterwards (also when stopped).

    Returns:
        A :class:`SweepOutcome`; ``interrupted`` is set when SIGTERM or SIGINT stopped the sweep —
        every run finished before that is in ``results.jsonl``.
    """
    if backend not in BACKENDS:
        raise SweepError(f"backend {backend!r} is unknown; use one of {', '.join(BACKENDS)}")
    if workers is not None and (isinstance(workers, bool) or int(workers) != workers or workers < 1):
        raise SweepError(f"workers must be a positive integer, got {workers!r}")
    if address is not None and backend != "ray":
        raise SweepError("address applies to backend 'ray'; drop it or pass backend='ray'")
    out = Path(out_dir)
    tb = sweep.tensorboard if tensorboard is None else tensorboard
    ck = sweep.checkpoints if checkpoints is None else checkpoints
    from .report import write_reports

    store = ResultStore(out)
    existing = latest_rows(store.open())
    try:
        write_text_atomic(out / "sweep.json", _json_dump(sweep.describe()))
        wanted = {r.run_id for r in sweep.runs}
        foreign = [rid for rid in existing if rid not in wanted]
        if foreign:
            warnings.warn(
                f"{out}/results.jsonl holds {len(foreign)} row(s) of configurations not in this sweep; they are "
                "kept in the file and left out of the summary",
                stacklevel=2,
            )

        def finished(run: RunSpec) -> bool:
            row = existing.get(run.run_id)
            return row is not None and not (retry_failed and row.get("status") == "failed")

        pending = [r for r in sweep.runs if not finished(r)]
        skipped = len(sweep.runs) - len(pending)
        tasks = _tasks(sweep, pending, out, tb, ck)
        n_workers = workers or max(1, min(os.cpu_count() or 1, len(tasks)))
        ran = 0
        bar = _progress(len(sweep.runs), skipped, sweep.name, progress)

        def on_row(row: dict[str, Any]) -> None:
            nonlocal ran
            store.append(row)
            existing[row["run_id"]] = row
            ran += 1
            if bar is not None:
                bar.update(1)
                if row.get("status") == "failed":
                    bar.write(f"run {row['index']} ({row['run_id']}) failed: {row.get('error')}")

        interrupted = None
        try:
            with _stop_on_signals():
                if not tasks:
                    pass
                elif backend == "ray":
                    _run_ray(tasks, workers, address, on_row)
                elif n_workers == 1:
                    _run_inline(tasks, on_row)
                else:
                    _run_local(tasks, n_workers, on_row)
        except _Stopped as stop:
            interrupted = stop.signum
        finally:
            if bar is not None:
                bar.close()
    finally:
        store.close()
    rows = [existing[r.run_id] for r in sweep.runs if r.run_id in existing]
    outcome = SweepOutcome(
        out_dir=out,
        rows=rows,
        ran=ran,
        skipped=skipped,
        pending=len(sweep.runs) - len(rows),
        failed=sum(r.get("status") == "failed" for r in rows),
        interrupted=interrupted,
    )
    if report:
        outcome.files = write_reports(sweep, rows, out)
    elif rows:
        outcome.files = {"csv": write_text_atomic(out / "results.csv", rows_to_csv(rows, sweep.axis_names))}
    return outcome


def _json_dump(data: Any) -> str:
    return json.dumps(json_clean(data), indent=2, sort_keys=True, default=str) + "\n"


def _progress(total: int, initial: int, name: str, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=f"sweep {name}", unit="run", dynamic_ncols=True)


def outcome_dict(outcome: SweepOutcome) -> dict[str, Any]:
    """A JSON-able view of ``outcome`` (without the rows)."""
    d = dataclasses.asdict(outcome)
    d.pop("rows")
    d["out_dir"] = str(outcome.out_dir)
    d["files"] = {k: str(v) for k, v in outcome.files.items()}
    return d
