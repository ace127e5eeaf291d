"""Figure 6 reproduction: the arm slows from ~100 mm and stops ~30 mm from the 60 mm pipe at every speed."""

import csv
import json
import subprocess
import sys

import pytest


@pytest.fixture(scope="module")
def fig6(tmp_path_factory):
    out = tmp_path_factory.mktemp("fig6")
    proc = subprocess.run([sys.executable, "-m", "whap_console.cli", "reproduce", "fig6", "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return out, proc.stdout


def test_files_and_columns(fig6):
    out, stdout = fig6
    assert "500 mm/s" in stdout  # progress on the terminal
    with open(out / "fig6.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["speed_mm_s", "time_s", "distance_mm", "clearance_mm", "reading_v", "filter"]
    assert {float(r["speed_mm_s"]) for r in rows} == {50.0, 200.0, 500.0}
    assert (out / "fig6.png").stat().st_size > 20_000


@pytest.mark.parametrize("speed", ["50", "200", "500"])
def test_acceptance(fig6, speed):
    out, _ = fig6
    s = json.loads((out / "fig6_summary.json").read_text())["per_speed"][speed]
    assert 90 <= s["onset_mm"] <= 110
    assert 25 <= s["zero_mm"] <= 35
    assert 25 <= s["rest_clearance_mm"] <= 40
    assert s["min_clearance_mm"] >= 25


def test_smooth_deceleration_across_the_band(fig6):
    """The filter falls monotonically (up to noise) across the whole 100 → 30 mm band, no cliff."""
    out, _ = fig6
    with open(out / "fig6.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["speed_mm_s"] == "500"]
    band = [(float(r["distance_mm"]), float(r["filter"])) for r in rows if 35 < float(r["distance_mm"]) < 95]
    assert len(band) > 20
    # filter ≈ linear in distance between d_max and d_min: within 0.1 of (d - 30)/70
    for d, g in band:
        assert abs(g - (d - 30) / 70) < 0.1, (d, g)
