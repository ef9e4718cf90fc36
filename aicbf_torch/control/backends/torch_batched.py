"""The batched interior point of :mod:`aicbf_torch.control.batched_qp`: every problem in one call."""

from __future__ import annotations

import torch

from ..batched_qp import solve_batched_qp
from ..problem import QPProblem
from .base import QPBackend


class TorchBatchedBackend(QPBackend):
    """:func:`~aicbf_torch.control.batched_qp.solve_batched_qp` on the whole batch, on its device."""

    name = "torch_batched"

    def solve_batch(self, problem: QPProblem) -> torch.Tensor:
        sol = solve_batched_qp(problem.P, problem.q, problem.G, problem.h)
        return torch.where(sol.converged.unsqueeze(-1), sol.z, torch.nan)
