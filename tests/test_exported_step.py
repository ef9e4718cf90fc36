"""The step's halves exported as pure functions (torch.export + AOTInductor), against the eager step."""

import warnings

import pytest
import torch

from aicbf_torch import exporting
from aicbf_torch.exceptions import ConfigError
from aicbf_torch.scenarios import get_scenario
from aicbf_torch.sim import closed_loop as cl
from aicbf_torch.sim.closed_loop import simulate

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::FutureWarning")

FIELDS = ("x", "z", "zhat", "u", "delta", "h_est", "distance")


def _max_diff(a, b):
    ta, tb = a.record.tensors(), b.record.tensors()
    return {k: float((ta[k] - tb[k]).abs().nan_to_num().max()) for k in FIELDS}


def _new_records(before):
    return exporting.export_records(before)


@pytest.fixture(scope="module")
def package_cache(tmp_path_factory):
    """One package folder for the module's runs (the builds are made once)."""
    folder = tmp_path_factory.mktemp("aoti")
    mp = pytest.MonkeyPatch()
    mp.setenv(exporting.CACHE_ENV, str(folder))
    yield folder / "aoti"
    mp.undo()


def test_an_unknown_compile_backend_is_refused_with_the_valid_ones():
    with pytest.raises(ConfigError, match="compile_backend 'xla' is unknown; valid: inductor, aoti"):
        get_scenario("paper", compile_backend="xla")


def test_the_cache_key_follows_the_graph_not_the_scenario_data():
    """Other starts and goals (inputs and buffers) keep the program's key; another learning rate (a constant
    baked into the graph) changes it."""
    def key(cfg):
        sim = cl.build_simulation(cfg)
        half = cl.prepare(sim).control
        step = exporting.ExportedForward(half)
        params, buffers = step._tensors(half)
        x, z = sim.x0, sim.z0
        t = torch.zeros((), dtype=x.dtype)
        y = z @ sim.bank.C.T
        with torch.no_grad():
            program = torch.export.export(exporting._Pure(half, step.param_names, step.buffer_names),
                                          (params, buffers, x, z, sim.external(z, t), y, torch.zeros_like(y), t,
                                           (None, None)), strict=False)
        return exporting.program_key(program)

    base = get_scenario("paper/full-output", T=0.05)
    assert key(base) == key(base.replace(x0=[8.0, 2.5, 0.1, 0.0], x_goal=[12.0, 9.5, 0.0, 0.0]))
    assert key(base) != key(base.with_overrides({"law.alpha": 3.0}))


def test_a_failed_build_is_warned_and_the_run_is_the_eager_one(monkeypatch, tmp_path):
    monkeypatch.setenv(exporting.CACHE_ENV, str(tmp_path))

    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler found")

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", broken)
    cfg = get_scenario("paper/full-output", T=0.05)
    eager = simulate(cfg)
    before = exporting.export_mark()
    with pytest.warns(RuntimeWarning, match="with AOTInductor failed .*no C\\+\\+ compiler found.*eagerly"):
        got = simulate(cfg.replace(compile=True, compile_backend="aoti"))
    assert all(r.failed for r in _new_records(before))
    assert max(_max_diff(eager, got).values()) == 0.0


@pytest.mark.slow
def test_the_exported_step_is_the_eager_step_and_its_packages_are_reused(package_cache):
    """Both halves exported: the trajectory, inputs and learned weights agree with eager to 1e-9 over 0.5 s; a
    second run builds nothing (both packages read from disk); an unreadable package is rebuilt, warned."""
    cfg = get_scenario("paper/full-output", T=0.5)
    eager = simulate(cfg)
    before = exporting.export_mark()
    first = simulate(cfg.replace(compile=True, compile_backend="aoti"))
    records = _new_records(before)
    assert {r.name for r in records} == {"ControlHalf", "PlantWithInside"}
    assert not any(r.failed for r in records), [r.failed for r in records]
    diffs = _max_diff(eager, first)
    assert max(diffs.values()) < 1e-9, diffs
    w_eager, w_first = eager.record.weights, first.record.weights
    assert float((w_eager - w_first).abs().max()) < 1e-9
    assert float(w_eager[-1].abs().max()) > 0  # the law did learn: the copied-back weights are what is compared
    for a, b in zip(eager.summaries, first.summaries, strict=True):
        assert a["min_true_distance"] == pytest.approx(b["min_true_distance"], abs=1e-9)
        assert (a["qp_failures"], a["cbf_relaxed_steps"]) == (b["qp_failures"], b["cbf_relaxed_steps"])

    before = exporting.export_mark()
    second = simulate(cfg.replace(compile=True, compile_backend="aoti"))
    records = _new_records(before)
    assert [r.built for r in records] == [0, 0] and [r.loaded for r in records] == [1, 1]
    assert max(_max_diff(first, second).values()) == 0.0

    package = sorted(package_cache.glob("PlantWithInside-*.pt2"))
    assert len(package) == 1
    package[0].write_bytes(b"not a package")
    before = exporting.export_mark()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        third = simulate(cfg.replace(compile=True, compile_backend="aoti"))
    assert any("could not be read" in str(w.message) and "building it again" in str(w.message) for w in caught)
    rebuilt = {r.name: r.built for r in _new_records(before)}
    assert rebuilt == {"ControlHalf": 0, "PlantWithInside": 1}
    assert max(_max_diff(first, third).values()) == 0.0
