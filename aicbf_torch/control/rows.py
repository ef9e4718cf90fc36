"""The controller's torch half as one module: barrier rows and CLF terms from one step's signals.

:class:`RowsAndCLF` evaluates ``f(x)``, ``g(x)``, the barrier rows
(:func:`~aicbf_torch.barriers.lie.barrier_rows`, autodiff or a barrier's closed form) and the CLF
terms; its forward returns plain tensors, so it runs eagerly or compiled
(:func:`aicbf_torch.compiling.compiled`) with the same results.
"""

from __future__ import annotations

import torch
from torch import nn

from ..barriers.base import Barrier
from ..barriers.class_k import ClassK
from ..barriers.lie import BarrierRows, barrier_rows
from .clf import CLF, CLFTerms

RowTensors = tuple[torch.Tensor | None, ...]


class RowsAndCLF(nn.Module):
    """``forward(x, zhat, zhat_dot, zhat_ddot, margin, margin_dot, margin_ddot)`` -> the rows' and the
    CLF's tensors (:meth:`unpack` turns them into :class:`BarrierRows`, :class:`CLFTerms`, ``f``, ``g``).

    Args:
        dynamics: the local model (``f``, ``g``, optionally ``f_jacobian``).
        barrier: the barrier.
        class_k: the outer class-K function of the rows.
        clf: the CLF (holding its destination).
    """

    def __init__(self, dynamics: nn.Module, barrier: Barrier, class_k: ClassK, clf: CLF) -> None:
        super().__init__()
        self.dynamics, self.clf = dynamics, clf
        self.barrier, self.class_k = barrier, class_k

    def forward(
        self,
        x: torch.Tensor,
        zhat: torch.Tensor,
        zhat_dot: torch.Tensor,
        zhat_ddot: torch.Tensor | None,
        margin: torch.Tensor,
        margin_dot: torch.Tensor | None,
        margin_ddot: torch.Tensor | None,
    ) -> RowTensors:
        dyn = self.dynamics
        f, g = dyn.f(x), dyn.g(x)  # (B, n), (B, n, m)
        rows = barrier_rows(self.barrier, x, f, g, zhat, zhat_dot, margin, margin_dot, self.class_k, f_fn=dyn.f,
                            zhat_ddot=zhat_ddot, validate=False, f_jacobian=getattr(dyn, "f_jacobian", None),
                            margin_ddot=margin_ddot)
        clf = self.clf(x, f, g)
        return (rows.h, rows.Lf_h, rows.Lg_h, rows.LF_h, rows.margin_term, rows.class_k_term, rows.psi,
                clf.V, clf.Lf_V, clf.Lg_V, f, g)

    @staticmethod
    def unpack(out: RowTensors) -> tuple[BarrierRows, CLFTerms, torch.Tensor, torch.Tensor]:
        """``(rows, clf_terms, f (B, n), g (B, n, m))`` from :meth:`forward`'s tensors."""
        return BarrierRows(*out[:7]), CLFTerms(*out[7:10]), out[10], out[11]
