"""The closed-loop simulator, the CLI's outputs and batching."""

import json

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from aicbf_torch.cli import main
from aicbf_torch.exceptions import AicbfError, ConfigError
from aicbf_torch.logging.figures import FIGURE_NAMES
from aicbf_torch.scenarios import SCENARIOS, get_scenario
from aicbf_torch.sim.closed_loop import simulate

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")


def test_cli_run_writes_summary_figures_and_tensorboard(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "paper/full-output", "--T", "1.0", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("scenario", "mode", "seed", "T", "dt", "steps", "goal_error", "reached_goal", "safety_radius",
                "min_true_distance", "collisions", "min_true_h", "min_est_h", "est_error_rms", "margin_validity",
                "qp_failures", "cbf_relaxed_steps", "wall_time_s"):
        assert key in summary, key
    assert summary["steps"] == 100 and summary["scenario"] == "paper/full-output"
    for name in FIGURE_NAMES:
        assert (out / f"{name}.png").stat().st_size > 1000
    events = list((out / "tb").glob("events.out.tfevents.*"))
    assert events
    acc = EventAccumulator(str(out / "tb"), size_guidance={"scalars": 0, "images": 0, "histograms": 0})
    acc.Reload()
    tags = acc.Tags()
    for tag in ("delta", "distance/UAV-1", "estimation_error/UAV-4", "barrier_true/UAV-2", "weight_norm/UAV-1"):
        assert tag in tags["scalars"], tag
    assert "weights/UAV-1" in tags["histograms"]
    assert "figures/fig9_barriers" in tags["images"]
    distances = [min(e.value for e in acc.Scalars(f"distance/UAV-{i + 1}")) for i in range(4)]
    # the scalars are the distances at the control steps (h_true = distance - r_min there); the summary's least
    # distance is judged inside the steps too, so it is at most theirs
    assert min(distances) == pytest.approx(summary["min_true_h"] + 0.5, rel=1e-6)
    assert summary["min_true_distance"] <= min(distances) + 1e-7
    assert summary["min_true_distance"] == pytest.approx(min(distances), abs=1e-3)
    assert len(acc.Scalars("delta")) == 101
    assert max(e.value for e in acc.Scalars("delta")) == pytest.approx(summary["max_delta"], rel=1e-5, abs=1e-6)


def test_same_seed_gives_identical_summary(tmp_path):
    docs = []
    for k in range(2):
        out = tmp_path / f"r{k}"
        main(["run", "fig11", "--T", "0.5", "--seed", "3", "--out", str(out), "--quiet", "--no-figures",
              "--no-tensorboard"])
        doc = json.loads((out / "summary.json").read_text())
        doc.pop("wall_time_s")
        assert set(doc.pop("timing_s")) == {"build", "simulate"}  # compute times, like wall_time_s
        docs.append(doc)
    assert docs[0] == docs[1]
    assert docs[0]["seed"] == 3


def test_batched_run_equals_separate_runs():
    cfg = get_scenario("paper/full-output", T=0.6).replace(batch=8, batch_jitter=0.4, seed=5)
    batched = simulate(cfg)
    z0 = batched.record.z[0]  # (B, N, n)
    assert not torch.allclose(z0[0], z0[1])
    for b in range(8):
        single_cfg = cfg.replace(batch=1, batch_jitter=0.0)
        single_cfg.external.z0 = z0[b].tolist()
        single = simulate(single_cfg)
        for name in ("x", "z", "zhat", "u", "delta", "h_est", "weight_norm"):
            a = getattr(batched.record, name)[:, b]
            s = getattr(single.record, name)[:, 0]
            assert torch.allclose(a, s, atol=1e-8, rtol=0), name
        keys = ("goal_error", "min_true_distance", "min_true_h", "qp_failures", "cbf_relaxed_steps")
        assert {k: batched.summaries[b][k] for k in keys} == pytest.approx({k: single.summary[k] for k in keys},
                                                                          abs=1e-8)


def test_every_scenario_builds_and_runs_a_step():
    for name in SCENARIOS.names() + ["random-3", "random-2/full-output"]:
        result = simulate(get_scenario(name, T=0.02))
        assert result.record.x.shape[0] == 3
        assert len(result.summary["est_error_rms"]["full_state"]) == get_scenario(name).n_agents


def test_bad_settings_are_refused_with_the_key_named():
    with pytest.raises(ConfigError, match="law.alfa"):
        get_scenario("paper", **{"law.alfa": 1.0})
    with pytest.raises(ConfigError, match="mode"):
        get_scenario("paper", mode="safe")
    with pytest.raises(AicbfError, match="valid scenarios"):
        get_scenario("papr")
    assert main(["run", "paper", "--set", "controller.solver=nosuch", "--quiet"]) == 2


def test_barrier_the_input_cannot_act_on_is_refused():
    def circle(x, zhat, margin):
        d = x[:2] - zhat[:2]
        return torch.sqrt(d @ d + 1e-12) - margin - 0.5

    with pytest.raises(ConfigError, match="relative_degree=2"):
        simulate(get_scenario("fig11/full-output", T=0.05), barrier=circle)
    from aicbf_torch import FunctionBarrier

    result = simulate(get_scenario("fig11/full-output", T=0.05), barrier=FunctionBarrier(circle, relative_degree=2))
    assert result.summary["cbf_relaxed_steps"] == 0


def test_barrier_declared_of_the_wrong_high_degree_is_refused():
    from aicbf_torch import FunctionBarrier
    from aicbf_torch.barriers.norms import safe_norm

    def full_state(x, zhat, margin):
        return safe_norm(x - zhat) - margin - 0.5

    with pytest.raises(ConfigError, match="relative_degree=1"):
        simulate(get_scenario("fig11/full-output", T=0.05), barrier=FunctionBarrier(full_state, relative_degree=2))
