"""Bad input on the command line: one ``aicbf: error:`` line and exit code 2, never a traceback or lost data."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from aicbf_torch import get_scenario
from aicbf_torch.cli import main
from aicbf_torch.exceptions import ConfigError
from aicbf_torch.sweeps.spec import parse_sweep

REPO = Path(__file__).resolve().parents[1]
FAST = ["--T", "0.05", "--no-figures", "--no-tensorboard", "--quiet"]
LIMITED_MEMORY = 4 * 10**9


@pytest.fixture
def limited_memory(monkeypatch):
    """Pretend 4 GB are available, so the memory estimates refuse the same runs on every machine."""
    monkeypatch.setattr("aicbf_torch.resources.available_memory", lambda: LIMITED_MEMORY)


@pytest.fixture
def no_simulation(monkeypatch):
    """Fail a test that reaches a simulation: every case here must be refused before one starts."""

    def refuse(*args, **kwargs):
        raise AssertionError("a simulation started although the input was bad")

    monkeypatch.setattr("aicbf_torch.experiment.run_experiment", refuse)
    monkeypatch.setattr("aicbf_torch.experiment.compare_modes", refuse)
    monkeypatch.setattr("aicbf_torch.montecarlo.run_montecarlo", refuse)
    monkeypatch.setattr("aicbf_torch.sweeps.runner.run_sweep", refuse)


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("aicbf: error: "), err
    assert "Traceback" not in err
    return lines[0]


def write_sweep(path: Path, name: str = "s", axes: str = 'activation = ["tanh"]') -> Path:
    path.write_text(f'[sweep]\nname = "{name}"\nscenario = "paper"\n[base]\nT = 0.05\n[axes]\n{axes}\n')
    return path


BAD_RUN_OPTIONS = [
    (["--T", "inf"], "numbers must be finite"),
    (["--T", "nan"], "numbers must be finite"),
    (["--T", "-1"], "T must be > 0"),
    (["--batch", "100000000"], "--record-every"),
    (["--set", "observer.width=100000000"], "observer.width"),
    (["--set", "device=cuda"], "torch.cuda.is_available() is False"),
    (["--set", "device=nonsense"], "not a torch device name"),
    (["--set", "law.alpha.x=1"], "law.alpha takes a number"),
    (["--set", "x0=5"], "takes a list of numbers, got 5"),
    (["--set", 'x0=["a","b","c","d"]'], "takes a list of numbers"),
    (["--set", "x0=[1,2]"], "has 4 states"),
    (["--set", "law.alpha=Infinity"], "'law.alpha' takes a number, got inf (numbers must be finite)"),
    (["--set", "law.alpha"], "--set expects key=value"),
    (["--set", "observer.width=" + "9" * 400], "observer.width=1e399"),
    (["--set", "law.alpha=" + "9" * 400], "numbers must be finite"),
]


@pytest.mark.parametrize("command", ["run", "compare"])
@pytest.mark.parametrize(("options", "message"), BAD_RUN_OPTIONS, ids=[" ".join(o) for o, _ in BAD_RUN_OPTIONS])
def test_bad_run_options_give_one_error_line(command, options, message, tmp_path, capsys, limited_memory,
                                             no_simulation):
    if command == "compare" and "--batch" in options:
        pytest.skip("compare has no --batch")
    out = tmp_path / "out"
    assert main([command, "paper", *FAST, "--out", str(out), *options]) == 2
    assert message in one_error_line(capsys)
    assert not out.exists()


def test_cuda_refused_only_without_cuda():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    from aicbf_torch.resources import check_device

    with pytest.raises(ConfigError, match="device=cpu"):
        check_device(get_scenario("paper", device="cuda"))


def test_memory_estimate_names_its_parts_and_the_fix(limited_memory):
    from aicbf_torch.resources import check_memory, estimate_run_bytes

    assert estimate_run_bytes(get_scenario("paper", batch=10**8)).total > 10**12
    assert estimate_run_bytes(get_scenario("paper")).total < 10**8
    with pytest.raises(ConfigError, match=r"needs about .* TB of memory .* 4 GB is available; record less often"):
        check_memory(get_scenario("paper", batch=10**8))
    check_memory(get_scenario("paper"))


def _read_only_dir(tmp_path: Path) -> Path:
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        probe = tempfile.mkdtemp(dir=folder)
    except OSError:
        return folder
    os.rmdir(probe)
    folder.chmod(0o700)
    pytest.skip("this user (root?) can write into a read-only folder, so the case cannot be made to fail")


def _link(tmp: Path, target: str) -> Path:
    path = tmp / "link"
    path.symlink_to(target)
    return path


OUT_CASES = {
    "empty": (lambda tmp: "", "--out is empty"),
    "a dangling link": (lambda tmp: _link(tmp, str(tmp / "nowhere")), "symbolic link to a path that does not exist"),
    "under a dangling link": (lambda tmp: _link(tmp, str(tmp / "nowhere")) / "sub",
                              "symbolic link to a path that does not exist"),
    "under a looping link": (lambda tmp: _link(tmp, "link") / "sub", "symbolic link that loops"),
    "a file": (lambda tmp: _file(tmp), "is a file, not a folder"),
    "under a file": (lambda tmp: _file(tmp) / "sub", "lies under the file"),
    "proc": (lambda tmp: "/proc/x", "cannot write in /proc"),
    "read-only": (lambda tmp: _read_only_dir(tmp) / "sub", "cannot write in"),
}


def _file(tmp: Path) -> Path:
    path = tmp / "a-file"
    path.write_text("x")
    return path


def _command(command: str, out: str, tmp: Path) -> list[str]:
    if command == "ablate":
        return ["ablate", str(write_sweep(tmp / "s.toml")), "--out", out, "--quiet"]
    if command == "montecarlo":
        return ["montecarlo", "random", "--seeds", "0:1", "--modes", "aicbf", "--T", "0.05", "--quiet", "--out", out]
    return [command, "paper", *FAST, "--out", out]


@pytest.mark.parametrize("command", ["run", "compare", "ablate", "montecarlo"])
@pytest.mark.parametrize("case", list(OUT_CASES))
def test_bad_out_is_refused_before_the_simulation(command, case, tmp_path, capsys, no_simulation):
    make, message = OUT_CASES[case]
    out = str(make(tmp_path))
    try:
        assert main(_command(command, out, tmp_path)) == 2
        assert message in one_error_line(capsys)
    finally:
        (tmp_path / "ro").exists() and (tmp_path / "ro").chmod(0o700)


def _earlier_run(folder: Path) -> None:
    (folder / "tb").mkdir(parents=True)
    (folder / "tb" / "events.out.tfevents.1").write_bytes(b"old")
    (folder / "summary.json").write_text('{"T": 0.05}')
    (folder / "fig4_snapshots.png").write_bytes(b"old")


@pytest.mark.parametrize("command", ["run", "compare"])
def test_a_non_empty_run_folder_is_refused_without_overwrite(command, tmp_path, capsys, no_simulation):
    out = tmp_path / "D"
    _earlier_run(out)
    assert main([command, "paper", *FAST, "--out", str(out)]) == 2
    line = one_error_line(capsys)
    assert "--overwrite" in line and "summary.json" in line
    assert sorted(p.name for p in out.iterdir()) == ["fig4_snapshots.png", "summary.json", "tb"]


def test_overwrite_replaces_the_run_folder_whole(tmp_path, monkeypatch, capsys):
    out = tmp_path / "D"
    _earlier_run(out)
    outside = tmp_path / "keep.txt"
    outside.write_text("not in the run folder")
    (out / "link").symlink_to(outside)
    seen = {}

    class Result:
        summary = dict.fromkeys(("scenario", "mode", "goal_error", "reached_goal", "min_true_distance", "collisions",
                                 "min_true_h", "min_est_h", "margin_validity", "qp_failures", "cbf_relaxed_steps",
                                 "wall_time_s"), 0) | {"collisions": [], "collided_with": []}

    def fake_run(cfg, folder, **kwargs):
        seen["entries"] = sorted(p.name for p in Path(folder).iterdir())
        (Path(folder) / "summary.json").write_text(json.dumps({"T": cfg.T}))
        return Result()

    monkeypatch.setattr("aicbf_torch.experiment.run_experiment", fake_run)
    assert main(["run", "paper", "--T", "0.1", "--no-figures", "--quiet", "--out", str(out), "--overwrite"]) == 0
    assert seen["entries"] == ["INCOMPLETE"]  # only the marker of the run under way: the old files are gone
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    assert json.loads((out / "summary.json").read_text()) == {"T": 0.1}
    assert outside.read_text() == "not in the run folder"


def test_overwrite_refuses_to_clear_the_current_folder(tmp_path, monkeypatch, capsys, no_simulation):
    _earlier_run(tmp_path / "D")
    monkeypatch.chdir(tmp_path / "D")
    assert main(["run", "paper", *FAST, "--out", ".", "--overwrite"]) == 2
    assert "holds the current folder" in one_error_line(capsys)
    assert (tmp_path / "D" / "summary.json").exists()


def _sweep_folder(folder: Path, name: str) -> None:
    folder.mkdir(parents=True)
    (folder / "sweep.json").write_text(json.dumps({"name": name, "scenario": "paper"}))
    (folder / "results.jsonl").write_text(json.dumps({"run_id": "r0", "sweep": name, "status": "ok"}) + "\n")


def test_ablate_resumes_the_same_sweep_and_refuses_another(tmp_path, monkeypatch, capsys):
    from aicbf_torch.sweeps.cli import sweep_owner
    from aicbf_torch.sweeps.spec import load_sweep

    sweep_file = write_sweep(tmp_path / "s.toml", name="s")
    sweep = load_sweep(sweep_file)
    same, other, foreign = tmp_path / "same", tmp_path / "other", tmp_path / "foreign"
    _sweep_folder(same, "s")
    _sweep_folder(other, "another")
    _earlier_run(foreign)
    assert sweep_owner(sweep)(same) is None
    assert "the sweep 'another'" in sweep_owner(sweep)(other)
    assert "not a sweep's" in sweep_owner(sweep)(foreign)

    calls = []
    monkeypatch.setattr("aicbf_torch.sweeps.runner.run_sweep",
                        lambda sweep, out, **kw: calls.append(out) or _Outcome(out))
    assert main(["ablate", str(sweep_file), "--out", str(same), "--quiet"]) == 0
    assert calls == [same] and (same / "results.jsonl").exists()
    capsys.readouterr()
    for folder in (other, foreign):
        assert main(["ablate", str(sweep_file), "--out", str(folder), "--quiet"]) == 2
        assert "--overwrite" in one_error_line(capsys)
    assert main(["ablate", str(sweep_file), "--out", str(other), "--quiet", "--overwrite"]) == 0
    assert list(other.iterdir()) == []


class _Outcome:
    def __init__(self, out: Path) -> None:
        self.out_dir, self.rows, self.ran, self.skipped, self.failed = out, [], 0, 0, 0
        self.files, self.interrupted, self.pending = {}, None, 0


def _montecarlo_folder(folder: Path, family: str, T: float) -> None:
    from aicbf_torch.montecarlo.runner import MONTECARLO_DEFAULTS, run_id

    folder.mkdir(parents=True)
    row = {"run_id": run_id(family, T, dict(MONTECARLO_DEFAULTS), "aicbf", 0), "family": family, "seed": 0,
           "mode": "aicbf", "T": T, "settings": dict(MONTECARLO_DEFAULTS), "metrics": {}}
    (folder / "results.jsonl").write_text(json.dumps(row) + "\n")


def test_montecarlo_resumes_the_same_run_and_refuses_another(tmp_path, monkeypatch, capsys):
    from aicbf_torch.cli import _montecarlo_owner

    folder = tmp_path / "mc"
    _montecarlo_folder(folder, "random", 0.05)
    assert _montecarlo_owner("random", 0.05, {})(folder) is None
    assert "another run" in _montecarlo_owner("random", 0.1, {})(folder)
    assert "another run" in _montecarlo_owner("maneuver", 0.05, {})(folder)
    assert "another run" in _montecarlo_owner("random", 0.05, {"law.alpha": 2.0})(folder)

    monkeypatch.setattr("aicbf_torch.montecarlo.run_montecarlo", lambda *a, **k: [])
    monkeypatch.setattr("aicbf_torch.montecarlo.write_reports", lambda *a, **k: {"modes": {}})
    base = ["montecarlo", "random", "--seeds", "0:1", "--modes", "aicbf", "--quiet", "--out", str(folder)]
    assert main([*base, "--T", "0.05"]) == 0
    assert (folder / "results.jsonl").exists()
    capsys.readouterr()
    assert main([*base, "--T", "0.1"]) == 2
    assert "--overwrite" in one_error_line(capsys)
    assert main([*base, "--T", "0.1", "--overwrite"]) == 0
    assert not (folder / "results.jsonl").exists()


def test_a_non_utf8_sweep_file_is_named(tmp_path, capsys, no_simulation):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes('[sweep]\nname = "caf\u00e9"\n'.encode("latin-1"))
    assert main(["ablate", str(bad), "--out", str(tmp_path / "out"), "--dry-run"]) == 2
    line = one_error_line(capsys)
    assert str(bad) in line and "UTF-8" in line


def test_dry_run_builds_every_run_and_reports_every_bad_one(tmp_path, capsys, no_simulation):
    sweep_file = write_sweep(tmp_path / "x0.toml", axes='x0 = [[9.0, 3.0, 0.0, 0.0], [1, 2], [1, 2, 3]]')
    assert main(["ablate", str(sweep_file), "--out", str(tmp_path / "out"), "--dry-run"]) == 2
    line = one_error_line(capsys)
    assert "2 problem(s)" in line and "[1, 2]" in line and "[1, 2, 3]" in line and "has 4 states" in line


def test_check_runs_reports_each_run_that_does_not_build(monkeypatch):
    from aicbf_torch.exceptions import SweepError
    from aicbf_torch.sweeps.spec import check_runs

    monkeypatch.setattr("aicbf_torch.resources.available_memory", lambda: LIMITED_MEMORY)
    doc = {"sweep": {"scenario": "paper"}, "base": {"T": 0.05}, "axes": {"width": [8, 10**8]}}
    with pytest.raises(SweepError, match="observer.width=100000000"):
        parse_sweep(doc)
    monkeypatch.setattr("aicbf_torch.resources.available_memory", lambda: None)
    sweep = parse_sweep({**doc, "axes": {"width": [8, 3 * 10**6]}})
    monkeypatch.setattr("aicbf_torch.resources.available_memory", lambda: LIMITED_MEMORY)
    problems = check_runs(sweep)
    assert len(problems) == 1 and "observer.width=3000000" in problems[0]


def test_claims_update_checks_the_markers_before_the_work(tmp_path, monkeypatch, capsys):
    doc = tmp_path / "README.md"
    doc.write_text("# no markers here\n")

    def refuse():
        raise AssertionError("the claims ran before the markers were checked")

    monkeypatch.setattr("aicbf_torch.claims.run_all", refuse)
    assert main(["claims", "--update", str(doc)]) == 2
    assert "<!-- claims:start -->" in one_error_line(capsys)


def test_montecarlo_update_checks_its_markers_first(tmp_path, capsys, no_simulation):
    doc = tmp_path / "README.md"
    doc.write_text("# no markers here\n")
    assert main(["montecarlo", "random", "--seeds", "0:1", "--out", str(tmp_path / "mc"), "--update", str(doc)]) == 2
    assert "<!-- montecarlo:random:start -->" in one_error_line(capsys)
    assert not (tmp_path / "mc").exists()


def test_list_into_a_closed_pipe_exits_quietly():
    proc = subprocess.Popen([sys.executable, "-m", "aicbf_torch.cli", "list"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # like `| head` exiting before aicbf writes
    err = proc.stderr.read().decode()
    proc.wait(timeout=600)
    assert "Traceback" not in err and "BrokenPipeError" not in err and "Exception ignored" not in err
    assert proc.returncode in (0, 141)


def test_per_agent_lists_are_accepted(tmp_path, monkeypatch):
    assert get_scenario("paper", **{"external.kp": [0.6, 0.6, 0.6, 0.6]}).external.kp == [0.6] * 4
    seen = {}

    def fake_compare(cfg, out, **kwargs):
        seen["kp"] = cfg.external.kp
        return {}

    monkeypatch.setattr("aicbf_torch.experiment.compare_modes", fake_compare)
    assert main(["compare", "paper", *FAST, "--out", str(tmp_path / "c"), "--set",
                 "external.kp=[0.6,0.6,0.6,0.6]"]) == 0
    assert seen["kp"] == [0.6] * 4


def test_a_second_real_run_into_the_same_folder_is_refused_then_replaced(tmp_path, capsys):
    out = tmp_path / "D"
    assert main(["run", "paper", "--T", "0.05", "--no-figures", "--quiet", "--out", str(out)]) == 0
    first = sorted(p.name for p in (out / "tb").iterdir())
    assert main(["run", "paper", "--T", "0.1", "--no-figures", "--no-tensorboard", "--quiet", "--out", str(out)]) == 2
    assert "--overwrite" in one_error_line(capsys)
    assert json.loads((out / "summary.json").read_text())["config"]["T"] == 0.05
    assert sorted(p.name for p in (out / "tb").iterdir()) == first
    assert main(["run", "paper", "--T", "0.1", "--no-figures", "--no-tensorboard", "--quiet", "--out", str(out),
                 "--overwrite"]) == 0
    assert json.loads((out / "summary.json").read_text())["config"]["T"] == 0.1
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]


FILE_CASES = {
    "empty": (lambda tmp: "", "is empty"),
    "a folder": (lambda tmp: tmp, "is a folder"),
    "under a file": (lambda tmp: _file(tmp) / "x.json", "lies under the file"),
    "proc": (lambda tmp: "/proc/x/y.json", "cannot write in /proc"),
}


@pytest.mark.parametrize("case", list(FILE_CASES))
@pytest.mark.parametrize("command", ["train-observer", "claims"])
def test_bad_output_files_are_refused_before_the_work(command, case, tmp_path, monkeypatch, capsys, no_simulation):
    make, message = FILE_CASES[case]
    monkeypatch.setattr("aicbf_torch.training.train_observer", lambda *a, **k: pytest.fail("trained"))
    monkeypatch.setattr("aicbf_torch.claims.run_all", lambda: pytest.fail("claims ran"))
    target = str(make(tmp_path))
    argv = (["train-observer", "paper", "--T", "0.05", "--quiet", "--out", target] if command == "train-observer"
            else ["claims", "--json", target])
    assert main(argv) == 2
    assert message in one_error_line(capsys)


def test_ablate_refuses_zero_workers_before_touching_the_folder(tmp_path, capsys, no_simulation):
    out = tmp_path / "other"
    _sweep_folder(out, "another")
    assert main(["ablate", str(write_sweep(tmp_path / "s.toml")), "--out", str(out), "--workers", "0",
                 "--overwrite"]) == 2
    assert "--workers" in one_error_line(capsys)
    assert (out / "sweep.json").exists()


@pytest.mark.parametrize("argv, named", [
    (["config", "random-100"], "holds at most 70 external UAVs"),
    (["run", "maneuver-71", "--T", "0.1"], "maneuver-N with N <= 70"),
    (["montecarlo", "random-99999999", "--seeds", "0:2"], "holds at most 70"),
    (["montecarlo", "random", "--seeds", "0:1000000000"], "asks for 1000000000 scenarios"),
])
def test_impossible_sizes_are_refused_at_once_before_any_folder(tmp_path, capsys, argv, named):
    out = tmp_path / "out"
    assert main([*argv, *(["--out", str(out)] if argv[0] != "config" else [])]) == 2
    assert named in one_error_line(capsys)
    assert not out.exists()


def test_the_placement_of_the_largest_random_scenario_is_bounded_and_seeded():
    from aicbf_torch.scenarios.library import MAX_RANDOM_AGENTS

    for seed in range(5):
        cfg = get_scenario(f"random-{MAX_RANDOM_AGENTS}", seed=seed)
        starts = [z[:2] for z in cfg.external.z0]
        assert len(starts) == MAX_RANDOM_AGENTS
        assert min(((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2) ** 0.5
                   for i, a in enumerate(starts) for b in starts[:i]) > 0.6


def test_more_local_workers_than_cores_run_as_many_as_cores_and_say_so(tmp_path):
    from aicbf_torch.montecarlo import run_montecarlo

    cores = os.cpu_count() or 1
    with pytest.warns(UserWarning, match=f"more than this machine's {cores} cores"):
        rows = run_montecarlo("random-2", [0], ["none"], tmp_path / "mc", T=0.05, workers=cores + 998)
    assert len(rows) == 1


@pytest.mark.parametrize("argv, named", [
    (["montecarlo", "swarm-circle-1", "--seeds", "0:2"], "a swarm needs at least 2 controlled UAVs"),
    (["run", "swarm-circle-100000", "--T", "1"], "100000 controlled and 0 external agents"),
    (["run", "swarm-circle-4", "--T", "1", "--batch", "100000000"], "TB of memory"),
    (["run", "swarm-circle-4", "--T", "1e9"], "100000000000 steps"),
    (["compare", "swarm-circle-100000", "--T", "1"], "TB of memory"),
    (["montecarlo", "swarm-circle-20000", "--seeds", "0:2"], "the Monte Carlo's concurrent batches"),
    (["run", "swarm-circle-2", "--T", "0.05", "--observer-checkpoint", "paper"], "n_agents N: checkpoint 4, module 1"),
])
def test_swarm_options_that_cannot_work_are_refused_before_any_folder(tmp_path, capsys, argv, named, limited_memory):
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out)]) == 2
    assert named in one_error_line(capsys)
    assert not out.exists()


def test_the_ray_backend_without_ray_is_refused_before_any_folder(tmp_path, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    out = tmp_path / "out"
    assert main(["montecarlo", "random-2", "--seeds", "0:2", "--backend", "ray", "--out", str(out)]) == 2
    assert "pip install 'aicbf-torch[ray]'" in one_error_line(capsys)
    assert not out.exists()


def test_a_long_value_is_cut_in_the_error_line(capsys):
    from aicbf_torch.cli import ERROR_CHARS

    assert main(["config", "paper", "--set", "x0=[" + ",".join(["1.0"] * 200_000) + "]"]) == 2
    line = one_error_line(capsys)
    assert len(line) < ERROR_CHARS + 100 and "more characters cut" in line


def test_a_mode_named_twice_runs_once(tmp_path, capsys):
    assert main(["montecarlo", "random-2", "--seeds", "0:1", "--modes", "none,none", "--T", "0.05", "--out",
                 str(tmp_path / "mc"), "--quiet"]) == 0
    rows = [json.loads(line) for line in (tmp_path / "mc" / "results.jsonl").read_text().splitlines()]
    assert [r["mode"] for r in rows] == ["none"]


def test_a_montecarlo_resumed_with_another_spelling_of_the_same_value_resumes(tmp_path, capsys):
    out = tmp_path / "mc"
    base = ["montecarlo", "random-2", "--seeds", "0:1", "--modes", "none", "--T", "0.05", "--out", str(out), "--quiet"]
    assert main([*base, "--set", "law.alpha=2"]) == 0
    before = (out / "results.jsonl").read_bytes()
    assert main([*base, "--set", "law.alpha=2.0"]) == 0, capsys.readouterr().err
    assert (out / "results.jsonl").read_bytes() == before  # the same run: nothing ran again


@pytest.mark.parametrize("argv, named", [
    (["montecarlo", "random", "--seeds", "-1:3"], "--seeds '-1:3' gives no seeds or a negative one"),
    (["run", "paper", "--T", "-inf"], "numbers must be finite"),
    (["run", "paper", "--T", "-1e3"], "T must be > 0"),
    (["run", "paper", "--seed", "-5", "--T", "0.05"], "seed must be a non-negative integer, got -5"),
    (["run", "paper", "--set", "observer.seed=-1", "--T", "0.05"], "observer.seed must be a non-negative integer"),
    (["checkpoint", "export", "paper", "--format", "tflite", "--out", "x"], "invalid choice: 'tflite'"),
    (["montecarlo", "random", "--seeds", "--modes", "raicbf"], "--seeds: expected one argument"),
    ([], "the following arguments are required"),
])
def test_values_argparse_would_misread_give_one_error_line(argv, named, tmp_path, capsys, no_simulation):
    """A value that starts with '-' is the option's value, not another option, and every parse error is one
    line that names the command's --help."""
    out = tmp_path / "out"
    try:
        code = main([*argv, "--out", str(out)] if argv and argv[0] in ("run", "montecarlo") else argv)
    except SystemExit as stop:  # argparse's own errors leave through sys.exit, as --help does
        code = stop.code
    assert code == 2
    assert named in one_error_line(capsys)
    assert not out.exists()


def test_local_workers_are_capped_by_the_memory_they_need(monkeypatch):
    from aicbf_torch.montecarlo.runner import WORKER_BASE_BYTES, _workers_that_fit
    from aicbf_torch.resources import estimate_bytes

    cfg = get_scenario("random-2", T=0.05)
    per_worker = WORKER_BASE_BYTES + estimate_bytes(cfg.replace(batch=1)).total
    monkeypatch.setattr("aicbf_torch.resources.available_memory", lambda: int(2.5 * per_worker))
    with pytest.warns(UserWarning, match=r"workers = 4 would need about .* is available; running 2"):
        assert _workers_that_fit(cfg, 4, 1, 2) == 2
    monkeypatch.setattr("aicbf_torch.resources.available_memory", lambda: 100 * per_worker)
    assert _workers_that_fit(cfg, 4, 1, 2) == 4
    # without a chunk size the batch grows as the workers fall: the check follows it
    big = get_scenario("random-2", T=15.0)
    monkeypatch.setattr("aicbf_torch.resources.available_memory",
                        lambda: 3 * (WORKER_BASE_BYTES + estimate_bytes(big.replace(batch=250)).total) - 1)
    with pytest.warns(UserWarning, match="running 2"):
        assert _workers_that_fit(big, 8, None, 1000) == 2


def test_a_seed_beyond_64_bits_runs(tmp_path):
    """``--seed`` takes any non-negative integer: the batch jitter and the random families draw from it."""
    for scenario in ("paper", "random"):
        out = tmp_path / scenario
        assert main(["run", scenario, "--seed", "1180591620717411303424", "--batch", "2", "--T", "0.05", "--quiet",
                     "--no-figures", "--no-tensorboard", "--out", str(out)]) == 0
        assert json.loads((out / "summary.json").read_text())


def test_an_option_after_a_value_option_stays_an_option(tmp_path, capsys):
    """Only a value starting with a single '-' is joined to its option: ``--out --overwrite`` is the mistake
    argparse names, never a folder called ``--overwrite``."""
    from aicbf_torch.cli import _join_dash_values, _value_options, build_parser

    options = _value_options(build_parser())
    assert _join_dash_values(["run", "paper", "--out", "--overwrite"], options) == ["run", "paper", "--out",
                                                                                  "--overwrite"]
    assert _join_dash_values(["montecarlo", "random", "--seeds", "-1:3"], options)[-1] == "--seeds=-1:3"
    with pytest.raises(SystemExit):
        main(["run", "paper", "--out", "--overwrite"])
    assert "--out: expected one argument" in one_error_line(capsys)
