"""Figures and TensorBoard events written from hand-built run records."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import matplotlib
import pytest
import torch
from matplotlib.figure import Figure
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2

from aicbf_torch.exceptions import ConfigError, ShapeError
from aicbf_torch.logging import (
    COMPARISON_NAME,
    FIGURE_NAMES,
    collided_agents,
    fig4_snapshots,
    fig11_comparison,
    save_comparison,
    save_figures,
    scalar_tags,
    write_tensorboard,
)
from aicbf_torch.sim.record import SimulationRecord

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
RADIUS = 0.5
START = torch.tensor([9.0, 3.0])
GOAL = torch.tensor([12.2, 9.0])


def make_record(
    K: int = 200,
    B: int = 1,
    N: int = 2,
    T: float = 10.0,
    crossing: tuple[int, ...] = (),
    S: int = 11,
    P: int = 6,
) -> SimulationRecord:
    """A synthetic run: the local UAV goes straight to its goal, external UAVs circle far away.

    Agents listed in ``crossing`` instead fly through the local UAV's position at
    ``t = 3 s`` (agent 0) or ``t = 7 s`` (other agents), so that their true distance
    falls below ``RADIUS`` there.
    """
    t = torch.linspace(0.0, T, K, dtype=torch.float64)
    s = (t / T).clamp(max=1.0)[:, None]
    p_local = START + s * (GOAL - START)
    v_local = torch.gradient(p_local, spacing=(t,), dim=0)[0]
    x = torch.cat([p_local, v_local], dim=1)[:, None].repeat(1, B, 1)
    x = x + 0.01 * torch.arange(B, dtype=torch.float64)[None, :, None]
    z = torch.zeros(K, B, N, 4, dtype=torch.float64)
    for i in range(N):
        if i in crossing:
            tc = 3.0 if i == 0 else 7.0
            kc = int(torch.argmin((t - tc).abs()))
            direction = torch.tensor([1.0, -0.3], dtype=torch.float64)
            p = p_local[kc] + (t[:, None] - t[kc]) * direction
            v = direction.expand(K, 2)
        else:
            phase = 2 * math.pi * i / N
            center = torch.tensor([10.5, 6.0], dtype=torch.float64)
            angle = 0.4 * t + phase
            p = center + 8.0 * torch.stack([angle.cos(), angle.sin()], dim=1)
            v = 3.2 * torch.stack([-angle.sin(), angle.cos()], dim=1)
        z[:, :, i] = torch.cat([p, v], dim=1)[:, None]
    decay = torch.exp(-t)[:, None, None, None]
    zhat = z + decay * torch.tensor([0.8, -0.6, 0.3, 0.2], dtype=torch.float64)
    diff = x[:, :, None, :2] - z[..., :2]
    distance = torch.linalg.vector_norm(diff, dim=-1)
    h_true = distance - RADIUS
    margin = torch.linalg.vector_norm((z - zhat)[..., :2], dim=-1) / math.sqrt(1.5)
    h_est = torch.linalg.vector_norm(x[:, :, None, :2] - zhat[..., :2], dim=-1) - margin - RADIUS
    weight_norm = (1 - torch.exp(-0.5 * t))[:, None, None] * (1 + torch.arange(N, dtype=torch.float64))
    weight_norm = weight_norm.expand(K, B, N).clone()
    delta = torch.relu(torch.sin(t))[:, None].repeat(1, B) * (1 + torch.arange(B))
    u = torch.stack([torch.cos(t), torch.sin(t)], dim=1)[:, None].repeat(1, B, 1)
    qp_status = (delta > 0.9).long()
    weight_t = torch.linspace(0.0, T, S, dtype=torch.float64)
    weights = torch.randn(S, B, N, P, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x_goal = torch.cat([GOAL, torch.zeros(2)]).to(torch.float64)[None].repeat(B, 1)
    return SimulationRecord(
        t=t, x=x, z=z, zhat=zhat, weight_norm=weight_norm, h_true=h_true, h_est=h_est, margin=margin,
        distance=distance, delta=delta, u=u, u_nom=0.5 * u, qp_status=qp_status,
        objective=torch.zeros(K, B, N, dtype=torch.float64), weight_t=weight_t, weights=weights,
        x_goal=x_goal, meta={"scenario": "synthetic", "mode": "aicbf", "safety_radius": RADIUS, "dt": T / (K - 1),
                             "T": T},
    )


def assert_png(path: Path) -> None:
    assert path.is_file()
    data = path.read_bytes()
    assert len(data) > 1000
    assert data[:8] == PNG_MAGIC


CAPTIONS = {"fig9_barriers": "Not reproduced: h_true dips below 0 when UAV-1 crosses. " * 4}


@pytest.fixture(scope="module")
def batched_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[SimulationRecord, dict[str, Path]]:
    """Scenario 1 of a B=2, N=4 record, drawn once for the figure and TensorBoard tests."""
    record = make_record(B=2, N=4, crossing=(0,))
    backend = matplotlib.get_backend()
    paths = save_figures(record, tmp_path_factory.mktemp("fig"), scenario=1, captions=CAPTIONS)
    assert matplotlib.get_backend() == backend
    return record, paths


def check_figure_files(paths: dict[str, Path], out_dir: Path, batch: bool = False) -> None:
    assert tuple(paths) == FIGURE_NAMES + (("fig5_trajectories_batch", "fig_distances_batch") if batch else ())
    for name, path in paths.items():
        assert path == out_dir / f"{name}.png"
        assert_png(path)
        assert path.stat().st_size < 400_000


def test_save_figures_batched(batched_run: tuple[SimulationRecord, dict[str, Path]]) -> None:
    _, paths = batched_run
    check_figure_files(paths, paths[FIGURE_NAMES[0]].parent, batch=True)


def test_save_figures_single_and_unknown_caption(tmp_path: Path) -> None:
    record = make_record(B=1, N=2)
    with pytest.warns(UserWarning, match="fig99"):
        paths = save_figures(record, tmp_path, captions={**CAPTIONS, "fig99": "x", COMPARISON_NAME: "y"})
    check_figure_files(paths, tmp_path)


def test_snapshot_times_beyond_run_are_dropped() -> None:
    fig = fig4_snapshots(make_record(T=5.0))
    titles = [ax.get_title() for ax in fig.axes if ax.get_visible()]
    assert len(titles) == 2
    assert titles[0] == "t = 0.00 s"
    assert abs(float(titles[1].split()[2]) - 3.0) < 0.05


def test_caption_is_drawn() -> None:
    fig = fig4_snapshots(make_record(), caption="claim NOT reproduced")
    assert any("claim NOT reproduced" in text.get_text() for text in fig.texts)


def test_unknown_scenario_raises(tmp_path: Path) -> None:
    record = make_record(B=2)
    with pytest.raises(ShapeError):
        save_figures(record, tmp_path, scenario=2)
    with pytest.raises(ShapeError):
        write_tensorboard(record, tmp_path / "tb", scenario=-1)


def test_collided_agents() -> None:
    assert collided_agents(make_record(N=4, crossing=(0, 2))) == [0, 2]
    assert collided_agents(make_record(N=4)) == []
    record = make_record(crossing=(0,))
    record.meta.pop("safety_radius")
    assert collided_agents(record) == [0]


def test_fig11_titles_reflect_collisions(tmp_path: Path) -> None:
    records = {
        "none": make_record(N=2, crossing=(0, 1)),
        "cbf": make_record(N=2, crossing=(0,)),
        "aicbf": make_record(N=2),
    }
    fig = fig11_comparison(records, caption="measured on true states")
    assert isinstance(fig, Figure)
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == ["No CBF: collides with UAV-1, UAV-2", "CBF: collides with UAV-1", "AI-CBF: no collision"]
    path = save_comparison(records, tmp_path)
    assert path == tmp_path / f"{COMPARISON_NAME}.png"
    assert_png(path)
    with pytest.raises(ConfigError):
        fig11_comparison({})


def _accumulator(log_dir: Path) -> EventAccumulator:
    acc = EventAccumulator(
        str(log_dir),
        size_guidance={"scalars": 0, "histograms": 0, "images": 0, "tensors": 0, "compressedHistograms": 0},
    )
    acc.Reload()
    return acc


def test_tensorboard_round_trip(tmp_path: Path, batched_run: tuple[SimulationRecord, dict[str, Path]]) -> None:
    record, figures = batched_run
    b = 1
    hparams = {"mode": "aicbf", "alpha": 1e-4, "seed": 3, "full_output": True, "gains": [1, 2]}
    metrics = {"summary/min_true_distance": float(record.distance[:, b].min()), "summary/collisions": 1}
    log_dir = write_tensorboard(record, tmp_path / "tb", figures=figures, scenario=b, hparams=hparams,
                                metrics=metrics)
    assert log_dir == tmp_path / "tb"
    acc = _accumulator(log_dir)
    tags = acc.Tags()
    expected = scalar_tags(4, 2)
    assert set(expected) <= set(tags["scalars"])
    assert {"tracking_error/x", "tracking_error/y", "tracking_error/norm", "qp_status", "delta", "u/1", "u/2"} <= set(
        expected
    )
    K = record.t.shape[0]
    steps = [round(1000 * t) for t in record.t.tolist()]  # simulated milliseconds
    assert len(set(steps)) == K
    for tag in expected:
        events = acc.Scalars(tag)
        assert [e.step for e in events] == steps
    delta = acc.Scalars("delta")
    relative = [e.wall_time - delta[0].wall_time for e in delta]  # TensorBoard's Relative axis: simulated seconds
    assert relative == pytest.approx((record.t - record.t[0]).tolist(), abs=1e-3)

    def value(tag: str, k: int) -> float:
        return acc.Scalars(tag)[k].value

    for k in (0, 57, K - 1):
        assert value("delta", k) == pytest.approx(float(record.delta[k, b]), rel=1e-5, abs=1e-5)
        err = float(torch.linalg.vector_norm(record.z[k, b, 0] - record.zhat[k, b, 0]))
        assert value("estimation_error/UAV-1", k) == pytest.approx(err, rel=1e-5, abs=1e-5)
        err_pos = float(torch.linalg.vector_norm(record.z[k, b, 2, :2] - record.zhat[k, b, 2, :2]))
        assert value("estimation_error_position/UAV-3", k) == pytest.approx(err_pos, rel=1e-5, abs=1e-5)
        assert value("barrier_true/UAV-2", k) == pytest.approx(float(record.h_true[k, b, 1]), rel=1e-5, abs=1e-5)
        assert value("barrier_est/UAV-4", k) == pytest.approx(float(record.h_est[k, b, 3]), rel=1e-5, abs=1e-5)
        assert value("distance/UAV-1", k) == pytest.approx(float(record.distance[k, b, 0]), rel=1e-5, abs=1e-5)
        assert value("u/2", k) == pytest.approx(float(record.u[k, b, 1]), rel=1e-5, abs=1e-5)
        ex = float(record.x[k, b, 0] - record.x_goal[b, 0])
        assert value("tracking_error/x", k) == pytest.approx(ex, rel=1e-5, abs=1e-5)
        assert value("qp_status", k) == float(record.qp_status[k, b])

    assert {f"weights/UAV-{i}" for i in range(1, 5)} <= set(tags["histograms"])
    hist = acc.Histograms("weights/UAV-2")
    assert len(hist) == record.weight_t.shape[0]
    assert hist[-1].step == round(1000 * float(record.weight_t[-1]))
    assert hist[-1].histogram_value.num == record.weights.shape[-1]

    assert {f"figures/{name}" for name in FIGURE_NAMES} <= set(tags["images"])
    image = acc.Images("figures/fig5_trajectories")[0]
    assert image.width > 100 and image.height > 100

    hparam_tags = acc.PluginTagToContent("hparams")
    assert {"_hparams_/experiment", "_hparams_/session_start_info"} <= set(hparam_tags)
    start = plugin_data_pb2.HParamsPluginData.FromString(hparam_tags["_hparams_/session_start_info"])
    hp = start.session_start_info.hparams
    assert hp["seed"].string_value == "3" and hp["full_output"].string_value == "true"  # not 3.000 and 1.000
    assert hp["alpha"].number_value == pytest.approx(1e-4) and hp["mode"].string_value == "aicbf"
    assert acc.Scalars("summary/collisions")[0].value == 1.0


def test_tensorboard_without_hparams_or_figures(tmp_path: Path) -> None:
    record = make_record(K=30, N=2)
    acc = _accumulator(write_tensorboard(record, tmp_path / "tb"))
    assert "delta" in acc.Tags()["scalars"]
    assert not acc.Tags()["images"]
    with pytest.raises(KeyError):
        acc.PluginTagToContent("hparams")


def test_tensorboard_missing_figure_raises(tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        write_tensorboard(make_record(K=20), tmp_path / "tb", figures={"fig5": tmp_path / "missing.png"})


def test_tensorboard_writes_a_long_record_without_warnings(tmp_path: Path) -> None:
    record = make_record(K=1000, N=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        written = write_tensorboard(record, tmp_path / "tb")
    assert "delta" in _accumulator(written).Tags()["scalars"]


def test_batch_figures_facet_every_scenario() -> None:
    from aicbf_torch.logging import fig5_trajectories_batch, fig_distances_batch

    record = make_record(B=3, N=2, crossing=(1,))
    record.meta["seeds"] = [5, 6, 7]
    fig = fig5_trajectories_batch(record)
    titles = [ax.get_title() for ax in fig.axes if ax.get_visible()]
    assert len(titles) == 3
    assert titles[0].startswith("scenario 0, seed 5: collides with UAV-2")
    fig = fig_distances_batch(record)
    (ax,) = fig.axes
    assert len([line for line in ax.get_lines() if line.get_label().startswith("scenario")]) == 3
    assert ax.get_title() == "3 of 3 scenarios collide: 0, 1, 2"
    assert ax.get_ylabel().endswith("[m]")


def test_live_events_are_on_disk_before_the_run_ends(tmp_path: Path) -> None:
    from aicbf_torch.logging import LiveEvents

    record = make_record(K=50, B=2, N=2)
    live = LiveEvents([tmp_path / "a", tmp_path / "b"], record.x_goal, record.position_indices, flush_every=10)
    fields = ("x", "z", "zhat", "weight_norm", "h_true", "h_est", "margin", "distance", "delta", "u", "u_nom",
              "qp_status")
    samples = {name: list(getattr(record, name)[:20].unbind(0)) for name in fields}
    live(record.t[:20].tolist(), samples)  # the closed loop's call after 20 of 50 samples
    acc = _accumulator(tmp_path / "b")
    delta = acc.Scalars("delta")
    assert len(delta) == 20
    assert delta[7].value == pytest.approx(float(record.delta[7, 1]), rel=1e-5, abs=1e-6)
    assert acc.Scalars("distance/UAV-2")[3].step == round(1000 * float(record.t[3]))
    live.finish(record)
    acc = _accumulator(tmp_path / "b")
    assert len(acc.Scalars("delta")) == 50  # the rest once, nothing twice
    assert "weights/UAV-1" in acc.Tags()["histograms"]


def test_live_events_refuse_a_bad_interval(tmp_path: Path) -> None:
    from aicbf_torch.logging import LiveEvents

    record = make_record(K=5)
    with pytest.raises(ConfigError, match="positive number of steps"):
        LiveEvents([tmp_path], record.x_goal, record.position_indices, flush_every=0)
