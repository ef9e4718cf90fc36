"""A Euclidean norm that stays finite, and differentiable, at the zero vector."""

from __future__ import annotations

import torch

NORM_EPS = 1e-9
"""Radius below which :func:`safe_norm` switches to its smooth quadratic cap."""


def safe_norm(v: torch.Tensor, dim: int = -1, eps: float = NORM_EPS) -> torch.Tensor:
    """Euclidean norm of ``v`` along ``dim``, exact above ``eps`` and smooth at zero.

    ``|v|`` is not differentiable at ``v = 0`` and ``torch.linalg.norm`` returns a NaN
    gradient there. This norm equals ``|v|`` exactly whenever ``|v| > eps`` (so a hand
    derivation of a barrier matches the autograd one) and, for ``|v| <= eps``, is the
    quadratic cap ``|v|^2 / (2 eps) + eps / 2``, which meets ``|v|`` with the same value
    and slope at ``|v| = eps``. At ``v = 0`` it gives the value ``eps / 2``, the gradient
    ``0`` and the Hessian ``I / eps``: finite everywhere, for first and second derivatives.
    Both branches of the ``torch.where`` are finite, so autograd never sees ``0 * inf``.

    Args:
        v: any shape ``(..., k, ...)``.
        dim: the dimension reduced.
        eps: switch radius, ``> 0``.

    Returns:
        the norm, ``v``'s shape without ``dim``.
    """
    sq = (v * v).sum(dim)
    eps2 = eps * eps
    outside = sq > eps2
    root = torch.sqrt(torch.where(outside, sq, eps2))
    return torch.where(outside, root, sq / (2.0 * eps) + 0.5 * eps)
