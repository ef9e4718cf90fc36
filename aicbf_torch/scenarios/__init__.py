"""Scenarios: the config dataclasses and the registry of shipped scenarios."""

from .config import MODES, ExternalConfig, ScenarioConfig, parse_value
from .library import SCENARIOS, fig11, get_scenario, paper, paper_same_goal, paper_static, random_scenario

__all__ = [
    "MODES",
    "SCENARIOS",
    "ExternalConfig",
    "ScenarioConfig",
    "fig11",
    "get_scenario",
    "paper",
    "paper_same_goal",
    "paper_static",
    "parse_value",
    "random_scenario",
]
