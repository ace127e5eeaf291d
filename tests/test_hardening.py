"""Issue 13 item 7: what broke under attack ends in ONE line on stderr and exit 2 — never a traceback or a hang.

Each case runs the real command line (``python -m whap_console.cli``) as a subprocess, as a user would; the
library-level guards (speed limits in the loop, the quaternion check, the simulation's period range) are
tested where they live.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tests.test_cli_errors import assert_one_line_error, run_cli
from whap_console.core.errors import ConfigError
from whap_console.core.paths import PUMA560_SKIN, SCENARIO_DIR
from whap_console.core.rotations import validated_pose, validated_wxyz
from whap_console.core.sensor_skin import load_skin
from whap_console.core.toml_reader import MAX_DEPTH, loads_toml, nesting_depth
from whap_console.sim.loop import ControlLoop, SetSpeed
from whap_console.sim.simulation import MAX_LINEAR_SPEED, SimConfig, Simulation

DEEP = 5000


def _deep_array(key: str = "x") -> str:
    return f"{key} = " + "[" * DEEP + "]" * DEEP + "\n"


def _deep_dotted(key: str = "x") -> str:  # no recursion in the parser, but a 5000-deep table for whoever walks it
    return ".".join([key] * DEEP) + " = 1\n"


# --- deeply nested TOML --------------------------------------------------------------------------------------


@pytest.mark.parametrize("make", [_deep_array, _deep_dotted])
def test_deep_toml_is_one_config_error(make):
    with pytest.raises(ConfigError, match="nest"):
        loads_toml(make(), "deep.toml")
    assert nesting_depth(loads_toml("a = [[1], {b = [2]}]\n")) == 4 <= MAX_DEPTH  # document, a, {b}, [2]


@pytest.mark.slow
@pytest.mark.parametrize("where", ["scenario", "skin", "mapping"])
def test_deep_scenario_skin_and_mapping_files_on_the_command_line(tmp_path, where):
    deep = tmp_path / f"deep_{where}.toml"
    deep.write_text(_deep_array("bad") if where == "scenario" else
                    "[skin]\n" + _deep_array("bad") if where == "skin" else "[gamepad]\n" + _deep_array("vx"))
    sc = tmp_path / "scene.toml"
    if where == "scenario":
        sc = deep
    elif where == "skin":
        sc.write_text(f'[robot]\nskin = "{deep.name}"\n')
    else:
        sc.write_text(f'[input]\nmapping = "{deep.name}"\n')
    assert_one_line_error(run_cli("validate", str(sc)), str(deep), "nest")


# --- the skin: a sensor must sit on its link ---------------------------------------------------------------------


def _skin_with_first_sensor_at(tmp_path: Path, position) -> Path:
    text = Path(PUMA560_SKIN).read_text()
    skin = load_skin(PUMA560_SKIN)
    i = 0
    old = "position = [" + ", ".join(f"{v:.9g}" for v in skin.position_in_link[i]) + "]"
    lines, done = [], False
    for ln in skin.to_toml().splitlines():
        if not done and ln.replace(" ", "") == old.replace(" ", ""):
            ln, done = f"position = [{position[0]!r}, {position[1]!r}, {position[2]!r}]", True
        lines.append(ln)
    assert done and text  # the shipped skin has that sensor
    out = tmp_path / "skin.toml"
    out.write_text("\n".join(lines) + "\n")
    return out


@pytest.mark.slow
@pytest.mark.parametrize("position, expect", [((5.0, 0.0, 0.0), "mm from the surface of link"),
                                              ((1e308, 0.0, 0.0), "implausibly large"),
                                              ((0.0, 0.0, 1.5), "mm from the surface of link")])
def test_skin_sensor_off_its_link_is_refused(tmp_path, position, expect):
    skin = _skin_with_first_sensor_at(tmp_path, position)
    name = load_skin(PUMA560_SKIN).names[0]
    sc = tmp_path / "scene.toml"
    sc.write_text(f'[robot]\nskin = "{skin.name}"\n')
    assert_one_line_error(run_cli("validate", str(sc)), str(skin), f"sensor '{name}'.position", expect)


@pytest.mark.parametrize("position, expect", [((5.0, 0.0, 0.0), "from the surface"),
                                              ((1e308, 0.0, 0.0), "implausibly large"),
                                              ((0.0, 0.0, 1.5), "from the surface"),
                                              ((-0.0941, 0.0, 0.32), "from the surface")])  # 15 mm inside
def test_simulation_refuses_a_skin_off_its_links(tmp_path, position, expect):
    with pytest.raises(ConfigError, match=expect):
        Simulation(SimConfig(skin=str(_skin_with_first_sensor_at(tmp_path, position))))


def test_shipped_skins_lie_on_their_links():
    from whap_console.core.clearance import ClearanceModel
    from whap_console.core.robot_model import RobotModel

    robot = RobotModel.puma560()
    cm = ClearanceModel(robot)
    for f in sorted(Path(PUMA560_SKIN).parent.glob("*skin*.toml")):
        d = load_skin(f).check_on_surface(robot, cm)
        assert np.nanmax(d) < 1e-4, f  # all sensors on the collision faces (within 0.1 mm)


# --- numbers on the command line ---------------------------------------------------------------------------------


@pytest.mark.parametrize("args, expect", [
    (["stress", "--seed", "-1", "--episodes", "1", "--out", "x"], ["--seed", "expected an integer seed"]),
    (["soak", "--rate", "1e308"], ["--rate", "expected a rate in [1, 100000] Hz"]),
    (["soak", "--seconds", "1e308"], ["--seconds", "expected a duration"]),
    (["--rate", "1e-300"], ["--rate", "expected a rate in [1, 100000] Hz"]),
    (["--rate", "1e308"], ["--rate", "expected a rate"]),
    (["console", "--rate", "inf"], ["--rate", "expected a rate"]),
    (["coverage", "--grid", "1e-9", "--out", "x"], ["--grid", "expected a positive number in [0.001, 0.1] m"]),
    (["stress", "--workers", "100000", "--episodes", "1", "--out", "x"], ["--workers", "expected a worker count"]),
])
def test_out_of_range_numbers(args, expect, capsys):
    from whap_console.cli import main

    with pytest.raises(SystemExit) as exc:  # argparse: in-process (the subprocess path is test_cli_errors')
        main(args)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert exc.value.code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert all(s in lines[0] for s in expect), lines[0]


@pytest.mark.slow
def test_out_of_range_rate_from_a_shell():
    assert_one_line_error(run_cli("--rate", "1e-300"), "--rate", "expected a rate")


@pytest.mark.parametrize("host, expect", [("8.8.8.8", "cannot bind '8.8.8.8'"),
                                          ("no-such-host.invalid", "no-such-host.invalid"),
                                          ("", "--host")])
def test_foreign_or_unresolvable_host_is_refused_before_starting(host, expect):
    from whap_console.cli import check_host

    with pytest.raises(ConfigError, match="--host") as e:
        check_host(host)
    assert expect in str(e.value)
    check_host("127.0.0.1")  # loopback binds


@pytest.mark.slow
def test_foreign_host_from_a_shell_is_one_line_not_a_hang():
    r = run_cli("--host", "8.8.8.8", "--port", "0", timeout=60)  # a hang would hit the timeout
    assert_one_line_error(r, "--host", "cannot bind '8.8.8.8'")


def test_soak_bounds_its_buffers():
    from whap_console.tools.soak import soak

    with pytest.raises(ConfigError, match="steps"):
        soak(seconds=604800.0, rate=100000.0)
    with pytest.raises(ConfigError, match="rate"):
        soak(seconds=1.0, rate=1e308)


# --- the loop and the simulation's configuration ---------------------------------------------------------------


@pytest.mark.parametrize("dt", [1e300, 1e-308, 0.0, math.nan, 2.0])
def test_simulation_period_is_bounded(dt):
    with pytest.raises(ConfigError, match="dt"):
        SimConfig(dt=dt).validate()


def test_gui_speed_limits_hold_in_the_loop():
    loop = ControlLoop(Simulation.default())
    v0, w0 = loop.operator.v_max, loop.operator.w_max
    for v, w in ((1000.0, 1000.0), (math.inf, math.nan), (-1.0, 0.0), (MAX_LINEAR_SPEED * 1.01, 5.01)):
        loop.post(SetSpeed(v_max=v, w_max=w))
        loop.step_once()
        assert (loop.operator.v_max, loop.operator.w_max) == (v0, w0)
    loop.post(SetSpeed(v_max=MAX_LINEAR_SPEED, w_max=1.0))
    loop.step_once()
    assert (loop.operator.v_max, loop.operator.w_max) == (MAX_LINEAR_SPEED, 1.0)


@pytest.mark.parametrize("bad", [[math.nan, 0, 0, 0], [0, 0, 0, 0], [2.0, 0, 0, 0], [1, 0, 0], [math.inf, 0, 0, 1],
                                 "abc"])
def test_non_unit_or_non_finite_quaternions_are_refused(bad):
    with pytest.raises(ConfigError):
        validated_wxyz(bad)


def test_pose_validation_accepts_and_renormalises_unit_quaternions():
    q, p = validated_pose([1.0 + 1e-6, 0.0, 0.0, 0.0], [0.5, -0.2, 1.0])
    assert np.isclose(np.linalg.norm(q), 1.0, atol=1e-15) and np.array_equal(p, [0.5, -0.2, 1.0])
    for bad in ([math.nan, 0, 0], [1e3, 0, 0]):
        with pytest.raises(ConfigError, match="position"):
            validated_pose([1, 0, 0, 0], bad)


@pytest.mark.slow
def test_shipped_scenarios_still_validate():
    for f in sorted(Path(SCENARIO_DIR).glob("*.toml")):
        r = run_cli("validate", str(f))
        assert r.returncode == 0, r.stderr


def test_a_nan_drag_never_becomes_the_scene():
    """Defence in depth behind the console's quaternion check: the loop command with a NaN rotation (what a
    NaN quaternion gave) is refused by the simulation, the loop keeps running with the old pose."""
    from whap_console.core.rotations import rotation_from_wxyz
    from whap_console.sim.loop import UpdateObstacle

    loop = ControlLoop(Simulation.default())
    pipe = loop.sim.obstacles[0]
    for rot in (rotation_from_wxyz([math.nan, 0, 0, 0]), np.diag([1.0, 1.0, 2.0])):
        loop.post(UpdateObstacle(pipe.name, rotation_obstacle_to_world=rot))
        snap = loop.step_once()
        assert np.array_equal(loop.sim.obstacles[0].rotation_obstacle_to_world, pipe.rotation_obstacle_to_world)
        assert np.all(np.isfinite(snap.readings))
    loop.post(UpdateObstacle(pipe.name, position_in_world=(math.nan, 0.0, 1.0)))
    loop.step_once()
    assert np.array_equal(loop.sim.obstacles[0].position_in_world, pipe.position_in_world)
    assert len(loop.errors) == 3 and all("obstacle" in e for e in loop.errors)
