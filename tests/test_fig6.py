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


def test_the_summary_names_the_default_skin_and_the_row_it_reads(fig6):
    from whap_console.core.paths import PUMA560_SKIN
    from whap_console.core.sensor_skin import load_skin
    from whap_console.sim.scenes import fig6_sensors

    out, stdout = fig6
    summary = json.loads((out / "fig6_summary.json").read_text())
    assert summary["skin"] == str(PUMA560_SKIN) and summary["estimate"] == "single"
    assert summary["sensor_row"] == fig6_sensors(load_skin()) and len(summary["sensor_row"]) >= 3
    assert ", ".join(summary["sensor_row"]) in stdout


@pytest.mark.slow  # a second Fig. 6 run: over 1 s, the full run keeps it
def test_the_first_layout_reproduces_too(tmp_path):
    """``--skin`` the first layout (its own row under the same path) and ``--estimate fusion``: the paper's numbers."""
    from whap_console.core.paths import PUMA560_SKIN_GRID
    from whap_console.tools.reproduce_fig6 import run_fig6

    result = run_fig6(tmp_path, speeds=(500.0,), progress=None, skin=PUMA560_SKIN_GRID, estimate="fusion")
    assert result["skin"] == str(PUMA560_SKIN_GRID) and result["estimate"] == "fusion"
    assert result["sensor_row"] == [f"L3_in_r0c{c}" for c in range(5)]
    s = result["per_speed"]["500"]
    assert 90 <= s["onset_mm"] <= 110 and 25 <= s["zero_mm"] <= 35 and 25 <= s["rest_clearance_mm"] <= 40


@pytest.mark.slow  # a CLI run: over 1 s, the full run keeps it
def test_a_skin_without_the_fig6_row_is_one_line(tmp_path):
    """A skin with no sensor under Fig. 6's path: exit 2, one line naming the problem, before any run."""
    from whap_console.core.sensor_skin import load_skin
    from whap_console.sim.scenes import fig6_sensors

    skin = load_skin()
    row = set(fig6_sensors(skin))
    keep = [i for i, n in enumerate(skin.names) if n not in row]
    from whap_console.core.sensor_skin import SensorSkin

    sparse = SensorSkin([skin.names[i] for i in keep], [skin.link_names[i] for i in keep],
                        skin.position_in_link[keep], skin.normal_in_link[keep])
    path = tmp_path / "no_row.toml"
    path.write_text(sparse.to_toml())
    proc = subprocess.run([sys.executable, "-m", "whap_console.cli", "reproduce", "fig6", "--skin", str(path),
                           "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Fig. 6's pipe path" in proc.stderr
    assert not (tmp_path / "o" / "fig6.csv").exists()
