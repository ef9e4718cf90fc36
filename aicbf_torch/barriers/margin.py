"""The estimation margin ``|ytilde| / sqrt(gamma)`` of eqs. (31)-(32) and its time derivative."""

from __future__ import annotations

import math

import torch

from ..exceptions import ConfigError, ShapeError
from .norms import NORM_EPS, safe_norm


def _check_gamma(gamma: float) -> float:
    if not (isinstance(gamma, (int, float)) and math.isfinite(gamma) and gamma > 0):
        raise ConfigError(f"gamma must be a finite number > 0 (paper: 1.5), got {gamma!r}")
    return float(gamma)


def estimation_margin(ytilde: torch.Tensor, gamma: float, eps: float = NORM_EPS) -> torch.Tensor:
    """Margin ``|ytilde| / sqrt(gamma)``, the bound on ``|ztilde|`` of eq. (32).

    Args:
        ytilde: output errors ``(B, N, p)``.
        gamma: the lower constant of ``gamma |ztilde|^2 <= |ytilde|^2``, ``> 0``.
        eps: radius of :func:`safe_norm`'s smooth cap (the margin is ``eps / (2 sqrt(gamma))``
            at ``ytilde = 0``).

    Returns:
        margins ``(B, N)``.
    """
    gamma = _check_gamma(gamma)
    if ytilde.ndim < 1:
        raise ShapeError(f"ytilde has shape {tuple(ytilde.shape)}, expected (B, N, p)")
    return safe_norm(ytilde, dim=-1, eps=eps) / math.sqrt(gamma)  # (B, N)


def estimation_margin_rate(
    ytilde: torch.Tensor, ytilde_dot: torch.Tensor, gamma: float, eps: float = NORM_EPS
) -> torch.Tensor:
    """Time derivative of the margin: ``ytilde . ytilde_dot / (|ytilde| sqrt(gamma))``.

    At ``|ytilde| <= eps`` (where ``|ytilde|`` has a kink) the forward-in-time one-sided
    derivative ``|ytilde_dot| / sqrt(gamma)`` is returned: leaving zero, the error norm can
    only grow. It is the conservative choice (the barriers decrease in the margin) and it
    is finite.

    Args:
        ytilde: output errors ``(B, N, p)``.
        ytilde_dot: their time derivatives ``(B, N, p)`` (the observer's estimate).
        gamma: as in :func:`estimation_margin`.
        eps: below this ``|ytilde|`` the one-sided derivative is used.

    Returns:
        margin rates ``(B, N)``.
    """
    gamma = _check_gamma(gamma)
    if ytilde.shape != ytilde_dot.shape:
        raise ShapeError(
            f"ytilde_dot has shape {tuple(ytilde_dot.shape)}, expected ytilde's shape {tuple(ytilde.shape)}"
        )
    sq = (ytilde * ytilde).sum(-1)  # (B, N)
    outside = sq > eps * eps
    norm = torch.sqrt(torch.where(outside, sq, 1.0))  # (B, N)
    inner = (ytilde * ytilde_dot).sum(-1) / norm  # (B, N)
    at_zero = safe_norm(ytilde_dot, dim=-1, eps=eps)  # (B, N)
    return torch.where(outside, inner, at_zero) / math.sqrt(gamma)
