"""Observer checkpoints: safetensors files with JSON metadata, atomic saves, no unpickling.

>>> from aicbf_torch.checkpoints import save_observer, load_observer
>>> save_observer(result.bank, "paper.safetensors", law_config=cfg.law)  # doctest: +SKIP
>>> bank, info = load_observer("paper.safetensors")  # doctest: +SKIP

Training observers and warm-starting runs from a checkpoint live in :mod:`aicbf_torch.training`.
See :mod:`aicbf_torch.checkpoints.format` for the file layout and ``checkpoints/README.md`` for the
shipped files.
"""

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
