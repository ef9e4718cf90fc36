"""Decentralized swarms: the single-agent special case, no reading of another agent's state, the metrics."""

from __future__ import annotations

import dataclasses
import json
import warnings

import pytest
import torch

from aicbf_torch.barriers import FunctionBarrier
from aicbf_torch.exceptions import ConfigError, ShapeError
from aicbf_torch.scenarios import family_of, get_scenario
from aicbf_torch.scenarios.swarm import SwarmConfig, SwarmSettings
from aicbf_torch.sim.closed_loop import batch_scenarios, build_simulation, simulate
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
    # judged inside the steps too: at most the least sampled distance, and no less than it minus the distance the
    # fastest pair closes in half a step
    v = res.record.x[:, 0, :, 2:4]
    closing = float(torch.cdist(v, v).max()) * cfg.dt / 2
    assert float(pair.min()) - closing <= s["min_pair_distance"] <= float(pair.min()) + 1e-12
    hit = {(int(iu[0, c]), int(iu[1, c])) for c in range(pair.shape[1]) if bool((pair[:, c] < cfg.safety_radius).any())}
    assert hit <= {tuple(c) for c in s["collisions"]}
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


def test_sharing_splits_the_rows_against_controlled_neighbours() -> None:
    cfg = get_scenario("swarm-circle-3", mode="aicbf", T=0.2)
    assert cfg.swarm.sharing == "half"
    for mode in ("aicbf", "raicbf"):  # half the input-free part of every row
        controller = build_swarm(cfg.replace(mode=mode)).sim.controller
        assert controller.share.shape == (3, 2) and bool((controller.share == 0.5).all())
        assert controller.reciprocal is None
    oracle = build_swarm(cfg.replace(mode="oracle")).sim.controller  # it reads the others' accelerations
    assert oracle.share is None and oracle.reciprocal is None
    reciprocal = cfg.replace(swarm=dataclasses.replace(cfg.swarm, sharing="reciprocal"))
    for mode in ("raicbf", "oracle"):  # the exact split of the position rows
        controller = build_swarm(reciprocal.replace(mode=mode)).sim.controller
        assert controller.share is None and controller.reciprocal.shape == (3, 2)
        assert bool(controller.reciprocal.all())
    with pytest.raises(ConfigError, match="reciprocal"):
        build_swarm(reciprocal)  # aicbf's rows are not the position rows
    none = build_swarm(cfg.replace(mode="raicbf", swarm=dataclasses.replace(cfg.swarm, sharing="none")))
    assert none.sim.controller.share is None and none.sim.controller.reciprocal is None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = simulate_swarm(cfg)
    assert res.summary["sharing"] == "half"


def test_reciprocal_rows_keep_a_small_swarm_apart_and_bring_it_home() -> None:
    """raicbf and the oracle with the exact reciprocal split on swarm-circle-4 (positions measured): no pair
    closer than the safety radius on the true states, no relaxed step, every agent at its goal by T."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for mode in ("raicbf", "oracle"):
            for seed in (0, 1):
                s = simulate_swarm(get_scenario("swarm-circle-4", mode=mode, seed=seed, T=12.0, dt=0.02,
                                                **{"swarm.sharing": "reciprocal"})).summary
                assert s["pair_collisions"] == 0 and s["min_pair_distance"] > 0.5, (mode, seed)
                assert s["cbf_relaxed_steps"] == 0 and s["qp_failures"] == 0, (mode, seed)
                assert s["reached_goal"], (mode, seed, s["agent_goal_error"])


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
    assert summary["n_agents"] == 3 and summary["config"]["swarm"]["sharing"] == "half"
    assert isinstance(summary["min_pair_distance"], float)
    from PIL import Image

    with Image.open(out / "swarm.gif") as gif:
        assert gif.n_frames > 5
    assert (out / "swarm_snapshots.png").stat().st_size > 0
    assert any((out / "tb").iterdir())
    assert main(["run", "paper", "--T", "0.1", "--out", str(tmp_path / "p"), "--animate"]) == 2  # swarms only


def test_a_pair_that_passes_through_each_other_between_two_samples_is_a_collision() -> None:
    from aicbf_torch.sim.swarm_metrics import SwarmMetrics

    cfg = get_scenario("swarm-circle-2", T=1.0, dt=0.2)
    like = torch.zeros(2, 4, dtype=torch.float64)
    metrics = SwarmMetrics(cfg, x_goal=like, like=like, batch=1)
    x0 = torch.tensor([[-1.0, 0.3, 10.0, 0.0], [1.0, 0.0, -10.0, 0.0]], dtype=torch.float64)
    x1 = torch.tensor([[1.0, 0.3, 10.0, 0.0], [-1.0, 0.0, -10.0, 0.0]], dtype=torch.float64)
    rate = torch.tensor([[10.0, 0.0, 0.0, 0.0], [-10.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    none = torch.zeros(1, 0, 4, dtype=torch.float64)
    metrics.update_inside(x0, x1, rate, rate, none, none, none, none, 0.4)
    # 2.02 m apart at both samples; on the straight lines between them (exact for the cubic) 0.3 m at mid-step
    assert float(metrics.min_pair[0]) == pytest.approx(0.3, abs=1e-12)
    assert bool(metrics.pairs[0, 0, 1]) and float(metrics.first_collision[0]) == pytest.approx(0.4)


def test_the_one_entry_point_runs_a_swarm_as_the_swarm_simulator() -> None:
    cfg = get_scenario("swarm-circle-3", mode="raicbf", T=0.4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        one, two = simulate(cfg), simulate_swarm(cfg)
    torch.testing.assert_close(one.record.x, two.record.x, rtol=0, atol=0)
    assert {k: v for k, v in one.summary.items() if k != "wall_time_s"} == {
        k: v for k, v in two.summary.items() if k != "wall_time_s"}
    configs = [get_scenario("swarm-circle-3", seed=s, T=0.2) for s in (0, 1)]
    assert batch_scenarios(configs).batch == 2
    with pytest.raises(ConfigError, match="one kind"):
        batch_scenarios([get_scenario("paper", T=0.2), configs[0]])
    bank = get_scenario("paper", T=0.2).build_observers()  # a single agent's observers of its four UAVs
    with pytest.raises(ShapeError, match="every agent of this swarm observes its 2 others"):
        build_simulation(cfg, bank=bank)


def _zero_last(net: torch.nn.Module) -> torch.nn.Module:
    torch.nn.init.zeros_(net[-1].weight)
    torch.nn.init.zeros_(net[-1].bias)
    return net.double()


def test_a_user_barrier_keeps_every_pair_of_a_swarm_outside_its_own_radius() -> None:
    # two agents swap places 5 m apart; the user's barrier asks for 4 m between them, which the shipped one does not
    radius = 4.0
    barrier = FunctionBarrier(lambda x, z, margin: torch.linalg.vector_norm(x[:2] - z[:2]) - margin - radius,
                              relative_degree=2)
    swap = {"swarm.starts": [[-2.5, 0.0, 0.0, 0.0], [2.5, 0.1, 0.0, 0.0]],
            "swarm.goals": [[2.5, 0.0, 0.0, 0.0], [-2.5, 0.1, 0.0, 0.0]]}
    cfg = get_scenario("swarm-circle-2", mode="oracle", T=11.5, dt=0.02, **swap)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shipped = simulate(cfg).summary
        own = simulate(cfg, barrier=barrier).summary
    assert shipped["min_pair_distance"] < radius  # under the shipped barrier the agents pass closer
    assert own["min_pair_distance"] >= radius, own["min_pair_distance"]  # judged on the true states
    assert own["pair_collisions"] == 0 and own["agents_at_goal"] == 2
    # the summary's true h is the user's barrier (distance - 4 m; at the samples, the distance also inside the steps)
    assert own["min_true_h"] >= 0 and own["min_true_h"] == pytest.approx(own["min_pair_distance"] - radius, abs=1e-3)
    with pytest.raises(ConfigError, match="takes no user barrier"):
        build_simulation(cfg.replace(mode="raicbf"), barrier=barrier)
    with pytest.raises(ConfigError, match="reciprocal"):
        build_simulation(cfg.with_overrides({"swarm.sharing": "reciprocal"}), barrier=barrier)


def test_a_swarms_trained_observers_are_checkpointed_and_warm_start_it(tmp_path) -> None:
    from aicbf_torch import save_observer
    from aicbf_torch.cli import main
    from aicbf_torch.training import train_observer, warm_start_bank

    cfg = get_scenario("swarm-crossing-2", mode="aicbf", T=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trained = simulate(cfg).bank
        path = save_observer(trained, tmp_path / "swarm.safetensors", law_config=cfg.law)
        bank = warm_start_bank(cfg, path)
    assert float(trained.approximator.W.abs().max()) > 0  # the run learned something to carry over
    torch.testing.assert_close(bank.approximator.W, trained.approximator.W, rtol=0, atol=0)
    built = build_simulation(cfg, bank=bank)
    assert built.sim.bank.approximator.W.data_ptr() == bank.approximator.W.data_ptr()
    torch.testing.assert_close(built.sim.bank.zhat, build_simulation(cfg).sim.bank.zhat, rtol=0, atol=0)
    with pytest.raises(ShapeError, match=r"\(B M, M - 1 \+ K\) = \(4, 1\)"):
        build_simulation(cfg.replace(batch=2), bank=bank)
    out = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["run", "swarm-crossing-2", "--mode", "aicbf", "--T", "0.2", "--observer-checkpoint", str(path),
                     "--no-figures", "--no-tensorboard", "--quiet", "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["observer_checkpoint"]["path"] == str(path)
    trained_by_cli = tmp_path / "cli.safetensors"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["train-observer", "swarm-crossing-2", "--T", "0.2", "--quiet", "--out", str(trained_by_cli)]) == 0
        assert tuple(warm_start_bank(cfg, trained_by_cli).approximator.W.shape[:2]) == (2, 1)
    with pytest.raises(ConfigError, match="saved whole"):
        train_observer(cfg, tmp_path / "one.safetensors", scenario=0)


def test_aicbf_compare_runs_every_mode_of_a_swarm_into_its_folder(tmp_path, capsys) -> None:
    from aicbf_torch.cli import main
    from aicbf_torch.experiment import COMPARE_MODES

    out = tmp_path / "cmp"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["compare", "swarm-crossing-2", "--T", "0.1", "--no-figures", "--quiet", "--out", str(out)]) == 0
    summaries = json.loads((out / "comparison.json").read_text())
    assert sorted(summaries) == sorted(COMPARE_MODES) and all("pair_collisions" in s for s in summaries.values())
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for mode in COMPARE_MODES:
        assert json.loads((out / mode / "summary.json").read_text())["mode"] == mode
        events = EventAccumulator(str(out / mode / "tb"))
        events.Reload()
        steps = [e.step for e in events.Scalars("swarm/min_pair_distance")]
        assert steps == list(range(0, 101, 10))  # every sample streamed, at simulated ms (dt = 0.01 s)
    assert "colliding_pairs=" in capsys.readouterr().out


def test_the_gymnasium_environment_refuses_a_swarm_by_its_agent_count() -> None:
    pytest.importorskip("gymnasium")
    from aicbf_torch.envs import AICBFEnv

    with pytest.raises(ConfigError, match="has 3 controlled agents, and AICBFEnv is the world of one"):
        AICBFEnv("swarm-circle-3")


def test_a_swarms_events_stream_while_it_runs(tmp_path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from aicbf_torch.logging.swarm_figures import LiveSwarmEvents

    cfg = get_scenario("swarm-crossing-2", T=0.5, record_every=1)
    live = LiveSwarmEvents(tmp_path / "tb", cfg.safety_radius, [0, 1], flush_every=10)
    written = []

    def hook(times, samples) -> None:
        live(times, samples)
        written.append(live.written)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = build_simulation(cfg).run(on_samples=hook, samples_every=10)
    live.close()
    assert written == [1, 11, 21, 31, 41, 51]  # every 10th step and the last, each sample once
    events = EventAccumulator(str(tmp_path / "tb"))
    events.Reload()
    values = [e.value for e in events.Scalars("swarm/min_pair_distance")]
    assert values == pytest.approx(result.record.min_pair_distance[:, 0].tolist(), rel=1e-6)


def test_a_user_network_learns_in_every_agent_of_a_swarm_and_in_its_monte_carlo(tmp_path) -> None:
    from aicbf_torch.montecarlo.runner import run_montecarlo
    from aicbf_torch.observers.approximators import StackedModule

    def make() -> torch.nn.Module:
        return _zero_last(torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 4)))

    cfg = get_scenario("swarm-crossing-2", mode="aicbf", T=1.0, **{"law.alpha": 0.05})
    swarm = build_simulation(cfg, network=make())
    bank = swarm.sim.bank
    assert isinstance(bank.approximator, StackedModule) and bank.approximator.user_class.endswith("Sequential")
    assert tuple(bank.zhat.shape[:2]) == (2, 1 + cfg.n_agents)  # (B M, N): every agent observes the others
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = swarm.run()
    assert float(bank.weight_norms().max()) > 0  # the law trained the user's network in every agent's bank
    assert result.summary["pair_collisions"] == 0
    rows = run_montecarlo("swarm-crossing-2", [0, 1], ["aicbf"], tmp_path / "mc", T=0.5, network=make,
                          overrides={"law.alpha": 0.05})
    assert len(rows) == 2 and all("pair_collisions" in r["metrics"] for r in rows)


def test_head_on_deadlock_is_detected_and_the_detour_or_the_seeded_kick_breaks_it() -> None:
    head_on = {"swarm.starts": [[-2.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]],
               "swarm.goals": [[2.0, 0.0, 0.0, 0.0], [-2.0, 0.0, 0.0, 0.0]], "swarm.rest_speed": 0.1}
    off = {**head_on, "swarm.detour_angle": 0.0}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stuck = simulate_swarm(get_scenario("swarm-circle-2", mode="oracle", T=8.0, dt=0.02, **off)).summary
        kicked = simulate_swarm(get_scenario("swarm-circle-2", mode="oracle", T=8.0, dt=0.02, **off,
                                             **{"swarm.unstick": 1.0})).summary
        detour = simulate_swarm(get_scenario("swarm-circle-2", mode="raicbf", T=12.0, dt=0.02, **head_on)).summary
    assert stuck["deadlock"] and stuck["deadlocked_agents"] == [0, 1] and stuck["agents_at_goal"] == 0
    assert stuck["pair_collisions"] == 0
    assert not kicked["deadlock"] and kicked["pair_collisions"] == 0
    assert max(kicked["agent_goal_error"]) < min(stuck["agent_goal_error"])  # the kicked agents got past
    assert not detour["deadlock"] and detour["pair_collisions"] == 0 and detour["reached_goal"]


def _pair_psi_rate(local, xi: torch.Tensor, xj: torch.Tensor, ui: torch.Tensor, uj: torch.Tensor, k1: float,
                   r_min: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The true ``psi = h' + k1 h`` of the pair's position barrier and its time derivative along both agents'
    dynamics under their inputs (forward-mode autodiff of psi along the joint vector field)."""

    def psi(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        d = a[..., :2] - b[..., :2]
        dist = torch.linalg.vector_norm(d, dim=-1)
        return (d * (a[..., 2:] - b[..., 2:])).sum(-1) / dist + k1 * (dist - r_min)

    rates = (local(xi, ui), local(xj, uj))
    value, rate = torch.func.jvp(psi, (xi, xj), rates)
    return value, rate


@pytest.mark.parametrize("eps_v", [0.0, 0.05])
def test_reciprocal_robust_rows_make_the_pairs_true_barrier_forward_invariant(eps_v: float) -> None:
    """Both agents of a pair on the boundary of their own reciprocal row: the pair's true psi' + a(psi) >= 0
    (= 0 with exact signals), the split's claim, checked against the true derivative of psi."""
    from aicbf_torch.barriers.class_k import LinearClassK
    from aicbf_torch.barriers.robust import robust_position_rows
    from aicbf_torch.dynamics.local import LOCAL_MODELS

    cfg = get_scenario("swarm-circle-2")
    local = LOCAL_MODELS.get(cfg.local_model)().double()
    gen = torch.Generator().manual_seed(3)
    B, k1, k, r_min = 64, 1.3, 0.8, 0.5
    xi = torch.randn(B, 4, generator=gen, dtype=torch.float64) * 2
    xj = torch.randn(B, 4, generator=gen, dtype=torch.float64) * 2
    dev_v = torch.randn(2, B, 2, generator=gen, dtype=torch.float64)
    dev_v = dev_v / torch.linalg.vector_norm(dev_v, dim=-1, keepdim=True) * eps_v  # |v - vhat| = eps_v

    def boundary_input(x: torch.Tensor, other: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
        rows = robust_position_rows(
            x, local.f(x), local.g(x), local.f_jacobian(x), other[:, None, :2], (other[:, 2:] + dv)[:, None],
            torch.full((B, 1, 2), 7.0, dtype=torch.float64), torch.full((B, 1), eps_v, dtype=torch.float64),
            torch.full((B, 1), 9.0, dtype=torch.float64), position_indices=(0, 1), r_min=r_min,
            alpha1=LinearClassK(k1), class_k=LinearClassK(k), reciprocal=torch.ones(B, 1, dtype=torch.bool))
        lg, drift = rows.Lg_h[:, 0], rows.drift[:, 0]  # (B, m), (B,)
        tangent = torch.stack([-lg[:, 1], lg[:, 0]], -1) * torch.randn(B, 1, generator=gen, dtype=torch.float64)
        return tangent - lg * (drift / (lg * lg).sum(-1))[:, None]  # Lg u + drift = 0

    ui, uj = boundary_input(xi, xj, dev_v[0]), boundary_input(xj, xi, dev_v[1])
    psi, rate = _pair_psi_rate(local, xi, xj, ui, uj, k1, r_min)
    assert bool((rate + k * psi >= -1e-9).all())
    if eps_v == 0.0:
        torch.testing.assert_close(rate + k * psi, torch.zeros(B, dtype=torch.float64), rtol=0, atol=1e-9)
    else:
        assert float((rate + k * psi).min()) > 0.0


@pytest.mark.slow
def test_swarm_montecarlo_on_a_local_ray_gives_the_local_rows(tmp_path) -> None:
    ray = pytest.importorskip("ray", reason="the Ray backend needs the extra: pip install -e .[ray]")
    from aicbf_torch.montecarlo import run_montecarlo

    args = ("swarm-circle-3", [0, 1, 2], ["raicbf", "none"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        local = run_montecarlo(*args, tmp_path / "local", T=1.0, workers=2, chunk_size=2)
        ray.init(num_cpus=2, include_dashboard=False)
        try:
            remote = run_montecarlo(*args, tmp_path / "ray", T=1.0, workers=2, chunk_size=2, backend="ray")
        finally:
            ray.shutdown()

    def by_run(rows: list[dict]) -> dict:
        return {(r["mode"], r["seed"]): r["metrics"] for r in rows}

    assert len(local) == len(remote) == 6
    assert by_run(local) == by_run(remote)


def test_swarm_T_grows_with_the_crowd_and_is_the_montecarlo_default() -> None:
    from aicbf_torch.montecarlo import SINGLE_AGENT_T, default_T

    times = [get_scenario(f"swarm-circle-{m}").T for m in (4, 8, 16, 32)]
    assert times == sorted(times) and len(set(times)) == 4
    assert {get_scenario("swarm-circle-16", seed=s).T for s in range(5)} == {times[2]}  # the same for every seed
    assert default_T("swarm-circle-16") == times[2] and default_T("swarm-circle-16/full-output") == times[2]
    assert default_T("random") == default_T("maneuver-6") == SINGLE_AGENT_T


def test_a_swarm_scenario_whose_agent_hits_an_external_agent_counts_as_a_collision() -> None:
    from aicbf_torch.montecarlo.stats import aggregate

    def row(pairs: list, external: list) -> dict:
        return {"metrics": {"collisions": pairs, "external_collisions": external, "reached_goal": True,
                            "time_to_goal": 1.0, "bound_validity": None, "min_true_distance": 0.1,
                            "own_barrier_negative_steps": 0, "qp_failures": 0, "cbf_relaxed_steps": 0,
                            "goal_blocked_by": []}}

    a = aggregate([row([], []), row([], [[0, 1]]), row([[0, 1]], [])])
    assert a["collisions"] == 2 and a["collision_rate"] == pytest.approx(2 / 3)
