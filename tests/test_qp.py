"""The CLF-CBF QP (eq. 38), its infeasibility policy and the safety controller."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import qpsolvers
import scipy.linalg
import torch

from aicbf_torch.barriers import FunctionBarrier
from aicbf_torch.control import (
    DEFAULT_SOLVER_OPTIONS,
    CbfClfQP,
    ControllerConfig,
    PDNominal,
    QPStatus,
    SafetyController,
    closed_loop_matrix,
    lyapunov_clf,
    paper_clf,
)
from aicbf_torch.control.backends import PiqpDenseBackend, QpsolversBackend
from aicbf_torch.dynamics.local import PlanarUAV
from aicbf_torch.exceptions import ConfigError, MeasurementError, SolverError, UnknownNameError

F64 = torch.float64
DEST = torch.tensor([12.2, 9.0, 0.0, 0.0], dtype=F64)
EXTERNAL = torch.tensor([[10.2, 4, 0, 0], [8.5, 6, 0, 0], [14, 7, 0, 0], [9.5, 8.5, 0, 0]], dtype=F64)


def random_instances(count: int, n_rows: int, m: int, seed: int) -> dict[str, np.ndarray]:
    """Feasible random instances: every row holds with margin >= 0 at a point inside the box."""
    rng = np.random.default_rng(seed)
    u0 = rng.uniform(-0.8, 0.8, (count, m))
    lg = rng.normal(size=(count, n_rows, m))
    cd = -np.einsum("bkm,bm->bk", lg, u0) + rng.exponential(0.5, (count, n_rows))
    return {
        "Lg_h": lg,
        "cbf_drift": cd,
        "Lg_V": rng.normal(size=(count, m)),
        "clf_drift": rng.normal(size=count),
        "u_nom": rng.normal(scale=2.0, size=(count, m)),
    }


def clarabel_reference(inst: dict[str, np.ndarray], b: int, p: float, lo: float, hi: float) -> np.ndarray:
    """Eq. (38) assembled independently (box as lb/ub), solved by Clarabel."""
    lg, un = inst["Lg_h"][b], inst["u_nom"][b]
    m = un.size
    P = np.diag(np.r_[np.ones(m), 2 * p])
    q = np.r_[-un, 0.0]
    G = np.vstack([np.hstack([-lg, np.zeros((lg.shape[0], 1))]), np.r_[inst["Lg_V"][b], -1.0][None]])
    h = np.r_[inst["cbf_drift"][b], -inst["clf_drift"][b]]
    lb, ub = np.r_[np.full(m, lo), -1e20], np.r_[np.full(m, hi), 1e20]
    sol = qpsolvers.solve_problem(
        qpsolvers.Problem(scipy.sparse.csc_matrix(P), q, scipy.sparse.csc_matrix(G), h, lb=lb, ub=ub),
        solver="clarabel",
        tol_gap_abs=1e-10,
        tol_gap_rel=1e-10,
        tol_feas=1e-10,
    )
    assert sol.found
    return sol.x


def test_qp_agrees_with_clarabel_on_random_instances() -> None:
    count, n_rows, m, p, lo, hi = 240, 4, 2, 0.5, -1.0, 1.0
    inst = random_instances(count, n_rows, m, seed=0)
    qp = CbfClfQP(m, p=p, u_min=lo, u_max=hi)
    res = qp.solve(**{k: torch.as_tensor(v) for k, v in inst.items()})
    assert all(s is QPStatus.OPTIMAL for s in res.status) and bool(res.found.all())
    u, delta = res.u.numpy(), res.delta.numpy()
    for b in range(count):
        ref = clarabel_reference(inst, b, p, lo, hi)
        np.testing.assert_allclose(u[b], ref[:m], atol=1e-6, rtol=0)
        np.testing.assert_allclose(delta[b], ref[m], atol=1e-6, rtol=0)
        row = inst["Lg_h"][b] @ ref[:m] + inst["cbf_drift"][b]
        np.testing.assert_array_equal(res.active[b].numpy(), row <= 1e-6)
        np.testing.assert_array_equal(res.box_active[b].numpy(), (ref[:m] <= lo + 1e-6) | (ref[:m] >= hi - 1e-6))
    assert res.active.any(dim=1).sum() > 50, "too few instances with active barrier rows"
    assert res.box_active.any(dim=1).sum() > 50, "too few instances with active input bounds"
    assert (res.active.any(dim=1) & res.box_active.any(dim=1)).sum() > 10


def test_one_row_without_bounds_is_the_projection_onto_the_half_space() -> None:
    rng = np.random.default_rng(1)
    count, m = 50, 3
    a = rng.normal(size=(count, 1, m))
    b = rng.normal(size=(count, 1))
    u_nom = rng.normal(size=(count, m))
    qp = CbfClfQP(m)
    res = qp.solve(
        torch.as_tensor(a),
        torch.as_tensor(b),
        torch.zeros(count, m, dtype=F64),
        torch.full((count,), -1e3, dtype=F64),  # CLF row slack: delta = 0
        torch.as_tensor(u_nom),
    )
    a0 = a[:, 0]
    viol = np.maximum(0.0, -(np.einsum("bm,bm->b", a0, u_nom) + b[:, 0]))
    expected = u_nom + (viol / np.einsum("bm,bm->b", a0, a0))[:, None] * a0
    np.testing.assert_allclose(res.u.numpy(), expected, atol=1e-7, rtol=0)
    np.testing.assert_allclose(res.delta.numpy(), 0.0, atol=1e-7)
    np.testing.assert_array_equal(res.active[:, 0].numpy(), viol > 0)
    assert 10 < int((viol > 0).sum()) < count


def approaching(batch: int = 1) -> dict[str, torch.Tensor]:
    """Local UAV at the origin flying at 5 m/s towards an external UAV 1.5 m ahead."""
    x = torch.tensor([[0.0, 0.0, 5.0, 0.0]], dtype=F64).repeat(batch, 1)
    zhat = torch.tensor([[[1.5, 0.0, 0.0, 0.0]]], dtype=F64).repeat(batch, 1, 1)
    return {
        "x": x,
        "zhat": zhat,
        "zhat_dot": torch.zeros_like(zhat),
        "ytilde": torch.zeros(batch, 1, 2, dtype=F64),
        "ytilde_dot": torch.zeros(batch, 1, 2, dtype=F64),
    }


def controller(**cfg: object) -> SafetyController:
    return SafetyController(PlanarUAV(), PDNominal(DEST), ControllerConfig(**cfg))


def test_infeasible_hard_rows_are_relaxed_marked_and_counted() -> None:
    ctl = controller(barrier="position_hocbf", u_min=-0.1, u_max=0.1, r_min=0.5)
    with pytest.warns(RuntimeWarning, match="cbf_relaxed"):
        res = ctl.step(**approaching())
    assert res.status == [QPStatus.CBF_RELAXED] and str(res.status[0]) == "cbf_relaxed"
    assert not bool(res.found[0])
    torch.testing.assert_close(res.u[0, 0], torch.tensor(-0.1, dtype=F64), atol=1e-6, rtol=0)
    assert float(res.slack[0, 0]) > 1.0 and bool(res.active[0, 0])
    assert ctl.counters.cbf_relaxed_steps == 1 and ctl.counters.qp_failures == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per kind only
        ctl.step(**approaching())
    assert ctl.summary() == {"steps": 2, "scenario_steps": 2, "cbf_relaxed_steps": 2, "qp_failures": 0,
                             "nonfinite_rows_steps": 0, "implausible_fallback_steps": 0}


@pytest.mark.parametrize("kind", ["brake", "nominal", "last_safe"])
def test_solver_failure_applies_the_fallback(kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    ctl = controller(fallback=kind, u_min=-2.0, u_max=2.0, brake_gain=3.0)
    inputs = approaching(batch=2)
    inputs["zhat"][:] = EXTERNAL[:1]
    first = ctl.step(**inputs)  # a normal step: remembered as the last safe input
    assert first.status == [QPStatus.OPTIMAL] * 2
    monkeypatch.setattr(PiqpDenseBackend, "solve_one", lambda self, P, q, G, h: None)
    with pytest.warns(RuntimeWarning, match="fallback"):
        res = ctl.step(**inputs)
    assert res.status == [QPStatus.FAILED_FALLBACK] * 2 and res.n_fallback == 2
    expected = {
        "brake": torch.tensor([-2.0, 0.0], dtype=F64),  # -3 * 5 clipped to the box
        "nominal": ctl.nominal(inputs["x"])[0].clamp(-2, 2),
        "last_safe": first.u[0],
    }[kind]
    torch.testing.assert_close(res.u[0], expected)
    assert ctl.counters.qp_failures == 2 and ctl.counters.cbf_relaxed_steps == 0
    assert torch.isfinite(res.slack).all() and torch.isfinite(res.delta).all()


def test_qp_without_fallback_raises_on_failure(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(PiqpDenseBackend, "solve_one", lambda self, P, q, G, h: None)
    inst = {k: torch.as_tensor(v) for k, v in random_instances(2, 1, 2, seed=2).items()}
    with pytest.raises(SolverError, match="fallback_u"):
        CbfClfQP(2).solve(**inst)


def test_solver_is_a_setting_and_unknown_names_list_the_available_ones() -> None:
    inst = {k: torch.as_tensor(v) for k, v in random_instances(20, 3, 2, seed=3).items()}
    a = CbfClfQP(2, solver="piqp", u_max=1.0).solve(**inst)
    b = CbfClfQP(2, solver="clarabel", u_max=1.0).solve(**inst)
    torch.testing.assert_close(a.u, b.u, atol=1e-6, rtol=0)
    with pytest.raises(UnknownNameError, match="piqp"):
        CbfClfQP(2, solver="not_a_solver")
    with pytest.raises(UnknownNameError, match="clarabel"):
        ControllerConfig(solver="quadprog_missing")


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("p", -1.0),
        ("clf_rate", 0.0),
        ("barrier", "acbf"),
        ("fallback", "stop"),
        ("gamma", float("nan")),
        ("r_min", -0.1),
        ("u_min", 2.0),
        ("class_k", "quartic"),
        ("zhat_ddot", "exact"),
    ],
)
def test_config_validation_names_the_field(field: str, value: object) -> None:
    kwargs = {field: value}
    if field == "u_min":
        kwargs["u_max"] = 1.0
    with pytest.raises(ConfigError, match=field):
        ControllerConfig(**kwargs)


def test_modes_of_fig11_and_float32() -> None:
    x = torch.tensor([[9.0, 3.0, 0.0, 0.0], [10.0, 3.5, 1.0, 0.5]], dtype=F64)
    zhat = EXTERNAL.repeat(2, 1, 1)
    gen = torch.Generator().manual_seed(4)
    kw = {
        "zhat_dot": 0.3 * torch.randn(2, 4, 4, generator=gen, dtype=F64),
        "ytilde": 0.2 * torch.randn(2, 4, 2, generator=gen, dtype=F64),
        "ytilde_dot": torch.randn(2, 4, 2, generator=gen, dtype=F64),
    }
    for barrier in ("aicbf", "cbf", "none", "position_hocbf"):
        ctl = controller(barrier=barrier, u_min=-5.0, u_max=5.0)
        r64 = ctl.step(x, zhat, **kw)
        r32 = ctl.step(x.float(), zhat.float(), **{k: v.float() for k, v in kw.items()})
        assert r32.u.dtype == torch.float32 and r32.delta.dtype == torch.float32
        torch.testing.assert_close(r32.u.double(), r64.u, atol=1e-3, rtol=1e-3)
        assert r64.active.shape == ((2, 0) if barrier == "none" else (2, 4))
    none = controller(barrier="none").step(x, zhat, **kw)
    torch.testing.assert_close(none.u, PDNominal(DEST)(x), atol=1e-6, rtol=0)  # u_nom meets the CLF row
    torch.testing.assert_close(none.delta, torch.zeros(2, dtype=F64), atol=1e-6, rtol=0)


def test_user_barrier_in_the_controller() -> None:
    def keep_left(x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        return zhat[0] - x[0] - margin - 0.5

    ctl = SafetyController(PlanarUAV(), PDNominal(DEST), barrier=FunctionBarrier(keep_left, relative_degree=2))
    res = ctl.step(**approaching())
    assert res.status == [QPStatus.OPTIMAL] and float(res.u[0, 0]) < 0


def test_nan_inputs_to_the_controller_raise() -> None:
    inputs = approaching()
    inputs["ytilde"] = inputs["ytilde"].clone()
    inputs["ytilde"][0, 0, 1] = float("nan")
    with pytest.raises(MeasurementError, match="ytilde"):
        controller().step(**inputs)
    with pytest.raises(ConfigError, match="ytilde_dot"):
        controller().step(**{**approaching(), "ytilde_dot": None})


def test_lyapunov_clf_solves_the_lyapunov_equation() -> None:
    dyn, nom = PlanarUAV(), PDNominal(DEST, kp=1.0, kv=1.5)
    clf = lyapunov_clf(dyn, nom)
    a = closed_loop_matrix(dyn, nom)[0].numpy()
    P = clf.P.numpy()
    np.testing.assert_allclose(a.T @ P + P @ a, -np.eye(4), atol=1e-12)
    expected_a = np.zeros((4, 4))
    expected_a[:2, 2:] = np.eye(2)
    expected_a[2:, :2] = -1.0 * np.eye(2)
    expected_a[2:, 2:] = -(1.5 + 0.4) * np.eye(2)
    np.testing.assert_allclose(a, expected_a, atol=1e-12)
    x = torch.randn(6, 4, dtype=F64)
    f, g = dyn.f(x), dyn.g(x)
    terms = clf(x, f, g)
    e = (x - DEST).numpy()
    np.testing.assert_allclose(terms.V.numpy(), np.einsum("bi,ij,bj->b", e, P, e), atol=1e-12)
    vdot = terms.Lf_V + (terms.Lg_V * nom(x)).sum(-1)
    np.testing.assert_allclose(vdot.numpy(), -np.einsum("bi,bi->b", e, e), atol=1e-10)  # linear closed loop


def test_paper_clf_matches_autograd() -> None:
    dyn, nom = PlanarUAV(), PDNominal(DEST)
    clf = paper_clf(dyn, nom)
    x = torch.randn(5, 4, dtype=F64)
    f, g = dyn.f(x), dyn.g(x)
    closed = clf(x, f, g)
    generic = type(clf).__mro__[1].forward(clf, x, f, g)  # the base class's autograd path
    for a, b in ((closed.V, generic.V), (closed.Lf_V, generic.Lf_V), (closed.Lg_V, generic.Lg_V)):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    torch.testing.assert_close(closed.V, 0.5 * ((x - DEST) ** 2).sum(-1))


def test_pd_nominal() -> None:
    nom = PDNominal(DEST, kp=2.0, kv=3.0)
    x = torch.tensor([[9.0, 3.0, 1.0, -1.0]], dtype=F64)
    torch.testing.assert_close(nom(x), torch.tensor([[2 * 3.2 - 3.0, 2 * 6.0 + 3.0]], dtype=F64))
    with pytest.raises(ConfigError, match="kp"):
        PDNominal(DEST, kp=0.0)


def test_solver_options_the_backend_rejects_are_refused_up_front():
    from aicbf_torch.control.qp import CbfClfQP
    from aicbf_torch.exceptions import ConfigError

    with pytest.raises(ConfigError, match="eps_abs_typo"):
        CbfClfQP(2, solver="piqp", solver_options={"eps_abs_typo": 1e-9})


def _conflicting_instances(count: int, seed: int) -> dict[str, torch.Tensor]:
    """Random instances where about half the hard problems conflict with the box |u| <= 0.5."""
    inst = {k: torch.as_tensor(v) for k, v in random_instances(count, 3, 2, seed=seed).items()}
    inst["cbf_drift"] = inst["cbf_drift"] - torch.linspace(0.0, 3.0, count)[:, None]  # rows need ever larger u
    return inst


@pytest.mark.parametrize("solver", ["qpsolvers/piqp", "torch_batched"])
def test_the_policy_gives_every_backend_the_same_statuses(solver: str) -> None:
    """PIQP direct, PIQP through qpsolvers.solve_problem and the batched torch solver under one policy."""
    inst = _conflicting_instances(24, seed=5)
    ref = CbfClfQP(2, u_min=-0.5, u_max=0.5).solve(**inst)
    qp = CbfClfQP(2, solver=solver.split("/")[-1], u_min=-0.5, u_max=0.5)
    if solver == "qpsolvers/piqp":
        qp._backends["piqp"] = QpsolversBackend("piqp", qp.options)
    other = qp.solve(**inst)
    n_relaxed = ref.n_relaxed
    assert 0 < n_relaxed < 24, "the instances should mix optimal and relaxed problems"
    assert torch.equal(ref.status_code, other.status_code)
    torch.testing.assert_close(other.u, ref.u, atol=1e-5, rtol=0)
    assert torch.equal(ref.found, ref.status_code == 0)
    relaxed = ref.status_code == int(QPStatus.CBF_RELAXED)
    assert bool((ref.slack[relaxed].amax(-1) > 0).all()) and bool((ref.slack[~relaxed] == 0).all())


class _CountingBackend(PiqpDenseBackend):
    """PIQP that records the batch sizes it was asked to solve and fails every relaxed problem."""

    def __init__(self) -> None:
        super().__init__(DEFAULT_SOLVER_OPTIONS["piqp"])
        self.batches: list[int] = []

    def solve_batch(self, problem):  # noqa: ANN001, ANN201
        self.batches.append(problem.batch)
        z = super().solve_batch(problem)
        return z if problem.q.shape[1] == problem.m + 1 else torch.full_like(z, torch.nan)


def test_skipped_scenarios_reach_no_backend_and_failed_relaxations_take_the_fallback() -> None:
    inst = _conflicting_instances(6, seed=8)
    qp = CbfClfQP(2, u_min=-0.5, u_max=0.5)
    backend = _CountingBackend()
    qp._backends["piqp"] = backend
    skip = torch.tensor([True, False, False, False, False, False])
    fallback = torch.full((6, 2), 0.25, dtype=F64)
    res = qp.solve(**inst, skip=skip, fallback_u=fallback)
    assert backend.batches[0] == 5, "the skipped scenario was sent to the solver"
    codes = res.status_code
    assert int(codes[0]) == int(QPStatus.FAILED_FALLBACK)
    # every hard failure goes to the relaxed problem, which this backend fails: fallback, violation reported
    hard_failed = codes[1:] != int(QPStatus.OPTIMAL)
    assert bool(hard_failed.any()) and bool((codes[1:][hard_failed] == int(QPStatus.FAILED_FALLBACK)).all())
    fb = codes == int(QPStatus.FAILED_FALLBACK)
    torch.testing.assert_close(res.u[fb], fallback[fb])
    row = torch.einsum("bkm,bm->bk", inst["Lg_h"][fb], res.u[fb]) + inst["cbf_drift"][fb]
    torch.testing.assert_close(res.slack[fb], (-row).clamp(min=0.0))
