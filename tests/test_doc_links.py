"""References to the docs (README, checkpoints/README.md, docs/, sources, CLI help) point at files and headings
that exist in the repository."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = re.compile(r"(?<![\w/.])((?:\.\./)?docs/[\w./-]+\.md|(?<=\()[\w-]+\.md)(#[\w-]+)?")


def _anchors(markdown: Path) -> set[str]:
    """The heading anchors GitHub and mkdocs give ``markdown`` (lower case, punctuation dropped, spaces to -)."""
    text = re.sub(r"^```.*?^```", "", markdown.read_text(encoding="utf-8"), flags=re.M | re.S)  # no code blocks
    heads = re.findall(r"^#{1,6} +(.+?) *$", text, re.M)
    return {re.sub(r"[\s]+", "-", re.sub(r"[^\w\s-]", "", h).strip().lower()) for h in heads}


def _sources() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "checkpoints" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return files + sorted((ROOT / "aicbf_torch").rglob("*.py"))


def test_every_docs_reference_exists() -> None:
    problems = []
    checked = 0
    for source in _sources():
        text = source.read_text(encoding="utf-8")
        for match in REFERENCE.finditer(text):
            ref, anchor = match.group(1), match.group(2)
            base = ROOT if ref.startswith("docs/") else source.parent  # docs/...: from the top; links: relative
            target = (base / ref).resolve()
            checked += 1
            if not target.is_file():
                problems.append(f"{source.relative_to(ROOT)}: {ref} does not exist")
            elif anchor and anchor[1:] not in _anchors(target):
                problems.append(f"{source.relative_to(ROOT)}: {ref}{anchor} names no heading of {ref}")
    assert checked > 10
    assert not problems, "\n".join(problems)


def test_method_page_states_the_default_barrier() -> None:
    from aicbf_torch.scenarios import SCENARIOS

    text = (ROOT / "docs" / "method.md").read_text(encoding="utf-8")
    assert "why-every-shipped-scenario-runs-position_hocbf" in _anchors(ROOT / "docs" / "method.md")
    barriers = {SCENARIOS.get(name)().controller.barrier for name in SCENARIOS.names()}
    assert barriers == {"position_hocbf"}, "docs/method.md says every shipped scenario runs position_hocbf"
    assert "position_hocbf" in text and "position_hocbf" in (ROOT / "README.md").read_text()[:3000]


def test_the_shipped_claims_json_is_the_table_of_the_reproduction_page():
    """``docs/claims.json`` and the table of ``docs/reproduction.md`` come from one
    ``aicbf claims --update docs/reproduction.md --json docs/claims.json``."""
    import json
    from pathlib import Path

    from aicbf_torch.claims import END, START, markdown_table

    docs = Path(__file__).resolve().parents[1] / "docs"
    text = (docs / "reproduction.md").read_text()
    table = text[text.index(START) + len(START):text.index(END)].strip()
    def rows(markdown: str) -> list[tuple]:  # each row with its measured values as a set (the JSON sorts keys)
        cells = [line.split(" | ") for line in markdown.strip().splitlines()[2:]]
        return [(*c[:3], frozenset(c[3].split("; ")), c[4]) for c in cells]

    assert rows(markdown_table(json.loads((docs / "claims.json").read_text()))) == rows(table)


def test_the_docs_render_their_formulas_without_a_network():
    """Every script the docs load ships with them (MathJax included): nothing is fetched from a CDN."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    config = (root / "mkdocs.yml").read_text()
    scripts = config.split("extra_javascript:", 1)[1].split("\n")
    entries = [line.strip()[2:] for line in scripts[1:] if line.startswith("  - ")]
    assert entries and not [e for e in entries if "://" in e], entries
    assert all((root / "docs" / e).is_file() for e in entries), entries
