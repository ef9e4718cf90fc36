"""Every ``aicbf`` command has a one-line help and a user-facing description, free of docstring markup."""

from __future__ import annotations

import argparse
import contextlib
import io

import pytest

from aicbf_torch.cli import build_parser, main

MARKUP = ("``", ":class:", ":func:", ":mod:", ":data:", ":meth:", "Args:", "Returns:", "Raises:")


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], str, str]]:
    """``(argv prefix, one-line help, description)`` of every (nested) sub-command."""
    found = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                found.append(((*path, name), helps.get(name) or "", sub.description or ""))
                found += _commands(sub, (*path, name))
    return found


COMMANDS = _commands(build_parser())


def test_the_commands_are_found() -> None:
    names = {path[0] for path, _, _ in COMMANDS}
    assert {"list", "config", "run", "compare", "claims", "montecarlo", "ablate", "bench", "train-observer"} <= names


@pytest.mark.parametrize("path,help_,description", COMMANDS, ids=[" ".join(c[0]) for c in COMMANDS])
def test_every_command_has_help_and_description(path: tuple[str, ...], help_: str, description: str) -> None:
    assert help_.strip() and "\n" not in help_, f"aicbf {' '.join(path)} has no one-line help"
    assert len(description) > len(help_) / 2 and description != help_, f"aicbf {' '.join(path)} has no description"
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as stop:
        main([*path, "--help"])
    assert stop.value.code == 0
    text = out.getvalue()
    assert description.split()[0] in text
    for mark in MARKUP:
        assert mark not in text, f"aicbf {' '.join(path)} --help shows docstring markup {mark!r}"


def test_top_level_help_and_set_help_point_at_the_keys() -> None:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        main(["--help"])
    assert not any(mark in out.getvalue() for mark in MARKUP)
    for command in ("run", "compare", "montecarlo", "ablate", "train-observer"):
        out = io.StringIO()
        with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
            main([command, "--help"])
        assert "aicbf config" in " ".join(out.getvalue().split()), f"{command} --set help names no way to list keys"
