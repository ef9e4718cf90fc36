"""Estimators of the measured output's derivative ``y'`` ([choice], docs/paper-mapping.md)."""

from __future__ import annotations

import math

import torch

from ..exceptions import ConfigError
from ..registry import Registry

DERIVATIVES: Registry[type[OutputDerivative]] = Registry("derivative estimator")


class OutputDerivative:
    """Estimates ``y' (B, N, p)`` from samples ``y (B, N, p)`` taken every ``dt`` seconds.

    :meth:`update` returns ``None`` while no estimate is available yet (e.g. at the first
    sample of a finite difference); the laws then skip that step.
    """

    def __init__(self, dt: float) -> None:
        if not dt > 0:
            raise ConfigError(f"dt must be > 0, got {dt}")
        self.dt = float(dt)

    def reset(self) -> None:
        """Forget past samples."""

    def update(self, y: torch.Tensor, y_dot_true: torch.Tensor | None = None) -> torch.Tensor | None:
        raise NotImplementedError

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {}


@DERIVATIVES.register("finite_difference")
class FiniteDifference(OutputDerivative):
    """Backward difference ``(y_k - y_{k-1}) / dt`` (the default)."""

    def __init__(self, dt: float) -> None:
        super().__init__(dt)
        self._previous: torch.Tensor | None = None

    def reset(self) -> None:
        self._previous = None

    def update(self, y: torch.Tensor, y_dot_true: torch.Tensor | None = None) -> torch.Tensor | None:
        previous, self._previous = self._previous, y.detach().clone()
        if previous is None:
            return None
        return (y - previous) / self.dt


@DERIVATIVES.register("filtered")
class FilteredDerivative(OutputDerivative):
    """First-order filtered ("dirty") derivative: the backward difference through ``1 / (tau s + 1)``.

    ``d_k = (y_k - y_{k-1}) / dt``, ``est_k = est_{k-1} + (1 - exp(-dt / tau)) (d_k - est_{k-1})``;
    the low-pass discretised exactly, so a ramp's slope is recovered without bias.
    """

    def __init__(self, dt: float, tau: float = 0.05) -> None:
        super().__init__(dt)
        if not tau > 0:
            raise ConfigError(f"tau of the filtered derivative must be > 0, got {tau}")
        self.tau = float(tau)
        self._gain = 1.0 - math.exp(-self.dt / self.tau)
        self._previous: torch.Tensor | None = None
        self._estimate: torch.Tensor | None = None

    def reset(self) -> None:
        self._previous = self._estimate = None

    def update(self, y: torch.Tensor, y_dot_true: torch.Tensor | None = None) -> torch.Tensor | None:
        previous, self._previous = self._previous, y.detach().clone()
        if previous is None:
            return None
        difference = (y - previous) / self.dt
        if self._estimate is None:
            self._estimate = difference
        else:
            self._estimate = self._estimate + self._gain * (difference - self._estimate)
        return self._estimate


@DERIVATIVES.register("exact")
class ExactDerivative(OutputDerivative):
    """The true ``y' = C z'`` supplied by the simulator (simulation only, for ablation)."""

    def update(self, y: torch.Tensor, y_dot_true: torch.Tensor | None = None) -> torch.Tensor | None:
        if y_dot_true is None:
            raise ConfigError(
                "derivative='exact' needs the true output rate C z' from the simulator; "
                "use 'finite_difference' or 'filtered' outside simulation"
            )
        return y_dot_true


def build_derivative(name: str, dt: float, **options: float) -> OutputDerivative:
    """The derivative estimator registered as ``name``."""
    cls = DERIVATIVES.get(name)
    try:
        return cls(dt, **options)
    except TypeError as exc:
        raise ConfigError(f"bad option for derivative estimator {name!r}: {exc}") from None
