"""Extended class-K functions ``a(h)`` for the barrier rows, selected by name with a gain."""

from __future__ import annotations

import math

import torch

from ..exceptions import ConfigError
from ..registry import Registry


class ClassK:
    """Extended class-K function: strictly increasing on the reals, ``a(0) = 0``.

    Subclasses implement :meth:`__call__` with torch ops (elementwise, any shape), so that
    the high-order barrier can differentiate through it.
    """

    name = "class_k"

    def __init__(self, gain: float = 1.0) -> None:
        if not (isinstance(gain, (int, float)) and math.isfinite(gain) and gain > 0):
            raise ConfigError(f"class-K gain must be a finite number > 0, got {gain!r}")
        self.gain = float(gain)

    def __call__(self, h: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(gain={self.gain})"


CLASS_K: Registry[type[ClassK]] = Registry("class-K function")


@CLASS_K.register("linear")
class LinearClassK(ClassK):
    """``a(h) = k h``."""

    name = "linear"

    def __call__(self, h: torch.Tensor) -> torch.Tensor:
        return self.gain * h


@CLASS_K.register("cubic")
class CubicClassK(ClassK):
    """``a(h) = k h^3``: weak near the boundary, strong far from it."""

    name = "cubic"

    def __call__(self, h: torch.Tensor) -> torch.Tensor:
        return self.gain * h**3


def make_class_k(name: str | ClassK, gain: float = 1.0) -> ClassK:
    """The class-K function registered as ``name`` with ``gain``; a :class:`ClassK` passes through."""
    if isinstance(name, ClassK):
        return name
    return CLASS_K.get(name)(gain)
