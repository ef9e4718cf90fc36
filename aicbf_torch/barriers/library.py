"""The shipped barriers: ``aicbf`` (paper), ``cbf`` (margin dropped), ``none``, ``position_hocbf``.

``aicbf``, ``cbf`` and ``none`` are the three modes of the paper's Fig. 11. The full-state norm
of the paper mixes positions and velocities, so it does not by itself keep positions apart;
``position_hocbf`` is the position-only barrier of relative degree 2 with the same margin.
"""

from __future__ import annotations

import math

import torch

from ..exceptions import ConfigError
from ..registry import select_options
from .base import BARRIERS, Barrier
from .class_k import ClassK, CubicClassK, LinearClassK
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

    def _margin_slope(self) -> float | None:
        """``dh/dmargin`` of the shipped ``h`` (-1 here, 0 for :class:`PlainCBF`); ``None`` if ``h`` is overridden."""
        h = type(self).h
        if h is AICBF.h:
            return -1.0
        if h is PlainCBF.h:
            return 0.0
        return None

    def _norms(self, x: torch.Tensor, zhat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``d = x - zhat (B, N, n)``, ``safe_norm(d) (B, N)`` and the gradient's divisor ``(B, N)``."""
        d = x.unsqueeze(-2) - zhat  # (B, N, n)
        sq = (d * d).sum(-1)  # (B, N)
        eps = self.norm_eps
        outside = sq > eps * eps
        root = torch.sqrt(torch.where(outside, sq, eps * eps))  # |d|, or eps on the quadratic cap
        return d, torch.where(outside, root, sq / (2.0 * eps) + 0.5 * eps), root

    def values(self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        slope = self._margin_slope()
        if slope is None or x.ndim != 2:
            return super().values(x, zhat, margin)
        _, norm, _ = self._norms(x, zhat)
        return (norm - margin - self.r_min) if slope else (norm - self.r_min)

    def lie_terms(
        self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, float, torch.Tensor] | None:
        """``dh/dx = (x - zhat) / |x - zhat|`` (``/ norm_eps`` on the cap), ``dh/dzhat = -dh/dx``."""
        slope = self._margin_slope()
        if slope is None or x.ndim != 2:
            return None
        d, norm, root = self._norms(x, zhat)
        hx = d / root.unsqueeze(-1)  # (B, N, n)
        h = (norm - margin - self.r_min) if slope else (norm - self.r_min)
        return hx, -hx, slope, h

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
    its derivative needs ``zhat''`` and ``margin''``. The simulator passes the exact ``zhat''``
    through the observer's field and the margin's sampled derivatives; a direct caller that passes
    no ``zhat_ddot`` gets :meth:`default_zhat_ddot` (``zhat''[position] := zhat'[velocity]``, an
    approximation that ignores the observer's own dynamics) and ``margin'' = 0``.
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
        self.error_indices = self.position_indices  # the estimation error this barrier reads
        self.norm_eps = float(norm_eps)

    def h(self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        idx = list(self.position_indices)
        return safe_norm(x[..., idx] - zhat[..., idx], eps=self.norm_eps) - margin - self.r_min

    def values(self, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        if type(self).h is not PositionHOCBF.h or x.ndim != 2:
            return super().values(x, zhat, margin)
        sel, _ = self._selection(zhat)
        return safe_norm(x[:, None, sel] - zhat[..., sel], eps=self.norm_eps) - margin - self.r_min

    def psi_terms(
        self,
        x: torch.Tensor,
        f: torch.Tensor,
        f_jacobian: torch.Tensor,
        zhat: torch.Tensor,
        zhat_dot: torch.Tensor,
        margin: torch.Tensor,
        margin_dot: torch.Tensor,
    ) -> tuple[torch.Tensor, ...] | None:
        """Closed-form ``(dpsi/dx, dpsi/dzhat, dpsi/dzhat', dpsi/dmargin, dpsi/dmargin', psi, h)`` of the HOCBF row.

        With ``d = p - phat``, ``nu = d / |d|`` and ``r = f(x)[pos] - zhat'[pos]``:
        ``psi = nu . r - margin' + alpha1(h)``; ``dnu/dd = (I - nu nu^T) / |d|`` (``I / eps`` on
        :func:`safe_norm`'s cap). Needs ``df/dx`` ``(B, n, n)`` and a linear or cubic ``alpha1``;
        returns ``None`` otherwise (autograd is used).
        """
        a1 = self.alpha1
        if type(self).h is not PositionHOCBF.h or type(a1) not in (LinearClassK, CubicClassK) or x.ndim != 2:
            return None
        sel, E = self._selection(zhat)
        d = x[:, None, sel] - zhat[..., sel]  # (B, N, k)
        sq = (d * d).sum(-1)
        eps = self.norm_eps
        outside = sq > eps * eps
        root = torch.sqrt(torch.where(outside, sq, eps * eps))  # (B, N)
        norm = torch.where(outside, root, sq / (2.0 * eps) + 0.5 * eps)
        h = norm - margin - self.r_min
        nu = d / root.unsqueeze(-1)  # (B, N, k)
        r = f[:, None, sel] - zhat_dot[..., sel]  # (B, N, k)
        nu_r = (nu * r).sum(-1)  # (B, N)
        curv = (r - outside.to(r.dtype).unsqueeze(-1) * nu * nu_r.unsqueeze(-1)) / root.unsqueeze(-1)  # (dnu/dd) r
        slope = a1.gain if type(a1) is LinearClassK else 3.0 * a1.gain * h * h  # alpha1'(h)
        slope_ = slope.unsqueeze(-1) if isinstance(slope, torch.Tensor) else slope
        psi = nu_r - margin_dot + a1(h)
        # E (k, n) places position entries into the state: v @ E puts v at position_indices
        t = torch.matmul(curv + slope_ * nu, E)  # (B, N, n)
        px = t + torch.matmul(nu, torch.matmul(E, f_jacobian))  # + (df/dx)^T [nu at positions]
        pz = -t
        pzd = -torch.matmul(nu, E)
        pm = -slope if isinstance(slope, torch.Tensor) else torch.full_like(h, -slope)
        return px, pz, pzd, pm, torch.full_like(h, -1.0), psi, h

    def _selection(self, like: torch.Tensor) -> tuple[slice | list[int], torch.Tensor]:
        """Position indexer (a slice when contiguous) and the ``(k, n)`` placement matrix, cached."""
        key = (like.shape[-1], like.dtype, like.device)
        cache = self.__dict__.setdefault("_selection_cache", {})
        if key not in cache:
            idx = list(self.position_indices)
            sel: slice | list[int] = slice(idx[0], idx[0] + len(idx)) if idx == list(
                range(idx[0], idx[0] + len(idx))) else idx
            E = torch.zeros(len(idx), key[0], dtype=like.dtype, device=like.device)
            E[range(len(idx)), idx] = 1.0
            cache[key] = (sel, E)
        return cache[key]

    def default_zhat_ddot(self, zhat_dot: torch.Tensor) -> torch.Tensor:
        """``(B, N, n)``: ``zhat_dot``'s velocity entries placed at the position entries, zero elsewhere."""
        n = zhat_dot.shape[-1]
        if max(self.position_indices + self.velocity_indices) >= n:
            raise ConfigError(
                f"position_indices {self.position_indices} / velocity_indices {self.velocity_indices} "
                f"do not fit a state of dimension {n}"
            )
        out = torch.zeros_like(zhat_dot)  # (B, N, n)
        out[..., _indexer(self.position_indices)] = zhat_dot[..., _indexer(self.velocity_indices)]
        return out

    def __repr__(self) -> str:
        return f"PositionHOCBF(r_min={self.r_min}, alpha1={self.alpha1!r})"


def _indexer(indices: tuple[int, ...]) -> slice | list[int]:
    """``indices`` as a slice when they are contiguous and increasing (a view, no gather), else a list."""
    first = indices[0]
    if list(indices) == list(range(first, first + len(indices))):
        return slice(first, first + len(indices))
    return list(indices)


BARRIER_CONTEXT = ("r_min", "alpha1", "position_indices", "velocity_indices", "norm_eps")
"""What :func:`make_barrier` offers every barrier; a barrier's constructor takes the ones it declares."""


def make_barrier(name: str, *, options: dict | None = None, **context: object) -> Barrier:
    """The barrier registered as ``name`` (``aicbf``, ``cbf``, ``none``, ``position_hocbf``, ...), built with the
    settings of ``context`` (keys of :data:`BARRIER_CONTEXT`; the controller passes ``r_min``, ``alpha1``,
    ``position_indices`` and ``velocity_indices``) its constructor declares and the barrier's own ``options``
    (``controller.barrier_options``; :func:`~aicbf_torch.registry.select_options`)."""
    unknown = sorted(set(context) - set(BARRIER_CONTEXT))
    if unknown:
        raise ConfigError(f"make_barrier got {unknown}, which no barrier is offered; the shared settings are "
                          f"{', '.join(BARRIER_CONTEXT)}, a barrier's own go in options={{...}}")
    cls = BARRIERS.get(name)
    for key in ("position_indices", "velocity_indices"):
        if key in context:
            context[key] = tuple(context[key])
    labels = {key: f"controller.{key}" for key in BARRIER_CONTEXT}
    return cls(**select_options("barrier", name, cls, 0, context, {}, extra=options, strict=False, labels=labels))


POSITION_BARRIERS = ("position_hocbf",)
"""The shipped barriers whose value is a distance less the safety radius [m] (``cbf`` and the paper's ``aicbf``
take the norm over the whole state, which mixes positions and velocities)."""


def barrier_unit(name: str | None) -> str:
    """The unit of the value of the shipped barrier ``name``: ``"m"`` for the position barriers, ``""`` where the
    value mixes units (or the barrier is not a shipped one)."""
    return "m" if name in POSITION_BARRIERS else ""
