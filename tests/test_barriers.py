"""Barrier functions, margins, class-K functions and their autograd Lie rows."""

from __future__ import annotations

import math

import pytest
import torch

from aicbf_torch.barriers import (
    CLASS_K,
    FunctionBarrier,
    barrier_rows,
    estimation_margin,
    estimation_margin_rate,
    make_barrier,
    make_class_k,
    safe_norm,
)
from aicbf_torch.dynamics.local import PlanarUAV
from aicbf_torch.exceptions import ConfigError, MeasurementError, ShapeError, UnknownNameError

B, N, n, m = 5, 3, 4, 2
F64 = torch.float64


def random_inputs(seed: int = 0, dtype: torch.dtype = F64) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, dtype=F64).to(dtype)

    x = r(B, n)
    return {
        "x": x,
        "f": r(B, n),
        "g": r(B, n, m),
        "zhat": r(B, N, n) * 2,
        "zhat_dot": r(B, N, n),
        "margin": r(B, N).abs(),
        "margin_dot": r(B, N),
    }


def test_aicbf_rows_match_hand_derivation() -> None:
    d = random_inputs(1)
    k = 0.7
    rows = barrier_rows(make_barrier("aicbf", r_min=0.3), **d, class_k=make_class_k("linear", k))
    diff = d["x"][:, None, :] - d["zhat"]  # (B, N, n)
    norm = diff.norm(dim=-1)
    unit = diff / norm[..., None]
    h = norm - d["margin"] - 0.3
    tol = dict(atol=1e-10, rtol=0)
    torch.testing.assert_close(rows.h, h, **tol)
    torch.testing.assert_close(rows.Lf_h, (unit * d["f"][:, None]).sum(-1), **tol)
    torch.testing.assert_close(rows.Lg_h, torch.einsum("bkn,bnm->bkm", unit, d["g"]), **tol)
    torch.testing.assert_close(rows.LF_h, -(unit * d["zhat_dot"]).sum(-1), **tol)
    torch.testing.assert_close(rows.margin_term, -d["margin_dot"], **tol)
    torch.testing.assert_close(rows.class_k_term, k * h, **tol)
    assert rows.h.dtype == F64 and rows.Lg_h.shape == (B, N, m)


def test_cbf_drops_the_margin_and_margin_rate_can_be_switched_off() -> None:
    d = random_inputs(2)
    rows = barrier_rows(make_barrier("cbf", r_min=0.3), **d)
    torch.testing.assert_close(rows.h, (d["x"][:, None] - d["zhat"]).norm(dim=-1) - 0.3, atol=1e-12, rtol=0)
    assert torch.all(rows.margin_term == 0)
    d["margin_dot"] = None
    rows = barrier_rows(make_barrier("aicbf"), **d)
    assert torch.all(rows.margin_term == 0)


def test_none_barrier_has_no_rows() -> None:
    rows = barrier_rows(make_barrier("none"), **random_inputs(3))
    assert rows.h.shape == (B, 0) and rows.Lg_h.shape == (B, 0, m) and rows.drift.shape == (B, 0)


def smooth_user_barrier(x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
    d = x - zhat
    ellipse = d[0] ** 2 / 4.0 + d[1] ** 2 + 0.3 * torch.sin(d[2]) * d[3]
    return ellipse - (1.0 + margin) ** 2 + 0.1 * torch.tanh(x[2] * zhat[3])


def test_user_barrier_rows_match_central_finite_differences() -> None:
    d = random_inputs(4)
    rows = barrier_rows(FunctionBarrier(smooth_user_barrier), **d)
    hv = torch.vmap(torch.vmap(smooth_user_barrier, in_dims=(None, 0, 0)))
    x, z, mg = d["x"], d["zhat"], d["margin"]
    eps = 1e-6

    def fd(dx: torch.Tensor, dz: torch.Tensor, dm: torch.Tensor) -> torch.Tensor:
        plus = hv(x + eps * dx, z + eps * dz, mg + eps * dm)
        minus = hv(x - eps * dx, z - eps * dz, mg - eps * dm)
        return (plus - minus) / (2 * eps)

    zx, zz, zm = torch.zeros_like(x), torch.zeros_like(z), torch.zeros_like(mg)
    tol = dict(atol=1e-7, rtol=1e-7)
    torch.testing.assert_close(rows.h, hv(x, z, mg), atol=1e-12, rtol=0)
    torch.testing.assert_close(rows.Lf_h, fd(d["f"], zz, zm), **tol)
    for j in range(m):
        torch.testing.assert_close(rows.Lg_h[..., j], fd(d["g"][..., j], zz, zm), **tol)
    torch.testing.assert_close(rows.LF_h, fd(zx, d["zhat_dot"], zm), **tol)
    torch.testing.assert_close(rows.margin_term, fd(zx, zz, d["margin_dot"]), **tol)


def test_position_hocbf_matches_hand_derivation() -> None:
    d = random_inputs(5)
    dyn = PlanarUAV(drag=0.4)
    x = d["x"]
    d["f"], d["g"] = dyn.f(x), dyn.g(x)
    k1, k2, r_min = 0.8, 1.3, 0.4
    barrier = make_barrier("position_hocbf", r_min=r_min, alpha1=make_class_k("linear", k1))
    zdd = torch.randn(B, N, n, dtype=F64)
    rows = barrier_rows(barrier, **d, class_k=make_class_k("linear", k2), f_fn=dyn.f, zhat_ddot=zdd)
    p, v = x[:, None, :2], x[:, None, 2:]
    ph, phd, phdd = d["zhat"][..., :2], d["zhat_dot"][..., :2], zdd[..., :2]
    md = d["margin_dot"]
    diff = p - ph
    r = diff.norm(dim=-1)
    nrm = diff / r[..., None]
    w = v - phd
    nw = (nrm * w).sum(-1)
    h = r - d["margin"] - r_min
    psi = nw - md + k1 * h
    drift = (w * w).sum(-1) / r - nw**2 / r + (nrm * (-0.4 * v - phdd)).sum(-1) + k1 * (nw - md) + k2 * psi
    tol = dict(atol=1e-10, rtol=0)
    torch.testing.assert_close(rows.h, h, **tol)
    torch.testing.assert_close(rows.psi, psi, **tol)
    torch.testing.assert_close(rows.Lg_h, nrm, **tol)
    torch.testing.assert_close(rows.drift, drift, **tol)


def test_position_hocbf_default_zhat_ddot_is_the_observer_acceleration() -> None:
    d = random_inputs(6)
    dyn = PlanarUAV()
    d["f"], d["g"] = dyn.f(d["x"]), dyn.g(d["x"])
    barrier = make_barrier("position_hocbf")
    zdd = torch.zeros_like(d["zhat_dot"])
    zdd[..., :2] = d["zhat_dot"][..., 2:]
    a = barrier_rows(barrier, **d, f_fn=dyn.f)
    b = barrier_rows(barrier, **d, f_fn=dyn.f, zhat_ddot=zdd)
    torch.testing.assert_close(a.drift, b.drift, atol=1e-12, rtol=0)
    with pytest.raises(ConfigError, match="f_fn"):
        barrier_rows(barrier, **d)


def test_coincident_states_give_finite_values_and_gradients() -> None:
    d = random_inputs(7)
    d["zhat"][:, 0] = d["x"]  # x == zhat for agent 0
    dyn = PlanarUAV()
    d["f"], d["g"] = dyn.f(d["x"]), dyn.g(d["x"])
    for name in ("aicbf", "cbf", "position_hocbf"):
        rows = barrier_rows(make_barrier(name), **d, f_fn=dyn.f)
        for t in (rows.h, rows.Lf_h, rows.Lg_h, rows.LF_h, rows.margin_term, rows.class_k_term):
            assert torch.isfinite(t).all(), name
    v = torch.zeros(3, 4, dtype=F64, requires_grad=True)
    (grad,) = torch.autograd.grad(safe_norm(v).sum(), v)
    assert torch.all(grad == 0)
    yt = torch.zeros(B, N, 2, dtype=F64)
    ytd = torch.randn(B, N, 2, dtype=F64)
    assert torch.isfinite(estimation_margin(yt, 1.5)).all()
    torch.testing.assert_close(estimation_margin_rate(yt, ytd, 1.5), ytd.norm(dim=-1) / math.sqrt(1.5))


def test_safe_norm_is_exact_away_from_zero() -> None:
    v = torch.randn(100, 4, dtype=F64)
    torch.testing.assert_close(safe_norm(v), v.norm(dim=-1), atol=1e-15, rtol=0)


def test_margin_and_rate_match_definition_and_finite_difference() -> None:
    gen = torch.Generator().manual_seed(8)
    yt = torch.randn(B, N, 2, generator=gen, dtype=F64)
    ytd = torch.randn(B, N, 2, generator=gen, dtype=F64)
    gamma, eps = 1.5, 1e-6
    torch.testing.assert_close(estimation_margin(yt, gamma), yt.norm(dim=-1) / math.sqrt(gamma))
    fd = (estimation_margin(yt + eps * ytd, gamma) - estimation_margin(yt - eps * ytd, gamma)) / (2 * eps)
    torch.testing.assert_close(estimation_margin_rate(yt, ytd, gamma), fd, atol=1e-8, rtol=1e-8)
    with pytest.raises(ConfigError, match="gamma"):
        estimation_margin(yt, 0.0)


@pytest.mark.parametrize("field", ["x", "zhat", "zhat_dot", "margin", "margin_dot", "f"])
def test_nan_inputs_raise_measurement_error(field: str) -> None:
    d = random_inputs(9)
    d[field] = d[field].clone()
    d[field].view(-1)[0] = float("nan")
    with pytest.raises(MeasurementError, match="NaN"):
        barrier_rows(make_barrier("aicbf"), **d)


def test_wrong_shapes_raise_shape_error() -> None:
    d = random_inputs(10)
    d["zhat_dot"] = d["zhat_dot"][:, :1]
    with pytest.raises(ShapeError, match="zhat_dot"):
        barrier_rows(make_barrier("aicbf"), **d)


def test_float32_rows_match_float64() -> None:
    d64, d32 = random_inputs(11), random_inputs(11, torch.float32)
    for name in ("aicbf", "position_hocbf"):
        dyn = PlanarUAV()
        r64 = barrier_rows(make_barrier(name), **{**d64, "f": dyn.f(d64["x"]), "g": dyn.g(d64["x"])}, f_fn=dyn.f)
        r32 = barrier_rows(make_barrier(name), **{**d32, "f": dyn.f(d32["x"]), "g": dyn.g(d32["x"])}, f_fn=dyn.f)
        assert r32.drift.dtype == torch.float32 and r32.Lg_h.dtype == torch.float32
        torch.testing.assert_close(r32.drift.double(), r64.drift, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(r32.Lg_h.double(), r64.Lg_h, atol=1e-5, rtol=1e-5)


def test_class_k_registry() -> None:
    h = torch.linspace(-2, 2, 9, dtype=F64)
    torch.testing.assert_close(make_class_k("linear", 2.0)(h), 2 * h)
    torch.testing.assert_close(make_class_k("cubic", 0.5)(h), 0.5 * h**3)
    assert {"linear", "cubic"} <= set(CLASS_K.names())
    with pytest.raises(UnknownNameError, match="cubic, linear"):
        make_class_k("quartic")
    with pytest.raises(ConfigError, match="gain"):
        make_class_k("linear", -1.0)


def test_unknown_barrier_lists_valid_names() -> None:
    with pytest.raises(UnknownNameError, match="aicbf, cbf, none, position_hocbf"):
        make_barrier("aicfb")
