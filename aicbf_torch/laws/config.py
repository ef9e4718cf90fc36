"""The config dataclass that builds a learning law and its output-derivative estimator."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from ..exceptions import ConfigError
from ..observers.bank import ObserverBank
from ..registry import select_options

LAW_SETTINGS = ("alpha", "delta_th", "max_iters", "rho", "sigma", "w_max")
"""The settings of :class:`LawConfig` a registered law receives when its constructor declares them."""


@dataclass
class LawConfig:
    """The learning law and its output-derivative estimator.

    ``name``: ``paper`` (eqs. 18-19) or ``static`` (refs. [26, 27]); ``alpha`` the learning rate;
    ``delta_th`` and ``max_iters`` Algorithm 1's inner loop; ``rho`` the static law's
    e-modification; ``derivative`` one of ``finite_difference``, ``filtered``, ``exact``; ``sigma`` the
    sigma-modification leak [1/s] and ``w_max`` the parameter projection radius of any law.
    ``alpha = 1e-4`` is the paper's printed value (``PAPER_ALPHA``); its time scale is not given
    and it learns next to nothing in 10 s, so the default is larger (see docs/paper-mapping.md).

    Attributes:
        name: ``paper`` (eqs. 18-19) or ``static`` (the static-gradient baseline).
        alpha: the learning rate of ``theta' = -alpha dJ/dtheta``.
        delta_th: Algorithm 1's threshold: updates repeat while ``J > delta_th``.
        max_iters: Algorithm 1's most updates per sample.
        rho: the static law's e-modification gain (``static`` only).
        derivative: the output-derivative estimate ``y'``: ``finite_difference``, ``filtered`` or ``exact``.
        derivative_tau: time constant [s] of the ``filtered`` derivative.
        sigma: sigma-modification leak ``theta' = ... - sigma theta`` [1/s] (0: off).
        w_max: projection radius of each agent's parameters, ``|theta_i| <= w_max`` (unset: none).
        max_step_gain: for a user network (``network=`` a module) under the paper's law, the largest per-step gain
            ``alpha dt lambda_max(C (dN/dtheta) (dN/dtheta)^T C^T)`` the law takes, per agent and step: a larger one
            scales that agent's step down to it (a normalised gradient step; the step would overshoot beyond 1 and
            diverge beyond 2). The registered networks keep ``alpha`` as given. Unset: off.
        options: further options of a registered law, by the names its constructor declares.
    """

    name: str = "paper"
    alpha: float = 5.0
    delta_th: float = 0.0
    max_iters: int = 1
    rho: float = 0.0
    derivative: str = "finite_difference"
    derivative_tau: float = 0.05
    sigma: float = 0.0
    w_max: float | None = None
    max_step_gain: float | None = 1.0
    options: dict[str, Any] = field(default_factory=dict)

    def build(self, bank: ObserverBank, dt: float):
        """``(law, derivative_estimator)`` for ``bank`` and control step ``dt``: each registered class receives the
        settings its constructor declares (:func:`~aicbf_torch.registry.select_options`)."""
        from . import LAWS, build_derivative, build_law
        from .derivatives import DERIVATIVES

        defaults = {f.name: f.default for f in fields(LawConfig)}
        shared = {k: getattr(self, k) for k in LAW_SETTINGS}
        options = select_options("law", self.name, LAWS.get(self.name), 1, shared,
                                 {k: defaults[k] for k in LAW_SETTINGS}, extra=self.options,
                                 labels={k: f"law.{k}" for k in LAW_SETTINGS}, given=("dt",))
        gain = self.max_step_gain
        if gain is not None and (isinstance(gain, bool) or not isinstance(gain, (int, float))
                                 or not 0 < gain < float("inf")):
            raise ConfigError(f"law.max_step_gain must be a finite number > 0 or unset, got {gain!r}")
        law = build_law(self.name, bank, dt=dt, **options)
        from ..observers.approximators import StackedModule
        from .paper import PaperLaw

        if gain is not None and isinstance(bank.approximator, StackedModule) and isinstance(law, PaperLaw):
            law.normalise(gain)  # a user network under the output-error law: its step is normalised
        extra = select_options("derivative estimator", self.derivative, DERIVATIVES.get(self.derivative), 1,
                               {"tau": self.derivative_tau}, {"tau": defaults["derivative_tau"]},
                               labels={"tau": "law.derivative_tau"})
        return law, build_derivative(self.derivative, dt, **extra)

    def to_dict(self) -> dict:
        return asdict(self)


PAPER_ALPHA = 1e-4
