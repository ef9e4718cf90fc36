"""``aicbf bench``: the closed loop's per-step cost, stage by stage, against the same loop in JAX.

Measured in one process, one torch thread, float64, on ``paper/full-output`` unless said otherwise:

- **stages at B = 1**: the eager step and the compiled step (``ScenarioConfig.compile``), each with its
  breakdown by section (:class:`~aicbf_torch.sim.closed_loop.StepTimer`: measurement, control half,
  QP, metrics and record, integration), the compile time of a cold start and of a second run;
- the bare PIQP solve of the same QPs, replayed through PIQP's own Python API;
- **B = 1024** (copies with the external starts jittered by up to 5 cm, ``solver="auto"``: the batched
  torch interior point), per scenario-step; **N = 64** external agents (``random-64``, seed 0), B = 1;
- an **MLP observer** and a **FunctionBarrier** (the position barrier written as a one-pair function,
  derivatives by autodiff) against the shipped ones, per step;
- the **JAX peer** (``benchmarks/jax_peer.py``: jit + ``lax.scan``, cbfpy's rows, qpax) when jax, cbfpy
  and qpax are installed (``pip install 'aicbf-torch[peers]'``), with its agreement with the toolkit;
- the numpy + cvxpy reference (``benchmarks/numpy_cvxpy_reference.py``) when cvxpy is installed.

The ratios in :data:`TARGETS` take the fastest torch stage (eager, ``torch.compile``, or the step's halves
exported through AOTInductor, ``compile_backend = "aoti"``, whose cold and warm build costs are measured in a
temporary package cache; its per-step time leaves out the export and load each run makes, as the JAX peer's
leaves out its compile). Every time is the median over ``repeats``
runs of the mean per-step wall time of the run's loop (after a discarded warm-up run, which also
compiles); the reference files are loaded by path (``importlib``), not through ``sys.path``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import compiling
from .bench_cli import add_bench_command
from .control.problem import assemble
from .control.qp import DEFAULT_SOLVER_OPTIONS
from .scenarios import get_scenario
from .scenarios.config import ScenarioConfig
from .sim import closed_loop

TARGETS = {
    "b1_over_jax_scan": ("<=", 1.0),
    "b1024_over_jax_vmap": ("<=", 0.8),
    "n64_over_jax": ("<=", 1.0),
    "mlp_over_shipped": ("<=", 1.5),
    "function_barrier_over_shipped": ("<=", 1.5),
}
"""Ratio -> (comparison, bound): torch per-step cost over the JAX peer's (the whole rollout scanned at B = 1,
the vmapped scan per scenario-step at B = 1024, the scan at N = 64) and a user network or barrier over the
shipped one."""

SCENARIO = "paper/full-output"
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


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


class _QPLog(closed_loop.StepTimer):
    """A step timer that also keeps every QP's inputs (for the bare PIQP replay)."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p
        self.qps: list[tuple[np.ndarray, ...]] = []  # (P, q, G, h) of every scenario's QP

    def on_qp(self, rows: Any, clf_terms: Any, u_nom: torch.Tensor, clf_rate: float) -> None:
        empty_box = (u_nom.new_zeros(0, u_nom.shape[1] + 1), u_nom.new_zeros(0))
        problem = assemble(rows.Lg_h, rows.drift, clf_terms.Lg_V, clf_terms.Lf_V + clf_rate * clf_terms.V, u_nom,
                           p=self.p, G_box=empty_box[0], h_box=empty_box[1])
        P = np.diag(problem.P.cpu().numpy())
        for q, G, h in zip(*(t.cpu().numpy() for t in (problem.q, problem.G, problem.h)), strict=True):
            self.qps.append((P, q.copy(), np.asfortranarray(G), h.copy()))


def _run_once(cfg: ScenarioConfig, timer: closed_loop.StepTimer | None = None, **parts: Any) -> float:
    """Seconds per control step of one run's loop (``run_simulation`` makes ``steps + 1`` of them)."""
    sim = closed_loop.build_simulation(cfg, **parts)
    return closed_loop.run_simulation(sim, timer=timer).wall_time_s / (cfg.steps + 1)


def measure(cfg: ScenarioConfig, repeats: int, breakdown: bool = False, **parts: Any) -> dict[str, Any]:
    """``step_us``: the median over ``repeats`` runs (after a warm-up run) of the mean per-step wall time;
    with ``breakdown``, ``breakdown_us`` by section of one more, timed run. ``parts`` go to
    :func:`~aicbf_torch.sim.closed_loop.build_simulation` (a user network or barrier)."""
    _run_once(cfg.replace(T=min(cfg.T, 30 * cfg.dt)), **parts)
    out: dict[str, Any] = {"step_us": 1e6 * statistics.median(_run_once(cfg, **parts) for _ in range(repeats))}
    if breakdown:
        timer = closed_loop.StepTimer()
        _run_once(cfg, timer=timer, **parts)
        out["breakdown_us"] = {k: 1e6 * v / (cfg.steps + 1) for k, v in timer.totals.items()}
    return out


def replay_bare_piqp(qps: list[tuple[np.ndarray, ...]], options: dict[str, Any], repeats: int) -> float:
    """Median microseconds per QP of PIQP alone (``DenseSolver.setup`` + ``solve``) on the logged QPs.

    ``qps`` holds ``(P, q, G, h)`` per scenario-step, assembled by
    :func:`~aicbf_torch.control.problem.assemble` as the controller assembles them (no input box here).
    """
    import piqp

    m = qps[0][1].shape[0] - 1
    solver = piqp.DenseSolver()
    solver.settings.verbose = False
    for name, value in options.items():
        setattr(solver.settings, name, value)
    A0, b0 = np.zeros((0, m + 1)), np.zeros(0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for P, q, G, h in qps:
            solver.setup(P, q, A0, b0, G, None, h, None, None)
            solver.solve()
        times.append((time.perf_counter() - t0) / len(qps))
    return 1e6 * statistics.median(times)


def _load(name: str) -> Any:
    """``benchmarks/<name>.py`` loaded by path; ``ImportError`` when it or what it imports is missing."""
    from .data import shipped_file

    path = shipped_file("benchmarks", name) or BENCHMARKS / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"aicbf_benchmarks_{name}", path)
    if spec is None or spec.loader is None or not path.exists():
        raise ImportError(f"{path} not found (the package was built without its benchmarks)")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while it executes
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[spec.name]
        raise
    return module


def _reference(cfg: ScenarioConfig, steps: int, repeats: int) -> dict[str, Any]:
    """The numpy + cvxpy reference (``benchmarks/``), if importable; its agreement with the toolkit."""
    try:
        run_reference = _load("numpy_cvxpy_reference").run_reference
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


def _function_barrier(cfg: ScenarioConfig) -> Any:
    """The shipped position barrier ``|p - phat| - margin - r_min`` written as a one-pair function."""
    from .barriers import FunctionBarrier
    from .barriers.class_k import make_class_k

    ctl = cfg.controller_config()
    pos = list(ctl.position_indices)
    r_min = ctl.r_min

    def h(x: torch.Tensor, zhat: torch.Tensor, margin: torch.Tensor) -> torch.Tensor:
        d = x[pos] - zhat[pos]
        return torch.sqrt(d @ d + 1e-12) - margin - r_min

    return FunctionBarrier(h, relative_degree=2, alpha1=make_class_k(ctl.hocbf_class_k, ctl.hocbf_gain))


def _stages(cfg: ScenarioConfig, repeats: int, breakdown: bool = False, exported: bool = False,
            **parts: Any) -> dict[str, Any]:
    """Eager and compiled per-step costs of ``cfg``; the compiled one's compile time (cold, in this process);
    with ``exported`` the AOTInductor stage too (:func:`_exported_stage`)."""
    out = {"eager": measure(cfg.replace(compile=False), repeats, breakdown, **parts)}
    before = sum(compiling.compile_seconds().values())
    failed_before = compiling.compile_failures()
    compiled_cfg = cfg.replace(compile=True)
    t0 = time.perf_counter()
    _run_once(compiled_cfg.replace(T=5 * cfg.dt), **parts)
    first_run_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    _run_once(compiled_cfg.replace(T=5 * cfg.dt), **parts)
    second_run_s = time.perf_counter() - t0
    out["compiled"] = measure(compiled_cfg, repeats, breakdown, **parts)
    out["compiled"]["compile_s"] = sum(compiling.compile_seconds().values()) - before
    out["compiled"]["first_short_run_s"] = first_run_s
    out["compiled"]["second_short_run_s"] = second_run_s
    failed = {k: v for k, v in compiling.compile_failures().items() if k not in failed_before}
    if failed:
        out["compiled"]["fell_back_to_eager"] = failed
    if exported:
        out["exported"] = _exported_stage(cfg, repeats, breakdown, **parts)
    out["best"] = min([out["eager"]["step_us"], out["compiled"]["step_us"],
                       *([out["exported"]["steady_step_us"]] if "exported" in out else [])])
    return out


def _exported_stage(cfg: ScenarioConfig, repeats: int, breakdown: bool, **parts: Any) -> dict[str, Any]:
    """The per-step cost with ``compile_backend = "aoti"`` and what building costs: a first short run with an
    empty package cache (export and AOTInductor build, ``cold_run_s``) and a second one that reads the
    packages from disk (export and load, ``warm_run_s``), in a temporary cache folder. ``step_us`` includes the
    export and the load every run makes (a few seconds); ``steady_step_us`` leaves them out, as the JAX
    peer's times leave out its compile."""
    import tempfile

    from . import exporting

    exported_cfg = cfg.replace(compile=True, compile_backend="aoti")
    previous = os.environ.get(exporting.CACHE_ENV)
    with tempfile.TemporaryDirectory(prefix="aicbf-bench-aoti-") as folder:
        os.environ[exporting.CACHE_ENV] = folder
        try:
            short = exported_cfg.replace(T=5 * cfg.dt)
            seen = exporting.export_mark()
            t0 = time.perf_counter()
            _run_once(short, **parts)
            cold = time.perf_counter() - t0
            records = exporting.export_records(seen)
            t0 = time.perf_counter()
            _run_once(short, **parts)
            warm = time.perf_counter() - t0
            out = measure(exported_cfg, repeats, **parts)
            if breakdown:
                timer = closed_loop.StepTimer()
                seen = exporting.export_mark()
                _run_once(exported_cfg, timer=timer, **parts)
                for record in exporting.export_records(seen):  # the export and load, as in steady_step_us
                    section = "control" if record.name == "ControlHalf" else "integrate"
                    timer.totals[section] -= record.first_call_s
                out["breakdown_us"] = {k: 1e6 * v / (exported_cfg.steps + 1) for k, v in timer.totals.items()}
            steady = []
            for _ in range(repeats):
                seen = exporting.export_mark()
                per_step = _run_once(exported_cfg, **parts)
                first = sum(r.first_call_s for r in exporting.export_records(seen))
                steady.append(per_step - first / (exported_cfg.steps + 1))
            out["steady_step_us"] = 1e6 * statistics.median(steady)
        finally:
            if previous is None:
                os.environ.pop(exporting.CACHE_ENV, None)
            else:
                os.environ[exporting.CACHE_ENV] = previous
    out.update(cold_run_s=cold, warm_run_s=warm, export_s=sum(r.export_s for r in records),
               build_s=sum(r.build_s for r in records))
    failed = {r.name: r.failed for r in records if r.failed}
    if failed:
        out["fell_back_to_eager"] = failed
    return out


def plant_call_stages(cfg: ScenarioConfig, repeats: int = 300) -> dict[str, Any]:
    """Per-call cost of one integration step (the :class:`~aicbf_torch.sim.step.Plant` half) at ``cfg``'s
    shapes, called four ways: eager, ``torch.compile``, an AOTInductor package (``torch.export`` +
    ``aoti_compile_and_package``) called as a module, and the package's loader ``run`` on a flat list. The
    weights enter as inputs (``functional_call``), as they change every step. A stage that cannot be built
    here (e.g. no C++ compiler for AOTInductor) reports why instead of a time."""
    import tempfile

    from torch import nn

    from .sim.step import Plant

    sim = closed_loop.build_simulation(cfg)
    plant = Plant(sim.local, sim.external, sim.bank, cfg.integrator, cfg.dt)
    names = [k for k, _ in plant.named_parameters()]
    buffers = dict(plant.named_buffers())

    class WeightsAsInputs(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.plant = plant

        def forward(self, weights: list[torch.Tensor], *args: torch.Tensor) -> tuple[torch.Tensor, ...]:
            return torch.func.functional_call(self.plant, {**dict(zip(names, weights, strict=True)), **buffers}, args)

    x, z, zhat = sim.x0.clone(), sim.z0.clone(), sim.bank.zhat.clone()
    t = torch.zeros((), dtype=x.dtype, device=x.device)
    u = x.new_zeros(x.shape[0], sim.local.input_dim)
    args = ([p.detach() for _, p in plant.named_parameters()], x, z, zhat, u, t, sim.external(z, t),
            sim.bank.rates(zhat, z @ sim.bank.C.T))
    pure = WeightsAsInputs()
    out: dict[str, Any] = {"shapes": f"B={x.shape[0]}, N={z.shape[1]}"}

    def per_call(fn: Any, *call_args: Any) -> float:
        fn(*call_args)
        started = time.perf_counter()
        for _ in range(repeats):
            fn(*call_args)
        return 1e6 * (time.perf_counter() - started) / repeats

    with torch.no_grad():
        reference = pure(*args)
        out["eager_us"] = per_call(pure, *args)
        out["compiled_us"] = per_call(torch.compile(pure, dynamic=False, fullgraph=True), *args)
        try:
            started = time.perf_counter()
            program = torch.export.export(pure, args, strict=False)
            folder = tempfile.mkdtemp(prefix="aicbf-aoti-")
            path = torch._inductor.aoti_compile_and_package(program, package_path=os.path.join(folder, "plant.pt2"))
            out["aoti_build_s"] = time.perf_counter() - started
            loaded = torch._inductor.aoti_load_package(path)
            got = loaded(*args)
            diffs = [float((a - b).abs().max()) for a, b in zip(got, reference, strict=True)]
            out["aoti_max_abs_difference"] = max(diffs)
            out["aoti_package_us"] = per_call(loaded, *args)
            flat = [*args[0], *args[1:]]
            out["aoti_loader_run_us"] = per_call(loaded.loader.run, flat)
        except Exception as exc:  # noqa: BLE001 - a stage this machine cannot build is reported, not fatal
            out["aoti_error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return out


def run_bench(quick: bool = False, threads: int | None = 1, scale: float = 1.0, peer: bool = True,
              export: bool = True) -> dict[str, Any]:
    """Run every measurement (see the module docstring); ``quick`` and ``scale`` shorten the runs; ``peer``
    runs the JAX peer when it is installed; ``export`` the exported (AOTInductor) stages, whose cold builds
    take about a minute each."""
    if threads is not None:
        torch.set_num_threads(threads)
    started = time.perf_counter()
    s = (0.2 if quick else 1.0) * scale
    repeats = 1 if quick else 3

    def steps(n: int) -> int:
        return max(2, int(n * s))

    out: dict[str, Any] = {"command": "aicbf bench" + (" --quick" if quick else ""), "machine": machine_info(),
                           "scenario": SCENARIO}
    base = get_scenario(SCENARIO)
    dt = base.dt
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg1 = base.replace(T=steps(400) * dt)
        out["b1"] = _stages(cfg1, repeats, breakdown=True, exported=export)
        ctl_cfg = cfg1.controller_config()
        log = _QPLog(ctl_cfg.p)
        _run_once(cfg1, timer=log)
        options = {**DEFAULT_SOLVER_OPTIONS["piqp"], **ctl_cfg.solver_options}
        out["bare_piqp_us"] = replay_bare_piqp(log.qps, options, repeats=max(3, repeats))
        out["bare_piqp_method"] = (
            "piqp.DenseSolver (piqp's Python API): setup(P, c, A, b, G, None, h_u) + solve() per QP on one "
            "reused solver object, matrices prebuilt, toolkit tolerances; median over repeats of the mean per QP"
        )
        B = 1024
        cfgb = base.replace(T=steps(20) * dt, batch=B, batch_jitter=0.05).with_overrides({"controller.solver": "auto"})
        b1024 = _stages(cfgb, repeats, exported=export)
        solver = closed_loop.build_simulation(cfgb.replace(T=cfgb.dt)).controller.qp.backend(B)
        out["b1024"] = {**b1024, "per_scenario_us": b1024["best"] / B, "solver": solver}
        cfgn = get_scenario("random-64", seed=0).replace(T=steps(200) * dt)
        out["n64"] = _stages(cfgn, repeats, exported=export)
        mlp = base.with_overrides({"observer.network": "mlp"}).replace(T=steps(200) * dt)
        out["mlp"] = _stages(mlp, repeats)
        fb_cfg = base.replace(T=steps(200) * dt)
        out["function_barrier"] = _stages(fb_cfg, repeats, barrier=_function_barrier(fb_cfg))
        out["shipped_same_length"] = _stages(fb_cfg, repeats)
        out["plant_call"] = plant_call_stages(cfg1)
        out["numpy_cvxpy_reference"] = _reference(get_scenario("paper"), steps(100), repeats)
    out["jax_peer"] = _peer(quick, repeats) if peer else {"skipped": "--no-peer"}
    jax = out["jax_peer"]
    b1 = out["b1"]["best"]

    def over(value: float, key: str) -> float | None:
        return value / jax[key] if key in jax else None

    shipped = out["shipped_same_length"]["best"]
    ratios = {
        "b1_over_jax_scan": over(b1, "b1_scan_us"),
        "b1024_over_jax_vmap": over(out["b1024"]["per_scenario_us"], "b1024_per_scenario_us"),
        "n64_over_jax": over(out["n64"]["best"], "n64_b1_us"),
        "mlp_over_shipped": out["mlp"]["best"] / shipped,
        "function_barrier_over_shipped": out["function_barrier"]["best"] / shipped,
    }
    out["ratios"] = {**ratios, "b1_over_jax_loop": over(b1, "b1_loop_us"),
                     "b1_over_bare_piqp": b1 / out["bare_piqp_us"],
                     "eager_over_compiled_b1": out["b1"]["eager"]["step_us"] / out["b1"]["compiled"]["step_us"],
                     **({"eager_over_exported_b1":
                         out["b1"]["eager"]["step_us"] / out["b1"]["exported"]["steady_step_us"]}
                        if "exported" in out["b1"] else {})}
    out["targets"] = {
        k: {"target": f"{op} {v}", "measured": ratios[k],
            "met": None if ratios[k] is None else (ratios[k] <= v if op == "<=" else ratios[k] >= v)}
        for k, (op, v) in TARGETS.items()
    }
    out["bench_wall_s"] = time.perf_counter() - started
    return out


def _peer(quick: bool, repeats: int) -> dict[str, Any]:
    """The JAX peer's timings (:func:`benchmarks.jax_peer.run_peer`), or why they are missing."""
    try:
        module = _load("jax_peer")
    except ImportError as exc:
        return {"error": f"JAX peer unavailable ({exc}); pip install 'aicbf-torch[peers]'"}
    if quick:
        return module.run_peer(1, T=0.5, batch=64, batch_T=0.2)
    return module.run_peer(repeats, T=10.0, batch=1024, batch_T=2.0)


def _format(result: dict[str, Any]) -> str:
    m = result["machine"]
    lines = [f"machine: {m['cpu_model']}, {m['cores']} cores, torch threads {m['torch_threads']}; {result['scenario']}"]

    def stage(name: str, r: dict[str, Any], unit: float = 1.0) -> str:
        e, c = r["eager"], r["compiled"]
        text = (f"{name}: eager {e['step_us'] / unit:.1f} us, compiled {c['step_us'] / unit:.1f} us "
                f"(compile {c['compile_s']:.1f} s cold, second run {c['second_short_run_s']:.2f} s)")
        text += f" [fell back to eager: {c['fell_back_to_eager']}]" if "fell_back_to_eager" in c else ""
        x = r.get("exported")
        if x is not None:
            text += (f", exported {x['steady_step_us'] / unit:.1f} us ({x['step_us'] / unit:.1f} with the export "
                     f"of each run; AOTInductor: cold run {x['cold_run_s']:.1f} s, "
                     f"of which export {x['export_s']:.1f} s and build {x['build_s']:.1f} s; "
                     f"warm run {x['warm_run_s']:.1f} s)")
            text += f" [fell back to eager: {x['fell_back_to_eager']}]" if "fell_back_to_eager" in x else ""
        return text

    lines.append(stage("B=1 per step", result["b1"]))
    for label, key in (("eager", "eager"), ("compiled", "compiled"), ("exported", "exported")):
        parts = result["b1"].get(key, {}).get("breakdown_us", {})
        lines.append(f"  {label} breakdown: " + ", ".join(f"{k} {v:.0f}" for k, v in parts.items()) + " (us)")
    lines.append(f"  bare PIQP {result['bare_piqp_us']:.1f} us/QP")
    pc = result.get("plant_call")
    if pc:
        aoti = (f"AOTInductor package {pc['aoti_package_us']:.0f}, loader run {pc['aoti_loader_run_us']:.0f} "
                f"(build {pc['aoti_build_s']:.0f} s)" if "aoti_package_us" in pc else pc.get("aoti_error", ""))
        lines.append(f"  plant half per call: eager {pc['eager_us']:.0f}, compiled {pc['compiled_us']:.0f}, "
                     f"{aoti} (us)")
    lines.append(stage("B=1024 per scenario-step", result["b1024"], unit=1024))
    lines.append(stage("N=64, B=1 per step", result["n64"]))
    lines.append(stage("MLP observer per step", result["mlp"]))
    lines.append(stage("FunctionBarrier per step", result["function_barrier"]))
    lines.append(stage("shipped (same length) per step", result["shipped_same_length"]))
    jax = result["jax_peer"]
    if "b1_scan_us" in jax:
        lines.append(f"JAX peer: scan {jax['b1_scan_us']:.1f} us/step (compile {jax['b1_scan_compile_s']:.1f} s), "
                     f"jitted step in a loop {jax['b1_loop_us']:.1f}, B={jax['b1024_batch']} "
                     f"{jax['b1024_per_scenario_us']:.2f} us/scenario-step, N=64 {jax['n64_b1_us']:.1f} us; "
                     f"agreement |x_jax - x_torch| <= {jax['agreement_x_max_abs']:.2g}")
    else:
        lines.append(f"JAX peer: {jax.get('error') or jax.get('skipped')}")
    ref = result["numpy_cvxpy_reference"]
    if "rebuild_step_us" in ref:
        lines.append(f"numpy+cvxpy: {ref['rebuild_step_us']:.0f} us/step (rebuilt), "
                     f"{ref['parametrised_step_us']:.0f} us/step (parametrised)")
    for k, t in result["targets"].items():
        measured = "n/a" if t["measured"] is None else f"{t['measured']:.3g}"
        status = "n/a" if t["met"] is None else ("met" if t["met"] else "not met")
        lines.append(f"{k}: {measured} (target {t['target']}, {status})")
    lines.append(f"bench took {result['bench_wall_s']:.0f} s")
    return "\n".join(lines)


def bench_main(args: argparse.Namespace) -> int:
    """Run ``aicbf bench`` with its parsed arguments (:func:`~aicbf_torch.bench_cli.add_bench_command`)."""
    result = run_bench(quick=args.quick, threads=args.threads, scale=args.scale, peer=not args.no_peer,
                       export=not args.no_export)
    text = json.dumps(result, indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    print(_format(result))
    if args.out:
        print(f"wrote {args.out}")
    return 0


__all__ = ["TARGETS", "add_bench_command", "bench_main", "machine_info", "measure", "replay_bare_piqp", "run_bench"]
