"""Fixed-step integrators over tuples of tensors."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from ..registry import Registry

State = tuple[torch.Tensor, ...]
VectorField = Callable[[float, State], Sequence[torch.Tensor]]


def rk4_step(fn: VectorField, t: float, state: State, dt: float) -> State:
    """One classical Runge-Kutta step of ``state' = fn(t, state)``."""
    k1 = fn(t, state)
    k2 = fn(t + dt / 2, tuple(s + (dt / 2) * k for s, k in zip(state, k1, strict=True)))
    k3 = fn(t + dt / 2, tuple(s + (dt / 2) * k for s, k in zip(state, k2, strict=True)))
    k4 = fn(t + dt, tuple(s + dt * k for s, k in zip(state, k3, strict=True)))
    return tuple(
        s + (dt / 6) * (a + 2 * b + 2 * c + d) for s, a, b, c, d in zip(state, k1, k2, k3, k4, strict=True)
    )


def euler_step(fn: VectorField, t: float, state: State, dt: float) -> State:
    """One explicit Euler step (for ablation of the integrator)."""
    return tuple(s + dt * k for s, k in zip(state, fn(t, state), strict=True))


INTEGRATORS: Registry[Callable[[VectorField, float, State, float], State]] = Registry("integrator")
INTEGRATORS.add("rk4", rk4_step)
INTEGRATORS.add("euler", euler_step)
