"""A safety filter for any policy: the policy's action becomes the QP's nominal input.

:class:`SafetyFilter` wraps an :class:`~aicbf_torch.envs.env.AICBFEnv` (directly, or through wrappers that
leave actions alone, such as those ``gymnasium.make`` adds). Each step runs what the simulator's loop
(:func:`aicbf_torch.sim.closed_loop.run_simulation`) runs, with the policy's action in place of the
nominal controller's input:

1. the measured outputs ``y = C z`` and their derivative estimate;
2. the observers' online learning law and rates, the barrier signals and rows
   (:class:`~aicbf_torch.sim.step.ControlHalf`; in the robust modes the robust rows,
   :class:`~aicbf_torch.sim.robust.RobustSource`);
3. the controller's QP (:meth:`~aicbf_torch.control.SafetyController.solve`) with ``u_nom`` = the action,
   inside the environment's action box;
4. the environment's step with the safe input, the observers integrated jointly with the world
   (:meth:`~aicbf_torch.envs.env.AICBFEnv.carry_observers`).

The barrier rows read the measured outputs and the observers' estimates only. The true states enter
the filter's step in the ``oracle`` mode (its rows are on the truth) and in the true-state quantities the
control half reports and the filter ignores (``h_true``, the true distances); the environment's ``info``
reports the true distances.
"""

from __future__ import annotations

import copy
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch

from ..exceptions import ConfigError, MeasurementError, ShapeError
from ..observers.bank import ObserverBank
from ..sim.closed_loop import LoopParts, Simulation, build_simulation, control_step, prepare, read_outputs
from .adapters import drop_goal_row
from .env import AICBFEnv

FILTER_MODES = ("aicbf", "raicbf", "cbf", "rcbf", "oracle")
"""The scenario modes a filter runs (:data:`aicbf_torch.scenarios.MODES` but ``none``): ``aicbf`` the
barrier on the estimates with the estimation margin, ``raicbf`` the robust rows with the learned model and
online error bounds, ``cbf`` the barrier on the estimates without margin, ``rcbf`` the robust rows with fixed
bounds, ``oracle`` the barrier on the true states (a reference no estimator can beat)."""


class SafetyFilter(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray], gym.utils.RecordConstructorArgs):
    """Pass every action through the observers and the CLF-CBF QP (see the module docstring).

    Args:
        env: an :class:`AICBFEnv`, possibly inside wrappers that do not change actions.
        mode: one of :data:`FILTER_MODES` (default ``aicbf``).
        goal_clf: keep the scenario's CLF row, which also pulls the input toward the destination (the
            simulator's QP exactly); by default the row is inert (:mod:`aicbf_torch.envs.adapters`), so the
            filter changes an action only where the barrier rows or the input box demand it.
        bank: a trained observer bank (e.g. :func:`aicbf_torch.load_observer`) whose weights start every
            episode (a copy learns online; ``bank`` itself is not changed); default the scenario's observers.

    Each episode starts the observers afresh from the scenario's initial estimates and weights, so
    ``reset(seed=S)`` is reproducible. ``info`` of :meth:`step` adds to the environment's: ``qp_status``
    (``optimal``, ``cbf_relaxed`` or ``failed_fallback``), ``delta`` (the CLF slack; 0 without
    ``goal_clf``), ``action_raw`` (the policy's action, float64), ``action_filtered`` (the input applied,
    the action space's dtype) and ``estimation_error`` ``(N,)``, the norm of each observer's full-state error
    ``|zhat_i - z_i|`` (also in :meth:`reset`'s ``info``).
    """

    def __init__(self, env: gym.Env, mode: str = "aicbf", *, goal_clf: bool = False,
                 bank: ObserverBank | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, mode=mode, goal_clf=goal_clf, bank=bank)
        gym.Wrapper.__init__(self, env)
        if not isinstance(env.unwrapped, AICBFEnv):
            raise ConfigError(f"SafetyFilter wraps an AICBFEnv (e.g. gymnasium.make('aicbf/Paper-v0')), got "
                              f"{type(env.unwrapped).__name__}")
        if mode not in FILTER_MODES:
            raise ConfigError(f"mode {mode!r} is not a filter mode; valid: {', '.join(FILTER_MODES)} "
                              "(mode 'none' would not filter: leave the SafetyFilter out)")
        if bank is not None and not isinstance(bank, ObserverBank):
            raise ConfigError(f"bank must be an ObserverBank (e.g. from aicbf_torch.load_observer), got "
                              f"{type(bank).__name__}")
        self.mode = mode
        self.goal_clf = bool(goal_clf)
        self._start_bank = bank
        self.simulation: Simulation | None = None
        self._parts: LoopParts | None = None
        self._history: tuple = (None, None)

    @property
    def world(self) -> AICBFEnv:
        """The wrapped :class:`AICBFEnv`."""
        return cast(AICBFEnv, self.env.unwrapped)

    @property
    def qp_counters(self) -> dict[str, int]:
        """The episode's QP counts so far (steps, relaxed steps, failures; see ``ControllerCounters``)."""
        return {} if self.simulation is None else self.simulation.controller.summary()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        cfg = self.world.config.replace(mode=self.mode)
        bank = copy.deepcopy(self._start_bank) if self._start_bank is not None else None
        sim = build_simulation(cfg, bank=bank)
        if not self.goal_clf:
            drop_goal_row(sim.controller)
        self.simulation, self._parts = sim, prepare(sim)
        self._history = (None, None)
        self._k = 0
        info["estimation_error"] = self._estimation_error()
        return obs, info

    @torch.no_grad()
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self.simulation is None:
            raise ConfigError("the safety filter has no episode yet: call reset() before step()")
        sim, parts, world = self.simulation, self._parts, self.world
        bank = sim.bank
        raw = self._raw_action(action)
        x, z = world.true_state()
        tt = torch.tensor(world.t, dtype=x.dtype, device=x.device)
        CT = bank.C.T
        z_dot = world.simulation.external(z, tt)
        reading, y_dot = read_outputs(sim, self._k, world.measurement(), z_dot @ CT)  # through the scenario's sensor
        y = reading.y
        u_nom = torch.as_tensor(raw, dtype=x.dtype, device=x.device).unsqueeze(0)  # (1, m)
        step, self._history = control_step(sim, parts, x, z, z_dot, y, y_dot, tt, self._history, u_nom=u_nom,
                                           reading=reading, k=self._k)
        self._k += 1
        result, zhat_dot = step.result, step.zhat_dot
        space = self.action_space
        applied = np.clip(result.u[0].cpu().numpy(), space.low, space.high).astype(space.dtype)
        world.carry_observers(bank, zhat_dot, None if reading.stamp is None else y)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        info.update(
            qp_status=str(result.status[0]),
            delta=float(result.delta[0]),
            action_raw=raw,
            action_filtered=applied.copy(),
            estimation_error=self._estimation_error(),
        )
        return obs, reward, terminated, truncated, info

    def _raw_action(self, action: np.ndarray) -> np.ndarray:
        m = self.action_space.shape[0]
        a = np.array(action, dtype=np.float64)
        if a.shape != (m,):
            raise ShapeError(f"action has shape {a.shape}, expected ({m},): one value per input of the local agent")
        if not np.all(np.isfinite(a)):
            raise MeasurementError(f"action {a.tolist()} holds NaN or Inf; give finite inputs")
        return a

    def _estimation_error(self) -> np.ndarray:
        """``|zhat_i - z_i|`` ``(N,)`` of the observers against the true external states."""
        _, z = self.world.true_state()
        return torch.linalg.vector_norm(self.simulation.bank.zhat - z, dim=-1)[0].cpu().numpy()


__all__ = ["FILTER_MODES", "SafetyFilter"]
