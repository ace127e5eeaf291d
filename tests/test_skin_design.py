"""The optimised sensor layout (core/skin_design.py), its generated skin file, the layout rules and the
``design-skin`` / ``validate`` commands."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from support import cli

from whap_console.cli import main
from whap_console.core import skin_design as sd
from whap_console.core.clearance import ClearanceModel
from whap_console.core.errors import ConfigError
from whap_console.core.paths import PUMA560_SKIN, PUMA560_SKIN_GRID
from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_skin import SensorSkin, load_skin

OPTIMISED = PUMA560_SKIN  # the default skin is the optimised layout
GRID = PUMA560_SKIN_GRID  # the first layout, kept for comparison


@pytest.fixture(scope="module")
def robot():
    return RobotModel.puma560()


@pytest.fixture(scope="module")
def cm(robot):
    return ClearanceModel(robot)


@pytest.fixture(scope="module")
def faces(robot, cm):
    return sd.reference_faces(robot, cm)


@pytest.mark.slow  # the face sampling fixture (~2.7 s): over 1 s, the full run keeps it
def test_optimised_skin_covers_every_face_within_75_mm(faces):
    """Every sensed face: no point farther than 75 mm from its nearest sensor; the first layout leaves the
    forearm's front and back faces at ~185 mm (so the measure can fail)."""
    opt, paper = load_skin(OPTIMISED), load_skin(GRID)
    r_opt = sd.face_covering_radii(opt, faces)
    r_paper = sd.face_covering_radii(paper, faces)
    print({k: round(v * 1000, 1) for k, v in r_opt.items()}, {k: round(v * 1000, 1) for k, v in r_paper.items()})
    assert set(r_opt) == {"L2", "L3_in", "L3_out", "L3_front", "L3_back"}
    assert all(r <= 0.075 for r in r_opt.values()), r_opt
    assert r_paper["L3_front"] > 0.15 and r_paper["L3_back"] > 0.15
    assert max(r_opt.values()) < max(r_paper.values())
    # the edge term (Eq. W, w = 1.45 on the upper arm): its outline within 50 mm of a sensor; the covering radius
    # alone (w = 1) left it 60.2 mm (the outer sensors of the elbow half 42–53 mm inside the long edges)
    e_opt = sd.face_edge_distances(opt, faces)
    print({k: round(v * 1000, 1) for k, v in e_opt.items()})
    assert e_opt["L2"] <= 0.0505 < r_opt["L2"], (e_opt, r_opt)
    assert all(e <= r + 1e-12 for e, r in zip(e_opt.values(), r_opt.values(), strict=True))


def test_optimised_skin_keeps_the_papers_counts_and_spacing(robot, cm):
    skin = load_skin(OPTIMISED)
    assert skin.count == 49
    assert sum(link == "link2" for link in skin.link_names) == 27
    assert sum(link == "link3" for link in skin.link_names) == 22
    sd.check_layout(skin, robot, cm, spacing_min=0.050)  # every pair of a link ≥ 50 mm; on the surface
    nn = sd._nearest_same_link(skin)
    assert nn.min() >= 0.050 and nn.max() <= 0.120, (nn.min(), nn.max())


def test_default_skin_is_the_optimised_layout_and_the_grid_stays_selectable(tmp_path):
    """Everything loads the optimised layout by default; the first layout is one file, scenario key or config
    field away."""
    from whap_console.io.scenario import BUILTIN_SKIN, load_scenario
    from whap_console.sim.simulation import SimConfig, Simulation

    assert SimConfig().skin == str(PUMA560_SKIN) and load_skin().source == str(PUMA560_SKIN)
    default, grid = load_skin(), load_skin(GRID)
    assert default.count == grid.count == 49
    assert not set(default.names) & set(grid.names)  # two layouts, no name reused with another meaning
    assert Simulation.default().skin.names == default.names
    assert BUILTIN_SKIN["builtin:puma560_skin_grid"] == GRID
    f = tmp_path / "grid.toml"
    f.write_text('[robot]\nskin = "builtin:puma560_skin_grid"\n')
    assert load_scenario(f).config.skin == str(GRID)
    assert Simulation(SimConfig(skin=str(GRID)), obstacles=[]).skin.names == grid.names


def _rectangle_face(width=0.200, height=0.100, grid=0.005, ring=0.019) -> sd.DesignFace:
    us = np.arange(-width / 2 + grid / 2, width / 2, grid)
    vs = np.arange(-height / 2 + grid / 2, height / 2, grid)
    uu, vv = np.meshgrid(us, vs)
    pts = np.column_stack([uu.ravel(), vv.ravel()])
    inside = (np.abs(pts[:, 0]) <= width / 2 - ring) & (np.abs(pts[:, 1]) <= height / 2 - ring)
    return sd.DesignFace("rect", "link", np.zeros(3), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]),
                         np.array([0, 1.0, 0]), pts, pts[inside], width * height)


def test_design_face_finds_the_known_optimum_and_is_deterministic():
    """Two sensors on a 200 × 100 mm face: the optimum splits it into two squares, R = 50·√2 = 70.7 mm."""
    face = _rectangle_face()
    a = sd.design_face(face, 2, seed=3)
    b = sd.design_face(face, 2, seed=3)
    assert np.array_equal(a.uv, b.uv)
    assert a.radius <= 0.0707 + 0.004  # the grid's half diagonal
    assert np.linalg.norm(a.uv[0] - a.uv[1]) >= 0.050
    # the minimum spacing is a constraint: 4 sensors 120 mm apart do not fit on this face
    with pytest.raises(ConfigError, match="do not fit"):
        sd.design_face(face, 4, spacing_min=0.120)


def test_edge_points_are_the_faces_outline():
    """A 200 × 100 mm face on a 5 mm grid (40 × 20 points): its outline is the 116 points of the border rows."""
    face = _rectangle_face()
    assert face.points.shape[0] == 800 and face.edge.sum() == 116
    border = (np.abs(face.points[:, 0]) > 0.095) | (np.abs(face.points[:, 1]) > 0.045)
    assert np.array_equal(face.edge, border)


def _stadium_face(length=0.360, width=0.150, grid=0.005, ring=0.019) -> sd.DesignFace:
    """A flat stadium (the upper arm's shape, half its size): a ``length`` × ``width`` [m] face with round ends."""
    r, half = width / 2, length / 2
    us, vs = np.arange(-half + grid / 2, half, grid), np.arange(-r + grid / 2, r, grid)
    uu, vv = np.meshgrid(us, vs)
    pts = np.column_stack([uu.ravel(), vv.ravel()])

    def inside(p):
        cu = np.clip(p[:, 0], -(half - r), half - r)
        return r - np.hypot(p[:, 0] - cu, p[:, 1])

    pts = pts[inside(pts) > 0]
    return sd.DesignFace("stadium", "link", np.zeros(3), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]),
                         np.array([0, 1.0, 0]), pts, pts[inside(pts) >= ring], pts.shape[0] * grid * grid)


@pytest.mark.slow  # two designs of 7 sensors (~4 s)
def test_edge_term_moves_the_outer_sensors_to_the_edges():
    """Eq. W on a stadium face, 7 sensors: with the edge weight 1.45 the sensors sit nearer the outline and the
    outline nearer its sensors than with the covering radius alone (w = 1), which leaves slack at the long edges;
    the objective is max(R_interior, w·E)."""
    from scipy.spatial import cKDTree

    face = _stadium_face()
    plain = sd.design_face(face, 7, restarts=4)
    edged = sd.design_face(face, 7, restarts=4, edge_weight=1.45)
    outline = face.points[face.edge]

    def to_outline(lay):  # each sensor's distance to the face's outline, and the outline's to its nearest sensor
        return cKDTree(outline).query(lay.uv)[0], cKDTree(lay.uv).query(outline)[0]

    (s_plain, o_plain), (s_edged, o_edged) = to_outline(plain), to_outline(edged)
    print(plain.radius, plain.edge, edged.radius, edged.edge, s_plain.mean(), s_edged.mean(), np.median(o_plain),
          np.median(o_edged))
    assert plain.objective == plain.radius and np.isclose(plain.edge, o_plain.max())
    assert np.isclose(edged.edge, o_edged.max()) and edged.objective >= max(1.45 * edged.edge, edged.radius) - 1e-12
    assert edged.edge < plain.edge - 0.002  # the outline's worst point nearer a sensor
    assert np.median(o_edged) < np.median(o_plain) - 0.005  # and the outline as a whole
    assert s_edged.mean() < s_plain.mean() - 0.005  # the sensors moved outward
    assert np.array_equal(sd.design_face(face, 7, restarts=4, edge_weight=1.0).uv, plain.uv)  # w = 1: the default
    with pytest.raises(ConfigError, match="--edge-weight: got 0.5"):
        sd.design_face(face, 7, edge_weight=0.5)


def _skin_with(skin: SensorSkin, i: int, position=None, normal=None) -> SensorSkin:
    pos, nrm = skin.position_in_link.copy(), skin.normal_in_link.copy()
    if position is not None:
        pos[i] = position
    if normal is not None:
        nrm[i] = normal
    out = SensorSkin(list(skin.names), list(skin.link_names), pos, nrm)
    out.normal_in_link = nrm  # keep a non-unit normal as given
    return out


def _pair(skin):
    """``(a, b)``: a sensor of the Fig. 6 row and its nearest neighbour on its face (found by role, not name)."""
    from whap_console.sim.scenes import fig6_sensors

    a = skin.names.index(fig6_sensors(skin)[1])
    same = [j for j in range(skin.count) if j != a and skin.link_names[j] == skin.link_names[a]
            and skin.normal_in_link[j] @ skin.normal_in_link[a] > 0.99]
    b = min(same, key=lambda j: np.linalg.norm(skin.position_in_link[j] - skin.position_in_link[a]))
    return a, b


def _onto_ring(skin, a, b):
    """``b``'s centre moved 30 mm from ``a``'s, in the face plane: inside its 38 mm ring."""
    pa, pb, n = skin.position_in_link[a], skin.position_in_link[b], skin.normal_in_link[a]
    d = (pb - pa) - ((pb - pa) @ n) * n
    return pa + 0.030 * d / np.linalg.norm(d)


@pytest.mark.parametrize("case", ["overlap", "off_surface", "inside", "not_unit", "inward"])
def test_check_layout_names_the_sensor(robot, cm, case):
    skin = load_skin()
    i, b = _pair(skin)
    p, n = skin.position_in_link[i], skin.normal_in_link[i]
    a_, b_ = skin.names[i], skin.names[b]
    bad, match = {
        "overlap": (_skin_with(skin, b, position=_onto_ring(skin, i, b)),
                    f"'{a_}'.position: its ring overlaps sensor '{b_}'" if i < b
                    else f"'{b_}'.position: its ring overlaps sensor '{a_}'"),
        "off_surface": (_skin_with(skin, i, position=p + 0.010 * n), f"'{a_}'.position: is 10.0 mm off link 'link3'"),
        "inside": (_skin_with(skin, i, position=p - 0.008 * n), f"'{a_}'.position: is [0-9.]+ mm inside"),
        "not_unit": (_skin_with(skin, i, normal=1.2 * n), f"'{a_}'.normal: has length 1.2"),
        "inward": (_skin_with(skin, i, normal=-n), f"'{a_}'.normal: does not point out"),
    }[case]
    with pytest.raises(ConfigError, match=match):
        sd.check_layout(bad, robot, cm)


def _write_bad_skin(tmp_path):
    """The default skin with one sensor moved onto its neighbour's ring; returns ``(path, first, second)`` — the
    names the one-line error gives (the earlier sensor in the file first)."""
    skin = load_skin()
    a, b = _pair(skin)
    bad = _skin_with(skin, b, position=_onto_ring(skin, a, b))
    path = tmp_path / "bad_skin.toml"
    path.write_text(bad.to_toml())
    first, second = sorted((a, b))
    return path, skin.names[first], skin.names[second]


def test_validate_rejects_a_bad_skin_in_one_line(tmp_path):
    bad, first, second = _write_bad_skin(tmp_path)
    proc = cli("validate", bad)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert f"sensor '{first}'.position: its ring overlaps sensor '{second}'" in lines[0]
    for good in (OPTIMISED, GRID):
        ok = cli("validate", good)
        assert ok.returncode == 0 and "layout rules hold" in ok.stdout


def test_validate_rejects_a_non_unit_normal(tmp_path, capsys):
    skin = load_skin()
    i = skin.link_names.index("link2")
    path = tmp_path / "skin.toml"
    path.write_text(_skin_with(skin, i, normal=2.0 * skin.normal_in_link[i]).to_toml())
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"sensor '{skin.names[i]}'.normal: has length 2" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv, match", [
    (["--link", "link2"], "--link: got 'link2'"),
    (["--link", "link2=0"], "--link: got 'link2=0'"),
    (["--link", "link9=5"], "--link link9: unknown link"),
    (["--link", "link2=27", "--spacing", "0.12,0.05"], "--spacing"),
    (["--link", "link2=27", "--spacing", "0.02,0.12"], "rings of 38 mm overlap"),
    (["--link", "link2=27", "--edge-weight", "0.5"], "--edge-weight: got '0.5'"),
    (["--link", "link2=27", "--edge-weight", "1.2", "--edge-weight", "link2=1.3"], "--edge-weight: got"),
    (["--link", "link2=27", "--edge-weight", "link2=x"], "--edge-weight: got 'x'"),
    (["--link", "link3=22", "--edge-weight", "link2=1.4"], "--edge-weight link2: link 'link2' has no sensor budget"),
])
def test_design_skin_bad_arguments_are_one_line(tmp_path, capsys, argv, match):
    assert main(["design-skin", *argv, "--out", str(tmp_path / "s.toml")]) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1


def test_design_skin_rejects_a_bad_template(tmp_path, capsys):
    bad, first, _ = _write_bad_skin(tmp_path)
    assert main(["design-skin", "--template", str(bad), "--link", "link3=22", "--out", str(tmp_path / "s.toml")]) == 2
    err = capsys.readouterr().err
    assert f"sensor '{first}'.position: its ring overlaps" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_design_skin_command_writes_a_skin_and_its_coverage_report(tmp_path, faces):
    """The command end to end on the forearm's budget: progress on the terminal, the skin, the coverage map."""
    out = tmp_path / "forearm.toml"
    proc = subprocess.run([sys.executable, "-m", "whap_console.cli", "design-skin", "--link", "link3=22",
                           "--edge-weight", "link3=1.2", "--out", str(out)], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "allocation" in proc.stdout and "covering radius" in proc.stdout and "pipe60" in proc.stdout
    assert "edge weight 1.2" in proc.stdout and "| covering radius [mm] | edge distance [mm] |" in proc.stdout
    skin = load_skin(out)
    assert skin.count == 22 and set(skin.link_names) == {"link3"}
    mine = [f for f in faces if f.link == "link3"]
    radii, edges = sd.face_covering_radii(skin, mine), sd.face_edge_distances(skin, mine)
    assert all(r <= 0.075 for r in radii.values()), radii
    for name, e in edges.items():  # the report's table row of each face: its covering radius and edge distance
        assert f"| {name} | link3 | " in proc.stdout and f"| {radii[name] * 1000:.1f} | {e * 1000:.1f} |" in proc.stdout
    assert "edge weight link3 1.2" in out.read_text()
    report = tmp_path / "forearm_coverage"
    assert (report / "coverage.json").is_file() and (report / "coverage.png").stat().st_size > 10_000


@pytest.mark.slow
def test_generator_writes_the_committed_skins(tmp_path):
    """The committed skins are what scripts/generate_puma_assets.py writes: the first layout (build_skin) and
    the default, optimised one (seed 0, on the first layout's faces), byte for byte."""
    import importlib.util

    from whap_console.sim.scenes import fig6_sensors

    spec = importlib.util.spec_from_file_location("generate_puma_assets", PUMA560_SKIN.parents[2] / "scripts"
                                                  / "generate_puma_assets.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert gen.skin_toml(gen.build_skin(), gen.GRID_TITLE) == GRID.read_text()
    path = tmp_path / "opt.toml"
    sd.generate_optimised_puma_skin(path, GRID, fig6_sensors, progress=None)
    assert path.read_text() == OPTIMISED.read_text()
