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
