"""Strategy comparison: the paper's claims hold for WHAP and the baselines show their known failure modes."""

import csv

import pytest

from whap_console.tools.compare import run_compare, run_scenario, scenario_setups


@pytest.fixture(scope="module")
def rows(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp")
    rows = run_compare(out, progress=None)
    assert (out / "compare.md").read_text().count("## ") == 9
    with open(out / "compare.csv") as f:
        assert len(list(csv.DictReader(f))) == len(rows)
    return {(r["scenario"], r["strategy"]): r for r in rows}


@pytest.mark.slow  # the whole comparison (every scenario x strategy) is the module fixture
def test_whap_never_touches(rows):
    for scen in ("approach_pipe", "approach_plate", "opposite_sides", "two_obstacles", "zero_command",
                 "escape_inside_dmin", "slide_along_pipe"):
        assert not rows[(scen, "whap")]["contact"], scen
    assert 25 <= rows[("approach_pipe", "whap")]["rest_clearance_mm"] <= 40


@pytest.mark.slow  # the whole comparison (every scenario x strategy) is the module fixture
def test_raw_command_hits_the_pipe(rows):
    assert rows[("approach_pipe", "none")]["contact"]


@pytest.mark.slow  # the whole comparison (every scenario x strategy) is the module fixture
def test_whap_keeps_escape_and_tangential_speed_and_does_not_push(rows):
    assert rows[("escape_inside_dmin", "whap")]["escape_speed_ratio"] > 0.95
    assert rows[("slide_along_pipe", "whap")]["tangential_speed_ratio"] > 0.85
    assert rows[("zero_command", "whap")]["drift_mm"] == 0.0
    # the matched uniform slowdown cannot get away from the obstacle it is next to
    assert rows[("escape_inside_dmin", "uniform_slowdown_matched")]["escape_speed_ratio"] < 0.1


@pytest.mark.slow  # the whole comparison (every scenario x strategy) is the module fixture
def test_least_squares_repulsion_pushes_under_zero_command(rows):
    assert rows[("zero_command", "ls_repulsion")]["drift_mm"] > 1.0


@pytest.mark.slow  # the whole comparison (every scenario x strategy) is the module fixture
def test_eq17_tracks_better_on_the_redundant_arm(rows):
    on_rail = rows[("diagonal_rail_7dof", "whap_eq17")]["twist_tracking_error"]
    assert on_rail < rows[("diagonal_rail_7dof", "whap")]["twist_tracking_error"]
    # on a non-redundant arm Eq. 17 is exactly Eq. 14
    assert rows[("diagonal_6dof", "whap_eq17")]["twist_tracking_error"] == rows[("diagonal_6dof", "whap")][
        "twist_tracking_error"]


def test_one_scenario_whap_does_not_push_under_zero_command():
    """The fast lane's compare test: one scenario, one strategy, the same runner as the full comparison."""
    res = run_scenario(scenario_setups()["zero_command"], "whap")
    assert res["drift_mm"] == 0.0 and not res["contact"]
