"""The sensor model: its statistics are what its settings say, the defaults are today's runs bit for bit,
bad settings are refused, and the calibrated bounds hold at the declared risk on the true states."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import pytest
import torch

from aicbf_torch import get_scenario, simulate
from aicbf_torch.exceptions import ConfigError
from aicbf_torch.sensing import Sensor, SensorConfig, stream_seed

F64 = torch.float64
GOLDEN = Path(__file__).parent / "data" / "perfect_sensor_golden.json"


def _run_sensor(config: SensorConfig, steps: int, dt: float = 0.01, batch: int = 4, agents: int = 3):
    """Read ``steps`` control steps of outputs that ramp with time: ``y_k = [k dt, -k dt]`` for every agent."""
    sensor = Sensor(config, dt, [stream_seed(config.seed, b, 0) for b in range(batch)], like=torch.zeros(1, dtype=F64))
    readings, truth = [], []
    for k in range(steps):
        y = torch.tensor([k * dt, -k * dt], dtype=F64).expand(batch, agents, 2).clone()
        readings.append(sensor.read(k, y))
        truth.append(y)
    return sensor, readings, truth


def test_sensor_statistics_match_the_settings():
    """On a long run: the noise has mean 0 and the declared variance per channel, one sample per period, each
    received `delay` after it was taken, and the declared fraction lost."""
    config = SensorConfig(sigma=[0.02, 0.05], rate=20.0, delay=0.05, dropout=0.1, seed=3)
    dt, steps = 0.01, 20000
    sensor, readings, truth = _run_sensor(config, steps, dt)
    every, delay = config.steps(dt)
    assert (every, delay) == (5, 5)
    fresh = torch.stack([r.fresh for r in readings])  # (K, B, N)
    stamps = torch.stack([r.stamp for r in readings])
    held = torch.stack([r.y for r in readings])
    # the sample the controller holds was taken at its stamp: its noise is y - y(stamp)
    t_stamp = stamps.unsqueeze(-1)
    noise = held - torch.cat([t_stamp, -t_stamp], -1)
    arrived = fresh[1:]  # every sample after the initial fix, counted once when it arrives
    sample_noise = noise[1:][arrived]  # (S, 2)
    assert abs(float(sample_noise.mean(0)[0])) < 3 * 0.02 / math.sqrt(len(sample_noise))
    std = sample_noise.std(0)
    assert abs(float(std[0]) / 0.02 - 1) < 0.03 and abs(float(std[1]) / 0.05 - 1) < 0.03
    # rate and dropout: samples taken every 5 steps, 10 % lost
    taken = sensor.samples - 1
    assert taken == len(range(every, steps, every))
    kept = float(arrived.double().sum()) / (taken * arrived.shape[1] * arrived.shape[2])
    assert abs(kept - 0.9) < 3 * math.sqrt(0.09 / (taken * 12))
    # delay: a sample arrives exactly `delay` after it was taken
    k_arrive = torch.arange(1, steps).view(-1, 1, 1).expand_as(arrived)[arrived].to(F64) * dt
    torch.testing.assert_close(k_arrive - stamps[1:][arrived], torch.full_like(k_arrive, 0.05))


def test_the_initial_fix_is_received_at_once_and_the_perfect_sensor_passes_y_through():
    config = SensorConfig(sigma=0.01, rate=10.0, delay=0.2, dropout=0.5)
    _, readings, truth = _run_sensor(config, 3)
    assert bool(readings[0].fresh.all()) and float(readings[0].stamp.max()) == 0.0
    assert not bool(readings[1].fresh.any())  # the next sample is taken at 0.1 s and arrives at 0.3 s
    perfect = Sensor(SensorConfig(), 0.01, [0], like=torch.zeros(1, dtype=F64))
    y = torch.randn(1, 2, 2, dtype=F64)
    reading = perfect.read(7, y)
    assert reading.y is y and reading.stamp is None and reading.fresh is None


def test_a_scenarios_noise_does_not_depend_on_its_batch():
    """Each scenario draws from its own stream: the same scenario seed gives the same noise alone or in a batch."""
    config = SensorConfig(sigma=0.03, dropout=0.2, seed=5)
    y = torch.zeros(1, 2, 2, dtype=F64)
    alone = Sensor(config, 0.01, [stream_seed(5, 17, 0)], like=y)
    batch = Sensor(config, 0.01, [stream_seed(5, s, 0) for s in (3, 17, 4)], like=y)
    for k in range(200):
        a = alone.read(k, y)
        b = batch.read(k, y.expand(3, 2, 2).clone())
        torch.testing.assert_close(a.y[0], b.y[1], rtol=0, atol=0)


@pytest.mark.parametrize("key", json.loads(GOLDEN.read_text()).keys())
def test_the_default_sensor_reproduces_the_runs_before_it_existed(key):
    """With the defaults (no noise, every step, no delay, no dropout), a run is the run the code made before the
    sensor model existed (values recorded then, tests/data/perfect_sensor_golden.json). The values were recorded on
    another CPU, whose BLAS kernels round differently in the last bits (measured: up to 2e-13 here), so they are
    compared to 1e-9; on one machine the runs are bit for bit (the next test)."""
    name, mode = key.split(":")
    golden = json.loads(GOLDEN.read_text())[key]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = simulate(get_scenario(name, mode=mode, seed=3, T=2.0))
    close = dict(rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(r.record.u[torch.tensor([0, 50, 100, 150, 200]), 0],
                               torch.tensor(golden["u"], dtype=F64), **close)
    torch.testing.assert_close(r.record.x[-1, 0], torch.tensor(golden["x_final"], dtype=F64), **close)
    torch.testing.assert_close(r.record.zhat[-1, 0], torch.tensor(golden["zhat_final"], dtype=F64), **close)


def test_the_perfect_sensor_draws_nothing():
    """A perfect sensor's seed changes nothing, bit for bit: it passes ``C z`` through and draws no noise."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        runs = [simulate(get_scenario("random", mode="raicbf", seed=3, T=1.0).with_overrides({"sensor.seed": s}))
                for s in (0, 12345)]
    for name in ("u", "x", "zhat"):
        torch.testing.assert_close(getattr(runs[0].record, name), getattr(runs[1].record, name), rtol=0, atol=0)


@pytest.mark.parametrize("setting, value, message", [
    ("sensor.rate", 30, "whole number of control steps"),
    ("sensor.rate", 200, "whole number of control steps"),
    ("sensor.delay", 0.025, "not a whole number of control steps"),
    ("sensor.dropout", 1.0, "dropout must be >= 0 and < 1"),
    ("sensor.sigma", -0.1, "sigma must be >= 0"),
    ("sensor.sigma", [0.1, 0.2, 0.3], "give one number or 2"),
    ("sensor.rate", 0, "must be > 0 Hz"),
])
def test_bad_sensor_settings_are_refused_with_the_fix(setting, value, message):
    with pytest.raises(ConfigError, match=message):
        get_scenario("random", **{setting: value})


@pytest.mark.slow
def test_the_calibrated_bounds_hold_at_the_declared_risk_on_the_true_states():
    """raicbf with a 5 mm, 100 Hz sensor at robust.risk = 0.01: on a seeded batch of unseen scenarios the bounds
    on position, velocity and acceleration all held together in at least 1 - risk of the scenario-agent-steps."""
    seeds = range(900, 906)
    configs = [get_scenario("random", seed=s, mode="raicbf", T=6.0, **{"sensor.sigma": 0.005, "robust.risk": 0.01})
               for s in seeds]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = simulate(configs[0], scenarios=configs).record
    held = ((rec.error_p <= rec.bound_p + 1e-9) & (rec.error_v <= rec.bound_v + 1e-9)
            & (rec.error_a <= rec.bound_a + 1e-9))
    assert float(held.double().mean()) >= 1 - 0.01


def test_the_hindsight_fit_recovers_a_cubic_trajectory():
    """The reference the bounds are calibrated against: a cubic through exact samples is recovered exactly."""
    from aicbf_torch.estimators.calibration import Hindsight, basis

    like = torch.zeros(1, dtype=F64)
    h = Hindsight(1, 2, 2, capacity=64, velocity_weight=None, like=like)
    c = torch.tensor([[[1.0, -2.0], [0.5, 0.3], [-0.4, 1.2], [0.9, -0.6]],
                      [[0.0, 3.0], [-1.0, 0.2], [2.0, 0.0], [0.1, 0.1]]], dtype=F64).unsqueeze(0)  # (1, 2, 4, 2)
    for j in range(40):
        t = torch.full((1, 2), 0.05 * j, dtype=F64)
        p = torch.einsum("bnd,bndk->bnk", basis(t, 3, 0), c)
        h.add(p, None, t, torch.ones(1, 2, dtype=torch.bool))
    start, end = torch.zeros(1, 2, dtype=F64), torch.full((1, 2), 1.95, dtype=F64)
    coef, _, valid = h.fit(start, end, 3)
    assert bool(valid.all())
    torch.testing.assert_close(coef, c, atol=1e-8, rtol=0)


def test_a_monte_carlo_under_named_sensors_writes_one_table(tmp_path):
    """`aicbf montecarlo FAMILY --sensors ...` runs one Monte Carlo per sensor (modes may name the robust rows'
    estimator) and writes one table that names the sensors."""
    from aicbf_torch.cli import main

    out = tmp_path / "mc"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(["montecarlo", "random", "--seeds", "0:2", "--modes", "oracle,raicbf:kalman", "--T", "1",
                     "--sensors", "perfect,20mm-20hz", "--out", str(out), "--quiet"])
    assert code == 0
    table = (out / "sensors.md").read_text()
    assert "20mm-20hz (sigma 0.02, 20 Hz, delay 0.05 s, dropout 5 %)" in table and "raicbf:kalman" in table
    rows = [json.loads(line) for line in (out / "sensor-20mm-20hz" / "results.jsonl").read_text().splitlines()]
    assert {r["mode"] for r in rows} == {"oracle", "raicbf:kalman"}
    assert all(r["settings"]["sensor.rate"] == 20.0 for r in rows)


def test_unknown_estimator_and_mode_variant_are_refused():
    from aicbf_torch.modes import split_mode

    with pytest.raises(ConfigError, match="estimator = 'lstm' is unknown"):
        get_scenario("random", **{"robust.estimator": "lstm"})
    with pytest.raises(ConfigError, match="unknown mode 'cbf:kalman'"):
        split_mode("cbf:kalman")


def test_a_swarm_runs_under_a_real_sensor():
    """Every agent of a swarm reads the others through its own noisy, slower sensor."""
    from aicbf_torch.sim.swarm import simulate_swarm

    cfg = get_scenario("swarm-circle-3", mode="raicbf", T=1.0, **{"sensor.sigma": 0.02, "sensor.rate": 20.0})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        summary = simulate_swarm(cfg).summary
    assert summary["collisions"] == [] and math.isfinite(summary["min_pair_distance"])


@pytest.mark.slow
def test_the_sampled_data_margin_keeps_the_oracles_psi_in_its_set():
    """Unseen maneuver seed 885 (perfect sensor): with the input held over each step the oracle's psi drifts below
    zero and the pair comes within the safety radius; the hold margin keeps psi >= 0 and the pair apart."""
    runs = {}
    for margin in ("off", "on"):
        cfg = get_scenario("maneuver", seed=885, mode="oracle", T=15.0, **{"controller.hold_margin": margin})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            runs[margin] = simulate(cfg).summary
    assert runs["off"]["psi_negative_steps"] > 0 and runs["off"]["min_true_distance"] < 0.5
    assert runs["on"]["psi_negative_steps"] == 0 and runs["on"]["min_true_distance"] >= 0.5


def test_inputs_no_vehicle_has_are_held_by_the_fallback_under_a_real_sensor():
    """cbf with the default law under 5 mm noise: the observers chase the noise and the QP asks for inputs beyond
    u_plausible; the scenario is then held by the brake (counted), and the local UAV stays near its arena."""
    cfg = get_scenario("random", seed=1, mode="cbf", T=6.0, **{"sensor.sigma": 0.005})
    assert cfg.controller_config().on_implausible == "fallback"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = simulate(cfg)
    s = r.summary
    # the first implausible input latches the brake for the rest of the run: every implausible step is held
    assert s["implausible_input_steps"] > 0 and s["implausible_fallback_steps"] >= s["implausible_input_steps"]
    assert any("held by the brake" in str(w.message) for w in caught)
    assert float(r.record.x[:, 0, :2].norm(dim=-1).max()) < 20.0  # the arena is about (8..14, 3..10)
    assert get_scenario("random").controller_config().on_implausible == "warn"  # the perfect sensor: counted only


def test_a_run_under_a_real_sensor_draws_and_logs_the_samples_estimates_and_bounds(tmp_path):
    """`aicbf run` in raicbf with a real sensor: fig_sensor.png and TensorBoard show the held samples, every
    estimator's estimate and the bounds beside the true states; summary.json has the estimates' errors."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from aicbf_torch.cli import main

    out = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(["run", "random", "--mode", "raicbf", "--T", "1.5", "--seed", "2", "--set", "sensor.sigma=0.02",
                     "--set", "sensor.rate=20", "--out", str(out), "--quiet"])
    assert code == 0
    assert (out / "fig_sensor.png").stat().st_size > 10000
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["bound_validity_position"]) == 4 and summary["velocity_rmse"] > 0
    acc = EventAccumulator(str(out / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("sensor/measured/UAV-1/y1", "sensor/true/UAV-1/y1", "robust/bound_position/UAV-2",
                "robust/estimate/UAV-3/x", "estimators/kalman/error_velocity/UAV-1",
                "estimators/difference/bound_position/UAV-4"):
        assert tag in tags, tag
    measured = [e.value for e in acc.Scalars("sensor/measured/UAV-1/y1")]
    assert len(set(measured[:10])) < 10  # held between the 20 Hz samples
