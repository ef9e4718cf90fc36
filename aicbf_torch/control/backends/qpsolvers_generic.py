"""Any qpsolvers backend through ``qpsolvers.solve_problem`` (CSC matrices for sparse-only backends)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse

from .base import QPBackend


class QpsolversBackend(QPBackend):
    """``qpsolvers.solve_problem(problem, solver=name, **options)`` per problem."""

    def __init__(self, name: str, options: Mapping[str, Any]) -> None:
        super().__init__()
        self.name = name
        self.options = dict(options)
        self._sparse = name not in qpsolvers.dense_solvers

    def solve_one(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
        if self._sparse:
            problem = qpsolvers.Problem(scipy.sparse.csc_matrix(P), q, scipy.sparse.csc_matrix(G), h)
        else:
            problem = qpsolvers.Problem(P, q, G, h)
        sol = qpsolvers.solve_problem(problem, solver=self.name, **self.options)
        if not sol.found or sol.x is None:
            return None
        return np.asarray(sol.x)
