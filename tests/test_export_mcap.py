"""``whap-console export REC --mcap OUT``: the recording read back with the ``mcap`` package's own reader — every
channel's message count, schema and encoding, timestamps on the simulation clock, and values equal to the
recording's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from support import cli

from whap_console.core.paths import SCENARIO_DIR
from whap_console.io.recording import Recorder, load_recording
from whap_console.io.scenario import build_simulation, load_scenario
from whap_console.sim.scenes import waist_rotation_twist
from whap_console.tools.export_mcap import export_mcap

STEPS = 120
PER_FRAME = ["/joints/position", "/joints/velocity/commanded", "/joints/velocity/filtered",
             "/joints/velocity/applied", "/sensors/readings", "/sensors/estimates", "/filter/values", "/clearance",
             "/operator/twist", "/controller"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """The Fig. 6 approach: the pipe moves at 1/3, the strategy changes at 2/3 (two scene events)."""
    path = tmp_path_factory.mktemp("rec") / "run.whaprec"
    sc = load_scenario(Path(SCENARIO_DIR) / "fig6_pipe.toml")
    sim = build_simulation(sc)
    twist = waist_rotation_twist(sim.robot, 0.3)
    rec = Recorder(path, sim, sc)
    for i in range(STEPS):
        if i == STEPS // 3:
            sim.set_obstacles([o.copy(position_in_world=o.position_in_world + [0.0, 0.02, 0.01])
                               for o in sim.obstacles])
        if i == 2 * STEPS // 3:
            sim.set_strategy("none")
        rec.append(sim.step(twist))
    return rec.close()


def _read(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            json.loads(schema.data)  # a real JSON Schema document
            out.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    return out


def test_every_channel_reads_back_with_the_recordings_values(recording, tmp_path):
    out = export_mcap(recording, tmp_path / "run.mcap")
    msgs = _read(out)
    rec = load_recording(recording)
    assert rec.frames == STEPS
    for topic in PER_FRAME:
        assert len(msgs[topic]) == STEPS, topic
    events = [m for _, m in msgs["/events"]]
    expected_events = sum(len(rec.events_at(i)) for i in range(rec.frames))
    assert len(events) == expected_events and expected_events >= 2
    kinds = {(e["frame"], e["kind"]) for e in events}
    assert (STEPS // 3, "obstacles") in kinds and (2 * STEPS // 3, "strategy") in kinds
    strategy_event = next(e for e in events if e["kind"] == "strategy")
    assert strategy_event["data"] == "none"

    # timestamps: the simulation clock, (i + 1) · dt, in ns; monotonic
    stamps = [t for t, _ in msgs["/joints/position"]]
    assert stamps == [round((i + 1) * rec.dt * 1e9) for i in range(STEPS)]

    joints, sensors = rec.joint_names, rec.sensor_names
    for i in (0, STEPS // 2, STEPS - 1):
        q = msgs["/joints/position"][i][1]
        assert q["step"] == int(rec.arrays["step"][i]) and q["t"] == float(rec.arrays["t"][i])
        assert [q["position"][j] for j in joints] == rec.arrays["q"][i].tolist()
        cmd = msgs["/joints/velocity/commanded"][i][1]["velocity"]
        filt = msgs["/joints/velocity/filtered"][i][1]["velocity"]
        assert [cmd[j] for j in joints] == rec.arrays["qd_ref"][i].tolist()
        assert [filt[j] for j in joints] == rec.arrays["qd_filtered"][i].tolist()
        volts = msgs["/sensors/readings"][i][1]["voltage"]
        assert [volts[s] for s in sensors] == rec.arrays["readings"][i].tolist()
        est = msgs["/sensors/estimates"][i][1]["distance"]
        snap = rec.snapshot(i)
        assert np.allclose([est[s] for s in sensors], snap.distance_estimate, rtol=0, atol=0)
        gain = msgs["/filter/values"][i][1]["gain"]
        assert [gain[j] for j in joints] == snap.gain.tolist()
        clr = msgs["/clearance"][i][1]
        assert clr["clearance"] == snap.clearance
        tw = msgs["/operator/twist"][i][1]
        assert [tw["linear"][a] for a in "xyz"] + [tw["angular"][a] for a in "xyz"] == snap.twist.tolist()
    # the approach slows the arm: somewhere the filter cut a joint speed below the command
    gains = np.array([[m["gain"][j] for j in joints] for _, m in msgs["/filter/values"]])
    assert gains.min() < 1.0
    assert msgs["/controller"][-1][1]["strategy"] == "none" and msgs["/controller"][0][1]["strategy"] != "none"


def test_cli_export_and_errors(recording, tmp_path):
    out = tmp_path / "cli.mcap"
    r = cli("export", recording, "--mcap", out)
    assert r.returncode == 0, r.stderr
    assert len(_read(out)["/joints/position"]) == STEPS
    bad = tmp_path / "not_a_recording.whaprec"
    bad.write_text("hello")
    for args in ([str(bad), "--mcap", str(tmp_path / "x.mcap")],
                 [str(recording), "--mcap", str(tmp_path / "missing" / "x.mcap")]):
        r = cli("export", *args)
        assert r.returncode == 2, r.stderr
        lines = [l for l in r.stderr.splitlines() if l.strip()]
        assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
