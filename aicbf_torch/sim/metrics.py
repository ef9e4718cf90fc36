"""Run metrics accumulated over every control step and the per-scenario summary."""

from __future__ import annotations

import math

import torch

from ..control.qp import QPStatus


class RunningMetrics:
    """Running minima, counts and sums over all steps (independent of the record's decimation)."""

    def __init__(self, batch: int, n_agents: int, like: torch.Tensor) -> None:
        opts = dict(dtype=like.dtype, device=like.device)
        inf = torch.full((batch, n_agents), math.inf, **opts)
        self.min_distance = inf.clone()
        self.min_h_true = inf.clone()
        self.min_h_est = inf.clone()
        self.margin_valid = torch.zeros(batch, n_agents, **opts)
        self.sq_error = torch.zeros(batch, n_agents, **opts)
        self.sq_error_pos = torch.zeros(batch, n_agents, **opts)
        self.status_counts = torch.zeros(batch, len(QPStatus), dtype=torch.long, device=like.device)
        self.steps = 0

    def update(
        self,
        *,
        z: torch.Tensor,
        zhat: torch.Tensor,
        margin: torch.Tensor,
        h_true: torch.Tensor,
        h_est: torch.Tensor,
        distance: torch.Tensor,
        status: torch.Tensor,
        pos: list[int],
    ) -> None:
        err = z - zhat  # (B, N, n)
        sq = err.square()
        err_norm = sq.sum(-1).sqrt()
        torch.minimum(self.min_distance, distance, out=self.min_distance)
        torch.minimum(self.min_h_true, h_true, out=self.min_h_true)
        torch.minimum(self.min_h_est, h_est, out=self.min_h_est)
        self.margin_valid += (margin >= err_norm).to(self.margin_valid.dtype)
        self.sq_error += sq.sum(-1)
        self.sq_error_pos += sq[..., pos].sum(-1)
        self.status_counts += torch.nn.functional.one_hot(status, len(QPStatus))
        self.steps += 1

    def summaries(self, cfg, record, wall_time_s: float) -> list[dict]:
        """One JSON-able summary per scenario (see docs/reproduction.md for the keys)."""
        pos = list(record.position_indices)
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
                    first_collision_time=_first_below(record, b, cfg.safety_radius),
                    min_true_h=float(self.min_h_true[b].min()),
                    min_est_h=float(self.min_h_est[b].min()),
                    min_true_h_per_agent=self.min_h_true[b].tolist(),
                    min_est_h_per_agent=self.min_h_est[b].tolist(),
                    est_error_rms=dict(
                        full_state=(self.sq_error[b] / self.steps).sqrt().tolist(),
                        position=(self.sq_error_pos[b] / self.steps).sqrt().tolist(),
                    ),
                    final_est_error=(record.z[-1, b] - record.zhat[-1, b]).norm(dim=-1).tolist(),
                    margin_validity=float(self.margin_valid[b].mean() / self.steps),
                    qp_failures=counts[int(QPStatus.FAILED_FALLBACK)],
                    cbf_relaxed_steps=counts[int(QPStatus.CBF_RELAXED)],
                    max_delta=float(record.delta[:, b].max()),
                    final_weight_norm=record.weight_norm[-1, b].tolist(),
                    wall_time_s=wall_time_s,
                )
            )
        return out


def _first_below(record, b: int, radius: float) -> dict[str, float]:
    """First recorded time each agent came closer than ``radius`` (agents that never did are absent)."""
    below = record.distance[:, b] < radius  # (K, N)
    out = {}
    for i in range(below.shape[1]):
        idx = below[:, i].nonzero()
        if len(idx):
            out[str(i)] = float(record.t[idx[0, 0]])
    return out
