"""Issue 12's remaining sensing contacts of the hold matrix as part of issue 15's campaign: ``stress --cases hold``
(or a ``compare --family hold`` ``hold.json``) replays the held cases once per strategy with the campaign's
estimate and reports them beside the episodes (``tools/stress.py``: ``HOLD_CASES``, ``load_cases``, ``run_cases``)."""

from __future__ import annotations

import json

import pytest
from support import cli

from whap_console.core.errors import ConfigError
from whap_console.tools.stress import CASE_FIELDS, HOLD_CASES, load_cases, run_cases, run_stress


def test_the_named_list_is_the_hold_matrixs_sensing_contacts():
    label, cases = load_cases("hold")
    assert label == "hold" and cases == HOLD_CASES and len(cases) == 5
    assert {c[0] for c in cases} == {"default", "fig6_pipe", "hazardous_waste_cell"}


def test_a_hold_json_gives_its_sensed_link_contacts_only(tmp_path):
    rows = [{"scene": "default", "pose": "qs", "frame": "world", "axis": "vy+", "contact_link": "link3"},
            {"scene": "hazardous_waste_cell", "pose": "qn", "frame": "tool", "axis": "wy-", "contact_link": "link6"},
            {"scene": "fig6_pipe", "pose": "qz", "frame": "tool", "axis": "vy+", "contact_link": None},
            {"scene": "both_sides_forearm", "pose": "home", "frame": "tool", "axis": "vx-", "contact_link": "link2"}]
    path = tmp_path / "hold.json"
    path.write_text(json.dumps({"summary": {}, "cases": rows}))
    label, cases = load_cases(path)
    assert label == str(path)
    assert cases == (("default", "qs", "world", "vy+"), ("both_sides_forearm", "home", "tool", "vx-"))


@pytest.mark.parametrize("text", ["{}", "not json", json.dumps({"cases": [{"scene": "x", "contact_link": "link3"}]}),
                                  json.dumps({"cases": [{"scene": "default", "pose": "qs", "frame": "world",
                                                         "axis": "vy", "contact_link": "link3"}]})])
def test_a_bad_source_is_a_config_error(tmp_path, text):
    with pytest.raises(ConfigError, match="cases"):
        load_cases("no_such_list")
    path = tmp_path / "hold.json"
    path.write_text(text)
    with pytest.raises(ConfigError, match="cases"):
        load_cases(path)


def test_the_cli_refuses_an_unknown_case_list_in_one_line(tmp_path):
    r = cli("stress", "--episodes", "1", "--cases", "nope", "--out", tmp_path / "out")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--cases" in r.stderr and "hold" in r.stderr
    assert not (tmp_path / "out" / "stress.json").exists()


def test_a_case_replays_as_a_held_case():
    """The first case for 2 s (the contact comes at 1.82 s): with the paper's single estimate the pipe touches the
    forearm's inner face between L3_in_s1 and s3, a sensing contact (the 20 s and the fusion run: the slow test)."""
    rows = run_cases([HOLD_CASES[0]], ("whap_hold",), "single", seconds=2.0)
    assert len(rows) == 1 and set(rows[0]) == set(CASE_FIELDS)
    r = rows[0]
    assert r["contact_link"] == "link3" and r["contact_cause"].startswith("sensing") and not r["passed"], r
    assert r["strategy"] == "whap_hold" and r["contact_t"] == pytest.approx(1.82)


@pytest.mark.slow
def test_the_campaign_replays_the_hold_cases(tmp_path):
    """``run_stress(..., cases="hold")``: the five cases run for 20 s with each estimate and are in stress.json and
    stress.md. Single (the paper's Eq. 9): the four on the forearm's inner face are sensing contacts on link 3
    (issue 12's closing note lists them); ``hazardous_waste_cell home tool vx+``, the table's top at a slant under
    the forearm's front face (L3_front_s3 estimated ~35 mm at contact), is a marginal case: it rested 6 mm short on
    the edge-term layout with the model rule's 0.4 m pipe, touched with the 2 m pipe (issue 15,
    ``edge_points.MODEL_PIPE_LENGTH``), and rests again with the at-the-edge rule; fusion (issue 15): none touches
    a sensed link."""
    single = run_stress(1, tmp_path / "single", workers=1, strategies=("whap_hold",), progress=None, cases="hold",
                        operator="console")
    rows = single["cases"]["rows"]
    assert [(r["scene"], r["pose"], r["frame"], r["axis"]) for r in rows] == list(HOLD_CASES)
    cell = next(r for r in rows if r["scene"] == "hazardous_waste_cell")
    inner = [r for r in rows if r is not cell]
    assert all(r["contact_link"] == "link3" and r["contact_cause"].startswith("sensing") for r in inner), rows
    assert cell["contact_link"] is None and cell["min_sensed_clearance_mm"] > 0.0, cell
    saved = json.loads((tmp_path / "single" / "stress.json").read_text())
    assert saved["cases"]["rows"] == rows and saved["cases"]["estimate"] == "single"
    md = (tmp_path / "single" / "stress.md").read_text()
    assert "## Replayed cases (`hold`" in md and "hold_hazardous_waste_cell_home_tool_vx+" in md
    fused = run_stress(1, tmp_path / "fusion", workers=1, strategies=("whap_hold",), progress=None, cases="hold",
                       operator="console", estimate="fusion")
    rows = fused["cases"]["rows"]
    assert len(rows) == 5 and all(r["contact_link"] is None for r in rows), rows
    assert min(r["min_sensed_clearance_mm"] for r in rows) > 0.0
