"""A scenario's whole config as TOML, one ``# doc`` line per key (what ``aicbf config SCENARIO`` prints).

The keys are the dotted keys ``--set`` and a sweep file's ``[base]`` take (``"law.alpha" = 5.0``), quoted
so that TOML keeps them as one key; the doc lines come from the ``Attributes:`` sections of the config
dataclasses' docstrings. A setting that is unset (``None``, which TOML cannot write) is printed commented
out. Pasted into a sweep file's ``[base]`` table, the printed keys reproduce the scenario exactly.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import re
import typing
from typing import Any

from .coerce import describe
from .config import ScenarioConfig

UNDOCUMENTED = "(undocumented)"
"""The doc line of a field that its dataclass's ``Attributes:`` section does not describe."""

_ROLES = re.compile(r":(?:class|func|meth|mod|data|attr|obj):`~?([^`]+)`")


def _plain(text: str) -> str:
    """Docstring markup made readable on one line: ``x`` -> `x`, :class:`~a.B` -> B."""
    text = _ROLES.sub(lambda m: m.group(1).rsplit(".", 1)[-1], text)
    return " ".join(text.replace("``", "`").split())


def field_docs(cls: type) -> dict[str, str]:
    """The one-line doc of each field named in ``cls``'s ``Attributes:`` docstring section, or in a base
    class's (a subclass documents what it adds; the fields it inherits keep their base class's docs).

    An entry ``a, b: text`` documents both ``a`` and ``b``; continuation lines are joined.
    """
    inherited: dict[str, str] = {}
    for base in reversed(cls.__mro__[1:]):
        if base is not object and base.__doc__:
            inherited.update(_own_field_docs(base))
    return {**inherited, **_own_field_docs(cls)}


def _own_field_docs(cls: type) -> dict[str, str]:
    """The docs of the fields of ``cls``'s own ``Attributes:`` section (:func:`field_docs`)."""
    lines = inspect.cleandoc(cls.__doc__ or "").splitlines()
    docs: dict[str, list[str]] = {}
    current: list[str] = []
    inside = False
    for line in lines:
        if line.strip() == "Attributes:":
            inside = True
            continue
        if not inside:
            continue
        if line and not line.startswith(" "):
            break  # the next section
        indent = len(line) - len(line.lstrip())
        name, sep, rest = line.strip().partition(":")
        if indent <= 4 and sep and re.fullmatch(r"[A-Za-z_]\w*(, *[A-Za-z_]\w*)*", name):
            current = [rest.strip()]
            for key in name.split(","):
                docs[key.strip()] = current
        elif line.strip() and current:
            current.append(line.strip())
    return {key: _plain(" ".join(parts)) for key, parts in docs.items()}


def _toml_value(value: Any) -> str:
    """``value`` as a TOML value (strings, numbers, booleans, arrays, inline tables)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {value!r} as TOML")


def setting_lines(cfg: Any, prefix: str = "") -> list[tuple[str, Any, str, str]]:
    """``(dotted key, value, doc, kind)`` for every setting of the config dataclass ``cfg``, sections last."""
    docs = field_docs(type(cfg))
    hints = typing.get_type_hints(type(cfg))
    leaves, sections = [], []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        key = prefix + f.name
        if dataclasses.is_dataclass(value):
            sections.append(setting_lines(value, key + "."))
        else:
            leaves.append((key, value, docs.get(f.name, UNDOCUMENTED), describe(hints[f.name])))
    return leaves + [line for section in sections for line in section]


def config_toml(cfg: ScenarioConfig) -> str:
    """``cfg`` as a TOML ``[base]`` table: a ``# doc (kind)`` line above every ``"dotted.key" = value``.

    The table parses with ``tomllib``; ``get_scenario(cfg.name, **parsed["base"])`` equals ``cfg``.
    """
    out = [
        f"# The settings of scenario {cfg.name!r}: {cfg.description}" if cfg.description else
        f"# The settings of scenario {cfg.name!r}.",
        "# Every key works as `--set KEY=VALUE` (without the quotes) and in a sweep file's [base] table;",
        "# unset settings are commented out.",
        "[base]",
    ]
    section = ""
    for key, value, doc, kind in setting_lines(cfg):
        head = key.rpartition(".")[0]
        if head != section:
            section = head
            out += ["", f"# --- {section} ---"]
        out.append(f"# {doc} ({kind})")
        quoted = json.dumps(key) if "." in key else key
        out.append(f"# {quoted} =   # unset" if value is None else f"{quoted} = {_toml_value(value)}")
    return "\n".join(out) + "\n"


__all__ = ["UNDOCUMENTED", "config_toml", "field_docs", "setting_lines"]
