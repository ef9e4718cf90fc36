"""Bad input that reaches the controller: a barrier the input cannot act on, inputs without a box."""

from __future__ import annotations

import pytest
import torch

from aicbf_torch.barriers import FunctionBarrier
from aicbf_torch.exceptions import ConfigError, MeasurementError, ShapeError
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


@pytest.mark.parametrize("h, named", [
    (lambda x, zhat, margin: (x[:2] - zhat[:2]) ** 2 - 1.0, r"returned shape \(2,\).*reduce it"),
    (lambda x, zhat, margin: torch.outer(x[:2] - zhat[:2], x[:2] - zhat[:2]), r"returned shape \(2, 2\)"),
    (lambda x, zhat, margin: ((x[:2] - zhat[:2]) ** 2).sum(0, keepdim=True) - 1.0, r"shape \(1,\).*index it"),
    (lambda x, zhat, margin: 1.0, "returned a float, not a tensor"),
])
def test_a_barrier_of_the_wrong_shape_or_type_is_refused_by_name(h, named):
    with pytest.raises(ShapeError, match=named) as caught:
        simulate(get_scenario("paper", T=0.05), barrier=FunctionBarrier(h, relative_degree=2, name="mine"))
    assert "FunctionBarrier(mine" in str(caught.value)


def test_a_barrier_that_is_nan_everywhere_is_refused_as_such():
    def h(x, zhat, margin):
        return ((x[:2] - zhat[:2]) ** 2).sum() * float("nan")

    with pytest.raises(MeasurementError, match="NaN or infinite at every one of 16 random states"):
        simulate(get_scenario("paper", T=0.05), barrier=FunctionBarrier(h, relative_degree=2))


@pytest.mark.parametrize("args, kwargs, named", [
    (("paper",), {}, r"got a str 'paper': build it with get_scenario\('paper'\)"),
    (({"T": 1.0},), {}, "got a dict"),
    ((None,), {}, "got a NoneType"),
    ((get_scenario("paper", T=0.05),), {"bank": "paper"}, r"bank must be an ObserverBank.*load_observer"),
    ((get_scenario("paper", T=0.05),), {"network": "mlp"}, "network must be a torch.nn.Module"),
    ((get_scenario("random", T=0.05),), {"scenarios": get_scenario("random")}, "scenarios must be a list"),
    ((get_scenario("random", T=0.05),), {"scenarios": ["random"]}, r"scenarios\[0\] is a str"),
])
def test_the_public_api_names_the_type_it_expects(args, kwargs, named):
    with pytest.raises(ConfigError, match=named):
        simulate(*args, **kwargs)


def test_the_swarm_api_names_the_type_it_expects():
    from aicbf_torch.sim.swarm import simulate_swarm

    with pytest.raises(ConfigError, match="got a str 'swarm-circle-4'"):
        simulate_swarm("swarm-circle-4")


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


class _TurnsNaN(torch.nn.Module):
    """A user network whose output turns NaN after ``after`` calls."""

    def __init__(self, after: int = 30) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(4, 4)
        self.after, self.calls = after, 0

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        out = self.layer(z)
        return out * float("nan") if self.calls > self.after else out


@pytest.mark.parametrize("mode", ["aicbf", "cbf"])
def test_an_observer_network_that_turns_nan_is_named_not_the_barrier(mode):
    with pytest.raises(MeasurementError, match=r"at t = .* the observer's (estimates|weights) .* hold NaN or Inf .*"
                                               r"network .*_TurnsNaN") as caught:
        simulate(get_scenario("paper", T=0.5, mode=mode), network=_TurnsNaN())
    assert "barrier" not in str(caught.value).split("network")[0]


@pytest.mark.parametrize("scenario", ["paper", "paper/full-output"])
@pytest.mark.parametrize("mode", ["none", "oracle"])
def test_a_nan_observer_in_a_mode_whose_rows_do_not_read_it_is_warned_and_the_run_ends(mode, scenario):
    with pytest.warns(RuntimeWarning, match=rf"network .*_TurnsNaN.*the rows of mode '{mode}' do not read"):
        result = simulate(get_scenario(scenario, T=0.3, mode=mode), network=_TurnsNaN())
    assert result.record.t.shape[0] == 31
    assert result.summary["unstable_observers"]  # a NaN linearisation counts as unstable


def test_with_the_fallback_a_nan_observer_is_warned_once_and_the_run_ends():
    cfg = get_scenario("paper", T=0.3, mode="none", **{"controller.on_nonfinite": "fallback"})
    with pytest.warns(RuntimeWarning, match="the run goes on") as record:
        result = simulate(cfg, network=_TurnsNaN())
    assert sum("the run goes on" in str(w.message) for w in record) == 1
    assert result.record.t.shape[0] > 1
