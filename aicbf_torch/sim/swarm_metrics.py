"""Swarm metrics on the true states, folded in every step, and the swarm's record.

Per batch entry (scenario):

- **pair collisions**: the pairs of controlled agents ``(i, j)``, ``i < j`` (0-based), whose true
  position distance fell below ``safety_radius`` at some step (``collisions``, named ``UAV-i/UAV-j`` in
  ``collision_names``); pairs with an external agent ``(i, k)`` in ``external_collisions``.
- **min pair distance**: the smallest true distance between two controlled agents (``min_pair_distance``)
  and between any two agents, external ones included (``min_true_distance``).
- **success** (``reached_goal``): every controlled agent within ``goal_tolerance`` of its goal at ``T``.
- **time to goal** per agent: the first time it came within ``goal_tolerance`` (``None``: never);
  ``time_to_goal`` is the swarm's, the last agent's (``None`` unless every agent arrived).
- **deadlock**: an agent slower than ``swarm.rest_speed`` and farther than ``goal_tolerance`` from its
  goal for ``swarm.deadlock_time`` seconds in a row counts as deadlocked (``deadlocked_agents``).
- **min true h**: the least safety barrier on the true states over every agent's observed agents
  (``min_true_h``; a user barrier's where one is given).

Distances and collisions are judged on the continuous trajectories, as for a single agent: at every sample and
inside every integration step (:meth:`SwarmMetrics.update_inside`, the cubic Hermite interpolants of
:func:`~aicbf_torch.sim.metrics.distances_inside`); ``collision_steps`` counts the samples with a pair in contact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING

import torch

from ..barriers.base import Barrier
from ..control.qp import QPResult, QPStatus
from .metrics import OWN_BARRIER_TOL, distances_inside

if TYPE_CHECKING:
    from ..scenarios.swarm import SwarmConfig


@dataclass
class SwarmRecord:
    """Recorded samples of a swarm run (``K`` samples after decimation; ``B`` scenarios, ``M`` controlled
    agents, ``N`` observed agents each, ``E`` external agents).

    Attributes:
        t: ``(K,)`` sample times [s].
        x: ``(K, B, M, n)`` true states of the controlled agents.
        e: ``(K, B, E, n)`` true states of the external agents.
        u: ``(K, B, M, m)`` applied inputs.
        min_pair_distance: ``(K, B)`` the smallest true distance between two controlled agents.
        est_error: ``(K, B)`` mean position error of the estimates over agents and neighbours.
        zhat: ``(K, B, M, N, n)`` every agent's estimates of its observed agents (only when recorded).
        x_goal: ``(B, M, k)`` the goal positions; position_indices: the position entries.
        meta: JSON-able facts of the run.
    """

    t: torch.Tensor
    x: torch.Tensor
    e: torch.Tensor
    u: torch.Tensor
    min_pair_distance: torch.Tensor
    est_error: torch.Tensor
    x_goal: torch.Tensor
    zhat: torch.Tensor | None = None
    position_indices: tuple[int, ...] = (0, 1)
    meta: dict = field(default_factory=dict)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), torch.Tensor)}


class SwarmMetrics:
    """Running swarm metrics of ``B`` scenarios (see the module docstring) and the record's samples."""

    def __init__(self, cfg: SwarmConfig, *, x_goal: torch.Tensor, like: torch.Tensor, batch: int,
                 record_estimates: bool = False) -> None:
        self.cfg = cfg
        self.B, self.M, self.K = batch, cfg.n_controlled, cfg.n_agents
        B, M, K = self.B, self.M, self.K
        self.pos = list(cfg.controller.position_indices)
        self.vel = list(cfg.controller.velocity_indices)
        self.goal = x_goal.reshape(B, M, -1)[..., self.pos]  # (B, M, k)
        self.r, self.tol, self.dt = cfg.safety_radius, cfg.goal_tolerance, cfg.dt
        self.rest_speed, self.rest_time = cfg.swarm.rest_speed, cfg.swarm.deadlock_time
        inf = torch.full((B,), math.inf, dtype=like.dtype, device=like.device)
        self.min_pair, self.min_any, self.min_h_true = inf.clone(), inf.clone(), inf.clone()
        self.pairs = torch.zeros(B, M, M, dtype=torch.bool, device=like.device)
        self.ext_pairs = torch.zeros(B, M, K, dtype=torch.bool, device=like.device)
        self.first_collision = torch.full((B,), math.nan, dtype=like.dtype)
        self.collision_steps = torch.zeros(B, dtype=torch.long)
        self.arrival = torch.full((B, M), math.nan, dtype=like.dtype, device=like.device)
        self.rest = torch.zeros(B, M, dtype=like.dtype, device=like.device)
        self.deadlocked = torch.zeros(B, M, dtype=torch.bool, device=like.device)
        self.relaxed = torch.zeros(B, dtype=torch.long)
        self.failed = torch.zeros(B, dtype=torch.long)
        self.nonfinite = torch.zeros(B, dtype=torch.long)
        self.own_negative = torch.zeros(B, dtype=torch.long)
        self.max_delta = torch.zeros(B, dtype=like.dtype)
        self.err_sum = torch.zeros(B, dtype=like.dtype, device=like.device)
        self.steps = 0
        self.goal_error = torch.zeros(B, M, dtype=like.dtype, device=like.device)
        self.record_estimates = record_estimates
        self.samples: dict[str, list[torch.Tensor]] = {k: [] for k in ("x", "e", "u", "min_pair", "err", "zhat")}
        self.sample_t: list[float] = []
        self.upper = torch.triu(torch.ones(M, M, dtype=torch.bool, device=like.device), diagonal=1)

    def _goal_distance(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(x.reshape(self.B, self.M, -1)[..., self.pos] - self.goal, dim=-1)  # (B, M)

    def stuck_mask(self, x: torch.Tensor) -> torch.Tensor:
        """``(B M,)`` bool: the agent is at rest (speed below ``swarm.rest_speed``) away from its goal."""
        speed = torch.linalg.vector_norm(x[..., self.vel], dim=-1).reshape(self.B, self.M)
        return ((speed < self.rest_speed) & (self._goal_distance(x) > self.tol)).reshape(-1)

    def update(self, *, k: int, t: float, x: torch.Tensor, e: torch.Tensor, z: torch.Tensor, zhat: torch.Tensor,
               result: QPResult, own_barrier: Barrier, h_true: torch.Tensor | None = None) -> None:
        """Fold in one step: ``x (B M, n)``, ``e (B, K, n)``, ``z``, ``zhat (B M, N, n)``, the QPs' result and the
        safety barrier on the true states ``h_true (B M, N)`` (no margin)."""
        B, M = self.B, self.M
        if h_true is not None and h_true.numel():
            self.min_h_true = torch.minimum(self.min_h_true, h_true.reshape(B, -1).amin(-1).to(self.min_h_true))
        X = x.reshape(B, M, -1)
        p = X[..., self.pos]  # (B, M, k)
        d = torch.cdist(p, p)  # (B, M, M)
        d = torch.where(self.upper, d, torch.full_like(d, math.inf))
        step_min = d.flatten(1).amin(-1) if M > 1 else torch.full((B,), math.inf, dtype=x.dtype, device=x.device)
        self.min_pair = torch.minimum(self.min_pair, step_min)
        hit = d < self.r
        self.pairs |= hit
        any_hit = hit.flatten(1).any(-1)
        step_any = step_min
        if self.K:
            de = torch.cdist(p, e[..., self.pos])  # (B, M, K)
            self.ext_pairs |= de < self.r
            any_hit = any_hit | (de < self.r).flatten(1).any(-1)
            step_any = torch.minimum(step_any, de.flatten(1).amin(-1))
        self.min_any = torch.minimum(self.min_any, step_any)
        any_hit = any_hit.cpu()
        self.collision_steps += any_hit.long()
        self.first_collision = torch.where(any_hit & self.first_collision.isnan(), torch.tensor(t, dtype=x.dtype),
                                           self.first_collision)
        g = self._goal_distance(x)
        self.goal_error = g
        self.arrival = torch.where((g <= self.tol) & self.arrival.isnan(), torch.full_like(g, t), self.arrival)
        speed = torch.linalg.vector_norm(X[..., self.vel], dim=-1)
        at_rest = (speed < self.rest_speed) & (g > self.tol)
        self.rest = torch.where(at_rest, self.rest + self.dt, torch.zeros_like(self.rest))
        self.deadlocked |= self.rest >= self.rest_time - 1e-9
        status = result.status_code.reshape(B, M)
        self.relaxed += (status == int(QPStatus.CBF_RELAXED)).sum(-1)
        self.failed += (status == int(QPStatus.FAILED_FALLBACK)).sum(-1)
        if result.nonfinite is not None:
            self.nonfinite += result.nonfinite.reshape(B, M).sum(-1)
        if own_barrier.produces_rows and result.h is not None and result.h.numel():
            neg = (result.h.reshape(B, -1) < -OWN_BARRIER_TOL).any(-1).cpu()
            self.own_negative += neg.long()
        self.max_delta = torch.maximum(self.max_delta, result.delta.detach().reshape(B, M).amax(-1).cpu().to(
            self.max_delta.dtype))
        err = torch.linalg.vector_norm(z[..., self.pos] - zhat[..., self.pos], dim=-1)  # (B M, N)
        step_err = err.reshape(B, -1).mean(-1) if err.numel() else torch.zeros(B, dtype=x.dtype, device=x.device)
        self.err_sum += step_err
        self.steps += 1
        if k % self.cfg.record_every == 0 or k == self.cfg.steps:
            self.sample_t.append(t)
            self.samples["x"].append(X.clone())
            self.samples["e"].append(e.clone())
            self.samples["u"].append(result.u.reshape(B, M, -1).clone())
            self.samples["min_pair"].append(step_min.clone())
            self.samples["err"].append(step_err.clone())
            if self.record_estimates:
                self.samples["zhat"].append(zhat.reshape(B, M, *zhat.shape[1:]).clone())

    def update_inside(self, x0: torch.Tensor, x1: torch.Tensor, x0_dot: torch.Tensor, x1_dot: torch.Tensor,
                      e0: torch.Tensor, e1: torch.Tensor, e0_dot: torch.Tensor, e1_dot: torch.Tensor, t: float) -> None:
        """Fold in the least true distances inside an integration step that began at ``t``, from the controlled
        states ``x (B M, n)`` and the external ones ``e (B, K, n)`` with their rates at the step's start (``0``)
        and end (``1``)."""
        B, M, K, pos = self.B, self.M, self.K, self.pos

        def own(a: torch.Tensor) -> torch.Tensor:  # (B M, k)
            return a[:, pos]

        def crowd(a: torch.Tensor) -> torch.Tensor:  # (B, A, n) -> every agent's view of the A agents (B M, A, k)
            return a[..., pos].repeat_interleave(M, dim=0)

        ends = (own(x0), own(x1), own(x0_dot), own(x1_dot))
        step = torch.full((B,), math.inf, dtype=x0.dtype, device=x0.device)
        hit = torch.zeros(B, dtype=torch.bool, device=x0.device)
        if M > 1:
            others = [crowd(a.reshape(B, M, -1)) for a in (x0, x1, x0_dot, x1_dot)]
            d = distances_inside(*ends, *others, self.dt).reshape(B, M, M)
            d = torch.where(self.upper, d, torch.full_like(d, math.inf))
            pair_min = d.flatten(1).amin(-1)
            self.min_pair = torch.minimum(self.min_pair, pair_min)
            self.pairs |= d < self.r
            step = torch.minimum(step, pair_min)
            hit |= (d < self.r).flatten(1).any(-1)
        if K:
            externals = [crowd(a) for a in (e0, e1, e0_dot, e1_dot)]
            de = distances_inside(*ends, *externals, self.dt).reshape(B, M, K)
            self.ext_pairs |= de < self.r
            step = torch.minimum(step, de.flatten(1).amin(-1))
            hit |= (de < self.r).flatten(1).any(-1)
        self.min_any = torch.minimum(self.min_any, step)
        hit = hit.cpu()
        self.first_collision = torch.where(hit & self.first_collision.isnan(), torch.tensor(t, dtype=x0.dtype),
                                           self.first_collision)

    def record(self) -> SwarmRecord:
        s = self.samples
        return SwarmRecord(
            t=torch.tensor(self.sample_t, dtype=self.goal.dtype),
            x=torch.stack(s["x"]), e=torch.stack(s["e"]), u=torch.stack(s["u"]),
            min_pair_distance=torch.stack(s["min_pair"]), est_error=torch.stack(s["err"]),
            x_goal=self.goal,
            zhat=torch.stack(s["zhat"]) if s["zhat"] else None,
            position_indices=tuple(self.pos),
            meta=dict(scenario=self.cfg.name, mode=self.cfg.mode, safety_radius=self.r, dt=self.dt, T=self.cfg.T,
                      goal_tolerance=self.tol, agent_names=self.cfg.agent_names, sharing=self.cfg.swarm.sharing),
        )

    def summaries(self, *, wall_time_s: float, configs: list[SwarmConfig] | None = None) -> list[dict]:
        """One JSON-able summary per scenario (see the module docstring for the metrics)."""
        out = []
        names = self.cfg.agent_names
        for b in range(self.B):
            cfg = configs[b] if configs is not None else self.cfg
            pairs = [[int(i), int(j)] for i, j in self.pairs[b].nonzero().tolist()]
            ext = [[int(i), int(k)] for i, k in self.ext_pairs[b].nonzero().tolist()]
            arrival = [None if math.isnan(v) else float(v) for v in self.arrival[b].tolist()]
            reached = [v is not None for v in arrival]
            final_ok = (self.goal_error[b] <= self.tol).tolist()
            known = sorted(v for v in arrival if v is not None)
            out.append(dict(
                scenario=cfg.name, mode=cfg.mode, seed=cfg.seed, n_agents=self.M, n_external=self.K,
                safety_radius=self.r, goal_tolerance=self.tol, T=cfg.T, sharing=cfg.swarm.sharing,
                collisions=pairs,
                collision_names=[f"{names[i]}/{names[j]}" for i, j in pairs],
                pair_collisions=len(pairs),
                external_collisions=ext,
                collision_steps=int(self.collision_steps[b]),
                first_collision_time=None if math.isnan(self.first_collision[b]) else float(self.first_collision[b]),
                min_pair_distance=_finite(self.min_pair[b]),
                min_true_distance=_finite(self.min_any[b]),
                min_true_h=_finite(self.min_h_true[b]),
                reached_goal=bool(all(final_ok)),
                agents_at_goal=int(sum(final_ok)),
                agents_reached=int(sum(reached)),
                agent_time_to_goal=arrival,
                time_to_goal=float(max(known)) if len(known) == self.M else None,
                median_agent_time_to_goal=float(known[len(known) // 2]) if known else None,
                agent_goal_error=[float(v) for v in self.goal_error[b].tolist()],
                goal_error=float(self.goal_error[b].max()),
                deadlock=bool(self.deadlocked[b].any()),
                deadlocked_agents=[int(i) for i in self.deadlocked[b].nonzero().flatten().tolist()],
                deadlock_rule=(f"speed < {self.rest_speed:g} m/s and > {self.tol:g} m from the goal for "
                               f"{self.rest_time:g} s"),
                unstick=cfg.swarm.unstick,
                est_error_mean=float(self.err_sum[b] / max(self.steps, 1)),
                qp_failures=int(self.failed[b]),
                cbf_relaxed_steps=int(self.relaxed[b]),
                nonfinite_rows_steps=int(self.nonfinite[b]),
                own_barrier_negative_steps=int(self.own_negative[b]),
                own_barrier_tol=OWN_BARRIER_TOL,
                max_delta=float(self.max_delta[b]),
                collision_causes=[],
                goal_blocked_by=[],
                bound_validity=None,
                wall_time_s=wall_time_s,
            ))
        return out


def _finite(v: torch.Tensor) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


__all__ = ["SwarmMetrics", "SwarmRecord"]
