"""What a closed-loop run records, sample by sample."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch


@dataclass
class SimulationRecord:
    """Recorded samples of a closed-loop run (``K`` samples after decimation).

    Shapes: ``B`` scenarios, ``N`` external agents, ``n`` state, ``m`` input.

    Attributes:
        t: ``(K,)`` sample times [s].
        x: ``(K, B, n)`` true local state.
        z: ``(K, B, N, n)`` true external states.
        zhat: ``(K, B, N, n)`` estimates.
        weight_norm: ``(K, B, N)`` Frobenius norm of each observer's adaptive weights.
        h_true: ``(K, B, N)`` barrier on true states (margin 0): the safety the simulator judges.
        h_est: ``(K, B, N)`` barrier the controller used (estimates and margin).
        margin: ``(K, B, N)`` estimation margin ``|ytilde| / sqrt(gamma)``.
        distance: ``(K, B, N)`` true position distance local-external.
        delta: ``(K, B)`` CLF relaxation.
        u: ``(K, B, m)`` applied input; ``u_nom``: ``(K, B, m)`` nominal input.
        qp_status: ``(K, B)`` int codes of :class:`aicbf_torch.control.QPStatus` (0 = optimal).
        objective: ``(K, B, N)`` the law's objective ``J`` before its update.
        weight_t: ``(S,)`` times of the weight snapshots (coarser than ``t``).
        weights: ``(S, B, N, P)`` each observer's adaptive parameters, flattened.
        x_goal: ``(B, n)`` destination; ``position_indices``: position entries of the state.
        meta: JSON-able facts of the run (scenario, mode, safety_radius, dt, ...).
        bound_v, bound_a: ``(K, B, N)`` the robust modes' bounds on the external velocity and
            acceleration errors (NaN in the other modes); error_v, error_a: the true errors they bound;
            robust_term: what the bounds cost each row, ``eps_a + (k1 + k) eps_v`` (subtracted from the
            row's input-free part, with ``k1``, ``k`` the inner and outer class-K gains; the bounded
            curvature term can cost a little more).
        bound_p, error_p: ``(K, B, N)`` the bound on the estimated external positions' errors and the true
            error (robust modes with a real sensor; NaN elsewhere).
        y: ``(K, B, N, p)`` the samples the controller held (the sensor's output; ``C z`` for the perfect sensor).
        p_hat, v_hat, a_hat: ``(K, B, N, k)`` the robust rows' position, velocity and acceleration estimates
            (NaN in the other modes); a_true: the external agents' true accelerations.
        estimators: the estimators run beside the rows' one (``robust.compare_estimators``): name ->
            ``{"p_hat", "v_hat", "a_hat", "bound_p", "bound_v", "bound_a"}`` shaped as above.
    """

    t: torch.Tensor
    x: torch.Tensor
    z: torch.Tensor
    zhat: torch.Tensor
    weight_norm: torch.Tensor
    h_true: torch.Tensor
    h_est: torch.Tensor
    margin: torch.Tensor
    distance: torch.Tensor
    delta: torch.Tensor
    u: torch.Tensor
    u_nom: torch.Tensor
    qp_status: torch.Tensor
    objective: torch.Tensor
    weight_t: torch.Tensor
    weights: torch.Tensor
    x_goal: torch.Tensor
    position_indices: tuple[int, ...] = (0, 1)
    meta: dict = field(default_factory=dict)
    bound_v: torch.Tensor | None = None
    bound_a: torch.Tensor | None = None
    error_v: torch.Tensor | None = None
    error_a: torch.Tensor | None = None
    robust_term: torch.Tensor | None = None
    bound_p: torch.Tensor | None = None
    error_p: torch.Tensor | None = None
    y: torch.Tensor | None = None
    p_hat: torch.Tensor | None = None
    v_hat: torch.Tensor | None = None
    a_hat: torch.Tensor | None = None
    a_true: torch.Tensor | None = None
    estimators: dict = field(default_factory=dict)

    @property
    def batch(self) -> int:
        return self.x.shape[1]

    @property
    def n_agents(self) -> int:
        return self.z.shape[2]

    def scenario(self, b: int) -> SimulationRecord:
        """The record of scenario ``b`` alone (batch dimension kept, of size 1)."""
        kwargs = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("t", "weight_t", "position_indices", "meta") or value is None:
                kwargs[f.name] = value
            elif f.name == "x_goal":
                kwargs[f.name] = value[b : b + 1]
            elif f.name == "estimators":
                kwargs[f.name] = {k: {q: t[:, b : b + 1] for q, t in v.items()} for k, v in value.items()}
            else:
                kwargs[f.name] = value[:, b : b + 1]
        return SimulationRecord(**kwargs)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), torch.Tensor)}
