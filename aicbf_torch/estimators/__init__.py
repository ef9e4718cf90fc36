"""Estimators of the external agents for the robust rows: position, velocity and acceleration of every agent
from the sensor's samples, with error bounds calibrated at a declared risk.

``robust.estimator`` picks one: ``difference`` (the backward difference of the samples), ``kalman`` (a
constant-velocity or constant-acceleration Kalman filter) or ``observer`` (the learned NN adaptive observer).
"""

from . import difference, kalman, observer  # noqa: F401  (register the estimators)
from .base import ESTIMATORS, Estimate, Estimator, EstimatorContext
from .calibration import Calibrator, Component, Hindsight

__all__ = ["ESTIMATORS", "Calibrator", "Component", "Estimate", "Estimator", "EstimatorContext", "Hindsight"]
