"""``aicbf bench``: per-step costs of the closed loop and the four ratios of issue 7.

Measured in one run, on the paper scenario unless said otherwise:

- the full closed-loop step (observers + law + barrier rows + CLF + QP + metrics + record + RK4),
  one scenario, with a breakdown (observer and law, barrier rows with the CLF terms, QP build,
  QP solve);
- the bare PIQP solve of the same QPs, replayed from the run through PIQP's own Python API
  (``piqp.DenseSolver.setup`` + ``solve`` on one reused solver object, the toolkit's settings);
- the per-scenario step cost at B = 1, 64, 1024 (``solver="auto"``: PIQP below
  :data:`~aicbf_torch.control.qp.AUTO_BATCH_THRESHOLD`, the batched torch solver above);
- the step cost at N = 1, 4, 16, 64 external agents (``random-N`` scenarios, B = 1);
- the numpy + cvxpy reference of ``benchmarks/numpy_cvxpy_reference.py`` (cvxpy problem rebuilt
  every step; the parametrised variant is reported as extra information).

As extra information (not the targets' definition, which is B = 1), ``per_scenario_at_b1024``
relates the B = 1024 run's per-scenario step cost to the bare PIQP solve and to the reference.

Every time is the median over ``repeats`` runs of the mean per-step wall time of a run (the
first run of each configuration is a discarded warm-up). Torch runs on one thread
(``torch.set_num_threads(1)``) unless ``threads`` says otherwise: the per-step tensors are tiny,
and a second thread only adds synchronisation.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .scenarios import get_scenario
from .scenarios.config import ScenarioConfig
from .sim import closed_loop

TARGETS = {
    "p1_step_over_bare_piqp": ("<=", 3.0),
    "speedup_vs_numpy_cvxpy": (">=", 25.0),
    "p2_b1024_over_b1": ("<=", 0.05),
    "p3_n64_over_n4": ("<=", 3.0),
}


def machine_info() -> dict[str, Any]:
    """CPU model, core count and library versions (``lscpu`` where available)."""
    model = platform.processor() or "unknown"
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    import piqp

    return {
        "cpu_model": model,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "piqp": piqp.__version__,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


class _Timers:
    """Accumulated wall time of wrapped callables, by label."""

    def __init__(self) -> None:
        self.total: dict[str, float] = {}

    def wrap(self, label: str, fn: Callable) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.total[label] = self.total.get(label, 0.0) + time.perf_counter() - t0

        return timed


@contextmanager
def _instrumented(sim: closed_loop.Simulation, timers: _Timers, qp_log: list | None):
    """Time the parts of ``sim``'s step (instance attributes only; removed afterwards)."""
    controller, qp = sim.controller, sim.controller.qp
    solve = qp.solve
    backend_time = [0.0]

    def logged_solve(*args: Any, **kwargs: Any):
        result = solve(*args, **kwargs)
        backend_time[0] += result.solve_time
        if qp_log is not None:
            qp_log.append(tuple(np.array(a.detach().cpu().numpy(), copy=True) for a in args[:5]))
        return result

    original_observer_step = closed_loop.observer_step
    closed_loop.observer_step = timers.wrap("observer_and_law", original_observer_step)
    controller._rows = timers.wrap("barrier_rows_and_clf", controller._rows)
    qp.solve = timers.wrap("qp_total", logged_solve)
    try:
        yield backend_time
    finally:
        closed_loop.observer_step = original_observer_step
        del controller._rows
        del qp.solve


def _run_once(cfg: ScenarioConfig, instrument: bool = False, qp_log: list | None = None) -> dict[str, float]:
    sim = closed_loop.build_simulation(cfg)
    steps = cfg.steps + 1  # run_simulation makes steps + 1 control steps (the last one without integration)
    if not instrument:
        result = closed_loop.run_simulation(sim)
        return {"step_s": result.wall_time_s / steps}
    timers = _Timers()
    with _instrumented(sim, timers, qp_log) as backend_time:
        result = closed_loop.run_simulation(sim)
    parts = {k: v / steps for k, v in timers.total.items()}
    qp_solve = backend_time[0] / steps
    return {
        "step_s": result.wall_time_s / steps,
        "observer_and_law_s": parts.get("observer_and_law", 0.0),
        "barrier_rows_and_clf_s": parts.get("barrier_rows_and_clf", 0.0),
        "qp_build_s": parts.get("qp_total", 0.0) - qp_solve,
        "qp_solve_s": qp_solve,
    }


def measure(cfg: ScenarioConfig, repeats: int, instrument: bool = False) -> dict[str, float]:
    """Median over ``repeats`` runs (after one warm-up) of each per-step mean, in microseconds."""
    _run_once(cfg.replace(T=min(cfg.T, 5 * cfg.dt)))
    runs = [_run_once(cfg, instrument=instrument) for _ in range(repeats)]
    return {k[:-2] + "_us": 1e6 * statistics.median(r[k] for r in runs) for k in runs[0]}


def replay_bare_piqp(qps: list[tuple[np.ndarray, ...]], p: float, options: dict[str, Any], repeats: int) -> float:
    """Median microseconds per QP of PIQP alone (``DenseSolver.setup`` + ``solve``) on the logged QPs.

    ``qps`` holds ``(Lg_h (B, N, m), cbf_drift (B, N), Lg_V (B, m), clf_drift (B,), u_nom (B, m))`` per
    step, as the controller passed them to the QP; the matrices are assembled beforehand (not timed)
    exactly as :class:`~aicbf_torch.control.qp.CbfClfQP` assembles them (no input box here).
    """
    import piqp

    problems = []
    for lg, cd, lgv, cld, un in qps:
        B, N, m = lg.shape
        for b in range(B):
            G = np.zeros((N + 1, m + 1))
            G[:N, :m] = -lg[b]
            G[N, :m] = lgv[b]
            G[N, m] = -1.0
            h = np.r_[cd[b], -cld[b]]
            q = np.r_[-un[b], 0.0]
            problems.append((q, np.asfortranarray(G), h))
    m = qps[0][0].shape[2]
    P = np.asfortranarray(np.diag(np.r_[np.ones(m), 2.0 * p]))
    solver = piqp.DenseSolver()
    solver.settings.verbose = False
    for name, value in options.items():
        setattr(solver.settings, name, value)
    A0, b0 = np.zeros((0, m + 1)), np.zeros(0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for q, G, h in problems:
            solver.setup(P, q, A0, b0, G, None, h, None, None)
            solver.solve()
        times.append((time.perf_counter() - t0) / len(problems))
    return 1e6 * statistics.median(times)


def _reference(cfg: ScenarioConfig, steps: int, repeats: int) -> dict[str, Any]:
    """The numpy + cvxpy reference (``benchmarks/``), if importable; its agreement with the toolkit."""
    root = Path(__file__).resolve().parents[1]
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    try:
        from benchmarks.numpy_cvxpy_reference import run_reference
    except ImportError as exc:
        return {"error": f"reference unavailable ({exc}); install the bench extra: pip install -e '.[bench]'"}
    sim = closed_loop.build_simulation(cfg)
    rebuild = [run_reference(closed_loop.build_simulation(cfg), steps) for _ in range(repeats)]
    param = [run_reference(closed_loop.build_simulation(cfg), steps, rebuild=False) for _ in range(repeats)]
    toolkit = closed_loop.run_simulation(closed_loop.build_simulation(cfg.replace(T=steps * cfg.dt)))
    x_tk = toolkit.record.x[:, 0].numpy()
    x_ref = rebuild[0]["x"]
    k = min(len(x_tk), len(x_ref))
    del sim
    return {
        "rebuild_step_us": 1e6 * statistics.median(r["step_s"] for r in rebuild),
        "parametrised_step_us": 1e6 * statistics.median(r["step_s"] for r in param),
        "cvxpy_solver": rebuild[0]["solver"],
        "steps": steps,
        "max_abs_state_difference_vs_toolkit": float(np.abs(x_tk[:k] - x_ref[:k]).max()),
    }


def run_bench(quick: bool = False, threads: int | None = 1, scale: float = 1.0) -> dict[str, Any]:
    """Run every measurement (see the module docstring); ``quick`` and ``scale`` shorten the runs."""
    if threads is not None:
        torch.set_num_threads(threads)
    started = time.perf_counter()
    s = (0.2 if quick else 1.0) * scale
    repeats = 1 if quick else 3

    def steps(n: int) -> int:
        return max(2, int(n * s))

    out: dict[str, Any] = {"command": "aicbf bench" + (" --quick" if quick else ""), "machine": machine_info()}
    base = get_scenario("paper")
    dt = base.dt
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # 1. one scenario, full step with its breakdown, and the QPs it solved
        cfg1 = base.replace(T=steps(300) * dt)
        full = measure(cfg1, repeats, instrument=False)
        parts = measure(cfg1, repeats, instrument=True)
        qp_log: list = []
        _run_once(cfg1, instrument=True, qp_log=qp_log)
        ctl_cfg = cfg1.controller_config()
        from .control.qp import DEFAULT_SOLVER_OPTIONS

        options = {**DEFAULT_SOLVER_OPTIONS["piqp"], **ctl_cfg.solver_options}
        bare = replay_bare_piqp(qp_log, ctl_cfg.p, options, repeats=max(3, repeats))
        out["paper_b1"] = {
            "step_us": full["step_us"],
            "breakdown_us": {
                "observer_and_law": parts["observer_and_law_us"],
                "barrier_rows_and_clf": parts["barrier_rows_and_clf_us"],
                "qp_build": parts["qp_build_us"],
                "qp_solve": parts["qp_solve_us"],
                "rest_metrics_record_rk4": max(
                    0.0,
                    parts["step_us"]
                    - parts["observer_and_law_us"]
                    - parts["barrier_rows_and_clf_us"]
                    - parts["qp_build_us"]
                    - parts["qp_solve_us"],
                ),
                "instrumented_step": parts["step_us"],
            },
            "qps_replayed": sum(q[0].shape[0] for q in qp_log),
        }
        out["bare_piqp_us"] = bare
        out["bare_piqp_method"] = (
            "piqp.DenseSolver (piqp's Python API): setup(P, c, A, b, G, None, h_u) + solve() per QP on one "
            "reused solver object, matrices prebuilt, toolkit tolerances; median over repeats of the mean per QP"
        )
        # 2. batch scaling
        batch: dict[str, Any] = {}
        for B, n_steps in ((1, 300), (64, 60), (1024, 20)):
            cfg = base.replace(T=steps(n_steps) * dt, batch=B, batch_jitter=0.3 if B > 1 else 0.0)
            cfg = cfg.with_overrides({"controller.solver": "auto"})
            r = measure(cfg, repeats)
            batch[str(B)] = {"step_us": r["step_us"], "per_scenario_us": r["step_us"] / B,
                             "solver": "torch_batched" if B >= _auto_threshold() else "piqp"}
        out["batch_scaling"] = batch
        # 3. agent scaling
        agents: dict[str, Any] = {}
        for N in (1, 4, 16, 64):
            cfg = get_scenario(f"random-{N}").replace(T=steps(200) * dt)
            agents[str(N)] = {"step_us": measure(cfg, repeats)["step_us"]}
        out["agent_scaling"] = agents
        # 4. the numpy + cvxpy reference
        out["numpy_cvxpy_reference"] = _reference(base, steps(100), repeats)
    ref = out["numpy_cvxpy_reference"]
    step1 = out["paper_b1"]["step_us"]
    ratios = {
        "p1_step_over_bare_piqp": step1 / bare,
        "speedup_vs_numpy_cvxpy": (ref["rebuild_step_us"] / step1) if "rebuild_step_us" in ref else None,
        "speedup_vs_numpy_cvxpy_parametrised": (ref["parametrised_step_us"] / step1)
        if "parametrised_step_us" in ref else None,
        "p2_b1024_over_b1": batch["1024"]["per_scenario_us"] / batch["1"]["per_scenario_us"],
        "p3_n64_over_n4": agents["64"]["step_us"] / agents["4"]["step_us"],
    }
    out.update(ratios)
    per_scenario = batch["1024"]["per_scenario_us"]
    out["per_scenario_at_b1024"] = {
        "note": "extra information: the targets' p1 and speedup are defined at B = 1; these use the "
                "per-scenario step cost of the B = 1024 batched run instead",
        "step_over_bare_piqp": per_scenario / bare,
        "speedup_vs_numpy_cvxpy": (ref["rebuild_step_us"] / per_scenario) if "rebuild_step_us" in ref else None,
    }
    out["targets"] = {
        k: {"target": f"{op} {v}", "measured": ratios[k],
            "met": None if ratios[k] is None else (ratios[k] <= v if op == "<=" else ratios[k] >= v)}
        for k, (op, v) in TARGETS.items()
    }
    out["bench_wall_s"] = time.perf_counter() - started
    return out


def _auto_threshold() -> int:
    from .control.qp import AUTO_BATCH_THRESHOLD

    return AUTO_BATCH_THRESHOLD


def _format(result: dict[str, Any]) -> str:
    lines = [f"machine: {result['machine']['cpu_model']}, {result['machine']['cores']} cores, "
             f"torch threads {result['machine']['torch_threads']}"]
    b1 = result["paper_b1"]
    lines.append(f"paper, B=1: {b1['step_us']:.0f} us/step; bare PIQP {result['bare_piqp_us']:.1f} us/QP")
    lines.append("  breakdown: " + ", ".join(f"{k} {v:.0f}" for k, v in b1["breakdown_us"].items()) + " (us)")
    lines.append("  batch: " + ", ".join(f"B={k}: {v['per_scenario_us']:.1f} us/scenario ({v['solver']})"
                                         for k, v in result["batch_scaling"].items()))
    lines.append("  agents: " + ", ".join(f"N={k}: {v['step_us']:.0f} us" for k, v in result["agent_scaling"].items()))
    ref = result["numpy_cvxpy_reference"]
    if "rebuild_step_us" in ref:
        lines.append(f"  numpy+cvxpy: {ref['rebuild_step_us']:.0f} us/step (rebuilt), "
                     f"{ref['parametrised_step_us']:.0f} us/step (parametrised)")
    for k, t in result["targets"].items():
        measured = "n/a" if t["measured"] is None else f"{t['measured']:.3g}"
        lines.append(f"{k}: {measured} (target {t['target']}, {'met' if t['met'] else 'not met'})")
    extra = result["per_scenario_at_b1024"]
    speedup = extra["speedup_vs_numpy_cvxpy"]
    lines.append(f"per scenario at B=1024 (not the targets' definition): {extra['step_over_bare_piqp']:.3g} x bare "
                 f"PIQP, " + ("n/a" if speedup is None else f"{speedup:.3g} x faster than numpy+cvxpy"))
    lines.append(f"bench took {result['bench_wall_s']:.0f} s")
    return "\n".join(lines)


def _bench_main(args: argparse.Namespace) -> int:
    result = run_bench(quick=args.quick, threads=args.threads, scale=args.scale)
    text = json.dumps(result, indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    print(_format(result))
    if args.out:
        print(f"wrote {args.out}")
    return 0


def add_bench_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``aicbf bench [--out FILE.json] [--quick]`` to the CLI's subparsers."""
    parser = subparsers.add_parser("bench", help="benchmark the closed loop (issue 7's ratios) and write JSON")
    parser.add_argument("--out", default=None, help="write the JSON result here")
    parser.add_argument("--quick", action="store_true", help="short runs, one repeat (a smoke test, not figures)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--scale", type=float, default=1.0, help="multiply every run's step count")
    parser.set_defaults(func=_bench_main)
    return parser


__all__ = ["TARGETS", "add_bench_command", "machine_info", "measure", "replay_bare_piqp", "run_bench"]
