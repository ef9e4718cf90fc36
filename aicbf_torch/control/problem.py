"""The CLF-CBF QP of eq. (38) in standard form, assembled in torch.

Variables ``z = (u, delta)`` (``nv = m + 1``):

    min  1/2 z^T diag(P) z + q^T z     s.t.  G z <= h

with the rows of ``G`` in a fixed order: the ``N`` barrier rows ``-Lg_h u <= cbf_drift``, the CLF
row ``Lg_V u - delta <= -clf_drift``, then the input box rows (``u_j <= u_max_j`` for finite bounds,
then ``-u_j <= -u_min_j``). :func:`with_slack` adds one slack variable per barrier row for the
relaxed problem of the infeasibility policy (:mod:`aicbf_torch.control.policy`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class QPProblem:
    """``B`` QPs ``min 1/2 z^T diag(P) z + q^T z  s.t.  G z <= h`` sharing one diagonal Hessian.

    Attributes:
        P: ``(nv,)`` the diagonal of the Hessian (positive).
        q: ``(B, nv)``.
        G: ``(B, R, nv)``; rows ``[0, N)`` barrier rows, ``N`` the CLF row, then the box rows.
        h: ``(B, R)``.
        n_rows: ``N``, the barrier rows.
        m: inputs (the first ``m`` variables); variable ``m`` is ``delta``, any further ones slacks.
    """

    P: torch.Tensor
    q: torch.Tensor
    G: torch.Tensor
    h: torch.Tensor
    n_rows: int
    m: int

    @property
    def batch(self) -> int:
        return self.q.shape[0]

    def select(self, idx: torch.Tensor) -> QPProblem:
        """The problems ``idx`` ``(F,)`` of the batch."""
        return QPProblem(self.P, self.q[idx], self.G[idx], self.h[idx], self.n_rows, self.m)

    def violation(self, z: torch.Tensor) -> torch.Tensor:
        """``(B, R)``: ``G z - h``, positive where a row is violated at ``z`` ``(B, nv)``."""
        return torch.matmul(self.G, z.unsqueeze(-1)).squeeze(-1) - self.h


def assemble(
    Lg_h: torch.Tensor,
    cbf_drift: torch.Tensor,
    Lg_V: torch.Tensor,
    clf_drift: torch.Tensor,
    u_nom: torch.Tensor,
    *,
    p: float,
    G_box: torch.Tensor,
    h_box: torch.Tensor,
) -> QPProblem:
    """Eq. (38) for ``B`` scenarios, float64 on the inputs' device.

    Args:
        Lg_h: ``(B, N, m)``; cbf_drift: ``(B, N)`` (barrier row ``Lg_h u + cbf_drift >= 0``).
        Lg_V: ``(B, m)``; clf_drift: ``(B,)`` (CLF row ``Lg_V u + clf_drift <= delta``).
        u_nom: ``(B, m)`` nominal inputs (objective ``1/2 |u - u_nom|^2 + p delta^2``).
        p: weight of ``delta^2``.
        G_box: ``(nb, m + 1)`` box rows; h_box: ``(nb,)``.
    """
    B, N, m = Lg_h.shape
    f64 = dict(dtype=torch.float64, device=u_nom.device)
    lg, cd, lgv, cld, un = (
        (t.detach() if t.requires_grad else t).to(**f64) for t in (Lg_h, cbf_drift, Lg_V, clf_drift, u_nom)
    )
    nb = h_box.shape[0]
    G = torch.cat(
        [
            torch.cat([-lg, lg.new_zeros(B, N, 1)], dim=2),
            torch.cat([lgv, lgv.new_full((B, 1), -1.0)], dim=1).unsqueeze(1),
            G_box.expand(B, nb, m + 1),
        ],
        dim=1,
    )  # (B, R, m + 1)
    h = torch.cat([cd, -cld.unsqueeze(1), h_box.expand(B, nb)], dim=1)  # (B, R)
    q = torch.cat([-un, un.new_zeros(B, 1)], dim=1)  # (B, m + 1)
    P = torch.ones(m + 1, **f64)
    P[m] = 2.0 * p
    return QPProblem(P, q, G, h, N, m)


def with_slack(problem: QPProblem, slack_weight: float) -> QPProblem:
    """The relaxed problem: a slack ``s_i >= 0`` on every barrier row, ``-Lg_h_i u - s_i <= drift_i``,
    penalised by ``slack_weight * s_i^2``; variables ``(u, delta, s)``, rows ``(G; -s <= 0)``."""
    B, R, nv = problem.G.shape
    N = problem.n_rows
    eye = torch.eye(N, dtype=problem.G.dtype, device=problem.G.device)
    G = problem.G.new_zeros(B, R + N, nv + N)
    G[:, :R, :nv] = problem.G
    G[:, :N, nv:] = -eye
    G[:, R:, nv:] = -eye
    h = torch.cat([problem.h, problem.h.new_zeros(B, N)], dim=1)
    q = torch.cat([problem.q, problem.q.new_zeros(B, N)], dim=1)
    P = torch.cat([problem.P, problem.P.new_full((N,), 2.0 * slack_weight)])
    return QPProblem(P, q, G, h, N, problem.m)
