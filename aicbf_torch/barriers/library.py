"""The shipped barriers: ``aicbf`` (paper), ``cbf`` (margin dropped), ``none``, ``position_hocbf``.

``aicbf``, ``cbf`` and ``none`` are the three modes of the paper's Fig. 11. The full-state norm
of the paper mixes positions and velocities, so it does not by itself keep positions apart;
``position_hocbf`` is the position-only barrier of relative degree 2 with the same margin.
"""

from __future__ import annotations

import math

import torch

from ..exceptions import ConfigError
from .base import BARRIERS, Barrier
from .class_k import ClassK, LinearClassK
from .norms import NORM_EPS, safe_norm


def _check_r_min(r_min: float) -> float:
    if not (isinstance(r_min, (int, float)) and math.isfinite(r_min) and r_min >= 0):
        raise ConfigError(f"r_min must be a finite number >= 0, got {r_min!r}")
    return float(r_min)


@BARRIERS.register("aicbf")
class AICBF(Barrier):
    """The paper's AI-CBF (Sect. 3.2): ``h = |x - zhat| - margin - r_min``, norm over the whole state.

    ``margin = |ytilde| / sqrt(gamma)``; the norm is :func:`safe_norm` (exact above ``norm_eps``,
    finite with zero gradient at ``x == zhat``).
    """

    name = "aicbf"

    def __init__(self, r_min: float = 0.5, *, norm_eps: float = NORM_EPS) -> None:
        self.r_min = _check_r_min(r_min)
        self.norm_eps = float(norm_eps)

    def h(self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        return safe_norm(x - zhat, eps=self.norm_eps) - margin - self.r_min

    @classmethod
    def from_settings(
        cls,
        *,
        r_min: float,
        alpha1: ClassK | None,
        position_indices: tuple[int, ...],
        velocity_indices: tuple[int, ...],
        norm_eps: float,
    ) -> Barrier:
        return cls(r_min, norm_eps=norm_eps)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(r_min={self.r_min})"


@BARRIERS.register("cbf")
class PlainCBF(AICBF):
    """The plain CBF baseline on the estimates: ``h = |x - zhat| - r_min`` (margin dropped)."""

    name = "cbf"
    uses_margin = False

    def h(self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        return safe_norm(x - zhat, eps=self.norm_eps) - self.r_min


@BARRIERS.register("none")
class NoBarrier(Barrier):
    """No barrier: the QP has no CBF rows (nominal control under the CLF row and input box only)."""

    name = "none"
    uses_margin = False
    produces_rows = False

    def h(self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        raise ConfigError("the 'none' barrier has no value; it produces no QP rows")


@BARRIERS.register("position_hocbf")
class PositionHOCBF(Barrier):
    """Position-only barrier ``h = |p - phat| - margin - r_min`` of relative degree 2 (HOCBF).

    ``p = x[position_indices]``, ``phat = zhat[position_indices]`` (default ``(0, 1)``). The input
    enters ``h''``, so the row is built on ``psi1 = h' + alpha1(h)`` (``psi1' + a(psi1) >= 0``), see
    :func:`aicbf_torch.barriers.lie.barrier_rows`.

    Second derivative of the estimate: ``psi1`` contains ``zhat'`` (the observer's own rate), so
    its derivative needs ``zhat''``. Unless the caller passes ``zhat_ddot``, the default is the
    observer's estimated acceleration: ``zhat''[position] := zhat'[velocity]`` (the derivative of
    the position rate ``~ vhat``), and ``zhat''[velocity] := 0`` (which this barrier does not use).
    The margin's second derivative is taken as zero.
    """

    name = "position_hocbf"
    relative_degree = 2

    def __init__(
        self,
        r_min: float = 0.5,
        *,
        alpha1: ClassK | None = None,
        position_indices: tuple[int, ...] = (0, 1),
        velocity_indices: tuple[int, ...] = (2, 3),
        norm_eps: float = NORM_EPS,
    ) -> None:
        self.r_min = _check_r_min(r_min)
        self.alpha1 = alpha1 or LinearClassK(1.0)
        if len(position_indices) == 0 or len(position_indices) != len(velocity_indices):
            raise ConfigError(
                f"position_indices {position_indices} and velocity_indices {velocity_indices} must be "
                f"non-empty and of equal length (one velocity per position)"
            )
        if set(position_indices) & set(velocity_indices):
            raise ConfigError(f"position_indices {position_indices} and velocity_indices {velocity_indices} overlap")
        self.position_indices = tuple(int(i) for i in position_indices)
        self.velocity_indices = tuple(int(i) for i in velocity_indices)
        self.norm_eps = float(norm_eps)

    def h(self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        idx = list(self.position_indices)
        return safe_norm(x[..., idx] - zhat[..., idx], eps=self.norm_eps) - margin - self.r_min

    def default_zhat_ddot(self, zhat_dot: torch.Tensor) -> torch.Tensor:
        """``(B, N, n)``: ``zhat_dot``'s velocity entries placed at the position entries, zero elsewhere."""
        n = zhat_dot.shape[-1]
        if max(self.position_indices + self.velocity_indices) >= n:
            raise ConfigError(
                f"position_indices {self.position_indices} / velocity_indices {self.velocity_indices} "
                f"do not fit a state of dimension {n}"
            )
        out = torch.zeros_like(zhat_dot)  # (B, N, n)
        out[..., list(self.position_indices)] = zhat_dot[..., list(self.velocity_indices)]
        return out

    @classmethod
    def from_settings(
        cls,
        *,
        r_min: float,
        alpha1: ClassK | None,
        position_indices: tuple[int, ...],
        velocity_indices: tuple[int, ...],
        norm_eps: float,
    ) -> Barrier:
        return cls(
            r_min,
            alpha1=alpha1,
            position_indices=position_indices,
            velocity_indices=velocity_indices,
            norm_eps=norm_eps,
        )

    def __repr__(self) -> str:
        return f"PositionHOCBF(r_min={self.r_min}, alpha1={self.alpha1!r})"


def make_barrier(
    name: str,
    *,
    r_min: float = 0.5,
    alpha1: ClassK | None = None,
    position_indices: tuple[int, ...] = (0, 1),
    velocity_indices: tuple[int, ...] = (2, 3),
    norm_eps: float = NORM_EPS,
) -> Barrier:
    """The barrier registered as ``name`` (``aicbf``, ``cbf``, ``none``, ``position_hocbf``, ...)."""
    return BARRIERS.get(name).from_settings(
        r_min=r_min,
        alpha1=alpha1,
        position_indices=tuple(position_indices),
        velocity_indices=tuple(velocity_indices),
        norm_eps=norm_eps,
    )
