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
    sample of a finite difference); the laws then skip that step. Given the samples' ``stamp``
    (when each held sample was taken, ``(B, N)``, from a :class:`~aicbf_torch.sensing.Sensor`), the
    differences run over the samples' own times and the estimate is held between samples.
    """

    def __init__(self, dt: float) -> None:
        if not dt > 0:
            raise ConfigError(f"dt must be > 0, got {dt}")
        self.dt = float(dt)

    def reset(self) -> None:
        """Forget past samples."""

    def update(self, y: torch.Tensor, y_dot_true: torch.Tensor | None = None,
               stamp: torch.Tensor | None = None) -> torch.Tensor | None:
        raise NotImplementedError

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {}


class SampleDifferences:
    """The backward difference of held samples over their own times: ``(y_j - y_{j-1}) / (t_j - t_{j-1})``,
    per entry, updated where a new sample arrived and held between samples."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._y: torch.Tensor | None = None
        self._stamp: torch.Tensor | None = None
        self.rate: torch.Tensor | None = None  # (B, N, p)
        self._known: torch.Tensor | None = None  # (B, N) bool: a difference exists
        self.span: torch.Tensor | None = None  # (B, N): the last difference's time span [s]

    def update(self, y: torch.Tensor, stamp: torch.Tensor) -> torch.Tensor | None:
        """``(B, N)`` bool: where a new difference was formed at this call (``None`` at the first sample)."""
        if self._y is None:
            self._y, self._stamp = y.detach().clone(), stamp.clone()
            self.rate = torch.zeros_like(y)
            self.span = torch.ones_like(stamp)
            self._known = torch.zeros_like(stamp, dtype=torch.bool)
            return None
        new = stamp > self._stamp
        span = torch.where(new, stamp - self._stamp, self.span)
        rate = (y - self._y) / span.unsqueeze(-1)
        self.rate = torch.where(new.unsqueeze(-1), rate, self.rate)
        self.span = span
        self._known |= new
        self._y = torch.where(new.unsqueeze(-1), y, self._y)
        self._stamp = torch.where(new, stamp, self._stamp)
        return new

    @property
    def complete(self) -> bool:
        """Whether every entry has a difference."""
        return self._known is not None and bool(self._known.all())

    @property
    def known(self) -> torch.Tensor | None:
        """``(B, N)`` bool: the entries that have a difference (``None`` before the first sample)."""
        return self._known


@DERIVATIVES.register("finite_difference")
class FiniteDifference(OutputDerivative):
    """Backward difference ``(y_k - y_{k-1}) / dt`` (the default)."""

    def __init__(self, dt: float) -> None:
        super().__init__(dt)
        self._previous: torch.Tensor | None = None
        self._samples = SampleDifferences()

    def reset(self) -> None:
        self._previous = None
        self._samples.reset()

    def update(self, y: torch.Tensor, y_dot_true: torch.Tensor | None = None,
               stamp: torch.Tensor | None = None) -> torch.Tensor | None:
        if stamp is not None:
            self._samples.update(y, stamp)
            return self._samples.rate if self._samples.complete else None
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
        self._samples = SampleDifferences()

    def reset(self) -> None:
        self._previous = self._estimate = None
        self._samples.reset()

    def update(self, y: torch.Tensor, y_dot_true: torch.Tensor | None = None,
               stamp: torch.Tensor | None = None) -> torch.Tensor | None:
        if stamp is not None:
            new = self._samples.update(y, stamp)
            if new is None or not self._samples.complete:
                return None
            if self._estimate is None:
                self._estimate = self._samples.rate.clone()
            else:
                gain = (1.0 - torch.exp(-self._samples.span / self.tau)).unsqueeze(-1)  # over the sample's own span
                step = torch.where(new.unsqueeze(-1), gain * (self._samples.rate - self._estimate), 0.0)
                self._estimate = self._estimate + step
            return self._estimate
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

    def update(self, y: torch.Tensor, y_dot_true: torch.Tensor | None = None,
               stamp: torch.Tensor | None = None) -> torch.Tensor | None:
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
