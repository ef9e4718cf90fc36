"""Setting values checked and coerced against the config dataclasses' field types.

A ``--set key=value`` (or a sweep entry, or ``get_scenario(name, **{key: value})``) is coerced once,
from the annotation of the field it names: an ``int`` given where a ``float`` is declared becomes
a float, a whole float where an ``int`` is declared becomes an int, a list is accepted where the
field allows one (per-agent gains ``float | list[float]``), and every number must be finite. What
cannot be coerced is refused with the key, the expected kind and the value named.
"""

from __future__ import annotations

import math
import types
import typing
from collections.abc import Sequence
from typing import Any

from ..exceptions import ConfigError

_NONE = type(None)


def describe(hint: Any) -> str:
    """A reader's name for a field type: ``a number``, ``a list of numbers``, ``true or false`` ..."""
    origin = typing.get_origin(hint)
    if hint is float:
        return "a number"
    if hint is int:
        return "an integer"
    if hint is bool:
        return "true or false"
    if hint is str:
        return "a name"
    if hint is _NONE:
        return "null"
    if hint is Any:
        return "any value"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(describe(a) for a in typing.get_args(hint))
    if origin in (list, tuple, Sequence) or origin is getattr(typing, "Sequence", None):
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        return f"a list of {_plural(describe(args[0]))}" if args else "a list"
    if origin is dict:
        return "a table (dict)"
    return getattr(hint, "__name__", str(hint))


def _plural(text: str) -> str:
    for one, many in (("a number", "numbers"), ("an integer", "integers"), ("a name", "names"),
                      ("a list of ", "lists of ")):
        if text.startswith(one):
            return many + text[len(one):]
    return text


class _Mismatch(Exception):
    pass


def _as_float(value: int | float) -> float:
    """``float(value)``; an integer too large for a float becomes ``inf`` (with its sign)."""
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def _coerce(hint: Any, value: Any) -> Any:
    origin = typing.get_origin(hint)
    if hint is Any:
        return value
    if hint is _NONE:
        if value is None:
            return None
        raise _Mismatch
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            try:
                return _coerce(arg, value)
            except _Mismatch:
                continue
        raise _Mismatch
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise _Mismatch
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(_as_float(value)):
            return float(value)
        raise _Mismatch
    if hint is int:
        if isinstance(value, bool):
            raise _Mismatch
        if isinstance(value, int):
            return value
        if isinstance(value, float) and math.isfinite(value) and value == int(value):
            return int(value)
        raise _Mismatch
    if hint is str:
        if isinstance(value, str):
            return value
        raise _Mismatch
    if origin in (list, tuple, Sequence):
        if not isinstance(value, (list, tuple)):
            raise _Mismatch
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        items = [_coerce(args[0], v) for v in value] if args else list(value)
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if isinstance(value, dict):
            return dict(value)
        raise _Mismatch
    if isinstance(hint, type):
        if isinstance(value, hint):
            return value
        raise _Mismatch
    return value


def coerce_setting(key: str, hint: Any, value: Any) -> Any:
    """``value`` coerced to the field type ``hint`` of setting ``key``, or :class:`ConfigError`.

    Example: ``coerce_setting("law.alpha", float, 2)`` is ``2.0``; ``coerce_setting("law.alpha", float,
    float("inf"))`` raises, naming the key and that the number must be finite.
    """
    try:
        return _coerce(hint, value)
    except _Mismatch:
        pass
    numbers = _numbers(value)
    note = " (numbers must be finite)" if any(not math.isfinite(v) for v in numbers) else ""
    raise ConfigError(f"setting {key!r} takes {describe(hint)}, got {value!r}{note}")


def _numbers(value: Any) -> list[float]:
    if isinstance(value, bool):
        return []
    if isinstance(value, (int, float)):
        return [_as_float(value)]
    if isinstance(value, (list, tuple)):
        return [v for item in value for v in _numbers(item)]
    return []
