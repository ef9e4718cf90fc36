"""The paper's claims, measured on the true states of the shipped scenarios (docs/reproduction.md).

Each claim names the runs it needs, a measurement and an explicit threshold. ``aicbf claims``
regenerates the table of ``docs/reproduction.md``; ``tests/test_claims.py`` asserts the same
thresholds on the same measurements. A claim the method does not show is reported as
"not reproduced" with the measured values, never forced.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from .exceptions import ConfigError
from .scenarios import get_scenario
from .sim.closed_loop import SimulationResult, simulate

HEADLINE = "paper/full-output"

# Thresholds of the claims (explicit, shared by the table and the tests).
ESTIMATE_CONVERGED_M = 0.1  # mean position estimation error over the last 2 s [m]
STATIC_DEVIATION_M = 0.5  # largest distance of the path from the nominal (no-CBF) path [m]
WEIGHT_SETTLED = 0.05  # relative change of |W_1| over the last 2 s
BARRIER_TOL = 1e-3  # h_i counts as >= 0 above -BARRIER_TOL
BARRIER_DIP = 0.5  # a "dip near 0": the smallest h_i below this value
DELTA_ON = 1e-3  # delta counts as raised above this value
OVERRIDE_ON = 1e-3  # safety overrides tracking when |u - u_nom| exceeds this [m/s^2]
DELTA_MATCH = 0.9  # required precision and recall of "delta raised" against "safety overrides"

RUNS: dict[str, tuple[str, dict]] = {
    "headline": (HEADLINE, {}),
    "headline_paper_barrier": (HEADLINE, {"controller.barrier": "aicbf"}),
    "positions": ("paper", {}),
    "static": ("paper-static/full-output", {}),
    "static_nominal": ("paper-static/full-output", {"mode": "none"}),
    "same_goal": ("paper-same-goal/full-output", {}),
    "same_goal_oracle": ("paper-same-goal/full-output", {"mode": "oracle"}),
    "same_goal_raicbf": ("paper-same-goal/full-output", {"mode": "raicbf"}),
    "fig11_none": ("fig11/full-output", {"mode": "none"}),
    "fig11_cbf": ("fig11/full-output", {"mode": "cbf"}),
    "fig11_aicbf": ("fig11/full-output", {"mode": "aicbf"}),
    "fig11_oracle": ("fig11/full-output", {"mode": "oracle"}),
    "fig11_raicbf": ("fig11/full-output", {"mode": "raicbf"}),
    "fig11_positions_none": ("fig11", {"mode": "none"}),
    "fig11_positions_cbf": ("fig11", {"mode": "cbf"}),
    "fig11_positions_aicbf": ("fig11", {"mode": "aicbf"}),
    "fig11_positions_oracle": ("fig11", {"mode": "oracle"}),
    "fig11_positions_raicbf": ("fig11", {"mode": "raicbf"}),
}


@dataclass
class Claim:
    fig: str
    claim: str
    runs: tuple[str, ...]
    measure: Callable[[dict[str, SimulationResult]], tuple[dict, bool, str]]


def run_all(names: tuple[str, ...] | None = None, T: float | None = None,
            progress: bool = False) -> dict[str, SimulationResult]:
    """Run the claims' scenarios (all of :data:`RUNS` unless ``names``); ``progress`` shows a bar on stderr
    naming the run under way (scenario and settings) and the runs done."""
    results = {}
    keys = names or tuple(RUNS)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(keys), desc="claims", unit="run", dynamic_ncols=True)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for key in keys:
                scenario, overrides = RUNS[key]
                if bar is not None:
                    bar.set_postfix_str(scenario + "".join(f" {a}={b}" for a, b in overrides.items()))
                if T is not None:
                    overrides = {**overrides, "T": T}
                results[key] = simulate(get_scenario(scenario, **overrides))
                if bar is not None:
                    bar.update()
    finally:
        if bar is not None:
            bar.close()
    return results


def _tail(result: SimulationResult, seconds: float = 2.0) -> torch.Tensor:
    return result.record.t >= result.record.t[-1] - seconds - 1e-9


def _collision_text(s: dict) -> str:
    return ", ".join(f"UAV-{i + 1}" for i in s["collisions"]) or "none"


def fig45(r: dict[str, SimulationResult]) -> tuple[dict, bool, str]:
    s = r["headline"].summary
    values = dict(collisions=s["collisions"], min_true_distance=round(s["min_true_distance"], 3),
                  goal_error=round(s["goal_error"], 3))
    ok = not s["collisions"] and s["reached_goal"]
    return values, ok, "" if ok else f"collides with {_collision_text(s)} or misses the goal"


def fig45_paper_barrier(r: dict[str, SimulationResult]) -> tuple[dict, bool, str]:
    s = r["headline_paper_barrier"].summary
    values = dict(collisions=s["collisions"], min_true_distance=round(s["min_true_distance"], 3),
                  min_true_h=round(s["min_true_h"], 3))
    ok = not s["collisions"] and s["reached_goal"]
    reason = ("the full-state norm |x - zhat| counts velocity differences, so h >= 0 holds while the positions "
              f"come closer than the safety radius (collides with {_collision_text(s)})")
    return values, ok, "" if ok else reason


def fig45_positions(r: dict[str, SimulationResult]) -> tuple[dict, bool, str]:
    s = r["positions"].summary
    values = dict(collisions=s["collisions"], min_true_distance=round(s["min_true_distance"], 3),
                  goal_error=round(s["goal_error"], 3))
    ok = not s["collisions"] and s["reached_goal"]
    return values, ok, "" if ok else f"collides with {_collision_text(s)} or misses the goal"


def _position_error(result: SimulationResult) -> torch.Tensor:
    rec = result.record
    pos = list(rec.position_indices)
    return (rec.z[..., pos] - rec.zhat[..., pos]).norm(dim=-1)[:, 0]  # (K, N)


def fig6a(r: dict[str, SimulationResult]) -> tuple[dict, bool, str]:
    err = _position_error(r["headline"])
    tail = err[_tail(r["headline"])].mean(0)
    first = err[0]
    values = dict(initial_position_error=[round(v, 3) for v in first.tolist()],
                  last_2s_position_error=[round(v, 4) for v in tail.tolist()])
    ok = bool((tail < ESTIMATE_CONVERGED_M).all())
    return values, ok, "" if ok else f"position error over the last 2 s above {ESTIMATE_CONVERGED_M} m"


def fig6a_positions(r: dict[str, SimulationResult]) -> tuple[dict, bool, str]:
    res = r["positions"]
    err = _position_error(res)[_tail(res)].mean(0)
    full = (res.record.z - res.record.zhat).norm(dim=-1)[:, 0][_tail(res)].mean(0)
    values = dict(last_2s_position_error=[round(v, 4) for v in err.tolist()],
                  last_2s_full_state_error=[round(v, 2) for v in full.tolist()])
    ok = bool((err < ESTIMATE_CONVERGED_M).all())
    reason = "" if ok else f"position error over the last 2 s above {ESTIMATE_CONVERGED_M} m"
    return values, ok, reason


def fig6b(r: dict[str, SimulationResult]) -> tuple[dict, bool, str]:
    pos = list(r["static"].record.position_indices)
    path = r["static"].record.x[:, 0, pos]
    nominal = r["static_nominal"].record.x[:, 0, pos]
    deviation = float(torch.cdist(path, nominal).min(dim=1).values.max())
    s = r["static"].summary
    values = dict(max_deviation_from_nominal_path=round(deviation, 3), collisions=s["collisions"],
                  goal_error=round(s["goal_error"], 3))
    ok = deviation < STATIC_DEVIATION_M and not s["collisions"] and s["reached_goal"]
    return values, ok, "" if ok else f"path deviates by {deviation:.2f} m (threshold {STATIC_DEVIATION_M} m)"


def fig6c(r: dict[str, SimulationResult], key: str = "same_goal") -> tuple[dict, bool, str]:
    s = r[key].summary
    values = dict(collisions=s["collisions"], goal_error=round(s["goal_error"], 3),
                  min_true_distance_uav2=round(s["min_true_distance_per_agent"][1], 3),
                  own_barrier_negative_steps=s["own_barrier_negative_steps"])
    ok = 1 not in s["collisions"] and not s["reached_goal"]
    reason = "" if ok else ("collides with UAV-2" if 1 in s["collisions"] else "reaches the goal: no conflict arose")
    return values, ok, reason


def fig7(r: dict[str, SimulationResult]) -> tuple[dict, bool, str]:
    rec = r["headline"].record
    w = rec.weight_norm[:, 0, 0]
    tail = _tail(r["headline"])
    w_tail = w[tail]
    change = float((w_tail.max() - w_tail.min()) / w[-1].clamp_min(1e-12))
    values = dict(final_weight_norm_uav1=round(float(w[-1]), 3), relative_change_last_2s=round(change, 4))
    ok = change < WEIGHT_SETTLED
    return values, ok, "" if ok else f"|W_1| still changes by {100 * change:.1f}% over the last 2 s"


def fig8(r: dict[str, SimulationResult]) -> tuple[dict, bool, str]:
    s = r["headline"].summary
    rec = r["headline"].record
    pos = list(rec.position_indices)
    err = (rec.x[-1, 0, pos] - rec.x_goal[0, pos]).abs().tolist()
    values = dict(final_error_x=round(err[0], 4), final_error_y=round(err[1], 4))
    ok = bool(s["reached_goal"])
    return values, ok, "" if ok else "final position error above the goal tolerance"


def fig9(r: dict[str, SimulationResult]) -> tuple[dict, bool, str]:
    s = r["headline"].summary
    values = dict(min_h_est=round(s["min_est_h"], 4), min_h_true=round(s["min_true_h"], 4),
                  min_h_est_per_agent=[round(v, 3) for v in s["min_est_h_per_agent"]])
    stays = s["min_est_h"] >= -BARRIER_TOL and s["min_true_h"] >= -BARRIER_TOL
    dips = s["min_est_h"] < BARRIER_DIP
    ok = stays and dips
    if not stays:
        reason = "an h_i goes below 0"
    elif not dips:
        reason = f"no h_i comes within {BARRIER_DIP} of 0"
    else:
        reason = ""
    return values, ok, reason


def fig10(r: dict[str, SimulationResult]) -> tuple[dict, bool, str]:
    rec = r["headline"].record
    raised = rec.delta[:, 0] > DELTA_ON
    override = (rec.u[:, 0] - rec.u_nom[:, 0]).norm(dim=-1) > OVERRIDE_ON
    both = (raised & override).sum().item()
    precision = both / max(int(raised.sum()), 1)
    recall = both / max(int(override.sum()), 1)
    values = dict(steps_delta_raised=int(raised.sum()), steps_safety_overrides=int(override.sum()),
                  precision=round(precision, 3), recall=round(recall, 3))
    ok = precision >= DELTA_MATCH and recall >= DELTA_MATCH
    reason = "" if ok else (f"delta raised and safety override coincide with precision {precision:.2f}, "
                            f"recall {recall:.2f}")
    return values, ok, reason


def fig11_single(r: dict[str, SimulationResult], prefix: str = "fig11_",
                 mode: str = "oracle") -> tuple[dict, bool, str]:
    """One mode on Fig. 11's scenario: no collision and the goal reached."""
    s = r[f"{prefix}{mode}"].summary
    values = {f"collisions_{mode}": s["collisions"], f"min_distance_{mode}": round(s["min_true_distance"], 3),
              "goal_error": round(s["goal_error"], 3)}
    if "bound_validity_velocity" in s:
        values["bound_validity"] = round(s["bound_validity"], 4)
    ok = not s["collisions"] and s["reached_goal"]
    return values, ok, "" if ok else f"{mode} collides with {_collision_text(s)} or misses the goal"


def fig11(r: dict[str, SimulationResult], prefix: str = "fig11_") -> tuple[dict, bool, str]:
    got = {m: r[f"{prefix}{m}"].summary["collisions"] for m in ("none", "cbf", "aicbf")}
    values = {f"collisions_{m}": v for m, v in got.items()}
    values["min_distance_aicbf"] = round(r[f"{prefix}aicbf"].summary["min_true_distance"], 3)
    values["margin_validity_aicbf"] = round(r[f"{prefix}aicbf"].summary["margin_validity"], 3)
    expected = {"none": [0, 1], "cbf": [0], "aicbf": []}
    ok = got == expected
    reason = "" if ok else "pattern differs: " + "; ".join(
        f"{m}: {_collision_text({'collisions': got[m]})} (paper: {_collision_text({'collisions': expected[m]})})"
        for m in got)
    return values, ok, reason


CLAIMS: list[Claim] = [
    Claim("4, 5", "local UAV reaches its destination while avoiding 4 external UAVs (headline, C = I)",
          ("headline",), fig45),
    Claim("4, 5", "same, with the paper's literal full-state barrier |x - zhat| - margin - r_min",
          ("headline_paper_barrier",), fig45_paper_barrier),
    Claim("4, 5", "same, positions measured only (C = [I 0])", ("positions",), fig45_positions),
    Claim("6a", "estimated external positions converge to the true ones", ("headline",), fig6a),
    Claim("6a", "same, positions measured only (velocity rows unadapted by law (19))", ("positions",),
          fig6a_positions),
    Claim("6b", "with static external UAVs the path barely deviates", ("static", "static_nominal"), fig6b),
    Claim("6c", "with UAV-2's destination at the local one, safety wins over reaching the goal",
          ("same_goal",), fig6c),
    Claim("6c", "same, oracle (the same rows on the true external states)",
          ("same_goal_oracle",), lambda r: fig6c(r, key="same_goal_oracle")),
    Claim("6c", "same, robust AI-CBF (measured positions, learned error bounds)",
          ("same_goal_raicbf",), lambda r: fig6c(r, key="same_goal_raicbf")),
    Claim("7", "the NN weight norm converges", ("headline",), fig7),
    Claim("8", "tracking error in x and y goes to ~0", ("headline",), fig8),
    Claim("9", "every AI-CBF h_i stays >= 0, dipping near 0 when a UAV passes", ("headline",), fig9),
    Claim("10", "the relaxation delta rises exactly when safety overrides tracking", ("headline",), fig10),
    Claim("11", "no CBF collides with both UAVs, CBF with UAV-1, AI-CBF with none",
          ("fig11_none", "fig11_cbf", "fig11_aicbf"), fig11),
    Claim("11", "same, positions measured only",
          ("fig11_positions_none", "fig11_positions_cbf", "fig11_positions_aicbf"),
          lambda r: fig11(r, prefix="fig11_positions_")),
    Claim("11", "oracle (true external states): avoids both UAVs and reaches the goal", ("fig11_oracle",),
          fig11_single),
    Claim("11", "same, positions measured only", ("fig11_positions_oracle",),
          lambda r: fig11_single(r, prefix="fig11_positions_")),
    Claim("11", "robust AI-CBF: avoids both UAVs and reaches the goal", ("fig11_raicbf",),
          lambda r: fig11_single(r, mode="raicbf")),
    Claim("11", "same, positions measured only", ("fig11_positions_raicbf",),
          lambda r: fig11_single(r, prefix="fig11_positions_", mode="raicbf")),
]


def evaluate(results: dict[str, SimulationResult]) -> list[dict]:
    """One row per claim: fig, claim, measured values, reproduced, reason."""
    rows = []
    for c in CLAIMS:
        values, ok, reason = c.measure(results)
        rows.append(dict(fig=c.fig, claim=c.claim, values=values, reproduced=ok, reason=reason,
                         scenarios=[RUNS[k][0] + "".join(f" {a}={b}" for a, b in RUNS[k][1].items()) for k in c.runs]))
    return rows


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _shown(key: str, value: object) -> object:
    """A measured value as the table shows it: the 0-based agent indices of ``collisions*`` as UAV-k."""
    if key.startswith("collisions") and isinstance(value, list):
        return "[" + ", ".join(f"UAV-{i + 1}" for i in value) + "]"
    return value


def markdown_table(rows: list[dict]) -> str:
    """The claims table; external agents named UAV-1 ... UAV-N (``values`` in the rows keep 0-based indices)."""
    lines = ["| fig | claim | run | measured | verdict |", "|---|---|---|---|---|"]
    for row in rows:
        measured = "; ".join(f"{k} = {_shown(k, v)}" for k, v in row["values"].items())
        verdict = "reproduced" if row["reproduced"] else f"**not reproduced**: {row['reason']}"
        cells = (row["fig"], row["claim"], "<br>".join(row["scenarios"]), measured, verdict)
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


START, END = "<!-- claims:start -->", "<!-- claims:end -->"


def check_document(path: str | Path, start: str = START, end: str = END) -> str:
    """The text of the markdown file ``path``, checked to hold the markers ``start`` ... ``end``.

    Raises:
        ConfigError: the file cannot be read, is not UTF-8, or lacks the markers (the message shows them).
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror or exc}; check the path") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path} is not UTF-8 text; give a markdown file") from exc
    pattern = re.compile(re.escape(start) + ".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        raise ConfigError(f"{path} has no {start} ... {end} markers; add the two lines {start} and {end} where the "
                          "table goes")
    return text


def update_document(path: str | Path, table: str, start: str = START, end: str = END) -> None:
    """Replace the text between the markers ``start`` and ``end`` of ``path`` by ``table``.

    Raises:
        ConfigError: see :func:`check_document`.
    """
    path = Path(path)
    text = check_document(path, start, end)
    pattern = re.compile(re.escape(start) + ".*?" + re.escape(end), re.S)
    path.write_text(pattern.sub(lambda _: f"{start}\n{table}{end}", text), encoding="utf-8")
