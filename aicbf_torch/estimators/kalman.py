"""Kalman filters of the external agents' motion, one per position axis, for B x N agents at once.

Per axis the state is ``[p, v]`` (constant velocity, ``order = 2``: white acceleration of spectral density
``q`` [m^2/s^3]) or ``[p, v, a]`` (constant acceleration, ``order = 3``: white jerk of density ``q``
[m^2/s^5]); the filter measures the position, and the velocity too where the output measures it. Samples
arrive at their own times (``stamp``): the filter's state lives at the last sample it took in, and
:meth:`AxisKalman.at` predicts it to any later time. A constant-velocity filter can take a known
acceleration into its prediction (a model of the agents' dynamics, e.g. a learned one): the mean then moves
by ``v tau + a tau^2 / 2`` and the covariance keeps the constant-velocity form, ``q`` standing for the
model's error. An innovation beyond its 99 % quantile inflates the predicted covariance by its excess before
the update (a fading-memory filter): the filter follows a manoeuvre its model did not foresee, and its error
scales grow at once.
"""

from __future__ import annotations

import functools

import torch

from ..exceptions import ConfigError


def transition(tau: torch.Tensor, order: int, q: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``F``, ``Q`` ``(..., d, d)`` of one axis over the times ``tau (...)`` [s]."""
    t = tau.unsqueeze(-1).unsqueeze(-1)  # (..., 1, 1)
    one = torch.ones_like(t)
    zero = torch.zeros_like(t)
    if order == 2:
        F = torch.cat([torch.cat([one, t], -1), torch.cat([zero, one], -1)], -2)
        Q = q * torch.cat([torch.cat([t ** 3 / 3, t ** 2 / 2], -1), torch.cat([t ** 2 / 2, t], -1)], -2)
        return F, Q
    if order == 3:
        F = torch.cat([torch.cat([one, t, t ** 2 / 2], -1), torch.cat([zero, one, t], -1),
                       torch.cat([zero, zero, one], -1)], -2)
        Q = q * torch.cat([torch.cat([t ** 5 / 20, t ** 4 / 8, t ** 3 / 6], -1),
                           torch.cat([t ** 4 / 8, t ** 3 / 3, t ** 2 / 2], -1),
                           torch.cat([t ** 3 / 6, t ** 2 / 2, t], -1)], -2)
        return F, Q
    raise ConfigError(f"Kalman filter order {order!r}; use 2 (constant velocity) or 3 (constant acceleration)")


class AxisKalman:
    """Independent Kalman filters per (scenario, agent, axis).

    Args:
        order: 2 (constant velocity) or 3 (constant acceleration).
        q: the process noise's spectral density.
        r_p: ``(k,)`` variance of each axis's position measurement [m^2].
        r_v: ``(k,)`` variance of each axis's velocity measurement [m^2/s^2], ``None`` where velocities are not
            measured.
        p0: ``(d,)`` initial variance of ``[p, v(, a)]`` per axis (the position's is replaced by ``r_p``).
    """

    def __init__(self, order: int, q: float, r_p: torch.Tensor, r_v: torch.Tensor | None, p0: list[float]) -> None:
        if order not in (2, 3):
            raise ConfigError(f"Kalman filter order {order!r}; use 2 (constant velocity) or 3 (constant acceleration)")
        self.order, self.q = order, float(q)
        self.r_p, self.r_v = r_p, r_v
        self.p0 = list(p0)[:order]
        self.fading = True
        self.x: torch.Tensor | None = None  # (B, N, k, d)
        self.P: torch.Tensor | None = None  # (B, N, k, d, d)
        self.t: torch.Tensor | None = None  # (B, N) the time of the state [s]

    def start(self, p: torch.Tensor, v: torch.Tensor | None, stamp: torch.Tensor) -> None:
        """Initialise from the first sample: positions ``p (B, N, k)``, velocities ``v`` (or ``None``: zero)."""
        d = self.order
        x = p.new_zeros(*p.shape, d)
        x[..., 0] = p
        var = p.new_tensor(self.p0).expand(*p.shape, d).clone()  # (B, N, k, d)
        var[..., 0] = self.r_p.expand_as(p)
        if v is not None:
            x[..., 1] = v
            var[..., 1] = self.r_v.expand_as(v)
        self.x, self.P, self.t = x, torch.diag_embed(var), stamp.clone()

    def predict(self, tau: torch.Tensor, accel: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x, P)`` predicted ``tau (B, N)`` seconds past the state's time; ``accel (B, N, k)`` a known
        acceleration added to a constant-velocity mean."""
        F, Q = transition(tau.unsqueeze(-1), self.order, self.q)  # (B, N, 1, d, d)
        x = (F @ self.x.unsqueeze(-1)).squeeze(-1)
        if accel is not None and self.order == 2:
            t = tau.unsqueeze(-1)
            x = x + torch.stack([0.5 * t * t * accel, t * accel], -1)
        P = F @ self.P @ F.transpose(-1, -2) + Q
        return x, 0.5 * (P + P.transpose(-1, -2))

    def update(self, p: torch.Tensor, v: torch.Tensor | None, stamp: torch.Tensor, mask: torch.Tensor,
               accel: torch.Tensor | None = None) -> torch.Tensor:
        """Take in the samples ``p`` (``v``) taken at ``stamp (B, N)`` where ``mask (B, N)``; returns the
        position innovation ``(B, N, k)`` (zero where masked out)."""
        tau = (stamp - self.t).clamp_min(0.0)
        x, P = self.predict(tau, accel)
        m = 1 if v is None else 2  # measured entries per axis: the position (and the velocity)
        meas = p.unsqueeze(-1) if v is None else torch.stack([p, v], -1)  # (B, N, k, m)
        R = self.r_p.unsqueeze(-1) if v is None else torch.stack([self.r_p, self.r_v], -1)  # (k, m)
        innovation = meas - x[..., :m]
        S = P[..., :m, :m] + torch.diag_embed(R)  # (B, N, k, m, m)
        S_inv = _inverse(S)
        if self.fading:
            # an innovation beyond its 99 % quantile means the prediction was worse than P says (a manoeuvre the
            # model did not foresee): inflate the predicted covariance by the excess (fading memory)
            nis = (innovation.unsqueeze(-2) @ S_inv @ innovation.unsqueeze(-1)).sum((-3, -2, -1))  # (B, N)
            dof = innovation.shape[-2] * m
            factor = torch.where(nis > self._nis_limit(dof), nis / dof, torch.ones_like(nis))[..., None, None, None]
            P = P * factor
            S = P[..., :m, :m] + torch.diag_embed(R)
            S_inv = _inverse(S)
        K = P[..., :, :m] @ S_inv  # (B, N, k, d, m)
        x_new = x + (K @ innovation.unsqueeze(-1)).squeeze(-1)
        P_new = P - K @ P[..., :m, :]
        P_new = 0.5 * (P_new + P_new.transpose(-1, -2))
        keep = mask.unsqueeze(-1)
        self.x = torch.where(keep.unsqueeze(-1), x_new, self.x)
        self.P = torch.where(keep.unsqueeze(-1).unsqueeze(-1), P_new, self.P)
        self.t = torch.where(mask, stamp, self.t)
        return torch.where(keep, innovation[..., 0], 0.0)

    @staticmethod
    @functools.lru_cache(maxsize=8)
    def _nis_limit(dof: int) -> float:
        from scipy.stats import chi2

        return float(chi2.ppf(0.99, dof))

    def at(self, t: float, accel: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x (B, N, k, d), P (B, N, k, d, d))`` predicted to the time ``t``."""
        return self.predict((t - self.t).clamp_min(0.0), accel)


def block_scale(P: torch.Tensor, i: int) -> torch.Tensor:
    """``(B, N)``: the standard deviation of the norm of entry ``i`` over the axes, ``sqrt(sum_axes P_ii)``."""
    return P[..., i, i].sum(-1).clamp_min(0.0).sqrt()


def _variances(ctx) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The position (velocity) measurements' variances per axis, floored so that a perfect sensor stays a
    well-posed filter."""
    floor = 1e-12
    r_p = ctx.sigma_p.square().clamp_min(floor)
    r_v = None if ctx.Mv is None else ctx.sigma_v.square().clamp_min(floor)
    return r_p, r_v


def filter_prior(settings) -> list[float]:
    """The initial variances of ``[p, v, a]``: the velocity and acceleration priors ``robust.v0_max`` and
    ``robust.a_max`` taken as three standard deviations."""
    return [0.0, (settings.v0_max / 3.0) ** 2, (settings.a_max / 3.0) ** 2]


def process_noise(settings) -> float:
    """The process noise's density: ``robust.kalman_q``, or ``(robust.a_max / 6)^2`` per second (1 with the
    default prior)."""
    return float(settings.kalman_q) if settings.kalman_q is not None else (settings.a_max / 6.0) ** 2


from .base import ESTIMATORS, Estimate, Estimator, gaussian_factor, position_risk  # noqa: E402
from .calibration import Component  # noqa: E402


@ESTIMATORS.register("kalman")
class KalmanEstimator(Estimator):
    """A Kalman filter per agent and axis, constant velocity (``robust.kalman_model = "cv"``) or constant
    acceleration (``"ca"``), its measurement noise the declared ``sensor.sigma`` and its process noise
    :func:`process_noise`. Acceleration predictor: the filter's own acceleration (zero for ``cv``, whose model
    has none)."""

    def __init__(self, ctx) -> None:
        super().__init__(ctx)
        s = ctx.settings
        self.order = {"cv": 2, "ca": 3}[s.kalman_model]
        r_p, r_v = _variances(ctx)
        self.filter = AxisKalman(self.order, process_noise(s), r_p, r_v, filter_prior(s))
        self.accelerations = ("filter",)
        self.z = gaussian_factor(ctx.Mp.shape[0], position_risk(s.risk))  # the priors of p and v

    def update(self, reading, t: float) -> None:
        p, v = self.measured(reading)
        if not self.started:
            self.filter.start(p, v, reading.stamp)
            self.started = True
            return
        self.filter.update(p, v, reading.stamp, reading.fresh)

    def estimate(self, t: float) -> Estimate:
        x, P = self.filter.at(t)
        return estimate_from_state(x, P, self.z, self.ctx.settings.a_max, with_filter=self.order == 3)


def estimate_from_state(x: torch.Tensor, P: torch.Tensor, z: float, a_max: float, with_filter: bool,
                        **extra: Component) -> Estimate:
    """The :class:`Estimate` of a filter's state ``x (B, N, k, d)``, ``P``: position and velocity with their
    covariance scales (priors ``z`` scales), the filter's acceleration as predictor ``filter`` (its state's, with
    its covariance scale, where ``with_filter``; else zero, with no scale and the prior ``a_max``), and ``extra``
    predictors in its place."""
    sp, sv = block_scale(P, 0), block_scale(P, 1)
    zeros = x[..., 0].new_zeros(x.shape[:-2])
    if with_filter:
        sa = block_scale(P, 2)
        accelerations = {"filter": Component(x[..., 2], sa, z * sa)}
    else:
        accelerations = {"filter": Component(torch.zeros_like(x[..., 0]), torch.ones_like(zeros), zeros + a_max)}
    accelerations.update(extra)
    return Estimate(Component(x[..., 0], sp, z * sp), Component(x[..., 1], sv, z * sv), accelerations)


def _inverse(S: torch.Tensor) -> torch.Tensor:
    """The inverse of ``(..., m, m)`` symmetric positive definite matrices, ``m`` 1 or 2, in closed form."""
    if S.shape[-1] == 1:
        return 1.0 / S
    a, b, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
    det = a * d - b * b
    return torch.stack([torch.stack([d, -b], -1), torch.stack([-b, a], -1)], -2) / det[..., None, None]
