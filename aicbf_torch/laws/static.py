"""The static-gradient baseline of the paper's refs. [26, 27] (docs/paper-mapping.md)."""

from __future__ import annotations

import torch

from ..exceptions import ConfigError
from ..observers.bank import ObserverBank
from .base import ObserverLaw


class StaticGradientLaw(ObserverLaw):
    """``J = 1/2 |ytilde|^2`` with ``dzhat/dtheta ~ -A_c^{-1} dN/dtheta``.

    For the linear-in-W network: ``W' = -alpha phi(zhat) ytilde^T C A_c^{-1} - rho |ytilde| W``
    (the last term is the optional e-modification). Through ``A_c^{-1}`` it also adapts the
    unmeasured rows. ``J`` does not depend on the weights at fixed ``zhat``, so one update is made
    per step whatever ``max_iters``.
    """

    needs_output_derivative = False

    def __init__(self, bank: ObserverBank, alpha: float, dt: float, rho: float = 0.0, **kwargs: object) -> None:
        if not rho >= 0:
            raise ConfigError(f"rho (e-modification gain) must be >= 0, got {rho}")
        kwargs["max_iters"] = 1
        super().__init__(bank, alpha, dt, **kwargs)
        self.rho = float(rho)

    def evaluate(self, y: torch.Tensor, y_dot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        bank = self.bank
        ytilde = y - bank.zhat @ bank.C.T  # (B, N, p)
        direction = ytilde @ bank.C @ bank.A_c_inv  # (B, N, n): (ytilde^T C A_c^{-1})
        return 0.5 * ytilde.square().sum(-1), direction

    def extra_update(self, y: torch.Tensor, mask: torch.Tensor, params: list[torch.Tensor]) -> None:
        if self.rho == 0.0:
            return
        group = self.param_groups[0]
        ynorm = (y - self.bank.zhat @ self.bank.C.T).norm(dim=-1) * mask  # (B, N)
        for p in params:
            scale = ynorm.reshape(*ynorm.shape, *([1] * (p.ndim - 2)))
            p.sub_(group["alpha"] * group["dt"] * self.rho * scale * p)
