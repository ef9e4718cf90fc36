"""Inputs of the robust rows (modes ``raicbf`` and ``rcbf``): measured positions, velocity and
acceleration estimates, and bounds on their errors.

Both modes read the external positions from the measurement ``y = C z`` (required: ``C`` must
measure them) and the velocities too when ``C`` measures them. Otherwise the velocity is the
backward difference of the measured positions, ``v_k ~ (p_k - p_{k-1}) / dt``, whose error is at
most ``dt / 2`` times the largest acceleration over the step: ``eps_v = dt / 2 (|ahat| + eps_a)``.
Before the first difference exists the velocity is unknown up to ``robust.v0_max``.

``rcbf`` knows nothing of the agents' dynamics: ``ahat = 0`` and ``eps_a = robust.a_max``, the
user's worst-case acceleration (a fixed bound, no learning).

``raicbf`` predicts ``ahat`` two ways and bounds each prediction's error online: the learned
observer model evaluated at the measured state, ``[A (z_m - zref) + N(z_m)]_vel`` (the innovation
vanishes there), and the hold of the last acceleration the measurements show (the difference of the
measured velocities, or the second difference of the positions). Each predictor's residual against
the next measured acceleration gives its envelope ``gain * max(residuals over the last
robust.window s) + robust.floor``; per agent and step the predictor with the smaller envelope is
used, and the prior ``ahat = 0``, ``eps_a = a_max`` whenever both envelopes exceed it or fewer than
``robust.warmup`` residuals exist: learning only ever tightens the bound. ``model_predictor`` marks
where the observer model was chosen (with positions only, law (19) leaves the model's velocity rows
unadapted, so the hold usually wins). Every bound's validity on the true states is counted by the
simulator.

That is the source with a perfect sensor (``robust.estimator`` ``observer``, the default of ``raicbf``, or
``difference``, which drops the model predictor). With a real sensor (:mod:`aicbf_torch.sensing`), or with
``robust.estimator = "kalman"``, the positions are estimated too: an estimator of :mod:`aicbf_torch.estimators`
gives position, velocity and acceleration predictors from the held samples, and a
:class:`~aicbf_torch.estimators.Calibrator` bounds each at the declared ``robust.risk``; the rows then read
the estimated positions with their bound ``eps_p``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch

from ..exceptions import ConfigError
from ..modes import ESTIMATOR_VARIANTS, ROBUST_MODES
from ..observers.bank import ObserverBank
from ..sensing.sensor import Reading

PREDICTORS = ("model", "hold")
"""``raicbf``'s acceleration predictors: the learned observer model at the measured state, and the hold of the
last measured acceleration; per agent and step the one with the smaller learned bound is used."""


@dataclass
class RobustSignals:
    """``p (B, N, k)`` measured (or, with ``eps_p``, estimated) positions; ``v_hat``, ``a_hat (B, N, k)``;
    ``eps_v``, ``eps_a (B, N)``; ``model_predictor (B, N)`` bool: the learned observer model was the chosen
    acceleration predictor (``raicbf``; elsewhere the hold of the measured acceleration, the filter's, zero,
    or the prior bound); ``eps_p (B, N)`` the position estimates' bound (``None``: measured exactly)."""

    p: torch.Tensor
    v_hat: torch.Tensor
    a_hat: torch.Tensor
    eps_v: torch.Tensor
    eps_a: torch.Tensor
    model_predictor: torch.Tensor
    eps_p: torch.Tensor | None = None
    others: dict = field(default_factory=dict)  # name -> RobustSignals of the estimators run beside this one


def _selector(C: np.ndarray, indices: tuple[int, ...]) -> np.ndarray | None:
    """``M (k, p)`` with ``M y = z[indices]`` for every ``z`` (``y = C z``); ``None`` if ``C`` does not measure them."""
    n = C.shape[1]
    E = np.zeros((len(indices), n))
    E[range(len(indices)), list(indices)] = 1.0
    M = E @ np.linalg.pinv(C)
    return M if np.allclose(M @ C, E, atol=1e-9) else None


class RobustSource:
    """Builds :class:`RobustSignals` each step (see the module docstring).

    Args:
        mode: ``raicbf`` or ``rcbf``.
        bank: the observer bank (its ``C``; its model for ``raicbf``).
        settings (RobustConfig): the bounds' settings (:class:`~aicbf_torch.control.config.RobustConfig`).
        position_indices: the position entries of the external agents' state.
        velocity_indices: the velocity entries of the external agents' state.
        dt: the control step.
        sensor (SensorConfig | None): the sensor's settings (:class:`~aicbf_torch.sensing.SensorConfig`;
            ``None``: perfect).
        config (ScenarioConfig | None): the scenario config (the learned observer estimator's observer and
            law settings).
    """

    def __init__(self, *, mode: str, bank: ObserverBank, settings, position_indices: tuple[int, ...],
                 velocity_indices: tuple[int, ...], dt: float, sensor=None, config=None) -> None:
        if mode not in ROBUST_MODES:
            raise ConfigError(f"RobustSource mode {mode!r}; valid: {', '.join(ROBUST_MODES)}")
        C = bank.C.detach().cpu().double().numpy()
        Mp, Mv = _selector(C, position_indices), _selector(C, velocity_indices)
        if Mp is None:
            raise ConfigError(
                f"mode {mode!r} reads the external positions from the measurement, but C = {C.tolist()} does not "
                "measure them; measure the positions (e.g. C = [I 0]) or use mode 'aicbf'"
            )
        opts = dict(dtype=bank.zhat.dtype, device=bank.zhat.device)
        self.Mp = torch.as_tensor(Mp, **opts)  # (k, p)
        self.Mv = None if Mv is None else torch.as_tensor(Mv, **opts)
        self.mode, self.bank, self.s, self.dt = mode, bank, settings, float(dt)
        self._history = max(1, int(round(settings.window / dt)))  # residuals the envelope remembers
        self.pos, self.vel = list(position_indices), list(velocity_indices)
        self.estimator_name = settings.resolved_estimator(mode)
        self.predictors = PREDICTORS if self.estimator_name == "observer" else ("hold",)
        self.sampled = sensor is not None and (not sensor.perfect or self.estimator_name == "kalman")
        if mode == "raicbf" and not self.sampled and settings.warmup > self._history:
            raise ConfigError(
                f"robust.warmup = {settings.warmup} residuals cannot fit the window of {settings.window} s "
                f"({self._history} samples at dt = {dt}); raise robust.window or lower robust.warmup"
            )
        self.sensor, self.config = sensor, config
        if self.sampled and config is None:
            raise ConfigError("the robust rows' estimators need the scenario config (config=...)")
        if self.sampled and len(self.pos) != 2:
            raise ConfigError(f"the robust rows with estimated positions need planar positions (2 entries), got "
                              f"{len(self.pos)}; run these agents with the perfect sensor (sensor.sigma = 0, no rate, "
                              "delay or dropout) and robust.estimator 'difference' or 'observer'")
        self.reset()

    def reset(self) -> None:
        self._p: deque[torch.Tensor] = deque(maxlen=3)
        self._v_last: torch.Tensor | None = None
        self._prediction: dict[str, torch.Tensor] = {}
        self._residuals: dict[str, deque[torch.Tensor]] = {k: deque(maxlen=self._history) for k in PREDICTORS}
        if self.sampled:
            names = [self.estimator_name]
            if self.s.compare_estimators:
                names += [n for n in ESTIMATOR_VARIANTS if n != self.estimator_name]
            paths = {n: CalibratedEstimator(n, mode=self.mode, bank=self.bank, settings=self.s, sensor=self.sensor,
                                            config=self.config, Mp=self.Mp, Mv=self.Mv, k=len(self.pos), dt=self.dt)
                     for n in names}
            self.path = paths.pop(self.estimator_name)
            self.others = paths

    def _model_acceleration(self, z_m: torch.Tensor) -> torch.Tensor:
        """``[A (z_m - zref) + N(z_m)]_vel`` ``(B, N, k)``: the observer field at the measured state, where its
        innovation ``H (C z_m - C z_m)`` vanishes."""
        return self.bank.rates(z_m, z_m @ self.bank.C.T)[..., self.vel]

    def _measured_acceleration(self, v: torch.Tensor) -> torch.Tensor | None:
        """The acceleration the measurements show: the difference of the measured velocities (mean over
        the last step) or the second difference of the positions (at the previous sample)."""
        if self.Mv is not None:
            return None if self._v_last is None else (v - self._v_last) / self.dt
        if len(self._p) == 3:
            return (self._p[2] - 2 * self._p[1] + self._p[0]) / (self.dt * self.dt)
        return None

    def __call__(self, y: torch.Tensor, z: torch.Tensor | None = None, z_dot: torch.Tensor | None = None, *,
                 reading: Reading | None = None, t: float = 0.0, k: int = 0) -> RobustSignals:
        """The signals of one step from the outputs ``y (B, N, p)`` (``z``, ``z_dot`` are not read); with a
        real sensor from its ``reading`` at step ``k``, time ``t``."""
        if self.sampled:
            return self._sampled(reading if reading is not None else Reading(y), t, k)
        s, dt = self.s, self.dt
        p = y @ self.Mp.T  # (B, N, k)
        zeros = p.new_zeros(p.shape[:-1])  # (B, N)
        a_max = torch.full_like(zeros, s.a_max)
        if self.Mv is not None:
            v, v_known = y @ self.Mv.T, True
        elif self._p:
            v, v_known = (p - self._p[-1]) / dt, True
        else:
            v, v_known = torch.zeros_like(p), False
        self._p.append(p.clone())
        a_hat, eps_a = torch.zeros_like(p), a_max
        chosen_model = torch.zeros_like(zeros, dtype=torch.bool)
        if self.mode == "raicbf" and v_known:
            measured = self._measured_acceleration(v)
            z_m = torch.zeros(*p.shape[:-1], self.bank.state_dim, dtype=p.dtype, device=p.device)
            z_m[..., self.pos], z_m[..., self.vel] = p, v
            predictions = {"model": self._model_acceleration(z_m)}
            if measured is not None:
                predictions["hold"] = measured
                for name, old in self._prediction.items():
                    self._residuals[name].append(torch.linalg.vector_norm(measured - old, dim=-1))
            # what each predictor says of the acceleration the next measurement will show: with measured
            # velocities that is the mean over the coming step, which the model predicts by its current value
            # (its mean over the step would need the state at the next sample)
            self._prediction = dict(predictions)
            best_bound, best_pred, best_model = a_max, a_hat, chosen_model
            for name in self.predictors:
                hist = self._residuals[name]
                if len(hist) < s.warmup or name not in predictions:
                    continue
                envelope = s.gain * torch.stack(list(hist)).amax(0) + s.floor  # (B, N)
                better = envelope < best_bound
                best_bound = torch.where(better, envelope, best_bound)
                best_pred = torch.where(better.unsqueeze(-1), predictions[name], best_pred)
                best_model = torch.where(better, torch.full_like(better, name == "model"), best_model)
            a_hat, eps_a, chosen_model = best_pred, best_bound, best_model
        self._v_last = v.clone() if v_known else None
        if self.Mv is not None:
            eps_v = zeros
        elif v_known:
            eps_v = 0.5 * dt * (torch.linalg.vector_norm(a_hat, dim=-1) + eps_a)
        else:
            eps_v = torch.full_like(zeros, s.v0_max)
        return RobustSignals(p, v, a_hat, eps_v, eps_a, chosen_model)

    def _sampled(self, reading: Reading, t: float, k: int) -> RobustSignals:
        """The estimator's signals with calibrated bounds (the module docstring's real-sensor path)."""
        y = reading.y
        if reading.stamp is None:  # the perfect sensor: a fresh exact sample every step
            reading = Reading(y, y.new_full(y.shape[:-1], t), torch.ones(y.shape[:-1], dtype=torch.bool,
                                                                          device=y.device))
        signals = self.path(reading, t, k)
        signals.others = {name: path(reading, t, k) for name, path in self.others.items()}
        return signals


class CalibratedEstimator:
    """One estimator of :mod:`aicbf_torch.estimators` with its :class:`~aicbf_torch.estimators.Calibrator`:
    each call takes in a reading and gives the rows' :class:`RobustSignals`, every bound at the declared risk
    and, in ``raicbf``, the acceleration predictor with the tightest bound per agent (the prior ``ahat = 0``,
    ``eps_a = robust.a_max`` where none beats it; ``rcbf`` always the prior)."""

    def __init__(self, name: str, *, mode: str, bank: ObserverBank, settings, sensor, config, Mp: torch.Tensor,
                 Mv: torch.Tensor | None, k: int, dt: float) -> None:
        from ..estimators import ESTIMATORS, Calibrator, EstimatorContext
        from ..estimators.base import bound_risk

        C = bank.C
        sigma_y = C.new_tensor(sensor.sigmas).expand(C.shape[0]).square()  # (p,)

        def channel_sigma(M: torch.Tensor | None) -> torch.Tensor | None:
            return None if M is None else ((M * sigma_y) @ M.T).diagonal().sqrt()

        every, delay = sensor.steps(dt)
        like = bank.zhat
        ctx = EstimatorContext(Mp=Mp, Mv=Mv, sigma_p=channel_sigma(Mp), sigma_v=channel_sigma(Mv), dt=dt,
                               period=every * dt, settings=settings, config=config, bank=bank, like=like)
        self.name, self.settings = name, settings
        self.estimator = ESTIMATORS.get(name)(ctx)
        names = {"p": "p", "v": "v"}
        if mode == "raicbf":
            names.update({a: "a" for a in self.estimator.accelerations})
        weight = None
        if Mv is not None:
            sp, sv = ctx.sigma_p.square().mean(), ctx.sigma_v.square().mean()
            weight = float(sp / sv) if float(sv) > 0 else 1.0
        self.calibrator = Calibrator(names, batch=bank.batch, agents=bank.n_agents, k=k, dt=dt, every=every,
                                     delay=delay, risk={n: bound_risk(settings.risk, n, len(names) - 2) for n in names},
                                     lag=settings.hindsight,
                                     window=settings.window, warmup=settings.warmup, step=settings.risk_gain,
                                     velocity_weight=weight, noise=float(ctx.sigma_p.square().sum()), like=like)

    def __call__(self, reading: Reading, t: float, k: int) -> RobustSignals:
        self.estimator.update(reading, t)
        est = self.estimator.estimate(t)
        p_meas, v_meas = self.estimator.measured(reading)
        cal = self.calibrator
        cal.observe(k, p_meas, v_meas, reading.stamp, reading.fresh)
        components = {"p": est.p, "v": est.v}
        components.update({name: est.accelerations[name] for name in cal.names if name not in ("p", "v")})
        bounds = {name: cal.bound(name, c, t) for name, c in components.items()}
        a_hat = torch.zeros_like(est.p.value)
        eps_a = torch.full_like(bounds["p"], self.settings.a_max)
        chosen_model = torch.zeros_like(eps_a, dtype=torch.bool)
        for name in components:
            if name in ("p", "v"):
                continue
            better = bounds[name] < eps_a
            eps_a = torch.where(better, bounds[name], eps_a)
            a_hat = torch.where(better.unsqueeze(-1), components[name].value, a_hat)
            chosen_model = torch.where(better, torch.full_like(better, name == "model"), chosen_model)
        cal.record(k, components, bounds)
        return RobustSignals(est.p.value, est.v.value, a_hat, bounds["v"], eps_a, chosen_model, eps_p=bounds["p"])


class TrueStateSource:
    """The oracle's :class:`RobustSignals` for the robust rows: the observed agents' true positions,
    velocities and accelerations, every bound zero (the robust rows with exact signals are the position
    barrier's exact high-order rows). A swarm's oracle uses it for the reciprocal split with controlled
    neighbours (:func:`~aicbf_torch.barriers.robust.robust_position_rows`).

    Args:
        position_indices: the position entries of the observed agents' state.
        velocity_indices: the velocity entries.
    """

    def __init__(self, *, position_indices: tuple[int, ...], velocity_indices: tuple[int, ...]) -> None:
        self.pos, self.vel = list(position_indices), list(velocity_indices)

    def reset(self) -> None:
        """Nothing to forget (the signals are read afresh every step)."""

    def __call__(self, y: torch.Tensor, z: torch.Tensor | None = None, z_dot: torch.Tensor | None = None,
                 **_: object) -> RobustSignals:
        """The signals from the true states ``z (B, N, n)`` and their rates ``z_dot (B, N, n)``."""
        if z is None or z_dot is None:
            raise ConfigError("the oracle's signals read the true states: pass z and z_dot")
        zeros = z.new_zeros(z.shape[:-1])  # (B, N)
        return RobustSignals(z[..., self.pos], z[..., self.vel], z_dot[..., self.vel], zeros, zeros,
                             torch.zeros_like(zeros, dtype=torch.bool))
