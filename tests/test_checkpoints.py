"""Observer checkpoints: exact round trips, warm starts, refusal of damaged or hostile files, atomic saves."""

from __future__ import annotations

import json
import math
import os
import pickle
import re
import warnings
from pathlib import Path

import pytest
import safetensors.torch
import torch
from torch import nn

import aicbf_torch
from aicbf_torch.checkpoints import (
    FORMAT_VERSION,
    CheckpointInfo,
    load_into,
    load_observer,
    read_checkpoint_info,
    read_container,
    save_observer,
)
from aicbf_torch.checkpoints.format import metadata_digest
from aicbf_torch.exceptions import CheckpointError
from aicbf_torch.laws import LawConfig
from aicbf_torch.observers import FULL_STATE_C, POSITIONS_C, ObserverConfig
from aicbf_torch.observers.approximators import EnsembleMLP, LinearInW, StackedModule
from aicbf_torch.observers.bank import ObserverBank
from aicbf_torch.scenarios import get_scenario
from aicbf_torch.training import simulate_from_checkpoint, train_observer, warm_start_bank

ROOT = Path(__file__).resolve().parent.parent
DT = 0.01


@pytest.fixture(autouse=True)
def _quiet_output_warning():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(output|column rank|measured|hides).*")
        yield


def make_bank(network: str = "linear_in_w", B: int = 2, N: int = 3, full: bool = False, seed: int = 1,
              **options) -> ObserverBank:
    """A bank with random non-zero weights and estimates (deterministic in ``seed``)."""
    cfg = ObserverConfig(C=[r[:] for r in (FULL_STATE_C if full else POSITIONS_C)], network=network,
                         input_offset=[11.0, 6.5, 0.0, 0.0], input_scale=[3.0, 3.5, 1.5, 1.5], **options)
    bank = cfg.build(B, N)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in bank.approximator.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=gen, dtype=p.dtype))
        bank.zhat.copy_(torch.randn(bank.zhat.shape, generator=gen, dtype=torch.float64) + 8.0)
    return bank


def tiny_checkpoint(path: Path) -> Path:
    bank = make_bank(B=1, N=1, width=3)
    return save_observer(bank, path, law_config=LawConfig(), provenance={"scenario": "unit"})


def reseal(src: Path, dst: Path, edit) -> None:
    """Rewrite ``src`` to ``dst`` with ``edit(metadata: dict[str, dict|str], tensors)`` applied, checksum redone."""
    tensors, metadata = read_container(src)
    sections = {k: (json.loads(v) if k not in ("format", "format_version", "metadata_sha256") else v)
                for k, v in metadata.items()}
    edit(sections, tensors)
    out = {k: (v if isinstance(v, str) else json.dumps(v)) for k, v in sections.items()}
    out["metadata_sha256"] = metadata_digest(out)
    dst.write_bytes(safetensors.torch.save(tensors, metadata=out))


# -- round trips --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "network, options, law",
    [
        ("linear_in_w", {"width": 16}, LawConfig(name="paper", alpha=5.0)),
        ("linear_in_w", {"width": 16}, LawConfig(name="static", alpha=2.0, rho=0.1)),
        ("mlp", {"width": 8, "depth": 2}, LawConfig(name="paper", alpha=3.0, delta_th=1e-6, max_iters=3)),
    ],
)
def test_save_load_bitwise_outputs_and_law_steps(tmp_path, network, options, law):
    bank = make_bank(network, full=(law.name == "paper"), **options)
    path = save_observer(bank, tmp_path / "obs.safetensors", law_config=law)
    loaded, info = load_observer(path)

    assert type(loaded.approximator) is type(bank.approximator)
    assert info.dims == (2, 3, 4, bank.output_dim) and info.format_version == FORMAT_VERSION
    assert info.architecture == json.loads(json.dumps(bank.approximator.architecture()))
    for name, t in bank.state_dict().items():
        assert torch.equal(t, loaded.state_dict()[name]), name
        assert t.dtype == loaded.state_dict()[name].dtype == torch.float64

    gen = torch.Generator().manual_seed(7)
    y = torch.randn(2, 3, bank.output_dim, generator=gen, dtype=torch.float64) + 8.0
    assert torch.equal(bank.rates(bank.zhat, y), loaded.rates(loaded.zhat, y))
    assert torch.equal(bank.approximator(bank.zhat), loaded.approximator(loaded.zhat))

    assert info.law_config() == law
    law_a, _ = law.build(bank, DT)
    law_b, _ = info.law_config().build(loaded, DT)
    for _ in range(5):
        y_dot = torch.randn(y.shape, generator=gen, dtype=torch.float64)
        ra, rb = law_a.step(y=y, y_dot=y_dot), law_b.step(y=y, y_dot=y_dot)
        assert torch.equal(ra.objective_after, rb.objective_after)
        for pa, pb in zip(bank.approximator.parameters(), loaded.approximator.parameters(), strict=True):
            assert torch.equal(pa, pb)
        with torch.no_grad():
            for b in (bank, loaded):
                b.zhat.add_(DT * b.rates(b.zhat, y))
    assert not torch.equal(next(bank.approximator.parameters()), next(make_bank(network, **options)
                                                                       .approximator.parameters()))


def test_user_module_needs_the_module(tmp_path):
    class Net(nn.Module):
        def __init__(self, width: int = 5) -> None:
            super().__init__()
            self.inner = nn.Linear(4, width, dtype=torch.float64)
            self.outer = nn.Linear(width, 4, dtype=torch.float64)

        def forward(self, z):
            return self.outer(torch.tanh(self.inner(z)))

    torch.manual_seed(0)
    bank = ObserverBank(ObserverConfig().A, FULL_STATE_C, StackedModule(Net(), 1, 2, 4), poles=[-3, -3.5, -4, -4.5])
    path = save_observer(bank, tmp_path / "user.safetensors")
    with pytest.raises(CheckpointError, match="module="):
        load_observer(path)
    with pytest.raises(CheckpointError, match=r"parameter inner.weight: checkpoint \[5, 4\], module \[6, 4\]"):
        load_observer(path, module=Net(width=6))
    loaded, info = load_observer(path, module=Net())
    assert info.architecture["network"] == "user_module"
    z = torch.randn(1, 2, 4, dtype=torch.float64)
    assert torch.equal(bank.approximator(z), loaded.approximator(z))


def test_load_into_mismatch_lists_every_difference(tmp_path):
    path = save_observer(make_bank(width=32), tmp_path / "w32.safetensors")
    other = make_bank(width=16, activation="relu", feature_scale=2.0)
    with pytest.raises(CheckpointError) as err:
        load_into(other, path)
    msg = str(err.value)
    for part in ("width: checkpoint 32, module 16", "activation: checkpoint tanh, module relu",
                 "feature_scale: checkpoint 1.0, module 2.0", "w32.safetensors"):
        assert part in msg
    with pytest.raises(CheckpointError, match="network: checkpoint linear_in_w, module mlp"):
        load_into(make_bank("mlp", width=32), path)
    with pytest.raises(CheckpointError, match=r"output_dim p: checkpoint 2, module 4.*C: checkpoint shape"):
        load_into(make_bank(width=32, full=True), path)
    same = make_bank(width=32, seed=5)
    load_into(same, path)
    assert torch.equal(same.approximator.W, make_bank(width=32).approximator.W)


def test_select_one_observer_and_broadcast(tmp_path):
    bank = make_bank("mlp", B=3, N=4, width=6)
    path = save_observer(bank, tmp_path / "one.safetensors", scenario=2, agents=[1, 3])
    info = read_checkpoint_info(path)
    assert info.dims[:2] == (1, 2) and info.provenance["selection"]["agents"] == [1, 3]

    loaded, _ = load_observer(path)
    for p, q in zip(bank.approximator.parameters(), loaded.approximator.parameters(), strict=True):
        assert torch.equal(p[2:3, [1, 3]], q)
    wide, _ = load_observer(path, batch=5)
    assert wide.batch == 5
    for p, q in zip(loaded.approximator.parameters(), wide.approximator.parameters(), strict=True):
        assert torch.equal(q, p.expand_as(q))
    with pytest.raises(CheckpointError, match="n_agents = 2; it broadcasts only from 1"):
        load_observer(path, n_agents=4)

    single = save_observer(bank, tmp_path / "single.safetensors", scenario=0, agents=1)
    target = make_bank("mlp", B=2, N=4, width=6, seed=9)
    load_into(target, single)
    assert torch.equal(target.approximator.weights[0], bank.approximator.weights[0][0:1, 1:2].expand(2, 4, -1, -1))
    with pytest.raises(CheckpointError, match=r"batch B: checkpoint 3, module 2 \(only 1 broadcasts\)"):
        load_into(target, save_observer(bank, tmp_path / "all.safetensors"))


def test_dtype_and_device_options(tmp_path):
    path = save_observer(make_bank(), tmp_path / "x.safetensors")
    bank32, _ = load_observer(path, dtype=torch.float32, map_location="cpu")
    assert bank32.approximator.W.dtype == torch.float32 and bank32.zhat.dtype == torch.float32
    with pytest.raises(aicbf_torch.exceptions.ConfigError, match="floating torch dtype"):
        load_observer(path, dtype=torch.int64)


# -- warm start -----------------------------------------------------------------------------------------
def _rms_first_second(result) -> float:
    rec = result.record
    sel = rec.t <= 1.0 + 1e-9
    return float((rec.z[sel] - rec.zhat[sel]).square().sum(-1).mean().sqrt())


def test_warm_start_starts_from_the_trained_weights(tmp_path):
    path = tmp_path / "trained.safetensors"
    summary = train_observer("paper/full-output", path, overrides={"T": 3.0})
    assert summary["checkpoint"] == str(path)
    info = read_checkpoint_info(path)
    prov = info.provenance
    assert prov["scenario"] == "paper/full-output" and prov["steps"] == 300 and prov["seed"] == 0
    assert prov["package_version"] == aicbf_torch.__version__
    assert prov["git_commit"] is None or len(prov["git_commit"]) == 40
    assert prov["final_metrics"][0]["est_error_rms"] == json.loads(json.dumps(summary["est_error_rms"]))
    assert info.law["dt"] == DT and info.law_config() == get_scenario("paper/full-output").law

    cfg = get_scenario("paper/full-output", T=1.0)
    from aicbf_torch.sim.closed_loop import simulate

    trained, _ = load_observer(path)
    start = warm_start_bank(cfg, path)
    assert torch.equal(start.approximator.W, trained.approximator.W) and bool(start.approximator.W.abs().sum() > 0)
    warm = simulate_from_checkpoint(cfg, path)
    assert warm.summary == simulate_from_checkpoint(cfg, path).summary | {"wall_time_s": warm.summary["wall_time_s"]}
    # measured and documented in checkpoints/README.md, not asserted: with the observers' model centred at
    # their initial estimates a cold start is already close, and a warm start does not lower the error
    assert math.isfinite(_rms_first_second(warm)) and math.isfinite(_rms_first_second(simulate(cfg)))

    wide = get_scenario("paper/full-output", T=0.05, batch=2)
    bank = warm_start_bank(wide, path)
    assert bank.batch == 2 and torch.equal(bank.approximator.W[1], bank.approximator.W[0])
    with pytest.raises(CheckpointError, match="output_dim p: checkpoint 4, module 2"):
        warm_start_bank(get_scenario("paper", T=0.05), path)


# -- damaged and hostile files ------------------------------------------------------------------------------
def test_truncated_files_are_refused(tmp_path):
    good = tiny_checkpoint(tmp_path / "good.safetensors")
    data = good.read_bytes()
    bad = tmp_path / "bad.safetensors"
    for n in sorted({0, 1, 7, 8, 9, 50, len(data) // 2, len(data) - 9, len(data) - 1} | set(range(0, len(data), 97))):
        bad.write_bytes(data[:n])
        with pytest.raises(CheckpointError, match="bad.safetensors"):
            load_observer(bad)


def test_every_single_bit_flip_is_refused(tmp_path):
    good = tiny_checkpoint(tmp_path / "good.safetensors")
    data = bytearray(good.read_bytes())
    bad = tmp_path / "flipped.safetensors"
    accepted = []
    for i in range(len(data)):
        flipped = bytearray(data)
        flipped[i] ^= 1 << (i % 8)
        bad.write_bytes(bytes(flipped))
        try:
            read_checkpoint_info(bad)
        except CheckpointError as exc:
            assert "flipped.safetensors" in str(exc)
        else:
            accepted.append(i)
    assert not accepted, f"bit flips at bytes {accepted[:10]} were not detected"
    flipped = bytearray(data)
    flipped[-3] ^= 0x10
    bad.write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="SHA-256 checksum of tensor .* does not match"):
        load_observer(bad)


class _Payload:
    """Unpickling this creates the marker file (what a hostile checkpoint could do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("writer", ["pickle", "torch.save"])
def test_pickle_payload_is_refused_and_never_runs(tmp_path, writer):
    probe = tmp_path / "probe"
    pickle.loads(pickle.dumps(_Payload(probe))).close()
    assert probe.exists(), "the payload must be live for the test to mean anything"

    marker = tmp_path / "marker"
    path = tmp_path / "paper.safetensors"
    with open(path, "wb") as f:
        if writer == "pickle":
            pickle.dump({"W": _Payload(marker)}, f)
        else:
            torch.save({"W": _Payload(marker)}, f)
    for load in (load_observer, read_checkpoint_info, lambda p: load_into(make_bank(), p)):
        with pytest.raises(CheckpointError, match=r"paper\.safetensors.*never unpickles"):
            load(path)
    with pytest.raises(CheckpointError):
        warm_start_bank(get_scenario("paper", T=0.05), path)
    assert not marker.exists()


def test_package_never_calls_unpickling_code():
    for source in (ROOT / "aicbf_torch" / "checkpoints").glob("*.py"):
        text = source.read_text()
        assert not re.search(r"(?<!safetensors\.)torch\.load\b", text), source.name
        for word in ("import pickle", "pickle.load", "weights_only", "load_file(", "torch.serialization"):
            assert word not in text, (source.name, word)


def _drop_width(sections, tensors):
    sections["architecture"]["width"] = 2


def _dims_n3(sections, tensors):
    sections["dims"]["state_dim"] = 3


def _system_a_3x3(sections, tensors):
    sections["system"]["A"] = [row[:3] for row in sections["system"]["A"][:3]]


def _shape_declared_wrong(sections, tensors):
    sections["shapes"]["approximator.W"] = [1, 1, 4, 3]


def _tensor_reshaped(sections, tensors):
    tensors["approximator.W"] = tensors["approximator.W"].reshape(1, 1, 4, 3).contiguous()
    sections["shapes"]["approximator.W"] = [1, 1, 4, 3]


def _tensor_missing(sections, tensors):
    del tensors["approximator.V"]
    for key in ("shapes", "dtypes", "checksums"):
        del sections[key]["approximator.V"]


def _zhat_wrong(sections, tensors):
    sections["dims"]["n_agents"] = 2


@pytest.mark.parametrize(
    "edit, expected",
    [
        (_drop_width, r"tensor 'approximator\.(V|W|b)'.*checkpoint shape .*module shape"),
        (_dims_n3, r"wrong shapes.*tensor 'A' has shape \(4, 4\), dims say \(3, 3\)"),
        (_system_a_3x3, r"wrong shapes.*system A in the metadata has shape \[3, 3\]"),
        (_shape_declared_wrong, r"tensor 'approximator\.W' has shape \(1, 1, 3, 4\) but the metadata declares"),
        (_tensor_reshaped, r"tensor 'approximator\.W': checkpoint shape \(1, 1, 4, 3\), module shape \(1, 1, 3, 4\)"),
        (_tensor_missing, r"tensor 'approximator\.V' is missing"),
        (_zhat_wrong, r"tensor 'zhat' has shape \(1, 1, 4\), dims say \(1, 2, 4\)"),
    ],
)
def test_metadata_with_wrong_shapes_is_refused(tmp_path, edit, expected):
    good = tiny_checkpoint(tmp_path / "good.safetensors")
    bad = tmp_path / "bad.safetensors"

    def fix_checksums(sections, tensors):
        edit(sections, tensors)
        from aicbf_torch.checkpoints import tensor_sha256

        sections["checksums"] = {k: tensor_sha256(t) for k, t in tensors.items()}

    reseal(good, bad, fix_checksums)
    with pytest.raises(CheckpointError, match=expected):
        load_observer(bad)


def test_unknown_versions_foreign_files_and_edited_metadata_are_refused(tmp_path):
    good = tiny_checkpoint(tmp_path / "good.safetensors")
    future = tmp_path / "future.safetensors"
    reseal(good, future, lambda s, t: s.update(format_version="2"))
    with pytest.raises(CheckpointError, match=r"future\.safetensors.*format version '2'.*upgrade aicbf-torch"):
        load_observer(future)

    foreign = tmp_path / "foreign.safetensors"
    safetensors.torch.save_file({"w": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match="without aicbf-torch observer metadata"):
        load_observer(foreign)

    tensors, metadata = read_container(good)
    law = json.loads(metadata["law"])
    law["alpha"] = 500.0
    edited = tmp_path / "edited.safetensors"
    edited.write_bytes(safetensors.torch.save(tensors, metadata=dict(metadata, law=json.dumps(law))))
    with pytest.raises(CheckpointError, match="metadata checksum does not match"):
        load_observer(edited)

    with pytest.raises(CheckpointError, match="does not exist"):
        load_observer(tmp_path / "missing.safetensors")


# -- atomic save ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("failure", ["write", "fsync", "replace", "interrupt"])
def test_failed_save_leaves_previous_checkpoint(tmp_path, monkeypatch, failure):
    path = tmp_path / "obs.safetensors"
    old = make_bank(seed=1)
    save_observer(old, path, provenance={"scenario": "old"})
    before = path.read_bytes()

    real_write = os.write

    def half_write(fd, data):
        real_write(fd, bytes(data[: len(data) // 2]))
        raise OSError(28, "No space left on device")

    def broken(*args, **kwargs):
        raise OSError(5, "Input/output error")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    target, replacement = {
        "write": ("write", half_write),
        "fsync": ("fsync", broken),
        "replace": ("replace", broken),
        "interrupt": ("replace", interrupted),
    }[failure]
    monkeypatch.setattr(os, target, replacement)
    expected = KeyboardInterrupt if failure == "interrupt" else CheckpointError
    with pytest.raises(expected) as err:
        save_observer(make_bank(seed=2), path, provenance={"scenario": "new"})
    monkeypatch.undo()
    if expected is CheckpointError:
        assert "previous file there is unchanged" in str(err.value) and "obs.safetensors" in str(err.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["obs.safetensors"]
    assert path.read_bytes() == before
    loaded, info = load_observer(path)
    assert info.provenance["scenario"] == "old"
    assert torch.equal(loaded.approximator.W, old.approximator.W)


def test_save_overwrites_atomically_and_reports_info(tmp_path):
    path = tmp_path / "sub" / "obs.safetensors"
    save_observer(make_bank(seed=1), path)
    save_observer(make_bank(seed=2), path, provenance={"note": "second"})
    info = read_checkpoint_info(path)
    assert isinstance(info, CheckpointInfo) and info.provenance["note"] == "second"
    assert set(info.checksums) == set(make_bank().state_dict())
    assert sorted(p.name for p in path.parent.iterdir()) == ["obs.safetensors"]
    with pytest.raises(CheckpointError, match="is a directory"):
        save_observer(make_bank(), tmp_path)


# -- shipped files ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scenario", ["paper", "paper/full-output"])
def test_shipped_checkpoints_load_and_fit_their_scenario(scenario):
    path = ROOT / "checkpoints" / (scenario.replace("/", "-") + ".safetensors")
    if not path.exists():
        pytest.skip(f"{path} not generated")
    assert path.stat().st_size < 200_000
    info = read_checkpoint_info(path)
    assert info.provenance["scenario"] == scenario
    bank = warm_start_bank(get_scenario(scenario, T=0.05), path)
    assert isinstance(bank.approximator, (LinearInW, EnsembleMLP))
    assert float(bank.weight_norms().min()) > 0
    assert path.name in (ROOT / "checkpoints" / "README.md").read_text()


def test_a_warm_started_run_records_its_checkpoint(tmp_path, capsys):
    from aicbf_torch.cli import main

    out = tmp_path / "run"
    assert main(["run", "paper/full-output", "--T", "0.05", "--observer-checkpoint", "paper-full-output", "--out",
                 str(out), "--no-figures", "--no-tensorboard", "--quiet"]) == 0
    shipped = read_checkpoint_info("paper-full-output")
    recorded = json.loads((out / "summary.json").read_text())["observer_checkpoint"]
    assert recorded["path"] == shipped.path and recorded["trained_on"] == shipped.provenance["scenario"]
    assert re.fullmatch(r"[0-9a-f]{64}", recorded["weights_sha256"])
    assert f"warm-started from {shipped.path}" in capsys.readouterr().out
    cold = tmp_path / "cold"
    assert main(["run", "paper/full-output", "--T", "0.05", "--out", str(cold), "--no-figures", "--no-tensorboard",
                 "--quiet"]) == 0
    assert json.loads((cold / "summary.json").read_text())["observer_checkpoint"] is None
