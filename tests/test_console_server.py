"""Headless console tests: the real viser server, driven by a raw websocket client that speaks viser's protocol
(msgpack messages; server frames are zstd-compressed msgpack + binary buffers), exactly as the browser does:
``GuiUpdateMessage`` for sliders / checkboxes / dropdowns / buttons and ``TransformControls*Message`` for the
obstacle gizmo. No browser needed."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import viser
import zstandard
from console_wire import PageHeartbeat
from support import poll as _poll
from support import wait_for
from websockets.sync.client import connect

from whap_console.console.app import Console
from whap_console.console.viser_threads import LoopSafeEvent
from whap_console.core.rotations import rotation_from_wxyz, wxyz_from_rotation
from whap_console.sim.scenes import waist_rotation_twist


class ViserWire:
    """A minimal viser client: decodes the server's message windows, sends client messages."""

    def __init__(self, url: str, heartbeat: bool = True):
        self.heartbeat = None
        self.ws = connect(url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"],
                          open_timeout=10, max_size=None)
        self.messages: list[dict] = []
        self._lock = threading.Lock()
        self._dctx = zstandard.ZstdDecompressor()
        self._closed = False
        self._thread = threading.Thread(target=self._recv, daemon=True)
        self._thread.start()
        # viser registers a client (and runs on_client_connect) at its first camera report, as the browser sends
        self.send({"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [2.0, -2.0, 1.5],
                   "fov": 1.3, "near": 0.01, "far": 100.0, "image_height": 800, "image_width": 1280,
                   "look_at": [0.3, 0.0, 0.8], "up_direction": [0.0, 0.0, 1.0]})
        if heartbeat:  # the embedded input page beats, as a browser's does (the sliders need it)
            self.heartbeat = PageHeartbeat.for_wire(self)

    def _recv(self) -> None:
        try:
            while not self._closed:
                raw = self.ws.recv()
                if not isinstance(raw, bytes):
                    continue
                n_inner = int.from_bytes(raw[:8], "little")
                n_comp = int.from_bytes(raw[8:16], "little")
                inner = self._dctx.decompress(raw[16:16 + n_comp], max_output_size=n_inner)
                window = msgspec.msgpack.decode(inner)
                with self._lock:
                    self.messages.extend(window["messages"])
        except Exception:
            pass

    def send(self, msg: dict) -> None:
        self.ws.send(msgspec.msgpack.encode(msg))

    def close(self) -> None:
        self._closed = True
        if self.heartbeat is not None:
            self.heartbeat.close()
        self.ws.close()
        self._thread.join(2.0)

    # --- finding things ---------------------------------------------------------------------------------
    def find_gui(self, label: str, type_: str | None = None, timeout: float = 60.0) -> str:
        """uuid of the (last created) GUI element labelled ``label``."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self._lock:
                found = [m for m in self.messages if m.get("type", "").startswith("Gui")
                         and isinstance(m.get("props"), dict) and m["props"].get("label") == label
                         and (type_ is None or m["type"] == type_)]
            if found:
                return found[-1]["uuid"]
            time.sleep(0.05)
        raise AssertionError(f"no GUI element labelled {label!r}")

    def gui_values(self, uuid: str) -> list:
        with self._lock:
            return [m["updates"]["value"] for m in self.messages
                    if m.get("type") == "GuiUpdateMessage" and m.get("uuid") == uuid and "value" in m["updates"]]

    def find_gizmos(self, timeout: float = 60.0) -> list[str]:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self._lock:
                names = [m["name"] for m in self.messages if m.get("type") == "TransformControlsMessage"]
            if names:
                return names
            time.sleep(0.05)
        raise AssertionError("no transform controls")

    # --- acting like the browser ----------------------------------------------------------------------------
    def set_value(self, uuid: str, value) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})

    def click(self, uuid: str) -> None:
        self.set_value(uuid, True)

    def owner_of(self, name: str) -> str:
        """The owner of the gizmo ``name`` as the browser echoes it: viser stamps each scene node with its scope
        ("" = the shared scene, else this client's own scene, which shadows a shared node of the same name)."""
        with self._lock:
            found = [m.get("owner", "") for m in self.messages
                     if m.get("name") == name and m.get("type") == "TransformControlsMessage"]
        return found[-1] if found else ""

    def drag(self, gizmo: str, wxyz, positions, owner: str | None = None) -> None:
        """Grab the gizmo, move it through ``positions``, release (what three.js TransformControls sends; the
        browser echoes the gizmo's owner, default: the owner of the node of that name it received)."""
        owner = self.owner_of(gizmo) if owner is None else owner
        self.send({"type": "TransformControlsDragStartMessage", "name": gizmo, "owner": owner})
        for p in positions:
            self.send({"type": "TransformControlsUpdateMessage", "name": gizmo, "wxyz": [float(v) for v in wxyz],
                       "position": [float(v) for v in p], "owner": owner})
            time.sleep(0.02)
        self.send({"type": "TransformControlsDragEndMessage", "name": gizmo, "owner": owner})




def port_free(port: int) -> bool:
    """Whether a server could listen on ``port`` again (SO_REUSEADDR, as asyncio servers do: connections the
    server closed may sit in TIME_WAIT, which does not block a new listener)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind(("127.0.0.1", port))
        s.listen(1)
        return True
    except OSError:
        return False
    finally:
        s.close()


@pytest.mark.slow  # end-to-end console run; the fast lane keeps the token, scenario and record tests
def test_drive_drag_slow_stop_and_clean_shutdown():
    threads_before = {t.ident for t in threading.enumerate()}
    c = Console(port=0).start()
    port, input_port = c.port, c.input_server.port
    samples: list[tuple] = []
    c.loop.subscribe(lambda s: samples.append((s.t, s.q.copy(), float(np.linalg.norm(s.qd_applied)),
                                               s.clearance)))
    try:
        w = ViserWire(c.url)
        wait_for(lambda: c.arbiter.driver == "viser-0", 10, "the first browser to drive")
        # handle writes from the console's threads cannot race viser's loop (viser_threads): both buffers guarded
        assert c.ui_stats["viser_thread_guard"] is True
        assert type(c.server._websock_server._broadcast_buffer.message_event) is LoopSafeEvent
        assert [type(cl._websock_connection.get_message_buffer().message_event) for cl in
                c.server.get_clients().values()] == [LoopSafeEvent]
        enable = w.find_gui("Enable motion", "GuiCheckboxMessage")
        frame = w.find_gui("Twist frame", "GuiDropdownMessage")
        sliders = [w.find_gui(lbl, "GuiSliderMessage") for lbl in ("vx", "vy", "vz", "ωx", "ωy", "ωz")]
        gizmo = w.find_gizmos()[0]

        # --- drag the pipe 40 mm closer to the forearm, the way the browser's gizmo does ----------------------
        pipe = c.sim.obstacles[0]
        assert c.scene.robot is c.sim.robot  # the scene uses the simulation's model (read-only), not a second one
        sensors, _ = c.sim.skin.world_poses(c.sim.robot.kinematics(c.sim.robot.home))
        near = sensors[np.argmin(np.linalg.norm(sensors - pipe.position_in_world, axis=1))]
        toward = near - pipe.position_in_world
        toward[2] = 0.0
        toward /= np.linalg.norm(toward)
        start = pipe.position_in_world.copy()
        target = start + 0.040 * toward
        wxyz = wxyz_from_rotation(pipe.rotation_obstacle_to_world)
        w.drag(gizmo, wxyz, [start + f * (target - start) for f in np.linspace(0.2, 1.0, 5)])
        wait_for(lambda: np.linalg.norm(c.sim.obstacles[0].position_in_world - target) < 1e-6, 5,
                 "the pipe to follow the gizmo")
        wait_for(lambda: np.linalg.norm(c.obstacles[0].position_in_world - target) < 1e-6, 5,
                 "the scene to show the moved pipe")
        np.testing.assert_allclose(c.sim.obstacles[0].rotation_obstacle_to_world, pipe.rotation_obstacle_to_world,
                                   atol=1e-9)

        # --- tool frame, sliders for a waist-rotation approach at 0.1 m/s, motion on -------------------------
        w.set_value(frame, "tool")
        wait_for(lambda: c.sim.config.twist_frame == "tool", 5, "the tool frame")
        op = c.loop.operator
        twist = waist_rotation_twist(c.scene.robot, 0.10)
        fraction = np.round(twist / np.array([op.v_max] * 3 + [op.w_max] * 3), 2)
        assert np.all(np.abs(fraction) <= 1.0)
        for uuid, f in zip(sliders, fraction, strict=False):
            w.set_value(uuid, float(f))
        q_before = c.loop.latest().q.copy()
        time.sleep(0.3)
        assert np.allclose(c.loop.latest().q, q_before), "moved before Enable motion"
        w.set_value(enable, True)
        wait_for(lambda: c.loop.operator.enabled, 5, "motion enabled")
        t_enabled = c.loop.latest().t

        def stopped():
            recent = [s for s in samples if s[0] > t_enabled + 1.0]
            return len(recent) > 60 and max(s[2] for s in recent[-50:]) < 0.01

        wait_for(stopped, 20, "the arm to stop in front of the pipe", step=0.1)
        run = [s for s in samples if s[0] > t_enabled]
        speeds = np.array([s[2] for s in run])
        clearance = np.array([s[3] for s in run])
        assert np.linalg.norm(run[-1][1] - q_before) > 0.05, "the arm did not move"
        assert speeds.max() > 0.1, f"never moved fast: {speeds.max()}"
        peak = int(np.argmax(speeds))
        assert speeds[-1] < 0.1 * speeds.max(), "did not slow down"
        # it slowed down gradually (WHAP slowdown band), not a jump from full speed to zero
        assert np.any((speeds[peak:] < 0.7 * speeds.max()) & (speeds[peak:] > 0.2 * speeds.max()))
        assert clearance.min() >= 0.025, f"too close: {clearance.min() * 1000:.1f} mm"
        assert clearance[-1] < 0.06, f"stopped far from the pipe: {clearance[-1] * 1000:.1f} mm"

        # --- STOP zeroes the twist; the slider echo goes back to 0 -------------------------------------------
        stop_btn = w.find_gui("STOP", "GuiButtonMessage")
        w.click(stop_btn)
        wait_for(lambda: c.arbiter.current().status == "stopped", 5, "the stop")
        assert np.allclose(c.loop.operator_twist(), 0.0)
        wait_for(lambda: w.gui_values(sliders[1]) and w.gui_values(sliders[1])[-1] == 0.0, 5,
                 "the sliders to show zero")

        # --- a second browser is a viewer: its slider and its drag are refused ---------------------------------
        v = ViserWire(c.url)
        wait_for(lambda: "viser-1" in c.arbiter.clients(), 10, "the viewer")
        v_slider = v.find_gui("vy", "GuiSliderMessage")
        posts = c.arbiter.counters.get("posts_sliders", 0)
        v.set_value(v_slider, 0.9)
        time.sleep(0.5)
        with v._lock:  # a viewer gets no gizmo (the one gizmo lives in the driver's own scene) ...
            assert not [m for m in v.messages if m.get("type") == "TransformControlsMessage"]
        before = c.sim.obstacles[0].position_in_world.copy()
        # ... and a forged drag of the driver's gizmo, in the viewer's or the driver's scope, is refused
        v.drag(gizmo, wxyz, [before + np.array([0.0, 0.0, 0.2])], owner="")
        v.drag(gizmo, wxyz, [before + np.array([0.0, 0.0, 0.2])], owner=w.owner_of(gizmo))
        time.sleep(0.5)
        assert c.arbiter.counters.get("posts_sliders", 0) == posts
        np.testing.assert_allclose(c.sim.obstacles[0].position_in_world, before)
        assert c.arbiter.driver == "viser-0"

        # --- take control moves the driver role; the old driver's disconnect no longer matters ----------------
        v.click(v.find_gui("Take control", "GuiButtonMessage"))
        wait_for(lambda: c.arbiter.driver == "viser-1", 5, "the take-over")
        # the new driver drives; its disconnect zeroes the twist (no driver)
        v.set_value(v_slider, 0.5)
        wait_for(lambda: c.arbiter.current().status == "driving", 5, "driving after take-over")
        v.close()
        wait_for(lambda: c.arbiter.driver is None, 5, "the driver's disconnect")
        assert c.arbiter.current().status == "no driver"
        assert np.allclose(c.loop.operator_twist(), 0.0)
        w.close()
        assert not c.errors, c.errors
        assert not c.loop.errors, c.loop.errors
    finally:
        c.stop()

    # --- clean shutdown: no threads left, ports released -------------------------------------------------------
    def leftover():
        return [t for t in threading.enumerate() if t.ident not in threads_before and t.is_alive()]

    try:
        wait_for(lambda: not leftover(), 10, "threads to end")
    except AssertionError:
        raise AssertionError(f"threads left: {[t.name for t in leftover()]}") from None
    assert port_free(port), "viser port still bound"
    assert port_free(input_port), "input port still bound"


def test_token_protects_driving():
    c = Console(port=0, token="s3cret").start()
    try:
        w = ViserWire(c.url)
        wait_for(lambda: "viser-0" in c.arbiter.clients(), 10, "the client")
        assert c.arbiter.driver is None  # with a token nobody drives until they take control
        take = w.find_gui("Take control", "GuiButtonMessage")
        token = w.find_gui("Token", "GuiTextMessage")
        enable = w.find_gui("Enable motion", "GuiCheckboxMessage")
        w.set_value(enable, True)  # a viewer's switch is refused
        time.sleep(0.3)
        assert not c.loop.operator.enabled
        w.set_value(token, "wrong")
        w.click(take)
        time.sleep(0.3)
        assert c.arbiter.driver is None
        w.set_value(token, "s3cret")
        w.click(take)
        wait_for(lambda: c.arbiter.driver == "viser-0", 5, "control with the token")
        # the viewer's refused True may still be the checkbox's server-side value (the mirror back to False runs
        # in the UI thread, late on a loaded machine), and a takeover switches motion off when the console
        # notices it: toggle (a change viser reports for sure) until the driver's switch holds
        def enabled_by_driver() -> bool:
            w.set_value(enable, False)
            w.set_value(enable, True)
            return _poll(lambda: c.loop.operator.enabled, 3.0)  # one attempt; wait_for retries for 60 s

        wait_for(enabled_by_driver, 60, "motion enabled by the driver", step=0.05)
        w.close()
    finally:
        c.stop()


def test_gui_edits_obstacles_strategy_and_pose():
    c = Console(port=0).start()
    try:
        w = ViserWire(c.url)
        wait_for(lambda: c.arbiter.driver == "viser-0", 10, "driver")
        add = w.find_gui("Add", "GuiButtonGroupMessage")
        w.set_value(add, "sphere")
        wait_for(lambda: any(o.kind == "sphere" for o in c.sim.obstacles), 5, "the new sphere")
        name = next(o.name for o in c.sim.obstacles if o.kind == "sphere")
        wait_for(lambda: name in c.scene.obstacle_nodes, 5, "the sphere in the scene")
        dd = w.find_gui("Obstacle", "GuiDropdownMessage")
        wait_for(lambda: 0 in c.panels and name in c.panels[0].obstacle_dd.options, 5, "the dropdown to list it")
        w.set_value(dd, name)
        wait_for(lambda: c.panels[0]._selected == name, 5, "selection")

        def resized() -> bool:  # the editor's fields are rebuilt on selection: use the latest "Radius [m]"
            w.set_value(w.find_gui("Radius [m]", "GuiNumberMessage"), 0.08)
            return _poll(lambda: any(o.name == name and abs(o.radius - 0.08) < 1e-12 for o in c.sim.obstacles), 3)

        wait_for(resized, 60, "the resize", step=0.05)
        w.click(w.find_gui("Remove selected", "GuiButtonMessage"))
        wait_for(lambda: not any(o.name == name for o in c.sim.obstacles), 5, "the removal")
        # (the console's view too: a pose near the sphere would warn first instead of jumping)
        wait_for(lambda: not any(o.name == name for o in c.obstacles), 5, "the removal in the console")
        strategy = w.find_gui("Strategy", "GuiDropdownMessage")
        w.set_value(strategy, "uniform_slowdown")
        wait_for(lambda: c.sim.config.strategy == "uniform_slowdown", 5, "the strategy")
        pose = w.find_gui("Pose", "GuiButtonGroupMessage")
        w.set_value(pose, "qn")
        wait_for(lambda: np.allclose(c.loop.latest().q, c.sim.robot.named_poses["qn"]), 5, "pose qn")
        w.click(w.find_gui("Reset simulation", "GuiButtonMessage"))
        wait_for(lambda: np.allclose(c.loop.latest().q, c.sim.robot.home), 5, "reset to home")
        if c.faults_available:
            sensor = w.find_gui("Sensor", "GuiDropdownMessage")
            w.set_value(sensor, c.sim.skin.names[5])
            action = w.find_gui("Action", "GuiButtonGroupMessage")
            wait_for(lambda: c.panels[0].faults.sensor_dd.value == c.sim.skin.names[5], 5, "sensor choice")
            w.set_value(action, "inject")  # default kind: dead
            wait_for(lambda: any(int(f[0]) == 5 for f in c.loop.latest().faults), 5, "the injected fault")
            assert "sensor fault" in c.status_text(c.loop.latest())
            from whap_console.console import colors

            wait_for(lambda: c.scene._last_rgb is not None and tuple(c.scene._last_rgb[5]) == colors.FAULT, 5,
                     "the fault colour on the disk")
            w.set_value(action, "bypass")
            wait_for(lambda: any(int(f[0]) == 5 and f[2] for f in c.loop.latest().faults), 5, "the bypass")
            wait_for(lambda: tuple(c.scene._last_rgb[5]) == colors.BYPASSED, 5, "the bypass colour")
            w.set_value(action, "clear")
            wait_for(lambda: not c.loop.latest().faults, 5, "the cleared fault")
        show = w.find_gui("Show clearance line", "GuiCheckboxMessage")
        w.set_value(show, True)
        wait_for(lambda: c.scene.clearance_line.visible, 5, "the clearance line")
        pts = c.scene.clearance_line.points.reshape(2, 3)
        snap = c.loop.latest()
        assert abs(np.linalg.norm(pts[1] - pts[0]) - snap.clearance) < 0.02
        w.close()
        assert not c.errors, c.errors
    finally:
        c.stop()


def test_transforms_round_trip():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1, 1)
    r = rotation_from_wxyz(q)
    np.testing.assert_allclose(wxyz_from_rotation(r), q, atol=1e-12)
    # 180° rotations (the numerically hard branch)
    for axis in np.eye(3):
        rot = 2 * np.outer(axis, axis) - np.eye(3)
        np.testing.assert_allclose(rotation_from_wxyz(wxyz_from_rotation(rot)), rot, atol=1e-12)
    import pinocchio as pin

    from whap_console.core.rotations import wxyz_from_se3, xyzw_from_wxyz

    m = pin.SE3(r[0], np.zeros(3))
    np.testing.assert_allclose(wxyz_from_se3(m), q[0], atol=1e-12)
    np.testing.assert_allclose(pin.Quaternion(xyzw_from_wxyz(q[0])).matrix(), r[0], atol=1e-12)


@pytest.mark.slow  # records and replays through the GUI: over 1 s, the full run keeps it
def test_record_button_and_replay(tmp_path):
    c = Console(port=0, recordings_dir=tmp_path).start()  # GUI recordings live in the recordings folder
    try:
        w = ViserWire(c.url)
        wait_for(lambda: c.arbiter.driver == "viser-0", 10, "driver")
        path = tmp_path / "run.whaprec"
        w.set_value(w.find_gui("Recording file", "GuiTextMessage"), path.name)
        wait_for(lambda: 0 in c.panels and c.panels[0].replay_path.value == path.name, 5, "the file name")
        record = w.find_gui("Record", "GuiButtonMessage")
        w.click(record)
        wait_for(lambda: c.recorder is not None, 5, "recording")
        w.set_value(w.find_gui("vy", "GuiSliderMessage"), 0.4)
        w.set_value(w.find_gui("Enable motion", "GuiCheckboxMessage"), True)
        wait_for(lambda: c.recorder is not None and c.recorder.frames > 100, 10, "frames")
        w.set_value(w.find_gui("Enable motion", "GuiCheckboxMessage"), False)
        w.click(record)  # same button, now "Stop recording"
        def saved() -> bool:  # the file exists from the start (crash-safe): wait for the recorder's end record
            from whap_console.io.recording import load_recording

            try:
                return c.recorder is None and load_recording(path).complete
            except Exception:
                return False

        wait_for(saved, 10, "the saved file")

        w.click(w.find_gui("Open for replay", "GuiButtonMessage"))
        wait_for(lambda: c.replay is not None, 10, "replay mode")
        assert c.loop.paused
        frames = c.replay.recording.frames
        assert frames > 100
        timeline = w.find_gui("Timeline [s]", "GuiSliderMessage")

        def seeked() -> bool:  # the slider is enabled (and sized) by the panel's next sync, late under load
            w.set_value(timeline, 0.4)
            w.set_value(timeline, 0.5)
            return _poll(lambda: abs(c.replay.time - 0.5) < 0.011, 2)

        wait_for(seeked, 60, "the seek", step=0.05)
        snap = c.replay.current()
        wait_for(lambda: c.scene._last_q is not None and np.allclose(c.scene._last_q, snap.q), 5,
                 "the arm to show the recorded pose")
        w.set_value(w.find_gui("Play", "GuiCheckboxMessage"), True)
        wait_for(lambda: c.replay.time > 0.8, 5, "playback")
        steps = c.loop.stats.steps
        time.sleep(0.2)
        assert c.loop.stats.steps == steps or c.loop.latest() is None or c.loop.paused  # the loop does not step
        w.click(w.find_gui("Back to live", "GuiButtonMessage"))
        wait_for(lambda: c.replay is None and not c.loop.paused, 5, "live again")
        w.close()
        assert not c.errors, c.errors
    finally:
        c.stop()


@pytest.mark.slow  # end-to-end console run; the fast lane keeps the token, scenario and record tests
def test_run_console_exits_cleanly_on_sigint():
    """``whap-console`` in a subprocess: prints the URL, Ctrl-C (SIGINT) -> exit 0, port released."""
    import os
    import signal
    import subprocess
    import sys

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "whap_console.cli", "--port", str(port)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env, cwd=Path(__file__).resolve().parents[1])
    try:
        t_end = time.monotonic() + 180  # a deadline, not a timing: a cold clone on a loaded machine compiles first
        lines = []
        while time.monotonic() < t_end:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if f"http://127.0.0.1:{port}" in line and "open" in line:
                break
        assert any(f"http://127.0.0.1:{port}" in ln for ln in lines), "".join(lines)
        assert not port_free(port)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, out
        assert "Traceback" not in out, out
    finally:
        if proc.poll() is None:
            proc.kill()
    assert port_free(port)


@pytest.mark.slow  # a console per scenario: over 1 s, the full run keeps it
def test_console_opens_a_shipped_scenario():
    from whap_console.io.scenario import load_scenario, shipped_scenarios

    files = shipped_scenarios()
    assert files
    path = next((f for f in files if "waste" in f.name), files[0])
    sc = load_scenario(path)
    c = Console(port=0, scenario=path, rate=200).start()
    try:
        wait_for(lambda: c.loop.latest() is not None, 5, "the first step")
        assert [o.name for o in c.obstacles] == [o.name for o in sc.obstacles]
        assert set(c.scene.obstacle_nodes) == {o.name for o in sc.obstacles}
        assert abs(c.sim.config.dt - 0.005) < 1e-12
        wait_for(lambda: c.loop.stats.rate_hz > 150, 5, "200 Hz")
    finally:
        c.stop()


def test_an_edit_whose_callback_has_not_run_is_not_mirrored_back():
    """The UI thread's mirror leaves a driver's edit alone while its callback has not run (on a loaded machine
    viser's event loop ran an unchecked checkbox's callback after the 1.5 s grace: the mirror had put the old value
    back and the callback read it), and mirrors again once the callback ran and the grace is over."""
    from whap_console.console import panel as panel_mod

    c = Console(port=0).start()
    try:
        w = ViserWire(c.url)
        wait_for(lambda: 0 in c.panels and c.panels[0].ready and c.arbiter.driver == "viser-0", 30, "the panel")
        p = c.panels[0]
        cb = p.pose.filter_cb
        uuid = cb._impl.uuid
        t_msg = time.monotonic() - (panel_mod.EDIT_GRACE_S + 1.0)  # a message older than the grace
        c.gui_edits[uuid] = t_msg
        p._touched.pop(id(cb), None)
        assert p._recently_edited(cb)  # its callback has not run: still in flight
        p._touched[id(cb)] = t_msg - 0.5  # a touch from an earlier edit does not end this one
        assert p._recently_edited(cb)
        p._touched[id(cb)] = t_msg + 0.1  # the callback ran, and the grace since is over
        assert not p._recently_edited(cb)
        c.gui_edits[uuid] = time.monotonic() - panel_mod.EDIT_PENDING_MAX_S - 1.0
        p._touched.pop(id(cb), None)
        assert not p._recently_edited(cb)  # a message whose callback never came is not in flight for ever
        # and through the wire: unchecking the box hides the filter view for good (the callback touches it)
        w.set_value(w.find_gui("Show what the filter does", "GuiCheckboxMessage"), True)
        wait_for(lambda: c.filter_view.visible, 30, "the filter view on")
        w.set_value(w.find_gui("Show what the filter does", "GuiCheckboxMessage"), False)
        wait_for(lambda: not c.filter_view.visible, 30, "the filter view off")
        assert id(cb) in p._touched and p._touched[id(cb)] >= c.gui_edits[uuid]
        w.close()
    finally:
        c.stop()


def test_a_slow_start_says_why(monkeypatch, capsys):
    """A console that takes longer than ``SLOW_START_NOTICE_S`` to build (on a cold install it compiles the
    kernels and builds the edge guard, about a minute) prints one line saying so on stderr; a quick one does not."""
    from whap_console.console import app

    class Built(Exception):
        pass

    class SlowConsole:
        def __init__(self, **kwargs):
            wait_for(lambda: app.SLOW_START_NOTICE in capsys.readouterr().err, 30, "the notice")
            raise Built

    class QuickConsole:
        def __init__(self, **kwargs):
            raise Built

    monkeypatch.setattr(app, "SLOW_START_NOTICE_S", 0.05)
    monkeypatch.setattr(app, "Console", SlowConsole)
    with pytest.raises(Built):
        app.run_console(port=0)
    monkeypatch.setattr(app, "SLOW_START_NOTICE_S", 30.0)
    monkeypatch.setattr(app, "Console", QuickConsole)
    with pytest.raises(Built):
        app.run_console(port=0)
    assert app.SLOW_START_NOTICE not in capsys.readouterr().err
