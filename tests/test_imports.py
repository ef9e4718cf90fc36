"""`import aicbf_torch` stays cheap: the heavy optional libraries load only where they are used."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(code: str) -> str:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120,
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
