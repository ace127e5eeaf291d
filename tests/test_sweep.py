"""``whap-console sweep``: one stress campaign per grid point, each equal to the stand-alone campaign with those
parameters; one combined table (CSV, Markdown, JSON, PNG) and one Parquet table; the same bytes on one worker,
two workers and Ray; bad grids are one line and exit 2."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from support import cli

from whap_console.core.errors import ConfigError
from whap_console.core.paths import ASSETS_DIR
from whap_console.tools.stress import run_stress
from whap_console.tools.sweep import load_grid, run_sweep

GRID = """
[campaign]
episodes = 3
seed = 2
batch_size = 2

[fixed]
skin = "puma560_skin.toml"
noise = 0.002

[grid]
d_min = [0.02, 0.04]
sensor = ["whap", "ideal"]
"""
FILES = ("sweep.csv", "sweep.md", "sweep.json", "episodes.parquet", "points/000/stress.json",
         "points/003/stress.md")


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    d = tmp_path_factory.mktemp("grid")
    (d / "grid.toml").write_text(GRID)
    return d / "grid.toml"


@pytest.fixture(scope="module")
def swept(grid, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    rows = run_sweep(grid, out / "w1", workers=1, progress=None)
    return out, rows


def test_each_point_is_the_stand_alone_campaign_and_the_table_has_every_point(swept, tmp_path):
    out, rows = swept
    d = out / "w1"
    assert [(r["d_min"], r["sensor"]) for r in rows] == [(0.02, "whap"), (0.02, "ideal"), (0.04, "whap"),
                                                          (0.04, "ideal")]
    for p, (d_min, sensor) in enumerate([(0.02, "whap"), (0.04, "ideal")]):
        point = 0 if p == 0 else 3
        alone = run_stress(3, tmp_path / str(p), workers=1, seed=2, batch_size=2, sensor=sensor,
                           overrides={"d_min": d_min, "noise_rms": 0.002}, progress=None)
        report = json.loads((d / "points" / f"{point:03d}" / "stress.json").read_text())
        assert report["strategies"] == alone["strategies"]
        assert report["d_min"] == d_min and report["noise_rms"] == 0.002 and report["sensor_model"] == sensor
        md = (d / "points" / f"{point:03d}" / "stress.md").read_text()
        assert f"overrides={{'d_min': {d_min}, 'noise_rms': 0.002}}" in md  # the replay hint names them
        from whap_console.tools.stress import replay_episode

        for c in report["strategies"]["whap"]["contacts"][:1]:  # a contact of the point replays bit for bit
            r = replay_episode(2, c["index"], "whap", sensor=sensor, overrides={"d_min": d_min, "noise_rms": 0.002})
            assert r["contact"]["step"] == c["step"] and r["contact"]["links"] == c["links"]
        s = alone["strategies"]["whap"]
        assert rows[point]["sensed_face_contacts"] == s["sensed_face_contacts"]
        assert rows[point]["sensed_face_contact_rate"] == round(s["sensed_face_contacts"] / 3, 6)
    table = list(csv.DictReader((d / "sweep.csv").open()))
    assert len(table) == 4
    assert {"point", "d_min", "sensor", "skin", "noise", "sensed_face_contact_rate"} <= set(table[0])
    md = (d / "sweep.md").read_text()
    assert md.count("\n| ") == 5 and "d_min ∈ {0.02, 0.04}" in md
    png = (d / "sweep.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000

    import pyarrow.parquet as pq

    t = pq.read_table(d / "episodes.parquet")
    assert t.num_rows == 4 * 3
    assert t.column("point").to_pylist() == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert t.column("param.d_min").to_pylist()[:6] == [0.02] * 6
    assert t.column("param.sensor").to_pylist()[3:6] == ["ideal"] * 3


@pytest.mark.slow
def test_two_workers_give_the_same_bytes_and_a_resume_computes_nothing(swept, grid):
    out, rows = swept
    assert run_sweep(grid, out / "w2", workers=2, progress=None) == rows
    for f in FILES:
        assert (out / "w2" / f).read_bytes() == (out / "w1" / f).read_bytes(), f
    again = run_sweep(grid, out / "w2", workers=2, progress=None, resume=True)
    assert again == rows
    assert json.loads((out / "w2" / "run.json").read_text())["units_computed"] == 0


@pytest.mark.slow
def test_ray_gives_the_same_bytes(swept, grid):
    ray = pytest.importorskip("ray")
    out, rows = swept
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    try:
        assert run_sweep(grid, out / "ray", backend="ray", workers=2, progress=None) == rows
    finally:
        if started:
            ray.shutdown()
    for f in FILES:
        assert (out / "ray" / f).read_bytes() == (out / "w1" / f).read_bytes(), f


def test_the_shipped_example_grid_parses():
    sweep = load_grid(ASSETS_DIR / "sweeps" / "dmin_sensor.toml")
    assert len(sweep.points) == 8 and set(sweep.axes) == {"d_min", "sensor"}
    assert sweep.episodes == 200 and all(p["calibration"] == "on_axis" for p in sweep.points)


BAD = [
    ("[grid]\nd_mim = [0.02]\n", "d_mim"),
    ("[grid]\nsensor = ['sonar']\n", "sonar"),
    ("[grid]\nd_min = [0.2]\n", "d_max"),  # d_min above the default d_max: the combination is invalid
    ("[grid]\nd_min = []\n", "non-empty"),
    ("[campaign]\nepisodes = 0\n[grid]\nd_min = [0.02]\n", "campaign.episodes"),
    ("[grid]\nskin = ['nope.toml']\n", "nope.toml"),
    ("grid = 3\n", "grid"),
    ("[grid\n", "not valid TOML"),
]


def _bad(tmp_path, body) -> Path:
    f = tmp_path / "bad.toml"
    f.write_text(body if "[campaign]" in body else "[campaign]\nepisodes = 1\n" + body)
    return f


@pytest.mark.parametrize("body,needle", BAD)
def test_bad_grids_name_the_file_and_the_field(tmp_path, body, needle):
    with pytest.raises(ConfigError) as err:
        load_grid(_bad(tmp_path, body))
    assert needle in str(err.value) and "bad.toml" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("body,needle", [BAD[0], BAD[2]])
def test_cli_bad_grid_is_one_line_and_exit_2(tmp_path, body, needle):
    r = cli("sweep", "--grid", _bad(tmp_path, body), "--out", tmp_path / "o")
    assert r.returncode == 2
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and needle in lines[0] and "bad.toml" in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_cli_sweep(tmp_path, grid, capsys):
    from whap_console.cli import main  # in this process (test_cli_errors runs the command as a subprocess)

    assert main(["sweep", "--grid", str(grid), "--episodes", "1", "--workers", "1", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "sweep [local ×1]" in err and "4/4" in err
    rows = json.loads((tmp_path / "sweep.json").read_text())["rows"]
    assert len(rows) == 4 and all(x["episodes"] == 1 for x in rows)
    assert Path(tmp_path / "sweep.png").stat().st_size > 0
