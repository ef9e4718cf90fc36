"""Settings coerced once from the config dataclasses' field types, with errors that name the key."""

from __future__ import annotations

import pytest

from aicbf_torch import get_scenario
from aicbf_torch.cli import main
from aicbf_torch.exceptions import ConfigError


def test_per_agent_lists_and_numeric_coercion_are_accepted():
    cfg = get_scenario("paper", **{"external.kp": [0.6, 0.5, 0.6, 0.7], "external.swirl": [0.1, 0, 0, -0.1],
                                   "law.alpha": 2, "observer.width": 16.0})
    assert cfg.external.kp == [0.6, 0.5, 0.6, 0.7] and cfg.external.swirl == [0.1, 0.0, 0.0, -0.1]
    assert cfg.law.alpha == 2.0 and isinstance(cfg.law.alpha, float)
    assert cfg.observer.width == 16 and isinstance(cfg.observer.width, int)


@pytest.mark.parametrize(("key", "value", "message"), [
    ("x0", 5, "takes a list of numbers, got 5"),
    ("x0", ["a", "b", "c", "d"], "takes a list of numbers"),
    ("law.alpha", float("inf"), "numbers must be finite"),
    ("law.alpha", float("nan"), "numbers must be finite"),
    ("observer.width", 1.5, "takes an integer"),
    ("controller.margin_rate", 1, "takes true or false"),
    ("controller.u_max", "big", "takes a number or a list of numbers or null"),
    ("law.alpha.x", 1, "'law.alpha' is a setting, not a section"),
    ("lw.alpha", 1, "sections there: controller, external, law, observer, robust"),
])
def test_wrong_values_are_refused_naming_the_key(key, value, message):
    with pytest.raises(ConfigError, match="'" + key.split(".")[0]) as err:
        get_scenario("paper", **{key: value})
    assert message in str(err.value)


def test_cli_refuses_a_non_finite_setting_up_front(capsys):
    assert main(["run", "paper", "--T", "0.05", "--set", "law.alpha=Infinity", "--no-figures", "--no-tensorboard",
                 "--out", "/nonexistent/never-written"]) == 2
    assert "law.alpha" in capsys.readouterr().err
