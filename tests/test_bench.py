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
    args = parser.parse_args(["bench", "--quick", "--scale", "0.05", "--no-peer", "--no-export", "--out", str(out)])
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


@pytest.mark.slow
def test_the_exported_stage_reports_its_costs_and_a_failed_build(monkeypatch):
    """The bench's AOTInductor stage on a machine where the build fails: every time is measured, the failure
    is reported, the user's package cache is left alone (a temporary one is used)."""
    import torch

    from aicbf_torch import bench, exporting
    from aicbf_torch.scenarios import get_scenario

    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler found")

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", broken)
    monkeypatch.setenv(exporting.CACHE_ENV, "/nonexistent/aicbf-cache")
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler found"):
        out = bench._exported_stage(get_scenario("paper/full-output", T=0.03), 1, breakdown=True)
    assert out["step_us"] > 0 and out["steady_step_us"] > 0 and out["cold_run_s"] > 0 and out["warm_run_s"] > 0
    assert out["build_s"] == 0 and out["export_s"] > 0
    assert set(out["fell_back_to_eager"]) == {"ControlHalf", "PlantWithInside"}
    assert out["breakdown_us"]["control"] > 0
    assert exporting.cache_dir() == exporting.Path("/nonexistent/aicbf-cache/aoti")  # restored after the stage
