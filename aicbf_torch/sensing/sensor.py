"""The sensor: what the controller reads of the external agents' outputs ``y = C z``.

Samples are taken every ``every`` control steps (``sensor.rate``), each channel with independent Gaussian
noise of standard deviation ``sensor.sigma``; a sample of one agent is lost with probability
``sensor.dropout`` and otherwise reaches the controller ``sensor.delay`` after it was taken. The controller
holds the last sample it received and knows when it was taken (:class:`Reading`). The run starts with one
sample of the initial outputs (the fix the vehicle has when the run begins), received at once and never
lost.

Every scenario of a batch draws from its own generator, seeded by ``(sensor.seed, scenario seed, copy)``,
so a scenario's noise does not depend on the batch it runs in. The perfect sensor (the defaults) draws
nothing and hands the controller ``C z`` itself.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from .config import SensorConfig

BLOCK = 64
"""Samples drawn at once from each scenario's generator (fixed, so that the streams do not depend on it)."""


@dataclass
class Reading:
    """What the controller reads at one control step.

    Attributes:
        y: the held samples ``(B, ..., p)``.
        stamp: when each held sample was taken [s] ``(B, ...)``; ``None`` for the perfect sensor (taken now).
        fresh: ``(B, ...)`` bool, a sample arrived at this step; ``None`` for the perfect sensor (always).
    """

    y: torch.Tensor
    stamp: torch.Tensor | None = None
    fresh: torch.Tensor | None = None


def stream_seed(sensor_seed: int, scenario_seed: int, copy: int) -> int:
    """The seed of one scenario's noise stream, from the sensor's seed, the scenario's seed and its copy index."""
    words = np.random.SeedSequence([int(sensor_seed), int(scenario_seed), int(copy)]).generate_state(2)
    return int((int(words[0]) << 32 | int(words[1])) & ((1 << 63) - 1))


class Sensor:
    """Samples, noise, delay and dropouts of ``B`` scenarios' outputs (see the module docstring).

    Args:
        config: the sensor's settings.
        dt: the control step [s].
        seeds: one stream seed per scenario (:func:`stream_seed`).
        like: a tensor of the outputs' dtype and device.
    """

    def __init__(self, config: SensorConfig, dt: float, seeds: Sequence[int], like: torch.Tensor) -> None:
        self.config = config
        self.perfect = config.perfect
        self.every, self.delay_steps = config.steps(dt)
        self.dt = float(dt)
        self.seeds = [int(s) for s in seeds]
        self.opts = dict(dtype=like.dtype, device=like.device)
        self.sigma = torch.as_tensor(config.sigmas, **self.opts)
        self.reset()

    @property
    def batch(self) -> int:
        return len(self.seeds)

    def reset(self) -> None:
        """Forget every sample; the next :meth:`read` at step 0 takes the initial fix."""
        self._generators = [torch.Generator().manual_seed(s) for s in self.seeds]
        self._noise: torch.Tensor | None = None  # (B, BLOCK, ..., p)
        self._keep: torch.Tensor | None = None  # (B, BLOCK, ...)
        self._drawn = 0  # samples drawn into the current block
        self._pending: deque[tuple[int, float, torch.Tensor, torch.Tensor]] = deque()
        self._held: torch.Tensor | None = None
        self._stamp: torch.Tensor | None = None
        self.samples = 0  # samples taken so far (the initial fix included)

    def _draw(self, shape: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        """The next sample's standard noise ``(B, ..., p)`` and whether it is kept ``(B, ...)``."""
        if self._noise is None or self._drawn == BLOCK:
            rest, p = shape[1:-1], shape[-1]
            noise, keep = [], []
            for g in self._generators:
                noise.append(torch.randn(BLOCK, *rest, p, generator=g, dtype=torch.float64))
                keep.append(torch.rand(BLOCK, *rest, generator=g, dtype=torch.float64) >= self.config.dropout)
            self._noise = torch.stack(noise).to(**self.opts)
            self._keep = torch.stack(keep).to(self.opts["device"])
            self._drawn = 0
        j = self._drawn
        self._drawn += 1
        return self._noise[:, j], self._keep[:, j]

    def read(self, k: int, y: torch.Tensor) -> Reading:
        """What the controller reads at control step ``k`` (time ``k dt``) when the true outputs are
        ``y (B, ..., p)``."""
        if self.perfect:
            return Reading(y)
        if y.shape[0] != self.batch:
            raise ValueError(f"the sensor holds {self.batch} scenario streams, the outputs have batch {y.shape[0]}")
        t = k * self.dt
        if k == 0 or self._held is None:
            noise, _ = self._draw(tuple(y.shape))
            self._held = y + self.sigma * noise
            self._stamp = y.new_full(y.shape[:-1], t)
            self._pending.clear()
            self.samples = 1
            return Reading(self._held.clone(), self._stamp.clone(), torch.ones(y.shape[:-1], dtype=torch.bool,
                                                                               device=y.device))
        if k % self.every == 0:
            noise, keep = self._draw(tuple(y.shape))
            self._pending.append((k + self.delay_steps, t, y + self.sigma * noise, keep))
            self.samples += 1
        fresh = torch.zeros(y.shape[:-1], dtype=torch.bool, device=y.device)
        while self._pending and self._pending[0][0] <= k:
            _, taken, sample, keep = self._pending.popleft()
            self._held = torch.where(keep.unsqueeze(-1), sample, self._held)
            self._stamp = torch.where(keep, torch.full_like(self._stamp, taken), self._stamp)
            fresh |= keep
        return Reading(self._held.clone(), self._stamp.clone(), fresh)
