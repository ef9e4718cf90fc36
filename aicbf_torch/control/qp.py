"""The CLF-CBF quadratic program of eq. (38), for a batch of scenarios per step.

Variables ``(u, delta)``:

    min  1/2 |u - u_nom|^2 + p delta^2
    s.t. Lg_h_i u + drift_i >= 0                 every barrier row i (hard)
         Lg_V u + Lf_V + c V <= delta             CLF row, relaxed by delta
         u_min <= u <= u_max                      optional box (finite entries only)

:class:`CbfClfQP` assembles the problem in torch (:func:`~aicbf_torch.control.problem.assemble`),
hands it to a backend (:mod:`aicbf_torch.control.backends`: PIQP's dense solver by default, any
qpsolvers backend, or the batched interior point in torch for ``solver="torch_batched"``, and for
``"auto"`` from ``AUTO_BATCH_THRESHOLD`` scenarios on), and applies the infeasibility policy of
:mod:`aicbf_torch.control.policy` (hard -> ``cbf_relaxed`` with slack on the barrier rows ->
``failed_fallback``), the same for every backend. Every step is marked in ``QPResult.status_code``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ..exceptions import ConfigError, ShapeError
from .backends import AUTO_BATCH_THRESHOLD, TORCH_SOLVERS, QPBackend, check_solver, make_backend
from .policy import QPStatus, box_activity, solve_with_policy
from .problem import QPProblem, assemble

DEFAULT_SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "eps_duality_gap_abs": 1e-10, "eps_duality_gap_rel": 1e-10},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
}
"""Tolerances tighter than the backends' defaults (which leave errors ~1e-5 on these small QPs)."""


def box_bounds(
    u_min: float | Sequence[float] | None, u_max: float | Sequence[float] | None, input_dim: int
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``(m,)`` each, ``-inf`` / ``+inf`` where absent; :class:`ConfigError` if inconsistent."""
    out = []
    for name, value, default in (("u_min", u_min, -np.inf), ("u_max", u_max, np.inf)):
        if value is None:
            out.append(np.full(input_dim, default))
            continue
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
        if arr.size == 1:
            arr = np.full(input_dim, float(arr[0]))
        if arr.shape != (input_dim,):
            raise ConfigError(f"{name} has {arr.size} entries; give one number or {input_dim} (one per input)")
        if np.isnan(arr).any():
            raise ConfigError(f"{name} holds NaN; use +-inf (or None) for an absent bound")
        out.append(arr)
    lo, hi = out
    if (lo > hi).any():
        raise ConfigError(f"u_min {lo.tolist()} exceeds u_max {hi.tolist()}; the input box is empty")
    return lo, hi


@dataclass
class QPResult:
    """Per-step outcome for a batch of B scenarios, N barrier rows each, m inputs.

    Attributes:
        u: applied inputs ``(B, m)`` (dtype/device of the inputs).
        delta: CLF relaxation ``(B,)``.
        status_code: ``(B,)`` int64 :class:`QPStatus` values, on the CPU.
        found: ``(B,)`` bool, the hard QP was solved.
        active: ``(B, R)`` bool, barrier rows met with equality (slack included); ``R`` the rows, one per external
            agent (three per agent for the robust rows with estimated positions).
        clf_active: ``(B,)`` bool, the CLF row is tight.
        box_active: ``(B, m)`` bool, the input sits on a bound.
        slack: barrier-row slack ``(B, R)`` (zero when ``optimal``).
        u_nom: nominal inputs ``(B, m)``.
        h: barrier values ``(B, N)`` (``None`` if the caller gave none).
        V: CLF values ``(B,)`` when the controller supplied them.
        solve_time: wall time in the QP backend this step, seconds.
        nonfinite: ``(B,)`` bool, the barrier rows held NaN or Inf and the fallback was applied
            (``None`` when every row was finite).
        implausible: ``(B,)`` bool, the QP's input exceeded ``controller.u_plausible``; ``None`` when not checked.
        held: ``(B,)`` bool, the scenario is held by the brake since such an input (``on_implausible =
            "fallback"``; ``u`` is then the brake); ``None`` otherwise.
    """

    u: torch.Tensor
    delta: torch.Tensor
    status_code: torch.Tensor
    found: torch.Tensor
    active: torch.Tensor
    clf_active: torch.Tensor
    box_active: torch.Tensor
    slack: torch.Tensor
    u_nom: torch.Tensor
    h: torch.Tensor | None = None
    V: torch.Tensor | None = None
    solve_time: float = 0.0
    nonfinite: torch.Tensor | None = None
    implausible: torch.Tensor | None = None
    held: torch.Tensor | None = None

    @property
    def status(self) -> list[QPStatus]:
        """One :class:`QPStatus` per scenario."""
        return [_STATUSES[c] for c in self.status_code.tolist()]

    def _count(self, status: QPStatus) -> int:
        return int((self.status_code == int(status)).sum())

    @property
    def n_optimal(self) -> int:
        return self._count(QPStatus.OPTIMAL)

    @property
    def n_relaxed(self) -> int:
        return self._count(QPStatus.CBF_RELAXED)

    @property
    def n_fallback(self) -> int:
        return self._count(QPStatus.FAILED_FALLBACK)


_STATUSES = tuple(QPStatus)


class CbfClfQP:
    """Builds and solves eq. (38) for a batch of scenarios (see the module docstring).

    Args:
        input_dim: m.
        p: weight of ``delta^2`` (paper: 0.5), ``> 0``.
        solver: a qpsolvers backend name (``qpsolvers.available_solvers``), ``torch_batched`` or ``auto``.
        slack_weight: weight of ``s^2`` in the relaxed problem, ``> 0``.
        u_min: lower side of the input box (number, ``m`` numbers or ``None``).
        u_max: upper side of the input box (number, ``m`` numbers or ``None``).
        solver_options: keyword options for the backend (override :data:`DEFAULT_SOLVER_OPTIONS`).
        active_tol: a row is active when its residual is ``<= active_tol * (1 + |rhs|)``.
        feasibility_tol: a returned point violating a row by more than ``feasibility_tol * (1 + |rhs|)``
            counts as a failure.
    """

    def __init__(
        self,
        input_dim: int,
        *,
        p: float = 0.5,
        solver: str = "piqp",
        slack_weight: float = 1e6,
        u_min: float | Sequence[float] | None = None,
        u_max: float | Sequence[float] | None = None,
        solver_options: Mapping[str, Any] | None = None,
        active_tol: float = 1e-6,
        feasibility_tol: float = 1e-6,
    ) -> None:
        for name, value in (
            ("p", p),
            ("slack_weight", slack_weight),
            ("active_tol", active_tol),
            ("feasibility_tol", feasibility_tol),
        ):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(input_dim, int) and input_dim > 0):
            raise ConfigError(f"input_dim must be a positive int, got {input_dim!r}")
        self.m = input_dim
        self.p = float(p)
        self.solver = check_solver(solver)
        self.slack_weight = float(slack_weight)
        self.active_tol = float(active_tol)
        self.feasibility_tol = float(feasibility_tol)
        backend = "piqp" if solver in TORCH_SOLVERS else solver
        self.options = {**DEFAULT_SOLVER_OPTIONS.get(backend, {}), **dict(solver_options or {})}
        self._backends: dict[str, QPBackend] = {}
        self.u_min, self.u_max = box_bounds(u_min, u_max, input_dim)
        upper = np.flatnonzero(np.isfinite(self.u_max))
        lower = np.flatnonzero(np.isfinite(self.u_min))
        nb = upper.size + lower.size
        self._G_box = np.zeros((nb, input_dim + 1))  # rows [I, 0] u <= u_max, [-I, 0] u <= -u_min
        self._G_box[np.arange(upper.size), upper] = 1.0
        self._G_box[upper.size + np.arange(lower.size), lower] = -1.0
        self._h_box = np.concatenate([self.u_max[upper], -self.u_min[lower]])
        self._box_cache: dict[torch.device, tuple[torch.Tensor, torch.Tensor]] = {}
        if solver not in TORCH_SOLVERS:
            self._check_options(solver_options)

    @property
    def last_error(self) -> str | None:
        """The last exception a backend raised while solving (for the failure warning)."""
        errors = [b.last_error for b in self._backends.values() if b.last_error]
        return errors[-1] if errors else None

    def _check_options(self, given: Mapping[str, Any] | None) -> None:
        """Solve a one-variable QP once so a backend that rejects the options fails here, not every step."""
        P, q = np.eye(self.m + 1), np.zeros(self.m + 1)
        G, h = np.zeros((1, self.m + 1)), np.ones(1)
        G[0, 0] = 1.0
        try:
            self.backend_for(1).solve_one(P, q, G, h)
        except Exception as exc:  # noqa: BLE001 - any backend error here is a settings error
            raise ConfigError(
                f"QP solver {self.solver!r} rejected its options {dict(given or {})}: {exc}; "
                f"fix ControllerConfig.solver_options (names as the backend's settings)"
            ) from None

    def backend(self, batch: int) -> str:
        """The solver used for a batch of ``batch`` scenarios (``auto`` resolved)."""
        if self.solver == "auto":
            return "torch_batched" if batch >= AUTO_BATCH_THRESHOLD else "piqp"
        return self.solver

    def backend_for(self, batch: int) -> QPBackend:
        """The backend object solving a batch of ``batch`` scenarios (built once per name)."""
        name = self.backend(batch)
        if name not in self._backends:
            self._backends[name] = make_backend(name, self.options)
        return self._backends[name]

    def _box_tensors(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """The box rows ``(nb, m + 1)`` and their bounds ``(nb,)`` as float64 tensors on ``device``."""
        if device not in self._box_cache:
            f64 = dict(dtype=torch.float64, device=device)
            self._box_cache[device] = (torch.as_tensor(self._G_box, **f64), torch.as_tensor(self._h_box, **f64))
        return self._box_cache[device]

    def problem(
        self, Lg_h: torch.Tensor, cbf_drift: torch.Tensor, Lg_V: torch.Tensor, clf_drift: torch.Tensor,
        u_nom: torch.Tensor,
    ) -> QPProblem:
        """The batch of QPs in standard form (:func:`~aicbf_torch.control.problem.assemble`), shapes as in
        :meth:`solve`."""
        G_box, h_box = self._box_tensors(u_nom.device)
        return assemble(Lg_h, cbf_drift, Lg_V, clf_drift, u_nom, p=self.p, G_box=G_box, h_box=h_box)

    def solve(
        self,
        Lg_h: torch.Tensor,
        cbf_drift: torch.Tensor,
        Lg_V: torch.Tensor,
        clf_drift: torch.Tensor,
        u_nom: torch.Tensor,
        *,
        fallback_u: torch.Tensor | Callable[[], torch.Tensor] | None = None,
        h: torch.Tensor | None = None,
        skip: torch.Tensor | None = None,
    ) -> QPResult:
        """Solve one QP per scenario under the policy of :mod:`aicbf_torch.control.policy`.

        Args:
            Lg_h: ``(B, N, m)`` barrier rows' input coefficients.
            cbf_drift: ``(B, N)`` their input-free parts (row: ``Lg_h u + cbf_drift >= 0``).
            Lg_V: ``(B, m)``.
            clf_drift: ``(B,)`` ``Lf_V + c V`` (row: ``Lg_V u + clf_drift <= delta``).
            u_nom: ``(B, m)`` nominal inputs.
            fallback_u: ``(B, m)`` inputs applied where even the relaxed QP fails (or a function
                returning them, called only then).
            h: ``(B, N)`` barrier values, stored in the result.
            skip: ``(B,)`` bool, scenarios not solved but given the fallback (``failed_fallback``).

        Returns:
            a :class:`QPResult`; tensors on ``u_nom``'s dtype and device.

        Raises:
            ShapeError: inconsistent shapes.
            SolverError: a scenario failed and no ``fallback_u`` was given.
        """
        if u_nom.ndim != 2 or u_nom.shape[1] != self.m:
            raise ShapeError(f"u_nom has shape {tuple(u_nom.shape)}, expected (B, {self.m})")
        B, m = u_nom.shape
        if Lg_h.ndim != 3 or Lg_h.shape[0] != B or Lg_h.shape[2] != m:
            raise ShapeError(f"Lg_h has shape {tuple(Lg_h.shape)}, expected ({B}, N, {m})")
        N = Lg_h.shape[1]
        for name, t, shape in (
            ("cbf_drift", cbf_drift, (B, N)),
            ("Lg_V", Lg_V, (B, m)),
            ("clf_drift", clf_drift, (B,)),
        ):
            if tuple(t.shape) != shape:
                raise ShapeError(f"{name} has shape {tuple(t.shape)}, expected {shape}")
        problem = self.problem(Lg_h, cbf_drift, Lg_V, clf_drift, u_nom)
        backend = self.backend_for(B)
        spent = backend.solve_time
        out = solve_with_policy(
            problem, backend, slack_weight=self.slack_weight, feasibility_tol=self.feasibility_tol,
            active_tol=self.active_tol, fallback_u=fallback_u, skip=skip,
        )
        dtype = u_nom.dtype
        return QPResult(
            u=out.z[:, :m].to(dtype),
            delta=out.z[:, m].to(dtype),
            status_code=out.status.cpu(),
            found=out.status == int(QPStatus.OPTIMAL),
            active=out.tight[:, :N],
            clf_active=out.tight[:, N],
            box_active=box_activity(out.tight, problem),
            slack=out.slack.to(dtype),
            u_nom=u_nom.detach(),
            h=None if h is None else h.detach(),
            solve_time=backend.solve_time - spent,
        )
