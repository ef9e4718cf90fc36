"""Reports for people: sweep summaries and box plots, run names, the batch table and the stage lines of `run`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from aicbf_torch.sweeps import parse_sweep
from aicbf_torch.sweeps.report import find_outliers, plot_axis, summary_markdown
from aicbf_torch.sweeps.runner import RUN_NAME_CHARS, run_name, run_names


def _sweep():
    doc = {"sweep": {"scenario": "paper", "seeds": [0, 1, 2]}, "base": {"T": 2.0},
           "axes": {"alpha": [0.5, 2.0], "network": ["linear_in_w", "mlp"]}}
    return parse_sweep(doc, source="people.toml")


def _rows(sweep, far_goal: int = 5):
    rows = []
    for r in sweep.runs:
        goal = 43.0 if r.index == far_goal else 0.05 + 0.01 * r.index
        rows.append({"run_id": r.run_id, "index": r.index, "status": "ok", "params": r.params,
                     "overrides": r.overrides,
                     "metrics": {"est_error_rms_position": 0.02 + 0.001 * r.index, "time_to_converge": 1.0,
                                 "collisions": r.index % 2, "min_true_h": 0.3, "goal_error": goal},
                     "timing": {"wall_time_s": 1.5, "sim_wall_time_s": 1.2}})
    return rows


def test_run_names_read_as_settings_and_stay_unique_and_safe():
    sweep = _sweep()
    names = run_names(sweep.runs)
    assert names[sweep.runs[0].run_id] == "alpha=0.5,network=linear_in_w,seed=0"
    assert len(set(names.values())) == len(sweep.runs)
    odd = run_name({"observer.width": 64, "scenario": "paper/full-output", "gains": [1, 2]}, "sweep/0123456789abcdef")
    assert odd == "observer.width=64,scenario=paper_full-output,gains=_1,2_"
    assert set(odd) <= RUN_NAME_CHARS
    long = run_name({"x": "a" * 300}, "s/0123456789abcdef")
    assert len(long) == 120 and long.endswith("-01234567")


def test_summary_names_the_far_out_run_and_keeps_the_times_apart():
    sweep = _sweep()
    rows = _rows(sweep)
    far = find_outliers(rows, "goal_error")
    assert [v for _, v in far] == [43.0]
    text = summary_markdown(sweep, rows)
    assert "## Outliers" in text
    assert "| `alpha=0.5,network=mlp,seed=2` | goal error [m] | 43 |" in text
    assert "compute time of the simulation [s]" in text and "simulation time [s]" not in text
    assert "Simulated time per run: 2 s" in text
    assert "est. error RMS (position) [m]" in text
    assert "collisions" not in [line.split(" | ")[1] for line in text.split("## Outliers")[1].splitlines()
                                if line.startswith("| `")]  # 0/1 counts are not outliers


def test_no_outlier_section_without_far_values():
    sweep = _sweep()
    assert "## Outliers" not in summary_markdown(sweep, _rows(sweep, far_goal=-1))


def test_box_plots_have_units_and_no_negative_counts(tmp_path, monkeypatch):
    from aicbf_torch.logging import figures

    sweep = _sweep()
    drawn = {}
    real = figures.png_bytes

    def keep(fig, *args, **kwargs):
        drawn["fig"] = fig
        return real(fig, *args, **kwargs)

    monkeypatch.setattr(figures, "png_bytes", keep)
    path = plot_axis(sweep, _rows(sweep), "alpha", tmp_path / "alpha.png")
    assert path.stat().st_size > 1000
    axes = drawn["fig"].axes
    assert len(axes) == 6
    for ax in axes:
        assert "[" in ax.get_ylabel() and ax.get_xlabel() == "alpha (swept setting)"
    collisions = next(ax for ax in axes if ax.get_ylabel().startswith("collisions"))
    assert collisions.get_ylim()[0] >= 0.0  # a box of 0/1 counts, never a bar below zero


def test_batch_table_lists_every_scenario_with_uav_names():
    from aicbf_torch.cli import batch_table

    base = {"goal_error": 0.1, "reached_goal": True, "min_true_distance": 1.0, "min_true_h": 0.5, "qp_failures": 0,
            "cbf_relaxed_steps": 0}
    summaries = [dict(base, batch_index=0, seed=3, collisions=[], collided_with=[]),
                 dict(base, batch_index=1, seed=3, collisions=[0, 2], collided_with=["UAV-1", "UAV-3"],
                      reached_goal=False, goal_error=43.0)]
    lines = batch_table(summaries).splitlines()
    assert len(lines) == 4
    assert lines[0].split()[0] == "scenario"
    assert "UAV-1, UAV-3" in lines[2] and "43.000" in lines[2] and lines[2].split()[0] == "1"
    assert lines[-1] == "2 scenarios: 1 with a collision, 1 reached the goal"


@pytest.mark.filterwarnings("ignore")
def test_run_of_a_batch_prints_every_scenario_and_its_stages(tmp_path, capsys):
    from aicbf_torch.cli import main

    out = tmp_path / "b"
    assert main(["run", "paper", "--T", "0.1", "--batch", "2", "--out", str(out), "--tb-flush-every", "4"]) == 0
    captured = capsys.readouterr()
    table = [line for line in captured.out.splitlines() if line[:1].isdigit()]
    assert [line.split()[0] for line in table] == ["0", "1", "2"]  # two rows, then the count line
    assert "simulating paper [aicbf], 2 scenarios" in captured.err
    assert "simulated in" in captured.err and "figures:" in captured.err and "events:" in captured.err
    doc = json.loads((out / "summary.json").read_text())
    assert doc["agent_index"] == "0-based; UAV-k is index k-1"
    assert set(doc["timing_s"]) == {"build", "simulate", "figures", "events"}
    assert len(doc["batch"]) == 2
    assert sorted(p.name for p in (out / "tb").iterdir()) == ["scenario_0", "scenario_1"]
    assert (out / "fig5_trajectories_batch.png").stat().st_size > 1000
    assert (out / "fig_distances_batch.png").stat().st_size > 1000


def test_a_bad_flush_interval_is_refused_before_any_run(tmp_path, capsys):
    from aicbf_torch.cli import main

    assert main(["run", "paper", "--T", "0.1", "--out", str(tmp_path / "x"), "--tb-flush-every", "0"]) == 2
    assert "--tb-flush-every must be a positive" in capsys.readouterr().err
    assert not Path(tmp_path / "x").exists()


@pytest.mark.filterwarnings("ignore")
def test_claims_progress_names_the_run_under_way(capsys):
    from aicbf_torch.claims import run_all

    results = run_all(names=("static", "fig11_cbf"), T=0.05, progress=True)
    assert set(results) == {"static", "fig11_cbf"}
    err = capsys.readouterr().err
    assert "claims" in err and "2/2" in err
    assert "paper-static/full-output" in err and "fig11/full-output mode=cbf" in err


@pytest.mark.filterwarnings("ignore")
def test_progress_bars_are_named_by_mode(capsys):
    from aicbf_torch import get_scenario, simulate

    simulate(get_scenario("fig11/full-output", mode="cbf", T=0.05), progress=True)
    assert "fig11/full-output [cbf]" in capsys.readouterr().err


@pytest.mark.filterwarnings("ignore")
def test_the_loop_hands_its_samples_over_every_k_steps():
    from aicbf_torch import get_scenario
    from aicbf_torch.sim.closed_loop import build_simulation, run_simulation

    sim = build_simulation(get_scenario("paper", T=0.1))
    seen = []
    run_simulation(sim, on_samples=lambda times, samples: seen.append((len(times), len(samples["distance"]))),
                   samples_every=4)
    assert seen == [(1, 1), (5, 5), (9, 9), (11, 11)]  # steps 0, 4, 8 and the last (10)
