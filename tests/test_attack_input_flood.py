"""Issue 13 item 6: a non-browser client forging the input page's Origin floods the input server (~9,000
frames/s from one connection, reconnecting when cut off). The control loop keeps its rate and the driver, who
streams the keyboard through the same server (from its own process, as a browser would), keeps driving.

The loop's rate is measured on its own clock (its step count over ``time.monotonic``, the server's clock: the
test runs in the server's process); the bound is relative to an unflooded run in the same test, and generous
(the machine is shared); the figures are printed.
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np
import pytest
from support import wait_for
from test_attack_stop import finish_flood, start_flood
from test_console_server import ViserWire

from whap_console.console.app import Console
from whap_console.sim.loop import SetEnabled

FLOOD_RATE = 9000.0


def window(c: Console, seconds: float, statuses: list) -> tuple[float, float]:
    """(loop rate [Hz], fraction of steps "driving") over the next ``seconds``."""
    n0, s0, t0 = c.loop.stats.steps, len(statuses), time.monotonic()
    time.sleep(seconds)
    n1, t1 = c.loop.stats.steps, time.monotonic()
    st = statuses[s0:]
    return (n1 - n0) / (t1 - t0), (sum(1 for s in st if s == "driving") / max(1, len(st)))


@pytest.mark.slow
def test_input_flood_keeps_the_loop_rate_and_the_driver():
    c = Console(port=0).start()
    statuses: list[str] = []
    c.loop.subscribe(lambda s: statuses.append(c.loop.operator.input_status))
    flood = None
    kb = None
    try:
        w = ViserWire(c.url)
        wait_for(lambda: c.arbiter.driver == "viser-0", 10, "the driver")
        assert c.arbiter.set_active_source("keyboard", "viser-0")
        # the driver's page, in its own process, streaming until the test kills it (a deadline, not a duration:
        # on a loaded machine the windows below can take longer than a fixed 30 s)
        kb = start_flood("keyboard", w.heartbeat.url, 600.0)
        wait_for(lambda: c.arbiter.current().status == "driving", 10, "driving by keyboard")
        wait_for(lambda: c.loop.latest() is not None, 60, "the loop's first step")

        def motion_on() -> bool:  # the driver's "on", re-asked until the loop holds it (a takeover may land first)
            if not c.loop.operator.enabled:
                c.loop.post(SetEnabled(True, driver_epoch=c.arbiter.current().driver_epoch))
            return c.loop.operator.enabled

        wait_for(motion_on, 60, "motion enabled by the driver")
        q_start = c.loop.latest().q.copy()
        wait_for(lambda: np.linalg.norm(c.loop.latest().q - q_start) > 1e-3, 60, "the keyboard driver to move the arm")
        q0 = c.loop.latest().q.copy()
        rate_quiet, driving_quiet = window(c, 3.0, statuses)

        hostport = f"127.0.0.1:{c.input_server.port}"
        flood = start_flood("input", hostport, FLOOD_RATE, 5.0, f"http://{hostport}")  # the page's own Origin
        wait_for(lambda: c.input_server.stats()["closed_by_transport"].get("flood", 0) >= 1, 20,
                 "the flood to reach the server and its first connection to be cut off")
        q1 = c.loop.latest().q.copy()
        rate_flood, driving_flood = window(c, 3.0, statuses)
        q2 = c.loop.latest().q.copy()
        result = finish_flood(flood)
        flood = None
        st = c.input_server.stats()
        print(f"\nloop {rate_quiet:.1f} Hz quiet, {rate_flood:.1f} Hz under the flood "
              f"({100 * rate_flood / rate_quiet:.0f} %); driving {100 * driving_quiet:.0f} % / "
              f"{100 * driving_flood:.0f} % of steps; flood sent {result['rate']:.0f} frames/s over "
              f"{result['connects']} connections ({result['refused']} refused handshakes); server dropped "
              f"{st['dropped_by_rate_limit']} unread, closed {st['closed_by_transport'].get('flood', 0)} flooding "
              f"connections, refused {st['refused_handshakes']}")
        assert rate_flood >= 0.75 * rate_quiet, (rate_quiet, rate_flood)
        assert driving_flood >= 0.9, (driving_flood, Counter(statuses[-300:]), c.arbiter.stats())
        assert np.linalg.norm(q2 - q1) > 1e-3, "the driver did not move the arm under the flood"
        assert np.linalg.norm(q1 - q0) > 1e-3
        assert st["closed_by_transport"].get("flood", 0) >= 1, "the flooding connection was never closed"
        assert c.arbiter.driver == "viser-0"
        kb.kill()
        kb.communicate()
        kb = None
        w.close()
    finally:
        if kb is not None:
            kb.kill()
            kb.communicate()
        if flood is not None:
            flood.kill()
            flood.communicate()
        c.stop()
