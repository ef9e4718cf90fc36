"""Activation registry for the observers' function approximators."""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..registry import Registry

Activation = Callable[[torch.Tensor], torch.Tensor]

ACTIVATIONS: Registry[Activation] = Registry("activation")

ACTIVATIONS.add("tanh", torch.tanh)
ACTIVATIONS.add("sigmoid", torch.sigmoid)
ACTIVATIONS.add("relu", torch.relu)
ACTIVATIONS.add("softplus", torch.nn.functional.softplus)
ACTIVATIONS.add("sin", torch.sin)


@ACTIVATIONS.register("rbf")
def gaussian_rbf(x: torch.Tensor) -> torch.Tensor:
    """Gaussian radial basis ``exp(-x^2)`` of the pre-activation."""
    return torch.exp(-x * x)


def get_activation(name: str) -> Activation:
    """The activation registered as ``name``; an unknown name lists the valid ones."""
    return ACTIVATIONS.get(name)
