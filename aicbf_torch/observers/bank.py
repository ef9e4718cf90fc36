"""The bank of NN adaptive observers, eq. (12), for B scenarios and N external agents."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..exceptions import ConfigError, MeasurementError, ShapeError
from .approximators import Approximator
from .design import (
    as_matrix,
    check_hurwitz,
    check_observable,
    check_system_shapes,
    has_full_column_rank,
    place_observer_gain,
    warn_if_output_hides_states,
)

MODEL_REFERENCES = ("origin", "initial_estimate")


def largest_eigenvalue(matrices: torch.Tensor, *, symmetric: bool = False,
                       nonfinite: float = float("nan")) -> torch.Tensor:
    """``(...)``: the largest eigenvalue (its real part; ``symmetric`` matrices by ``eigvalsh``) of each matrix of
    ``matrices (..., k, k)``, and ``nonfinite`` for a matrix holding NaN or Inf, which the eigen solvers refuse."""
    finite = torch.isfinite(matrices).all(-1).all(-1)
    safe = torch.where(finite[..., None, None], matrices, torch.zeros_like(matrices))
    values = torch.linalg.eigvalsh(safe) if symmetric else torch.linalg.eigvals(safe).real
    top = values.amax(-1)
    return torch.where(finite, top, torch.full_like(top, nonfinite))


class ObserverBank(nn.Module):
    """N adaptive observers per scenario, B scenarios, one batched computation.

    ``zhat' = A zhat + N_theta(zhat) + H (y - C zhat)``, ``yhat = C zhat``  (eq. 12)

    Args:
        A: ``(n, n)`` Hurwitz matrix of the observer model (3).
        C: ``(p, n)`` output matrix; ``(C, A)`` must be observable.
        approximator: the function approximator, parameters shaped ``(B, N, ...)``.
        H: ``(n, p)`` observer gain with ``A - H C`` Hurwitz; or give ``poles`` instead.
        poles: ``n`` eigenvalues for ``A - H C`` (pole placement) when ``H`` is not given.
        zhat0: initial estimates ``(B, N, n)``; zeros when omitted.
        reference: where the linear model ``A`` is centred. ``"origin"`` (the paper's
            ``zhat' = A zhat + ...``) or ``"initial_estimate"``: ``zhat' = A (zhat - zhat0) + ...`` with
            ``zhat0`` the estimate set by :meth:`reset`. Eq. (3) splits the unknown field as
            ``A z + F`` with ``A`` a design choice; centring it at the initial estimate leaves the
            network to learn the agent's motion instead of ``-A z`` (with the paper's ``A`` and agents
            near ``(10, 5)`` the untrained origin-centred observer predicts speeds near 100 m/s).

    Buffers: ``A, C, H, A_c = A - H C, C_pinv (n, p)``, ``zhat (B, N, n)``; ``model_offset (B, N, n)``
    ``= -A zref`` (not saved in checkpoints: it is set anew by every :meth:`reset`).

    ``loaded_from`` says which checkpoint the weights came from (``{"path", "trained_on", "weights_sha256"}``,
    set by :func:`~aicbf_torch.checkpoints.load_into` and :func:`~aicbf_torch.checkpoints.load_observer`), or is
    ``None`` for weights that start untrained; a run's ``summary.json`` records it as ``observer_checkpoint``.
    """

    def __init__(
        self,
        A: object,
        C: object,
        approximator: Approximator,
        H: object | None = None,
        poles: object | None = None,
        zhat0: torch.Tensor | None = None,
        reference: str = "origin",
    ) -> None:
        super().__init__()
        if reference not in MODEL_REFERENCES:
            raise ConfigError(f"reference {reference!r} is unknown; valid: {', '.join(MODEL_REFERENCES)}")
        self.reference = reference
        self.loaded_from: dict | None = None
        A_np, C_np = as_matrix("A", A), as_matrix("C", C)
        check_system_shapes(A_np, C_np)
        check_hurwitz("A", A_np)
        check_observable(C_np, A_np)
        if H is None and poles is None:
            raise ShapeError("give the observer gain H (n, p) or the poles of A - H C (poles=[...])")
        if H is not None and poles is not None:
            raise ShapeError("give either H or poles, not both")
        H_np = place_observer_gain(A_np, C_np, poles) if H is None else as_matrix("H", H)
        n, p = check_system_shapes(A_np, C_np, H_np)
        Ac = A_np - H_np @ C_np
        check_hurwitz("A - H C", Ac)
        warn_if_output_hides_states(C_np)
        if approximator.state_dim != n:
            raise ShapeError(f"the approximator has state_dim {approximator.state_dim}, A is ({n}, {n})")
        self.state_dim, self.output_dim = n, p
        self.batch, self.n_agents = approximator.batch, approximator.n_agents
        self.full_column_rank = has_full_column_rank(C_np)
        self.approximator = approximator
        for name, value in (
            ("A", A_np),
            ("C", C_np),
            ("H", H_np),
            ("A_c", Ac),
            ("C_pinv", np.linalg.pinv(C_np)),
            ("A_c_inv", np.linalg.inv(Ac)),
        ):
            if name == "H":  # H.T, the operand of the innovation's addmm, contiguous however H was given
                value = np.asfortranarray(value)
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float64))
        self.register_buffer("zhat", torch.zeros(self.batch, self.n_agents, n, dtype=torch.float64))
        self.register_buffer("model_offset", torch.zeros(self.batch, self.n_agents, n, dtype=torch.float64),
                             persistent=False)
        if zhat0 is not None:
            self.reset(zhat0)

    # -- state -------------------------------------------------------------------------------
    def reset(self, zhat0: torch.Tensor) -> None:
        """Set the estimates to ``zhat0`` (broadcast to ``(B, N, n)``); with ``reference="initial_estimate"``
        the linear model is centred there."""
        zhat0 = torch.as_tensor(zhat0, dtype=self.zhat.dtype, device=self.zhat.device)
        try:
            value = zhat0.expand_as(self.zhat)
        except RuntimeError:
            raise ShapeError(
                f"zhat0 of shape {tuple(zhat0.shape)} does not broadcast to (B, N, n) = {tuple(self.zhat.shape)}"
            ) from None
        self.check_finite("zhat0", value)
        self.zhat.copy_(value)
        if self.reference == "initial_estimate":
            self.model_offset.copy_(-(value @ self.A.T))

    # -- model -------------------------------------------------------------------------------
    def rates(self, zhat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Observer vector field ``zhat'`` ``(B, N, n)`` for estimates ``zhat`` and outputs ``y (B, N, p)``."""
        return self.field(zhat, y)

    def forward(self, zhat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The observer vector field :meth:`field` (so ``torch.func.functional_call(bank, tensors, (zhat, y))``
        evaluates it with other tensors)."""
        return self.field(zhat, y)

    def field(self, zhat: torch.Tensor, y: torch.Tensor, params: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """``zhat' = A_c zhat + N_theta(zhat) + H y - A zref`` ``(B, N, n)``, a pure function of its inputs.

        ``params`` maps the approximator's parameter names to tensors that stand in for its own
        (``torch.func.functional_call``): the second-derivative JVP passes the weights and their rates
        this way, for any network.
        """
        n, p = self.state_dim, self.output_dim
        if params is None:
            net = self.approximator(zhat)
        else:
            net = torch.func.functional_call(self.approximator, params, (zhat,))
        # A (zhat - zref) + H (y - C zhat) = A_c zhat + H y - A zref, as two fused multiply-adds on (B N, .) rows
        out = net.reshape(-1, n)  # (B N, n)
        if self.reference != "origin":
            out = out + self.model_offset.reshape(-1, n)
        out = torch.addmm(out, zhat.reshape(-1, n), self.A_c.T)
        out = torch.addmm(out, y.reshape(-1, p), self.H.T)
        return out.reshape(zhat.shape)

    def field_jacobian(self, zhat: torch.Tensor | None = None) -> torch.Tensor:
        """``d zhat'/d zhat = A_c + dN/dzhat`` ``(B, N, n, n)`` at ``zhat`` (default the bank's estimates), by
        ``n`` forward-mode JVPs through the network: the observer's local linearisation, whose largest
        real eigenvalue shows whether the learned observer is locally stable."""
        zhat = self.zhat if zhat is None else zhat
        n = self.state_dim
        cols = []
        for j in range(n):
            tangent = torch.zeros_like(zhat)
            tangent[..., j] = 1.0
            _, col = torch.func.jvp(lambda z: self.approximator(z), (zhat.detach(),), (tangent,))
            cols.append(col)
        return self.A_c + torch.stack(cols, dim=-1)  # (B, N, n, n)

    def output(self, zhat: torch.Tensor | None = None) -> torch.Tensor:
        """``yhat = C zhat`` ``(B, N, p)``."""
        return (self.zhat if zhat is None else zhat) @ self.C.T

    def output_error(self, y: torch.Tensor, zhat: torch.Tensor | None = None) -> torch.Tensor:
        """``ytilde = y - C zhat`` ``(B, N, p)``."""
        return y - self.output(zhat)

    def weight_norms(self) -> torch.Tensor:
        """``|W_i|`` per scenario and agent, ``(B, N)``."""
        return self.approximator.weight_norms()

    def law_gain(self, zhat: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, N)``: the largest eigenvalue of ``C (dN/dtheta) (dN/dtheta)^T C^T`` at ``zhat`` (default the bank's
        estimates), the network's gradient scale as the output-error laws see it: one gradient step of rate
        ``alpha dt`` on ``J = |e|^2 / 2`` scales the error along its top direction by ``1 - alpha dt law_gain``,
        so the step overshoots beyond ``alpha dt law_gain = 1`` and diverges beyond 2."""
        zhat = (self.zhat if zhat is None else zhat).detach()
        B, N, n = zhat.shape
        rows = []
        for j in range(n):
            unit = torch.zeros_like(zhat)
            unit[..., j] = 1.0
            grads = self.approximator.vjp(zhat, unit)
            rows.append(torch.cat([g.reshape(B, N, -1) for g in grads if g is not None], dim=-1))
        jac = torch.stack(rows, dim=-2)  # (B, N, n, P): dN_j / dtheta
        gram = self.C @ (jac @ jac.transpose(-1, -2)) @ self.C.T  # (B, N, p, p)
        return largest_eigenvalue(gram, symmetric=True)

    # -- checks ------------------------------------------------------------------------------
    def nonfinite_problem(self, zhat: torch.Tensor | None = None) -> str | None:
        """What is not finite in the observers at ``zhat (B, N, n)`` (default the bank's estimates): the
        estimates, the weights or the network's output ``N_theta(zhat)``, naming the first scenario and agent;
        ``None`` where all are finite."""
        zhat = self.zhat if zhat is None else zhat
        network = getattr(self.approximator, "user_class", type(self.approximator).__name__)

        def named(what: str, value: torch.Tensor) -> str | None:
            bad = ~torch.isfinite(value.detach())
            if not bool(bad.any()):
                return None
            where = bad.nonzero()[0].tolist()
            at = f" (scenario {where[0]}, agent {where[1]})" if value.dim() >= 2 and len(where) >= 2 else ""
            return (f"the observer's {what} hold NaN or Inf{at}; network {network}: check its forward for a "
                    "division, log or sqrt that can fail, or slow the law (a smaller law.alpha, law.max_step_gain, "
                    "law.sigma > 0 or law.w_max)")

        with torch.no_grad():
            inputs = [("estimates zhat", zhat)] + [(f"weights {n}", p) for n, p in self.approximator.named_parameters()]
            for what, value in inputs:
                problem = named(what, value)
                if problem is not None:
                    return problem
            return named("network's output N_theta(zhat)", self.approximator(zhat))

    def check_measurement(self, y: torch.Tensor) -> None:
        """Raise unless ``y`` is a finite ``(B, N, p)`` tensor."""
        expected = (self.batch, self.n_agents, self.output_dim)
        if tuple(y.shape) != expected:
            raise ShapeError(f"measurement y has shape {tuple(y.shape)}, expected (B, N, p) = {expected}")
        if y.dtype != self.zhat.dtype or y.device != self.zhat.device:
            raise ShapeError(
                f"measurement y is {y.dtype} on {y.device} but the observer bank is {self.zhat.dtype} on "
                f"{self.zhat.device}; convert y with y.to(bank.zhat) or build the bank with that dtype/device"
            )
        self.check_finite("measurement y", y)

    @staticmethod
    def check_finite(name: str, value: torch.Tensor) -> None:
        if not bool(torch.isfinite(value).all()):
            bad = (~torch.isfinite(value)).nonzero()[0].tolist()
            raise MeasurementError(
                f"{name} holds NaN or Inf (first at index {bad}); drop or repair the sample before the step"
            )
