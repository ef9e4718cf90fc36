"""``aicbf checkpoint inspect`` and ``export``: what a checkpoint holds, and its observer outside the toolkit."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from aicbf_torch import get_scenario, save_observer
from aicbf_torch.checkpoints import describe_checkpoint, export_observer, load_observer
from aicbf_torch.checkpoints.export import example_inputs
from aicbf_torch.cli import main
from aicbf_torch.exceptions import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "checkpoints" / "paper.safetensors"
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("aicbf: error: "), err
    return err[0]


def test_inspect_text_names_what_the_file_holds(capsys):
    assert main(["checkpoint", "inspect", str(SHIPPED)]) == 0
    out = capsys.readouterr().out
    digest = hashlib.sha256(SHIPPED.read_bytes()).hexdigest()
    for expected in (digest, "linear_in_w", "activation=tanh", "width=32", "version 1", "scenario=paper",
                     "alpha=5.0", "approximator.W", "(1, 4, 32, 4)", "float64", "p=2"):
        assert expected in out, expected


def test_inspect_json_matches_the_tensors_and_reads_no_pickle(capsys, monkeypatch):
    import pickle

    def refuse(*args, **kwargs):
        raise AssertionError("inspect unpickled something")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    assert main(["checkpoint", "inspect", str(SHIPPED), "--json"]) == 0
    desc = json.loads(capsys.readouterr().out)
    tensors = load_file(str(SHIPPED))
    assert {k: v["shape"] for k, v in desc["tensors"].items()} == {k: list(t.shape) for k, t in tensors.items()}
    assert desc["sha256"] == hashlib.sha256(SHIPPED.read_bytes()).hexdigest()
    assert desc["dims"] == {"batch": 1, "n_agents": 4, "state_dim": 4, "output_dim": 2}
    assert desc["law"]["name"] == "paper" and desc["scenario"]["scenario"] == "paper"
    assert desc["format_version"] == 1


def test_inspect_of_a_user_mlp_shows_its_depth_and_parameters(tmp_path):
    cfg = get_scenario("paper/full-output", T=0.05, **{"observer.network": "mlp", "observer.depth": 2,
                                                      "observer.width": 8, "observer.activation": "sin"})
    path = save_observer(cfg.build_observers(), tmp_path / "mlp.safetensors", law_config=cfg.law)
    desc = describe_checkpoint(path)
    assert desc["architecture"]["depth"] == 2 and desc["architecture"]["activation"] == "sin"
    assert desc["law"]["alpha"] == cfg.law.alpha
    assert all(t["nonfinite"] == 0 for t in desc["tensors"].values())


def test_inspect_of_a_damaged_file_is_one_error_line(tmp_path, capsys):
    bad = tmp_path / "bad.safetensors"
    data = bytearray(SHIPPED.read_bytes())
    data[-3] ^= 0xFF
    bad.write_bytes(bytes(data))
    assert main(["checkpoint", "inspect", str(bad)]) == 2
    assert "checksum" in _one_error_line(capsys)
    assert main(["checkpoint", "inspect", str(tmp_path / "missing.safetensors")]) == 2
    assert "does not exist" in _one_error_line(capsys)


def _user_bank():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Softplus(), torch.nn.Linear(16, 4)).double()
    bank = get_scenario("paper/full-output", T=0.05).build_observers(module=net)
    with torch.no_grad():
        for p in bank.approximator.parameters():
            p.add_(0.1 * torch.randn_like(p))  # trained-looking, nonzero weights
    return bank


def _banks():
    yield "shipped", load_observer(SHIPPED)[0]
    yield "user_mlp", _user_bank()


def test_exported_programs_equal_the_rates_without_aicbf_torch(tmp_path):
    """The shipped checkpoint's observer and a user MLP observer, loaded in a process without aicbf_torch."""
    io, expected = {}, {}
    for which, bank in _banks():
        out = tmp_path / f"{which}.pt2"
        sig = export_observer(bank, out, "torch-export")
        assert [name for name, _, _ in sig.inputs] == ["zhat", "y"]
        zhat, y = example_inputs(bank, torch.Generator().manual_seed(3))
        expected[which] = bank.rates(zhat, y).detach()
        assert float(expected[which].abs().max()) > 0
        io |= {f"{which}.zhat": zhat, f"{which}.y": y, f"{which}.expected": expected[which]}
    save_file(io, str(tmp_path / "io.safetensors"))
    script = textwrap.dedent(f"""
        import json, sys, torch
        from safetensors.torch import load_file
        io = load_file({str(tmp_path / "io.safetensors")!r})
        errors = {{}}
        for which in {sorted(expected)!r}:
            rates = torch.export.load(f"{{which}}.pt2").module()
            got = rates(io[which + ".zhat"], io[which + ".y"])
            assert got.shape == io[which + ".expected"].shape and got.dtype == torch.float64
            errors[which] = float((got - io[which + ".expected"]).abs().max())
        assert not any(m.startswith("aicbf_torch") for m in sys.modules), "the program imported aicbf_torch"
        print(json.dumps(errors))
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600,
                          cwd=tmp_path, env={"PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr
    errors = json.loads(done.stdout.strip().splitlines()[-1])
    assert set(errors) == {"shipped", "user_mlp"}
    for which, err in errors.items():
        assert err <= 1e-12 * max(1.0, float(expected[which].abs().max())), which


@pytest.mark.parametrize("which", ["shipped", "user_mlp"])
def test_onnx_export_equals_the_rates(which, tmp_path):
    pytest.importorskip("onnxscript", reason="ONNX export needs the export extra (onnx, onnxscript)")
    from onnx.reference import ReferenceEvaluator

    bank = dict(_banks())[which]
    out = tmp_path / "rates.onnx"
    export_observer(bank, out, "onnx")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rates.onnx"]  # one file: no external .data beside it
    zhat, y = example_inputs(bank, torch.Generator().manual_seed(4))
    expected = bank.rates(zhat, y).detach().numpy()
    got = ReferenceEvaluator(str(out)).run(None, {"zhat": zhat.numpy(), "y": y.numpy()})[0]
    assert got.shape == expected.shape
    assert abs(got - expected).max() <= 1e-12 * max(1.0, abs(expected).max())


def test_export_command_writes_and_describes_the_program(tmp_path, capsys):
    out = tmp_path / "paper.pt2"
    assert main(["checkpoint", "export", "paper", "--format", "torch-export", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "zhat (1, 4, 4) float64" in text and "y (1, 4, 2) float64" in text and "zhat_dot" in text
    extra = {"signature.json": ""}
    program = torch.export.load(out, extra_files=extra)
    assert json.loads(extra["signature.json"])["output"][1] == [1, 4, 4]
    bank, _ = load_observer("paper")
    zhat, y = example_inputs(bank)
    assert torch.allclose(program.module()(zhat, y), bank.rates(zhat, y), rtol=0, atol=1e-12)


def test_export_refuses_an_unknown_format_and_a_user_network_on_the_command_line(tmp_path, capsys):
    with pytest.raises(ConfigError, match="torch-export, onnx"):
        export_observer(load_observer(SHIPPED)[0], tmp_path / "x", "tflite")
    path = save_observer(_user_bank(), tmp_path / "user.safetensors")
    assert main(["checkpoint", "export", str(path), "--out", str(tmp_path / "u.pt2")]) == 2
    assert "module=MyNet" in _one_error_line(capsys)
    assert not (tmp_path / "u.pt2").exists()
