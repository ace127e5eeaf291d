"""Issue 17: the gizmo's drag resolution at the default zoom, measured in a real browser (headless Debian
Chromium, SwiftShader WebGL, playwright). Writes ``tests/artifacts/drag_resolution.json``. Slow."""

from __future__ import annotations

import time

import numpy as np
import pytest
from support import ARTIFACTS, browser_driving_with_gizmo, close_notices, console_in_chromium, poll, wait_for
from test_console_browser import drag, project

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def test_gizmo_drag_resolution_at_the_default_zoom_in_chromium():
    """Issue 17: "a 45 px drag moved the pipe 188 mm" (4.2 mm/px, a rotation ring caught). Measured here: grab
    the default pipe's z arrow at the default camera (translate-only gizmo) and drag it ``PX`` pixels along the
    arrow's screen direction; the pipe's motion along its axis divided by the pixels is the drag resolution
    (written to ``tests/artifacts/drag_resolution.json``). Measured 2.52 mm/px at viser's 75° fov (1.55 at 50°,
    which starves a software-rendered browser's heartbeat, so the console keeps 75°). Bound: 0.5-3.0 mm per
    pixel, below the issue's 4.2 mm/px (a rotation ring caught; translate-only by default now)."""
    import json

    from whap_console.console.scene import GIZMO_SCALE

    px = 40.0
    with console_in_chromium() as (c, browser, page):
        driver_id, client = browser_driving_with_gizmo(c)
        wait_for(lambda: client.camera.image_height > 0 and c.scene.updates > 0, 60, "the first frames")
        time.sleep(2.0)
        close_notices(page)
        box = page.locator("canvas").first.bounding_box()
        cam = client.camera
        pipe = c.sim.obstacles[0]
        centre = pipe.position_in_world.copy()
        axis = pipe.rotation_obstacle_to_world[:, 2]
        grab = np.array(project(cam, centre + 0.75 * GIZMO_SCALE * axis, box))
        ahead = np.array(project(cam, centre + (0.75 * GIZMO_SCALE + 0.05) * axis, box))
        direction = (ahead - grab) / np.linalg.norm(ahead - grab)
        end = grab + px * direction
        def dragged() -> bool:
            drag(page, tuple(grab), tuple(end))
            return poll(lambda: abs((c.sim.obstacles[0].position_in_world - centre) @ axis) > 0.005, 5)

        wait_for(dragged, 180, "the pipe to follow the drag", step=0.1)
        time.sleep(1.0)
        moved = (c.sim.obstacles[0].position_in_world - centre) @ axis
        mm_per_px = moved * 1000.0 / px
        distance = float(np.linalg.norm(np.asarray(cam.position) - centre))
        # the size of one canvas pixel at the pipe's depth, for comparison
        pixel_mm = 2 * distance * np.tan(cam.fov / 2) / box["height"] * 1000.0
        report = {"pixels": px, "moved_mm": round(float(moved) * 1000.0, 2),
                  "mm_per_px": round(float(mm_per_px), 3),
                  "camera_distance_m": round(distance, 3), "fov_deg": round(float(np.rad2deg(cam.fov)), 1),
                  "canvas_px": [box["width"], box["height"]], "pixel_at_pipe_mm": round(float(pixel_mm), 3),
                  "gizmo_scale_m": GIZMO_SCALE}
        (ARTIFACTS / "drag_resolution.json").write_text(json.dumps(report, indent=1))
        print("drag resolution:", report)
        assert 0.5 <= mm_per_px <= 3.0, report
        assert not c.errors, c.errors
