"""A batched primal-dual interior-point solver for many small dense QPs at once, in torch.

Each of the ``B`` problems is

    min  1/2 z^T P z + q^T z     s.t.  G z <= h

with ``P`` symmetric positive definite (``(nv,)`` diagonal, ``(nv, nv)`` shared or ``(B, nv, nv)``),
``G`` ``(B, R, nv)`` and ``h`` ``(B, R)``. All problems take the same Mehrotra predictor-corrector
iterations together: one batched Cholesky factorisation of the reduced ``(nv, nv)`` KKT matrix
``P + G^T diag(lambda / s) G`` per iteration, used for both the predictor and the corrector, and no
Python loop over problems. Problems that converged are frozen (their iterates are no longer
changed) while the others continue, so a converged answer does not depend on the batch it sits
in. One device sync per iteration decides whether every problem has converged.

This is the solver behind ``ControllerConfig.solver = "torch_batched"`` (and ``"auto"`` for large
batches): for the CLF-CBF QPs of this project (``nv = m + 1``, ``R = N + 1 + box rows``) one call
for B = 1024 scenarios costs far less than 1024 PIQP calls (see docs/performance.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..exceptions import ShapeError


@dataclass
class BatchedQPSolution:
    """Result of :func:`solve_batched_qp`.

    Attributes:
        z: ``(B, nv)`` primal solutions (the last iterate where not converged).
        lam: ``(B, R)`` inequality multipliers.
        converged: ``(B,)`` bool: primal and dual residuals and the gap below tolerance.
        iterations: interior-point iterations run (the same for the whole batch).
    """

    z: torch.Tensor
    lam: torch.Tensor
    converged: torch.Tensor
    iterations: int


def _diag_or_dense(P: torch.Tensor, B: int, nv: int, like: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
    """``(diagonal (nv,) or None, dense (B, nv, nv))`` of the Hessian argument."""
    P = P.to(dtype=like.dtype, device=like.device)
    if P.shape == (nv,):
        return P, torch.diag_embed(P).expand(B, nv, nv)
    if P.shape == (nv, nv):
        return None, P.expand(B, nv, nv)
    if P.shape == (B, nv, nv):
        return None, P
    raise ShapeError(f"P has shape {tuple(P.shape)}, expected ({nv},), ({nv}, {nv}) or ({B}, {nv}, {nv})")


def _max_step(v: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
    """Largest ``a <= 1`` with ``v + a dv >= 0`` per problem, ``(B,)``."""
    return torch.where(dv < 0, -v / dv, 1.0).amin(-1).clamp(max=1.0)


def _bmv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``(B, r, c) @ (B, c) -> (B, r)``."""
    return torch.matmul(M, v.unsqueeze(-1)).squeeze(-1)


def _newton(
    rc: torch.Tensor,
    s: torch.Tensor,
    lam: torch.Tensor,
    w: torch.Tensor,
    rd: torch.Tensor,
    rp: torch.Tensor,
    G: torch.Tensor,
    GT: torch.Tensor,
    L: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Newton direction ``(dz, ds, dlambda)`` for complementarity target ``rc`` (``L``: Cholesky of the reduced KKT)."""
    rc_s = rc / s
    dz = torch.cholesky_solve((-rd - _bmv(GT, w * rp - rc_s)).unsqueeze(-1), L).squeeze(-1)
    dlam = w * (_bmv(G, dz) + rp) - rc_s
    ds = -(rc + s * dlam) / lam
    return dz, ds, dlam


def solve_batched_qp(
    P: torch.Tensor,
    q: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    *,
    tol: float = 1e-9,
    max_iter: int = 50,
    step_fraction: float = 0.99,
    polish: bool = True,
    min_iter: int = 4,
) -> BatchedQPSolution:
    """Solve ``B`` inequality-constrained QPs (see the module docstring) together.

    The interior point runs to the relative tolerance ``tol``; with ``polish`` the active set it
    found (``lambda > s``) is then solved exactly (one batched KKT solve) and the polished point
    is kept where it is feasible with non-negative multipliers, so converged answers are accurate
    to round-off rather than to ``tol``.

    Args:
        P: ``(nv,)`` diagonal, ``(nv, nv)`` or ``(B, nv, nv)`` positive definite Hessian(s).
        q: ``(B, nv)`` linear terms.
        G: ``(B, R, nv)`` constraint matrices.
        h: ``(B, R)`` right-hand sides.
        tol: relative tolerance of the primal and dual residuals and of the complementarity gap.
        max_iter: iteration limit; problems not converged by then are reported in ``converged``.
        step_fraction: fraction of the step to the boundary taken (keeps iterates interior).
        polish: refine converged problems on their active set.
        min_iter: iterations before the first convergence check (each check syncs once).

    Returns:
        a :class:`BatchedQPSolution`; infeasible problems end with ``converged`` false.

    Raises:
        ShapeError: inconsistent shapes.
    """
    if q.ndim != 2:
        raise ShapeError(f"q has shape {tuple(q.shape)}, expected (B, nv)")
    B, nv = q.shape
    if G.ndim != 3 or G.shape[0] != B or G.shape[2] != nv:
        raise ShapeError(f"G has shape {tuple(G.shape)}, expected ({B}, R, {nv})")
    R = G.shape[1]
    if tuple(h.shape) != (B, R):
        raise ShapeError(f"h has shape {tuple(h.shape)}, expected ({B}, {R})")
    Pd, Pb = _diag_or_dense(P, B, nv, q)
    converged = torch.zeros(B, dtype=torch.bool, device=q.device)
    if R == 0:
        z = -torch.linalg.solve(Pb, q.unsqueeze(-1)).squeeze(-1)
        return BatchedQPSolution(z, q.new_zeros(B, 0), ~converged, 0)
    G_all, h_all, q_all, Pb_all = G.contiguous(), h, q, Pb
    GT = G_all.transpose(1, 2).contiguous()  # (B, nv, R)
    GG = (G_all.unsqueeze(-1) * G_all.unsqueeze(-2)).reshape(B, R, nv * nv)  # the rows' outer products
    G = G_all
    eye = torch.eye(nv, dtype=q.dtype, device=q.device)

    def Pmul(Pb_k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return v * Pd if Pd is not None else _bmv(Pb_k, v)

    # initial point (CVXOPT's): z from (P + G^T G) z = G^T h - q, then s and lambda shifted into the interior
    # a problem whose G^T G is singular in floating point (rows of enormous size) starts at z = 0
    z, info = torch.linalg.solve_ex(Pb + torch.matmul(GT, G), (_bmv(GT, h) - q).unsqueeze(-1))
    z = z.squeeze(-1)  # (B, nv)
    z = torch.where(((info == 0) & torch.isfinite(z).all(-1)).unsqueeze(-1), z, torch.zeros_like(z))
    s = h - _bmv(G, z)  # (B, R)
    lam = -s
    s = s + (1.0 - s.amin(-1, keepdim=True)).clamp(min=0.0)
    lam = lam + (1.0 - lam.amin(-1, keepdim=True)).clamp(min=0.0)
    scale_q = 1.0 + q.abs().amax(-1)  # (B,)
    scale_h = 1.0 + h.abs().amax(-1)  # (B,)
    z_out, s_out, lam_out = z.clone(), s.clone(), lam.clone()

    idx: torch.Tensor | None = None  # indices of the iterated problems once the batch was compacted
    running = torch.ones(B, dtype=torch.bool, device=q.device)  # within the current working set
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - the count is returned
        Pz = Pmul(Pb, z)
        GTl = _bmv(GT, lam)
        Gz = _bmv(G, z)
        rd = Pz + q + GTl  # (k, nv)
        rp = Gz + s - h  # (k, R)
        sl = s * lam
        mu = sl.sum(-1) / R  # (k,)
        if it > min_iter:
            # relative criteria: residuals against the size of the terms that make them up
            scale_d = torch.maximum(scale_q, torch.maximum(Pz.abs().amax(-1), GTl.abs().amax(-1)))
            scale_p = torch.maximum(scale_h, torch.maximum(Gz.abs().amax(-1), s.amax(-1)))
            objective = (0.5 * Pz + q).mul(z).sum(-1).abs()
            done = (
                (rd.abs().amax(-1) <= tol * scale_d)
                & (rp.abs().amax(-1) <= tol * scale_p)
                & (mu <= tol * (1.0 + objective))
            )
            diverged = lam.amax(-1) > 1e13 * scale_q * scale_h  # primal infeasible: lambda grows unboundedly
            newly = running & (done | diverged)
            conv_k = running & done
            running = running & ~newly
            n_left = int(running.sum())
            k = running.shape[0]
            if n_left < k:
                sel = idx if idx is not None else slice(None)
                if idx is None:
                    converged = converged | conv_k
                else:
                    converged[idx] = converged[idx] | conv_k
                stop = newly.unsqueeze(-1)
                z_out[sel] = torch.where(stop, z, z_out[sel])
                s_out[sel] = torch.where(stop, s, s_out[sel])
                lam_out[sel] = torch.where(stop, lam, lam_out[sel])
                if n_left == 0:
                    break
                if 2 * n_left <= k:  # compact the working set
                    keep = running
                    idx = (idx if idx is not None else torch.arange(B, device=q.device))[keep]
                    z, s, lam, rd, rp, sl, mu = z[keep], s[keep], lam[keep], rd[keep], rp[keep], sl[keep], mu[keep]
                    Pb, q, G, GT, GG, h = Pb[keep], q[keep], G[keep], GT[keep], GG[keep], h[keep]
                    scale_q, scale_h = scale_q[keep], scale_h[keep]
                    running = running[keep]
        k = z.shape[0]
        w = lam / s  # (k, R)
        K = Pb + torch.matmul(w.unsqueeze(1), GG).reshape(k, nv, nv)  # P + G^T diag(w) G
        L, info = torch.linalg.cholesky_ex(K)
        factored = info == 0
        L = torch.where(factored[:, None, None], L, eye)  # a failed factorisation takes no step

        terms = (s, lam, w, rd, rp, G, GT, L)
        dz_a, ds_a, dl_a = _newton(sl, *terms)  # predictor (affine scaling)
        a_aff = torch.minimum(_max_step(s, ds_a), _max_step(lam, dl_a)).unsqueeze(-1)  # (k, 1)
        mu_aff = ((s + a_aff * ds_a) * (lam + a_aff * dl_a)).sum(-1) / R
        sigma = (mu_aff / mu).clamp(min=0.0, max=1.0) ** 3  # (k,)
        dz, ds, dl = _newton(sl + ds_a * dl_a - (sigma * mu).unsqueeze(-1), *terms)  # corrector
        alpha = step_fraction * torch.minimum(_max_step(s, ds), _max_step(lam, dl))
        alpha = torch.where(running & factored, alpha, 0.0).unsqueeze(-1)  # frozen once finished
        z = z + alpha * dz
        s = s + alpha * ds
        lam = lam + alpha * dl
    else:
        sel = idx if idx is not None else slice(None)
        keep = running.unsqueeze(-1)
        z_out[sel] = torch.where(keep, z, z_out[sel])
        lam_out[sel] = torch.where(keep, lam, lam_out[sel])
    if polish and bool(converged.any()):
        z_out, lam_out = _polish(Pb_all, q_all, G_all, h_all, z_out, s_out, lam_out, converged, scale_q=None)
    return BatchedQPSolution(z_out, lam_out, converged, it)


def _polish(
    Pb: torch.Tensor,
    q: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    z: torch.Tensor,
    s: torch.Tensor,
    lam: torch.Tensor,
    converged: torch.Tensor,
    scale_q: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve the KKT system on the active set ``lambda > s`` exactly; keep it where it is optimal.

    ``[P, G^T; diag(a) G, diag(1 - a)] [z; lambda] = [-q; a h]`` with ``a`` the active rows, one
    batched ``(nv + R)``-square solve. Accepted where ``G z <= h`` and ``lambda >= 0`` hold to
    ``1e-9`` (relative) and the solve succeeded; elsewhere the interior-point answer stays.
    """
    B, R, nv = G.shape
    a = (lam > s).to(G.dtype)  # (B, R)
    top = torch.cat([Pb, G.transpose(1, 2)], dim=2)  # (B, nv, nv + R)
    bottom = torch.cat([a.unsqueeze(-1) * G, torch.diag_embed(1.0 - a)], dim=2)  # (B, R, nv + R)
    kkt = torch.cat([top, bottom], dim=1)
    rhs = torch.cat([-q, a * h], dim=1).unsqueeze(-1)
    sol, info = torch.linalg.solve_ex(kkt, rhs)
    sol = sol.squeeze(-1)
    zp, lp = sol[:, :nv], sol[:, nv:]
    scale = 1.0 + h.abs().amax(-1) + q.abs().amax(-1) + lam.abs().amax(-1)
    ok = (
        converged
        & (info == 0)
        & torch.isfinite(sol).all(-1)
        & ((_bmv(G, zp) - h).amax(-1) <= 1e-9 * scale)
        & (lp.amin(-1) >= -1e-9 * scale)
    )
    ok_ = ok.unsqueeze(-1)
    return torch.where(ok_, zp, z), torch.where(ok_, lp.clamp(min=0.0), lam)
