"""Issue 13 item 2: a driver whose browser freezes with its connections open does not keep the arm moving.

The sliders count only while the driver's embedded input page beats (>= 20 Hz, from its heartbeat worker);
silence longer than 0.2 s (server clock) zeroes the twist, and only a fresh slider value resumes. Two
attacks: a raw input-page client that stops sending with its TCP connection open, and a real Chromium frozen
with SIGSTOP.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time

import numpy as np
import pytest
from support import CHROMIUM_ARGS, chromium_path, wait_for
from test_console_server import ViserWire

from whap_console.console.app import SLIDER_TIMEOUT_S, Console
from whap_console.sim.loop import SetEnabled


class MotionLog:
    """Loop subscriber: (server time [s], |q̇ applied|) of every step."""

    def __init__(self, console: Console):
        self.rows: list[tuple[float, float]] = []
        console.loop.subscribe(lambda s: self.rows.append((time.monotonic(), float(np.linalg.norm(s.qd_applied)))))

    def last_moving_after(self, t: float) -> float | None:
        moving = [r[0] for r in self.rows if r[0] >= t and r[1] > 1e-9]
        return moving[-1] if moving else None


def start_driving(c: Console, key: str) -> None:
    c.loop.post(SetEnabled(True))
    wait_for(lambda: c.loop.operator.enabled, 10, "motion enabled")
    # a slider value (again, as an operator would, if a heartbeat gap of a starved browser re-armed the sliders)
    wait_for(lambda: c.arbiter.post_sliders(key, (0.0, 0.4, 0.0, 0.0, 0.0, 0.0))
             and c.arbiter.current().status == "driving", 20, "driving", step=0.05)


def test_frozen_page_stops_the_sliders_within_200ms_and_needs_a_fresh_move():
    c = Console(port=0).start()
    log = MotionLog(c)
    try:
        w = ViserWire(c.url)  # a viser client plus its input page's heartbeat (50 Hz)
        wait_for(lambda: c.arbiter.driver == "viser-0", 10, "the driver")
        wait_for(lambda: c.arbiter.counters.get("heartbeats", 0) > 5, 10, "the heartbeat")
        start_driving(c, "viser-0")
        wait_for(lambda: log.last_moving_after(time.monotonic() - 0.05), 10, "the arm to move")

        w.heartbeat.freeze()  # the page stops sending; its TCP connection and the viser socket stay open
        wait_for(lambda: c.arbiter.current().status == "input lost", 5, "input lost")
        last_beat = c.arbiter.current().last_receipt_s
        wait_for(lambda: log.rows[-1][0] > last_beat + SLIDER_TIMEOUT_S + 0.1, 5, "more steps")
        last_moving = log.last_moving_after(last_beat)
        gap = (last_moving - last_beat) if last_moving is not None else 0.0
        print(f"\nfrozen page: last motion {gap * 1000:.0f} ms after the last heartbeat (server clock)")
        assert gap <= SLIDER_TIMEOUT_S + 2 * c.loop.period, gap
        assert np.allclose(c.arbiter.current().twist_fraction, 0.0)

        w.heartbeat.thaw()  # the page comes back: still no motion until a fresh slider value
        wait_for(lambda: c.arbiter.current().status == "rearm sliders", 5, "rearm sliders")
        t_thaw = time.monotonic()
        wait_for(lambda: log.rows[-1][0] > t_thaw + 0.3, 5, "steps after the thaw")
        assert log.last_moving_after(t_thaw) is None, "moved again without a fresh slider value"
        vy = w.find_gui("vy", "GuiSliderMessage")
        w.set_value(vy, 0.3)
        wait_for(lambda: c.arbiter.current().status == "driving", 5, "driving after a fresh slider value")
        w.close()
    finally:
        c.stop()


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for ch in children.get(p, []):
            out.append(ch)
            todo.append(ch)
    return out


def _chromium_pids() -> list[int]:
    pids = []
    for p in _descendants(os.getpid()):
        try:
            exe = os.readlink(f"/proc/{p}/exe")
        except OSError:
            continue
        if "chrom" in os.path.basename(exe):
            pids.append(p)
    return pids


@pytest.mark.slow
@pytest.mark.browser
def test_chromium_frozen_by_sigstop_stops_the_arm():
    chromium = chromium_path()
    from playwright.sync_api import sync_playwright

    c = Console(port=0).start()
    log = MotionLog(c)
    pids: list[int] = []
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 900})
                page.goto(c.url)
                driver = wait_for(lambda: c.arbiter.driver, 60, "the browser to drive")
                # the embedded page's heartbeat worker beats at >= 20 Hz
                wait_for(lambda: c.arbiter.counters.get("heartbeats", 0) > 20, 60, "the page's heartbeat")
                n0, t0 = c.arbiter.counters["heartbeats"], time.monotonic()
                time.sleep(1.0)
                rate = (c.arbiter.counters["heartbeats"] - n0) / (time.monotonic() - t0)
                print(f"\nheartbeat from the embedded page: {rate:.0f} Hz")
                assert rate >= 20, rate
                start_driving(c, driver)
                wait_for(lambda: log.last_moving_after(time.monotonic() - 0.05), 10, "the arm to move")

                pids = _chromium_pids()
                assert pids, "no chromium process found"
                for p in pids:
                    os.kill(p, signal.SIGSTOP)
                wait_for(lambda: c.arbiter.current().status == "input lost", 5, "input lost")
                last_beat = c.arbiter.current().last_receipt_s
                wait_for(lambda: log.rows[-1][0] > last_beat + SLIDER_TIMEOUT_S + 0.5, 5, "more steps")
                last_moving = log.last_moving_after(last_beat)
                gap = (last_moving - last_beat) if last_moving is not None else 0.0
                print(f"chromium frozen (SIGSTOP): last motion {gap * 1000:.0f} ms after the last heartbeat")
                assert gap <= SLIDER_TIMEOUT_S + 2 * c.loop.period, gap
                assert c.arbiter.driver == driver  # the connections are still open: only the heartbeat stopped

                for p in pids:
                    os.kill(p, signal.SIGCONT)
                pids = []
                wait_for(lambda: c.arbiter.current().status == "rearm sliders", 20, "the page back, not driving")
                t_thaw = time.monotonic()
                wait_for(lambda: log.rows[-1][0] > t_thaw + 0.5, 5, "steps after the thaw")
                assert log.last_moving_after(t_thaw) is None, "moved again without a fresh slider value"
            finally:
                for p in pids:
                    with contextlib.suppress(OSError):
                        os.kill(p, signal.SIGCONT)
                browser.close()
    finally:
        c.stop()
