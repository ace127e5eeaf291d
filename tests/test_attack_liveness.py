"""Issue 13 item 2: a driver whose browser freezes with its connections open does not keep the arm moving.

The sliders count only while the driver's embedded input page beats (>= 20 Hz, from its heartbeat worker);
silence longer than 0.2 s (server clock) zeroes the twist, and only a fresh slider value resumes. Two
attacks: a raw input-page client that stops sending with its TCP connection open, and a real Chromium frozen
with SIGSTOP.

The property is checked on the control loop's own stamps (:meth:`ControlLoop.step_log`): every step whose input
was read more than SLIDER_TIMEOUT_S after the last heartbeat (both ``time.monotonic``, the server's clock)
applied zero twist. No wall-time bound: a starved loop runs late, but a late step still reads zero.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time

import numpy as np
import pytest
from support import CHROMIUM_ARGS, chromium_path, steps_read_after, wait_for
from test_console_server import ViserWire

from whap_console.console.app import SLIDER_TIMEOUT_S, Console
from whap_console.sim.loop import SetEnabled


class MotionLog:
    """The loop's own step log (:meth:`ControlLoop.step_log`): every step's input read time ``input_read_s``
    (``time.monotonic``, stamped by the loop thread when it asked the arbiter, the same clock as the arbiter's
    heartbeat receipts), its status and the twist it applied. Stamps taken by a subscriber after publication
    would count a starved thread's scheduling lag as motion; these do not."""

    def __init__(self, console: Console):
        self.loop = console.loop

    def steps(self):
        return self.loop.step_log()

    def last_read_s(self) -> float:
        log = self.loop.step_log(self.loop.last_seq - 1)
        return log[-1].input_read_s if log else float("-inf")

    def moving_read_after(self, t: float) -> list:
        """Steps that read their input after ``t`` [s] and applied a twist."""
        return [s for s in self.steps() if s.input_read_s is not None and s.input_read_s > t and np.any(s.twist)]

    def moved_recently(self) -> bool:
        return bool(self.moving_read_after(time.monotonic() - 0.05))


def assert_no_twist_after_timeout(log: MotionLog, last_beat: float, label: str) -> None:
    """The safety property: every step whose input was read more than SLIDER_TIMEOUT_S after the driver's last
    heartbeat (both on the server clock) applies zero twist, and its arm does not move."""
    steps = [s for s in log.steps() if s.input_read_s is not None and s.input_read_s >= last_beat]
    late = [s for s in steps if s.input_read_s - last_beat > SLIDER_TIMEOUT_S]
    moving = [s for s in steps if np.any(s.twist)]
    last_moving = (moving[-1].input_read_s - last_beat) if moving else 0.0
    print(f"\n{label}: last twist read {last_moving * 1000:.0f} ms after the last heartbeat (loop clock, bound "
          f"{SLIDER_TIMEOUT_S * 1000:.0f} ms); {len(late)} steps read later, all with twist "
          f"{max((float(np.abs(s.twist).max()) for s in late), default=0.0):g} and |q̇| "
          f"{max((s.qd_applied_norm for s in late), default=0.0):g}")
    assert len(late) >= 10, "too few steps after the timeout to check"
    bad = [(round((s.input_read_s - last_beat) * 1000, 1), s.status) for s in late if np.any(s.twist)]
    assert not bad, f"steps read after the timeout applied a twist: {bad[:10]}"
    assert all(s.qd_applied_norm == 0.0 for s in late), "the arm moved with zero twist"


def start_driving(c: Console, key: str) -> None:
    # re-asked until the loop holds it: the driver's panel, built meanwhile, may post its own "off" first
    wait_for(lambda: c.loop.post(SetEnabled(True)) or c.loop.operator.enabled, 30, "motion enabled", step=0.1)
    # a slider value (again, as an operator would, if a heartbeat gap of a starved browser re-armed the sliders)
    wait_for(lambda: c.arbiter.post_sliders(key, (0.0, 0.4, 0.0, 0.0, 0.0, 0.0))
             and c.arbiter.current().status == "driving", 20, "driving", step=0.05)


def wait_moving(c: Console, log: MotionLog, key: str) -> None:
    """Until a step applied the slider twist; the slider value is re-sent meanwhile, as an operator would, when
    a heartbeat gap of a starved page disarmed the sliders."""
    wait_for(lambda: (c.arbiter.post_sliders(key, (0.0, 0.4, 0.0, 0.0, 0.0, 0.0)) and False) or log.moved_recently(),
             30, "the arm to move", step=0.05)


def wait_past_timeout(c: Console, log: MotionLog, n: int = 20) -> None:
    """Until the loop read its input ``n`` times later than SLIDER_TIMEOUT_S after the last heartbeat."""
    def enough() -> bool:
        t = c.arbiter.current().last_receipt_s + SLIDER_TIMEOUT_S
        return sum(1 for s in log.steps() if s.input_read_s is not None and s.input_read_s > t) >= n
    wait_for(enough, 30, f"{n} steps past the timeout")


@pytest.mark.slow  # a console and a frozen page: over 1 s, the full run keeps it
def test_frozen_page_stops_the_sliders_within_200ms_and_needs_a_fresh_move():
    c = Console(port=0).start()
    log = MotionLog(c)
    try:
        w = ViserWire(c.url)  # a viser client plus its input page's heartbeat (50 Hz)
        wait_for(lambda: c.arbiter.driver == "viser-0", 10, "the driver")
        wait_for(lambda: 0 in c.panels and c.panels[0].ready, 30, "the driver's panel")
        wait_for(lambda: c.arbiter.counters.get("heartbeats", 0) > 5, 10, "the heartbeat")
        start_driving(c, "viser-0")
        wait_moving(c, log, "viser-0")

        w.heartbeat.freeze()  # the page stops sending; its TCP connection and the viser socket stay open
        wait_for(lambda: c.arbiter.current().status == "input lost", 10, "input lost")
        wait_past_timeout(c, log)  # the loop stepped well past the timeout (its own read stamps)
        last_beat = c.arbiter.current().last_receipt_s  # read again: a beat in flight at the freeze counts
        assert_no_twist_after_timeout(log, last_beat, "frozen page")
        assert np.allclose(c.arbiter.current().twist_fraction, 0.0)

        w.heartbeat.thaw()  # the page comes back: still no motion until a fresh slider value
        wait_for(lambda: c.arbiter.current().status == "rearm sliders", 10, "rearm sliders")
        after = steps_read_after(c.loop, time.monotonic(), 30)
        assert not [s for s in after if np.any(s.twist)], "moved again without a fresh slider value"
        assert {s.status for s in after} <= {"rearm sliders", "input lost"}, {s.status for s in after}
        vy = w.find_gui("vy", "GuiSliderMessage")
        w.set_value(vy, 0.3)
        wait_for(lambda: c.arbiter.current().status == "driving", 10, "driving after a fresh slider value")
        n_fresh = c.loop.last_seq
        wait_for(lambda: any(np.any(s.twist) for s in c.loop.step_log(n_fresh)), 10, "the fresh value applied")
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
                wait_moving(c, log, driver)

                pids = _chromium_pids()
                assert pids, "no chromium process found"
                for p in pids:
                    os.kill(p, signal.SIGSTOP)
                wait_for(lambda: c.arbiter.current().status == "input lost", 10, "input lost")
                wait_past_timeout(c, log, 50)
                assert_no_twist_after_timeout(log, c.arbiter.current().last_receipt_s, "chromium frozen (SIGSTOP)")
                assert c.arbiter.driver == driver  # the connections are still open: only the heartbeat stopped

                for p in pids:
                    os.kill(p, signal.SIGCONT)
                pids = []
                wait_for(lambda: c.arbiter.current().status == "rearm sliders", 20, "the page back, not driving")
                after = steps_read_after(c.loop, time.monotonic(), 50)
                assert not [s for s in after if np.any(s.twist)], "moved again without a fresh slider value"
            finally:
                for p in pids:
                    with contextlib.suppress(OSError):
                        os.kill(p, signal.SIGCONT)
                browser.close()
    finally:
        c.stop()
