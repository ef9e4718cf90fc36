"""The backward difference of the measurements: the robust rows' source without a model of the agents."""

from __future__ import annotations

import math

import torch

from ..laws.derivatives import SampleDifferences
from .base import ESTIMATORS, Estimate, Estimator, gaussian_factor, position_risk
from .calibration import Component


@ESTIMATORS.register("difference")
class DifferenceEstimator(Estimator):
    """Position: the last sample, moved on by the velocity over its age; velocity: the difference of the last
    two samples over their times (or the measured velocity); acceleration predictor: the hold of the last
    measured acceleration (the difference of the last two velocity estimates over the time between them).

    Its error scales are the noise's and the kinematics' (an acceleration ``a`` of the agent, taken as the
    typical ``robust.a_max / 6`` for the scales and as ``robust.a_max`` for the priors). With samples ``Delta``
    apart of noise ``sigma`` and ``tau`` after the newest, the differenced velocity is the velocity of the
    middle of the two samples: its error is ``sqrt(2) sigma / Delta`` of noise and ``a (Delta / 2 + tau)`` of
    lag; the position's is ``sigma sqrt((1 + tau / Delta)^2 + (tau / Delta)^2)`` of noise and
    ``a (Delta tau + tau^2) / 2`` of lag. A measured velocity is ``sigma_v`` and ``a tau`` off, the position
    moved on by it ``sigma + sigma_v tau`` and ``a tau^2 / 2``.
    """

    accelerations = ("hold",)

    def __init__(self, ctx) -> None:
        super().__init__(ctx)
        s = ctx.settings
        self.z = gaussian_factor(ctx.Mp.shape[0], position_risk(s.risk))  # the priors of p and v
        self.sp = float(ctx.sigma_p.square().sum().sqrt())
        self.sv = None if ctx.Mv is None else float(ctx.sigma_v.square().sum().sqrt())
        self.positions = SampleDifferences()
        self.a_typical = s.a_max / 6.0
        self.v: torch.Tensor | None = None
        self.v_known: torch.Tensor | None = None
        self.v_stamp: torch.Tensor | None = None  # when each velocity estimate holds (the samples' middle)
        self.hold: torch.Tensor | None = None

    def update(self, reading, t: float) -> None:
        p, v_measured = self.measured(reading)
        self.started = True
        self.p, self.stamp = p, reading.stamp
        new = self.positions.update(p, reading.stamp)
        if v_measured is not None:
            v, known = v_measured, torch.ones_like(reading.fresh)
            at = reading.stamp
            fresh = reading.fresh
        elif new is None:
            return
        else:
            v, known = self.positions.rate, self.positions.known
            at = reading.stamp - 0.5 * self.positions.span  # the middle of the two samples
            fresh = new
        if self.v is None:
            self.v, self.v_known, self.v_stamp = v.clone(), known.clone(), at.clone()
            self.hold = torch.zeros_like(v)
            return
        # the hold of the measured acceleration: two successive velocities over the time between them
        gap = (at - self.v_stamp).clamp_min(1e-12).unsqueeze(-1)
        both = (fresh & self.v_known & known).unsqueeze(-1)
        self.hold = torch.where(both, (v - self.v) / gap, self.hold)
        self.v = torch.where(fresh.unsqueeze(-1), v, self.v)
        self.v_stamp = torch.where(fresh, at, self.v_stamp)
        self.v_known = self.v_known | known

    def estimate(self, t: float) -> Estimate:
        s = self.ctx.settings
        tau = (t - self.stamp).clamp_min(0.0)  # (B, N)
        span = self.positions.span if self.positions.span is not None else torch.ones_like(tau)
        known = self.v_known if self.v_known is not None else torch.zeros_like(tau, dtype=torch.bool)
        v = torch.where(known.unsqueeze(-1), self.v, 0.0) if self.v is not None else torch.zeros_like(self.p)
        p = self.p + v * tau.unsqueeze(-1)
        if self.sv is None:  # velocity differenced from the positions
            r = tau / span
            noise_p = self.sp * torch.sqrt((1 + r) ** 2 + r ** 2)
            noise_v = math.sqrt(2.0) * self.sp / span
            lag_p, lag_v = 0.5 * (span * tau + tau * tau), 0.5 * span + tau
        else:
            noise_p = self.sp + self.sv * tau
            noise_v = torch.full_like(tau, self.sv)
            lag_p, lag_v = 0.5 * tau * tau, tau
        sp = torch.sqrt(noise_p ** 2 + (self.a_typical * lag_p) ** 2)
        sv = torch.sqrt(noise_v ** 2 + (self.a_typical * lag_v) ** 2)
        prior_p = torch.where(known, self.z * noise_p + s.a_max * lag_p, self.z * self.sp + s.v0_max * tau)
        prior_v = torch.where(known, self.z * noise_v + s.a_max * lag_v, torch.full_like(tau, s.v0_max))
        hold = self.hold if self.hold is not None else torch.zeros_like(p)
        accelerations = {"hold": Component(hold, torch.ones_like(tau), torch.full_like(tau, math.inf))}
        return Estimate(Component(p, sp, prior_p), Component(v, sv, prior_v), accelerations)
