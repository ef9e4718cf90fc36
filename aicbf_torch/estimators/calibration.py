"""Error bounds at a declared risk, calibrated online from what the controller can check later.

The controller cannot see the true states, but it can look back. An estimate made at ``t`` read only the
samples taken up to ``t - delay``; once the samples of the following window ``W`` have arrived, a cubic fit of
them (:class:`Hindsight`) gives the position, velocity and acceleration at ``t`` from samples the estimate never
saw, with independent noise. :class:`Calibrator` keeps every estimate the rows used, with the bound it had, and
scores it against that hindsight reference: the residual ``|estimate - reference|``. ``W`` is
``robust.hindsight`` at 5 mm and 100 Hz and grows with the samples' noise density (:func:`hindsight_window`).

Each bound is ``eps(t) = (1 + lambda) * tail * max(recent residuals / scale) * scale(t)``: the largest residual
of the last ``robust.window`` seconds of scores, in units of the estimator's own error scale (its covariance,
so that the bound follows the estimate's lead and the filter's transients), extrapolated from the quantile a
maximum of that many scores reaches to the bound's own (``tail``, as a Gaussian error's would grow) and
inflated by ``lambda``, and no lower than the references' own noise at the bound's quantile (what the checks can
resolve). ``lambda`` tracks the declared risk: after every scored step it moves by
``robust.risk_gain * (miss - risk)``, where ``miss`` says whether the residual exceeded the bound the rows
actually used, widened by the reference's own noise (the quantile tracker of conformal PID control,
Angelopoulos, Candes and Tibshirani 2023, in the spirit of adaptive conformal inference, Gibbs and Candes
2021): whatever the data, the long-run fraction of missed checks approaches the risk. Before a bound has
``robust.warmup`` scores it is the estimator's prior.

The reference has errors of its own, independent of the estimate's; they make the residuals larger in
distribution when the estimate's error is symmetric and unimodal (Anderson's inequality), so the bounds cover
the true errors at least as often as the residuals. The simulator measures how often they did
(``bound_validity``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass
class Component:
    """One estimated quantity of every agent.

    Attributes:
        value: ``(B, N, k)`` the estimate.
        scale: ``(B, N)`` the estimator's own error scale of it (the standard deviation of its norm; 1 where
            it has none).
        prior: ``(B, N)`` the bound to use before it is calibrated (``inf``: do not use it then).
    """

    value: torch.Tensor
    scale: torch.Tensor
    prior: torch.Tensor


class Hindsight:
    """The recent samples of every agent and cubic fits of them over a window of time.

    Args:
        batch: ``B``, the scenarios.
        agents: ``N``, the external agents.
        k: the position's dimension.
        capacity: samples kept per agent.
        velocity_weight: weight of a velocity sample against a position sample (``sigma_p^2 / sigma_v^2``),
            ``None`` where velocities are not measured.
    """

    def __init__(self, batch: int, agents: int, k: int, capacity: int, velocity_weight: float | None,
                 like: torch.Tensor) -> None:
        opts = dict(dtype=like.dtype, device=like.device)
        self.capacity = int(capacity)
        self.velocity_weight = velocity_weight
        self.p = torch.zeros(batch, agents, capacity, k, **opts)
        self.v = torch.zeros(batch, agents, capacity, k, **opts) if velocity_weight is not None else None
        self.stamp = torch.full((batch, agents, capacity), math.nan, **opts)
        self._slot = torch.zeros(batch, agents, dtype=torch.long, device=like.device)

    def add(self, p: torch.Tensor, v: torch.Tensor | None, stamp: torch.Tensor, fresh: torch.Tensor) -> None:
        """Keep the fresh samples: positions ``p (B, N, k)``, velocities ``v``, taken at ``stamp (B, N)``."""
        slot = self._slot.unsqueeze(-1)  # (B, N, 1)
        keep = fresh.unsqueeze(-1)
        old_stamp = self.stamp.gather(-1, slot)
        self.stamp.scatter_(-1, slot, torch.where(keep, stamp.unsqueeze(-1), old_stamp))
        index = slot.unsqueeze(-1).expand(*slot.shape, p.shape[-1])  # (B, N, 1, k)
        for store, value in ((self.p, p), (self.v, v)):
            if store is None:
                continue
            old = store.gather(2, index)
            store.scatter_(2, index, torch.where(keep.unsqueeze(-1), value.unsqueeze(2), old))
        self._slot = torch.where(fresh, (self._slot + 1) % self.capacity, self._slot)

    def fit(self, start: torch.Tensor, end: torch.Tensor, degree: int) -> tuple[torch.Tensor, torch.Tensor,
                                                                                torch.Tensor]:
        """A polynomial ``p(start + s) = sum_i c_i s^i / i!`` of ``degree`` fitted to the samples taken in
        ``(start, end]``: ``(coefficients (B, N, degree + 1, k), inverse normal matrix (B, N, degree + 1,
        degree + 1), valid (B, N))``; the coefficients' covariance is the position noise's variance times the
        inverse normal matrix. Valid where at least ``degree + 3`` samples lie there and the first within a
        quarter of the window from its start."""
        width = (end - start).unsqueeze(-1)
        s = self.stamp - start.unsqueeze(-1)  # (B, N, S); NaN where empty
        inside = torch.isfinite(s) & (s > 1e-9) & (s <= width + 1e-9)
        w = inside.to(s.dtype)
        s = torch.where(inside, s, 0.0)
        G = basis(s, degree, 0)  # (B, N, S, d)
        Gw = (G * w.unsqueeze(-1)).transpose(-1, -2)  # (B, N, d, S)
        A = Gw @ G
        rhs = Gw @ self.p
        if self.v is not None:
            Gv = basis(s, degree, 1)
            Gvw = (Gv * (w * self.velocity_weight).unsqueeze(-1)).transpose(-1, -2)
            A = A + Gvw @ Gv
            rhs = rhs + Gvw @ self.v
        A = A + 1e-12 * torch.eye(degree + 1, dtype=s.dtype, device=s.device)
        inverse = torch.linalg.inv(A)
        coef = inverse @ rhs  # (B, N, d, k)
        first = torch.where(inside, s, math.inf).amin(-1)
        valid = (inside.sum(-1) >= degree + 3) & (first <= 0.25 * width.squeeze(-1))
        return coef, inverse, valid


def basis(s: torch.Tensor, degree: int, derivative: int) -> torch.Tensor:
    """``(..., degree + 1)``: the ``derivative``-th derivative of ``s^i / i!`` for ``i = 0 .. degree``."""
    columns = []
    for i in range(degree + 1):
        j = i - derivative
        columns.append(torch.zeros_like(s) if j < 0 else s ** j / math.factorial(j))
    return torch.stack(columns, -1)


REFERENCES = {"p": (0, 1.0), "v": (1, 1.0), "a": (2, 1.5)}
"""Per quantity the derivative of the hindsight fit it is judged by and the fit's window, in units of
:func:`hindsight_window`: the acceleration's fit is longer (its noise falls as ``W^-2.5``; a fit of a parked agent's
samples over one window could certify its zero acceleration only to a few tenths of a m/s^2)."""
DEGREE = 3
"""The hindsight fit's degree: a cubic, whose acceleration is unbiased under constant jerk."""
NOISE_DENSITY_0 = 0.005 ** 2 / 100.0
"""The samples' noise density [m^2 s] (``sigma^2 / rate``) at which the fit's window is ``robust.hindsight``."""


def hindsight_window(hindsight: float, sigma2: float, period: float) -> float:
    """The hindsight fit's window [s]: ``robust.hindsight`` at 5 mm, 100 Hz, scaled by the samples' noise density
    to the power 1/9 (a cubic fit's acceleration has a variance ``~ sigma^2 / (rate W^5)`` and a bias ``~ W^2``, whose
    sum is least at ``W ~ (sigma^2 / rate)^(1/9)``), within 0.5 to 3 times it and at least 8 samples long."""
    density = max(sigma2 * period, 1e-30)
    scale = min(max((density / NOISE_DENSITY_0) ** (1.0 / 9.0), 0.5), 3.0)
    return max(hindsight * scale, 8 * period)


CHECK_PERIOD = 0.02
"""How often [s] the hindsight references judge the estimates (each check judges every control step since the
last; a sensor slower than that is checked at each of its samples)."""

class Calibrator:
    """Bounds of named components at a declared risk (see the module docstring).

    Args:
        names: the components and the reference each is scored against, e.g. ``{"p": "p", "v": "v",
            "model": "a", "filter": "a"}``.
        batch: ``B``, the scenarios.
        agents: ``N``, the external agents.
        k: the position's dimension.
        dt: the control step [s].
        every: control steps between samples.
        delay: the sensor's delay in steps.
        risk: each bound's declared risk (the fraction of steps it may miss), by name.
        lag: ``robust.hindsight``, the reference's window [s] at 5 mm and 100 Hz (:func:`hindsight_window`).
        window: the memory of the scores [s].
        warmup: checks a bound needs before it replaces the prior.
        step: ``robust.risk_gain``, the gain of the quantile tracker.
        velocity_weight: see :class:`Hindsight`.
        noise: the samples' position noise variance summed over the axes [m^2] (the references' noise is it
            times the fit's leverage).
        like: a tensor of the dtype and device.
    """

    def __init__(self, names: dict[str, str], *, batch: int, agents: int, k: int, dt: float, every: int,
                 delay: int, risk: dict[str, float], lag: float, window: float, warmup: int, step: float,
                 velocity_weight: float | None, noise: float, like: torch.Tensor) -> None:
        opts = dict(dtype=like.dtype, device=like.device)
        self.names = dict(names)
        self.dt, self.every, self.step = float(dt), int(every), float(step)
        # the checks run at most every CHECK_PERIOD seconds (each judges the control steps since the last)
        self.stride = self.every * max(1, int(round(CHECK_PERIOD / (self.every * self.dt))))
        self.risk = [float(risk[name]) for name in self.names]
        self.warmup = int(warmup)
        period = every * dt
        self.lag = float(lag)
        self.delay = delay * dt
        self.noise = float(noise)  # the samples' position variance (the references' noise is it times leverage)
        from .base import gaussian_factor

        self.z = [gaussian_factor(k, r) for r in self.risk]
        # the largest of n scores is about their 1 - 1/(n + 1) quantile; a bound at a smaller risk extrapolates it to
        # its own quantile as a Gaussian error's would grow (the tail factor, >= 1; larger while few scores exist)
        self.per_memory = max(1, int(round(window / (self.stride * dt))))  # independent checks in a memory
        counts = torch.arange(self.per_memory + 1, dtype=like.dtype).clamp_min(1)
        self.tails = [torch.tensor([max(1.0, z / gaussian_factor(k, 1.0 / (float(n) + 1))) for n in counts],
                                   **opts) for z in self.z]
        self.window_s = hindsight_window(self.lag, noise / k, period)
        self.widths = {q: w * self.window_s for q, (_, w) in REFERENCES.items()}
        longest = max(self.widths.values())
        self.hindsight = Hindsight(batch, agents, k, capacity=int(math.ceil(longest / period)) + 8,
                                   velocity_weight=velocity_weight, like=like)
        self.horizon = int(math.ceil(longest / dt)) + 8 * every + 2 * self.stride + 2  # control steps of estimates kept
        H, C = self.horizon, len(self.names)
        self.values = torch.zeros(H, C, batch, agents, k, **opts)
        self.scales = torch.ones(H, C, batch, agents, **opts)
        self.bounds = torch.full((H, C, batch, agents), math.inf, **opts)
        self.steps = torch.full((H,), -1, dtype=torch.long)
        self.memory = float(window)
        self.arrivals = int(math.ceil(window / (self.stride * dt))) + 2  # score maxima kept per agent
        self.score_max = torch.zeros(C, batch, agents, self.arrivals, **opts)
        self.score_noise = torch.zeros(C, batch, agents, self.arrivals, **opts)  # z times the references' noise
        self.score_time = torch.full((C, batch, agents, self.arrivals), -math.inf, **opts)
        self._slot = torch.zeros(C, batch, agents, dtype=torch.long, device=like.device)
        # how far the judged times lag the present: a reference's window, and up to one stride between checks
        self.behind = [self.widths[q] + self.stride * dt for q in self.names.values()]
        self._judged = {w: torch.full((batch, agents), -1, dtype=torch.long, device=like.device)
                        for w in set(self.widths.values())}  # the last step each reference judged, per agent
        self.inflation = torch.zeros(C, batch, agents, **opts)
        self._fresh: torch.Tensor | None = None  # agents with a sample since the last check
        self.count = torch.zeros(C, batch, agents, dtype=torch.long, device=like.device)
        self.scored = torch.zeros(C, batch, agents, **opts)
        self.missed = torch.zeros(C, batch, agents, **opts)

    def observe(self, k: int, p: torch.Tensor, v: torch.Tensor | None, stamp: torch.Tensor,
                fresh: torch.Tensor) -> None:
        """Keep the fresh samples and score the estimates their hindsight references can now judge."""
        self.hindsight.add(p, v, stamp, fresh)
        self._fresh = fresh if self._fresh is None else self._fresh | fresh
        if k % self.stride != 0 or not bool(self._fresh.any()):
            return
        fresh, self._fresh = self._fresh, None
        fits = {}
        for width in sorted(set(self.widths.values())):
            fits[width] = self._reference(k, stamp, fresh, width)
        for c, quantity in enumerate(self.names.values()):
            fit = fits[self.widths[quantity]]
            if fit is None:
                continue
            slot, usable, references, spreads, t_c = fit
            reference, spread = references[quantity], spreads[quantity]
            b_idx = torch.arange(slot.shape[0], device=slot.device)[:, None, None]
            n_idx = torch.arange(slot.shape[1], device=slot.device)[None, :, None]
            use = usable.to(reference.dtype)
            value = self.values[slot, c, b_idx, n_idx]  # (B, N, E, k)
            scale = self.scales[slot, c, b_idx, n_idx]  # (B, N, E)
            bound = self.bounds[slot, c, b_idx, n_idx]
            residual = torch.linalg.vector_norm(value - reference, dim=-1)  # (B, N, E)
            allowance = self.z[c] * spread  # a residual within the bound and the reference's noise is no miss
            miss = (residual > torch.sqrt(bound * bound + allowance * allowance)).to(reference.dtype) * use
            hits = use.sum(-1)
            self.scored[c] += hits
            self.missed[c] += miss.sum(-1)
            self.inflation[c] = (self.inflation[c] + self.step * (miss.sum(-1) - self.risk[c] * hits)).clamp_min(0.0)
            normalised = torch.where(usable, residual / scale.clamp_min(1e-12), 0.0)
            worst, at = normalised.max(-1)  # (B, N)
            noise = (self.z[c] * spread / scale.clamp_min(1e-12)).gather(-1, at.unsqueeze(-1)).squeeze(-1)
            arrived = usable.any(-1)
            slot_c = self._slot[c].unsqueeze(-1)
            self.score_max[c].scatter_(-1, slot_c, torch.where(arrived.unsqueeze(-1), worst.unsqueeze(-1),
                                                               self.score_max[c].gather(-1, slot_c)))
            self.score_noise[c].scatter_(-1, slot_c, torch.where(arrived.unsqueeze(-1), noise.unsqueeze(-1),
                                                                 self.score_noise[c].gather(-1, slot_c)))
            self.score_time[c].scatter_(-1, slot_c, torch.where(arrived.unsqueeze(-1), t_c.unsqueeze(-1),
                                                                self.score_time[c].gather(-1, slot_c)))
            self._slot[c] = torch.where(arrived, (self._slot[c] + 1) % self.arrivals, self._slot[c])
            self.count[c] += arrived.long()  # the checks of one arrival share its reference: one independent check

    def _reference(self, k: int, stamp: torch.Tensor, fresh: torch.Tensor, width: float):
        """The hindsight references for the estimates they can judge now: ``(history slots (B, N, E), usable
        (B, N, E), {quantity: reference (B, N, E, k)}, {quantity: its noise's RMS norm (B, N, E)}, the judged
        time (B, N))``, or ``None`` where nothing can be judged."""
        start = stamp - width  # (B, N): the window (start, stamp] of samples after the judged estimates' own
        t_c = start + self.delay  # the latest control time whose estimate read no sample of the window
        coef, inverse, valid = self.hindsight.fit(start, stamp, DEGREE)
        valid &= fresh
        if not bool(valid.any()):
            return None
        k_c = torch.floor(t_c / self.dt + 1e-6).long()  # (B, N)
        offsets = torch.arange(self.stride, device=k_c.device) - (self.stride - 1)  # the steps since the last check
        ks = k_c.unsqueeze(-1) + offsets  # (B, N, E) the control steps the reference judges
        slot = ks % self.horizon
        held = self.steps.to(ks.device)[slot]  # (B, N, E) which step each slot holds
        judged = self._judged[width]
        usable = (held == ks) & valid.unsqueeze(-1) & (ks >= 0) & (ks <= k) & (ks > judged.unsqueeze(-1))
        if not bool(usable.any()):
            return None
        self._judged[width] = torch.where(usable.any(-1), torch.maximum(judged, k_c), judged)  # each step once
        tau = ks.to(coef.dtype) * self.dt - start.unsqueeze(-1)  # (B, N, E)
        references, spreads = {}, {}
        for quantity, (order, _) in REFERENCES.items():
            g = basis(tau, DEGREE, order)  # (B, N, E, d)
            references[quantity] = torch.einsum("bned,bndk->bnek", g, coef)
            leverage = torch.einsum("bned,bndf,bnef->bne", g, inverse, g)
            spreads[quantity] = torch.sqrt((self.noise * leverage).clamp_min(0.0))  # noise = sum of the axes'
        return slot, usable, references, spreads, t_c

    def bound(self, name: str, component: Component, t: float) -> torch.Tensor:
        """``(B, N)`` the bound of ``component`` at time ``t``: calibrated where it has ``warmup`` scores,
        else its prior."""
        c = list(self.names).index(name)
        recent = self.score_time[c] >= t - self.behind[c] - self.memory
        base = torch.where(recent, self.score_max[c], 0.0).amax(-1)
        checks = recent.sum(-1)  # the checks in the memory
        tail = self.tails[c][checks.clamp(max=self.per_memory)]
        # no bound below what the checks can resolve: the references' own noise at the bound's quantile
        resolution = (self.score_noise[c] * recent).sum(-1) / checks.clamp_min(1)
        calibrated = torch.maximum((1.0 + self.inflation[c]) * tail * base, resolution) * _positive(component.scale)
        ready = (self.count[c] >= self.warmup) & recent.any(-1)
        return torch.where(ready, calibrated, component.prior)

    def record(self, k: int, components: dict[str, Component], bounds: dict[str, torch.Tensor]) -> None:
        """Keep step ``k``'s estimates and the bounds the rows used, for their later scores."""
        slot = k % self.horizon
        self.steps[slot] = k
        for c, name in enumerate(self.names):
            self.values[slot, c] = components[name].value
            self.scales[slot, c] = _positive(components[name].scale)
            self.bounds[slot, c] = bounds[name]

    def miss_rate(self) -> dict[str, torch.Tensor]:
        """``{name: (B, N)}``: the fraction of checked steps whose residual exceeded the bound used, widened by the
        reference's noise (NaN where none was checked): what the controller itself saw of its bounds' misses
        (``checked_miss_rate`` in the run summary), the checkable counterpart of ``bound_validity``."""
        return {name: self.missed[c] / self.scored[c] for c, name in enumerate(self.names)}


def _positive(scale: torch.Tensor) -> torch.Tensor:
    """An estimator's error scale where it is positive, 1 where it is not (an estimate with no scale of its own)."""
    return torch.where(scale > 0, scale, torch.ones_like(scale))
