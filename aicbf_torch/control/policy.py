"""The infeasibility policy of the CLF-CBF QP, written once over :class:`~aicbf_torch.control.problem.QPProblem`.

For every scenario of the batch, in order:

1. ``optimal``: the hard problem was solved (finite, every row met to ``feasibility_tol``).
2. ``cbf_relaxed``: otherwise the problem with a slack on every barrier row
   (:func:`~aicbf_torch.control.problem.with_slack`) is solved; its ``s`` is reported as ``slack``.
3. ``failed_fallback``: if that fails too, or the scenario was marked ``skip`` (non-finite rows), the
   fallback input is applied; ``slack`` and ``delta`` then report the violation of the barrier and CLF
   rows at that input.

Any backend (:mod:`aicbf_torch.control.backends`) only solves; the checks, the status codes and the
activity flags are computed here, in torch, for all of them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import torch

from ..exceptions import SolverError
from .backends.base import QPBackend
from .problem import QPProblem, with_slack


class QPStatus(IntEnum):
    """Outcome of one scenario's QP in one step."""

    OPTIMAL = 0
    CBF_RELAXED = 1
    FAILED_FALLBACK = 2

    def __str__(self) -> str:
        return self.name.lower()


@dataclass
class PolicyOutcome:
    """The policy's answer for ``B`` problems with ``N`` barrier rows and ``R`` rows in all.

    Attributes:
        z: ``(B, m + 1)`` applied ``(u, delta)``.
        slack: ``(B, N)`` barrier-row slack (zero where ``optimal``).
        status: ``(B,)`` int64 :class:`QPStatus` codes, on the problem's device.
        tight: ``(B, R)`` bool, the row holds with equality (slack included).
    """

    z: torch.Tensor
    slack: torch.Tensor
    status: torch.Tensor
    tight: torch.Tensor


def solved(problem: QPProblem, z: torch.Tensor, feasibility_tol: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ok (B,), violation (B, R))``: ``z`` ``(B, nv)`` is finite and meets every row to
    ``feasibility_tol * (1 + max |h|)``; ``violation`` is ``G z - h`` (NaN entries of ``z`` read as 0)."""
    finite = torch.isfinite(z).all(-1)
    scale = feasibility_tol * (1.0 + problem.h.abs().amax(-1))
    violation = problem.violation(z.nan_to_num())
    return finite & (violation.amax(-1) <= scale), violation


def solve_with_policy(
    problem: QPProblem,
    backend: QPBackend,
    *,
    slack_weight: float,
    feasibility_tol: float,
    active_tol: float,
    fallback_u: torch.Tensor | Callable[[], torch.Tensor] | None = None,
    skip: torch.Tensor | None = None,
) -> PolicyOutcome:
    """Hard problem, then relaxed, then fallback, per scenario (see the module docstring).

    Args:
        problem: the batch of QPs (:func:`~aicbf_torch.control.problem.assemble`).
        backend: the solver.
        slack_weight: weight of ``s^2`` in the relaxed problem.
        feasibility_tol: a returned point violating a row by more than ``feasibility_tol * (1 + max |h|)``
            counts as a failure.
        active_tol: a row is tight when its residual is ``<= active_tol * (1 + |h|)``.
        fallback_u: ``(B, m)`` inputs for the scenarios that fail (or a function returning them, called
            only then); without it a failure raises :class:`SolverError`.
        skip: ``(B,)`` bool, scenarios not to solve (they take the fallback).

    Raises:
        SolverError: a scenario failed and no ``fallback_u`` was given.
    """
    B, N, m = problem.batch, problem.n_rows, problem.m
    nv = m + 1
    if skip is None:
        z = backend.solve(problem)  # (B, nv)
        ok, violation = solved(problem, z, feasibility_tol)
    else:
        z = problem.q.new_full((B, nv), torch.nan)
        todo = (~skip).nonzero().squeeze(-1)
        if todo.numel():
            z[todo] = backend.solve(problem.select(todo))
        ok, violation = solved(problem, z, feasibility_tol)
        ok = ok & ~skip
    status = torch.where(ok, int(QPStatus.OPTIMAL), int(QPStatus.CBF_RELAXED))
    slack = problem.q.new_zeros(B, N)
    if not bool(ok.all()):
        bad = ~ok if skip is None else ~ok & ~skip
        failed = ~ok
        idx = bad.nonzero().squeeze(-1)
        if N and idx.numel():
            relaxed = with_slack(problem.select(idx), slack_weight)
            zr = backend.solve(relaxed)  # (F, nv + N)
            ok_r, _ = solved(relaxed, zr, feasibility_tol)
            good = idx[ok_r]
            z[good] = zr[ok_r, :nv]
            slack[good] = zr[ok_r, nv:].clamp(min=0.0)
            failed = failed.clone()
            failed[good] = False
        status = torch.where(failed, int(QPStatus.FAILED_FALLBACK), status)
        if bool(failed.any()):
            where = failed.nonzero().squeeze(-1)
            if fallback_u is None:
                raise SolverError(
                    f"QP solver {backend.name!r} failed for scenarios {where.tolist()} (hard and relaxed); "
                    f"pass fallback_u or choose another solver"
                )
            fb = (fallback_u() if callable(fallback_u) else fallback_u).detach().to(z)
            at_fallback = torch.cat([fb[where], z.new_zeros(where.numel(), 1)], dim=1)  # delta = 0
            viol = problem.select(where).violation(at_fallback)  # (F, R)
            z[where] = torch.cat([fb[where], viol[:, N : N + 1].clamp(min=0.0)], dim=1)
            slack[where] = viol[:, :N].clamp(min=0.0)
        violation = problem.violation(z)  # z changed where the policy went past the hard problem
    resid = -violation  # (B, R) >= 0 where met
    resid[:, :N] += slack
    tight = resid <= active_tol * (1.0 + problem.h.abs())
    return PolicyOutcome(z, slack, status, tight)


def box_activity(tight: torch.Tensor, problem: QPProblem) -> torch.Tensor:
    """``(B, m)`` bool: the input sits on a bound (a tight box row, rows ``N + 1`` on)."""
    first = problem.n_rows + 1
    box_map = problem.G[0, first:, : problem.m].abs()  # (nb, m): which input each box row bounds
    return torch.matmul(tight[:, first:].to(box_map.dtype), box_map) > 0
