"""What the barrier rows read each step, with the time derivative of every part.

A barrier ``h(x, zhat, margin)`` of relative degree 2 is enforced through
``psi = h' + alpha1(h)``, whose row needs ``zhat''`` and ``margin''`` as well as ``zhat'`` and
``margin'`` (:func:`aicbf_torch.barriers.lie.barrier_rows`). :class:`SignalSource` supplies them:

- **Estimates** (modes ``cbf`` and ``aicbf``): ``zhat'`` is the observer's own field at the weights
  held over the coming step; ``zhat''`` is that field's derivative along itself,
  ``zhat'' = (A_c + dN/dzhat) zhat' + H y' + dN/dtheta theta'``, a Jacobian-vector product through
  any network (``torch.func.jvp``), with ``y'`` the law's output-derivative estimate and ``theta'``
  the learning law's parameter rate (its update over the step divided by ``dt``). The weights are in
  fact held between samples and jump at each one; the law's rate stands for the next jump, so this
  is the derivative of the sampled observer, not of the field with frozen weights. Without the last
  term the rows would chase the acceleration the field has between two weight updates, which the
  next update undoes (measured on ``paper/full-output``: ``|zhat''|`` about 25 m/s^2 against true
  accelerations near 1). The margin
  ``|ytilde| / sqrt(gamma)`` is a sampled signal: its rate and its second rate are the backward
  first and second differences of its samples (zero until two, resp. three, samples exist), which
  lag by half a step and a step. The
  instantaneous rate ``ytilde . ytilde' / |ytilde|`` at the freshly updated field is not used:
  the learned field is stiff against the control step, so that rate describes the first instant
  of the step, not the step (measured: -0.23 against a real -0.011 per second on
  ``paper-same-goal/full-output``).
- **Oracle** (mode ``oracle``): the true external states ``z``, their true rates ``z' = F(z, t)``
  and ``z'' = dF/dz z' + dF/dt`` (a JVP through the simulator's external dynamics), margin zero.
  It is the upper bound of what any estimator allows *with these rows* (the robust rows of
  ``raicbf`` are more conservative and can avoid contacts the oracle's exact rows graze).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..barriers.margin import estimation_margin
from ..observers.bank import ObserverBank


@dataclass
class BarrierSignals:
    """One step's barrier inputs for B scenarios and N external agents.

    Attributes:
        zhat, zhat_dot: the external states the barrier reads and their rates ``(B, N, n)``.
        zhat_ddot: their second derivatives ``(B, N, n)`` (``None`` when the barrier has relative degree 1).
        margin: ``(B, N)`` the margin the barrier reads (zero in ``cbf`` and ``oracle`` modes).
        margin_dot, margin_ddot: its first and second rates ``(B, N)`` (``None``: margin rate off).
    """

    zhat: torch.Tensor
    zhat_dot: torch.Tensor
    zhat_ddot: torch.Tensor | None
    margin: torch.Tensor
    margin_dot: torch.Tensor | None
    margin_ddot: torch.Tensor | None


MarginHistory = tuple[torch.Tensor | None, torch.Tensor | None]
"""The last margin sample and its last backward rate ``(B, N)`` each (``None`` until they exist)."""


def sampled_rates(value: torch.Tensor, history: MarginHistory, dt: float) -> tuple[torch.Tensor, torch.Tensor,
                                                                                     MarginHistory]:
    """Backward first and second differences of a signal sampled every ``dt`` seconds.

    ``((s_k - s_{k-1}) / dt, (s_k - 2 s_{k-1} + s_{k-2}) / dt^2, new history)``, each rate zero until
    enough samples exist; ``history`` is ``(s_{k-1}, its rate)`` as returned by the previous call.
    """
    last, last_rate = history
    if last is None:
        zero = torch.zeros_like(value)
        return zero, zero, (value, None)
    rate = (value - last) / dt
    second = torch.zeros_like(value) if last_rate is None else (rate - last_rate) / dt
    return rate, second, (value, rate)


def observer_acceleration(
    bank: ObserverBank,
    zhat: torch.Tensor,
    y: torch.Tensor,
    zhat_dot: torch.Tensor,
    y_dot: torch.Tensor,
    param_rates: dict[str, torch.Tensor] | None = None,
) -> torch.Tensor:
    """``zhat'' (B, N, n)``: the total derivative of the observer field ``zhat' = A_c zhat + N_theta(zhat)
    + H y`` along ``(zhat', y', theta')``, i.e. ``(A_c + dN/dzhat) zhat' + H y' + dN/dtheta theta'``, by
    one forward-mode JVP through the network.

    ``param_rates`` maps the approximator's parameter names to their rates ``theta'`` (the learning
    law's, ``-alpha dJ/dtheta``); without it the weights are taken as constant.
    """
    params = dict(bank.approximator.named_parameters())
    rates = {name: (param_rates or {}).get(name, torch.zeros_like(p)) for name, p in params.items()}
    primal = {name: p.detach() for name, p in params.items()}
    _, second = torch.func.jvp(bank.field, (zhat, y, primal), (zhat_dot, y_dot, rates))
    return second


class ObserverAcceleration(nn.Module):
    """:func:`observer_acceleration` as a module's forward (for :func:`aicbf_torch.compiling.compiled`).

    ``forward(zhat, y, zhat_dot, y_dot, param_rates) -> zhat'' (B, N, n)``.
    """

    def __init__(self, bank: ObserverBank) -> None:
        super().__init__()
        self.bank = bank

    def forward(
        self,
        zhat: torch.Tensor,
        y: torch.Tensor,
        zhat_dot: torch.Tensor,
        y_dot: torch.Tensor,
        param_rates: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        return observer_acceleration(self.bank, zhat, y, zhat_dot, y_dot, param_rates)


def true_acceleration(external: torch.nn.Module, z: torch.Tensor, z_dot: torch.Tensor,
                      t: float | torch.Tensor) -> torch.Tensor:
    """``z'' (B, N, n)`` of the true external dynamics ``F(z, t)``: ``dF/dz z' + dF/dt`` by one JVP."""
    tt = torch.as_tensor(t, dtype=z.dtype, device=z.device)
    _, second = torch.func.jvp(lambda zz, ts: external(zz, ts), (z, tt), (z_dot, torch.ones_like(tt)))
    return second


class TrueAcceleration(nn.Module):
    """:func:`true_acceleration` as a module's forward: ``forward(z, z_dot, t ()) -> z'' (B, N, n)``."""

    def __init__(self, external: nn.Module) -> None:
        super().__init__()
        self.external = external

    def forward(self, z: torch.Tensor, z_dot: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return true_acceleration(self.external, z, z_dot, t)


class SignalSource(nn.Module):
    """Builds :class:`BarrierSignals` each step (see the module docstring); a pure forward, the margin's
    sample history passed in and returned.

    Args:
        mode: ``oracle`` (true states and dynamics) or anything else (the observers' estimates).
        bank: the observer bank.
        external: the true external dynamics (read only in ``oracle`` mode).
        relative_degree: the barrier's (``zhat''`` is computed only for 2).
        gamma: the margin's constant.
        dt: the control step.
        use_margin: ``False`` gives a zero margin (``cbf`` mode, or a barrier without margin).
        margin_rate: ``False`` drops the margin's rates (``ControllerConfig.margin_rate``).
        held_input: the observers hold a real sensor's sample over the step: their input does not change until
            the next sample, so ``zhat''`` takes ``y' = 0`` (the derivative of the sampled observer between
            samples; the law still learns from its estimate of ``y'``).
    """

    def __init__(
        self,
        *,
        mode: str,
        bank: ObserverBank,
        external: torch.nn.Module,
        relative_degree: int,
        gamma: float,
        dt: float,
        use_margin: bool,
        margin_rate: bool,
        held_input: bool = False,
    ) -> None:
        super().__init__()
        self.held_input = held_input
        self.oracle = mode == "oracle"
        self.acceleration, self.truth = ObserverAcceleration(bank), TrueAcceleration(external)
        self.second_order = relative_degree == 2
        self.gamma = float(gamma)
        self.use_margin = use_margin and not self.oracle
        self.margin_rate = margin_rate
        self.dt = float(dt)

    @property
    def needs_history(self) -> bool:
        """Whether the signals read the margin's sample history (a margin with its sampled rates)."""
        return self.use_margin and self.margin_rate

    def forward(
        self,
        t: torch.Tensor,
        z: torch.Tensor,
        z_dot: torch.Tensor,
        y: torch.Tensor,
        y_dot: torch.Tensor | None,
        zhat: torch.Tensor,
        zhat_dot: torch.Tensor,
        ytilde: torch.Tensor,
        param_rates: dict[str, torch.Tensor] | None,
        history: MarginHistory,
    ) -> tuple[BarrierSignals, MarginHistory]:
        """The signals at sample time ``t ()`` from the true ``z, z' (B, N, n)`` (oracle only), the outputs
        ``y (B, N, p)`` with their estimated rate ``y'`` (``None`` before the second sample: then
        ``y' = C zhat'``, no innovation rate), the estimates ``zhat, zhat'``, ``ytilde (B, N, p)``, the
        learning law's parameter rates (see :func:`observer_acceleration`) and the margin's history."""
        zeros = ytilde.new_zeros(ytilde.shape[:-1])  # (B, N)
        if self.oracle:
            zdd = self.truth(z, z_dot, t) if self.second_order else None
            rate = zeros if self.margin_rate else None
            return BarrierSignals(z, z_dot, zdd, zeros, rate, rate), history
        zdd = None
        if self.second_order:
            if self.held_input:
                y_dot = torch.zeros_like(y)
            elif y_dot is None:
                y_dot = zhat_dot @ self.acceleration.bank.C.T
            zdd = self.acceleration(zhat, y, zhat_dot, y_dot, param_rates)
        if not self.use_margin:
            rate = zeros if self.margin_rate else None
            return BarrierSignals(zhat, zhat_dot, zdd, zeros, rate, rate), history
        margin = estimation_margin(ytilde, self.gamma)  # (B, N)
        if not self.margin_rate:
            return BarrierSignals(zhat, zhat_dot, zdd, margin, None, None), history
        margin_dot, margin_ddot, history = sampled_rates(margin, history, self.dt)
        return BarrierSignals(zhat, zhat_dot, zdd, margin, margin_dot, margin_ddot), history
