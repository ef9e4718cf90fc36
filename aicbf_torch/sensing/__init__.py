"""The sensor model: noise, sample rate, delay and dropouts of what the controller reads."""

from .config import SensorConfig
from .sensor import Reading, Sensor, stream_seed

__all__ = ["Reading", "Sensor", "SensorConfig", "stream_seed"]
