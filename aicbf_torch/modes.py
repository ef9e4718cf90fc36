"""The control modes a run can take; :meth:`~aicbf_torch.scenarios.ScenarioConfig.controller_config` maps a
mode to the controller's barrier."""

MODES = ("none", "cbf", "aicbf", "oracle", "raicbf", "rcbf")
"""``none``: nominal control only; ``cbf``: the barrier on the estimates without margin; ``aicbf``: with the
estimation margin; ``oracle``: the barrier on the true external states and dynamics (no estimation);
``raicbf``: robust rows on the measured positions with the learned model's acceleration and online error
bounds; ``rcbf``: the same rows with fixed worst-case bounds and no learning."""
ROBUST_MODES = ("raicbf", "rcbf")
"""The modes whose rows are the robust position rows on measured outputs."""
ESTIMATE_MODES = ("aicbf", "cbf")
"""The modes whose rows read the observer bank's estimates (``none`` has no rows, ``oracle`` reads the true
states, the robust modes their own estimators)."""
PAPER_MODES = ("none", "cbf", "aicbf")
"""The three modes of the paper's Fig. 11."""

ESTIMATOR_VARIANTS = ("difference", "kalman", "observer")
"""The estimators of the robust rows (``robust.estimator``, :mod:`aicbf_torch.estimators`); a robust mode can name
one in a Monte Carlo's mode list: ``raicbf:kalman`` is ``raicbf`` with ``robust.estimator = "kalman"``."""


def split_mode(spec: str) -> tuple[str, str | None]:
    """``(mode, estimator)`` of a mode name with an optional ``:estimator`` (``raicbf:kalman``); raises
    :class:`~aicbf_torch.exceptions.ConfigError` naming the valid forms."""
    from .exceptions import ConfigError

    mode, sep, estimator = spec.partition(":")
    if mode not in MODES or (sep and (mode not in ROBUST_MODES or estimator not in ESTIMATOR_VARIANTS)):
        raise ConfigError(f"unknown mode {spec!r}; valid: {', '.join(MODES)}, and a robust mode with its estimator: "
                          + ", ".join(f"{m}:{e}" for m in ROBUST_MODES for e in ESTIMATOR_VARIANTS))
    return mode, (estimator or None)
