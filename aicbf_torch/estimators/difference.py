"""The backward difference of the measurements: the robust rows' source without a model of the agents."""

from __future__ import annotations

import math

import torch

from ..laws.derivatives import SampleDifferences
from .base import ESTIMATORS, Estimate, Estimator, gaussian_factor
from .calibration import Component


@ESTIMATORS.register("difference")
class DifferenceEstimator(Estimator):
    """Position: the last sample, moved on by the velocity over its age; velocity: the difference of the last
    two samples over their times (or the measured velocity); acceleration predictor: the hold of the last
    measured acceleration (the difference of the last two velocity estimates).

    Its error scales are the noise's: with samples ``Delta`` apart of noise ``sigma``, the differenced
    velocity's is ``sqrt(2) sigma / Delta`` and the position's ``tau`` after the sample
    ``sigma sqrt((1 + tau / Delta)^2 + (tau / Delta)^2)``.
    """

    accelerations = ("hold",)

    def __init__(self, ctx) -> None:
        super().__init__(ctx)
        s = ctx.settings
        self.z = gaussian_factor(ctx.Mp.shape[0], s.risk * 0.1)  # the priors of p and v (their smallest share)
        self.sp = float(ctx.sigma_p.square().sum().sqrt())
        self.sv = None if ctx.Mv is None else float(ctx.sigma_v.square().sum().sqrt())
        self.positions = SampleDifferences()
        self.velocities = SampleDifferences()

    def update(self, reading, t: float) -> None:
        p, v = self.measured(reading)
        self.started = True
        self.p, self.stamp = p, reading.stamp
        self.positions.update(p, reading.stamp)
        self.v = self.positions.rate if v is None else v
        self.v_known = self.positions.known if v is None else torch.ones_like(reading.fresh)
        self.velocities.update(self.v, torch.where(self.v_known, reading.stamp, -math.inf))

    def estimate(self, t: float) -> Estimate:
        s = self.ctx.settings
        tau = (t - self.stamp).clamp_min(0.0)  # (B, N)
        span = self.positions.span if self.positions.span is not None else torch.ones_like(tau)
        known = self.v_known
        v = torch.where(known.unsqueeze(-1), self.v, 0.0)
        p = self.p + v * tau.unsqueeze(-1)
        r = tau / span
        sp = self.sp * torch.sqrt((1 + r) ** 2 + r ** 2)
        sv = torch.full_like(tau, self.sv) if self.sv is not None else math.sqrt(2.0) * self.sp / span
        prior_p = torch.where(known, self.z * sp + 0.5 * s.a_max * tau ** 2, self.z * self.sp + s.v0_max * tau)
        prior_v = torch.where(known, self.z * sv + s.a_max * (0.5 * span + tau), torch.full_like(tau, s.v0_max))
        ones = torch.ones_like(tau)
        hold = self.velocities.rate if self.velocities.rate is not None else torch.zeros_like(p)
        accelerations = {"hold": Component(hold, ones, torch.full_like(tau, math.inf))}
        return Estimate(Component(p, sp, prior_p), Component(v, sv, prior_v), accelerations)
