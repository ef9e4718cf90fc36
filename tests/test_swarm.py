"""Decentralized swarms: the single-agent special case, no reading of another agent's state, the metrics."""

from __future__ import annotations

import dataclasses
import warnings

import pytest
import torch

from aicbf_torch.exceptions import ConfigError
from aicbf_torch.scenarios import family_of, get_scenario
from aicbf_torch.scenarios.swarm import SwarmConfig, SwarmSettings
from aicbf_torch.sim.closed_loop import simulate
from aicbf_torch.sim.swarm import SwarmLoop, build_swarm, gather_neighbours, neighbour_index, simulate_swarm


def _as_swarm(base) -> SwarmConfig:
    values = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    return SwarmConfig(**values, swarm=SwarmSettings(starts=[base.x0], goals=[base.x_goal]))


@pytest.mark.parametrize("mode", ["aicbf", "raicbf", "oracle"])
def test_one_controlled_agent_is_the_single_agent_simulator(mode: str) -> None:
    base = get_scenario("paper", mode=mode, T=0.6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = simulate(base)
        res = simulate_swarm(_as_swarm(base))
    assert res.record.x.shape[2] == 1
    torch.testing.assert_close(res.record.x[:, :, 0], ref.record.x, rtol=0, atol=0)
    torch.testing.assert_close(res.record.u[:, :, 0], ref.record.u, rtol=0, atol=0)
    assert res.summary["min_true_distance"] == pytest.approx(ref.summary["min_true_distance"], abs=1e-12)


def test_neighbour_gather_lists_the_others_in_order() -> None:
    x = torch.arange(2 * 3 * 1, dtype=torch.float64).reshape(6, 1)  # B = 2, M = 3, n = 1
    e = torch.full((2, 1, 1), -1.0, dtype=torch.float64)
    z = gather_neighbours(x, e, neighbour_index(3))
    assert z.shape == (6, 3, 1)
    assert z[0, :, 0].tolist() == [1.0, 2.0, -1.0]  # agent 0 of scenario 0 sees 1, 2 and the external agent
    assert z[4, :, 0].tolist() == [3.0, 5.0, -1.0]  # agent 1 of scenario 1 sees 0 and 2 of its own scenario


def _loops(mode: str, steps: int):
    cfg = get_scenario("swarm-circle-4", mode=mode, T=1.0, seed=3)
    return [SwarmLoop(build_swarm(cfg)) for _ in range(2)], steps


@pytest.mark.parametrize("mode", ["aicbf", "raicbf"])
def test_no_agent_reads_another_agents_unmeasured_state(mode: str) -> None:
    (a, b), steps = _loops(mode, 12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(steps):
            a.control(), a.advance()
            b.control(), b.advance()
        j = 2
        b.x[j, 2:4] += torch.tensor([0.8, -0.6], dtype=b.x.dtype)  # agent j's velocity, unmeasured by C = [I 0]
        ua, ub = a.control().result.u, b.control().result.u
    others = [i for i in range(4) if i != j]
    torch.testing.assert_close(ub[others], ua[others], rtol=0, atol=0)
    assert not torch.equal(ub[j], ua[j])  # agent j's own control reads its own velocity


def test_the_oracle_does_read_the_others_true_state() -> None:
    (a, b), steps = _loops("oracle", 12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(steps):
            a.control(), a.advance()
            b.control(), b.advance()
        b.x[2, 2:4] += torch.tensor([0.8, -0.6], dtype=b.x.dtype)
        ua, ub = a.control().result.u, b.control().result.u
    assert not torch.allclose(ub[[0, 1, 3]], ua[[0, 1, 3]])  # the check above could fail


def test_swarm_metrics_match_the_true_pair_distances() -> None:
    cfg = get_scenario("swarm-crossing-4", mode="none", T=4.0, seed=1, record_every=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = simulate_swarm(cfg)
    p = res.record.x[:, 0, :, :2]  # (K, M, 2)
    d = torch.cdist(p, p)
    iu = torch.triu_indices(4, 4, 1)
    pair = d[:, iu[0], iu[1]]  # (K, pairs)
    s = res.summary
    assert s["min_pair_distance"] == pytest.approx(float(pair.min()), abs=1e-12)
    hit = {(int(iu[0, c]), int(iu[1, c])) for c in range(pair.shape[1]) if bool((pair[:, c] < cfg.safety_radius).any())}
    assert {tuple(c) for c in s["collisions"]} == hit
    assert s["pair_collisions"] == len(hit) > 0  # the crossing flows collide without a barrier
    assert s["collision_names"][0].startswith("UAV-")
    goal_dist = torch.linalg.vector_norm(p[-1] - res.record.x_goal[0], dim=-1)
    assert s["reached_goal"] == bool((goal_dist <= cfg.goal_tolerance).all())


def test_swarm_families_are_seeded_and_named() -> None:
    assert family_of("swarm-circle-16/full-output") == ("swarm-circle", 16, True)
    a, b = get_scenario("swarm-random-5", seed=1), get_scenario("swarm-random-5", seed=2)
    assert isinstance(a, SwarmConfig) and a.n_controlled == 5
    assert a.swarm.starts != b.swarm.starts
    assert get_scenario("swarm-random-5", seed=1).swarm.starts == a.swarm.starts
    with pytest.raises(ConfigError, match="swarm.sharing"):
        get_scenario("swarm-circle-3", **{"swarm.sharing": "third"})


def test_half_sharing_halves_the_rows_against_controlled_neighbours() -> None:
    cfg = get_scenario("swarm-circle-3", mode="aicbf", T=0.2, **{"swarm.sharing": "half"})
    swarm = build_swarm(cfg)
    share = swarm.sim.controller.share
    assert share.shape == (3, 2) and bool((share == 0.5).all())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = simulate_swarm(cfg)
    assert res.summary["sharing"] == "half"


def test_batched_distinct_swarms_match_single_runs() -> None:
    configs = [get_scenario("swarm-circle-3", seed=s, mode="raicbf", T=0.5) for s in (0, 1)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        batched = simulate_swarm(configs[0], scenarios=configs)
        single = simulate_swarm(configs[1])
    torch.testing.assert_close(batched.record.x[:, 1], single.record.x[:, 0], rtol=0, atol=1e-9)
    assert batched.summaries[1]["seed"] == 1


def test_swarm_montecarlo_rows_and_tables(tmp_path) -> None:
    from aicbf_torch.montecarlo import run_montecarlo, write_reports

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = run_montecarlo("swarm-crossing-4", [0, 1], ["none", "raicbf"], tmp_path, T=2.0, record_every=5)
        direct = simulate_swarm(get_scenario("swarm-crossing-4", seed=1, mode="none", T=2.0, record_every=5,
                                             **{"controller.on_nonfinite": "fallback"}))
    assert len(rows) == 4
    row = next(r for r in rows if r["mode"] == "none" and r["seed"] == 1)
    assert row["metrics"]["collisions"] == direct.summary["collisions"]
    assert row["metrics"]["min_pair_distance"] == pytest.approx(direct.summary["min_pair_distance"], abs=1e-9)
    doc = write_reports(rows, ["none", "raicbf"], tmp_path, "swarm-crossing-4", "aicbf montecarlo swarm-crossing-4")
    assert doc["kind"] == "swarm" and doc["modes"]["none"]["scenarios"] == 2
    assert doc["modes"]["none"]["colliding_pairs"] == sum(r["metrics"]["pair_collisions"] for r in rows
                                                          if r["mode"] == "none")
    text = (tmp_path / "montecarlo.md").read_text()
    assert "colliding pairs" in text and "| raicbf | 2 |" in text
    assert (tmp_path / "montecarlo.png").stat().st_size > 0


def test_aicbf_run_of_a_swarm_writes_summary_figure_and_animation(tmp_path) -> None:
    import json

    from aicbf_torch.cli import main

    out = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(["run", "swarm-circle-3", "--mode", "aicbf", "--T", "0.6", "--out", str(out), "--animate",
                     "--quiet"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_agents"] == 3 and summary["config"]["swarm"]["sharing"] == "none"
    assert isinstance(summary["min_pair_distance"], float)
    from PIL import Image

    with Image.open(out / "swarm.gif") as gif:
        assert gif.n_frames > 5
    assert (out / "swarm_snapshots.png").stat().st_size > 0
    assert any((out / "tb").iterdir())
    assert main(["run", "paper", "--T", "0.1", "--out", str(tmp_path / "p"), "--animate"]) == 2  # swarms only


def test_single_agent_entry_points_refuse_a_swarm() -> None:
    with pytest.raises(ConfigError, match="simulate_swarm"):
        simulate(get_scenario("swarm-circle-3", T=0.1))


def test_head_on_deadlock_is_detected_and_the_seeded_kick_breaks_it() -> None:
    head_on = {"swarm.starts": [[-2.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]],
               "swarm.goals": [[2.0, 0.0, 0.0, 0.0], [-2.0, 0.0, 0.0, 0.0]], "swarm.rest_speed": 0.1}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stuck = simulate_swarm(get_scenario("swarm-circle-2", mode="oracle", T=8.0, dt=0.02, **head_on)).summary
        kicked = simulate_swarm(get_scenario("swarm-circle-2", mode="oracle", T=8.0, dt=0.02, **head_on,
                                             **{"swarm.unstick": 1.0})).summary
    assert stuck["deadlock"] and stuck["deadlocked_agents"] == [0, 1] and stuck["agents_at_goal"] == 0
    assert stuck["pair_collisions"] == 0
    assert not kicked["deadlock"] and kicked["pair_collisions"] == 0
    assert max(kicked["agent_goal_error"]) < min(stuck["agent_goal_error"])  # the kicked agents got past
