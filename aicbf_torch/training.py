"""Train observers by running a scenario, save them as a checkpoint (:mod:`aicbf_torch.checkpoints`), and
warm-start later runs from the file."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

from torch import nn

from .checkpoints.observer import law_to_dict, load_into, save_observer
from .exceptions import ConfigError
from .observers.bank import ObserverBank


def _scenario(config: Any, overrides: dict[str, Any] | None):
    from .scenarios import ScenarioConfig, get_scenario

    if isinstance(config, str):
        return get_scenario(config, **(overrides or {}))
    if not isinstance(config, ScenarioConfig):
        raise ConfigError(f"give a scenario name or a ScenarioConfig, got {type(config).__name__}")
    return config.with_overrides(overrides) if overrides else config


def train_observer(
    config: Any,
    out_path: str | os.PathLike,
    *,
    overrides: dict[str, Any] | None = None,
    network: nn.Module | None = None,
    scenario: int | None = None,
    agents: int | list[int] | None = None,
    progress: bool = False,
) -> dict:
    """Run the scenario ``config`` (closed loop, learning on) and save its trained observers.

    Args:
        config: a :class:`~aicbf_torch.scenarios.ScenarioConfig` or a scenario name (``"paper"``).
        out_path: the checkpoint to write (atomically), e.g. ``checkpoints/paper.safetensors``.
        overrides: dotted settings applied first, e.g. ``{"T": 5.0, "law.alpha": 2.0}``.
        network: a user approximator replacing ``config.observer.network``.
        scenario: save only these scenarios (see :func:`save_observer`).
        agents: save only these agents (see :func:`save_observer`).
        progress: show a progress bar.

    Returns:
        The run's summary (scenario 0, or the selected one) with the ``checkpoint`` path added.
    """
    from .sim.closed_loop import simulate

    cfg = _scenario(config, overrides)
    if getattr(cfg, "swarm", None) is not None and (scenario is not None or agents is not None):
        raise ConfigError(f"scenario {cfg.name!r} is a swarm: its checkpoint holds every agent's observers of the "
                          "others (batch B M), saved whole; drop scenario= and agents=")
    if scenario is not None and (int(scenario) != scenario or not 0 <= scenario < cfg.batch):
        raise ConfigError(f"scenario index {scenario!r} is out of range; the run has batch = {cfg.batch}")
    if not cfg.learning:
        warnings.warn(
            f"scenario {cfg.name!r} has learning = False: the saved observers keep their initial weights; "
            "set learning=true to train them",
            RuntimeWarning,
            stacklevel=2,
        )
    result = simulate(cfg, network=network, progress=progress)
    index = 0 if scenario is None else int(scenario)
    summaries = result.summaries if scenario is None else [result.summaries[index]]
    law = law_to_dict(cfg.law) | {"dt": cfg.dt}
    provenance = {
        "scenario": cfg.name,
        "seed": cfg.seed,
        "steps": cfg.steps,
        "T": cfg.T,
        "dt": cfg.dt,
        "mode": cfg.mode,
        "learning": cfg.learning,
        "final_metrics": summaries,
        "scenario_config": cfg.to_dict(),
        "wall_time_s": result.wall_time_s,
    }
    path = save_observer(result.bank, out_path, law_config=law, provenance=provenance, agents=agents,
                         scenario=scenario)
    return dict(result.summaries[index], checkpoint=str(path))


def warm_start_bank(config: Any, checkpoint_path: str | os.PathLike, *, module: nn.Module | None = None,
                    overrides: dict[str, Any] | None = None) -> ObserverBank:
    """The observer bank of scenario ``config`` with its weights loaded from ``checkpoint_path``.

    Built exactly as :func:`~aicbf_torch.sim.closed_loop.build_simulation` builds the cold bank
    (batch, agents, dtype, device, seed), then :func:`load_into` copies the checkpoint in, so a
    checkpoint of another architecture or other ``A, C, H`` (e.g. ``paper`` vs
    ``paper/full-output``) is refused with every mismatch listed. A checkpoint with ``B = 1``
    broadcasts to the scenario's ``batch``; a swarm's holds ``B M`` banks (every agent's of the others) and
    warm-starts a run of the same ``batch`` and agents. Pass the result as ``simulate(config, bank=bank)``; the
    simulator resets the estimates to the scenario's initial estimates and keeps the weights. The
    scenario's own law settings apply during the run.
    """
    cfg = _scenario(config, overrides)
    bank = cfg.build_observers(module=module)
    load_into(bank, checkpoint_path)
    return bank


def simulate_from_checkpoint(
    config: Any,
    checkpoint_path: str | os.PathLike,
    *,
    module: nn.Module | None = None,
    overrides: dict[str, Any] | None = None,
    barrier: Any = None,
    progress: bool = False,
):
    """Run scenario ``config`` warm-started from ``checkpoint_path``; returns the ``SimulationResult``."""
    from .sim.closed_loop import simulate

    cfg = _scenario(config, overrides)
    bank = warm_start_bank(cfg, checkpoint_path, module=module)
    return simulate(cfg, bank=bank, barrier=barrier, progress=progress)


def default_checkpoint_name(scenario: str) -> Path:
    """``checkpoints/<scenario with / as ->.safetensors``, e.g. ``checkpoints/paper-full-output.safetensors``."""
    return Path("checkpoints") / (scenario.replace("/", "-") + ".safetensors")


__all__ = ["default_checkpoint_name", "simulate_from_checkpoint", "train_observer", "warm_start_bank"]
