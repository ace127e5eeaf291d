"""Bad files and bad command-line values end with ONE line on stderr that names the file, the line or field and
what is expected, exit code 2, and no traceback. Each case runs ``python -m whap_console.cli ...`` as a
subprocess, as a user would; in the fast lane (``-m "not slow"``) the cases without their own working folder run
in this process instead (:func:`support.cli`: the same ``main``, the same assertions, an exception would fail the
test), which saves an interpreter start-up per case."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import support

ROOT = Path(__file__).resolve().parent.parent
PUMA_URDF = ROOT / "assets" / "urdf" / "puma560.urdf"


def _first_fast(cases, every: int = 0, wrap: bool = False):
    """Parametrize cases: the first (and every ``every``-th) runs in the fast lane, the rest are ``slow`` (each
    case is a subprocess: the full suite runs them all)."""
    out = []
    for i, c in enumerate(cases):
        fast = i == 0 or (every and i % every == 0)
        values = (c,) if wrap or not isinstance(c, tuple) else c
        out.append(pytest.param(*values) if fast else pytest.param(*values, marks=pytest.mark.slow))
    return out


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    if support.FAST_LANE and cwd is None:
        return support.cli(*args)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "whap_console.cli", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT, env=env, timeout=timeout)


def assert_one_line_error(r: subprocess.CompletedProcess, *must_contain: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    line = lines[0]
    assert line.startswith("whap-console"), line
    assert "error:" in line
    for s in must_contain:
        assert s in line, (s, line)
    return line


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# --- command-line values ------------------------------------------------------------------------------
@pytest.mark.parametrize("args, expect", _first_fast([
    (["--port", "abc"], ["--port", "expected a port number", "'abc'"]),
    (["console", "--port", "99999"], ["--port", "expected a port number", "99999"]),
    (["--input-port", "-1"], ["--input-port", "expected a port number"]),
    (["--rate", "fast"], ["--rate", "expected a rate in [1, 100000] Hz"]),
    (["stress", "--episodes", "-3", "--out", "x"], ["--episodes", "expected a positive integer", "-3"]),
    (["stress", "--episodes", "0", "--out", "x"], ["--episodes", "expected a positive integer"]),
    (["stress", "--episodes", "ten", "--out", "x"], ["--episodes", "expected a positive integer"]),
    (["stress", "--episodes", "2", "--workers", "0", "--out", "x"], ["--workers", "expected a worker count"]),
    (["stress", "--out", "x"], ["--episodes", "required"]),
    (["stress", "--episodes", "2", "--out", "x", "--strategies", "bogus"],
     ["--strategies", "unknown strategy 'bogus'", "expected", "whap"]),
    (["stress", "--episodes", "2", "--out", "x", "--seed", "1.5"], ["--seed", "expected an integer seed"]),
    (["soak", "--seconds", "-1"], ["--seconds", "expected a duration"]),
    (["soak", "--rate", "abc"], ["--rate", "expected a rate"]),
    (["soak", "--rate", "nan"], ["--rate", "expected a rate"]),
    (["frobnicate"], ["invalid choice: 'frobnicate'", "choose from", "stress"]),
    (["reproduce", "fig9", "--out", "x"], ["invalid choice: 'fig9'", "fig6"]),
    (["info", "--bogus-flag"], ["unrecognized arguments", "--bogus-flag"]),
], every=4))
def test_bad_command_line_values(args, expect, tmp_path):
    assert_one_line_error(run_cli(*args, cwd=tmp_path), *expect)


@pytest.mark.slow  # subprocesses; the fast lane keeps one case of each kind
def test_missing_files(tmp_path):
    missing = str(tmp_path / "nope.toml")
    for args in (["validate", missing], ["info", "--scenario", missing], ["--scenario", missing]):
        assert_one_line_error(run_cli(*args), missing, "file not found", "expected")
    rec = str(tmp_path / "nope.whaprec")
    assert_one_line_error(run_cli("plot", rec, "--out", str(tmp_path / "o")), rec, "file not found")


@pytest.mark.parametrize("command", _first_fast([["stress", "--episodes", "1", "--workers", "1"],
                                                 ["reproduce", "fig3"], ["reproduce", "fig6"],
                                                 ["compare", "--strategies", "none"], ["coverage", "--grid", "0.05"]],
                                                wrap=True))
def test_unwritable_output_directory(tmp_path, command):
    blocker = write(tmp_path / "a_file", "x")
    out = str(blocker / "sub")
    assert_one_line_error(run_cli(*command, "--out", out), out, "--out", "expected a writable directory")


# --- scenario files ---------------------------------------------------------------------------------
SCENARIOS = {
    "syntax": ('[control]\nstrategy = "whap"\nrate_hz = = 3\n', ["line 3", "TOML syntax error", "expected valid TOML"]),
    "unknown_section": ('[robott]\nurdf = "builtin:puma560"\n', ["robott", "unknown section"]),
    "unknown_key": ('[control]\nstrategyy = "whap"\n', ["control.strategyy", "unknown key", "expected"]),
    "wrong_type": ('[[obstacle]]\ntype = "sphere"\nposition = [0.5, 0.0, 1.0]\nradius = "big"\n',
                   ["radius", "must be a number", "expected"]),
    "negative_size": ('[[obstacle]]\ntype = "sphere"\nposition = [0.5, 0.0, 1.0]\nradius = -0.1\n',
                      ["radius", "-0.1", "expected"]),
    "unknown_obstacle": ('[[obstacle]]\ntype = "cone"\nposition = [0.5, 0.0, 1.0]\n',
                         ["type", "unknown obstacle type", "sphere"]),
    "short_position": ('[[obstacle]]\ntype = "sphere"\nposition = [0.5, 0.0]\nradius = 0.1\n',
                       ["position", "expected"]),
    "unknown_strategy": ('[control]\nstrategy = "teleport"\n', ["control.strategy", "teleport", "whap"]),
    "calibration": ('[calibration]\nd_min = 0.1\nd_max = 0.05\n', ["calibration.d_max", "expected"]),
    "start_pose_limits": ('[robot]\nstart_pose = [0, 0, 0, 0, 9, 0]\n', ["robot.start_pose", "limits"]),
    "start_pose_name": ('[robot]\nstart_pose = "sitting"\n', ["robot.start_pose", "sitting", "home"]),
    "nan_noise": ('[sensors]\nnoise_rms = nan\n', ["sensors.noise_rms", "expected"]),
}


@pytest.mark.parametrize("case", _first_fast(sorted(SCENARIOS)))
def test_malformed_scenario(case, tmp_path):
    text, expect = SCENARIOS[case]
    f = write(tmp_path / f"{case}.toml", text)
    cmds = [["validate", str(f)]]
    if case in ("syntax", "negative_size"):  # the same loader behind the other commands
        cmds += [["info", "--scenario", str(f)], ["--scenario", str(f), "--port", "0"]]
    for cmd in cmds:
        assert_one_line_error(run_cli(*cmd), f.name, *expect)


# --- URDF files (reached through a scenario's robot.urdf) ---------------------------------------------
URDFS = {
    "not_xml": ("not xml <<<", ["line 1", "not well-formed XML", "expected a URDF"]),
    "unclosed": ('<?xml version="1.0"?>\n<robot name="r">\n  <link name="a">\n</robot>\n',
                 ["line 4", "not well-formed XML", "expected"]),
    "not_robot": ("<html/>", ["<html>", "not <robot>", "expected a URDF <robot>"]),
    "no_child": ('<robot name="r"><link name="a"/><joint name="j" type="revolute"><parent link="a"/>'
                 '<axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="1" effort="1"/></joint>'
                 '<link name="b"/></robot>', ["not a valid URDF", "missing a parent and/or child", "expected"]),
    "zero_velocity": ('<robot name="r"><link name="a"/><joint name="j" type="revolute"><parent link="a"/>'
                      '<child link="b"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="0" effort="1"/>'
                      '</joint><link name="b"/></robot>', ["joint j.limit.velocity", "got 0.0", "expected"]),
    "no_tool_frame": ('<robot name="r"><link name="a"/><joint name="j" type="revolute"><parent link="a"/>'
                      '<child link="b"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="1" effort="1"/>'
                      '</joint><link name="b"/></robot>', ["tool_frame", "tool0"]),
}


@pytest.mark.parametrize("case", _first_fast(sorted(URDFS)))
def test_malformed_urdf(case, tmp_path):
    text, expect = URDFS[case]
    urdf = write(tmp_path / f"{case}.urdf", text)
    sc = write(tmp_path / "scenario.toml", f'[robot]\nurdf = "{urdf.name}"\n')
    cmds = [["validate", str(sc)]] + ([["info", "--scenario", str(sc)]] if case == "not_xml" else [])
    for cmd in cmds:
        assert_one_line_error(run_cli(*cmd), urdf.name, *expect)


def test_scenario_pointing_to_a_missing_urdf_names_the_scenario_field(tmp_path):
    sc = write(tmp_path / "scenario.toml", '[robot]\nurdf = "nowhere.urdf"\n')
    assert_one_line_error(run_cli("validate", str(sc)), "scenario.toml", "robot.urdf", "nowhere.urdf",
                          "file not found", "expected")


def test_skin_that_does_not_fit_the_urdf(tmp_path):
    """A valid URDF with a skin naming a link it does not have: the skin file and sensor are named."""
    skin = write(tmp_path / "skin.toml", '[[sensor]]\nname = "s1"\nlink = "link9"\nposition = [0, 0, 0]\n'
                                         'normal = [0, 0, 1]\n')
    sc = write(tmp_path / "scenario.toml", f'[robot]\nurdf = "{PUMA_URDF}"\nskin = "{skin.name}"\n')
    assert_one_line_error(run_cli("validate", str(sc)), "skin.toml", "sensor 's1'.link", "link9", "link2")


# --- skin files -------------------------------------------------------------------------------------
SKINS = {
    "syntax": ('[[sensor]\nname = "s"\n', ["skin.toml", "not valid TOML", "line 1"]),
    "no_sensors": ('[skin]\ndisc_diameter = 0.02\n', ["sensor", "no [[sensor]] entries", "expected"]),
    "short_position": ('[[sensor]]\nname = "s"\nlink = "link2"\nposition = [0, 0]\nnormal = [0, 0, 1]\n',
                       ["sensor 's'.position", "expected a list of three numbers"]),
    "not_unit_normal": ('[[sensor]]\nname = "s"\nlink = "link2"\nposition = [0, 0, 0]\nnormal = [0, 0, 2]\n',
                        ["sensor 's'.normal", "length 2", "expected a unit vector"]),
    "duplicate": ('[[sensor]]\nname = "s"\nlink = "link2"\nposition = [0, 0, 0]\nnormal = [0, 0, 1]\n'
                  '[[sensor]]\nname = "s"\nlink = "link2"\nposition = [0, 0, 0]\nnormal = [0, 0, 1]\n',
                  ["sensor 's'.name", "duplicate", "expected unique names"]),
    "unknown_field": ('[[sensor]]\nname = "s"\nlink = "link2"\nposition = [0, 0, 0]\nnormal = [0, 0, 1]\n'
                      'colour = "red"\n', ["sensor 's'.colour", "unknown field", "expected"]),
    "bad_geometry": ('[skin]\ndisc_diameter = -1\n[[sensor]]\nname = "s"\nlink = "link2"\n'
                     'position = [0, 0, 0]\nnormal = [0, 0, 1]\n', ["skin.disc_diameter", "expected a positive"]),
}


@pytest.mark.parametrize("case", _first_fast(sorted(SKINS)))
def test_malformed_skin(case, tmp_path):
    text, expect = SKINS[case]
    skin = write(tmp_path / "skin.toml", text)
    sc = write(tmp_path / "scenario.toml", f'[robot]\nskin = "{skin.name}"\n')
    assert_one_line_error(run_cli("validate", str(sc)), "skin.toml", *expect)


# --- gamepad mapping files (reached through a scenario's input.mapping) -------------------------------
MAPPINGS = {
    "syntax": ('[gamepad\nvx = { axis = 0 }\n', ["line 1", "TOML syntax error", "expected valid TOML"]),
    "unknown_key": ('[gamepad]\nbogus = 1\n', ["gamepad.bogus", "unknown key", "expected one of"]),
    "no_section": ('[keyboard]\n', ["gamepad", "missing section", "expected a [gamepad] table"]),
    "unknown_section": ('[joystick]\n', ["joystick", "unknown section", "expected"]),
}


@pytest.mark.parametrize("case", _first_fast(sorted(MAPPINGS)))
def test_malformed_mapping(case, tmp_path):
    text, expect = MAPPINGS[case]
    pad = write(tmp_path / "pad.toml", text)
    sc = write(tmp_path / "scenario.toml", f'[input]\nmapping = "{pad.name}"\n')
    assert_one_line_error(run_cli("validate", str(sc)), "pad.toml", *expect)


def test_mapping_axis_used_twice(tmp_path):
    pad = write(tmp_path / "pad.toml", '[gamepad]\ndeadman_button = 4\n[gamepad.vx]\naxis = 1\n'
                                       '[gamepad.vy]\naxis = 1\n')
    sc = write(tmp_path / "scenario.toml", f'[input]\nmapping = "{pad.name}"\n')
    assert_one_line_error(run_cli("validate", str(sc)), "pad.toml", "gamepad.vy", "already used by")


def test_a_good_scenario_validates(tmp_path):
    """The control case: the same commands succeed on a shipped scenario."""
    from whap_console.core.paths import SCENARIO_DIR

    r = run_cli("validate", str(SCENARIO_DIR / "fig6_pipe.toml"))
    assert r.returncode == 0, r.stderr
    assert "ok" in r.stdout and r.stderr == ""
