"""``aicbf bench``: a tiny smoke run of the benchmark code (seconds, not figures)."""

from __future__ import annotations

import argparse
import json

import pytest

from aicbf_torch.bench import TARGETS, add_bench_command

pytest.importorskip("cvxpy")


@pytest.mark.slow
def test_bench_command_writes_every_key(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="aicbf")
    add_bench_command(parser.add_subparsers())
    out = tmp_path / "bench.json"
    args = parser.parse_args(["bench", "--quick", "--scale", "0.05", "--no-peer", "--out", str(out)])
    assert args.func(args) == 0
    result = json.loads(out.read_text())
    assert set(result["targets"]) == set(TARGETS)
    for key in ("mlp_over_shipped", "function_barrier_over_shipped"):
        assert isinstance(result["ratios"][key], float) and result["ratios"][key] > 0, key
    for key in ("b1_over_jax_scan", "b1024_over_jax_vmap", "n64_over_jax"):
        assert result["ratios"][key] is None and result["targets"][key]["met"] is None  # no peer in this run
    for stage in ("b1", "b1024", "n64", "mlp", "function_barrier", "shipped_same_length"):
        r = result[stage]
        assert r["eager"]["step_us"] > 0 and r["compiled"]["step_us"] > 0, stage
        assert "fell_back_to_eager" not in r["compiled"], (stage, r["compiled"])
        assert r["best"] == min(r["eager"]["step_us"], r["compiled"]["step_us"])
    for key in ("measure", "control", "qp", "metrics", "integrate"):
        assert result["b1"]["eager"]["breakdown_us"][key] > 0, key
        assert result["b1"]["compiled"]["breakdown_us"][key] > 0, key
    assert result["bare_piqp_us"] > 0 and "piqp.DenseSolver" in result["bare_piqp_method"]
    assert result["numpy_cvxpy_reference"]["max_abs_state_difference_vs_toolkit"] < 1e-5
    assert "skipped" in result["jax_peer"]
    printed = capsys.readouterr().out
    assert "B=1 per step: eager" in printed and "b1_over_jax_scan" in printed
