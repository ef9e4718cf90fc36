"""Property-based tests: random ``--set`` items and sweep files give a config or a project error, nothing else."""

from __future__ import annotations

import dataclasses
import datetime
import math
import warnings

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aicbf_torch import get_scenario
from aicbf_torch.cli import _parse_sets
from aicbf_torch.exceptions import AicbfError, ConfigError
from aicbf_torch.scenarios import ScenarioConfig
from aicbf_torch.sweeps.spec import AXIS_KEYS, SWEEP_KEYS, load_sweep, parse_sweep

FAST = settings(max_examples=150, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=40, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow,
                                                                      HealthCheck.function_scoped_fixture])


def _keys(obj: object, prefix: str = "") -> list[str]:
    out = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out.append(prefix + f.name)
            out.extend(_keys(value, prefix + f.name + "."))
        else:
            out.append(prefix + f.name)
    return out


SETTING_KEYS = _keys(get_scenario("paper"))
SMALL_TEXT = st.text(alphabet=st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=12)
KEY = st.one_of(
    st.sampled_from(SETTING_KEYS),
    st.builds(lambda k, tail: f"{k}.{tail}", st.sampled_from(SETTING_KEYS), SMALL_TEXT),
    SMALL_TEXT,
)
JSON_VALUE_TEXT = st.one_of(
    st.sampled_from(["1", "-1", "0", "2.5", "1e999", "-1e999", "NaN", "Infinity", "true", "false", "null", '"x"',
                     "[]", "[1,2]", "[1,2,3,4]", "[0.6,0.6,0.6,0.6]", '["a","b"]', "[[1,2],[3,4]]", "{}",
                     '{"a": 1}', "[" * 5000, "9" * 400, "cuda", "cpu", "tanh", "mlp", "rk4"]),
    st.integers(-10**6, 10**6).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    SMALL_TEXT,
)
ITEM = st.one_of(st.builds(lambda k, v: f"{k}={v}", KEY, JSON_VALUE_TEXT), SMALL_TEXT)


@FAST
@given(items=st.lists(ITEM, min_size=1, max_size=3))
def test_set_items_give_a_config_or_a_config_error(items):
    try:
        overrides = _parse_sets(items)
        cfg = get_scenario("paper", **overrides)
    except ConfigError:
        return
    assert isinstance(cfg, ScenarioConfig)
    assert math.isfinite(cfg.T) and cfg.T > 0 and cfg.dt > 0


SCALAR = st.one_of(
    st.integers(-3, 64),
    st.integers(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    SMALL_TEXT,
    st.sampled_from(["paper", "random-2", "tanh", "sin", "mlp", "grid", "random", "position", "cbf", "aicbf"]),
    st.datetimes(max_value=datetime.datetime(9999, 1, 1)),
    st.dates(),
    st.times(),
)
VALUE = st.recursive(SCALAR, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(SMALL_TEXT, inner, max_size=3)),
                     max_leaves=8)
AXIS_NAME = st.one_of(st.sampled_from(list(AXIS_KEYS)), st.sampled_from(SETTING_KEYS), SMALL_TEXT)
SWEEP_TABLE = st.dictionaries(st.one_of(st.sampled_from(list(SWEEP_KEYS)), SMALL_TEXT), VALUE, max_size=5)
DOCUMENT = st.fixed_dictionaries(
    {},
    optional={
        "sweep": st.one_of(SWEEP_TABLE.map(lambda t: {"scenario": "paper", **t}), SWEEP_TABLE, VALUE),
        "base": st.one_of(st.dictionaries(st.one_of(st.sampled_from(SETTING_KEYS), SMALL_TEXT), VALUE, max_size=3),
                          VALUE),
        "axes": st.one_of(st.dictionaries(AXIS_NAME, st.one_of(st.lists(VALUE, max_size=3), VALUE), max_size=2),
                          VALUE),
        "other": VALUE,
    },
)


def _quick(doc: dict) -> dict:
    """Keep runs cheap to build: a short T, and no more than a handful of combinations."""
    if isinstance(doc.get("base"), dict):
        doc["base"].setdefault("T", 0.05)
    return doc


@SLOW
@given(doc=DOCUMENT)
def test_sweep_documents_give_a_sweep_or_a_project_error(doc):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            sweep = parse_sweep(_quick(doc), source="fuzz.toml")
        except AicbfError:
            return
    assert sweep.runs


@SLOW
@given(data=st.one_of(
    st.binary(max_size=200),
    st.sampled_from([b"\xff\xfe", b"[sweep]\nscenario = \"paper\"\n\xe9", b"[" * 3000, b"a = [" * 3000,
                     b'[sweep]\nscenario = "paper"\n[axes]\nx0 = [[1, 2]]\n',
                     b'[sweep]\nscenario = "paper"\n[base]\nT = inf\n',
                     b'[sweep]\nscenario = "paper"\nmethod = "random"\nsamples = 2\n[axes]\n'
                     b'alpha = {low = -inf, high = inf}\n',
                     b'[sweep]\nscenario = "paper"\n[axes]\nwidth = [1979-05-27]\n']),
    st.text(max_size=200).map(lambda t: ('[sweep]\nscenario = "paper"\n[base]\nT = 0.05\n' + t).encode()),
))
def test_sweep_files_of_random_bytes_give_only_project_errors(data, tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / "sweep.toml"
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            load_sweep(path)
        except AicbfError:
            pass


@pytest.mark.parametrize("item", ["law.alpha=" + "[" * 5000, "x0=" + "[" * 5000 + "]" * 5000])
def test_deeply_nested_values_are_refused(item):
    with pytest.raises(ConfigError):
        get_scenario("paper", **_parse_sets([item]))


SWARM_KEYS = _keys(get_scenario("swarm-circle-2"))
SWARM_ITEM = st.one_of(st.builds(lambda k, v: f"{k}={v}", st.sampled_from(SWARM_KEYS), JSON_VALUE_TEXT), ITEM)


@FAST
@given(items=st.lists(SWARM_ITEM, min_size=1, max_size=3))
def test_swarm_set_items_give_a_swarm_config_or_a_config_error(items):
    """The swarm settings (``swarm.*`` and the rest) as ``--set`` takes them: a valid swarm config or one
    :class:`ConfigError`, never another exception."""
    from aicbf_torch.scenarios.swarm import SwarmConfig

    try:
        overrides = _parse_sets(items)
        cfg = get_scenario("swarm-circle-2", **overrides)
    except ConfigError:
        return
    assert isinstance(cfg, SwarmConfig) and cfg.n_controlled >= 1


API_ARGUMENT = st.one_of(VALUE, st.none(), st.sampled_from([object(), print, b"bytes", 3 + 4j, range(3)]))


@SLOW
@given(config=API_ARGUMENT, keyword=st.sampled_from(["network", "bank", "scenarios", None]), value=API_ARGUMENT)
def test_the_public_api_refuses_any_argument_of_the_wrong_type_by_name(config, keyword, value):
    """``simulate`` and ``simulate_swarm`` given a non-config, or a config with a wrong ``network``, ``bank`` or
    ``scenarios``: a :class:`ConfigError` naming what is expected, before any work."""
    from aicbf_torch.sim.closed_loop import simulate
    from aicbf_torch.sim.swarm import simulate_swarm

    for run in (simulate, simulate_swarm):
        with pytest.raises(ConfigError, match="must be|is a"):
            run(config)
    if keyword is not None and value is not None:
        with pytest.raises(ConfigError, match=f"{keyword}"):
            simulate(get_scenario("paper", T=0.05), **{keyword: value})
