"""Compiled module forwards, built once per structure and shared by every module of that structure.

The closed loop's torch parts (the held-input integration step, the observers' second derivative,
the barrier rows with the CLF terms) are modules whose ``forward`` depends only on its inputs and
the module's tensors. :func:`compiled` compiles such a forward with ``torch.compile`` (static
shapes, one graph) once per *structure* -- every submodule's class and plain settings, every
tensor's shape, dtype, device and layout (:func:`structure_key`) -- and calls the compiled function
with each module's own tensors through ``torch.func.functional_call``. A second run of a scenario
in the same process therefore pays no compile, and a run with other weights, goals or gains of the
same shapes reuses it too. The inductor's on-disk cache (``TORCHINDUCTOR_CACHE_DIR``, on by
default) shortens the compile in later processes. Where compiling fails (no C compiler, an
unsupported operation in a user network) the failure is warned once and the module runs eagerly.
"""

from __future__ import annotations

import copy
import json
import time
import types
import warnings
from collections.abc import Callable

import torch
from torch import nn


def _tensors(module: nn.Module) -> dict[str, torch.Tensor]:
    """Every parameter and buffer of ``module`` by name, detached (the functional call's inputs)."""
    out = {name: p.detach() for name, p in module.named_parameters()}
    out.update({name: b for name, b in module.named_buffers()})
    return out


def _plain(value: object, depth: int = 0) -> object:
    """A JSON-able description of a plain setting: numbers and strings as they are, functions by
    identity, other objects by class and (three levels deep) their own attributes."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(v, depth + 1) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v, depth + 1) for k, v in value.items()}
    if isinstance(value, torch.Tensor):
        return ["tensor", list(value.shape), str(value.dtype), value.tolist() if value.numel() <= 16 else id(value)]
    if callable(value) and not hasattr(value, "__dict__") or isinstance(value, type) or hasattr(value, "__code__"):
        return [getattr(value, "__qualname__", type(value).__qualname__), id(value)]
    attrs = getattr(value, "__dict__", None)
    if attrs is None or depth >= 3:
        return [type(value).__qualname__, id(value)]
    return [type(value).__qualname__, {k: _plain(v, depth + 1) for k, v in attrs.items() if not k.startswith("__")}]


def structure_key(module: nn.Module) -> str:
    """What a compiled ``module.forward`` depends on beyond its tensors' values: every submodule's class
    and plain settings (numbers, strings, flags, functions by identity) and every tensor's shape, dtype,
    device and layout."""

    def settings(m: nn.Module) -> dict:
        return {k: _plain(v) for k, v in vars(m).items() if not k.startswith("_") and k != "training"}

    parts = {name or "root": [type(m).__module__ + "." + type(m).__qualname__, settings(m),
                              getattr(m, "_time_varying", None)]
             for name, m in module.named_modules()}
    tensors = {name: [list(t.shape), str(t.dtype), str(t.device), t.is_contiguous()]
               for name, t in _tensors(module).items()}
    return json.dumps([parts, tensors], sort_keys=True, default=repr)


class CompiledForward:
    """``template.forward`` compiled with ``torch.compile`` (static shapes, one graph); call it with any
    module of the template's structure (:func:`structure_key`), whose tensors enter through
    ``torch.func.functional_call``.

    The first call traces and compiles (its wall time in :attr:`compile_s`); if compiling fails the
    failure is warned once and kept in :attr:`failed`, and every call runs the module eagerly.
    """

    def __init__(self, module: nn.Module) -> None:
        self.name = type(module).__name__
        self.compile_s: float | None = None
        self.failed: str | None = None
        # a private copy: its tensors are never the ones passed in, so the graph's guards hold for every module
        template = copy.deepcopy(module)

        def pure(tensors: dict[str, torch.Tensor], *args: torch.Tensor) -> object:
            return torch.func.functional_call(template, tensors, args)

        # one code object per structure: dynamo keeps its compiled graphs (and their limit) per code object
        code = pure.__code__.replace(co_name=f"{self.name}_forward_{len(_COMPILED)}")
        own = types.FunctionType(code, pure.__globals__, code.co_name, None, pure.__closure__)
        self._fn = torch.compile(own, dynamic=False, fullgraph=True)

    def __call__(self, module: nn.Module, *args: torch.Tensor) -> object:
        if self.failed is not None:
            return module(*args)
        tensors = _tensors(module)
        if self.compile_s is not None:
            return self._fn(tensors, *args)
        started = time.perf_counter()
        try:
            out = self._fn(tensors, *args)
        except Exception as exc:  # noqa: BLE001 - a compiler failure of any kind falls back to eager
            first = str(exc).splitlines()[0] if str(exc) else ""
            self.failed = f"{type(exc).__name__}: {first}"
            warnings.warn(f"torch.compile failed on {self.name} ({self.failed}); running it eagerly (the same "
                          "results, slower)", RuntimeWarning, stacklevel=3)
            return module(*args)
        self.compile_s = time.perf_counter() - started
        return out


_COMPILED: dict[str, CompiledForward] = {}


def compiled(module: nn.Module) -> Callable[..., object]:
    """``module``'s forward, compiled once per structure in this process and shared by every module of
    that structure (a second run of a scenario pays no compile)."""
    key = structure_key(module)
    step = _COMPILED.get(key)
    if step is None:
        step = _COMPILED[key] = CompiledForward(module)

    def call(*args: torch.Tensor) -> object:
        return step(module, *args)

    call.compiled = step  # type: ignore[attr-defined]
    return call


def compile_seconds() -> dict[str, float]:
    """Compile wall time of every compiled forward built in this process so far, by class name (summed)."""
    out: dict[str, float] = {}
    for step in _COMPILED.values():
        if step.compile_s is not None:
            out[step.name] = out.get(step.name, 0.0) + step.compile_s
    return out


__all__ = ["CompiledForward", "compile_seconds", "compiled", "structure_key"]
