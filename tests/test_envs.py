"""The gymnasium environment and the safety filter (aicbf_torch.envs)."""

import ast
import importlib
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium", reason="the environments need the gym extra: pip install -e .[gym]")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import aicbf_torch  # noqa: E402
import aicbf_torch.envs  # noqa: E402,F401  (registers the ids)
from aicbf_torch.envs import DEFAULT_ACTION_BOUND, AICBFEnv, SafetyFilter  # noqa: E402
from aicbf_torch.exceptions import ConfigError, MeasurementError, ShapeError, UnknownNameError  # noqa: E402
from aicbf_torch.scenarios import get_scenario  # noqa: E402
from aicbf_torch.sim.closed_loop import simulate  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning",
                                        "ignore::DeprecationWarning")


def straight_at_goal(obs: np.ndarray, goal: np.ndarray, kp: float = 1.5, kv: float = 2.5) -> np.ndarray:
    """A policy that ignores the other agents: a PD law toward the destination on the own state obs[:4]."""
    return kp * (goal[:2] - obs[:2]) - kv * obs[2:4]


def episode(env: gym.Env, seed: int, policy: str = "straight") -> dict:
    """Run one episode; the collision flag and the smallest true distance over it."""
    goal = env.unwrapped.goal
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    collided, min_distance, done, steps = False, info["min_distance"], False, 0
    while not done:
        action = straight_at_goal(obs, goal) if policy == "straight" else env.action_space.sample()
        obs, _, terminated, truncated, info = env.step(action)
        collided |= info["collision"]
        min_distance = min(min_distance, info["min_distance"])
        done, steps = terminated or truncated, steps + 1
    return dict(collision=collided, min_distance=min_distance, steps=steps, last=info)


def test_only_the_envs_package_imports_gymnasium():
    """``import aicbf_torch`` works without the gym extra: no module outside aicbf_torch/envs imports it."""
    root = Path(aicbf_torch.__file__).parent
    importers = []
    for path in root.rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            if any(name.split(".")[0] == "gymnasium" for name in names):
                importers.append(path.relative_to(root).as_posix())
            if isinstance(node, ast.ImportFrom) and node.level and "envs" in (node.module or "").split("."):
                if not path.is_relative_to(root / "envs"):
                    importers.append(path.relative_to(root).as_posix())
    assert importers and all(name.startswith("envs/") for name in importers), importers


def test_without_gymnasium_the_import_names_the_extra(monkeypatch):
    for name in [m for m in sys.modules if m == "aicbf_torch.envs" or m.startswith("aicbf_torch.envs.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # an import of gymnasium now fails
    with pytest.raises(ImportError, match=r"pip install 'aicbf-torch\[gym\]'"):
        importlib.import_module("aicbf_torch.envs")


@pytest.mark.parametrize("env_id", ["aicbf/PaperFullOutput-v0", "aicbf/Random-v0"])
def test_env_checker_passes_for_the_env(env_id):
    env = gym.make(env_id, T=0.3)
    check_env(env.unwrapped)
    n_obs = 4 + 4 * (4 if "FullOutput" in env_id else 2)
    assert env.observation_space.shape == (n_obs,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (2,)
    np.testing.assert_array_equal(env.action_space.high, [DEFAULT_ACTION_BOUND] * 2)


@pytest.mark.parametrize("mode", ["aicbf", "raicbf", "cbf"])
def test_env_checker_passes_for_the_filtered_env(mode):
    check_env(SafetyFilter(gym.make("aicbf/Paper-v0", T=0.2), mode=mode))


def test_observation_layout_is_own_state_then_outputs():
    env = AICBFEnv("paper", dtype="float64")
    obs, info = env.reset()
    cfg = get_scenario("paper")
    np.testing.assert_allclose(obs[:4], cfg.x0)
    np.testing.assert_allclose(obs[4:].reshape(4, 2), np.asarray(cfg.external.z0)[:, :2])
    assert obs.dtype == np.float64 and info["t"] == 0.0 and not info["collision"]


def test_reset_with_a_seed_gives_the_family_member_and_repeats():
    env = gym.make("aicbf/RandomFullOutput-v0", T=0.5)
    obs3, _ = env.reset(seed=3)
    z0 = np.asarray(get_scenario("random/full-output", seed=3).external.z0)
    np.testing.assert_allclose(obs3[4:].reshape(4, 4), z0, rtol=1e-6)
    actions = [np.array([1.0, -2.0], dtype=np.float32)] * 5
    first = [env.step(a)[0] for a in actions]
    obs3_again, info = env.reset(seed=3)
    np.testing.assert_array_equal(obs3, obs3_again)
    np.testing.assert_array_equal(first, [env.step(a)[0] for a in actions])
    assert info["seed"] == 3
    obs4, _ = env.reset(seed=4)
    assert not np.allclose(obs3, obs4)
    # unseeded resets continue the seeded generator: the same sequence in a second environment
    other = gym.make("aicbf/RandomFullOutput-v0", T=0.5)
    other.reset(seed=7)
    env.reset(seed=7)
    np.testing.assert_array_equal(env.reset()[0], other.reset()[0])


def test_filter_reset_is_reproducible():
    env = SafetyFilter(gym.make("aicbf/Random-v0", T=0.5))
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=5)
        runs.append([env.step(straight_at_goal(obs, env.unwrapped.goal))[4]["action_filtered"] for _ in range(20)])
    np.testing.assert_array_equal(runs[0], runs[1])


def test_filter_with_the_goal_row_and_the_nominal_policy_is_the_simulator():
    """The same loop as sim.closed_loop.run_simulation: with u_nom = the nominal controller's input and the
    scenario's CLF row the filtered episode is the simulator's run."""
    env = SafetyFilter(AICBFEnv("paper/full-output", T=0.3, dtype="float64"), goal_clf=True)
    env.reset()
    xs, us = [], []
    for _ in range(30):
        x, _ = env.unwrapped.true_state()
        _, _, _, _, info = env.step(env.simulation.controller.nominal(x)[0].numpy())
        xs.append(env.unwrapped.true_state()[0][0])
        us.append(info["action_filtered"])
    record = simulate(env.unwrapped.config.replace(mode="aicbf")).record
    torch.testing.assert_close(torch.stack(xs), record.x[1:, 0], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.stack(us), record.u[:-1, 0].numpy(), rtol=1e-7, atol=1e-7)


def test_filter_info_and_observers_learning():
    env = SafetyFilter(gym.make("aicbf/PaperFullOutput-v0", T=1.0))
    obs, info = env.reset()
    initial_error = info["estimation_error"]
    assert initial_error.shape == (4,) and np.all(initial_error > 0.4)  # the scenario's 0.3, -0.3 offset
    _, _, _, _, info = env.step(np.zeros(2))
    for key in ("qp_status", "delta", "action_raw", "action_filtered", "estimation_error", "min_distance"):
        assert key in info, key
    assert info["qp_status"] == "optimal" and abs(info["delta"]) < 1e-3  # the CLF row is inert: delta = 0
    assert np.abs(info["action_filtered"]).max() > 1.0  # the first rows read the observers' initial errors
    filtered = []
    for _ in range(99):
        _, _, terminated, truncated, info = env.step(np.zeros(2))
        filtered.append(info["action_filtered"])
    assert truncated and not terminated
    assert np.all(info["estimation_error"] < 0.5 * initial_error)  # the observers ran with the world
    # once the estimates have converged, hovering 1.8 m and more from every agent needs no correction
    np.testing.assert_allclose(filtered[40:], 0.0, atol=1e-4)


STRAIGHT_CASES = [("aicbf/PaperFullOutput-v0", 0), ("aicbf/Paper-v0", 0), ("aicbf/RandomFullOutput-v0", 0),
                  ("aicbf/RandomFullOutput-v0", 1), ("aicbf/RandomFullOutput-v0", 2)]


@pytest.mark.parametrize(("env_id", "seed"), STRAIGHT_CASES)
def test_straight_at_goal_has_no_collision_through_the_filter(env_id, seed):
    filtered = episode(SafetyFilter(gym.make(env_id, T=2.5)), seed)
    assert not filtered["collision"], filtered
    assert filtered["steps"] == 250 and filtered["min_distance"] > 0.5


def test_straight_at_goal_collides_without_the_filter():
    """The nominal law ignores the others: it collides in the paper scenario (with 3 of its 4 agents in a full
    run); over the filter test's cases it collided in each (docs/safety-filter.md)."""
    raw = [episode(gym.make(env_id, T=2.5), seed) for env_id, seed in STRAIGHT_CASES]
    assert raw[0]["collision"] and raw[0]["steps"] < 150  # paper/full-output: at t = 1.2 s
    assert raw[0]["last"]["min_distance"] < 0.5
    assert sum(r["collision"] for r in raw) >= 1


def test_bad_input_is_refused_with_the_fix():
    with pytest.raises(UnknownNameError, match="unknown scenario"):
        AICBFEnv("no-such-scenario")
    with pytest.raises(ConfigError, match="render_mode"):
        AICBFEnv(render_mode="human")
    with pytest.raises(ConfigError, match="dtype"):
        AICBFEnv(dtype="float16")
    with pytest.raises(ConfigError, match="action_bound"):
        AICBFEnv(action_bound=0.0)
    with pytest.raises(ConfigError, match="reset"):
        AICBFEnv(overrides={"seed": 3})
    env = AICBFEnv("paper/full-output", T=0.1)
    with pytest.raises(ConfigError, match="reset"):
        env.step(np.zeros(2))
    env.reset()
    with pytest.raises(ShapeError, match="expected"):
        env.step(np.zeros(3))
    with pytest.raises(MeasurementError, match="NaN"):
        env.step(np.array([np.nan, 0.0]))
    for action, named in ((["a", "b"], "holds <U1 values"), ({"u": 1}, "action is a dict"), ([1 + 2j, 0], "complex"),
                          (None, "NoneType"), ("ab", "action is a str"), (np.array([True, False]), "bool")):
        with pytest.raises(ShapeError, match=named):
            env.step(action)
    with pytest.raises(ConfigError, match="filter mode"):
        SafetyFilter(env, mode="none")
    with pytest.raises(ConfigError, match="AICBFEnv"):
        SafetyFilter(gym.make("CartPole-v1"))
    filtered = SafetyFilter(env)
    filtered.reset()
    with pytest.raises(MeasurementError, match="NaN"):
        filtered.step(np.array([0.0, np.inf]))


def test_the_scenario_input_box_bounds_the_actions():
    env = AICBFEnv("paper", overrides={"controller.u_min": -3.0, "controller.u_max": [2.0, 20.0]})
    np.testing.assert_array_equal(env.action_space.low, [-3.0, -3.0])
    np.testing.assert_array_equal(env.action_space.high, [2.0, 20.0])
    env.reset()
    assert env.config.controller.u_min == [-3.0, -3.0]
    env.step(np.array([5.0, -30.0]))
    assert env.true_state()[0][0, 2:].tolist() == pytest.approx([0.02, -0.03], rel=1e-2)  # clipped to the box
    unboxed = AICBFEnv("paper")
    assert unboxed.config.controller.u_max == [DEFAULT_ACTION_BOUND] * 2  # the QP keeps to the action space


def test_the_package_docstring_example_runs_and_shows_what_it_says(capsys):
    block = aicbf_torch.envs.__doc__.split("::\n", 1)[1]
    lines = []
    for line in block.splitlines():
        if line.strip() and not line.startswith("    "):
            break
        lines.append(line)
    exec(textwrap.dedent("\n".join(lines)), {})
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("raw collision: True") and out[1].startswith("filtered collision: False"), out
    for line in out:
        assert line in aicbf_torch.envs.__doc__.replace("\n", " ").replace("  ", " "), line


def test_a_given_bank_starts_every_episode_and_is_not_changed():
    bank = get_scenario("paper/full-output").build_observers()  # a stand-in for a loaded checkpoint
    with torch.no_grad():
        for p in bank.approximator.parameters():
            p.add_(0.01)
    before = {k: v.clone() for k, v in bank.state_dict().items()}
    env = SafetyFilter(gym.make("aicbf/PaperFullOutput-v0", T=0.2), bank=bank)
    errors = []
    for _ in range(2):
        env.reset()
        for _ in range(10):
            info = env.step(np.zeros(2))[4]
        errors.append(info["estimation_error"])
        learned = env.simulation.bank.approximator.parameters()
        assert any(not torch.equal(p, q) for p, q in zip(learned, bank.approximator.parameters(), strict=True))
    np.testing.assert_array_equal(errors[0], errors[1])
    for key, value in bank.state_dict().items():
        torch.testing.assert_close(value, before[key], rtol=0, atol=0)
