"""``aicbf bench``: a tiny smoke run of the benchmark code (seconds, not figures)."""

from __future__ import annotations

import argparse
import json

import pytest

from aicbf_torch.bench import TARGETS, add_bench_command

pytest.importorskip("cvxpy")


def test_bench_command_writes_every_key(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="aicbf")
    add_bench_command(parser.add_subparsers())
    out = tmp_path / "bench.json"
    args = parser.parse_args(["bench", "--quick", "--scale", "0.05", "--out", str(out)])
    assert args.func(args) == 0
    result = json.loads(out.read_text())
    for key in TARGETS:
        assert isinstance(result[key], float) and result[key] > 0, key
        assert result["targets"][key]["measured"] == result[key]
    breakdown = result["paper_b1"]["breakdown_us"]
    for key in ("observer_and_law", "barrier_rows_and_clf", "qp_build", "qp_solve"):
        assert breakdown[key] > 0, key
    assert set(result["batch_scaling"]) == {"1", "64", "1024"}
    assert result["batch_scaling"]["1024"]["solver"] == "torch_batched"
    assert set(result["agent_scaling"]) == {"1", "4", "16", "64"}
    assert result["bare_piqp_us"] > 0 and "piqp.DenseSolver" in result["bare_piqp_method"]
    assert result["numpy_cvxpy_reference"]["max_abs_state_difference_vs_toolkit"] < 1e-5
    extra = result["per_scenario_at_b1024"]
    per_scenario = result["batch_scaling"]["1024"]["per_scenario_us"]
    assert extra["step_over_bare_piqp"] == pytest.approx(per_scenario / result["bare_piqp_us"])
    assert extra["speedup_vs_numpy_cvxpy"] == pytest.approx(
        result["numpy_cvxpy_reference"]["rebuild_step_us"] / per_scenario)
    printed = capsys.readouterr().out
    assert "p1_step_over_bare_piqp" in printed and "per scenario at B=1024" in printed
