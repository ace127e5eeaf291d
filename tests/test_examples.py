"""The numbered examples run as a user runs them (a fresh interpreter) and print what their docstrings say."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from whap_console.core.sensor_skin import load_skin
from whap_console.sim.scenes import fig6_sensors

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
NUMBER = r"(-?\d+(?:\.\d+)?)"


def run_example(name: str) -> str:
    env = dict(os.environ, MPLBACKEND="Agg")
    root = str(EXAMPLES.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.run([sys.executable, str(EXAMPLES / name)], capture_output=True, text=True, timeout=600,
                          cwd=root, env=env)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_every_example_has_a_test():
    tested = set(re.findall(r'run_example\("([^"]+)"\)', Path(__file__).read_text()))
    assert {p.name for p in EXAMPLES.glob("[0-9][0-9]_*.py")} == tested


def test_01_headless_step_loop():
    out = run_example("01_headless_step_loop.py")
    first = re.search(rf"clearance\s+{NUMBER} mm", out)
    assert 140.0 < float(first.group(1)) < 150.0  # the pipe starts 150 mm from the face
    final = re.search(rf"final: nearest sensor {NUMBER} mm .* clearance {NUMBER} mm, closest ever {NUMBER} mm",
                      out)
    assert final, out
    assert 25.0 < float(final.group(2)) < 35.0  # stopped about d_min = 30 mm from the pipe (32.6 measured)
    assert float(final.group(3)) > 25.0  # and never hit it


@pytest.mark.slow
def test_02_reproduce_fig6():
    out = run_example("02_reproduce_fig6.py")
    rows = re.findall(rf"{NUMBER} mm/s: filter starts at\s+{NUMBER} mm, reaches zero at\s+{NUMBER} mm, "
                      rf"arm rests\s+{NUMBER} mm", out)
    assert [float(r[0]) for r in rows] == [50.0, 200.0, 500.0], out
    for _, onset, zero, rest in rows:
        assert 95.0 < float(onset) <= 100.0  # the paper: the filter begins to decrease at about 100 mm
        assert 29.0 < float(zero) < 33.0  # ... and becomes zero at about 30 mm
        assert 29.5 < float(rest) < 31.0


@pytest.mark.slow  # two approaches in a fresh interpreter
def test_03_custom_skin():
    out = run_example("03_custom_skin.py")
    assert 'one entry: name = "L2_s0"; link = "link2"' in out
    paper = re.search(rf"paper skin : 49 sensors \(22 on the forearm\), whap: stops {NUMBER} mm", out)
    assert paper and 29.0 < float(paper.group(1)) < 31.0, out
    sparse = re.search(r"sparse skin: (\d+) sensors \((\d+) on the forearm\), whap: CONTACT", out)
    row = len(fig6_sensors(load_skin()))  # the example removes the Fig. 6 row
    assert sparse and (int(sparse.group(1)), int(sparse.group(2))) == (49 - row, 22 - row), out
    held = re.search(rf"sparse skin: \d+ sensors \(\d+ on the forearm\), whap_hold: stops {NUMBER} mm", out)
    assert held and 30.0 < float(held.group(1)) < 100.0, out  # the edge points' bound: short of the pipe


@pytest.mark.slow  # runs an example script; test_01 stays in the fast lane: over 1 s, the full run keeps it
def test_04_custom_strategy():
    out = run_example("04_custom_strategy.py")
    times = dict(re.findall(rf"(\w+)\s*: within 40 mm after {NUMBER} s", out))
    rests = dict(re.findall(rf"(\w+)\s*: .* rests {NUMBER} mm", out))
    assert set(times) == {"whap", "cautious_whap"}, out
    assert float(times["cautious_whap"]) > float(times["whap"]) + 0.2  # half speed inside d_max: later
    assert all(float(v) > 20.0 for v in rests.values())


def test_register_strategy_refuses_a_taken_or_bad_name():
    """The registration contract example 04 uses: a new name and a callable factory, or one clear error."""
    from whap_console.core.errors import ConfigError
    from whap_console.core.strategies.registry import register_strategy

    with pytest.raises(ConfigError, match="cannot register 'whap'"):
        register_strategy("whap", "again", lambda d_min, d_max: None)
    with pytest.raises(ConfigError, match="not callable"):
        register_strategy("example_not_callable", "bad", 42)
