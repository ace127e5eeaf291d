"""Scenario files: round trip, shipped examples, validation messages, the CLI ``validate``."""

import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from whap_console.core.errors import ConfigError
from whap_console.core.obstacles import Obstacle
from whap_console.core.paths import PUMA560_SKIN, SCENARIO_DIR
from whap_console.io import scenario as scenario_mod
from whap_console.io.scenario import (
    Scenario,
    build_simulation,
    load_scenario,
    loads_scenario,
    orientation_toml,
    parse_scenario,
    quaternion_wxyz_to_matrix,
    rpy_to_matrix,
    same_scene,
    save_scenario,
    scenario_from_simulation,
    scenario_to_toml,
    shipped_scenarios,
)
from whap_console.sim.simulation import SimConfig

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ["both_sides_forearm.toml", "fig6_pipe.toml", "hazardous_waste_cell.toml"]


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "whap_console.cli", *args], capture_output=True, text=True,
                          env=env, cwd=str(ROOT), timeout=120)


def _without_source(sc: Scenario) -> Scenario:
    return replace(sc, source=None)


# --- shipped examples -------------------------------------------------------------------------------------


def test_shipped_scenarios_are_listed():
    names = [p.name for p in shipped_scenarios()]
    for n in SHIPPED:
        assert n in names
    assert all(Path(p).parent == Path(SCENARIO_DIR) for p in shipped_scenarios())


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_validates_builds_and_is_clear_of_the_arm(name):
    path = Path(SCENARIO_DIR) / name
    text = path.read_text(encoding="utf-8")
    assert text.startswith("#") and "[[obstacle]]" in text and "quaternion_wxyz" in text  # documented header
    sc = load_scenario(path)
    assert sc.name == path.stem and sc.description and sc.obstacles
    assert sc.source == str(path)
    sim = build_simulation(sc)
    assert np.array_equal(sim.q, sc.start_pose)
    snap = sim.step(np.zeros(6))
    assert snap.clearance > 0.05, f"{name}: an obstacle is within {snap.clearance:.3f} m of the arm at the start"
    assert np.all(np.isfinite(snap.readings))


def test_fig6_scenario_is_the_papers_pipe():
    sc = load_scenario(Path(SCENARIO_DIR) / "fig6_pipe.toml")
    (pipe,) = sc.obstacles
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_skin import load_skin
    from whap_console.sim.scenes import fig6_pipe

    ref = fig6_pipe(RobotModel.puma560(), load_skin(), 0.2)  # reproduce fig6's pipe
    assert pipe.kind == ref.kind == "cylinder"
    assert np.array_equal(pipe.position_in_world, ref.position_in_world)
    assert np.array_equal(pipe.rotation_obstacle_to_world, ref.rotation_obstacle_to_world)
    assert (pipe.radius, pipe.length) == (ref.radius, ref.length)
    assert sc.config.noise_rms == 0.003 and sc.config.strategy == "whap"
    assert (sc.config.d_min, sc.config.d_max) == (0.03, 0.1)
    assert sc.start_pose_name == "home"


def test_hazardous_waste_cell_has_drums_pipes_wall_and_table():
    sc = load_scenario(Path(SCENARIO_DIR) / "hazardous_waste_cell.toml")
    kinds = {o.name: o.kind for o in sc.obstacles}
    assert sum(1 for n in kinds if n.startswith("drum")) >= 2
    assert sum(1 for n in kinds if n.startswith("pipe")) >= 2
    assert kinds["wall"] in ("plate", "box") and kinds["table"] == "box"
    assert sc.config.command_delay == 0.028


def test_both_sides_scenario_has_pipes_on_opposite_faces():
    sc = load_scenario(Path(SCENARIO_DIR) / "both_sides_forearm.toml")
    sim = build_simulation(sc)
    pos, nrm = sim.skin.world_poses(sim.robot.kinematics(sim.q))
    sides = []
    for o in sc.obstacles:
        k = int(np.argmin(np.linalg.norm(pos - o.position_in_world, axis=1)))
        assert sim.skin.link_names[k] == "link3"
        sides.append(nrm[k])
    assert len(sides) == 2 and float(sides[0] @ sides[1]) < -0.9


@pytest.mark.slow  # regenerates the assets: over 1 s, the full run keeps it
def test_generated_files_are_up_to_date():
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "generate_scenarios.py"), "--check"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


# --- round trip ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_round_trips(name, tmp_path):
    a = load_scenario(Path(SCENARIO_DIR) / name)
    scenario_mod._ORIENTATION_MEMO.clear()  # as in a fresh process: exactness must not depend on the memo
    b = load_scenario(save_scenario(a, tmp_path / name))
    c = load_scenario(save_scenario(b, tmp_path / ("again_" + name)))
    assert same_scene(_without_source(a), _without_source(b))
    assert same_scene(_without_source(b), _without_source(c))
    assert (tmp_path / name).read_text() == (tmp_path / ("again_" + name)).read_text().replace("again_", "")


CUSTOM = """
[scenario]
name = "custom"
description = "every feature: \\"quotes\\", unicode µ, a\\nnewline"

[robot]
urdf = "builtin:puma560"
skin = "skin_copy.toml"
start_pose = [0.1, 0.2, -0.3, 0.4, -0.5, 0.6]

[calibration]
d_min = 0.025
d_max = 0.12

[sensors]
noise_rms = 0.0
seed = 12345678901

[control]
strategy = "qp_damper"
rate_hz = 300
command_delay = 0.028
twist_frame = "tool"

[input]
mapping = "builtin:gamepad_default"

[[obstacle]]
type = "sphere"
name = "ball"
position = [0.5, 0.3, 1.0]
radius = 0.07

[[obstacle]]
type = "cylinder"
name = "slanted"
position = [0.4, -0.5, 0.9]
axis = [1, 1, 0.3]
radius = 0.04
length = 0.5

[[obstacle]]
type = "box"
name = "crate"
position = [0.9, 0.1, 0.2]
rpy = [0.1, -0.2, 0.3]
extents = [0.3, 0.4, 0.5]

[[obstacle]]
type = "plate"
name = "shield"
position = [0.0, 0.7, 1.0]
quaternion_wxyz = [0.9, 0.1, -0.3, 0.2]
width = 1.5
height = 1.2

[[obstacle]]
type = "box"
name = "matrix"
position = [-0.6, 0.0, 0.5]
rotation = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
extents = [0.2, 0.2, 0.2]
"""


def _custom(tmp_path) -> Path:
    shutil.copy(PUMA560_SKIN, tmp_path / "skin_copy.toml")
    p = tmp_path / "custom.toml"
    p.write_text(CUSTOM, encoding="utf-8")
    return p


@pytest.mark.parametrize("memo", [True, False])
def test_custom_scenario_round_trips_exactly(tmp_path, memo):
    a = load_scenario(_custom(tmp_path))
    assert a.start_pose_name is None and a.input_mapping.endswith("gamepad_default.toml")
    assert a.config.dt == 1.0 / 300 and a.config.seed == 12345678901 and a.config.twist_frame == "tool"
    assert a.config.skin == str((tmp_path / "skin_copy.toml").resolve())
    assert [o.kind for o in a.obstacles] == ["sphere", "cylinder", "box", "plate", "box"]
    assert a.obstacles[3].extents[2] == scenario_mod.PLATE_THICKNESS_DEFAULT
    assert np.allclose(a.obstacles[1].rotation_obstacle_to_world[:, 2],
                       np.array([1, 1, 0.3]) / np.linalg.norm([1, 1, 0.3]))
    assert np.array_equal(a.obstacles[2].rotation_obstacle_to_world, rpy_to_matrix([0.1, -0.2, 0.3]))
    if not memo:
        scenario_mod._ORIENTATION_MEMO.clear()
    sub = tmp_path / "sub"
    sub.mkdir()
    text = scenario_to_toml(a, relative_to=sub)
    assert 'skin = "../skin_copy.toml"' in text and 'mapping = "builtin:gamepad_default"' in text
    if memo:  # written back in the form it was read in
        assert "rpy = [0.1, -0.2, 0.3]" in text and "quaternion_wxyz = [0.9, 0.1, -0.3, 0.2]" in text
        assert "axis = [1.0, 1.0, 0.3]" in text
    (sub / "custom.toml").write_text(text, encoding="utf-8")
    b = load_scenario(sub / "custom.toml")
    assert same_scene(_without_source(a), _without_source(b))
    for oa, ob in zip(a.obstacles, b.obstacles, strict=False):
        assert np.array_equal(oa.rotation_obstacle_to_world, ob.rotation_obstacle_to_world)
        assert np.array_equal(oa.position_in_world, ob.position_in_world)
    # absolute paths when no folder is given; still the same scene
    c = loads_scenario(scenario_to_toml(a), source=None)
    assert same_scene(_without_source(a), _without_source(c))


def test_orientation_forms_are_exact_for_arbitrary_rotations():
    rng = np.random.default_rng(3)
    scenario_mod._ORIENTATION_MEMO.clear()
    for _ in range(30):
        rot = quaternion_wxyz_to_matrix(rng.normal(size=4))
        key, text = orientation_toml(rot)
        sc = loads_scenario(f'[[obstacle]]\ntype = "box"\nname = "b"\nposition = [0, 0, 0]\nextents = [1, 1, 1]\n'
                            f"{key} = {text}\n")
        assert np.array_equal(sc.obstacles[0].rotation_obstacle_to_world, rot), key


def test_scenario_from_simulation_saves_the_current_scene(tmp_path):
    sim = build_simulation(load_scenario(Path(SCENARIO_DIR) / "fig6_pipe.toml"))
    assert scenario_from_simulation(sim).start_pose_name == "home"
    for _ in range(20):
        sim.step([0.05, 0.0, 0.02, 0.0, 0.0, 0.0])
    moved = [o.copy(position_in_world=o.position_in_world + [0.0, 0.013, 0.0]) for o in sim.obstacles]
    sim.set_obstacles(moved + [Obstacle.plate("wall", [0.2, -0.8, 1.0], [0.2, 1.0, 0.0], 2.0, 2.0, 0.01),
                               Obstacle.sphere("ball", [0.8, 0.0, 0.4], 0.05)])
    sim.set_strategy("uniform_slowdown")
    sim.set_twist_frame("world")
    sc = scenario_from_simulation(sim, name="mine", description="saved from the console")
    assert sc.start_pose_name is None and np.array_equal(sc.start_pose, sim.q)
    scenario_mod._ORIENTATION_MEMO.clear()
    back = load_scenario(save_scenario(sc, tmp_path / "mine.toml"))
    assert same_scene(_without_source(back), sc)
    sim2 = build_simulation(back)
    assert np.array_equal(sim2.q, sim.q)
    assert sim2.config.strategy == "uniform_slowdown" and sim2.config.twist_frame == "world"
    for a, b in zip(sim.obstacles, sim2.obstacles, strict=False):
        assert np.array_equal(a.rotation_obstacle_to_world, b.rotation_obstacle_to_world)
        assert np.array_equal(a.half_sizes(), b.half_sizes())


def test_defaults_and_parse_scenario():
    sc = parse_scenario({}, None)
    assert sc.config == replace(SimConfig(), urdf=sc.config.urdf, skin=sc.config.skin)
    assert sc.obstacles == [] and sc.start_pose is None and sc.input_mapping is None
    sc = parse_scenario({"robot": {"urdf": "builtin:puma560_rail", "start_pose": "home"}}, "x/virtual.toml")
    assert sc.name == "virtual" and sc.start_pose.shape == (7,)
    assert build_simulation(sc).robot.n == 7


# --- malformed scenarios ------------------------------------------------------------------------------------

PIPE = '[[obstacle]]\ntype = "cylinder"\nname = "pipe"\nposition = [0.5, 0.2, 1.0]\nradius = 0.03\nlength = 0.6\n'

BAD = [
    ("unknown_section", "[robots]\nurdf = 'x'\n", "robots", "unknown section"),
    ("unknown_key", "[control]\nrate = 100\n", "control.rate", "unknown key"),
    ("wrong_type", '[sensors]\nnoise_rms = "3 mV"\n', "sensors.noise_rms", "must be a number"),
    ("nan", "[calibration]\nd_min = nan\n", "calibration.d_min", "nan"),
    ("d_order", "[calibration]\nd_min = 0.1\nd_max = 0.05\n", "calibration.d_max", "not above"),
    ("negative_radius", PIPE.replace("radius = 0.03", "radius = -0.03"), "obstacle 'pipe'.radius", "-0.03"),
    ("millimetres", PIPE.replace("radius = 0.03", "radius = 30"), "obstacle 'pipe'.radius", "<= 20"),
    ("unknown_type", PIPE.replace('"cylinder"', '"cone"'), "obstacle 'pipe'.type", "sphere | cylinder"),
    ("missing_type", '[[obstacle]]\nname = "p"\nposition = [0, 0, 0]\n', "obstacle 'p'.type", "missing"),
    ("size_for_other_type", PIPE + "extents = [1, 1, 1]\n", "obstacle 'pipe'.extents", "unknown key"),
    ("missing_size", PIPE.replace("length = 0.6\n", ""), "obstacle 'pipe'.length", "missing"),
    ("bad_position", PIPE.replace("[0.5, 0.2, 1.0]", "[0.5, 0.2]"), "obstacle 'pipe'.position", "3 finite"),
    ("two_orientations", PIPE + "axis = [0, 0, 1]\nrpy = [0, 0, 0]\n", "obstacle 'pipe'.rpy", "twice"),
    ("zero_axis", PIPE + "axis = [0, 0, 0]\n", "obstacle 'pipe'.axis", "zero"),
    ("bad_extents", '[[obstacle]]\ntype = "box"\nname = "b"\nposition = [0, 0, 0]\nextents = [0.1, -0.2, 0.1]\n',
     "obstacle 'b'.extents", "full extents"),
    ("not_a_rotation", PIPE + "rotation = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]\n", "obstacle 'pipe'.rotation",
     "not a rotation"),
    ("duplicate_name", PIPE + PIPE, "obstacle 'pipe'.name", "duplicate"),
    ("single_bracket", '[obstacle]\ntype = "sphere"\n', "obstacle", "[[obstacle]]"),
    ("unknown_strategy", '[control]\nstrategy = "magic"\n', "control.strategy", "whap"),
    ("bad_frame", '[control]\ntwist_frame = "base"\n', "control.twist_frame", "world | tool"),
    ("rate_and_dt", "[control]\nrate_hz = 100\ndt = 0.01\n", "control.dt", "both"),
    ("negative_seed", "[sensors]\nseed = -1\n", "sensors.seed", "integer"),
    ("missing_urdf", '[robot]\nurdf = "nowhere/arm.urdf"\n', "robot.urdf", "file not found"),
    ("unknown_builtin", '[robot]\nurdf = "builtin:ur5"\n', "robot.urdf", "builtin:puma560"),
    ("missing_mapping", '[input]\nmapping = "pad.toml"\n', "input.mapping", "file not found"),
    ("unknown_pose", '[robot]\nstart_pose = "crouch"\n', "robot.start_pose", "home"),
    ("pose_length", "[robot]\nstart_pose = [0, 0, 0]\n", "robot.start_pose", "6 joint values"),
    ("pose_limits", "[robot]\nstart_pose = [0, 0, 3.0, 0, 0, 0]\n", "robot.start_pose[2]", "outside"),
    ("toml_syntax", '[scenario]\nname = "x"\ndescription = "unterminated\n', "line 3", "TOML syntax error"),
]


@pytest.mark.parametrize("label,text,field,problem", BAD, ids=[b[0] for b in BAD])
def test_malformed_scenario_names_file_and_field(tmp_path, label, text, field, problem):
    path = tmp_path / f"{label}.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert str(path) in msg, msg
    assert field in msg, msg
    assert problem in msg, msg
    assert "\n" not in msg


def test_errors_in_referenced_files_name_those_files(tmp_path):
    bad_map = tmp_path / "pad.toml"
    bad_map.write_text("[gamepad]\nbogus = 1\n")
    p = tmp_path / "s.toml"
    p.write_text('[input]\nmapping = "pad.toml"\n')
    with pytest.raises(ConfigError, match=r"pad\.toml.*gamepad\.bogus"):
        load_scenario(p)
    skin = tmp_path / "skin.toml"
    skin.write_text('[[sensor]]\nname = "s1"\nlink = "link9"\nposition = [0, 0, 0]\nnormal = [0, 0, 1]\n')
    p.write_text('[robot]\nskin = "skin.toml"\n')
    with pytest.raises(ConfigError, match=r"skin\.toml.*sensor 's1'\.link"):
        load_scenario(p)
    with pytest.raises(ConfigError, match="file not found"):
        load_scenario(tmp_path / "absent.toml")


# --- the CLI --------------------------------------------------------------------------------------------------


@pytest.mark.slow  # subprocesses; the fast lane keeps test_a_good_scenario_validates
def test_cli_validate_ok_and_bad(tmp_path):
    for name in SHIPPED:
        out = _cli("validate", str(Path(SCENARIO_DIR) / name))
        assert out.returncode == 0, out.stderr
        assert "ok" in out.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text(PIPE.replace("radius = 0.03", "radius = -1"))
    out = _cli("validate", str(bad))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert "Traceback" not in out.stderr
    assert str(bad) in lines[0] and "obstacle 'pipe'.radius" in lines[0]
