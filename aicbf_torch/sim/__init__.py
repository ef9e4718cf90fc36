"""Simulation: integrators, open-loop observer runs and the closed-loop simulator."""

from .integrators import INTEGRATORS, euler_step, rk4_step
from .observer_run import ObserverTrajectory, observer_step, run_observers

__all__ = ["INTEGRATORS", "ObserverTrajectory", "euler_step", "observer_step", "rk4_step", "run_observers"]
