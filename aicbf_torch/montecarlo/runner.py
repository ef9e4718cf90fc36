"""Batched Monte Carlo: many seeded scenarios of a family, each mode as one batched computation.

Every batch entry is its own scenario (its own starts, goals, swirl and maneuver, drawn from its
seed), so ``B`` scenarios cost one vectorised run instead of ``B`` runs. Seeds are split into
chunks; chunks run in this process, in spawned local processes (``workers > 1``) or as Ray tasks.
Each finished (seed, mode) is one line of ``results.jsonl``, written durably through the sweeps'
:class:`~aicbf_torch.sweeps.results.ResultStore` (one writer at a time, a line cut off by a kill
repaired); a rerun into the same folder with the same family, ``T`` and settings skips the lines
already there. SIGTERM or SIGINT stops the run cleanly: workers (local processes or Ray tasks)
are stopped, the reports of the finished rows are written and
:class:`~aicbf_torch.exceptions.Interrupted` ends the program with exit code ``128 + signal``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..exceptions import AicbfError, ConfigError, Interrupted
from ..jsonsafe import dumps
from ..parallel import BACKENDS
from ..sweeps.results import ResultStore, latest_rows, read_rows, row_problem

ROW_KEYS = (
    "scenario", "seed", "collisions", "collided_with", "first_collision_time", "collision_causes",
    "min_true_distance", "min_true_distance_per_agent", "min_true_h", "min_est_h", "goal_error", "reached_goal",
    "time_to_goal", "goal_blocked_by", "own_barrier_negative_steps", "psi_negative_steps", "margin_validity",
    "margin_validity_full_state", "bound_validity", "qp_failures", "cbf_relaxed_steps", "nonfinite_rows_steps",
    "max_delta", "est_error_rms", "observer_max_real_eig", "velocity_rmse", "acceleration_rmse",
    "implausible_input_steps", "implausible_fallback_steps", "max_goal_distance", "law_step_gain",
)
"""The summary keys kept per (seed, mode) in ``results.jsonl``."""


@dataclass(frozen=True)
class Chunk:
    """One batched run: ``family`` scenarios for ``seeds`` in ``mode`` with ``overrides`` and ``T``."""

    family: str
    seeds: tuple[int, ...]
    mode: str
    T: float
    overrides: tuple[tuple[str, Any], ...]
    record_every: int


MAX_SEEDS = 1_000_000
"""The most seeds one Monte Carlo takes (a million scenarios is days of compute on any machine)."""


def parse_seeds(text: str) -> list[int]:
    """``"A:B"`` (A to B-1), ``"A-B"`` (A to B inclusive) or ``"1,5,9"`` -> seeds (at most :data:`MAX_SEEDS`)."""
    text = text.strip()

    bounds = None
    try:
        if ":" in text:
            a, b = (int(v) for v in text.split(":", 1))
            bounds = (a, b)
        elif "-" in text and not text.startswith("-"):
            a, b = (int(v) for v in text.split("-", 1))
            bounds = (a, b + 1)
        else:
            seeds = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--seeds takes A:B (A to B-1), A-B or a comma list of integers, got {text!r}") from None
    if bounds is not None:
        if bounds[1] - bounds[0] > MAX_SEEDS:
            raise ConfigError(f"--seeds {text!r} asks for {bounds[1] - bounds[0]} scenarios; a Monte Carlo takes at "
                              f"most {MAX_SEEDS}: run the range in parts")
        seeds = list(range(*bounds))
    if not seeds or any(s < 0 for s in seeds):
        raise ConfigError(f"--seeds {text!r} gives no seeds or a negative one; e.g. --seeds 0:500")
    return seeds


def coerce_overrides(family: str, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``overrides`` with every value coerced to its setting's declared type (``law.alpha = 2`` is ``2.0``), so
    that the same settings, however they were spelt, give the same run ids. A key the family's scenarios do not
    have is left for the scenario builder to refuse, naming it."""
    from ..scenarios import get_scenario

    try:
        cfg = get_scenario(family)
    except AicbfError:
        return dict(overrides)
    out = {}
    for key, value in overrides.items():
        try:
            out[key] = cfg.coerced(key, value)
        except AicbfError:
            out[key] = value
    return out


def run_chunk(chunk: Chunk, network: Callable[[], Any] | None = None) -> list[dict]:
    """Run one chunk (in any process) and return its result rows: the single-agent simulator, or the swarm
    simulator with the swarm row keys for a swarm family. ``network`` makes the user network of the observers
    (see :func:`run_montecarlo`)."""
    import torch

    from ..scenarios import get_scenario
    from ..sim.closed_loop import simulate
    from .swarm import SWARM_ROW_KEYS, is_swarm_family

    keys = SWARM_ROW_KEYS if is_swarm_family(chunk.family) else ROW_KEYS
    from ..modes import split_mode

    torch.set_num_threads(1)
    overrides = dict(chunk.overrides)
    if overrides.pop("observer.user_network", None) is not None and network is None:
        raise ConfigError("these rows were made with a user network: pass the same network= to run them")
    mode, estimator = split_mode(chunk.mode)
    if estimator is not None:
        overrides["robust.estimator"] = estimator
    configs = [get_scenario(chunk.family, seed=s, mode=mode, T=chunk.T, record_every=chunk.record_every,
                            **overrides) for s in chunk.seeds]
    started = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = simulate(configs[0], scenarios=configs, **({} if network is None else {"network": network()}))
    wall = time.perf_counter() - started
    notes = sorted({str(w.message).split(";")[0] for w in caught})
    rows = []
    settings = dict(chunk.overrides)
    for seed, summary in zip(chunk.seeds, result.summaries, strict=True):
        rows.append(dict(run_id=run_id(chunk.family, chunk.T, settings, chunk.mode, seed), family=chunk.family,
                         seed=seed, mode=chunk.mode, T=chunk.T, settings=settings,
                         metrics={k: summary[k] for k in keys if k in summary},
                         batch_wall_time_s=wall, batch_size=len(chunk.seeds), warnings=notes))
    return rows


def run_id(family: str, T: float, settings: dict, mode: str, seed: int) -> str:
    """The row key of one (family, T, settings, mode, seed): ``MODE/SEED/`` and a hash of the rest."""
    digest = hashlib.sha256(dumps([family, T, settings], sort_keys=True).encode()).hexdigest()[:12]
    return f"{mode}/{seed}/{digest}"


RESERVED = ("seed", "mode", "T", "record_every", "batch", "batch_jitter")
"""Settings the Monte Carlo sets itself (``--seeds``, ``--modes``, ``--T``); ``--set`` may not name them."""
MONTECARLO_DEFAULTS = {"controller.on_nonfinite": "fallback"}
"""Where a Monte Carlo differs from a single run: a barrier row holding NaN in one scenario applies the
fallback there (counted in ``qp_failures``) instead of stopping the whole batch."""


def _chunks(family: str, seeds: Sequence[int], modes: Sequence[str], T: float, overrides: dict, chunk_size: int,
            record_every: int) -> list[Chunk]:
    frozen = tuple(sorted(overrides.items()))
    out = []
    for mode in modes:
        for i in range(0, len(seeds), chunk_size):
            out.append(Chunk(family, tuple(seeds[i : i + chunk_size]), mode, T, frozen, record_every))
    return out


_NUMBER = (int, float)
_METRIC_TYPES: dict[str, tuple[type, ...]] = {
    "collisions": (list,),
    "collision_causes": (list,),
    "reached_goal": (bool,),
    "time_to_goal": (*_NUMBER, type(None)),
    "bound_validity": (*_NUMBER, type(None)),
    "min_true_distance": (*_NUMBER, type(None)),
    "own_barrier_negative_steps": (int,),
    "qp_failures": (int,),
    "cbf_relaxed_steps": (int,),
    "goal_blocked_by": (list,),
}
"""The metrics the Monte Carlo reports read, with their types."""
_SWARM_METRIC_TYPES: dict[str, tuple[type, ...]] = {
    "agent_time_to_goal": (list,),
    "agents_at_goal": (int,),
    "pair_collisions": (int,),
    "deadlock": (bool,),
    "min_pair_distance": (*_NUMBER, type(None)),
}
"""The further metrics the swarm reports read (rows of a swarm family)."""


def _is_swarm_row(row: Mapping[str, Any]) -> bool:
    family = row.get("family")
    if not isinstance(family, str):
        return False
    from .swarm import is_swarm_family

    try:
        return is_swarm_family(family)
    except AicbfError:
        return False


def montecarlo_row_problem(row: Any) -> str | None:
    """Why ``row`` is not a usable Monte Carlo row, or None (see :func:`~aicbf_torch.sweeps.results.row_problem`).

    Besides the common checks it needs ``seed`` (integer), ``mode`` (string) and ``metrics`` (an
    object holding every metric the reports read, with its type).
    """
    problem = row_problem(row)
    if problem is not None:
        return problem
    for key, kind in (("seed", "an integer"), ("mode", "a string"), ("metrics", "an object")):
        if row.get(key) is None:
            return f"it has no {key} ({kind})"
    metrics: Mapping[str, Any] = row["metrics"]
    if not isinstance(metrics, Mapping):
        return "its metrics are not an object"
    types_of = {**_METRIC_TYPES, **(_SWARM_METRIC_TYPES if _is_swarm_row(row) else {})}
    for key, types in types_of.items():
        if key not in metrics:
            return f"its metrics lack {key!r}"
        value = metrics[key]
        if (isinstance(value, bool) and bool not in types) or not isinstance(value, types):
            return f"its metric {key!r} is {json.dumps(value, default=str)[:40]}, of the wrong type"
    bad = _non_finite(metrics)
    if bad is not None:
        return f"its metric {bad!r} holds NaN or Infinity, which the toolkit never writes (it writes null)"
    if "agent_time_to_goal" in types_of and not all(t is None or _is_real(t) for t in metrics["agent_time_to_goal"]):
        return "its metric 'agent_time_to_goal' holds an entry that is neither a number nor null"
    for number, cause in enumerate(metrics["collision_causes"]):
        problem = _cause_problem(cause)
        if problem is not None:
            return f"its collision cause {number} {problem}"
    return None


def _non_finite(value: Any, where: str = "") -> str | None:
    """The dotted path of the first NaN or infinite number in ``value`` (nested objects and lists), or None."""
    if isinstance(value, float) and not math.isfinite(value):
        return where or "value"
    if isinstance(value, Mapping):
        items = ((f"{where}.{k}" if where else str(k), v) for k, v in value.items())
    elif isinstance(value, list):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(value))
    else:
        return None
    for path, item in items:
        found = _non_finite(item, path)
        if found is not None:
            return found
    return None


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _cause_problem(cause: Any) -> str | None:
    """Why one entry of ``metrics.collision_causes`` cannot be summarised, or None."""
    if not isinstance(cause, dict):
        return "is not an object"
    if "seed" in cause:
        return "holds a 'seed' entry"
    needed = ["position_error", "velocity_error", "margin"]
    if "velocity_bound" in cause:
        needed += ["velocity_bound", "acceleration_error", "acceleration_bound"]
    for key in needed:
        if key not in cause or not (cause[key] is None or _is_real(cause[key])):
            return f"lacks the number {key!r}"
    return None


WORKER_BASE_BYTES = 450 * 10**6
"""The memory of one worker process before its batch (the interpreter, torch and the toolkit; measured about
400 MB)."""


def _workers_that_fit(cfg: Any, workers: int, chunk_size: int | None, seeds: int) -> int:
    """``workers``, or fewer (with a warning) where that many worker processes, each holding one batch of scenarios
    of ``cfg`` (``chunk_size``, or the seeds split over the workers, which grows as the workers fall), would not
    fit in the memory available."""
    from ..resources import available_memory, estimate_bytes, format_bytes

    available = available_memory()
    if available is None:
        return workers

    def per_worker(count: int) -> tuple[int, int]:
        batch = min(chunk_size or max(1, min(250, math.ceil(seeds / count))), seeds)
        return batch, WORKER_BASE_BYTES + estimate_bytes(cfg.replace(batch=batch)).total

    fit = workers
    while fit > 1 and fit * per_worker(fit)[1] > available:
        fit -= 1
    if fit == workers:
        return workers
    batch, need = per_worker(workers)
    warnings.warn(f"workers = {workers} would need about {format_bytes(workers * need)} of memory "
                  f"({format_bytes(need)} per worker: the process and one batch of {batch} scenarios) but "
                  f"{format_bytes(available)} is available; running {fit}", stacklevel=3)
    return fit


def read_results(path: Path) -> list[dict]:
    """The Monte Carlo rows of ``results.jsonl`` (:func:`~aicbf_torch.sweeps.results.read_rows`): lines that are
    not valid Monte Carlo rows (:func:`montecarlo_row_problem`) are skipped with a warning."""
    return read_rows(path, check=montecarlo_row_problem)


SINGLE_AGENT_T = 15.0
"""The default duration [s] of a single-agent family's Monte Carlo runs (a swarm family's is its own ``T``)."""


def default_T(family: str) -> float:
    """The Monte Carlo's default duration [s] for ``family``: a swarm family's own ``T`` (long enough for the
    crowd to pass, :func:`aicbf_torch.scenarios.swarm.swarm_scenario`), else :data:`SINGLE_AGENT_T`."""
    from ..scenarios.families import parse_family

    parsed = parse_family(family)
    if parsed is None or not parsed[0].swarm:
        return SINGLE_AGENT_T
    kind, m, full_output = parsed
    return float(kind.build(m, 0, full_output).T)


def run_montecarlo(
    family: str,
    seeds: Sequence[int],
    modes: Sequence[str],
    out_dir: str | Path,
    *,
    T: float | None = None,
    overrides: dict[str, Any] | None = None,
    workers: int = 1,
    backend: str = "local",
    chunk_size: int | None = None,
    record_every: int = 5,
    on_chunk: Callable[[Chunk, list[dict]], None] | None = None,
    reports: bool = True,
    network: Callable[[], Any] | None = None,
) -> list[dict]:
    """Run ``family`` for every seed and mode; append rows to ``out_dir/results.jsonl``; return one row per
    (seed, mode), including rows a previous run of the same settings wrote there (resumed, not rerun).

    Args:
        family: a seeded family (``random``, ``random-N``, ``maneuver``, the swarm families ``swarm-circle-M``,
            ``swarm-crossing-M``, ``swarm-random-M``; each also ``/full-output``).
        seeds: the seeds to run.
        modes: the modes to run each seed in (from :data:`aicbf_torch.scenarios.MODES`; a robust mode may name
            its estimator, ``raicbf:kalman``, :func:`aicbf_torch.modes.split_mode`).
        T: the duration of every run [s] (default :func:`default_T`).
        overrides: dotted settings applied to every scenario (not ``RESERVED`` ones); a rerun into the
            same folder resumes only rows of the same family, ``T`` and settings.
        workers: processes (``local``) or concurrent tasks (``ray``).
        chunk_size: scenarios per batched run (default: the seeds split evenly over the workers,
            at most 250 per run).
        record_every: record decimation of each run (metrics use every step).
        reports: on SIGTERM or SIGINT, write the reports of the rows finished so far into ``out_dir`` (a caller
            that writes its own, as a closed-loop ablation does, turns it off).
        network: a function that makes the user network ``(..., n) -> (..., n)`` of the observers (as
            ``simulate(cfg, network=...)`` takes one), e.g. the README's ``make_net``: called once, and every batch
            starts from a copy of that module. It runs in this process (``workers = 1``, ``backend = "local"``);
            its rows are told apart from the shipped network's by the setting ``observer.user_network``, its class
            and a hash of its architecture and weights.
    """
    from ..modes import split_mode
    from ..scenarios.families import require_family

    seeds = list(dict.fromkeys(int(s) for s in seeds))  # each seed and mode once, in the given order
    modes = list(dict.fromkeys(modes))

    kind = require_family(family)[0]
    module = getattr(kind.build, "__module__", None) or "an unknown module"
    if not module.startswith("aicbf_torch.") and (workers > 1 or backend != "local"):
        raise ConfigError(f"family {family!r} was registered in this process ({module}); worker processes "
                          "import only the toolkit and would not know it: run it with workers=1 and "
                          "backend='local'")
    if not modes:
        raise ConfigError("no modes given; e.g. --modes oracle,raicbf")
    for m in modes:
        split_mode(m)
    if backend not in BACKENDS:
        raise ConfigError(f"backend {backend!r} is unknown; valid: {', '.join(BACKENDS)}")
    if int(workers) != workers or workers < 1:
        raise ConfigError(f"workers must be a positive integer, got {workers!r}")
    cores = os.cpu_count() or 1
    if backend == "local" and workers > cores:
        warnings.warn(f"workers = {workers} is more than this machine's {cores} cores; running {cores} (each worker "
                      "holds a batch of scenarios in memory and more would only compete for the cores)", stacklevel=2)
        workers = cores
    if T is None:
        T = default_T(family)
    if not (isinstance(T, (int, float)) and math.isfinite(T) and T > 0):
        raise ConfigError(f"T must be a finite number > 0, got {T!r}")
    reserved = sorted(set(overrides or {}) & set(RESERVED))
    if reserved:
        raise ConfigError(f"setting(s) {reserved} are set by the Monte Carlo itself; use --seeds, --modes and --T")
    if chunk_size is not None and (isinstance(chunk_size, bool) or int(chunk_size) != chunk_size or chunk_size < 1):
        raise ConfigError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    overrides = coerce_overrides(family, {**MONTECARLO_DEFAULTS, **(overrides or {})})
    if network is not None:
        if workers != 1 or backend != "local":
            raise ConfigError("a user network runs in this process (worker processes import only the toolkit): "
                              "run it with workers=1 and backend='local'")
        import copy

        template = network()  # made once: every batch starts from a copy of the same weights
        overrides["observer.user_network"] = network_tag(template)
        network = functools.partial(copy.deepcopy, template)
    from ..scenarios import get_scenario

    settings = {k: v for k, v in overrides.items() if k != "observer.user_network"}
    first = get_scenario(family, seed=int(seeds[0]), mode=split_mode(modes[0])[0], T=T, **settings)  # bad settings
    if backend == "local" and workers > 1:
        workers = _workers_that_fit(first, workers, chunk_size, len(seeds))
    wanted = {run_id(family, T, overrides, m, s) for m in modes for s in seeds}
    from ..sweeps.runner import stop_on_signals

    stopped: Interrupted | None = None
    with ResultStore(out_dir, check=montecarlo_row_problem) as store:
        done = {r["run_id"] for r in store.open()}
        todo_modes = {m: [s for s in seeds if run_id(family, T, overrides, m, s) not in done] for m in modes}
        size = chunk_size or max(1, min(250, math.ceil(len(seeds) / workers)))
        chunks = [c for m in modes for c in _chunks(family, todo_modes[m], [m], T, overrides, size, record_every)]

        def record(chunk: Chunk, rows: list[dict]) -> None:
            for row in rows:
                store.append(row)
            if on_chunk is not None:
                on_chunk(chunk, rows)

        try:
            with stop_on_signals():
                if backend == "ray":
                    _run_ray(chunks, workers, record)
                elif workers == 1 or len(chunks) <= 1:
                    for chunk in chunks:
                        record(chunk, run_chunk(chunk, network))
                else:
                    _run_local(chunks, workers, record)
        except Interrupted as stop:
            stopped = stop
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # store.open() already warned about the same lines
        latest = latest_rows(read_results(store.path))  # one row per (seed, mode) of these settings
    rows = [row for key, row in latest.items() if key in wanted]
    if stopped is not None:
        if rows and reports:
            from .report import write_reports

            user = {k: v for k, v in overrides.items()
                    if MONTECARLO_DEFAULTS.get(k, object()) != v and k != "observer.user_network"}
            write_reports(rows, modes, out_dir, family, _command(family, seeds, modes, T, user)
                          + f"  # stopped by signal {stopped.signum} after {len(rows)} of {len(wanted)} rows")
        raise Interrupted(stopped.signum, rows) from None
    return rows


def network_tag(module: Any) -> str:
    """``module.Class:hash`` of a user network (its class and a hash of its printed architecture and its weights):
    the setting that tells its Monte Carlo rows apart."""
    import torch
    from torch import nn

    if not isinstance(module, nn.Module):
        raise ConfigError(f"network must be a function returning a torch.nn.Module (e.g. the README's make_net), "
                          f"and it returned a {type(module).__name__}")
    digest = hashlib.sha256(repr(module).encode())
    for name, value in module.state_dict().items():
        digest.update(name.encode())
        if hasattr(value, "detach"):
            flat = value.detach().cpu().contiguous().reshape(-1)
            digest.update(str(flat.dtype).encode())
            digest.update(flat.view(torch.uint8).numpy().tobytes())
        else:
            digest.update(repr(value).encode())
    return f"{type(module).__module__}.{type(module).__qualname__}:{digest.hexdigest()[:12]}"


def seeds_text(seeds: Sequence[int]) -> str:
    """``seeds`` as ``--seeds`` takes them: ``"A:B"`` for a contiguous range, else a comma list."""
    contiguous = len(seeds) > 1 and list(seeds) == list(range(seeds[0], seeds[0] + len(seeds)))
    return f"{seeds[0]}:{seeds[-1] + 1}" if contiguous else ",".join(map(str, seeds))


def _command(family: str, seeds: Sequence[int], modes: Sequence[str], T: float, overrides: Mapping[str, Any]) -> str:
    """The ``aicbf montecarlo`` command line that runs (and resumes) these settings."""
    sets = "".join(f" --set {k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in overrides.items())
    return f"aicbf montecarlo {family} --seeds {seeds_text(seeds)} --modes {','.join(modes)} --T {T:g}{sets}"


def _run_local(chunks: list[Chunk], workers: int, record: Callable[[Chunk, list[dict]], None]) -> None:
    """Run ``chunks`` on ``workers`` spawned processes that die with this one; stop them on any exit."""
    from ..sweeps.runner import run_on_processes

    run_on_processes(run_chunk, chunks, workers, record,
                     "a Monte Carlo worker process died (killed, or out of memory: try a smaller --chunk); finished "
                     "rows are kept, run the same command again to resume", error=AicbfError)


def _run_ray(chunks: list[Chunk], workers: int, record: Callable[[Chunk, list[dict]], None]) -> None:
    try:
        import ray
    except ImportError as exc:
        raise ConfigError("backend 'ray' needs Ray: pip install 'aicbf-torch[ray]' (or use --backend local)") from exc
    from ..sweeps.runner import RAY_POLL_S, deferred_signals, raise_if_stopped, reclaim_signals

    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    reclaim_signals()  # Ray's own SIGTERM handler would end the driver without reports
    pending: list[Any] = []
    clean = False
    try:
        with deferred_signals():  # ray.wait rewrites exceptions raised by signal handlers
            remote = ray.remote(num_cpus=1, max_retries=0)(run_chunk)
            refs = {remote.remote(c): c for c in chunks}
            pending = list(refs)
            while pending:
                ready, pending = ray.wait(pending, num_returns=1, timeout=RAY_POLL_S)
                raise_if_stopped()
                for ref in ready:
                    record(refs[ref], ray.get(ref))
                raise_if_stopped()
        clean = True
    finally:
        if not clean:
            for ref in pending:
                try:
                    ray.cancel(ref, force=True)
                except Exception as exc:  # noqa: BLE001 - cancelling is best effort while stopping
                    warnings.warn(f"could not cancel a Ray task: {exc}", RuntimeWarning, stacklevel=2)
        if started:
            ray.shutdown()
            reclaim_signals()
