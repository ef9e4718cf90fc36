"""Barrier functions of one (local agent, external agent) pair, written once as torch functions.

A barrier is ``h(x: (n,), zhat: (n,), margin: ()) -> ()`` for ONE pair. The project maps it over
the batch ``(B, N)`` with ``torch.func.vmap`` and derives its Lie derivatives by autograd (see
:mod:`aicbf_torch.barriers.lie`), so a user barrier needs no hand derivation: write ``h`` with
torch ops (no in-place writes, no Python branching on tensor values, ``torch.where`` instead).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..exceptions import ConfigError
from ..registry import Registry
from .class_k import ClassK, LinearClassK


class Barrier:
    """Base class of a barrier ``h(x, zhat, margin)`` of one pair; the safe set is ``h >= 0``.

    Attributes:
        name: registry name.
        relative_degree: 1 (the input shows up in ``h'``) or 2 (it shows up in ``h''``;
            handled as a high-order CBF, see :func:`aicbf_torch.barriers.lie.barrier_rows`).
        uses_margin: whether ``h`` depends on the estimation margin.
        produces_rows: ``False`` for the no-barrier mode (no QP rows at all).
        alpha1: for ``relative_degree == 2``, the inner class-K function of
            ``psi1 = h' + alpha1(h)``.
        error_indices: the state entries of ``zhat`` the barrier reads (its margin must bound the
            estimation error of these; ``None``: the whole state).
    """

    name = "custom"
    relative_degree: int = 1
    uses_margin: bool = True
    produces_rows: bool = True
    alpha1: ClassK | None = None
    error_indices: tuple[int, ...] | None = None

    def h(self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        """Barrier value ``()`` of one pair: ``x`` ``(n,)``, ``zhat`` ``(n,)``, ``margin`` ``()``."""
        raise NotImplementedError

    def __call__(self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        return self.h(x, zhat, margin)

    def values(self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        """``h`` of every pair: ``x (B, n)``, ``zhat (B, N, n)``, ``margin (B, N)`` -> ``(B, N)``.

        ``vmap`` of :meth:`h` by default; shipped barriers override it in closed form.
        """
        return torch.func.vmap(torch.func.vmap(self.h, in_dims=(None, 0, 0)))(x, zhat, margin)

    def lie_terms(
        self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | float, torch.Tensor] | None:
        """Closed-form ``(dh/dx (B, N, n), dh/dzhat (B, N, n), dh/dmargin, h (B, N))``, or ``None``.

        ``None`` (the default) makes :func:`~aicbf_torch.barriers.lie.barrier_rows` use autograd;
        a barrier with a hand derivation returns it here (``dh/dmargin`` may be a number). A test
        must show it equals the autograd terms.
        """
        return None

    def default_zhat_ddot(self, zhat_dot: torch.Tensor) -> torch.Tensor:
        """``zhat''`` ``(B, N, n)`` used by a relative-degree-2 row when none is given: zero."""
        return torch.zeros_like(zhat_dot)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class FunctionBarrier(Barrier):
    """Wraps a user function ``fn(x: (n,), zhat: (n,), margin: ()) -> ()`` as a :class:`Barrier`.

    Example:
        >>> def ellipse(x, zhat, margin):
        ...     d = x[:2] - zhat[:2]
        ...     return d[0] ** 2 / 4 + d[1] ** 2 - (1 + margin) ** 2
        >>> barrier = FunctionBarrier(ellipse, relative_degree=2)
    """

    def __init__(
        self,
        fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
        *,
        relative_degree: int = 1,
        alpha1: ClassK | None = None,
        uses_margin: bool = True,
        name: str | None = None,
    ) -> None:
        if not callable(fn):
            raise ConfigError(f"barrier function must be callable, got {type(fn).__name__}")
        if relative_degree not in (1, 2):
            raise ConfigError(f"relative_degree must be 1 or 2, got {relative_degree!r}")
        self.fn = fn
        self.relative_degree = relative_degree
        self.alpha1 = (alpha1 or LinearClassK(1.0)) if relative_degree == 2 else alpha1
        self.uses_margin = uses_margin
        self.name = name or getattr(fn, "__name__", "custom")

    def h(self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        return self.fn(x, zhat, margin)

    def __repr__(self) -> str:
        return f"FunctionBarrier({self.name}, relative_degree={self.relative_degree})"


BARRIERS: Registry[type[Barrier]] = Registry("barrier")


def as_barrier(barrier: Barrier | Callable[..., torch.Tensor]) -> Barrier:
    """A :class:`Barrier` as is; a plain function wrapped as a relative-degree-1 :class:`FunctionBarrier`."""
    if isinstance(barrier, Barrier):
        return barrier
    return FunctionBarrier(barrier)
