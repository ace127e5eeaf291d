"""The numerical core never imports viser."""

import subprocess
import sys

CORE = [
    "whap_console.obstacles", "whap_console.robot_model", "whap_console.sensor_skin",
    "whap_console.sensor_jacobian", "whap_console.clearance", "whap_console.sensor_physics",
    "whap_console.whap_filter", "whap_console.differential_ik", "whap_console.simulation",
    "whap_console.control_step", "whap_console.strategies.registry", "whap_console.rotations",
    "whap_console.scenario", "whap_console.recording", "whap_console.loop", "whap_console.faults",
    "whap_console.compare", "whap_console.stress", "whap_console.input.arbiter", "whap_console.input.mapping",
]


def test_core_does_not_import_viser():
    code = ("import sys\n" + "".join(f"import {m}\n" for m in CORE) +
            "bad = [m for m in sys.modules if m == 'viser' or m.startswith('viser.')]\n"
            "assert not bad, bad\nprint('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
