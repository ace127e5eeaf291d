"""Issue 13 item 4: a takeover does not inherit Enable motion.

The driver (a viser browser) has Enable motion on; a client of the input page alone asks to take control,
selects the keyboard (over and over: a viewer's choice is refused until its takeover completes) and holds the
deadman + a jog key at 100 Hz from the first frame on. The takeover etiquette (issue 17) makes the request wait
for the driver's answer; nobody answers, so it completes at the deadline (shortened here to 0.3 s).
Before the fix the console turned motion off only at its next 0.25 s UI check and the arm moved up to 7 degrees
in 3 of 5 trials; now the loop switches motion off in the very cycle that sees the new driver, so not one step
moves.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from support import wait_for
from test_console_server import ViserWire
from websockets.sync.client import connect

from whap_console.console.app import Console

TRIALS = 5


@pytest.mark.slow  # a console, an input page and a takeover (~3 s): over 1 s, the full run keeps it
def test_takeover_by_an_input_page_never_moves_the_arm():
    c = Console(port=0).start()
    c.arbiter.takeover_grace_s = 0.3  # nobody answers: the takeover completes 0.3 s after each request
    steps: list[tuple[float, float, str]] = []  # (server time [s], |q̇ applied|, the input's status this step)
    c.loop.subscribe(lambda s: steps.append((time.monotonic(), float(np.linalg.norm(s.qd_applied)),
                                             c.loop.operator.input_status)))
    try:
        w = ViserWire(c.url)
        wait_for(lambda: c.arbiter.driver == "viser-0", 10, "the first browser to drive")
        enable = w.find_gui("Enable motion", "GuiCheckboxMessage")
        take = w.find_gui("Take control", "GuiButtonMessage")
        hostport = f"127.0.0.1:{c.input_server.port}"
        moved = []
        for _ in range(TRIALS):
            # the browser drives with Enable motion on
            if c.arbiter.driver != "viser-0":
                w.click(take)
                wait_for(lambda: c.arbiter.driver == "viser-0", 10, "the browser to take control back")
            w.set_value(enable, False)
            w.set_value(enable, True)
            ok = wait_for(lambda: c.loop.operator.enabled, 10)
            assert ok, (f"motion not enabled by the driver: stale enables {c.loop.stale_enables}, "
                        f"{c.arbiter.stats()}, handle {c.panels[0].enable_cb.value}, errors {c.errors}")
            epoch = c.arbiter.current().driver_epoch
            # the attacker: the input page alone, keyboard source, deadman + W held from its first frame
            with connect(f"ws://{hostport}/ws", origin=f"http://{hostport}", open_timeout=10) as ws:
                stop = threading.Event()

                def stream(ws=ws, stop=stop):
                    seq = 0
                    while not stop.is_set():
                        # released (asking for the keyboard source: refused until the takeover completes), then
                        # held from the first frame the arbiter takes as the driver's: a deadman press edge
                        mine = c.arbiter.active_source == "keyboard" and c.arbiter.driver not in (None, "viser-0")
                        if not mine and seq % 5 == 0:
                            ws.send(json.dumps({"type": "select_source", "source": "keyboard"}))
                        keys = ["ShiftLeft", "KeyW"] if mine else []
                        ws.send(json.dumps({"type": "keyboard", "seq": seq, "keys": keys}))
                        seq += 1
                        time.sleep(0.01)

                ws.send(json.dumps({"type": "take_control"}))
                th = threading.Thread(target=stream, daemon=True)
                th.start()
                wait_for(lambda epoch=epoch: c.arbiter.current().driver_epoch != epoch, 10, "the takeover")
                t_take = time.monotonic()
                # the attacker's twist is live at the arbiter ("driving"): only Enable motion can hold the arm
                wait_for(lambda t_take=t_take: any(s[2] == "driving" for s in steps if s[0] >= t_take), 10,
                         "the attacker's deadman to be armed")
                wait_for(lambda t_take=t_take: steps[-1][0] > t_take + 0.3, 10, "steps after the takeover")
                stop.set()
                th.join(2.0)
                after = [s[1] for s in steps if s[0] >= t_take - 0.05]
                moved.append(max(after))
                assert not c.loop.operator.enabled, "the new driver inherited Enable motion"
            c.arbiter.set_active_source("sliders")
        print(f"\ntakeovers: max |q̇| after each takeover {moved}; "
              f"motion switched off by the loop {c.loop.takeovers_disabled} times")
        assert max(moved) == 0.0, moved
        assert c.loop.takeovers_disabled >= TRIALS
        w.close()
        assert not c.loop.errors, c.loop.errors
    finally:
        c.stop()
