"""Build hook: the wheel ships the repository's checkpoints, sweep files and benchmarks as package data.

The files stay where the README and the notebooks name them (``checkpoints/*.safetensors``,
``notebooks/sweeps/*.toml``, ``benchmarks/*.py``); building copies them into
``aicbf_torch/data/checkpoints/``, ``sweeps/`` and ``benchmarks/``, where :mod:`aicbf_torch.data`
finds them through importlib.resources.
Everything else about the package is in pyproject.toml.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
SHIPPED = {"checkpoints": ("checkpoints", "*.safetensors"), "sweeps": ("notebooks/sweeps", "*.toml"),
           "benchmarks": ("benchmarks", "*.py")}
"""Folder in aicbf_torch/data -> (repository folder, file pattern)."""


class BuildPyWithData(build_py):
    """``build_py`` that also copies the shipped files into the built package."""

    def run(self) -> None:
        super().run()
        if self.editable_mode:
            return  # an editable install reads the repository's folders directly
        for target, (folder, pattern) in SHIPPED.items():
            files = sorted((HERE / folder).glob(pattern))
            if not files:
                raise RuntimeError(f"no {pattern} in {folder}/: the package would ship without them")
            dest = Path(self.build_lib) / "aicbf_torch" / "data" / target
            dest.mkdir(parents=True, exist_ok=True)
            for src in files:
                shutil.copyfile(src, dest / src.name)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = list(super().get_outputs(include_bytecode))
        if not self.editable_mode:
            for target, (folder, pattern) in SHIPPED.items():
                dest = Path(self.build_lib) / "aicbf_torch" / "data" / target
                outputs += [str(dest / src.name) for src in sorted((HERE / folder).glob(pattern))]
        return outputs


setup(cmdclass={"build_py": BuildPyWithData})
