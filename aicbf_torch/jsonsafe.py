"""Strict JSON: non-finite numbers become ``null`` so every file the toolkit writes parses anywhere."""

from __future__ import annotations

import json
import math
from typing import Any


def finite_json(value: Any) -> Any:
    """``value`` with every NaN or infinite float replaced by ``None`` (dicts, lists and tuples walked)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    return value


def dumps(value: Any, **options: Any) -> str:
    """:func:`json.dumps` of :func:`finite_json` ``(value)`` with ``allow_nan=False``."""
    return json.dumps(finite_json(value), allow_nan=False, **options)
