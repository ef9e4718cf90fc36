"""Learning laws of the observers, as ``torch.optim.Optimizer`` subclasses."""

from __future__ import annotations

from ..observers.bank import ObserverBank
from ..registry import Registry
from .base import LawStepResult, ObserverLaw
from .config import PAPER_ALPHA, LawConfig
from .derivatives import (
    DERIVATIVES,
    ExactDerivative,
    FilteredDerivative,
    FiniteDifference,
    OutputDerivative,
    build_derivative,
)
from .paper import PaperLaw
from .static import StaticGradientLaw

LAWS: Registry[type[ObserverLaw]] = Registry("law")
LAWS.add("paper", PaperLaw)
LAWS.add("static", StaticGradientLaw)


def build_law(name: str, bank: ObserverBank, **options: object) -> ObserverLaw:
    """The law registered as ``name`` (``paper``, ``static``) bound to ``bank``."""
    return LAWS.get(name)(bank, **options)


__all__ = [
    "DERIVATIVES",
    "LAWS",
    "PAPER_ALPHA",
    "ExactDerivative",
    "FilteredDerivative",
    "FiniteDifference",
    "LawConfig",
    "LawStepResult",
    "ObserverLaw",
    "OutputDerivative",
    "PaperLaw",
    "StaticGradientLaw",
    "build_derivative",
    "build_law",
]
