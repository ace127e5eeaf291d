"""Issue 13 item 6: a non-browser client forging the input page's Origin floods the input server (~9,000
frames/s from one connection, reconnecting when cut off). The control loop keeps its rate and the driver, who
streams the keyboard through the same server (from its own process, as a browser would), keeps driving.

What is asserted does not depend on the machine's speed: the flood never cost the driver a frame (none of the
driver's frames dropped by a rate limit or rejected: the limits are per connection), the driver's frames reached
the arbiter and the loop (keyboard posts, steps "driving", the arm moved), the driver kept control, and no step
of the flooded window had a status the flood could cause ("no driver", "stopped", "no input"): the only other
statuses are the driver's own watchdog's (its process starved by the machine's load: "input lost", then
"rearm deadman" until its next release and press). The windows are the loop's own steps (its step log, stamped
on the server's clock when each step read its input). The loop rate and the fraction of steps "driving" are
printed, quiet and flooded: on a shared 2-core machine at load 20-35 both follow the load (the keyboard
process is starved with or without a flood), so they are bounded only loosely (the loop keeps a third of its
quiet rate).
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np
import pytest
from support import steps_read_after, wait_for
from test_attack_stop import finish_flood, start_flood
from test_console_server import ViserWire

from whap_console.console.app import Console
from whap_console.sim.loop import SetEnabled

FLOOD_RATE = 9000.0


def window(c: Console, seconds: float) -> tuple[float, list]:
    """(loop rate [Hz], the steps' :class:`StepStamp`) over the next ``seconds`` of the loop's input reads."""
    seq, t0 = c.loop.last_seq, time.monotonic()
    steps_read_after(c.loop, t0, 1, after_seq=seq)
    wait_for(lambda: c.loop.step_log(seq)[-1].input_read_s > t0 + seconds, 60 + seconds, "the window's steps")
    steps = [s for s in c.loop.step_log(seq) if t0 < s.input_read_s <= t0 + seconds]
    return (len(steps) - 1) / (steps[-1].input_read_s - steps[0].input_read_s), steps


def driving(steps: list) -> float:
    return sum(1 for s in steps if s.status == "driving") / max(1, len(steps))


def driver_frames(c: Console, key: str = "viser-0") -> dict:
    """The driver's connections to the input server: frames parsed, dropped by a rate limit, rejected."""
    conns = [x for x in c.input_server.stats()["connections"] if x["client"] == key]
    return {k: sum(x[k] for x in conns) for k in ("frames", "dropped", "rejected")}


@pytest.mark.slow
def test_input_flood_keeps_the_loop_rate_and_the_driver():
    c = Console(port=0).start()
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
        rate_quiet, quiet = window(c, 3.0)

        hostport = f"127.0.0.1:{c.input_server.port}"
        flood = start_flood("input", hostport, FLOOD_RATE, 8.0, f"http://{hostport}")  # the page's own Origin
        wait_for(lambda: c.input_server.stats()["closed_by_transport"].get("flood", 0) >= 1, 20,
                 "the flood to reach the server and its first connection to be cut off")
        q1 = c.loop.latest().q.copy()
        f0, posts0 = driver_frames(c), c.arbiter.counters.get("posts_keyboard", 0)
        rate_flood, flooded = window(c, 3.0)
        f1, posts1 = driver_frames(c), c.arbiter.counters.get("posts_keyboard", 0)
        q2 = c.loop.latest().q.copy()
        driving_quiet, driving_flood = driving(quiet), driving(flooded)
        result = finish_flood(flood)
        flood = None
        st = c.input_server.stats()
        print(f"\nloop {rate_quiet:.1f} Hz quiet, {rate_flood:.1f} Hz under the flood "
              f"({100 * rate_flood / rate_quiet:.0f} %); driving {100 * driving_quiet:.0f} % / "
              f"{100 * driving_flood:.0f} % of steps; flood sent {result['rate']:.0f} frames/s over "
              f"{result['connects']} connections ({result['refused']} refused handshakes); server dropped "
              f"{st['dropped_by_rate_limit']} unread, closed {st['closed_by_transport'].get('flood', 0)} flooding "
              f"connections, refused {st['refused_handshakes']}")
        print(f"flooded window: {len(flooded)} steps {dict(Counter(s.status for s in flooded))}; the driver's "
              f"connections parsed {f1['frames'] - f0['frames']} frames (dropped {f1['dropped'] - f0['dropped']}, "
              f"rejected {f1['rejected'] - f0['rejected']}), {posts1 - posts0} keyboard posts taken")
        assert f1["dropped"] == f0["dropped"], "the flood cost the driver frames (a shared rate limit?)"
        assert f1["rejected"] == f0["rejected"], (f0, f1)
        assert posts1 - posts0 > 0, "none of the driver's frames reached the arbiter under the flood"
        flood_caused = {s.status for s in flooded} - {"driving", "input lost", "rearm deadman", "deadman released"}
        assert not flood_caused, flood_caused
        assert any(s.status == "driving" and np.any(s.twist) for s in flooded), "no step drove under the flood"
        assert rate_flood >= rate_quiet / 3, (rate_quiet, rate_flood)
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
