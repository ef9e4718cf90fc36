"""The notebooks are stored without outputs and execute without error in their quick configuration."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat", reason="the notebook tests need the dev extra: pip install -e .[dev]")
nbclient = pytest.importorskip("nbclient", reason="the notebook tests need the dev extra: pip install -e .[dev]")
pytest.importorskip("ipykernel", reason="the notebook tests need the dev extra: pip install -e .[dev]")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ["01_paper_reproduction", "02_observer_ablation", "03_checkpoints"]
KERNEL = "aicbf-test-python"


@pytest.fixture(scope="module")
def kernel_name(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A kernel spec that runs ipykernel on this interpreter, so no installed kernel spec is needed."""
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "aicbf test (this interpreter)",
        "language": "python",
    }))
    mp = pytest.MonkeyPatch()
    mp.setenv("JUPYTER_PATH", str(root))
    yield KERNEL
    mp.undo()


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_stored_without_outputs(name: str):
    book = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    nbformat.validate(book)
    for cell in book.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{name}: strip the outputs"


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes(name: str, kernel_name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("AICBF_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("AICBF_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.setenv("PYTHONWARNINGS", "ignore")
    book = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    client = nbclient.NotebookClient(
        book, kernel_name=kernel_name, timeout=300, resources={"metadata": {"path": str(NOTEBOOKS)}}
    )
    client.execute()
    errors = [o for c in book.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    assert any(tmp_path.iterdir()), f"{name} wrote nothing under AICBF_NOTEBOOK_OUT"
