"""The ``paper/full-output`` closed loop (mode ``aicbf``) written as a JAX user would: a peer of the toolkit.

Everything runs in float64 on the CPU. One control step of length ``dt`` does what
:func:`aicbf_torch.sim.closed_loop.run_simulation` does:

1. ``y = C z``; the output derivative ``y'`` is the backward difference of ``y`` (none at the first sample);
2. the paper's law (eqs. 18-19, Algorithm 1's inner loop with its ``delta_th`` mask and ``max_iters``):
   ``e = (y' - C zhat') - C A_c C^+ (y - C zhat)``, ``J = 1/2 |e|^2``, ``W <- W + alpha dt phi(zhat) e^T C``;
3. the observers' ``zhat'`` at the updated weights, ``theta' = (W_after - W_before) / dt`` and
   ``zhat'' = (A_c + dN/dzhat) zhat' + H y' + dN/dW theta'`` by one ``jax.jvp`` through the observer field
   (``y' := C zhat'`` at the first sample); the margin ``|ytilde| / sqrt(gamma)`` with its backward first
   and second differences as its rates (zero until two, resp. three, samples exist);
4. the HOCBF rows of the position barrier ``h = |p - phat| - margin - r_min`` and the CLF row, and the QP
   ``min 1/2 |u - u_nom|^2 + p delta^2`` (barrier rows hard, CLF row relaxed by ``delta``) solved by ``qpax``;
5. RK4 over ``(x, z, zhat)`` with ``u`` and the weights held (the observers see ``C z(t)`` inside the step).

Rows: cbfpy's :class:`cbfpy.CLFCBF` builds the QP data (``qp_data``) from a :class:`cbfpy.CLFCBFConfig`. Its
Lie derivatives are taken along the state's own drift, so the barrier's time-varying inputs are made part
of an augmented state ``s = (x, zhat, zhat', margin, margin')`` whose drift is ``(f(x), zhat', zhat'',
margin', margin'')`` and whose input matrix is ``g(x)`` on ``x`` and zero elsewhere (``zhat''`` and
``margin''`` enter as cbfpy ``args``). cbfpy's relative-degree-2 conversion ``psi1 = dh/ds . F(s) +
alpha1(h)`` and its ``Lf psi1``, ``Lg psi1`` are then exactly the toolkit's ``psi1`` and the total time
derivative of everything ``psi1`` reads (:func:`aicbf_torch.barriers.lie.barrier_rows`); the CLF row is
cbfpy's ``LfV + LgV u <= -gamma(V) + delta`` with ``gamma(V) = clf_rate V``, the objective ``H = I``,
``F = -u_nom`` and cbfpy's CLF penalty ``2 p`` (cbfpy's objective is ``1/2 delta^2`` times it). The QP data
is passed to ``qpax.solve_qp`` here rather than through ``CLFCBF.controller`` so that the convergence flag
is kept and the solver settings are explicit.

QP solver: qpax's primal-dual interior point (``qpax.solve_qp``, explicit backend, Cholesky KKT solves) with
``solver_tol`` ``QP_TOL`` and a cap of ``QP_MAX_ITER`` iterations, against the toolkit's PIQP at 1e-10
tolerances. qpax floors its slacks and duals at ``sqrt(eps)`` (1.5e-8) at every iteration, so its KKT
residual never falls below about 1e-8 and its convergence test at ``QP_TOL`` never passes: every solve runs
exactly ``QP_MAX_ITER`` iterations and qpax's ``converged`` flag is always 0. The iterate itself is accurate
after about 10 iterations on these 3-variable QPs (measured on ``paper/full-output`` over 10 s: the local
trajectory within 1.36e-9 of the toolkit's with caps of 10, 12, 15, 20 and 40 iterations alike), whereas a
tolerance loose enough for the test to pass costs accuracy (1e-7: 3e-8 off the toolkit's trajectory; 1e-6:
8e-7). Each step therefore reports the largest row violation ``max(G (u, delta) - h)`` of the returned point
besides the flag. The toolkit's infeasibility policy (hard rows, then slack on the barrier rows, then a
fallback input) never leaves the hard QP on the scenarios benchmarked here (``cbf_relaxed_steps =
qp_failures = 0`` in their summaries), so the peer solves only the hard QP.

Scope: the settings of the paper scenarios and the ``random-N`` family (mode ``aicbf``, barrier
``position_hocbf`` with linear class-K functions, the ``paper`` law with finite-difference ``y'``,
``linear_in_w`` observers, the planar-UAV local model, ``ExternalUAVs``, RK4, no input box); other
settings are refused with ``NotImplementedError``. Every number (initial states, weights, random
features, ``A_c``, ``H``, ``C``, ``C^+``, the CLF's ``P``, gains) is read from the toolkit's own build of the
scenario (:func:`aicbf_torch.sim.closed_loop.build_simulation`).

Threads: before jax is imported, ``XLA_FLAGS`` is set to
``--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1`` when it is not set already (a
comparison on one thread); an ``XLA_FLAGS`` set by the caller is kept.

Requires ``jax``, ``jaxlib``, ``cbfpy`` and ``qpax`` (``pip install 'aicbf-torch[peers]'``); the toolkit
does not import this module. Run ``python3 benchmarks/jax_peer.py`` to print :func:`run_peer`'s dict as JSON.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import io
import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

try:
    import jax
    import jax.numpy as jnp
    import qpax

    with warnings.catch_warnings():  # cbfpy warns about CPU settings (x64 is enabled right below)
        warnings.simplefilter("ignore")
        import cbfpy
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(
        f"benchmarks/jax_peer.py needs jax, jaxlib, cbfpy and qpax ({exc}); "
        "install them with: pip install 'aicbf-torch[peers]'"
    ) from exc

jax.config.update("jax_enable_x64", True)

PAPER_SCENARIO = "paper/full-output"
N64_SCENARIO = "random-64"
QP_TOL = 1e-10
"""qpax's ``solver_tol`` (the KKT residual's infinity norm)."""
QP_MAX_ITER = 15
"""qpax's iteration cap (every solve runs to it, see the module docstring)."""


class Params(NamedTuple):
    """One scenario's numbers (a pytree; a leading batch axis on every leaf for a vmapped batch).

    Shapes: ``x0 (n,)``, ``z0 (N, 4)``, ``zhat0 (N, n)``, ``W0 (N, l, n)``, ``offset (N, n)`` (the observer
    model's ``-A zref``), ``x_goal (n,)``, ``goals (N, 2)``, ``M (N, 2, 2)`` (``d @ M = -kp d + swirl J d``),
    ``kv, drag (N, 1)``, ``amp, freq, phase (N,)``.
    """

    x0: jax.Array
    z0: jax.Array
    zhat0: jax.Array
    W0: jax.Array
    offset: jax.Array
    x_goal: jax.Array
    goals: jax.Array
    M: jax.Array
    kv: jax.Array
    drag: jax.Array
    amp: jax.Array
    freq: jax.Array
    phase: jax.Array


class Carry(NamedTuple):
    """The loop state of one scenario: ``x (n,)``, ``z (N, 4)``, ``zhat (N, n)``, ``W (N, l, n)``, the last
    output ``y_prev (N, p)``, margin ``m_prev (N,)`` and margin rate ``r_prev (N,)``, and the step index ``k``."""

    x: jax.Array
    z: jax.Array
    zhat: jax.Array
    W: jax.Array
    y_prev: jax.Array
    m_prev: jax.Array
    r_prev: jax.Array
    k: jax.Array


class StepOut(NamedTuple):
    """What one step reports: ``x (n,)`` before the step, ``u (m,)``, ``delta ()``, the largest row violation
    ``max(G (u, delta) - h) ()`` of the QP's returned point and qpax's ``converged ()`` flag."""

    x: jax.Array
    u: jax.Array
    delta: jax.Array
    violation: jax.Array
    converged: jax.Array


@dataclass(frozen=True)
class Constants:
    """The settings shared by every scenario of a run (closed over by the jitted functions)."""

    dt: float
    steps: int
    N: int
    n: int
    m: int
    alpha: float
    delta_th: float
    max_iters: int
    gamma: float
    local_drag: float
    nominal_kp: float
    nominal_kv: float
    clf_rate: float
    p: float
    r_min: float
    hocbf_gain: float
    class_k_gain: float
    norm_eps: float
    time_varying: bool
    position: tuple[int, ...]
    velocity: tuple[int, ...]
    VT: np.ndarray  # (n, l) random features with the input normalisation folded in
    bias: np.ndarray  # (l,)
    A_c: np.ndarray  # (n, n)
    H: np.ndarray  # (n, p)
    C: np.ndarray  # (p, n)
    MT: np.ndarray  # (p, p) (C A_c C^+)^T
    P_clf: np.ndarray  # (n, n)


def _safe_norm(v: jax.Array, eps: float) -> jax.Array:
    """The toolkit's :func:`~aicbf_torch.barriers.norms.safe_norm` over the last axis (quadratic cap below ``eps``)."""
    sq = jnp.sum(v * v, axis=-1)
    outside = sq > eps * eps
    root = jnp.sqrt(jnp.where(outside, sq, eps * eps))
    return jnp.where(outside, root, sq / (2.0 * eps) + 0.5 * eps)


def _to_np(t: Any) -> np.ndarray:
    return np.array(t.detach().cpu().numpy(), dtype=np.float64)


def _check_supported(cfg: Any, sim: Any) -> None:
    """Refuse the settings this peer does not implement (``NotImplementedError`` naming the setting)."""
    from aicbf_torch.barriers.class_k import LinearClassK
    from aicbf_torch.barriers.library import PositionHOCBF
    from aicbf_torch.dynamics.external import ExternalUAVs
    from aicbf_torch.dynamics.local import PlanarUAV
    from aicbf_torch.laws.derivatives import FiniteDifference
    from aicbf_torch.laws.paper import PaperLaw
    from aicbf_torch.observers.approximators import LinearInW

    ctl = sim.controller
    checks = {
        "mode 'aicbf'": cfg.mode == "aicbf",
        "integrator 'rk4'": cfg.integrator == "rk4",
        "learning on with the 'paper' law": cfg.learning and type(sim.law) is PaperLaw,
        "law.sigma == 0 and law.w_max is None": cfg.law.sigma == 0 and cfg.law.w_max is None,
        "finite-difference output derivative": type(sim.derivative) is FiniteDifference,
        "linear_in_w observers with tanh features": (type(sim.bank.approximator) is LinearInW
                                                     and sim.bank.approximator.activation_name == "tanh"),
        "planar_uav local model": type(sim.local) is PlanarUAV,
        "ExternalUAVs with shared gains": type(sim.external) is ExternalUAVs and not sim.external.per_scenario,
        "position_hocbf barrier": type(ctl.barrier) is PositionHOCBF,
        "linear class-K functions": type(ctl.barrier.alpha1) is LinearClassK and type(ctl.class_k) is LinearClassK,
        "margin with its rates": ctl.config.margin_rate and ctl.barrier.uses_margin and not sim.drop_margin,
        "no input box": not (np.isfinite(ctl.qp.u_min).any() or np.isfinite(ctl.qp.u_max).any()),
        "one destination shared by the batch": sim.controller.nominal.destination.ndim == 1,
    }
    missing = [name for name, ok in checks.items() if not ok]
    if missing:
        raise NotImplementedError(f"the JAX peer does not implement scenario {cfg.name!r}: it needs {missing}")


def _params_and_constants(cfg: Any) -> tuple[Params, Constants]:
    """Build ``cfg`` with the toolkit and read every number from the built torch objects.

    Returns the batched :class:`Params` (leading axis ``B = cfg.batch`` on every leaf) and the constants.
    """
    from aicbf_torch.sim.closed_loop import build_simulation

    sim = build_simulation(cfg)
    _check_supported(cfg, sim)
    bank, ext, ctl = sim.bank, sim.external, sim.controller
    approx = bank.approximator
    B, N = cfg.batch, cfg.n_agents
    kp, swirl = _to_np(ext.kp), _to_np(ext.swirl)  # (N,)
    M = np.stack([np.stack([-kp, swirl], -1), np.stack([-swirl, -kp], -1)], -2)  # (N, 2, 2)
    V, scale = _to_np(approx.V), _to_np(approx.input_scale)  # (l, n), (n,)
    VT = (V / scale).T  # (n, l)
    bias = _to_np(approx.b) - (_to_np(approx.input_offset) / scale) @ V.T  # (l,)
    amp = _to_np(ext.maneuver_amp)
    A_c, C, C_pinv = _to_np(bank.A_c), _to_np(bank.C), _to_np(bank.C_pinv)
    goals = _to_np(ext.goals)

    def per_scenario(a: np.ndarray) -> jax.Array:
        return jnp.asarray(np.broadcast_to(a, (B, *a.shape)).copy())

    params = Params(
        x0=jnp.asarray(_to_np(sim.x0)),
        z0=jnp.asarray(_to_np(sim.z0)),
        zhat0=jnp.asarray(_to_np(bank.zhat)),
        W0=jnp.asarray(_to_np(approx.W)),
        offset=jnp.asarray(_to_np(bank.model_offset)),
        x_goal=jnp.asarray(_to_np(sim.x_goal)),
        goals=per_scenario(goals) if goals.ndim == 2 else jnp.asarray(goals),
        M=per_scenario(M),
        kv=per_scenario(_to_np(ext.kv)[:, None]),
        drag=per_scenario(_to_np(ext.drag)[:, None]),
        amp=per_scenario(amp),
        freq=per_scenario(_to_np(ext.maneuver_freq)),
        phase=per_scenario(_to_np(ext.maneuver_phase)),
    )
    group = sim.law.param_groups[0]
    cc = ctl.config
    consts = Constants(
        dt=float(cfg.dt),
        steps=int(cfg.steps),
        N=N,
        n=bank.state_dim,
        m=sim.local.input_dim,
        alpha=float(group["alpha"]),
        delta_th=float(group["delta_th"]),
        max_iters=int(group["max_iters"]),
        gamma=float(cc.gamma),
        local_drag=float(sim.local.drag),
        nominal_kp=float(ctl.nominal.kp),
        nominal_kv=float(ctl.nominal.kv),
        clf_rate=float(cc.clf_rate),
        p=float(cc.p),
        r_min=float(ctl.barrier.r_min),
        hocbf_gain=float(ctl.barrier.alpha1.gain),
        class_k_gain=float(ctl.class_k.gain),
        norm_eps=float(ctl.barrier.norm_eps),
        time_varying=bool((amp != 0).any()),
        position=tuple(ctl.barrier.position_indices),
        velocity=tuple(ctl.barrier.velocity_indices),
        VT=VT,
        bias=bias,
        A_c=A_c,
        H=_to_np(bank.H),
        C=C,
        MT=(C @ A_c @ C_pinv).T.copy(),
        P_clf=_to_np(ctl.clf.P),
    )
    return params, consts


def _rows_config(c: Constants) -> cbfpy.CLFCBFConfig:
    """The cbfpy config of the HOCBF / CLF rows on the augmented state (see the module docstring).

    Augmented state ``s (n + N (2 n + 2),)`` = ``[x (n), zhat (N n), zhat' (N n), margin (N), margin' (N)]``;
    cbfpy ``args`` = ``(zhat'' (N, n), margin'' (N,), x_goal (n,))``.
    """
    n, N, m = c.n, c.N, c.m
    pos, vel = np.array(c.position), np.array(c.velocity)
    P_clf = jnp.asarray(c.P_clf)
    eye_m = np.eye(m)

    def unpack(s: jax.Array) -> tuple[jax.Array, ...]:
        x = s[:n]
        zh = s[n : n + N * n].reshape(N, n)
        zd = s[n + N * n : n + 2 * N * n].reshape(N, n)
        mg = s[n + 2 * N * n : n + 2 * N * n + N]
        md = s[n + 2 * N * n + N :]
        return x, zh, zd, mg, md

    class Rows(cbfpy.CLFCBFConfig):
        def f(self, s: jax.Array, zdd: jax.Array, mdd: jax.Array, x_goal: jax.Array) -> jax.Array:
            x, _, zd, _, md = unpack(s)
            v = x[vel]
            fx = jnp.zeros(n).at[pos].set(v).at[vel].set(-c.local_drag * v)
            return jnp.concatenate([fx, zd.reshape(-1), jnp.reshape(zdd, -1), md, mdd])

        def g(self, s: jax.Array, zdd: jax.Array, mdd: jax.Array, x_goal: jax.Array) -> jax.Array:
            return jnp.zeros((s.shape[0], m)).at[vel, np.arange(m)].set(1.0)

        def h_2(self, s: jax.Array, zdd: jax.Array, mdd: jax.Array, x_goal: jax.Array) -> jax.Array:
            x, zh, _, mg, _ = unpack(s)
            return _safe_norm(x[pos] - zh[:, pos], c.norm_eps) - mg - c.r_min  # (N,)

        def alpha_2(self, h2: jax.Array, *args: jax.Array) -> jax.Array:
            return c.hocbf_gain * h2

        def alpha(self, h: jax.Array, *args: jax.Array) -> jax.Array:
            return c.class_k_gain * h

        def V_1(self, s: jax.Array, z_des: jax.Array, *args: jax.Array) -> jax.Array:
            e = s[:n] - z_des[:n]
            return jnp.atleast_1d(e @ P_clf @ e)

        def gamma(self, v: jax.Array, *args: jax.Array) -> jax.Array:
            return c.clf_rate * v

        def H(self, s: jax.Array, *args: jax.Array) -> jax.Array:
            return jnp.asarray(eye_m)

        def F(self, s: jax.Array, zdd: jax.Array, mdd: jax.Array, x_goal: jax.Array) -> jax.Array:
            x = s[:n]
            u_nom = -c.nominal_kp * (x[pos] - x_goal[pos]) - c.nominal_kv * (x[vel] - x_goal[vel])
            return -u_nom

    seed = (np.zeros((N, n)), np.zeros(N), np.zeros(n))
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")  # cbfpy's checks at s = ones (a zero Lg h there) are not about this run
        return Rows(n + N * (2 * n + 2), m, relax_qp=False, clf_relaxation_penalty=2.0 * c.p,
                    solver_tol=QP_TOL, init_args=seed)


class Peer:
    """The JAX closed loop of one scenario config (any ``batch``: one vmapped lane per scenario).

    Attributes:
        params: :class:`Params` with a leading batch axis ``B``.
        consts: :class:`Constants`.
        rollout: jitted ``params (one scenario) -> (x (K, n), u (K - 1, m), delta (K - 1,), violation (K - 1,))``,
            ``K = steps + 1``.
        rollout_batch: the same vmapped over the batch axis of ``params``: ``x (B, K, n)``, ...
        step: jitted ``(params, carry) -> (carry, StepOut)`` of one scenario (one control step).
    """

    def __init__(self, cfg: Any, *, qp_tol: float = QP_TOL, qp_max_iter: int = QP_MAX_ITER) -> None:
        self.config = cfg
        self.params, self.consts = _params_and_constants(cfg)
        self.qp_tol, self.qp_max_iter = float(qp_tol), int(qp_max_iter)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # cbfpy's probe at s = ones, where this barrier's Lg h is zero
            self.clf_cbf = cbfpy.CLFCBF.from_config(_rows_config(self.consts))
        step = self._make_step()
        self._step_fn = step
        self.step = jax.jit(step)
        self.rollout = jax.jit(self._rollout)
        self.rollout_batch = jax.jit(jax.vmap(self._rollout))

    # -- pieces of one step ------------------------------------------------------------------
    def scenario(self, b: int = 0) -> Params:
        """Scenario ``b``'s :class:`Params` (no batch axis)."""
        return jax.tree_util.tree_map(lambda a: a[b], self.params)

    def init_carry(self, prm: Params) -> Carry:
        """The loop state at ``t = 0`` of one scenario."""
        c = self.consts
        p_out = c.C.shape[0]
        zeros_n = jnp.zeros(c.N)
        return Carry(prm.x0, prm.z0, prm.zhat0, prm.W0, jnp.zeros((c.N, p_out)), zeros_n, zeros_n,
                     jnp.asarray(0, dtype=jnp.int64))

    def _make_step(self) -> Callable[[Params, Carry], tuple[Carry, StepOut]]:
        c = self.consts
        n, m, dt = c.n, c.m, c.dt
        VT, bias, A_cT, HT, CT, MT = (jnp.asarray(a) for a in (c.VT, c.bias, c.A_c.T, c.H.T, c.C.T, c.MT))
        pos, vel = np.array(c.position), np.array(c.velocity)
        sqrt_gamma = math.sqrt(c.gamma)
        clf_cbf = self.clf_cbf
        qp_tol, qp_max_iter = self.qp_tol, self.qp_max_iter
        A0, b0 = jnp.zeros((0, m + 1)), jnp.zeros(0)

        def features(zh: jax.Array) -> jax.Array:  # (N, n) -> (N, l)
            return jnp.tanh(zh @ VT + bias)

        def observer_field(zh: jax.Array, y: jax.Array, W: jax.Array, offset: jax.Array) -> jax.Array:
            """``zhat' = W^T phi(zhat) - A zref + A_c zhat + H y`` ``(N, n)``."""
            net = jnp.einsum("il,iln->in", features(zh), W)
            return net + offset + zh @ A_cT + y @ HT

        def external_field(prm: Params, z: jax.Array, t: jax.Array) -> jax.Array:
            """``z' (N, 4)`` of the true external agents."""
            p, v = z[:, :2], z[:, 2:]
            d = p - prm.goals
            speed = jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))
            acc = jnp.einsum("ik,ikj->ij", d, prm.M) - (prm.kv + prm.drag * speed) * v
            if c.time_varying:
                angle = prm.freq * t + prm.phase
                acc = acc + prm.amp[:, None] * jnp.stack([jnp.sin(angle), jnp.cos(angle)], axis=-1)
            return jnp.concatenate([v, acc], axis=-1)

        def local_field(x: jax.Array, u: jax.Array) -> jax.Array:
            v = x[vel]
            return jnp.zeros(n).at[pos].set(v).at[vel].set(u - c.local_drag * v)

        def solve_qp(P: jax.Array, q: jax.Array, G: jax.Array, h: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
            """qpax's primal-dual interior point: ``(x (m + 1,), max(G x - h) (), converged ())``."""
            sol, _, _, _, converged, _ = qpax.solve_qp(P, q, A0, b0, G, h, solver_tol=qp_tol, max_iter=qp_max_iter)
            return sol, jnp.max(G @ sol - h), converged

        def step(prm: Params, carry: Carry) -> tuple[Carry, StepOut]:
            x, z, zhat, W, y_prev, m_prev, r_prev, k = carry
            t = k * dt
            y = z @ CT  # (N, p)
            z_dot = external_field(prm, z, t)
            have_yd = k >= 1
            y_dot = jnp.where(have_yd, (y - y_prev) / dt, 0.0)
            # the paper's law, Algorithm 1's inner loop
            innovation = (y - zhat @ CT) @ MT  # (N, p)
            phi = features(zhat)  # (N, l)
            W_new = W
            for _ in range(c.max_iters):
                rates = observer_field(zhat, y, W_new, prm.offset)
                e = (y_dot - rates @ CT) - innovation  # (N, p)
                J = 0.5 * jnp.sum(e * e, axis=-1)  # (N,)
                mask = ((J > c.delta_th) & have_yd).astype(W.dtype)
                dJ_dN = -(e @ c.C)  # (N, n)
                W_new = W_new - (c.alpha * dt) * mask[:, None, None] * (phi[:, :, None] * dJ_dN[:, None, :])
            zhat_dot = observer_field(zhat, y, W_new, prm.offset)
            W_rate = (W_new - W) / dt
            y_dot_sig = jnp.where(have_yd, y_dot, zhat_dot @ CT)
            _, zhat_ddot = jax.jvp(lambda zh, yy, ww: observer_field(zh, yy, ww, prm.offset),
                                   (zhat, y, W_new), (zhat_dot, y_dot_sig, W_rate))
            ytilde = y - zhat @ CT
            margin = _safe_norm(ytilde, c.norm_eps) / sqrt_gamma  # (N,)
            m_rate = jnp.where(k >= 1, (margin - m_prev) / dt, 0.0)
            m_second = jnp.where(k >= 2, (m_rate - r_prev) / dt, 0.0)
            # rows (cbfpy on the augmented state) and the QP (qpax)
            s_aug = jnp.concatenate([x, zhat.reshape(-1), zhat_dot.reshape(-1), margin, m_rate])
            P, q, _, _, G, h = clf_cbf.qp_data(s_aug, prm.x_goal, zhat_ddot, m_second, prm.x_goal)
            sol, violation, converged = solve_qp(P, q, G, h)
            u, delta = sol[:m], sol[m]
            # RK4 with u and W held; the observers see C z(t) inside the step
            def joint(state: tuple[jax.Array, ...], tt: jax.Array) -> tuple[jax.Array, ...]:
                xs, zs, zhs = state
                return local_field(xs, u), external_field(prm, zs, tt), observer_field(zhs, zs @ CT, W_new, prm.offset)

            state = (x, z, zhat)
            k1 = (local_field(x, u), z_dot, zhat_dot)
            half = 0.5 * dt
            k2 = joint(tuple(s + half * d for s, d in zip(state, k1, strict=True)), t + half)
            k3 = joint(tuple(s + half * d for s, d in zip(state, k2, strict=True)), t + half)
            k4 = joint(tuple(s + dt * d for s, d in zip(state, k3, strict=True)), t + dt)
            x1, z1, zhat1 = (s + (dt / 6.0) * (a + 2.0 * b + 2.0 * cc + d)
                             for s, a, b, cc, d in zip(state, k1, k2, k3, k4, strict=True))
            new = Carry(x1, z1, zhat1, W_new, y, margin, m_rate, k + 1)
            return new, StepOut(x, u, delta, violation, converged)

        return step

    def _rollout(self, prm: Params) -> tuple[jax.Array, ...]:
        """The whole run of one scenario by ``lax.scan``: ``x (K, n)``, ``u (K - 1, m)``, ``delta (K - 1,)`` and the
        QP's row violation ``(K - 1,)``."""
        def body(carry: Carry, _: None) -> tuple[Carry, StepOut]:
            return self._step_fn(prm, carry)

        last, out = jax.lax.scan(body, self.init_carry(prm), None, length=self.consts.steps)
        return jnp.concatenate([out.x, last.x[None]], axis=0), out.u, out.delta, out.violation

    # -- runs ----------------------------------------------------------------------------------
    def run(self, b: int = 0) -> np.ndarray:
        """Scenario ``b``'s local trajectory ``x (K, n)`` (jitted scan), as numpy."""
        x, *_ = self.rollout(self.scenario(b))
        return np.asarray(x)

    def run_loop(self, b: int = 0) -> np.ndarray:
        """Scenario ``b``'s ``x (K, n)`` by the jitted single step called from a Python loop."""
        prm = self.scenario(b)
        carry = self.init_carry(prm)
        xs = []
        for _ in range(self.consts.steps):
            carry, out = self.step(prm, carry)
            xs.append(out.x)
        xs.append(carry.x)
        return np.asarray(jnp.stack(xs))


def build_peer(cfg: Any, **options: Any) -> Peer:
    """The :class:`Peer` of toolkit config ``cfg`` (``options``: ``qp_tol``, ``qp_max_iter``)."""
    return Peer(cfg, **options)


def agreement(cfg: Any, T: float, **options: Any) -> float:
    """``max |x_jax - x_torch|`` over a run of ``cfg`` for ``T`` seconds (scenario 0, every recorded sample)."""
    from aicbf_torch.sim.closed_loop import simulate

    cfg = cfg.replace(T=float(T), record_every=1)
    x_jax = build_peer(cfg, **options).run()
    x_torch = simulate(cfg).record.x[:, 0].numpy()  # (K, n)
    return float(np.max(np.abs(x_jax - x_torch)))


def _best(fn: Callable[[], Any], repeats: int) -> float:
    """The shortest of ``repeats`` timed calls of ``fn`` (which blocks until its results are ready), seconds."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _version(package: str) -> str | None:
    """The installed version of ``package`` (``None`` when its metadata is missing)."""
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def _compiled(jitted: Any, *args: Any) -> tuple[Callable[..., Any], float]:
    """``jitted`` traced, lowered and compiled ahead of time for ``args``, and the seconds that took."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def run_peer(repeats: int = 3, *, T: float = 10.0, batch: int = 1024, batch_T: float = 10.0,
             batch_jitter: float = 0.05) -> dict[str, Any]:
    """Time the peer in this process (float64, CPU) and check its agreement with the toolkit.

    Returns a JSON-able dict. Per step at ``B = 1`` on ``paper/full-output``: ``b1_scan_us`` (the whole rollout
    jitted as one ``lax.scan``, steady: a call after the compiled one's first) and ``b1_loop_us`` (the jitted
    step called from a Python loop); ``b1024_per_scenario_us`` (``batch`` copies of the scenario with the
    external starts jittered by up to ``batch_jitter`` m, scenario 0 unjittered, the scan vmapped over them,
    per scenario-step); ``n64_b1_us`` (``random-64``, seed 0, scanned). Compile times (``*_compile_s``: trace,
    lower and compile ahead of time); ``agreement_x_max_abs`` and ``n64_agreement_x_max_abs`` (``max |x_jax -
    x_torch|`` over the run against a toolkit run in this process); the QPs' largest row violation of every
    run; ``b1024_lane0_vs_b1_max_abs`` (the batch's scenario 0 against the ``B = 1`` run). Times are the best
    of ``repeats``.
    """
    from aicbf_torch.scenarios import get_scenario
    from aicbf_torch.sim.closed_loop import simulate

    cfg = get_scenario(PAPER_SCENARIO).replace(T=float(T))
    out: dict[str, Any] = dict(
        scenario=cfg.name, mode=cfg.mode, T=float(T), dt=cfg.dt, steps=cfg.steps, repeats=int(repeats),
        jax=jax.__version__, qpax=_version("qpax"), cbfpy=_version("cbfpy"), qpax_tol=QP_TOL,
        qpax_max_iter=QP_MAX_ITER, xla_flags=os.environ.get("XLA_FLAGS", ""), device=str(jax.devices()[0]),
    )

    peer = build_peer(cfg)
    prm = peer.scenario(0)
    rollout, out["b1_scan_compile_s"] = _compiled(peer.rollout, prm)
    first = jax.block_until_ready(rollout(prm))
    out["b1_scan_us"] = _best(lambda: jax.block_until_ready(rollout(prm)), repeats) / cfg.steps * 1e6
    out["b1_qp_max_row_violation"] = float(np.max(np.asarray(first[3])))

    carry0 = peer.init_carry(prm)
    step, out["b1_step_compile_s"] = _compiled(peer.step, prm, carry0)

    def loop() -> None:
        carry = carry0
        for _ in range(cfg.steps):
            carry, _ = step(prm, carry)
        jax.block_until_ready(carry)

    loop()
    out["b1_loop_us"] = _best(loop, repeats) / cfg.steps * 1e6
    x_torch = simulate(cfg).record.x[:, 0].numpy()  # (K, n)
    out["agreement_x_max_abs"] = float(np.max(np.abs(np.asarray(first[0]) - x_torch)))

    bcfg = cfg.replace(batch=int(batch), batch_jitter=float(batch_jitter), T=float(batch_T))
    bpeer = build_peer(bcfg)
    brollout, out["b1024_compile_s"] = _compiled(bpeer.rollout_batch, bpeer.params)
    bfirst = jax.block_until_ready(brollout(bpeer.params))
    seconds = _best(lambda: jax.block_until_ready(brollout(bpeer.params)), repeats)
    out["b1024_batch"] = int(batch)
    out["b1024_T"] = float(batch_T)
    out["b1024_jitter_m"] = float(batch_jitter)
    out["b1024_per_scenario_us"] = seconds / (bcfg.steps * batch) * 1e6
    out["b1024_per_step_us"] = seconds / bcfg.steps * 1e6
    out["b1024_qp_max_row_violation"] = float(np.max(np.asarray(bfirst[3])))
    x_b1 = np.asarray(first[0])[: bcfg.steps + 1]
    out["b1024_lane0_vs_b1_max_abs"] = float(np.max(np.abs(np.asarray(bfirst[0][0]) - x_b1)))

    ncfg = get_scenario(N64_SCENARIO, seed=0).replace(T=float(T))
    npeer = build_peer(ncfg)
    nprm = npeer.scenario(0)
    nrollout, out["n64_compile_s"] = _compiled(npeer.rollout, nprm)
    nfirst = jax.block_until_ready(nrollout(nprm))
    out["n64_b1_us"] = _best(lambda: jax.block_until_ready(nrollout(nprm)), repeats) / ncfg.steps * 1e6
    out["n64_qp_max_row_violation"] = float(np.max(np.asarray(nfirst[3])))
    x64_torch = simulate(ncfg).record.x[:, 0].numpy()
    out["n64_agreement_x_max_abs"] = float(np.max(np.abs(np.asarray(nfirst[0]) - x64_torch)))
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run_peer(), indent=2))
