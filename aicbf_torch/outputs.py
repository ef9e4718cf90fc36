"""Output folders and files checked before any work starts.

:func:`prepare_output_dir` refuses an empty path, a path that is a file or lies under one, and a
folder that cannot be written (probed by creating and removing a temporary entry, so it also
holds for root, for whom permission bits do not stop writes); it refuses a non-empty folder
unless its owner check says the content may be resumed, or ``overwrite`` asks to replace it
(then only that folder's contents are removed). :func:`check_output_file` does the same for a
single output file.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from .exceptions import ConfigError

Owner = Callable[[Path], str | None]
"""``owner(folder)``: ``None`` if the existing content of ``folder`` may be resumed, else what it holds."""
SHOWN_ENTRIES = 5


def output_path(value: str | os.PathLike[str], flag: str = "--out") -> Path:
    """``value`` as a path; an empty or blank value (which would mean the current folder) is refused."""
    text = os.fspath(value)
    if not text.strip():
        raise ConfigError(f"{flag} is empty; give a folder, e.g. {flag} runs/my-run")
    return Path(text).expanduser()


def nearest_existing(path: Path) -> Path:
    """``path`` or its nearest parent that exists (a link counts, whatever it leads to)."""
    current = path
    while not os.path.lexists(current):
        parent = current.parent
        if parent == current:
            break
        current = parent
    return current


def _not_a_folder(flag: str, path: Path, existing: Path) -> ConfigError:
    """The error for ``path`` whose nearest existing part ``existing`` is not a folder: a file, a symbolic link
    that leads nowhere, or one that leads to itself."""
    if existing.is_symlink():
        target = os.readlink(existing)
        try:
            existing.resolve(strict=True)
            what = "a link to something that is not a folder"
        except RuntimeError:
            what = "a symbolic link that loops (it leads back to itself)"
        except OSError as exc:
            what = ("a symbolic link that loops (it leads back to itself)" if exc.errno == errno.ELOOP else
                    "a symbolic link to a path that does not exist")
        return ConfigError(f"{flag} {path}: {existing} is {what} ({existing} -> {target}); remove the link, point it "
                           "at a folder, or choose another path")
    return ConfigError(f"{flag} {path} lies under the file {existing}; give a path whose parents are folders")


def _probe_writable(folder: Path, target: Path, flag: str) -> None:
    """Create and remove a temporary folder in ``folder``; :class:`ConfigError` naming ``target`` if that fails."""
    try:
        probe = tempfile.mkdtemp(prefix=".aicbf-write-probe-", dir=folder)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ConfigError(f"{flag} {target}: cannot write in {folder} ({reason}); choose a folder you can write "
                          "to") from exc
    os.rmdir(probe)


def check_output_location(path: Path, flag: str = "--out") -> None:
    """Raise :class:`ConfigError` unless ``path`` is (or can be created as) a writable folder."""
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag} {path} is a file, not a folder; give a folder path (or remove the file)")
    existing = nearest_existing(path.absolute())
    if not existing.is_dir():
        raise _not_a_folder(flag, path, existing)
    _probe_writable(existing, path, flag)


def listing(entries: list[str]) -> str:
    """The first :data:`SHOWN_ENTRIES` of a folder's ``entries``, sorted, and how many more."""
    shown = ", ".join(sorted(entries)[:SHOWN_ENTRIES])
    more = len(entries) - SHOWN_ENTRIES
    return shown + (f" and {more} more" if more > 0 else "")


def _guarded(folder: Path, flag: str) -> None:
    """Refuse to clear a symbolic link, the file system root, the home folder or a folder holding the current one."""
    if folder.is_symlink():
        raise ConfigError(f"{flag} {folder} is a symbolic link; --overwrite clears only a real folder, give its "
                          "target path")
    resolved = folder.resolve()
    cwd = Path.cwd().resolve()
    if resolved == Path(resolved.anchor) or resolved == Path.home().resolve() or cwd.is_relative_to(resolved):
        raise ConfigError(f"{flag} {folder}: --overwrite would clear {resolved}, which is the file system root, "
                          "the home folder or holds the current folder; give a dedicated output folder")


def clear_folder(folder: Path, flag: str = "--out") -> None:
    """Remove every entry of ``folder`` (not the folder itself; links inside are removed, not followed)."""
    _guarded(folder, flag)
    try:
        for entry in list(folder.iterdir()):
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
    except OSError as exc:
        raise ConfigError(f"{flag} {folder}: could not remove {exc.filename or 'an entry'} "
                          f"({exc.strerror or exc}); remove the folder's contents by hand") from exc


def prepare_output_dir(value: str | os.PathLike[str], *, overwrite: bool = False, owner: Owner | None = None,
                       flag: str = "--out") -> Path:
    """Check the output folder ``value`` before any work; returns it as a path.

    Args:
        value: the folder (``--out``).
        overwrite: replace a non-empty folder: its contents are removed now.
        owner: decides whether a non-empty folder's content may be resumed (returns ``None``) or
            belongs to something else (returns a description of it). Without it any content is
            refused.
        flag: the option named in messages.

    Raises:
        ConfigError: an empty path, a file, a path under a file, a folder that cannot be written,
            or a non-empty folder of something else without ``overwrite``.
    """
    path = output_path(value, flag)
    check_output_location(path, flag)
    if not path.is_dir():
        return path
    entries = [e.name for e in path.iterdir()]
    if not entries:
        return path
    if overwrite:
        clear_folder(path, flag)
        return path
    held = owner(path) if owner is not None else f"files of an earlier run ({listing(entries)})"
    if held is None:
        return path
    raise ConfigError(f"{flag} {path} already holds {held}; pass --overwrite to replace its contents, or choose "
                      f"another {flag}")


def check_output_file(value: str | os.PathLike[str], flag: str) -> Path:
    """Check that the file ``value`` can be written (its folder exists or can be made, and is writable)."""
    path = output_path(value, flag)
    if path.is_dir():
        raise ConfigError(f"{flag} {path} is a folder; give a file path")
    existing = nearest_existing(path.absolute().parent)
    if not existing.is_dir():
        raise _not_a_folder(flag, path, existing)
    _probe_writable(existing, path, flag)  # files are written through a temporary file beside them
    return path
