"""Fixed-step integrators over tuples of tensors."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from ..registry import Registry

State = tuple[torch.Tensor, ...]
VectorField = Callable[[float, State], Sequence[torch.Tensor]]


def rk4_step(fn: VectorField, t: float, state: State, dt: float, k1: Sequence[torch.Tensor] | None = None) -> State:
    """One classical Runge-Kutta step of ``state' = fn(t, state)``; ``k1`` is ``fn(t, state)`` if known."""
    h = dt / 2
    k1 = fn(t, state) if k1 is None else k1
    k2 = fn(t + h, tuple(torch.add(s, k, alpha=h) for s, k in zip(state, k1, strict=True)))
    k3 = fn(t + h, tuple(torch.add(s, k, alpha=h) for s, k in zip(state, k2, strict=True)))
    k4 = fn(t + dt, tuple(torch.add(s, k, alpha=dt) for s, k in zip(state, k3, strict=True)))
    return tuple(
        torch.add(s, torch.add(torch.add(torch.add(a, b, alpha=2), c, alpha=2), d), alpha=dt / 6)
        for s, a, b, c, d in zip(state, k1, k2, k3, k4, strict=True)
    )


def euler_step(fn: VectorField, t: float, state: State, dt: float, k1: Sequence[torch.Tensor] | None = None) -> State:
    """One explicit Euler step (for ablation of the integrator); ``k1`` is ``fn(t, state)`` if known."""
    k1 = fn(t, state) if k1 is None else k1
    return tuple(torch.add(s, k, alpha=dt) for s, k in zip(state, k1, strict=True))


INTEGRATORS: Registry[Callable[[VectorField, float, State, float], State]] = Registry("integrator")
INTEGRATORS.add("rk4", rk4_step)
INTEGRATORS.add("euler", euler_step)
