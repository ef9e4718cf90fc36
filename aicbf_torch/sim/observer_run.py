"""Open-loop observer runs: external agents, their observers and the learning law, no controller."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..dynamics.base import AutonomousDynamics
from ..exceptions import ConfigError
from ..laws.base import ObserverLaw
from ..laws.derivatives import OutputDerivative
from ..observers.bank import ObserverBank
from .integrators import INTEGRATORS


@dataclass
class ObserverTrajectory:
    """Recorded samples: ``t (K,)``, ``z`` and ``zhat (K, B, N, n)``, ``weight_norm (K, B, N)``."""

    t: torch.Tensor
    z: torch.Tensor
    zhat: torch.Tensor
    weight_norm: torch.Tensor
    objective: torch.Tensor

    @property
    def error(self) -> torch.Tensor:
        """``|z - zhat|`` per sample, scenario and agent, ``(K, B, N)``."""
        return (self.z - self.zhat).norm(dim=-1)

    def rms_error(self, t_from: float = 0.0, rows: slice | list[int] | None = None) -> torch.Tensor:
        """RMS of the estimation error (over ``rows`` of the state) for ``t >= t_from``, ``(B, N)``."""
        sel = self.t >= t_from - 1e-12
        diff = (self.z - self.zhat)[sel]
        if rows is not None:
            diff = diff[..., rows]
        return diff.square().sum(-1).mean(0).sqrt()


def observer_step(
    bank: ObserverBank,
    law: ObserverLaw | None,
    derivative: OutputDerivative | None,
    y: torch.Tensor,
    y_dot_true: torch.Tensor | None = None,
):
    """One sample of Algorithm 1's observer part: check ``y``, estimate ``y'``, run the law.

    Returns the law's :class:`~aicbf_torch.laws.base.LawStepResult` (``None`` without a law)
    and the output-derivative estimate used (``None`` while unavailable).
    """
    bank.check_measurement(y)
    y_dot = derivative.update(y, y_dot_true) if derivative is not None else None
    if law is None:
        return None, y_dot
    if isinstance(law, ObserverLaw):  # y is checked above
        return law.checked_step(y, y_dot), y_dot
    return law.step(y=y, y_dot=y_dot), y_dot


@torch.no_grad()
def run_observers(
    external: AutonomousDynamics,
    bank: ObserverBank,
    z0: torch.Tensor,
    T: float,
    dt: float,
    law: ObserverLaw | None = None,
    derivative: OutputDerivative | None = None,
    integrator: str = "rk4",
    record_every: int = 1,
) -> ObserverTrajectory:
    """Simulate external agents ``z (B, N, n)`` and their observers for ``T`` seconds.

    Each control step of length ``dt`` samples ``y = C z``, runs the law (weights then held for the
    step) and integrates ``(z, zhat)`` jointly; inside the step the observer sees the continuous
    output ``C z(t)``.
    """
    if not dt > 0 or not T > 0:
        raise ConfigError(f"T and dt must be > 0, got T={T}, dt={dt}")
    step = INTEGRATORS.get(integrator)
    z = torch.as_tensor(z0, dtype=bank.zhat.dtype, device=bank.zhat.device).clone()
    C = bank.C
    steps = int(round(T / dt))
    ts, zs, zhats, norms, objs = [], [], [], [], []

    def field(t: float, state: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        zz, zh = state
        return external(zz, t), bank.rates(zh, zz @ C.T)

    t = 0.0
    for k in range(steps + 1):
        y = z @ C.T
        result, _ = observer_step(bank, law, derivative, y, external(z, t) @ C.T)
        if k % record_every == 0:
            ts.append(t)
            zs.append(z.clone())
            zhats.append(bank.zhat.clone())
            norms.append(bank.weight_norms())
            objs.append(result.objective_before if result is not None else torch.zeros_like(norms[-1]))
        if k == steps:
            break
        z, zhat = step(field, t, (z, bank.zhat), dt)
        bank.zhat.copy_(zhat)
        t = (k + 1) * dt
    return ObserverTrajectory(
        torch.tensor(ts, dtype=z.dtype, device=z.device),
        torch.stack(zs),
        torch.stack(zhats),
        torch.stack(norms),
        torch.stack(objs),
    )
