"""Issue 17, input page: the arbiter's measured stream rate and why input is lost, and the takeover etiquette
(a request, the driver's 3 s to keep control or release, completion at the deadline), all on a fake clock."""

from __future__ import annotations

import numpy as np
import pytest
from test_input_arbiter import FakeClock, cmd, driving

from whap_console.console.input.arbiter import TAKEOVER_GRACE_S, InputArbiter, input_status_line


@pytest.fixture
def clk():
    return FakeClock()


# ------------------------------------------------------------------ stream rate against the watchdog

@pytest.mark.parametrize("hz", [2.0, 12.0, 100.0])
def test_rate_is_measured_at_receipt_over_one_second(clk, hz):
    a, post = driving(clk, "keyboard")
    for _ in range(int(3 * hz)):  # three seconds at ``hz``
        clk.advance(1.0 / hz)
        post("A", cmd())
    out = a.current()
    assert out.rate_hz == pytest.approx(hz, abs=1.0)
    assert out.needs_hz == pytest.approx(10.0)  # 100 ms watchdog
    assert (out.status == "driving") == (hz > 10.0)  # 2 Hz: every gap of 0.5 s is a loss
    line = input_status_line(out)
    assert f"{out.rate_hz:.0f} Hz (watchdog needs ≥ 10 Hz)" in line
    assert ("too slow" in line) == (hz < 10.0)


def test_viewer_frames_do_not_count_for_the_rate(clk):
    a, post = driving(clk, "gamepad")
    a.connect("B")
    for _ in range(50):
        clk.advance(0.01)
        post("B", cmd())
    assert a.current().rate_hz <= 2.0  # only A's two arming frames


def test_sliders_rate_is_the_heartbeat_against_the_slider_timeout(clk):
    a = InputArbiter(clock=clk, slider_timeout_s=0.2)
    a.connect("A")
    a.take_control("A")
    for _ in range(12):
        clk.advance(1 / 12)
        a.heartbeat("A")
    out = a.current()
    assert out.source == "sliders" and out.rate_hz == pytest.approx(12.0, abs=1.0) and out.needs_hz == 5.0
    assert "page heartbeat 12 Hz (watchdog needs ≥ 5 Hz)" in input_status_line(out)


# ------------------------------------------------------------------ why input is lost

def test_lost_reason_is_the_silence_by_default(clk):
    a, post = driving(clk, "keyboard")
    clk.advance(0.34)
    out = a.current()
    assert out.status == "input lost" and out.lost_reason == "no messages for 340 ms"
    post("A", cmd())
    assert a.current().lost_reason is None  # frames again: nothing is lost (it asks for a re-press instead)


@pytest.mark.parametrize("source, page, reason", [
    ("keyboard", dict(hidden=True, focused=False, gamepad=False), "the input page is hidden"),
    ("gamepad", dict(hidden=True, focused=False, gamepad=True), "the input page is hidden"),
    ("keyboard", dict(hidden=False, focused=False, gamepad=False), "lost the keyboard focus"),
    ("gamepad", dict(hidden=False, focused=True, gamepad=False), "sees no gamepad"),
    ("gamepad", dict(hidden=False, focused=False, gamepad=True), None),  # the pad does not need the focus
])
def test_lost_reason_from_the_page_state(clk, source, page, reason):
    a, _ = driving(clk, source)
    a.page_state("A", **page)
    clk.advance(0.25)
    out = a.current()
    assert out.status == "input lost"
    if reason is None:
        assert out.lost_reason == "no messages for 250 ms"
    else:
        assert out.lost_reason.startswith("the input page") and reason in out.lost_reason
        assert out.lost_reason.endswith("no messages for 250 ms")
        assert reason in input_status_line(out)


def test_lost_reason_socket_closed(clk):
    a = InputArbiter(clock=clk)
    a.connect("A")  # the viser session
    a.connect("A")  # its input page
    a.take_control("A")
    a.set_active_source("keyboard", "A")
    a.post_keyboard("A", cmd(deadman=False))
    clk.advance(0.05)
    a.disconnect("A")  # the page's socket closes, the session stays
    out = a.current()
    assert out.driver == "A" and out.status == "no input"
    assert out.lost_reason.startswith("the input page's socket closed")
    clk.advance(0.5)
    a.post_keyboard("A", cmd(deadman=False))  # the page reconnected and streams
    assert a.current().lost_reason is None


def test_no_reason_while_driving_or_stopped(clk):
    a, post = driving(clk, "gamepad")
    assert a.current().status == "driving" and a.current().lost_reason is None
    a.stop()
    assert a.current().lost_reason is None


# ------------------------------------------------------------------ takeover etiquette

def two(clk, grace=TAKEOVER_GRACE_S):
    a = InputArbiter(clock=clk, takeover_grace_s=grace)
    events = []
    a.on_takeover_request = lambda d, r: events.append(("request", d, r))
    a.on_takeover_resolved = lambda d, r, o: events.append(("resolved", d, r, o))
    for c in ("A", "B", "C"):
        a.connect(c)
    assert a.request_control("A") == "driving"  # nobody drove: at once
    assert events == []
    return a, events


def test_takeover_completes_at_the_deadline_on_the_server_clock(clk):
    a, events = two(clk)
    epoch = a.current().driver_epoch
    t0 = clk.t
    assert a.request_control("B") == "pending"
    assert events == [("request", "A", "B")]
    tk = a.current().takeover
    assert tk.requester == "B" and tk.driver == "A" and tk.deadline_s == t0 + 3.0
    assert a.request_control("B") == "pending"  # asking again changes nothing
    assert a.current(t0 + 2.999).driver == "A"  # the exact boundary, on the arbiter's clock
    assert a.driver == "A" and a.current().driver_epoch == epoch
    clk.advance(3.0)
    out = a.current()
    assert out.driver == "B" and out.driver_epoch == epoch + 1 and out.takeover is None
    assert events[-1] == ("resolved", "A", "B", "timeout")
    assert a.counters["takeovers"] == 1


def test_keep_control_refuses_and_holds_off_the_requester(clk):
    a, events = two(clk)
    a.request_control("B")
    clk.advance(2.0)
    assert not a.keep_control("B")  # only the driver asked may refuse
    assert a.keep_control("A")
    assert events[-1] == ("resolved", "A", "B", "refused")
    clk.advance(5.0)
    assert a.driver == "A" and a.current().takeover is None
    # refused: B may not ask again for another 3 s (no notification spam)
    a2, _ = two(clk)
    a2.request_control("B")
    a2.keep_control("A")
    clk.advance(1.0)
    assert a2.request_control("B").startswith("refused: the driver kept control")
    assert a2.request_control("C") == "pending"  # someone else may ask
    a2.keep_control("A")
    clk.advance(2.01)
    assert a2.request_control("B") == "pending"
    assert not a2.keep_control("A") or a2.driver == "A"
    assert not a.keep_control("A")  # nothing pending


def test_keep_control_after_the_deadline_is_too_late(clk):
    a, _ = two(clk)
    a.request_control("B")
    clk.advance(3.0)
    assert not a.keep_control("A")
    assert a.driver == "B"


def test_release_hands_over_at_once(clk):
    a, events = two(clk)
    a.request_control("B")
    clk.advance(0.5)
    assert a.release_control("A")
    assert a.driver == "B" and events[-1] == ("resolved", "A", "B", "released")


def test_one_request_at_a_time(clk):
    a, _ = two(clk)
    assert a.request_control("B") == "pending"
    assert a.request_control("C") == "refused: another takeover is pending"
    clk.advance(3.0)
    assert a.driver == "B"


def test_requester_leaving_cancels_and_driver_leaving_hands_over(clk):
    a, events = two(clk)
    a.request_control("B")
    a.disconnect("B")
    assert events[-1] == ("resolved", "A", "B", "requester_left")
    clk.advance(5.0)
    assert a.driver == "A"
    a.request_control("C")
    a.disconnect("A")
    assert a.driver == "C" and events[-1] == ("resolved", "A", "C", "driver_left")


def test_forced_take_supersedes_a_pending_request(clk):
    a, events = two(clk)
    a.request_control("B")
    assert a.take_control("C")
    assert a.driver == "C" and events[-1] == ("resolved", "A", "B", "superseded")
    clk.advance(5.0)
    assert a.driver == "C"


def test_request_needs_the_token(clk):
    a = InputArbiter(token="s3cret", clock=clk)
    for c in ("A", "B"):
        a.connect(c)
    assert a.request_control("A", "s3cret") == "driving"
    assert a.request_control("B", "nope") == "refused: wrong or missing token"
    assert a.request_control("B", "s3cret") == "pending"
    assert a.request_control("X") == "refused: unknown client"


def test_takeover_resets_the_streams_and_stop_still_latches_during_it(clk):
    a, post = driving(clk, "gamepad")
    a.connect("B")
    a.request_control("B")
    a.stop("B")  # anyone may stop, also while a takeover is pending
    assert a.current().status == "stopped" and np.all(a.current().twist_fraction == 0)
    post("A", cmd(deadman=False))
    clk.advance(0.01)
    post("A", cmd())
    assert a.current().moving  # the driver re-armed: it still drives while the request waits
    clk.advance(3.0)
    post("B", cmd())
    out = a.current()
    assert out.driver == "B" and not out.moving  # the new driver must press the deadman afresh


def test_a_failing_callback_never_breaks_arbitration(clk):
    a, _ = two(clk)

    def boom(*_):
        raise RuntimeError("browser gone")

    a.on_takeover_request = a.on_takeover_resolved = boom
    assert a.request_control("B") == "pending"
    clk.advance(3.0)
    assert a.current().driver == "B" and a.counters["callback_errors"] == 2


def test_status_line_shows_the_pending_takeover(clk):
    a, _ = two(clk)
    a.request_control("B")
    clk.advance(1.0)
    assert "takeover by B pending in 2.0 s" in input_status_line(a.current(), clk.t)
