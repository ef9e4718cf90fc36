"""Robust position barrier rows: the measured positions, and worst-case terms for what is estimated.

For a pair (local agent ``x``, external agent at position ``p_j``, velocity ``v_j``, acceleration
``a_j``) the position barrier ``h = |p - p_j| - r_min`` has relative degree 2 under acceleration
inputs, and its high-order barrier is ``psi = h' + k1 h`` with ``h' = nu . r``, ``nu = d / |d|``,
``d = p - p_j``, ``r = f(x)[pos] - v_j``. Its true derivative is

    psi' = |(I - nu nu^T) r|^2 / |d| + nu . (d/dt f(x)[pos] - a_j) + k1 nu . r.

The rows know ``p_j`` exactly (it is measured in both shipped output cases) but only estimates
``vhat_j``, ``ahat_j`` with bounds ``|v_j - vhat_j| <= eps_v`` and ``|a_j - ahat_j| <= eps_a``.
With ``w = f(x)[pos] - vhat_j`` every term has a lower bound free of ``u``:

    psi        >= psi_r = nu . w - eps_v + k1 h
    curvature  >= max(0, |(I - nu nu^T) w| - eps_v)^2 / |d|
    -nu . a_j  >= -nu . ahat_j - eps_a
    k1 nu . r  >= k1 (nu . w - eps_v)

so the row ``psi'_lower(u) + a(psi_r) >= 0`` implies ``psi' >= -a(psi_r) >= -a(psi)`` (``a``
increasing, ``psi_r <= psi``): the true ``psi >= 0`` is forward invariant and with it ``h >= 0``
(given ``psi_r(0) >= 0``). This is the input-to-state-safe / disturbance-observer style of robust
CBF (Kolathaya and Ames, L-CSS 2019; Alan, Molnar, Das, Ames and Orosz, L-CSS 2023): the
disturbance enters only through bounded, input-free terms, so the QP keeps its shape.

**Reciprocal pairs.** Against another controlled agent ``j`` no bound on ``a_j`` exists a priori (its
input is its own QP's). When both agents run these rows, the pair can split ``psi'`` instead, as in the
multi-robot barrier certificates of Wang, Ames and Egerstedt (IEEE T-RO 2017): with
``S = curvature + k1 nu . r`` (the same for both agents of the pair) agent ``i`` enforces

    nu . a_i(u_i) + (S_i + a(psi_r,i)) / 2 >= 0,      S_i = curvature bound + k1 (nu . w - eps_v) <= S,

its own acceleration whole and no term of ``a_j``; agent ``j`` enforces the mirrored row (``nu`` and ``r``
change sign, ``S`` does not). Their sum is ``psi' - S + (S_i + S_j) / 2 + (a(psi_r,i) + a(psi_r,j)) / 2
>= 0``, hence ``psi' >= -a(psi)``: the pair's true ``psi >= 0`` is forward invariant while both rows hold.
"""

from __future__ import annotations

import torch

from .class_k import ClassK, LinearClassK
from .lie import BarrierRows


def robust_position_rows(
    x: torch.Tensor,
    f: torch.Tensor,
    g: torch.Tensor,
    f_jacobian: torch.Tensor,
    p_ext: torch.Tensor,
    v_hat: torch.Tensor,
    a_hat: torch.Tensor,
    eps_v: torch.Tensor,
    eps_a: torch.Tensor,
    *,
    position_indices: tuple[int, ...],
    r_min: float,
    alpha1: ClassK | None = None,
    class_k: ClassK | None = None,
    norm_eps: float = 1e-9,
    reciprocal: torch.Tensor | None = None,
) -> BarrierRows:
    """Robust rows ``Lg_h u + drift >= 0`` for every (scenario, external agent).

    Args:
        x: local states ``(B, n)``.
        f: ``f(x)`` ``(B, n)``.
        g: ``g(x)`` ``(B, n, m)``.
        f_jacobian: ``df/dx`` ``(B, n, n)``.
        p_ext: the external positions ``(B, N, k)`` (measured).
        v_hat: velocity estimates ``(B, N, k)``.
        a_hat: acceleration estimates ``(B, N, k)``.
        eps_v: the velocity estimates' error bounds ``(B, N)``.
        eps_a: the acceleration estimates' error bounds ``(B, N)``.
        position_indices: the ``k`` position entries of ``x``.
        alpha1: inner class-K (linear, gain ``k1``); class_k: outer ``a``.
        reciprocal: ``(B, N)`` bool, the pairs split with another controlled agent that runs the same rows
            (see the module docstring): their rows hold no term of ``a_hat``, ``eps_a`` and half of the
            rest but the own acceleration; ``None``: no such pair.

    Returns:
        :class:`BarrierRows` with ``h`` (the true-position barrier), ``psi = psi_r`` and the robust
        terms in ``LF_h`` (``-nu . ahat - eps_a`` and the bounded curvature) and ``margin_term``
        (``-k1 eps_v``, the velocity bound's cost in the row).
    """
    alpha1 = alpha1 or LinearClassK(1.0)
    class_k = class_k or LinearClassK(1.0)
    k1 = float(getattr(alpha1, "gain", 1.0)) if type(alpha1) is LinearClassK else None
    if k1 is None:
        raise ValueError("robust_position_rows supports a linear alpha1 only")
    pos = list(position_indices)
    d = x[:, None, pos] - p_ext  # (B, N, k)
    sq = (d * d).sum(-1)
    dist = torch.sqrt(sq.clamp_min(norm_eps * norm_eps))  # (B, N)
    nu = d / dist.unsqueeze(-1)  # (B, N, k)
    h = dist - r_min  # (B, N)
    w = f[:, None, pos] - v_hat  # (B, N, k)
    nu_w = (nu * w).sum(-1)  # (B, N)
    psi = nu_w - eps_v + k1 * h  # (B, N), psi_r
    tangential = w - nu * nu_w.unsqueeze(-1)  # (I - nu nu^T) w
    curv = torch.clamp(torch.linalg.vector_norm(tangential, dim=-1) - eps_v, min=0.0) ** 2 / dist  # (B, N)
    # d/dt f(x)[pos] = J_f[pos, :] (f + g u)
    Jp = f_jacobian[:, pos, :]  # (B, k, n)
    Jf = torch.matmul(Jp, f.unsqueeze(-1)).squeeze(-1)  # (B, k)
    Jg = torch.matmul(Jp, g)  # (B, k, m)
    lf = (nu * Jf.unsqueeze(1)).sum(-1) + k1 * nu_w  # (B, N)
    lg = torch.matmul(nu, Jg)  # (B, N, m)
    lF = curv - (nu * a_hat).sum(-1) - eps_a  # (B, N)
    mterm = -k1 * eps_v  # (B, N)
    ck = class_k(psi)  # (B, N)
    if reciprocal is not None:
        own = (nu * Jf.unsqueeze(1)).sum(-1)  # (B, N): nu . J_f f, the own acceleration's drift
        share = torch.where(reciprocal, 0.5, 1.0).to(psi)  # (B, N)
        lf = torch.where(reciprocal, own + share * k1 * nu_w, lf)
        lF = torch.where(reciprocal, share * curv, lF)
        mterm = share * mterm
        ck = share * ck
    return BarrierRows(h, lf, lg, lF, mterm, ck, psi=psi)
