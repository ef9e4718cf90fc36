"""Seeded scenario families, a registry of a name and the factory that draws one scenario of it.

A family ``NAME`` gives the scenarios ``NAME-N`` (``N`` agents: external agents of a single-agent family,
controlled agents of a swarm family), ``NAME`` alone (its default size, where it has one) and each also
``/full-output``; ``get_scenario("NAME-N", seed=S)`` draws seed ``S``. Everything that takes a family name
(``aicbf run``, ``aicbf montecarlo``, sweeps, the gymnasium environment) reads this registry, so a family
registered by a user with :func:`register_family` works everywhere the shipped ones do.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ..exceptions import ConfigError
from ..registry import Registry


@dataclass(frozen=True)
class Family:
    """A seeded scenario family.

    Attributes:
        name: the family's name (``random``, ``swarm-circle`` ...).
        build: ``build(n, seed, full_output)`` -> the scenario's config (a
            :class:`~aicbf_torch.scenarios.config.ScenarioConfig`, or a
            :class:`~aicbf_torch.scenarios.swarm.SwarmConfig` for a swarm family).
        description: one line for ``aicbf list``.
        default_size: the ``N`` of the bare name ``NAME`` (``None``: the name needs ``-N``).
        swarm: whether ``N`` counts controlled agents (a swarm) rather than external agents.
    """

    name: str
    build: Callable[[int, int, bool], object]
    description: str
    default_size: int | None = None
    swarm: bool = False

    def pattern(self) -> str:
        """How the family's scenarios are named, e.g. ``random-N[/full-output]``."""
        return f"{self.name}-{'M' if self.swarm else 'N'}[/full-output]"


FAMILIES: Registry[Family] = Registry("scenario family")
"""Every registered family by name (iterating gives the names)."""


def register_family(name: str, build: Callable[[int, int, bool], object], description: str, *,
                    default_size: int | None = None, swarm: bool = False) -> Family:
    """Register a seeded family (see :class:`Family`); its scenarios are then named ``NAME-N[/full-output]``."""
    if not name or "/" in name or name[-1].isdigit():
        raise ConfigError(f"a family name must be non-empty, without '/' and not end in a digit, got {name!r}")
    family = Family(name, build, description, default_size, swarm)
    FAMILIES.add(name, family)
    return family


def parse_family(name: str) -> tuple[Family, int, bool] | None:
    """``(family, N, full_output)`` of a family scenario name, or ``None`` where ``name`` names no family.

    The longest registered family name that fits wins (``swarm-random-8`` is ``swarm-random``, not ``random``)."""
    base, _, suffix = name.partition("/")
    if suffix not in ("", "full-output"):
        return None
    for key in sorted(FAMILIES, key=len, reverse=True):
        family = FAMILIES.get(key)
        if base == key and family.default_size is not None:
            return family, family.default_size, suffix == "full-output"
        prefix = key + "-"
        tail = base[len(prefix):]
        if base.startswith(prefix) and tail.isdigit() and int(tail) >= 1:
            return family, int(tail), suffix == "full-output"
    return None


def require_family(name: str) -> tuple[Family, int, bool]:
    """:func:`parse_family` of ``name``, or a :class:`ConfigError` listing the registered families."""
    parsed = parse_family(name)
    if parsed is None:
        raise ConfigError(f"{name!r} is not a seeded family; use one of {family_patterns()}")
    return parsed


def family_patterns() -> str:
    """The registered families' name patterns, for messages: ``random-N[/full-output], ...``."""
    return ", ".join(FAMILIES.get(key).pattern() for key in FAMILIES.in_order())


__all__ = ["FAMILIES", "Family", "family_patterns", "parse_family", "register_family", "require_family"]
