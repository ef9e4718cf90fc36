"""The README's Python example runs as written."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")
def test_readme_python_example_runs(tmp_path, monkeypatch, capsys):
    blocks = python_blocks()
    assert blocks, "the README has no python example"
    monkeypatch.chdir(tmp_path)
    for code in blocks:
        exec(compile(code, str(README), "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out
    assert "collisions" in out and "user_module" in out
    assert (tmp_path / "my_observers.safetensors").stat().st_size > 0


def test_readme_commands_exist():
    text = README.read_text()
    assert "bash scripts/setup.sh && aicbf run paper/full-output --out runs/paper" in text
    full = 'bash scripts/setup.sh --dev && python3 -m pytest -m "slow or not slow" -n 2'
    assert full in text
    assert full in (README.parent / ".ci" / "run").read_text(), "CI runs the README's test command"
    assert (README.parent / "scripts" / "setup.sh").exists()
