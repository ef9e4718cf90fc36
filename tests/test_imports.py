"""`import aicbf_torch` stays cheap: the heavy optional libraries load only where they are used."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(code: str) -> str:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=600,
                          check=True).stdout.strip()


def test_importing_the_package_loads_no_heavy_module():
    code = ("import sys\nimport aicbf_torch\n"
            "print(','.join(m for m in ('torch', 'matplotlib', 'tensorboard', 'scipy', 'ray') if m in sys.modules))")
    assert _run(code) == ""


def test_the_simulator_and_the_cli_load_no_plotting_logging_or_compiler_module():
    code = """
import sys
import aicbf_torch
from aicbf_torch import get_scenario, simulate
import aicbf_torch.cli
assert simulate.__module__ == "aicbf_torch.sim.closed_loop" and callable(aicbf_torch.sim.run_observers)
assert set(aicbf_torch.__all__) <= set(dir(aicbf_torch))
try:
    aicbf_torch.no_such_name
except AttributeError:
    pass
else:
    raise SystemExit("no AttributeError")
heavy = ("matplotlib", "tensorboard", "torch.utils.tensorboard", "ray", "torch._dynamo", "PIL")
print(",".join(m for m in heavy if m in sys.modules))
"""
    assert _run(code) == ""


def test_the_command_lines_help_loads_no_torch():
    code = """
import contextlib, io, sys
from aicbf_torch import cli
for argv in (["--help"], ["run", "--help"], ["montecarlo", "--help"], ["ablate", "--help"], ["bench", "--help"],
             ["checkpoint", "export", "--help"]):
    with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.suppress(SystemExit):
        cli.main(argv)
    assert "usage:" in out.getvalue(), argv
print(",".join(m for m in ("torch", "numpy", "scipy") if m in sys.modules))
"""
    assert _run(code) == ""


def test_the_lazy_packages_export_what_they_list():
    code = """
import aicbf_torch.checkpoints as checkpoints, aicbf_torch.sweeps as sweeps
for package in (checkpoints, sweeps):
    missing = [name for name in package.__all__ if getattr(package, name, None) is None]
    assert not missing, (package.__name__, missing)
    assert set(package.__all__) <= set(dir(package))
try:
    checkpoints.no_such_name
except AttributeError as exc:
    assert "no_such_name" in str(exc)
else:
    raise SystemExit("no AttributeError")
print("ok")
"""
    assert _run(code) == "ok"
