"""Checks and design helpers for the observer matrices ``A``, ``C``, ``H``."""

from __future__ import annotations

import warnings

import numpy as np

from ..exceptions import MeasurementError, NotHurwitzError, ShapeError, UnobservableError


def as_matrix(name: str, value: object) -> np.ndarray:
    """``value`` as a 2-D float64 array, or a :class:`ShapeError` naming ``name``."""
    try:
        arr = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name} must be a 2-D numeric matrix: {exc}") from None
    if arr.ndim != 2:
        raise ShapeError(f"{name} must be a 2-D matrix, got an array of shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MeasurementError(f"{name} holds NaN or Inf entries; give a finite matrix")
    return arr


def check_system_shapes(A: np.ndarray, C: np.ndarray, H: np.ndarray | None = None) -> tuple[int, int]:
    """Check ``A (n, n)``, ``C (p, n)``, ``H (n, p)``; returns ``(n, p)``."""
    if A.shape[0] != A.shape[1]:
        raise ShapeError(f"A must be square (n, n), got shape {A.shape}")
    n = A.shape[0]
    if C.shape[1] != n:
        raise ShapeError(f"C must have shape (p, n) = (p, {n}) to match A, got {C.shape}")
    p = C.shape[0]
    if p > n:
        raise ShapeError(f"C has more rows ({p}) than states ({n}); give C of shape (p, n) with p <= n")
    if H is not None and H.shape != (n, p):
        raise ShapeError(f"H must have shape (n, p) = ({n}, {p}) to match A and C, got {H.shape}")
    return n, p


def spectral_abscissa(M: np.ndarray) -> float:
    """Largest real part of the eigenvalues of ``M``."""
    return float(np.max(np.linalg.eigvals(M).real))


def check_hurwitz(name: str, M: np.ndarray) -> None:
    """Raise :class:`NotHurwitzError` unless every eigenvalue of ``M`` has negative real part."""
    eig = np.linalg.eigvals(M)
    if np.max(eig.real) >= 0:
        raise NotHurwitzError(
            f"{name} is not Hurwitz: eigenvalues {np.round(eig, 6).tolist()} include real parts >= 0; "
            f"choose {name} with all eigenvalues in the open left half-plane"
            + (" (e.g. place the poles of A - H C with `poles=`)" if "H" in name else "")
        )


def observability_matrix(C: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``[C; C A; ...; C A^{n-1}]`` of shape ``(n p, n)``."""
    n = A.shape[0]
    blocks, CAk = [], C
    for _ in range(n):
        blocks.append(CAk)
        CAk = CAk @ A
    return np.vstack(blocks)


def check_observable(C: np.ndarray, A: np.ndarray) -> None:
    """Raise :class:`UnobservableError` unless ``(C, A)`` is observable."""
    n = A.shape[0]
    rank = int(np.linalg.matrix_rank(observability_matrix(C, A)))
    if rank < n:
        raise UnobservableError(
            f"(C, A) is not observable: the observability matrix has rank {rank} < n = {n}; "
            "measure more outputs or choose A that couples the unmeasured states to the measured ones"
        )


def place_observer_gain(A: np.ndarray, C: np.ndarray, poles: object) -> np.ndarray:
    """Observer gain ``H (n, p)`` placing the eigenvalues of ``A - H C`` at ``poles``."""
    poles = np.asarray(poles, dtype=np.complex128).ravel()
    n = A.shape[0]
    if poles.shape[0] != n:
        raise ShapeError(f"poles must list n = {n} eigenvalues for A - H C, got {poles.shape[0]}")
    if np.max(poles.real) >= 0:
        raise NotHurwitzError(f"poles {poles.tolist()} must all have negative real part")
    check_observable(C, A)
    import scipy.signal

    result = scipy.signal.place_poles(A.T, C.T, poles)
    return np.asarray(result.gain_matrix.T, dtype=np.float64)


def has_full_column_rank(C: np.ndarray) -> bool:
    return int(np.linalg.matrix_rank(C)) == C.shape[1]


_RANK_CASES_WARNED: set[tuple[tuple[int, ...], int]] = set()
"""The ``(C.shape, rank)`` cases this process has warned about."""


def _filter_action(text: str, category: type[Warning]) -> str:
    """The action of the first warnings filter (of any module) matching ``text`` and ``category``."""
    for action, message, klass, module, _lineno in warnings.filters:
        if issubclass(category, klass) and module is None and (message is None or message.match(text)):
            return action
    return "default"


def warn_if_output_hides_states(C: np.ndarray) -> None:
    """Warn that law (19) adapts only the output-visible rows when ``C`` lacks full column rank.

    The warning is shown once per process for each shape and rank of ``C`` (a scenario run many times
    in one process warns at its first run), unless a warnings filter asks for every occurrence
    (``"always"``, as ``pytest.warns`` sets, or ``"error"``); a warning an ``"ignore"`` filter hides
    does not count as shown.
    """
    if has_full_column_rank(C):
        return
    text = (
        f"C of shape {C.shape} has rank {int(np.linalg.matrix_rank(C))} < {C.shape[1]}: the outputs see only part "
        "of the state (expected for a positions-only sensor, as in the shipped scenarios without /full-output), "
        "and the paper's law (19), "
        "W' = alpha phi e^T C, then adapts only the measured rows of W^T phi, and the unmeasured states are "
        "estimated by A and H alone. This is the method's limit, not a mistake in the settings; for learning "
        "every row use law.name = 'static' (through A_c^-1), or measure the full state."
    )
    case = (tuple(C.shape), int(np.linalg.matrix_rank(C)))
    action = _filter_action(text, UserWarning)
    if case in _RANK_CASES_WARNED and action not in ("always", "error"):
        return
    if action != "ignore":
        _RANK_CASES_WARNED.add(case)
    warnings.warn(text, UserWarning, stacklevel=3)
