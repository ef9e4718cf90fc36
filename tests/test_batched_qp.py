"""The batched torch QP solver against PIQP, and the closed-form barrier terms against autograd."""

from __future__ import annotations

import warnings

import numpy as np
import piqp
import pytest
import torch

from aicbf_torch.barriers import AICBF, PlainCBF, PositionHOCBF, barrier_rows
from aicbf_torch.barriers.class_k import CubicClassK, LinearClassK
from aicbf_torch.control import CbfClfQP, ControllerConfig, PDNominal, QPStatus, SafetyController
from aicbf_torch.control.batched_qp import solve_batched_qp
from aicbf_torch.control.qp import AUTO_BATCH_THRESHOLD, DEFAULT_SOLVER_OPTIONS
from aicbf_torch.dynamics.local import PlanarUAV
from aicbf_torch.exceptions import ShapeError
from aicbf_torch.scenarios import get_scenario
from aicbf_torch.sim.closed_loop import simulate

F64 = torch.float64


def piqp_solve(P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
    solver = piqp.DenseSolver()
    solver.settings.verbose = False
    for name, value in DEFAULT_SOLVER_OPTIONS["piqp"].items():
        setattr(solver.settings, name, value)
    nv = q.size
    solver.setup(P, q, np.zeros((0, nv)), np.zeros(0), np.asfortranarray(G), None, h, None, None)
    return np.array(solver.result.x) if solver.solve() == piqp.PIQP_SOLVED else None


@pytest.mark.parametrize("dense_P", [False, True])
def test_batched_solver_agrees_with_piqp_on_random_qps(dense_P: bool) -> None:
    rng = np.random.default_rng(7)
    B, nv, R = 300, 3, 6
    q = rng.normal(size=(B, nv))
    G = rng.normal(size=(B, R, nv))
    h = rng.normal(size=(B, R)) + 0.5  # some of these are infeasible
    if dense_P:
        M = rng.normal(size=(B, nv, nv))
        P = M @ M.transpose(0, 2, 1) + 0.5 * np.eye(nv)
        P_arg = torch.as_tensor(P)
    else:
        P = np.broadcast_to(np.diag([1.0, 2.0, 0.5]), (B, nv, nv))
        P_arg = torch.tensor([1.0, 2.0, 0.5], dtype=F64)
    sol = solve_batched_qp(P_arg, torch.as_tensor(q), torch.as_tensor(G), torch.as_tensor(h))
    n_both = 0
    for b in range(B):
        ref = piqp_solve(np.asfortranarray(P[b]), q[b], G[b], h[b])
        assert bool(sol.converged[b]) == (ref is not None), b
        if ref is not None:
            np.testing.assert_allclose(sol.z[b].numpy(), ref, atol=1e-6, rtol=0)
            n_both += 1
    assert 100 < n_both < B, "the instances should mix feasible and infeasible problems"


def random_instances(count: int, n_rows: int, m: int, seed: int) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    u0 = rng.uniform(-0.8, 0.8, (count, m))
    lg = rng.normal(size=(count, n_rows, m))
    cd = -np.einsum("bkm,bm->bk", lg, u0) + rng.exponential(0.5, (count, n_rows))
    inst = {"Lg_h": lg, "cbf_drift": cd, "Lg_V": rng.normal(size=(count, m)), "clf_drift": rng.normal(size=count),
            "u_nom": rng.normal(scale=2.0, size=(count, m))}
    return {k: torch.as_tensor(v) for k, v in inst.items()}


@pytest.mark.parametrize("box", [None, 1.0])
def test_cbf_clf_qp_torch_batched_equals_piqp(box: float | None) -> None:
    inst = random_instances(400, 4, 2, seed=11)
    kw = {} if box is None else {"u_min": -box, "u_max": box}
    a = CbfClfQP(2, solver="piqp", **kw).solve(**inst)
    b = CbfClfQP(2, solver="torch_batched", **kw).solve(**inst)
    assert a.status == b.status
    torch.testing.assert_close(b.u, a.u, atol=1e-6, rtol=0)
    torch.testing.assert_close(b.delta, a.delta, atol=1e-6, rtol=0)
    assert torch.equal(a.active, b.active) and torch.equal(a.box_active, b.box_active)
    assert torch.equal(a.status_code, b.status_code)


def test_torch_batched_relaxes_infeasible_rows_like_piqp() -> None:
    x = torch.tensor([[0.0, 0.0, 5.0, 0.0]], dtype=F64).repeat(3, 1)
    zhat = torch.tensor([[[1.5, 0.0, 0.0, 0.0]]], dtype=F64).repeat(3, 1, 1)
    inputs = dict(x=x, zhat=zhat, zhat_dot=torch.zeros_like(zhat), ytilde=torch.zeros(3, 1, 2, dtype=F64),
                  ytilde_dot=torch.zeros(3, 1, 2, dtype=F64))
    results = []
    for solver in ("piqp", "torch_batched"):
        cfg = ControllerConfig(barrier="position_hocbf", u_min=-0.1, u_max=0.1, solver=solver)
        ctl = SafetyController(PlanarUAV(), PDNominal(torch.tensor([12.2, 9.0, 0.0, 0.0], dtype=F64)), cfg)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            results.append(ctl.step(**inputs))
    a, b = results
    assert a.status == b.status == [QPStatus.CBF_RELAXED] * 3
    torch.testing.assert_close(b.u, a.u, atol=1e-6, rtol=0)
    torch.testing.assert_close(b.slack, a.slack, atol=1e-4, rtol=1e-6)


def test_auto_solver_switches_at_the_threshold() -> None:
    qp = CbfClfQP(2, solver="auto")
    assert qp.backend(AUTO_BATCH_THRESHOLD - 1) == "piqp"
    assert qp.backend(AUTO_BATCH_THRESHOLD) == "torch_batched"
    assert ControllerConfig(solver="torch_batched").solver == "torch_batched"


def test_batched_solver_checks_shapes() -> None:
    with pytest.raises(ShapeError, match="G has shape"):
        solve_batched_qp(torch.ones(3, dtype=F64), torch.zeros(2, 3, dtype=F64), torch.zeros(2, 4, 2, dtype=F64),
                         torch.zeros(2, 4, dtype=F64))


def test_closed_loop_with_torch_batched_matches_piqp() -> None:
    cfg = get_scenario("paper", T=0.3).replace(batch=3, batch_jitter=0.3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = simulate(cfg)
        b = simulate(cfg.with_overrides({"controller.solver": "torch_batched"}))
    for name in ("x", "u", "delta", "h_est"):
        torch.testing.assert_close(getattr(b.record, name), getattr(a.record, name), atol=1e-6, rtol=0)


def _pairs(seed: int, B: int = 5, N: int = 6):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, 4, generator=g, dtype=F64) * 2
    zhat = torch.randn(B, N, 4, generator=g, dtype=F64) * 2
    zhat[0, 0] = x[0]  # a pair on safe_norm's quadratic cap
    zhat[0, 1] = x[0] + 1e-10
    return x, zhat, torch.randn(B, N, 4, generator=g, dtype=F64), torch.rand(B, N, generator=g, dtype=F64), \
        torch.randn(B, N, generator=g, dtype=F64)


def _autograd_rows(barrier, *args, **kwargs):
    """The autograd path: the same barrier with its closed forms hidden behind a subclass."""
    hidden = type("Hidden", (type(barrier),), {"h": lambda self, x, z, m: type(barrier).h(self, x, z, m)})
    clone = hidden.__new__(hidden)
    clone.__dict__.update({k: v for k, v in barrier.__dict__.items() if not k.endswith("_cache")})
    return barrier_rows(clone, *args, **kwargs)


@pytest.mark.parametrize(
    "barrier",
    [AICBF(0.5), PlainCBF(0.4), PositionHOCBF(0.5), PositionHOCBF(0.3, alpha1=CubicClassK(0.7)),
     PositionHOCBF(0.3, alpha1=LinearClassK(2.0), position_indices=(1, 0), velocity_indices=(3, 2))],
)
def test_closed_form_barrier_terms_equal_autograd(barrier) -> None:
    local = PlanarUAV(drag=0.4)
    x, zhat, zhat_dot, margin, margin_dot = _pairs(3)
    f, g = local.f(x), local.g(x)
    kwargs = dict(class_k=LinearClassK(1.3), f_fn=local.f, validate=False)
    fast = barrier_rows(barrier, x, f, g, zhat, zhat_dot, margin, margin_dot, f_jacobian=local.f_jacobian, **kwargs)
    slow = _autograd_rows(barrier, x, f, g, zhat, zhat_dot, margin, margin_dot, **kwargs)
    for name in ("h", "Lf_h", "Lg_h", "LF_h", "margin_term", "class_k_term"):
        # atol 1e-10; rtol for the pair on safe_norm's cap, whose curvature terms are ~1e9
        torch.testing.assert_close(getattr(fast, name), getattr(slow, name), atol=1e-10, rtol=1e-12, msg=name)
    zeros = torch.zeros_like(margin)
    torch.testing.assert_close(barrier.values(x, zhat, zeros),
                               torch.func.vmap(torch.func.vmap(barrier.h, in_dims=(None, 0, 0)))(x, zhat, zeros),
                               atol=1e-12, rtol=0)


def test_a_problem_with_enormous_rows_does_not_stop_the_batch() -> None:
    """Rows of size 1e17 make P + G^T G singular in float64: the batch goes on and the other problem is solved."""
    P = torch.tensor([1.0, 1.0, 1.0], dtype=F64)
    q = torch.tensor([[-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], dtype=F64)
    G = torch.tensor([[[1.0, 0.0, 0.0]], [[1e17, 1e17, 1e17]]], dtype=F64)
    h = torch.tensor([[0.5], [1.0]], dtype=F64)
    sol = solve_batched_qp(P, q, G, h)
    assert bool(sol.converged[0])
    torch.testing.assert_close(sol.z[0], torch.tensor([0.5, 0.0, 0.0], dtype=F64), atol=1e-8, rtol=0)
    assert bool(torch.isfinite(sol.z).all())
