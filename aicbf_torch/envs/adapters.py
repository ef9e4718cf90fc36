"""The one adapter between the safety controller and a safety filter: a CLF row that never binds.

The controller's QP (eq. 38) trades ``|u - u_nom|^2`` against the slack ``delta`` of its CLF row
``Lf_V + Lg_V u + c V <= delta``, which pulls every input toward the scenario's destination. A safety
filter for a learning policy should change the policy's action only where the barrier rows demand it, so
:class:`SafetyFilter` (``goal_clf=False``, its default) gives the controller :class:`NoGoalCLF`: the row
reads ``0 <= delta``, ``delta = 0`` at the optimum, and the QP is ``min |u - u_nom|^2`` subject to the
barrier rows and the input box.
"""

from __future__ import annotations

import torch

from ..control.clf import CLF, CLFTerms
from ..control.controller import SafetyController


class NoGoalCLF(CLF):
    """A CLF with ``V = 0``, ``Lf_V = 0``, ``Lg_V = 0`` at every state: its QP row never binds."""

    def forward(self, x: torch.Tensor, f: torch.Tensor, g: torch.Tensor) -> CLFTerms:
        """Zero terms for ``x (B, n)``, ``f (B, n)``, ``g (B, n, m)``: ``V``, ``Lf_V`` ``(B,)``, ``Lg_V`` ``(B, m)``."""
        zeros = x.new_zeros(x.shape[0])
        return CLFTerms(zeros, zeros.clone(), x.new_zeros(x.shape[0], g.shape[-1]))


def drop_goal_row(controller: SafetyController) -> None:
    """Make ``controller``'s CLF row inert (:class:`NoGoalCLF`); call it before the loop's parts are built
    (:func:`aicbf_torch.sim.closed_loop.prepare` reads the controller's CLF)."""
    controller.clf = NoGoalCLF()


__all__ = ["NoGoalCLF", "drop_goal_row"]
