"""``aicbf config SCENARIO``: the whole config as TOML with a doc line per key, round-tripping to the config."""

from __future__ import annotations

import dataclasses
import tomllib

import pytest

from aicbf_torch.cli import main
from aicbf_torch.scenarios import get_scenario
from aicbf_torch.scenarios.describe import UNDOCUMENTED, config_toml, field_docs


def _dotted_keys(cfg: object, prefix: str = "") -> set[str]:
    keys: set[str] = set()
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            keys |= _dotted_keys(value, prefix + f.name + ".")
        else:
            keys.add(prefix + f.name)
    return keys


def _key_of(line: str) -> str:
    """The dotted key of a ``key = value`` line, or of a commented-out unset ``# "key" =`` line."""
    return line.removeprefix("# ").split(" = ", 1)[0].rstrip(" =").strip('"')


@pytest.mark.parametrize("name", ["paper", "fig11/full-output"])
def test_printed_toml_parses_documents_every_key_and_round_trips(name: str) -> None:
    cfg = get_scenario(name)
    text = config_toml(cfg)
    parsed = tomllib.loads(text)["base"]

    lines = text.splitlines()
    setting_lines = [i for i, line in enumerate(lines) if " = " in line and not line.startswith("# ")
                     or line.startswith('# "') and line.rstrip().endswith("# unset")]
    printed = {_key_of(lines[i]) for i in setting_lines}
    assert printed == _dotted_keys(cfg)  # every setting, set or unset, is printed once
    for i in setting_lines:
        doc = lines[i - 1]
        assert doc.startswith("# ") and len(doc) > 12, f"{lines[i]!r} has no doc line"
        assert UNDOCUMENTED not in doc, f"{_key_of(lines[i])} is missing from its dataclass's Attributes section"
        assert "``" not in doc and ":class:" not in doc

    unset = {k for k in _dotted_keys(cfg) if k not in parsed}
    assert unset, "the shipped scenarios leave some settings unset (None)"
    assert get_scenario(name, **parsed) == cfg
    changed = get_scenario(name, **{**parsed, "law.alpha": parsed["law.alpha"] * 2})
    assert changed != cfg


def test_field_docs_reads_joined_and_continued_entries() -> None:
    from aicbf_torch.control.config import ControllerConfig

    docs = field_docs(ControllerConfig)
    assert docs["class_k"] == docs["class_k_gain"] and "class-K" in docs["class_k"]
    assert "implausible_input_steps" in docs["u_plausible"]  # a continuation line is kept
    assert docs["p"].startswith("weight of `delta^2`")


def test_cli_config_prints_overrides_and_refuses_unknown_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "paper", "--set", "law.alpha=2", "--T", "3"]) == 0
    parsed = tomllib.loads(capsys.readouterr().out)["base"]
    assert parsed["law.alpha"] == 2.0 and parsed["T"] == 3.0
    assert main(["config", "paper", "--set", "law.alpah=2"]) == 2
    assert "law.alpah" in capsys.readouterr().err
