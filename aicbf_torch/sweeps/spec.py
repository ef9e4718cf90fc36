"""Sweep files: parse a TOML sweep, validate every configuration up front, expand it into runs.

A sweep file has three tables (see ``notebooks/sweeps/*.toml`` and :func:`load_sweep`)::

    [sweep]
    name = "activation-width"      # optional, default: the file name
    scenario = "paper"             # a name of `aicbf list`
    method = "grid"                # "grid" (every combination) or "random" (samples)
    seeds = [0, 1]                 # each configuration runs once per seed (key "seed")

    [base]                         # dotted settings applied to every run
    T = 2.0

    [axes]                         # the swept settings: short names or dotted keys
    activation = ["tanh", "sin"]
    width = [16, 32]

Every configuration is built (its :class:`~aicbf_torch.scenarios.ScenarioConfig` and a dry
:func:`~aicbf_torch.sim.closed_loop.build_simulation`) before anything runs, so a bad key or
value is refused with :class:`~aicbf_torch.exceptions.SweepError` naming it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import random
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..exceptions import AicbfError, SweepError
from ..scenarios import ScenarioConfig, get_scenario

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    tomllib = None  # type: ignore[assignment]

AXIS_KEYS: dict[str, str] = {
    "feature_map": "observer.network",
    "network": "observer.network",
    "activation": "observer.activation",
    "depth": "observer.depth",
    "width": "observer.width",
    "feature_scale": "observer.feature_scale",
    "law": "law.name",
    "alpha": "law.alpha",
    "max_iters": "law.max_iters",
    "inner_iters": "law.max_iters",
    "delta_th": "law.delta_th",
    "rho": "law.rho",
    "derivative": "law.derivative",
    "gamma": "controller.gamma",
    "mode": "mode",
    "seed": "seed",
    "T": "T",
}
"""Short axis names and the dotted setting each one sets; any other dotted key works as is."""

SWEEP_KEYS: dict[str, str] = {
    "name": "the sweep's name (default: the file name)",
    "scenario": "the base scenario, a name of `aicbf list` (required)",
    "method": '"grid" (every combination, default) or "random"',
    "samples": "random: the number of sampled configurations",
    "sample_seed": "random: the sampler's seed (default 0)",
    "seeds": "a list of seeds; every configuration runs once per seed",
    "skip_invalid": "drop invalid axis combinations with a warning instead of refusing the file (default false)",
    "tensorboard": "write TensorBoard scalars + hparams per run under DIR/tb/<settings, e.g. alpha=0.5,seed=0> "
                   "(default true)",
    "checkpoints": "save every trained observer bank to DIR/checkpoints/<run_id>.safetensors (default false)",
    "converge_threshold": "estimation error below which a run counts as converged (default 0.1)",
    "converge_on": '"position" (default) or "full_state": the error time_to_converge uses',
}
METHODS = ("grid", "random")
CONVERGE_ON = ("position", "full_state")
RANGE_KEYS = ("low", "high", "log", "integer")


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: its stable id, axis values and the dotted overrides of the base scenario.

    ``params`` maps the axis names of the sweep file (plus ``seed``) to this run's values;
    ``overrides`` holds the ``[base]`` settings and the axis values as dotted keys.
    """

    index: int
    run_id: str
    params: dict[str, Any]
    overrides: dict[str, Any]


MONTECARLO_KEYS: dict[str, str] = {
    "family": "a seeded scenario family (`aicbf list`: random, random-N, maneuver, ...; required)",
    "seeds": 'the seeds of the family, "A:B" (A to B - 1) or a list; each configuration runs every one (required)',
    "modes": 'the modes each configuration runs in, e.g. ["raicbf", "aicbf"] (required)',
    "T": "the duration of every run [s] (default: the family's Monte Carlo default)",
}
"""The keys of a sweep file's ``[montecarlo]`` table: the closed-loop ablation's family, seeds and modes."""


@dataclass(frozen=True)
class MonteCarloSpec:
    """What a closed-loop ablation runs each configuration on: ``family`` at every seed in every mode.

    Attributes:
        family: a seeded family (``random``, ``random-N``, ``maneuver``, each also ``/full-output``).
        seeds: the family's seeds, each a distinct scenario.
        modes: the modes every configuration runs in (``raicbf``, ``aicbf``, ``raicbf:kalman``, ...).
        T: the duration of every run [s].
    """

    family: str
    seeds: list[int]
    modes: list[str]
    T: float


@dataclass
class Sweep:
    """A validated sweep: the settings of ``[sweep]`` and the expanded list of runs.

    ``axes`` maps each axis name (as written in the file) to its dotted key; ``runs`` is in a
    fixed order (grid: file order of the axes, seeds innermost). With a ``[montecarlo]`` table
    (``montecarlo``) every run is one configuration, run as a batched Monte Carlo of the family's seeds.
    """

    name: str
    scenario: str
    method: str
    base: dict[str, Any]
    axes: dict[str, str]
    seeds: list[int]
    runs: list[RunSpec]
    tensorboard: bool = True
    checkpoints: bool = False
    converge_threshold: float = 0.1
    converge_on: str = "position"
    source: str = ""
    dropped: list[dict[str, Any]] = field(default_factory=list)
    montecarlo: MonteCarloSpec | None = None

    @property
    def axis_names(self) -> list[str]:
        """The axis names including ``seed`` (last), the columns of the results."""
        names = [a for a in self.axes if a != "seed"]
        return names + ["seed"]

    def config(self, run: RunSpec) -> ScenarioConfig:
        """The :class:`ScenarioConfig` of ``run``."""
        return get_scenario(self.scenario, **run.overrides)

    def analysis(self) -> dict[str, Any]:
        """The settings that shape a row's metrics (part of every run id)."""
        return {"converge_threshold": self.converge_threshold, "converge_on": self.converge_on}

    def describe(self) -> dict[str, Any]:
        """A JSON-able description of the sweep (written to ``DIR/sweep.json``)."""
        return {
            "name": self.name,
            "scenario": self.scenario,
            "method": self.method,
            "base": self.base,
            "axes": self.axes,
            "seeds": self.seeds,
            "tensorboard": self.tensorboard,
            "checkpoints": self.checkpoints,
            "converge_threshold": self.converge_threshold,
            "converge_on": self.converge_on,
            "source": self.source,
            "runs": [dataclasses.asdict(r) for r in self.runs],
            "dropped": self.dropped,
            "montecarlo": None if self.montecarlo is None else dataclasses.asdict(self.montecarlo),
        }


_NEWER_DEFAULTS = (
    (None, "compile_backend", "inductor"),
    ("observer", "options", {}),
    ("law", "options", {}),
    ("controller", "barrier_options", {}),
    ("law", "max_step_gain", 1.0),
)
"""Settings added after the first sweeps, left out of :func:`config_hash` at their defaults."""


def config_hash(cfg: ScenarioConfig, analysis: Mapping[str, Any] | None = None) -> str:
    """A stable 16-hex-digit id of a configuration: SHA-256 of its canonical JSON (and ``analysis``)."""
    config = cfg.to_dict()
    for section, key, default in _NEWER_DEFAULTS:  # settings added later leave the ids of older runs as they were
        where = config if section is None else config.get(section, {})
        if key in where and where[key] == default:
            del where[key]
    doc = {"config": config, "analysis": dict(analysis or {})}
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _where(source: str) -> str:
    return f"sweep file {source}: " if source else "sweep: "


def _coerce(cfg: ScenarioConfig, dotted: str, value: Any, name: str, where: str) -> Any:
    """``value`` coerced to the declared type of setting ``dotted`` (:meth:`ScenarioConfig.coerced`)."""
    try:
        return cfg.coerced(dotted, value)
    except AicbfError as exc:
        raise SweepError(f"{where}{name} = {value!r}: {exc}") from exc


def _apply(cfg: ScenarioConfig, overrides: dict[str, Any], name: str, where: str) -> ScenarioConfig:
    try:
        return cfg.with_overrides(overrides)
    except AicbfError as exc:
        raise SweepError(f"{where}{name}: {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise SweepError(f"{where}{name}: invalid value ({exc})") from exc


def dry_build(cfg: ScenarioConfig) -> None:
    """Build every part of ``cfg``'s run without running it; raises what the build raises."""
    from ..resources import check_resources
    from ..sim.closed_loop import build_simulation

    check_resources(cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg.observer.network_options()
        build_simulation(cfg)


def _build_problem(cfg: ScenarioConfig) -> str | None:
    try:
        dry_build(cfg)
    except AicbfError as exc:
        return str(exc)
    except (TypeError, ValueError, KeyError, IndexError, RuntimeError, AttributeError) as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def check_runs(sweep: Sweep) -> list[str]:
    """Build every run of ``sweep`` (its own seed included) as :func:`dry_build` does; the problems found.

    Each problem reads ``run INDEX (RUN_ID) {params}: message``; an empty list means every run builds.
    """
    problems = []
    for run in sweep.runs:
        try:
            cfg = sweep.config(run)
        except AicbfError as exc:
            problems.append(f"run {run.index} ({run.run_id}) {_fmt(run.params)}: {exc}")
            continue
        problem = _build_problem(cfg)
        if problem is not None:
            problems.append(f"run {run.index} ({run.run_id}) {_fmt(run.params)}: {problem}")
    return problems


def _axis_values(name: str, raw: Any, method: str, where: str) -> list[Any] | dict[str, Any]:
    if isinstance(raw, list):
        if not raw:
            raise SweepError(f"{where}axes.{name} is empty; give at least one value")
        if len({json.dumps(v, sort_keys=True, default=str) for v in raw}) != len(raw):
            raise SweepError(f"{where}axes.{name} = {raw!r} repeats a value; list each value once")
        return raw
    if isinstance(raw, dict):
        if method != "random":
            raise SweepError(
                f"{where}axes.{name} is a range {raw!r}; ranges need method = \"random\" — list the values "
                "for a grid, e.g. [1.0, 2.0]"
            )
        unknown = set(raw) - set(RANGE_KEYS)
        if unknown or "low" not in raw or "high" not in raw:
            raise SweepError(
                f"{where}axes.{name} = {raw!r}: a range is {{low = ..., high = ..., log = false, integer = false}}"
                + (f"; unknown keys {sorted(unknown)}" if unknown else "")
            )
        low, high = raw["low"], raw["high"]
        if (not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (low, high))
                or not low < high):
            raise SweepError(f"{where}axes.{name}: low and high must be finite numbers with low < high, got {low!r}, "
                             f"{high!r}")
        for key in ("log", "integer"):
            if not isinstance(raw.get(key, False), bool):
                raise SweepError(f"{where}axes.{name}.{key} = {raw[key]!r}; write true or false")
        if raw.get("log", False) and low <= 0:
            raise SweepError(f"{where}axes.{name}: a log range needs low > 0, got {low!r}")
        return dict(raw)
    raise SweepError(f"{where}axes.{name} = {raw!r}: give a list of values, e.g. {name} = [1, 2]")


def _sample(spec: list[Any] | dict[str, Any], rng: random.Random) -> Any:
    if isinstance(spec, list):
        return spec[rng.randrange(len(spec))]
    low, high = float(spec["low"]), float(spec["high"])
    if spec.get("log", False):
        value = math.exp(rng.uniform(math.log(low), math.log(high)))
    else:
        value = rng.uniform(low, high)
    if spec.get("integer", False):
        return int(round(value))
    return float(f"{value:.6g}")


def _check_table(table: Any, name: str, where: str) -> dict[str, Any]:
    if table is None:
        return {}
    if not isinstance(table, dict):
        raise SweepError(f"{where}[{name}] must be a table, got {table!r}")
    return table


def parse_sweep(data: Mapping[str, Any], source: str = "", base_overrides: Mapping[str, Any] | None = None,
                *, report_all: bool = False, montecarlo: Mapping[str, Any] | None = None) -> Sweep:
    """Validate the parsed sweep file ``data`` and expand it into runs.

    Args:
        data: the TOML document as a dict (tables ``sweep``, ``base``, ``axes``).
        source: the file name used in messages and as the default sweep name.
        base_overrides: dotted settings applied after ``[base]`` (e.g. ``{"T": 1.0}`` for a quick run).
        report_all: go on past an invalid axis value or configuration and raise one error listing all
            of them (what ``aicbf ablate --dry-run`` reports) instead of stopping at the first.
        montecarlo: keys of a ``[montecarlo]`` table (:data:`MONTECARLO_KEYS`) set on top of the file's (what
            ``aicbf ablate --family/--seeds/--modes`` pass): the sweep becomes a closed-loop ablation.

    Raises:
        SweepError: an unknown table or key, a bad value, or an invalid combination (unless
            ``skip_invalid = true``); the message names the key and the fix.
    """
    where = _where(source)
    if not isinstance(data, Mapping):
        raise SweepError(f"{where}a sweep is a table with [sweep], [base] and [axes], got {type(data).__name__}")
    problems: list[str] = []
    unknown_tables = set(data) - {"sweep", "base", "axes", "montecarlo"}
    if unknown_tables:
        raise SweepError(
            f"{where}unknown table(s) {sorted(unknown_tables)}; a sweep file has [sweep], [base] and [axes] (and "
            "[montecarlo] for a closed-loop ablation over a family)"
        )
    settings = dict(_check_table(data.get("sweep"), "sweep", where))
    base = dict(_check_table(data.get("base"), "base", where))
    base.update(base_overrides or {})
    mc_table = dict(_check_table(data.get("montecarlo"), "montecarlo", where))
    flags = {k: v for k, v in (montecarlo or {}).items() if v is not None}
    montecarlo = None
    if mc_table or flags:
        if flags and not mc_table:
            # a plain sweep judged over a family from the command line: the family's seeds and scenarios replace the
            # file's, and a [base] duration becomes the Monte Carlo's
            moved = [f"sweep.seeds = {settings.pop('seeds')}" if "seeds" in settings else "",
                     f"sweep.scenario = {settings.pop('scenario')!r}" if "scenario" in settings else ""]
            notes = [f"{' and '.join(m for m in moved if m)} give way to the family's scenarios"] if any(moved) else []
            if "T" in base and "T" not in flags:
                flags["T"] = base["T"]
            if "T" in base:
                notes.append(f"[base] T = {base.pop('T')} becomes the Monte Carlo's T")
            if notes:
                warnings.warn(f"{where}judged over the family {flags.get('family')!r}: {'; '.join(notes)}",
                              stacklevel=2)
        mc_table.update(flags)
        montecarlo = _montecarlo_spec(mc_table, where)
        if "seeds" in settings:
            raise SweepError(f"{where}sweep.seeds and montecarlo.seeds both give seeds; a closed-loop ablation runs "
                             "the family's seeds of [montecarlo]: remove sweep.seeds")
        if settings.setdefault("scenario", montecarlo.family) != montecarlo.family:
            raise SweepError(f"{where}sweep.scenario = {settings['scenario']!r} but montecarlo.family = "
                             f"{montecarlo.family!r}: a closed-loop ablation runs the family; remove sweep.scenario")
    raw_axes = _check_table(data.get("axes"), "axes", where)
    unknown = set(settings) - set(SWEEP_KEYS)
    if unknown:
        raise SweepError(
            f"{where}unknown key(s) sweep.{', sweep.'.join(sorted(unknown))}; valid keys: {', '.join(SWEEP_KEYS)} "
            "(see aicbf_torch.sweeps.spec.SWEEP_KEYS)"
        )

    scenario = settings.get("scenario")
    if not isinstance(scenario, str):
        raise SweepError(f'{where}sweep.scenario is required: the base scenario name, e.g. scenario = "paper"')
    try:
        base_cfg = get_scenario(scenario)
    except AicbfError as exc:
        raise SweepError(f"{where}sweep.scenario = {scenario!r}: {exc}") from exc
    if montecarlo is None and getattr(base_cfg, "swarm", None) is not None:
        raise SweepError(f"{where}sweep.scenario = {scenario!r} is a swarm: a plain sweep measures one agent's "
                         "estimates of its external agents; judge a swarm's configurations in closed loop with a "
                         f"[montecarlo] table (family = {scenario!r}, seeds = \"0:20\", modes = [\"raicbf\"])")

    method = settings.get("method", "grid")
    if method not in METHODS:
        raise SweepError(f"{where}sweep.method = {method!r}; use one of {', '.join(METHODS)}")
    for key in ("skip_invalid", "tensorboard", "checkpoints"):
        if key in settings and not isinstance(settings[key], bool):
            raise SweepError(f"{where}sweep.{key} = {settings[key]!r}; write true or false")
    converge_on = settings.get("converge_on", "position")
    if converge_on not in CONVERGE_ON:
        raise SweepError(f"{where}sweep.converge_on = {converge_on!r}; use one of {', '.join(CONVERGE_ON)}")
    threshold = settings.get("converge_threshold", 0.1)
    if (isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not threshold > 0
            or not math.isfinite(threshold)):
        raise SweepError(f"{where}sweep.converge_threshold = {threshold!r}; give a number > 0, e.g. 0.1")
    if method == "random":
        samples = settings.get("samples")
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise SweepError(f"{where}sweep.samples = {samples!r}; method = \"random\" needs samples = N (N >= 1)")
    elif "samples" in settings or "sample_seed" in settings:
        raise SweepError(f'{where}sweep.samples / sweep.sample_seed apply to method = "random"; remove them for a grid')
    sample_seed = settings.get("sample_seed", 0)
    if isinstance(sample_seed, bool) or not isinstance(sample_seed, int):
        raise SweepError(f"{where}sweep.sample_seed = {sample_seed!r}; give an integer")

    # [base]: the settings together, as --set takes them (keys that change together, such as the agents' starts
    # and goals, are consistent only together)
    for key in base:
        if key in AXIS_KEYS and AXIS_KEYS[key] != key:
            raise SweepError(f"{where}base.{key}: write the dotted key {AXIS_KEYS[key]!r} in [base]")
    for key, value in list(base.items()):  # each key's name and type alone
        base[key] = _coerce(base_cfg, key, value, f"base.{key}", where)
    base_cfg = _apply(base_cfg, base, "[base]", where)

    # [axes]
    axes: dict[str, str] = {}
    specs: dict[str, list[Any] | dict[str, Any]] = {}
    for name, raw in raw_axes.items():
        dotted = AXIS_KEYS.get(name, name)
        if "." not in dotted and dotted not in {f.name for f in dataclasses.fields(ScenarioConfig)}:
            raise SweepError(
                f"{where}axes.{name} is not a known axis; use one of {', '.join(AXIS_KEYS)} or a dotted setting "
                "such as observer.width"
            )
        if dotted in axes.values():
            other = next(a for a, d in axes.items() if d == dotted)
            raise SweepError(f"{where}axes.{name} and axes.{other} both set {dotted}; keep one")
        if dotted in base:
            raise SweepError(f"{where}axes.{name} sets {dotted}, which [base] fixes too; remove it from one of them")
        spec = _axis_values(name, raw, method, where)
        if isinstance(spec, list):
            good = []
            for v in spec:
                try:
                    _apply(base_cfg, {dotted: v}, f"axes.{name} = {v!r}", where)
                    v = _coerce(base_cfg, dotted, v, f"axes.{name}", where)
                except SweepError as exc:
                    if not report_all:
                        raise
                    problems.append(str(exc).removeprefix(where))
                    continue
                good.append(v)
            spec = good
            if not spec:
                continue
        else:
            low = _coerce(base_cfg, dotted, spec["low"], f"axes.{name}.low", where)
            _apply(base_cfg, {dotted: low}, f"axes.{name}", where)
        axes[name] = dotted
        specs[name] = spec

    if montecarlo is not None:
        from ..montecarlo.runner import RESERVED

        reserved = sorted(set(RESERVED) & ({*axes.values()} | set(base)))
        if reserved:
            raise SweepError(f"{where}{', '.join(reserved)} set by [base] or [axes]: a closed-loop ablation sets "
                             "them itself (the seeds, modes and T of [montecarlo]; every mode runs, so drop a mode "
                             "axis and list its values in montecarlo.modes or --modes)")
    seeds = settings.get("seeds")
    if "seed" in axes or any(d == "seed" for d in axes.values()):
        if seeds is not None:
            raise SweepError(f"{where}sweep.seeds and axes.seed both give seeds; keep one")
        seed_axis = next(a for a, d in axes.items() if d == "seed")
        if not isinstance(specs[seed_axis], list):
            raise SweepError(f"{where}axes.{seed_axis}: list the seeds, e.g. [0, 1, 2]")
        seeds = specs.pop(seed_axis)
        del axes[seed_axis]
    if seeds is None:
        seeds = [base_cfg.seed]
    if (not isinstance(seeds, list) or not seeds
            or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds) or len(set(seeds)) != len(seeds)):
        raise SweepError(f"{where}sweep.seeds = {seeds!r}; give distinct integers, e.g. seeds = [0, 1]")

    if montecarlo is None and len(seeds) > 1:
        from ..scenarios.families import parse_family

        if parse_family(scenario) is None:
            warnings.warn(
                f"{where}sweep.seeds = {seeds}: scenario {scenario!r} is fixed (its geometry does not depend on the "
                "seed), so its runs differ by seed only where a setting draws from it; for distinct scenarios name "
                "a family in a [montecarlo] table (a closed-loop ablation, docs/sweeps.md)",
                stacklevel=2,
            )
    skip_invalid = settings.get("skip_invalid", False)
    combos = _combinations(specs, method, settings.get("samples", 0), sample_seed)
    valid_combos: list[dict[str, Any]] = []
    dropped: list[dict[str, Any]] = []
    for combo in combos:
        overrides = {axes[a]: v for a, v in combo.items()}
        cfg = _apply(base_cfg, overrides, f"axes {combo}", where)
        problem = _build_problem(cfg)
        if problem is None:
            valid_combos.append(combo)
            continue
        if skip_invalid:
            dropped.append(dict(combo, reason=problem))
            continue
        culprit = _culprit(base_cfg, axes, combo)
        if report_all:
            problems.append(f"the configuration {_fmt(combo)} is invalid{culprit}: {problem}")
            continue
        raise SweepError(
            f"{where}the configuration {_fmt(combo)} is invalid{culprit}: {problem}. Fix or remove the value, "
            "narrow the axes so the combination is not generated, or set skip_invalid = true in [sweep] to drop "
            "such combinations"
        )
    if problems:
        raise SweepError(
            f"{where}{len(problems)} problem(s): " + "; ".join(f"({i}) {p}" for i, p in enumerate(problems, 1))
            + ". Fix or remove these values, or set skip_invalid = true in [sweep] to drop invalid combinations"
        )
    if dropped:
        warnings.warn(
            f"{where}{len(dropped)} invalid axis combination(s) dropped (skip_invalid = true), e.g. "
            f"{_fmt({k: v for k, v in dropped[0].items() if k != 'reason'})}: {dropped[0]['reason']}",
            stacklevel=2,
        )
    if not valid_combos:
        raise SweepError(f"{where}no valid configuration is left; check the axes")

    analysis = {"converge_threshold": float(threshold), "converge_on": converge_on}
    runs: list[RunSpec] = []
    seen: set[str] = set()
    for combo in valid_combos:
        for seed in seeds:
            overrides = dict(base)
            overrides.update({axes[a]: v for a, v in combo.items()})
            overrides["seed"] = seed
            cfg = _apply(base_cfg, overrides, f"axes {combo} seed {seed}", where)
            run_id = config_hash(cfg, analysis)
            if run_id in seen:
                continue
            seen.add(run_id)
            runs.append(RunSpec(index=len(runs), run_id=run_id, params=dict(combo, seed=seed), overrides=overrides))
    name = settings.get("name", Path(source).stem if source else "sweep")
    if not isinstance(name, str) or not name:
        raise SweepError(f"{where}sweep.name = {name!r}; give a non-empty string")
    return Sweep(
        name=name,
        scenario=scenario,
        method=method,
        base=base,
        axes=axes,
        seeds=list(seeds),
        runs=runs,
        tensorboard=settings.get("tensorboard", True),
        checkpoints=settings.get("checkpoints", False),
        converge_threshold=float(threshold),
        converge_on=converge_on,
        source=source,
        dropped=dropped,
        montecarlo=montecarlo,
    )


def _montecarlo_spec(table: dict[str, Any], where: str) -> MonteCarloSpec:
    """The validated ``[montecarlo]`` table (:data:`MONTECARLO_KEYS`)."""
    unknown = set(table) - set(MONTECARLO_KEYS)
    if unknown:
        raise SweepError(f"{where}unknown key(s) montecarlo.{', montecarlo.'.join(sorted(unknown))}; valid keys: "
                         f"{', '.join(MONTECARLO_KEYS)}")
    missing = [k for k in ("family", "seeds", "modes") if k not in table]
    if missing:
        raise SweepError(f"{where}[montecarlo] needs {', '.join(missing)}, e.g. family = \"random\", "
                         "seeds = \"0:200\", modes = [\"raicbf\", \"aicbf\"]")
    from ..modes import split_mode
    from ..montecarlo.runner import default_T, parse_seeds
    from ..scenarios.families import require_family

    family = table["family"]
    try:
        if not isinstance(family, str):
            raise SweepError(f"montecarlo.family = {family!r}; give a family name, e.g. \"random\"")
        require_family(family)
        raw = table["seeds"]
        bad_seeds = SweepError(f"montecarlo.seeds = {raw!r}; give \"A:B\" (A to B - 1) or distinct integers >= 0, "
                               "e.g. \"0:200\"")
        if isinstance(raw, str):
            try:
                seeds = parse_seeds(raw)
            except AicbfError:
                raise bad_seeds from None
        elif (isinstance(raw, list) and raw and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                    for s in raw) and len(set(raw)) == len(raw)):
            seeds = list(raw)
        else:
            raise bad_seeds
        modes = table["modes"]
        if isinstance(modes, str):
            modes = [m.strip() for m in modes.split(",") if m.strip()]
        if not isinstance(modes, list) or not modes or not all(isinstance(m, str) for m in modes):
            raise SweepError(f"montecarlo.modes = {table['modes']!r}; give a list of modes, e.g. [\"raicbf\"]")
        for m in modes:
            split_mode(m)
        T = table.get("T", default_T(family))
        if isinstance(T, bool) or not isinstance(T, (int, float)) or not math.isfinite(T) or T <= 0:
            raise SweepError(f"montecarlo.T = {T!r}; give a duration > 0 in seconds, e.g. 15.0")
    except SweepError as exc:
        raise SweepError(f"{where}{exc}") from exc
    except AicbfError as exc:
        raise SweepError(f"{where}[montecarlo]: {exc}") from exc
    return MonteCarloSpec(family=family, seeds=seeds, modes=list(dict.fromkeys(modes)), T=float(T))


def _fmt(combo: Mapping[str, Any]) -> str:
    return "{" + ", ".join(f"{k} = {v!r}" for k, v in combo.items()) + "}"


def _culprit(base_cfg: ScenarioConfig, axes: dict[str, str], combo: dict[str, Any]) -> str:
    """`` (axes.NAME = value)`` for the first axis whose value alone breaks the base, else ``""``."""
    for name, value in combo.items():
        try:
            cfg = base_cfg.with_overrides({axes[name]: value})
        except AicbfError:
            return f" (axes.{name} = {value!r})"
        if _build_problem(cfg) is not None:
            return f" (axes.{name} = {value!r})"
    return ""


def _combinations(specs: dict[str, list[Any] | dict[str, Any]], method: str, samples: int,
                  sample_seed: int) -> list[dict[str, Any]]:
    names = list(specs)
    if method == "grid":
        lists = [specs[n] for n in names]
        return [dict(zip(names, values, strict=True)) for values in itertools.product(*lists)]
    rng = random.Random(sample_seed)
    out: list[dict[str, Any]] = []
    keys: set[str] = set()
    for _ in range(max(1, samples) * 50):
        combo = {n: _sample(specs[n], rng) for n in names}
        key = json.dumps(combo, sort_keys=True, default=str)
        if key not in keys:
            keys.add(key)
            out.append(combo)
        if len(out) == samples:
            break
    if len(out) < samples:
        warnings.warn(
            f"random sweep: only {len(out)} distinct configurations exist for samples = {samples}; running those",
            stacklevel=3,
        )
    return out


def load_sweep(path: str | Path, base_overrides: Mapping[str, Any] | None = None, *,
               report_all: bool = False, montecarlo: Mapping[str, Any] | None = None) -> Sweep:
    """Read and validate the sweep file ``path`` (see the module docstring for the format).

    ``path`` may also name a shipped sweep (``quick``, ``notebooks/sweeps/quick.toml``) from any folder
    (:func:`aicbf_torch.data.resolve`). ``base_overrides``: dotted settings applied on top of ``[base]``,
    e.g. ``{"T": 1.0}``;
    ``report_all``, ``montecarlo``: see :func:`parse_sweep`.

    Raises:
        SweepError: the file is missing, not UTF-8, not TOML, or holds a bad key or value (named).
    """
    from ..data import resolve

    path = Path(resolve("sweeps", path))
    if tomllib is None:
        raise SweepError("reading sweep files needs Python >= 3.11 (tomllib); or pass the parsed dict to parse_sweep")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SweepError(f"cannot read sweep file {path}: {exc.strerror or exc}; check the path") from exc
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SweepError(f"sweep file {path} is not UTF-8 text (byte {exc.start} is {raw[exc.start:exc.start + 1]!r}); "
                         "save it as UTF-8") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"sweep file {path} is not valid TOML: {exc}") from exc
    except RecursionError as exc:
        raise SweepError(f"sweep file {path} nests arrays or tables too deeply to read; flatten it") from exc
    return parse_sweep(data, source=str(path), base_overrides=base_overrides, report_all=report_all,
                       montecarlo=montecarlo)
