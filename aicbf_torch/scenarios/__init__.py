"""Scenarios: the config dataclasses and the registry of shipped scenarios."""

from .config import MODES, PAPER_MODES, ExternalConfig, ScenarioConfig, parse_value
from .families import FAMILIES, Family, parse_family, register_family
from .library import (
    MIN_GOAL_CLEARANCE,
    SCENARIOS,
    family_of,
    fig11,
    get_scenario,
    paper,
    paper_same_goal,
    paper_static,
    random_scenario,
)

__all__ = [
    "FAMILIES",
    "MIN_GOAL_CLEARANCE",
    "PAPER_MODES",
    "family_of",
    "MODES",
    "SCENARIOS",
    "ExternalConfig",
    "Family",
    "parse_family",
    "register_family",
    "ScenarioConfig",
    "fig11",
    "get_scenario",
    "paper",
    "paper_same_goal",
    "paper_static",
    "parse_value",
    "random_scenario",
]
