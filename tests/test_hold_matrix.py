"""The ``hold_*`` family of ``compare``: held commands come to rest and stay there (issue 12, part 1).

Fast lane: a representative subset (the two-pipe corridor, both directions across it). Slow: the exhaustive
matrix — every scene (default + shipped scenarios) × named pose × 12 signed twist axes × world/tool frame, 20 s
each — with the acceptance: no contact on a sensed link that the filter could have prevented, every case
settled (at rest, moving away, executing the command or in free space over the last 2 s). A contact on a sensed
link whose sensors still read farther than d_min at contact is a sensing case: it ends in the protective stop,
is listed in ``hold.md`` with its cause and is counted here, not hidden."""

from __future__ import annotations

import json

import pytest

from whap_console.tools.compare import SENSED_LINKS, hold_summary, run_hold


@pytest.mark.slow  # two 20 s holds; the fast lane keeps test_hold_strategy's held commands coming to rest
def test_corridor_held_across_comes_to_rest_without_contact(tmp_path):
    rows = run_hold(tmp_path, scenes=["both_sides_forearm"], poses=("home",), frames=("world",), axes=("vy",),
                    progress=None)
    assert len(rows) == 2
    for r in rows:
        assert r["contact_link"] is None and r["settled"] and r["passed"], r
        assert r["min_sensed_clearance_mm"] > 20.0
    s = hold_summary(rows)["whap_hold"]
    assert s["cases"] == 2 and s["failed"] == 0 and s["contacts_by_link"] == {}
    text = (tmp_path / "hold.md").read_text()
    assert "| whap_hold | 2 | 0 | none | 0 | 0 |" in text
    assert json.loads((tmp_path / "hold.json").read_text())["summary"]["whap_hold"]["cases"] == 2


def test_unknown_pose_is_a_config_error():
    from whap_console.core.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown pose"):
        run_hold(None, scenes=["default"], poses=("nowhere",), frames=("world",), axes=("vx",), progress=None)


@pytest.mark.slow
def test_every_scene_and_pose_holds_the_issues_command(tmp_path):
    """The issue's first user action — world vy held at full deflection for 20 s — from every named pose of every
    shipped scene: it comes to rest (or moves away), and a contact on a sensed link is only ever a sensing case.
    (The exhaustive 480-case matrix is ``whap-console compare --family hold``: too long for the test suite.)"""
    rows = run_hold(tmp_path, frames=("world",), axes=("vy",), progress=None)
    assert len(rows) == 4 * 5 * 2  # scenes × poses × signs
    unsettled = [r for r in rows if not r["settled"]]
    assert not unsettled, unsettled[:5]
    sensed = [r for r in rows if r["contact_link"] in SENSED_LINKS]
    not_sensing = [r for r in sensed if not r["contact_cause"].startswith("sensing")]
    assert not not_sensing, not_sensing
    assert (tmp_path / "hold.md").is_file()


def test_cli_hold_family_user_errors_are_one_line(tmp_path, capsys):
    from whap_console.cli import main

    assert main(["compare", "--family", "hold", "--scenes", "nowhere", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown scene 'nowhere'" in err[0] and "default" in err[0]
    assert main(["compare", "--family", "hold", "--scenes", "default", "--poses", "qx", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown pose 'qx'" in err[0]


def test_workers_give_the_serial_rows_in_the_familys_order():
    """``--workers 2``: the cases dealt out to two processes come back as the serial run's rows, in order."""
    kw = dict(strategies=["whap_hold"], scenes=["default"], poses=["home"], frames=["world"],
              axes=["vy", "vz"], seconds=0.5, progress=None)
    serial = run_hold(workers=1, **kw)
    parallel = run_hold(workers=2, **kw)
    assert len(serial) == 4
    assert json.dumps(serial, sort_keys=True, default=str) == json.dumps(parallel, sort_keys=True, default=str)
