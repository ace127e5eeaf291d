"""Issue 17 in a real browser (headless Debian Chromium, SwiftShader WebGL, playwright): the viewer's "view only"
banner and its missing gizmo, selection by clicking an obstacle, the sensor read-out by clicking a disk, a
refused gizmo drag snapping back, the Play Fig. 6 button ending at rest. Saves
``tests/artifacts/readable_driver.png``, ``readable_viewer.png`` and ``readable_fig6.png``.
Slow (SwiftShader renders the whole console twice)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from support import (
    ARTIFACTS,
    MIN_TIMEOUT_S,
    browser_driving_with_gizmo,
    close_notices,
    console_in_chromium,
    fig6_rearm,
    open_console_page,
    wait_for,
)
from test_console_browser import drag, project

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def test_viewer_banner_click_select_sensor_readout_and_refused_drag_in_chromium():
    from whap_console.console.scene import GIZMO_SCALE

    with console_in_chromium() as (c, browser, page):
        driver_id, client = browser_driving_with_gizmo(c)
        time.sleep(2.0)  # first frames (SwiftShader is slow)
        close_notices(page)
        box = page.locator("canvas").first.bounding_box()
        cam = client.camera

        # --- click a sensor disk: its name, reading and estimate appear in the panel ---------------------
        # A loaded browser may not have built the scene (or reported its camera) when the first click lands, and
        # a click on a mesh it has not loaded selects nothing: click the disks facing the camera in turn, with the
        # camera as the browser reports it at each click, until a read-out appears (a deadline, not a timing).
        skin = c.sim.skin
        pos, nrm = skin.world_poses(c.sim.robot.kinematics(c.sim.q))
        pipe = c.sim.obstacles[0]
        clicked = None
        t_end = time.monotonic() + 3 * MIN_TIMEOUT_S
        while clicked is None and time.monotonic() < t_end:
            cam = client.camera
            to_cam = np.asarray(cam.position) - pos
            facing = np.einsum("ij,ij->i", nrm, to_cam / np.linalg.norm(to_cam, axis=1)[:, None])
            close_notices(page)
            for i in np.argsort(-facing)[:6]:
                x, y = project(cam, pos[i], box)
                if not (box["x"] < x < box["x"] + box["width"] and box["y"] < y < box["y"] + box["height"]):
                    continue
                page.mouse.click(x, y)
                try:
                    page.get_by_text(f"Sensor {skin.names[i]}").first.wait_for(timeout=8000)
                    clicked = skin.names[i]
                    break
                except Exception:
                    continue
        assert clicked is not None, "no sensor read-out after clicking the disks facing the camera"
        readout = page.get_by_text(f"Sensor {clicked}").first.locator("xpath=..")
        assert "estimate" in readout.inner_text() and " V" in readout.inner_text(), readout.inner_text()

        # --- add a sphere (it becomes selected), then click the pipe: the selection follows -------------
        page.get_by_role("button", name="sphere").first.click()
        wait_for(lambda: c.scene.gizmo is not None and c.scene.gizmo[1].startswith("sphere"), 20,
                 "the gizmo on the new sphere")
        time.sleep(1.0)
        axis = pipe.rotation_obstacle_to_world[:, 2]
        for f in (-0.2, 0.22, -0.12):  # on the pipe's body, away from the selected sphere's gizmo
            page.mouse.click(*project(cam, pipe.position_in_world + f * axis, box))
            if wait_for(lambda: c.scene.gizmo is not None and c.scene.gizmo[1] == "pipe", 8):
                break
        assert c.scene.gizmo[1] == "pipe", c.scene.gizmo
        assert c.panels[driver_id].obstacle_dd.value == "pipe"

        # --- a refused drag snaps back (the console refuses every drag from now on) --------------------
        time.sleep(1.0)
        c.may_drive = lambda client_id: False
        centre = pipe.position_in_world.copy()
        grab = project(cam, centre + 0.75 * GIZMO_SCALE * axis, box)
        to = project(cam, centre + (0.75 * GIZMO_SCALE + 0.08) * axis, box)
        drag(page, grab, to)
        time.sleep(1.0)
        np.testing.assert_allclose(c.sim.obstacles[0].position_in_world, centre, atol=1e-9)
        g = c.scene._gizmo["handle"]
        np.testing.assert_allclose(g.position, centre, atol=1e-9)  # the gizmo was put back
        page.screenshot(path=str(ARTIFACTS / "readable_driver.png"))

        # --- a second tab is a viewer: banner, no gizmo --------------------------------------------------
        viewer = open_console_page(browser, c.url)
        viewer.get_by_text("VIEW ONLY").first.wait_for(timeout=120000)  # a second software-rendered page
        wait_for(lambda: len(c.panels) == 2, 20, "the viewer's panel")
        assert c.scene.gizmo[0] == driver_id  # the gizmo stays with the driver
        time.sleep(2.0)
        close_notices(viewer)
        viewer.mouse.move(700, 880)
        viewer.screenshot(path=str(ARTIFACTS / "readable_viewer.png"))
        assert not c.errors, c.errors


def test_play_fig6_button_in_chromium_ends_at_rest_25_to_40_mm_from_the_pipe():
    """Issue 17: a newcomer clicks **Play Fig. 6** in the browser; the console stages the paper's experiment and
    the arm rests 25–40 mm from the pipe. Waits on the loop's own step log, not for wall time; a heartbeat gap
    of the loaded browser disarms the sliders (by design) and the test re-sends the Fig. 6 slider value then, as
    an operator reading "rearm sliders" would (see test_console_readable's headless twin)."""
    with console_in_chromium() as (c, browser, page):
        wait_for(lambda: c.arbiter.driver is not None and c.panels and all(
            p.ready for p in c.panels.values()), 60, "the browser to drive")
        close_notices(page)
        resets: list[int] = []
        c.loop.subscribe(lambda s: resets.append(c.loop.last_seq) if any(e[0] == "reset" for e in s.events)
                         else None)
        seq0 = c.loop.last_seq
        button = page.get_by_role("button", name="Play Fig. 6")
        # its folder is open by default: wait until the page has drawn it (clicking the folder's title while the
        # loaded page had not yet drawn the button closed the folder: a clean-clone CI run waited out 120 s)
        button.wait_for()
        button.scroll_into_view_if_needed()
        button.click()
        wait_for(lambda: c.loop.operator.enabled and c.sim.config.strategy == "whap", 60, "the staged experiment")
        first = wait_for(lambda: next((q for q in resets if q > seq0), None), 60, "the first step of the staged run")
        staged = c.loop.step_log(first - 1)[0]
        rearm = fig6_rearm(c)

        def at_rest() -> bool:
            rearm()
            run = c.loop.step_log(staged.seq - 1)
            tail = run[-50:]
            return len(run) > 150 and all(s.status == "driving" and np.any(s.twist) for s in tail) \
                and max(s.qd_applied_norm for s in tail) < 1e-3  # [rad/s]

        wait_for(at_rest, 180, "the arm to come to rest while driving", step=0.1)
        snap = c.loop.latest()
        page.screenshot(path=str(ARTIFACTS / "readable_fig6.png"))
        print(f"\nPlay Fig. 6 in Chromium: rests {snap.clearance * 1000:.1f} mm from the pipe")
        assert 0.025 <= snap.clearance <= 0.040, f"rests {snap.clearance * 1000:.1f} mm from the pipe"
        assert snap.strategy == "whap" and c.sim.config.twist_frame == "tool"
        assert not c.errors, c.errors
