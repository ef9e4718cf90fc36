"""``DIR/results.jsonl``: one JSON line per finished run, appended durably by the sweep's parent process.

A row (``json.loads`` of one line)::

    {"run_id": "3f2a...", "index": 0, "sweep": "activation-width", "scenario": "paper",
     "status": "ok",                       # or "failed" (then "error" holds the message)
     "params": {"activation": "tanh", "width": 16, "seed": 0},
     "overrides": {"T": 2.0, "observer.activation": "tanh", "observer.width": 16, "seed": 0},
     "metrics": {"est_error_rms": ..., "time_to_converge": ..., ...},
     "artifacts": {"tensorboard": "tb/3f2a...", "checkpoint": null},
     "timing": {"wall_time_s": ..., "sim_wall_time_s": ...},
     "warnings": ["..."]}

``timing``, ``warnings`` and ``traceback`` depend on the machine and the worker process;
:func:`comparable_row` drops them so rows of two backends compare equal.
"""

from __future__ import annotations

import csv
import io
import json
import os
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..atomic import atomic_write_bytes, file_kind
from ..exceptions import SweepError
from ..jsonsafe import json_clean

RESULTS_NAME = "results.jsonl"
CSV_NAME = "results.csv"
VOLATILE_FIELDS = ("timing", "warnings", "traceback")
"""Row fields that depend on the machine or worker, left out by :func:`comparable_row`."""


def comparable_row(row: Mapping[str, Any]) -> dict[str, Any]:
    """``row`` without its wall-clock and worker-dependent fields (:data:`VOLATILE_FIELDS`)."""
    return {k: v for k, v in row.items() if k not in VOLATILE_FIELDS}


RowCheck = Callable[[Mapping[str, Any]], "str | None"]
"""A row validator: the reason a row is unusable, or None when it is fine."""

_FIELD_TYPES: dict[str, tuple[type, ...]] = {
    "index": (int,),
    "sweep": (str,),
    "scenario": (str,),
    "status": (str,),
    "error": (str, type(None)),
    "params": (dict,),
    "overrides": (dict,),
    "metrics": (dict, type(None)),
    "artifacts": (dict, type(None)),
    "timing": (dict, type(None)),
    "warnings": (list, type(None)),
    "traceback": (str, type(None)),
    "family": (str,),
    "seed": (int,),
    "mode": (str,),
    "T": (int, float),
    "settings": (dict,),
}
"""The type of each known row field, checked when the field is present."""

_TYPE_NAMES = {int: "an integer", float: "a number", str: "a string", dict: "an object", list: "a list",
               type(None): "null"}


def row_problem(row: Any) -> str | None:
    """Why ``row`` (one parsed line) is not a usable result row, or None.

    A row is a JSON object with a non-empty string ``run_id``; every known field present
    (``status``, ``params``, ``metrics``, ``seed``, ``mode``, ...) has its documented type
    (booleans are not integers). Unknown fields are allowed.
    """
    if not isinstance(row, dict):
        return f"it is {type(row).__name__}, not a JSON object"
    run_id = row.get("run_id")
    if "run_id" not in row:
        return "it has no run_id"
    if not isinstance(run_id, str) or not run_id:
        return f"its run_id is {_describe(run_id)}, not a non-empty string"
    for key, types in _FIELD_TYPES.items():
        if key not in row:
            continue
        value = row[key]
        if isinstance(value, bool) or not isinstance(value, types):
            wanted = " or ".join(_TYPE_NAMES[t] for t in types)
            return f"its {key!r} is {_describe(value)}, not {wanted}"
    if row.get("status") not in (None, "ok", "failed"):
        return f"its status is {row['status']!r}, not 'ok' or 'failed'"
    return None


def _describe(value: Any) -> str:
    text = json.dumps(value, default=str)
    if len(text) > 40:
        text = text[:37] + "..."
    kind = "null" if value is None else {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
                                          list: "a list", dict: "an object"}.get(type(value), type(value).__name__)
    return f"{kind} ({text})"


def folder_rows(folder: Path, known: Iterable[str], kind: str) -> tuple[str | None, list[dict]]:
    """What a run folder holds besides ``known`` entries (hidden ones, locks and temporary files, aside),
    described for a refusal (``None`` when nothing), and its ``results.jsonl`` rows read without
    warnings (``[]`` when there are other entries or no results file). ``kind`` names the run
    ("a sweep's")."""
    known = set(known)
    foreign = [n for n in sorted(e.name for e in folder.iterdir()) if n not in known and not n.startswith(".")]
    if foreign:
        return f"files that are not {kind} ({', '.join(foreign[:5])})", []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = read_rows(folder / RESULTS_NAME) if (folder / RESULTS_NAME).is_file() else []
    return None, rows


def read_rows(path: str | Path, repair: bool = False, check: RowCheck | None = row_problem) -> list[dict[str, Any]]:
    """Every complete row of a ``results.jsonl`` file, in file order ([] if it does not exist).

    A last line cut short (the sweep was killed while writing it) is skipped with a warning;
    with ``repair`` the file is truncated to its last complete line so appends stay line-aligned.
    A broken line elsewhere (not JSON, or a row ``check`` refuses: wrong field types, no
    ``run_id``) is skipped with a warning naming the file and line; the file keeps it, and a
    resumed sweep redoes that run. ``check=None`` keeps every JSON object with a ``run_id``.
    """
    path = Path(path)
    if path.is_dir():
        path = path / RESULTS_NAME
    if not path.exists():
        return []
    _require_regular_file(path)
    data = path.read_bytes()
    rows: list[dict[str, Any]] = []
    lines = data.split(b"\n")
    tail = lines.pop()  # the part after the last newline: b"" for a clean file
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            warnings.warn(f"{path}: line {number} is not a JSON row and is skipped; its run will be redone",
                          stacklevel=2)
            continue
        problem = check(row) if check is not None else (
            None if isinstance(row, dict) and isinstance(row.get("run_id"), str) else "it has no run_id")
        if problem is None:
            rows.append(row)
        else:
            warnings.warn(f"{path}: line {number} is not a valid result row ({problem}) and is skipped; its run "
                          "will be redone", stacklevel=2)
    if tail.strip():
        warnings.warn(
            f"{path}: the last line is incomplete (the sweep was stopped while writing it); its run will be redone",
            stacklevel=2,
        )
        if repair:
            with open(path, "r+b") as fh:
                fh.truncate(len(data) - len(tail))
                fh.flush()
                os.fsync(fh.fileno())
    return rows


def latest_rows(rows: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """``{run_id: row}`` keeping the last row of each run (a retried failure supersedes the failure)."""
    out: dict[str, dict[str, Any]] = {}
    for row in rows:
        out[row["run_id"]] = dict(row)
    return out


def _require_regular_file(path: Path) -> None:
    """Refuse a result file that is no regular file (a FIFO would block, ``/dev/zero`` never ends)."""
    kind = file_kind(path.stat().st_mode)  # follows a symlink to what it names
    if kind != "a regular file":
        raise SweepError(f"{path} is {kind}, not a regular file; results are read from and appended to a regular "
                         f"{RESULTS_NAME}: remove it, or give another --out")


class ResultStore:
    """Appends rows to ``DIR/results.jsonl``: one ``write`` per line, then flush and ``fsync``.

    Only one process may write a store at a time; :meth:`open` takes an exclusive lock on
    ``DIR/.results.lock`` (POSIX) and refuses a second writer with :class:`SweepError`.
    """

    def __init__(self, out_dir: str | Path, check: RowCheck | None = row_problem) -> None:
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / RESULTS_NAME
        self.check = check
        self._fd: int | None = None
        self._lock_fd: int | None = None

    def open(self) -> list[dict[str, Any]]:
        """Lock the store, repair a cut-off last line and return the valid rows already written.

        Lines that are not valid rows (see :func:`read_rows`) are skipped with a warning and kept
        in the file.
        """
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._lock()
        try:
            if self.path.is_symlink() and not self.path.exists():
                raise SweepError(f"{self.path} is a symbolic link to nothing; results are appended to a regular "
                                 f"{RESULTS_NAME}: remove the link, or give another --out")
            if self.path.exists():
                _require_regular_file(self.path)  # a folder of that name too (read_rows would read inside it)
            rows = read_rows(self.path, repair=True, check=self.check)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except BaseException:
            self.close()  # a store that cannot be read leaves no lock behind
            raise
        return rows

    def _lock(self) -> None:
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock
            return
        fd = os.open(self.out_dir / ".results.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            raise SweepError(
                f"another sweep is writing to {self.out_dir}; wait for it to finish or use another --out"
            ) from exc
        self._lock_fd = fd

    def append(self, row: Mapping[str, Any]) -> None:
        """Write ``row`` as one JSON line and make it durable before returning."""
        if self._fd is None:
            raise SweepError("the result store is not open; call open() first")
        line = json.dumps(json_clean(dict(row)), sort_keys=True, allow_nan=False, separators=(",", ":")) + "\n"
        data = line.encode()
        written = 0
        while written < len(data):
            written += os.write(self._fd, data[written:])
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


METRIC_COLUMNS = (
    "est_error_rms",
    "est_error_rms_position",
    "final_est_error",
    "time_to_converge",
    "converged",
    "collisions",
    "min_true_distance",
    "min_true_h",
    "min_est_h",
    "goal_error",
    "reached_goal",
    "margin_validity",
    "qp_failures",
    "cbf_relaxed_steps",
    "nonfinite_rows_steps",
    "max_delta",
)


def rows_to_csv(rows: Sequence[Mapping[str, Any]], param_names: Sequence[str]) -> str:
    """CSV text: ``run_id, index, status, <params>, <metrics>, wall_time_s, sim_wall_time_s, error``.

    ``wall_time_s`` is the whole run in its worker (process start-up included), ``sim_wall_time_s``
    the simulation alone.
    """
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["run_id", "index", "status", *param_names, *METRIC_COLUMNS, "wall_time_s", "sim_wall_time_s",
                     "error"])
    for row in rows:
        params, metrics = row.get("params", {}), row.get("metrics") or {}
        writer.writerow(
            [row["run_id"], row.get("index"), row.get("status")]
            + [_cell(params.get(p)) for p in param_names]
            + [_cell(metrics.get(m)) for m in METRIC_COLUMNS]
            + [_cell((row.get("timing") or {}).get(k)) for k in ("wall_time_s", "sim_wall_time_s")]
            + [row.get("error") or ""]
        )
    return buf.getvalue()


def _cell(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    return value


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`aicbf_torch.atomic.atomic_write_bytes`)."""
    return atomic_write_bytes(path, text.encode("utf-8"))
