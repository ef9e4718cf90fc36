"""The paper's law, eqs. (18)-(19), with Algorithm 1's inner loop."""

from __future__ import annotations

import torch

from .base import ObserverLaw


class PaperLaw(ObserverLaw):
    """``e = ytilde' - C A_c C^+ ytilde``, ``J = 1/2 |e|^2``, ``theta' = -alpha dJ/dtheta``.

    With ``ytilde' = y' - C zhat'`` and ``zhat'`` the observer's vector field (eq. 12), the
    gradient with respect to the network output is ``dJ/dN = -C^T e``, so for the linear-in-W
    network the update is exactly ``W' = alpha phi(zhat) e^T C`` (eq. 19).
    """

    def evaluate(self, y: torch.Tensor, y_dot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        bank = self.bank
        zhat = bank.zhat
        C = bank.C
        CT = C.T
        MT = (C @ bank.A_c @ bank.C_pinv).T  # (p, p)
        rates = bank.rates(zhat, y)  # (B, N, n)
        self._rates = rates
        e = (y_dot - rates @ CT) - (y - zhat @ CT) @ MT  # (B, N, p)
        return 0.5 * (e * e).sum(-1), e @ -C  # (B, N), (B, N, n)
