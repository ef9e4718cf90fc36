"""Models of the local agent (the one we control)."""

from __future__ import annotations

import torch

from ..exceptions import ConfigError, ShapeError
from ..registry import Registry
from .base import ControlAffine

LOCAL_MODELS: Registry[type[ControlAffine]] = Registry("local model")


@LOCAL_MODELS.register("planar_uav")
class PlanarUAV(ControlAffine):
    """Planar UAV ``p' = v``, ``v' = -drag v + u``; state ``[px, py, vx, vy]``, ``u in R^2``.

    This is the project's reading of the paper's local UAV ([choice], docs/paper-mapping.md).
    """

    state_dim = 4
    input_dim = 2

    def __init__(self, drag: float = 0.4) -> None:
        super().__init__()
        if drag < 0:
            raise ConfigError(f"drag must be >= 0, got {drag}")
        self.drag = float(drag)

    def f(self, x: torch.Tensor) -> torch.Tensor:
        v = x[..., 2:4]
        return torch.cat([v, -self.drag * v], dim=-1)

    def f_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """``df/dx = [[0, I], [0, -drag I]]`` ``(B, 4, 4)`` (a read-only expanded view)."""
        J = torch.zeros(4, 4, dtype=x.dtype, device=x.device)
        J[0, 2] = J[1, 3] = 1.0
        J[2, 2] = J[3, 3] = -self.drag
        return J.expand(*x.shape[:-1], 4, 4)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``[v, -drag v + u]`` ``(B, 4)`` (``f + g u`` in closed form)."""
        self.check_state(x)
        if u.shape != (*x.shape[:-1], self.input_dim):
            raise ShapeError(
                f"input u has shape {tuple(u.shape)}, expected {(*x.shape[:-1], self.input_dim)} "
                f"(batch, input_dim={self.input_dim})"
            )
        v = x[..., 2:4]
        return torch.cat([v, torch.add(u, v, alpha=-self.drag)], dim=-1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        g = torch.zeros(*x.shape[:-1], 4, 2, dtype=x.dtype, device=x.device)
        g[..., 2, 0] = 1.0
        g[..., 3, 1] = 1.0
        return g


@LOCAL_MODELS.register("double_integrator")
class DoubleIntegrator(PlanarUAV):
    """Planar double integrator ``p' = v``, ``v' = u``."""

    def __init__(self) -> None:
        super().__init__(drag=0.0)


@LOCAL_MODELS.register("paper_printed")
class PaperPrinted(ControlAffine):
    """The local model as printed in the paper's Sect. 5 (an OCR reading; docs/paper-mapping.md).

    ``x1' = -x1 + x2/2``, ``x2' = -0.4 x3``,
    ``x3' = x4 (cos(2 x1 + 1) - 1) - x1``, ``x4' = x4 ((cos(2 x1 + 1))^2 - 1) - x3``,
    ``g = [0, 0, cos(2 x1 + 1), cos(2 x3 + 1)]^T`` (single input).

    It has one input and ``f(x_d) != 0`` at the paper's destination, so it cannot hold the
    destination; it is shipped to document that, not as the scenarios' default.
    Its states are not positions and velocities; ``position_indices`` is ``(0, 1)`` by convention.
    """

    state_dim = 4
    input_dim = 1

    def f(self, x: torch.Tensor) -> torch.Tensor:
        x1, x2, x3, x4 = x.unbind(-1)
        c = torch.cos(2 * x1 + 1)
        return torch.stack(
            [-x1 + 0.5 * x2, -0.4 * x3, x4 * (c - 1) - x1, x4 * (c**2 - 1) - x3], dim=-1
        )

    def g(self, x: torch.Tensor) -> torch.Tensor:
        x1, x3 = x[..., 0], x[..., 2]
        zero = torch.zeros_like(x1)
        return torch.stack([zero, zero, torch.cos(2 * x1 + 1), torch.cos(2 * x3 + 1)], dim=-1)[..., None]
