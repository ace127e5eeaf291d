"""Issue 17, the console a first-time user can read: one gizmo (driver only, on the selected obstacle, translate
by default), the "view only" banner, click to select / to read a sensor, readable labels, the pose warning,
Reset scene and Play Fig. 6. Through the real viser server and the raw websocket client of
``test_console_server`` (what the browser sends)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from support import fig6_rearm, wait_for
from test_console_server import ViserWire

from whap_console.console import labels
from whap_console.console.app import Console
from whap_console.core.obstacles import Obstacle
from whap_console.core.rotations import wxyz_from_rotation
from whap_console.core.strategies.registry import DEFAULT_STRATEGY, strategy_names
from whap_console.sim.loop import Call, UpdateObstacle
from whap_console.sim.scenes import fig6_sensors, scene_sensors


def _messages(w: ViserWire, type_: str, name: str | None = None) -> list[dict]:
    with w._lock:
        return [m for m in w.messages if m.get("type") == type_ and (name is None or m.get("name") == name)]


def _markdown(w: ViserWire, uuid: str) -> list[str]:
    """Every content the browser received for a markdown element (creation, then updates)."""
    with w._lock:
        out = []
        for m in w.messages:
            if m.get("uuid") != uuid:
                continue
            if m.get("type") == "GuiMarkdownMessage":
                out.append(m["props"].get("_markdown", ""))
            elif m.get("type") == "GuiUpdateMessage" and "_markdown" in m["updates"]:
                out.append(m["updates"]["_markdown"])
        return out


def _click_node(w: ViserWire, name: str, instance: int | None = None, owner: str = "") -> None:
    w.send({"type": "SceneNodeClickMessage", "name": name, "instance_index": instance,
            "ray_origin": [0.0, 0.0, 2.0], "ray_direction": [0.0, 0.0, -1.0], "screen_pos": [0.5, 0.5],
            "modifier": None, "owner": owner})


def _driver(c: Console) -> ViserWire:
    """A browser that drives, once its panel is built (its callbacks are bound at the end of the build: a value
    sent before would be lost, as a real browser's click during page load is)."""
    w = ViserWire(c.url)
    wait_for(lambda: c.arbiter.driver == "viser-0", 10, "the driver")
    wait_for(lambda: 0 in c.panels and c.panels[0].ready, 10, "the driver's panel")
    return w


@pytest.fixture
def console():
    c = Console(port=0).start()
    try:
        yield c
    finally:
        c.stop()


#: tests of simulated-time behaviour run the loop this many times faster than the wall clock (the loop's own
#: stamps carry the simulated time; on a loaded machine the loop just runs as fast as it can)
FAST = 4.0


@pytest.fixture
def fast_console():
    c = Console(port=0, real_time_factor=FAST).start()
    try:
        yield c
    finally:
        c.stop()


@pytest.mark.slow  # two wire clients on a console: over 1 s, the full run keeps it
def test_one_gizmo_for_the_driver_on_the_selected_obstacle_and_a_view_only_banner(console):
    c = console
    w = _driver(c)
    gizmos = w.find_gizmos()
    assert gizmos == [c.scene.obstacle_nodes["pipe"]["path"]]
    tc = _messages(w, "TransformControlsMessage")[-1]
    assert tc["owner"] != ""  # in the driver's own scene, not the shared one
    assert tc["props"]["disable_rotations"] is True  # translate only by default
    # two more obstacles: still one gizmo, it follows the selection
    w.set_value(w.find_gui("Add", "GuiButtonGroupMessage"), "sphere")
    w.set_value(w.find_gui("Add", "GuiButtonGroupMessage"), "box")
    wait_for(lambda: len(c.scene.obstacle_nodes) == 3, 5, "three obstacles")
    wait_for(lambda: c.scene.gizmo is not None and c.scene.gizmo[1].startswith("box"), 5,
             "the gizmo on the new box (selected once it exists)")
    time.sleep(0.3)
    live = {m["name"] for m in _messages(w, "TransformControlsMessage")} - \
        {m["name"] for m in _messages(w, "RemoveSceneNodeMessage")}
    assert live == {c.scene.obstacle_nodes[c.scene.gizmo[1]]["path"]}, live
    # rotate toggle: the gizmo gets its rings (and loses them again)
    w.set_value(w.find_gui("Rotate gizmo", "GuiCheckboxMessage"), True)
    wait_for(lambda: c.scene.gizmo[2] is True, 5, "a rotating gizmo")
    wait_for(lambda: _messages(w, "TransformControlsMessage")[-1]["props"]["disable_rotations"] is False, 5,
             "the rings in the browser")

    # a second browser is a viewer: banner, no gizmo at all
    v = ViserWire(c.url)
    wait_for(lambda: 1 in c.panels and c.panels[1].ready, 10, "the viewer's panel")
    time.sleep(0.3)
    with v._lock:  # the unlabelled markdown at the panel's top (order 0)
        tops = [m["uuid"] for m in v.messages if m.get("type") == "GuiMarkdownMessage" and m["props"].get("order") == 0]
    assert tops, "no top-of-panel markdown"
    banner = tops[-1]
    wait_for(lambda: any("VIEW ONLY" in t for t in _markdown(v, banner)), 5, "the viewer's banner")
    time.sleep(0.3)
    assert not _messages(v, "TransformControlsMessage")
    # the driver's own banner stays empty
    with w._lock:
        w_tops = [m["uuid"] for m in w.messages if m.get("type") == "GuiMarkdownMessage"
                  and m["props"].get("order") == 0]
    assert not any("VIEW ONLY" in t for t in _markdown(w, w_tops[-1]))
    # take-over: the gizmo moves to the new driver's scene, the old driver gets the banner
    v.click(v.find_gui("Take control", "GuiButtonMessage"))  # a request (issue 17's etiquette) ...
    wait_for(lambda: c.arbiter.takeover is not None, 5, "the take-over request")
    w.click(w.find_gui("Release control", "GuiButtonMessage"))  # ... the driver hands over at once
    wait_for(lambda: c.arbiter.driver == "viser-1", 5, "the take-over")
    wait_for(lambda: c.scene.gizmo is not None and c.scene.gizmo[0] == 1, 5, "the gizmo with the new driver")
    wait_for(lambda: _messages(v, "TransformControlsMessage"), 5, "the gizmo in the new driver's browser")
    wait_for(lambda: any("VIEW ONLY" in t for t in _markdown(w, w_tops[-1])), 5, "the old driver's banner")
    v.close()
    w.close()
    assert not c.errors, c.errors


def test_refused_drag_snaps_back_and_an_accepted_one_moves_the_shared_frame(console):
    c = console
    w = _driver(c)
    gizmo = w.find_gizmos()[0]
    pipe = c.sim.obstacles[0]
    wxyz = wxyz_from_rotation(pipe.rotation_obstacle_to_world)
    start = pipe.position_in_world.copy()
    # the driver's drag: the simulation and the shared frame (what viewers see) follow
    target = start + np.array([0.0, 0.0, 0.03])
    w.drag(gizmo, wxyz, [start + f * (target - start) for f in (0.5, 1.0)])
    wait_for(lambda: np.linalg.norm(c.sim.obstacles[0].position_in_world - target) < 1e-6, 5, "the move")
    wait_for(lambda: np.allclose(c.scene.obstacle_nodes["pipe"]["frame"].position, target), 5,
             "the shared frame (what viewers see) to follow")
    # a drag the console refuses (e.g. the driver role moved on while the gizmo was held) snaps back at once:
    # the gizmo is told the true pose
    c.may_drive = lambda client_id: False
    n_before = len(_messages(w, "SetPositionMessage", gizmo))
    w.drag(gizmo, wxyz, [target + np.array([0.0, 0.0, 0.2])])
    wait_for(lambda: len(_messages(w, "SetPositionMessage", gizmo)) > n_before, 5, "the snap back")
    time.sleep(0.3)
    assert np.allclose(c.sim.obstacles[0].position_in_world, target)
    last = [m for m in _messages(w, "SetPositionMessage", gizmo)][-1]
    assert np.allclose(last["position"], target, atol=1e-6), last
    # the snap-back of a move itself (not only of the grab) reaches the dragging browser: viser re-broadcasts the
    # dragged pose after the callback under the same key, which replaced a snap-back queued inside it
    n_before = len(_messages(w, "SetPositionMessage", gizmo))
    w.send({"type": "TransformControlsUpdateMessage", "name": gizmo, "wxyz": [float(v) for v in wxyz],
            "position": [float(v) for v in target + np.array([0.0, 0.1, 0.0])], "owner": w.owner_of(gizmo)})
    wait_for(lambda: len(_messages(w, "SetPositionMessage", gizmo)) > n_before, 5, "the snap back of a move")
    assert np.allclose(_messages(w, "SetPositionMessage", gizmo)[-1]["position"], target, atol=1e-6)
    w.close()


def test_click_selects_an_obstacle_and_reads_a_sensor(console):
    c = console
    w = _driver(c)
    w.set_value(w.find_gui("Add", "GuiButtonGroupMessage"), "sphere")
    wait_for(lambda: len(c.scene.obstacle_nodes) == 2, 5, "the sphere")
    sphere = next(n for n in c.scene.obstacle_nodes if n != "pipe")
    dd = w.find_gui("Obstacle", "GuiDropdownMessage")
    wait_for(lambda: w.gui_values(dd) and w.gui_values(dd)[-1] == sphere, 5, "the new sphere selected")
    # (the pipe is clickable once the gizmo has left it: the shape under the gizmo is not)
    wait_for(lambda: c.scene.gizmo is not None and c.scene.gizmo[1] == sphere, 5, "the gizmo on the sphere")
    # click the pipe's shape: it is selected, the selector follows, the gizmo moves to it
    _click_node(w, c.scene.obstacle_nodes["pipe"]["path"] + "/shape")
    wait_for(lambda: c.panels[0]._selected == "pipe", 5, "selection by click")
    wait_for(lambda: w.gui_values(dd) and w.gui_values(dd)[-1] == "pipe", 5, "the selector to follow")
    wait_for(lambda: c.scene.gizmo is not None and c.scene.gizmo[1] == "pipe", 5, "the gizmo on the pipe")
    # click a sensor disk (a batched mesh: the instance index names the sensor)
    skin = c.sim.skin
    row = scene_sensors(skin)  # the forearm's inner-face row the default scene's pipe stands in front of
    name = row[len(row) // 2]
    i = skin.names.index(name)
    link = skin.link_names[i]
    handle, idx = c.scene.sensor_batches[link]
    k = int(np.flatnonzero(idx == i)[0])
    wait_for(lambda: c.loop.latest() is not None, 5, "a snapshot")
    _click_node(w, f"/robot/{link}/sensors", k)
    pick = c.panels[0].pick_md._impl.uuid
    wait_for(lambda: any(name in t for t in _markdown(w, pick)), 5, "the sensor read-out")
    text = [t for t in _markdown(w, pick) if name in t][-1]
    snap = c.loop.latest()
    assert "V" in text and "estimate" in text
    assert f"{snap.readings[i]:.2f}"[:4] in text or "reading" in text
    # the pipe stands 150 mm away at home: outside d_max, the read-out says so
    assert "nothing within d_max" in text, text
    w.close()
    assert not c.errors, c.errors


def test_sensor_readout_names_the_estimate_inside_d_max():
    from whap_console.sim.scenes import fig6_pipe
    from whap_console.sim.simulation import Simulation

    sim = Simulation.default()
    pipe = fig6_pipe(sim.robot, sim.skin, gap=0.06, rest_gap=0.06)  # 60 mm in front of the Fig. 6 row at home
    sim.set_obstacles([pipe])
    c = Console(port=0, sim=sim)  # not started: the read-out only needs a snapshot
    c.loop.step_once()
    i = int(np.argmin(c.loop.latest().distance_estimate))  # the sensor nearest the pipe
    assert sim.skin.names[i] in fig6_sensors(sim.skin)
    text = c.sensor_readout(i)
    est = float(c.loop.latest().distance_estimate[i])
    assert est < c.calibration.d_max
    assert f"estimate {est * 1000:.0f} mm" in text, text


def test_readable_labels_round_trip_and_code_names_in_hints():
    for code in strategy_names():
        assert labels.strategy_code(labels.strategy_label(code)) == code
        assert labels.strategy_code(code) == code
        assert f"`{code}`" in labels.strategy_hint()
    assert labels.strategy_label("whap") == "WHAP filter, Eq. 14"
    assert labels.strategy_label(DEFAULT_STRATEGY).endswith("(default)")
    assert labels.pose_label("qz") == "zero (qz)" and labels.pose_code("zero (qz)") == "qz"
    assert len(set(labels.strategy_options())) == len(strategy_names())


def test_pose_warns_within_d_max_and_goes_on_a_second_press(console):
    c = console
    robot = c.sim.robot
    qs = robot.named_poses["qs"]
    # an obstacle 50 mm beyond the tool at qs: the pose would put the arm inside d_max
    tip = robot.kinematics(qs).tool_pose()[:3, 3]
    ball = Obstacle.sphere("ball", tuple(tip + np.array([0.0, 0.0, 0.05 + 0.04])), 0.04)
    assert labels.pose_warning(robot, [ball], qs, c.calibration.d_max, "qs") is not None
    assert labels.pose_warning(robot, [], qs, c.calibration.d_max, "qs") is None
    w = _driver(c)
    w.set_value(w.find_gui("Add", "GuiButtonGroupMessage"), "sphere")
    wait_for(lambda: len(c.obstacles) == 2, 5, "a second obstacle")
    c.loop.post(Call(lambda loop: loop.sim.set_obstacles([loop.sim.obstacles[0], ball]), "ball"))
    wait_for(lambda: any(o.name == "ball" for o in c.obstacles), 5, "the ball in the console")
    pose = w.find_gui("Pose", "GuiButtonGroupMessage")
    w.set_value(pose, labels.pose_label("qs"))
    wait_for(lambda: c.panels[0].pose._pose_pending is not None, 5, "the warning")
    wait_for(lambda: [m for m in _messages(w, "NotificationShowMessage") if "d_max" in str(m)], 5,
             "the warning notification")
    time.sleep(0.3)
    assert not np.allclose(c.loop.latest().q, qs)  # not there yet
    w.set_value(pose, labels.pose_label("qs"))  # the second press goes
    wait_for(lambda: np.allclose(c.loop.latest().q, qs), 5, "pose qs after the second press")
    w.close()


def test_reset_scene_puts_the_scenario_obstacles_back(console):
    c = console
    w = _driver(c)
    original = [(o.name, o.position_in_world.copy()) for o in c.sim.obstacles]
    w.set_value(w.find_gui("Add", "GuiButtonGroupMessage"), "box")
    gizmo = w.find_gizmos()[0]
    pipe = c.sim.obstacles[0]
    wait_for(lambda: len(c.sim.obstacles) == 2, 5, "the box")
    c.loop.post(UpdateObstacle("pipe", position_in_world=tuple(pipe.position_in_world + 0.05)))
    wait_for(lambda: not np.allclose(c.sim.obstacles[0].position_in_world, original[0][1]), 5, "the moved pipe")
    w.click(w.find_gui("Reset scene", "GuiButtonMessage"))
    wait_for(lambda: [o.name for o in c.sim.obstacles] == [n for n, _ in original], 5, "the scenario's obstacles")
    np.testing.assert_allclose(c.sim.obstacles[0].position_in_world, original[0][1])
    wait_for(lambda: set(c.scene.obstacle_nodes) == {"pipe"}, 5, "the scene to follow")
    assert gizmo
    w.close()


@pytest.mark.slow  # plays Fig. 6 to rest (~2.5 s): over 1 s, the full run keeps it
def test_play_fig6_ends_at_rest_25_to_40_mm_from_the_pipe(fast_console):
    """Waits on the loop's own step log (:meth:`ControlLoop.step_log`), not for wall time: the run is over when
    the arm has rested for 50 steps *while driving* (status "driving", the Fig. 6 twist applied). On a loaded
    machine the driver's page heartbeat (a thread of this test) can pause longer than SLIDER_TIMEOUT_S: the
    console then zeroes the sliders (by design) and the arm rests wherever it was (42 mm, 115 mm were seen);
    the test re-sends the Fig. 6 slider value then, as an operator reading "rearm sliders" would."""
    c = fast_console
    clearance: dict[int, tuple[float, str]] = {}  # loop seq -> (true clearance [m], strategy), in the loop thread
    resets: list[int] = []  # loop seq of the steps right after a reset (the staging's)

    def record(s) -> None:
        seq = c.loop.last_seq
        clearance[seq] = (s.clearance, s.strategy)
        if any(e[0] == "reset" for e in s.events):
            resets.append(seq)

    c.loop.subscribe(record)
    w = _driver(c)
    seq0 = c.loop.last_seq
    w.click(w.find_gui("Play Fig. 6", "GuiButtonMessage"))
    wait_for(lambda: c.loop.operator.enabled and c.sim.config.strategy == "whap", 5, "the staged experiment")
    # the run: from the first step after the staging's reset to home
    first = wait_for(lambda: next((q for q in resets if q > seq0), None), 30, "the first step of the staged run")
    staged = c.loop.step_log(first - 1)[0]
    rearm = fig6_rearm(c)
    rearms = 0

    def at_rest():
        nonlocal rearms
        rearms += rearm()  # the page paused (load); an operator moves the slider again
        run = c.loop.step_log(staged.seq - 1)
        tail = run[-50:]
        return len(run) > 150 and run[-1].t > 1.0 and all(s.status == "driving" and np.any(s.twist) for s in tail) \
            and max(s.qd_applied_norm for s in tail) < 1e-3  # [rad/s]

    wait_for(at_rest, 120, "the arm to come to rest while driving", step=0.1)
    run = c.loop.step_log(staged.seq - 1)
    snap = c.loop.latest()
    speeds = np.array([s.qd_applied_norm for s in run])
    statuses = sorted({s.status for s in run})
    print(f"\nPlay Fig. 6: {len(run)} steps, {run[-1].t:.2f} s simulated, statuses {statuses}, {rearms} re-arms; "
          f"rests {snap.clearance * 1000:.1f} mm from the pipe")
    gaps = np.array([clearance[s.seq][0] for s in run if s.seq in clearance])
    hist = c.history.arrays()  # the plots were reset by the staging: they hold the staged run only
    assert hist["t"][0] <= run[0].t + 0.1 and np.all(np.diff(hist["t"]) > 0)
    assert speeds.max() > 0.1, "never moved"
    assert 0.025 <= snap.clearance <= 0.040, f"rests {snap.clearance * 1000:.1f} mm from the pipe"
    assert len(gaps) >= len(run) - 1 and gaps.min() >= 0.025, f"came {gaps.min() * 1000:.1f} mm close"
    assert snap.strategy == "whap" and {clearance[s.seq][1] for s in run if s.seq in clearance} == {"whap"}
    assert c.sim.config.twist_frame == "tool"
    assert [o.name for o in c.sim.obstacles] == ["pipe"]
    w.close()
    assert not c.errors, c.errors


# --- plots and legend -----------------------------------------------------------------------------------------
def test_plot_lines_keep_their_sensor_while_it_stays_active():
    from whap_console.console.plots import most_active

    v_far, m, T = 5.0, 10, 20
    r = np.full((T, m), v_far)
    r[:, 7] -= 0.5
    r[:, 2] -= 0.3
    lines = most_active(r, v_far, None, 4)
    assert lines[:2] == [7, 2] and len(set(lines)) == 4  # the most active first, then the rest
    # sensor 7 stays active, 2 goes quiet, 5 becomes the most active: only 2's line changes, to 5
    r2 = np.full((T, m), v_far)
    r2[:, 7] -= 0.05
    r2[:, 5] -= 0.9
    new = most_active(r2, v_far, lines, 4)
    assert new[0] == 7 and new[1] == 5 and new[2:] == lines[2:], (lines, new)
    # nothing active: the lines keep their sensors
    assert most_active(np.full((T, m), v_far), v_far, new, 4) == new
    # a more active newcomer does not steal a line whose sensor is still active
    r3 = r2.copy()
    r3[:, 9] -= 2.0
    for j in (0, 1):
        assert most_active(r3, v_far, new, 4)[j] == new[j]


def test_plots_have_fixed_ranges_named_lines_and_visible_legends(console):
    c = console
    w = _driver(c)
    def uplots() -> dict:
        with w._lock:
            return {m["props"]["title"]: m["props"] for m in w.messages if m.get("type") == "GuiUplotMessage"}

    wait_for(lambda: len(uplots()) >= 4, 10, "the four plots")
    plots = uplots()
    gain = next(v for k, v in plots.items() if k.startswith("WHAP filter value"))
    vel = next(v for k, v in plots.items() if k.startswith("Joint velocity"))
    clr = next(v for k, v in plots.items() if k.startswith("Minimum clearance"))
    g_lo, g_hi = gain["scales"]["y"]["range"]
    assert -0.1 < g_lo <= 0.0 and 1.0 <= g_hi < 1.1  # 0-1 with a small margin, fixed
    lim = float(np.max(c.sim.robot.qd_max))
    assert tuple(vel["scales"]["y"]["range"]) == pytest.approx((-lim, lim))
    lo, hi = clr["scales"]["y"]["range"]
    assert lo < 0 < c.calibration.d_max * 1000 < hi
    for p in (gain, vel, clr):
        assert p["scales"]["y"].get("auto") is False
        assert p["legend"]["show"] is True
    # the lines of the readings plot are named by their sensor, in the lines' colours
    names = c.panels[0].plots.reading_names
    text = names.content
    for k, i in enumerate(c.panels[0].plots.active):
        assert f"#{k + 1} <b>{c.sim.skin.names[i]}</b>" in text
    w.close()


def test_colour_legend_labels_every_band():
    from whap_console.console import colors

    html = colors.legend_html(0.030, 0.100)
    for text in ("nothing seen", "seen, farther than d_max (100 mm)", "d_max (100 mm)", "d_min (30 mm)",
                 "closer than d_min", "fault", "bypassed", "disc + ring", "true size"):
        assert text in html, text
    # every ramp colour has a labelled swatch (green had none)
    for s, rgb in colors.RAMP_STOPS:
        assert "background:rgb({},{},{})".format(*rgb) in html, (s, rgb)


# --- camera, spawn, start-up line -----------------------------------------------------------------------------
def _in_view(position, look_at, points, radii, fov) -> bool:
    d = (look_at - position) / np.linalg.norm(look_at - position)
    v = points - position
    dist = np.linalg.norm(v, axis=1)
    ang = np.arccos(np.clip((v @ d) / dist, -1, 1)) + np.arcsin(np.clip(radii / dist, 0, 1))
    return bool(np.all(ang <= fov / 2 + 1e-9))


def test_a_scenario_without_camera_is_fitted_and_one_with_camera_keeps_it(tmp_path):
    from whap_console.console import camera
    from whap_console.core.paths import ASSETS_DIR
    from whap_console.io.scenario import load_scenario

    path = ASSETS_DIR / "scenarios" / "hazardous_waste_cell.toml"
    c = Console(port=0, scenario=path)  # not started: only the camera is asked for
    pos, look = c.initial_camera()
    pts, rad = camera.scene_points(c.sim.robot, c.sim.q, c.sim.obstacles)
    assert _in_view(pos, look, pts, rad, camera.FOV), "the fitted camera does not see the whole cell"
    # the default camera (hand-picked for the built-in scene) does not see the whole cell: the fit is needed
    assert not _in_view(camera.DEFAULT_POSITION, camera.DEFAULT_LOOK_AT, pts, rad, camera.FOV)
    text = path.read_text() + "\n[camera]\nposition = [2.0, -2.0, 1.5]\nlook_at = [0.3, 0.0, 0.6]\n"
    own = tmp_path / "cam.toml"
    own.write_text(text)
    sc = load_scenario(own)
    np.testing.assert_allclose(sc.camera[0], (2.0, -2.0, 1.5))
    c2 = Console(port=0, scenario=own)
    np.testing.assert_allclose(c2.initial_camera()[1], (0.3, 0.0, 0.6))


def test_camera_key_errors_are_config_errors(tmp_path):
    from whap_console.core.errors import ConfigError
    from whap_console.io.scenario import loads_scenario

    with pytest.raises(ConfigError, match="camera.look_at"):
        loads_scenario("[camera]\nposition = [1.0, 1.0, 1.0]\n")
    with pytest.raises(ConfigError, match="camera.position"):
        loads_scenario("[camera]\nposition = [1.0, 1.0]\nlook_at = [0.0, 0.0, 0.0]\n")
    with pytest.raises(ConfigError, match="camera"):
        loads_scenario("[camera]\nfov = 1.0\n")


def test_new_obstacles_spawn_in_view_and_clear_of_the_arm():
    from whap_console.console import camera
    from whap_console.core.clearance import ClearanceModel

    c = Console(port=0)  # not started
    pos, look = c.initial_camera()
    model = ClearanceModel(c.sim.robot)
    for kind in ("sphere", "pipe", "box", "plate"):
        o = c.new_obstacle(kind, camera=(pos, look))
        r = camera.obstacle_radius(o)
        assert _in_view(pos, look, o.position_in_world[None], np.array([0.0]), camera.FOV), kind
        model.set_obstacles([o])
        clr = model.compute(c.sim.robot.kinematics(c.sim.q)).minimum()
        assert clr > c.calibration.d_max, (kind, clr)  # not already inside the filter's range
        # not hidden: the sight line from the camera to the obstacle's centre misses every link
        seg = pos + np.linspace(0.05, 1.0, 40)[:, None] * (o.position_in_world - pos)
        seg = seg[np.linalg.norm(seg - o.position_in_world, axis=1) > r]
        assert model.point_distances(seg, c.sim.robot.kinematics(c.sim.q)).min() > 0.0, kind


@pytest.mark.slow  # starts the console CLI in a subprocess: over 1 s, the full run keeps it
def test_start_up_line_names_the_scenario():
    import os
    import signal
    import subprocess
    import sys

    from whap_console.core.paths import ASSETS_DIR

    path = ASSETS_DIR / "scenarios" / "fig6_pipe.toml"
    proc = subprocess.Popen([sys.executable, "-m", "whap_console.cli", "--port", "0", "--scenario", str(path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    try:
        line = ""
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end and "open http" not in line:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
        assert "open http" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
        assert "scenario" in line and "fig6" in line, line
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()


# --- what the filter does -------------------------------------------------------------------------------------
@pytest.mark.slow  # a running console: over 1 s, the full run keeps it
def test_ghost_is_the_commanded_motion_ahead_and_rays_are_the_estimates(console):
    from whap_console.console import ghost
    from whap_console.sim.scenes import waist_rotation_twist

    c = console
    w = _driver(c)
    w.set_value(w.find_gui("Show what the filter does", "GuiCheckboxMessage"), True)
    wait_for(lambda: c.filter_view.visible, 5, "the ghost switched on")
    # stage Fig. 6: the arm drives onto the pipe and the filter holds joint 1 back while q̇_ref keeps asking
    w.click(w.find_gui("Play Fig. 6", "GuiButtonMessage"))
    wait_for(lambda: c.sim.config.strategy == "whap" and c.loop.operator.enabled, 5, "the staged run")

    rearm = fig6_rearm(c)

    def blocked():
        rearm()
        s = c.loop.latest()
        return s is not None and s.t > 0.5 and s.gain[0] < 0.5 and c.filter_view.ghost_q is not None \
            and c.filter_view.ray_sensors.size > 0

    wait_for(blocked, 180, "the filter holding joint 1 with the ghost and rays shown", step=0.05)
    snap = c.loop.latest()
    g = c.filter_view.ghost_q
    # the ghost runs ahead on joint 1 (where the command goes), by about q̇_ref · τ
    twist = waist_rotation_twist(c.sim.robot, 0.2)
    assert np.sign(g[0] - snap.q[0]) == np.sign(np.linalg.pinv(
        c.sim.robot.kinematics(c.sim.robot.home).ee_jacobian("tool")) @ twist)[0]
    assert abs(g[0] - snap.q[0]) > 0.3 * ghost.LOOKAHEAD * abs(snap.qd_ref[0]) - 1e-6
    assert all(c.filter_view.frames[n].visible for n in c.filter_view.frames)
    # rays: the Fig. 6 row sees the pipe; each ray is its estimate long, along its normal
    names = {c.sim.skin.names[i] for i in c.filter_view.ray_sensors}
    assert names & set(fig6_sensors(c.sim.skin)), names
    pts = c.filter_view.rays.points
    lengths = np.linalg.norm(pts[:, 1] - pts[:, 0], axis=1)
    assert np.all(lengths <= c.calibration.d_max + 1e-6) and np.all(lengths > 0.0)
    # coloured like the disks (the loop paused, so that the UI thread's last update is the one compared)
    c.loop.pause(True)

    def same_colours():
        cols = c.filter_view.rays.colors
        rgb = c.scene._last_rgb[c.filter_view.ray_sensors]
        return cols.shape[0] == rgb.shape[0] and np.max(np.abs(cols[:, 0].astype(int) - rgb.astype(int))) <= 1

    wait_for(same_colours, 5, "the rays in their disks' colours")
    c.loop.pause(False)
    # off again: hidden
    w.set_value(w.find_gui("Show what the filter does", "GuiCheckboxMessage"), False)
    wait_for(lambda: not c.filter_view.rays.visible and not any(f.visible for f in c.filter_view.frames.values()),
             5, "the ghost and rays hidden")
    w.close()
    assert not c.errors, c.errors


def test_ghost_configuration_is_clipped_to_the_limits():
    from whap_console.console.ghost import estimate_segments, ghost_configuration

    q = np.array([0.0, 1.0])
    g = ghost_configuration(q, np.array([1.0, 10.0]), np.array([-1.0, -1.0]), np.array([1.0, 2.0]), tau=0.5)
    np.testing.assert_allclose(g, [0.5, 2.0])
    seg, idx = estimate_segments(np.zeros((3, 3)), np.tile([0.0, 0.0, 1.0], (3, 1)), np.array([0.05, 0.2, 0.03]),
                                 np.array([True, True, False]), 0.1)
    assert list(idx) == [0]
    np.testing.assert_allclose(seg[0, 1], [0.0, 0.0, 0.05])
