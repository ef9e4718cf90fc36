"""Strict JSON: non-finite numbers become ``null`` so every file the toolkit writes parses anywhere."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any


def json_clean(value: Any) -> Any:
    """``value`` with non-finite floats replaced by ``None`` (strict JSON), tuples as lists, keys as strings."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): json_clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_clean(v) for v in value]
    return value


def dumps(value: Any, **options: Any) -> str:
    """:func:`json.dumps` of :func:`json_clean` ``(value)`` with ``allow_nan=False``."""
    return json.dumps(json_clean(value), allow_nan=False, **options)
