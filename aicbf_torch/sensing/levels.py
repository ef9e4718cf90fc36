"""Named sensors for the Monte Carlo's sensor tables (``aicbf montecarlo FAMILY --sensors ...``)."""

from __future__ import annotations

from typing import Any

from ..exceptions import ConfigError

SENSOR_LEVELS: dict[str, dict[str, Any]] = {
    "perfect": {},
    "1mm": {"sensor.sigma": 0.001},
    "5mm": {"sensor.sigma": 0.005},
    "20mm-20hz": {"sensor.sigma": 0.02, "sensor.rate": 20.0, "sensor.delay": 0.05, "sensor.dropout": 0.05},
    "50mm-10hz": {"sensor.sigma": 0.05, "sensor.rate": 10.0},
}
"""Sensor presets by name: ``perfect`` (the default), ``1mm`` (a motion-capture system at 100 Hz), ``5mm`` (at
100 Hz), ``20mm-20hz`` (RTK GPS or UWB: 20 Hz, 50 ms delay, 5 % of the samples lost) and ``50mm-10hz``
(onboard vision at 10 Hz)."""


def sensor_level(name: str) -> dict[str, Any]:
    """The settings of a named sensor, or :class:`ConfigError` listing the names."""
    try:
        return dict(SENSOR_LEVELS[name])
    except KeyError:
        raise ConfigError(f"unknown sensor {name!r}; valid: {', '.join(SENSOR_LEVELS)}") from None
