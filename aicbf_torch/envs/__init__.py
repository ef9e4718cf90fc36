"""Gymnasium environments of the shipped scenarios and a safety filter for any policy.

Needs gymnasium (``pip install 'aicbf-torch[gym]'``); ``import aicbf_torch`` does not import this package.
Importing it registers these environment ids:

- ``aicbf/Paper-v0``: scenario ``paper`` (positions measured);
- ``aicbf/PaperFullOutput-v0``: ``paper/full-output`` (the full state measured);
- ``aicbf/Random-v0``, ``aicbf/RandomFullOutput-v0``: the seeded ``random`` family, one member per
  ``reset(seed=S)``;
- ``aicbf/Scenario-v0``: any scenario, ``gymnasium.make("aicbf/Scenario-v0", scenario="fig11")``.

:class:`AICBFEnv` is the world (its spaces, reward and episode end: :mod:`aicbf_torch.envs.env`);
:class:`SafetyFilter` passes each action through the observers and the CLF-CBF QP
(:mod:`aicbf_torch.envs.filter`). A policy that flies straight at its destination collides in
``paper/full-output`` within 1.3 s; through the filter it does not::

    import gymnasium as gym
    import numpy as np

    import aicbf_torch.envs  # registers the environments
    from aicbf_torch.envs import SafetyFilter

    def straight_at_goal(obs, goal, kp=1.5, kv=2.5):
        # a PD law on the own state obs[:4] = [px, py, vx, vy]; it ignores the other agents
        return kp * (goal[:2] - obs[:2]) - kv * obs[2:4]

    for filtered in (False, True):
        env = gym.make("aicbf/PaperFullOutput-v0", T=2.0)
        if filtered:
            env = SafetyFilter(env, mode="aicbf")
        goal = env.unwrapped.goal
        obs, info = env.reset(seed=0)
        closest, collided, done = info["min_distance"], False, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(straight_at_goal(obs, goal))
            closest, collided = min(closest, info["min_distance"]), collided or info["collision"]
            done = terminated or truncated
        print("filtered" if filtered else "raw", f"collision: {collided}, closest: {closest:.2f} m, "
              f"t = {info['t']:.2f} s")

It prints ``raw collision: True, closest: 0.49 m, t = 1.20 s`` and ``filtered collision: False, closest:
1.55 m, t = 2.00 s``; docs/safety-filter.md has more policies and seeds.
"""

from __future__ import annotations

try:
    import gymnasium as _gymnasium
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "aicbf_torch.envs needs gymnasium: pip install 'aicbf-torch[gym]' (or pip install 'gymnasium>=1.0')"
    ) from exc

from .adapters import NoGoalCLF
from .env import DEFAULT_ACTION_BOUND, DEFAULT_COLLISION_PENALTY, AICBFEnv
from .filter import FILTER_MODES, SafetyFilter

ENV_IDS = {
    "aicbf/Paper-v0": {"scenario": "paper"},
    "aicbf/PaperFullOutput-v0": {"scenario": "paper/full-output"},
    "aicbf/Random-v0": {"scenario": "random"},
    "aicbf/RandomFullOutput-v0": {"scenario": "random/full-output"},
    "aicbf/Scenario-v0": {},
}
"""The registered ids and the :class:`AICBFEnv` arguments each fixes."""

for _env_id, _kwargs in ENV_IDS.items():
    if _env_id not in _gymnasium.registry:
        _gymnasium.register(id=_env_id, entry_point="aicbf_torch.envs.env:AICBFEnv", kwargs=dict(_kwargs))

__all__ = [
    "DEFAULT_ACTION_BOUND",
    "DEFAULT_COLLISION_PENALTY",
    "ENV_IDS",
    "FILTER_MODES",
    "AICBFEnv",
    "NoGoalCLF",
    "SafetyFilter",
]
