"""What a checkpoint holds, read without unpickling: ``aicbf checkpoint inspect PATH``.

:func:`describe_checkpoint` reads the file with the container's integrity checks (safetensors bytes
and JSON metadata only; nothing is unpickled, no module is built) and returns a JSON-able dict;
:func:`format_description` renders it as text. A diverged checkpoint (NaN or Inf in a tensor) is
described too, with the count of non-finite entries per tensor, although it cannot be loaded.
"""

from __future__ import annotations

import hashlib
import os
from typing import Any

import torch

from .format import read_container, read_regular_file
from .observer import _info

_PROVENANCE_KEYS = ("scenario", "seed", "mode", "T", "dt", "steps", "learning", "package_version", "torch_version",
                    "git_commit", "created_utc", "selection")
"""The provenance entries shown (the full scenario config and metrics stay in the file)."""
_METRIC_KEYS = ("collisions", "min_true_distance", "goal_error", "final_est_error")
"""The final metrics of the training run shown in the text."""


def describe_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """A JSON-able description of the checkpoint at ``path`` (a shipped name such as ``paper`` works too).

    Keys: ``path``, ``file_bytes``, ``sha256`` (of the whole file), ``format``, ``format_version``,
    ``architecture`` (network, width, activation, depth, ...), ``dims`` (``batch B, n_agents N,
    state_dim n, output_dim p``), ``reference``, ``law`` (name and settings, or None), ``scenario``
    (the provenance: scenario, seed, T, dt, versions, ...), ``final_metrics`` (when recorded) and
    ``tensors`` (name -> ``shape``, ``dtype``, ``nonfinite`` entries). Raises
    :class:`~aicbf_torch.exceptions.CheckpointError` for a missing, damaged or foreign file.
    """
    from ..data import resolve

    path = resolve("checkpoints", path)
    tensors, metadata = read_container(path, allow_nonfinite=True)
    info = _info(str(path), tensors, metadata)
    data = read_regular_file(path)
    prov = info.provenance
    return {
        "path": str(path),
        "file_bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "format": metadata["format"],
        "format_version": info.format_version,
        "architecture": info.architecture,
        "dims": {"batch": info.batch, "n_agents": info.n_agents, "state_dim": info.state_dim,
                 "output_dim": info.output_dim},
        "reference": str(info.system.get("reference", "origin")),
        "law": info.law,
        "scenario": {key: prov[key] for key in _PROVENANCE_KEYS if key in prov},
        "final_metrics": prov.get("final_metrics"),
        "tensors": {name: {"shape": list(t.shape), "dtype": str(t.dtype).removeprefix("torch."),
                           "nonfinite": _nonfinite(t)}
                    for name, t in sorted(tensors.items())},
    }


def _nonfinite(t: torch.Tensor) -> int:
    if not (t.is_floating_point() or t.is_complex()):
        return 0
    return int((~torch.isfinite(t)).sum())


def _settings(values: dict[str, Any] | None, skip: tuple[str, ...] = ()) -> str:
    if not values:
        return "(none)"
    return ", ".join(f"{k}={v}" for k, v in values.items() if k not in skip)


def format_description(desc: dict[str, Any]) -> str:
    """The text ``aicbf checkpoint inspect`` prints for a :func:`describe_checkpoint` result."""
    arch, dims = desc["architecture"], desc["dims"]
    law = desc["law"]
    lines = [
        f"checkpoint   {desc['path']}",
        f"format       {desc['format']} version {desc['format_version']}, {desc['file_bytes']} bytes",
        f"sha256       {desc['sha256']}",
        f"network      {arch.get('network')}: "
        + _settings(arch, skip=("network", "parameters", "buffers")),
        f"observers    B={dims['batch']} scenario(s) x N={dims['n_agents']} external agent(s), "
        f"state n={dims['state_dim']}, output p={dims['output_dim']}, model centred at {desc['reference']}",
        "law          " + ("(none recorded)" if law is None else f"{law.get('name')}: {_settings(law, ('name',))}"),
        "scenario     " + _settings(desc["scenario"]),
    ]
    metrics = desc["final_metrics"]
    if isinstance(metrics, list):
        metrics = metrics[0] if metrics else {}
    metrics = metrics if isinstance(metrics, dict) else {}
    shown = {k: metrics[k] for k in _METRIC_KEYS if k in metrics}
    if shown:
        lines.append("trained run  " + _settings(shown) + " (scenario 0)")
    lines.append("tensors")
    width = max((len(name) for name in desc["tensors"]), default=0)
    for name, t in desc["tensors"].items():
        shape = "(" + ", ".join(map(str, t["shape"])) + ")"
        bad = f"  {t['nonfinite']} NaN/Inf entries" if t["nonfinite"] else ""
        lines.append(f"  {name:{width}s}  {shape:18s} {t['dtype']}{bad}")
    return "\n".join(lines)


__all__ = ["describe_checkpoint", "format_description"]
