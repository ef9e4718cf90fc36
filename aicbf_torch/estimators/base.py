"""What every estimator of the robust rows shares: its inputs and its output."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..registry import Registry
from ..sensing.sensor import Reading
from .calibration import Component

ESTIMATORS: Registry[type] = Registry("estimator")
"""``robust.estimator`` names -> estimator classes."""


@dataclass
class EstimatorContext:
    """What an estimator is built from.

    Attributes:
        Mp: ``(k, p)`` the selector of the positions from an output ``y``; Mv: the velocities' (``None``: not
            measured).
        sigma_p, sigma_v: ``(k,)`` the declared noise of each position (velocity) channel [m, m/s].
        dt: the control step [s]; period: the sensor's sample period [s].
        settings: the robust settings (:class:`~aicbf_torch.control.config.RobustConfig`).
        config: the scenario config (the observer and law settings, for the learned observer).
        bank: the run's observer bank.
        like: a tensor of the estimates' dtype and device.
    """

    Mp: torch.Tensor
    Mv: torch.Tensor | None
    sigma_p: torch.Tensor
    sigma_v: torch.Tensor | None
    dt: float
    period: float
    settings: object
    config: object
    bank: object
    like: torch.Tensor


@dataclass
class Estimate:
    """An estimator's output at one control step: position and velocity, and its acceleration predictors
    (by name; the calibrated bounds pick one per agent and step)."""

    p: Component
    v: Component
    accelerations: dict[str, Component]


RISK_SHARES = {"p": 0.1, "v": 0.45, "a": 0.45}
"""How the declared risk is shared among the bounds the rows read: the position's bound costs the rows least (a
centimetre of radius), so it takes the smallest share; velocity and acceleration split the rest."""


def bound_risk(risk: float, name: str, predictors: int) -> float:
    """The share of the declared ``risk`` of the bound ``name``: :data:`RISK_SHARES` of position (``p``), velocity
    (``v``) and acceleration, the acceleration's split again over its ``predictors`` (the rows read the tightest,
    so any may be the one they read): by the union bound the bounds the rows read hold together with
    probability at least ``1 - risk``."""
    if name in ("p", "v"):
        return risk * RISK_SHARES[name]
    return risk * RISK_SHARES["a"] / max(predictors, 1)


def position_risk(risk: float) -> float:
    """The smaller of the position's and the velocity's shares of ``risk``: the risk of the estimators' priors of
    both."""
    return risk * min(RISK_SHARES["p"], RISK_SHARES["v"])


def gaussian_factor(k: int, risk: float) -> float:
    """``sqrt(chi2_k^{-1}(1 - risk) / k)``: the radius, in units of the root-mean-square norm, of a
    ``k``-dimensional isotropic Gaussian error that holds with probability ``1 - risk`` (every scale here is a
    root-mean-square norm: ``sqrt(trace)`` of a covariance block)."""
    from scipy.stats import chi2

    return math.sqrt(float(chi2.ppf(1.0 - risk, k)) / k)


class Estimator:
    """Base class: :meth:`update` takes in a :class:`~aicbf_torch.sensing.Reading` (its fresh samples),
    :meth:`estimate` gives the :class:`Estimate` at a time.

    Class attribute ``accelerations``: the names of the acceleration predictors it gives.
    """

    accelerations: tuple[str, ...] = ()

    def __init__(self, ctx: EstimatorContext) -> None:
        self.ctx = ctx
        self.started = False

    def measured(self, reading: Reading) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The measured positions ``(B, N, k)`` and velocities (``None``: not measured) of a reading."""
        y = reading.y
        return y @ self.ctx.Mp.T, None if self.ctx.Mv is None else y @ self.ctx.Mv.T

    def update(self, reading: Reading, t: float) -> None:
        raise NotImplementedError

    def estimate(self, t: float) -> Estimate:
        raise NotImplementedError
