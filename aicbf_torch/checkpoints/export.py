"""A trained observer usable outside the toolkit: its rates function as a ``torch.export`` program or ONNX.

The exported function is the observer bank's vector field (eq. 12 with the trained weights)::

    zhat_dot = rates(zhat, y)
    zhat      (B, N, n)  the observer state: estimates of the N external agents in B scenarios
    y         (B, N, p)  the measured outputs y = C z of those agents
    zhat_dot  (B, N, n)  d zhat / dt = A_c zhat + N_theta(zhat) + H y - A zref

with the checkpoint's dtype (float64 for the shipped ones) and its ``B`` and ``N`` (every scenario and
agent has weights of its own, so these sizes are fixed). The weights, ``A_c = A - H C``, ``H`` and
the model centre ``A zref`` are constants of the program; integrating ``zhat`` (and learning further)
is left to the caller. A ``.pt2`` file loads with ``torch.export.load(path).module()`` and an ONNX file
runs in any ONNX runtime, neither importing aicbf_torch. The ``.pt2`` file also holds this signature as
``signature.json`` (``torch.export.load(path, extra_files={"signature.json": ""})``).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..atomic import temp_name
from ..exceptions import ConfigError
from ..observers.bank import ObserverBank
from ..resources import check_free_space
from .export_formats import FORMATS, SUFFIXES


@dataclass(frozen=True)
class ExportedSignature:
    """The exported function's inputs and output, each ``(name, shape, dtype)``."""

    inputs: tuple[tuple[str, tuple[int, ...], str], ...]
    output: tuple[str, tuple[int, ...], str]
    format: str
    path: str

    def describe(self) -> str:
        """One line per input and the output, e.g. ``input  zhat (1, 4, 4) float64``."""
        lines = [f"input   {name} {shape} {dtype}" for name, shape, dtype in self.inputs]
        name, shape, dtype = self.output
        lines.append(f"output  {name} {shape} {dtype}")
        return "\n".join(lines)


class ObserverRates(nn.Module):
    """``forward(zhat (B, N, n), y (B, N, p)) -> zhat_dot (B, N, n)``: the bank's rates, weights held fixed."""

    def __init__(self, bank: ObserverBank) -> None:
        super().__init__()
        self.bank = bank

    def forward(self, zhat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.bank.rates(zhat, y)


def signature(bank: ObserverBank, fmt: str, path: str | os.PathLike) -> ExportedSignature:
    """The inputs and output of ``bank``'s exported rates."""
    B, N, n, p = bank.batch, bank.n_agents, bank.state_dim, bank.output_dim
    dtype = str(bank.zhat.dtype).removeprefix("torch.")
    return ExportedSignature(inputs=(("zhat", (B, N, n), dtype), ("y", (B, N, p), dtype)),
                             output=("zhat_dot", (B, N, n), dtype), format=fmt, path=str(path))


def example_inputs(bank: ObserverBank, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Random ``(zhat (B, N, n), y (B, N, p))`` of the bank's dtype and device, around its estimates."""
    like = bank.zhat.detach()
    zhat = like + torch.randn(like.shape, generator=generator, dtype=like.dtype).to(like.device)
    y = zhat @ bank.C.T + 0.1 * torch.randn((*like.shape[:2], bank.output_dim), generator=generator,
                                            dtype=like.dtype).to(like.device)
    return zhat, y


def export_observer(
    source: ObserverBank | str | os.PathLike,
    out: str | os.PathLike,
    fmt: str = "torch-export",
    *,
    module: nn.Module | None = None,
) -> ExportedSignature:
    """Export the rates of an observer bank (or of the checkpoint at ``source``) to ``out``.

    ``fmt`` is ``"torch-export"`` (``torch.export.export`` + ``torch.export.save``) or ``"onnx"``
    (``torch.onnx.export(..., dynamo=True)``, which needs ``pip install 'aicbf-torch[export]'``). Either way
    ``out`` is one file holding the program and its weights (ONNX without an external ``.data`` file).
    A checkpoint of a user network needs ``module=`` a fresh instance of it (as for ``load_observer``).
    Returns the signature (see the module docstring). Raises :class:`ConfigError` for an unknown format
    or a program the exporter cannot produce, naming why.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"export format {fmt!r} is unknown; use one of {', '.join(FORMATS)}")
    if isinstance(source, ObserverBank):
        bank = source
    else:
        from .observer import load_observer

        bank, _ = load_observer(source, module=module)
    out = Path(out)
    if out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is a directory; give a file name, e.g. {out}/observer{SUFFIXES[fmt]}")
    out.parent.mkdir(parents=True, exist_ok=True)
    rates = ObserverRates(bank).eval()
    inputs = example_inputs(bank)
    sig = signature(bank, fmt, out)
    weights = sum(p.numel() * p.element_size() for p in bank.parameters())
    weights += sum(b.numel() * b.element_size() for b in bank.buffers())
    check_free_space(out.parent, EXPORT_FACTOR * weights + EXPORT_BASE_BYTES, what=f"the {fmt} export",
                     fix="export a smaller bank")
    program = _torch_export(rates, inputs) if fmt == "torch-export" else None
    folder = out.parent / temp_name(out.name)  # a private folder beside out: the file keeps its own name in it
    temp = folder / out.name
    try:
        folder.mkdir()
        if program is not None:
            try:
                torch.export.save(program, temp, extra_files={"signature.json": json.dumps(asdict(sig))})
            except (OSError, RuntimeError) as exc:
                raise ConfigError(f"could not write {out}: {exc}; check the folder's permissions and the free "
                                  "space") from exc
        else:
            _onnx_export(rates, inputs, temp, out)
        os.replace(temp, out)  # a file of that name is replaced only by a complete export
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return sig


EXPORT_FACTOR = 4
"""Bytes an export may take per byte of the bank's weights and buffers (the program holds them once, with
constants and the archive's overhead)."""
EXPORT_BASE_BYTES = 2 * 10**6
"""Bytes an export of the smallest bank may take (the program's graph; measured 47 kB for ``paper``)."""


def _torch_export(rates: nn.Module, inputs: tuple[torch.Tensor, ...]) -> Any:
    try:
        with torch.no_grad():
            return torch.export.export(rates, inputs)
    except Exception as exc:  # noqa: BLE001 - the exporter raises many kinds; all mean "cannot trace this network"
        raise ConfigError(
            f"torch.export could not trace the observer's rates ({type(exc).__name__}: {_first_line(exc)}); the "
            "network must be traceable (no data-dependent Python control flow)"
        ) from exc


def _onnx_export(rates: nn.Module, inputs: tuple[torch.Tensor, ...], temp: Path, out: Path) -> None:
    """Write the ONNX program of ``rates`` to ``temp`` (named ``out`` in messages)."""
    missing = [name for name in ("onnx", "onnxscript") if not _importable(name)]
    if missing:
        raise ConfigError(
            f"ONNX export needs {' and '.join(missing)}, which are not installed; pip install 'aicbf-torch[export]' "
            "(or use --format torch-export)"
        )
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore", FutureWarning)
            torch.onnx.export(rates, inputs, str(temp), dynamo=True, input_names=["zhat", "y"],
                              output_names=["zhat_dot"], verbose=False, report=False, external_data=False)
    except OSError as exc:
        raise ConfigError(f"could not write {out}: {exc.strerror or exc}; check the folder's permissions and the "
                          "free space") from exc
    except Exception as exc:  # noqa: BLE001 - the exporter raises many kinds; all mean "this network has no ONNX form"
        if isinstance(exc.__cause__, OSError):
            raise ConfigError(f"could not write {out}: {exc.__cause__}; check the folder's permissions and the free "
                              "space") from exc
        raise ConfigError(
            f"ONNX export of the observer's rates failed ({type(exc).__name__}: {_first_line(exc)}); an operator "
            "of this network has no ONNX form in this torch — use --format torch-export"
        ) from exc
    finally:
        quiet.setLevel(level)


def _importable(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else ""


__all__ = ["FORMATS", "SUFFIXES", "ExportedSignature", "ObserverRates", "example_inputs", "export_observer",
           "signature"]
