"""The fused joint field of the simulator and the law's direct step (the fast paths of the B = 1 loop)."""

import dataclasses

import pytest
import torch

from aicbf_torch.scenarios import get_scenario
from aicbf_torch.sim import closed_loop as cl
from aicbf_torch.sim.closed_loop import simulate

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")


@pytest.mark.parametrize("batch", [1, 3])
def test_fused_field_equals_joint_field(batch):
    cfg = get_scenario("paper", T=0.1).replace(batch=batch, batch_jitter=0.3, seed=2)
    cfg = cfg.replace(external=dataclasses.replace(cfg.external, maneuver_amp=0.4, swirl=0.3, maneuver_freq=2.0))
    sim = cl.build_simulation(cfg)
    gen = torch.Generator().manual_seed(0)
    sim.bank.approximator.W.data.normal_(generator=gen)
    x, z = sim.x0.clone(), sim.z0.clone()
    flat = cl._FlatState(x, z)
    assert cl._FusedField.applies(sim.local, sim.external, sim.bank, flat)
    fused = cl._FusedField(sim.local, sim.external, sim.bank, flat)
    u = torch.randn(batch, 2, generator=gen, dtype=x.dtype)
    zhat = z + 0.1 * torch.randn(z.shape, generator=gen, dtype=z.dtype)
    state = flat.pack(x, z, zhat)
    fused.hold(u)
    with torch.no_grad():
        expected = flat.pack(*cl._joint_field(sim.local, sim.external, sim.bank, u, 0.37, flat.unpack(state)))
        (got,) = fused(0.37, (state,))
        (got_strided,) = fused(0.37, (state[:, :].clone().T.contiguous().T,))  # a non-contiguous state
    torch.testing.assert_close(got, expected, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(got_strided, expected, atol=1e-12, rtol=1e-12)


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
