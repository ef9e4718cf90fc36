"""The closed loop's pure step: the plant step, eager against compiled, and the law's step in the loop."""

import dataclasses

import pytest
import torch

from aicbf_torch import compiling
from aicbf_torch.compiling import compile_seconds
from aicbf_torch.scenarios import get_scenario
from aicbf_torch.sim import closed_loop as cl
from aicbf_torch.sim.closed_loop import simulate
from aicbf_torch.sim.step import Plant

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")


def _max_diff(a, b):
    return max(float((a.record.tensors()[k] - b.record.tensors()[k]).abs().nan_to_num().max())
               for k in ("x", "z", "zhat", "u", "h_est"))


def _assert_compiled(*names):
    failed = compiling.compile_failures()
    assert not failed, f"fell back to eager: {failed}"
    built = {c.name for c in compiling._COMPILED.values() if c.compile_s is not None}
    assert set(names or ("ControlHalf", "PlantWithInside")) <= built, built


def test_plant_step_is_the_joint_field_integrated():
    """One held-input step of the Plant equals RK4 on (local, external, observers) evaluated by hand."""
    cfg = get_scenario("paper", T=0.1).replace(seed=2)
    cfg = cfg.replace(external=dataclasses.replace(cfg.external, maneuver_amp=0.4, swirl=0.3, maneuver_freq=2.0))
    sim = cl.build_simulation(cfg)
    gen = torch.Generator().manual_seed(0)
    sim.bank.approximator.W.data.normal_(generator=gen)
    plant = Plant(sim.local, sim.external, sim.bank, "rk4", cfg.dt)
    x, z = sim.x0.clone(), sim.z0.clone()
    zhat = z + 0.1 * torch.randn(z.shape, generator=gen, dtype=z.dtype)
    u = torch.randn(1, 2, generator=gen, dtype=x.dtype)
    t = torch.tensor(0.37, dtype=x.dtype)

    def field(tt, s):
        xs, zs, zh = s
        return sim.local(xs, u), sim.external(zs, tt), sim.bank.rates(zh, zs @ sim.bank.C.T)

    with torch.no_grad():
        k1 = field(t, (x, z, zhat))
        got = plant(x, z, zhat, u, t, k1[1], k1[2])
        h = cfg.dt / 2
        s0 = (x, z, zhat)
        k2 = field(t + h, tuple(a + h * b for a, b in zip(s0, k1, strict=True)))
        k3 = field(t + h, tuple(a + h * b for a, b in zip(s0, k2, strict=True)))
        k4 = field(t + cfg.dt, tuple(a + cfg.dt * b for a, b in zip(s0, k3, strict=True)))
        stages = zip(s0, k1, k2, k3, k4, strict=True)
        expected = tuple(a + cfg.dt / 6 * (p + 2 * q + 2 * r + w) for a, p, q, r, w in stages)
    for g, e in zip(got, expected, strict=True):
        torch.testing.assert_close(g, e, atol=1e-12, rtol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["aicbf", "oracle", "cbf"])
def test_compiled_run_equals_eager_and_compiles_once(mode):
    cfg = get_scenario("paper/full-output", T=0.6).replace(mode=mode)
    eager = simulate(cfg)
    first = simulate(cfg.replace(compile=True))
    built = dict(compile_seconds())
    assert _max_diff(first, eager) < 1e-9
    _assert_compiled()
    torch._dynamo.utils.counters.clear()
    second = simulate(cfg.replace(compile=True, x0=[9.1, 3.0, 0.0, 0.0]))  # other values, same structure
    assert compile_seconds() == built, "a second run of the same structure compiled again"
    assert not torch._dynamo.utils.counters["stats"].get("unique_graphs"), "the second run traced a new graph"
    assert _max_diff(second, simulate(cfg.replace(x0=[9.1, 3.0, 0.0, 0.0]))) < 1e-9


@pytest.mark.slow
def test_compiled_run_with_a_user_network_and_barrier_equals_eager():
    from aicbf_torch.barriers import FunctionBarrier

    cfg = get_scenario("paper/full-output", T=0.3)
    cfg = cfg.replace(observer=dataclasses.replace(cfg.observer, network="mlp", width=16, depth=2))

    def h(x, zhat, margin):
        d = x[:2] - zhat[:2]
        return d @ d - (0.9 + margin) ** 2

    barrier = FunctionBarrier(h, relative_degree=2)
    eager = simulate(cfg, barrier=barrier)
    compiled_run = simulate(cfg.replace(compile=True), barrier=barrier)
    _assert_compiled()
    assert _max_diff(compiled_run, eager) < 1e-9


def test_law_step_hooks_still_run_in_the_simulator():
    cfg = get_scenario("paper", T=0.05)
    sim = cl.build_simulation(cfg)
    calls = []
    sim.law.register_step_pre_hook(lambda opt, args, kwargs: calls.append("pre"))
    sim.law.register_step_post_hook(lambda opt, args, kwargs: calls.append("post"))
    sim.run()
    assert calls == ["pre", "post"] * (cfg.steps + 1)


def test_direct_law_step_equals_hooked_step():
    cfg = get_scenario("paper", T=0.3)
    plain = simulate(cfg)
    sim = cl.build_simulation(cfg)
    sim.law.register_step_pre_hook(lambda opt, args, kwargs: None)
    hooked = sim.run()
    for name, value in plain.record.tensors().items():
        torch.testing.assert_close(value, hooked.record.tensors()[name], atol=0, rtol=0, equal_nan=True, msg=name)


def test_user_law_with_super_and_state_runs_as_its_own_class():
    """A law subclass calling super() and keeping state on self: every step reaches the law itself."""
    from aicbf_torch.laws import PaperLaw

    class CountingLaw(PaperLaw):
        def evaluate(self, y, y_dot):
            self.calls = getattr(self, "calls", 0) + 1
            return super().evaluate(y, y_dot)

    cfg = get_scenario("paper/full-output", T=0.05)
    for compile_step in (False, True):
        sim = cl.build_simulation(cfg.replace(compile=compile_step))
        sim.law.__class__ = CountingLaw
        sim.run()
        assert sim.law.calls >= cfg.steps + 1, (compile_step, sim.law.calls)


def test_an_old_extra_update_without_params_still_runs():
    from aicbf_torch.laws import PaperLaw

    class Leaky(PaperLaw):
        def extra_update(self, y, mask):
            for p in self.param_groups[0]["params"]:
                p.mul_(0.999)

    cfg = get_scenario("paper", T=0.05)
    sim = cl.build_simulation(cfg)
    with pytest.warns(DeprecationWarning, match="extra_update"):
        law = Leaky(sim.bank, alpha=1.0, dt=cfg.dt)
    sim.law = law
    sim.run()


def test_non_finite_drift_stops_the_run_naming_it():
    from aicbf_torch.exceptions import MeasurementError

    cfg = get_scenario("paper", T=0.05)
    for mode in ("aicbf", "none"):
        sim = cl.build_simulation(cfg.replace(mode=mode))
        sim.controller.dynamics.f = lambda x: torch.full_like(x, float("nan"))
        with pytest.raises(MeasurementError, match=r"f\(x\)"):
            sim.run()


def test_compiled_forwards_of_closures_with_other_values_stay_right():
    """Modules differing only in a closure's value (a barrier factory's r_min, say): each gives its own
    result, past dynamo's recompile limit of one function (8)."""
    from torch import nn

    class Scale(nn.Module):
        def __init__(self, factor):
            super().__init__()
            self.register_buffer("w", torch.ones(3))
            self.fn = (lambda f: (lambda x: x * f))(factor)

        def forward(self, x):
            return self.fn(x) * self.w

    x = torch.ones(3)
    for i in range(12):
        assert torch.equal(compiling.compiled(Scale(float(i)))(x), x * i)
    assert not compiling.compile_failures()
