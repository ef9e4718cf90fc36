"""Function approximators ``N_theta(zhat)`` for the observers, one weight set per agent.

Every approximator maps ``zhat (B, N, n) -> (B, N, n)`` and keeps its trainable
parameters with leading ``(B, N)`` dimensions, so scenario ``b``'s observer of
agent ``i`` owns ``param[b, i]`` and all of them run as one batched computation.
The learning laws rely on this layout: they mask and update ``param[b, i]``
per agent.
"""

from __future__ import annotations

import copy
import functools
import math

import torch
from torch import nn

from ..exceptions import ConfigError, ShapeError
from ..registry import Registry
from .activations import get_activation

APPROXIMATORS: Registry[type[Approximator]] = Registry("network")


class Approximator(nn.Module):
    """Base class: ``forward(zhat) (B, N, n) -> (B, N, n)``, parameters shaped ``(B, N, ...)``."""

    def __init__(self, batch: int, n_agents: int, state_dim: int) -> None:
        super().__init__()
        for name, value in (("batch", batch), ("n_agents", n_agents), ("state_dim", state_dim)):
            if int(value) != value or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        self.batch, self.n_agents, self.state_dim = int(batch), int(n_agents), int(state_dim)

    def vjp(self, zhat: torch.Tensor, v: torch.Tensor) -> list[torch.Tensor]:
        """Per-agent gradients ``(dN/dtheta)^T v`` for every parameter, ``zhat`` held fixed.

        ``v`` is ``(B, N, n)``; the result lists one tensor per parameter, shaped like it.
        ``torch.func.vjp`` by default (plain autograd where a network's operations do not support it);
        linear-in-weights networks override it in closed form.
        """
        params = {name: p.detach() for name, p in self.named_parameters() if p.requires_grad}
        zhat = zhat.detach()
        try:
            _, pullback = torch.func.vjp(lambda theta: torch.func.functional_call(self, theta, (zhat,)), params)
            (grads,) = pullback(v)
            return list(grads.values())
        except RuntimeError:  # e.g. a torch.autograd.Function without setup_context: plain autograd instead
            if torch.compiler.is_compiling():
                raise
        live = [p for p in self.parameters() if p.requires_grad]
        with torch.enable_grad():
            out = self(zhat)  # (B, N, n)
            grads = torch.autograd.grad(out, live, grad_outputs=v, allow_unused=True)
        return [torch.zeros_like(p) if g is None else g for p, g in zip(live, grads, strict=True)]

    def weight_norms(self) -> torch.Tensor:
        """Frobenius norm of each agent's trainable parameters, ``(B, N)``."""
        total = None
        for p in self.parameters():
            sq = p.detach().reshape(self.batch, self.n_agents, -1).square().sum(-1)
            total = sq if total is None else total + sq
        return total.sqrt()

    def architecture(self) -> dict:
        """JSON-able description used by checkpoints to rebuild the module."""
        raise NotImplementedError

    def check_input(self, zhat: torch.Tensor) -> None:
        expected = (self.batch, self.n_agents, self.state_dim)
        if tuple(zhat.shape) != expected:
            raise ShapeError(f"zhat has shape {tuple(zhat.shape)}, expected (B, N, n) = {expected}")


def _generator(seed: int) -> torch.Generator:
    gen = torch.Generator(device="cpu")
    gen.manual_seed(int(seed))
    return gen


@APPROXIMATORS.register("linear_in_w")
class LinearInW(Approximator):
    """The paper's network ``W^T phi(zhat)`` with ``phi(zhat) = act(V s(zhat) + b)``.

    ``V (l, n)`` and ``b (l,)`` are fixed random features (a [choice], docs/paper-mapping.md), shared by
    all agents; ``s(zhat) = (zhat - input_offset) / input_scale`` normalises the input. Only
    ``W (B, N, l, n)`` adapts, starting at zero.
    """

    def __init__(
        self,
        batch: int,
        n_agents: int,
        state_dim: int,
        width: int = 32,
        activation: str = "tanh",
        feature_scale: float = 1.0,
        input_offset: list[float] | None = None,
        input_scale: list[float] | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(batch, n_agents, state_dim)
        if int(width) != width or width < 1:
            raise ConfigError(f"width must be a positive integer, got {width!r}")
        if feature_scale <= 0:
            raise ConfigError(f"feature_scale must be > 0, got {feature_scale}")
        self.activation_name = activation
        self.act = get_activation(activation)
        self.width, self.feature_scale, self.seed = int(width), float(feature_scale), int(seed)
        gen = _generator(seed)
        n, w = state_dim, self.width
        self.register_buffer("V", torch.randn(w, n, generator=gen, dtype=torch.float64) * feature_scale)
        self.register_buffer("b", (torch.rand(w, generator=gen, dtype=torch.float64) * 2 - 1) * feature_scale)
        self.register_buffer("input_offset", _vector("input_offset", input_offset, n, 0.0))
        self.register_buffer("input_scale", _vector("input_scale", input_scale, n, 1.0))
        if torch.any(self.input_scale <= 0):
            raise ConfigError("input_scale entries must all be > 0")
        self.W = nn.Parameter(torch.zeros(batch, n_agents, w, n, dtype=torch.float64))

    def _folded(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(V / scale)^T (n, l)`` and ``b - V (offset / scale) (l,)``: the normalisation folded in."""
        V, b, off, scale = self.V, self.b, self.input_offset, self.input_scale
        return (V / scale).T.contiguous(), b - (off / scale) @ V.T

    def features(self, zhat: torch.Tensor) -> torch.Tensor:
        """``phi(zhat)``: ``(B, N, n) -> (B, N, l)``."""
        VT, bias = self._folded()
        n = zhat.shape[-1]
        return self.act(torch.addmm(bias, zhat.reshape(-1, n), VT)).reshape(*zhat.shape[:-1], -1)

    def forward(self, zhat: torch.Tensor) -> torch.Tensor:
        return torch.matmul(self.features(zhat).unsqueeze(-2), self.W).squeeze(-2)  # (B, N, n)

    def weight_norms(self) -> torch.Tensor:
        """Frobenius norm of each agent's ``W``, ``(B, N)``."""
        return self.W.detach().reshape(self.batch, self.n_agents, -1).square().sum(-1).sqrt()

    def vjp(self, zhat: torch.Tensor, v: torch.Tensor) -> list[torch.Tensor]:
        phi = self.features(zhat.detach())  # (B, N, l)
        return [phi[..., :, None] * v[..., None, :]]  # (B, N, l, n)

    def architecture(self) -> dict:
        return {
            "network": "linear_in_w",
            "width": self.width,
            "activation": self.activation_name,
            "feature_scale": self.feature_scale,
            "input_offset": self.input_offset.tolist(),
            "input_scale": self.input_scale.tolist(),
            "seed": self.seed,
        }


@APPROXIMATORS.register("mlp")
class EnsembleMLP(Approximator):
    """An MLP ``n -> width -> ... -> n`` with ``depth`` hidden layers, separate weights per agent.

    All agents start from the same seeded initialisation; the output layer starts at zero so the
    untrained observer equals the linear one (``N_theta = 0``).
    """

    def __init__(
        self,
        batch: int,
        n_agents: int,
        state_dim: int,
        width: int = 32,
        depth: int = 1,
        activation: str = "tanh",
        input_offset: list[float] | None = None,
        input_scale: list[float] | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(batch, n_agents, state_dim)
        if int(width) != width or width < 1:
            raise ConfigError(f"width must be a positive integer, got {width!r}")
        if int(depth) != depth or depth < 1:
            raise ConfigError(f"depth (hidden layers) must be a positive integer, got {depth!r}")
        self.activation_name = activation
        self.act = get_activation(activation)
        self.width, self.depth, self.seed = int(width), int(depth), int(seed)
        self.register_buffer("input_offset", _vector("input_offset", input_offset, state_dim, 0.0))
        self.register_buffer("input_scale", _vector("input_scale", input_scale, state_dim, 1.0))
        gen = _generator(seed)
        sizes = [state_dim] + [self.width] * self.depth + [state_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for k, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            last = k == len(sizes) - 2
            bound = 0.0 if last else 1.0 / math.sqrt(fan_in)
            w = (torch.rand(fan_out, fan_in, generator=gen, dtype=torch.float64) * 2 - 1) * bound
            b = (torch.rand(fan_out, generator=gen, dtype=torch.float64) * 2 - 1) * bound
            self.weights.append(nn.Parameter(w.expand(batch, n_agents, -1, -1).clone()))
            self.biases.append(nn.Parameter(b.expand(batch, n_agents, -1).clone()))

    def forward(self, zhat: torch.Tensor) -> torch.Tensor:
        h = (zhat - self.input_offset) / self.input_scale  # (B, N, n)
        last = len(self.weights) - 1
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.matmul(w, h.unsqueeze(-1)).squeeze(-1) + b  # (B, N, out)
            if k < last:
                h = self.act(h)
        return h  # (B, N, n)

    def architecture(self) -> dict:
        return {
            "network": "mlp",
            "width": self.width,
            "depth": self.depth,
            "activation": self.activation_name,
            "input_offset": self.input_offset.tolist(),
            "input_scale": self.input_scale.tolist(),
            "seed": self.seed,
        }


class StackedModule(Approximator):
    """Any user ``nn.Module`` mapping ``(..., n) -> (..., n)``, copied once per (scenario, agent).

    The copies start from the module's own weights and are evaluated together with
    ``torch.func.vmap`` over ``functional_call``, so there is still no loop over agents.
    """

    def __init__(self, module: nn.Module, batch: int, n_agents: int, state_dim: int) -> None:
        super().__init__(batch, n_agents, state_dim)
        if not isinstance(module, nn.Module):
            raise ConfigError(f"network must be a registered name or an nn.Module, got {type(module)!r}")
        probe = torch.zeros(state_dim, dtype=next(module.parameters(), torch.zeros(())).dtype)
        try:
            out = module(probe)
        except Exception as exc:  # noqa: BLE001 - report any failure of the user's module
            raise ShapeError(
                f"the user network failed on an input of shape ({state_dim},): {exc}; "
                f"it must map (..., n) -> (..., n) with n = {state_dim}"
            ) from exc
        if tuple(out.shape) != (state_dim,):
            raise ShapeError(
                f"the user network maps ({state_dim},) to {tuple(out.shape)}; it must return ({state_dim},)"
            )
        # kept out of the module tree: its own parameters are replaced by the stacked ones
        self.__dict__["base"] = copy.deepcopy(module).to("meta")
        self._names = [name for name, _ in module.named_parameters()]
        self._buffer_names = [name for name, _ in module.named_buffers()]
        self.stacked = nn.ParameterList(
            nn.Parameter(p.detach().expand(batch, n_agents, *p.shape).clone()) for _, p in module.named_parameters()
        )
        for k, (_, buf) in enumerate(module.named_buffers()):
            self.register_buffer(f"user_buffer_{k}", buf.detach().clone())
        self.user_class = f"{type(module).__module__}.{type(module).__qualname__}"

    def template(self) -> nn.Module:
        """A fresh copy of the user's module holding the weights of the first scenario's first agent (its
        initial weights until a law has stepped): what another bank of this network starts from."""
        module = copy.deepcopy(self.base)
        like = self.stacked[0] if len(self.stacked) else next(iter(self.buffers()), torch.zeros(()))
        module = module.to_empty(device=like.device)
        with torch.no_grad():
            for name, p in zip(self._names, self.stacked, strict=True):
                target = functools.reduce(getattr, name.split("."), module)
                target.copy_(p[0, 0])
            for k, name in enumerate(self._buffer_names):
                target = functools.reduce(getattr, name.split("."), module)
                target.copy_(getattr(self, f"user_buffer_{k}"))
        return module

    def forward(self, zhat: torch.Tensor) -> torch.Tensor:
        B, N, n = zhat.shape
        params = {name: p.reshape(B * N, *p.shape[2:]) for name, p in zip(self._names, self.stacked, strict=True)}
        buffers = {name: getattr(self, f"user_buffer_{k}") for k, name in enumerate(self._buffer_names)}

        def one(p: dict, z: torch.Tensor) -> torch.Tensor:
            return torch.func.functional_call(self.base, (p, buffers), (z,))

        out = torch.func.vmap(one)(params, zhat.reshape(B * N, n))
        return out.reshape(B, N, n)

    def architecture(self) -> dict:
        return {"network": "user_module", "class": self.user_class}


def _vector(name: str, value: list[float] | None, n: int, default: float) -> torch.Tensor:
    if value is None:
        return torch.full((n,), default, dtype=torch.float64)
    t = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
    if t.shape[0] != n:
        raise ShapeError(f"{name} must have n = {n} entries, got {t.shape[0]}")
    return t


def build_approximator(
    network: str | nn.Module, batch: int, n_agents: int, state_dim: int, **options: object
) -> Approximator:
    """The approximator named ``network`` (``linear_in_w``, ``mlp``) or a user module wrapped per agent."""
    if isinstance(network, nn.Module):
        if options:
            raise ConfigError(f"options {sorted(options)} apply to named networks only, not to a user module")
        return StackedModule(network, batch, n_agents, state_dim)
    cls = APPROXIMATORS.get(network)
    try:
        return cls(batch, n_agents, state_dim, **options)
    except TypeError as exc:
        raise ConfigError(f"bad option for network {network!r}: {exc}") from None
