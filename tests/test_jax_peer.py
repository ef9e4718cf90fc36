"""The JAX peer (benchmarks/jax_peer.py) integrates the same closed loop as the toolkit."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(
    any(importlib.util.find_spec(name) is None for name in ("jax", "cbfpy", "qpax")),
    reason="the JAX peer needs jax, cbfpy and qpax (pip install 'aicbf-torch[peers]')",
)

PEER_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "jax_peer.py"


def _peer_module():
    spec = importlib.util.spec_from_file_location("jax_peer", PEER_PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("jax_peer", module)
    spec.loader.exec_module(module)
    return module


def test_peer_agrees_with_toolkit_over_one_second() -> None:
    from aicbf_torch.scenarios import get_scenario

    peer = _peer_module()
    cfg = get_scenario("paper/full-output")
    assert peer.agreement(cfg, T=1.0) < 1e-6
