"""The learned NN adaptive observer as the robust rows' estimator: a model of the agents' dynamics,
learned online, that predicts between and beyond noisy samples.

Three parts, per (scenario, agent):

- a **teacher**: a constant-acceleration Kalman filter of the samples (:class:`~aicbf_torch.estimators.kalman.
  AxisKalman`), whose state ``[p, v]`` and rate ``[v, a]`` are the full-state signal the observer learns from;
- the **observer** (eq. 12) of that signal, ``zhat' = A (zhat - zref) + N_theta(zhat) + H (z_f - zhat)``, its
  network built from the ``observer.*`` settings and trained by the configured law (``law.*``: law (19), the
  static law, sigma-modification, projection). Its output is the whole state, ``C = I``, so law (19) adapts
  every row of ``N_theta``, the accelerations included, which it cannot from positions alone. Its linear part
  holds only what is known, the kinematics: ``A = [[-e I, I], [0, -e I]]`` (``e = 0.1`` /s, so that it is
  Hurwitz), and ``N_theta`` learns the acceleration;
- a **model-aided Kalman filter** of the samples, ``[p, v]`` per axis, whose prediction moves the mean with the
  learned acceleration ``a(z) = [A (z - zref) + N_theta(z)]_v`` (the observer's field where its innovation
  vanishes) and whose process noise (``robust.model_q``) stands for the model's error only.

The observer's law runs at ``robust.model_alpha`` (0.5; ``law.alpha``'s 5 suits exact samples, and a law
that learns from a filtered, noisy signal at that rate chases its noise).

Position and velocity are the model-aided filter's; the acceleration predictors are the learned model at the
predicted state (``model``) and the teacher's own acceleration (``filter``); the calibrated bounds pick the
tightest per agent and step.
"""

from __future__ import annotations

import dataclasses

import torch

from ..exceptions import ConfigError
from ..observers.bank import ObserverBank
from ..observers.config import DEFAULT_POLES
from .base import ESTIMATORS, Estimate, Estimator, gaussian_factor, position_risk
from .calibration import Component
from .kalman import AxisKalman, _variances, block_scale, estimate_from_state, filter_prior, process_noise

KINEMATIC_LEAK = 0.1
"""``e`` [1/s] of the learned observer's linear part ``[[-e I, I], [0, -e I]]``."""


def kinematic_A(n: int, pos: list[int], vel: list[int], leak: float = KINEMATIC_LEAK) -> list[list[float]]:
    """``A (n, n)`` with ``p' = v - e p``, ``v' = -e v``."""
    A = [[0.0] * n for _ in range(n)]
    for i, j in zip(pos, vel, strict=True):
        A[i][i] = A[j][j] = -leak
        A[i][j] = 1.0
    return A


@ESTIMATORS.register("observer")
class ObserverEstimator(Estimator):
    """The learned observer (see the module docstring)."""

    accelerations = ("model", "filter")

    def __init__(self, ctx) -> None:
        super().__init__(ctx)
        s, cfg = ctx.settings, ctx.config
        self.pos = list(cfg.controller.position_indices)
        self.vel = list(cfg.controller.velocity_indices)
        n = len(cfg.observer.A)
        if len(self.pos) + len(self.vel) != n:
            raise ConfigError(f"the learned observer estimator needs a state of positions and velocities only; the "
                             f"external state has {n} entries, {len(self.pos)} positions and {len(self.vel)} "
                             "velocities")
        r_p, r_v = _variances(ctx)
        q = process_noise(s)
        self.teacher = AxisKalman(3, q, r_p, r_v, filter_prior(s))
        q_model = float(s.model_q)
        self.aided = AxisKalman(2, q_model, r_p, r_v, filter_prior(s))
        bank0 = ctx.bank
        observer = cfg.observer
        identity = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
        config = type(observer)(**{**observer.to_dict(), "A": kinematic_A(n, self.pos, self.vel), "C": identity,
                                   "H": None, "poles": observer.poles or DEFAULT_POLES,
                                   "reference": "initial_estimate"})
        template = getattr(bank0.approximator, "template", None)  # a user network: the model learns with it too
        self.bank: ObserverBank = config.build(bank0.batch, bank0.n_agents, dtype=ctx.like.dtype,
                                               device=ctx.like.device,
                                               module=None if template is None else template())
        law_config = cfg.law if s.model_alpha is None else dataclasses.replace(cfg.law, alpha=float(s.model_alpha))
        self.law, _ = law_config.build(self.bank, ctx.dt)
        self.z = gaussian_factor(ctx.Mp.shape[0], position_risk(s.risk))  # the priors of p and v
        self.n = n

    def _state(self, p: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        z = p.new_zeros(*p.shape[:-1], self.n)
        z[..., self.pos], z[..., self.vel] = p, v
        return z

    def model_acceleration(self, p: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``a(z) (B, N, k)``: the learned model at positions ``p`` and velocities ``v``."""
        z = self._state(p, v)
        return self.bank.rates(z, z)[..., self.vel]

    def update(self, reading, t: float) -> None:
        p, v = self.measured(reading)
        if not self.started:
            for f in (self.teacher, self.aided):
                f.start(p, v, reading.stamp)
            self.bank.reset(self._state(p, torch.zeros_like(p) if v is None else v))
            self.started = True
        else:
            self.teacher.update(p, v, reading.stamp, reading.fresh)
            posterior = self.aided.x
            accel = self.model_acceleration(posterior[..., 0], posterior[..., 1])
            self.aided.update(p, v, reading.stamp, reading.fresh, accel=accel)
        x, _ = self.teacher.at(t)
        z_f = self._state(x[..., 0], x[..., 1])  # (B, N, n): the signal the observer learns from
        z_f_dot = self._state(x[..., 1], x[..., 2])
        result = self.law.checked_step(z_f, z_f_dot)
        rates = result.rates if result.rates is not None else self.bank.rates(self.bank.zhat, z_f)
        self.bank.zhat.add_(rates, alpha=self.ctx.dt)

    def estimate(self, t: float) -> Estimate:
        posterior = self.aided.x
        accel = self.model_acceleration(posterior[..., 0], posterior[..., 1])
        x, P = self.aided.at(t, accel=accel)
        a_model = self.model_acceleration(x[..., 0], x[..., 1])
        xt, Pt = self.teacher.at(t)
        sa = block_scale(Pt, 2)  # the teacher's acceleration scale: the information the samples hold
        extra = {"model": Component(a_model, sa, torch.full_like(sa, float("inf"))),
                 "filter": Component(xt[..., 2], sa, self.z * sa)}
        est = estimate_from_state(x, P, self.z, self.ctx.settings.a_max, with_filter=False, **extra)
        # until calibrated, trust the model no further than the teacher: its bound plus the two estimates' gap
        for i, c in ((0, est.p), (1, est.v)):
            gap = torch.linalg.vector_norm(x[..., i] - xt[..., i], dim=-1)
            c.prior = self.z * block_scale(Pt, i) + gap
        return est
