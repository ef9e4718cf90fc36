"""Run metrics accumulated over every control step and the per-scenario summary."""

from __future__ import annotations

import math

import numpy as np
import torch

from ..control.qp import QPStatus


class RunningMetrics:
    """Running minima, counts and sums over all steps (independent of the record's decimation)."""

    def __init__(self, batch: int, n_agents: int, like: torch.Tensor, safety_radius: float = 0.0) -> None:
        opts = dict(dtype=like.dtype, device=like.device)
        self._minima = torch.full((3, batch, n_agents), math.inf, **opts)  # distance, h_true, h_est
        self.min_distance, self.min_h_true, self.min_h_est = self._minima.unbind(0)
        self.margin_valid = torch.zeros(batch, n_agents, **opts)
        self.safety_radius = float(safety_radius)
        self.first_collision = torch.full((batch, n_agents), math.inf, **opts)  # first time below the radius
        self.max_delta = torch.full((batch,), -math.inf, **opts)
        self.est_barrier_negative = torch.zeros(batch, dtype=torch.long, device=like.device)
        self.sq_error = torch.zeros(batch, n_agents, **opts)
        self.sq_error_pos = torch.zeros(batch, n_agents, **opts)
        self._counts = np.zeros((batch, len(QPStatus)), dtype=np.int64)
        self._rows = np.arange(batch)
        self._device = like.device
        self.steps = 0

    @property
    def status_counts(self) -> torch.Tensor:
        """``(B, len(QPStatus))`` int64: how often each scenario's QP ended with each status."""
        return torch.as_tensor(self._counts.copy(), device=self._device)

    def update(
        self,
        *,
        z: torch.Tensor,
        zhat: torch.Tensor,
        margin: torch.Tensor,
        h_true: torch.Tensor,
        h_est: torch.Tensor,
        distance: torch.Tensor,
        status: torch.Tensor | np.ndarray,
        pos: list[int] | slice,
        delta: torch.Tensor,
        t: float,
    ) -> None:
        """Fold one step in: ``z``, ``zhat (B, N, n)``; ``margin``, ``h_true``, ``h_est``, ``distance (B, N)``;
        ``status (B,)`` :class:`QPStatus` codes; ``pos`` the position entries of the state; ``delta (B,)``;
        ``t`` the step's time."""
        sq = (z - zhat).square()  # (B, N, n)
        sq_sum = sq.sum(-1)  # (B, N)
        torch.minimum(self._minima, torch.stack([distance, h_true, h_est]), out=self._minima)
        self.margin_valid += margin >= sq_sum.sqrt()
        self.sq_error += sq_sum
        self.sq_error_pos += sq[..., pos].sum(-1)
        codes = status if isinstance(status, np.ndarray) else status.cpu().numpy()
        self._counts[self._rows, codes] += 1
        newly = (distance < self.safety_radius) & torch.isinf(self.first_collision)
        self.first_collision.masked_fill_(newly, t)
        torch.maximum(self.max_delta, delta.to(self.max_delta.dtype), out=self.max_delta)
        self.est_barrier_negative += (h_est < -1e-6).any(-1)
        self.steps += 1

    def summaries(self, cfg, record, wall_time_s: float) -> list[dict]:
        """One JSON-able summary per scenario (see docs/reproduction.md for the keys)."""
        pos = list(record.position_indices)
        names = record.meta.get("agent_names") or [f"UAV-{i + 1}" for i in range(cfg.n_agents)]
        out = []
        for b in range(cfg.batch):
            x_final = record.x[-1, b]
            goal_error = float((x_final[pos] - record.x_goal[b, pos]).norm())
            min_dist = self.min_distance[b].tolist()
            counts = self.status_counts[b].tolist()
            out.append(
                dict(
                    scenario=cfg.name,
                    mode=cfg.mode,
                    barrier=record.meta.get("barrier"),
                    seed=cfg.seed,
                    T=cfg.T,
                    dt=cfg.dt,
                    steps=cfg.steps,
                    batch_index=b,
                    goal_error=goal_error,
                    reached_goal=goal_error <= cfg.goal_tolerance,
                    safety_radius=cfg.safety_radius,
                    min_true_distance=min(min_dist),
                    min_true_distance_per_agent=min_dist,
                    collisions=[i for i, d in enumerate(min_dist) if d < cfg.safety_radius],
                    collided_with=[names[i] for i, d in enumerate(min_dist) if d < cfg.safety_radius],
                    first_collision_time={str(i): v for i, v in enumerate(self.first_collision[b].tolist())
                                          if math.isfinite(v)},
                    min_true_h=float(self.min_h_true[b].min()),
                    min_est_h=float(self.min_h_est[b].min()),
                    min_true_h_per_agent=self.min_h_true[b].tolist(),
                    min_est_h_per_agent=self.min_h_est[b].tolist(),
                    est_barrier_negative_steps=int(self.est_barrier_negative[b]),
                    est_error_rms=dict(
                        full_state=(self.sq_error[b] / self.steps).sqrt().tolist(),
                        position=(self.sq_error_pos[b] / self.steps).sqrt().tolist(),
                    ),
                    final_est_error=(record.z[-1, b] - record.zhat[-1, b]).norm(dim=-1).tolist(),
                    margin_validity=float(self.margin_valid[b].mean() / self.steps),
                    qp_failures=counts[int(QPStatus.FAILED_FALLBACK)],
                    cbf_relaxed_steps=counts[int(QPStatus.CBF_RELAXED)],
                    max_delta=float(self.max_delta[b]),
                    final_weight_norm=record.weight_norm[-1, b].tolist(),
                    wall_time_s=wall_time_s,
                )
            )
        return out
