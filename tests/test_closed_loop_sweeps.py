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
    with pytest.warns(UserWarning, match="sweep.scenario = 'random' give way to the family's scenarios"):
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


def test_a_swarm_family_is_ablated_like_a_single_agent_one(tmp_path):
    doc = {"sweep": {"name": "tiny-swarm"}, "axes": {"activation": ["tanh", "sin"]},
           "montecarlo": {"family": "swarm-crossing-2", "seeds": "0:2", "modes": ["raicbf"], "T": 0.3}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ranked = run_closed_loop_sweep(parse_sweep(doc, source="tiny-swarm.toml"), tmp_path / "out", progress=False)
        alone = run_montecarlo("swarm-crossing-2", [0, 1], ["raicbf"], tmp_path / "alone", T=0.3,
                               overrides={"observer.activation": "sin"})
    rows = [json.loads(line) for line in (tmp_path / "out" / "results.jsonl").read_text().splitlines()]
    sin = [r for r in rows if r["settings"].get("observer.activation") == "sin"]
    assert sorted(r["run_id"] for r in sin) == sorted(r["run_id"] for r in alone)
    assert all("pair_collisions" in r["metrics"] for r in rows)  # the swarm's rows, judged on pairs of agents
    assert [e["scenarios"] for e in ranked["entries"]] == [2, 2]
    assert {e["configuration"] for e in ranked["entries"]} == {"activation=tanh", "activation=sin"}
    with pytest.raises(SweepError, match="is a swarm: a plain sweep measures one agent's estimates"):
        parse_sweep({"sweep": {"name": "plain", "scenario": "swarm-crossing-2"}, "axes": {"width": [8, 16]}})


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


def test_the_command_line_judges_a_plain_sweep_over_a_family(tmp_path, capsys):
    from aicbf_torch.cli import main

    plain = tmp_path / "plain.toml"
    plain.write_text('[sweep]\nname = "plain"\nscenario = "paper"\nseeds = [0]\n[base]\nT = 0.3\n'
                     '[axes]\nwidth = [8, 16]\n')
    out = tmp_path / "out"
    with pytest.warns(UserWarning, match="give way to the family's scenarios; \\[base\\] T = 0.3 becomes"):
        code = main(["ablate", str(plain), "--family", "random-2", "--seeds", "0:2", "--modes", "none", "--out",
                     str(out), "--workers", "1", "--quiet"])
    assert code == 0, capsys.readouterr().err
    doc = json.loads((out / "ranking.json").read_text())
    assert doc["complete"] and doc["T"] == 0.3 and [e["scenarios"] for e in doc["entries"]] == [2, 2]
    assert doc["command"].startswith(f"aicbf ablate {plain} --family random-2 --seeds 0:2 --modes none")
    assert json.loads((out / "sweep.json").read_text())["scenario"] == "random-2"
    assert not list(out.glob("montecarlo.*"))  # the ranking is the report
    assert "wrote" in capsys.readouterr().out
    refused = tmp_path / "refused"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["ablate", str(plain), "--family", "random-2", "--seeds", "0:2", "--modes", "none", "--out",
                     str(refused), "--checkpoints", "--retry-failed"]) == 2
    assert "--checkpoints, --retry-failed apply to a plain sweep" in capsys.readouterr().err
    assert not refused.exists()


def test_a_stopped_ablation_ranks_what_finished_as_partial_and_resumes(tmp_path, monkeypatch):
    from aicbf_torch.exceptions import Interrupted
    from aicbf_torch.montecarlo import runner

    sweep = parse_sweep(DOC, source="tiny.toml")
    real = runner.run_montecarlo
    calls = []

    def stop_at_the_second(*args, **kwargs):
        calls.append(kwargs["overrides"])
        if len(calls) == 2:
            raise Interrupted(15, rows=[])
        return real(*args, **kwargs)

    monkeypatch.setattr("aicbf_torch.montecarlo.run_montecarlo", stop_at_the_second)
    with warnings.catch_warnings(), pytest.raises(Interrupted):
        warnings.simplefilter("ignore")
        run_closed_loop_sweep(sweep, tmp_path / "out", progress=False)
    partial = json.loads((tmp_path / "out" / "ranking.json").read_text())
    assert not partial["complete"] and {e["configuration"] for e in partial["entries"]} == {"activation=tanh"}
    assert "**partial**" in (tmp_path / "out" / "ranking.md").read_text()
    monkeypatch.setattr("aicbf_torch.montecarlo.run_montecarlo", real)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        done = run_closed_loop_sweep(sweep, tmp_path / "out", progress=False)
    assert done["complete"] and len(done["entries"]) == 4


def test_no_shipped_sweep_repeats_runs_over_seeds_of_a_fixed_scenario():
    """No shipped sweep repeats identical runs over seeds of a fixed scenario; the closed-loop ones name a family
    (``network_depth`` warns by design: it drops the invalid combinations of its grid)."""
    from aicbf_torch.data import shipped_names
    from aicbf_torch.sweeps import load_sweep

    names = shipped_names("sweeps")
    assert {"closed_loop_random", "risk_width_random", "quick"} <= set(names)
    for name in names:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            sweep = load_sweep(name)
        assert not [w for w in caught if "is fixed" in str(w.message)], name
        if name.endswith("_random") and name != "law_random":
            assert sweep.montecarlo is not None and len(sweep.montecarlo.seeds) == 200
