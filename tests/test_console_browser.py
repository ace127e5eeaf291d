"""Real-browser test of the console: headless Debian Chromium (SwiftShader WebGL) through playwright.

Opens the page, waits for the 3-D canvas and the panel, switches motion on, moves a slider with the mouse
(located by its label), drags the obstacle's gizmo with the mouse (the screen position of its x arrow is
projected from the camera pose the browser reports to the server), and checks from the server that the arm
and the obstacle moved. Saves ``tests/artifacts/console.png``.

Skipped when chromium or playwright is missing, except under ``CI=true`` (conftest turns skips into failures).
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest
from support import ARTIFACTS, console_in_chromium, wait_for
from support import poll as _poll

pytestmark = pytest.mark.browser


def _set_checkbox(box, server_state, want: bool) -> None:
    """Click a viser checkbox until the server reports ``want`` (its state makes a round trip to the server,
    so playwright's check() can give up before the page updates on a loaded machine)."""
    for _ in range(3):
        if server_state() == want:
            return
        box.click()
        if wait_for(lambda: server_state() == want, 8):
            return
    raise AssertionError(f"the checkbox did not reach {want} at the server")


def project(camera, point, box) -> tuple[float, float]:
    """Page coordinates of world ``point`` for viser's reported camera (OpenCV convention, +z forward,
    vertical fov) drawn into the canvas ``box``."""
    from whap_console.core.rotations import rotation_from_wxyz

    rot = rotation_from_wxyz(np.asarray(camera.wxyz, float))
    p = rot.T @ (np.asarray(point, float) - np.asarray(camera.position, float))
    h, w = camera.image_height, camera.image_width
    f = (h / 2) / np.tan(camera.fov / 2)
    u, v = f * p[0] / p[2] + w / 2, f * p[1] / p[2] + h / 2
    return box["x"] + u * box["width"] / w, box["y"] + v * box["height"] / h


def labelled(page, label: str):
    """The element a viser panel label (``<label for=...>``) belongs to."""
    lab = page.locator("label", has_text=label).filter(has_text=label).first
    lab.wait_for(timeout=60000)
    target = lab.get_attribute("for")
    return page.locator(f'[id="{target}"]')


def _settled(get, polls: int = 5):
    """A condition that holds once ``get()`` returned the same value ``polls`` times in a row."""
    seen: list = []

    def cond() -> bool:
        seen.append(get())
        return len(seen) >= polls and all(np.array_equal(v, seen[-1]) for v in seen[-polls:])
    return cond


def drag(page, start, end, steps: int = 12) -> None:
    page.mouse.move(*start)
    time.sleep(0.2)
    page.mouse.down()
    for k in range(1, steps + 1):
        page.mouse.move(start[0] + (end[0] - start[0]) * k / steps, start[1] + (end[1] - start[1]) * k / steps)
        time.sleep(0.05)
    page.mouse.up()


@pytest.mark.slow  # Chromium + SwiftShader rendering of the whole console: the longest test by far
def test_console_in_chromium():
    with console_in_chromium() as (c, _browser, page):
        enable = labelled(page, "Enable motion")
        wait_for(lambda: c.arbiter.driver is not None, 20, "the browser to drive")
        wait_for(lambda: len(c.server.get_clients()) == 1, 10, "the viser client")
        client = next(iter(c.server.get_clients().values()))
        wait_for(lambda: client.camera.image_width > 0 and c.scene.updates > 0, 60, "the first frames")

        # --- drag the obstacle's gizmo with the mouse: up its z arrow (the one the default camera sees
        #     best), 50 mm -----------------------------------------------------------------------------
        pipe = c.obstacles[0]
        centre = pipe.position_in_world.copy()
        axis = pipe.rotation_obstacle_to_world[:, 2]  # the pipe's axis = world +z
        from whap_console.console.scene import GIZMO_SCALE as scale
        box = page.locator("canvas").first.bounding_box()
        cam = client.camera
        grab = project(cam, centre + 0.75 * scale * axis, box)
        to = project(cam, centre + (0.75 * scale + 0.05) * axis, box)
        # SwiftShader may not have drawn the gizmo yet on a loaded machine: drag again until the pipe follows
        # (the pipe is only moved by a drag that grabbed the arrow, so a missed one leaves it in place)
        def dragged() -> bool:
            drag(page, grab, to)
            return _poll(lambda: np.linalg.norm(c.sim.obstacles[0].position_in_world - centre) > 0.02, 5)

        wait_for(dragged, 180, "the pipe to follow the mouse drag", step=0.1)
        wait_for(_settled(lambda: c.sim.obstacles[0].position_in_world.copy()), 30, "the drag to settle",
                 step=0.1)
        moved = c.sim.obstacles[0].position_in_world - centre
        assert moved @ axis > 0.02, moved  # along the dragged arrow
        assert np.linalg.norm(moved - (moved @ axis) * axis) < 0.005, moved

        # --- motion on (checkbox by its label), then the vy slider with the mouse -----------------------
        _set_checkbox(enable, lambda: c.loop.operator.enabled, True)
        # the sliders count once this browser's embedded input page beats (issue 13 item 2)
        wait_for(lambda: c.arbiter.current().input_alive, 60, "the embedded input page's heartbeat")
        q0 = c.loop.latest().q.copy()
        slider = labelled(page, "vy")
        slider.scroll_into_view_if_needed()  # the panel is taller than the window
        time.sleep(0.5)
        thumb = slider.locator('[role="slider"]')
        tb = thumb.bounding_box()
        track = slider.bounding_box()
        start = (tb["x"] + tb["width"] / 2, tb["y"] + tb["height"] / 2)
        attempt = [0]

        def slid() -> bool:
            # to about +0.4 (a little further on each try: a heartbeat gap of a starved browser disarms the
            # sliders until a fresh value arrives, as an operator would move the slider again)
            drag(page, start, (start[0] + (0.2 + 0.01 * (attempt[0] % 3)) * track["width"], start[1]))
            attempt[0] += 1
            return _poll(lambda: c.arbiter.current().twist_fraction[1] > 0.2
                         and np.linalg.norm(c.loop.latest().q - q0) > 0.05, 5)

        # world +y swings the forearm's inner face onto the pipe: WHAP slows joint 1 down
        wait_for(slid, 180, "the slider twist at the server and the arm to move", step=0.1)
        wait_for(lambda: c.loop.latest().clearance < 0.06, 20, "the approach")
        # done: motion off (the screenshot shows the arm at rest in front of the pipe)
        _set_checkbox(enable, lambda: c.loop.operator.enabled, False)
        wait_for(lambda: not c.loop.operator.enabled, 10, "motion off")
        # --- the gamepad/keyboard page is embedded and linked to this browser's identity --------------
        page.get_by_text("Gamepad / keyboard page").first.click()
        wait_for(lambda: any(cn["client"] == c.arbiter.driver for cn in c.input_server.connections()), 20,
                 "the embedded input page to connect as this browser")
        page.mouse.move(660, 450)  # no tooltip in the picture
        with contextlib.suppress(Exception):  # viser's "software WebGL" notice would cover part of the view
            page.locator(".mantine-Notification-closeButton").first.click(timeout=2000)
        time.sleep(1.0)  # let the sensor colours reach the screen
        page.screenshot(path=str(ARTIFACTS / "console.png"))
        assert np.linalg.norm(c.loop.latest().q - q0) > 0.05
        assert c.scene.updates > 10
        assert not c.errors, c.errors
