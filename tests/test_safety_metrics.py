"""True-state metrics that mean one thing, non-finite rows as faults, strict JSON, reseeded families."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

from aicbf_torch import FunctionBarrier, get_scenario, simulate
from aicbf_torch.cli import main
from aicbf_torch.exceptions import ConfigError, MeasurementError
from aicbf_torch.scenarios import MIN_GOAL_CLEARANCE
from aicbf_torch.sim.closed_loop import batch_scenarios


def test_h_true_is_the_same_position_barrier_in_every_mode():
    """fig11 collides in mode none at 0.095 m: its true barrier must show it (the full-state one did not)."""
    runs = {m: simulate(get_scenario("fig11", mode=m, T=2.0)) for m in ("none", "cbf", "aicbf", "oracle")}
    none = runs["none"].summary
    assert none["collisions"] and none["min_true_h"] < 0
    for r in runs.values():  # h_true = |p - p_ext| - r_min at every step, whatever the mode
        s = r.summary
        assert s["min_true_h"] == pytest.approx(float(r.record.distance.min()) - 0.5, abs=1e-9)
        assert s["min_true_distance"] <= float(r.record.distance.min()) + 1e-12  # judged inside the steps too


def test_margin_validity_uses_the_error_the_barrier_reads():
    s = simulate(get_scenario("paper/full-output", T=1.0)).summary
    assert 0.0 <= s["margin_validity"] <= 1.0 and 0.0 <= s["margin_validity_full_state"] <= 1.0
    assert s["margin_validity"] >= s["margin_validity_full_state"]  # position error <= full-state error


def _nan_barrier(x, zhat, margin):
    d = x[:2] - zhat[:2]
    return torch.sqrt((d * d).sum()) - margin - 0.5 + torch.log(-torch.ones(()))  # always NaN


def test_nan_barrier_stops_the_run_naming_the_barrier():
    cfg = get_scenario("fig11", T=0.2)
    with pytest.raises(MeasurementError, match=r"barrier FunctionBarrier\(_nan_barrier"):
        simulate(cfg, barrier=FunctionBarrier(_nan_barrier, relative_degree=2))


def test_nan_barrier_with_fallback_policy_is_counted():
    cfg = get_scenario("fig11", T=0.2, **{"controller.on_nonfinite": "fallback"})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = simulate(cfg, barrier=FunctionBarrier(_nan_barrier, relative_degree=2)).summary
    assert s["nonfinite_rows_steps"] == cfg.steps + 1 and s["qp_failures"] == cfg.steps + 1
    with pytest.raises(ConfigError, match="on_nonfinite"):
        get_scenario("fig11", **{"controller.on_nonfinite": "ignore"})


def test_summary_json_is_strict(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "fig11", "--T", "0.05", "--out", str(out), "--no-figures", "--no-tensorboard", "--quiet"]) == 0
    text = (out / "summary.json").read_text()

    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    doc = json.loads(text, parse_constant=refuse)
    assert "NaN" not in text and "Infinity" not in text and doc["own_barrier_tol"] > 0


def test_seed_reseeds_the_random_families(tmp_path, capsys):
    a, b = get_scenario("random", seed=0), get_scenario("random", seed=7)
    assert a.external.z0 != b.external.z0 and b.seed == 7
    assert get_scenario("random", seed=7).external.z0 == b.external.z0
    m = get_scenario("maneuver-3/full-output", seed=2)
    assert m.n_agents == 3 and len(m.external.maneuver_amp) == 3 and m.observer.C == [[1.0, 0, 0, 0], [0, 1.0, 0, 0],
                                                                                        [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    out = tmp_path / "r"
    assert main(["run", "random", "--seed", "7", "--T", "0.05", "--out", str(out), "--no-figures",
                 "--no-tensorboard", "--quiet"]) == 0
    doc = json.loads((out / "summary.json").read_text())
    assert doc["seed"] == 7 and doc["config"]["external"]["z0"] == b.external.z0


def test_family_goals_keep_clear_of_the_local_destination():
    for seed in range(0, 500, 7):
        cfg = get_scenario("random", seed=seed)
        goal = np.asarray(cfg.x_goal[:2])
        dists = [np.linalg.norm(np.asarray(g) - goal) for g in cfg.external.goals]
        assert min(dists) >= MIN_GOAL_CLEARANCE


def test_summary_names_a_blocked_goal():
    cfg = get_scenario("paper-same-goal", T=0.05)
    assert simulate(cfg).summary["goal_blocked_by"] == ["UAV-2"]


@pytest.mark.parametrize("mode", ["aicbf", "oracle"])
def test_batch_of_distinct_scenarios_equals_separate_runs(mode):
    configs = [get_scenario("maneuver", seed=s, mode=mode, T=1.0) for s in (3, 11, 42)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        batched = simulate(configs[0], scenarios=configs)
        single = [simulate(c) for c in configs]
    for b, (s, r) in enumerate(zip(batched.summaries, single, strict=True)):
        one = r.summary
        assert s["seed"] == one["seed"] and s["collisions"] == one["collisions"]
        for key in ("min_true_distance", "goal_error", "min_est_h", "max_delta"):
            assert s[key] == pytest.approx(one[key], abs=1e-8), key
        torch.testing.assert_close(batched.record.x[:, b], r.record.x[:, 0], atol=1e-8, rtol=0)


def test_batch_refuses_scenarios_that_differ_in_settings():
    a = get_scenario("random", seed=1)
    b = get_scenario("random", seed=2, **{"law.alpha": 2.0})
    with pytest.raises(ConfigError, match="'law'"):
        batch_scenarios([a, b])
    with pytest.raises(ConfigError, match="same number"):
        batch_scenarios([a, get_scenario("random-3", seed=2)])


def test_batch_must_agree_with_the_given_config():
    configs = [get_scenario("random", seed=s, T=0.05) for s in (1, 2)]
    with pytest.raises(ConfigError, match="differs"):
        simulate(get_scenario("random", seed=1, T=0.05, **{"law.alpha": 1.0}), scenarios=configs)
