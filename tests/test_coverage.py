"""The static coverage map of a sensor skin (whap_console.tools.coverage, ``whap-console coverage``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from whap_console.cli import main
from whap_console.core import skin_faces
from whap_console.core.paths import PUMA560_SKIN_GRID
from whap_console.core.sensor_skin import SensorSkin, load_skin
from whap_console.sim.simulation import SimConfig, Simulation
from whap_console.tools import coverage as cov

COARSE = 0.020  # [m] test grid: fast, still several points per sensor cell


@pytest.fixture(scope="module")
def sim():
    """The first layout (``puma560_skin_grid.toml``): a regular grid, so its faces and pitches are known numbers."""
    return Simulation(SimConfig(skin=str(PUMA560_SKIN_GRID)), obstacles=[])


@pytest.fixture(scope="module")
def default_map(sim):
    return cov.coverage_map(sim, grid=COARSE, kinds=["pipe60", "sphere50"])


def _faces_at_home(sim):
    pos, nrm = sim.skin.world_poses(sim.robot.kinematics(sim.robot.home))
    return pos, nrm, {f.name: f for f in skin_faces.find_faces(sim.skin, pos, nrm)}


def test_default_skin_faces(sim):
    """The first layout: one face on link 2 (3 × 9) and four on link 3 (inner 2 × 5, outer 2 × 3, two lines of
    three); every sensor on exactly one face."""
    _, _, faces = _faces_at_home(sim)
    assert {n: f.sensors.size for n, f in faces.items()} == {"L2": 27, "L3_in": 10, "L3_out": 6, "L3_front": 3,
                                                              "L3_back": 3}
    assert sorted(np.concatenate([f.sensors for f in faces.values()]).tolist()) == list(range(sim.skin.count))
    l2 = faces["L2"]
    assert l2.pitch == pytest.approx(0.0775, abs=1e-4)
    # the region is the centres' bounding box grown by half a pitch on every side
    assert l2.bounds[1] - l2.bounds[0] == pytest.approx(np.ptp(l2.sensor_uv[:, 0]) + l2.pitch, abs=1e-9)
    # a line of sensors: the degenerate direction uses the skin-wide median pitch
    line = faces["L3_front"]
    assert np.ptp(line.sensor_uv[:, 1]) < 1e-6
    assert line.bounds[3] - line.bounds[2] > 0.05


def test_on_axis_pipe_stops_at_d_min(sim):
    """(a) A face point on a sensor's axis with the 60 mm pipe: the stop gap is the on-axis calibration
    distance d_min (Eq. 9), within 2 mm (neighbours see the pipe less; the pipe is 0.6 m, not the bench's 1 m)."""
    pos, nrm, faces = _faces_at_home(sim)
    for face_name, sensor in (("L2", "L2_r1c4"), ("L3_in", "L3_in_r0c2")):
        f = faces[face_name]
        i = sim.skin.names.index(sensor)
        r = cov.evaluate_points(sim, pos[i:i + 1], nrm[i], f.u, f.v, "pipe60")
        assert r["covered"][0]
        assert r["estimate_at_contact"][0] <= sim.calibration.d_min
        assert abs(r["stop_gap"][0] - sim.calibration.d_min) < 0.002, (sensor, r["stop_gap"][0])
        assert r["monotone"][0]


def test_farthest_point_reads_farther_than_a_sensor_centre(sim, default_map):
    """(b) On the default skin, the sampled point farthest from every sensor centre has a larger distance
    estimate at contact than a point on a sensor's axis — here it is blind: the estimate stays above d_min."""
    best = max(default_map["faces"], key=lambda f: f["points"]["nearest_sensor"].max())
    pts = best["points"]
    k = int(np.argmax(pts["nearest_sensor"]))
    far_estimate = pts["pipe60"]["estimate_at_contact"][k]
    pos, nrm, faces = _faces_at_home(sim)
    f = faces[best["name"]]
    i = int(f.sensors[0])
    centre = cov.evaluate_points(sim, pos[i:i + 1], nrm[i], f.u, f.v, "pipe60")
    assert pts["nearest_sensor"][k] > 0.04
    assert far_estimate > centre["estimate_at_contact"][0]
    assert far_estimate > sim.calibration.d_min and not pts["pipe60"]["covered"][k]
    assert pts["pipe60"]["stop_gap"][k] == 0.0
    # the report's worst estimate at contact is at least this point's
    assert best["kinds"]["pipe60"]["worst_estimate_at_contact_mm"] >= round(far_estimate * 1000, 2) - 0.01


def _denser_skin(skin: SensorSkin) -> SensorSkin:
    """The default skin plus a sensor midway between every pair of nearest neighbours on link 2's face."""
    idx = [i for i, l in enumerate(skin.link_names) if l == "link2"]
    p = skin.position_in_link[idx]
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    pitch = d.min()
    names, links = list(skin.names), list(skin.link_names)
    pos, nrm = list(skin.position_in_link), list(skin.normal_in_link)
    for a in range(len(idx)):
        for b in range(a + 1, len(idx)):
            if d[a, b] <= 1.1 * pitch:
                names.append(f"L2_mid{a}_{b}")
                links.append("link2")
                pos.append(0.5 * (p[a] + p[b]))
                nrm.append(skin.normal_in_link[idx[a]])
    return SensorSkin(names, links, np.array(pos), np.array(nrm), skin.disc_diameter, skin.ring_inner_diameter,
                      skin.ring_width, source="denser (test)")


def test_denser_skin_covers_at_least_as_much(default_map):
    """(c) Extra sensors midway between neighbours on link 2's face: the covered fraction for a 100 mm ball
    on that face is at least the default skin's, and the farthest point from a sensor comes closer."""
    dense = _denser_skin(load_skin(PUMA560_SKIN_GRID))
    assert dense.count > 27 + 22
    dsim = Simulation(SimConfig(skin=str(PUMA560_SKIN_GRID)), obstacles=[], skin=dense)
    dmap = cov.coverage_map(dsim, grid=COARSE, kinds=["sphere50"])
    base = next(f for f in default_map["faces"] if f["name"] == "L2")["kinds"]["sphere50"]
    new = next(f for f in dmap["faces"] if f["name"] == "L2")
    assert len(new["sensors"]) == dense.count - 22  # every extra sensor joined link 2's face
    assert new["kinds"]["sphere50"]["covered_fraction"] >= base["covered_fraction"]
    assert new["kinds"]["sphere50"]["farthest_from_sensor_mm"] < base["farthest_from_sensor_mm"]
    # the other faces did not change
    for name in ("L3_in", "L3_out"):
        a = next(f for f in default_map["faces"] if f["name"] == name)["kinds"]["sphere50"]
        b = next(f for f in dmap["faces"] if f["name"] == name)["kinds"]["sphere50"]
        assert a["covered_fraction"] == b["covered_fraction"]


def test_vectorised_readings_match_noiseless_readings(sim):
    """The vectorised evaluation equals one SensorPhysics.noiseless_readings call per obstacle."""
    pos, nrm, faces = _faces_at_home(sim)
    f = faces["L2"]
    uv, _ = skin_faces.face_grid(f, 0.05)
    pts = f.to_world(uv[::7])
    gap = np.linspace(0.0, 0.08, pts.shape[0])
    for kind in ("pipe60", "sphere10"):
        fast = cov._Evaluator(sim)
        slow = cov._Evaluator(sim)
        slow.vectorised = False
        a = fast.min_estimate(cov.KINDS[kind], pts, f.normal, f.u, gap)
        b = slow.min_estimate(cov.KINDS[kind], pts, f.normal, f.u, gap)
        assert fast.vectorised is True
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


def test_summary_is_consistent(default_map):
    s = default_map["summary"]["pipe60"]
    faces = default_map["faces"]
    assert s["points"] == sum(f["kinds"]["pipe60"]["points"] for f in faces)
    covered = sum(f["kinds"]["pipe60"]["covered_fraction"] * f["kinds"]["pipe60"]["points"] for f in faces)
    assert s["covered_fraction"] == pytest.approx(covered / s["points"], abs=1e-3)
    assert 0.0 < s["covered_fraction"] < 1.0
    assert 0.0 <= s["min_stop_gap_mm"] <= s["median_stop_gap_mm"] <= default_map["d_max_mm"]
    for f in faces:
        r = f["points"]["pipe60"]
        assert np.all(r["stop_gap"][~r["covered"]] == 0.0)
        assert np.all(r["estimate_at_contact"][r["covered"]] <= default_map["d_min_mm"] / 1000)


def test_cli_writes_the_three_files(tmp_path, capsys):
    """(d) The sub-command writes coverage.json / .md / .png."""
    out = tmp_path / "cov"
    assert main(["coverage", "--grid", "0.03", "--workers", "1", "--out", str(out)]) == 0  # pools: campaign tests
    for name in ("coverage.json", "coverage.md", "coverage.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    data = json.loads((out / "coverage.json").read_text())
    assert set(data["summary"]) == set(cov.KINDS)
    assert [f["name"] for f in data["faces"]] == ["L2", "L3_in", "L3_out", "L3_front", "L3_back"]
    assert "points" not in data["faces"][0]
    assert (out / "coverage.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "coverage.md").read_text()
    assert "## Skin-wide summary" in md and "| pipe60 |" in md
    assert "## Covering radius per face" in md
    printed = capsys.readouterr().out
    assert "pipe60" in printed and "| face | link | sensors | covering radius [mm] |" in printed
    # the default skin (the optimised layout): every face within 75 mm of a sensor (on this coarse grid)
    assert all(f["covering_radius_mm"] <= 75.0 for f in data["faces"]), [f["covering_radius_mm"] for f in data["faces"]]


def test_each_face_reports_its_covering_radius(default_map):
    """The first layout: the forearm's front and back faces (three sensors over 0.51 m) leave points more than
    150 mm from their nearest sensor, the other faces less than 90 mm."""
    faces = {f["name"]: f for f in default_map["faces"]}
    assert faces["L3_front"]["covering_radius_mm"] > 150 and faces["L3_back"]["covering_radius_mm"] > 150
    assert all(faces[n]["covering_radius_mm"] < 90 for n in ("L2", "L3_in", "L3_out"))
    table = cov.faces_table(default_map)
    assert all(f"| {name} |" in table for name in faces)


@pytest.mark.parametrize("args, expect", [
    (["--skin", "{tmp}/nope.toml"], ["nope.toml", "cannot read skin file"]),
    (["--pose", "sitting"], ["--pose", "sitting", "home"]),
    (["--kinds", "cube"], ["--kinds", "cube", "pipe60"]),
])
def test_cli_user_errors_are_one_line(tmp_path, capsys, args, expect):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    assert main(["coverage", *args, "--grid", "0.05", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("whap-console: error:") and "Traceback" not in err
    for s in expect:
        assert s in lines[0], (s, lines[0])
    assert not (tmp_path / "o").exists()


def test_cli_bad_grid_is_an_argparse_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["coverage", "--grid", "-1", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "expected a positive number" in capsys.readouterr().err
