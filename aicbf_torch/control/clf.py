"""Control Lyapunov functions for the CLF row ``Lf_V + Lg_V u + c V <= delta`` of eq. (38).

Two are registered (``CLFS``), each built by ``factory(dynamics, nominal, Q=None)``:

- ``paper``: ``V = 1/2 e^T e``, ``e = x - x_d`` (the paper's CLF);
- ``lyapunov``: ``V = e^T P e`` with ``A_cl^T P + P A_cl = -Q`` (``Q = I`` by default), ``A_cl`` the
  Jacobian (by autograd) of the closed loop ``x -> f(x) + g(x) u_nom(x)`` at the destination.
  ``u_nom`` then meets the CLF row near the destination, so ``delta > 0`` flags that the barrier
  rows pushed ``u`` away from ``u_nom`` ([choice], docs/paper-mapping.md).

User CLFs subclass :class:`CLF` and write :meth:`CLF.value` for one state; the Lie derivatives
then come from autograd.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import torch
from torch.func import grad_and_value, jacrev, vmap

from ..dynamics.base import ControlAffine
from ..exceptions import ConfigError, NotHurwitzError, ShapeError
from ..registry import Registry
from .nominal import NominalController


@dataclass
class CLFTerms:
    """``V`` ``(B,)``, ``Lf_V`` ``(B,)``, ``Lg_V`` ``(B, m)``."""

    V: torch.Tensor
    Lf_V: torch.Tensor
    Lg_V: torch.Tensor


class CLF(torch.nn.Module):
    """Base class of a CLF; :meth:`value` maps one state ``(n,)`` (and scenario index) to ``()``."""

    def value(self, x: torch.Tensor, destination: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    destination: torch.Tensor

    def _destinations(self, x: torch.Tensor) -> torch.Tensor:
        d = self.destination.to(dtype=x.dtype, device=x.device)
        d = d.unsqueeze(0) if d.ndim == 1 else d
        if d.shape[0] not in (1, x.shape[0]) or d.shape[-1] != x.shape[-1]:
            raise ShapeError(f"CLF destination has shape {tuple(d.shape)}, incompatible with x {tuple(x.shape)}")
        return d.expand(x.shape[0], -1)  # (B, n)

    def forward(self, x: torch.Tensor, f: torch.Tensor, g: torch.Tensor) -> CLFTerms:
        """CLF terms for states ``x`` ``(B, n)``, ``f(x)`` ``(B, n)``, ``g(x)`` ``(B, n, m)``."""
        dV, V = vmap(grad_and_value(self.value))(x, self._destinations(x))  # (B, n), (B,)
        return CLFTerms(V, (dV * f).sum(-1), torch.matmul(dV.unsqueeze(-2), g).squeeze(-2))


class QuadraticCLF(CLF):
    """``V = e^T P e``, ``e = x - x_d``; closed-form Lie derivatives.

    Args:
        destination: ``x_d`` ``(n,)`` or ``(B, n)``.
        P: ``(n, n)`` or ``(B, n, n)`` symmetric positive definite (symmetrised on construction).

    Attributes:
        rate_bound: largest CLF rate ``c`` that the nominal closed loop meets (set by
            :func:`lyapunov_clf`, ``None`` otherwise).
    """

    def __init__(self, destination: torch.Tensor, P: torch.Tensor) -> None:
        super().__init__()
        destination = torch.as_tensor(destination)
        P = torch.as_tensor(P, dtype=destination.dtype if destination.is_floating_point() else None)
        n = destination.shape[-1]
        if P.shape[-2:] != (n, n) or P.ndim not in (2, 3):
            raise ShapeError(f"P has shape {tuple(P.shape)}, expected ({n}, {n}) or (B, {n}, {n})")
        P = 0.5 * (P + P.transpose(-1, -2))
        if not bool((torch.linalg.eigvalsh(P.double()) > 0).all()):
            raise ConfigError("CLF matrix P must be positive definite")
        self.register_buffer("destination", destination.clone())
        self.register_buffer("P", P.clone())
        self.rate_bound: float | None = None

    def value(self, x: torch.Tensor, destination: torch.Tensor) -> torch.Tensor:
        """``V`` ``()`` of one state ``(n,)``; for a per-scenario ``P`` use :meth:`forward`."""
        if self.P.ndim != 2:
            raise ConfigError("this CLF has one P per scenario; call it on the batch (forward) instead")
        e = x - destination
        return e @ self.P.to(dtype=x.dtype, device=x.device) @ e

    def forward(self, x: torch.Tensor, f: torch.Tensor, g: torch.Tensor) -> CLFTerms:
        e = x - self._destinations(x)  # (B, n)
        P = self.P.to(dtype=x.dtype, device=x.device)
        Pe = e @ P.T if P.ndim == 2 else torch.matmul(P, e.unsqueeze(-1)).squeeze(-1)  # (B, n)
        dV = 2.0 * Pe  # (B, n)
        return CLFTerms((e * Pe).sum(-1), (dV * f).sum(-1), torch.matmul(dV.unsqueeze(-2), g).squeeze(-2))


def closed_loop_matrix(dynamics: ControlAffine, nominal: NominalController) -> torch.Tensor:
    """``A_cl`` ``(D, n, n)``: Jacobian of ``x -> f(x) + g(x) u_nom(x)`` at each of the D destinations."""
    dest = nominal.destination
    dest = (dest.unsqueeze(0) if dest.ndim == 1 else dest).detach().to(torch.float64)  # (D, n)

    def closed_loop(xi: torch.Tensor, di: torch.Tensor) -> torch.Tensor:
        x1 = xi.unsqueeze(0)
        u = nominal.law(x1, di.unsqueeze(0))
        return (dynamics.f(x1) + torch.einsum("bnm,bm->bn", dynamics.g(x1), u)).squeeze(0)

    return torch.stack([jacrev(closed_loop)(d, d) for d in dest])  # (D, n, n)


def lyapunov_clf(
    dynamics: ControlAffine, nominal: NominalController, Q: torch.Tensor | np.ndarray | None = None
) -> QuadraticCLF:
    """``V = e^T P e`` with ``A_cl^T P + P A_cl = -Q`` (scipy ``solve_continuous_lyapunov``).

    The returned CLF's ``rate_bound`` is ``min_e e^T Q e / e^T P e``: for ``clf_rate <= rate_bound``
    the linearised closed loop under ``u_nom`` meets the CLF row with ``delta = 0``.

    Raises:
        NotHurwitzError: the closed loop under ``nominal`` is not stable at the destination.
    """
    a_cl = closed_loop_matrix(dynamics, nominal).numpy()  # (D, n, n)
    n = a_cl.shape[-1]
    q = np.eye(n) if Q is None else np.asarray(Q, dtype=np.float64)
    if q.shape != (n, n):
        raise ShapeError(f"Q has shape {q.shape}, expected ({n}, {n})")
    ps = []
    for a in a_cl:
        eig = np.linalg.eigvals(a)
        if not np.all(eig.real < 0):
            raise NotHurwitzError(
                f"closed loop under the nominal controller is not Hurwitz at the destination "
                f"(eigenvalues {np.round(eig, 4)}); raise the nominal gains or use clf='paper'"
            )
        ps.append(scipy.linalg.solve_continuous_lyapunov(a.T, -q))
    P = torch.as_tensor(np.stack(ps))  # (D, n, n)
    dest = nominal.destination.detach().to(torch.float64)
    clf = QuadraticCLF(dest, P[0] if nominal.destination.ndim == 1 else P)
    clf.rate_bound = float(min(scipy.linalg.eigh(q, 0.5 * (p + p.T), eigvals_only=True)[0] for p in ps))
    return clf


def paper_clf(
    dynamics: ControlAffine, nominal: NominalController, Q: torch.Tensor | np.ndarray | None = None
) -> QuadraticCLF:
    """The paper's ``V = 1/2 e^T e`` at the nominal controller's destination (``Q`` unused)."""
    n = nominal.destination.shape[-1]
    return QuadraticCLF(nominal.destination.detach().to(torch.float64), 0.5 * torch.eye(n, dtype=torch.float64))


CLFFactory = Callable[..., CLF]
CLFS: Registry[CLFFactory] = Registry("CLF")
CLFS.add("paper", paper_clf)
CLFS.add("lyapunov", lyapunov_clf)
