"""Issue 17 in a real browser (headless Debian Chromium, SwiftShader WebGL, playwright): the viewer's "view only"
banner and its missing gizmo, selection by clicking an obstacle, the sensor read-out by clicking a disk, a
refused gizmo drag snapping back. Saves ``tests/artifacts/readable_driver.png`` and ``readable_viewer.png``.
Slow (SwiftShader renders the whole console twice)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from support import ARTIFACTS, close_notices, console_in_chromium, open_console_page, wait_for
from test_console_browser import drag, project

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def test_viewer_banner_click_select_sensor_readout_and_refused_drag_in_chromium():
    from whap_console.console.scene import GIZMO_SCALE

    with console_in_chromium() as (c, browser, page):
        wait_for(lambda: c.arbiter.driver is not None and c.panels and all(
            p.ready for p in c.panels.values()), 30, "the browser to drive")
        driver_id = next(iter(c.panels))
        client = c.panels[driver_id].client
        wait_for(lambda: c.scene.gizmo is not None and c.scene.gizmo[0] == driver_id, 20, "the gizmo")
        time.sleep(2.0)  # first frames (SwiftShader is slow)
        close_notices(page)
        box = page.locator("canvas").first.bounding_box()
        cam = client.camera

        # --- click a sensor disk: its name, reading and estimate appear in the panel ---------------------
        skin = c.sim.skin
        pos, nrm = skin.world_poses(c.sim.robot.kinematics(c.sim.q))
        to_cam = np.asarray(cam.position) - pos
        facing = np.einsum("ij,ij->i", nrm, to_cam / np.linalg.norm(to_cam, axis=1)[:, None])
        pipe = c.sim.obstacles[0]
        clicked = None
        for i in np.argsort(-facing)[:6]:
            page.mouse.click(*project(cam, pos[i], box))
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
        viewer.get_by_text("VIEW ONLY").first.wait_for(timeout=30000)
        wait_for(lambda: len(c.panels) == 2, 20, "the viewer's panel")
        assert c.scene.gizmo[0] == driver_id  # the gizmo stays with the driver
        time.sleep(2.0)
        close_notices(viewer)
        viewer.mouse.move(700, 880)
        viewer.screenshot(path=str(ARTIFACTS / "readable_viewer.png"))
        assert not c.errors, c.errors
