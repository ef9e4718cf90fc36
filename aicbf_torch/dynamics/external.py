"""True dynamics of the external agents (known to the simulator only, never to the observer)."""

from __future__ import annotations

import torch

from ..exceptions import ConfigError, ShapeError
from .base import AutonomousDynamics


class ExternalUAVs(AutonomousDynamics):
    """N planar UAVs flying to their own goals, state ``[px, py, vx, vy]`` per agent.

    ``p' = v``, ``v' = k_p (goal - p) - k_v v - c v |v| + omega J (p - goal) + a(t)``

    with ``J`` the 90° rotation (a swirl about the goal, autonomous) and an optional time-varying
    maneuver ``a(t) = amp [sin(freq t + phase), cos(freq t + phase)]`` (a harder case: no
    ``phi(z)`` can represent it). This is the project's [choice] for the paper's unspecified
    external dynamics (docs/paper-mapping.md).

    Args:
        goals: ``(N, 2)`` or ``(B, N, 2)`` goal positions.
        kp: goal gain; this and every gain below: a scalar, ``(N,)``, or ``(B, N)`` (one value per
            scenario and agent, a batch of distinct scenarios).
        kv: velocity damping.
        drag: quadratic drag coefficient.
        swirl: rate of the rotation about the goal.
        maneuver_amp: amplitude of the time-varying maneuver.
        maneuver_freq: its frequency.
        maneuver_phase: its phase.
    """

    state_dim = 4

    def __init__(
        self,
        goals: object,
        kp: object = 0.6,
        kv: object = 1.0,
        drag: object = 0.2,
        swirl: object = 0.0,
        maneuver_amp: object = 0.0,
        maneuver_freq: object = 1.0,
        maneuver_phase: object = 0.0,
    ) -> None:
        super().__init__()
        goals = torch.as_tensor(goals, dtype=torch.float64)
        if goals.ndim not in (2, 3) or goals.shape[-1] != 2:
            raise ShapeError(f"goals must have shape (N, 2) or (B, N, 2), got {tuple(goals.shape)}")
        self.n_agents = goals.shape[-2]
        self.register_buffer("goals", goals)
        for name, value in (
            ("kp", kp),
            ("kv", kv),
            ("drag", drag),
            ("swirl", swirl),
            ("maneuver_amp", maneuver_amp),
            ("maneuver_freq", maneuver_freq),
            ("maneuver_phase", maneuver_phase),
        ):
            t = torch.as_tensor(value, dtype=torch.float64)
            if t.ndim == 2:
                if t.shape[1] != self.n_agents:
                    raise ShapeError(f"{name} of shape {tuple(t.shape)} must be (B, N) with N = {self.n_agents}")
            else:
                t = t.reshape(-1)
                if t.numel() == 1:
                    t = t.expand(self.n_agents).clone()
                if t.shape != (self.n_agents,):
                    raise ShapeError(f"{name} must be a scalar or have N = {self.n_agents} entries, got {t.numel()}")
            if name in ("kv", "drag") and bool((t < 0).any()):
                raise ConfigError(f"{name} must be >= 0")
            self.register_buffer(name, t)
        self._build_coefficients()
        self.register_load_state_dict_post_hook(lambda module, keys: module._build_coefficients())

    @property
    def per_scenario(self) -> bool:
        """Whether any gain holds one value per scenario, ``(B, N)``."""
        return any(self._buffers[name].ndim == 2 for name in
                   ("kp", "kv", "drag", "swirl", "maneuver_amp", "maneuver_freq", "maneuver_phase"))

    @property
    def time_varying(self) -> bool:
        """Whether any agent has a maneuver ``a(t)`` (fixed at construction)."""
        return self._time_varying

    def _build_coefficients(self) -> None:
        """Buffers ``M (..., N, 2, 2)``, ``kv_col``, ``drag_col (..., N, 1)`` built once from the gains.

        ``d @ M[i] = -kp_i d + swirl_i J d`` (``J d = [-d_y, d_x]``), so the linear part of the
        acceleration is one batched product. Built at construction and after ``load_state_dict``; after
        changing a gain buffer in place, call this method again.
        """
        kp, swirl = self.kp, self.swirl
        shape = torch.broadcast_shapes(kp.shape, swirl.shape)
        kp_, swirl_ = kp.expand(shape), swirl.expand(shape)
        M = torch.stack([torch.stack([-kp_, swirl_], -1), torch.stack([-swirl_, -kp_], -1)], -2)
        self.register_buffer("M", M, persistent=False)
        self.register_buffer("kv_col", self.kv[..., None], persistent=False)
        self.register_buffer("drag_col", self.drag[..., None], persistent=False)
        self._time_varying = bool((self.maneuver_amp != 0).any())

    def forward(self, z: torch.Tensor, t: float | torch.Tensor = 0.0) -> torch.Tensor:
        if z.shape[-1] != 4 or z.shape[-2] != self.n_agents:
            raise ShapeError(f"z has shape {tuple(z.shape)}, expected (B, N, 4) with N = {self.n_agents}")
        M, kv, drag = self.M, self.kv_col, self.drag_col
        p, v = z[..., :2], z[..., 2:]
        d = p - self.goals  # (B, N, 2)
        speed = torch.linalg.vector_norm(v, dim=-1, keepdim=True)  # (B, N, 1)
        # -kp d + swirl J d - (kv + drag |v|) v
        acc = torch.addcmul(torch.matmul(d.unsqueeze(-2), M).squeeze(-2), v, torch.addcmul(kv, drag, speed), value=-1.0)
        if self._time_varying:
            angle = self.maneuver_freq * torch.as_tensor(t, dtype=z.dtype) + self.maneuver_phase  # (N,) or (B, N)
            acc = acc + self.maneuver_amp[..., None] * torch.stack([angle.sin(), angle.cos()], dim=-1)
        return torch.cat([v, acc], dim=-1)  # (B, N, 4)


class LinearExternal(AutonomousDynamics):
    """Linear external agents ``z' = A z`` (the exact-solution problem of the tests)."""

    def __init__(self, A: object) -> None:
        super().__init__()
        A = torch.as_tensor(A, dtype=torch.float64)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ShapeError(f"A must be square (n, n), got {tuple(A.shape)}")
        self.state_dim = A.shape[0]
        self.register_buffer("A", A)

    def forward(self, z: torch.Tensor, t: float | torch.Tensor = 0.0) -> torch.Tensor:
        return z @ self.A.T
