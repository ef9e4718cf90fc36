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

    @dataclasses.dataclass
    class Joined:
        """Settings.

        Attributes:
            low, high: the two ends of a range.
        """

        low: float = 0.0
        high: float = 1.0

    docs = field_docs(Joined)
    assert docs["low"] == docs["high"] == "the two ends of a range."
    docs = field_docs(ControllerConfig)
    assert "class-K" in docs["class_k"] and "gain" in docs["class_k_gain"]
    assert "implausible_input_steps" in docs["u_plausible"]  # a continuation line is kept
    assert docs["p"].startswith("weight of `delta^2`")


@pytest.mark.parametrize("name", ["paper", "random", "swarm-circle-4"])
def test_every_printed_key_has_a_doc_line_of_its_own(name: str) -> None:
    lines = config_toml(get_scenario(name)).splitlines()
    docs: dict[str, list[str]] = {}
    for i, line in enumerate(lines):
        if (" = " in line and not line.startswith("# ")) or (line.startswith('# "') and line.endswith("# unset")):
            docs.setdefault(lines[i - 1], []).append(_key_of(line))
    shared = {doc: keys for doc, keys in docs.items() if len(keys) > 1}
    assert not shared, shared


def test_run_reads_the_settings_aicbf_config_printed(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "random", "--T", "0.2", "--set", "law.alpha=2"]) == 0
    settings = tmp_path / "mine.toml"
    settings.write_text(capsys.readouterr().out)
    out = tmp_path / "run"
    assert main(["run", "--config", str(settings), "--set", "dt=0.02", "--out", str(out), "--no-figures",
                 "--no-tensorboard", "--quiet"]) == 0
    import json

    ran = json.loads((out / "summary.json").read_text())["config"]
    assert ran == get_scenario("random", T=0.2, dt=0.02, **{"law.alpha": 2.0}).to_dict()
    capsys.readouterr()
    assert main(["run", "paper", "--config", str(settings), "--out", str(tmp_path / "other")]) == 2
    assert "holds the settings of scenario 'random-4'" in capsys.readouterr().err
    (tmp_path / "bad.toml").write_text("T = [")
    assert main(["run", "--config", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "bad")]) == 2
    assert "is not a TOML file" in capsys.readouterr().err
    assert main(["run", "--out", str(tmp_path / "none")]) == 2
    assert "name a scenario" in capsys.readouterr().err


def test_cli_config_prints_overrides_and_refuses_unknown_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "paper", "--set", "law.alpha=2", "--T", "3"]) == 0
    parsed = tomllib.loads(capsys.readouterr().out)["base"]
    assert parsed["law.alpha"] == 2.0 and parsed["T"] == 3.0
    assert main(["config", "paper", "--set", "law.alpah=2"]) == 2
    assert "law.alpah" in capsys.readouterr().err
