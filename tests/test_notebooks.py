"""The notebooks are stored without outputs, have a parameters cell, and execute with small parameters."""

from __future__ import annotations

import ast
import json
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat", reason="the notebook tests need the dev extra: pip install -e .[dev]")
papermill = pytest.importorskip("papermill", reason="the notebook tests need the dev extra: pip install -e .[dev]")
pytest.importorskip("ipykernel", reason="the notebook tests need the dev extra: pip install -e .[dev]")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
KERNEL = "aicbf-test-python"
SMALL: dict[str, dict] = {
    "01_paper_reproduction": {"T": 0.5, "FIG11_T": 0.3, "TENSORBOARD": False},
    "02_observer_ablation": {"SEEDS": "0:2", "T": 0.3, "WORKERS": 1},
    "03_checkpoints": {"T_TRAIN": 0.5, "T_RUN": 0.3, "WINDOW": 0.1},
    "04_your_observer": {"T_TRAIN": 0.5, "SEEDS": [0, 1, 2], "T_MC": 0.3},
}
"""Each notebook's parameters for the test: short runs, few seeds."""
WRITES: dict[str, list[str]] = {
    "01_paper_reproduction": ["summary.json", "fig4_snapshots.png", "fig5_trajectories.png", "fig6a_estimates.png",
                              "fig7_weights.png", "fig8_tracking.png", "fig9_barriers.png", "fig10_delta.png",
                              "fig11/fig11_comparison.png", "fig11/comparison.json"],
    "02_observer_ablation": ["*/results.jsonl", "*/ranking.md", "*/ranking.png", "*/sweep.json"],
    "03_checkpoints": ["paper-full-output.safetensors", "warm_start.png"],
    "04_your_observer": ["my_observer.safetensors", "montecarlo.json", "montecarlo.md", "montecarlo.png"],
}
"""What each notebook writes under ``OUT/<notebook>/`` (glob patterns)."""
NAMES = sorted(SMALL)


def test_every_notebook_is_tested():
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == NAMES == sorted(WRITES)


@pytest.fixture(scope="module")
def kernel_name(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A kernel spec that runs ipykernel on this interpreter (inheriting the environment, so PYTHONPATH too)."""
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


def parameter_names(book) -> set[str]:
    """The names the first code cell (which must be tagged ``parameters``) assigns."""
    cell = next(c for c in book.cells if c.cell_type == "code")
    assert "parameters" in cell.metadata.get("tags", []), "the first code cell must be tagged 'parameters'"
    return {target.id for node in ast.parse(cell.source).body if isinstance(node, ast.Assign)
            for target in node.targets if isinstance(target, ast.Name)}


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_stored_without_outputs(name: str):
    book = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    nbformat.validate(book)
    for cell in book.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{name}: strip the outputs"


@pytest.mark.parametrize("name", NAMES)
def test_notebook_has_a_parameters_cell_and_no_hidden_switches(name: str):
    book = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    names = parameter_names(book)
    assert "OUT" in names and set(SMALL[name]) <= set(names), f"{name}: the test overrides unknown parameters"
    source = "\n".join(c.source for c in book.cells)
    for hidden in ("os.environ", "simplefilter", "filterwarnings", "AICBF_NOTEBOOK"):
        assert hidden not in source, f"{name}: {hidden} hides a switch or warnings from the reader"


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes_with_small_parameters(name: str, kernel_name: str, tmp_path: Path):
    out = tmp_path / "out"
    started = time.perf_counter()
    book = papermill.execute_notebook(
        str(NOTEBOOKS / f"{name}.ipynb"), str(tmp_path / f"{name}.ipynb"),
        parameters={**SMALL[name], "OUT": str(out)}, kernel_name=kernel_name,
        cwd=str(tmp_path),  # any folder: the notebooks name the shipped files they read
        progress_bar=False, execution_timeout=300,
    )
    elapsed = time.perf_counter() - started
    outputs = [o for c in book.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("injected-parameters" in c.metadata.get("tags", []) for c in book.cells)
    folder = out / name
    missing = [pattern for pattern in WRITES[name] if not list(folder.glob(pattern))]
    assert not missing, f"{name} did not write {missing} under {folder}"
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert images, f"{name} showed no figure"
    print(f"{name}: executed in {elapsed:.1f} s")
