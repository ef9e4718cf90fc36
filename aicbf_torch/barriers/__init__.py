"""Barrier functions (AI-CBF and baselines), class-K functions, margins and autograd Lie rows."""

from .base import BARRIERS, Barrier, FunctionBarrier, as_barrier
from .class_k import CLASS_K, ClassK, CubicClassK, LinearClassK, make_class_k
from .library import AICBF, NoBarrier, PlainCBF, PositionHOCBF, make_barrier
from .lie import BarrierRows, barrier_rows
from .margin import estimation_margin, estimation_margin_rate
from .norms import NORM_EPS, safe_norm

__all__ = [
    "AICBF",
    "BARRIERS",
    "Barrier",
    "BarrierRows",
    "CLASS_K",
    "ClassK",
    "CubicClassK",
    "FunctionBarrier",
    "LinearClassK",
    "NORM_EPS",
    "NoBarrier",
    "PlainCBF",
    "PositionHOCBF",
    "as_barrier",
    "barrier_rows",
    "estimation_margin",
    "estimation_margin_rate",
    "make_barrier",
    "make_class_k",
    "safe_norm",
]
