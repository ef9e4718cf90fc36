"""Observer checkpoints: safetensors files with JSON metadata, atomic saves, no unpickling.

>>> from aicbf_torch.checkpoints import save_observer, load_observer
>>> save_observer(result.bank, "paper.safetensors", law_config=cfg.law)  # doctest: +SKIP
>>> bank, info = load_observer("paper.safetensors")  # doctest: +SKIP

Training observers and warm-starting runs from a checkpoint live in :mod:`aicbf_torch.training`.
See :mod:`aicbf_torch.checkpoints.format` for the file layout and ``checkpoints/README.md`` for the
shipped files.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .._lazy import lazy_exports

_LAZY: dict[str, str] = {
    "describe_checkpoint": ".describe",
    "format_description": ".describe",
    "export_observer": ".export",
    "FORMAT_NAME": ".format",
    "FORMAT_VERSION": ".format",
    "SUPPORTED_VERSIONS": ".format",
    "atomic_write": ".format",
    "read_container": ".format",
    "tensor_sha256": ".format",
    "CheckpointInfo": ".observer",
    "architecture_mismatches": ".observer",
    "default_provenance": ".observer",
    "git_commit": ".observer",
    "law_to_dict": ".observer",
    "load_into": ".observer",
    "load_observer": ".observer",
    "read_checkpoint": ".observer",
    "read_checkpoint_info": ".observer",
    "save_observer": ".observer",
}
"""Each public name and the submodule it comes from (imported on first use, so that a light submodule
such as the command line's parser builder imports no torch)."""

if TYPE_CHECKING:
    from .describe import describe_checkpoint, format_description
    from .export import export_observer
    from .format import FORMAT_NAME, FORMAT_VERSION, SUPPORTED_VERSIONS, atomic_write, read_container, tensor_sha256
    from .observer import (
        CheckpointInfo,
        architecture_mismatches,
        default_provenance,
        git_commit,
        law_to_dict,
        load_into,
        load_observer,
        read_checkpoint,
        read_checkpoint_info,
        save_observer,
    )

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "SUPPORTED_VERSIONS",
    "CheckpointInfo",
    "architecture_mismatches",
    "atomic_write",
    "default_provenance",
    "describe_checkpoint",
    "export_observer",
    "format_description",
    "git_commit",
    "law_to_dict",
    "load_into",
    "load_observer",
    "read_checkpoint",
    "read_checkpoint_info",
    "read_container",
    "save_observer",
    "tensor_sha256",
]
