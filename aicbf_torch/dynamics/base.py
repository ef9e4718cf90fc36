"""Control-affine dynamics ``x' = f(x) + g(x) u`` on batched tensors."""

from __future__ import annotations

import torch

from ..exceptions import ShapeError


class ControlAffine(torch.nn.Module):
    """Base class of a local agent's model ``x' = f(x) + g(x) u``.

    Subclasses implement :meth:`f` and :meth:`g` for a batch of states:
    ``x`` is ``(B, n)``, ``f(x)`` is ``(B, n)`` and ``g(x)`` is ``(B, n, m)``.
    ``position_indices`` names the state entries that are positions
    (used by position barriers, goal errors and figures).
    """

    state_dim: int
    input_dim: int
    position_indices: tuple[int, ...] = (0, 1)

    def f(self, x: torch.Tensor) -> torch.Tensor:  # (B, n) -> (B, n)
        raise NotImplementedError

    def g(self, x: torch.Tensor) -> torch.Tensor:  # (B, n) -> (B, n, m)
        raise NotImplementedError

    def f_jacobian(self, x: torch.Tensor) -> torch.Tensor | None:
        """``df/dx`` ``(B, n, n)`` in closed form, or ``None`` (the default: autograd is used)."""
        return None

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """State derivative ``(B, n)`` for states ``(B, n)`` and inputs ``(B, m)``."""
        self.check_state(x)
        if u.shape != (*x.shape[:-1], self.input_dim):
            raise ShapeError(
                f"input u has shape {tuple(u.shape)}, expected {(*x.shape[:-1], self.input_dim)} "
                f"(batch, input_dim={self.input_dim})"
            )
        return self.f(x) + torch.matmul(self.g(x), u.unsqueeze(-1)).squeeze(-1)

    def check_state(self, x: torch.Tensor) -> None:
        if x.ndim < 1 or x.shape[-1] != self.state_dim:
            raise ShapeError(
                f"state x has shape {tuple(x.shape)}; its last dimension must be "
                f"state_dim={self.state_dim} (shape (B, {self.state_dim}))"
            )


class AutonomousDynamics(torch.nn.Module):
    """True dynamics ``z' = f_u(z)`` of N external agents, batched as ``(B, N, n)``.

    The observer never sees these; only the simulator integrates them.
    """

    state_dim: int

    def forward(self, z: torch.Tensor, t: float | torch.Tensor = 0.0) -> torch.Tensor:  # (B, N, n)
        raise NotImplementedError
