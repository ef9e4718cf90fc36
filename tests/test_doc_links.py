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
