"""Bad input that reaches the controller: a barrier the input cannot act on, inputs without a box."""

from __future__ import annotations

import pytest
import torch

from aicbf_torch.barriers import FunctionBarrier
from aicbf_torch.exceptions import ConfigError
from aicbf_torch.scenarios import get_scenario
from aicbf_torch.sim.closed_loop import simulate

pytestmark = pytest.mark.filterwarnings("ignore:C of shape")


@pytest.mark.parametrize("h", [
    lambda x, zhat, margin: torch.ones((), dtype=x.dtype) + 0.0 * x.sum(),  # constant
    lambda x, zhat, margin: zhat[:2] @ zhat[:2] - 1.0 + 0.0 * x.sum(),  # of the external agent only
])
def test_a_relative_degree_2_barrier_the_input_cannot_reach_is_refused(h):
    with pytest.raises(ConfigError, match="L_g L_f h = 0"):
        simulate(get_scenario("paper", T=0.05), barrier=FunctionBarrier(h, relative_degree=2))


def test_a_position_barrier_of_relative_degree_2_is_accepted():
    def h(x, zhat, margin):
        d = x[:2] - zhat[:2]
        return d @ d - (0.9 + margin) ** 2

    assert simulate(get_scenario("paper", T=0.05), barrier=FunctionBarrier(h, relative_degree=2)).summary


def test_inputs_beyond_the_plausible_range_are_warned_once_and_counted():
    cfg = get_scenario("paper", T=1.0).with_overrides({"controller.gamma": 1e-9})
    with pytest.warns(RuntimeWarning, match="u_plausible") as caught:
        result = simulate(cfg)
    assert len([w for w in caught if "u_plausible" in str(w.message)]) == 1
    wild = int((result.record.u.abs().amax(-1) > cfg.controller.u_plausible).sum())
    assert result.summary["implausible_input_steps"] > 0
    assert wild <= result.summary["implausible_input_steps"]  # the record holds every step here


def test_a_box_keeps_the_inputs_plausible():
    cfg = get_scenario("paper", T=1.0).with_overrides({"controller.gamma": 1e-9, "controller.u_min": -8.0,
                                                       "controller.u_max": 8.0})
    result = simulate(cfg)
    assert result.summary["implausible_input_steps"] == 0
    # the box rows hold to the QP's feasibility tolerance, 1e-6 (1 + |rhs|)
    assert float(result.record.u.abs().max()) <= 8.0 + 1e-6 * (1 + 8.0)
