"""Helpers shared by the server and browser tests."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import time
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
#: flags for Debian chromium here: as root, headless, with no background traffic on the closed network
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]
#: plus WebGL through SwiftShader for the 3-D view
WEBGL_ARGS = CHROMIUM_ARGS + ["--use-gl=swiftshader", "--enable-unsafe-swiftshader", "--disable-dev-shm-usage"]


#: the fast lane (``pytest -m "not slow"``, set in conftest.py) runs each property with a quarter of its examples
#: (at least 20); the full suite — what CI runs — runs them all
FAST_LANE = False


def examples(n: int) -> int:
    """Hypothesis ``max_examples`` for a property with ``n`` examples in the full suite."""
    return max(20, n // 4) if FAST_LANE else n


def chromium_path() -> str:
    """The system Chromium, or skip (a failure under CI=true: tests/conftest.py turns skips into failures)."""
    try:
        import playwright.sync_api  # noqa: F401  (presence check)
    except ImportError:
        pytest.skip("playwright is not installed")
    path = CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium")
    if not path:
        pytest.skip("Debian chromium is not installed")
    return path


def cli(*args: str) -> subprocess.CompletedProcess:
    """``whap-console ARGS`` run in this process (``whap_console.cli.main``), returning what a subprocess would
    (``returncode``, ``stdout``, ``stderr``) without a new interpreter's start-up (imports, numba's cache) per
    call. ``tests/test_cli_errors.py`` keeps running the real command as a subprocess."""
    from whap_console.cli import main
    from whap_console.tools.progress import set_quiet

    out, err = io.StringIO(), io.StringIO()
    try:
        with redirect_stdout(out), redirect_stderr(err):
            try:
                code = main([str(a) for a in args])
            except SystemExit as e:  # argparse: --help (0) or a bad value (2)
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    finally:
        set_quiet(False)  # --quiet is process-wide: do not leak it into the next test
    return subprocess.CompletedProcess(["whap-console", *map(str, args)], code, out.getvalue(), err.getvalue())


VIEWPORT = {"width": 1400, "height": 900}  #: the browser tests' window (the README screenshot's size)


@contextmanager
def chromium(args=WEBGL_ARGS):
    """Headless Debian Chromium through playwright (skipped when missing, see :func:`chromium_path`), with
    ``args`` (:data:`WEBGL_ARGS`: SwiftShader WebGL for the 3-D view; :data:`CHROMIUM_ARGS` without); yields the
    playwright ``Browser`` and closes it at the end."""
    path = chromium_path()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=path, headless=True, args=list(args))
        try:
            yield browser
        finally:
            browser.close()


def fig6_rearm(c):
    """For a test that waits on the staged Fig. 6 run of console ``c``: a function to call while it waits. Where
    the loop's last step reads "rearm sliders" (a heartbeat gap of the loaded client zeroed them, by design) it
    posts the Fig. 6 slider value again as the driver, as an operator reading it would; returns whether it did."""
    from whap_console.console.services.fig6 import fig6_plan

    fraction = tuple(float(v) for v in fig6_plan(c.sim.robot, c.loop.operator.v_max, c.loop.operator.w_max).fraction)

    def rearm() -> bool:
        last = c.loop.step_log(c.loop.last_seq - 1)
        return bool(last) and last[-1].status == "rearm sliders" and c.arbiter.post_sliders(c.arbiter.driver,
                                                                                             fraction)

    return rearm


def open_console_page(browser, url: str, viewport: dict | None = None):
    """A new page on the console at ``url``, returned once viser's canvas is there."""
    page = browser.new_page(viewport=viewport or VIEWPORT)
    page.set_default_timeout(120_000)  # a software-rendered page on a loaded 2-core machine answers late
    page.goto(url)
    page.wait_for_selector("canvas", timeout=60000)
    return page


def close_notices(page) -> None:
    """Close viser's notifications (its "software WebGL" notice would cover part of the view)."""
    try:
        for _ in range(3):
            page.locator(".mantine-Notification-closeButton").first.click(timeout=1000)
    except Exception:
        pass


def browser_driving_with_gizmo(c) -> tuple[int, object]:
    """Wait until the browser on console ``c`` drives, every panel is built and the gizmo is in the driver's
    scene; returns ``(driver client id, its viser client)``."""
    wait_for(lambda: c.arbiter.driver is not None and c.panels and all(
        p.ready for p in c.panels.values()), 30, "the browser to drive")
    driver_id = next(iter(c.panels))
    wait_for(lambda: c.scene.gizmo is not None and c.scene.gizmo[0] == driver_id, 20, "the gizmo")
    return driver_id, c.panels[driver_id].client


@contextmanager
def console_in_chromium(**console_args):
    """A started :class:`~whap_console.console.app.Console` (free port) and a headless Chromium page on it:
    yields ``(console, browser, page)``; the browser closes and the console stops at the end."""
    chromium_path()  # skip before starting anything
    from whap_console.console.app import Console

    ARTIFACTS.mkdir(exist_ok=True)
    c = Console(port=0, **console_args).start()
    try:
        with chromium() as browser:
            yield c, browser, open_console_page(browser, c.url)
    finally:
        c.stop()


#: [s] every wait lasts at least this long before it gives up: a deadline, not a timing assertion — a condition
#: that comes true returns at once, and on a loaded machine (scripts/check_under_load.sh) servers, browsers and
#: SwiftShader may take many times longer than on an idle one. Timing targets are asserted on the server's clock.
MIN_TIMEOUT_S = 60.0


def wait_for(cond, timeout: float = 2.0, what: str | None = None, step: float = 0.01):
    """Poll ``cond`` until it returns something truthy and return that; on timeout (at least
    :data:`MIN_TIMEOUT_S`) raise if ``what`` names what was awaited, else return the last (falsy) value."""
    t_end = time.monotonic() + max(timeout, MIN_TIMEOUT_S)
    while time.monotonic() < t_end:
        v = cond()
        if v:
            return v
        time.sleep(step)
    v = cond()
    if not v and what is not None:
        raise AssertionError(f"timed out waiting for {what}")
    return v


def wait_js(page, expression: str, what: str, timeout: float = 60.0):
    """Wait until the JavaScript ``expression`` is truthy in ``page`` (or a frame).

    Polled from Python with ``page.evaluate``, not Playwright's ``wait_for_function``: the latter re-evaluates a
    string predicate with ``eval`` inside the page, which our pages' Content-Security-Policy (``script-src 'self'``)
    refuses in some Chromium builds (seen in CI: ``EvalError ... 'unsafe-eval' is not an allowed source``)."""
    return wait_for(lambda: page.evaluate(f"Boolean({expression})"), timeout, what, step=0.05)


def poll(cond, seconds: float, step: float = 0.02) -> bool:
    """One attempt inside a retry loop (no :data:`MIN_TIMEOUT_S` floor): True as soon as ``cond()`` holds, False
    after ``seconds``. The retry loop around it is a :func:`wait_for` with a generous deadline."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(step)
    return bool(cond())


def steps_read_after(loop, t: float, n: int, timeout: float = 30.0, after_seq: int = -1) -> list:
    """Wait until the control ``loop`` logged ``n`` steps that read their input after ``t`` (``time.monotonic``
    [s], the server clock) and return them (:class:`~whap_console.sim.loop.StepStamp`, oldest first). Counts the
    loop's own steps, so a starved loop makes this wait longer, never makes it pass early."""

    def found():
        log = [s for s in loop.step_log(after_seq) if s.input_read_s is not None and s.input_read_s > t]
        return log if len(log) >= n else None

    return wait_for(found, timeout, f"{n} control steps that read their input after t={t:.3f} s")
