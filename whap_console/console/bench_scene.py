"""Benchmark (not a test): server-side cost of one console scene update — robot pose + 49 sensor colours.

``python -m whap_console.console.bench_scene`` prints the median [µs] of :meth:`SceneView.update` for a moving arm
and changing readings (every update has new joint values and new colours, the worst case), measured on a
real ``ViserServer`` on a free loopback port (no browser needed: viser queues the messages the same way; the
websocket encoding then happens on viser's event-loop thread, which :func:`cpu_of_running_console` includes).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np


def median_scene_update_us(repeats: int = 2000) -> dict:
    """Median / p90 wall time [µs] of one full scene update (link poses + 49 colours) on a live server."""
    import viser

    from whap_console.console.scene import SceneView
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_physics import SensorPhysics, SensorPhysicsParams, calibrate
    from whap_console.core.sensor_skin import load_skin

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        robot = RobotModel()
        skin = load_skin()
        physics = SensorPhysics(SensorPhysicsParams())
        cal = calibrate(physics, skin.count)
        view = SceneView(server, robot, skin, cal, physics.v_far)
        view.build()
        rng = np.random.default_rng(0)
        q0 = robot.home
        span = np.linspace(cal.c_min[0] - 0.05, physics.v_far, 64)
        times = np.empty(repeats)
        for i in range(repeats + 50):
            q = q0 + 0.3 * np.sin(0.01 * i + np.arange(robot.n))
            readings = rng.choice(span, size=skin.count)
            t0 = time.perf_counter()
            view.update(q, readings)
            dt = time.perf_counter() - t0
            if i >= 50:
                times[i - 50] = dt
        return {"scene_update_median_us": float(np.median(times) * 1e6),
                "scene_update_p90_us": float(np.percentile(times, 90) * 1e6), "repeats": repeats}
    finally:
        server.stop()


def cpu_of_running_console(seconds: float = 10.0, rate: float = 100.0, browser: bool = True,
                           moving: bool = True, nice_browser: bool = False) -> dict:
    """CPU use [% of one core] of this process running a full console at ``rate`` Hz, optionally with one
    headless Chromium connected (playwright + /usr/bin/chromium; its own CPU is not counted).

    ``moving``: the driver moves the tool up and down (vz = ±30 % of full speed, reversed every second) so
    that every scene update carries new link poses and colours; otherwise the arm rests.
    ``nice_browser``: run Chromium at ``nice 19`` — on this 2-core machine its software WebGL (SwiftShader) would
    otherwise compete with the console for the cores, which a browser on the operator's own machine does not.
    Measured from /proc/self/stat utime+stime deltas (no psutil); overruns are counted within the window.
    """
    import os
    import stat
    import tempfile

    from whap_console.console.app import Console

    def cpu_s() -> float:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    console = Console(port=0, rate=rate)
    console.start()
    pw = browser_obj = None
    try:
        if browser:
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            exe = "/usr/bin/chromium"
            if nice_browser:
                wrapper = Path(tempfile.mkdtemp()) / "chromium-nice"
                wrapper.write_text(f'#!/bin/sh\nexec nice -n 19 {exe} "$@"\n')
                wrapper.chmod(wrapper.stat().st_mode | stat.S_IXUSR)
                exe = str(wrapper)
            browser_obj = pw.chromium.launch(executable_path=exe, headless=True, args=[
                "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--no-first-run"])
            page = browser_obj.new_page(viewport={"width": 1280, "height": 800})
            page.goto(console.url)
            page.wait_for_selector("canvas", timeout=30000)
        time.sleep(3.0)  # settle (initial scene transfer)
        from whap_console.sim.loop import SetEnabled

        driver = console.arbiter.driver
        if driver is None:
            driver = "bench"
            console.arbiter.connect(driver)
            console.arbiter.take_control(driver)
        sign = 1.0
        if moving:
            console.loop.post(SetEnabled(True))
            console.arbiter.post_sliders(driver, (0.0, 0.0, 0.3, 0.0, 0.0, 0.0))
            time.sleep(0.5)
        c0, w0, s0 = cpu_s(), time.perf_counter(), console.loop.stats.steps
        o0 = console.loop.stats.overruns
        late0, long0 = console.loop.stats.overruns_late_start, console.loop.stats.overruns_long_step
        l0, u0 = console.ui_stats.get("loop_thread_cpu_s", 0.0), console.ui_stats.get("ui_thread_cpu_s", 0.0)
        t_end = w0 + seconds
        while time.perf_counter() < t_end:
            time.sleep(1.0)
            if moving:
                sign = -sign
                console.arbiter.post_sliders(driver, (0.0, 0.0, 0.3 * sign, 0.0, 0.0, 0.0))
        c1, w1, s1 = cpu_s(), time.perf_counter(), console.loop.stats.steps
        l1, u1 = console.ui_stats.get("loop_thread_cpu_s", 0.0), console.ui_stats.get("ui_thread_cpu_s", 0.0)
        wall = w1 - w0
        return {"cpu_percent_one_core": 100.0 * (c1 - c0) / wall, "control_rate_hz": (s1 - s0) / wall,
                "loop_thread_percent": 100.0 * (l1 - l0) / wall, "ui_thread_percent": 100.0 * (u1 - u0) / wall,
                "other_threads_percent": 100.0 * ((c1 - c0) - (l1 - l0) - (u1 - u0)) / wall,
                "scene_updates_hz": console.ui_stats.get("scene_hz", 0.0), "browser": browser, "moving": moving,
                "seconds": wall, "overruns": console.loop.stats.overruns - o0,
                "overruns_per_minute": 60.0 * (console.loop.stats.overruns - o0) / wall,
                "overruns_late_start": console.loop.stats.overruns_late_start - late0,
                "overruns_long_step": console.loop.stats.overruns_long_step - long0,
                "worst_overrun_late_start_ms": console.loop.stats.worst_late_start_ms,
                "worst_overrun_step_ms": console.loop.stats.worst_step_ms,
                "nice_browser": nice_browser, "load_average": list(os.getloadavg()),
                "loop_scheduling": console.loop.scheduling,
                "step_time_median_ms": console.loop.stats.step_time_median_ms}
    finally:
        if browser_obj is not None:
            browser_obj.close()
        if pw is not None:
            pw.stop()
        console.stop()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = median_scene_update_us()
    if "--cpu" in argv:
        seconds = float(argv[argv.index("--seconds") + 1]) if "--seconds" in argv else 10.0
        out.update(cpu_of_running_console(seconds=seconds, browser="--no-browser" not in argv,
                                          moving="--idle" not in argv, nice_browser="--nice-browser" in argv))
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
