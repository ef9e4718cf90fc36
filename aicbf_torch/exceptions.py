"""Exception hierarchy of aicbf-torch.

Every error raised for bad user input derives from :class:`AicbfError`, so
``except AicbfError`` catches all of them. Messages name the problem and the fix.
"""

from __future__ import annotations


class AicbfError(Exception):
    """Base class of every error raised by aicbf-torch."""


class ConfigError(AicbfError, ValueError):
    """A setting has an invalid value (e.g. ``alpha <= 0``, ``dt <= 0``)."""


class ShapeError(AicbfError, ValueError):
    """A tensor or matrix has the wrong shape."""


class UnknownNameError(ConfigError, KeyError):
    """A name (activation, law, barrier, scenario, solver ...) is not registered."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class NotHurwitzError(ConfigError):
    """A matrix that must be Hurwitz (all eigenvalues with negative real part) is not."""


class UnobservableError(ConfigError):
    """The pair ``(C, A)`` is not observable."""


class MeasurementError(AicbfError, ValueError):
    """A measurement or state holds NaN or Inf values."""


class SolverError(AicbfError, RuntimeError):
    """A QP solver is unavailable or failed in a way no fallback can cover."""


class InfeasibleError(SolverError):
    """The hard constraints of a QP cannot all be met."""


class CheckpointError(AicbfError, ValueError):
    """A checkpoint file is corrupted, of an unknown format or does not fit the module."""


class SweepError(ConfigError):
    """A sweep file holds an unknown key or an invalid value."""


class Interrupted(SystemExit):
    """SIGTERM or SIGINT stopped a long run (a sweep, a Monte Carlo); the work finished before is kept.

    Like ``KeyboardInterrupt`` it is no ``Exception``, so ``except Exception`` does not swallow it;
    left uncaught it ends the program with the exit code ``128 + signum`` (143 for SIGTERM) and
    no traceback. ``rows`` holds the results finished before the signal, when the raiser has them.
    """

    def __init__(self, signum: int, rows: list | None = None) -> None:
        super().__init__(128 + int(signum))
        self.signum = int(signum)
        self.rows = list(rows or [])

    def __str__(self) -> str:
        return f"stopped by signal {self.signum}; the finished work is kept — run the same command again to resume"
