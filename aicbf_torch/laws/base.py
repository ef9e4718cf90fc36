"""Common machinery of the learning laws: a manual ``torch.optim.Optimizer`` step per agent."""

from __future__ import annotations

import copy
import functools
import inspect
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.optim.optimizer as _torch_optimizer

from ..exceptions import ConfigError, ShapeError
from ..observers.bank import ObserverBank


@dataclass
class LawStepResult:
    """What one law step did, per scenario and agent.

    Attributes:
        objective_before: ``J`` before the step, ``(B, N)``.
        objective_after: ``J`` after the last update, ``(B, N)``.
        iterations: updates applied to each agent, ``(B, N)`` int.
        skipped: True when no output derivative was available yet (first sample); the objectives
            are then NaN (``J`` needs ``y'``).
        rates: the observers' ``zhat'`` ``(B, N, n)`` at the bank's estimates and the step's final
            weights, when the law's objective computed it (``None`` otherwise); the simulator
            reuses it instead of evaluating the observers again.
    """

    objective_before: torch.Tensor
    objective_after: torch.Tensor
    iterations: torch.Tensor
    skipped: bool = False
    rates: torch.Tensor | None = None


class ObserverLaw(torch.optim.Optimizer):
    """A gradient law ``theta' = -alpha dJ/dtheta`` integrated over one control step ``dt``.

    Subclasses define the objective through :meth:`evaluate`, which returns ``J (B, N)`` and
    ``dJ/dN (B, N, n)`` (the gradient with respect to the network output, ``zhat`` held fixed,
    "static" gradient); the parameter gradient is the approximator's vector-Jacobian product,
    in closed form for linear-in-W networks, by autograd otherwise.

    ``step(y=..., y_dot=...)`` runs Algorithm 1's inner loop: while ``J_i > delta_th`` and fewer
    than ``max_iters`` updates, ``theta_i <- theta_i - alpha dt dJ_i/dtheta_i``; agents below the
    threshold are left alone. ``step(closure)`` instead minimises a user objective
    ``closure() -> J (B, N)`` by autograd with the same masking.

    Two robustness modifications of adaptive control, off by default and ablatable: ``sigma > 0``
    adds the sigma-modification leak ``theta' = ... - sigma theta`` (Ioannou and Kokotovic), and
    ``w_max`` projects each agent's parameters back onto the ball ``|theta_i| <= w_max`` after every
    step (parameter projection), so the learned field, and the model-error envelope of the robust
    modes, stay bounded.
    """

    needs_output_derivative = True

    def __init__(
        self,
        bank: ObserverBank,
        alpha: float,
        dt: float,
        delta_th: float = 0.0,
        max_iters: int = 1,
        sigma: float = 0.0,
        w_max: float | None = None,
    ) -> None:
        if not (isinstance(sigma, (int, float)) and sigma >= 0 and sigma < float("inf")):
            raise ConfigError(f"sigma (sigma-modification leak) must be a finite number >= 0, got {sigma!r}")
        if w_max is not None and not (isinstance(w_max, (int, float)) and 0 < w_max < float("inf")):
            raise ConfigError(f"w_max (parameter projection radius) must be None or a finite number > 0, got {w_max!r}")
        if not alpha > 0:
            raise ConfigError(f"alpha (learning rate) must be > 0, got {alpha}")
        if dt > 0 and sigma * dt >= 1:
            raise ConfigError(f"sigma * dt = {sigma * dt:g} >= 1 would flip the weights' sign each step; "
                              f"use sigma < 1 / dt = {1 / dt:g}")
        if not dt > 0:
            raise ConfigError(f"dt (control step) must be > 0, got {dt}")
        if not delta_th >= 0:
            raise ConfigError(f"delta_th (objective threshold) must be >= 0, got {delta_th}")
        if int(max_iters) != max_iters or max_iters < 1:
            raise ConfigError(f"max_iters must be a positive integer, got {max_iters!r}")
        self.trainable_names = [n for n, p in bank.approximator.named_parameters() if p.requires_grad]
        params = [p for p in bank.approximator.parameters() if p.requires_grad]
        if not params:
            raise ConfigError("the observer's approximator has no trainable parameters")
        for p in params:
            if tuple(p.shape[:2]) != (bank.batch, bank.n_agents):
                raise ShapeError(
                    f"approximator parameter of shape {tuple(p.shape)} lacks the leading (B, N) = "
                    f"{(bank.batch, bank.n_agents)} dimensions the laws update per agent"
                )
        super().__init__(params, dict(alpha=float(alpha), dt=float(dt), delta_th=float(delta_th),
                                      max_iters=int(max_iters)))
        self.bank = bank
        self._extra_takes_params = _takes_params(self.extra_update)
        self.sigma = float(sigma)
        self.w_max = None if w_max is None else float(w_max)
        self._rates: torch.Tensor | None = None
        self.max_step_gain: float | None = None  # see normalise()
        self.step_gain: torch.Tensor | None = None  # (B,) the largest raw per-step gain seen per scenario
        self.least_scale: torch.Tensor | None = None  # (B,) the smallest factor the normalisation applied
        self.stopped_steps: torch.Tensor | None = None  # (B,) agent-steps stopped for a gain that was not finite

    def normalise(self, max_step_gain: float) -> None:
        """From now on scale each agent's step so that its gain ``rate law_gain`` stays at most ``max_step_gain``
        (:meth:`step_scale`); ``LawConfig.build`` turns it on for a user network (``law.max_step_gain``)."""
        like = self.bank.zhat
        self.max_step_gain = float(max_step_gain)
        self.step_gain = torch.zeros(self.bank.batch, dtype=like.dtype, device=like.device)
        self.least_scale = torch.ones(self.bank.batch, dtype=like.dtype, device=like.device)
        self.stopped_steps = torch.zeros(self.bank.batch, dtype=torch.long, device=like.device)

    @torch.no_grad()
    def step_scale(self, rate: float) -> torch.Tensor:
        """``(B, N)``: each agent's factor on this step, ``min(1, max_step_gain / (rate law_gain))`` at the bank's
        estimates (:meth:`~aicbf_torch.observers.ObserverBank.law_gain`), 0 where the gain is not finite: a
        normalised gradient step, as normalised LMS takes, so that a network whose gradients are large where the
        agents are (raw positions of several metres into an unscaled layer) does not overshoot and diverge. Folds
        the largest finite raw gain, the least factor and the agent-steps stopped for a non-finite gain per scenario
        into :attr:`step_gain`, :attr:`least_scale` and :attr:`stopped_steps`."""
        gain = rate * self.bank.law_gain()
        finite = torch.isfinite(gain)
        scale = torch.where(finite, (self.max_step_gain / gain.clamp_min(1e-300)).clamp(max=1.0),
                            torch.zeros_like(gain))
        largest = torch.where(finite, gain, torch.zeros_like(gain)).amax(-1)
        torch.maximum(self.step_gain, largest.to(self.step_gain.dtype), out=self.step_gain)
        torch.minimum(self.least_scale, scale.amin(-1).to(self.least_scale.dtype), out=self.least_scale)
        self.stopped_steps += (~finite).sum(-1)
        return scale

    # -- objective ---------------------------------------------------------------------------
    def evaluate(self, y: torch.Tensor, y_dot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``J (B, N)`` and ``dJ/dN (B, N, n)`` at the bank's current estimates and weights.

        An objective that evaluates the observers' ``zhat'`` may store it in ``self._rates``
        (reported as :attr:`LawStepResult.rates`).
        """
        raise NotImplementedError

    def extra_update(self, y: torch.Tensor, mask: torch.Tensor, params: list[torch.Tensor]) -> None:
        """Hook for terms beyond the gradient (e.g. e-modification): update ``params`` (the trainable
        parameters, in place) for the agents of the ``(B, N)`` bool ``mask``, which may be all False (every
        round of the inner loop runs). An override taking only ``(y, mask)`` still works (it then updates
        ``self.param_groups[0]["params"]``) and is warned about once."""

    # -- step --------------------------------------------------------------------------------
    @torch.no_grad()
    def step(
        self,
        closure: Callable[[], torch.Tensor] | None = None,
        *,
        y: torch.Tensor | None = None,
        y_dot: torch.Tensor | None = None,
        check: bool = True,
    ) -> LawStepResult:
        """One step (see the class docstring); ``check=False`` skips the check of ``y`` (already done)."""
        group = self.param_groups[0]
        if closure is not None:
            return self._step_closure(closure, group["alpha"] * group["dt"], group)
        if y is None:
            raise ConfigError("step() needs the measurement y (B, N, p), or a closure")
        if check:
            self.bank.check_measurement(y)
        if y_dot is None:
            return self.first_sample(y)
        self.bank.check_finite("output derivative y_dot", y_dot)
        J0, J, iterations, rates = self.update(y, y_dot)
        return LawStepResult(J0, J, iterations, rates=rates)

    def first_sample(self, y: torch.Tensor) -> LawStepResult:
        """The step at a sample without an output derivative: no update where the objective needs ``y'``
        (``J`` NaN, ``skipped``), else the update with ``y' = 0``."""
        if not self.needs_output_derivative:
            J0, J, iterations, rates = self.update(y, torch.zeros_like(y))
            return LawStepResult(J0, J, iterations, rates=rates)
        self._rates = None
        J, _ = self.evaluate(y, torch.zeros_like(y))  # for the observer's rates; J itself is undefined
        J = torch.full_like(J, float("nan"))
        return LawStepResult(J, J, torch.zeros_like(J, dtype=torch.long), skipped=True, rates=self._rates)

    def trainable(self) -> list[tuple[str, torch.Tensor]]:
        """``(name, tensor)`` of every parameter the law updates, read from the bank's approximator (so a
        ``torch.func.functional_call`` over the bank swaps them)."""
        approx = self.bank.approximator
        return [(n, functools.reduce(getattr, n.split("."), approx)) for n in self.trainable_names]

    def update(
        self, y: torch.Tensor, y_dot: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Algorithm 1's inner loop on the bank's parameters, in place: ``(J0, J, iterations, rates)``
        (``(B, N)``, ``(B, N)``, ``(B, N)`` long, the observers' ``zhat'`` or ``None``).

        Without data-dependent branches, so it runs eagerly or compiled with the same result: all
        ``max_iters`` rounds run, each masked to the agents still above ``delta_th`` (a round where no
        agent is leaves every parameter and ``J`` as they were).
        """
        group = self.param_groups[0]
        rate = group["alpha"] * group["dt"]
        scale = self.step_scale(rate) if self.max_step_gain is not None else None
        params = [q for _, q in self.trainable()]
        zhat = self.bank.zhat
        self._rates = None
        J, dJ_dN = self.evaluate(y, y_dot)
        J0 = J
        iterations = torch.zeros_like(J, dtype=torch.long)
        for _ in range(group["max_iters"]):
            mask = J > group["delta_th"]  # (B, N)
            grads = self.bank.approximator.vjp(zhat, dJ_dN)
            if scale is not None:
                grads = [_scaled(g, scale) for g in grads]
            self._apply(params, grads, mask, rate)
            if self._extra_takes_params:
                self.extra_update(y, mask, params)
            else:
                self.extra_update(y, mask)
            iterations = iterations + mask
            self._rates = None
            J_new, dJ_dN = self.evaluate(y, y_dot)
            J = torch.where(mask, J_new, J)
        if self._modify(group, params):
            self._rates = None
            J, _ = self.evaluate(y, y_dot)
        return J0, J, iterations, self._rates

    def _modify(self, group: dict, params: list[torch.Tensor]) -> bool:
        """The sigma-modification leak and the parameter projection; whether they are on."""
        if self.sigma > 0:
            for q in params:
                q.mul_(1.0 - group["dt"] * self.sigma)
        if self.w_max is not None:
            B, N = self.bank.batch, self.bank.n_agents
            sq = sum(q.detach().reshape(B, N, -1).square().sum(-1) for q in params)  # (B, N)
            norm = sq.sqrt()
            scale = torch.where(norm > self.w_max, self.w_max / norm.clamp_min(1e-300), torch.ones_like(norm))
            for q in params:
                q.mul_(scale.reshape(B, N, *([1] * (q.ndim - 2))).to(q.dtype))
        return self.sigma > 0 or self.w_max is not None

    def has_hooks(self) -> bool:
        """Whether a step must run as an Optimizer step: step hooks are registered (on the law or globally)
        or a subclass overrides ``step``."""
        step = type(self).step
        return bool(
            getattr(step, "__wrapped__", step) is not _SHIPPED_STEP
            or self._optimizer_step_pre_hooks
            or self._optimizer_step_post_hooks
            or getattr(_torch_optimizer, "_global_optimizer_pre_hooks", None)
            or getattr(_torch_optimizer, "_global_optimizer_post_hooks", None)
        )

    def __deepcopy__(self, memo: dict) -> ObserverLaw:
        """A deep copy of every attribute (``torch.optim.Optimizer`` pickles only its groups and state), so a
        copy of a module holding the law and its bank holds a law bound to the copied bank."""
        new = object.__new__(type(self))
        memo[id(self)] = new
        for key, value in self.__dict__.items():
            new.__dict__[key] = copy.deepcopy(value, memo)
        return new

    def checked_step(self, y: torch.Tensor, y_dot: torch.Tensor | None) -> LawStepResult:
        """``step(y=y, y_dot=y_dot)`` for a ``y`` the caller has already checked (the simulators' call)."""
        return self.step(y=y, y_dot=y_dot, check=False)

    def _step_closure(self, closure: Callable[[], torch.Tensor], rate: float, group: dict) -> LawStepResult:
        params = group["params"]
        J0 = J = None
        iterations = None
        for _ in range(group["max_iters"]):
            with torch.enable_grad():
                J = closure()
                if J0 is None:
                    J0 = J.detach()
                    iterations = torch.zeros_like(J0, dtype=torch.long)
                if tuple(J.shape) != (self.bank.batch, self.bank.n_agents):
                    raise ShapeError(f"the closure must return J of shape (B, N), got {tuple(J.shape)}")
                mask = J.detach() > group["delta_th"]
                if not bool(mask.any()):
                    break
                grads = torch.autograd.grad(J.sum(), params, allow_unused=True)
            grads = [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads, strict=True)]
            self._apply(params, grads, mask, rate)
            iterations += mask.long()
        self._modify(group, params)
        with torch.enable_grad():
            J_after = closure().detach()
        return LawStepResult(J0, J_after, iterations)

    @staticmethod
    def _apply(params: list[torch.Tensor], grads: list[torch.Tensor], mask: torch.Tensor, rate: float) -> None:
        for p, g in zip(params, grads, strict=True):
            m = mask.reshape(*mask.shape, *([1] * (p.ndim - 2))).to(p.dtype)
            p.addcmul_(m, g, value=-rate)


def _scaled(grad: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """A per-agent gradient ``(B, N, ...)`` times its agent's factor ``scale (B, N)``; a zero factor stops the
    agent's step, NaN gradients included."""
    factor = scale.reshape(*scale.shape, *([1] * (grad.ndim - 2))).to(grad.dtype)
    return torch.where(factor > 0, grad * factor, torch.zeros_like(grad))


def _takes_params(method: Callable) -> bool:
    """Whether an ``extra_update`` override takes ``params`` (warned once when it does not)."""
    try:
        names = list(inspect.signature(method).parameters)
    except (TypeError, ValueError):
        return True
    if len(names) >= 3 or any(inspect.signature(method).parameters[n].kind == inspect.Parameter.VAR_POSITIONAL
                              for n in names):
        return True
    warnings.warn("extra_update(y, mask) without params is deprecated: define extra_update(y, mask, params) and "
                  "update params (in place); a compiled step cannot use this law's override", DeprecationWarning,
                  stacklevel=4)
    return False


_VIEWS: dict[tuple, type] = {}


def _law_functions(cls: type) -> dict[str, object]:
    """The non-dunder attributes the law's classes define, below ``torch.optim.Optimizer``, by name."""
    attrs: dict[str, object] = {}
    for klass in reversed(cls.__mro__):
        if klass is object or issubclass(torch.optim.Optimizer, klass):
            continue
        attrs.update({k: v for k, v in vars(klass).items() if not k.startswith("__")})
    return attrs


def viewable(law: ObserverLaw) -> bool:
    """Whether :func:`law_view` can stand in for ``law``: no method of its classes calls ``super()`` (which
    needs the law's own class)."""
    for value in _law_functions(type(law)).values():
        fn = getattr(value, "__func__", value)
        fn = getattr(fn, "__wrapped__", fn)
        code = getattr(fn, "__code__", None)
        if code is not None and "__class__" in code.co_freevars:
            return False
    return True


def law_view(law: ObserverLaw) -> object:
    """The law's methods on a plain object (not a ``torch.optim.Optimizer``) that shares the law's attributes
    (the same ``__dict__``): what a compiled step calls, so that its graph serves every law of the class
    (``torch.compile`` ties a graph to the identity of an optimizer it reads, not to a plain object's). Only
    for laws that are :func:`viewable`; the view's :meth:`~ObserverLaw.update` is the law's own."""
    cls = type(law)
    attrs = _law_functions(cls)
    key = (cls, tuple((k, id(v)) for k, v in attrs.items()))
    view_cls = _VIEWS.get(key)
    if view_cls is None:
        view_cls = _VIEWS[key] = type(f"{cls.__name__}View", (), dict(attrs))
    view = object.__new__(view_cls)
    view.__dict__ = law.__dict__
    return view


_SHIPPED_STEP = ObserverLaw.step  # as defined here, before Optimizer wraps a subclass's step with its profiling hook
