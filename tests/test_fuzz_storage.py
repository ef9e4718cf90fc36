"""Property tests of the storage readers: damaged or hostile input raises only the project's errors.

The checkpoint reader gets random bytes, valid checkpoints with random byte flips, truncations and
insertions, and headers whose fields hold random valid JSON of the wrong kind; it must raise only
:class:`CheckpointError` (or load a valid bank), never hang and never allocate beyond a cap (the
address space is capped while these tests run). The result-row reader gets random lines; it must
keep only well-typed rows, and what it keeps must summarise without errors.
"""

from __future__ import annotations

import json
import struct
import warnings
from contextlib import contextmanager
from pathlib import Path

import pytest
import safetensors.torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aicbf_torch.checkpoints import load_observer, read_container, save_observer
from aicbf_torch.checkpoints.format import metadata_digest
from aicbf_torch.exceptions import CheckpointError
from aicbf_torch.montecarlo import read_results, summarise
from aicbf_torch.montecarlo.runner import montecarlo_row_problem
from aicbf_torch.observers import POSITIONS_C, ObserverConfig
from aicbf_torch.sweeps import latest_rows, read_rows, rows_to_csv
from aicbf_torch.sweeps.results import row_problem

FAST = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
CAP_BYTES = 2 * 2**30
"""Address space the readers may allocate beyond what the test process already holds."""

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


@contextmanager
def address_space_cap(extra: int = CAP_BYTES):
    resource = pytest.importorskip("resource")
    status = Path("/proc/self/status")
    if not status.exists():
        yield
        return
    vm = next(int(line.split()[1]) * 1024 for line in status.read_text().splitlines() if line.startswith("VmSize:"))
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = vm + extra if hard == resource.RLIM_INFINITY else min(vm + extra, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


@pytest.fixture(scope="module")
def good_bytes(tmp_path_factory) -> bytes:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bank = ObserverConfig(C=[r[:] for r in POSITIONS_C], network="linear_in_w", width=3).build(1, 1)
    path = save_observer(bank, tmp_path_factory.mktemp("good") / "good.safetensors")
    return path.read_bytes()


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz") / "fuzz.safetensors"


def only_checkpoint_errors(path: Path, data: bytes) -> None:
    """Loading ``data`` either works or raises :class:`CheckpointError`; nothing else, within the cap."""
    path.write_bytes(data)
    with warnings.catch_warnings(), address_space_cap():
        warnings.simplefilter("ignore")
        try:
            load_observer(path)
        except CheckpointError as exc:
            assert str(path) in str(exc)


@FAST
@given(data=st.binary(max_size=600))
def test_random_bytes(scratch, data):
    only_checkpoint_errors(scratch, data)


@FAST
@given(prefix=st.binary(min_size=0, max_size=64), size=st.integers(0, 2**64 - 1))
def test_random_header_lengths(scratch, prefix, size):
    only_checkpoint_errors(scratch, struct.pack("<Q", size) + b"{" + prefix)


@FAST
@given(flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(1, 255)), min_size=1, max_size=6))
def test_byte_flips(scratch, good_bytes, flips):
    data = bytearray(good_bytes)
    for where, mask in flips:
        data[where % len(data)] ^= mask
    only_checkpoint_errors(scratch, bytes(data))


@FAST
@given(cut=st.integers(0, 10**6), insert=st.binary(max_size=16), at=st.integers(0, 10**6))
def test_truncations_and_insertions(scratch, good_bytes, cut, insert, at):
    cut %= len(good_bytes)
    only_checkpoint_errors(scratch, good_bytes[:cut])
    at %= len(good_bytes)
    only_checkpoint_errors(scratch, good_bytes[:at] + insert + good_bytes[at:])


SECTIONS = ("architecture", "dims", "system", "law", "provenance", "shapes", "dtypes", "checksums")


@FAST
@given(section=st.sampled_from(SECTIONS), key=st.one_of(st.none(), st.text(max_size=8),
                                                         st.sampled_from(["width", "network", "batch", "state_dim",
                                                                          "A", "zhat", "approximator.W"])),
       value=JSON)
def test_resealed_metadata_with_wrong_values(scratch, good_bytes, section, key, value):
    """A section (or one entry of it) replaced by random JSON, with the metadata checksum redone."""
    scratch.write_bytes(good_bytes)
    tensors, metadata = read_container(scratch)
    doc = json.loads(metadata[section])
    if key is None or not isinstance(doc, dict):
        doc = value
    else:
        doc[key] = value
    metadata = dict(metadata, **{section: json.dumps(doc)})
    metadata["metadata_sha256"] = metadata_digest(metadata)
    only_checkpoint_errors(scratch, safetensors.torch.save(tensors, metadata=metadata))


@FAST
@given(name=st.sampled_from(["approximator.W", "zhat", "A", "new"]),
       field=st.sampled_from(["dtype", "shape", "data_offsets", None]), value=JSON)
def test_raw_tensor_entries_with_wrong_values(scratch, good_bytes, name, field, value):
    """An entry of the safetensors header itself (dtype, shape, byte range) replaced by random JSON."""
    (n,) = struct.unpack("<Q", good_bytes[:8])
    header = json.loads(good_bytes[8 : 8 + n])
    if field is None or name not in header:
        header[name] = value
    else:
        header[name][field] = value
    raw = json.dumps(header).encode()
    only_checkpoint_errors(scratch, struct.pack("<Q", len(raw)) + raw + good_bytes[8 + n :])


@FAST
@given(shape=st.lists(st.integers(0, 2**63), min_size=0, max_size=20), dtype=st.sampled_from(["F64", "U8", "BOOL"]))
def test_huge_declared_shapes_are_refused_without_allocating(scratch, good_bytes, shape, dtype):
    (n,) = struct.unpack("<Q", good_bytes[:8])
    header = json.loads(good_bytes[8 : 8 + n])
    header["approximator.W"].update(shape=shape, dtype=dtype)
    raw = json.dumps(header).encode()
    only_checkpoint_errors(scratch, struct.pack("<Q", len(raw)) + raw + good_bytes[8 + n :])


# -- results.jsonl --------------------------------------------------------------------------------------------------
ROW_KEYS = ["run_id", "index", "status", "params", "metrics", "timing", "warnings", "seed", "mode", "T", "settings",
            "artifacts", "error"]
ROW = st.dictionaries(st.sampled_from(ROW_KEYS), JSON, max_size=8) | JSON
LINE = st.one_of(ROW.map(lambda v: json.dumps(v).encode()), st.binary(max_size=40),
                 st.text(max_size=40).map(str.encode))


@FAST
@given(lines=st.lists(LINE, max_size=12), tail=st.binary(max_size=20))
def test_result_rows_reader_keeps_only_well_typed_rows(tmp_path_factory, lines, tail):
    folder = tmp_path_factory.mktemp("rows")
    path = folder / "results.jsonl"
    path.write_bytes(b"\n".join(line.replace(b"\n", b" ") for line in lines) + (b"\n" if lines else b"") + tail)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = read_rows(path)
        mc_rows = read_results(path)
    assert all(row_problem(r) is None for r in rows)
    assert all(montecarlo_row_problem(r) is None for r in mc_rows)
    latest = latest_rows(rows)
    assert set(latest) <= {r["run_id"] for r in rows}
    rows_to_csv(rows, ["seed", "width"])
    summarise(mc_rows, sorted({r["mode"] for r in mc_rows}))


METRICS = st.fixed_dictionaries({
    "collisions": st.lists(st.integers(0, 3), max_size=2) | JSON,
    "collision_causes": st.lists(st.dictionaries(st.sampled_from(["position_error", "velocity_error", "margin",
                                                                   "velocity_bound", "acceleration_error",
                                                                   "acceleration_bound", "seed"]),
                                                 st.none() | st.floats(-5, 5) | JSON, max_size=6), max_size=2),
    "reached_goal": st.booleans() | JSON,
    "time_to_goal": st.none() | st.floats(0, 10),
    "bound_validity": st.none() | st.floats(0, 1),
    "min_true_distance": st.none() | st.floats(0, 10) | JSON,
    "own_barrier_negative_steps": st.integers(0, 5),
    "qp_failures": st.integers(0, 5) | JSON,
    "cbf_relaxed_steps": st.integers(0, 5),
    "goal_blocked_by": st.lists(st.text(max_size=3), max_size=2),
})


@FAST
@given(rows=st.lists(st.fixed_dictionaries({"run_id": st.text(min_size=1, max_size=6), "seed": st.integers(0, 9),
                                            "mode": st.sampled_from(["none", "oracle", "aicbf"]),
                                            "metrics": METRICS}), max_size=6))
def test_montecarlo_rows_that_pass_the_check_summarise(tmp_path_factory, rows):
    path = tmp_path_factory.mktemp("mc") / "results.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kept = read_results(path)
    assert len(kept) == sum(montecarlo_row_problem(json.loads(json.dumps(r))) is None for r in rows)
    summarise(kept, ["none", "oracle", "aicbf"])


def _special(kind: str, path: Path) -> None:
    """Make ``path`` a file system entry that is no regular file."""
    import os
    import socket

    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "folder":
        path.mkdir()
    elif kind == "link to /dev/zero":
        path.symlink_to("/dev/zero")
    elif kind == "link to a folder":
        path.parent.joinpath("elsewhere").mkdir(exist_ok=True)
        path.symlink_to(path.parent / "elsewhere")
    elif kind == "link to nothing":
        path.symlink_to(path.parent / "nowhere")
    elif kind == "socket":
        with socket.socket(socket.AF_UNIX) as sock:
            sock.bind(str(path))


@FAST
@given(kind=st.sampled_from(["fifo", "folder", "link to /dev/zero", "link to a folder", "socket", "link to nothing"]),
       name=st.sampled_from(["results.jsonl"]), rows_first=st.booleans())
def test_the_result_store_refuses_every_special_file_before_reading(tmp_path_factory, kind, name, rows_first):
    """Whatever kind of entry stands where ``results.jsonl`` should be, the readers refuse it by its kind at once
    (never block on a FIFO, never read ``/dev/zero`` until memory runs out)."""
    from aicbf_torch.exceptions import SweepError
    from aicbf_torch.sweeps.results import ResultStore

    if kind == "link to /dev/zero" and not Path("/dev/zero").exists():
        return
    folder = tmp_path_factory.mktemp("store")
    if rows_first:
        (folder / "other.jsonl").write_text('{"run_id": "a"}\n')
    _special(kind, folder / name)
    if kind != "link to nothing":  # read_rows reads an absent file as no rows; the store refuses to append to it
        with address_space_cap(), pytest.raises(SweepError, match="not a regular file"):
            read_rows(folder)  # the store's folder: its results.jsonl is what stands there
    with address_space_cap(), pytest.raises(SweepError):
        ResultStore(folder).open()
