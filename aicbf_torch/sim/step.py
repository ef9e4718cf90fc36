"""The closed loop's integration half as one pure function of tensors, eager or compiled.

Between two samples the input ``u`` and the learned weights are held, and the local agent, the
external agents and the observers are integrated jointly (the observers see the continuous output
``C z(t)``). :class:`Plant` holds the three modules; its ``forward`` is that step, written once for
any local model, external dynamics and observer network.

The forward depends only on its inputs and the modules' tensors, so with ``ScenarioConfig.compile``
the closed loop runs it through :func:`aicbf_torch.compiling.compiled` (one compile per structure
and process), beside the observers' second derivative and the barrier rows.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import torch
from torch import nn

from ..observers.bank import ObserverBank
from .integrators import INTEGRATORS


class Plant(nn.Module):
    """Local agent, external agents and observers: ``forward`` is one held-input integration step.

    Args:
        local: the local model, ``local(x (B, n), u (B, m)) -> x' (B, n)``.
        external: the external dynamics, ``external(z (B, N, n), t) -> z' (B, N, n)``.
        bank: the observer bank (its :meth:`~ObserverBank.field`).
        integrator: a name in :data:`~aicbf_torch.sim.integrators.INTEGRATORS`.
        dt: the step.
    """

    def __init__(self, local: nn.Module, external: nn.Module, bank: ObserverBank, integrator: str, dt: float) -> None:
        super().__init__()
        self.local, self.external, self.bank = local, external, bank
        self.integrator = integrator
        self.step_fn = INTEGRATORS.get(integrator)
        self.takes_k1 = _accepts_k1(self.step_fn)
        self.dt = float(dt)

    def field(self, t: torch.Tensor, state: tuple[torch.Tensor, ...], u: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(x', z', zhat')`` with ``u (B, m)`` held."""
        x, z, zhat = state
        return self.local(x, u), self.external(z, t), self.bank.field(zhat, z @ self.bank.C.T)

    def forward(
        self,
        x: torch.Tensor,
        z: torch.Tensor,
        zhat: torch.Tensor,
        u: torch.Tensor,
        t: torch.Tensor,
        z_dot: torch.Tensor,
        zhat_dot: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(x, z, zhat)`` one step ``dt`` later from ``x (B, n)``, ``z``, ``zhat (B, N, n)``, ``u (B, m)``
        and the time ``t ()``; ``z_dot`` and ``zhat_dot`` are this sample's rates (the first stage)."""
        k1 = (self.local(x, u), z_dot, zhat_dot) if self.takes_k1 else None

        def fn(tt: torch.Tensor, state: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
            return self.field(tt, state, u)

        if self.takes_k1:
            return self.step_fn(fn, t, (x, z, zhat), self.dt, k1=k1)
        return self.step_fn(fn, t, (x, z, zhat), self.dt)

def _accepts_k1(step_fn: Callable) -> bool:
    try:
        return "k1" in inspect.signature(step_fn).parameters
    except (TypeError, ValueError):
        return False


__all__ = ["Plant"]
