"""The paper scenario's closed loop written plainly with numpy and cvxpy, as a researcher would.

One Python loop over time, loops over the external agents, hand-derived Lie derivatives of the
position barrier (relative degree 2, the paper scenario's default: ``zhat''`` along the observer's
field with the law's weight rate, the margin's sampled differences), and a cvxpy problem built
anew at every step (``rebuild=True``) or, as extra information, once with cvxpy parameters
(``rebuild=False``). The numbers (observer matrices, random features, gains) are taken from the
toolkit's own build of the scenario, so both integrate the same system; :func:`run_reference`
returns the local trajectory so the bench can check that they agree.

This file is the *reference* of ``aicbf bench``: it is not used by the toolkit.
"""

from __future__ import annotations

import time

import cvxpy as cp
import numpy as np


def _params(sim) -> dict:
    """Every number of the scenario, as numpy arrays, from a toolkit ``Simulation``."""
    bank, ext, ctl = sim.bank, sim.external, sim.controller
    approx = bank.approximator
    cfg = ctl.config
    return dict(
        A=bank.A.numpy(), C=bank.C.numpy(), H=bank.H.numpy(), Ac=bank.A_c.numpy(), Cp=bank.C_pinv.numpy(),
        V=approx.V.numpy(), b=approx.b.numpy(), off=approx.input_offset.numpy(), scale=approx.input_scale.numpy(),
        alpha=sim.law.param_groups[0]["alpha"], dt=sim.config.dt,
        goals=ext.goals.numpy(), kp=ext.kp.numpy(), kv=ext.kv.numpy(), drag=ext.drag.numpy(), swirl=ext.swirl.numpy(),
        local_drag=sim.local.drag, x_goal=sim.x_goal[0].numpy(), nkp=sim.controller.nominal.kp,
        nkv=sim.controller.nominal.kv, P_clf=ctl.clf.P.numpy(), clf_rate=cfg.clf_rate, p=cfg.p, gamma=cfg.gamma,
        r_min=cfg.r_min, k1=ctl.barrier.alpha1.gain, k=ctl.class_k.gain,
        x0=sim.x0[0].numpy().copy(), z0=sim.z0[0].numpy().copy(), zhat0=sim.bank.zhat[0].numpy().copy(),
        W0=approx.W[0].detach().numpy().copy(), anchored=bank.reference != "origin",
    )


def run_reference(sim, steps: int, *, rebuild: bool = True, solver: str | None = None) -> dict:
    """Run ``steps`` control steps of ``sim``'s scenario (B = 1); returns timings and the trajectory.

    Returns:
        ``{"step_s": mean seconds per step, "x": (steps + 1, n) local states, "solver": name}``.
    """
    P = _params(sim)
    solver = solver or ("PIQP" if "PIQP" in cp.installed_solvers() else "CLARABEL")
    A, C, H, V, b = P["A"], P["C"], P["H"], P["V"], P["b"]
    M = C @ P["Ac"] @ P["Cp"]
    N = P["z0"].shape[0]
    dt = P["dt"]
    x, z, zhat, W = P["x0"], P["z0"], P["zhat0"], P["W0"]

    def phi(zh):
        return np.tanh(V @ ((zh - P["off"]) / P["scale"]) + b)

    zref = P["zhat0"] if P["anchored"] else np.zeros_like(P["zhat0"])

    def observer_rate(zh, Wi, y, i):
        return A @ (zh - zref[i]) + Wi.T @ phi(zh) + H @ (y - C @ zh)

    def observer_jacobian(zh, Wi):  # d(zhat')/d(zhat) = A_c + W^T diag(1 - phi^2) V diag(1 / scale)
        ph = phi(zh)
        return P["Ac"] + Wi.T @ ((1 - ph**2)[:, None] * V / P["scale"][None, :])

    def external_rate(zi, i):
        p, v = zi[:2], zi[2:]
        d = p - P["goals"][i]
        rot = np.array([-d[1], d[0]])
        acc = -P["kp"][i] * d - P["kv"][i] * v - P["drag"][i] * v * np.linalg.norm(v) + P["swirl"][i] * rot
        return np.concatenate([v, acc])

    def local_rate(xx, u):
        v = xx[2:]
        return np.concatenate([v, -P["local_drag"] * v + u])

    def field(xx, zz, zh, u):
        xd = local_rate(xx, u)
        zd = np.array([external_rate(zz[i], i) for i in range(N)])
        zhd = np.array([observer_rate(zh[i], W[i], C @ zz[i], i) for i in range(N)])
        return xd, zd, zhd

    if not rebuild:
        u_var, d_var = cp.Variable(2), cp.Variable()
        a_par, b_par = cp.Parameter((N, 2)), cp.Parameter(N)
        lgv_par, clf_par, un_par = cp.Parameter(2), cp.Parameter(), cp.Parameter(2)
        problem = cp.Problem(
            cp.Minimize(0.5 * cp.sum_squares(u_var - un_par) + P["p"] * cp.square(d_var)),
            [a_par @ u_var + b_par >= 0, lgv_par @ u_var + clf_par <= d_var],
        )

    xs = [x.copy()]
    y_prev = None
    margin_prev, margin_rate_prev = None, None
    started = time.perf_counter()
    for _ in range(steps):
        ys = np.array([C @ z[i] for i in range(N)])
        W_rate = np.zeros_like(W)
        if y_prev is not None:  # the paper's law (19), one update per sample
            y_dot = (ys - y_prev) / dt
            for i in range(N):
                e = (y_dot[i] - C @ observer_rate(zhat[i], W[i], ys[i], i)) - M @ (ys[i] - C @ zhat[i])
                W_rate[i] = P["alpha"] * np.outer(phi(zhat[i]), e @ C)
                W[i] = W[i] + dt * W_rate[i]
        else:
            y_dot = None
        y_prev = ys
        zhat_dot = np.array([observer_rate(zhat[i], W[i], ys[i], i) for i in range(N)])
        y_dot_used = y_dot if y_dot is not None else zhat_dot @ C.T
        margins = np.array([np.linalg.norm(ys[i] - C @ zhat[i]) / np.sqrt(P["gamma"]) for i in range(N)])
        margin_dots = np.zeros(N) if margin_prev is None else (margins - margin_prev) / dt
        margin_ddots = np.zeros(N) if margin_rate_prev is None else (margin_dots - margin_rate_prev) / dt
        if margin_prev is not None:
            margin_rate_prev = margin_dots
        margin_prev = margins
        # nominal input and the Lyapunov CLF V = e^T P e
        e_x = x - P["x_goal"]
        u_nom = -P["nkp"] * e_x[:2] - P["nkv"] * e_x[2:]
        f = np.concatenate([x[2:], -P["local_drag"] * x[2:]])
        g = np.vstack([np.zeros((2, 2)), np.eye(2)])
        Pe = P["P_clf"] @ e_x
        V_clf, dV = e_x @ Pe, 2 * Pe
        clf_drift = dV @ f + P["clf_rate"] * V_clf
        Lg_V = dV @ g
        # position HOCBF rows, one per agent, derived by hand
        Jf = np.zeros((4, 4))
        Jf[0, 2] = Jf[1, 3] = 1.0
        Jf[2, 2] = Jf[3, 3] = -P["local_drag"]
        rows_a, rows_b = np.zeros((N, 2)), np.zeros(N)
        for i in range(N):
            margin, margin_dot, margin_ddot = margins[i], margin_dots[i], margin_ddots[i]
            d = x[:2] - zhat[i, :2]
            rho = np.linalg.norm(d)
            nu = d / rho
            r = f[:2] - zhat_dot[i, :2]
            h = rho - margin - P["r_min"]
            psi = nu @ r - margin_dot + P["k1"] * h
            curv = (r - nu * (nu @ r)) / rho
            px = np.zeros(4)
            px[:2] = curv + P["k1"] * nu
            px = px + Jf.T @ np.r_[nu, 0.0, 0.0]
            pz = np.zeros(4)
            pz[:2] = -curv - P["k1"] * nu
            pzd = np.zeros(4)
            pzd[:2] = -nu
            # zhat'' along the observer's field, the output rate and the law's weight rate
            zdd = observer_jacobian(zhat[i], W[i]) @ zhat_dot[i] + H @ y_dot_used[i] + W_rate[i].T @ phi(zhat[i])
            rows_a[i] = px @ g
            rows_b[i] = (px @ f + pz @ zhat_dot[i] + pzd @ zdd - P["k1"] * margin_dot - margin_ddot
                         + P["k"] * psi)
        if rebuild:
            u_var, d_var = cp.Variable(2), cp.Variable()
            constraints = [rows_a[i] @ u_var + rows_b[i] >= 0 for i in range(N)]
            constraints.append(Lg_V @ u_var + clf_drift <= d_var)
            problem = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(u_var - u_nom) + P["p"] * cp.square(d_var)),
                                 constraints)
        else:
            a_par.value, b_par.value, lgv_par.value, clf_par.value, un_par.value = (
                rows_a, rows_b, Lg_V, clf_drift, u_nom)
        problem.solve(solver=solver)
        u = u_var.value if u_var.value is not None else u_nom
        # RK4 of (x, z, zhat), u and W held
        k1 = field(x, z, zhat, u)
        k2 = field(x + dt / 2 * k1[0], z + dt / 2 * k1[1], zhat + dt / 2 * k1[2], u)
        k3 = field(x + dt / 2 * k2[0], z + dt / 2 * k2[1], zhat + dt / 2 * k2[2], u)
        k4 = field(x + dt * k3[0], z + dt * k3[1], zhat + dt * k3[2], u)
        x, z, zhat = (s + dt / 6 * (a + 2 * b_ + 2 * c + d_)
                      for s, a, b_, c, d_ in zip((x, z, zhat), k1, k2, k3, k4, strict=True))
        xs.append(x.copy())
    elapsed = time.perf_counter() - started
    return {"step_s": elapsed / steps, "x": np.array(xs), "solver": solver}
