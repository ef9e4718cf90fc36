"""The CLF-CBF quadratic program of eq. (38), one QP per scenario per step, through qpsolvers.

Variables ``(u, delta)``:

    min  1/2 |u - u_nom|^2 + p delta^2
    s.t. Lg_h_i u + drift_i >= 0                 every barrier row i (hard)
         Lg_V u + Lf_V + c V <= delta             CLF row, relaxed by delta
         u_min <= u <= u_max                      optional box (finite entries only)

The rows arrive as tensors; they are detached, packed and moved to one float64 numpy array per
step (one ``.cpu().numpy()``), the row matrices of all scenarios are built with numpy array ops,
and each scenario's dense QP goes to PIQP's dense solver directly (the default; the same
``setup`` + ``solve`` calls qpsolvers makes, on a solver object kept per problem size) or to
``qpsolvers.solve_problem(..., solver=<name>)`` (sparse-only backends get CSC matrices). With
``solver="torch_batched"`` (or ``"auto"`` for large batches) all scenarios are solved at once in
torch by :func:`aicbf_torch.control.batched_qp.solve_batched_qp`, with the same policy.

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
from collections.abc import Callable, Mapping, Sequence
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


TORCH_SOLVERS = ("torch_batched", "auto")
"""Solver names beyond qpsolvers' backends: the batched interior point in torch
(:mod:`aicbf_torch.control.batched_qp`) and ``auto`` (PIQP below ``AUTO_BATCH_THRESHOLD``
scenarios, the batched solver from there on)."""

AUTO_BATCH_THRESHOLD = 128
"""``solver="auto"`` uses the batched torch solver for batches of at least this many scenarios."""


def check_solver(name: str) -> str:
    """``name`` if it is an installed qpsolvers backend or a torch solver, else :class:`UnknownNameError`."""
    available = list(qpsolvers.available_solvers)
    if name not in available and name not in TORCH_SOLVERS:
        raise UnknownNameError(
            f"QP solver {name!r} is not available; installed qpsolvers backends: {', '.join(available)}, "
            f"torch solvers: {', '.join(TORCH_SOLVERS)} (install another with pip, e.g. 'pip install piqp')"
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
        codes: ``(B,)`` int64 :class:`QPStatus` values (numpy), when the backend set them.
        nonfinite: ``(B,)`` bool, the barrier rows held NaN or Inf and the fallback was applied
            (``None`` when every row was finite).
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
    codes: np.ndarray | None = None
    nonfinite: torch.Tensor | None = None

    @property
    def status_code(self) -> torch.Tensor:
        """``(B,)`` int64 :class:`QPStatus` values."""
        if self.codes is not None:
            return torch.from_numpy(self.codes)
        return torch.tensor([int(s) for s in self.status], dtype=torch.int64)

    def _count(self, status: QPStatus) -> int:
        if self.codes is not None:
            return int(np.count_nonzero(self.codes == int(status)))
        return sum(s is status for s in self.status)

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
        solver: a qpsolvers backend name (``qpsolvers.available_solvers``).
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
        self._sparse = backend not in qpsolvers.dense_solvers
        self._piqp_direct = backend == "piqp" and not self._sparse
        self._piqp: dict[tuple[int, int], Any] = {}  # reused piqp.DenseSolver per problem size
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
        self.last_error: str | None = None
        if solver not in TORCH_SOLVERS:
            self._check_options(solver_options)

    def _check_options(self, given: Mapping[str, Any] | None) -> None:
        """Solve a one-variable QP once so a backend that rejects the options fails here, not every step."""
        P, q = np.eye(self.m + 1), np.zeros(self.m + 1)
        G, h = np.zeros((1, self.m + 1)), np.ones(1)
        G[0, 0] = 1.0
        try:
            if self._piqp_direct:
                self._piqp_solve(P, q, G, h)
            else:
                problem = qpsolvers.Problem(
                    scipy.sparse.csc_matrix(P) if self._sparse else P, q,
                    scipy.sparse.csc_matrix(G) if self._sparse else G, h,
                )
                qpsolvers.solve_problem(problem, solver=self.solver, **self.options)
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

    def _piqp_solve(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
        """PIQP's dense solver called directly, as qpsolvers calls it, on a solver object kept per size."""
        import piqp

        key = (q.shape[0], h.shape[0])
        if key not in self._piqp:
            new = piqp.DenseSolver()
            new.settings.verbose = False
            for name, value in self.options.items():
                setattr(new.settings, name, value)
            self._piqp[key] = (new, np.zeros((0, key[0])), np.zeros(0))
        solver, A0, b0 = self._piqp[key]
        solver.setup(P, q, A0, b0, G, None, h, None, None)
        if solver.solve() != piqp.PIQP_SOLVED:
            return None
        return np.array(solver.result.x)

    def _solve_one(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
        try:
            if self._piqp_direct:
                x = self._piqp_solve(P, q, G, h)
                if x is None:
                    return None
            else:
                if self._sparse:
                    problem = qpsolvers.Problem(scipy.sparse.csc_matrix(P), q, scipy.sparse.csc_matrix(G), h)
                else:
                    problem = qpsolvers.Problem(P, q, G, h)
                sol = qpsolvers.solve_problem(problem, solver=self.solver, **self.options)
                if not sol.found or sol.x is None:
                    return None
                x = sol.x
        except Exception as exc:  # a backend crash counts as a failed solve; the policy handles it
            self.last_error = f"{type(exc).__name__}: {exc}"
            return None
        if not np.isfinite(x).all():
            return None
        sol_x = x
        if h.size and (G @ sol_x - h).max() > self.feasibility_tol * (1.0 + np.abs(h).max()):
            return None
        return sol_x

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
        fallback_u: torch.Tensor | Callable[[], torch.Tensor] | None = None,
        h: torch.Tensor | None = None,
    ) -> QPResult:
        """Solve one QP per scenario (PIQP or any qpsolvers backend), or all at once (``torch_batched``).

        Args:
            Lg_h: ``(B, N, m)`` barrier rows' input coefficients.
            cbf_drift: ``(B, N)`` their input-free parts (row: ``Lg_h u + cbf_drift >= 0``).
            Lg_V: ``(B, m)``.
            clf_drift: ``(B,)`` ``Lf_V + c V`` (row: ``Lg_V u + clf_drift <= delta``).
            u_nom: ``(B, m)`` nominal inputs.
            fallback_u: ``(B, m)`` inputs applied where even the relaxed QP fails (or a function
                returning them, called only then).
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
        if self.backend(B) == "torch_batched":
            return self._solve_batched(Lg_h, cbf_drift, Lg_V, clf_drift, u_nom, fallback_u, h)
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
            fb = (fallback_u() if callable(fallback_u) else fallback_u).detach().to("cpu", torch.float64).numpy()
            u[failed] = fb[failed]
            row = np.einsum("bkm,bm->bk", lg[failed], u[failed]) + cd[failed]  # (F, N)
            slack[failed] = np.maximum(-row, 0.0)
            delta[failed] = np.maximum(np.einsum("bm,bm->b", lgv[failed], u[failed]) + cld[failed], 0.0)

        z = np.concatenate([u, delta[:, None]], axis=1)  # (B, m + 1)
        resid = hv - np.matmul(G, z[:, :, None])[:, :, 0]  # (B, R) >= 0 when met
        resid[:, :N] += slack
        tight = resid <= self.active_tol * (1.0 + np.abs(hv))
        lo_hit = u <= self._lo_touch  # (B, m)
        hi_hit = u >= self._hi_touch  # (B, m)

        def out(a: np.ndarray, dtype: torch.dtype | None = None) -> torch.Tensor:
            return torch.as_tensor(a, dtype=dtype or u_nom.dtype, device=u_nom.device)

        codes = np.array([int(s) for s in status], dtype=np.int64)
        return QPResult(
            u=out(u),
            delta=out(delta),
            status=status,
            found=out(codes == int(QPStatus.OPTIMAL), torch.bool),
            active=out(tight[:, :N], torch.bool),
            clf_active=out(tight[:, N], torch.bool),
            box_active=out(lo_hit | hi_hit, torch.bool),
            slack=out(slack),
            u_nom=u_nom.detach(),
            h=None if h is None else h.detach(),
            solve_time=solve_time,
            codes=codes,
        )

    def _box_tensors(self, device: torch.device) -> tuple[torch.Tensor, ...]:
        """The box rows and touch bounds as float64 tensors on ``device`` (kept per device)."""
        cache = self.__dict__.setdefault("_box_cache", {})
        if device not in cache:
            f64 = dict(dtype=torch.float64, device=device)
            cache[device] = tuple(
                torch.as_tensor(a, **f64) for a in (self._G_box, self._h_box, self._lo_touch, self._hi_touch)
            )
        return cache[device]

    def _solve_batched(
        self,
        Lg_h: torch.Tensor,
        cbf_drift: torch.Tensor,
        Lg_V: torch.Tensor,
        clf_drift: torch.Tensor,
        u_nom: torch.Tensor,
        fallback_u: torch.Tensor | Callable[[], torch.Tensor] | None,
        h: torch.Tensor | None,
    ) -> QPResult:
        """All scenarios' QPs in one :func:`~aicbf_torch.control.batched_qp.solve_batched_qp` call, same policy."""
        from .batched_qp import solve_batched_qp

        B, N, m = Lg_h.shape
        device = u_nom.device
        f64 = dict(dtype=torch.float64, device=device)
        lg, cd, lgv, cld, un = (t.detach().to(**f64) for t in (Lg_h, cbf_drift, Lg_V, clf_drift, u_nom))
        G_box, h_box, lo_touch, hi_touch = self._box_tensors(device)
        nb = h_box.shape[0]
        G = torch.cat(
            [
                torch.cat([-lg, lg.new_zeros(B, N, 1)], dim=2),
                torch.cat([lgv, lgv.new_full((B, 1), -1.0)], dim=1).unsqueeze(1),
                G_box.expand(B, nb, m + 1),
            ],
            dim=1,
        )  # (B, R, m + 1): rows barriers, CLF, box
        hv = torch.cat([cd, -cld.unsqueeze(1), h_box.expand(B, nb)], dim=1)  # (B, R)
        q = torch.cat([-un, un.new_zeros(B, 1)], dim=1)  # (B, m + 1)
        P = torch.tensor([1.0] * m + [2.0 * self.p], **f64)
        t0 = time.perf_counter()
        sol = solve_batched_qp(P, q, G, hv)
        feas_scale = self.feasibility_tol * (1.0 + hv.abs().amax(-1))
        ok = sol.converged & torch.isfinite(sol.z).all(-1)
        ok &= (torch.matmul(G, sol.z.unsqueeze(-1)).squeeze(-1) - hv).amax(-1) <= feas_scale
        u, delta = sol.z[:, :m].clone(), sol.z[:, m].clone()
        slack = un.new_zeros(B, N)
        codes = torch.where(ok, int(QPStatus.OPTIMAL), int(QPStatus.CBF_RELAXED))
        if not bool(ok.all()):
            bad = (~ok).nonzero().squeeze(-1)
            failed = bad
            if N:
                F, R = bad.shape[0], G.shape[1]
                nv = m + 1
                Gr = G.new_zeros(F, R + N, nv + N)
                Gr[:, :R, :nv] = G[bad]
                eye = torch.eye(N, **f64)
                Gr[:, :N, nv:] = -eye  # barrier rows: -Lg_h u - s <= drift
                Gr[:, R:, nv:] = -eye  # -s <= 0
                hr = torch.cat([hv[bad], hv.new_zeros(F, N)], dim=1)
                qr = torch.cat([q[bad], q.new_zeros(F, N)], dim=1)
                Pr = torch.cat([P, torch.full((N,), 2.0 * self.slack_weight, **f64)])
                rel = solve_batched_qp(Pr, qr, Gr, hr)
                ok_r = rel.converged & torch.isfinite(rel.z).all(-1)
                viol = (torch.matmul(Gr, rel.z.unsqueeze(-1)).squeeze(-1) - hr).amax(-1)
                ok_r &= viol <= self.feasibility_tol * (1.0 + hr.abs().amax(-1))
                good = bad[ok_r]
                u[good], delta[good] = rel.z[ok_r, :m], rel.z[ok_r, m]
                slack[good] = rel.z[ok_r, nv:].clamp(min=0.0)
                failed = bad[~ok_r]
            if failed.numel():
                codes[failed] = int(QPStatus.FAILED_FALLBACK)
                if fallback_u is None:
                    raise SolverError(
                        f"QP solver {self.solver!r} failed for scenarios {failed.tolist()} (hard and relaxed); "
                        f"pass fallback_u or choose another solver"
                    )
                fb = (fallback_u() if callable(fallback_u) else fallback_u).detach().to(**f64)
                u[failed] = fb[failed]
                row = torch.matmul(lg[failed], u[failed].unsqueeze(-1)).squeeze(-1) + cd[failed]  # (F, N)
                slack[failed] = (-row).clamp(min=0.0)
                delta[failed] = ((lgv[failed] * u[failed]).sum(-1) + cld[failed]).clamp(min=0.0)
        solve_time = time.perf_counter() - t0
        z = torch.cat([u, delta.unsqueeze(1)], dim=1)  # (B, m + 1)
        resid = hv - torch.matmul(G, z.unsqueeze(-1)).squeeze(-1)  # (B, R) >= 0 when met
        resid[:, :N] += slack
        tight = resid <= self.active_tol * (1.0 + hv.abs())
        box_hit = (u <= lo_touch) | (u >= hi_touch)  # (B, m)
        codes_np = codes.cpu().numpy()
        dtype = u_nom.dtype
        return QPResult(
            u=u.to(dtype),
            delta=delta.to(dtype),
            status=[_STATUSES[c] for c in codes_np.tolist()],
            found=codes == int(QPStatus.OPTIMAL),
            active=tight[:, :N],
            clf_active=tight[:, N],
            box_active=box_hit,
            slack=slack.to(dtype),
            u_nom=u_nom.detach(),
            h=None if h is None else h.detach(),
            solve_time=solve_time,
            codes=codes_np,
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
