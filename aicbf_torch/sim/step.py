"""The closed loop's step as two modules, each run eagerly or compiled: the control half and the plant.

Between two samples the input ``u`` and the learned weights are held, and the local agent, the
external agents and the observers are integrated jointly (the observers see the continuous output
``C z(t)``). :class:`Plant` holds the three modules; its ``forward`` is that step, written once for
any local model, external dynamics and observer network.

:class:`ControlHalf` is the other half, everything before the QP. Both forwards depend only on their
inputs and the modules' tensors and settings, so with ``ScenarioConfig.compile`` the closed loop runs
them through :func:`aicbf_torch.compiling.compiled` (one compile per structure and process).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import torch
from torch import nn

from ..barriers.base import Barrier
from ..barriers.margin import estimation_margin
from ..control.rows import RowsAndCLF
from ..laws.base import LawStepResult, ObserverLaw, law_view
from ..observers.bank import ObserverBank
from .integrators import INTEGRATORS
from .metrics import distances_inside
from .signals import MarginHistory, SignalSource


class Plant(nn.Module):
    """Local agent, external agents and observers: ``forward`` is one held-input integration step.

    Args:
        local: the local model, ``local(x (B, n), u (B, m)) -> x' (B, n)``.
        external: the external dynamics, ``external(z (B, N, n), t) -> z' (B, N, n)``.
        bank: the observer bank (its :meth:`~ObserverBank.field`).
        integrator: a name in :data:`~aicbf_torch.sim.integrators.INTEGRATORS`.
        dt: the step.
    """

    def __init__(self, local: nn.Module, external: nn.Module, bank: ObserverBank, integrator: str, dt: float) -> None:
        super().__init__()
        self.local, self.external, self.bank = local, external, bank
        self.integrator = integrator
        self.step_fn = INTEGRATORS.get(integrator)
        self.takes_k1 = _accepts_k1(self.step_fn)
        self.dt = float(dt)

    def field(self, t: torch.Tensor, state: tuple[torch.Tensor, ...], u: torch.Tensor,
              y_held: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """``(x', z', zhat')`` with ``u (B, m)`` held; the observers read ``y_held (B, N, p)`` (a real sensor's
        held sample) or, when it is ``None``, the continuous output ``C z``."""
        x, z, zhat = state
        y = z @ self.bank.C.T if y_held is None else y_held
        return self.local(x, u), self.external(z, t), self.bank.field(zhat, y)

    def forward(
        self,
        x: torch.Tensor,
        z: torch.Tensor,
        zhat: torch.Tensor,
        u: torch.Tensor,
        t: torch.Tensor,
        z_dot: torch.Tensor,
        zhat_dot: torch.Tensor,
        y_held: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(x, z, zhat)`` one step ``dt`` later from ``x (B, n)``, ``z``, ``zhat (B, N, n)``, ``u (B, m)``
        and the time ``t ()``; ``z_dot`` and ``zhat_dot`` are this sample's rates (the first stage);
        ``y_held (B, N, p)`` the sample the observers hold over the step (``None``: the continuous ``C z``)."""
        k1 = (self.local(x, u), z_dot, zhat_dot) if self.takes_k1 else None

        def fn(tt: torch.Tensor, state: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
            return self.field(tt, state, u, y_held)

        if self.takes_k1:
            return self.step_fn(fn, t, (x, z, zhat), self.dt, k1=k1)
        return self.step_fn(fn, t, (x, z, zhat), self.dt)


class PlantWithInside(nn.Module):
    """:class:`Plant`'s step followed by the least true pair distance inside it
    (:func:`~aicbf_torch.sim.metrics.distances_inside`), so that both run in one graph when compiled.

    ``forward(x, z, zhat, u, t, t_next, z_dot, zhat_dot, y_held) -> (x_next, z_next, zhat_next, inside (B, N))``
    with ``t`` and ``t_next`` the times of the step's start and end (0-d tensors).

    Args:
        plant: the :class:`Plant`.
        position_indices: the position entries of the local and external states.
    """

    def __init__(self, plant: Plant, position_indices: list[int]) -> None:
        super().__init__()
        self.plant = plant
        self.position_indices = list(position_indices)

    def forward(self, x: torch.Tensor, z: torch.Tensor, zhat: torch.Tensor, u: torch.Tensor, t: torch.Tensor,
                t_next: torch.Tensor, z_dot: torch.Tensor, zhat_dot: torch.Tensor,
                y_held: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        plant, pos = self.plant, self.position_indices
        x_next, z_next, zhat_next = plant(x, z, zhat, u, t, z_dot, zhat_dot, y_held)
        inside = distances_inside(x[:, pos], x_next[:, pos], plant.local(x, u)[:, pos], plant.local(x_next, u)[:, pos],
                                  z[..., pos], z_next[..., pos], z_dot[..., pos],
                                  plant.external(z_next, t_next)[..., pos], plant.dt)
        return x_next, z_next, zhat_next, inside


def _accepts_k1(step_fn: Callable) -> bool:
    try:
        return "k1" in inspect.signature(step_fn).parameters
    except (TypeError, ValueError):
        return False


def true_pair_values(barrier: Barrier, x: torch.Tensor, z: torch.Tensor,
                     position: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(h_true, distance)``, each ``(B, N)``: the safety barrier on the true states with no margin, and the
    true position distance of every (local, external) pair, from ``x (B, n)`` and ``z (B, N, n)``."""
    h_true = barrier.values(x, z, x.new_zeros(z.shape[:2]))
    return h_true, torch.linalg.vector_norm(x[:, None, position] - z[..., position], dim=-1)


class ControlHalf(nn.Module):
    """One sample's torch work before the QP, in the estimate and oracle modes: the learning law's step,
    the observers' rates, the barrier signals, the rows with the CLF terms, the nominal input and the
    true-state quantities the metrics read.

    ``forward(x, z, z_dot, y, y_dot, t, history) -> (dict of tensors, the margin's new history)``; it
    updates the bank's learned parameters in place (the law's step) and depends otherwise only on its
    inputs and the modules' tensors, so it runs eagerly or compiled.

    Args:
        bank: the observer bank.
        law: the learning law (``None``: no learning).
        signals: the :class:`~aicbf_torch.sim.signals.SignalSource`.
        rows: the controller's :class:`~aicbf_torch.control.rows.RowsAndCLF`.
        nominal: the nominal controller.
        safety_barrier: the barrier on true states, no margin (``h_true``).
        position_indices: the local state's position entries.
        needs_rates: whether the rows read the law's parameter rates.
        optimizer_step: run the law as ``law.step`` (an Optimizer step, hooks included) instead of its
            :meth:`~aicbf_torch.laws.base.ObserverLaw.update`.
    """

    def __init__(self, *, bank: ObserverBank, law: ObserverLaw | None, signals: SignalSource, rows: RowsAndCLF,
                 nominal: nn.Module, safety_barrier: Barrier, position_indices: list[int], needs_rates: bool,
                 optimizer_step: bool) -> None:
        super().__init__()
        self.bank, self.signals, self.rows, self.nominal = bank, signals, rows, nominal
        self.law = law
        self.core = law  # law_view(law) for a compiled step (see use_view)
        self.learning = law is not None
        self.safety_barrier = safety_barrier
        self.position_indices = list(position_indices)
        self.needs_rates = needs_rates
        self.optimizer_step = optimizer_step

    def use_view(self) -> None:
        """Run the law's update through :func:`~aicbf_torch.laws.base.law_view` (what a compiled forward
        needs; the same update on the same attributes)."""
        if self.law is not None:
            self.core = law_view(self.law)

    def _law_step(self, y: torch.Tensor, y_dot: torch.Tensor | None) -> tuple[LawStepResult | None, dict | None]:
        if not self.learning:
            return None, None
        law = self.core
        learned = law.trainable() if self.needs_rates else []
        before = [q.clone() for _, q in learned]
        if self.optimizer_step or y_dot is None:
            result = self.law.step(y=y, y_dot=y_dot, check=False)
        else:
            J0, J, iterations, rates = self.core.update(y, y_dot)
            result = LawStepResult(J0, J, iterations, rates=rates)
        if not self.needs_rates:
            return result, None
        dt = law.param_groups[0]["dt"]
        return result, {name: (q - b) / dt for (name, q), b in zip(law.trainable(), before, strict=True)}

    def forward(self, x: torch.Tensor, z: torch.Tensor, z_dot: torch.Tensor, y: torch.Tensor,
                y_dot: torch.Tensor | None, t: torch.Tensor, history: MarginHistory) -> tuple[dict, MarginHistory]:
        bank = self.bank
        law_result, param_rates = self._law_step(y, y_dot)
        zhat_dot = law_result.rates if law_result is not None and law_result.rates is not None else None
        if zhat_dot is None:
            zhat_dot = bank.rates(bank.zhat, y)  # (B, N, n)
        zhat = bank.zhat.clone()
        ytilde = y - zhat @ bank.C.T  # (B, N, p)
        s, history = self.signals(t, z, z_dot, y, y_dot, zhat, zhat_dot, ytilde, param_rates, history)
        row_tensors = self.rows(x, s.zhat, s.zhat_dot, s.zhat_ddot, s.margin, s.margin_dot, s.margin_ddot)
        margin = estimation_margin(ytilde, self.signals.gamma)  # (B, N)
        h_true, distance = true_pair_values(self.safety_barrier, x, z, self.position_indices)
        out = dict(
            zhat=zhat,
            zhat_dot=zhat_dot,
            margin=margin,
            rows=row_tensors,
            u_nom=self.nominal(x),
            h_true=h_true,
            distance=distance,
            objective=law_result.objective_before if law_result is not None else torch.zeros_like(margin),
        )
        return out, history


__all__ = ["ControlHalf", "Plant", "PlantWithInside", "true_pair_values"]
