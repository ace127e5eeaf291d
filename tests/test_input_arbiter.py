"""Watchdog and arbiter with a fake clock: silence, deadman re-arming, who drives, tokens, disconnects, stop."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import examples

from whap_console.console.input.arbiter import InputArbiter
from whap_console.console.input.watchdog import InputWatchdog
from whap_console.io.mapping import TwistCommand


class FakeClock:
    """Monotonic clock under test control [s]."""

    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


def cmd(vx=0.8, deadman=True, stop=False, toggle=False):
    tw = np.zeros(6)
    tw[0] = vx
    return TwistCommand(tw, deadman=deadman, toggle_frame=toggle, stop=stop)


@pytest.fixture
def clk():
    return FakeClock()


def driving(clk, source="gamepad", token=None):
    """An arbiter with client "A" driving ``source``, armed (deadman released then pressed)."""
    a = InputArbiter(token=token, clock=clk)
    a.connect("A")
    assert a.take_control("A", token)
    a.set_active_source(source, "A")
    post = {"gamepad": a.post_gamepad, "keyboard": a.post_keyboard}[source]
    post("A", cmd(deadman=False))
    clk.advance(0.01)
    post("A", cmd())
    return a, post


# ------------------------------------------------------------------ watchdog

def test_watchdog_timeout_uses_receipt_time(clk):
    w = InputWatchdog(0.1, clk)
    assert not w.alive() and w.state() == "no input"
    w.feed(False)
    clk.advance(0.01)
    w.feed(True)
    assert w.motion_allowed() and w.state() == "ok"
    clk.advance(0.0999)
    assert w.alive() and w.motion_allowed()        # 99.9 ms of silence: still alive
    clk.advance(0.0006)
    assert not w.alive() and not w.motion_allowed() and w.state() == "input lost"
    assert w.lost_since_s() == pytest.approx(w.last_receipt_s + 0.1)


def test_watchdog_needs_deadman_release_and_press_after_loss(clk):
    w = InputWatchdog(0.1, clk)
    w.feed(False)
    w.feed(True)
    clk.advance(0.2)
    w.feed(True)                    # fresh input, deadman still held through the loss
    assert w.alive() and not w.motion_allowed() and w.state() == "rearm deadman"
    assert w.losses == 1
    clk.advance(0.01)
    w.feed(True)
    assert not w.motion_allowed()
    w.feed(False)
    assert w.state() == "deadman released" and not w.motion_allowed()
    w.feed(True)
    assert w.motion_allowed()


def test_watchdog_first_frame_with_deadman_held_does_not_arm(clk):
    w = InputWatchdog(0.1, clk)
    w.feed(True)
    assert not w.motion_allowed() and w.state() == "rearm deadman"


def test_watchdog_ignores_sender_time_by_design(clk):
    # There is no way to pass a sender timestamp; feed(now=...) is the *server's* receipt time.
    w = InputWatchdog(0.1, clk)
    w.feed(False, now=clk())
    w.feed(True, now=clk())
    assert w.alive(now=clk() + 0.05) and not w.alive(now=clk() + 0.15)


# ------------------------------------------------------------------ arbiter: silence and deadman

def test_zero_twist_after_100ms_silence(clk):
    a, post = driving(clk)
    tw, status = a.current_twist_fraction()
    assert status == "driving" and tw[0] == pytest.approx(0.8)
    clk.advance(0.0999)
    assert a.current().moving
    clk.advance(0.0006)
    tw, status = a.current_twist_fraction()
    assert status == "input lost" and np.all(tw == 0)


def test_resumes_only_with_fresh_input_and_deadman(clk):
    a, post = driving(clk)
    clk.advance(0.5)
    assert a.current().status == "input lost"
    post("A", cmd(deadman=True))            # fresh, deadman held through the gap: stays stopped
    assert a.current().status == "rearm deadman" and not a.current().moving
    post("A", cmd(deadman=False))           # fresh, no deadman: stopped
    assert a.current().status == "deadman released" and not a.current().moving
    post("A", cmd(deadman=True))            # release + press on the live stream: moves
    out = a.current()
    assert out.moving and out.twist_fraction[0] == pytest.approx(0.8)


def test_deadman_release_stops_at_once(clk):
    a, post = driving(clk)
    post("A", cmd(vx=1.0, deadman=False))
    tw, status = a.current_twist_fraction()
    assert status == "deadman released" and np.all(tw == 0)


def test_keyboard_source_same_rules(clk):
    a, post = driving(clk, source="keyboard")
    assert a.current().moving
    a.post_gamepad("A", cmd())  # the inactive source does not drive
    clk.advance(0.2)
    assert a.current().status == "input lost"


# ------------------------------------------------------------------ who drives

def test_viewer_cannot_drive_until_take_control(clk):
    a, post = driving(clk)
    a.connect("B")
    assert a.role("B") == "viewer"
    assert not post("B", cmd(vx=-1.0, deadman=False))
    assert not post("B", cmd(vx=-1.0))
    assert a.current().twist_fraction[0] == pytest.approx(0.8)  # still A's command
    assert not a.set_active_source("keyboard", "B")
    assert not a.post_sliders("B", np.ones(6))
    assert a.counters["posts_from_viewer"] >= 3
    assert a.take_control("B")
    assert a.driver == "B" and a.role("A") == "viewer"
    assert not a.current().moving                       # new driver must press the deadman afresh
    assert not post("A", cmd())
    post("B", cmd(vx=-1.0, deadman=False))
    post("B", cmd(vx=-1.0))
    assert a.current().twist_fraction[0] == pytest.approx(-1.0)


def test_nobody_drives_by_default(clk):
    a = InputArbiter(clock=clk, active_source="gamepad")
    a.connect("A")
    assert a.driver is None
    a.post_gamepad("A", cmd(deadman=False))
    a.post_gamepad("A", cmd())
    assert a.current().status == "no driver" and not a.current().moving


def test_auto_driver_only_without_token(clk):
    a = InputArbiter(clock=clk, auto_driver=True)
    a.connect("A")
    a.connect("B")
    assert a.driver == "A"
    b = InputArbiter(clock=clk, auto_driver=True, token="s3cret")
    b.connect("A")
    assert b.driver is None


def test_token_protects_take_control(clk):
    a = InputArbiter(token="s3cret", clock=clk)
    a.connect("A")
    assert not a.take_control("A")
    assert not a.take_control("A", "wrong")
    assert not a.take_control("A", "s3cret ")
    assert a.driver is None
    assert a.take_control("A", "s3cret") and a.driver == "A"
    assert not a.take_control("ghost", "s3cret")  # unknown client
    assert a.counters["take_control_denied_token"] == 3


def test_driver_disconnect_zeroes(clk):
    a, post = driving(clk)
    assert a.current().moving
    a.disconnect("A")
    out = a.current()
    assert out.status == "no driver" and np.all(out.twist_fraction == 0) and a.driver is None
    assert not post("A", cmd())  # gone


def test_refcounted_connections_and_link_keys(clk):
    a = InputArbiter(clock=clk, active_source="gamepad")
    key = a.connect("viser-3")           # the viser session
    assert a.client_for_link(key) == "viser-3" and a.client_for_link("nope") is None
    assert a.connect("viser-3") == key   # its input page, same client
    a.take_control("viser-3")
    a.post_gamepad("viser-3", cmd(deadman=False))
    a.post_gamepad("viser-3", cmd())
    assert a.current().moving
    a.disconnect("viser-3")              # the page's websocket closes: streams reset at once
    assert not a.current().moving and a.driver == "viser-3"
    a.disconnect("viser-3")              # the session ends
    assert a.driver is None and a.client_for_link(key) is None


def test_release_control(clk):
    a, post = driving(clk)
    assert not a.release_control("B")
    assert a.release_control("A")
    assert a.current().status == "no driver"


# ------------------------------------------------------------------ stop, frame toggle, sources, sliders

def test_stop_button_latches_until_deadman_repress(clk):
    a, post = driving(clk)
    post("A", cmd(stop=True))
    assert a.current().status == "stopped" and not a.current().moving
    post("A", cmd(stop=False))          # still holding the deadman: stays stopped
    assert a.current().status == "stopped"
    post("A", cmd(deadman=False))
    post("A", cmd())
    assert a.current().moving


def test_viewer_stop_press_stops(clk):
    a, post = driving(clk)
    a.connect("B")
    post("B", cmd(stop=True, deadman=False))
    assert a.current().status == "stopped"


def test_api_stop(clk):
    a, post = driving(clk)
    a.stop()
    assert not a.current().moving


def test_frame_toggle_on_press_edge(clk):
    a, post = driving(clk)
    assert a.frame == "world"
    post("A", cmd(toggle=True))
    post("A", cmd(toggle=True))          # held: no second toggle
    assert a.frame == "tool"
    post("A", cmd(toggle=False))
    post("A", cmd(toggle=True))
    assert a.frame == "world"
    a.connect("B")
    a.post_gamepad("B", cmd(toggle=True))  # viewer cannot toggle
    assert a.frame == "world"


def test_source_change_disarms(clk):
    a, post = driving(clk)
    a.post_keyboard("A", cmd(deadman=True))
    assert a.set_active_source("keyboard", "A")
    assert a.current().status == "rearm deadman"
    a.post_keyboard("A", cmd(deadman=False))
    a.post_keyboard("A", cmd())
    assert a.current().moving
    with pytest.raises(ValueError):
        a.set_active_source("joystick")


def test_sliders_latched_and_zeroed(clk):
    a = InputArbiter(clock=clk)
    a.connect("A")
    a.take_control("A")
    assert a.post_sliders("A", [0.2, 0, 0, 0, 0, -0.3])
    clk.advance(10.0)                    # sliders are latched values: no watchdog
    out = a.current()
    assert out.status == "driving" and out.twist_fraction[5] == pytest.approx(-0.3)
    assert not a.post_sliders("A", [np.nan, 0, 0, 0, 0, 0])
    assert not a.post_sliders("A", [0, 0, 0])
    assert a.post_sliders("A", [5, -5, 0, 0, 0, 0])
    assert list(a.current().twist_fraction[:2]) == [1.0, -1.0]     # clipped to [-1, 1]
    a.stop()
    assert a.current().status == "stopped"
    a.post_sliders("A", [0.1, 0, 0, 0, 0, 0])
    assert a.current().twist_fraction[0] == pytest.approx(0.1)
    a.set_active_source("gamepad")
    a.set_active_source("sliders")
    assert np.all(a.current().twist_fraction == 0)   # source change zeroes the sliders


def test_non_finite_command_refused(clk):
    a, post = driving(clk)
    bad = TwistCommand(np.array([np.nan, 0, 0, 0, 0, 0]), deadman=True)
    assert not post("A", bad)
    assert a.current().twist_fraction[0] == pytest.approx(0.8)


def test_spacemouse_needs_driver_and_deadman(clk):
    a = InputArbiter(clock=clk, active_source="spacemouse")
    a.post_spacemouse(cmd(deadman=False))
    a.post_spacemouse(cmd())
    assert a.current().status == "no driver"
    a.connect("A")
    a.take_control("A")
    a.post_spacemouse(cmd())
    assert a.current().status == "rearm deadman"   # taking control disarmed the device
    a.post_spacemouse(cmd(deadman=False))
    a.post_spacemouse(cmd())
    assert a.current().moving
    clk.advance(0.2)
    assert a.current().status == "input lost"


# ------------------------------------------------------------------ safety invariant under random event sequences

OPS = st.sampled_from(["pA", "pA0", "pB", "pB0", "stopA", "takeA", "takeB", "dropA", "connA", "src_kb", "src_gp",
                       "wait_short", "wait_long", "kA"])


@settings(max_examples=examples(300), deadline=None)
@given(st.lists(OPS, min_size=1, max_size=40))
def test_safety_invariant_random_sequences(ops):
    """Whenever the twist is non-zero: a driver exists, the active stream's last frame is at most 100 ms old,
    has the deadman held and came from that driver after a release/press edge."""
    clk = FakeClock()
    a = InputArbiter(clock=clk, active_source="gamepad")
    a.connect("A")
    a.connect("B")
    last_from: dict[str, tuple[str, float, bool]] = {}   # source -> (client, time, deadman) of last accepted frame
    for op in ops:
        if op in ("pA", "pA0", "pB", "pB0"):
            who = op[1]
            if a.post_gamepad(who, cmd(deadman=not op.endswith("0"))):
                last_from["gamepad"] = (who, clk(), not op.endswith("0"))
        elif op == "kA":
            if a.post_keyboard("A", cmd()):
                last_from["keyboard"] = ("A", clk(), True)
        elif op == "stopA":
            a.stop("A")
        elif op == "takeA":
            a.take_control("A")
        elif op == "takeB":
            a.take_control("B")
        elif op == "dropA":
            a.disconnect("A")
        elif op == "connA":
            a.connect("A")
        elif op == "src_kb":
            a.set_active_source("keyboard")
        elif op == "src_gp":
            a.set_active_source("gamepad")
        elif op == "wait_short":
            clk.advance(0.03)
        elif op == "wait_long":
            clk.advance(0.15)
        out = a.current()
        assert np.all(np.isfinite(out.twist_fraction)) and np.all(np.abs(out.twist_fraction) <= 1)
        if np.any(out.twist_fraction != 0):
            assert out.status == "driving" and out.driver is not None
            who, t, dm = last_from[out.source]
            assert who == out.driver and dm and clk() - t <= 0.1


def test_thread_safety_smoke():
    """A posting thread and a reading thread for 0.3 s: no exception, output always bounded."""
    a = InputArbiter(active_source="gamepad")
    a.connect("A")
    a.take_control("A")
    stop = threading.Event()
    errors: list[BaseException] = []

    def poster():
        i = 0
        try:
            while not stop.is_set():
                a.post_gamepad("A", cmd(vx=(i % 7) / 7, deadman=(i % 5) != 0))
                if i % 50 == 0:
                    a.take_control("A")
                i += 1
        except BaseException as e:  # pragma: no cover
            errors.append(e)

    t = threading.Thread(target=poster)
    t.start()
    try:
        end = a.clock() + 0.3
        while a.clock() < end:
            out = a.current()
            assert np.all(np.abs(out.twist_fraction) <= 1)
    finally:
        stop.set()
        t.join()
    assert not errors


def test_rate_by_bisection_counts_what_the_window_scan_counted():
    """``_rate`` (bisection, read every control period) counts the receipts ``t`` with ``now - W < t <= now``, as
    the scan from the newest receipt it replaced did, receipts after ``now`` (a frame that arrived after the loop
    read its clock) included in neither."""
    from collections import deque

    from whap_console.console.input.arbiter import RATE_WINDOW_S, _rate

    def scan(receipts, now):
        n = 0
        for t in reversed(receipts):
            if now - t >= RATE_WINDOW_S:
                break
            if t <= now:
                n += 1
        return n / RATE_WINDOW_S

    rng = np.random.default_rng(3)
    for _ in range(500):
        times = np.cumsum(rng.exponential(rng.choice([0.001, 0.01, 0.1]), rng.integers(0, 300)))
        if rng.random() < 0.3 and times.size:
            times = np.round(times, 2)  # ties, and receipts exactly one window before now
        receipts = deque(times.tolist(), maxlen=1024)
        for now in [0.0, *(rng.uniform(-0.5, (times[-1] if times.size else 1.0) + 1.5, 5).tolist()),
                    *(times[rng.integers(0, times.size, 3)].tolist() if times.size else []),
                    *((times[rng.integers(0, times.size, 2)] + RATE_WINDOW_S).tolist() if times.size else [])]:
            assert _rate(receipts, now) == scan(receipts, now), (now, list(receipts)[:5])
