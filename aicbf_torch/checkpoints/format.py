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
import stat
import struct
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as _st_load
from safetensors.torch import save as _st_save

from ..atomic import atomic_write_bytes, file_kind
from ..exceptions import CheckpointError

FORMAT_NAME = "aicbf-torch/observer"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
MAX_HEADER_BYTES = 100_000_000
MAX_TENSOR_RANK = 16
"""The most dimensions a stored tensor may declare (observer tensors have at most 4)."""
DTYPE_SIZES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1, "U64": 8,
               "U32": 4, "U16": 2, "U8": 1, "BOOL": 1, "F8_E4M3": 1, "F8_E5M2": 1, "C64": 8, "C128": 16}
"""Bytes per element of the safetensors dtypes this reader accepts."""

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


def available_memory_bytes() -> int | None:
    """The memory this process can still allocate, in bytes, or None when unknown.

    ``MemAvailable`` of ``/proc/meminfo`` (Linux), else the free physical pages of ``os.sysconf``,
    capped by a container (cgroup) memory limit and by the address-space limit ``RLIMIT_AS`` when
    one is set.
    """
    available: int | None = None
    try:
        with open("/proc/meminfo", "rb") as fh:
            for line in fh.read(65536).splitlines():
                if line.startswith(b"MemAvailable:"):
                    available = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        available = None
    if available is None:
        try:
            available = int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
        except (AttributeError, OSError, ValueError):
            available = None
    container = _cgroup_memory_left()
    if container is not None:
        available = container if available is None else min(available, container)
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        unlimited = resource.RLIM_INFINITY
    except (ImportError, OSError, ValueError, AttributeError):
        soft, unlimited = -1, -1
    if soft >= 0 and soft != unlimited:
        remaining = soft - _address_space_in_use()
        available = remaining if available is None else min(available, remaining)
    return None if available is None else max(0, available)


def _cgroup_memory_left() -> int | None:
    """Bytes left under this container's memory limit (cgroup v2, then v1), None without a limit."""
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            with open(limit_file, "rb") as fh:
                limit = fh.read(64).strip()
            with open(usage_file, "rb") as fh:
                usage = int(fh.read(64).strip())
        except (OSError, ValueError):
            continue
        if limit == b"max" or not limit.isdigit() or int(limit) >= 2**62:
            return None
        return max(0, int(limit) - usage)
    return None


def _address_space_in_use() -> int:
    """This process's virtual memory size (``VmSize`` of ``/proc/self/status``) in bytes, 0 when unknown."""
    try:
        with open("/proc/self/status", "rb") as fh:
            for line in fh.read(65536).splitlines():
                if line.startswith(b"VmSize:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def format_bytes(n: float) -> str:
    """``n`` bytes as a short human-readable size, e.g. ``'3.2 GB'``."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} PB"


def read_regular_file(path: str | os.PathLike, what: str = "checkpoint") -> bytes:
    """The bytes of the regular file at ``path``, read up to the size ``os.fstat`` reports.

    Devices (``/dev/zero``), pipes, sockets and directories are refused with a
    :class:`CheckpointError` before any read, so an endless stream is never consumed; a file
    larger than the memory available is refused too.
    """
    name = str(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise CheckpointError(
            f"{what} {name!r} does not exist; check the path{_shipped_hint(what)} or {_REMAKE}"
        ) from None
    except OSError as exc:
        raise CheckpointError(f"cannot read {what} {name!r}: {exc.strerror or exc}") from None
    _require_regular(name, st.st_mode, what)
    flags = os.O_RDONLY | getattr(os, "O_BINARY", 0) | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise CheckpointError(f"cannot read {what} {name!r}: {exc.strerror or exc}") from None
    with open(fd, "rb", buffering=0) as fh:
        st = os.fstat(fd)  # the file actually opened (the path may have been replaced meanwhile)
        _require_regular(name, st.st_mode, what)
        size = st.st_size
        available = available_memory_bytes()
        if available is not None and size > available:
            raise CheckpointError(
                f"{what} {name!r} holds {format_bytes(size)} but only {format_bytes(available)} of memory is "
                "available to read it; free memory, or check that this is the right file"
            )
        buffer = bytearray(size)
        got = 0
        with memoryview(buffer) as view:
            while got < size:
                try:
                    n = fh.readinto(view[got:])
                except OSError as exc:
                    raise CheckpointError(f"cannot read {what} {name!r}: {exc.strerror or exc}") from None
                if not n:
                    break  # the file shrank while being read: the integrity checks report the truncation
                got += n
        del buffer[got:]
        return bytes(buffer)


def _shipped_hint(what: str) -> str:
    if what != "checkpoint":
        return ""
    from ..data import shipped_names

    names = shipped_names("checkpoints")
    return f", name a shipped checkpoint ({', '.join(names)})" if names else ""


def _require_regular(name: str, mode: int, what: str) -> None:
    if stat.S_ISDIR(mode):
        raise CheckpointError(f"{what} path {name!r} is a directory; give the .safetensors file")
    if not stat.S_ISREG(mode):
        kind = file_kind(mode)
        raise CheckpointError(
            f"{what} {name!r} is {kind}, not a regular file; only regular .safetensors files are read — give the "
            "path of a checkpoint file"
        )


def _check_layout(name: str, header: dict[str, Any], payload: int) -> None:
    """Refuse tensor entries whose dtype, shape and byte range do not fit each other and the file.

    Run before any tensor is created, so a header claiming huge shapes never leads to an
    allocation: every tensor's ``shape x dtype size`` must equal its ``data_offsets`` range and the
    ranges must tile the ``payload`` bytes that follow the header exactly.
    """
    bad = f"checkpoint {name!r} is corrupted or crafted"
    spans = []
    for key, entry in header.items():
        if key == "__metadata__":
            continue
        where = f"tensor {key!r} in the file header"
        if not isinstance(entry, dict):
            raise CheckpointError(f"{bad}: {where} is not an object; {_REMAKE}")
        dtype, shape, offsets = entry.get("dtype"), entry.get("shape"), entry.get("data_offsets")
        if not isinstance(dtype, str) or dtype not in DTYPE_SIZES:
            raise CheckpointError(f"{bad}: {where} has the unknown dtype {dtype!r}; {_REMAKE}")
        largest = max(payload, 1)
        if (not isinstance(shape, list) or len(shape) > MAX_TENSOR_RANK
                or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= largest for d in shape)):
            raise CheckpointError(
                f"{bad}: {where} declares the shape {_short(shape)}; a shape is a list of at most "
                f"{MAX_TENSOR_RANK} sizes, each at most the {payload} data bytes of the file; {_REMAKE}"
            )
        if (not isinstance(offsets, list) or len(offsets) != 2
                or not all(isinstance(o, int) and not isinstance(o, bool) for o in offsets)
                or not 0 <= offsets[0] <= offsets[1] <= payload):
            raise CheckpointError(
                f"{bad}: {where} has the data range {_short(offsets)} outside the {payload} data bytes of the file; "
                f"{_REMAKE}"
            )
        need = math.prod(shape) * DTYPE_SIZES[dtype]
        if need != offsets[1] - offsets[0]:
            raise CheckpointError(
                f"{bad}: {where} declares shape {shape} of {dtype} ({need} bytes) but its data range holds "
                f"{offsets[1] - offsets[0]} bytes; {_REMAKE}"
            )
        spans.append((offsets[0], offsets[1], key))
    position = 0
    for begin, end, key in sorted(spans):
        if begin != position:
            raise CheckpointError(
                f"{bad}: the data of tensor {key!r} starts at byte {begin}, expected {position} (gaps or overlaps "
                f"between tensors); {_REMAKE}"
            )
        position = end
    if position != payload:
        raise CheckpointError(
            f"{bad}: the header's tensors take {position} bytes but the file holds {payload} data bytes after the "
            f"header; {_REMAKE}"
        )


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _check_finite(name: str, tensors: dict[str, torch.Tensor]) -> None:
    for key, t in sorted(tensors.items()):
        if (t.is_floating_point() or t.is_complex()) and t.numel():
            finite = torch.isfinite(t)
            if not bool(finite.all()):
                bad = int((~finite).sum())
                kinds = " and ".join(k for k, m in (("NaN", torch.isnan(t)), ("Inf", torch.isinf(t))) if bool(m.any()))
                raise CheckpointError(
                    f"checkpoint {name!r}: tensor {key!r} holds {kinds} ({bad} of {t.numel()} entries); the observer "
                    "was saved after it diverged and cannot be used — retrain it (e.g. smaller alpha or dt) and "
                    "save again"
                )


def read_container(
    path: str | os.PathLike, *, allow_nonfinite: bool = False
) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and header metadata of the checkpoint at ``path``, after every integrity check.

    Checks, in order: that ``path`` is a regular file (read no further than its size), the
    safetensors framing (header length, JSON), the format name and version, the metadata checksum,
    each tensor's dtype, shape and byte range against the file (before any tensor is created), the
    declared shapes/dtypes against the stored tensors, each tensor's SHA-256 and, unless
    ``allow_nonfinite``, that no tensor holds NaN or Inf. Any failure raises
    :class:`CheckpointError` naming the file and the fix.
    """
    name = str(path)
    data = read_regular_file(path)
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
    except RecursionError:
        raise CheckpointError(f"{corrupt}: its header nests JSON too deeply to be a checkpoint; {_REMAKE}") from None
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
    _check_layout(name, header, len(data) - 8 - header_len)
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
    if not allow_nonfinite:
        _check_finite(name, tensors)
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
    except RecursionError:
        raise CheckpointError(
            f"checkpoint {path!r}: metadata entry {key!r} nests JSON too deeply; {_REMAKE}"
        ) from None
