"""Nominal controllers ``u_nom(x)`` that the QP stays close to."""

from __future__ import annotations

import math

import torch

from ..exceptions import ConfigError, ShapeError
from ..registry import Registry


class NominalController(torch.nn.Module):
    """Base class: a feedback law ``u_nom = law(x, destination)`` on batched states.

    ``destination`` is a buffer ``(n,)`` (shared) or ``(B, n)`` (one per scenario);
    :meth:`forward` applies :meth:`law` at it. The Lyapunov CLF linearises ``law`` at the
    destination by autograd, so ``law`` must be written with torch ops.
    """

    destination: torch.Tensor
    input_dim: int

    def law(self, x: torch.Tensor, destination: torch.Tensor) -> torch.Tensor:  # (B, n), (B|1, n) -> (B, m)
        raise NotImplementedError

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Nominal inputs ``(B, m)`` for states ``x`` ``(B, n)``."""
        d = self.destination.to(dtype=x.dtype, device=x.device)
        if x.ndim != 2 or x.shape[-1] != d.shape[-1]:
            raise ShapeError(f"x has shape {tuple(x.shape)}, expected (B, {d.shape[-1]})")
        if d.ndim == 2 and d.shape[0] not in (1, x.shape[0]):
            raise ShapeError(
                f"destination has {d.shape[0]} rows but x has batch {x.shape[0]}; "
                f"use one destination (n,) or one per scenario (B, n)"
            )
        return self.law(x, d if d.ndim == 2 else d.unsqueeze(0))


NOMINALS: Registry[type[NominalController]] = Registry("nominal controller")


@NOMINALS.register("pd")
class PDNominal(NominalController):
    """PD law to the destination: ``u_nom = -kp (p - p_d) - kv (v - v_d)``.

    For the planar UAV (``p' = v``, ``v' = -drag v + u``) the closed loop is
    ``p'' = -kp (p - p_d) - (kv + drag) v + kv v_d``, stable for ``kp, kv > 0``.

    Args:
        destination: ``x_d`` ``(n,)`` or ``(B, n)``; ``p_d = x_d[position_indices]``,
            ``v_d = x_d[velocity_indices]``.
        kp: position gain ``> 0``.
        kv: velocity gain ``> 0``.
        position_indices: state entries of the positions, one input per (position, velocity) pair.
        velocity_indices: state entries of the velocities, one per position.
    """

    def __init__(
        self,
        destination: torch.Tensor,
        kp: float = 1.0,
        kv: float = 1.5,
        position_indices: tuple[int, ...] = (0, 1),
        velocity_indices: tuple[int, ...] = (2, 3),
    ) -> None:
        super().__init__()
        for name, k in (("kp", kp), ("kv", kv)):
            if not (isinstance(k, (int, float)) and math.isfinite(k) and k > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {k!r}")
        destination = torch.as_tensor(destination)
        if destination.ndim not in (1, 2):
            raise ShapeError(f"destination has shape {tuple(destination.shape)}, expected (n,) or (B, n)")
        if len(position_indices) != len(velocity_indices) or not position_indices:
            raise ConfigError(
                f"position_indices {position_indices} and velocity_indices {velocity_indices} "
                f"must be non-empty and of equal length"
            )
        n = destination.shape[-1]
        if max(*position_indices, *velocity_indices) >= n:
            raise ConfigError(f"indices {position_indices}/{velocity_indices} do not fit a state of dimension {n}")
        if not bool(torch.isfinite(destination).all()):
            raise ConfigError("destination holds NaN or Inf values")
        self.register_buffer("destination", destination.clone())
        self.kp, self.kv = float(kp), float(kv)
        self.position_indices = tuple(position_indices)
        self.velocity_indices = tuple(velocity_indices)
        self.input_dim = len(position_indices)

    def law(self, x: torch.Tensor, destination: torch.Tensor) -> torch.Tensor:
        pi, vi = list(self.position_indices), list(self.velocity_indices)
        e_p = x[..., pi] - destination[..., pi]  # (B, m)
        e_v = x[..., vi] - destination[..., vi]  # (B, m)
        return -self.kp * e_p - self.kv * e_v
