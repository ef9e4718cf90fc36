"""Ablation sweeps: sweep-file validation, resumable results, hparams, local vs Ray, SIGTERM + resume."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from aicbf_torch.exceptions import SweepError
from aicbf_torch.sweeps import (
    ResultStore,
    add_ablate_command,
    comparable_row,
    config_hash,
    load_sweep,
    parse_sweep,
    read_rows,
    run_sweep,
    time_to_converge,
)

REPO = Path(__file__).resolve().parents[1]


def grid(axes: dict, seeds: list[int] | None = None, T: float = 0.2, **sweep: object) -> dict:
    """A sweep document on the paper scenario with ``T`` seconds per run."""
    return {"sweep": {"scenario": "paper", "seeds": seeds or [0, 1], **sweep}, "base": {"T": T}, "axes": axes}


def test_grid_expands_axes_times_seeds_with_stable_ids():
    doc = grid({"activation": ["tanh", "sin"], "alpha": [1, 5]})
    sweep = parse_sweep(doc, source="x.toml")
    assert len(sweep.runs) == 8
    assert sweep.axis_names == ["activation", "alpha", "seed"]
    assert sweep.runs[0].params == {"activation": "tanh", "alpha": 1.0, "seed": 0}
    assert sweep.runs[0].overrides == {"T": 0.2, "observer.activation": "tanh", "law.alpha": 1.0, "seed": 0}
    assert isinstance(sweep.runs[0].params["alpha"], float)  # ints of a float setting hash as floats
    assert len({r.run_id for r in sweep.runs}) == 8
    again = parse_sweep(grid({"activation": ["tanh", "sin"], "alpha": [1.0, 5.0]}), source="x.toml")
    assert [r.run_id for r in again.runs] == [r.run_id for r in sweep.runs]
    assert sweep.runs[3].run_id == config_hash(sweep.config(sweep.runs[3]), sweep.analysis())


def test_random_sampling_is_seeded():
    doc = {"sweep": {"scenario": "paper", "method": "random", "samples": 5, "sample_seed": 3, "seeds": [0, 1]},
           "axes": {"alpha": {"low": 0.5, "high": 20.0, "log": True}, "width": {"low": 8, "high": 64, "integer": True},
                    "law": ["paper", "static"]}}
    a, b = parse_sweep(doc), parse_sweep(doc)
    assert len(a.runs) == 10
    assert [r.run_id for r in a.runs] == [r.run_id for r in b.runs]
    assert all(0.5 <= r.params["alpha"] <= 20.0 and isinstance(r.params["width"], int) for r in a.runs)
    other = parse_sweep({**doc, "sweep": {**doc["sweep"], "sample_seed": 4}})
    assert [r.params for r in other.runs] != [r.params for r in a.runs]


@pytest.mark.parametrize(
    "doc, named",
    [
        ({"sweep": {"scenario": "paper"}, "axis": {}}, "axis"),
        ({"sweep": {"scenario": "paper", "sedes": [0]}}, "sweep.sedes"),
        ({"sweep": {"scenario": "nope"}}, "sweep.scenario"),
        ({"sweep": {}}, "sweep.scenario"),
        (grid({"colour": ["red"]}), "axes.colour"),
        (grid({"observer.widht": [8]}), "observer.widht"),
        (grid({"width": ["wide"]}), "axes.width"),
        (grid({"width": [8, 8]}), "axes.width"),
        (grid({"alpha": [1.0, -1.0]}), "axes.alpha"),
        (grid({"activation": ["tanh", "nope"]}), "axes.activation"),
        (grid({"law": ["paper", "lbfgs"]}), "axes.law"),
        (grid({"derivative": ["psychic"]}), "axes.derivative"),
        (grid({"mode": ["cbf", "unsafe"]}), "axes.mode"),
        (grid({"depth": [1, 2]}), "axes.depth"),
        (grid({"alpha": {"low": 1.0, "high": 2.0}}), "axes.alpha"),
        (grid({"width": [8]}, seeds=[0, 0]), "sweep.seeds"),
        ({"sweep": {"scenario": "paper"}, "base": {"law.alpa": 1.0}}, "base.law.alpa"),
        ({"sweep": {"scenario": "paper", "method": "random"}, "axes": {"width": [8]}}, "sweep.samples"),
    ],
)
def test_bad_sweep_files_are_refused_naming_the_key(doc, named):
    with pytest.raises(SweepError) as info:
        parse_sweep(doc, source="bad.toml")
    assert named in str(info.value)
    assert "bad.toml" in str(info.value)


def test_invalid_combinations_refused_or_dropped():
    axes = {"feature_map": ["linear_in_w", "mlp"], "depth": [1, 2]}
    with pytest.raises(SweepError, match=r"feature_map = 'linear_in_w', depth = 2.*skip_invalid"):
        parse_sweep(grid(axes))
    with pytest.warns(UserWarning, match="1 invalid axis combination"):
        sweep = parse_sweep(grid(axes, skip_invalid=True))
    assert len(sweep.runs) == 3 * 2
    assert sweep.dropped[0]["feature_map"] == "linear_in_w" and sweep.dropped[0]["depth"] == 2


def test_cli_refuses_a_bad_file_before_running(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[sweep]\nscenario = "paper"\n[axes]\nactivation = ["tanh", "nope"]\n')
    parser = argparse.ArgumentParser()
    add_ablate_command(parser.add_subparsers())
    args = parser.parse_args(["ablate", str(bad), "--out", str(tmp_path / "out")])
    assert args.func(args) == 2
    assert "axes.activation" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_time_to_converge():
    t = torch.linspace(0.0, 1.0, 6)
    assert time_to_converge(t, torch.tensor([1.0, 0.5, 0.05, 0.2, 0.05, 0.01]), 0.1) == pytest.approx(0.8)
    assert time_to_converge(t, torch.full((6,), 0.01), 0.1) == 0.0
    assert time_to_converge(t, torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, 0.5]), 0.1) is None


def test_store_skips_and_repairs_a_cut_off_last_line(tmp_path):
    store = ResultStore(tmp_path)
    assert store.open() == []
    store.append({"run_id": "a", "x": 1.0})
    store.append({"run_id": "b", "x": float("nan")})
    store.close()
    with open(tmp_path / "results.jsonl", "ab") as fh:
        fh.write(b'{"run_id": "c", "x"')  # killed mid-write
    with pytest.warns(UserWarning, match="last line is incomplete"):
        assert [r["run_id"] for r in read_rows(tmp_path)] == ["a", "b"]
    store = ResultStore(tmp_path)
    with pytest.warns(UserWarning, match="last line is incomplete"):
        rows = store.open()
    assert rows[1]["x"] is None  # non-finite floats are stored as null
    with pytest.raises(SweepError, match="another sweep"):
        ResultStore(tmp_path).open()
    store.append({"run_id": "c", "x": 3.0})
    store.close()
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    assert [json.loads(line)["run_id"] for line in lines] == ["a", "b", "c"]


def test_inline_sweep_writes_reports_hparams_checkpoints_and_resumes(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    from aicbf_torch.checkpoints import load_observer

    sweep = parse_sweep(grid({"activation": ["tanh", "sin"]}, seeds=[0], checkpoints=True), source="tb.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        outcome = run_sweep(sweep, tmp_path, workers=1, progress=False)
    assert (outcome.ran, outcome.skipped, outcome.failed, outcome.interrupted) == (2, 0, 0, None)
    rows = read_rows(tmp_path / "results.jsonl")
    assert [r["params"]["activation"] for r in rows] == ["tanh", "sin"]
    assert set(rows[0]["metrics"]) >= {"est_error_rms", "time_to_converge", "collisions", "min_true_h", "goal_error"}
    assert "wall_time_s" in rows[0]["timing"] and "wall_time_s" not in comparable_row(rows[0])
    csv_lines = (tmp_path / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 3 and csv_lines[0].startswith("run_id,index,status,activation,seed,")
    summary = (tmp_path / "summary.md").read_text()
    assert "## By `activation`" in summary and "time to converge" in summary
    assert (tmp_path / "plots" / "activation.png").stat().st_size > 1000

    assert [r["artifacts"]["tensorboard"] for r in rows] == ["tb/activation=tanh,seed=0", "tb/activation=sin,seed=0"]
    for row in rows:
        ea = EventAccumulator(str(tmp_path / row["artifacts"]["tensorboard"]), size_guidance={"tensors": 0})
        ea.Reload()
        content = ea.PluginTagToContent("hparams")
        assert {"_hparams_/experiment", "_hparams_/session_start_info"} <= set(content)
        start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"])
        hp = start.session_start_info.hparams
        assert hp["activation"].string_value == row["params"]["activation"]
        assert hp["seed"].string_value == "0" and hp["scenario"].string_value == "paper"  # an integer reads 0
        experiment = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
        assert "summary/est_error_rms" in {m.name.tag for m in experiment.metric_infos}
        assert "summary/goal_error" in ea.Tags()["scalars"]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            bank, info = load_observer(tmp_path / row["artifacts"]["checkpoint"])
        assert info.provenance["run_id"] == row["run_id"]
        assert (bank.batch, bank.n_agents) == (1, 4)

    again = run_sweep(sweep, tmp_path, workers=1, progress=False)
    assert (again.ran, again.skipped) == (0, 2)
    assert len(read_rows(tmp_path)) == 2


@pytest.mark.slow
def test_local_and_ray_give_the_same_rows(tmp_path):
    ray = pytest.importorskip("ray", reason="the Ray backend needs the extra: pip install -e .[ray]")
    sweep = parse_sweep(grid({"activation": ["tanh", "sin"], "mode": ["cbf", "aicbf"]}, seeds=[0, 1]))
    assert len(sweep.runs) == 8
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        local = run_sweep(sweep, tmp_path / "local", workers=2, tensorboard=False, progress=False, report=False)
        ray.init(num_cpus=2, include_dashboard=False)
        try:
            remote = run_sweep(sweep, tmp_path / "ray", backend="ray", tensorboard=False, progress=False,
                               report=False)
        finally:
            ray.shutdown()
    pids = {r["timing"]["pid"] for r in local.rows}
    assert os.getpid() not in pids and len(pids) == 2  # two worker processes did the local runs
    assert local.failed == remote.failed == 0
    by_id = {r["run_id"]: comparable_row(r) for r in read_rows(tmp_path / "local")}
    assert by_id == {r["run_id"]: comparable_row(r) for r in read_rows(tmp_path / "ray")}
    assert set(by_id) == {r.run_id for r in sweep.runs}


@pytest.mark.slow
def test_sigterm_then_resume_runs_every_configuration_once(tmp_path, wait_until):
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(
        '[sweep]\nscenario = "paper"\nseeds = [0, 1, 2]\ntensorboard = false\n[base]\nT = 0.3\n'
        '[axes]\nactivation = ["tanh", "sin"]\nmode = ["cbf", "aicbf"]\n'
    )
    out = tmp_path / "out"
    results = out / "results.jsonl"
    cmd = [sys.executable, "-m", "aicbf_torch.sweeps", str(sweep_file), "--out", str(out), "--workers", "2",
           "--quiet"]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: results.exists() and results.read_bytes().count(b"\n") >= 1, while_running=proc)
        assert proc.poll() is None, f"the sweep ended before SIGTERM: {proc.communicate()}"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "run the same command again to resume" in err
    first = read_rows(results)
    assert 1 <= len(first) < 12

    resumed = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert f"skipped {len(first)} finished" in resumed.stdout
    rows = read_rows(results)
    ids = [r["run_id"] for r in rows]
    assert len(ids) == len(set(ids)) == 12
    assert {r.run_id for r in load_sweep(sweep_file).runs} == set(ids)
    assert [comparable_row(r) for r in rows[: len(first)]] == [comparable_row(r) for r in first]


AGENTS_3 = ('"external.z0" = [[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0], [2.0, 2.0, 0.0, 0.0]]\n'
            '"external.goals" = [[3.0, 3.0], [4.0, 4.0], [5.0, 5.0]]\n')
GAINS_1 = "".join(f'"external.{k}" = {v}\n' for k, v in (("kp", 0.6), ("kv", 1.0), ("drag", 0.2), ("swirl", 0.0),
                                                         ("maneuver_amp", 0.0), ("maneuver_freq", 1.0),
                                                         ("maneuver_phase", 0.0)))


def test_a_base_that_changes_the_agent_count_consistently_is_checked_as_a_whole():
    import tomllib

    from aicbf_torch.sweeps import parse_sweep

    doc = f'[sweep]\nname = "n3"\nscenario = "random-2"\n[base]\nT = 0.05\n{AGENTS_3}{GAINS_1}[axes]\nalpha = [1.0]\n'
    sweep = parse_sweep(tomllib.loads(doc), source="n3.toml")
    assert all(len(run.overrides["external.z0"]) == 3 for run in sweep.runs)
    with pytest.raises(SweepError, match=r"\[base\]: external.swirl lists 2 values for 3 external agents"):
        parse_sweep(tomllib.loads(doc.replace(GAINS_1, "")), source="n3.toml")


def test_the_configuration_hash_of_a_shipped_scenario_is_stable():
    """Settings added later leave the ids of older sweep runs as they were (a changed id reruns every
    configuration of an existing sweep folder instead of resuming it)."""
    from aicbf_torch.scenarios import get_scenario
    from aicbf_torch.sweeps.spec import config_hash

    assert config_hash(get_scenario("paper")) == "1935d82040592397"
