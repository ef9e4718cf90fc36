"""Bad input to the storage layer: crafted checkpoints, devices, NaN weights, huge batches, leftover temporary
files, ill-typed result rows, killed parents and SIGTERM (local and Ray backends)."""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
import warnings
from contextlib import contextmanager
from pathlib import Path

import pytest
import safetensors.torch
import torch

from aicbf_torch.atomic import STALE_AFTER_S, atomic_write_bytes, temp_name, temp_target
from aicbf_torch.checkpoints import load_observer, read_checkpoint_info, read_container, save_observer
from aicbf_torch.checkpoints.format import available_memory_bytes, metadata_digest
from aicbf_torch.exceptions import CheckpointError, ConfigError, Interrupted, SweepError
from aicbf_torch.laws import LawConfig
from aicbf_torch.observers import POSITIONS_C, ObserverConfig
from aicbf_torch.sweeps import ResultStore, parse_sweep, read_rows, run_sweep

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _quiet_output_warning():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(output|column rank|measured|hides).*")
        yield


def make_bank(network: str = "linear_in_w", B: int = 1, N: int = 1, **options):
    cfg = ObserverConfig(C=[r[:] for r in POSITIONS_C], network=network, **options)
    bank = cfg.build(B, N)
    with torch.no_grad():
        for p in bank.approximator.parameters():
            p.add_(0.1)
    return bank


def checkpoint(path: Path, network: str = "linear_in_w", **options) -> Path:
    options = options or ({"width": 3} if network == "linear_in_w" else {"width": 3, "depth": 1})
    return save_observer(make_bank(network, **options), path, law_config=LawConfig(), provenance={"scenario": "unit"})


def reseal(src: Path, dst: Path, edit) -> Path:
    """``src`` rewritten to ``dst`` with ``edit(sections, tensors)`` applied and the metadata checksum redone."""
    tensors, metadata = read_container(src, allow_nonfinite=True)
    sections = {k: (json.loads(v) if k not in ("format", "format_version", "metadata_sha256") else v)
                for k, v in metadata.items()}
    edit(sections, tensors)
    if "checksums" in sections:
        from aicbf_torch.checkpoints import tensor_sha256

        sections["checksums"] = {k: tensor_sha256(t) for k, t in tensors.items()}
    out = {k: (v if isinstance(v, str) else json.dumps(v)) for k, v in sections.items()}
    out["metadata_sha256"] = metadata_digest(out)
    dst.write_bytes(safetensors.torch.save(tensors, metadata=out))
    return dst


def rewrite_header(src: Path, dst: Path, edit) -> Path:
    """``src`` with its raw safetensors header (JSON) changed by ``edit(header)``; the payload is kept."""
    data = src.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    edit(header)
    raw = json.dumps(header).encode()
    dst.write_bytes(struct.pack("<Q", len(raw)) + raw + data[8 + n :])
    return dst


@contextmanager
def memory_cap(extra_bytes: int = 3 * 2**30):
    """Cap this process's address space (soft RLIMIT_AS) at its current size plus ``extra_bytes``."""
    resource = pytest.importorskip("resource")
    status = Path("/proc/self/status")
    if not status.exists():
        pytest.skip("needs /proc/self/status")
    vm = next(int(line.split()[1]) * 1024 for line in status.read_text().splitlines() if line.startswith("VmSize:"))
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = vm + extra_bytes
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


# -- checkpoints: sizes checked before anything is allocated ---------------------------------------------------
def _arch(**entries):
    return lambda s, t: s["architecture"].update(entries)


@pytest.mark.parametrize(
    "network, edit, named",
    [
        ("linear_in_w", _arch(width=1e9), r"architecture\.width = 1000000000"),
        ("linear_in_w", _arch(width=10**9), r"architecture\.width = 1000000000"),
        ("linear_in_w", _arch(width=float("inf")), r"architecture\.width = inf"),
        ("linear_in_w", _arch(width=4), r"architecture\.width = 4 does not fit tensor 'approximator\.V'"),
        ("mlp", _arch(width=1e9), r"architecture\.width = 1000000000"),
        ("mlp", _arch(depth=10**6), r"architecture\.depth = 1000000"),
        ("mlp", _arch(depth=3), r"architecture\.depth = 3 but the file stores 2 weight layers"),
        ("linear_in_w", _arch(width="wide"), r"architecture\.width = 'wide'"),
        ("linear_in_w", _arch(activation=[1, 2]), r"cannot be rebuilt"),
    ],
)
def test_crafted_architecture_sizes_are_refused_before_allocating(tmp_path, network, edit, named):
    bad = reseal(checkpoint(tmp_path / "good.safetensors", network), tmp_path / "crafted.safetensors", edit)
    with memory_cap(), pytest.raises(CheckpointError, match=named) as err:
        load_observer(bad)
    assert "crafted.safetensors" in str(err.value)


def _entry(name: str, **changes):
    def edit(header):
        header[name].update(changes)
    return edit


@pytest.mark.parametrize(
    "edit, named",
    [
        (_entry("approximator.W", shape=[1, 1, 10**9, 4]), r"tensor 'approximator\.W'.*shape"),
        (_entry("approximator.W", shape=[1, 1, 2**62, 2**62]), r"tensor 'approximator\.W'.*shape"),
        (_entry("approximator.W", shape=[-1, 4]), r"tensor 'approximator\.W'.*shape"),
        (_entry("approximator.W", shape=[1] * 40), r"tensor 'approximator\.W'.*at most 16"),
        (_entry("approximator.W", data_offsets=[0, 10**12]), r"tensor 'approximator\.W'.*data range"),
        (_entry("approximator.W", dtype="F128"), r"tensor 'approximator\.W'.*unknown dtype"),
        (_entry("approximator.W", dtype="F32"), r"tensor 'approximator\.W'.*F32"),
        (lambda h: h.update(extra={"dtype": "F64", "shape": [10**8], "data_offsets": [0, 8 * 10**8]}),
         r"tensor 'extra'"),
        (lambda h: h.update(extra=[1, 2]), r"tensor 'extra' in the file header is not an object"),
    ],
)
def test_header_shapes_must_match_the_payload(tmp_path, edit, named):
    bad = rewrite_header(checkpoint(tmp_path / "good.safetensors"), tmp_path / "crafted.safetensors", edit)
    with memory_cap(), pytest.raises(CheckpointError, match=named) as err:
        read_checkpoint_info(bad)
    assert "crafted.safetensors" in str(err.value)


@pytest.mark.parametrize("batch", [10**10, 10**15])
def test_a_batch_that_cannot_fit_in_memory_is_refused(tmp_path, batch):
    path = checkpoint(tmp_path / "obs.safetensors")
    with pytest.raises(ConfigError) as err:
        load_observer(path, batch=batch)
    text = str(err.value)
    assert f"batch={batch}" in text and "needs about" in text and "smaller batch" in text
    assert not isinstance(err.value, (MemoryError, RuntimeError))
    assert available_memory_bytes() is not None


@pytest.mark.parametrize("batch", [0, -3, 1.5, "8", True, float("nan"), float("inf")])
def test_bad_batch_values_are_config_errors(tmp_path, batch):
    path = checkpoint(tmp_path / "obs.safetensors")
    with pytest.raises(ConfigError, match="batch must be a positive integer"):
        load_observer(path, batch=batch)


def test_a_fitting_batch_still_loads(tmp_path):
    bank, info = load_observer(checkpoint(tmp_path / "obs.safetensors"), batch=64)
    assert bank.batch == 64 and info.batch == 1


def _fifo(tmp_path: Path) -> Path:
    if not hasattr(os, "mkfifo"):
        pytest.skip("no named pipes on this platform")
    path = tmp_path / "pipe.safetensors"
    os.mkfifo(path)
    return path


@pytest.mark.parametrize(
    "make, kind",
    [
        (lambda tmp: Path("/dev/zero"), "character device"),
        (lambda tmp: Path("/dev/urandom"), "character device"),
        (_fifo, "pipe"),
        (lambda tmp: tmp, "directory"),
    ],
)
def test_only_regular_files_are_read(tmp_path, make, kind):
    path = make(tmp_path)
    if not path.exists():
        pytest.skip(f"{path} does not exist here")
    for load in (load_observer, read_checkpoint_info):
        with pytest.raises(CheckpointError, match=kind) as err:  # refused by its kind, before any read
            load(path)
        assert str(path) in str(err.value)


def test_warm_start_from_a_device_is_refused(tmp_path):
    from aicbf_torch.scenarios import get_scenario
    from aicbf_torch.training import warm_start_bank

    with pytest.raises(CheckpointError, match="/dev/zero.*not a regular file"):
        warm_start_bank(get_scenario("paper", T=0.05), "/dev/zero")


@pytest.mark.parametrize(
    "tensor, value, kind",
    [
        ("approximator.W", float("nan"), "NaN"),
        ("approximator.W", float("inf"), "Inf"),
        ("approximator.W", float("-inf"), "Inf"),
        ("zhat", float("nan"), "NaN"),
        ("approximator.V", float("nan"), "NaN"),
    ],
)
def test_non_finite_weights_are_refused_at_load(tmp_path, tensor, value, kind):
    bank = make_bank(width=3)
    with torch.no_grad():
        bank.state_dict()[tensor].view(-1)[0] = value
    path = tmp_path / "diverged.safetensors"
    with pytest.warns(RuntimeWarning, match="NaN or Inf"):
        save_observer(bank, path)
    for load in (load_observer, read_checkpoint_info):
        with pytest.raises(CheckpointError, match=rf"diverged\.safetensors.*tensor '{tensor}' holds {kind}"):
            load(path)
    tensors, _ = read_container(path, allow_nonfinite=True)  # still inspectable on request
    assert not bool(torch.isfinite(tensors[tensor]).all())


# -- leftover temporary files of killed saves --------------------------------------------------------------------
def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _named(target: str, pid: int, host: str | None = None) -> str:
    name = temp_name(target)
    parts = name.split(".")  # '', target..., 'atomic', host, pid, token, 'tmp'
    parts[-3] = str(pid)
    if host is not None:
        parts[-4] = host
    return ".".join(parts)


@pytest.mark.parametrize(
    "name, age_s, removed",
    [
        (lambda: _named("obs.safetensors", _dead_pid()), 0, True),
        (lambda: _named("obs.safetensors", os.getpid()), 0, False),
        (lambda: _named("obs.safetensors", os.getppid()), 0, False),
        (lambda: _named("obs.safetensors", os.getpid()), STALE_AFTER_S + 60, True),
        (lambda: _named("obs.safetensors", _dead_pid(), host="0badc0de"), 0, False),
        (lambda: _named("obs.safetensors", _dead_pid(), host="0badc0de"), STALE_AFTER_S + 60, True),
        (lambda: ".obs.safetensors.0123456789ab.tmp", 0, False),
        (lambda: ".obs.safetensors.0123456789ab.tmp", STALE_AFTER_S + 60, True),
        (lambda: _named("other.safetensors", _dead_pid()), 0, False),
        (lambda: _named("other.safetensors", _dead_pid()), STALE_AFTER_S + 60, False),
        (lambda: ".obs.safetensors.tmp", 0, False),
        (lambda: ".obs.safetensors.tmp", STALE_AFTER_S + 60, True),
        (lambda: ".obs.safetensors.notes.tmp", STALE_AFTER_S + 60, False),
    ],
)
def test_a_later_save_removes_only_stale_temporary_files(tmp_path, name, age_s, removed):
    leftover = tmp_path / name()
    leftover.write_bytes(b"half a checkpoint")
    if age_s:
        old = time.time() - age_s
        os.utime(leftover, (old, old))
    save_observer(make_bank(width=3), tmp_path / "obs.safetensors")
    assert leftover.exists() is not removed
    assert read_checkpoint_info(tmp_path / "obs.safetensors").architecture["width"] == 3


@pytest.mark.parametrize(
    "name, target",
    [
        (temp_name("results.csv"), "results.csv"),
        (".sweep.json.tmp", "sweep.json"),
        (".obs.safetensors.0123456789ab.tmp", "obs.safetensors"),
        ("results.csv", None),
        (".results.lock", None),
    ],
    ids=["temp_name", "old-style", "hex-suffix", "no-temporary", "lock"],  # fixed ids: temp_name varies by process
)
def test_temporary_files_name_their_target(name, target):
    assert temp_target(name) == target


def test_a_killed_save_leaves_a_temp_file_the_next_save_removes(tmp_path):
    target = tmp_path / "data.bin"
    code = (
        "import os, sys\n"
        "from aicbf_torch import atomic\n"
        "def stop(path, dst):\n"
        "    os.kill(os.getpid(), 9)\n"
        "atomic.os.replace = stop\n"
        f"atomic.atomic_write_bytes({str(target)!r}, b'new' * 1000)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, timeout=600)
    assert proc.returncode == -signal.SIGKILL
    left = [p.name for p in tmp_path.iterdir()]
    assert len(left) == 1 and left[0].startswith(".data.bin.atomic.") and left[0].endswith(".tmp")
    atomic_write_bytes(target, b"fresh")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.bin"]
    assert target.read_bytes() == b"fresh"


# -- results.jsonl rows of the wrong types ------------------------------------------------------------------------
GOOD = {"run_id": "good", "index": 0, "status": "ok", "params": {"seed": 0}, "metrics": {"est_error_rms": 0.1}}


@pytest.mark.parametrize(
    "bad, reason",
    [
        ({**GOOD, "run_id": "b", "metrics": "garbage"}, "'metrics' is a string"),
        ({**GOOD, "run_id": ["a", "list"]}, "run_id is a list"),
        ({**GOOD, "run_id": 7}, "run_id is an integer"),
        ({**GOOD, "run_id": ""}, "run_id is a string"),
        ({k: v for k, v in GOOD.items() if k != "run_id"}, "no run_id"),
        ({**GOOD, "run_id": "b", "params": [1, 2]}, "'params' is a list"),
        ({**GOOD, "run_id": "b", "index": "3"}, "'index' is a string"),
        ({**GOOD, "run_id": "b", "index": True}, "'index' is a boolean"),
        ({**GOOD, "run_id": "b", "status": 5}, "'status' is an integer"),
        ({**GOOD, "run_id": "b", "status": "maybe"}, "status is 'maybe'"),
        ({**GOOD, "run_id": "b", "timing": 3.5}, "'timing' is a number"),
        ({**GOOD, "run_id": "b", "warnings": "w"}, "'warnings' is a string"),
        ([GOOD], "not a JSON object"),
        (42, "not a JSON object"),
        (None, "not a JSON object"),
        ("text", "not a JSON object"),
    ],
)
def test_ill_typed_rows_are_skipped_with_a_warning(tmp_path, bad, reason):
    path = tmp_path / "results.jsonl"
    lines = [json.dumps(GOOD), json.dumps(bad), json.dumps({**GOOD, "run_id": "after"})]
    path.write_text("\n".join(lines) + "\n")
    before = path.read_bytes()
    store = ResultStore(tmp_path)
    with pytest.warns(UserWarning, match=r"results\.jsonl: line 2 is not a valid result row") as record:
        rows = store.open()
    store.close()
    assert reason in str(record[0].message)
    assert [r["run_id"] for r in rows] == ["good", "after"]
    assert path.read_bytes() == before  # nothing the user saved is dropped from the file


def test_a_sweep_resumes_over_an_ill_typed_row_and_redoes_that_run(tmp_path):
    sweep = parse_sweep({"sweep": {"scenario": "paper", "seeds": [0], "tensorboard": False}, "base": {"T": 0.1},
                         "axes": {"activation": ["tanh"]}})
    run = sweep.runs[0]
    (tmp_path / "results.jsonl").write_text(
        json.dumps({"run_id": run.run_id, "status": "ok", "metrics": "garbage", "params": run.params}) + "\n"
        + json.dumps({"run_id": ["not", "a", "string"]}) + "\n"
    )
    with pytest.warns(UserWarning) as record:
        outcome = run_sweep(sweep, tmp_path, workers=1, progress=False)
    messages = [str(w.message) for w in record]
    assert any("line 1 is not a valid result row" in m and "'metrics' is a string" in m for m in messages)
    assert any("line 2 is not a valid result row" in m and "run_id is a list" in m for m in messages)
    assert (outcome.ran, outcome.skipped, outcome.failed) == (1, 0, 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = read_rows(tmp_path)
    assert len(rows) == 1 and isinstance(rows[0]["metrics"], dict)
    assert len((tmp_path / "results.jsonl").read_text().splitlines()) == 3


def test_a_montecarlo_resumes_over_rows_lacking_metrics(tmp_path):
    from aicbf_torch.montecarlo import read_results, run_montecarlo

    first = run_montecarlo("random-2", [1, 2], ["none"], tmp_path, T=0.2)
    path = tmp_path / "results.jsonl"
    lines = path.read_text().splitlines()
    broken = json.loads(lines[0])
    del broken["metrics"]["collisions"]
    path.write_text("\n".join([json.dumps(broken), lines[1], json.dumps({**broken, "metrics": "garbage"})]) + "\n")
    with pytest.warns(UserWarning) as record:
        again = run_montecarlo("random-2", [1, 2], ["none"], tmp_path, T=0.2)
    messages = [str(w.message) for w in record]
    assert any("line 1 is not a valid result row" in m and "lack 'collisions'" in m for m in messages)
    assert any("line 3 is not a valid result row" in m for m in messages)
    assert sorted(r["seed"] for r in again) == sorted(r["seed"] for r in first) == [1, 2]
    with pytest.warns(UserWarning) as record:
        assert len(read_results(path)) == 2
    assert "line 1" in str(record[0].message) and "lack 'collisions'" in str(record[0].message)


@pytest.mark.parametrize("edit, reason", [
    (lambda m: m.pop("agent_time_to_goal"), "lack 'agent_time_to_goal'"),
    (lambda m: m.update(pair_collisions="many"), "'pair_collisions' is \"many\""),
    (lambda m: m.update(agent_time_to_goal=["soon"]), "neither a number nor null"),
    (lambda m: m.update(deadlock=0), "'deadlock' is 0"),
])
def test_a_swarm_montecarlo_resumes_over_broken_swarm_rows(tmp_path, edit, reason):
    from aicbf_torch.montecarlo import read_results, run_montecarlo

    first = run_montecarlo("swarm-circle-2", [0], ["none"], tmp_path, T=0.1)
    path = tmp_path / "results.jsonl"
    row = json.loads(path.read_text().splitlines()[0])
    edit(row["metrics"])
    path.write_text(json.dumps(row) + "\n")
    with pytest.warns(UserWarning) as record:
        assert read_results(path) == []
    assert reason in str(record[0].message)
    with pytest.warns(UserWarning, match="line 1 is not a valid result row"):
        again = run_montecarlo("swarm-circle-2", [0], ["none"], tmp_path, T=0.1)
    assert [r["seed"] for r in again] == [r["seed"] for r in first] == [0]


# -- workers die with their parent, SIGTERM stops cleanly ------------------------------------------------------------
def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2 :].split()
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def _descendants(pid: int) -> set[int]:
    found, todo = set(), [pid]
    while todo:
        for child in _children(todo.pop()):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def _running(pid: int) -> bool:
    """Whether ``pid`` exists and is no zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2 :].split()[0] not in ("Z", "X")


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _ignores_sigint(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = next((int(line.split()[1], 16) for line in status.splitlines() if line.startswith("SigIgn:")), 0)
    return bool(mask & (1 << (signal.SIGINT - 1)))


def _kill_all(pids) -> None:
    for pid in pids:
        if _running(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").exists() or os.name != "posix",
                                reason="needs Linux /proc and POSIX signals")


@needs_proc
def test_workers_die_when_the_ablate_parent_is_killed(tmp_path, wait_until):
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text('[sweep]\nscenario = "paper"\nseeds = [0]\ntensorboard = false\n[base]\nT = 600.0\n'
                          '[axes]\nactivation = ["tanh", "sin"]\n')
    cmd = [sys.executable, "-m", "aicbf_torch.sweeps", str(sweep_file), "--out", str(tmp_path / "out"),
           "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, PYTHONWARNINGS="ignore"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        def pool_started() -> bool:
            workers[:] = [p for p in _children(proc.pid) if "resource_tracker" not in _cmdline(p)
                          and "multiprocessing" in _cmdline(p)]
            return len(workers) == 2

        assert wait_until(pool_started, while_running=proc), f"the sweep did not start 2 workers (exit {proc.poll()})"
        # the pool initializer ignores SIGINT last: then the workers are armed and running
        assert wait_until(lambda: all(_ignores_sigint(p) for p in workers), while_running=proc)
        assert all(_running(p) for p in workers)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        wait_until(lambda: not any(_running(p) for p in workers), guard_s=60)  # the death signal ends them
        survivors = [p for p in workers if _running(p)]
        assert not survivors, f"workers {survivors} outlived their killed parent"
    finally:
        if proc.poll() is None:
            proc.kill()
        _kill_all(workers)


@needs_proc
def test_the_watchdog_alone_ends_a_worker_whose_parent_was_killed(tmp_path, wait_until):
    """Without the Linux death signal (as on other platforms) the watchdog thread still ends the worker."""
    armed = tmp_path / "armed"
    child = (
        "import os, sys, time\n"
        "from aicbf_torch.sweeps import runner\n"
        "runner.sys = type('S', (), {'platform': 'elsewhere'})\n"
        "runner.die_with_parent(os.getppid(), poll_s=0.2)\n"
        f"open({str(armed)!r}, 'w').close()\n"
        "time.sleep(120)\n"
    )
    parent = ("import subprocess, sys, time\n"
              f"p = subprocess.Popen([sys.executable, '-c', {child!r}])\n"
              "print(p.pid, flush=True)\n"
              "time.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-c", parent], cwd=REPO, stdout=subprocess.PIPE, text=True)
    worker = None
    try:
        worker = int(proc.stdout.readline())
        assert wait_until(armed.exists, while_running=proc) and _running(worker)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        wait_until(lambda: not _running(worker), guard_s=60)  # the watchdog polls its parent every 0.2 s
        assert not _running(worker), "the worker outlived its killed parent"
    finally:
        if proc.poll() is None:
            proc.kill()
        if worker is not None:
            _kill_all([worker])


def _wait_for_rows(proc: subprocess.Popen, results: Path, n: int, wait_until) -> None:
    """Wait until ``results`` holds ``n`` rows while ``proc`` runs (a finite run: it writes them or ends)."""
    if wait_until(lambda: results.exists() and results.read_bytes().count(b"\n") >= n, while_running=proc):
        if proc.poll() is None:
            return
        raise AssertionError(f"the run ended before it could be stopped (exit {proc.poll()})")
    err = proc.communicate()[1] if proc.poll() is not None else ""
    raise AssertionError(f"the run ended with fewer than {n} row(s) (exit {proc.poll()}): {err[-2000:]}")


def _montecarlo_sigterm(tmp_path: Path, backend: str, workers: int, wait_until) -> None:
    out = tmp_path / "mc"
    cmd = [sys.executable, "-m", "aicbf_torch.cli", "montecarlo", "random-2", "--seeds", "0:8", "--modes", "none",
           "--T", "6", "--chunk", "1", "--workers", str(workers), "--backend", backend, "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, PYTHONWARNINGS="ignore"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    helpers: set[int] = set()
    try:
        _wait_for_rows(proc, out / "results.jsonl", 1, wait_until)
        helpers = _descendants(proc.pid)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
        assert "unexpected system state" not in err
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rows = read_rows(out / "results.jsonl")
        assert 1 <= len(rows) < 8
        doc = json.loads((out / "montecarlo.json").read_text())
        assert doc["modes"]["none"]["scenarios"] == len(rows)
        assert "stopped by signal 15" in doc["command"]
        assert (out / "montecarlo.md").exists() and (out / "montecarlo.png").exists()
        wait_until(lambda: not any(_running(p) for p in helpers), guard_s=60)
        lingering = {p: _cmdline(p)[:80] for p in helpers if _running(p)}
        assert not lingering, f"processes outlived the stopped Monte Carlo: {lingering}"
    finally:
        if proc.poll() is None:
            proc.kill()
        _kill_all(helpers)


@needs_proc
@pytest.mark.parametrize("command, signum", [("run", signal.SIGTERM), ("compare", signal.SIGINT),
                                             pytest.param("run", signal.SIGINT, marks=pytest.mark.slow),
                                             pytest.param("compare", signal.SIGTERM, marks=pytest.mark.slow)])
def test_a_signal_during_run_or_compare_is_one_line_and_leaves_the_folder_marked_incomplete(
        tmp_path, command, signum, wait_until):
    from aicbf_torch.incomplete import MARKER

    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "aicbf_torch.cli", command, "paper", "--T", "60", "--quiet", "--no-figures",
           "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, PYTHONWARNINGS="ignore"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert wait_until(lambda: (out / MARKER).exists(), while_running=proc), proc.communicate()[1][-2000:]
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signum, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    lines = [line for line in err.splitlines() if line.startswith("aicbf:")]  # the run's warnings aside
    assert len(lines) == 1 and lines[0].startswith(f"aicbf: stopped by signal {int(signum)}"), err[-3000:]
    assert str(out) in lines[0] and "marked incomplete" in lines[0]
    assert (out / MARKER).is_file()


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def _mark_dead(folder: Path) -> None:
    from aicbf_torch.incomplete import MARKER

    marker = json.loads((folder / MARKER).read_text())
    (folder / MARKER).write_text(json.dumps({**marker, "pid": _dead_pid()}))


def test_an_incomplete_folder_is_redone_by_the_same_run_and_refused_to_another(tmp_path, capsys):
    from aicbf_torch.cli import main
    from aicbf_torch.incomplete import MARKER, prepare_run_dir, run_key, run_until_done

    out = tmp_path / "out"
    key = run_key("run", {"T": 1})
    with run_until_done(out, key, "the run under way"):  # while a run writes into it, every command is refused
        with pytest.raises(ConfigError, match="a run that is still writing into it"):
            prepare_run_dir(out, key)
    assert not (out / MARKER).exists()  # a run that ends normally unmarks its folder
    with pytest.raises(RuntimeError), run_until_done(out, key, "a run"):
        (out / "partial.txt").write_text("half")
        raise RuntimeError("crashed")
    assert (out / MARKER).is_file()
    with pytest.raises(ConfigError, match="partial files of another run that did not finish"):
        prepare_run_dir(out, run_key("run", {"T": 2}))  # this process's run has ended: no longer "writing"
    assert (out / "partial.txt").exists()  # refused: nothing removed
    marker = json.loads((out / MARKER).read_text())
    (out / MARKER).write_text(json.dumps({**marker, "pid": os.getppid()}))  # as if another live process wrote it
    with pytest.raises(ConfigError, match="a run that is still writing into it"):
        prepare_run_dir(out, key)
    _mark_dead(out)
    assert prepare_run_dir(out, key) == out
    assert not any(out.iterdir())  # the same run: its partial files are replaced
    argv = ["run", "paper", "--T", "0.05", "--quiet", "--no-figures", "--no-tensorboard",
            "--out", str(tmp_path / "done")]
    assert main(argv) == 0
    assert not (tmp_path / "done" / MARKER).exists() and (tmp_path / "done" / "summary.json").exists()


def test_a_live_run_is_never_cleared_and_an_unverifiable_marker_needs_overwrite(tmp_path):
    from aicbf_torch.atomic import _host_tag
    from aicbf_torch.incomplete import MARKER, prepare_run_dir, run_key

    out = tmp_path / "out"
    out.mkdir()
    (out / "partial.txt").write_text("half")
    key = run_key("run", {"T": 1})

    def mark(**fields):
        (out / MARKER).write_text(json.dumps({"run": key, **fields}))

    mark(host=_host_tag(), pid=os.getppid())  # a live process of this host
    for overwrite in (False, True):
        with pytest.raises(ConfigError, match="still writing into it .* wait for it to end"):
            prepare_run_dir(out, key, overwrite=overwrite)
    assert (out / "partial.txt").exists()
    mark(host="elsewhere", pid=os.getppid())
    with pytest.raises(ConfigError, match="on another host .* if that run has ended; pass --overwrite"):
        prepare_run_dir(out, key)
    mark()  # a marker of an earlier version names no process: that run has ended
    assert prepare_run_dir(out, key) == out and not any(out.iterdir())


def test_a_folder_holding_only_the_marker_of_a_failed_run_takes_any_run(tmp_path):
    from aicbf_torch.incomplete import MARKER, prepare_run_dir, run_key, run_until_done

    out = tmp_path / "out"
    with pytest.raises(RuntimeError), run_until_done(out, run_key("run", {"T": 1}), "a run"):
        raise RuntimeError("failed before writing anything")
    assert [p.name for p in out.iterdir()] == [MARKER]
    _mark_dead(out)
    assert prepare_run_dir(out, run_key("run", {"T": 2})) == out
    assert not any(out.iterdir())


@pytest.mark.parametrize("command", ["run", "compare"])
def test_a_disk_without_room_for_the_outputs_is_refused_before_the_run(tmp_path, capsys, monkeypatch, command):
    import shutil
    from collections import namedtuple

    from aicbf_torch.cli import main

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 10**5, 10**5))
    monkeypatch.setattr("aicbf_torch.experiment.run_experiment", lambda *a, **k: pytest.fail("the run started"))
    monkeypatch.setattr("aicbf_torch.experiment.compare_modes", lambda *a, **k: pytest.fail("the run started"))
    out = tmp_path / "out"
    assert main([command, "paper", "--T", "0.05", "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"into {out}, but its file system has 100 kB free" in err and "--no-tensorboard" in err
    assert not out.exists()


def test_a_full_disk_during_a_run_names_the_folder_and_leaves_it_marked_incomplete(tmp_path, capsys, monkeypatch):
    import errno

    from aicbf_torch.cli import main
    from aicbf_torch.incomplete import MARKER

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")  # a stream's write names no file

    monkeypatch.setattr("aicbf_torch.experiment.run_experiment", full)
    out = tmp_path / "out"
    assert main(["run", "paper", "--T", "0.05", "--quiet", "--out", str(out)]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert lines == [f"aicbf: error: No space left on device ({out}); check the path, its permissions and the free "
                     "space"]
    assert (out / MARKER).is_file()


@pytest.mark.parametrize("fmt", ["torch-export", "onnx"])
def test_a_failed_export_keeps_the_file_it_would_replace(tmp_path, monkeypatch, fmt):
    from aicbf_torch.checkpoints import export_observer

    if fmt == "onnx":
        pytest.importorskip("onnxscript")
    out = tmp_path / ("obs.pt2" if fmt == "torch-export" else "obs.onnx")
    out.write_bytes(b"the user's earlier export")

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch.export if fmt == "torch-export" else torch.onnx, "save" if fmt == "torch-export"
                        else "export", full)
    with pytest.raises(ConfigError, match=f"could not write {out}: .*No space left on device"):
        export_observer(REPO / "checkpoints" / "paper.safetensors", out, fmt)
    assert out.read_bytes() == b"the user's earlier export"
    assert [p.name for p in tmp_path.iterdir()] == [out.name]  # no temporary file left


def test_an_export_names_its_archive_after_its_file(tmp_path):
    import zipfile

    from aicbf_torch.checkpoints import export_observer

    out = tmp_path / "obs.pt2"
    export_observer(REPO / "checkpoints" / "paper.safetensors", out)
    assert {name.split("/")[0] for name in zipfile.ZipFile(out).namelist()} == {"obs"}
    assert [p.name for p in tmp_path.iterdir()] == ["obs.pt2"]


def test_an_export_without_room_is_refused_before_writing(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    from aicbf_torch.checkpoints import export_observer

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**9, 10**9, 0))
    with pytest.raises(ConfigError, match="torch-export export writes about .* has 0 B free"):
        export_observer(REPO / "checkpoints" / "paper.safetensors", tmp_path / "obs.pt2")
    assert not any(tmp_path.iterdir())


@needs_proc
@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_sigterm_stops_a_local_montecarlo_with_exit_143_and_reports(tmp_path, workers, wait_until):
    _montecarlo_sigterm(tmp_path, "local", workers, wait_until)


@needs_proc
@pytest.mark.slow
def test_sigterm_stops_a_ray_montecarlo_with_exit_143_reports_and_no_ray_processes(tmp_path, wait_until):
    pytest.importorskip("ray", reason="the Ray backend needs the extra: pip install -e .[ray]")
    _montecarlo_sigterm(tmp_path, "ray", 2, wait_until)


@needs_proc
@pytest.mark.parametrize("backend", ["local", pytest.param("ray", marks=pytest.mark.slow)])
def test_sigterm_stops_a_sweep_with_exit_143_and_reports(tmp_path, backend, wait_until):
    if backend == "ray":
        pytest.importorskip("ray", reason="the Ray backend needs the extra: pip install -e .[ray]")
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text('[sweep]\nscenario = "paper"\nseeds = [0, 1, 2, 3]\ntensorboard = false\n[base]\nT = 3.0\n'
                          '[axes]\nactivation = ["tanh", "sin"]\n')
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "aicbf_torch.sweeps", str(sweep_file), "--out", str(out), "--workers", "2",
           "--backend", backend, "--quiet"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, PYTHONWARNINGS="ignore"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    helpers: set[int] = set()
    try:
        _wait_for_rows(proc, out / "results.jsonl", 1, wait_until)
        helpers = _descendants(proc.pid)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
        assert "run the same command again to resume" in err and "unexpected system state" not in err
        rows = read_rows(out / "results.jsonl")
        assert 1 <= len(rows) < 8
        assert len((out / "results.csv").read_text().splitlines()) == len(rows) + 1
        assert (out / "summary.md").exists()
        wait_until(lambda: not any(_running(p) for p in helpers), guard_s=60)
        lingering = {p: _cmdline(p)[:80] for p in helpers if _running(p)}
        assert not lingering, f"processes outlived the stopped sweep: {lingering}"
    finally:
        if proc.poll() is None:
            proc.kill()
        _kill_all(helpers)


def test_interrupted_is_no_exception_and_exits_128_plus_signal():
    stop = Interrupted(signal.SIGTERM, rows=[{"run_id": "a"}])
    assert not isinstance(stop, Exception) and isinstance(stop, SystemExit)
    assert stop.code == 143 and stop.signum == signal.SIGTERM and stop.rows == [{"run_id": "a"}]
    assert "resume" in str(stop)
    assert math.isfinite(float(stop.code))


@pytest.mark.parametrize("make, kind", [
    (lambda folder: (folder / "results.jsonl").symlink_to("/dev/zero"), "a character device"),
    (lambda folder: os.mkfifo(folder / "results.jsonl"), "a pipe"),
])
def test_a_result_file_that_is_no_regular_file_is_refused_at_once(tmp_path, make, kind):
    folder = tmp_path / "runs"
    folder.mkdir()
    if kind == "a character device" and not Path("/dev/zero").exists():
        pytest.skip("no /dev/zero here")
    make(folder)
    with pytest.raises(SweepError, match=kind):
        read_rows(folder / "results.jsonl")
    with pytest.raises(SweepError, match=kind):
        ResultStore(folder).open()


def test_montecarlo_rows_with_nan_or_infinite_metrics_are_skipped_with_a_warning(tmp_path):
    from aicbf_torch.montecarlo import run_montecarlo
    from aicbf_torch.montecarlo.runner import montecarlo_row_problem

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = run_montecarlo("random-2", [0], ["none"], tmp_path / "mc", T=0.05)
    good = json.loads((tmp_path / "mc" / "results.jsonl").read_text().splitlines()[0])
    assert montecarlo_row_problem(good) is None and rows
    for bad in ("NaN", "-Infinity"):
        text = json.dumps(good).replace('"goal_error": ' + json.dumps(good["metrics"]["goal_error"]),
                                        f'"goal_error": {bad}')
        assert "holds NaN or Infinity" in montecarlo_row_problem(json.loads(text))
    nested = json.loads(json.dumps(good))
    nested["metrics"]["est_error_rms"]["position"][1] = float("nan")
    assert "'est_error_rms.position[1]'" in montecarlo_row_problem(nested)
