"""Run metrics accumulated over every control step and the per-scenario summary."""

from __future__ import annotations

import math

import numpy as np
import torch

from ..control.qp import QPStatus
from ..observers.bank import largest_eigenvalue

OWN_BARRIER_TOL = 1e-3
"""A step counts in ``own_barrier_negative_steps`` when the controller's own barrier is below ``-OWN_BARRIER_TOL``:
the stated discretisation error of the sampled-data step (rows are exact at the sample instant, the input
is held over ``dt = 0.01`` s)."""


class RunningMetrics:
    """Running minima, counts and sums over all steps (independent of the record's decimation)."""

    def __init__(self, batch: int, n_agents: int, like: torch.Tensor, safety_radius: float = 0.0) -> None:
        opts = dict(dtype=like.dtype, device=like.device)
        self._minima = torch.full((3, batch, n_agents), math.inf, **opts)  # distance, h_true, h_est
        self.min_distance, self.min_h_true, self.min_h_est = self._minima.unbind(0)
        self.margin_valid = torch.zeros(batch, n_agents, **opts)
        self.margin_valid_full = torch.zeros(batch, n_agents, **opts)
        self.psi_negative = torch.zeros(batch, dtype=torch.long, device=like.device)
        self.bound_steps = 0
        self.max_real_eig = torch.full((batch, n_agents), -math.inf, **opts)
        self.valid_p = torch.zeros(batch, n_agents, **opts)
        self.valid_v = torch.zeros(batch, n_agents, **opts)
        self.valid_a = torch.zeros(batch, n_agents, **opts)
        self.position_bounded = False
        self.sq_estimate = torch.zeros(3, batch, n_agents, **opts)  # position, velocity, acceleration errors^2
        self.model_a = torch.zeros(batch, n_agents, **opts)
        self.safety_radius = float(safety_radius)
        self.first_collision = torch.full((batch, n_agents), math.inf, **opts)  # first time below the radius
        self.max_delta = torch.full((batch,), -math.inf, **opts)
        self.own_barrier_negative = torch.zeros(batch, dtype=torch.long, device=like.device)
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
        error_entries: list[int] | slice | None = None,
        psi: torch.Tensor | None = None,
        own_barrier: bool = True,
    ) -> None:
        """Fold one step in: ``z``, ``zhat (B, N, n)``; ``margin``, ``h_true``, ``h_est``, ``distance (B, N)``;
        ``status (B,)`` :class:`QPStatus` codes; ``pos`` the position entries of the state; ``delta (B,)``;
        ``t`` the step's time; ``error_entries`` the state entries whose estimation error the barrier
        reads (``None``: all); ``psi (B, N)`` the second-order barrier of a relative-degree-2 row;
        ``own_barrier`` whether the controller has a barrier of its own (``h_est``) to count."""
        sq = (z - zhat).square()  # (B, N, n)
        sq_sum = sq.sum(-1)  # (B, N)
        sq_pos = sq[..., pos].sum(-1)  # (B, N)
        torch.minimum(self._minima, torch.stack([distance, h_true, h_est]), out=self._minima)
        needed = sq_sum if error_entries is None else sq[..., error_entries].sum(-1)
        self.margin_valid += margin >= needed.sqrt()
        self.margin_valid_full += margin >= sq_sum.sqrt()
        self.sq_error += sq_sum
        self.sq_error_pos += sq_pos
        if psi is not None and psi.numel():
            self.psi_negative += (psi < -OWN_BARRIER_TOL).any(-1)
        codes = status if isinstance(status, np.ndarray) else status.cpu().numpy()
        self._counts[self._rows, codes] += 1
        newly = (distance < self.safety_radius) & torch.isinf(self.first_collision)
        self.first_collision.masked_fill_(newly, t)
        torch.maximum(self.max_delta, delta.to(self.max_delta.dtype), out=self.max_delta)
        if own_barrier and h_est.numel():
            self.own_barrier_negative += (h_est < -OWN_BARRIER_TOL).any(-1)
        self.steps += 1

    def _bound_summary(self, b: int, uses_margin: bool) -> dict:
        """``bound_validity``: the fraction of steps where the error bound the controller's rows rely on held
        on the true states (the robust modes' velocity and acceleration bounds, the margin of a barrier that
        reads one; ``None`` where the rows rely on no bound), with the per-bound details."""
        if not self.bound_steps:
            return dict(bound_validity=float(self.margin_valid[b].mean() / self.steps) if uses_margin else None)
        v = _bound_fraction(self.valid_v[b], self.bound_steps)
        a = _bound_fraction(self.valid_a[b], self.bound_steps)
        out = dict(
            bound_validity=float(min(min(v), min(a))),
            bound_validity_velocity=v,
            bound_validity_acceleration=a,
            model_predictor_fraction=_bound_fraction(self.model_a[b], self.bound_steps),
        )
        if self.position_bounded:
            p = _bound_fraction(self.valid_p[b], self.bound_steps)
            out.update(bound_validity=float(min(min(p), min(v), min(a))), bound_validity_position=p)
        return out

    def update_stability(self, jacobian: torch.Tensor) -> None:
        """Fold in the observers' linearisation ``A_c + dN/dzhat`` ``(B, N, n, n)``: its largest real eigenvalue."""
        eig = largest_eigenvalue(jacobian.detach(), nonfinite=float("inf"))  # (B, N)
        torch.maximum(self.max_real_eig, eig.to(self.max_real_eig.dtype), out=self.max_real_eig)

    def update_bounds(self, valid_v: torch.Tensor, valid_a: torch.Tensor, model: torch.Tensor,
                      valid_p: torch.Tensor | None = None) -> None:
        """Fold one step of the robust modes' bounds in: whether each held on the true states ``(B, N)``
        (``valid_p``: the position bound's, where the positions are estimated) and whether the learned observer
        model was the acceleration predictor."""
        self.valid_v += valid_v
        self.valid_a += valid_a
        self.model_a += model
        if valid_p is not None:
            self.valid_p += valid_p
            self.position_bounded = True
        self.bound_steps += 1

    def update_estimates(self, errors: torch.Tensor) -> None:
        """Fold in the errors on the true states of the estimates the controller read, ``(3, B, N)``: position,
        velocity and acceleration (their root-mean-square over the run is ``estimate_rmse``)."""
        self.sq_estimate += errors.square()

    def update_inside(self, distance: torch.Tensor, t: float) -> None:
        """Fold in the true pair distances ``(B, N)`` inside an integration step that began at ``t`` (their least
        over the step): the distances and collisions are judged on the continuous trajectory."""
        torch.minimum(self.min_distance, distance, out=self.min_distance)
        newly = (distance < self.safety_radius) & torch.isinf(self.first_collision)
        self.first_collision.masked_fill_(newly, t)

    def summaries(self, cfg, record, wall_time_s: float, configs: list | None = None,
                  uses_margin: bool = True) -> list[dict]:
        """One JSON-able summary per scenario (see docs/reproduction.md for the keys); ``configs`` are
        the batch's per-scenario configs (default ``cfg`` for every entry); ``uses_margin`` whether the
        controller's rows read the estimation margin."""
        pos = list(record.position_indices)
        cfgs = configs or [cfg] * cfg.batch
        names = record.meta.get("agent_names") or [f"UAV-{i + 1}" for i in range(cfg.n_agents)]
        out = []
        for b in range(cfg.batch):
            x_final = record.x[-1, b]
            goal_error = float((x_final[pos] - record.x_goal[b, pos]).norm())
            min_dist = self.min_distance[b].tolist()
            counts = self.status_counts[b].tolist()
            out.append(
                dict(
                    scenario=cfgs[b].name,
                    mode=cfg.mode,
                    barrier=record.meta.get("barrier"),
                    seed=cfgs[b].seed,
                    T=cfg.T,
                    dt=cfg.dt,
                    steps=cfg.steps,
                    batch_index=b,
                    goal_error=goal_error,
                    reached_goal=goal_error <= cfg.goal_tolerance,
                    max_goal_distance=float((record.x[:, b, pos] - record.x_goal[b, pos]).norm(dim=-1).max()),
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
                    own_barrier_negative_steps=int(self.own_barrier_negative[b]),
                    own_barrier_tol=OWN_BARRIER_TOL,
                    psi_negative_steps=int(self.psi_negative[b]),
                    est_error_rms=dict(
                        full_state=(self.sq_error[b] / self.steps).sqrt().tolist(),
                        position=(self.sq_error_pos[b] / self.steps).sqrt().tolist(),
                    ),
                    final_est_error=(record.z[-1, b] - record.zhat[-1, b]).norm(dim=-1).tolist(),
                    margin_validity=float(self.margin_valid[b].mean() / self.steps),
                    margin_validity_full_state=float(self.margin_valid_full[b].mean() / self.steps),
                    **self._bound_summary(b, uses_margin),
                    observer_max_real_eig=self.max_real_eig[b].tolist(),
                    unstable_observers=[names[i] for i, e in enumerate(self.max_real_eig[b].tolist()) if e > 0],
                    **self._estimate_summary(b),
                    goal_blocked_by=[names[i] for i in blocked_goals(cfgs[b], pos)],
                    time_to_goal=time_to_goal(record, b, cfg.goal_tolerance),
                    collision_causes=collision_causes(record, b, self.first_collision[b].tolist(), names),
                    qp_failures=counts[int(QPStatus.FAILED_FALLBACK)],
                    cbf_relaxed_steps=counts[int(QPStatus.CBF_RELAXED)],
                    max_delta=float(self.max_delta[b]),
                    final_weight_norm=record.weight_norm[-1, b].tolist(),
                    wall_time_s=wall_time_s,
                )
            )
        return out


    def _estimate_summary(self, b: int) -> dict:
        """``estimate_rmse`` (per agent) and ``velocity_rmse``, ``acceleration_rmse`` (over the agents) of the
        estimates the controller's rows read, on the true states."""
        rms = (self.sq_estimate[:, b] / max(self.steps, 1)).sqrt()  # (3, N)
        names = ("position", "velocity", "acceleration")
        total = (self.sq_estimate[:, b].mean(-1) / max(self.steps, 1)).sqrt()
        return dict(estimate_rmse={n: rms[i].tolist() for i, n in enumerate(names)},
                    velocity_rmse=float(total[1]), acceleration_rmse=float(total[2]))


def _bound_fraction(count: torch.Tensor, steps: int) -> list[float]:
    return (count / max(steps, 1)).tolist()


def blocked_goals(cfg, pos: list[int]) -> list[int]:
    """External agents whose goal lies within ``safety_radius + goal_tolerance`` of the local destination:
    an agent parked there keeps the local one from arriving, whatever the controller."""
    local_goal = np.asarray(cfg.x_goal, dtype=np.float64)[pos]
    reach = cfg.safety_radius + cfg.goal_tolerance
    return [i for i, g in enumerate(cfg.external.goals) if float(np.linalg.norm(np.asarray(g) - local_goal)) < reach]


def time_to_goal(record, b: int, tolerance: float) -> float | None:
    """The first recorded time from which scenario ``b``'s local agent stays within ``tolerance`` of its
    destination until the end (``None`` if it is not there at the end)."""
    pos = list(record.position_indices)
    err = (record.x[:, b, pos] - record.x_goal[b, pos]).norm(dim=-1)  # (K,)
    inside = (err <= tolerance).cpu().numpy()
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    k = 0 if outside.size == 0 else int(outside[-1]) + 1
    return round(float(record.t[k]), 9)


def collision_causes(record, b: int, first_collision: list[float], names: list[str]) -> list[dict]:
    """For each agent scenario ``b`` collided with: the estimate errors at the recorded sample nearest the
    first collision (position and velocity error of the estimate, the margin, the controller's barrier)."""
    pos = list(record.position_indices)
    vel = [i for i in range(record.z.shape[-1]) if i not in pos]
    out = []
    for i, t in enumerate(first_collision):
        if not math.isfinite(t):
            continue
        k = int(torch.argmin((record.t - t).abs()))
        err = record.z[k, b, i] - record.zhat[k, b, i]
        cause = dict(agent=names[i], index=i, t=float(t), position_error=float(err[pos].norm()),
                     velocity_error=float(err[vel].norm()) if vel else 0.0,
                     margin=float(record.margin[k, b, i]), own_barrier=float(record.h_est[k, b, i]))
        if record.bound_v is not None and math.isfinite(float(record.bound_v[k, b, i])):
            # the robust rows read measured positions and bounded velocity / acceleration estimates
            cause.update(position_error=0.0, velocity_error=float(record.error_v[k, b, i]),
                         velocity_bound=float(record.bound_v[k, b, i]),
                         acceleration_error=float(record.error_a[k, b, i]),
                         acceleration_bound=float(record.bound_a[k, b, i]))
        out.append(cause)
    return out


INSIDE = (0.25, 0.5, 0.75)
"""The fractions of an integration step at which the pair distances are judged besides its ends."""


def distances_inside(p0: torch.Tensor, p1: torch.Tensor, v0: torch.Tensor, v1: torch.Tensor, q0: torch.Tensor,
                     q1: torch.Tensor, w0: torch.Tensor, w1: torch.Tensor, dt: float) -> torch.Tensor:
    """``(B, N)``: the least true pair distance inside one step, on the cubic Hermite interpolants of the local
    positions ``p (B, k)`` with their rates ``v`` and the external positions ``q (B, N, k)`` with rates ``w``, at
    the start (``0``) and the end (``1``) of the step (its error is of the step's fourth order)."""
    d0 = p0[:, None] - q0  # (B, N, k)
    d1 = p1[:, None] - q1
    r0 = (v0[:, None] - w0) * dt
    r1 = (v1[:, None] - w1) * dt
    least = None
    for s in INSIDE:
        h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
        h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
        dist = torch.linalg.vector_norm(h00 * d0 + h10 * r0 + h01 * d1 + h11 * r1, dim=-1)
        least = dist if least is None else torch.minimum(least, dist)
    return least
