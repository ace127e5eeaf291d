"""Issue 14's console of small parts and issue 17's remaining panel/scene features, headless through the real
viser server and the raw websocket client of ``test_console_server`` (what the browser sends):

* the loop's headless input source (:class:`~whap_console.sim.loop.HeldTwist`, the replacement of the removed
  ``SetSliderTwist``) and the estimate switch (``SetEstimate``, recorded and re-simulated bit for bit);
* the orientation field, the sensor highlight both ways (plot line buttons ↔ sensor disk click), Pause and the
  time slider over the 60 s plot history, the STOP latch line, the estimate selector;
* the structure: services and per-folder widgets with ``build`` / ``bind`` / ``sync``."""

from __future__ import annotations

import numpy as np
import pytest
from support import wait_for
from test_console_readable import _click_node, _driver, _markdown, _messages
from test_console_server import ViserWire

from whap_console.console import labels
from whap_console.console.app import PLOT_HISTORY_S, Console
from whap_console.console.plots import PlotHistory, most_active
from whap_console.console.services.obstacles import rotation_from_rpy_deg, rpy_deg_from_rotation
from whap_console.console.widgets.motion import stop_latch_text
from whap_console.sim.loop import Call, ControlLoop, HeldTwist, SetEnabled, SetEstimate, Stop
from whap_console.sim.simulation import Simulation


@pytest.fixture
def console():
    c = Console(port=0).start()
    try:
        yield c
    finally:
        c.stop()


# --- headless: the loop's input source and the estimate ------------------------------------------------------
def test_held_twist_is_the_headless_input_and_stop_zeroes_it():
    held = HeldTwist((0.0, 0.4, 0.0, 0.0, 0.0, 0.0))
    loop = ControlLoop(Simulation.default(), input_source=held)
    loop.post(SetEnabled(True))
    q0 = loop.sim.q.copy()
    for _ in range(10):
        snap = loop.step_once()
    assert loop.operator.input_status == "driving"
    assert np.linalg.norm(snap.q - q0) > 1e-3  # the held twist moved the arm
    loop.post_priority(Stop(source="test"))
    snap = loop.step_once()
    assert np.allclose(loop.operator_twist(), 0.0) and np.allclose(snap.qd_ref, 0.0)
    assert loop.operator.input_status == "holding zero"
    # without a source the twist is zero, whatever Enable motion says
    bare = ControlLoop(Simulation.default())
    bare.post(SetEnabled(True))
    bare.step_once()
    assert np.allclose(bare.operator_twist(), 0.0) and bare.operator.input_status == "no input"
    assert not hasattr(bare.operator, "slider_fraction")


@pytest.mark.slow  # re-simulates a recording (~2.5 s): over 1 s, the full run keeps it
def test_set_estimate_switches_the_controller_and_resimulates_bit_for_bit(tmp_path):
    from whap_console.io.recording import Recorder, load_recording, resimulate

    loop = ControlLoop(Simulation.default(), input_source=HeldTwist((0.0, 0.4, 0.0, 0.0, 0.0, 0.0)))
    holder = {}
    loop.post(SetEnabled(True))
    for _ in range(3):
        loop.step_once()

    def start(lp) -> None:
        holder["rec"] = Recorder(tmp_path / "est.whaprec", lp.sim)
        lp.subscribe(holder["rec"].append)

    loop.post(Call(start))
    snaps = []
    for i in range(120):
        if i == 40:
            loop.post(SetEstimate("fusion"))
        if i == 90:
            loop.post(SetEstimate("single"))
        snaps.append(loop.step_once())
        if i == 40:
            assert loop.sim.config.estimate == "fusion" and loop.sim.controller.fusion is not None
            assert any(e[0] == "estimate" and e[1] == "fusion" for e in snaps[-1].events)
    assert loop.sim.config.estimate == "single" and loop.sim.controller.fusion is None
    again = resimulate(load_recording(holder["rec"].close()))
    for a, b in zip(snaps, again, strict=True):
        assert np.array_equal(a.q, b.q) and np.array_equal(a.qd_filtered, b.qd_filtered)
    loop.post(SetEstimate("nonsense"))
    loop.step_once()
    assert loop.sim.config.estimate == "single" and "estimate" in loop.errors[-1]


def test_rpy_orientation_round_trip():
    for rpy in ((0.0, 0.0, 0.0), (30.0, -20.0, 75.0), (90.0, 0.0, 0.0)):
        rot = rotation_from_rpy_deg(rpy)
        assert np.allclose(rot @ rot.T, np.eye(3)) and np.isclose(np.linalg.det(rot), 1.0)
        np.testing.assert_allclose(rpy_deg_from_rotation(rot), rpy, atol=1e-9)
    # URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll); roll 90 deg takes local z onto world -y
    np.testing.assert_allclose(rotation_from_rpy_deg((90.0, 0.0, 0.0))[:, 2], [0.0, -1.0, 0.0], atol=1e-12)


def test_plot_history_keeps_60_s_and_windows_by_time():
    class S:  # the fields PlotHistory reads
        def __init__(self, t):
            self.t, self.readings, self.gain = t, np.full(3, t), np.zeros(2)
            self.qd_ref = self.qd_filtered = np.zeros(2)
            self.clearance, self.distance_estimate = 0.1, np.full(3, 0.2)

    h = PlotHistory(2, 3, window_s=PLOT_HISTORY_S)
    for k in range(int(70 / 0.04)):
        h.push(S(k * 0.04))
    a = h.arrays()
    assert 59.9 <= a["t"][-1] - a["t"][0] <= 60.0  # 60 s kept, the older 10 s dropped
    w = h.window(50.0)
    assert w["t"][-1] == pytest.approx(50.0) and w["t"][0] > 42.0 - 1e-9 and w["t"][0] < 42.1
    assert h.window(5.0) is None  # before the history


def test_a_highlighted_sensor_stays_on_a_line():
    readings = np.full((10, 6), 5.0)
    readings[:, 0] = readings[:, 1] = 4.0  # sensors 0 and 1 active
    out = most_active(readings, 5.0, None, k=3, pinned=5)
    assert 5 in out and 0 in out and 1 in out
    assert most_active(readings, 5.0, out, k=3, pinned=5) == out  # stable
    assert most_active(readings, 5.0, [0, 1, 2], k=3, pinned=1) == [0, 1, 2]  # already on its line


def test_stop_latch_text_says_how_to_resume():
    assert stop_latch_text("driving", "sliders") == ""
    assert "move a slider" in stop_latch_text("stopped", "sliders")
    assert "deadman" in stop_latch_text("stopped", "gamepad")


# --- the console ---------------------------------------------------------------------------------------------
def test_console_is_an_app_with_services_and_per_folder_widgets(console):
    from whap_console.console.services.driver import DriverPolicy
    from whap_console.console.services.faults import FaultService
    from whap_console.console.services.obstacles import ObstacleEditor
    from whap_console.console.services.recording import RecordingService
    from whap_console.console.widgets.base import Widget

    c = console
    assert isinstance(c.policy, DriverPolicy) and isinstance(c.recordings, RecordingService)
    assert isinstance(c.faults, FaultService) and isinstance(c.editor, ObstacleEditor)
    w = _driver(c)
    p = c.panels[0]
    assert len(p.widgets) == 9 and all(isinstance(x, Widget) for x in p.widgets)
    for x in p.widgets:
        assert callable(x.build) and callable(x.bind) and callable(x.sync)
    w.close()


def test_orientation_field_rotates_the_obstacle_through_the_loop(console):
    c = console
    w = _driver(c)
    rpy = w.find_gui("Orientation rpy [deg]", "GuiVector3Message")
    wait_for(lambda: c.loop.latest() is not None, 5, "a snapshot")
    w.set_value(rpy, [30.0, -20.0, 45.0])
    want = rotation_from_rpy_deg((30.0, -20.0, 45.0))
    wait_for(lambda: np.allclose(c.sim.obstacles[0].rotation_obstacle_to_world, want, atol=1e-9), 10,
             "the pipe rotated in the simulation")
    pos = c.sim.obstacles[0].position_in_world.copy()
    wait_for(lambda: np.allclose(c.obstacles[0].rotation_obstacle_to_world, want, atol=1e-9), 10,
             "the console's copy, from the loop's obstacles event")
    np.testing.assert_allclose(pos, c.editor.initial[0].position_in_world)  # the position is kept
    # the scene follows (the obstacle frame's orientation)
    from whap_console.core.rotations import wxyz_from_rotation

    frame = c.scene.obstacle_nodes["pipe"]["frame"]
    wait_for(lambda: np.allclose(np.abs(np.dot(frame.wxyz, wxyz_from_rotation(want))), 1.0, atol=1e-6), 10,
             "the frame rotated")
    # a viewer's edit is refused
    v = ViserWire(c.url)
    wait_for(lambda: 1 in c.panels and c.panels[1].ready, 10, "the viewer's panel")
    v.set_value(v.find_gui("Orientation rpy [deg]", "GuiVector3Message"), [0.0, 0.0, 0.0])
    wait_for(lambda: c.loop.stats.steps > 50, 10, "steps")
    assert np.allclose(c.sim.obstacles[0].rotation_obstacle_to_world, want, atol=1e-9)
    v.close()
    w.close()
    assert not c.errors, c.errors


def test_highlight_from_the_plot_buttons_and_from_a_sensor_click(console):
    c = console
    w = _driver(c)
    p = c.panels[0]
    wait_for(lambda: c.loop.latest() is not None and c.history.count > 3, 10, "plotted samples")
    bg = w.find_gui("Highlight", "GuiButtonGroupMessage")
    w.set_value(bg, "#2")
    line2 = p.plots.active[1]
    wait_for(lambda: c.scene.highlight_of(0) == line2, 10, "the ring on line #2's sensor")
    def rings() -> list[dict]:
        with w._lock:
            return [m for m in w.messages if str(m.get("name", "")).endswith("/highlight")
                    and m.get("type") != "RemoveSceneNodeMessage"]

    wait_for(rings, 10, "the ring in the browser")
    ring = rings()
    assert ring[-1]["name"] == f"/robot/{c.sim.skin.link_names[line2]}/highlight"
    assert ring[-1].get("owner", "") != ""  # in this browser's own scene
    names = p.plots.reading_names._impl.uuid
    wait_for(lambda: any("★" in t and c.sim.skin.names[line2] in t for t in _markdown(w, names)), 10,
             "★ on the line's name")
    # the other way round: click a sensor disk that is not plotted -> it gets a line and the ring
    skin = c.sim.skin
    i = next(k for k in range(skin.count) if k not in p.plots.active)
    link = skin.link_names[i]
    handle, idx = c.scene.sensor_batches[link]
    _click_node(w, f"/robot/{link}/sensors", int(np.flatnonzero(idx == i)[0]))
    wait_for(lambda: c.scene.highlight_of(0) == i, 10, "the ring on the clicked sensor")
    wait_for(lambda: i in p.plots.active, 10, "the clicked sensor on a readings line")
    wait_for(lambda: any("★" in t and skin.names[i] in t for t in _markdown(w, names)), 10, "★ on its name")
    # a viewer may highlight too, in its own view only
    v = ViserWire(c.url)
    wait_for(lambda: 1 in c.panels and c.panels[1].ready, 10, "the viewer's panel")
    v.set_value(v.find_gui("Highlight", "GuiButtonGroupMessage"), "#1")
    wait_for(lambda: c.scene.highlight_of(1) is not None, 10, "the viewer's ring")
    assert c.scene.highlight_of(0) == i
    w.set_value(bg, "none")
    wait_for(lambda: c.scene.highlight_of(0) is None, 10, "no ring")
    wait_for(lambda: any(m.get("type") == "RemoveSceneNodeMessage" and m["name"].endswith("/highlight")
                         for m in _messages(w, "RemoveSceneNodeMessage")), 10, "the ring removed")
    v.close()
    w.close()
    assert not c.errors, c.errors


@pytest.mark.slow  # seconds of a running console: over 1 s, the full run keeps it
def test_pause_freezes_the_plots_while_the_loop_runs_and_the_slider_scrubs():
    c = Console(port=0, real_time_factor=4.0).start()  # 5 s of simulated history in ~1.3 s
    try:
        _pause_and_scrub(c)
    finally:
        c.stop()


def _pause_and_scrub(c):
    w = _driver(c)
    p = c.panels[0]
    wait_for(lambda: c.history.latest_t() is not None and c.history.latest_t() > 5.0, 60, "5 s of history")

    def plotted_t_max() -> float | None:
        """The newest time in the filter-value plot as sent to this browser (the handle's data; viser ships the
        arrays as binary buffers beside the message)."""
        data = p.plots.gains.data
        t = np.asarray(data[0]) if data is not None and len(data) else np.zeros(0)
        return float(t[-1]) if t.size > 2 else None

    wait_for(lambda: plotted_t_max() is not None, 10, "a plot update")
    slider = w.find_gui("Plot time [s]", "GuiSliderMessage")
    w.set_value(w.find_gui("Pause plots", "GuiCheckboxMessage"), True)
    wait_for(lambda: p.plots_widget.paused_at is not None, 10, "paused")
    t_pause = p.plots_widget.paused_at
    steps = c.loop.stats.steps
    wait_for(lambda: c.loop.stats.steps > steps + 100, 30, "the loop running on")
    wait_for(lambda: plotted_t_max() is not None and abs(plotted_t_max() - t_pause) < 0.05, 10,
             "the plots frozen at the pause")
    assert c.history.latest_t() > t_pause + 0.5  # the history kept filling
    w.set_value(slider, -4.0)
    wait_for(lambda: plotted_t_max() is not None and abs(plotted_t_max() - (t_pause - 4.0)) < 0.05, 10,
             "the window scrubbed back 4 s")
    w.set_value(w.find_gui("Pause plots", "GuiCheckboxMessage"), False)
    wait_for(lambda: plotted_t_max() is not None and plotted_t_max() > c.history.latest_t() - 0.5, 10, "live again")
    assert p.plots_widget.paused_at is None and p.plots_widget.time_sl.value == 0.0
    w.close()
    assert not c.errors, c.errors


def test_stop_latch_is_shown_next_to_stop_until_a_slider_resumes(console):
    c = console
    w = _driver(c)
    p = c.panels[0]
    latch = p.motion.stop_md._impl.uuid
    wait_for(lambda: c.arbiter.current().input_alive, 20, "the page heartbeat")
    w.click(w.find_gui("STOP", "GuiButtonMessage"))
    wait_for(lambda: c.arbiter.current().status == "stopped", 10, "the latched stop")
    wait_for(lambda: any("STOP latched" in t and "move a slider" in t for t in _markdown(w, latch)), 10,
             "the latch line next to STOP")
    wait_for(lambda: p.motion.stop_md.visible, 10, "visible")
    w.set_value(w.find_gui("vy", "GuiSliderMessage"), 0.1)
    wait_for(lambda: c.arbiter.current().status == "driving", 10, "resumed by the slider")
    wait_for(lambda: not p.motion.stop_md.visible, 10, "the latch line gone")
    w.close()


@pytest.mark.slow  # a console run per estimate (~3 s): over 1 s, the full run keeps it
def test_estimate_selector_is_posted_to_the_loop(console):
    c = console
    w = _driver(c)
    dd = w.find_gui("Estimate", "GuiDropdownMessage")
    assert c.current_estimate() == "single"
    w.set_value(dd, labels.estimate_label("fusion"))
    wait_for(lambda: c.sim.config.estimate == "fusion" and c.sim.controller.fusion is not None, 10,
             "fusion in the simulation")
    wait_for(lambda: c.current_estimate() == "fusion", 10, "the console following the loop's event")
    wait_for(lambda: "estimate fusion" in c.panels[0].status_md.content, 10, "the status line")
    # a viewer cannot switch it
    v = ViserWire(c.url)
    wait_for(lambda: 1 in c.panels and c.panels[1].ready, 10, "the viewer's panel")
    v.set_value(v.find_gui("Estimate", "GuiDropdownMessage"), labels.estimate_label("single"))
    wait_for(lambda: c.loop.stats.steps > 100, 10, "steps")
    assert c.sim.config.estimate == "fusion"
    v.close()
    w.close()
    assert not c.errors, c.errors


def test_notify_reaches_one_browser_by_arbiter_key(console):
    c = console
    w = _driver(c)
    assert c.notify("viser-0", "Take-over", "another browser asked for control", "yellow")
    assert not c.notify("viser-99", "nobody", "no such browser")
    wait_for(lambda: any(m.get("type") == "NotificationShowMessage" and m["props"]["title"] == "Take-over"
                         for m in w.messages if isinstance(m.get("props"), dict)), 10, "the notification")
    w.close()


def test_real_time_factor_sets_the_loop_period_and_is_shown_in_the_status():
    from whap_console.core.errors import ConfigError

    c = Console(port=0, real_time_factor=4.0)
    assert c.loop.period == pytest.approx(c.sim.config.dt / 4.0)  # 4 simulated periods per wall period
    assert "(4× real time)" in c.status_text(None)
    assert "real time" not in Console(port=0).status_text(None)
    for bad in (0.0, -1.0, 51.0):
        with pytest.raises(ConfigError, match="real_time_factor"):
            Console(port=0, real_time_factor=bad)


def test_real_time_factor_on_the_command_line_is_checked_in_one_line():
    from support import cli

    r = cli("console", "--real-time-factor", "0")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "(0, 50]" in r.stderr, r.stderr


def test_a_running_console_lowers_the_thread_switch_interval_and_stop_restores_it():
    import sys

    from whap_console.console.app import SWITCH_INTERVAL_S

    before = sys.getswitchinterval()
    c = Console(port=0).start()
    try:
        assert sys.getswitchinterval() == pytest.approx(min(SWITCH_INTERVAL_S, before))
    finally:
        c.stop()
    assert sys.getswitchinterval() == pytest.approx(before)
