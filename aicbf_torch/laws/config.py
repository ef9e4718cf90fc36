"""The config dataclass that builds a learning law and its output-derivative estimator."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from ..exceptions import ConfigError
from ..observers.bank import ObserverBank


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

    def build(self, bank: ObserverBank, dt: float):
        """``(law, derivative_estimator)`` for ``bank`` and control step ``dt``."""
        from . import build_derivative, build_law

        options: dict = dict(alpha=self.alpha, dt=dt, delta_th=self.delta_th, max_iters=self.max_iters,
                             sigma=self.sigma, w_max=self.w_max)
        if self.name == "static":
            options["rho"] = self.rho
        elif self.rho != 0.0:
            raise ConfigError(f"rho (e-modification) applies to law='static', not to law={self.name!r}")
        law = build_law(self.name, bank, **options)
        extra = {"tau": self.derivative_tau} if self.derivative == "filtered" else {}
        return law, build_derivative(self.derivative, dt, **extra)

    def to_dict(self) -> dict:
        return asdict(self)


PAPER_ALPHA = 1e-4
