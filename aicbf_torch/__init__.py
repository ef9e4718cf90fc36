"""aicbf-torch: NN adaptive observers and adaptive interplay control barrier functions in PyTorch.

The main entry points::

    from aicbf_torch import get_scenario, simulate
    result = simulate(get_scenario("paper/full-output"))

The names below load their modules on first use, so ``import aicbf_torch`` stays cheap: the solver,
plotting and TensorBoard libraries are imported only by the parts that need them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ._lazy import lazy_exports

__version__ = "0.1.0"

_LAZY: dict[str, str] = {
    "FunctionBarrier": ".barriers",
    "make_barrier": ".barriers",
    "load_observer": ".checkpoints",
    "save_observer": ".checkpoints",
    "train_observer": ".training",
    "ControllerConfig": ".control",
    "SafetyController": ".control",
    "compare_modes": ".experiment",
    "run_experiment": ".experiment",
    "LawConfig": ".laws",
    "PaperLaw": ".laws",
    "StaticGradientLaw": ".laws",
    "ObserverBank": ".observers",
    "ObserverConfig": ".observers",
    "ScenarioConfig": ".scenarios",
    "get_scenario": ".scenarios",
    "build_simulation": ".sim.closed_loop",
    "simulate": ".sim.closed_loop",
}

if TYPE_CHECKING:
    from .barriers import FunctionBarrier, make_barrier
    from .checkpoints import load_observer, save_observer
    from .control import ControllerConfig, SafetyController
    from .experiment import compare_modes, run_experiment
    from .laws import LawConfig, PaperLaw, StaticGradientLaw
    from .observers import ObserverBank, ObserverConfig
    from .scenarios import ScenarioConfig, get_scenario
    from .sim.closed_loop import build_simulation, simulate
    from .training import train_observer


__getattr__, __dir__ = lazy_exports(__name__, _LAZY)  # the names above, and subpackages such as .sim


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
