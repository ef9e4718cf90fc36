"""Settings of the safety controller, validated on construction."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..barriers.base import BARRIERS
from ..barriers.class_k import CLASS_K
from ..exceptions import ConfigError
from .clf import CLFS
from .fallback import FALLBACKS
from .qp import check_solver

ZHAT_DDOT_MODES = ("observer", "zero")
NONFINITE_POLICIES = ("raise", "fallback")


def _positive(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"ControllerConfig.{name} must be a finite number > 0, got {value!r}")


def _bound(name: str, value: object) -> None:
    if value is None:
        return
    values = [value] if isinstance(value, (int, float)) else value
    if not isinstance(values, Sequence) or isinstance(values, str):
        raise ConfigError(f"ControllerConfig.{name} must be None, a number or a sequence of numbers, got {value!r}")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
            raise ConfigError(f"ControllerConfig.{name} holds {v!r}; use numbers (+-inf for an absent side)")


@dataclass
class ControllerConfig:
    """Settings of :class:`aicbf_torch.control.SafetyController`.

    Attributes:
        barrier: registered barrier name (``aicbf``, ``cbf``, ``none``, ``position_hocbf``).
        solver: ``piqp`` (default, called directly), any name in ``qpsolvers.available_solvers``,
            ``torch_batched`` (all scenarios' QPs in one batched torch interior point, see
            :mod:`aicbf_torch.control.batched_qp`) or ``auto`` (PIQP below
            ``control.qp.AUTO_BATCH_THRESHOLD`` scenarios, ``torch_batched`` from there on).
        p: weight of ``delta^2`` in eq. (38) (paper: 0.5).
        clf: ``lyapunov`` (``V = e^T P e``, the scenarios' default) or ``paper`` (``V = 1/2 e^T e``).
        clf_rate: ``c`` of the CLF row ``Lf_V + Lg_V u + c V <= delta``.
        class_k, class_k_gain: the outer extended class-K function ``a`` of the barrier rows.
        hocbf_class_k, hocbf_gain: the inner ``alpha1`` of ``psi1 = h' + alpha1(h)``
            (relative-degree-2 barriers only).
        r_min: safety radius of the barriers.
        gamma: the margin's constant, ``margin = |ytilde| / sqrt(gamma)`` (paper: 1.5).
        u_min, u_max: input box: ``None``, one number, or one per input (``+-inf`` for none). Without a
            box the QP may return any input its rows ask for.
        u_plausible: a bound on every input's magnitude (for the planar UAV, an acceleration in m/s^2)
            beyond which a scenario-step is counted (``implausible_input_steps`` in the run summary) and
            warned about once; not enforced (that is the box's job).
        slack_weight: weight of the barrier slacks when the hard QP fails.
        fallback: ``brake``, ``nominal`` or ``last_safe``, applied when the relaxed QP fails too.
        brake_gain: ``k_brake`` of ``u = -k_brake v``.
        margin_rate: include the margin's own time derivative (needs ``ytilde_dot``).
        zhat_ddot: ``observer`` (``zhat''[pos] = zhat'[vel]``) or ``zero`` for relative-degree-2 rows
            when the caller passes no ``zhat_ddot``.
        position_indices, velocity_indices: state layout (planar UAV: ``(0, 1)``, ``(2, 3)``).
        on_nonfinite: what a barrier value or row holding NaN or Inf does: ``raise`` (stop the run with
            an error naming the barrier) or ``fallback`` (apply the fallback input there, counted in
            ``nonfinite_rows_steps`` and ``qp_failures``).
        active_tol: tolerance for reporting a row as active.
        solver_options: extra keyword options for the backend.
    """

    barrier: str = "aicbf"
    solver: str = "piqp"
    p: float = 0.5
    clf: str = "lyapunov"
    clf_rate: float = 0.5
    class_k: str = "linear"
    class_k_gain: float = 1.0
    hocbf_class_k: str = "linear"
    hocbf_gain: float = 1.0
    r_min: float = 0.5
    gamma: float = 1.5
    u_min: float | Sequence[float] | None = None
    u_max: float | Sequence[float] | None = None
    u_plausible: float = 100.0
    slack_weight: float = 1e6
    fallback: str = "brake"
    brake_gain: float = 1.0
    margin_rate: bool = True
    zhat_ddot: str = "observer"
    position_indices: tuple[int, ...] = (0, 1)
    velocity_indices: tuple[int, ...] = (2, 3)
    active_tol: float = 1e-6
    on_nonfinite: str = "raise"
    solver_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, registry in (
            ("barrier", BARRIERS),
            ("clf", CLFS),
            ("class_k", CLASS_K),
            ("hocbf_class_k", CLASS_K),
            ("fallback", FALLBACKS),
        ):
            value = getattr(self, name)
            if value not in registry:
                raise ConfigError(
                    f"ControllerConfig.{name} = {value!r} is unknown; valid: {', '.join(registry.names())}"
                )
        check_solver(self.solver)
        for name in (
            "p",
            "clf_rate",
            "class_k_gain",
            "hocbf_gain",
            "gamma",
            "slack_weight",
            "brake_gain",
            "active_tol",
            "u_plausible",
        ):
            _positive(name, getattr(self, name))
        if (
            isinstance(self.r_min, bool)
            or not isinstance(self.r_min, (int, float))
            or not (math.isfinite(self.r_min) and self.r_min >= 0)
        ):
            raise ConfigError(f"ControllerConfig.r_min must be a finite number >= 0, got {self.r_min!r}")
        _bound("u_min", self.u_min)
        _bound("u_max", self.u_max)
        if self.u_min is not None and self.u_max is not None:
            lo = np.atleast_1d(np.asarray(self.u_min, dtype=np.float64))
            hi = np.atleast_1d(np.asarray(self.u_max, dtype=np.float64))
            if (lo.size == 1 or hi.size == 1 or lo.size == hi.size) and bool(np.any(lo > hi)):
                raise ConfigError(
                    f"ControllerConfig.u_min {self.u_min!r} exceeds u_max {self.u_max!r}: the input box is empty"
                )
        if self.zhat_ddot not in ZHAT_DDOT_MODES:
            raise ConfigError(
                f"ControllerConfig.zhat_ddot = {self.zhat_ddot!r} is unknown; valid: {', '.join(ZHAT_DDOT_MODES)}"
            )
        if self.on_nonfinite not in NONFINITE_POLICIES:
            raise ConfigError(
                f"ControllerConfig.on_nonfinite = {self.on_nonfinite!r} is unknown; "
                f"valid: {', '.join(NONFINITE_POLICIES)}"
            )
        if not isinstance(self.margin_rate, bool):
            raise ConfigError(f"ControllerConfig.margin_rate must be True or False, got {self.margin_rate!r}")
        for name in ("position_indices", "velocity_indices"):
            idx = tuple(getattr(self, name))
            if not idx or any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in idx):
                raise ConfigError(f"ControllerConfig.{name} must be non-empty non-negative ints, got {idx!r}")
            setattr(self, name, idx)
        if not isinstance(self.solver_options, dict):
            raise ConfigError(f"ControllerConfig.solver_options must be a dict, got {self.solver_options!r}")


@dataclass
class RobustConfig:
    """Bounds of the robust modes (``raicbf``, ``rcbf``; see :mod:`aicbf_torch.sim.robust`).

    Attributes:
        a_max: the largest external acceleration [m/s^2]: ``rcbf``'s fixed bound, ``raicbf``'s prior.
        v0_max: the largest external speed [m/s] before a velocity estimate exists (first sample).
        window: the learned envelope's memory [s] (``raicbf``).
        gain: its factor on the largest recent residual (``raicbf``).
        floor: its additive floor [m/s^2] (``raicbf``).
        warmup: residuals needed before the learned bound is used (``raicbf``).
    """

    a_max: float = 6.0
    v0_max: float = 3.0
    window: float = 1.0
    gain: float = 2.0
    floor: float = 0.2
    warmup: int = 10

    def __post_init__(self) -> None:
        for name in ("a_max", "v0_max", "window", "gain"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"RobustConfig.{name} must be a finite number > 0, got {value!r}")
        if isinstance(self.floor, bool) or not isinstance(self.floor, (int, float)) or not (
                math.isfinite(self.floor) and self.floor >= 0):
            raise ConfigError(f"RobustConfig.floor must be a finite number >= 0, got {self.floor!r}")
        if isinstance(self.warmup, bool) or int(self.warmup) != self.warmup or self.warmup < 1:
            raise ConfigError(f"RobustConfig.warmup must be a positive integer, got {self.warmup!r}")
