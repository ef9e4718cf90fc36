"""The config dataclass that builds an observer bank (nanoGPT style); the law's is ``laws.config``."""

from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any

import torch
from torch import nn

from ..exceptions import ConfigError
from ..registry import select_options
from .approximators import APPROXIMATORS, build_approximator
from .bank import ObserverBank

# The paper's observer matrix (Sect. 5), state [px, py, vx, vy]: block [[-1, 2], [-1, -3]] acts on
# (px, vx) and block [[-10, 12], [-7, -4]] on (py, vy)  [choice], docs/paper-mapping.md.
PAPER_A = [
    [-1.0, 0.0, 2.0, 0.0],
    [0.0, -10.0, 0.0, 12.0],
    [-1.0, 0.0, -3.0, 0.0],
    [0.0, -7.0, 0.0, -4.0],
]
POSITIONS_C = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]
FULL_STATE_C = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
DEFAULT_POLES = [-3.0, -3.5, -4.0, -4.5]
NETWORK_SETTINGS = ("width", "depth", "activation", "feature_scale", "seed")
"""The settings of :class:`ObserverConfig` a registered network receives when its constructor declares them (one
it does not declare must stay at its default)."""
NETWORK_CONTEXT = ("input_offset", "input_scale")
"""The input normalisation of the scenario, which a registered network takes where its constructor declares it
(else it sees the raw estimate)."""


@dataclass
class ObserverConfig:
    """Everything that defines an observer bank but its batch size and initial estimates.

    ``network`` is a registered name (``linear_in_w`` — the paper's — ``mlp``, or one a user registered in
    :data:`~aicbf_torch.observers.approximators.APPROXIMATORS`); it receives the settings of
    :data:`NETWORK_SETTINGS` its constructor declares and ``options``; a user ``nn.Module`` is passed to
    :meth:`build` instead. ``H`` or ``poles`` gives the gain; with
    neither, ``DEFAULT_POLES`` are placed. ``reference`` centres the linear model ``A`` at the origin
    (the paper) or at the initial estimate (the scenarios; see :class:`ObserverBank`). ``seed``
    draws the random features.

    Attributes:
        A: ``(n, n)`` Hurwitz matrix of the observer's linear model (eq. 3).
        C: ``(p, n)`` output matrix, ``y = C z``; ``(C, A)`` must be observable.
        H: ``(n, p)`` observer gain with ``A - H C`` Hurwitz (unset: placed at ``poles``).
        poles: ``n`` eigenvalues of ``A - H C`` for pole placement (unset with ``H`` unset: ``DEFAULT_POLES``).
        network: the approximator, ``linear_in_w`` (the paper's) or ``mlp``.
        activation: ``tanh``, ``sigmoid``, ``relu``, ``softplus``, ``sin`` or ``rbf``.
        width: neurons per hidden layer (the feature count ``l`` of ``linear_in_w``).
        depth: hidden layers of ``mlp`` (``linear_in_w`` has one).
        feature_scale: scale of ``linear_in_w``'s fixed random features ``V``, ``b``.
        input_offset: subtracted from the estimate before the network, one value per state.
        input_scale: the estimate is divided by it after the offset, one value per state.
        seed: draws the random features and initial weights.
        reference: ``origin`` (the paper's ``A zhat``) or ``initial_estimate`` (``A (zhat - zhat0)``).
        options: further options of a registered network, by the names its constructor declares.
    """

    A: list[list[float]] = field(default_factory=lambda: [row[:] for row in PAPER_A])
    C: list[list[float]] = field(default_factory=lambda: [row[:] for row in POSITIONS_C])
    H: list[list[float]] | None = None
    poles: list[float] | None = None
    network: str = "linear_in_w"
    activation: str = "tanh"
    width: int = 32
    depth: int = 1
    feature_scale: float = 1.0
    input_offset: list[float] | None = None
    input_scale: list[float] | None = None
    seed: int = 0
    reference: str = "origin"
    options: dict[str, Any] = field(default_factory=dict)

    def network_options(self) -> dict:
        """The options the registered ``network`` is built with: the shared settings it declares (a shared setting
        it does not take must stay at its default), the scenario's input normalisation where it declares it, and
        ``options`` (:func:`~aicbf_torch.registry.select_options`)."""
        cls = APPROXIMATORS.get(self.network)
        defaults = {f.name: (f.default_factory() if f.default_factory is not MISSING else f.default)
                    for f in fields(ObserverConfig) if f.name in NETWORK_SETTINGS}
        labels = {k: f"observer.{k}" for k in (*NETWORK_SETTINGS, *NETWORK_CONTEXT)}
        shared = select_options("network", self.network, cls, 3, {k: getattr(self, k) for k in NETWORK_SETTINGS},
                                defaults, extra=self.options, labels=labels, given=NETWORK_CONTEXT)
        context = select_options("network", self.network, cls, 3, {k: getattr(self, k) for k in NETWORK_CONTEXT},
                                 {}, strict=False, labels=labels)
        return {**shared, **context}

    def build(
        self,
        batch: int,
        n_agents: int,
        zhat0: torch.Tensor | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        module: nn.Module | None = None,
    ) -> ObserverBank:
        """An :class:`ObserverBank` for ``batch`` scenarios of ``n_agents`` agents.

        ``module``: a user network ``(..., n) -> (..., n)`` replacing ``network``.
        """
        n = len(self.A)
        if module is not None and self.options:
            raise ConfigError(f"observer.options {sorted(self.options)} apply to a registered network, not to a user "
                              "module passed as network=...; give the module its settings when you build it")
        network = module if module is not None else self.network
        options = {} if module is not None else self.network_options()
        approximator = build_approximator(network, batch, n_agents, n, **options)
        poles = self.poles if (self.poles is not None or self.H is not None) else DEFAULT_POLES
        bank = ObserverBank(self.A, self.C, approximator, H=self.H, poles=None if self.H is not None else poles,
                            reference=self.reference)
        bank = bank.to(dtype=dtype, device=device)
        if zhat0 is not None:
            bank.reset(zhat0)
        return bank

    def to_dict(self) -> dict:
        return asdict(self)
