"""NN adaptive observers (eq. 12): approximators, activations, the batched bank, design checks."""

from .activations import ACTIVATIONS, get_activation
from .approximators import APPROXIMATORS, Approximator, EnsembleMLP, LinearInW, StackedModule, build_approximator
from .bank import ObserverBank
from .config import FULL_STATE_C, PAPER_A, POSITIONS_C, ObserverConfig
from .design import check_hurwitz, check_observable, observability_matrix, place_observer_gain

__all__ = [
    "ACTIVATIONS",
    "APPROXIMATORS",
    "FULL_STATE_C",
    "PAPER_A",
    "POSITIONS_C",
    "Approximator",
    "EnsembleMLP",
    "LinearInW",
    "ObserverBank",
    "ObserverConfig",
    "StackedModule",
    "build_approximator",
    "check_hurwitz",
    "check_observable",
    "get_activation",
    "observability_matrix",
    "place_observer_gain",
]
