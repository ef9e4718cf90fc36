"""Shape and finiteness checks shared by the barrier and control modules."""

from __future__ import annotations

import torch

from ..exceptions import MeasurementError, ShapeError


def check_finite(name: str, t: torch.Tensor) -> None:
    """Raise :class:`MeasurementError` if ``t`` holds NaN or Inf."""
    if not bool(torch.isfinite(t).all()):
        n_nan = int(torch.isnan(t).sum())
        n_inf = int(torch.isinf(t).sum())
        raise MeasurementError(
            f"{name} holds {n_nan} NaN and {n_inf} Inf entries (shape {tuple(t.shape)}); "
            f"check the state, the observer and the measurement that produced it"
        )


def check_all_finite(named: list[tuple[str, torch.Tensor]]) -> None:
    """:func:`check_finite` of every ``(name, tensor)`` with one device sync when all are finite.

    The first non-finite tensor in ``named`` order raises, with :func:`check_finite`'s message.
    """
    if not named:
        return
    flat = torch.cat([t.detach().reshape(-1).to(named[0][1].dtype) for _, t in named])
    if bool(torch.isfinite(flat).all()):
        return
    for name, t in named:
        check_finite(name, t)


def check_shape(name: str, t: torch.Tensor, expected: tuple[int, ...], meaning: str) -> None:
    """Raise :class:`ShapeError` unless ``t.shape == expected``; ``meaning`` spells the layout."""
    if tuple(t.shape) != tuple(expected):
        raise ShapeError(f"{name} has shape {tuple(t.shape)}, expected {tuple(expected)} {meaning}")


def check_tensor(name: str, t: object) -> torch.Tensor:
    """Raise :class:`ShapeError` unless ``t`` is a floating-point tensor."""
    if not isinstance(t, torch.Tensor):
        raise ShapeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise ShapeError(f"{name} must be a floating-point tensor (float32 or float64), got {t.dtype}")
    return t
