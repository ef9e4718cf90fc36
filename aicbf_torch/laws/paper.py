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
        CT, MT, neg_C = self._matrices()
        rates = bank.rates(zhat, y)  # (B, N, n)
        self._rates = rates
        # e = (y' - C zhat') - M (y - C zhat); M (y - C zhat) is kept while y and zhat are unchanged
        key = (id(y), y._version, id(zhat), zhat._version, id(MT))
        last = self.__dict__.get("_innovation_cache")
        if last is not None and last[0] == key and last[1] is y and last[2] is zhat:
            innovation = last[3]
        else:
            innovation = (y - zhat @ CT) @ MT  # (B, N, p)
            self.__dict__["_innovation_cache"] = (key, y, zhat, innovation)
        e = (y_dot - rates @ CT) - innovation  # (B, N, p)
        return 0.5 * (e * e).sum(-1), e @ neg_C  # (B, N), (B, N, n)

    def _matrices(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``C^T``, ``M^T = (C A_c C^+)^T`` and ``-C``, recomputed when the bank's buffers change."""
        bank = self.bank
        bufs = (bank.C, bank.A_c, bank.C_pinv)
        key = tuple((id(t), t._version) for t in bufs)
        cache = getattr(self, "_matrix_cache", None)
        if cache is None or cache[0] != key:
            C, A_c, C_pinv = bufs
            cache = (key, bufs, C.T, (C @ A_c @ C_pinv).T, -C)
            self._matrix_cache = cache
        return cache[2], cache[3], cache[4]
