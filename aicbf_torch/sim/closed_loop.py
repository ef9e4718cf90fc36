"""The closed-loop simulator: observers + learning law + AI-CBF QP + plant, sampled-data.

Each control step of length ``dt``:

1. measures ``y = C z`` of every external agent (checked: shape, NaN, Inf);
2. estimates ``y'`` and runs the observers' law (Algorithm 1's inner loop included);
3. builds the barrier rows from the estimates and the margin ``|ytilde| / sqrt(gamma)`` and solves
   the CLF-CBF QP (eq. 38), one per scenario;
4. holds ``u`` and the weights, and integrates local agent, external agents and observers
   jointly with RK4 (the observers see the continuous output ``C z(t)`` inside the step).

Safety is judged on the true states: the record holds the true position distances and the
barrier evaluated on the true states with no margin (``h_true``).
"""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from ..barriers.base import Barrier, as_barrier
from ..barriers.class_k import make_class_k
from ..barriers.library import make_barrier
from ..barriers.margin import estimation_margin
from ..control.controller import SafetyController
from ..control.nominal import PDNominal
from ..control.qp import QPStatus
from ..dynamics.external import ExternalUAVs
from ..dynamics.local import LOCAL_MODELS, PlanarUAV
from ..exceptions import ConfigError, ShapeError
from ..laws.base import ObserverLaw
from ..laws.derivatives import OutputDerivative
from ..observers.approximators import LinearInW
from ..observers.bank import ObserverBank
from ..scenarios.config import ROBUST_MODES, ScenarioConfig
from .integrators import INTEGRATORS
from .metrics import RunningMetrics
from .observer_run import observer_step
from .record import SimulationRecord
from .robust import RobustSource
from .signals import SignalSource


@dataclass
class Simulation:
    """The objects a scenario builds; :func:`build_simulation` makes one, :meth:`run` runs it."""

    config: ScenarioConfig
    local: nn.Module
    external: ExternalUAVs
    bank: ObserverBank
    law: ObserverLaw | None
    derivative: OutputDerivative
    controller: SafetyController
    safety_barrier: Barrier
    x0: torch.Tensor  # (B, n)
    z0: torch.Tensor  # (B, N, n)
    x_goal: torch.Tensor  # (B, n)
    drop_margin: bool = False
    configs: list[ScenarioConfig] | None = None  # per-scenario configs of a batch of distinct scenarios

    def run(self, progress: bool = False) -> SimulationResult:
        return run_simulation(self, progress=progress)


@dataclass
class SimulationResult:
    """A finished run: its record, per-scenario summaries and the trained observer bank."""

    config: ScenarioConfig
    record: SimulationRecord
    summaries: list[dict]
    bank: ObserverBank
    law: ObserverLaw | None
    wall_time_s: float

    @property
    def summary(self) -> dict:
        """The summary of scenario 0 (the only one unless ``batch > 1``)."""
        return self.summaries[0]


def build_simulation(
    config: ScenarioConfig,
    *,
    network: nn.Module | None = None,
    barrier: Barrier | Callable[..., torch.Tensor] | None = None,
    bank: ObserverBank | None = None,
    scenarios: Sequence[ScenarioConfig] | None = None,
) -> Simulation:
    """Build every part of ``config``'s run.

    Args:
        network: a user approximator ``(..., n) -> (..., n)`` replacing ``config.observer.network``.
        barrier: a user barrier (one-pair torch function or :class:`Barrier`) replacing the
            configured one in ``aicbf`` and ``cbf`` modes; ``h_true`` then uses it too, margin 0.
        bank: a ready observer bank (e.g. loaded from a checkpoint) whose weights warm-start the
            run; its estimates are reset to the scenario's initial estimates.
        scenarios: a batch of distinct scenarios (see :func:`batch_scenarios`), one per batch entry,
            that differ from ``config`` only in their geometry and external dynamics (checked).
    """
    if scenarios is not None:
        batch_scenarios([config.replace(batch=1), *scenarios])  # the settings must agree with config's
        config = batch_scenarios(scenarios)
    if barrier is not None and config.mode in ROBUST_MODES:
        raise ConfigError(f"mode {config.mode!r} builds its own robust position rows and takes no user barrier; "
                          "pass the barrier with mode 'aicbf', 'cbf' or 'oracle'")
    dtype, device = config.torch_dtype, torch.device(config.device)
    B, N = config.batch, config.n_agents
    ext_cfg = config.external
    tensor = dict(dtype=dtype, device=device)
    if scenarios is not None:
        z0 = torch.stack([torch.as_tensor(s.external.z0, **tensor) for s in scenarios])  # (B, N, 4)
        offsets = torch.stack([torch.as_tensor(s.external.estimate_offset, **tensor).expand(N, 4) for s in scenarios])
        per = {name: torch.stack([torch.as_tensor(getattr(s.external, name), dtype=torch.float64).expand(N)
                                  for s in scenarios]) for name in _EXTERNAL_GAINS}  # each (B, N)
        goals = torch.stack([torch.as_tensor(s.external.goals, dtype=torch.float64) for s in scenarios])  # (B, N, 2)
    else:
        z0 = torch.as_tensor(ext_cfg.z0, **tensor).expand(B, N, 4).clone()
        offsets = torch.as_tensor(ext_cfg.estimate_offset, **tensor)
        per = {name: getattr(ext_cfg, name) for name in _EXTERNAL_GAINS}
        goals = ext_cfg.goals
    if config.batch_jitter > 0 and B > 1 and scenarios is None:
        gen = torch.Generator().manual_seed(config.seed)
        noise = (torch.rand(B, N, 2, generator=gen, dtype=torch.float64) * 2 - 1) * config.batch_jitter
        noise[0] = 0.0
        z0[..., :2] += noise.to(**tensor)
    external = ExternalUAVs(goals=goals, **per).to(**tensor)
    zhat0 = z0 + offsets
    if bank is None:
        bank = config.build_observers(zhat0=zhat0, module=network)
    else:
        bank = bank.to(**tensor)
        if (bank.batch, bank.n_agents) != (B, N):
            raise ShapeError(
                f"the given observer bank is for (B, N) = {(bank.batch, bank.n_agents)}, the scenario needs "
                f"{(B, N)}; build the bank for this scenario's batch and agent count"
            )
        bank.reset(zhat0)
    law, derivative = config.law.build(bank, config.dt)
    local = LOCAL_MODELS.get(config.local_model)().to(**tensor)
    if scenarios is not None:
        x0 = torch.stack([torch.as_tensor(s.x0, **tensor) for s in scenarios])  # (B, n)
        x_goal = torch.stack([torch.as_tensor(s.x_goal, **tensor) for s in scenarios])  # (B, n)
    else:
        x0 = torch.as_tensor(config.x0, **tensor).expand(B, -1).clone()
        x_goal = torch.as_tensor(config.x_goal, **tensor).expand(B, -1).clone()
    distinct_goals = scenarios is not None and bool((x_goal != x_goal[:1]).any())
    nominal = PDNominal(x_goal if distinct_goals else x_goal[0], kp=config.nominal_kp,
                        kv=config.nominal_kv).to(**tensor)
    controller_cfg = config.controller_config()
    use_user_barrier = barrier is not None and config.mode != "none"
    controller = SafetyController(local, nominal, controller_cfg, barrier=barrier if use_user_barrier else None)
    if barrier is not None:
        safety_barrier = as_barrier(barrier)
    else:
        safety_barrier = make_barrier(
            config.safety_barrier_name,
            r_min=controller_cfg.r_min,
            alpha1=make_class_k(controller_cfg.hocbf_class_k, controller_cfg.hocbf_gain),
            position_indices=controller_cfg.position_indices,
            velocity_indices=controller_cfg.velocity_indices,
        )
    return Simulation(
        config=config,
        local=local,
        external=external,
        bank=bank,
        law=law if config.learning else None,
        derivative=derivative,
        controller=controller,
        safety_barrier=safety_barrier,
        x0=x0,
        z0=z0,
        x_goal=x_goal,
        drop_margin=config.drops_margin,
        configs=list(scenarios) if scenarios is not None else None,
    )


_EXTERNAL_GAINS = ("kp", "kv", "drag", "swirl", "maneuver_amp", "maneuver_freq", "maneuver_phase")
_PER_SCENARIO_KEYS = ("name", "description", "seed", "x0", "x_goal", "external", "batch")


def batch_scenarios(scenarios: Sequence[ScenarioConfig]) -> ScenarioConfig:
    """The config of one batched run of ``scenarios`` (``batch = len(scenarios)``): the first one's
    settings, with each scenario's own starts, goals and external dynamics kept per batch entry.

    Raises:
        ConfigError: the list is empty, a scenario is itself batched, or two scenarios differ in a
            setting other than ``name, description, seed, x0, x_goal, external`` (the one named).
    """
    scenarios = list(scenarios)
    if not scenarios:
        raise ConfigError("batch_scenarios needs at least one scenario")
    first = scenarios[0]
    reference = {k: v for k, v in first.to_dict().items() if k not in _PER_SCENARIO_KEYS}
    for s in scenarios:
        if s.batch != 1:
            raise ConfigError(f"scenario {s.name!r} (seed {s.seed}) has batch = {s.batch}; batch distinct "
                              "scenarios of batch 1 each")
        if s.n_agents != first.n_agents:
            raise ConfigError(f"scenario {s.name!r} has {s.n_agents} external agents, {first.name!r} has "
                              f"{first.n_agents}; a batch needs the same number in every scenario")
        other = {k: v for k, v in s.to_dict().items() if k not in _PER_SCENARIO_KEYS}
        for key in reference:
            if other[key] != reference[key]:
                raise ConfigError(f"scenario {s.name!r} (seed {s.seed}) differs from {first.name!r} in {key!r}; "
                                  "a batch of distinct scenarios may differ only in geometry and external dynamics")
    return first.replace(batch=len(scenarios), batch_jitter=0.0)


def _joint_field(
    local: nn.Module,
    external: ExternalUAVs,
    bank: ObserverBank,
    u: torch.Tensor,
    t: float,
    state: tuple[torch.Tensor, ...],
) -> tuple[torch.Tensor, ...]:
    """``(x', z', zhat')`` with ``u`` held; the observers see the continuous output ``C z(t)``."""
    x, z, zhat = state
    return local(x, u), external(z, t), bank.rates(zhat, z @ bank.C.T)


class _FlatState:
    """``(x (B, n), z (B, N, n), zhat (B, N, n))`` packed as one ``(B, n + 2 N n)`` tensor.

    The integrator then combines stages with one operation per stage instead of one per part.
    """

    def __init__(self, x: torch.Tensor, z: torch.Tensor) -> None:
        self.B, self.n = x.shape
        self.N, self.nz = z.shape[1], z.shape[2]
        self.a = self.n
        self.b = self.n + self.N * self.nz

    def pack(self, x: torch.Tensor, z: torch.Tensor, zhat: torch.Tensor) -> torch.Tensor:
        B = self.B
        return torch.cat([x.reshape(B, -1), z.reshape(B, -1), zhat.reshape(B, -1)], dim=1)

    def unpack(self, flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        shape = (self.B, self.N, self.nz)
        return flat[:, : self.a], flat[:, self.a : self.b].reshape(shape), flat[:, self.b :].reshape(shape)


class _FusedField:
    """The joint field on the flat state for a planar-UAV local agent, :class:`ExternalUAVs` and a
    linear-in-W observer bank: one ``addmm`` for every linear term plus the drag and network terms.

    ``flat' = flat L^T + c(u) + [0, -drag_i |v_i| v_i + a_i(t), W_i^T phi(zhat_i)]`` with ``L``
    ``(D, D)`` holding ``[v, -drag v]`` of the local agent, ``[v_i, -kp_i d_i + swirl_i J d_i -
    kv_i v_i]`` of each external agent (goal part in ``c``) and ``A_c zhat_i + H C z_i`` of each
    observer; ``c`` holds ``u`` and ``-goal_i M_i``. Equal to :func:`_joint_field` up to round-off.
    """

    def __init__(self, local: PlanarUAV, external: ExternalUAVs, bank: ObserverBank, flat: _FlatState) -> None:
        B, N, n, a, b = flat.B, flat.N, flat.nz, flat.a, flat.b
        approx: LinearInW = bank.approximator
        opts = dict(dtype=bank.A_c.dtype, device=bank.A_c.device)
        time_varying, M, kv, drag = external._coefficients()  # (N, 2, 2), (N, 1), (N, 1)
        D = b + N * n
        L = torch.zeros(D, D, **opts)
        eye2 = torch.eye(2, **opts)
        L[0:2, 2:4] = eye2
        L[2:4, 2:4] = -local.drag * eye2
        HC = bank.H @ bank.C  # (n, n)
        for i in range(N):
            zi, hi = a + i * n, b + i * n
            L[zi : zi + 2, zi + 2 : zi + 4] = eye2
            L[zi + 2 : zi + 4, zi : zi + 2] = M[i].T
            L[zi + 2 : zi + 4, zi + 2 : zi + 4] = -kv[i] * eye2
            L[hi : hi + n, hi : hi + n] = bank.A_c
            L[hi : hi + n, zi : zi + n] = HC
        self.LT = L.T.contiguous()  # (D, D)
        c = torch.zeros(B, D, **opts)
        goal_acc = -torch.matmul(external.goals.unsqueeze(-2), M).squeeze(-2)  # (N, 2) or (B, N, 2)
        c[:, a:b].view(B, N, n)[..., 2:] = goal_acc.expand(B, N, 2)
        if bank.reference != "origin":
            c[:, b:] = bank.model_offset.reshape(B, N * n)
        self.c = c  # (B, D)
        self.B, self.N, self.n, self.a, self.b = B, N, n, a, b
        self.drag = drag if bool((drag != 0).any()) else None  # (N, 1)
        self.time_varying = time_varying
        self.freq, self.phase = external.maneuver_freq, external.maneuver_phase  # (N,)
        self.amp = external.maneuver_amp[:, None]  # (N, 1)
        self.VT, self.bias = approx._folded()  # (n, l), (l,)
        self.act = approx.act
        self.W = approx.W.detach().view(B * N, approx.width, n)  # (B N, l, n), shares the weights' storage
        self.cu = c
        self.local_drag = local.drag

    @staticmethod
    def applies(local: nn.Module, external: nn.Module, bank: ObserverBank, flat: _FlatState) -> bool:
        """Whether every part is the shipped class (no overridden field) with 4-dim states, and ``L`` is small.

        ``L`` is dense, ``(D, D)`` with ``D = 4 + 8 N``: its product costs ``B D^2``, which beats the
        separate per-agent ops up to ``N = 16`` at any batch and at ``B = 1`` for any ``N`` measured
        (64); at ``N = 64, B = 64`` it was 10% slower.
        """
        approx = bank.approximator
        return (
            (flat.N * flat.nz <= 64 or flat.B == 1)
            and isinstance(local, PlanarUAV)
            and type(local).forward is PlanarUAV.forward
            and local.state_dim == 4
            and local.input_dim == 2
            and type(external) is ExternalUAVs
            and not external.per_scenario
            and type(bank).rates is ObserverBank.rates
            and isinstance(approx, LinearInW)
            and type(approx).forward is LinearInW.forward
            and type(approx).features is LinearInW.features
            and approx.W.is_contiguous()
            and bank.state_dim == 4
        )

    def first_stage(
        self, x: torch.Tensor, u: torch.Tensor, z_dot: torch.Tensor, zhat_dot: torch.Tensor
    ) -> torch.Tensor:
        """The packed ``(x', z', zhat')`` ``(B, D)`` from this step's ``z'`` and ``zhat'``.

        ``x'`` by ``PlanarUAV.forward``'s formula ``[v, u - drag v]``.
        """
        v = x[:, 2:4]
        B = self.B
        x_dot = [v, torch.add(u, v, alpha=-self.local_drag)]
        return torch.cat([*x_dot, z_dot.reshape(B, -1), zhat_dot.reshape(B, -1)], dim=1)

    def hold(self, u: torch.Tensor) -> None:
        """Hold ``u (B, 2)`` for the coming field evaluations."""
        cu = self.c.clone()
        cu[:, 2:4] += u
        self.cu = cu

    def __call__(self, t: float, state: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        s = state[0]  # (B, D)
        B, N, n, a, b = self.B, self.N, self.n, self.a, self.b
        D = b + N * n
        out = torch.addmm(self.cu, s, self.LT)  # (B, D), contiguous
        # the external agents' velocities / accelerations and the estimates as strided views
        acc = out.as_strided((B, N, 2), (D, n, 1), a + 2)  # (B, N, 2)
        plain = s.is_contiguous() and s.storage_offset() == 0
        if self.drag is not None:
            v = s.as_strided((B, N, 2), (D, n, 1), a + 2) if plain else s[:, a:b].view(B, N, n)[..., 2:]
            acc.addcmul_(v, torch.linalg.vector_norm(v, dim=-1, keepdim=True).mul_(self.drag), value=-1.0)
        if self.time_varying:
            angle = torch.add(self.phase, self.freq, alpha=t)  # (N,)
            acc.addcmul_(self.amp, torch.stack([angle.sin(), angle.cos()], dim=-1))
        zh = s.as_strided((N, n), (n, 1), b) if plain and B == 1 else s[:, b:].reshape(B * N, n)  # (B N, n)
        phi = self.act(torch.addmm(self.bias, zh, self.VT))  # (B N, l)
        net = torch.bmm(phi.unsqueeze(1), self.W)  # (B N, 1, n)
        if B == 1:
            out.as_strided((N, 1, n), (n, n, 1), b).add_(net)
        else:
            out[:, b:].add_(net.view(B, N * n))
        return (out,)


def barrier_values(barrier: Barrier, x: torch.Tensor, z: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
    """``h`` of every pair: ``x (B, n)``, ``z (B, N, n)``, ``margin (B, N)`` -> ``(B, N)``."""
    return barrier.values(x, z, margin)


def _accepts_k1(step_fn: Callable) -> bool:
    try:
        return "k1" in inspect.signature(step_fn).parameters
    except (TypeError, ValueError):
        return False


@torch.no_grad()
def run_simulation(sim: Simulation, progress: bool = False) -> SimulationResult:
    """Run ``sim`` for ``config.T`` seconds; see the module docstring for one step."""
    cfg = sim.config
    step_fn = INTEGRATORS.get(cfg.integrator)
    reuse_k1 = _accepts_k1(step_fn)
    bank, controller, local, external = sim.bank, sim.controller, sim.local, sim.external
    C = bank.C
    CT = C.T
    pos = list(local.position_indices)
    contiguous = pos == list(range(pos[0], pos[0] + len(pos)))
    pos_sel = slice(pos[0], pos[0] + len(pos)) if contiguous else pos
    x, z = sim.x0.clone(), sim.z0.clone()
    flat = _FlatState(x, z)
    fused = _FusedField(local, external, bank, flat) if _FusedField.applies(local, external, bank, flat) else None
    gamma = controller.config.gamma
    steps = cfg.steps
    controller.reset()
    sim.derivative.reset()
    needs_rates = (sim.law is not None and controller.barrier.relative_degree == 2
                   and cfg.mode not in ("oracle", *ROBUST_MODES))  # only the estimate rows read theta'

    learned_named = [(n, p) for n, p in bank.approximator.named_parameters() if p.requires_grad] if needs_rates else []
    learned = [p for _, p in learned_named]
    use_margin = controller.barrier.produces_rows and controller.barrier.uses_margin and not sim.drop_margin
    source = SignalSource(
        mode=cfg.mode,
        bank=bank,
        external=external,
        relative_degree=controller.barrier.relative_degree,
        gamma=gamma,
        dt=cfg.dt,
        use_margin=use_margin,
        margin_rate=controller.config.margin_rate,
    )
    metrics = RunningMetrics(cfg.batch, cfg.n_agents, like=x, safety_radius=cfg.safety_radius)
    no_margin = x.new_zeros(cfg.batch, cfg.n_agents)  # (B, N), read only
    rec: dict[str, list[torch.Tensor]] = {k: [] for k in RECORDED_TENSORS}
    rec_t: list[float] = []
    weight_t: list[float] = []
    weights: list[torch.Tensor] = []
    iterator = range(steps + 1)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc=cfg.name, unit="step", leave=False)
    robust = None
    vel_sel = list(controller.config.velocity_indices)
    unbounded = x.new_full((cfg.batch, cfg.n_agents), math.nan)  # (B, N): no robust bound in this mode
    bounds = (unbounded,) * 5
    if cfg.mode in ROBUST_MODES:
        robust = RobustSource(mode=cfg.mode, bank=bank, settings=cfg.robust,
                              position_indices=controller.config.position_indices,
                              velocity_indices=controller.config.velocity_indices, dt=cfg.dt)
    error_entries = getattr(controller.barrier, "error_indices", None)
    if error_entries is not None:
        error_entries = list(error_entries)
    per_scenario_nonfinite = torch.zeros(cfg.batch, dtype=torch.long)
    started = time.perf_counter()
    t = 0.0
    for k in iterator:
        y = z @ CT  # (B, N, p)
        z_dot = external(z, t)
        before = [p.detach().clone() for p in learned] if learned else None
        law_result, y_dot = observer_step(bank, sim.law, sim.derivative, y, z_dot @ CT)
        param_rates = ({name: (p.detach() - b) / cfg.dt for (name, p), b in zip(learned_named, before, strict=True)}
                       if before is not None else None)
        zhat_dot = law_result.rates if law_result is not None and law_result.rates is not None else None
        if zhat_dot is None:
            zhat_dot = bank.rates(bank.zhat, y)  # (B, N, n)
        zhat = bank.zhat.clone()
        ytilde = y - zhat @ CT  # (B, N, p)
        if robust is not None:
            rsig = robust(y)
            result = controller.step_robust(x, rsig)
            err_v = torch.linalg.vector_norm(z[..., vel_sel] - rsig.v_hat, dim=-1)  # (B, N)
            err_a = torch.linalg.vector_norm(z_dot[..., vel_sel] - rsig.a_hat, dim=-1)  # (B, N)
            metrics.update_bounds(err_v <= rsig.eps_v + 1e-9, err_a <= rsig.eps_a + 1e-9, rsig.model_predictor)
            # the rows' worst-case terms: -eps_a in psi' and -eps_v (psi) and -k1 eps_v (psi') through a(psi)
            gains = controller.alpha1.gain + getattr(controller.class_k, "gain", 1.0)
            bounds = (rsig.eps_v, rsig.eps_a, err_v, err_a, rsig.eps_a + gains * rsig.eps_v)
        else:
            signals = source(t=t, z=z, z_dot=z_dot, y=y, y_dot=y_dot, zhat=zhat, zhat_dot=zhat_dot, ytilde=ytilde,
                             param_rates=param_rates)
            result = controller.step_signals(x, signals)
        u = result.u
        margin = estimation_margin(ytilde, gamma)  # (B, N)
        h_true = barrier_values(sim.safety_barrier, x, z, no_margin)
        if controller.barrier.produces_rows and result.h is not None:
            h_est = result.h
        else:
            h_est = h_true
        distance = torch.linalg.vector_norm(x[:, None, pos_sel] - z[..., pos_sel], dim=-1)  # (B, N)
        status = result.status_code.to(x.device)
        if result.nonfinite is not None:
            per_scenario_nonfinite += result.nonfinite.cpu()
        metrics.update(z=z, zhat=zhat, margin=margin, h_true=h_true, h_est=h_est, distance=distance,
                       status=result.codes if result.codes is not None else status, pos=pos_sel,
                       delta=result.delta, t=t, error_entries=error_entries,
                       psi=controller.last_rows.psi if controller.last_rows is not None else None,
                       own_barrier=controller.barrier.produces_rows)
        if k % cfg.record_every == 0 or k == steps:
            # every tensor here is fresh this step and never written to afterwards: no copies needed
            sample = dict(
                x=x,
                z=z,
                zhat=zhat,
                weight_norm=bank.weight_norms(),
                h_true=h_true,
                h_est=h_est,
                margin=margin,
                distance=distance,
                delta=result.delta.to(x.dtype),
                u=u,
                u_nom=result.u_nom,
                qp_status=status,
                objective=law_result.objective_before if law_result is not None else torch.zeros_like(margin),
                bound_v=bounds[0],
                bound_a=bounds[1],
                error_v=bounds[2],
                error_a=bounds[3],
                robust_term=bounds[4],
            )
            for name in RECORDED_TENSORS:
                value = sample[name]
                rec[name].append(value.detach() if value.requires_grad else value)
            rec_t.append(t)
        if k % cfg.weight_snapshot_every == 0 or k == steps:
            metrics.update_stability(bank.field_jacobian(zhat))
            weight_t.append(t)
            flat_w = [p.detach().reshape(cfg.batch, cfg.n_agents, -1) for p in bank.approximator.parameters()]
            weights.append(torch.cat(flat_w, dim=-1).clone())
        if k == steps:
            break

        if fused is not None:
            fused.hold(u)
            field = fused
        else:

            def field(tt: float, state: tuple[torch.Tensor, ...], u: torch.Tensor = u) -> tuple[torch.Tensor, ...]:
                xs, zs, zhs = flat.unpack(state[0])
                return (flat.pack(*_joint_field(local, external, bank, u, tt, (xs, zs, zhs))),)

        packed = flat.pack(x, z, bank.zhat)
        if reuse_k1:  # the first stage is this step's own x', z', zhat'
            k1 = (fused.first_stage(x, u, z_dot, zhat_dot) if fused is not None else
                  flat.pack(local(x, u), z_dot, zhat_dot),)
            (packed,) = step_fn(field, t, (packed,), cfg.dt, k1=k1)
        else:
            (packed,) = step_fn(field, t, (packed,), cfg.dt)
        x, z, zhat_next = flat.unpack(packed)
        bank.zhat.copy_(zhat_next)
        t = (k + 1) * cfg.dt
    wall = time.perf_counter() - started
    record = SimulationRecord(
        t=torch.tensor(rec_t, dtype=x.dtype, device=x.device),
        **{name: torch.stack(values) for name, values in rec.items()},
        weight_t=torch.tensor(weight_t, dtype=x.dtype, device=x.device),
        weights=torch.stack(weights),
        x_goal=sim.x_goal.clone(),
        position_indices=tuple(pos),
        meta=dict(
            scenario=cfg.name,
            mode=cfg.mode,
            barrier=controller.barrier.name,
            safety_radius=cfg.safety_radius,
            r_min=controller.config.r_min,
            dt=cfg.dt,
            T=cfg.T,
            agent_names=cfg.external.names or [f"UAV-{i + 1}" for i in range(cfg.n_agents)],
        ),
    )
    summaries = metrics.summaries(cfg, record, wall_time_s=wall, configs=sim.configs,
                                  uses_margin=use_margin and robust is None)
    for summary, count in zip(summaries, per_scenario_nonfinite.tolist(), strict=True):
        summary["nonfinite_rows_steps"] = int(count)
    return SimulationResult(cfg, record, summaries, bank, sim.law, wall)


RECORDED = (
    "t",
    "x",
    "z",
    "zhat",
    "weight_norm",
    "h_true",
    "h_est",
    "margin",
    "distance",
    "delta",
    "u",
    "u_nom",
    "qp_status",
    "objective",
    "bound_v",
    "bound_a",
    "error_v",
    "error_a",
    "robust_term",
)
RECORDED_TENSORS = RECORDED[1:]


def simulate(
    config: ScenarioConfig,
    *,
    network: nn.Module | None = None,
    barrier: Barrier | Callable[..., torch.Tensor] | None = None,
    bank: ObserverBank | None = None,
    progress: bool = False,
    scenarios: Sequence[ScenarioConfig] | None = None,
) -> SimulationResult:
    """Build and run ``config`` (see :func:`build_simulation` for the optional parts)."""
    return build_simulation(config, network=network, barrier=barrier, bank=bank,
                            scenarios=scenarios).run(progress=progress)


__all__ = ["QPStatus", "Simulation", "SimulationResult", "barrier_values", "batch_scenarios", "build_simulation",
           "run_simulation", "simulate"]
