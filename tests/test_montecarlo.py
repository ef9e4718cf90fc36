"""The batched Monte Carlo command and its outputs."""

from __future__ import annotations

import json

import pytest

from aicbf_torch.cli import main
from aicbf_torch.exceptions import ConfigError
from aicbf_torch.montecarlo import parse_seeds, read_results, run_montecarlo, wilson_interval


def test_wilson_interval():
    lo, hi = wilson_interval(0, 500)
    assert lo == 0.0 and 0.005 < hi < 0.01
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-3) and hi == pytest.approx(0.5962, abs=1e-3)


def test_parse_seeds():
    assert parse_seeds("0:3") == [0, 1, 2] and parse_seeds("2-4") == [2, 3, 4] and parse_seeds("5,1") == [5, 1]
    with pytest.raises(ConfigError, match="--seeds"):
        parse_seeds("a:b")


def test_montecarlo_command_writes_all_outputs_and_resumes(tmp_path, capsys):
    out = tmp_path / "mc"
    args = ["montecarlo", "random", "--seeds", "0:3", "--modes", "none,oracle", "--T", "1", "--out", str(out),
            "--quiet"]
    assert main(args) == 0
    for name in ("results.jsonl", "montecarlo.json", "montecarlo.md", "montecarlo.png"):
        assert (out / name).stat().st_size > 0, name
    rows = read_results(out / "results.jsonl")
    assert sorted((r["seed"], r["mode"]) for r in rows) == [(s, m) for s in range(3) for m in ("none", "oracle")]
    doc = json.loads((out / "montecarlo.json").read_text())
    for mode in ("none", "oracle"):
        a = doc["modes"][mode]
        for key in ("scenarios", "collision_rate", "collision_ci95", "goal_rate", "median_time_to_goal",
                    "min_distance_quantiles", "bound_validity", "own_barrier_negative_steps", "qp_failures",
                    "relaxed_steps"):
            assert key in a, key
        assert a["scenarios"] == 3
    assert "versus_oracle" in doc and "| oracle |" in (out / "montecarlo.md").read_text()
    # distinct scenarios: every seed has its own geometry
    assert len({tuple(r["metrics"]["min_true_distance_per_agent"]) for r in rows if r["mode"] == "none"}) == 3
    assert main(args) == 0  # resumed: nothing run twice
    assert len(read_results(out / "results.jsonl")) == 6


def test_montecarlo_refuses_bad_input(tmp_path):
    with pytest.raises(ConfigError, match="not a seeded family"):
        run_montecarlo("paper", [0], ["none"], tmp_path)
    with pytest.raises(ConfigError, match="unknown mode"):
        run_montecarlo("random", [0], ["nonsense"], tmp_path)
    assert main(["montecarlo", "random", "--seeds", "x", "--out", str(tmp_path)]) == 2


def test_montecarlo_local_workers_match_inline(tmp_path):
    inline = run_montecarlo("random-2", [5, 6], ["oracle"], tmp_path / "a", T=0.5, chunk_size=1)
    pooled = run_montecarlo("random-2", [5, 6], ["oracle"], tmp_path / "b", T=0.5, workers=2, chunk_size=1)
    key = sorted((r["seed"], r["metrics"]["min_true_distance"]) for r in inline)
    assert key == sorted((r["seed"], r["metrics"]["min_true_distance"]) for r in pooled)


def test_montecarlo_refuses_reserved_settings_and_bad_chunks(tmp_path):
    with pytest.raises(ConfigError, match="set by the Monte Carlo itself"):
        run_montecarlo("random", [0], ["none"], tmp_path, overrides={"seed": 3})
    with pytest.raises(ConfigError, match="chunk_size"):
        run_montecarlo("random", [0], ["none"], tmp_path, chunk_size=-1)
    assert main(["montecarlo", "random", "--seeds", "0:1", "--set", "T=3", "--out", str(tmp_path)]) == 2


def test_montecarlo_resumes_only_rows_of_the_same_settings(tmp_path):
    first = run_montecarlo("random-2", [1], ["oracle"], tmp_path, T=0.3)
    other = run_montecarlo("random-2", [1], ["oracle"], tmp_path, T=0.3, overrides={"controller.r_min": 0.6})
    assert len(first) == len(other) == 1 and first[0]["settings"] != other[0]["settings"]
    assert len(read_results(tmp_path / "results.jsonl")) == 2


def test_duplicate_seeds_and_modes_count_once(tmp_path):
    rows = run_montecarlo("random-2", [1, 1, 2], ["none", "none"], tmp_path, T=0.2)
    assert sorted((r["seed"], r["mode"]) for r in rows) == [(1, "none"), (2, "none")]
    assert len(read_results(tmp_path / "results.jsonl")) == 2
