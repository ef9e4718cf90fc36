"""Agent models: control-affine local agents and the external agents' true dynamics."""

from .base import AutonomousDynamics, ControlAffine
from .external import ExternalUAVs, LinearExternal
from .local import LOCAL_MODELS, DoubleIntegrator, PaperPrinted, PlanarUAV

__all__ = [
    "LOCAL_MODELS",
    "AutonomousDynamics",
    "ControlAffine",
    "DoubleIntegrator",
    "ExternalUAVs",
    "LinearExternal",
    "PaperPrinted",
    "PlanarUAV",
]
