"""The safety controller: barrier rows + CLF row + input box -> one QP per scenario per step.

:class:`SafetyController` ties a local model, a nominal controller, a barrier (by name or a user
function), a class-K function, a CLF and :class:`~aicbf_torch.control.qp.CbfClfQP` together.
The infeasibility policy is the QP's (see :mod:`aicbf_torch.control.qp`): hard rows ->
slack on the barrier rows (``cbf_relaxed``) -> ``fallback`` input (``failed_fallback``). The
controller counts every such scenario-step (:class:`ControllerCounters`, for the run summary) and
warns once per kind and controller.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import torch

from ..barriers.base import Barrier, as_barrier
from ..barriers.class_k import LinearClassK, make_class_k
from ..barriers.library import make_barrier
from ..barriers.lie import BarrierRows
from ..barriers.margin import estimation_margin, estimation_margin_rate
from ..barriers.robust import robust_position_rows
from ..barriers.validation import check_all_finite, check_finite, check_shape, check_tensor
from ..dynamics.base import ControlAffine
from ..exceptions import ConfigError, MeasurementError, ShapeError
from .clf import CLF, CLFS, CLFTerms
from .config import ControllerConfig
from .fallback import FallbackPolicy
from .nominal import NominalController
from .qp import CbfClfQP, QPResult, QPStatus
from .rows import RowsAndCLF

if TYPE_CHECKING:
    from ..sim.robust import RobustSignals
    from ..sim.signals import BarrierSignals


@dataclass
class ControllerCounters:
    """Running counts over all steps (a scenario-step is one scenario in one step).

    Attributes:
        steps: calls of :meth:`SafetyController.step`.
        scenario_steps: scenario-steps solved.
        cbf_relaxed_steps: scenario-steps where the hard QP failed and the slack QP was used.
        qp_failures: scenario-steps where the slack QP failed too and the fallback was applied
            (including the ``nonfinite_rows_steps``).
        nonfinite_rows_steps: scenario-steps whose barrier rows held NaN or Inf, where the fallback was
            applied (``on_nonfinite = "fallback"``).
        implausible_fallback_steps: scenario-steps held by the fallback since their QP's input first exceeded
            ``u_plausible`` (``on_implausible = "fallback"``).
    """

    steps: int = 0
    scenario_steps: int = 0
    cbf_relaxed_steps: int = 0
    qp_failures: int = 0
    nonfinite_rows_steps: int = 0
    implausible_fallback_steps: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class SafetyController:
    """CLF-CBF QP controller (eq. 38) for B scenarios with N external agents each.

    Args:
        dynamics: the local model (``f``, ``g``).
        nominal: the nominal controller, holding the destination.
        config: settings (default :class:`ControllerConfig`).
        barrier: overrides ``config.barrier``: a :class:`Barrier` or a one-pair function
            ``h(x: (n,), zhat: (n,), margin: ()) -> ()`` (wrapped with relative degree 1). A user
            :class:`FunctionBarrier` of relative degree 2 keeps its own ``alpha1`` (default linear,
            gain 1); ``config.hocbf_class_k`` and ``hocbf_gain`` apply to the shipped barriers.
        clf: overrides ``config.clf``.

    Attributes:
        reciprocal: ``(B, N)`` bool or ``None`` (default): the pairs whose robust rows
            (:meth:`step_robust`) are split with another controlled agent running the same rows
            (:func:`~aicbf_torch.barriers.robust.robust_position_rows`).
    """

    reciprocal: torch.Tensor | None = None

    def __init__(
        self,
        dynamics: ControlAffine,
        nominal: NominalController,
        config: ControllerConfig | None = None,
        *,
        barrier: Barrier | Callable[..., torch.Tensor] | None = None,
        clf: CLF | None = None,
    ) -> None:
        self.config = cfg = config or ControllerConfig()
        self.dynamics = dynamics
        self.nominal = nominal
        m = dynamics.input_dim
        if getattr(nominal, "input_dim", m) != m:
            raise ConfigError(f"nominal controller has {nominal.input_dim} inputs, the dynamics {m}")
        alpha1 = make_class_k(cfg.hocbf_class_k, cfg.hocbf_gain)
        self.alpha1 = alpha1
        if barrier is None:
            self.barrier = make_barrier(
                cfg.barrier,
                r_min=cfg.r_min,
                alpha1=alpha1,
                position_indices=cfg.position_indices,
                velocity_indices=cfg.velocity_indices,
                options=cfg.barrier_options,
            )
        else:
            self.barrier = as_barrier(barrier)
        self.class_k = make_class_k(cfg.class_k, cfg.class_k_gain)
        self.clf = clf if clf is not None else CLFS.get(cfg.clf)(dynamics, nominal)
        bound = getattr(self.clf, "rate_bound", None)
        if bound is not None and cfg.clf_rate > bound * (1 + 1e-9):
            warnings.warn(
                f"ControllerConfig.clf_rate = {cfg.clf_rate} exceeds the rate {bound:.4g} that the nominal "
                f"closed loop meets for this CLF, so delta > 0 even without a safety conflict; "
                f"use clf_rate <= {bound:.4g}",
                RuntimeWarning,
                stacklevel=2,
            )
        self.qp = CbfClfQP(
            m,
            p=cfg.p,
            solver=cfg.solver,
            slack_weight=cfg.slack_weight,
            u_min=cfg.u_min,
            u_max=cfg.u_max,
            solver_options=cfg.solver_options,
            active_tol=cfg.active_tol,
        )
        self.fallback = FallbackPolicy(
            cfg.fallback,
            m,
            brake_gain=cfg.brake_gain,
            velocity_indices=cfg.velocity_indices,
            u_min=self.qp.u_min,
            u_max=self.qp.u_max,
        )
        self.counters = ControllerCounters()
        self._warned: set[QPStatus] = set()
        self.diverged: torch.Tensor | None = None
        self._held_rows: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self.last_rows: BarrierRows | None = None
        self._rows_fn = self.rows_module()
        self._check_input_acts_on_barrier()

    def _check_input_acts_on_barrier(self, probes: int = 16) -> None:
        """Refuse a barrier whose declared relative degree contradicts ``L_g h`` at random states.

        Relative degree 1 with ``L_g h = 0`` everywhere (e.g. a position barrier on a model whose
        inputs are accelerations) gives rows the input cannot meet; relative degree 2 with
        ``L_g h != 0`` would drop the input's first-order effect from the high-order row.
        """
        barrier = self.barrier
        if not barrier.produces_rows:
            return
        n = self.dynamics.state_dim
        like = next(iter(self.nominal.buffers()), torch.zeros((), dtype=torch.float64))
        opts = dict(dtype=like.dtype, device=like.device)
        gen = torch.Generator().manual_seed(0)
        x = (torch.randn(probes, n, generator=gen, dtype=torch.float64) * 3.0).to(**opts)
        zhat = (torch.randn(probes, 1, n, generator=gen, dtype=torch.float64) * 3.0).to(**opts)
        margin = torch.zeros(probes, 1, **opts)
        if not self._check_barrier_values(barrier, x, zhat, margin, self.config.on_nonfinite):
            return
        try:
            g = self.dynamics.g(x)  # (B, n, m)
            with torch.enable_grad():
                grad_x = torch.func.vmap(torch.func.vmap(torch.func.grad(barrier.h), in_dims=(None, 0, 0)))(
                    x, zhat, margin
                )  # (B, 1, n)
        except (RuntimeError, TypeError, ValueError) as exc:
            warnings.warn(
                f"could not check the relative degree of barrier {barrier!r} at random states ({exc}); "
                "make sure L_g h is nonzero for relative degree 1 and zero for relative degree 2",
                stacklevel=3,
            )
            return
        lg = torch.einsum("bkn,bnm->bkm", grad_x, g)  # (B, 1, m)
        scale = grad_x.abs().amax().clamp_min(1.0)
        acts = bool((lg.abs() > 1e-9 * scale).any())
        if barrier.relative_degree == 2 and not acts:
            self._check_second_order(barrier, x, zhat, margin, g, probes)
        if barrier.relative_degree == 1 and not acts:
            raise ConfigError(
                f"the input does not act on barrier {barrier!r}: L_g h = 0 at {probes} random states, so its "
                "rows can never be met. The barrier has relative degree 2 or more for this model (e.g. a "
                "position barrier when the inputs are accelerations): use FunctionBarrier(fn, relative_degree=2)"
            )
        if barrier.relative_degree == 2 and acts:
            raise ConfigError(
                f"barrier {barrier!r} is declared of relative degree 2, but the input acts on it directly "
                "(L_g h != 0 at random states, e.g. a norm over positions and velocities when the inputs are "
                "accelerations): use relative_degree=1"
            )

    @staticmethod
    def _check_barrier_values(barrier: Barrier, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor,
                              on_nonfinite: str = "raise") -> bool:
        """Refuse a barrier whose ``h(x: (n,), zhat: (n,), margin: ())`` is no 0-d tensor, or is NaN or infinite
        at every probe ``x (P, n)``, ``zhat (P, 1, n)``, ``margin (P, 1)`` (with ``on_nonfinite = "fallback"``
        the latter is warned, and the run counts its steps). Returns whether its derivatives can be probed."""
        try:
            with torch.no_grad():
                values = [barrier.h(x[i], zhat[i, 0], margin[i, 0]) for i in range(x.shape[0])]
        except (RuntimeError, TypeError, ValueError, IndexError):
            return True  # the derivative probe reports a barrier that cannot be evaluated
        first = values[0]
        contract = "h(x: (n,), zhat: (n,), margin: ()) must return a 0-d torch.Tensor computed from its arguments"
        if not isinstance(first, torch.Tensor):
            raise ShapeError(f"barrier {barrier!r} returned a {type(first).__name__}, not a tensor: {contract} "
                             "(a Python number has no gradient for the rows)")
        if first.ndim != 0:
            fix = "index it, e.g. h[0]" if first.numel() == 1 else "reduce it to one value, e.g. .sum() or .amin()"
            raise ShapeError(f"barrier {barrier!r} returned shape {tuple(first.shape)}: {contract} (one value per "
                             f"pair of states); {fix}")
        if not any(bool(torch.isfinite(v)) for v in values if isinstance(v, torch.Tensor) and v.ndim == 0):
            problem = (f"barrier {barrier!r} is NaN or infinite at every one of {len(values)} random states (x and "
                       "zhat of scale 3): h must be finite where the agents can be; check for a division by zero, "
                       "a log or sqrt of a negative number, or a NaN constant")
            if on_nonfinite == "raise":
                raise MeasurementError(f"{problem} (or set controller.on_nonfinite='fallback' to run it, counted)")
            warnings.warn(f"{problem}; with controller.on_nonfinite='fallback' every step takes the fallback "
                          "input (counted in nonfinite_rows_steps)", RuntimeWarning, stacklevel=4)
            return False
        return True

    def _check_second_order(self, barrier: Barrier, x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor,
                            g: torch.Tensor, probes: int) -> None:
        """Refuse a relative-degree-2 barrier whose second derivative the input does not reach either:
        ``L_g L_f h = d(dh/dx . f)/dx g = 0`` at every probe (e.g. a constant barrier)."""
        f_single = lambda xi: self.dynamics.f(xi.unsqueeze(0)).squeeze(0)  # noqa: E731

        def lf_h(xi: torch.Tensor, zi: torch.Tensor, mi: torch.Tensor) -> torch.Tensor:
            return torch.func.grad(barrier.h)(xi, zi, mi) @ f_single(xi)

        try:
            with torch.enable_grad():
                second = torch.func.vmap(torch.func.vmap(torch.func.grad(lf_h), in_dims=(None, 0, 0)))(x, zhat, margin)
        except (RuntimeError, TypeError, ValueError):
            return  # the first-order probe has warned or passed; this one is an extra check
        lg2 = torch.einsum("bkn,bnm->bkm", second, g)  # (B, 1, m)
        if not bool((lg2.abs() > 1e-9 * second.abs().amax().clamp_min(1.0)).any()):
            raise ConfigError(
                f"the input does not act on barrier {barrier!r}: L_g h = 0 and L_g L_f h = 0 at {probes} random "
                "states, so its relative-degree-2 rows can never be met (a constant barrier, or one of the "
                "external agent only); give h a dependence on the local agent's position"
            )

    def reset(self) -> None:
        """Zero the counters and forget the last safe inputs (start of a new run)."""
        self.counters = ControllerCounters()
        self.fallback.reset()
        self._warned.clear()
        self.diverged: torch.Tensor | None = None  # (B,) bool: scenarios held by the fallback (on_implausible)
        self._held_rows = None  # the last step's rows (drift, Lg_h) and input, for the hold margin

    def summary(self) -> dict[str, int]:
        """The counters as a dict, for the run summary."""
        return self.counters.as_dict()

    def _check_inputs(
        self,
        x: torch.Tensor,
        zhat: torch.Tensor,
        zhat_dot: torch.Tensor,
        ytilde: torch.Tensor,
        ytilde_dot: torch.Tensor | None,
        zhat_ddot: torch.Tensor | None,
    ) -> None:
        n = self.dynamics.state_dim
        check_tensor("x", x)
        if x.ndim != 2 or x.shape[1] != n:
            raise ShapeError(f"x has shape {tuple(x.shape)}, expected (B, {n})")
        check_tensor("zhat", zhat)
        if zhat.ndim != 3:
            raise ShapeError(f"zhat has shape {tuple(zhat.shape)}, expected (B, N, {n})")
        B, N = x.shape[0], zhat.shape[1]
        check_shape("zhat", zhat, (B, N, n), "(B, N, n)")
        check_shape("zhat_dot", check_tensor("zhat_dot", zhat_dot), (B, N, n), "(B, N, n)")
        check_tensor("ytilde", ytilde)
        if ytilde.ndim != 3 or ytilde.shape[:2] != (B, N):
            raise ShapeError(f"ytilde has shape {tuple(ytilde.shape)}, expected ({B}, {N}, p)")
        named = {"x": x, "zhat": zhat, "zhat_dot": zhat_dot, "ytilde": ytilde}
        if ytilde_dot is not None:
            check_shape("ytilde_dot", check_tensor("ytilde_dot", ytilde_dot), tuple(ytilde.shape), "(B, N, p)")
            named["ytilde_dot"] = ytilde_dot
        if zhat_ddot is not None:
            check_shape("zhat_ddot", check_tensor("zhat_ddot", zhat_ddot), (B, N, n), "(B, N, n)")
            named["zhat_ddot"] = zhat_ddot
        for name, t in named.items():
            if t.dtype != x.dtype or t.device != x.device:
                raise ShapeError(f"{name} is {t.dtype} on {t.device} but x is {x.dtype} on {x.device}")
        check_all_finite(list(named.items()))

    def rows(
        self,
        x: torch.Tensor,
        zhat: torch.Tensor,
        zhat_dot: torch.Tensor,
        ytilde: torch.Tensor,
        ytilde_dot: torch.Tensor | None = None,
        *,
        zhat_ddot: torch.Tensor | None = None,
    ) -> tuple[BarrierRows, CLFTerms, torch.Tensor, torch.Tensor]:
        """Barrier rows, CLF terms, ``f(x)`` ``(B, n)`` and ``g(x)`` ``(B, n, m)`` (inputs as in :meth:`step`)."""
        cfg = self.config
        self._check_inputs(x, zhat, zhat_dot, ytilde, ytilde_dot, zhat_ddot)
        if cfg.margin_rate and ytilde_dot is None and self.barrier.produces_rows and self.barrier.uses_margin:
            raise ConfigError(
                "ControllerConfig.margin_rate is on but no ytilde_dot was given; pass the observer's "
                "ytilde' estimate or set margin_rate=False"
            )
        ytilde = ytilde.detach()
        margin = estimation_margin(ytilde, cfg.gamma)  # (B, N)
        margin_dot = None
        if cfg.margin_rate and ytilde_dot is not None:
            margin_dot = estimation_margin_rate(ytilde, ytilde_dot.detach(), cfg.gamma)  # (B, N)
        if zhat_ddot is None and cfg.zhat_ddot == "zero":
            zhat_ddot = torch.zeros_like(zhat_dot)
        return self._rows(x.detach(), zhat.detach(), zhat_dot.detach(),
                          None if zhat_ddot is None else zhat_ddot.detach(), margin, margin_dot, None)

    def _rows(
        self,
        x: torch.Tensor,
        zhat: torch.Tensor,
        zhat_dot: torch.Tensor,
        zhat_ddot: torch.Tensor | None,
        margin: torch.Tensor,
        margin_dot: torch.Tensor | None,
        margin_ddot: torch.Tensor | None,
    ) -> tuple[BarrierRows, CLFTerms, torch.Tensor, torch.Tensor]:
        rows, clf_terms, f, g = RowsAndCLF.unpack(self._rows_fn(x, zhat, zhat_dot, zhat_ddot, margin, margin_dot,
                                                                 margin_ddot))
        check_all_finite([("f(x)", f), ("g(x)", g)])
        return rows, clf_terms, f, g

    def rows_module(self) -> RowsAndCLF:
        """The controller's rows and CLF terms as a module (:class:`RowsAndCLF`), for a step that runs them
        itself (the simulator's control half) and then calls :meth:`solve`."""
        return RowsAndCLF(self.dynamics, self.barrier, self.class_k, self.clf)

    def solve(self, x: torch.Tensor, rows: BarrierRows, clf_terms: CLFTerms, u_nom: torch.Tensor) -> QPResult:
        """The QP of prepared rows, CLF terms and nominal inputs ``u_nom (B, m)`` (the simulator's call after
        its control half): the policy of :meth:`step` (non-finite rows, relaxation, fallback, counters)."""
        return self._solve(x.detach(), rows, clf_terms, u_nom, checked=True)

    def step(
        self,
        x: torch.Tensor,
        zhat: torch.Tensor,
        zhat_dot: torch.Tensor,
        ytilde: torch.Tensor,
        ytilde_dot: torch.Tensor | None = None,
        *,
        zhat_ddot: torch.Tensor | None = None,
        u_nom: torch.Tensor | None = None,
    ) -> QPResult:
        """Safe inputs for one control step, from the estimates and output errors.

        The margin ``|ytilde| / sqrt(gamma)`` and its rate ``ytilde . ytilde' / |ytilde|`` come from
        ``ytilde`` and ``ytilde_dot``; :meth:`step_signals` takes every signal with its sampled or exact
        derivatives instead, and the simulator builds the rows itself and calls :meth:`solve`.

        Args:
            x: local states ``(B, n)``.
            zhat: the observers' estimates ``(B, N, n)``.
            zhat_dot: the observers' ``zhat'`` ``(B, N, n)`` (innovation term included).
            ytilde: output errors ``(B, N, p)`` (margin ``|ytilde| / sqrt(gamma)``).
            ytilde_dot: their rate estimates ``(B, N, p)``; needed when ``config.margin_rate``.
            zhat_ddot: ``zhat''`` ``(B, N, n)`` for relative-degree-2 barriers (default per
                ``config.zhat_ddot``).
            u_nom: nominal inputs ``(B, m)``; default ``nominal(x)``.

        Returns:
            the :class:`QPResult` (``u`` ``(B, m)`` on ``x``'s dtype and device), with ``V`` set.

        Raises:
            MeasurementError: an input holds NaN or Inf, or the barrier's rows do (``on_nonfinite = "raise"``).
            ShapeError: an input has the wrong shape or dtype.
        """
        rows, clf_terms, _, _ = self.rows(x, zhat, zhat_dot, ytilde, ytilde_dot, zhat_ddot=zhat_ddot)
        return self._solve(x.detach(), rows, clf_terms, u_nom)

    def step_signals(self, x: torch.Tensor, signals: BarrierSignals, *, u_nom: torch.Tensor | None = None) -> QPResult:
        """Safe inputs for one control step from prepared :class:`~aicbf_torch.sim.signals.BarrierSignals`
        (states, margins and their derivatives). Shapes as in :meth:`step`."""
        s = signals
        x = x.detach()
        rows, clf_terms, _, _ = self._rows(x, s.zhat, s.zhat_dot, s.zhat_ddot, s.margin, s.margin_dot, s.margin_ddot)
        return self._solve(x, rows, clf_terms, u_nom)

    def step_robust(self, x: torch.Tensor, signals: RobustSignals, *, u_nom: torch.Tensor | None = None) -> QPResult:
        """Safe inputs from the robust rows (:func:`~aicbf_torch.barriers.robust.robust_position_rows`) on
        measured positions and bounded velocity / acceleration estimates (modes ``raicbf``, ``rcbf``).

        The position barrier's radius, inner gain and the outer class-K come from the config.
        """
        cfg = self.config
        if type(self.alpha1) is not LinearClassK:
            raise ConfigError("the robust rows need a linear hocbf_class_k; set controller.hocbf_class_k='linear'")
        x = x.detach()
        f, g = self.dynamics.f(x), self.dynamics.g(x)
        jac_fn = getattr(self.dynamics, "f_jacobian", None)
        jac = jac_fn(x) if jac_fn is not None else None
        if jac is None:
            with torch.enable_grad():
                jac = torch.func.vmap(torch.func.jacrev(lambda xi: self.dynamics.f(xi.unsqueeze(0)).squeeze(0)))(x)
        s = signals
        rows = robust_position_rows(
            x, f, g, jac, s.p, s.v_hat, s.a_hat, s.eps_v, s.eps_a,
            position_indices=cfg.position_indices, r_min=cfg.r_min, alpha1=self.alpha1, class_k=self.class_k,
            reciprocal=self.reciprocal, eps_p=s.eps_p,
        )
        return self._solve(x, rows, self.clf(x, f, g), u_nom)

    def _solve(self, x: torch.Tensor, rows: BarrierRows, clf_terms: CLFTerms, u_nom: torch.Tensor | None,
               checked: bool = False) -> QPResult:
        if u_nom is None:
            u_nom = self.nominal(x)
        elif not checked:
            check_shape("u_nom", check_tensor("u_nom", u_nom), (x.shape[0], self.dynamics.input_dim), "(B, m)")
            check_finite("u_nom", u_nom)
        u_nom = u_nom.detach().to(x.dtype)
        exact = rows
        if self.config.hold_margin == "on":
            rows = self._with_hold_margin(rows)
        bad = self._nonfinite_rows(rows)  # (B,) bool or None
        if bad is not None:
            rows = _zero_rows(rows, bad)
        result = self.qp.solve(
            rows.Lg_h,
            rows.drift,
            clf_terms.Lg_V,
            clf_terms.Lf_V + self.config.clf_rate * clf_terms.V,
            u_nom,
            fallback_u=lambda: self.fallback(x, u_nom),
            h=rows.per_agent(rows.h),
            skip=bad,
        )
        if bad is not None:
            self.counters.nonfinite_rows_steps += int(bad.sum())
            result.nonfinite = bad.cpu()
        wild = result.u.abs().amax(-1) > self.config.u_plausible  # (B,)
        result.implausible = wild
        if self.config.on_implausible == "fallback":
            # a scenario whose rows asked for an input no vehicle has is held by the brake from then on (whatever
            # controller.fallback is): the vehicle stops
            held = wild if self.diverged is None or self.diverged.shape != wild.shape else self.diverged | wild
            self.diverged = held
            result.held = held
            if bool(held.any()):
                result.u = torch.where(held.unsqueeze(-1), self.fallback.brake(x).to(result.u), result.u)
                self.counters.implausible_fallback_steps += int(held.sum())
        if self.config.hold_margin == "on":
            self._held_rows = (exact.drift.detach(), exact.Lg_h.detach(), result.u.detach())
        result.V = clf_terms.V.detach()
        self._record(result)
        self.last_rows = rows
        return result

    def _with_hold_margin(self, rows: BarrierRows) -> BarrierRows:
        """``rows`` asking for the sampled-data margin: ``max(0, R_{k-1}(u_{k-1}) - R_k(u_{k-1}))``, how much each
        row's value at the held input fell over the last step (``R = drift + Lg_h u``), so that the row, met at
        the sample, stays non-negative over the coming step while its rate changes slowly."""
        held = self._held_rows
        if held is None or held[0].shape != rows.drift.shape or held[1].shape != rows.Lg_h.shape:
            return rows
        drift, Lg, u = held
        before = drift + torch.einsum("bkm,bm->bk", Lg, u)
        now = rows.drift + torch.einsum("bkm,bm->bk", rows.Lg_h, u)
        fall = torch.nan_to_num((before - now).clamp_min(0.0), nan=0.0, posinf=0.0)
        return BarrierRows(rows.h, rows.Lf_h, rows.Lg_h, rows.LF_h, rows.margin_term - fall, rows.class_k_term,
                           rows.psi, rows.vertices)

    def _nonfinite_rows(self, rows: BarrierRows) -> torch.Tensor | None:
        """``None`` when every row term is finite; else raise, or (``on_nonfinite = "fallback"``) the
        ``(B,)`` mask of the scenarios whose rows hold NaN or Inf."""
        if rows.num_rows == 0:
            return None
        B = rows.h.shape[0]
        packed = torch.cat([rows.h, rows.drift, rows.Lg_h.reshape(B, -1)], dim=1)  # (B, .)
        finite = torch.isfinite(packed).all(-1)  # (B,)
        if bool(finite.all()):
            return None
        bad = ~finite
        if self.config.on_nonfinite == "raise":
            raise MeasurementError(
                f"barrier {self.barrier!r} produced NaN or Inf in its value or rows in scenario(s) "
                f"{bad.nonzero().flatten().tolist()} at controller step {self.counters.steps}; a row holding "
                "NaN would be dropped by the solver. Fix the barrier (e.g. a norm at zero, a division), or set "
                "controller.on_nonfinite='fallback' to apply the fallback input there (counted)"
            )
        return bad

    def _record(self, result: QPResult) -> None:
        c = self.counters
        c.steps += 1
        c.scenario_steps += result.status_code.shape[0]
        n_relaxed, n_failed = result.n_relaxed, result.n_fallback
        c.cbf_relaxed_steps += n_relaxed
        c.qp_failures += n_failed
        self.fallback.remember(result.u, result.found)
        if n_relaxed and QPStatus.CBF_RELAXED not in self._warned:
            self._warned.add(QPStatus.CBF_RELAXED)
            warnings.warn(
                f"hard CBF rows infeasible in {n_relaxed} scenario(s) at step {c.steps}: solved with slack "
                f"on the barrier rows (status 'cbf_relaxed'); counted in cbf_relaxed_steps, warned once",
                RuntimeWarning,
                stacklevel=3,
            )
        if n_failed and QPStatus.FAILED_FALLBACK not in self._warned:
            self._warned.add(QPStatus.FAILED_FALLBACK)
            warnings.warn(
                f"QP solver {self.qp.solver!r} failed in {n_failed} scenario(s) at step {c.steps}: applied "
                f"the {self.fallback.kind!r} fallback (status 'failed_fallback'); counted in qp_failures, "
                f"warned once" + (f"; the backend said: {self.qp.last_error}" if self.qp.last_error else ""),
                RuntimeWarning,
                stacklevel=3,
            )


def _zero_rows(rows: BarrierRows, bad: torch.Tensor) -> BarrierRows:
    """``rows`` with every term of the ``bad`` ``(B,)`` scenarios set to zero (their input is replaced)."""
    keep = ~bad

    def clean(t: torch.Tensor) -> torch.Tensor:
        mask = keep.reshape(-1, *([1] * (t.ndim - 1)))
        return torch.where(mask, t, torch.zeros((), dtype=t.dtype, device=t.device))

    return BarrierRows(clean(rows.h), clean(rows.Lf_h), clean(rows.Lg_h), clean(rows.LF_h), clean(rows.margin_term),
                       clean(rows.class_k_term), None if rows.psi is None else clean(rows.psi), rows.vertices)
