"""The step's halves as pure exported programs, built by AOTInductor and cached on disk.

``ScenarioConfig.compile_backend = "aoti"`` (with ``compile``) runs each torch half of the step
(:class:`~aicbf_torch.sim.step.ControlHalf`, everything before the QP;
:class:`~aicbf_torch.sim.step.PlantWithInside`, the integration after it with the least pair distance inside
it) as a pure function: every parameter and buffer of the module is an explicit
input, and the parameters the learning law updates come back as explicit outputs,
``(outputs, W_next) = half(W, buffers, *inputs)``. The function is traced with ``torch.export`` (non-strict,
on a copy of the module, so tracing leaves the live one as it was), compiled by AOTInductor into a package
and called through the package's loader; the new weights are copied into the module's parameters after the
call, so the rest of the loop, and the user, see the weights the law wrote.

The package is kept under :func:`cache_dir` by a key of the exported program itself: its graph (every
operation and the settings baked into it as constants), its signature, the values of its tensor constants,
the shapes and dtypes of its inputs, the torch version and the machine. Another scenario of the same
structure (other starts, goals, gains held in buffers, weights) reuses the package; a setting baked into the
graph builds a new one. A package that cannot be read is rebuilt; processes building the same package take
turns (a file lock), so it is built once. Where exporting or building fails (no C++ compiler, an unwritable
cache folder, an operation ``torch.export`` cannot trace) the failure is warned and the half runs eagerly.
Measured: the control half of the shipped ``linear_in_w`` network exports; that of the shipped ``mlp`` does not
(its law step, through the network's parameter list and ``torch.func.vjp``, fails to trace) and runs eagerly.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import hashlib
import os
import platform
import shutil
import tempfile
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn
from torch.utils import _pytree as pytree

CACHE_ENV = "AICBF_CACHE_DIR"
"""Environment variable naming the folder of the AOTInductor packages (default ``~/.cache/aicbf-torch``)."""


def cache_dir() -> Path:
    """The folder holding the AOTInductor packages: ``$AICBF_CACHE_DIR/aoti``, else
    ``$XDG_CACHE_HOME/aicbf-torch/aoti``, else ``~/.cache/aicbf-torch/aoti``."""
    root = os.environ.get(CACHE_ENV)
    if root:
        return Path(root).expanduser() / "aoti"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "aicbf-torch" / "aoti"


class _Pure(nn.Module):
    """``forward(params, buffers, *args) -> (module(*args), params after the call)`` by ``functional_call`` on
    clones of ``params`` (what the module writes in place becomes an output)."""

    def __init__(self, module: nn.Module, param_names: list[str], buffer_names: list[str]) -> None:
        super().__init__()
        self.__dict__["inner"] = module  # not a submodule: its tensors enter only as the explicit inputs
        self.param_names, self.buffer_names = param_names, buffer_names

    def forward(self, params: list[torch.Tensor], buffers: list[torch.Tensor], *args: object) -> tuple:
        params = [p.clone() for p in params]
        tensors = {**dict(zip(self.param_names, params, strict=True)),
                   **dict(zip(self.buffer_names, buffers, strict=True))}
        return torch.func.functional_call(self.inner, tensors, args, strict=True), params


def program_key(program: torch.export.ExportedProgram) -> str:
    """The cache key of an exported program: a SHA-256 of its graph and every sub-graph (the code of each, with
    the settings baked into it), its signature, its tensor constants' values, the shapes, strides, dtypes and
    devices of its inputs, the torch version, the CPU's instruction set and the machine."""
    digest = hashlib.sha256()
    cuda = (torch.cuda.get_device_capability() if torch.cuda.is_available() and torch.cuda.is_initialized()
            else None)
    for part in (str(program.graph_signature), str(program.call_spec), torch.__version__, platform.machine(),
                 platform.processor(), torch.backends.cpu.get_cpu_capability(), str(cuda)):
        digest.update(part.encode())
        digest.update(b"\0")
    for name, sub in program.graph_module.named_modules():
        code = getattr(sub, "code", None)
        if code is not None:
            digest.update(f"{name}:".encode())
            digest.update(code.encode())
    for node in program.graph.nodes:
        if node.op == "placeholder" and "val" in node.meta and isinstance(node.meta["val"], torch.Tensor):
            val = node.meta["val"]
            digest.update(f"{node.name}:{tuple(val.shape)}:{tuple(val.stride())}:{val.dtype}:{val.device}".encode())
    for name in sorted(program.constants):
        value = program.constants[name]
        digest.update(name.encode())
        if isinstance(value, torch.Tensor):
            digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()[:32]


def _short(exc: BaseException) -> str:
    first = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {first}"[:300]


@dataclass
class ExportRecord:
    """What exporting one half cost and gave, for the run's report (:func:`export_records`).

    Attributes:
        name: the module's class name.
        export_s: wall time of the exports made [s]; build_s: of the AOTInductor builds (0 when every package
            came from the disk cache).
        first_call_s: wall time of the calls that exported, built or loaded a package [s].
        built: packages built; loaded: packages read from the cache.
        failed: why exporting or building failed (the module then ran eagerly), else ``None``.
        paths: the packages used.
        seq: the record's number in this process (:func:`export_mark`).
    """

    name: str
    export_s: float = 0.0
    build_s: float = 0.0
    first_call_s: float = 0.0
    built: int = 0
    loaded: int = 0
    failed: str | None = None
    paths: list[Path] = field(default_factory=list)
    seq: int = 0


class ExportedForward:
    """``module(*args)`` as an AOTInductor package (see the module docstring), built at the first call for each
    arrangement of the arguments (which of them are ``None``); call it with the same module. The module's
    parameters and buffers are gathered at the first call and read by reference after it: their values may
    change in place (as the law's update and the loop's copy of the estimates do), not the tensors.

    Attributes:
        record: the :class:`ExportRecord` of this forward.
    """

    def __init__(self, module: nn.Module) -> None:
        global _COUNT
        self.name = type(module).__name__
        self.param_names = [n for n, _ in module.named_parameters()]
        self.buffer_names = [n for n, _ in module.named_buffers()]
        self.record = ExportRecord(self.name, seq=_COUNT)
        _COUNT += 1
        _RECORDS.append(self.record)
        self._runners: dict[object, tuple] = {}
        self._module: nn.Module | None = None
        self._module_tensors: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None

    def _tensors(self, module: nn.Module) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        named_p, named_b = dict(module.named_parameters()), dict(module.named_buffers())
        return [named_p[n].detach() for n in self.param_names], [named_b[n] for n in self.buffer_names]

    def _build(self, module: nn.Module, inputs: tuple) -> tuple:
        started = time.perf_counter()
        pure = _Pure(copy.deepcopy(module), self.param_names, self.buffer_names)
        program = torch.export.export(pure, inputs, strict=False)
        record = self.record
        record.export_s += time.perf_counter() - started
        mutated = program.graph_signature.user_inputs_to_mutate
        if mutated:
            names = [*(f"parameter {n}" for n in self.param_names), *(f"buffer {n}" for n in self.buffer_names)]
            user = [spec.arg.name for spec in program.graph_signature.input_specs]
            written = sorted(names[user.index(a)] if a in user[:len(names)] else f"input {a}"
                             for a in mutated.values())
            raise RuntimeError(f"{self.name} writes {', '.join(written)} in place, which an exported program cannot")
        folder = cache_dir()
        path = folder / f"{self.name}-{program_key(program)}.pt2"
        device = next((t.device for t in pytree.tree_leaves(inputs) if isinstance(t, torch.Tensor)), None)
        index = device.index if device is not None and device.type == "cuda" and device.index is not None else -1
        with _build_lock(folder, path):
            runner = self._load(path, index) if path.is_file() else None
            if runner is None:
                started = time.perf_counter()
                with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as work:
                    tmp = Path(work) / path.name
                    torch._inductor.aoti_compile_and_package(program, package_path=str(tmp))
                    os.replace(tmp, path)
                record.build_s += time.perf_counter() - started
                record.built += 1
                runner = torch._inductor.aoti_load_package(str(path), device_index=index)
            else:
                record.loaded += 1
        record.paths.append(path)
        return runner.loader.run, program.call_spec.out_spec

    @staticmethod
    def _load(path: Path, index: int) -> object | None:
        try:
            return torch._inductor.aoti_load_package(str(path), device_index=index)
        except Exception as exc:  # noqa: BLE001 - an unreadable package is rebuilt, whatever broke it
            warnings.warn(f"the cached AOTInductor package {path} could not be read ({_short(exc)}); "
                          "building it again", RuntimeWarning, stacklevel=5)
            return None

    def __call__(self, module: nn.Module, *args: object) -> object:
        if self.record.failed is not None:
            return module(*args)
        if self._module_tensors is None or self._module is not module:
            self._module, self._module_tensors = module, self._tensors(module)
        params, buffers = self._module_tensors
        flat, spec = pytree.tree_flatten(args)
        entry = self._runners.get(spec)
        if entry is None:
            started = time.perf_counter()
            try:
                with torch.no_grad():
                    entry = self._runners[spec] = self._build(module, (params, buffers, *args))
            except Exception as exc:  # noqa: BLE001 - any failure to export or build falls back to eager, warned
                self.record.failed = _short(exc)
                warnings.warn(f"exporting {self.name} with AOTInductor failed ({self.record.failed}); running it "
                              f"eagerly (the same results, slower). A build needs a C++ compiler and a writable "
                              f"cache folder ({cache_dir()}, ${CACHE_ENV}); compile_backend='inductor' or "
                              "compile=false avoid it", RuntimeWarning, stacklevel=3)
                return module(*args)
            self.record.first_call_s += time.perf_counter() - started
        run, out_spec = entry
        inputs = [*params, *buffers, *(v for v in flat if isinstance(v, torch.Tensor))]
        out, new_params = pytree.tree_unflatten(run(inputs), out_spec)
        for p, new in zip(params, new_params, strict=True):
            p.copy_(new)
        return out


_RECORDS: collections.deque[ExportRecord] = collections.deque(maxlen=1000)
_COUNT = 0
STALE_BUILD_S = 3600.0
"""Age [s] after which a build folder left by a killed process is removed."""


@contextlib.contextmanager
def _build_lock(folder: Path, path: Path) -> Iterator[None]:
    """Hold ``path``'s build lock (POSIX ``flock``; elsewhere none): processes starting together build a package
    once, the later ones read it. Build folders of killed processes older than :data:`STALE_BUILD_S` go."""
    folder.mkdir(parents=True, exist_ok=True)
    now = time.time()
    for old in folder.glob(".build-*"):
        try:
            if now - old.stat().st_mtime > STALE_BUILD_S:
                shutil.rmtree(old, ignore_errors=True)
        except OSError:
            pass
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    with open(folder / f".{path.name}.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def exported(module: nn.Module) -> object:
    """``module``'s forward as a pure AOTInductor package (built or read from :func:`cache_dir` at the first
    call); the parameters the forward writes in place are written back after each call."""
    step = ExportedForward(module)

    def call(*args: object) -> object:
        return step(module, *args)

    call.exported = step  # type: ignore[attr-defined]
    return call


def export_mark() -> int:
    """The number of the next :class:`ExportRecord`: ``export_records(since=export_mark())`` after a run lists
    the run's records."""
    return _COUNT


def export_records(since: int = 0) -> list[ExportRecord]:
    """The records of the exported forwards made in this process from number ``since`` on (the last 1000 are
    kept)."""
    return [r for r in _RECORDS if r.seq >= since]


__all__ = ["CACHE_ENV", "ExportRecord", "ExportedForward", "cache_dir", "export_mark", "export_records", "exported",
           "program_key"]
