"""The package's layers: lower layers import no higher one at run time (type-only imports allowed)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "aicbf_torch"

FORBIDDEN = {
    "sim": ("scenarios", "experiment", "montecarlo", "sweeps", "logging", "cli"),
    "control": ("sim", "scenarios", "observers", "laws", "montecarlo", "sweeps"),
    "observers": ("laws", "sim", "control", "scenarios"),
    "barriers": ("sim", "control", "scenarios", "observers"),
    "checkpoints": ("sim", "training", "experiment", "montecarlo", "sweeps"),
}


def _runtime_imports(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every import outside ``if TYPE_CHECKING:``, relative ones resolved to the package."""
    tree = ast.parse(path.read_text())
    package = path.relative_to(PACKAGE.parent).with_suffix("").parts[:-1]
    skipped: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skipped.update(id(n) for child in node.body for n in ast.walk(child))
    out = []
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = list(package[: len(package) - node.level + 1])
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name))
        elif isinstance(node, ast.Import):
            out.extend((node.lineno, alias.name) for alias in node.names)
    return out


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_a_layer_imports_no_higher_layer(layer: str) -> None:
    bad = []
    for path in sorted((PACKAGE / layer).rglob("*.py")):
        for line, name in _runtime_imports(path):
            parts = name.split(".")
            if parts[0] == "aicbf_torch" and len(parts) > 1 and parts[1] in FORBIDDEN[layer]:
                bad.append(f"{path.relative_to(PACKAGE)}:{line} imports {name}")
    assert not bad, "\n".join(bad)
