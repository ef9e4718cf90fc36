"""``--device``: runs on the named torch device; a device the machine lacks is refused before the run."""

from __future__ import annotations

import json

import pytest
import torch

from aicbf_torch import get_scenario, simulate
from aicbf_torch.cli import main

FAST = ["--T", "0.05", "--no-figures", "--no-tensorboard", "--quiet"]
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("aicbf: error: "), err
    return err[0]


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
@pytest.mark.parametrize("command", [["run", "paper", *FAST], ["compare", "paper", *FAST],
                                     ["montecarlo", "random", "--seeds", "0:2", "--T", "0.05", "--quiet"]])
def test_absent_cuda_is_refused_with_the_fix(command, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([*command, "--out", str(out), "--device", "cuda"]) == 2
    line = _one_error_line(capsys)
    assert "CUDA is not available on this machine (torch.cuda.is_available() is False)" in line
    assert "--device cpu" in line
    assert not out.exists()


def test_device_cpu_runs(tmp_path, capsys):
    assert main(["run", "paper", *FAST, "--out", str(tmp_path / "run"), "--device", "cpu"]) == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["steps"] == 5


def test_a_device_name_torch_does_not_know_is_refused(tmp_path, capsys):
    assert main(["run", "paper", *FAST, "--out", str(tmp_path / "run"), "--device", "gpu0"]) == 2
    assert "not a torch device name" in _one_error_line(capsys)


@needs_cuda
def test_short_run_on_cuda_matches_cpu():
    cfg = get_scenario("paper/full-output", T=0.2)
    cpu = simulate(cfg)
    gpu = simulate(cfg.replace(device="cuda"))
    assert gpu.bank.zhat.device.type == "cuda"
    assert gpu.summary["collisions"] == cpu.summary["collisions"]
    assert abs(gpu.summary["goal_error"] - cpu.summary["goal_error"]) < 1e-6
