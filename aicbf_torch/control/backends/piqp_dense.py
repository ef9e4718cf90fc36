"""PIQP's dense solver, called directly as qpsolvers calls it, on one solver object per problem size."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from .base import QPBackend


class PiqpDenseBackend(QPBackend):
    """``piqp.DenseSolver`` ``setup`` + ``solve`` per problem; ``options`` are PIQP settings."""

    name = "piqp"

    def __init__(self, options: Mapping[str, Any]) -> None:
        super().__init__()
        self.options = dict(options)
        self._solvers: dict[tuple[int, int], tuple[Any, np.ndarray, np.ndarray]] = {}

    def solve_one(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
        import piqp

        key = (q.shape[0], h.shape[0])
        if key not in self._solvers:
            new = piqp.DenseSolver()
            new.settings.verbose = False
            for name, value in self.options.items():
                setattr(new.settings, name, value)
            self._solvers[key] = (new, np.zeros((0, key[0])), np.zeros(0))
        solver, A0, b0 = self._solvers[key]
        solver.setup(P, q, A0, b0, G, None, h, None, None)
        if solver.solve() != piqp.PIQP_SOLVED:
            return None
        return np.array(solver.result.x)
