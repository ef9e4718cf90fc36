"""Barrier rows of the CLF-CBF QP: Lie derivatives of a one-pair barrier by ``torch.func``.

For every scenario ``b`` and external agent ``i`` the QP needs the row (eqs. 34-35)

    Lf_h + Lg_h u + LF_h + dh/dmargin * margin_dot + a(h) >= 0

with ``Lf_h = dh/dx . f(x)``, ``Lg_h = dh/dx g(x)`` and ``LF_h = dh/dzhat . zhat'`` along the
observer's own ``zhat'`` (innovation term included). The barrier is written for one pair,
``h(x: (n,), zhat: (n,), margin: ()) -> ()``; ``torch.func.grad_and_value`` differentiates it
and two nested ``vmap`` calls map it over the external agents ``N`` (``x`` shared) and the batch ``B``.

Relative degree 2 (``barrier.relative_degree == 2``, e.g. a position barrier under acceleration
inputs, where ``Lg_h = 0``): the row is a high-order (exponential) CBF on

    psi1(x, zhat, zhat', margin, margin') = dh/dx . f(x) + dh/dzhat . zhat' + dh/dmargin margin'
                                            + alpha1(h)

namely ``Lf_psi1 + Lg_psi1 u + LF_psi1 + dpsi1/dmargin margin' + dpsi1/dmargin' margin'' + a(psi1)
>= 0`` with ``LF_psi1 = dpsi1/dzhat . zhat' + dpsi1/dzhat' . zhat''``: the total time derivative of
everything ``psi1`` reads. The Hessian terms come from autograd through ``psi1``, which needs ``f`` as
a function (``f_fn``), not only its value. ``zhat''`` defaults to ``barrier.default_zhat_ddot(zhat')``
and ``margin''`` to zero; the simulator passes both (the observer's own ``zhat''`` through its field
and the margin's sampled second difference, see :mod:`aicbf_torch.sim.signals`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch.func import grad_and_value, vmap

from ..exceptions import ConfigError, ShapeError
from .base import Barrier, as_barrier
from .class_k import ClassK, LinearClassK
from .validation import check_finite, check_shape, check_tensor

StateFn = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class BarrierRows:
    """Terms of the rows ``Lg_h u + drift >= 0``, one per (scenario, external agent).

    Attributes:
        h: barrier values ``(B, N)`` (for a relative-degree-2 barrier: ``h`` itself, not ``psi1``).
        Lf_h: ``(B, N)`` drift Lie derivative of the row's function.
        Lg_h: ``(B, N, m)`` input Lie derivative.
        LF_h: ``(B, N)`` rate along the observer's ``zhat'`` (and ``zhat''`` for degree 2).
        margin_term: ``(B, N)`` ``d(.)/dmargin * margin_dot`` (+ ``dpsi1/dmargin' * margin_ddot`` for
            degree 2; zero when the margin rate is off).
        class_k_term: ``(B, N)`` ``a(h)`` (``a(psi1)`` for degree 2).
        psi: ``(B, N)`` ``psi1`` for a relative-degree-2 barrier, else ``None``.
        vertices: rows per agent (the robust rows with estimated positions write three, agent-major: every
            tensor is then ``(B, 3 N, ...)``, ``h`` and ``psi`` repeated); 1 otherwise.
    """

    h: torch.Tensor
    Lf_h: torch.Tensor
    Lg_h: torch.Tensor
    LF_h: torch.Tensor
    margin_term: torch.Tensor
    class_k_term: torch.Tensor
    psi: torch.Tensor | None = None
    vertices: int = 1

    def per_agent(self, t: torch.Tensor) -> torch.Tensor:
        """``(B, N)``: the first of each agent's rows of ``t (B, R)`` (``R = vertices N``)."""
        return t if self.vertices == 1 else t[:, :: self.vertices]

    @property
    def drift(self) -> torch.Tensor:
        """``(B, N)``: ``Lf_h + LF_h + margin_term + class_k_term``, the row's input-free part."""
        return self.Lf_h + self.LF_h + self.margin_term + self.class_k_term

    @property
    def num_rows(self) -> int:
        return int(self.h.shape[-1])

    def residual(self, u: torch.Tensor) -> torch.Tensor:
        """``(B, N)`` row values ``Lg_h u + drift`` for inputs ``u`` ``(B, m)``; ``>= 0`` is satisfied."""
        return self.drift + torch.einsum("bkm,bm->bk", self.Lg_h, u)

    @staticmethod
    def empty(batch: int, input_dim: int, like: torch.Tensor) -> BarrierRows:
        z = like.new_zeros(batch, 0)
        return BarrierRows(z, z, like.new_zeros(batch, 0, input_dim), z, z, z)


def _single(fn: StateFn) -> StateFn:
    """A batched ``(B, n) -> (B, n)`` function applied to one state ``(n,)``."""
    return lambda x: fn(x.unsqueeze(0)).squeeze(0)


def _validate(
    x: torch.Tensor,
    f: torch.Tensor,
    g: torch.Tensor,
    zhat: torch.Tensor,
    zhat_dot: torch.Tensor,
    margin: torch.Tensor,
    margin_dot: torch.Tensor | None,
    zhat_ddot: torch.Tensor | None,
    margin_ddot: torch.Tensor | None = None,
) -> None:
    check_tensor("x", x)
    if x.ndim != 2:
        raise ShapeError(f"x has shape {tuple(x.shape)}, expected (B, n): one local state per scenario")
    b, n = x.shape
    check_shape("f", check_tensor("f", f), (b, n), "(B, n) = f(x)")
    check_tensor("g", g)
    if g.ndim != 3 or g.shape[:2] != (b, n):
        raise ShapeError(f"g has shape {tuple(g.shape)}, expected ({b}, {n}, m) = g(x), (B, n, m)")
    if zhat.ndim != 3:
        raise ShapeError(f"zhat has shape {tuple(zhat.shape)}, expected (B, N, n)")
    big_n = zhat.shape[1]
    check_shape("zhat", check_tensor("zhat", zhat), (b, big_n, n), "(B, N, n)")
    check_shape("zhat_dot", check_tensor("zhat_dot", zhat_dot), (b, big_n, n), "(B, N, n)")
    check_shape("margin", check_tensor("margin", margin), (b, big_n), "(B, N)")
    named = [("x", x), ("f(x)", f), ("g(x)", g), ("zhat", zhat), ("zhat_dot", zhat_dot), ("margin", margin)]
    if margin_dot is not None:
        check_shape("margin_dot", check_tensor("margin_dot", margin_dot), (b, big_n), "(B, N)")
        named.append(("margin_dot", margin_dot))
    if margin_ddot is not None:
        check_shape("margin_ddot", check_tensor("margin_ddot", margin_ddot), (b, big_n), "(B, N)")
        named.append(("margin_ddot", margin_ddot))
    if zhat_ddot is not None:
        check_shape("zhat_ddot", check_tensor("zhat_ddot", zhat_ddot), (b, big_n, n), "(B, N, n)")
        named.append(("zhat_ddot", zhat_ddot))
    for name, t in named:
        if t.dtype != x.dtype or t.device != x.device:
            raise ShapeError(
                f"{name} is {t.dtype} on {t.device} but x is {x.dtype} on {x.device}; "
                f"pass every input with x's dtype and device"
            )
        check_finite(name, t)


def barrier_rows(
    barrier: Barrier | Callable[..., torch.Tensor],
    x: torch.Tensor,
    f: torch.Tensor,
    g: torch.Tensor,
    zhat: torch.Tensor,
    zhat_dot: torch.Tensor,
    margin: torch.Tensor,
    margin_dot: torch.Tensor | None = None,
    class_k: ClassK | None = None,
    *,
    f_fn: StateFn | None = None,
    zhat_ddot: torch.Tensor | None = None,
    validate: bool = True,
    f_jacobian: Callable[[torch.Tensor], torch.Tensor | None] | None = None,
    margin_ddot: torch.Tensor | None = None,
) -> BarrierRows:
    """All terms of the barrier rows for a batch of scenarios (see the module docstring).

    Args:
        barrier: a :class:`Barrier` or a function ``h(x: (n,), zhat: (n,), margin: ()) -> ()``.
        x: local states ``(B, n)``.
        f: ``f(x)`` ``(B, n)``.
        g: ``g(x)`` ``(B, n, m)``.
        zhat: external estimates ``(B, N, n)``.
        zhat_dot: the observer's ``zhat'`` ``(B, N, n)`` (innovation term included).
        margin: estimation margins ``(B, N)``.
        margin_dot: their rates ``(B, N)``, or ``None`` to switch the margin's own derivative off.
        class_k: the outer extended class-K function ``a`` (default linear, gain 1).
        f_fn: the batched drift ``(B, n) -> (B, n)`` (e.g. ``dynamics.f``); required for a
            relative-degree-2 barrier, whose row differentiates ``f``.
        zhat_ddot: ``zhat''`` ``(B, N, n)`` for a relative-degree-2 barrier; default
            ``barrier.default_zhat_ddot(zhat_dot)``.
        validate: check shapes and finiteness (raises :class:`ShapeError`, :class:`MeasurementError`).
        f_jacobian: ``x (B, n) -> df/dx (B, n, n)`` (or ``None``); with it a relative-degree-2
            barrier that has a closed-form ``psi_terms`` skips autograd.
        margin_ddot: the margins' second derivatives ``(B, N)`` for a relative-degree-2 barrier
            (``psi1`` reads ``margin'``); zero when omitted. Used only with ``margin_dot``.

    Returns:
        the :class:`BarrierRows`; dtype and device follow ``x``.
    """
    barrier = as_barrier(barrier)
    class_k = class_k or LinearClassK(1.0)
    if validate:
        _validate(x, f, g, zhat, zhat_dot, margin, margin_dot, zhat_ddot, margin_ddot)
    batch, big_n, m = x.shape[0], zhat.shape[1], g.shape[-1]
    if not barrier.produces_rows or big_n == 0:
        return BarrierRows.empty(batch, m, x)
    md = margin_dot if margin_dot is not None else torch.zeros_like(margin)  # (B, N)
    if barrier.relative_degree == 1:
        terms = barrier.lie_terms(x, zhat, margin)
        if terms is None:
            per_pair = grad_and_value(barrier.h, argnums=(0, 1, 2))
            (hx, hz, hm), h = vmap(vmap(per_pair, in_dims=(None, 0, 0)))(x, zhat, margin)
        else:
            hx, hz, hm, h = terms
        # hx, hz (B, N, n); hm, h (B, N)
        lf = torch.matmul(hx, f.unsqueeze(-1)).squeeze(-1)  # (B, N)
        lg = torch.matmul(hx, g)  # (B, N, m)
        lF = (hz * zhat_dot).sum(-1)  # (B, N)
        mterm = hm * md if margin_dot is not None else torch.zeros_like(h)
        return BarrierRows(h, lf, lg, lF, mterm, class_k(h))
    if barrier.relative_degree != 2:
        raise ConfigError(f"barrier {barrier!r} has relative_degree {barrier.relative_degree}; 1 or 2 supported")
    if f_fn is None:
        raise ConfigError(f"barrier {barrier!r} has relative degree 2: pass f_fn (the batched drift, e.g. dynamics.f)")
    alpha1 = barrier.alpha1 or LinearClassK(1.0)
    f_single = _single(f_fn)
    zdd = zhat_ddot if zhat_ddot is not None else barrier.default_zhat_ddot(zhat_dot)  # (B, N, n)

    def psi1(xi: torch.Tensor, zi: torch.Tensor, zdi: torch.Tensor, mi: torch.Tensor, mdi: torch.Tensor):
        (hx, hz, hm), h = grad_and_value(barrier.h, argnums=(0, 1, 2))(xi, zi, mi)
        psi = hx @ f_single(xi) + hz @ zdi + hm * mdi + alpha1(h)
        return psi, h

    terms = None
    psi_terms = getattr(barrier, "psi_terms", None)
    if psi_terms is not None and f_jacobian is not None:
        jac = f_jacobian(x)  # (B, n, n) or None
        if jac is not None:
            terms = psi_terms(x, f, jac, zhat, zhat_dot, margin, md)
    if terms is not None:
        px, pz, pzd, pm, pmd, psi, h = terms
    else:
        per_pair = grad_and_value(psi1, argnums=(0, 1, 2, 3, 4), has_aux=True)
        mapped = vmap(vmap(per_pair, in_dims=(None, 0, 0, 0, 0)))
        (px, pz, pzd, pm, pmd), (psi, h) = mapped(x, zhat, zhat_dot, margin, md)
    # px, pz, pzd (B, N, n); pm, pmd, psi, h (B, N)
    lf = torch.matmul(px, f.unsqueeze(-1)).squeeze(-1)  # (B, N)
    lg = torch.matmul(px, g)  # (B, N, m)
    lF = (pz * zhat_dot).sum(-1) + (pzd * zdd).sum(-1)  # (B, N)
    if margin_dot is None:
        mterm = torch.zeros_like(h)
    elif margin_ddot is None:
        mterm = pm * md
    else:
        mterm = pm * md + pmd * margin_ddot
    return BarrierRows(h, lf, lg, lF, mterm, class_k(psi), psi=psi)
