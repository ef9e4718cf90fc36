"""aicbf-torch: NN adaptive observers and adaptive interplay control barrier functions in PyTorch.

The main entry points::

    from aicbf_torch import get_scenario, simulate
    result = simulate(get_scenario("paper/full-output"))
"""

__version__ = "0.1.0"

from .barriers import FunctionBarrier, make_barrier
from .checkpoints import load_observer, save_observer
from .control import ControllerConfig, SafetyController
from .experiment import compare_modes, run_experiment
from .laws import LawConfig, PaperLaw, StaticGradientLaw
from .observers import ObserverBank, ObserverConfig
from .scenarios import ScenarioConfig, get_scenario
from .sim.closed_loop import build_simulation, simulate
from .training import train_observer

__all__ = [
    "ControllerConfig",
    "FunctionBarrier",
    "LawConfig",
    "ObserverBank",
    "ObserverConfig",
    "PaperLaw",
    "SafetyController",
    "ScenarioConfig",
    "StaticGradientLaw",
    "__version__",
    "build_simulation",
    "compare_modes",
    "get_scenario",
    "load_observer",
    "make_barrier",
    "run_experiment",
    "save_observer",
    "simulate",
    "train_observer",
]
