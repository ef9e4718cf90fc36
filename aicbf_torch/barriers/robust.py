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

**Estimated positions.** With a real sensor the position is estimated too, ``|p_j - phat_j| <= eps_p``. With
``dhat = p - phat_j``, ``rho = |dhat|`` and ``nuhat = dhat / rho``, the true direction ``nu`` lies within the
angle ``theta = asin(eps_p / rho)`` of ``nuhat``, and ``h >= rho - eps_p - r_min``. Writing
``what = f(x)[pos] - vhat_j`` as ``a nuhat + b t`` (``t`` the unit tangent, ``b >= 0``):

    nu . what  >= min(a, a cos theta) - b sin theta
    |(I - nu nu^T) what| >= sqrt(max(0, |what|^2 - (|a| + b sin theta)^2))
    |d| <= rho + eps_p

bound ``psi`` and the curvature as above. What remains is linear in ``nu``: ``nu . m(u)`` with
``m(u) = J_f (f + g u) - ahat + k1 what``. For planar positions ``nu`` lies on the arc of directions within
``theta`` of ``nuhat``, which the triangle of ``cos theta nuhat +- sin theta t`` and ``nuhat / cos theta``
contains; a linear function's least value on the arc is at least its least value at those three vertices,
so the row is written once per vertex (three rows per agent, the same ``h`` and ``psi``), and together they
imply the row for the true ``nu``. With ``eps_p = 0`` the three coincide and the rows are the ones above.
"""

from __future__ import annotations

import torch

from ..exceptions import ConfigError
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
    eps_p: torch.Tensor | None = None,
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
        eps_p: ``(B, N)`` the bounds of the estimated positions' errors (``p_ext`` then holds estimates);
            ``None``: the positions are measured exactly. With it every agent has three rows (planar
            positions, see the module docstring), ``rows.vertices = 3``.

    Returns:
        :class:`BarrierRows` with ``h`` (the barrier of the measured positions; with ``eps_p`` its lower bound
        ``|p - phat| - eps_p - r_min``), ``psi = psi_r`` and the robust terms in ``LF_h`` (``-nu . ahat - eps_a``
        and the bounded curvature) and ``margin_term`` (``-k1 eps_v``, the velocity bound's cost in the row).
    """
    alpha1 = alpha1 or LinearClassK(1.0)
    class_k = class_k or LinearClassK(1.0)
    k1 = float(getattr(alpha1, "gain", 1.0)) if type(alpha1) is LinearClassK else None
    if k1 is None:
        raise ValueError("robust_position_rows supports a linear alpha1 only")
    pos = list(position_indices)
    if eps_p is not None:
        return _estimated_position_rows(x, f, g, f_jacobian, p_ext, v_hat, a_hat, eps_v, eps_a, eps_p, pos=pos,
                                        r_min=r_min, k1=k1, class_k=class_k, norm_eps=norm_eps,
                                        reciprocal=reciprocal)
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


SIN_MAX = 0.98
"""The largest ``sin theta`` of the direction's uncertainty (``eps_p`` close to the distance): beyond it the
vertex ``nuhat / cos theta`` grows without bound. The clamp leaves the three rows short of the cone only where
``eps_p > 0.98 |dhat|``, where the barrier's lower bound ``|dhat| - eps_p - r_min`` is already negative for
any pair closer than ``r_min / 0.02`` (25 m): the rows then push the pair apart without a guarantee."""


def _estimated_position_rows(x, f, g, f_jacobian, p_hat, v_hat, a_hat, eps_v, eps_a, eps_p, *, pos, r_min, k1,
                             class_k, norm_eps, reciprocal) -> BarrierRows:
    """The rows with estimated positions (module docstring): three per agent, agent-major, ``(B, 3 N)``."""
    k = len(pos)
    if k != 2:
        raise ConfigError(f"the robust rows with estimated positions need planar positions (2 entries), got {k}; "
                         "use a perfect sensor (sensor.sigma = 0, no rate, delay or dropout) for other dimensions")
    d = x[:, None, pos] - p_hat  # (B, N, 2)
    dist = torch.sqrt((d * d).sum(-1).clamp_min(norm_eps * norm_eps))  # (B, N)
    nu = d / dist.unsqueeze(-1)
    tangent = torch.stack([-nu[..., 1], nu[..., 0]], -1)  # (B, N, 2)
    sin = (eps_p / dist).clamp(0.0, SIN_MAX)
    cos = torch.sqrt(1.0 - sin * sin)
    h = dist - eps_p - r_min
    w = f[:, None, pos] - v_hat
    a = (nu * w).sum(-1)  # (B, N)
    b = (tangent * w).sum(-1).abs()
    w_norm = torch.linalg.vector_norm(w, dim=-1)
    nu_w = torch.minimum(a, a * cos) - b * sin  # lower bound of nu . w over the directions
    psi = nu_w - eps_v + k1 * h
    along = torch.minimum(a.abs() + b * sin, w_norm)
    tangential = torch.sqrt((w_norm * w_norm - along * along).clamp_min(0.0))
    curv = torch.clamp(tangential - eps_v, min=0.0) ** 2 / (dist + eps_p)
    s_, c_ = sin.unsqueeze(-1), cos.unsqueeze(-1)
    vertices = torch.stack([c_ * nu + s_ * tangent, c_ * nu - s_ * tangent, nu / c_], dim=2)  # (B, N, 3, 2)
    Jp = f_jacobian[:, pos, :]  # (B, k, n)
    Jf = torch.matmul(Jp, f.unsqueeze(-1)).squeeze(-1)  # (B, k)
    Jg = torch.matmul(Jp, g)  # (B, k, m)
    own = (vertices * Jf[:, None, None, :]).sum(-1)  # (B, N, 3)
    vw = (vertices * w.unsqueeze(2)).sum(-1)
    va = (vertices * a_hat.unsqueeze(2)).sum(-1)
    lg = torch.einsum("bnvk,bkm->bnvm", vertices, Jg)  # (B, N, 3, m)
    ck = class_k(psi).unsqueeze(-1).expand_as(own)
    lf = own + k1 * vw
    lF = curv.unsqueeze(-1) - va - eps_a.unsqueeze(-1)
    mterm = (-k1 * eps_v).unsqueeze(-1).expand_as(own)
    if reciprocal is not None:
        r = reciprocal.unsqueeze(-1)
        share = torch.where(r, 0.5, 1.0).to(psi)
        lf = torch.where(r, own + share * k1 * vw, lf)
        lF = torch.where(r, share * curv.unsqueeze(-1), lF)
        mterm = share * mterm
        ck = share * ck
    B, N = h.shape

    def flat(t: torch.Tensor) -> torch.Tensor:
        return t.reshape(B, N * 3, *t.shape[3:])

    rep = lambda t: t.unsqueeze(-1).expand(B, N, 3).reshape(B, N * 3)  # noqa: E731
    return BarrierRows(rep(h), flat(lf), flat(lg), flat(lF), flat(mterm), flat(ck), psi=rep(psi), vertices=3)
