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
from ..modes import ESTIMATOR_VARIANTS
from .clf import CLFS
from .fallback import FALLBACKS
from .qp import check_solver

ZHAT_DDOT_MODES = ("observer", "zero")
NONFINITE_POLICIES = ("raise", "fallback")
IMPLAUSIBLE_POLICIES = ("auto", "warn", "fallback")
HOLD_MARGINS = ("auto", "on", "off")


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
        barrier: registered barrier name (``aicbf``, ``cbf``, ``none``, ``position_hocbf``, or one a user
            registered in :data:`~aicbf_torch.barriers.base.BARRIERS`).
        barrier_options: further options of a registered barrier, by the names its constructor declares.
        solver: ``piqp`` (default, called directly), any name in ``qpsolvers.available_solvers``,
            ``torch_batched`` (all scenarios' QPs in one batched torch interior point, see
            :mod:`aicbf_torch.control.batched_qp`) or ``auto`` (PIQP below
            ``control.qp.AUTO_BATCH_THRESHOLD`` scenarios, ``torch_batched`` from there on).
        p: weight of ``delta^2`` in eq. (38) (paper: 0.5).
        clf: ``lyapunov`` (``V = e^T P e``, the scenarios' default) or ``paper`` (``V = 1/2 e^T e``).
        clf_rate: ``c`` of the CLF row ``Lf_V + Lg_V u + c V <= delta``.
        class_k: the outer extended class-K function ``a`` of the barrier rows, by name (``linear``, ...).
        class_k_gain: the gain of ``a`` (``a(psi) = gain * psi`` for ``linear``) [1/s].
        hocbf_class_k: the inner ``alpha1`` of ``psi1 = h' + alpha1(h)``, by name (relative-degree-2 barriers
            only).
        hocbf_gain: the gain of ``alpha1`` (``k1`` of ``alpha1(h) = k1 h`` for ``linear``) [1/s].
        r_min: safety radius of the barriers.
        gamma: the margin's constant, ``margin = |ytilde| / sqrt(gamma)`` (paper: 1.5).
        u_min: the input box's lower side: ``None``, one number, or one per input (``-inf`` for none). Without
            a box the QP may return any input its rows ask for.
        u_max: the input box's upper side, as ``u_min`` (``+inf`` for none).
        u_plausible: a bound on every input's magnitude (for the planar UAV, an acceleration in m/s^2)
            beyond which a scenario-step is counted (``implausible_input_steps`` in the run summary) and
            warned about once; enforced only by ``on_implausible``.
        on_implausible: what an input beyond ``u_plausible`` does: ``warn`` (apply it, counted and warned),
            ``fallback`` (the scenario is held by the brake from then on, counted) or ``auto``
            (``fallback`` with a real sensor, whose noise can drive an observer's rows to any input, ``warn``
            with the perfect one).
        hold_margin: the sampled-data margin of the rows (``on``: every row asks for as much more than zero as
            its value at the held input fell over the last step, so that it stays non-negative over the coming
            step; ``off``; ``auto``: ``on`` for the oracle with a real sensor, else ``off``).
        slack_weight: weight of the barrier slacks when the hard QP fails.
        fallback: ``brake``, ``nominal`` or ``last_safe``, applied when the relaxed QP fails too.
        brake_gain: ``k_brake`` of ``u = -k_brake v``.
        margin_rate: include the margin's own time derivative (needs ``ytilde_dot``).
        zhat_ddot: ``observer`` (``zhat''[pos] = zhat'[vel]``) or ``zero`` for relative-degree-2 rows
            when the caller passes no ``zhat_ddot``.
        position_indices: the position entries of the local state (planar UAV: ``(0, 1)``).
        velocity_indices: the velocity entries of the local state (planar UAV: ``(2, 3)``).
        on_nonfinite: what a barrier value or row holding NaN or Inf does: ``raise`` (stop the run with
            an error naming the barrier) or ``fallback`` (apply the fallback input there, counted in
            ``nonfinite_rows_steps`` and ``qp_failures``).
        active_tol: tolerance for reporting a row as active.
        solver_options: extra keyword options for the backend.
    """

    barrier: str = "aicbf"
    barrier_options: dict[str, Any] = field(default_factory=dict)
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
    on_implausible: str = "auto"
    hold_margin: str = "auto"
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
        if self.hold_margin not in HOLD_MARGINS:
            raise ConfigError(f"ControllerConfig.hold_margin = {self.hold_margin!r} is unknown; "
                              f"valid: {', '.join(HOLD_MARGINS)}")
        if self.on_implausible not in IMPLAUSIBLE_POLICIES:
            raise ConfigError(
                f"ControllerConfig.on_implausible = {self.on_implausible!r} is unknown; "
                f"valid: {', '.join(IMPLAUSIBLE_POLICIES)}"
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


ESTIMATOR_NAMES = ("auto", *ESTIMATOR_VARIANTS)
KALMAN_MODELS = ("cv", "ca")


@dataclass
class RobustConfig:
    """Bounds of the robust modes (``raicbf``, ``rcbf``; see :mod:`aicbf_torch.sim.robust`).

    Attributes:
        a_max: the largest external acceleration [m/s^2]: ``rcbf``'s fixed bound, ``raicbf``'s prior.
        v0_max: the largest external speed [m/s] before a velocity estimate exists (first sample).
        window: the learned envelope's memory [s] (``raicbf``; with a real sensor, the calibrated bounds').
        gain: its factor on the largest recent residual (``raicbf``, perfect sensor).
        floor: its additive floor [m/s^2] (``raicbf``, perfect sensor).
        warmup: residuals (scores) needed before the learned (calibrated) bound is used.
        estimator: what estimates the external agents for the rows: ``difference`` (the backward difference of
            the samples), ``kalman`` (a Kalman filter), ``observer`` (the learned NN adaptive observer) or
            ``auto`` (``observer`` in ``raicbf``, ``difference`` in ``rcbf``).
        risk: the declared risk of the bounds the rows read: the long-run fraction of control steps at which one
            of them may fail (shared 10 / 45 / 45 % by position, velocity and acceleration; real sensor).
        hindsight: the window [s] of the later samples whose fit judges an estimate's position and velocity at
            5 mm and 100 Hz (it grows with the samples' noise density; 1.5 times that for the acceleration; real
            sensor).
        risk_gain: how far the bounds' inflation moves per missed step (real sensor).
        kalman_model: the Kalman filter's model, ``ca`` (constant acceleration) or ``cv`` (constant velocity).
        kalman_q: its process noise's spectral density (unset: ``(a_max / 6)^2``).
        model_q: the learned observer's model-aided filter's process noise, the learned model's error
            [m^2/s^3].
        model_alpha: the learning rate of the learned observer estimator's law (its network and law otherwise
            ``observer.*`` and ``law.*``); unset: ``law.alpha``.
        compare_estimators: run the other estimators beside the rows' one and record their estimates and bounds
            (figures, TensorBoard; the rows read only ``estimator``'s).
    """

    a_max: float = 6.0
    v0_max: float = 3.0
    window: float = 1.0
    gain: float = 2.0
    floor: float = 0.2
    warmup: int = 10
    estimator: str = "auto"
    risk: float = 0.01
    hindsight: float = 1.0
    risk_gain: float = 0.05
    kalman_model: str = "ca"
    kalman_q: float | None = None
    model_q: float = 0.003
    model_alpha: float | None = 0.5
    compare_estimators: bool = False

    def resolved_estimator(self, mode: str) -> str:
        """The estimator ``mode`` runs: ``estimator``, with ``auto`` as ``observer`` in ``raicbf`` and
        ``difference`` in ``rcbf`` (which learns nothing)."""
        if self.estimator != "auto":
            return self.estimator
        return "observer" if mode == "raicbf" else "difference"

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATOR_NAMES:
            raise ConfigError(f"RobustConfig.estimator = {self.estimator!r} is unknown; valid: "
                              f"{', '.join(ESTIMATOR_NAMES)}")
        if self.kalman_model not in KALMAN_MODELS:
            raise ConfigError(f"RobustConfig.kalman_model = {self.kalman_model!r} is unknown; valid: "
                              f"{', '.join(KALMAN_MODELS)}")
        if isinstance(self.risk, bool) or not isinstance(self.risk, (int, float)) or not 0 < self.risk < 1:
            raise ConfigError(f"RobustConfig.risk must be a probability in (0, 1), e.g. 0.01; got {self.risk!r}")
        if not isinstance(self.compare_estimators, bool):
            raise ConfigError(f"RobustConfig.compare_estimators must be true or false, got {self.compare_estimators!r}")
        for name in ("hindsight", "risk_gain", "kalman_q", "model_q", "model_alpha"):
            value = getattr(self, name)
            if value is None and name in ("kalman_q", "model_alpha"):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"RobustConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("a_max", "v0_max", "window", "gain"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"RobustConfig.{name} must be a finite number > 0, got {value!r}")
        if isinstance(self.floor, bool) or not isinstance(self.floor, (int, float)) or not (
                math.isfinite(self.floor) and self.floor >= 0):
            raise ConfigError(f"RobustConfig.floor must be a finite number >= 0, got {self.floor!r}")
        if isinstance(self.warmup, bool) or int(self.warmup) != self.warmup or self.warmup < 1:
            raise ConfigError(f"RobustConfig.warmup must be a positive integer, got {self.warmup!r}")
