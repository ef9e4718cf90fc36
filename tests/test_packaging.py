"""The wheel ships the checkpoints, sweep files and py.typed; shipped files are found by name from any folder."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from aicbf_torch.checkpoints import read_checkpoint_info
from aicbf_torch.cli import main
from aicbf_torch.data import resolve, shipped_names

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = sorted((ROOT / "checkpoints").glob("*.safetensors"))
SWEEPS = sorted((ROOT / "notebooks" / "sweeps").glob("*.toml"))
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    if shutil.which("pip") is None and subprocess.run([sys.executable, "-m", "pip", "--version"],
                                                     capture_output=True).returncode != 0:
        pytest.skip("pip is not available")
    out = tmp_path_factory.mktemp("wheel")
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation",
                           "-q", "-w", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    (path,) = out.glob("aicbf_torch-*.whl")
    return path


def test_wheel_ships_checkpoints_sweeps_and_py_typed(wheel):
    assert CHECKPOINTS and SWEEPS
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        assert "aicbf_torch/py.typed" in names
        for src in CHECKPOINTS:
            assert zf.read(f"aicbf_torch/data/checkpoints/{src.name}") == src.read_bytes()
        for src in SWEEPS:
            assert zf.read(f"aicbf_torch/data/sweeps/{src.name}") == src.read_bytes()
        for src in (ROOT / "benchmarks").glob("*.py"):
            assert zf.read(f"aicbf_torch/data/benchmarks/{src.name}") == src.read_bytes()


@pytest.mark.slow
def test_installed_layout_reads_shipped_files_through_importlib_resources(wheel, tmp_path):
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as zf:
        zf.extractall(site)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    script = (
        "import aicbf_torch.data as d; from aicbf_torch.checkpoints import read_checkpoint_info;"
        "p = d.resolve('checkpoints', 'checkpoints/paper.safetensors'); s = d.resolve('sweeps', 'quick');"
        "print(d.__file__); print(p); print(s); print(read_checkpoint_info('paper-full-output').output_dim)"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    done = subprocess.run([sys.executable, "-W", "ignore", "-c", script], capture_output=True, text=True,
                          cwd=elsewhere, env=env, timeout=600)
    assert done.returncode == 0, done.stderr
    module, ckpt, sweep, p = done.stdout.split()
    assert Path(module).is_relative_to(site)
    assert Path(ckpt) == site / "aicbf_torch" / "data" / "checkpoints" / "paper.safetensors"
    assert Path(sweep) == site / "aicbf_torch" / "data" / "sweeps" / "quick.toml"
    assert p == "4"


def test_names_resolve_to_shipped_files_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert shipped_names("checkpoints") == sorted(p.stem for p in CHECKPOINTS)
    assert shipped_names("sweeps") == sorted(p.stem for p in SWEEPS)
    for given in ("paper", "paper.safetensors", "checkpoints/paper.safetensors"):
        assert resolve("checkpoints", given).read_bytes() == (ROOT / "checkpoints" / "paper.safetensors").read_bytes()
    for given in ("quick", "quick.toml", "sweeps/quick.toml", "notebooks/sweeps/quick.toml"):
        assert resolve("sweeps", given).samefile(ROOT / "notebooks" / "sweeps" / "quick.toml")
    assert read_checkpoint_info("checkpoints/paper.safetensors").output_dim == 2
    # a file of the user's own wins; unknown names and other folders stay as given
    (tmp_path / "checkpoints").mkdir()
    own = tmp_path / "checkpoints" / "paper.safetensors"
    own.write_bytes(b"mine")
    assert resolve("checkpoints", "checkpoints/paper.safetensors") == Path("checkpoints/paper.safetensors")
    assert resolve("checkpoints", "nope") == Path("nope")
    assert resolve("sweeps", "other/quick.toml") == Path("other/quick.toml")


def test_ablate_dry_run_takes_a_shipped_sweep_by_name(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["ablate", "quick", "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    assert "valid runs" in capsys.readouterr().out


def test_checkpoints_readme_example_runs_from_another_folder(tmp_path, monkeypatch):
    import re

    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "checkpoints" / "README.md").read_text(), re.S)
    assert blocks
    monkeypatch.chdir(tmp_path)  # checkpoints/paper.safetensors is the shipped copy here
    scope: dict = {"__name__": "__checkpoints_readme__"}
    for code in blocks:
        exec(compile(code, "checkpoints/README.md", "exec"), scope)
    assert scope["info"].provenance["scenario"] == "paper"
    assert tuple(scope["bank"].zhat.shape) == (1, 4, 4)
