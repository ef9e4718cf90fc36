"""Save and load observer banks (weights, estimates, ``A, C, H``, architecture, law, provenance).

A checkpoint stores every tensor of :meth:`ObserverBank.state_dict` (``A, C, H, A_c, C_pinv,
A_c_inv``, the estimates ``zhat (B, N, n)`` and the approximator's parameters and buffers) and the
JSON sections

``architecture``  ``approximator.architecture()`` (network name, width, depth, activation, ...);
                  for a user module also its parameter names and per-agent shapes
``dims``          ``{"batch": B, "n_agents": N, "state_dim": n, "output_dim": p}``
``system``        ``{"A": (n, n), "C": (p, n), "H": (n, p)}`` as nested lists and ``reference`` (where the
                  linear model is centred, see :class:`ObserverBank`; ``origin`` when absent)
``law``           the learning law and its hyperparameters, or ``null``
``provenance``    scenario, seed, steps, final metrics, package/torch versions, git commit, time

Tensors with leading ``(B, N)`` dimensions (``zhat`` and the approximator's parameters) are the
per-agent ones: :func:`save_observer` can select scenarios/agents from them, and the loaders
broadcast a checkpoint with ``B = 1`` (or ``N = 1``) to a bank of any batch size (agent count).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import subprocess
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..exceptions import CheckpointError, ConfigError
from ..laws.config import LawConfig
from ..observers.approximators import Approximator, StackedModule, build_approximator
from ..observers.bank import ObserverBank
from .format import (
    FORMAT_VERSION,
    atomic_write,
    available_memory_bytes,
    decode_section,
    encode,
    format_bytes,
    json_safe,
    read_container,
    seal,
)

SECTIONS = ("architecture", "dims", "system", "law", "provenance")
# Architecture entries that only set the initial values, which the checkpoint's tensors replace.
_INIT_ONLY = ("seed",)
# For the named networks: architecture entry -> (stored tensor, dimension) that must equal it.
_SIZED_BY = {
    "linear_in_w": {"width": ("approximator.V", 0)},
    "mlp": {"width": ("approximator.weights.0", 2)},
}
# Copies of the bank's tensors alive at once while load_observer builds it (built, broadcast clone).
_LOAD_COPIES = 2


@dataclass
class CheckpointInfo:
    """What a checkpoint's metadata says, after its integrity checks.

    Attributes:
        path: the file read.
        format_version: the container format version (currently 1).
        architecture: the approximator's description (``network``, ``width``, ``activation``, ...).
        batch, n_agents, state_dim, output_dim: ``B, N, n, p`` of the saved bank.
        system: ``{"A": (n, n), "C": (p, n), "H": (n, p)}`` as nested lists.
        law: the learning law and hyperparameters (``LawConfig`` fields, ``dt`` when known) or None.
        provenance: scenario, seed, steps, final metrics, package version, git commit, ...
        checksums: SHA-256 (hex) of each stored tensor's bytes.
    """

    path: str
    format_version: int
    architecture: dict
    batch: int
    n_agents: int
    state_dim: int
    output_dim: int
    system: dict
    law: dict | None
    provenance: dict
    checksums: dict[str, str] = field(default_factory=dict)

    @property
    def dims(self) -> tuple[int, int, int, int]:
        """``(B, N, n, p)``."""
        return self.batch, self.n_agents, self.state_dim, self.output_dim

    def law_config(self) -> LawConfig | None:
        """The stored law as a :class:`LawConfig` (entries that are no ``LawConfig`` field are dropped)."""
        if self.law is None:
            return None
        names = {f.name for f in dataclasses.fields(LawConfig)}
        return LawConfig(**{k: v for k, v in self.law.items() if k in names})


# -- provenance ----------------------------------------------------------------------------------
def git_commit(timeout: float = 2.0) -> str | None:
    """The commit of the aicbf-torch source tree (``git rev-parse HEAD``), or None when unavailable."""
    package_dir = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--show-toplevel", "HEAD"],
            cwd=package_dir,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    lines = out.stdout.split()
    if out.returncode != 0 or len(lines) != 2:
        return None
    top, commit = Path(lines[0]), lines[1]
    if (top / "aicbf_torch" / "__init__.py").resolve() != package_dir / "__init__.py":
        return None  # the package sits inside some other repository (e.g. a venv in a project)
    if len(commit) != 40 or any(c not in "0123456789abcdef" for c in commit):
        return None
    return commit


def default_provenance() -> dict:
    """Versions, git commit and creation time, merged into every checkpoint's provenance."""
    import safetensors

    from .. import __version__

    return {
        "package": "aicbf-torch",
        "package_version": __version__,
        "git_commit": git_commit(),
        "torch_version": torch.__version__,
        "safetensors_version": safetensors.__version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def law_to_dict(law: object) -> dict | None:
    """A JSON-able description of ``law`` (a :class:`LawConfig`, an ``ObserverLaw``, a dict or None)."""
    if law is None:
        return None
    if isinstance(law, LawConfig):
        return law.to_dict()
    if isinstance(law, dict):
        return dict(law)
    from ..laws import LAWS, ObserverLaw

    if isinstance(law, ObserverLaw):
        names = [name for name in LAWS if type(law) is LAWS.get(name)]
        group = law.param_groups[0]
        out: dict[str, Any] = {
            "name": names[0] if names else f"{type(law).__module__}.{type(law).__qualname__}",
            "alpha": group["alpha"],
            "dt": group["dt"],
            "delta_th": group["delta_th"],
            "max_iters": group["max_iters"],
        }
        if hasattr(law, "rho"):
            out["rho"] = law.rho
        return out
    raise ConfigError(f"law_config must be a LawConfig, an ObserverLaw, a dict or None, got {type(law).__name__}")


# -- per-agent tensors --------------------------------------------------------------------------
def per_agent_names(bank: ObserverBank) -> set[str]:
    """State-dict names of the tensors with leading ``(B, N)`` dimensions."""
    return {"zhat"} | {f"approximator.{name}" for name, _ in bank.approximator.named_parameters()}


def _architecture(approximator: Approximator) -> dict:
    arch = dict(approximator.architecture())
    if isinstance(approximator, StackedModule):
        arch["parameters"] = {
            name: list(p.shape[2:]) for name, p in zip(approximator._names, approximator.stacked, strict=True)
        }
        arch["buffers"] = list(approximator._buffer_names)
    return arch


def _indices(name: str, value: int | list[int] | None, size: int) -> list[int] | None:
    if value is None:
        return None
    items = [value] if isinstance(value, int) else list(value)
    if not items:
        raise ConfigError(f"{name} selects nothing; give at least one index in 0..{size - 1}")
    for i in items:
        if int(i) != i or not 0 <= i < size:
            raise ConfigError(f"{name} index {i!r} is out of range; valid indices are 0..{size - 1}")
    return [int(i) for i in items]


# -- save ---------------------------------------------------------------------------------------------
def save_observer(
    bank: ObserverBank,
    path: str | os.PathLike,
    *,
    law_config: object = None,
    provenance: dict | None = None,
    agents: int | list[int] | None = None,
    scenario: int | None = None,
) -> Path:
    """Write ``bank`` (or some of its observers) to ``path`` atomically; returns the path.

    Args:
        bank: the observer bank, ``B`` scenarios of ``N`` agents.
        path: the file to write, conventionally ``*.safetensors``; parent directories are created.
        law_config: the learning law used (``LawConfig``, an ``ObserverLaw`` or a dict), stored as metadata.
        provenance: JSON-able facts about the run (scenario, seed, steps, final metrics, ...); the
            package/torch versions, git commit and creation time are added.
        agents: keep only these agents (indices into ``N``); default all.
        scenario: keep only this scenario (index into ``B``), giving a checkpoint with ``B = 1``.

    A write that fails leaves any previous file at ``path`` intact and no temporary file behind.
    """
    if not isinstance(bank, ObserverBank):
        raise ConfigError(f"save_observer needs an ObserverBank, got {type(bank).__name__}")
    b_sel = _indices("scenario", scenario, bank.batch)
    a_sel = _indices("agents", agents, bank.n_agents)
    per_agent = per_agent_names(bank)
    tensors: dict[str, torch.Tensor] = {}
    for name, t in bank.state_dict().items():
        t = t.detach()
        if name in per_agent:
            if b_sel is not None:
                t = t[b_sel]
            if a_sel is not None:
                t = t[:, a_sel]
        tensors[name] = t.to("cpu").contiguous().clone()
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            warnings.warn(
                f"saving observer checkpoint {str(path)!r}: tensor {name!r} holds NaN or Inf (a diverged "
                "observer?); the file is written but a warm start from it will fail",
                RuntimeWarning,
                stacklevel=2,
            )
            break
    B = bank.batch if b_sel is None else len(b_sel)
    N = bank.n_agents if a_sel is None else len(a_sel)
    prov = default_provenance()
    prov.update(provenance or {})
    if b_sel is not None or a_sel is not None:
        prov["selection"] = {"scenario": b_sel, "agents": a_sel, "from_dims": [bank.batch, bank.n_agents]}
    sections = {
        "architecture": _architecture(bank.approximator),
        "dims": {"batch": B, "n_agents": N, "state_dim": bank.state_dim, "output_dim": bank.output_dim},
        "system": {**{key: getattr(bank, key).detach().cpu().double().tolist() for key in ("A", "C", "H")},
                   "reference": bank.reference},
        "law": law_to_dict(law_config),
        "provenance": prov,
    }
    metadata = seal(json_safe(sections), tensors)
    return atomic_write(path, encode(tensors, metadata))


# -- load -----------------------------------------------------------------------------------------------
def _info(path: str, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> CheckpointInfo:
    sec = {key: decode_section(path, metadata, key) for key in SECTIONS}
    arch, dims, system = sec["architecture"], sec["dims"], sec["system"]
    bad = f"checkpoint {path!r}"
    if not isinstance(arch, dict) or not isinstance(arch.get("network"), str):
        raise CheckpointError(f"{bad}: its 'architecture' metadata lacks the network name; re-create the checkpoint")
    keys = ("batch", "n_agents", "state_dim", "output_dim")
    if not isinstance(dims, dict) or any(not isinstance(dims.get(k), int) or dims[k] < 1 for k in keys):
        raise CheckpointError(
            f"{bad}: its 'dims' metadata must give positive integers {', '.join(keys)}, got {dims!r}; "
            "re-create the checkpoint"
        )
    B, N, n, p = (dims[k] for k in keys)
    expected = {"A": [n, n], "C": [p, n], "H": [n, p], "zhat": [B, N, n]}
    problems = []
    for key, shape in expected.items():
        if key not in tensors:
            problems.append(f"tensor {key!r} is missing")
        elif list(tensors[key].shape) != shape:
            problems.append(f"tensor {key!r} has shape {tuple(tensors[key].shape)}, dims say {tuple(shape)}")
        if key == "zhat":
            continue
        meta = system.get(key) if isinstance(system, dict) else None
        meta_shape = _nested_shape(meta)
        if meta_shape != shape:
            problems.append(f"system {key} in the metadata has shape {meta_shape}, dims say {tuple(shape)}")
        elif key in tensors and list(tensors[key].shape) == shape:
            stored = torch.tensor(meta, dtype=torch.float64).to(tensors[key].dtype)
            if not torch.equal(stored, tensors[key]):
                problems.append(f"system {key} in the metadata differs from the stored tensor {key!r}")
    if problems:
        raise CheckpointError(f"{bad} has inconsistent metadata and tensors (wrong shapes): " + "; ".join(problems)
                              + "; re-create the checkpoint with save_observer")
    not_float = [key for key in expected if not tensors[key].is_floating_point()]
    if not_float:
        raise CheckpointError(f"{bad}: tensor(s) {not_float} are not floating point; re-create the checkpoint "
                              "with save_observer")
    law = sec["law"]
    if law is not None and not isinstance(law, dict):
        raise CheckpointError(f"{bad}: its 'law' metadata must be an object or null, got {law!r}")
    prov = sec["provenance"] if isinstance(sec["provenance"], dict) else {}
    return CheckpointInfo(
        path=path,
        format_version=int(metadata["format_version"]),
        architecture=arch,
        batch=B,
        n_agents=N,
        state_dim=n,
        output_dim=p,
        system=system,
        law=law,
        provenance=prov,
        checksums=decode_section(path, metadata, "checksums"),
    )


def _nested_shape(value: Any) -> list[int] | None:
    """The shape of a rectangular list of lists of numbers, else None."""
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        return None
    width = len(value[0])
    if any(len(r) != width for r in value):
        return None
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for r in value for v in r):
        return None
    return [len(value), width]


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], CheckpointInfo]:
    """The verified tensors and :class:`CheckpointInfo` of ``path`` (no module is built).

    A ``path`` that does not exist but names a shipped checkpoint (``paper``,
    ``checkpoints/paper.safetensors``, see :func:`aicbf_torch.data.resolve`) reads the shipped copy.
    """
    from ..data import resolve

    path = resolve("checkpoints", path)
    tensors, metadata = read_container(path)
    return tensors, _info(str(path), tensors, metadata)


def read_checkpoint_info(path: str | os.PathLike) -> CheckpointInfo:
    """The :class:`CheckpointInfo` of ``path``, after every integrity check."""
    return read_checkpoint(path)[1]


def _user_module_problems(arch: dict, module: nn.Module) -> list[str]:
    problems = []
    cls = f"{type(module).__module__}.{type(module).__qualname__}"
    if arch.get("class") != cls:
        problems.append(f"class: checkpoint {arch.get('class')}, module {cls}")
    ckpt = arch.get("parameters", {})
    mine = {name: list(p.shape) for name, p in module.named_parameters()}
    for name in sorted(set(ckpt) | set(mine)):
        if ckpt.get(name) != mine.get(name):
            problems.append(f"parameter {name}: checkpoint {ckpt.get(name)}, module {mine.get(name)}")
    return problems


def _check_architecture_sizes(tensors: dict[str, torch.Tensor], info: CheckpointInfo) -> None:
    """Refuse architecture entries that would build a network unlike the stored tensors, before building it.

    A size in the metadata (``width``, ``depth``, ...) that no stored tensor reflects would allocate
    that size before the shape checks of :func:`_copy_into` could refuse it; e.g. a header edited
    to ``width = 1e9`` would take tens of GB. Every number in the architecture (except the seed)
    must be at most the largest stored dimension (or the tensor count), and for the named networks
    ``width`` must equal the stored layer size and ``depth`` the stored layer count.
    """
    arch = info.architecture
    bad = f"checkpoint {info.path!r}"
    fix = "the metadata was edited or damaged — re-create the checkpoint with save_observer"
    largest = max((max(t.shape, default=1) for t in tensors.values()), default=0)
    bound = max(largest, len(tensors))
    for key, value in arch.items():
        if key in _INIT_ONLY or isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if not math.isfinite(value) or abs(value) > bound:
            raise CheckpointError(
                f"{bad}: architecture.{key} = {value!r} does not fit the stored tensors (their largest dimension "
                f"is {largest}, there are {len(tensors)} of them); {fix}"
            )
    for key, (tensor, dim) in _SIZED_BY.get(arch.get("network"), {}).items():
        value = arch.get(key)
        t = tensors.get(tensor)
        if value is None or t is None or t.dim() <= dim:
            continue
        if value != t.shape[dim]:
            want = tuple(t.shape[:dim]) + (value,) + tuple(t.shape[dim + 1:])
            raise CheckpointError(
                f"{bad}: architecture.{key} = {value!r} does not fit tensor {tensor!r}: checkpoint shape "
                f"{tuple(t.shape)}, module shape {want}; {fix}"
            )
    if arch.get("network") == "mlp" and "depth" in arch:
        layers = sum(1 for name in tensors if name.startswith("approximator.weights."))
        if arch["depth"] != layers - 1:
            raise CheckpointError(
                f"{bad}: architecture.depth = {arch['depth']!r} but the file stores {layers} weight layers "
                f"(depth {layers - 1}); {fix}"
            )


def estimate_bank_bytes(tensors: dict[str, torch.Tensor], info: CheckpointInfo, batch: int, n_agents: int,
                        dtype: torch.dtype | None = None) -> int:
    """Bytes of memory :func:`load_observer` needs to build a bank of ``batch x n_agents`` from ``tensors``.

    Per-agent tensors (``zhat`` and approximator tensors with leading ``(B, N)`` dims) scale with
    ``batch * n_agents``; the others are shared. Counts every copy alive at once while loading.
    """
    per_agent_scale = (batch * n_agents) / (info.batch * info.n_agents)
    total = 0.0
    for name, t in tensors.items():
        itemsize = (dtype or t.dtype).itemsize if t.is_floating_point() else t.element_size()
        scaled = name == "zhat" or (name.startswith("approximator.") and t.dim() >= 2
                                    and tuple(t.shape[:2]) == (info.batch, info.n_agents))
        total += t.numel() * itemsize * (per_agent_scale if scaled else 1)
    copies = _LOAD_COPIES + (1 if dtype is not None and dtype != tensors["zhat"].dtype else 0)
    return int(math.ceil(total * copies))


def _check_memory(tensors: dict[str, torch.Tensor], info: CheckpointInfo, batch: int, n_agents: int,
                  dtype: torch.dtype | None) -> None:
    need = estimate_bank_bytes(tensors, info, batch, n_agents, dtype)
    available = available_memory_bytes()
    if available is None or need <= available:
        return
    per_scenario = max(1, estimate_bank_bytes(tensors, info, 1, n_agents, dtype))
    fits = max(0, available // per_scenario)
    raise ConfigError(
        f"load_observer({info.path!r}, batch={batch}, n_agents={n_agents}) needs about {format_bytes(need)} of "
        f"memory for the observer bank but only {format_bytes(available)} is available; use a smaller batch "
        f"(about {fits} scenarios fit) or fewer agents, or free memory"
    )


def _build_bank(tensors: dict[str, torch.Tensor], info: CheckpointInfo, module: nn.Module | None,
                batch: int, n_agents: int) -> ObserverBank:
    arch = info.architecture
    network = arch["network"]
    n = info.state_dim
    if network == "user_module":
        if module is None:
            raise CheckpointError(
                f"checkpoint {info.path!r} holds a user network ({arch.get('class')}) that cannot be rebuilt "
                "from metadata; pass a fresh instance of that module: load_observer(path, module=MyNet(...))"
            )
        problems = _user_module_problems(arch, module)
        if problems:
            raise CheckpointError(
                f"checkpoint {info.path!r} does not fit the given module: " + "; ".join(problems)
                + "; pass the module class and sizes the checkpoint was trained with"
            )
        approximator: Approximator = StackedModule(module, batch, n_agents, n)
    else:
        if module is not None:
            raise CheckpointError(
                f"checkpoint {info.path!r} holds the named network {network!r}; drop module=, it is rebuilt "
                "from the metadata"
            )
        options = {k: v for k, v in arch.items() if k != "network"}
        try:
            approximator = build_approximator(network, batch, n_agents, n, **options)
        except Exception as exc:  # noqa: BLE001 - metadata from a file: any failure means it cannot be rebuilt
            raise CheckpointError(
                f"checkpoint {info.path!r}: its architecture {arch!r} cannot be rebuilt ({exc}); it was written "
                "by an incompatible aicbf-torch version — upgrade, or re-create the checkpoint"
            ) from None
    system = {key: tensors[key].detach().double().numpy() for key in ("A", "C", "H")}
    try:
        return ObserverBank(system["A"], system["C"], approximator, H=system["H"],
                            reference=str(info.system.get("reference", "origin")))
    except (ValueError, TypeError, ArithmeticError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {info.path!r}: its A, C, H do not make a valid observer ({exc})") from None


def _copy_into(bank: ObserverBank, tensors: dict[str, torch.Tensor], info: CheckpointInfo) -> None:
    """Copy the checkpoint's tensors into ``bank``, broadcasting per-agent tensors from ``B = 1`` / ``N = 1``."""
    target = bank.state_dict()
    per_agent = per_agent_names(bank)
    problems = []
    for name in sorted(set(target) - set(tensors)):
        problems.append(f"tensor {name!r} is missing from the checkpoint")
    for name in sorted(set(tensors) - set(target)):
        problems.append(f"tensor {name!r} is not part of the module")
    values = {}
    for name in sorted(set(target) & set(tensors)):
        src, dst = tensors[name], target[name]
        shape, want = tuple(src.shape), tuple(dst.shape)
        ok = shape == want
        if not ok and name in per_agent and len(shape) == len(want) >= 2 and shape[2:] == want[2:]:
            ok = all(s in (1, w) for s, w in zip(shape[:2], want[:2], strict=True))
        if not ok:
            problems.append(f"tensor {name!r}: checkpoint shape {shape}, module shape {want}")
            continue
        values[name] = src.to(device=dst.device, dtype=dst.dtype).expand(want).clone()
    if problems:
        raise CheckpointError(
            f"checkpoint {info.path!r} does not fit the module (wrong shapes): " + "; ".join(problems)
            + "; per-agent tensors broadcast only from B = 1 or N = 1 — build the bank with the checkpoint's "
            "architecture, or re-create the checkpoint"
        )
    bank.load_state_dict(values, strict=True)
    bank.loaded_from = checkpoint_reference(info)


def checkpoint_reference(info: CheckpointInfo) -> dict:
    """What a run records of the checkpoint it started from: ``{"path", "trained_on", "weights_sha256"}``, the
    last the SHA-256 of the stored tensors' own checksums (in name order), which names the weights whatever the
    file is called."""
    digest = hashlib.sha256("".join(f"{name}:{info.checksums[name]};" for name in sorted(info.checksums)).encode())
    return {"path": info.path, "trained_on": info.provenance.get("scenario"), "weights_sha256": digest.hexdigest()}


def _check_dtype(dtype: torch.dtype | None) -> None:
    if dtype is not None and (not isinstance(dtype, torch.dtype) or not dtype.is_floating_point):
        raise ConfigError(f"dtype must be a floating torch dtype such as torch.float64, got {dtype!r}")


def load_observer(
    path: str | os.PathLike,
    *,
    module: nn.Module | None = None,
    map_location: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
    batch: int | None = None,
    n_agents: int | None = None,
) -> tuple[ObserverBank, CheckpointInfo]:
    """Rebuild the observer bank stored at ``path``; returns ``(bank, info)``.

    The approximator is rebuilt from the metadata (no class is named by the caller); a checkpoint
    of a user network needs ``module=`` a fresh instance of that network. ``map_location`` moves the
    bank to a device, ``dtype`` casts it (default: the stored dtype). ``batch`` / ``n_agents`` give a
    bank of another size: per-agent tensors ``(B, N, ...)`` broadcast from ``B = 1`` / ``N = 1``
    (e.g. warm start ``batch`` scenarios from one trained observer bank).
    """
    _check_dtype(dtype)
    tensors, info = read_checkpoint(path)
    B = info.batch if batch is None else batch
    N = info.n_agents if n_agents is None else n_agents
    for name, value, stored in (("batch", B, info.batch), ("n_agents", N, info.n_agents)):
        if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
                or int(value) != value or value < 1):
            raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        if value != stored and stored != 1:
            raise CheckpointError(
                f"checkpoint {info.path!r} has {name} = {stored}; it broadcasts only from 1 — load it with "
                f"{name}={stored}, or save a single scenario/agent with save_observer(..., scenario=0, agents=[i])"
            )
    _check_architecture_sizes(tensors, info)
    _check_memory(tensors, info, int(B), int(N), dtype)
    bank = _build_bank(tensors, info, module, int(B), int(N))
    _copy_into(bank, tensors, info)
    stored_dtype = tensors["zhat"].dtype
    bank = bank.to(dtype=dtype or stored_dtype)
    if map_location is not None:
        bank = bank.to(device=torch.device(map_location))
    return bank, info


def architecture_mismatches(info: CheckpointInfo, bank: ObserverBank) -> list[str]:
    """Every difference between the checkpoint and ``bank`` that prevents :func:`load_into`.

    Compares the architecture entries (except the seed, which only sets initial values the
    checkpoint replaces), ``n`` and ``p``, ``B`` and ``N`` (equal, or 1 in the checkpoint) and the
    matrices ``A, C, H`` (to rounding).
    """
    ckpt = {k: v for k, v in info.architecture.items() if k not in _INIT_ONLY}
    mine = {k: v for k, v in json_safe(_architecture(bank.approximator)).items() if k not in _INIT_ONLY}
    problems = []
    for key in [k for k in ckpt if k in mine] + [k for k in ckpt if k not in mine] + [k for k in mine if k not in ckpt]:
        a, b = ckpt.get(key, "(absent)"), mine.get(key, "(absent)")
        if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
            try:
                same = all(math.isclose(float(x), float(y), rel_tol=1e-9, abs_tol=1e-12) for x, y in zip(a, b,
                                                                                                         strict=True))
            except (TypeError, ValueError):
                same = a == b
        else:
            same = a == b
        if not same:
            problems.append(f"{key}: checkpoint {a}, module {b}")
    for name, stored, have in (("state_dim n", info.state_dim, bank.state_dim),
                               ("output_dim p", info.output_dim, bank.output_dim)):
        if stored != have:
            problems.append(f"{name}: checkpoint {stored}, module {have}")
    for name, stored, have in (("batch B", info.batch, bank.batch), ("n_agents N", info.n_agents, bank.n_agents)):
        if stored not in (1, have):
            problems.append(f"{name}: checkpoint {stored}, module {have} (only 1 broadcasts)")
    for key in ("A", "C", "H"):
        stored = torch.tensor(info.system[key], dtype=torch.float64)
        have = getattr(bank, key).detach().cpu().double()
        if stored.shape != have.shape:
            problems.append(f"{key}: checkpoint shape {tuple(stored.shape)}, module shape {tuple(have.shape)}")
        elif not torch.allclose(stored, have, rtol=1e-6, atol=1e-9):
            diff = float((stored - have).abs().max())
            problems.append(f"{key}: checkpoint {stored.tolist()}, module {have.tolist()} (max difference {diff:.3g})")
    stored_ref = str(info.system.get("reference", "origin"))
    if stored_ref != bank.reference:
        problems.append(f"reference: checkpoint {stored_ref!r}, module {bank.reference!r} (the weights learned a "
                        "model centred elsewhere; retrain, or set observer.reference to match)")
    return problems


def load_into(bank: ObserverBank, path: str | os.PathLike) -> CheckpointInfo:
    """Load the checkpoint at ``path`` into the existing ``bank`` (weights, estimates, ``A, C, H``).

    The bank keeps its dtype and device. Raises :class:`CheckpointError` listing every mismatch
    (e.g. ``width: checkpoint 32, module 16; activation: checkpoint tanh, module relu``) when the
    checkpoint's architecture or matrices differ; per-agent tensors broadcast from ``B = 1``/``N = 1``.
    """
    if not isinstance(bank, ObserverBank):
        raise ConfigError(f"load_into needs an ObserverBank, got {type(bank).__name__}")
    tensors, info = read_checkpoint(path)
    _check_architecture_sizes(tensors, info)
    problems = architecture_mismatches(info, bank)
    if problems:
        raise CheckpointError(
            f"checkpoint {info.path!r} does not match the observer bank: " + "; ".join(problems)
            + "; build the bank with the checkpoint's settings (or load_observer(path) to rebuild it)"
        )
    _copy_into(bank, tensors, info)
    return info


__all__ = [
    "FORMAT_VERSION",
    "CheckpointInfo",
    "architecture_mismatches",
    "checkpoint_reference",
    "default_provenance",
    "estimate_bank_bytes",
    "git_commit",
    "law_to_dict",
    "load_into",
    "load_observer",
    "read_checkpoint",
    "read_checkpoint_info",
    "save_observer",
]
