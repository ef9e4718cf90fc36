"""The interface every QP backend implements, and the per-problem loop of the numpy backends."""

from __future__ import annotations

import time

import numpy as np
import torch

from ..problem import QPProblem


class QPBackend:
    """Solves a batch of QPs. Subclasses implement :meth:`solve_batch`, or :meth:`solve_one` for a
    backend that takes one numpy problem at a time.

    Attributes:
        name: the solver's name, as in ``ControllerConfig.solver``.
        last_error: the last exception a solve raised (``"Type: message"``), for the failure warning.
        solve_time: seconds spent in the solver since construction.
    """

    name = "?"

    def __init__(self) -> None:
        self.last_error: str | None = None
        self.solve_time = 0.0

    def solve(self, problem: QPProblem) -> torch.Tensor:
        """``(B, nv)`` solutions on the problem's device, NaN rows where a problem was not solved."""
        t0 = time.perf_counter()
        try:
            return self.solve_batch(problem)
        finally:
            self.solve_time += time.perf_counter() - t0

    def solve_batch(self, problem: QPProblem) -> torch.Tensor:
        P = np.diag(problem.P.cpu().numpy())
        q, G, h = (t.cpu().numpy() for t in (problem.q, problem.G, problem.h))
        z = np.full(q.shape, np.nan)
        for b in range(q.shape[0]):
            try:
                x = self.solve_one(P, q[b], G[b], h[b])
            except Exception as exc:  # noqa: BLE001 - a backend crash is a failed solve; the policy handles it
                self.last_error = f"{type(exc).__name__}: {exc}"
                continue
            if x is not None:
                z[b] = x
        return torch.from_numpy(z).to(problem.q.device)

    def solve_one(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
        """One problem (``P`` dense ``(nv, nv)``); ``None`` when the solver reports no solution. Exceptions
        propagate (the batch loop counts them as failures; the settings probe reports them)."""
        raise NotImplementedError
