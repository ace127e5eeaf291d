"""Issue 17, takeover etiquette in the real console with two raw viser clients (viser's wire protocol, each with
its input page's heartbeat): taking control tells the driver (a notification in its tab and a *Keep control*
button in its panel); the driver keeps control, or says nothing and the takeover completes at 3 s on the
server's clock; STOP from the panel still latches within one control period while a takeover is pending."""

from __future__ import annotations

import time

import numpy as np
import pytest
from support import poll, wait_for
from test_console_server import ViserWire

from whap_console.console.app import Console


def notifications(w: ViserWire, since: int = 0) -> list[str]:
    """Titles of the notifications ``w`` was shown (messages from index ``since``)."""
    with w._lock:
        msgs = list(w.messages[since:])
    return [m["props"]["title"] for m in msgs if m.get("type") == "NotificationShowMessage"]


def visible(w: ViserWire, uuid: str) -> bool | None:
    """The latest ``visible`` of a GUI element as ``w`` was told (None if never set)."""
    with w._lock:
        vals = [m["updates"]["visible"] for m in w.messages if m.get("type") == "GuiUpdateMessage"
                and m.get("uuid") == uuid and "visible" in m.get("updates", {})]
        first = [m["props"].get("visible") for m in w.messages if m.get("uuid") == uuid and "props" in m]
    return vals[-1] if vals else (first[-1] if first else None)


@pytest.mark.slow  # ~10 s: two 3 s windows on the server clock; the arbiter's etiquette has fast tests
def test_takeover_asks_the_driver_who_keeps_control_or_lets_it_go():
    c = Console(port=0).start()
    changes: list[tuple[float, object]] = []  # (server time [s], driver) at every loop step that saw a change
    c.loop.subscribe(lambda s: (not changes or changes[-1][1] != c.arbiter.driver)
                     and changes.append((time.monotonic(), c.arbiter.driver)))
    a = b = None
    try:
        a = ViserWire(c.url)
        wait_for(lambda: c.arbiter.driver == "viser-0", 20, "the first browser to drive")
        b = ViserWire(c.url)
        wait_for(lambda: len(c.panels) == 2 and all(p.ready for p in c.panels.values()), 20, "two panels")
        keep_a = a.find_gui("Keep control", "GuiButtonMessage")
        take_b = b.find_gui("Take control", "GuiButtonMessage")
        assert not visible(a, keep_a)

        # --- 1. B asks; A is told and keeps control (a long grace: a loaded machine may take seconds to show
        #        the notification, and Keep control must arrive before the deadline) ----------------------------
        c.arbiter.takeover_grace_s = 60.0
        na, nb = len(a.messages), len(b.messages)
        b.click(take_b)
        tk = wait_for(lambda: c.arbiter.takeover, 20, "the takeover request")
        assert tk.driver == "viser-0" and tk.requester == "viser-1"
        wait_for(lambda: "Another browser asks to drive" in notifications(a, na), 20, "the driver's notification")
        wait_for(lambda: "Asked the driver" in notifications(b, nb), 20, "the requester's notification")
        wait_for(lambda: visible(a, keep_a) is True, 20, "Keep control shown to the driver")
        assert not b.messages or "Another browser asks to drive" not in notifications(b, nb)
        # the requester may STOP while it waits (anyone may stop), within one period of the server's clock
        stop_b = b.find_gui("STOP", "GuiButtonMessage")
        n_stop = len(c.loop.stop_log)
        b.click(stop_b)
        received, applied, who = wait_for(lambda: c.loop.stop_log[n_stop] if len(c.loop.stop_log) > n_stop
                                          else None, 20, "the STOP at the loop")
        assert who == "viser-1" and c.arbiter.current().status == "stopped"
        assert c.arbiter.stats()["stopped"]  # latched at receipt, before the loop's next step
        a.click(keep_a)
        wait_for(lambda: c.arbiter.takeover is None, 20, "the answer")
        assert c.arbiter.driver == "viser-0" and c.arbiter.counters["takeovers_refused"] == 1
        wait_for(lambda: "Refused" in notifications(b, nb), 20, "the requester told it was refused")
        wait_for(lambda: visible(a, keep_a) is False, 20, "Keep control hidden again")
        time.sleep(0.5)
        assert c.arbiter.driver == "viser-0"

        # --- 2. B asks again after the 3 s hold-off; A says nothing: B drives 3 s later (server clock) ----------
        c.arbiter.takeover_grace_s = 3.0  # the console's default again
        assert c.arbiter.refusal_holdoff_s == 3.0

        def ask() -> bool:
            b.click(take_b)
            return poll(lambda: c.arbiter.takeover is not None, 1.0)

        wait_for(ask, 30, "B's request after the hold-off", step=0.5)
        tk = c.arbiter.takeover
        assert tk.requester == "viser-1" and tk.deadline_s - tk.requested_s == 3.0
        t_change = wait_for(lambda: next((t for t, d in changes if d == "viser-1"), None), 30,
                            "the takeover to complete")
        assert t_change >= tk.deadline_s, (t_change, tk)  # never before the driver's 3 s are up
        assert c.arbiter.driver == "viser-1"
        wait_for(lambda: "Control taken" in notifications(a, na), 20, "the old driver told")
        print(f"\ntakeover completed {1000 * (t_change - tk.deadline_s):.1f} ms after its deadline "
              f"(first loop step that saw it); control period {1000 * c.sim.config.dt:.0f} ms")
        assert not c.errors, c.errors
        assert not c.loop.errors, c.loop.errors
    finally:
        for w in (a, b):
            if w is not None:
                w.close()
        c.stop()


def test_stop_from_the_panel_latches_within_one_period_during_a_takeover():
    c = Console(port=0).start()
    steps: list[tuple[float, str, float]] = []  # (server time [s] at publish, input status, |q̇ applied|)
    c.loop.subscribe(lambda s: steps.append((time.monotonic(), c.loop.operator.input_status,
                                             float(np.linalg.norm(s.qd_applied)))))
    a = b = None
    try:
        a = ViserWire(c.url)
        wait_for(lambda: c.arbiter.driver == "viser-0", 20, "the first browser to drive")
        b = ViserWire(c.url)
        wait_for(lambda: len(c.panels) == 2, 20, "two panels")
        c.arbiter.takeover_grace_s = 60.0  # the request stays pending throughout
        a.set_value(a.find_gui("Enable motion", "GuiCheckboxMessage"), True)
        wait_for(lambda: c.loop.operator.enabled, 20, "motion on")
        vy = a.find_gui("vy", "GuiSliderMessage")
        a.set_value(vy, 0.3)
        wait_for(lambda: c.arbiter.current().status == "driving", 20, "driving on the sliders")
        na = len(a.messages)
        b.click(b.find_gui("Take control", "GuiButtonMessage"))
        wait_for(lambda: c.arbiter.takeover is not None, 20, "the pending takeover")
        wait_for(lambda: "Another browser asks to drive" in notifications(a, na), 20, "the driver's notification")
        wait_for(lambda: steps and steps[-1][2] > 0, 20, "the arm moving")
        period = c.sim.config.dt
        n_stop = len(c.loop.stop_log)
        a.click(a.find_gui("STOP", "GuiButtonMessage"))
        received, applied, who = wait_for(lambda: c.loop.stop_log[n_stop] if len(c.loop.stop_log) > n_stop
                                          else None, 20, "the STOP at the loop")
        wait_for(lambda: steps[-1][0] > received + 5 * period, 20, "steps after the STOP")
        late = [s for s in steps if s[0] > received + period]
        assert late and all(s[1] == "stopped" and s[2] == 0.0 for s in late), late[:3]
        # at most the one step under way at the receipt may still move
        assert sum(1 for s in steps if received < s[0] <= received + period and s[2] > 0) <= 1
        print(f"\nSTOP during a pending takeover: received -> applied by the loop {1000 * (applied - received):.1f} ms;"
              f" every step published later than one period ({1000 * period:.0f} ms) after receipt is stopped")
        assert c.arbiter.driver == "viser-0" and c.arbiter.takeover is not None
    finally:
        for w in (a, b):
            if w is not None:
                w.close()
        c.stop()
