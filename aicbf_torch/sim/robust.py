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
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from ..exceptions import ConfigError
from ..modes import ROBUST_MODES
from ..observers.bank import ObserverBank

PREDICTORS = ("model", "hold")
"""``raicbf``'s acceleration predictors: the learned observer model at the measured state, and the hold of the
last measured acceleration; per agent and step the one with the smaller learned bound is used."""


@dataclass
class RobustSignals:
    """``p (B, N, k)`` measured positions; ``v_hat``, ``a_hat (B, N, k)``; ``eps_v``, ``eps_a (B, N)``;
    ``model_predictor (B, N)`` bool: the learned observer model was the chosen acceleration predictor
    (``raicbf``; elsewhere the hold of the measured acceleration, or the prior bound)."""

    p: torch.Tensor
    v_hat: torch.Tensor
    a_hat: torch.Tensor
    eps_v: torch.Tensor
    eps_a: torch.Tensor
    model_predictor: torch.Tensor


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
    """

    def __init__(self, *, mode: str, bank: ObserverBank, settings, position_indices: tuple[int, ...],
                 velocity_indices: tuple[int, ...], dt: float) -> None:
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
        if mode == "raicbf" and settings.warmup > self._history:
            raise ConfigError(
                f"robust.warmup = {settings.warmup} residuals cannot fit the window of {settings.window} s "
                f"({self._history} samples at dt = {dt}); raise robust.window or lower robust.warmup"
            )
        self.pos, self.vel = list(position_indices), list(velocity_indices)
        self.reset()

    def reset(self) -> None:
        self._p: deque[torch.Tensor] = deque(maxlen=3)
        self._v_last: torch.Tensor | None = None
        self._prediction: dict[str, torch.Tensor] = {}
        self._residuals: dict[str, deque[torch.Tensor]] = {k: deque(maxlen=self._history) for k in PREDICTORS}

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

    def __call__(self, y: torch.Tensor, z: torch.Tensor | None = None,
                 z_dot: torch.Tensor | None = None) -> RobustSignals:
        """The signals of one step from the outputs ``y (B, N, p)`` (``z``, ``z_dot`` are not read)."""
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
            for name in PREDICTORS:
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

    def __call__(self, y: torch.Tensor, z: torch.Tensor | None = None,
                 z_dot: torch.Tensor | None = None) -> RobustSignals:
        """The signals from the true states ``z (B, N, n)`` and their rates ``z_dot (B, N, n)``."""
        if z is None or z_dot is None:
            raise ConfigError("the oracle's signals read the true states: pass z and z_dot")
        zeros = z.new_zeros(z.shape[:-1])  # (B, N)
        return RobustSignals(z[..., self.pos], z[..., self.vel], z_dot[..., self.vel], zeros, zeros,
                             torch.zeros_like(zeros, dtype=torch.bool))
