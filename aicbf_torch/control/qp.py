"""The CLF-CBF quadratic program of eq. (38), one QP per scenario per step, through qpsolvers.

Variables ``(u, delta)``:

    min  1/2 |u - u_nom|^2 + p delta^2
    s.t. Lg_h_i u + drift_i >= 0                 every barrier row i (hard)
         Lg_V u + Lf_V + c V <= delta             CLF row, relaxed by delta
         u_min <= u <= u_max                      optional box (finite entries only)

The rows arrive as tensors; they are detached, packed and moved to one float64 numpy array per
step (one ``.cpu().numpy()``), the row matrices of all scenarios are built with numpy array ops,
and each scenario's dense QP goes to ``qpsolvers.solve_problem(..., solver=<name>)`` (PIQP by
default; sparse-only backends get CSC matrices).

Infeasibility policy (nothing silent, every step is marked in ``QPResult.status``):

1. ``optimal``: the hard problem was solved (``found``, finite, rows met to ``feasibility_tol``).
2. ``cbf_relaxed``: otherwise (typically the input box conflicts with a hard row) the QP is
   solved again with a slack ``s_i >= 0`` on every barrier row, ``Lg_h_i u + drift_i + s_i >= 0``,
   penalised by ``slack_weight * sum s_i^2`` (default 1e6). This problem is always feasible
   (box permitting), so it yields the input closest to safe within the box; ``slack`` reports s.
3. ``failed_fallback``: if the relaxed problem fails too (a solver failure), the caller's
   ``fallback_u`` is applied (the controller's ``brake`` / ``nominal`` / ``last_safe`` policy);
   ``slack`` and ``delta`` then report the violation of the barrier and CLF rows at that input.
   Without ``fallback_u`` a :class:`SolverError` is raised.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse
import torch

from ..exceptions import ConfigError, ShapeError, SolverError, UnknownNameError

DEFAULT_SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "eps_duality_gap_abs": 1e-10, "eps_duality_gap_rel": 1e-10},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
}
"""Tolerances tighter than the backends' defaults (which leave errors ~1e-5 on these small QPs)."""


class QPStatus(IntEnum):
    """Outcome of one scenario's QP in one step."""

    OPTIMAL = 0
    CBF_RELAXED = 1
    FAILED_FALLBACK = 2

    def __str__(self) -> str:
        return self.name.lower()


def check_solver(name: str) -> str:
    """``name`` if it is an installed qpsolvers backend, else :class:`UnknownNameError` listing them."""
    available = list(qpsolvers.available_solvers)
    if name not in available:
        raise UnknownNameError(
            f"QP solver {name!r} is not available; installed qpsolvers backends: {', '.join(available)} "
            f"(install another with pip, e.g. 'pip install piqp')"
        )
    return name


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
        status: one :class:`QPStatus` per scenario.
        found: ``(B,)`` bool, the hard QP was solved.
        active: ``(B, N)`` bool, barrier rows met with equality (slack included).
        clf_active: ``(B,)`` bool, the CLF row is tight.
        box_active: ``(B, m)`` bool, the input sits on a bound.
        h: barrier values ``(B, N)`` (``None`` if the caller gave none).
        slack: barrier-row slack ``(B, N)`` (zero when ``optimal``).
        u_nom: nominal inputs ``(B, m)``.
        V: CLF values ``(B,)`` when the controller supplied them.
        solve_time: wall time in the QP backends, seconds.
    """

    u: torch.Tensor
    delta: torch.Tensor
    status: list[QPStatus]
    found: torch.Tensor
    active: torch.Tensor
    clf_active: torch.Tensor
    box_active: torch.Tensor
    slack: torch.Tensor
    u_nom: torch.Tensor
    h: torch.Tensor | None = None
    V: torch.Tensor | None = None
    solve_time: float = 0.0

    @property
    def status_code(self) -> torch.Tensor:
        """``(B,)`` int64 :class:`QPStatus` values."""
        return torch.tensor([int(s) for s in self.status], dtype=torch.int64)

    @property
    def n_optimal(self) -> int:
        return sum(s is QPStatus.OPTIMAL for s in self.status)

    @property
    def n_relaxed(self) -> int:
        return sum(s is QPStatus.CBF_RELAXED for s in self.status)

    @property
    def n_fallback(self) -> int:
        return sum(s is QPStatus.FAILED_FALLBACK for s in self.status)


class CbfClfQP:
    """Builds and solves eq. (38) for a batch of scenarios (see the module docstring).

    Args:
        input_dim: m.
        p: weight of ``delta^2`` (paper: 0.5), ``> 0``.
        solver: a qpsolvers backend name (``qpsolvers.available_solvers``).
        slack_weight: weight of ``s^2`` in the relaxed problem, ``> 0``.
        u_min, u_max: input box (number, ``m`` numbers or ``None``).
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
        self.options = {**DEFAULT_SOLVER_OPTIONS.get(solver, {}), **dict(solver_options or {})}
        self._sparse = solver not in qpsolvers.dense_solvers
        self.u_min, self.u_max = box_bounds(u_min, u_max, input_dim)
        upper = np.flatnonzero(np.isfinite(self.u_max))
        lower = np.flatnonzero(np.isfinite(self.u_min))
        nb = upper.size + lower.size
        self._G_box = np.zeros((nb, input_dim + 1))  # rows [I, 0] u <= u_max, [-I, 0] u <= -u_min
        self._G_box[np.arange(upper.size), upper] = 1.0
        self._G_box[upper.size + np.arange(lower.size), lower] = -1.0
        self._h_box = np.concatenate([self.u_max[upper], -self.u_min[lower]])
        finite_lo, finite_hi = np.isfinite(self.u_min), np.isfinite(self.u_max)
        lo0, hi0 = np.where(finite_lo, self.u_min, 0.0), np.where(finite_hi, self.u_max, 0.0)
        self._lo_touch = np.where(finite_lo, lo0 + self.active_tol * (1.0 + np.abs(lo0)), -np.inf)
        self._hi_touch = np.where(finite_hi, hi0 - self.active_tol * (1.0 + np.abs(hi0)), np.inf)
        self._P_hard = np.diag(np.r_[np.ones(input_dim), 2.0 * self.p])
        self._P_relaxed: dict[int, np.ndarray] = {}

    def _solve_one(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
        if self._sparse:
            problem = qpsolvers.Problem(scipy.sparse.csc_matrix(P), q, scipy.sparse.csc_matrix(G), h)
        else:
            problem = qpsolvers.Problem(P, q, G, h)
        try:
            sol = qpsolvers.solve_problem(problem, solver=self.solver, **self.options)
        except Exception:  # a backend crash counts as a failed solve; the policy handles it
            return None
        if not sol.found or sol.x is None or not np.all(np.isfinite(sol.x)):
            return None
        if h.size and np.max(G @ sol.x - h) > self.feasibility_tol * (1.0 + np.max(np.abs(h))):
            return None
        return sol.x

    def _relaxed_P(self, n_rows: int) -> np.ndarray:
        if n_rows not in self._P_relaxed:
            diag = np.r_[np.ones(self.m), 2.0 * self.p, np.full(n_rows, 2.0 * self.slack_weight)]
            self._P_relaxed[n_rows] = np.diag(diag)
        return self._P_relaxed[n_rows]

    def solve(
        self,
        Lg_h: torch.Tensor,
        cbf_drift: torch.Tensor,
        Lg_V: torch.Tensor,
        clf_drift: torch.Tensor,
        u_nom: torch.Tensor,
        *,
        fallback_u: torch.Tensor | None = None,
        h: torch.Tensor | None = None,
    ) -> QPResult:
        """Solve one QP per scenario.

        Args:
            Lg_h: ``(B, N, m)`` barrier rows' input coefficients.
            cbf_drift: ``(B, N)`` their input-free parts (row: ``Lg_h u + cbf_drift >= 0``).
            Lg_V: ``(B, m)``.
            clf_drift: ``(B,)`` ``Lf_V + c V`` (row: ``Lg_V u + clf_drift <= delta``).
            u_nom: ``(B, m)`` nominal inputs.
            fallback_u: ``(B, m)`` inputs applied where even the relaxed QP fails.
            h: ``(B, N)`` barrier values, stored in the result.

        Returns:
            a :class:`QPResult`; tensors on ``u_nom``'s dtype and device.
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
        packed = (
            torch.cat([Lg_h.reshape(B, N * m), cbf_drift, Lg_V, clf_drift.reshape(B, 1), u_nom], dim=1)
            .detach()
            .to("cpu", torch.float64)
            .numpy()
        )  # (B, N m + N + m + 1 + m)
        lg = packed[:, : N * m].reshape(B, N, m)
        c = N * m
        cd, lgv, cld, un = (
            packed[:, c : c + N],
            packed[:, c + N : c + N + m],
            packed[:, c + N + m],
            packed[:, c + N + m + 1 :],
        )

        nb = self._h_box.size
        R = N + 1 + nb
        G = np.zeros((B, R, m + 1))  # rows: barriers, CLF, box
        G[:, :N, :m] = -lg
        G[:, N, :m] = lgv
        G[:, N, m] = -1.0
        G[:, N + 1 :] = self._G_box
        hv = np.empty((B, R))
        hv[:, :N] = cd
        hv[:, N] = -cld
        hv[:, N + 1 :] = self._h_box
        q = np.zeros((B, m + 1))
        q[:, :m] = -un

        u = np.empty((B, m))
        delta = np.empty(B)
        slack = np.zeros((B, N))
        status = [QPStatus.OPTIMAL] * B
        solve_time = 0.0
        t0 = time.perf_counter()
        for b in range(B):
            sol = self._solve_one(self._P_hard, q[b], G[b], hv[b])
            if sol is not None:
                u[b], delta[b] = sol[:m], sol[m]
                continue
            status[b] = QPStatus.CBF_RELAXED
            sol = self._solve_relaxed(q[b], G[b], hv[b], N) if N else None
            if sol is not None:
                u[b], delta[b] = sol[:m], sol[m]
                slack[b] = np.maximum(sol[m + 1 :], 0.0)
            else:
                status[b] = QPStatus.FAILED_FALLBACK
        solve_time += time.perf_counter() - t0

        failed = [b for b in range(B) if status[b] is QPStatus.FAILED_FALLBACK]
        if failed:
            if fallback_u is None:
                raise SolverError(
                    f"QP solver {self.solver!r} failed for scenarios {failed} (hard and relaxed); "
                    f"pass fallback_u or choose another solver"
                )
            fb = fallback_u.detach().to("cpu", torch.float64).numpy()
            u[failed] = fb[failed]
            row = np.einsum("bkm,bm->bk", lg[failed], u[failed]) + cd[failed]  # (F, N)
            slack[failed] = np.maximum(-row, 0.0)
            delta[failed] = np.maximum(np.einsum("bm,bm->b", lgv[failed], u[failed]) + cld[failed], 0.0)

        z = np.concatenate([u, delta[:, None]], axis=1)  # (B, m + 1)
        resid = hv - np.einsum("brk,bk->br", G, z)  # (B, R) >= 0 when met
        resid[:, :N] += slack
        tight = resid <= self.active_tol * (1.0 + np.abs(hv))
        lo_hit = u <= self._lo_touch  # (B, m)
        hi_hit = u >= self._hi_touch  # (B, m)

        def out(a: np.ndarray, dtype: torch.dtype | None = None) -> torch.Tensor:
            return torch.as_tensor(a, dtype=dtype or u_nom.dtype, device=u_nom.device)

        return QPResult(
            u=out(u),
            delta=out(delta),
            status=status,
            found=out(np.array([s is QPStatus.OPTIMAL for s in status]), torch.bool),
            active=out(tight[:, :N], torch.bool),
            clf_active=out(tight[:, N], torch.bool),
            box_active=out(lo_hit | hi_hit, torch.bool),
            slack=out(slack),
            u_nom=u_nom.detach(),
            h=None if h is None else h.detach(),
            solve_time=solve_time,
        )

    def _solve_relaxed(self, q: np.ndarray, G: np.ndarray, hv: np.ndarray, N: int) -> np.ndarray | None:
        R, nv = G.shape
        Gr = np.zeros((R + N, nv + N))
        Gr[:R, :nv] = G
        Gr[np.arange(N), nv + np.arange(N)] = -1.0  # barrier rows: -Lg_h u - s <= drift
        Gr[R + np.arange(N), nv + np.arange(N)] = -1.0  # -s <= 0
        hr = np.concatenate([hv, np.zeros(N)])
        qr = np.concatenate([q, np.zeros(N)])
        return self._solve_one(self._relaxed_P(N), qr, Gr, hr)
