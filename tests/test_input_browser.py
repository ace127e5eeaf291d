"""Headless Chromium against the real input page with a mocked ``navigator.getGamepads``.

Asserts, on the arbiter (what the control loop reads): motion only while the deadman is held, the default
mapping's signs, keyboard jogging, and that after the page stops sending the twist is zero within 100 ms of the
last frame *by the server's clock*.

Timing: the arbiter evaluates the watchdog lazily at the time it is asked, so the exact boundary is checked
deterministically with explicit server times (``current(now=last + 0.0999)`` moves, ``current(now=last +
0.1001)`` does not). Nothing is asserted on the test's own wall clock: on a loaded machine the browser may
deliver frames late or the poller may run late, so every wait is on a condition (generous deadlines), and the
live poll only checks that zero is never seen before ``last + 0.1 s`` of the server's clock.
"""

from __future__ import annotations

import functools
import os
import time

import numpy as np
import pytest
import support
from support import ARTIFACTS, CHROMIUM_ARGS, chromium_path, wait_js

from whap_console.console.input.arbiter import InputArbiter
from whap_console.console.input.input_server import InputServer

wait_for = functools.partial(support.wait_for, timeout=20.0, step=0.002)  # fine polling; generous under load

SILENCE_S = 0.3  #: [s, server clock] the page counts as silent after this long without a frame

FAKE_PAD = r"""
(() => {
  const pad = { id: "Fake Standard Pad (STANDARD GAMEPAD Vendor: 0000 Product: 0000)", mapping: "standard",
                index: 0, connected: true, axes: [0, 0, 0, 0], buttons: new Array(17).fill(0), present: true };
  window.__pad = pad;
  const snapshot = () => ({
    id: pad.id, index: 0, mapping: pad.mapping, connected: pad.connected, timestamp: performance.now(),
    axes: pad.axes.slice(),
    buttons: pad.buttons.map((v) => ({ pressed: v > 0.5, touched: v > 0, value: v })),
  });
  Object.defineProperty(Navigator.prototype, "getGamepads", {
    configurable: true, writable: true,
    value: function () { return pad.present ? [snapshot(), null, null, null] : [null, null, null, null]; },
  });
})();
"""


def _playwright_or_skip():
    chromium = chromium_path()
    from playwright.sync_api import sync_playwright

    return sync_playwright, chromium


@pytest.fixture(scope="module")
def pw():
    """The module's one Playwright (a second ``sync_playwright()`` in the same thread refuses to start)."""
    sync_playwright, chromium = _playwright_or_skip()
    with sync_playwright() as p:
        p.chromium_executable = chromium
        yield p


@pytest.fixture(scope="module")
def browser(pw):
    try:
        b = pw.chromium.launch(executable_path=pw.chromium_executable, args=CHROMIUM_ARGS, headless=True)
    except Exception as e:  # pragma: no cover - broken browser install
        if os.environ.get("CI") == "true":
            raise
        pytest.skip(f"chromium does not start: {e}")
    yield b
    b.close()


@pytest.fixture
def setup(browser):
    arb = InputArbiter()
    srv = InputServer(arb).start()
    key = arb.connect("viser-1")          # what the console does for each viser client
    ctx = browser.new_context(viewport={"width": 320, "height": 560})
    ctx.add_init_script(FAKE_PAD)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(srv.page_url(link=key))
    wait_js(page, "window.__whapInput && window.__whapInput.connected && window.__whapInput.config",
            "the input page to connect and read its config")
    yield arb, srv, page
    ctx.close()
    srv.stop()
    assert not errors, errors


def pad(page, axes=None, buttons=None):
    """Set the fake pad's axes {index: value} / buttons {index: value}."""
    js = ""
    for i, v in (axes or {}).items():
        js += f"window.__pad.axes[{i}] = {v};"
    for i, v in (buttons or {}).items():
        js += f"window.__pad.buttons[{i}] = {v};"
    page.evaluate(js or "0")


DEADMAN = 4


@pytest.mark.browser
def test_gamepad_deadman_signs_and_watchdog(setup):
    arb, srv, page = setup
    assert arb.take_control("viser-1")
    arb.set_active_source("gamepad")

    # stick up, deadman released: frames arrive, nothing moves
    pad(page, axes={1: -1.0})
    assert wait_for(lambda: arb.current().status == "deadman released")
    time.sleep(0.15)
    assert not arb.current().moving and np.all(arb.current().twist_fraction == 0)

    # deadman held: left stick up -> +vx, nothing else
    pad(page, buttons={DEADMAN: 1})
    assert wait_for(lambda: arb.current().moving)
    assert wait_for(lambda: arb.current().twist_fraction[0] > 0.99)
    tw = arb.current().twist_fraction
    assert np.all(tw[1:] == 0)

    # other documented signs, deadman still held
    checks = [({1: 0.0, 0: -1.0}, {}, 1, +1),      # left stick left  -> +vy
              ({0: 0.0, 3: -1.0}, {}, 4, +1),      # right stick up   -> +wy
              ({3: 0.0, 2: -1.0}, {}, 5, +1),      # right stick left -> +wz
              ({2: 0.0}, {7: 1}, 2, +1),           # RT               -> +vz
              ({}, {7: 0, 6: 1}, 2, -1)]           # LT               -> -vz
    def rearmed(cond):
        """``cond`` once moving; a frame late by > 100 ms on a loaded machine disarms the watchdog (by design):
        then the deadman is released and pressed again, as an operator would, and ``cond`` awaited afresh."""
        def check() -> bool:
            if arb.current().status == "rearm deadman":
                pad(page, buttons={DEADMAN: 0})
                support.poll(lambda: arb.current().status == "deadman released", 2.0)
                pad(page, buttons={DEADMAN: 1})
            return support.poll(cond, 1.0)
        return wait_for(check, step=0.05)

    for axes, buttons, k, sign in checks:
        pad(page, axes=axes, buttons=buttons)
        assert rearmed(lambda k=k, sign=sign: np.sign(arb.current().twist_fraction[k]) == sign
                       and np.count_nonzero(arb.current().twist_fraction) == 1), (axes, buttons, arb.current())
    pad(page, buttons={6: 0})
    pad(page, axes={1: -1.0})

    # releasing the deadman stops on the next frame (its status, not the watchdog's); pressing again resumes
    pad(page, buttons={DEADMAN: 0})
    assert wait_for(lambda: arb.current().status == "deadman released")
    assert not arb.current().moving
    pad(page, buttons={DEADMAN: 1})
    assert wait_for(lambda: arb.current().moving)

    ARTIFACTS.mkdir(exist_ok=True)
    page.wait_for_timeout(150)  # let the status line catch up for the picture
    page.screenshot(path=str(ARTIFACTS / "input_page_driving.png"), full_page=True)

    # the page goes silent (streaming loop stopped, socket still open): watchdog
    wd = arb.watchdog("gamepad")
    early = []  # a zero seen before 0.1 s of silence (server clock) would be a watchdog bug

    def silent():
        last_seen = wd.last_receipt_s  # read first: a frame arriving meanwhile can only make `out` move
        now = arb.clock()
        out = arb.current(now)
        if not out.moving and out.status == "input lost" and now - last_seen <= 0.1:
            early.append(now - last_seen)
        return not out.moving and now - last_seen > SILENCE_S

    def drive_again() -> None:
        """Moving again; a frame late by > 100 ms (a loaded machine, a screenshot) disarms: re-press the deadman."""
        page.evaluate("window.__whapInput.start()")
        if not support.poll(lambda: arb.current().moving, 2.0):
            pad(page, buttons={DEADMAN: 0})
            assert wait_for(lambda: arb.current().status == "deadman released")
            pad(page, buttons={DEADMAN: 1})
            assert wait_for(lambda: arb.current().moving)

    for _attempt in range(10):  # until the last frame before the silence was one that allowed motion
        drive_again()
        page.evaluate("window.__whapInput.stop()")
        assert wait_for(silent, what="the page to fall silent and the watchdog to stop the arm")
        if wd.armed and wd.deadman:
            break
    else:
        raise AssertionError("the stream kept being disarmed by late frames before it went silent")
    assert not early, early
    last = wd.last_receipt_s
    out = arb.current()
    assert out.status == "input lost" and np.all(out.twist_fraction == 0)
    # the exact boundary, on the server's clock: moving until 100 ms after the last frame, stopped after
    assert arb.current(last + 0.0999).moving and not arb.current(last + 0.1001).moving
    # nothing arrives later that would restart it
    time.sleep(0.2)
    assert wd.last_receipt_s == last and arb.current().status == "input lost"

    # fresh frames with the deadman still held: stays stopped until a release + re-press
    page.evaluate("window.__whapInput.start()")
    assert wait_for(lambda: arb.watchdog("gamepad").last_receipt_s > last)
    assert wait_for(lambda: arb.current().status == "rearm deadman")
    assert not arb.current().moving
    pad(page, buttons={DEADMAN: 0})
    assert wait_for(lambda: arb.current().status == "deadman released")
    pad(page, buttons={DEADMAN: 1})
    assert wait_for(lambda: arb.current().moving)

    # the pad disconnects: the page stops sending gamepad frames, the watchdog stops the arm
    page.evaluate("window.__pad.present = false")
    assert wait_for(lambda: arb.current().status == "input lost")
    st = srv.stats()
    assert st["rejected"] == {}
    page.screenshot(path=str(ARTIFACTS / "input_page_input_lost.png"), full_page=True)


@pytest.mark.slow  # browser; the fast lane keeps the gamepad test
@pytest.mark.browser
def test_stream_rate_at_least_50hz(setup):
    """Gamepad frames counted at receipt by the server over 0.5 s of its own clock (sent even when unchanged)."""
    arb, srv, page = setup
    arb.take_control("viser-1")
    wd = arb.watchdog("gamepad")
    assert wait_for(lambda: wd.frames > 0)
    n0, t0 = wd.frames, arb.clock()
    time.sleep(0.5)
    n1, t1 = wd.frames, arb.clock()
    rate = (n1 - n0) / (t1 - t0)
    assert rate >= 50, rate
    assert max(c["rate_hz"] for c in srv.connections()) >= 50


@pytest.mark.slow  # browser; the fast lane keeps the gamepad test
@pytest.mark.browser
def test_keyboard_jog_stop_key_and_no_control_buttons(setup):
    """The page has no Take control / Release / source / STOP of its own (the console panel's are the one set):
    it says where they are, shows the stream rate the server measures and why input is lost."""
    arb, srv, page = setup
    for sel in ("#take", "#release", "#source", "#stop", "button", "select"):
        assert page.locator(sel).count() == 0, sel
    assert wait_for(lambda: "in the console" in page.inner_text("#controls"))
    assert "Take control, input source and STOP are in the console" in page.inner_text("#controls")
    assert "key X" in page.inner_text("#controls")       # the keyboard's stop key, for whoever drives
    assert arb.take_control("viser-1")
    arb.set_active_source("keyboard", "viser-1")
    page.click("#pad")                           # focus the page
    page.keyboard.down("w")
    assert wait_for(lambda: arb.current().status == "deadman released")
    assert not arb.current().moving              # no deadman yet
    page.keyboard.down("Shift")
    assert wait_for(lambda: arb.current().twist_fraction[0] > 0)
    tw = arb.current().twist_fraction
    assert tw[0] == pytest.approx(0.5) and np.all(tw[1:] == 0)
    # the measured rate, on the server's clock, and on the page against what the watchdog needs
    assert wait_for(lambda: arb.current().rate_hz >= 50)
    assert wait_for(lambda: "(watchdog needs ≥ 10 Hz)" in page.inner_text("#srv-rate"))
    assert int(page.inner_text("#srv-rate").split()[0]) >= 10, page.inner_text("#srv-rate")
    page.keyboard.up("Shift")
    assert wait_for(lambda: not arb.current().moving)
    page.keyboard.up("w")
    page.keyboard.down("Space")
    page.keyboard.down("a")
    assert wait_for(lambda: arb.current().twist_fraction[1] > 0)
    assert arb.current().moving and arb.current().twist_fraction[1] == pytest.approx(0.5)
    page.keyboard.up("a")
    page.keyboard.up("Space")
    page.keyboard.down("x")                      # the keyboard's stop key latches a stop
    assert wait_for(lambda: arb.current().status == "stopped")
    page.keyboard.up("x")
    page.keyboard.down("Shift")                  # a deadman press clears the stop
    assert wait_for(lambda: arb.current().status == "driving")
    page.keyboard.up("Shift")
    # the stream falls silent: the server says why input is lost, and so does the page
    page.evaluate("window.__whapInput.stop()")    # silence with the socket open
    assert wait_for(lambda: arb.current().lost_reason is not None
                    and "no messages for" in arb.current().lost_reason)
    assert wait_for(lambda: "no messages for" in page.inner_text("#lost"))
    page.screenshot(path=str(ARTIFACTS / "input_page_lost.png"), full_page=True)


@pytest.mark.slow  # browser; the fast lane keeps the gamepad test
@pytest.mark.browser
def test_page_works_inside_an_iframe_from_another_local_port(browser):
    """Like the viser panel: a parent page on another port embeds the input page with allow="gamepad"."""
    import http.server
    import threading

    arb = InputArbiter()
    srv = InputServer(arb).start()
    key = arb.connect("viser-2")
    arb.take_control("viser-2")
    arb.set_active_source("gamepad")
    parent_html = f"<!DOCTYPE html><html><body><h1>console</h1>{srv.iframe_html(link=key)}</body></html>".encode()

    class Parent(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(parent_html)))
            self.end_headers()
            self.wfile.write(parent_html)

        def log_message(self, *a):
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Parent)
    th = threading.Thread(target=httpd.serve_forever, daemon=True)
    th.start()
    ctx = browser.new_context()
    ctx.add_init_script(FAKE_PAD)  # init scripts run in every frame, so the iframe sees the fake pad
    try:
        page = ctx.new_page()
        page.goto(f"http://127.0.0.1:{httpd.server_address[1]}/")
        frame = page.frame_locator("iframe")
        frame.locator("#conn").wait_for()
        assert wait_for(lambda: arb.watchdog("gamepad").frames > 5)
        child = next(f for f in page.frames if f.url.startswith(srv.page_url()[:-1]))
        child.evaluate("window.__pad.axes[1] = -1; window.__pad.buttons[4] = 0")
        assert wait_for(lambda: arb.current().status == "deadman released")
        child.evaluate("window.__pad.buttons[4] = 1")
        assert wait_for(lambda: arb.current().twist_fraction[0] > 0.99)
        assert srv.stats()["refused_handshakes"] == {}
    finally:
        ctx.close()
        httpd.shutdown()
        httpd.server_close()
        th.join()
        srv.stop()


@pytest.mark.slow  # browser, and Chromium only throttles a hidden frame after ~10 s
@pytest.mark.browser
def test_page_scrolled_out_of_view_keeps_streaming(pw):
    """Issue 17: in the console the input page sits at the end of the panel, usually scrolled out of view, and
    Chromium throttles the timers of a cross-origin iframe out of view to 1 Hz. The page's send loop runs on its
    worker's clock, so it keeps streaming; a timer of the page itself is measured beside it for comparison.
    Playwright switches that throttling off by default: it is switched back on here, as in a user's browser."""
    import http.server
    import threading

    chromium = pw.chromium_executable
    arb = InputArbiter()
    srv = InputServer(arb).start()
    key = arb.connect("viser-3")
    arb.take_control("viser-3")
    arb.set_active_source("gamepad")
    html = (f"<!DOCTYPE html><html><body><div style='height:3000px'>console panel</div>"
            f"{srv.iframe_html(link=key)}</body></html>").encode()

    class Parent(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(html)))
            self.end_headers()
            self.wfile.write(html)

        def log_message(self, *a):
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Parent)
    th = threading.Thread(target=httpd.serve_forever, daemon=True)
    th.start()
    probe = """() => new Promise(res => {
      let n = 0; const t0 = performance.now(); const id = setInterval(() => n++, 10);
      setTimeout(() => { clearInterval(id); res(n / ((performance.now() - t0) / 1000)); }, 3000); })"""
    try:
        # the module's Playwright, a browser of its own with Chromium's timer throttling on
        b = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS, headless=True, ignore_default_args=[
            "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
            "--disable-backgrounding-occluded-windows"])
        try:
            ctx = b.new_context(viewport={"width": 800, "height": 600})
            ctx.add_init_script(FAKE_PAD)
            page = ctx.new_page()
            page.goto(f"http://127.0.0.1:{httpd.server_address[1]}/")
            wd = arb.watchdog("gamepad")
            assert wait_for(lambda: wd.frames > 0)
            child = next(f for f in page.frames if "link=" in f.url)
            time.sleep(11)  # Chromium throttles a frame that stayed hidden for 10 s
            page_timer_hz = child.evaluate(probe)  # a timer of the page itself, out of view
            n0, t0 = wd.frames, arb.clock()
            time.sleep(2.0)
            rate = (wd.frames - n0) / (arb.clock() - t0)
            print(f"\ninput page out of view: its own 10 ms timer {page_timer_hz:.1f} Hz, the worker-clocked "
                  f"gamepad stream {rate:.1f} Hz at the server (watchdog needs >= {1 / arb.timeout_s:.0f} Hz)")
            assert rate >= 2 / arb.timeout_s, rate
        finally:
            b.close()
    finally:
        httpd.shutdown()
        httpd.server_close()
        th.join()
        srv.stop()
