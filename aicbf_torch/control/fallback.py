"""Inputs applied when even the relaxed QP fails: ``brake``, ``nominal``, ``last_safe``.

Each is clipped to the input box. ``brake`` decelerates, ``u = -k_brake v`` (``v`` the state's
velocity entries; with the planar UAV's drag this drives ``v`` to zero). ``nominal`` applies
``u_nom``. ``last_safe`` repeats the scenario's last input whose QP was ``optimal`` and brakes
where there is none yet.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from ..exceptions import ConfigError
from ..registry import Registry

FallbackFn = Callable[["FallbackPolicy", torch.Tensor, torch.Tensor], torch.Tensor]
FALLBACKS: Registry[FallbackFn] = Registry("fallback")


@FALLBACKS.register("brake")
def _brake(policy: FallbackPolicy, x: torch.Tensor, u_nom: torch.Tensor) -> torch.Tensor:
    return -policy.brake_gain * x[:, list(policy.velocity_indices)]  # (B, m)


@FALLBACKS.register("nominal")
def _nominal(policy: FallbackPolicy, x: torch.Tensor, u_nom: torch.Tensor) -> torch.Tensor:
    return u_nom


@FALLBACKS.register("last_safe")
def _last_safe(policy: FallbackPolicy, x: torch.Tensor, u_nom: torch.Tensor) -> torch.Tensor:
    brake = _brake(policy, x, u_nom)  # (B, m)
    last, have = policy.last_safe, policy.has_last_safe
    if last is None or have is None or last.shape != brake.shape:
        return brake
    last = last.to(dtype=brake.dtype, device=brake.device)
    return torch.where(have.to(brake.device)[:, None], last, brake)


class FallbackPolicy:
    """A named fallback input, clipped to ``[u_min, u_max]``; also stores the last safe inputs.

    Args:
        kind: ``brake``, ``nominal`` or ``last_safe``.
        input_dim: m.
        brake_gain: ``k_brake > 0``.
        velocity_indices: state entries braked by ``brake`` (one per input).
        u_min: lower side of the box ``(m,)``, ``-inf`` where absent.
        u_max: upper side of the box ``(m,)``, ``+inf`` where absent.
    """

    def __init__(
        self,
        kind: str,
        input_dim: int,
        *,
        brake_gain: float = 1.0,
        velocity_indices: tuple[int, ...] = (2, 3),
        u_min: np.ndarray | None = None,
        u_max: np.ndarray | None = None,
    ) -> None:
        self.kind = kind
        self.fn = FALLBACKS.get(kind)
        if kind in ("brake", "last_safe") and len(velocity_indices) != input_dim:
            raise ConfigError(
                f"fallback {kind!r} brakes velocity_indices {tuple(velocity_indices)} with {input_dim} "
                f"inputs; give one velocity index per input or use fallback='nominal'"
            )
        self.brake_gain = float(brake_gain)
        self.velocity_indices = tuple(velocity_indices)
        self.u_min = np.full(input_dim, -np.inf) if u_min is None else np.asarray(u_min, dtype=np.float64)
        self.u_max = np.full(input_dim, np.inf) if u_max is None else np.asarray(u_max, dtype=np.float64)
        self.last_safe: torch.Tensor | None = None  # (B, m)
        self.has_last_safe: torch.Tensor | None = None  # (B,) bool

    def __call__(self, x: torch.Tensor, u_nom: torch.Tensor) -> torch.Tensor:
        """Fallback inputs ``(B, m)`` for states ``x`` ``(B, n)`` and nominal inputs ``(B, m)``."""
        return self._clip(self.fn(self, x, u_nom))

    def _clip(self, u: torch.Tensor) -> torch.Tensor:
        """``u`` clipped to the input box."""
        if not (np.isfinite(self.u_min).any() or np.isfinite(self.u_max).any()):
            return u
        lo = torch.as_tensor(self.u_min, dtype=u.dtype, device=u.device)
        hi = torch.as_tensor(self.u_max, dtype=u.dtype, device=u.device)
        return torch.clamp(u, min=lo, max=hi)

    def brake(self, x: torch.Tensor) -> torch.Tensor:
        """The braking input ``-k_brake v`` ``(B, m)``, clipped to the box, whatever ``kind`` is."""
        return self._clip(_brake(self, x, x))

    def remember(self, u: torch.Tensor, safe: torch.Tensor) -> None:
        """Store ``u`` ``(B, m)`` where ``safe`` ``(B,)`` is true (the scenario's QP was optimal)."""
        u = u.detach()
        if self.last_safe is None or self.last_safe.shape != u.shape:
            self.last_safe = torch.zeros_like(u)
            self.has_last_safe = torch.zeros(u.shape[0], dtype=torch.bool, device=u.device)
        self.last_safe = torch.where(safe[:, None], u, self.last_safe.to(u))
        self.has_last_safe = self.has_last_safe | safe

    def reset(self) -> None:
        self.last_safe = None
        self.has_last_safe = None
