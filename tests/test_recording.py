"""Recording, loading, bit-exact re-simulation, replay cursor, plots and the CLI ``plot``."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from whap_console.core.errors import ConfigError
from whap_console.core.faults import install_faults
from whap_console.core.obstacles import Obstacle
from whap_console.core.paths import SCENARIO_DIR
from whap_console.io import recording as recording_mod
from whap_console.io.recording import (
    FORMAT_VERSION,
    Recorder,
    Recording,
    ReplayCursor,
    compare_resimulation,
    decode_array,
    encode_array,
    load_recording,
    resimulate,
)
from whap_console.io.scenario import build_simulation, load_scenario
from whap_console.sim.loop import Call, ControlLoop, HeldTwist, SetEnabled, SetStrategy
from whap_console.sim.scenes import waist_rotation_twist
from whap_console.tools.plot_recording import plot_recording

ROOT = Path(__file__).resolve().parent.parent
FIG6 = Path(SCENARIO_DIR) / "fig6_pipe.toml"
EXACT = ("q", "readings", "qd_filtered", "qd_ref", "qd_applied", "twist", "gain_pos", "gain_neg", "valid",
         "at_limit")


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "whap_console.cli", *args], capture_output=True, text=True,
                          env=env, cwd=str(ROOT), timeout=120)


def _stack(snaps, name):
    return np.array([getattr(s, name) for s in snaps])


def _assert_bit_exact(a, b, names=("q", "readings", "qd_filtered")):
    assert len(a) == len(b)
    for name in names:
        assert np.array_equal(_stack(a, name), _stack(b, name)), name


def _fig6_run(path, steps=300, **changes):
    """The Fig. 6 scene with a waist-rotation twist toward the pipe; the pipe moves at 1/3, the strategy
    changes at 2/3. Returns (original snapshots, recording path)."""
    sc = load_scenario(FIG6)
    sim = build_simulation(sc)
    for k, v in changes.items():
        setattr(sim.config, k, v)
    twist = waist_rotation_twist(sim.robot, 0.3)
    rec = Recorder(path, sim, sc)
    snaps = []
    for i in range(steps):
        if i == steps // 3:
            sim.set_obstacles([o.copy(position_in_world=o.position_in_world + [0.0, 0.02, 0.01])
                               for o in sim.obstacles])
        if i == 2 * steps // 3:
            sim.set_strategy("uniform_slowdown_matched")
        s = sim.step(twist)
        rec.append(s)
        snaps.append(s)
    return snaps, rec.close()


@pytest.fixture(scope="module")
def fig6_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "fig6.whaprec"
    snaps, p = _fig6_run(path)
    return snaps, p


# --- the recorded file ----------------------------------------------------------------------------------


def test_recording_holds_exact_states_and_metadata(fig6_recording):
    snaps, path = fig6_recording
    rec = load_recording(path)
    assert rec.frames == 300 and rec.path == path
    for name in EXACT + ("t", "step", "clearance", "manipulability", "damping", "near_singular"):
        assert np.array_equal(rec.arrays[name], _stack(snaps, name)), name
    assert np.array_equal(rec.arrays["sensor_distance"], _stack(snaps, "sensor_distance").astype(np.float32))
    m = rec.metadata
    assert m["format_version"] == FORMAT_VERSION and m["package_version"]
    assert m["seed"] == 0 and m["dt"] == 0.01 and m["strategy"] == "whap"
    assert len(m["joint_names"]) == 6 and len(m["sensor_names"]) == 49
    assert m["source_scenario"]["source"] == str(FIG6)
    assert "[[obstacle]]" in m["scenario_toml"] and m["gaps"] == []
    assert rec.scenario().name == "fig6_pipe"
    raw = Path(path).read_bytes()  # one file; its metadata is plain JSON right after the magic
    assert raw.startswith(recording_mod.codec.MAGIC + b"M")
    assert json.loads(raw[17:17 + int.from_bytes(raw[9:13], "little")])["dt"] == 0.01
    assert m["complete"] is True and m["frames"] == 300
    # the run is meaningful: the filter acted
    assert rec.arrays["gain"].min() < 0.5


def test_snapshot_rebuilds_every_attribute(fig6_recording):
    snaps, path = fig6_recording
    rec = load_recording(path)
    for i in (0, 99, 100, 150, 200, 299):
        a, b = rec.snapshot(i), snaps[i]
        for name in EXACT + ("gain", "distance_estimate", "clearance_by_link"):
            want = getattr(b, name)
            if name == "clearance_by_link":
                want = want.astype(np.float32).astype(float)
            assert np.array_equal(getattr(a, name), want), (i, name)
        assert (a.t, a.step, a.strategy, a.near_singular) == (b.t, b.step, b.strategy, b.near_singular)
        assert a.clearance == b.clearance and a.faults == b.faults
        assert [e[0] for e in a.events] == [e[0] for e in b.events]
    assert rec.snapshot(-1).step == snaps[-1].step
    with pytest.raises(IndexError):
        rec.snapshot(300)
    ev = rec.events_at(100)
    assert ev[0][0] == "obstacles" and isinstance(ev[0][1][0], Obstacle)
    assert rec.strategy_at(199) == "whap" and rec.strategy_at(200) == "uniform_slowdown_matched"
    o0, o1 = rec.obstacles_at(99)[0], rec.obstacles_at(100)[0]
    assert np.allclose(o1.position_in_world - o0.position_in_world, [0.0, 0.02, 0.01])
    assert rec.obstacle_state_index(99) == 0 and rec.obstacle_state_index(100) == 1


def test_resimulation_is_bit_exact(fig6_recording):
    snaps, path = fig6_recording
    rec = load_recording(path)
    again = resimulate(rec)
    _assert_bit_exact(snaps, again, ("q", "readings", "qd_filtered", "qd_ref", "gain_pos", "gain_neg",
                                     "clearance", "sensor_distance"))
    assert all(v is None for v in compare_resimulation(rec, again).values())
    assert again[150].strategy == "whap" and again[250].strategy == "uniform_slowdown_matched"


def test_resimulation_from_mid_session_with_delay_reset_and_pose_changes(tmp_path):
    sc = load_scenario(Path(SCENARIO_DIR) / "hazardous_waste_cell.toml")  # 28 ms command delay
    sim = build_simulation(sc)
    rng = np.random.default_rng(1)
    for _ in range(37):  # a session already under way: noise stream, delay pipeline, t all mid-run
        sim.step(rng.uniform(-0.2, 0.2, 6))
    rec = Recorder(tmp_path / "mid.whaprec", sim)
    snaps = []
    for i in range(120):
        if i == 20:
            sim.set_twist_frame("tool")
        if i == 40:
            sim.set_q(sim.q + 0.01)
        if i == 60:
            sim.reset(seed=7)
        if i == 80:
            sim.set_obstacles(sim.obstacles[:3])
        s = sim.step(rng.uniform(-0.2, 0.2, 6))
        rec.append(s)
        snaps.append(s)
    r = load_recording(rec.close())
    assert r.metadata["start"]["step"] == 37 and len(r.metadata["start"]["pipeline"]) == 3
    assert r.metadata["gaps"] == []
    assert r.arrays["step"][60] == 1  # the reset
    again = resimulate(r)
    _assert_bit_exact(snaps, again)
    assert all(v is None for v in compare_resimulation(r, again).values())
    assert len(r.obstacles_at(119)) == 3 and len(r.obstacles_at(79)) == 8


def test_resimulation_with_injected_faults(tmp_path):
    sim = build_simulation(load_scenario(FIG6))
    injector, monitor = install_faults(sim)
    twist = waist_rotation_twist(sim.robot, 0.2)
    for _ in range(10):
        sim.step(twist)
    rec = Recorder(tmp_path / "faults.whaprec", sim)
    snaps = []
    for i in range(150):
        if i == 20:
            injector.inject(30, "dead")
        if i == 40:
            monitor.bypass(30)
        if i == 60:
            injector.inject(31, "noisy")
        if i == 100:
            injector.clear(30)
            monitor.acknowledge(30)
        s = sim.step(twist)
        rec.append(s)
        snaps.append(s)
    r = load_recording(rec.close())
    assert r.faults_at(19) == [] and r.faults_at(45) == [(30, "dead", True)]
    assert r.snapshot(45).faults == snaps[45].faults
    again = resimulate(r)
    _assert_bit_exact(snaps, again, ("q", "readings", "qd_filtered", "valid"))
    assert [s.faults for s in again] == [s.faults for s in snaps]


def test_recording_through_the_control_loop(tmp_path):
    sim = build_simulation(load_scenario(FIG6))
    loop = ControlLoop(sim, input_source=HeldTwist((0.0, 0.4, 0.0, 0.0, 0.0, 0.0)))
    holder = {}

    def start(lp):
        holder["rec"] = Recorder(tmp_path / "loop.whaprec", lp.sim)
        lp.subscribe(holder["rec"].append)

    loop.post(SetEnabled(True))
    for _ in range(5):
        loop.step_once()
    loop.post(Call(start))
    snaps = []
    for i in range(80):
        if i == 30:
            loop.post(SetStrategy("whap_eq8"))
            ball = Obstacle.sphere("ball", [0.6, 0.0, 1.2], 0.05)
            loop.post(Call(lambda lp, ball=ball: lp.sim.set_obstacles(lp.sim.obstacles + [ball]), "add a ball"))
        snaps.append(loop.step_once())
    path = holder["rec"].close()
    loop.step_once()  # append after close: ignored
    r = load_recording(path)
    assert r.frames == 80
    _assert_bit_exact(snaps, resimulate(r))


def test_long_recording_spills_to_disk_and_cleans_up(tmp_path, monkeypatch):
    monkeypatch.setattr(recording_mod.recorder, "CHUNK_FRAMES", 16)
    snaps, path = _fig6_run(tmp_path / "long.whaprec", steps=100)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.whaprec"]  # no temp or partial files left
    r = load_recording(path)
    for name in EXACT:
        assert np.array_equal(r.arrays[name], _stack(snaps, name)), name


def test_recorder_lifecycle(tmp_path):
    sim = build_simulation(load_scenario(FIG6))
    rec = Recorder(tmp_path / "x.whaprec", sim)
    rec.append(sim.step(np.zeros(6)))
    assert rec.frames == 1
    p = rec.close()
    assert rec.close() == p and rec.closed
    rec.append(sim.step(np.zeros(6)))  # no-op
    assert load_recording(p).frames == 1
    empty = Recorder(tmp_path / "empty.whaprec", sim).close()
    r = load_recording(empty)
    assert r.frames == 0 and resimulate(r) == [] and r.arrays["q"].shape == (0, 6)
    d = Recorder(tmp_path / "gone.whaprec", sim)
    d.append(sim.step(np.zeros(6)))
    d.discard()
    assert not (tmp_path / "gone.whaprec").exists()
    with pytest.raises(ConfigError, match="folder does not exist"):
        Recorder(tmp_path / "no" / "such" / "dir.whaprec", sim)
    # a missed snapshot is noticed: re-simulation refuses rather than silently diverging
    g = Recorder(tmp_path / "gap.whaprec", sim)
    g.append(sim.step(np.zeros(6)))
    sim.step(np.zeros(6))
    g.append(sim.step(np.zeros(6)))
    r = load_recording(g.close())
    assert r.metadata["gaps"] == [1]
    with pytest.raises(ConfigError, match="gap"):
        resimulate(r)


def test_array_coding_is_lossless():
    rng = np.random.default_rng(0)
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 5e-324, 1.7976931348623157e308, -1.0])
    for a in (rng.normal(size=(57, 6)), np.cumsum(rng.normal(size=(40, 3, 2)), axis=0).astype(np.float32),
              np.tile(special, (9, 1)), rng.integers(-2 ** 62, 2 ** 62, size=(33,)), rng.random((20, 4)) > 0.5,
              np.zeros((0, 5))):
        raw, enc = encode_array(a)
        b = decode_array(raw, a.dtype.str, a.shape, enc)
        assert b.dtype == a.dtype and b.shape == a.shape
        assert a.tobytes() == b.tobytes()


def test_size_per_recorded_second(fig6_recording):
    _, path = fig6_recording
    rate = os.path.getsize(path) / 3.0  # 300 frames at 100 Hz
    assert rate < 80_000, f"{rate:.0f} bytes per recorded second"


# --- corrupt files --------------------------------------------------------------------------------------------


def _records(good: bytes):
    """[(kind, payload)] of a version-2 file."""
    codec = recording_mod.codec
    pos, out = len(codec.MAGIC), []
    while pos < len(good):
        kind, length, _ = codec._HEADER.unpack_from(good, pos)
        out.append((kind, good[pos + codec._HEADER.size:pos + codec._HEADER.size + length]))
        pos += codec._HEADER.size + length
    return out


def _rebuild(records) -> bytes:
    return recording_mod.codec.MAGIC + b"".join(recording_mod.codec.record_bytes(k, p) for k, p in records)


def _corruptions(good: bytes, tmp_path: Path):
    codec = recording_mod.codec
    recs = _records(good)
    meta = json.loads(recs[0][1])
    yield "missing", None
    yield "empty", b""
    yield "text", b"hello, not a recording\n"
    yield "magic_only", codec.MAGIC
    flipped = bytearray(good)
    for k in range(len(good) // 3, len(good) // 3 + 64):
        flipped[k] ^= 0x5A
    yield "flipped", bytes(flipped)
    yield "chunk_first", _rebuild(recs[1:])
    for label, m in (("newer", {**meta, "format_version": FORMAT_VERSION + 1}),
                     ("foreign", {**meta, "format": "something else"}),
                     ("missing_array", {**meta, "record_fields": {k: v for k, v in meta["record_fields"].items()
                                                                  if k != "readings"}}),
                     ("no_calibration", {k: v for k, v in meta.items() if k != "calibration"}),
                     ("short_names", {**meta, "sensor_names": meta["sensor_names"][:-3]}),
                     ("dt_zero", {**meta, "dt": 0.0}), ("dt_nan", {**meta, "dt": float("nan")})):
        yield label, _rebuild([(b"M", json.dumps(m).encode())] + recs[1:])


def test_corrupt_recordings_raise_config_error_naming_the_file(fig6_recording, tmp_path):
    _, path = fig6_recording
    good = Path(path).read_bytes()
    seen = []
    for label, data in _corruptions(good, tmp_path):
        p = tmp_path / f"{label}.whaprec"
        if data is not None:
            p.write_bytes(data)
        with pytest.raises(ConfigError) as info:
            load_recording(p)
        assert str(p) in str(info.value), (label, str(info.value))
        seen.append(label)
    assert len(seen) == 13
    out = _cli("plot", str(tmp_path / "text.whaprec"), "--out", str(tmp_path / "figs"))
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


# --- replay cursor ---------------------------------------------------------------------------------------------


def test_replay_cursor(fig6_recording):
    _, path = fig6_recording
    rec = load_recording(path)
    cur = ReplayCursor(rec)
    assert cur.index == 0 and not cur.playing and cur.frames == 300
    assert not cur.advance(1.0)  # paused: nothing moves
    cur.play()
    assert not cur.advance(0.004)  # less than one frame
    assert cur.advance(0.007) and cur.index == 1  # 11 ms accumulated -> one frame
    assert cur.advance(0.5) and cur.index == 51
    assert cur.time == pytest.approx(0.52)
    cur.set_speed(2.0)
    cur.advance(0.1)
    assert cur.index == 71
    cur.pause()
    assert not cur.advance(1.0) and cur.index == 71
    assert cur.seek(1000) == 299 and cur.at_end
    assert cur.seek(-5) == 0
    assert cur.seek_time(1.0) == 99 and cur.snapshot().step == rec.snapshot(99).step
    assert cur.step(3) == 102 and cur.step(-200) == 0
    # obstacle changes are reported once
    assert cur.obstacles_changed()
    cur.obstacles()
    assert not cur.obstacles_changed()
    cur.seek(150)
    assert cur.obstacles_changed() and len(cur.obstacles()) == 1 and not cur.obstacles_changed()
    # the end: stop there; play again restarts; loop wraps
    cur.seek(295)
    cur.set_speed(1.0)
    cur.play()
    assert cur.advance(1.0) and cur.index == 299 and not cur.playing
    assert cur.toggle() and cur.index == 0
    cur.loop = True
    cur.seek(298)
    cur.advance(0.03)
    assert cur.playing and cur.index == 1
    with pytest.raises(ValueError):
        cur.set_speed(0.0)
    empty = ReplayCursor(Recording({"frames": 0, "dt": 0.01, "start": {"obstacles": [], "strategy": "whap"}}, {}))
    empty.play()
    assert not empty.playing and not empty.advance(1.0) and empty.at_end


# --- plots and the CLI -------------------------------------------------------------------------------------------


def _is_rich_png(path: Path) -> bool:
    import matplotlib.image as mpimg

    data = path.read_bytes()
    if not data.startswith(b"\x89PNG\r\n\x1a\n") or len(data) < 20_000:
        return False
    img = mpimg.imread(path)
    return img.shape[0] > 300 and img.shape[1] > 600 and float(img[..., :3].std()) > 0.05


def test_plot_recording_writes_png_figures(fig6_recording, tmp_path):
    _, path = fig6_recording
    out = plot_recording(path, tmp_path / "figs")
    assert [p.name for p in out] == ["fig6_readings_filter.png", "fig6_joint_velocities.png", "fig6_clearance.png"]
    for p in out:
        assert _is_rich_png(p), p


@pytest.mark.slow  # subprocess; the fast lane keeps test_plot_recording_writes_png_figures
def test_cli_plot(fig6_recording, tmp_path):
    _, path = fig6_recording
    out = _cli("plot", str(path), "--out", str(tmp_path / "cli"))
    assert out.returncode == 0, out.stderr
    written = [Path(line) for line in out.stdout.split()]
    assert len(written) == 3 and all(_is_rich_png(p) for p in written)
