"""Run folders that say when their run did not finish.

``aicbf run`` and ``aicbf compare`` write :data:`MARKER` into their folder before the simulation starts and
remove it when every output is written. A folder that still holds it was stopped (SIGTERM, Ctrl-C, ``kill -9``,
a crash): its files are partial. The same command may run into it again (the partial files are replaced); a
different run is refused as for any folder of an earlier run, and ``--overwrite`` replaces either. The marker
names the process that wrote it: a folder whose run is still going is refused even to the same command.

:func:`run_until_done` wraps the work: SIGTERM and SIGINT end it with one line on stderr and the exit code
``128 + signal`` (143, 130), the marker left in place.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .atomic import _host_tag, _process_alive, atomic_write_text
from .exceptions import ConfigError, Interrupted
from .outputs import listing, prepare_output_dir

MARKER = "INCOMPLETE"
"""The file a run folder holds while its run has not finished."""


def run_key(command: str, settings: Any) -> str:
    """A short hash of ``command`` and its ``settings`` (any JSON-able description): one run, one key."""
    text = json.dumps({"command": command, "settings": settings}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def read_marker(folder: Path) -> dict[str, Any] | None:
    """The marker in ``folder`` (``run``: the run key, ``host`` and ``pid``: the process that wrote it), or ``None``
    where it holds none or an unreadable one."""
    marker = folder / MARKER
    if not marker.is_file() or marker.is_symlink():
        return None
    try:
        data = json.loads(marker.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("run"), str) else None


_ACTIVE: set[str] = set()
"""The folders this process is running into now (a marker of this process's pid is live only for them)."""


def _state(marker: dict[str, Any], folder: Path) -> str:
    """``"live"`` where the run that wrote ``marker`` into ``folder`` is going on this host, ``"ended"`` where it has
    ended (or the marker names no process), ``"unknown"`` where this process cannot tell (another host, or a
    platform without process checks)."""
    pid, host = marker.get("pid"), marker.get("host")
    if isinstance(pid, bool) or not isinstance(pid, int):
        return "ended"
    if host != _host_tag() or os.name != "posix":
        return "unknown"
    if pid == os.getpid():
        return "live" if str(folder.resolve()) in _ACTIVE else "ended"
    return "live" if _process_alive(pid) else "ended"


def prepare_run_dir(value: str | Path, key: str, *, overwrite: bool = False) -> Path:
    """:func:`~aicbf_torch.outputs.prepare_output_dir` of ``value``, where a folder left incomplete by a run that
    has ended is replaced as with ``--overwrite`` when the run is the same (``key``) or left nothing but its
    marker. A run still writing into the folder on this host is never disturbed, not even by ``--overwrite``."""
    path = Path(value).expanduser()
    usable = path.is_dir() and not path.is_symlink()
    marker = read_marker(path) if usable else None
    state = None if marker is None else _state(marker, path)
    if state == "live":
        raise ConfigError(f"--out {path} holds a run that is still writing into it ({MARKER}: process "
                          f"{marker['pid']}); wait for it to end or stop it, or choose another --out")
    if state == "ended":
        entries = [e.name for e in path.iterdir()]
        if marker["run"] == key or entries == [MARKER]:
            return prepare_output_dir(value, overwrite=True)

    def owner(folder: Path) -> str:
        shown = listing([e.name for e in folder.iterdir()])
        if state == "unknown":
            return (f"a run that did not finish, written by process {marker['pid']} on another host or where this "
                    f"one cannot check it ({MARKER}: {shown}); if that run has ended")
        if state == "ended":
            return f"the partial files of another run that did not finish ({MARKER}: {shown})"
        return f"files of an earlier run ({shown})"

    return prepare_output_dir(value, overwrite=overwrite, owner=owner)


@contextlib.contextmanager
def run_until_done(folder: Path, key: str, what: str) -> Iterator[None]:
    """Mark ``folder`` incomplete for run ``key`` during the block and unmark it when the block ends normally;
    SIGTERM or SIGINT inside ends the block with one line on stderr naming the folder and raises
    :class:`~aicbf_torch.exceptions.Interrupted` (exit code ``128 + signal``)."""
    from .sweeps.runner import raise_if_stopped, stop_on_signals

    marker = folder / MARKER
    previous_hook = threading.excepthook
    threading.excepthook = _quiet_writer_errors(previous_hook)
    active = str(Path(folder).resolve())
    _ACTIVE.add(active)
    try:
        with stop_on_signals():
            folder.mkdir(parents=True, exist_ok=True)
            atomic_write_text(marker, json.dumps({"run": key, "what": what, "host": _host_tag(), "pid": os.getpid(),
                                                  "note": "this run did not finish; its files are partial"}) + "\n")
            yield
            raise_if_stopped()  # a signal whose exception a foreign library swallowed still stops the run
    except Interrupted as stop:
        print(f"aicbf: stopped by signal {stop.signum}: {what} did not finish; {folder} is marked incomplete "
              f"({MARKER}); run the same command again to redo it", file=sys.stderr)
        raise
    except OSError as exc:
        if not exc.filename:
            exc.filename = str(folder)  # a write through a stream names no file: name the folder it wrote into
        raise
    finally:
        threading.excepthook = previous_hook
        _ACTIVE.discard(active)
    marker.unlink(missing_ok=True)


def _quiet_writer_errors(previous):
    """A :func:`threading.excepthook` that leaves out the traceback of a TensorBoard writer thread's ``OSError``
    (a full disk): the writer raises it again in the main thread, where the run reports it in one line."""

    def hook(args: threading.ExceptHookArgs) -> None:
        if isinstance(args.exc_value, OSError) and type(args.thread).__name__ == "_AsyncWriterThread":
            return
        previous(args)

    return hook
