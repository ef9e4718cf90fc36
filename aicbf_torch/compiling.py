"""Compiled module forwards, built once per structure and shared by every module of that structure.

The closed loop's torch parts (:class:`~aicbf_torch.sim.step.ControlHalf`: the learning law's step,
the barrier signals, the rows with the CLF terms; :class:`~aicbf_torch.sim.step.Plant`: the
held-input integration step) are modules whose ``forward`` reads only its inputs and the module's
tensors and settings. :func:`compiled` compiles ``module(*args)`` with ``torch.compile`` (static
shapes, one graph, the module an argument) once per *structure* -- every submodule's class and
plain settings and every tensor's shape, dtype, device and layout (:func:`structure_key`) -- and
reuses the compiled function for every later module of that structure: ``torch.compile`` lifts a
module's parameters and buffers into graph inputs and guards their shapes and the settings'
values, so a second run of a scenario in the same process, or a run with other weights, goals or
gains, pays no compile. The inductor's on-disk cache (``TORCHINDUCTOR_CACHE_DIR``, on by default)
shortens the compile in later processes. Where compiling fails (no C compiler, an unsupported
operation in a user network) the failure is warned once and the module runs eagerly.
"""

from __future__ import annotations

import functools
import json
import time
import types
import warnings
from collections.abc import Callable

import torch
from torch import nn


def _tensors(module: nn.Module) -> dict[str, torch.Tensor]:
    """Every parameter and buffer of ``module`` by name."""
    out = {name: p.detach() for name, p in module.named_parameters()}
    out.update({name: b for name, b in module.named_buffers()})
    return out


def _plain(value: object, depth: int = 0) -> object:
    """A JSON-able description of a setting for grouping compiled functions: numbers and strings as they
    are, tensors by shape and dtype, functions and classes by name, modules by class (a registered
    submodule is described on its own), other objects by class and (three levels deep) their attributes.

    Only a grouping: the compiled function's own guards decide whether a module can reuse a graph."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(v, depth + 1) for v in value]
    if isinstance(value, dict):
        return [[_plain(k, depth + 1), _plain(v, depth + 1)] for k, v in value.items()]
    if isinstance(value, torch.Tensor):
        return ["tensor", list(value.shape), str(value.dtype)]
    if isinstance(value, nn.Module):
        return ["module", type(value).__qualname__]
    if hasattr(value, "__code__"):  # a function: its name, defaults and closure (a factory's closures differ there)
        cells = [_plain(c.cell_contents, depth + 1) if depth < 3 else None for c in (value.__closure__ or ())
                 if _filled(c)]
        return [value.__qualname__, _plain(value.__defaults__, depth + 1), cells]
    if isinstance(value, type) or callable(value) and not hasattr(value, "__dict__"):
        return getattr(value, "__qualname__", type(value).__qualname__)
    attrs = getattr(value, "__dict__", None)
    if attrs is None or depth >= 3:
        return type(value).__qualname__
    skip = ("state", "param_groups") if isinstance(value, torch.optim.Optimizer) or "param_groups" in attrs else ()
    return [type(value).__qualname__,
            {k: _plain(v, depth + 1) for k, v in attrs.items() if not k.startswith("_") and k not in skip}]


def _filled(cell: object) -> bool:
    try:
        cell.cell_contents  # noqa: B018
    except ValueError:
        return False
    return True


def structure_key(module: nn.Module) -> str:
    """A grouping key of ``module``'s structure: every submodule's class and plain settings (numbers,
    strings, flags, functions by name, defaults and closure) and every tensor's shape, dtype, device and
    layout. Modules of one key share one compiled function (one code object for dynamo)."""

    def settings(m: nn.Module) -> dict:
        return {k: _plain(v) for k, v in vars(m).items() if not k.startswith("_") and k != "training"}

    parts = {name or "root": [type(m).__module__ + "." + type(m).__qualname__, settings(m),
                              getattr(m, "_time_varying", None)]
             for name, m in module.named_modules()}
    tensors = {name: [list(t.shape), str(t.dtype), str(t.device), t.is_contiguous()]
               for name, t in _tensors(module).items()}
    return json.dumps([parts, tensors], sort_keys=True, default=repr)


class CompiledForward:
    """``module(*args)`` compiled with ``torch.compile`` (static shapes, one graph); call it with any module
    of the first one's structure (:func:`structure_key`).

    The first call traces and compiles (its wall time in :attr:`compile_s`); if compiling fails the
    failure is warned once and kept in :attr:`failed`, and every call runs the module eagerly.
    """

    def __init__(self, module: nn.Module) -> None:
        self.name = type(module).__name__
        self.compile_s: float | None = None
        self.failed: str | None = None

        def pure(m: nn.Module, *args: object) -> object:
            return m(*args)

        # one code object per structure: dynamo keeps its compiled graphs (and their limit) per code object
        code = pure.__code__.replace(co_name=f"{self.name}_forward_{len(_COMPILED)}")
        own = types.FunctionType(code, pure.__globals__, code.co_name, None, pure.__closure__)
        self._fn = torch.compile(own, dynamic=False, fullgraph=True)

    def __call__(self, module: nn.Module, *args: object) -> object:
        if self.failed is not None:
            return module(*args)
        started = time.perf_counter() if self.compile_s is None else 0.0
        try:
            out = self._fn(module, *args)
        except _compiler_errors() as exc:
            # run eagerly: an error there is the module's own (raised as such); otherwise the compiler failed
            out = module(*args)
            first = str(exc).splitlines()[0] if str(exc) else ""
            self.failed = f"{type(exc).__name__}: {first}"
            warnings.warn(f"torch.compile failed on {self.name} ({self.failed}); running it eagerly (the same "
                          "results, slower)", RuntimeWarning, stacklevel=3)
            return out
        if self.compile_s is None:
            self.compile_s = time.perf_counter() - started
        return out


@functools.cache
def _compiler_errors() -> tuple[type[BaseException], ...]:
    """The compiler's own exception types, imported at the first error (torch._dynamo costs a second to import)."""
    import torch._dynamo.exc

    errors: tuple[type[BaseException], ...] = (torch._dynamo.exc.TorchDynamoException,
                                               torch._dynamo.exc.FailOnRecompileLimitHit)
    try:
        from torch._inductor.exc import InductorError

        errors += (InductorError,)
    except ImportError:  # pragma: no cover - older torch
        pass
    return errors


_COMPILED: dict[str, CompiledForward] = {}


def compiled(module: nn.Module) -> Callable[..., object]:
    """``module``'s forward, compiled once per structure in this process and shared by every module of
    that structure (a second run of a scenario pays no compile)."""
    key = structure_key(module)
    step = _COMPILED.get(key)
    if step is None:
        step = _COMPILED[key] = CompiledForward(module)

    def call(*args: object) -> object:
        return step(module, *args)

    call.compiled = step  # type: ignore[attr-defined]
    return call


def compile_failures() -> dict[str, str]:
    """Why compiling failed, by class name, for every compiled forward that fell back to eager."""
    return {step.name: step.failed for step in _COMPILED.values() if step.failed}


def compile_seconds() -> dict[str, float]:
    """Compile wall time of every compiled forward built in this process so far, by class name (summed)."""
    out: dict[str, float] = {}
    for step in _COMPILED.values():
        if step.compile_s is not None:
            out[step.name] = out.get(step.name, 0.0) + step.compile_s
    return out


__all__ = ["CompiledForward", "compile_failures", "compile_seconds", "compiled", "structure_key"]
