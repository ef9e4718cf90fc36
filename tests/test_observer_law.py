"""The NN adaptive observer (eq. 12) and the learning laws (eqs. 18-19, static baseline)."""

import numpy as np
import pytest
import scipy.linalg
import torch
from conftest import random_system

from aicbf_torch.dynamics import ExternalUAVs, LinearExternal
from aicbf_torch.exceptions import AicbfError
from aicbf_torch.laws import LawConfig, PaperLaw, StaticGradientLaw
from aicbf_torch.laws.derivatives import build_derivative
from aicbf_torch.observers import (
    FULL_STATE_C,
    PAPER_A,
    POSITIONS_C,
    Approximator,
    LinearInW,
    ObserverBank,
    ObserverConfig,
)
from aicbf_torch.sim import run_observers

DT = 0.01


def random_bank(rng, B=3, N=4, n=4, p=3, width=7):
    A, C, poles = random_system(rng, n, p)
    approx = LinearInW(B, N, n, width=width, seed=3)
    with torch.no_grad():
        approx.W.copy_(torch.as_tensor(rng.normal(size=(B, N, width, n))))
    bank = ObserverBank(A, C, approx, poles=poles, zhat0=torch.as_tensor(rng.normal(size=(B, N, n))))
    y = torch.as_tensor(rng.normal(size=(B, N, p)))
    y_dot = torch.as_tensor(rng.normal(size=(B, N, p)))
    return bank, y, y_dot


def hand_update(bank: ObserverBank, y, y_dot, alpha, dt):
    """``alpha dt phi(zhat) e^T C`` written out from eqs. (12), (18), (19)."""
    zhat, A, C, H = bank.zhat, bank.A, bank.C, bank.H
    phi = bank.approximator.features(zhat)  # (B, N, l)
    W = bank.approximator.W
    zhat_dot = zhat @ A.T + torch.einsum("bnl,bnlk->bnk", phi, W) + (y - zhat @ C.T) @ H.T
    ytilde = y - zhat @ C.T
    Cpinv = torch.linalg.pinv(C)
    e = (y_dot - zhat_dot @ C.T) - ytilde @ (C @ (A - H @ C) @ Cpinv).T
    return alpha * dt * phi[..., :, None] * (e @ C)[..., None, :]


def test_paper_step_equals_hand_formula(rng):
    bank, y, y_dot = random_bank(rng)
    alpha = 0.7
    expected = bank.approximator.W.detach() + hand_update(bank, y, y_dot, alpha, DT)
    law = PaperLaw(bank, alpha=alpha, dt=DT)
    result = law.step(y=y, y_dot=y_dot)
    assert torch.allclose(bank.approximator.W, expected, atol=1e-12, rtol=0)
    assert result.iterations.eq(1).all()


def test_autograd_path_equals_closed_form(rng):
    bank, y, y_dot = random_bank(rng)
    law = PaperLaw(bank, alpha=1.0, dt=DT)
    _, dJ_dN = law.evaluate(y, y_dot)
    closed = bank.approximator.vjp(bank.zhat, dJ_dN)[0]
    generic = Approximator.vjp(bank.approximator, bank.zhat, dJ_dN)[0]
    assert torch.allclose(closed, generic, atol=1e-12, rtol=0)

    expected = bank.approximator.W.detach() + hand_update(bank, y, y_dot, 1.0, DT)
    law.step(lambda: law.evaluate(y, y_dot)[0])  # user-objective path through autograd
    assert torch.allclose(bank.approximator.W, expected, atol=1e-12, rtol=0)


def test_inner_loop_stops_below_threshold(rng):
    bank, y, y_dot = random_bank(rng)
    J0 = PaperLaw(bank, alpha=1.0, dt=DT).evaluate(y, y_dot)[0].detach()
    delta_th = float(J0.median())
    law = PaperLaw(bank, alpha=1.0, dt=DT, delta_th=delta_th, max_iters=50)
    result = law.step(y=y, y_dot=y_dot)
    assert (result.iterations[J0 <= delta_th] == 0).all()
    assert (result.iterations[J0 > delta_th] >= 1).all()
    done = result.iterations < 50
    assert (result.objective_after[done & (J0 > delta_th)] <= delta_th).all()
    assert (result.objective_after <= result.objective_before + 1e-12).all()


def test_static_law_update(rng):
    bank, y, _ = random_bank(rng)
    alpha, rho = 0.3, 0.5
    W0 = bank.approximator.W.detach().clone()
    phi = bank.approximator.features(bank.zhat)
    ytilde = y - bank.zhat @ bank.C.T
    direction = ytilde @ bank.C @ torch.linalg.inv(bank.A - bank.H @ bank.C)
    expected = W0 - alpha * DT * (phi[..., :, None] * direction[..., None, :])
    expected = expected - alpha * DT * rho * ytilde.norm(dim=-1)[..., None, None] * expected
    StaticGradientLaw(bank, alpha=alpha, dt=DT, rho=rho).step(y=y, y_dot=None)
    assert torch.allclose(bank.approximator.W, expected, atol=1e-12, rtol=0)


def test_linear_agent_without_learning_matches_expm(rng):
    A, C, poles = random_system(rng, 4, 2)
    cfg = ObserverConfig(A=A.tolist(), C=C.tolist(), poles=poles.tolist())
    z0 = torch.as_tensor(rng.normal(size=(2, 3, 4)))
    zhat0 = torch.as_tensor(rng.normal(size=(2, 3, 4)))
    with pytest.warns(UserWarning, match="has rank 2 < 4"):
        bank = cfg.build(2, 3, zhat0=zhat0)
    traj = run_observers(LinearExternal(A), bank, z0, T=3.0, dt=DT)
    Ac = (bank.A - bank.H @ bank.C).numpy()
    err0 = (z0 - zhat0).numpy()
    for k in (0, 50, 150, 300):
        expected = err0 @ scipy.linalg.expm(Ac * float(traj.t[k])).T
        np.testing.assert_allclose((traj.z[k] - traj.zhat[k]).numpy(), expected, atol=1e-6, rtol=0)


def paper_uav_run(C, law_on: bool, law: str = "paper", N: int = 1, B: int = 1, T: float = 10.0):
    goals = [[14.0, 9.0], [8.0, 10.0], [12.0, 3.0], [10.0, 7.0]][:N]
    ext = ExternalUAVs(goals=goals, kp=0.6, kv=1.0, drag=0.2, swirl=[0.3, -0.2, 0.1, 0.0][:N])
    z0 = torch.tensor([[10.2, 4.0, 0.0, 0.0], [8.5, 6.0, 0.0, 0.0], [14.0, 7.0, 0.0, 0.0], [9.5, 8.5, 0.0, 0.0]])
    z0 = z0[:N].expand(B, N, 4).clone().double()
    cfg = ObserverConfig(C=C, input_offset=[11.0, 6.0, 0.0, 0.0], input_scale=[4.0, 4.0, 2.0, 2.0])
    bank = cfg.build(B, N, zhat0=z0 + torch.tensor([-1.0, 1.0, 0.0, 0.0]))
    lw, der = LawConfig(name=law).build(bank, DT)
    return bank, run_observers(ext, bank, z0, T, DT, law=lw if law_on else None, derivative=der)


def test_full_state_learning_cuts_error_below_ten_percent():
    _, learned = paper_uav_run(FULL_STATE_C, True)
    _, frozen = paper_uav_run(FULL_STATE_C, False)
    ratio = learned.rms_error(8.0) / frozen.rms_error(8.0)
    assert float(ratio) < 0.10


def test_positions_only_leaves_velocity_rows_unadapted():
    with pytest.warns(UserWarning, match="has rank 2 < 4"):
        bank, traj = paper_uav_run(POSITIONS_C, True)
    W = bank.approximator.W
    assert torch.count_nonzero(W[..., 2:]) == 0  # velocity rows of W^T phi
    assert float(W[..., :2].abs().max()) > 1e-3
    _, frozen = paper_uav_run(POSITIONS_C, False)
    assert float(traj.rms_error(8.0, rows=[0, 1]) / frozen.rms_error(8.0, rows=[0, 1])) < 0.1


def test_static_law_adapts_unmeasured_rows():
    with pytest.warns(UserWarning):
        bank, static = paper_uav_run(POSITIONS_C, True, law="static")
        _, paper = paper_uav_run(POSITIONS_C, True, law="paper")
    assert float(bank.approximator.W[..., 2:].abs().max()) > 1e-3
    assert float(static.rms_error(8.0)) < float(paper.rms_error(8.0))


def test_bank_equals_single_observers():
    bank, traj = paper_uav_run(FULL_STATE_C, True, N=4, B=2, T=3.0)
    for i in range(4):
        goals = [[14.0, 9.0], [8.0, 10.0], [12.0, 3.0], [10.0, 7.0]]
        ext = ExternalUAVs(goals=[goals[i]], kp=0.6, kv=1.0, drag=0.2, swirl=[[0.3, -0.2, 0.1, 0.0][i]])
        cfg = ObserverConfig(C=FULL_STATE_C, input_offset=[11.0, 6.0, 0.0, 0.0], input_scale=[4.0, 4.0, 2.0, 2.0])
        z0 = traj.z[0][:, i : i + 1].clone()
        single = cfg.build(2, 1, zhat0=traj.zhat[0][:, i : i + 1])
        lw, der = LawConfig().build(single, DT)
        one = run_observers(ext, single, z0, 3.0, DT, law=lw, derivative=der)
        assert torch.allclose(one.zhat[:, :, 0], traj.zhat[:, :, i], atol=1e-10, rtol=0)
        assert torch.allclose(single.approximator.W[:, 0], bank.approximator.W[:, i], atol=1e-10, rtol=0)


@pytest.mark.parametrize("network", ["linear_in_w", "mlp"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtypes_and_networks_learn(network, dtype):
    cfg = ObserverConfig(C=FULL_STATE_C, network=network, depth=1, width=16,
                         input_offset=[11.0, 6.0, 0.0, 0.0], input_scale=[4.0, 4.0, 2.0, 2.0])
    z0 = torch.tensor([[[10.2, 4.0, 0.0, 0.0]]], dtype=dtype)
    bank = cfg.build(1, 1, zhat0=z0 + 1.0, dtype=dtype, device=z0.device)
    assert bank.zhat.dtype == dtype and bank.A.dtype == dtype
    assert all(p.dtype == dtype for p in bank.parameters())
    ext = ExternalUAVs(goals=[[14.0, 9.0]], swirl=0.3).to(dtype)
    lw, der = LawConfig(alpha=2.0).build(bank, DT)
    learned = run_observers(ext, bank, z0, 4.0, DT, law=lw, derivative=der)
    frozen = run_observers(ext, cfg.build(1, 1, zhat0=z0 + 1.0, dtype=dtype), z0, 4.0, DT)
    assert learned.zhat.dtype == dtype and learned.zhat.device == z0.device
    assert float(learned.rms_error(3.0)) < 0.5 * float(frozen.rms_error(3.0))


def test_user_module_network_matches_mlp_and_keeps_agents_separate():
    torch.manual_seed(0)
    user = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 4)).double()
    bank = ObserverConfig(C=FULL_STATE_C).build(2, 3, module=user, zhat0=torch.randn(2, 3, 4))
    zhat = torch.randn(2, 3, 4, dtype=torch.float64)
    assert torch.allclose(bank.approximator(zhat), user(zhat), atol=1e-12)
    law = PaperLaw(bank, alpha=1.0, dt=DT)
    y = torch.randn(2, 3, 4, dtype=torch.float64)
    law.step(y=y, y_dot=torch.randn(2, 3, 4, dtype=torch.float64))
    first = bank.approximator.stacked[0]
    assert not torch.allclose(first[0, 0], first[1, 2])  # each agent got its own update


def test_pole_placement_and_derivatives():
    bank = ObserverConfig(C=FULL_STATE_C, poles=[-2.0, -3.0, -4.0, -5.0]).build(1, 1)
    eig = np.sort(np.linalg.eigvals((bank.A - bank.H @ bank.C).numpy()).real)
    np.testing.assert_allclose(eig, [-5.0, -4.0, -3.0, -2.0], atol=1e-9)

    t = torch.arange(0, 1.0, DT, dtype=torch.float64)
    signal = torch.stack([torch.sin(3 * t), t**2], -1)[:, None, None, :]  # (K, 1, 1, 2)
    fd, filt = build_derivative("finite_difference", DT), build_derivative("filtered", DT, tau=0.02)
    assert fd.update(signal[0]) is None and filt.update(signal[0]) is None
    for k in range(1, len(t)):
        d_fd, d_f = fd.update(signal[k]), filt.update(signal[k])
    exact = torch.tensor([3 * torch.cos(3 * t[-1]), 2 * t[-1]], dtype=torch.float64)
    assert torch.allclose(d_fd[0, 0], exact, atol=0.05)
    assert torch.allclose(d_f[0, 0], exact, atol=0.1)
    with pytest.raises(AicbfError, match="exact"):
        build_derivative("exact", DT).update(signal[0])


def good_cfg(**kw):
    return ObserverConfig(C=FULL_STATE_C, **kw)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: ObserverConfig(A=[[-1.0, 0.0, 0.0]], C=[[1.0, 0.0, 0.0]]).build(1, 1), "square"),
        (lambda: ObserverConfig(C=[[1.0, 0.0, 0.0]]).build(1, 1), r"\(p, n\)"),
        (lambda: good_cfg(A=(np.array(PAPER_A) + 5 * np.eye(4)).tolist()).build(1, 1), "not Hurwitz"),
        (lambda: ObserverConfig(A=np.diag([-1.0, -2.0, -3.0, -4.0]).tolist()).build(1, 1), "not observable"),
        (lambda: good_cfg(H=(-5 * np.eye(4)).tolist()).build(1, 1), r"A - H C is not Hurwitz"),
        (lambda: good_cfg(H=np.eye(3).tolist()).build(1, 1), "H must have shape"),
        (lambda: good_cfg(activation="swish").build(1, 1), "valid activations: rbf, relu, sigmoid"),
        (lambda: LawConfig(alpha=0.0).build(good_cfg().build(1, 1), DT), "alpha"),
        (lambda: LawConfig(alpha=-1.0, name="static").build(good_cfg().build(1, 1), DT), "alpha"),
        (lambda: LawConfig().build(good_cfg().build(1, 1), 0.0), "dt"),
        (lambda: LawConfig(name="newton").build(good_cfg().build(1, 1), DT), "valid laws: paper, static"),
        (lambda: good_cfg().build(2, 3, zhat0=torch.zeros(4, 4)), "does not broadcast"),
        (lambda: good_cfg(width=0).build(1, 1), "width"),
    ],
)
def test_bad_input_raises_project_error(make, match):
    with pytest.raises(AicbfError, match=match):
        make()


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nan_or_inf_measurement_raises(bad):
    bank = good_cfg().build(2, 3)
    law = PaperLaw(bank, alpha=1.0, dt=DT)
    y = torch.zeros(2, 3, 4, dtype=torch.float64)
    y[1, 2, 0] = bad
    with pytest.raises(AicbfError, match="NaN or Inf"):
        law.step(y=y, y_dot=torch.zeros_like(y))
    with pytest.raises(AicbfError, match=r"expected \(B, N, p\)"):
        law.step(y=torch.zeros(2, 3, 2, dtype=torch.float64), y_dot=None)


def test_measurement_of_another_dtype_is_refused():
    bank = good_cfg().build(1, 2)
    law = PaperLaw(bank, alpha=1.0, dt=DT)
    with pytest.raises(AicbfError, match="float32.*float64"):
        law.step(y=torch.zeros(1, 2, 4, dtype=torch.float32), y_dot=None)
