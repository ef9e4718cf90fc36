"""How much ``torch.compile`` saves on the closed-loop step: the experiment behind docs/performance.md.

The compiled step is not part of the toolkit. To repeat the measurement, on a clone of main::

    git apply benchmarks/torch_compile_experiment.patch
    python3 benchmarks/torch_compile_probe.py

The patch splits the step at the QP into two halves (``ClosedLoopStep.before_qp`` and
``after_qp``), lets them trace without graph breaks (checks skipped under the tracer and done once
after the first half, eager caches bypassed) and adds ``ScenarioConfig.compile_step``. The probe
measures, in one process on the ``paper`` scenario with one torch thread: the cold compile (fresh
inductor cache), the per-run re-trace with a warm cache, the steady per-step cost eager and
compiled (Python and C++ wrapper), and the agreement of the trajectories.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import tempfile
import time
import warnings

import torch

from aicbf_torch.scenarios import get_scenario
from aicbf_torch.scenarios.config import ScenarioConfig
from aicbf_torch.sim import closed_loop


def _run(cfg: ScenarioConfig) -> tuple[float, closed_loop.SimulationResult]:
    started = time.perf_counter()
    result = closed_loop.simulate(cfg)
    return time.perf_counter() - started, result


def _steady_us(base: ScenarioConfig, short: float = 1.0, long: float = 6.0) -> float:
    """Per-step cost without start-up: the difference of a long and a short run over their step difference."""
    a = _run(dataclasses.replace(base, T=short))[1].wall_time_s
    b = _run(dataclasses.replace(base, T=long))[1].wall_time_s
    steps = dataclasses.replace(base, T=long).steps - dataclasses.replace(base, T=short).steps
    return (b - a) / steps * 1e6


def main() -> int:
    if "compile_step" not in {f.name for f in dataclasses.fields(ScenarioConfig)}:
        print("this probe needs the experiment's patch: git apply benchmarks/torch_compile_experiment.patch",
              file=sys.stderr)
        return 2
    from aicbf_torch.sim import compiled

    warnings.simplefilter("ignore")
    torch.set_num_threads(1)
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="aicbf-inductor-")
    base = get_scenario("paper")
    out: dict = {"torch": torch.__version__, "load_average": list(os.getloadavg())}
    out["eager_us_per_step"] = _steady_us(base)
    on = dataclasses.replace(base, compile_step=True)
    out["cold_compile_run_s"] = _run(dataclasses.replace(on, T=1.0))[0]
    out["warm_cache_run_s_T1"] = _run(dataclasses.replace(on, T=1.0))[0]
    out["compiled_us_per_step"] = _steady_us(on)
    compiled.COMPILE_OPTIONS = {"options": {"cpp_wrapper": True}}
    out["first_run_s_cpp_wrapper_same_cache"] = _run(dataclasses.replace(on, T=1.0))[0]
    out["compiled_us_per_step_cpp_wrapper"] = _steady_us(on)
    out["eager_us_per_step_again"] = _steady_us(base)
    _, eager = _run(dataclasses.replace(base, T=3.0))
    _, comp = _run(dataclasses.replace(on, T=3.0))
    out["max_abs_difference_T3"] = {
        k: float((getattr(eager.record, k) - getattr(comp.record, k)).abs().max())
        for k in ("x", "zhat", "u", "delta", "h_est", "weight_norm")
    }
    sim = closed_loop.build_simulation(dataclasses.replace(base, T=0.05))
    closed_loop.run_simulation(sim)
    metrics = closed_loop.RunningMetrics(1, base.n_agents, like=sim.x0, safety_radius=base.safety_radius)
    step = closed_loop.ClosedLoopStep(sim, metrics)
    with torch.no_grad():
        out["graph_breaks_before_qp"] = compiled.graph_breaks(step, sim.x0.clone(), sim.z0.clone(), 0.01)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
