"""The on-disk container: one safetensors file, JSON metadata in its header, written atomically.

Layout (safetensors): 8 bytes little-endian header length ``L``, ``L`` bytes of JSON header, then
the raw tensor bytes. The header's ``__metadata__`` (str -> str) holds

``format``           ``"aicbf-torch/observer"``
``format_version``   ``"1"``
``<section>``        one JSON document per section (architecture, dims, system, law, provenance,
                     shapes, checksums; see :mod:`aicbf_torch.checkpoints.observer`)
``metadata_sha256``  SHA-256 of the canonical JSON of every other entry

and ``checksums`` maps each tensor name to the SHA-256 of its bytes. Reading never unpickles:
the bytes are parsed by this module and by ``safetensors.torch.load``, both of which only ever
create plain tensors.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as _st_load
from safetensors.torch import save as _st_save

from ..atomic import atomic_write_bytes
from ..exceptions import CheckpointError

FORMAT_NAME = "aicbf-torch/observer"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
MAX_HEADER_BYTES = 100_000_000

_REMAKE = "re-create it with `aicbf train-observer SCENARIO --out PATH` or save_observer()"


def tensor_sha256(tensor: torch.Tensor) -> str:
    """SHA-256 (hex) of a tensor's raw little-endian bytes, as safetensors stores them."""
    flat = tensor.detach().to("cpu").contiguous().reshape(-1)
    return hashlib.sha256(flat.view(torch.uint8).numpy().tobytes()).hexdigest()


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as the strings ``"inf"``, ``"-inf"``, ``"nan"`` and tuples as lists."""
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, torch.Tensor):
        return json_safe(value.detach().cpu().tolist())
    if value is None or isinstance(value, (str, bool, int, float)):
        return value
    if hasattr(value, "item"):
        return json_safe(value.item())
    return str(value)


def _dumps(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def metadata_digest(metadata: dict[str, str]) -> str:
    """SHA-256 of the canonical JSON of ``metadata`` without its ``metadata_sha256`` entry."""
    body = {k: v for k, v in metadata.items() if k != "metadata_sha256"}
    return hashlib.sha256(_dumps(body).encode("utf-8")).hexdigest()


def seal(sections: dict[str, Any], tensors: dict[str, torch.Tensor]) -> dict[str, str]:
    """The header metadata for ``sections`` (JSON-able values) and ``tensors``, checksums included."""
    metadata = {"format": FORMAT_NAME, "format_version": str(FORMAT_VERSION)}
    for key, value in sections.items():
        metadata[key] = _dumps(json_safe(value))
    metadata["shapes"] = _dumps({name: list(t.shape) for name, t in tensors.items()})
    metadata["dtypes"] = _dumps({name: str(t.dtype).removeprefix("torch.") for name, t in tensors.items()})
    metadata["checksums"] = _dumps({name: tensor_sha256(t) for name, t in tensors.items()})
    metadata["metadata_sha256"] = metadata_digest(metadata)
    return metadata


def encode(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> bytes:
    """The safetensors bytes of ``tensors`` (made contiguous, on the CPU) with ``metadata``."""
    plain = {name: t.detach().to("cpu").contiguous() for name, t in tensors.items()}
    return _st_save(plain, metadata=metadata)


# -- atomic write ----------------------------------------------------------------------------------
def atomic_write(path: str | os.PathLike, data: bytes) -> Path:
    """Write checkpoint bytes with :func:`aicbf_torch.atomic.atomic_write_bytes` (old file or new one, never a mix).

    A directory as ``path`` or an ``OSError`` on the way becomes a :class:`CheckpointError`; any
    previous file at ``path`` is then unchanged.
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(
            f"checkpoint path {str(path)!r} is a directory; give a file name, e.g. {path}/observer.safetensors"
        )
    try:
        return atomic_write_bytes(path, data)
    except OSError as exc:
        raise CheckpointError(
            f"could not write checkpoint {str(path)!r}: {exc}; any previous file there is unchanged — "
            "free disk space or fix the permissions and save again"
        ) from exc


# -- reading -----------------------------------------------------------------------------------------
def _sniff(path: str, data: bytes) -> None:
    """Refuse pickles, ``torch.save`` archives and other non-safetensors files with a clear message.

    A safetensors header always starts with ``{`` right after the 8-byte length field.
    """
    if data[8:9] == b"{":
        return
    never = f"aicbf-torch never unpickles files; {_REMAKE} from a trusted source"
    if data[:4] == b"PK\x03\x04":
        raise CheckpointError(
            f"{path!r} is a zip archive (e.g. torch.save output), not a safetensors checkpoint; {never}"
        )
    if data[:1] == b"\x80" or data[:1] in (b"(", b"c", b"]", b"}"):
        raise CheckpointError(f"{path!r} looks like a Python pickle, not a safetensors checkpoint; {never}")


def read_container(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and header metadata of the checkpoint at ``path``, after every integrity check.

    Checks, in order: the safetensors framing (header length, JSON), the format name and version,
    the metadata checksum, the declared shapes/dtypes against the stored tensors, and each tensor's
    SHA-256. Any failure raises :class:`CheckpointError` naming the file and the fix.
    """
    name = str(path)
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {name!r} does not exist; check the path or {_REMAKE}") from None
    except IsADirectoryError:
        raise CheckpointError(f"checkpoint path {name!r} is a directory; give the .safetensors file") from None
    _sniff(name, data)
    corrupt = f"checkpoint {name!r} is truncated or corrupted"
    if len(data) < 8:
        raise CheckpointError(f"{corrupt}: only {len(data)} bytes; {_REMAKE}")
    (header_len,) = struct.unpack("<Q", data[:8])
    if header_len > MAX_HEADER_BYTES or 8 + header_len > len(data):
        raise CheckpointError(
            f"{corrupt}: its header claims {header_len} bytes but the file holds {len(data) - 8} after the "
            f"length field; {_REMAKE}"
        )
    try:
        header = json.loads(data[8 : 8 + header_len].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{corrupt}: its header is not valid JSON ({exc}); {_REMAKE}") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{corrupt}: its header is not a JSON object; {_REMAKE}")
    metadata = header.get("__metadata__")
    if not isinstance(metadata, dict) or "format" not in metadata:
        raise CheckpointError(
            f"{name!r} is a safetensors file without aicbf-torch observer metadata (no 'format' entry); "
            f"it was not written by save_observer — {_REMAKE}"
        )
    if metadata.get("format") != FORMAT_NAME:
        raise CheckpointError(
            f"{name!r} has format {metadata.get('format')!r}, expected {FORMAT_NAME!r}; it is not an observer "
            f"checkpoint — {_REMAKE}"
        )
    version = metadata.get("format_version")
    if not isinstance(version, str) or not version.isdigit() or int(version) not in SUPPORTED_VERSIONS:
        from .. import __version__

        raise CheckpointError(
            f"checkpoint {name!r} has format version {version!r}; this aicbf-torch ({__version__}) reads "
            f"version(s) {', '.join(map(str, SUPPORTED_VERSIONS))} — upgrade aicbf-torch to read it, or {_REMAKE}"
        )
    if not all(isinstance(v, str) for v in metadata.values()):
        raise CheckpointError(f"{corrupt}: a metadata value is not a string; {_REMAKE}")
    if metadata.get("metadata_sha256") != metadata_digest(metadata):
        raise CheckpointError(
            f"{corrupt}: the metadata checksum does not match (metadata edited or damaged); {_REMAKE}"
        )
    try:
        tensors = _st_load(data)
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error types
        raise CheckpointError(f"{corrupt}: safetensors could not read the tensors ({exc}); {_REMAKE}") from None
    shapes = decode_section(name, metadata, "shapes")
    dtypes = decode_section(name, metadata, "dtypes")
    checksums = decode_section(name, metadata, "checksums")
    for section, value in (("shapes", shapes), ("dtypes", dtypes), ("checksums", checksums)):
        if not isinstance(value, dict) or set(value) != set(tensors):
            raise CheckpointError(
                f"checkpoint {name!r}: the metadata '{section}' names tensors "
                f"{sorted(value) if isinstance(value, dict) else value!r} but the file stores {sorted(tensors)}; "
                f"{_REMAKE}"
            )
    for key, t in tensors.items():
        if shapes[key] != list(t.shape):
            raise CheckpointError(
                f"checkpoint {name!r}: tensor {key!r} has shape {tuple(t.shape)} but the metadata declares "
                f"shape {shapes[key]}; {_REMAKE}"
            )
        if dtypes[key] != str(t.dtype).removeprefix("torch."):
            raise CheckpointError(
                f"checkpoint {name!r}: tensor {key!r} has dtype {t.dtype} but the metadata declares "
                f"{dtypes[key]}; {_REMAKE}"
            )
        if checksums[key] != tensor_sha256(t):
            raise CheckpointError(
                f"{corrupt}: the SHA-256 checksum of tensor {key!r} does not match (file damaged or edited); "
                f"{_REMAKE}"
            )
    return tensors, metadata


def decode_section(path: str, metadata: dict[str, str], key: str) -> Any:
    """The JSON document stored under ``key`` in the metadata."""
    if key not in metadata:
        raise CheckpointError(f"checkpoint {path!r} lacks the metadata entry {key!r}; {_REMAKE}")
    try:
        return json.loads(metadata[key])
    except json.JSONDecodeError as exc:
        raise CheckpointError(
            f"checkpoint {path!r}: metadata entry {key!r} is not valid JSON ({exc}); {_REMAKE}"
        ) from None
