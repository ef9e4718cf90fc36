"""Batched Monte Carlo: many seeded scenarios of a family, each mode as one batched computation.

Every batch entry is its own scenario (its own starts, goals, swirl and maneuver, drawn from its
seed), so ``B`` scenarios cost one vectorised run instead of ``B`` runs. Seeds are split into
chunks; chunks run in this process, in spawned local processes (``workers > 1``) or as Ray tasks.
Each finished (seed, mode) is one line of ``results.jsonl``, written durably through the sweeps'
:class:`~aicbf_torch.sweeps.results.ResultStore` (one writer at a time, a line cut off by a kill
repaired); a rerun into the same folder with the same family, ``T`` and settings skips the lines
already there.
"""

from __future__ import annotations

import hashlib
import math
import multiprocessing
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..exceptions import ConfigError
from ..jsonsafe import dumps
from ..sweeps.results import ResultStore, latest_rows, read_rows

BACKENDS = ("local", "ray")
ROW_KEYS = (
    "scenario", "seed", "collisions", "collided_with", "first_collision_time", "collision_causes",
    "min_true_distance", "min_true_distance_per_agent", "min_true_h", "min_est_h", "goal_error", "reached_goal",
    "time_to_goal", "goal_blocked_by", "own_barrier_negative_steps", "psi_negative_steps", "margin_validity",
    "margin_validity_full_state", "bound_validity", "qp_failures", "cbf_relaxed_steps", "nonfinite_rows_steps",
    "max_delta", "est_error_rms", "observer_max_real_eig",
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


def parse_seeds(text: str) -> list[int]:
    """``"A:B"`` (A to B-1), ``"A-B"`` (A to B inclusive) or ``"1,5,9"`` -> seeds."""
    text = text.strip()
    try:
        if ":" in text:
            a, b = (int(v) for v in text.split(":", 1))
            seeds = list(range(a, b))
        elif "-" in text and not text.startswith("-"):
            a, b = (int(v) for v in text.split("-", 1))
            seeds = list(range(a, b + 1))
        else:
            seeds = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--seeds takes A:B (A to B-1), A-B or a comma list of integers, got {text!r}") from None
    if not seeds or any(s < 0 for s in seeds):
        raise ConfigError(f"--seeds {text!r} gives no seeds or a negative one; e.g. --seeds 0:500")
    return seeds


def run_chunk(chunk: Chunk) -> list[dict]:
    """Run one chunk (in any process) and return its result rows."""
    import warnings

    import torch

    from ..scenarios import get_scenario
    from ..sim.closed_loop import simulate

    torch.set_num_threads(1)
    overrides = dict(chunk.overrides)
    configs = [get_scenario(chunk.family, seed=s, mode=chunk.mode, T=chunk.T, record_every=chunk.record_every,
                            **overrides) for s in chunk.seeds]
    started = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = simulate(configs[0], scenarios=configs)
    wall = time.perf_counter() - started
    notes = sorted({str(w.message).split(";")[0] for w in caught})
    rows = []
    settings = dict(chunk.overrides)
    for seed, summary in zip(chunk.seeds, result.summaries, strict=True):
        rows.append(dict(run_id=run_id(chunk.family, chunk.T, settings, chunk.mode, seed), family=chunk.family,
                         seed=seed, mode=chunk.mode, T=chunk.T, settings=settings,
                         metrics={k: summary[k] for k in ROW_KEYS},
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


def read_results(path: Path) -> list[dict]:
    """The Monte Carlo rows of ``results.jsonl`` (:func:`~aicbf_torch.sweeps.results.read_rows`: broken lines
    skipped with a warning), those with their metrics."""
    return [r for r in read_rows(path) if isinstance(r.get("metrics"), dict) and "seed" in r and "mode" in r]


def run_montecarlo(
    family: str,
    seeds: Sequence[int],
    modes: Sequence[str],
    out_dir: str | Path,
    *,
    T: float = 15.0,
    overrides: dict[str, Any] | None = None,
    workers: int = 1,
    backend: str = "local",
    chunk_size: int | None = None,
    record_every: int = 5,
    on_chunk: Callable[[Chunk, list[dict]], None] | None = None,
) -> list[dict]:
    """Run ``family`` for every seed and mode; append rows to ``out_dir/results.jsonl``; return one row per
    (seed, mode), including rows a previous run of the same settings wrote there (resumed, not rerun).

    Args:
        family: a seeded family (``random``, ``random-N``, ``maneuver``, each also ``/full-output``).
        seeds, modes: what to run (modes from :data:`aicbf_torch.scenarios.MODES`).
        T: the duration of every run [s].
        overrides: dotted settings applied to every scenario (not ``RESERVED`` ones); a rerun into the
            same folder resumes only rows of the same family, ``T`` and settings.
        workers: processes (``local``) or concurrent tasks (``ray``).
        chunk_size: scenarios per batched run (default: the seeds split evenly over the workers,
            at most 250 per run).
        record_every: record decimation of each run (metrics use every step).
    """
    from ..scenarios import MODES, family_of

    seeds = list(dict.fromkeys(int(s) for s in seeds))  # each seed and mode once, in the given order
    modes = list(dict.fromkeys(modes))

    if family_of(family) is None:
        raise ConfigError(f"{family!r} is not a seeded family; use random, random-N, maneuver or maneuver-N "
                          "(each also /full-output)")
    unknown = [m for m in modes if m not in MODES]
    if unknown or not modes:
        raise ConfigError(f"unknown mode(s) {unknown}; valid modes: {', '.join(MODES)}")
    if backend not in BACKENDS:
        raise ConfigError(f"backend {backend!r} is unknown; valid: {', '.join(BACKENDS)}")
    if int(workers) != workers or workers < 1:
        raise ConfigError(f"workers must be a positive integer, got {workers!r}")
    if not (isinstance(T, (int, float)) and math.isfinite(T) and T > 0):
        raise ConfigError(f"T must be a finite number > 0, got {T!r}")
    reserved = sorted(set(overrides or {}) & set(RESERVED))
    if reserved:
        raise ConfigError(f"setting(s) {reserved} are set by the Monte Carlo itself; use --seeds, --modes and --T")
    if chunk_size is not None and (isinstance(chunk_size, bool) or int(chunk_size) != chunk_size or chunk_size < 1):
        raise ConfigError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    overrides = {**MONTECARLO_DEFAULTS, **(overrides or {})}
    from ..scenarios import get_scenario

    get_scenario(family, seed=int(seeds[0]), mode=modes[0], T=T, **overrides)  # refuse bad settings up front
    wanted = {run_id(family, T, overrides, m, s) for m in modes for s in seeds}
    with ResultStore(out_dir) as store:
        done = {r["run_id"] for r in store.open()}
        todo_modes = {m: [s for s in seeds if run_id(family, T, overrides, m, s) not in done] for m in modes}
        size = chunk_size or max(1, min(250, math.ceil(len(seeds) / workers)))
        chunks = [c for m in modes for c in _chunks(family, todo_modes[m], [m], T, overrides, size, record_every)]

        def record(chunk: Chunk, rows: list[dict]) -> None:
            for row in rows:
                store.append(row)
            if on_chunk is not None:
                on_chunk(chunk, rows)

        if backend == "ray":
            _run_ray(chunks, workers, record)
        elif workers == 1 or len(chunks) <= 1:
            for chunk in chunks:
                record(chunk, run_chunk(chunk))
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                futures = {pool.submit(run_chunk, c): c for c in chunks}
                for fut in as_completed(futures):
                    record(futures[fut], fut.result())
    latest = latest_rows(read_results(store.path))  # one row per (seed, mode) of these settings
    return [row for key, row in latest.items() if key in wanted]


def _run_ray(chunks: list[Chunk], workers: int, record: Callable[[Chunk, list[dict]], None]) -> None:
    try:
        import ray
    except ImportError as exc:
        raise ConfigError("backend 'ray' needs Ray: pip install 'aicbf-torch[ray]' (or use --backend local)") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_chunk)
        refs = {remote.remote(c): c for c in chunks}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                record(refs[ref], ray.get(ref))
    finally:
        if started:
            ray.shutdown()
