"""A gymnasium environment of a shipped scenario: the local agent among the external agents.

:class:`AICBFEnv` is the world only: the local agent's model and the external agents' dynamics of a
scenario (:func:`aicbf_torch.scenarios.get_scenario`), integrated with the scenario's integrator
(RK4 by default) over one control step ``dt`` with the input held, exactly as the simulator's
:class:`~aicbf_torch.sim.step.Plant` does. No controller runs inside it: the action is the input.

Spaces (``n`` local states, ``m`` inputs, ``N`` external agents, ``p`` outputs per agent; the paper's
scenarios have ``n = 4``, ``m = 2``, ``N = 4`` and ``p = 2`` positions only or ``p = 4`` full output):

- observation ``(n + N p,)``: ``[x, y_1, ..., y_N]``, the local agent's own state ``x``
  (``[px, py, vx, vy]`` for the planar UAV) followed by the measured output ``y_i = C z_i`` of each
  external agent; unbounded.
- action ``(m,)``: the local agent's input (accelerations [m/s^2] for the planar UAV), bounded by the
  scenario's input box ``controller.u_min`` / ``controller.u_max`` where it has one, else by
  ``+-action_bound`` (default :data:`DEFAULT_ACTION_BOUND`). The box is written into the episode's
  config (:attr:`AICBFEnv.config`), so a safety filter's QP keeps its input inside the action space.
  Actions outside the box are clipped to it.

Both are numpy arrays of ``dtype`` (``float32`` by default, ``float64`` on request); inside, the
world is float64 torch with batch size 1.

Reward (an example, for a policy to learn from): the progress toward the destination over the step,
``|p_k - p_goal| - |p_{k+1} - p_goal|`` [m], minus ``collision_penalty`` on the step that ends in a
collision. An episode terminates when the local agent is within ``goal_tolerance`` of its destination
or closer than ``safety_radius`` to an external agent (true states, the scenario's settings), and is
truncated after ``T`` seconds.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ..exceptions import ConfigError, MeasurementError, ShapeError
from ..observers.bank import ObserverBank
from ..scenarios import ScenarioConfig, family_of, get_scenario
from ..sim.closed_loop import Simulation, build_simulation
from ..sim.integrators import INTEGRATORS
from ..sim.step import Plant

DEFAULT_ACTION_BOUND = 10.0
"""The input bound [m/s^2 for the planar UAV] on each side of every input when the scenario has no
input box: above the paper scenario's largest nominal and safe inputs (about 9.2)."""

DEFAULT_COLLISION_PENALTY = 10.0
"""The reward's penalty on the step that ends in a collision."""

SEED_BOUND = 2**31 - 1
"""Episode seeds a seeded family draws after the first reset lie in ``[0, SEED_BOUND)``."""


class AICBFEnv(gym.Env[np.ndarray, np.ndarray]):
    """The local agent of scenario ``scenario`` among its external agents (spaces, reward and episode end in
    the module docstring).

    ``reset(seed=S)`` of a seeded family (``random``, ``random-N``, ``maneuver``, ..., see
    :data:`aicbf_torch.scenarios.FAMILIES`) starts the scenario ``get_scenario(name, seed=S)`` (the one
    ``aicbf run NAME --seed S`` and the Monte Carlo run); a reset without a seed draws the next episode's
    seed from the environment's generator. A fixed scenario (``paper``, ``fig11``, ...) starts the same way
    every episode.

    Args:
        scenario: a scenario name (``aicbf list`` shows them), e.g. ``paper/full-output`` or ``random``.
        T: the episode's length [s] (default the scenario's ``T``).
        overrides: dotted scenario settings, as ``--set`` takes them, e.g. ``{"dt": 0.02}``.
        action_bound: the input bound where the scenario's box has none (see the module docstring).
        collision_penalty: the reward's penalty for a collision (>= 0).
        dtype: ``"float32"`` or ``"float64"``, the observations' and actions' numpy dtype.
        render_mode: only ``None`` (the environment draws nothing; plot ``info`` or use the simulator's figures).

    ``info`` of :meth:`reset` and :meth:`step`: ``t`` [s], ``distances`` ``(N,)`` the true position distance
    to each external agent [m], ``min_distance`` their minimum, ``collision`` (``min_distance <
    safety_radius``), ``goal_distance`` [m], ``reached_goal`` and ``scenario`` / ``seed`` of the episode.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        scenario: str = "paper/full-output",
        *,
        T: float | None = None,
        overrides: Mapping[str, Any] | None = None,
        action_bound: float = DEFAULT_ACTION_BOUND,
        collision_penalty: float = DEFAULT_COLLISION_PENALTY,
        dtype: str = "float32",
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if render_mode is not None:
            raise ConfigError(f"render_mode {render_mode!r} is not supported: AICBFEnv draws nothing; pass "
                              "render_mode=None and plot the info's distances or use the simulator's figures")
        if dtype not in ("float32", "float64"):
            raise ConfigError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
        _check_positive("action_bound", action_bound)
        if isinstance(collision_penalty, bool) or not isinstance(collision_penalty, (int, float)) \
                or not math.isfinite(collision_penalty) or collision_penalty < 0:
            raise ConfigError(f"collision_penalty must be a finite number >= 0, got {collision_penalty!r}")
        self.render_mode = None
        self.scenario = scenario
        self.family = family_of(scenario)
        self.overrides = dict(overrides or {})
        if T is not None:
            _check_positive("T", T)
            self.overrides["T"] = float(T)
        for key in ("batch", "seed"):
            if key in self.overrides:
                raise ConfigError(f"the setting {key!r} is the environment's own (batch 1; the seed is reset's): "
                                  f"drop it from overrides and pass the seed as env.reset(seed=...)")
        self.action_bound = float(action_bound)
        self.collision_penalty = float(collision_penalty)
        self.np_dtype = np.dtype(dtype)
        self.config = self._episode_config(0)  # checks the name and overrides now
        if getattr(self.config, "swarm", None) is not None:
            raise ConfigError(f"scenario {scenario!r} has {self.config.n_controlled} controlled agents, and AICBFEnv "
                              "is the world of one (a gymnasium environment takes one agent's action); run a swarm "
                              "with simulate(get_scenario(name)) or aicbf run")
        self.dims = _dims(self.config)
        n, m, N, p = self.dims
        low, high = self._input_box(self.config)
        self.action_space = gym.spaces.Box(low=low.astype(self.np_dtype), high=high.astype(self.np_dtype),
                                           dtype=self.np_dtype)
        self.observation_space = gym.spaces.Box(low=-np.inf, high=np.inf, shape=(n + N * p,), dtype=self.np_dtype)
        self.episode_seed = 0
        self.simulation: Simulation | None = None
        self._x = self._z = None
        self._k = 0
        self._carried: tuple[ObserverBank, torch.Tensor] | None = None
        self._plant: Plant | None = None

    # ---- episode set-up -------------------------------------------------------------------------------

    def _episode_config(self, seed: int) -> ScenarioConfig:
        """The scenario of one episode (a family's member ``seed``), batch 1, with the action box as its input
        box."""
        overrides = dict(self.overrides)
        if self.family is not None:
            overrides["seed"] = int(seed)
        cfg = get_scenario(self.scenario, **overrides)
        if cfg.batch != 1:
            raise ConfigError(f"scenario {self.scenario!r} has batch = {cfg.batch}; the environment runs one "
                              "scenario (batch 1)")
        low, high = self._input_box(cfg)
        return cfg.with_overrides({"controller.u_min": low.tolist(), "controller.u_max": high.tolist()})

    def _input_box(self, cfg: ScenarioConfig) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` ``(m,)`` float64: the scenario's input box, ``+-action_bound`` where it has none."""
        m = _dims(cfg)[1]
        low = _side(cfg.controller.u_min, m, -self.action_bound, "u_min")
        high = _side(cfg.controller.u_max, m, self.action_bound, "u_max")
        if np.any(low >= high):
            raise ConfigError(f"the input box [{low.tolist()}, {high.tolist()}] is empty in some input; give "
                              "controller.u_min < controller.u_max")
        return low, high

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode; ``seed`` selects a seeded family's member (see the class docstring). ``options``
        are not used."""
        super().reset(seed=seed)
        if self.family is not None:
            self.episode_seed = int(seed) if seed is not None else int(self.np_random.integers(0, SEED_BOUND))
        self.config = self._episode_config(self.episode_seed)
        if _dims(self.config) != self.dims:
            raise ConfigError(f"episode seed {self.episode_seed} of {self.scenario!r} changed the dimensions "
                              f"{_dims(self.config)} against {self.dims}")
        self.simulation = build_simulation(self.config)
        self._x = self.simulation.x0.clone()  # (1, n)
        self._z = self.simulation.z0.clone()  # (1, N, n)
        self._k = 0
        self._carried = None
        self._plant = None
        self._C = torch.as_tensor(self.config.observer.C, dtype=self._x.dtype, device=self._x.device)  # (p, n)
        return self._observation(), self._info()

    # ---- what a safety filter reads and hands over --------------------------------------------------------

    @property
    def t(self) -> float:
        """The current time [s]."""
        return self._k * self.config.dt

    @property
    def goal(self) -> np.ndarray:
        """The local agent's destination state ``(n,)`` (float64)."""
        return np.asarray(self.config.x_goal, dtype=np.float64)

    def true_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x (1, n), z (1, N, n))``: copies of the local and the external agents' true states (float64)."""
        self._require_reset()
        return self._x.clone(), self._z.clone()

    def measurement(self) -> torch.Tensor:
        """The measured outputs ``y = C z`` ``(1, N, p)`` (float64), as in the observation."""
        self._require_reset()
        return self._z @ self._C.T

    def carry_observers(self, bank: ObserverBank, zhat_dot: torch.Tensor, y_held: torch.Tensor | None = None) -> None:
        """Integrate ``bank``'s estimates jointly with the world over the next :meth:`step` only.

        The observers see the continuous output ``C z(t)`` inside the step (the simulator's
        :class:`~aicbf_torch.sim.step.Plant`), which a wrapper that sees only the sampled outputs cannot give
        them, or, with a real sensor, the sample it holds, ``y_held (1, N, p)``; ``zhat_dot`` ``(1, N, n)`` is their
        rate at this sample (the learning law's). The bank's estimates hold the values at the next sample after
        that step.
        """
        self._require_reset()
        N, n = self.dims[2], self.dims[0]
        if bank.zhat.shape != (1, N, n):
            raise ShapeError(f"the observer bank's estimates have shape {tuple(bank.zhat.shape)}; this environment "
                             f"needs (1, {N}, {n}): build the bank for batch 1 and this scenario's agents")
        if zhat_dot.shape != bank.zhat.shape:
            raise ShapeError(f"zhat_dot has shape {tuple(zhat_dot.shape)}, expected (1, {N}, {n})")
        self._carried = (bank, zhat_dot, y_held)

    # ---- the step -----------------------------------------------------------------------------------

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Apply ``action`` ``(m,)`` over one step ``dt`` (clipped to the action box)."""
        self._require_reset()
        u = self._input(action)
        goal_before = self._goal_distance()
        self._integrate(u)
        self._k += 1
        info = self._info()
        reward = goal_before - info["goal_distance"] - (self.collision_penalty if info["collision"] else 0.0)
        terminated = bool(info["collision"] or info["reached_goal"])
        truncated = not terminated and self._k >= self.config.steps
        return self._observation(), float(reward), terminated, bool(truncated), info

    def _input(self, action: np.ndarray) -> torch.Tensor:
        m = self.dims[1]
        expected = f"a sequence or array of {m} real numbers (one per input of the local agent)"
        if isinstance(action, (dict, str, bytes)) or action is None:
            raise ShapeError(f"action is a {type(action).__name__}; expected {expected}")
        raw = np.asarray(action)
        if raw.dtype.kind == "c":
            raise ShapeError(f"action {raw.tolist()} is complex; expected {expected}")
        if raw.dtype.kind not in "iuf":
            raise ShapeError(f"action {raw.tolist()!r:.200} holds {raw.dtype} values; expected {expected}")
        a = raw.astype(np.float64)
        if a.shape != (m,):
            raise ShapeError(f"action has shape {a.shape}, expected ({m},): one value per input of the local agent")
        if not np.all(np.isfinite(a)):
            raise MeasurementError(f"action {a.tolist()} holds NaN or Inf; give finite inputs")
        a = np.clip(a, self.action_space.low.astype(np.float64), self.action_space.high.astype(np.float64))
        return torch.as_tensor(a, dtype=self._x.dtype, device=self._x.device).unsqueeze(0)  # (1, m)

    @torch.no_grad()
    def _integrate(self, u: torch.Tensor) -> None:
        """One held-input step of the world (and of carried observers) with the scenario's integrator."""
        sim, cfg = self.simulation, self.config
        tt = torch.tensor(self.t, dtype=self._x.dtype, device=self._x.device)
        z_dot = sim.external(self._z, tt)  # (1, N, n)
        carried, self._carried = self._carried, None
        if carried is not None:
            bank, zhat_dot, y_held = carried
            plant = self._plant
            if plant is None or plant.bank is not bank:
                plant = self._plant = Plant(sim.local, sim.external, bank, cfg.integrator, cfg.dt)
            self._x, self._z, zhat = plant(self._x, self._z, bank.zhat, u, tt, z_dot, zhat_dot, y_held)
            bank.zhat.copy_(zhat)
            return
        local, external = sim.local, sim.external

        def field(t: torch.Tensor, state: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
            return local(state[0], u), external(state[1], t)

        step_fn = INTEGRATORS.get(cfg.integrator)
        self._x, self._z = step_fn(field, tt, (self._x, self._z), cfg.dt)

    # ---- observation and info ---------------------------------------------------------------------------

    def _observation(self) -> np.ndarray:
        y = self.measurement()[0].reshape(-1)  # (N p,)
        return torch.cat([self._x[0], y]).cpu().numpy().astype(self.np_dtype)

    def _distances(self) -> np.ndarray:
        pos = list(self.simulation.local.position_indices)
        return torch.linalg.vector_norm(self._x[:, None, pos] - self._z[..., pos], dim=-1)[0].cpu().numpy()

    def _goal_distance(self) -> float:
        pos = list(self.simulation.local.position_indices)
        return float(np.linalg.norm(self._x[0, pos].cpu().numpy() - self.goal[pos]))

    def _info(self) -> dict[str, Any]:
        distances = self._distances()
        min_distance = float(distances.min())
        goal_distance = self._goal_distance()
        return dict(
            t=self.t,
            distances=distances,
            min_distance=min_distance,
            collision=min_distance < self.config.safety_radius,
            goal_distance=goal_distance,
            reached_goal=goal_distance <= self.config.goal_tolerance,
            scenario=self.config.name,
            seed=self.episode_seed if self.family is not None else None,
        )

    def _require_reset(self) -> None:
        if self.simulation is None:
            raise ConfigError("the environment has no episode yet: call env.reset() before step() or reading its state")


def _dims(cfg: ScenarioConfig) -> tuple[int, int, int, int]:
    """``(n, m, N, p)`` of a scenario."""
    from ..dynamics.local import LOCAL_MODELS

    model = LOCAL_MODELS.get(cfg.local_model)
    C = cfg.observer.C
    return int(model.state_dim), int(model.input_dim), cfg.n_agents, len(C)


def _side(value: float | list[float] | None, m: int, default: float, name: str) -> np.ndarray:
    """One side of the input box ``(m,)``: the scenario's value, ``default`` where it is ``None`` or infinite."""
    if value is None:
        return np.full(m, default)
    side = np.asarray(value, dtype=np.float64)
    if side.ndim > 1 or (side.ndim == 1 and side.shape[0] != m):
        raise ConfigError(f"controller.{name} = {value!r} has {side.size} values; the local agent has {m} inputs")
    side = np.broadcast_to(side, (m,))
    return np.where(np.isfinite(side), side, default)


def _check_positive(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")


__all__ = ["DEFAULT_ACTION_BOUND", "DEFAULT_COLLISION_PENALTY", "AICBFEnv"]
