"""Settings of the sensor through which the controller reads the external agents' outputs."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..exceptions import ConfigError


def _number(name: str, value: object, *, low: float, high: float = math.inf, closed_high: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"sensor.{name} must be a finite number, got {value!r}")
    if value < low or value > high or (value == high and not closed_high):
        upper = f" and {'<=' if closed_high else '<'} {high:g}" if math.isfinite(high) else ""
        raise ConfigError(f"sensor.{name} must be >= {low:g}{upper}, got {value!r}")
    return float(value)


@dataclass
class SensorConfig:
    """The sensor model (:class:`~aicbf_torch.sensing.Sensor`). The defaults are the perfect sensor: every
    control step, exact, undelayed.

    Attributes:
        sigma: standard deviation of the Gaussian noise on each output channel of ``y = C z``, in the
            channel's unit (m for positions, m/s for velocities): one number for every channel, or one per
            channel (0: no noise).
        rate: samples per second [Hz]; unset: one sample every control step. ``1 / rate`` must be a whole
            number of control steps; between samples the controller holds the last sample.
        delay: time [s] from taking a sample to the controller receiving it, a whole number of control steps.
        dropout: probability that a sample of one agent is lost (the controller keeps the last one it got).
        seed: seeds the noise and the dropouts, with the scenario's seed (each scenario its own stream).
    """

    sigma: float | list[float] = 0.0
    rate: float | None = None
    delay: float = 0.0
    dropout: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        values = self.sigma if isinstance(self.sigma, (list, tuple)) else [self.sigma]
        if not values:
            raise ConfigError("sensor.sigma is an empty list; give one number, or one per output channel")
        sigmas = [_number("sigma", v, low=0.0) for v in values]
        self.sigma = sigmas if isinstance(self.sigma, (list, tuple)) else sigmas[0]
        if self.rate is not None:
            self.rate = _number("rate", self.rate, low=0.0)
            if self.rate == 0:
                raise ConfigError("sensor.rate must be > 0 Hz; leave it unset for one sample every control step")
        self.delay = _number("delay", self.delay, low=0.0)
        self.dropout = _number("dropout", self.dropout, low=0.0, high=1.0)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"sensor.seed must be a non-negative integer, got {self.seed!r}")

    @property
    def sigmas(self) -> list[float]:
        """``sigma`` as a list (one entry, or one per channel)."""
        return list(self.sigma) if isinstance(self.sigma, list) else [float(self.sigma)]

    @property
    def perfect(self) -> bool:
        """No noise, a sample every control step, no delay, no dropout: the controller reads ``C z`` exactly."""
        return not any(self.sigmas) and self.rate is None and self.delay == 0 and self.dropout == 0

    def steps(self, dt: float) -> tuple[int, int]:
        """``(every, delay)`` in control steps of ``dt`` seconds: a sample every ``every`` steps, received
        ``delay`` steps after it was taken.

        Raises:
            ConfigError: ``1 / rate`` or ``delay`` is not a whole number of control steps, or the rate exceeds
                the control rate.
        """
        every = 1
        if self.rate is not None:
            ratio = 1.0 / (self.rate * dt)
            every = int(round(ratio))
            if every < 1 or abs(ratio - every) > 1e-6 * max(1.0, ratio):
                nearby = sorted({1.0 / (dt * k) for k in (max(1, math.floor(ratio)), max(1, math.ceil(ratio)))})
                raise ConfigError(
                    f"sensor.rate = {self.rate:g} Hz does not fit the control step dt = {dt:g} s: the sensor's period "
                    f"must be a whole number of control steps (at most the control rate {1 / dt:g} Hz); e.g. "
                    + " or ".join(f"{r:g} Hz" for r in nearby)
                )
        ratio = self.delay / dt
        delay = int(round(ratio))
        if abs(ratio - delay) > 1e-6 * max(1.0, ratio):
            raise ConfigError(f"sensor.delay = {self.delay:g} s is not a whole number of control steps of "
                              f"dt = {dt:g} s; use {math.floor(ratio) * dt:g} or {math.ceil(ratio) * dt:g}")
        return every, delay

    def check_channels(self, p: int) -> None:
        """Raise unless ``sigma`` gives one number or exactly ``p`` (the outputs' channels)."""
        if isinstance(self.sigma, list) and len(self.sigma) not in (1, p):
            raise ConfigError(f"sensor.sigma lists {len(self.sigma)} values; the outputs y = C z have {p} channels: "
                              f"give one number or {p}")

    def describe(self) -> str:
        """One line for tables and captions, e.g. ``sigma 0.02, 20 Hz, delay 0.05 s, dropout 5 %``;
        ``perfect sensor`` for the defaults."""
        if self.perfect:
            return "perfect sensor"
        sig = self.sigma if isinstance(self.sigma, list) else [self.sigma]
        parts = ["sigma " + "/".join(f"{s:g}" for s in sig)]
        parts.append(f"{self.rate:g} Hz" if self.rate is not None else "every step")
        if self.delay:
            parts.append(f"delay {self.delay:g} s")
        if self.dropout:
            parts.append(f"dropout {100 * self.dropout:g} %")
        return ", ".join(parts)
