"""Atomic file writes: readers see the old file or the new one, never a mix.

The bytes go to a temporary file ``.<name>.atomic.<host>.<pid>.<random>.tmp`` next to the target,
which is then renamed over it. A writer killed before the rename leaves that temporary file
behind; the next save of the same target removes such leftovers when their writer process is gone
(same host, pid no longer running) or when they are older than :data:`STALE_AFTER_S`. The
temporary file of a writer still running is never touched.
"""

from __future__ import annotations

import hashlib
import os
import re
import secrets
import shutil
import socket
import time
import warnings
from pathlib import Path

STALE_AFTER_S = 3600.0
"""Age (seconds since last modification) after which any leftover temporary file counts as stale."""

_TAG = "atomic"


def file_kind(mode: int) -> str:
    """What an ``os.stat`` mode names, for messages: ``"a regular file"``, ``"a directory"``, ``"a character
    device"``, ``"a block device"``, ``"a pipe"``, ``"a socket"`` or ``"not a file"``."""
    import stat

    for test, kind in ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a directory"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISFIFO, "a pipe"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return "not a file"


def _host_tag() -> str:
    """A short stable tag of this machine, so pids are only compared on the host that wrote them."""
    return hashlib.sha256(socket.gethostname().encode("utf-8", "replace")).hexdigest()[:8]


def temp_name(target: str) -> str:
    """A fresh temporary file name for ``target`` (a file name, no directory) owned by this process."""
    return f".{target}.{_TAG}.{_host_tag()}.{os.getpid()}.{secrets.token_hex(6)}.tmp"


_FORMS = rf"(?:(?:{_TAG}\.(?P<host>[0-9a-f]{{8}})\.(?P<pid>\d+)\.)?[0-9a-f]{{12}}\.)?tmp"
_ANY_TEMP = re.compile(rf"\.(?P<target>.+?)\.{_FORMS}")


def _temp_pattern(target: str) -> re.Pattern[str]:
    """Temporary names of ``target``: this module's (host, pid) form and the older ``.<name>.<hex>.tmp`` and
    ``.<name>.tmp`` forms."""
    return re.compile(rf"\.{re.escape(target)}\.{_FORMS}")


def temp_target(name: str) -> str | None:
    """The file name a temporary file named ``name`` was written for, or None if ``name`` is no temporary file.

    E.g. ``temp_target(".results.csv.atomic.1a2b3c4d.4242.0123456789ab.tmp") == "results.csv"``; lets a
    folder check treat leftovers of killed saves as part of the files they belong to.
    """
    match = _ANY_TEMP.fullmatch(name)
    return None if match is None else match.group("target")


def _process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this machine (POSIX only; elsewhere assume it does)."""
    if os.name != "posix":
        return True  # os.kill(pid, 0) would terminate the process on Windows
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # alive, owned by another user
    except OSError:
        return True
    return True


def stale_temp_files(path: str | os.PathLike, *, max_age_s: float = STALE_AFTER_S) -> list[Path]:
    """Leftover temporary files of earlier saves of ``path`` whose writer cannot still be writing them.

    A temporary file counts as stale when it was written on this host by a process that no
    longer exists, or when it was last modified more than ``max_age_s`` seconds ago.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    pattern = _temp_pattern(path.name)
    host, now, out = _host_tag(), time.time(), []
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return []
    for entry in entries:
        match = pattern.fullmatch(entry.name)
        if match is None:
            continue
        try:
            info = entry.stat(follow_symlinks=False)
        except OSError:
            continue
        old = now - info.st_mtime > max_age_s
        pid = match.group("pid")
        dead = pid is not None and match.group("host") == host and not _process_alive(int(pid))
        if old or dead:
            out.append(directory / entry.name)
    return out


def remove_stale_temp_files(path: str | os.PathLike, *, max_age_s: float = STALE_AFTER_S) -> list[Path]:
    """Delete :func:`stale_temp_files` of ``path``; returns the files removed (failures warn, never raise)."""
    removed = []
    for tmp in stale_temp_files(path, max_age_s=max_age_s):
        try:
            if tmp.is_dir() and not tmp.is_symlink():
                shutil.rmtree(tmp)  # a private folder of an export that was killed
            else:
                tmp.unlink()
        except FileNotFoundError:
            continue
        except OSError as exc:
            warnings.warn(f"could not remove the leftover temporary file {tmp}: {exc}", RuntimeWarning, stacklevel=3)
            continue
        removed.append(tmp)
    return removed


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]


def _fsync_directory(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. Windows, where directories cannot be opened
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same directory.

    The bytes are flushed and ``fsync``-ed, the file is renamed over ``path`` with ``os.replace``
    and the directory is ``fsync``-ed. On any failure the temporary file is removed, ``path`` is
    left as it was and the error propagates. Before writing, stale temporary files of earlier
    saves of ``path`` (killed writers, see :func:`stale_temp_files`) are removed.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    directory.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_files(path)
    tmp = directory / temp_name(path.name)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        try:
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_directory(directory)
    return path


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded with ``encoding``."""
    return atomic_write_bytes(path, text.encode(encoding))
