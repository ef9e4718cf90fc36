"""The files shipped with the package: the trained observer checkpoints, the sweep files and the benchmarks.

In the repository they live in ``checkpoints/*.safetensors``, ``notebooks/sweeps/*.toml`` (the names
the README and the notebooks use) and ``benchmarks/*.py`` (the peers of ``aicbf bench``); building the
wheel copies them into this package (``aicbf_torch/data/checkpoints/``, ``sweeps/``, ``benchmarks/``,
see ``setup.py``), where
:mod:`importlib.resources` finds them in an installed package. A source checkout (an editable install,
or ``PYTHONPATH`` at the repository) reads the repository's folders instead.

:func:`resolve` turns what a user typed into a file: an existing path is used as it is; otherwise a
shipped file's bare name (``paper``, ``paper-full-output.safetensors``, ``quick``,
``activation_width.toml``) or its repository path (``checkpoints/paper.safetensors``,
``notebooks/sweeps/quick.toml``, ``sweeps/quick.toml``) names the shipped copy, from any folder.

>>> resolve("sweeps", "quick").name
'quick.toml'
"""

from __future__ import annotations

import atexit
import contextlib
import os
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

KINDS: dict[str, tuple[str, str]] = {
    "checkpoints": ("checkpoints", ".safetensors"),
    "sweeps": ("notebooks/sweeps", ".toml"),
    "benchmarks": ("benchmarks", ".py"),
}
"""Kind -> (folder in the repository, file suffix)."""

_REPO = Path(__file__).resolve().parents[2]
_EXTRACTED = contextlib.ExitStack()
atexit.register(_EXTRACTED.close)


def _check_kind(kind: str) -> tuple[str, str]:
    if kind not in KINDS:
        raise ValueError(f"unknown kind of shipped file {kind!r}; use one of {', '.join(KINDS)}")
    return KINDS[kind]


def shipped_dir(kind: str) -> Traversable | None:
    """The folder holding the shipped files of ``kind`` (``"checkpoints"`` or ``"sweeps"``), or None.

    The package's own copy when installed from a wheel, else the repository folder of a source checkout.
    """
    folder, _ = _check_kind(kind)
    packaged = resources.files(__name__) / kind
    if packaged.is_dir():
        return packaged
    repo = _REPO / folder
    if repo.is_dir() and (_REPO / "pyproject.toml").is_file():
        return repo
    return None


def shipped_names(kind: str) -> list[str]:
    """The bare names (file names without the suffix) of the shipped files of ``kind``, sorted."""
    _, suffix = _check_kind(kind)
    root = shipped_dir(kind)
    if root is None:
        return []
    return sorted(f.name.removesuffix(suffix) for f in root.iterdir() if f.is_file() and f.name.endswith(suffix))


def shipped_file(kind: str, name: str) -> Path | None:
    """The path of the shipped file of ``kind`` called ``name`` (with or without its suffix), or None."""
    _, suffix = _check_kind(kind)
    root = shipped_dir(kind)
    if root is None or not name or "/" in name or os.sep in name:
        return None
    entry = root / (name if name.endswith(suffix) else name + suffix)
    if not entry.is_file():
        return None
    if isinstance(entry, Path):
        return entry
    return Path(_EXTRACTED.enter_context(resources.as_file(entry)))  # a zipped install: a temporary copy


def _shipped_name(kind: str, parts: tuple[str, ...]) -> str | None:
    """The file name that ``parts`` (a relative path's components) gives to a shipped file, if any."""
    folder, _ = _check_kind(kind)
    prefixes = {(), tuple(Path(folder).parts), (Path(folder).name,)}
    if len(parts) >= 1 and tuple(parts[:-1]) in prefixes:
        return parts[-1]
    return None


def resolve(kind: str, path: str | os.PathLike) -> Path:
    """``path`` when it exists, else the shipped file it names (see the module docstring), else ``path``.

    A path that neither exists nor names a shipped file is returned unchanged, so the reader reports
    it as missing.
    """
    given = Path(path)
    if given.exists() or given.is_absolute():
        return given
    name = _shipped_name(kind, given.parts)
    found = shipped_file(kind, name) if name is not None else None
    return given if found is None else found


__all__ = ["KINDS", "resolve", "shipped_dir", "shipped_file", "shipped_names"]
