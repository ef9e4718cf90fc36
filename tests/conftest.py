import numpy as np
import pytest
import torch


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def random_system(rng: np.random.Generator, n: int = 4, p: int = 2):
    """A random Hurwitz ``A``, output ``C (p, n)`` and poles of ``A - H C``."""
    M = rng.normal(size=(n, n))
    A = M - (np.max(np.linalg.eigvals(M).real) + 1.0) * np.eye(n)
    C = rng.normal(size=(p, n))
    poles = -np.linspace(2.0, 4.0, n)
    return A, C, poles


@pytest.fixture
def float64():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def _wait_until(condition, *, while_running=None, guard_s: float = 600.0, poll_s: float = 0.05) -> bool:
    """Poll ``condition()`` until it holds or the process ``while_running`` (a ``Popen``) has exited: the wait
    is on an event, not a deadline. ``guard_s`` only ends a hang (a condition that never comes), far beyond
    any load this suite runs under. Returns ``condition()``'s last value."""
    import time

    end = time.monotonic() + guard_s
    while True:
        if condition():
            return True
        if while_running is not None and while_running.poll() is not None:
            return bool(condition())
        if time.monotonic() > end:
            return False
        time.sleep(poll_s)


@pytest.fixture
def wait_until():
    """:func:`_wait_until`: wait for a file, a row or a process state instead of a wall-clock deadline."""
    return _wait_until
