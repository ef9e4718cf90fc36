"""QP backends: each only solves :class:`~aicbf_torch.control.problem.QPProblem` batches.

The infeasibility policy, the feasibility checks and the activity flags live in
:mod:`aicbf_torch.control.policy`, written once for every backend. A backend returns ``(B, nv)``
solutions with NaN rows where it did not solve a problem, and keeps the last error message it saw.

==================  =========================================================================
name                backend
==================  =========================================================================
``piqp``            PIQP's dense solver called directly, one problem at a time (default)
any qpsolvers name  ``qpsolvers.solve_problem(..., solver=name)`` one problem at a time
``torch_batched``   the batched interior point in torch, every problem at once
==================  =========================================================================

A user backend is a :class:`~aicbf_torch.control.backends.base.QPBackend` registered in
:data:`QP_BACKENDS` by a factory of the solver options; ``controller.solver`` then names it.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from ...exceptions import UnknownNameError
from ...registry import Registry
from .base import QPBackend
from .piqp_dense import PiqpDenseBackend
from .torch_batched import TorchBatchedBackend

if TYPE_CHECKING:
    from .qpsolvers_generic import QpsolversBackend

TORCH_SOLVERS = ("torch_batched", "auto")
"""Solver names beyond qpsolvers' backends: the batched interior point in torch and ``auto``
(PIQP below ``AUTO_BATCH_THRESHOLD`` scenarios, the batched solver from there on)."""

AUTO_BATCH_THRESHOLD = 128
"""``solver="auto"`` uses the batched torch solver for batches of at least this many scenarios."""


QP_BACKENDS: Registry[Callable[[Mapping[str, Any]], QPBackend]] = Registry("QP backend")
"""Backends by solver name: ``factory(options) -> QPBackend`` (``options`` are ``controller.solver_options``);
any other name is tried as a qpsolvers backend."""
QP_BACKENDS.add("torch_batched", lambda options: TorchBatchedBackend())
QP_BACKENDS.add("piqp", PiqpDenseBackend)


def _registered(name: str) -> bool:
    return name in QP_BACKENDS and (name != "piqp" or importlib.util.find_spec("piqp") is not None)


def check_solver(name: str) -> str:
    """``name`` if it is an installed qpsolvers backend or a torch solver, else :class:`UnknownNameError`.

    PIQP (the default) and the torch solvers are checked without importing qpsolvers (which imports every
    backend it finds, jax included)."""
    if name in TORCH_SOLVERS or _registered(name):
        return name
    import qpsolvers

    available = list(qpsolvers.available_solvers)
    if name not in available and name not in TORCH_SOLVERS:
        raise UnknownNameError(
            f"QP solver {name!r} is not available; registered backends: {', '.join(QP_BACKENDS.names())}, "
            f"installed qpsolvers backends: {', '.join(available)}, torch solvers: {', '.join(TORCH_SOLVERS)} "
            "(install another with pip, e.g. 'pip install piqp')"
        )
    return name


def make_backend(name: str, options: Mapping[str, Any]) -> QPBackend:
    """The backend for solver ``name`` (not ``auto``) with the backend's settings ``options``."""
    if _registered(name):
        return QP_BACKENDS.get(name)(options)
    from .qpsolvers_generic import QpsolversBackend

    return QpsolversBackend(check_solver(name), options)


def __getattr__(name: str) -> Any:
    if name == "QpsolversBackend":
        from .qpsolvers_generic import QpsolversBackend

        return QpsolversBackend
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "AUTO_BATCH_THRESHOLD",
    "QP_BACKENDS",
    "TORCH_SOLVERS",
    "PiqpDenseBackend",
    "QPBackend",
    "QpsolversBackend",
    "TorchBatchedBackend",
    "check_solver",
    "make_backend",
]
