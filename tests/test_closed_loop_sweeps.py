"""Closed-loop ablations: a sweep's configurations run as Monte Carlos of a family, ranked with intervals."""

from __future__ import annotations

import json
import warnings

import pytest

from aicbf_torch.exceptions import SweepError
from aicbf_torch.montecarlo import run_montecarlo
from aicbf_torch.sweeps import parse_sweep
from aicbf_torch.sweeps.closed_loop import ranking, run_closed_loop_sweep
from aicbf_torch.sweeps.results import comparable_row

DOC = {
    "sweep": {"name": "tiny"},
    "montecarlo": {"family": "random-2", "seeds": "0:3", "modes": ["raicbf", "none"], "T": 0.3},
    "axes": {"activation": ["tanh", "sin"]},
}


def test_a_montecarlo_table_makes_one_run_per_configuration():
    sweep = parse_sweep(DOC, source="tiny.toml")
    assert sweep.montecarlo.family == "random-2" and sweep.montecarlo.seeds == [0, 1, 2]
    assert sweep.montecarlo.modes == ["raicbf", "none"] and sweep.montecarlo.T == 0.3
    assert sweep.scenario == "random-2" and [r.params for r in sweep.runs] == [
        {"activation": "tanh", "seed": 0}, {"activation": "sin", "seed": 0}]
    assert sweep.describe()["montecarlo"]["seeds"] == [0, 1, 2]
    flags = parse_sweep({"sweep": {"name": "x", "scenario": "random"}, "axes": {"width": [8, 16]}},
                        montecarlo={"family": "random", "seeds": "0:5", "modes": "raicbf,aicbf"})
    assert flags.montecarlo.modes == ["raicbf", "aicbf"] and flags.montecarlo.seeds == list(range(5))


@pytest.mark.parametrize("montecarlo, named", [
    ({"seeds": "0:3", "modes": ["raicbf"]}, "needs family"),
    ({"family": "paper", "seeds": "0:3", "modes": ["raicbf"]}, "family"),
    ({"family": "random", "seeds": "3:1", "modes": ["raicbf"]}, "seeds"),
    ({"family": "random", "seeds": [1, 1], "modes": ["raicbf"]}, "montecarlo.seeds"),
    ({"family": "random", "seeds": "0:3", "modes": ["flying"]}, "flying"),
    ({"family": "random", "seeds": "0:3", "modes": ["raicbf"], "T": -1}, "montecarlo.T"),
    ({"family": "random", "seeds": "0:3", "modes": ["raicbf"], "size": 3}, "montecarlo.size"),
])
def test_bad_montecarlo_tables_are_refused_naming_the_key(montecarlo, named):
    with pytest.raises(SweepError, match=named):
        parse_sweep({"sweep": {"name": "bad"}, "montecarlo": montecarlo})


def test_the_montecarlo_sets_seeds_modes_and_T_itself():
    with pytest.raises(SweepError, match="sweep.seeds and montecarlo.seeds"):
        parse_sweep({**DOC, "sweep": {"name": "x", "seeds": [0, 1]}})
    with pytest.raises(SweepError, match="mode set by"):
        parse_sweep({**DOC, "axes": {"mode": ["cbf", "aicbf"]}})


def test_seeds_on_a_fixed_scenario_are_said_to_change_nothing_but_what_draws_from_them():
    with pytest.warns(UserWarning, match="scenario 'paper' is fixed"):
        parse_sweep({"sweep": {"scenario": "paper", "seeds": [0, 1]}, "axes": {"width": [8]}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parse_sweep({"sweep": {"scenario": "random", "seeds": [0, 1]}, "axes": {"width": [8]}})


def test_each_configuration_is_the_montecarlo_of_its_settings_and_a_rerun_resumes(tmp_path):
    sweep = parse_sweep(DOC, source="tiny.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        doc = run_closed_loop_sweep(sweep, tmp_path / "out", progress=False)
        alone = run_montecarlo("random-2", [0, 1, 2], ["raicbf", "none"], tmp_path / "alone", T=0.3,
                               overrides={"observer.activation": "sin"})
    rows = [json.loads(line) for line in (tmp_path / "out" / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 2 * 3 * 2  # configurations x seeds x modes, in one result store
    def same(r: dict) -> tuple:  # what a row measured (not how long it took)
        metrics = {k: v for k, v in comparable_row(r)["metrics"].items() if "time_s" not in k}
        return r["mode"], r["seed"], r["run_id"], json.dumps(metrics, sort_keys=True)

    sin = sorted(same(r) for r in rows if r["settings"].get("observer.activation") == "sin")
    assert sin == sorted(same(r) for r in alone)
    assert len(doc["entries"]) == 4 and [e["rank"] for e in doc["entries"]] == [1, 2, 3, 4]
    assert {(e["configuration"], e["mode"]) for e in doc["entries"]} == {
        (f"activation={a}", m) for a in ("tanh", "sin") for m in ("raicbf", "none")}
    for e in doc["entries"]:
        assert e["scenarios"] == 3 and e["collision_ci95"][0] <= e["collision_rate"] <= e["collision_ci95"][1]
        assert e["compute_s_per_scenario"] > 0
    table = (tmp_path / "out" / "ranking.md").read_text()
    assert "| 1 |" in table and "goal rate [95% CI]" in table
    assert (tmp_path / "out" / "ranking.png").stat().st_size > 0
    before = (tmp_path / "out" / "results.jsonl").read_bytes()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = run_closed_loop_sweep(sweep, tmp_path / "out", progress=False)
    assert (tmp_path / "out" / "results.jsonl").read_bytes() == before  # nothing ran twice
    assert again["entries"] == doc["entries"]


def _row(mode: str, seed: int, *, collided: bool, reached: bool, time: float | None) -> dict:
    metrics = {"collisions": [0] if collided else [], "reached_goal": reached, "time_to_goal": time,
               "bound_validity": None, "min_true_distance": 1.0, "own_barrier_negative_steps": 0, "qp_failures": 0,
               "cbf_relaxed_steps": 0, "goal_blocked_by": [], "implausible_input_steps": 0}
    return {"mode": mode, "seed": seed, "metrics": metrics, "batch_wall_time_s": 1.0, "batch_size": 1}


def test_the_ranking_puts_fewer_collisions_first_then_more_goals_then_less_time():
    sweep = parse_sweep({**DOC, "montecarlo": {**DOC["montecarlo"], "modes": ["raicbf"]}})
    results = [
        ("slow", {}, [_row("raicbf", s, collided=False, reached=True, time=9.0) for s in range(3)]),
        ("fast", {}, [_row("raicbf", s, collided=False, reached=True, time=5.0) for s in range(3)]),
        ("unsafe", {}, [_row("raicbf", s, collided=s == 0, reached=True, time=1.0) for s in range(3)]),
        ("stuck", {}, [_row("raicbf", s, collided=False, reached=s > 0, time=2.0 if s else None) for s in range(3)]),
    ]
    assert [e["configuration"] for e in ranking(sweep, results)["entries"]] == ["fast", "slow", "stuck", "unsafe"]
