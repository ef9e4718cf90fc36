"""The rank note on ``C`` is shown once per process and case, not at every run."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from aicbf_torch.observers import design
from aicbf_torch.scenarios import get_scenario
from aicbf_torch.sim.closed_loop import simulate

RANK_NOTE = "the method's limit, not a mistake"


@pytest.fixture
def fresh_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """Forget the cases warned about earlier in this process, as in a new process."""
    monkeypatch.setattr(design, "_RANK_CASES_WARNED", set())


def rank_notes(caught: list[warnings.WarningMessage]) -> list[str]:
    return [str(w.message) for w in caught if RANK_NOTE in str(w.message)]


def test_two_runs_in_one_process_warn_once(fresh_process: None):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        simulate(get_scenario("paper", T=0.02))
        with warnings.catch_warnings():  # as figure saving does: resets Python's once-per-location registry
            warnings.simplefilter("ignore", DeprecationWarning)
        simulate(get_scenario("paper", T=0.02))
    notes = rank_notes(caught)
    assert len(notes) == 1, notes
    assert "(2, 4)" in notes[0]


def test_each_shape_and_rank_warns_once(fresh_process: None):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        for C in (np.eye(2, 4), np.eye(2, 4), np.eye(3, 4), np.ones((2, 4)), np.eye(4)):
            design.warn_if_output_hides_states(C)
            with warnings.catch_warnings():
                pass
    notes = rank_notes(caught)
    shapes = [note.split(" has rank")[0] for note in notes]
    assert shapes == ["C of shape (2, 4)", "C of shape (3, 4)", "C of shape (2, 4)"]


def test_an_always_filter_sees_every_run_and_an_ignored_one_is_not_counted(fresh_process: None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        design.warn_if_output_hides_states(np.eye(2, 4))
    with pytest.warns(UserWarning, match=RANK_NOTE):  # hidden above, so still shown once
        design.warn_if_output_hides_states(np.eye(2, 4))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        design.warn_if_output_hides_states(np.eye(2, 4))
        design.warn_if_output_hides_states(np.eye(2, 4))
    assert len(rank_notes(caught)) == 2
