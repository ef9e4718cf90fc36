"""Checks of what a run needs before it starts: a usable torch device and enough memory.

:func:`estimate_run_bytes` adds up the tensors a closed-loop run holds: the record (one sample of
``(B, N, n)`` states and estimates and a dozen ``(B, N)`` signals per recorded step, kept as a list
and stacked at the end), the weight snapshots, the observer bank (``width x n`` weights per
scenario and agent and the shared random features) and the per-step working tensors of the law
and the integrator. :func:`check_resources` refuses a configuration whose estimate exceeds the
memory available, and a device this PyTorch build cannot use, with :class:`ConfigError`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from .exceptions import ConfigError
from .scenarios.config import ScenarioConfig

RECORDED_PAIR_SIGNALS = 11
"""``(B, N)`` signals recorded per step (barriers, margin, distance, weight norm, objective, robust bounds)."""
WORKING_COPIES = 8
"""Working tensors of the size of the observer weights held during one step (law, Jacobians, integrator)."""


@dataclass(frozen=True)
class MemoryEstimate:
    """The bytes a run needs, split by what holds them; :attr:`total` is their sum."""

    record: int
    snapshots: int
    observers: int

    @property
    def total(self) -> int:
        return self.record + self.snapshots + self.observers


def format_bytes(count: float) -> str:
    """``count`` bytes as ``12.3 GB`` / ``456 MB`` / ``7 kB`` (powers of 1000)."""
    if count >= 10**300:
        return f"1e{len(str(int(count))) - 1} B"
    for unit, size in (("TB", 10**12), ("GB", 10**9), ("MB", 10**6), ("kB", 10**3)):
        if count >= size:
            return f"{count / size:.3g} {unit}"
    return f"{int(count)} B"


def _parameters_per_agent(cfg: ScenarioConfig, n: int) -> tuple[int, int]:
    """(trainable weights per scenario and agent, shared feature entries) of the observer network."""
    width, depth = int(cfg.observer.width), int(cfg.observer.depth)
    if cfg.observer.network == "mlp":
        hidden = max(depth - 1, 0) * (width * width + width)
        return n * width + width + hidden + width * n + n, 0
    return width * n, width * n + width


def estimate_run_bytes(cfg: ScenarioConfig) -> MemoryEstimate:
    """An estimate of the memory a run of ``cfg`` needs (its batch, agents, width, steps and dtype)."""
    elem = 4 if cfg.dtype == "float32" else 8
    B, N = int(cfg.batch), cfg.n_agents
    n = len(cfg.observer.A)
    nx = len(cfg.x0)
    steps = cfg.steps
    samples = steps // int(cfg.record_every) + 2
    snapshots = steps // int(cfg.weight_snapshot_every) + 2
    per_sample = elem * (B * nx + 2 * B * N * n + RECORDED_PAIR_SIGNALS * B * N + B + 2 * B * nx) + 8 * B
    weights, features = _parameters_per_agent(cfg, n)
    record = 2 * samples * per_sample  # the list of samples and the stacked record exist together at the end
    snapshot_bytes = 2 * snapshots * B * N * weights * elem
    working = WORKING_COPIES * B * N * max(weights, int(cfg.observer.width) * n) * elem
    observers = B * N * weights * elem + features * 8 + working
    return MemoryEstimate(record=record, snapshots=snapshot_bytes, observers=observers)


def estimate_swarm_bytes(cfg: ScenarioConfig) -> MemoryEstimate:
    """An estimate of the memory a swarm run of ``cfg`` (a :class:`~aicbf_torch.scenarios.swarm.SwarmConfig`)
    needs: each of its ``M`` controlled agents observes its ``M - 1 + K`` neighbours, so the observers and the
    rows are those of a single-agent run of batch ``B M`` with ``M - 1 + K`` agents, and the pair metrics hold
    ``(B, M, M)`` distances every step."""
    elem = 4 if cfg.dtype == "float32" else 8
    B, M, K = int(cfg.batch), int(cfg.n_controlled), int(cfg.n_agents)
    N = M - 1 + K
    n = len(cfg.observer.A)
    nx = len(cfg.x0)
    samples = cfg.steps // int(cfg.record_every) + 2
    per_sample = elem * B * (2 * M * nx + K * n + 2)
    record = 2 * samples * per_sample
    weights, features = _parameters_per_agent(cfg, n)
    working = WORKING_COPIES * B * M * N * max(weights, int(cfg.observer.width) * n) * elem
    pairs = (RECORDED_PAIR_SIGNALS * elem + 2) * B * M * max(N, M)
    observers = B * M * N * weights * elem + features * 8 + working + pairs
    return MemoryEstimate(record=record, snapshots=0, observers=observers)


def estimate_bytes(cfg: ScenarioConfig) -> MemoryEstimate:
    """:func:`estimate_swarm_bytes` of a swarm scenario, :func:`estimate_run_bytes` of any other."""
    return estimate_swarm_bytes(cfg) if getattr(cfg, "swarm", None) is not None else estimate_run_bytes(cfg)


TENSORBOARD_PER_RECORD_BYTE = 4
"""Bytes of TensorBoard events written per byte of the in-memory record (measured: 8.5 MB of events for a 2.2 MB
record of ``random``, T = 15 s)."""
FIGURES_BYTES = 10 * 10**6
"""An upper bound of the figures and the summary of one run."""


def estimate_output_bytes(cfg: ScenarioConfig, *, figures: bool = True, tensorboard: bool = True) -> int:
    """An estimate of the bytes one run of ``cfg`` writes into its folder (events, figures, summary)."""
    from .experiment import MAX_EVENT_SCENARIOS

    record = estimate_bytes(cfg).record
    written = min(int(cfg.batch), MAX_EVENT_SCENARIOS) / int(cfg.batch)  # events of the first scenarios only
    events = int(TENSORBOARD_PER_RECORD_BYTE * record * written)
    return events * bool(tensorboard) + FIGURES_BYTES * bool(figures) + 10**6


def check_free_space(folder: os.PathLike | str, needed: int, what: str = "the run",
                     fix: str = "write less (--no-tensorboard, --no-figures, --record-every K)") -> None:
    """Raise :class:`ConfigError` when the file system of ``folder`` (or of its nearest existing parent) has fewer
    than ``needed`` bytes free; ``fix`` ends the message."""
    import shutil
    from pathlib import Path

    from .outputs import nearest_existing

    try:
        free = shutil.disk_usage(nearest_existing(Path(folder).absolute())).free
    except OSError:
        return
    if free < needed:
        raise ConfigError(f"{what} writes about {format_bytes(needed)} into {folder}, but its file system has "
                          f"{format_bytes(free)} free; free some space, choose another --out, or {fix}")


def available_memory() -> int | None:
    """The bytes of memory available to a new allocation (``MemAvailable`` of ``/proc/meminfo``), or ``None``."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def check_device(cfg: ScenarioConfig) -> None:
    """Raise :class:`ConfigError` unless ``cfg.device`` names a device this PyTorch build can use."""
    device = torch.device(cfg.device)  # the name itself is checked by ScenarioConfig
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device {cfg.device!r}: CUDA is not available on this machine "
                              "(torch.cuda.is_available() is False); use --device cpu (--set device=cpu, "
                              "device='cpu' in Python)")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ConfigError(f"device {cfg.device!r}: only {count} CUDA device(s) exist; use cuda:0 .. "
                              f"cuda:{count - 1}")
    elif device.type == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ConfigError(f"device {cfg.device!r}: MPS is not available on this machine; use --device cpu "
                              "(--set device=cpu, device='cpu' in Python)")


def _count(value: int) -> str:
    if value < 10**12:
        return str(value)
    return f"{float(value):.3g}" if value < 10**300 else f"1e{len(str(value)) - 1}"


def check_memory(cfg: ScenarioConfig, available: int | None = None, what: str = "the run",
                 fix: str | None = None) -> MemoryEstimate:
    """Raise :class:`ConfigError` when :func:`estimate_bytes` of ``cfg`` exceeds the available memory.

    ``available`` defaults to :func:`available_memory`; with neither known nothing is refused.
    Only CPU runs are checked (a GPU's memory is not the machine's). ``fix`` replaces the advice
    at the end of the message.
    """
    estimate = estimate_bytes(cfg)
    if torch.device(cfg.device).type != "cpu":
        return estimate
    available = available_memory() if available is None else available
    if available is None or estimate.total <= available:
        return estimate
    if fix is None:
        fix = (f"record less often (--record-every K or --set record_every=K, now {cfg.record_every}), or lower "
               "the batch, T or observer.width, or raise dt")
    agents = (f"{_count(cfg.n_controlled)} controlled and {cfg.n_agents} external agents"
              if getattr(cfg, "swarm", None) is not None else f"{cfg.n_agents} agents")
    raise ConfigError(
        f"{what} ({cfg.name}, batch={_count(cfg.batch)}, {agents}, observer.width="
        f"{_count(cfg.observer.width)}, {_count(cfg.steps)} steps) needs about {format_bytes(estimate.total)} of "
        f"memory (record {format_bytes(estimate.record)}, weight snapshots {format_bytes(estimate.snapshots)}, "
        f"observers {format_bytes(estimate.observers)}) but {format_bytes(available)} is available; {fix}"
    )


def check_resources(cfg: ScenarioConfig, what: str = "the run", fix: str | None = None) -> MemoryEstimate:
    """:func:`check_device` and :func:`check_memory` of ``cfg``; returns the memory estimate."""
    check_device(cfg)
    return check_memory(cfg, what=what, fix=fix)
