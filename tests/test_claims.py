"""The paper's claims (docs/reproduction.md), one test per row, thresholds stated here.

A claim the method does not show is tested for what is true instead, so the table and the tests
cannot drift apart silently.
"""

import pytest

from aicbf_torch import claims

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")]

SAFETY_RADIUS = 0.5
GOAL_TOLERANCE = 0.2


@pytest.fixture(scope="module")
def runs():
    return claims.run_all()


def test_fig45_headline_avoids_all_and_reaches_goal(runs):
    s = runs["headline"].summary
    assert s["safety_radius"] == SAFETY_RADIUS
    assert s["collisions"] == []
    assert s["min_true_distance"] >= SAFETY_RADIUS
    assert s["goal_error"] <= GOAL_TOLERANCE
    assert s["qp_failures"] == 0


def test_fig45_paper_full_state_barrier_keeps_h_positive_but_collides(runs):
    """Not reproduced: h >= 0 on the true states while positions come within the safety radius."""
    s = runs["headline_paper_barrier"].summary
    assert s["min_true_h"] > 0.0
    assert s["collisions"], "the paper's full-state barrier now avoids every UAV: update docs/reproduction.md"
    assert s["min_true_distance"] < SAFETY_RADIUS


def test_fig45_positions_only_avoids_all_and_reaches_goal(runs):
    s = runs["positions"].summary
    assert s["collisions"] == []
    assert s["goal_error"] <= GOAL_TOLERANCE


def test_fig6a_position_estimates_converge(runs):
    values, _, _ = claims.fig6a(runs)
    assert max(values["last_2s_position_error"]) < claims.ESTIMATE_CONVERGED_M  # 0.1 m
    assert min(values["initial_position_error"]) > 0.4


def test_fig6a_positions_only_velocity_stays_unestimated(runs):
    values, _, _ = claims.fig6a_positions(runs)
    assert max(values["last_2s_position_error"]) < claims.ESTIMATE_CONVERGED_M
    assert min(values["last_2s_full_state_error"]) > 1.0  # velocity rows unadapted by law (19)


def test_fig6b_static_uavs_deviation(runs):
    values, ok, _ = claims.fig6b(runs)
    assert values["collisions"] == []
    assert values["goal_error"] <= GOAL_TOLERANCE
    assert values["max_deviation_from_nominal_path"] < claims.STATIC_DEVIATION_M
    assert ok


def test_fig6c_same_goal_collides_with_uav2(runs):
    """Not reproduced: the barrier on the estimates grazes UAV-2 at the shared goal (0.49 m), its own
    barrier below zero where psi drifts under the learned weights' jumps (tests/test_exact_rows.py)."""
    values, ok, _ = claims.fig6c(runs)
    assert 1 in values["collisions"]
    assert values["min_true_distance_uav2"] < SAFETY_RADIUS
    assert values["own_barrier_negative_steps"] > 0
    assert not ok


def test_fig6c_oracle_keeps_uav2_away(runs):
    values, ok, _ = claims.fig6c(runs, key="same_goal_oracle")
    assert values["collisions"] == [] and values["own_barrier_negative_steps"] == 0
    assert values["min_true_distance_uav2"] >= SAFETY_RADIUS and values["goal_error"] > GOAL_TOLERANCE
    assert ok


def test_fig7_weight_norm_settles(runs):
    values, _, _ = claims.fig7(runs)
    assert values["relative_change_last_2s"] < claims.WEIGHT_SETTLED  # 5 %
    assert values["final_weight_norm_uav1"] > 1.0


def test_fig8_tracking_error_vanishes(runs):
    values, _, _ = claims.fig8(runs)
    assert values["final_error_x"] < 0.1 and values["final_error_y"] < 0.1


def test_fig9_barriers_stay_nonnegative_and_dip(runs):
    """Half reproduced: every h_i stays >= 0, but with exact rows no UAV passes within 0.5 of h = 0."""
    values, ok, _ = claims.fig9(runs)
    s = runs["headline"].summary
    assert s["min_est_h"] >= -claims.BARRIER_TOL
    assert s["min_true_h"] >= 0.0
    assert s["min_est_h"] >= claims.BARRIER_DIP
    assert not ok


def test_fig10_delta_rises_only_when_safety_overrides(runs):
    """Partly reproduced: delta > 0 only under a safety override, but not at every override."""
    values, ok, _ = claims.fig10(runs)
    assert values["steps_delta_raised"] > 0
    assert values["precision"] >= claims.DELTA_MATCH  # delta raised => safety overrides
    assert values["recall"] < claims.DELTA_MATCH  # some overrides need no delta
    assert not ok


def test_fig11_modes(runs):
    values, ok, _ = claims.fig11(runs)
    assert values["collisions_none"] == [0, 1]
    assert values["collisions_cbf"] == [0]
    assert values["collisions_aicbf"] == []
    assert ok


def test_fig11_modes_positions_only(runs):
    values, ok, _ = claims.fig11(runs, prefix="fig11_positions_")
    assert values["collisions_none"] == [0, 1]
    assert values["collisions_cbf"] == [0]
    assert values["collisions_aicbf"] == []
    assert values["margin_validity_aicbf"] == 0.0  # gamma = 1.5 cannot bound the position error when C = [I 0]
    assert ok


@pytest.mark.parametrize("mode", ["oracle", "raicbf"])
@pytest.mark.parametrize("prefix", ["fig11_", "fig11_positions_"])
def test_fig11_oracle_and_raicbf_avoid_both(runs, prefix, mode):
    values, ok, _ = claims.fig11_single(runs, prefix=prefix, mode=mode)
    assert values[f"collisions_{mode}"] == [] and values[f"min_distance_{mode}"] >= SAFETY_RADIUS
    assert ok


def test_fig6c_raicbf_keeps_uav2_away(runs):
    values, ok, _ = claims.fig6c(runs, key="same_goal_raicbf")
    assert values["collisions"] == [] and values["own_barrier_negative_steps"] == 0
    assert values["min_true_distance_uav2"] >= SAFETY_RADIUS and values["goal_error"] > GOAL_TOLERANCE
    assert ok


def test_table_lists_every_claim(runs):
    rows = claims.evaluate(runs)
    table = claims.markdown_table(rows)
    assert table.count("\n") == len(claims.CLAIMS) + 2
    for fig in ("4, 5", "6a", "6b", "6c", "7", "8", "9", "10", "11"):
        assert f"| {fig} |" in table
