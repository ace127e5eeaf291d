"""Input server end to end with a real websocket client: accepted and rejected frames, fuzzing, origin check,
static files, driver disconnect, clean stop."""

from __future__ import annotations

import contextlib
import functools
import json
import random
import socket
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
import support
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from whap_console.console.input.arbiter import InputArbiter
from whap_console.console.input.input_server import InputServer

RELEASED = [0.0] * 17
PRESSED = [0.0] * 4 + [1.0] + [0.0] * 12     # button 4 = deadman (default mapping)
STICK_UP = [0.0, -1.0, 0.0, 0.0]            # left stick up -> +vx


def frame(seq, axes=STICK_UP, buttons=RELEASED, **over):
    d = {"type": "gamepad", "seq": seq, "id": "test pad", "mapping": "standard", "axes": axes, "buttons": buttons}
    d.update(over)
    return json.dumps(d)


@pytest.fixture
def server():
    arb = InputArbiter()
    srv = InputServer(arb, allowed_origins=["http://127.0.0.1:8080"]).start()
    yield srv
    srv.stop()


def ws_connect(srv, origin="own", query="", **kw):
    if origin == "own":
        origin = f"http://127.0.0.1:{srv.port}"
    kwargs = {"origin": origin} if origin is not None else {}
    return connect(f"ws://127.0.0.1:{srv.port}/ws{query}", open_timeout=3, close_timeout=1, **kwargs, **kw)


wait_for = functools.partial(support.wait_for, timeout=2.0, step=0.005)


def make_driver(srv, ws):
    """Make this websocket's client the driver with the gamepad source."""
    ws.send(json.dumps({"type": "take_control"}))
    ws.send(json.dumps({"type": "select_source", "source": "gamepad"}))
    assert wait_for(lambda: srv.arbiter.driver is not None and srv.arbiter.active_source == "gamepad")


def test_frames_accepted_and_drive(server):
    arb = server.arbiter
    with ws_connect(server) as ws:
        cfg = json.loads(ws.recv(timeout=2))
        assert cfg["type"] == "config" and cfg["deadman_button"] == 4 and "KeyW" in cfg["keys"]
        make_driver(server, ws)
        ws.send(frame(0))
        ws.send(frame(1, buttons=PRESSED))
        assert wait_for(lambda: arb.current().moving)
        out = arb.current()
        assert out.twist_fraction[0] == pytest.approx(1.0) and np.all(out.twist_fraction[1:] == 0)
        st = server.stats()
        assert st["accepted"] >= 4 and st["rejected"] == {}
        assert st["connections"][0]["pad_id"] == "test pad"
        # status messages reach the page
        msgs = [json.loads(ws.recv(timeout=2)) for _ in range(4)]
        assert any(m["type"] == "status" and m["role"] == "driver" for m in msgs)


def test_message_rate_counter(server):
    with ws_connect(server) as ws:
        for i in range(60):
            ws.send(frame(i))
            time.sleep(0.01)
        assert wait_for(lambda: server.stats()["accepted"] >= 60)
        rate = server.connections()[0]["rate_hz"]
        assert 30 <= rate <= 70, rate


def test_malformed_frames_rejected_and_counted(server):
    bad = {
        "binary": b"\x00\x01binary",
        "not_json": "{not json",
        "non_finite": frame(1).replace('"axes": [0.0, -1.0', '"axes": [NaN, -1.0'),
        "out_of_range": frame(1, axes=[0.0, -3.0]),
        "wrong_type": frame(1, buttons=[True]),
        "too_many": frame(1, axes=[0.0] * 17),
        "oversize": "x" * 5000,
        "unknown_type": json.dumps({"type": "fire_missiles"}),
    }
    with ws_connect(server) as ws:
        for data in bad.values():
            ws.send(data)
        ws.send(frame(9))  # the connection survives
        assert wait_for(lambda: server.accepted >= 1 and sum(server.rejected().values()) >= len(bad))
        assert server.rejected() == {reason: 1 for reason in bad}


def test_survives_2000_fuzz_frames_twist_stays_zero(server):
    """2,000 malformed frames from the *driver*, armed so that a single bad frame with the deadman set slipping
    through would move the arm: it never does, and the server keeps serving."""
    arb = server.arbiter
    rng = random.Random(20240501)
    max_seen = [0.0]
    stop = threading.Event()

    def sampler():  # the control loop's view, sampled every ~1 ms
        while not stop.is_set():
            max_seen[0] = max(max_seen[0], float(np.max(np.abs(arb.current().twist_fraction))))
            time.sleep(0.001)

    def fuzz_frame(i):
        kind = i % 8
        if kind == 0:
            return bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 200)))
        if kind == 1:
            return "".join(chr(rng.randint(1, 0xD7FF)) for _ in range(rng.randint(0, 100)))
        if kind == 2:  # a pressed-deadman frame with one poisoned value
            poison = rng.choice(["NaN", "Infinity", "-Infinity", "1e999", "1.5", "-2", '"0.5"', "true", "null",
                                 "[1]", "{}", "9" * 400])
            return frame(i, buttons=PRESSED).replace('"axes": [0.0', '"axes": [' + poison, 1)
        if kind == 3:
            return frame(i, axes=STICK_UP, buttons=[0.0] * 4 + [rng.choice([1.01, -0.5, 7])] + [0.0] * 12)
        if kind == 4:
            return json.dumps({"type": "gamepad", "seq": i, "id": "x", "axes": [0.0] * rng.randint(17, 200),
                               "buttons": PRESSED})
        if kind == 5:
            return "[" * rng.randint(1000, 2000) + "]" * 5
        if kind == 6:
            return json.dumps({"type": "gamepad", "seq": i, "id": "x", "axes": STICK_UP, "buttons": PRESSED,
                               "extra": {"nested": [[[{"junk": i}]]]}})
        return "{" + json.dumps("a" * rng.randint(4100, 9000)) + "}"  # oversize but below the transport limit

    th = threading.Thread(target=sampler)
    th.start()
    try:
        with ws_connect(server) as ws:
            make_driver(server, ws)
            ws.send(frame(0))  # valid, deadman released: the stream is live and waiting for a press
            for i in range(2000):
                ws.send(fuzz_frame(i))
                if i % 40 == 0:
                    ws.send(frame(i))  # keep the stream alive with released frames
            assert wait_for(lambda: sum(server.rejected().values()) >= 2000, timeout=10)
            assert arb.current().status in ("deadman released", "input lost")
            stop.set()
            th.join()
            assert max_seen[0] == 0.0, "a fuzz frame produced motion"
            assert sum(server.rejected().values()) == 2000
            # still serving: a genuine press now moves
            ws.send(frame(5000))
            ws.send(frame(5001, buttons=PRESSED))
            assert wait_for(lambda: arb.current().moving)
            ws.send(frame(5002))
            assert wait_for(lambda: not arb.current().moving)
    finally:
        stop.set()
        th.join()


def test_transport_oversize_closes_connection_only(server):
    with ws_connect(server) as ws:
        ws.send("y" * 100_000)  # above the 64 KiB transport limit: the server closes with 1009
        with pytest.raises(ConnectionClosed):
            for _ in range(100):
                ws.recv(timeout=2)
    assert wait_for(lambda: server.rejected().get("oversize", 0) == 1)
    with ws_connect(server) as ws:  # and keeps accepting
        assert json.loads(ws.recv(timeout=2))["type"] == "config"


@pytest.mark.parametrize("origin", ["http://evil.example", "null", "http://127.0.0.1:1", "https://127.0.0.1:{port}",
                                    "http://127.0.0.1.evil.example:{port}", None])
def test_bad_origin_refused(server, origin):
    if origin is not None:
        origin = origin.format(port=server.port)
    with pytest.raises(InvalidStatus) as ei, ws_connect(server, origin=origin):
        pass
    assert ei.value.response.status_code == 403
    assert sum(server.stats()["refused_handshakes"].values()) == 1


@pytest.mark.parametrize("origin", ["own", "http://localhost:{port}", "http://127.0.0.1:8080"])
def test_good_origins_accepted(server, origin):
    with ws_connect(server, origin=origin.format(port=server.port)) as ws:
        assert json.loads(ws.recv(timeout=2))["type"] == "config"


def test_origin_rules_when_bound_to_all_interfaces():
    """Bound to 0.0.0.0 the LAN address is unknown in advance: a page whose origin equals the Host it asked for
    is accepted only when that Host is an IP literal with our port (a DNS-rebinding page has a host *name*)."""
    with InputServer(InputArbiter(), host="0.0.0.0") as srv:
        p = srv.port
        assert srv.origin_allowed(f"http://192.168.1.5:{p}", f"192.168.1.5:{p}")
        assert srv.origin_allowed(f"http://[fe80::1]:{p}", f"[fe80::1]:{p}")
        assert srv.origin_allowed(f"http://localhost:{p}", None)
        assert not srv.origin_allowed(f"http://rebind.example:{p}", f"rebind.example:{p}")
        assert not srv.origin_allowed(f"http://192.168.1.5:{p + 1}", f"192.168.1.5:{p + 1}")
        assert not srv.origin_allowed(f"http://192.168.1.5:{p}", f"192.168.1.6:{p}")
        assert not srv.origin_allowed("http://192.168.1.5", "192.168.1.5")
        assert srv.page_url(link="k").startswith(f"http://127.0.0.1:{p}/?link=k")
        assert 'allow="gamepad"' in srv.iframe_html(link="k", host="192.168.1.5")


def test_token_instead_of_origin():
    arb = InputArbiter(token="s3cret")
    with InputServer(arb) as srv:
        with ws_connect(srv, origin="http://elsewhere.example", query="?token=s3cret") as ws:
            assert json.loads(ws.recv(timeout=2))["token_required"] is True
            ws.send(json.dumps({"type": "take_control"}))  # uses the connection's token
            assert wait_for(lambda: arb.driver is not None)
        with pytest.raises(InvalidStatus), ws_connect(srv, origin="http://elsewhere.example", query="?token=wrong"):
            pass
        with ws_connect(srv) as ws:  # own origin, no token: may connect and watch, but not drive
            ws.recv(timeout=2)
            ws.send(json.dumps({"type": "take_control", "token": "guess"}))
            while True:
                m = json.loads(ws.recv(timeout=2))
                if m["type"] == "reply":
                    break
            assert m == {"type": "reply", "request": "take_control", "ok": False,
                         "result": "refused: wrong or missing token"}


def test_viewer_connection_cannot_drive(server):
    arb = server.arbiter
    with ws_connect(server) as drv, ws_connect(server) as viewer:
        make_driver(server, drv)
        viewer.send(frame(0))
        viewer.send(frame(1, buttons=PRESSED))
        viewer.send(json.dumps({"type": "select_source", "source": "keyboard"}))
        time.sleep(0.05)
        assert not arb.current().moving and arb.active_source == "gamepad"
        assert arb.counters["posts_from_viewer"] >= 2


def test_link_key_binds_page_to_session(server):
    arb = server.arbiter
    key = arb.connect("viser-7")
    arb.take_control("viser-7")
    arb.set_active_source("gamepad")
    with ws_connect(server, query=f"?link={key}") as ws:
        ws.send(frame(0))
        ws.send(frame(1, buttons=PRESSED))
        assert wait_for(lambda: arb.current().moving)
        assert arb.current().driver == "viser-7"
    # the page's socket closed: its stream is reset at once, no waiting for the watchdog
    assert wait_for(lambda: not arb.current().moving, timeout=0.5)
    assert arb.driver == "viser-7"


def test_driver_disconnect_zeroes_immediately(server):
    arb = server.arbiter
    ws = ws_connect(server)
    make_driver(server, ws)
    ws.send(frame(0))
    ws.send(frame(1, buttons=PRESSED))
    assert wait_for(lambda: arb.current().moving)
    t0 = time.monotonic()
    ws.close()
    assert wait_for(lambda: arb.driver is None, timeout=1)
    assert time.monotonic() - t0 < 0.5
    assert arb.current().status == "no driver" and np.all(arb.current().twist_fraction == 0)


def test_static_files(server):
    base = f"http://127.0.0.1:{server.port}"
    with urllib.request.urlopen(base + "/?token=x") as r:
        body = r.read().decode()
        assert r.status == 200 and "<html" in body and "input.js" in body
        csp = r.headers["Content-Security-Policy"]
        assert "default-src 'none'" in csp and "frame-ancestors" in csp and "http://127.0.0.1:8080" in csp
    with urllib.request.urlopen(base + "/input.js") as r:
        assert r.headers["Content-Type"].startswith("text/javascript")
        assert "getGamepads" in r.read().decode()
    for bad in ("/../whap_console/errors.py", "/etc/passwd", "/input.py", "/static/input.html"):
        with pytest.raises(urllib.error.HTTPError) as ei:
            urllib.request.urlopen(base + bad)
        assert ei.value.code == 404


def test_junk_http_survives(server):
    for junk in (b"POST / HTTP/1.1\r\nHost: x\r\n\r\n", b"\x00\xff\xfe garbage\r\n\r\n", b"GET /" + b"a" * 9000):
        c = socket.create_connection(("127.0.0.1", server.port), timeout=2)
        c.sendall(junk)
        with contextlib.suppress(OSError):
            c.recv(100)
        c.close()
    assert wait_for(lambda: server.stats()["refused_handshakes"].get("bad_http", 0) >= 2)
    with ws_connect(server) as ws:
        assert json.loads(ws.recv(timeout=2))["type"] == "config"


def test_stop_leaves_no_threads_and_frees_port():
    before = {t.ident for t in threading.enumerate()}
    arb = InputArbiter()
    srv = InputServer(arb).start()
    port = srv.port
    ws = ws_connect(srv)  # an open client must not keep the server alive
    ws.recv(timeout=2)
    t0 = time.monotonic()
    srv.stop()
    assert time.monotonic() - t0 < 1.5
    assert not [t for t in threading.enumerate() if t.ident not in before and t.name == "whap-input-server"]
    assert not srv.running
    with pytest.raises(ConnectionClosed):
        for _ in range(100):
            ws.recv(timeout=2)
    ws.close()
    # the port can be bound again (SO_REUSEADDR, as every server socket uses, tolerates TIME_WAIT leftovers)
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", port))
    s.close()
    srv2 = InputServer(arb, port=port).start()
    assert srv2.port == port
    srv2.stop()
    srv.stop()  # idempotent
    assert not [t for t in threading.enumerate() if t.ident not in before]
    assert arb.clients() == []


def test_page_is_its_own_agent_cluster(server):
    """Origin-Agent-Cluster: Chromium gives the embedded page its own process (issue 17: a shared main thread
    with the console's software WebGL held the page's send loop to ~2 Hz)."""
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/") as r:
        assert r.headers["Origin-Agent-Cluster"] == "?1"


def _status(ws, cond, timeout=60.0):
    """The first status message from the server that satisfies ``cond``."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        m = json.loads(ws.recv(timeout=t_end - time.monotonic()))
        if m.get("type") == "status" and cond(m):
            return m
    raise AssertionError("no such status message")


def test_status_carries_rate_need_and_why_input_is_lost(server):
    arb = server.arbiter
    with ws_connect(server) as ws:
        make_driver(server, ws)
        arb.set_active_source("keyboard")
        ws.send(json.dumps({"type": "page", "hidden": False, "focused": False, "gamepad": False}))
        ws.send(json.dumps({"type": "keyboard", "seq": 0, "keys": []}))
        m = _status(ws, lambda m: m["status"] == "input lost")
        assert m["needs_hz"] == 10.0 and m["rate_hz"] is not None
        assert "lost the keyboard focus" in m["lost_reason"] and "no messages for" in m["lost_reason"]
        ws.send(json.dumps({"type": "page", "hidden": True, "focused": False, "gamepad": False}))
        m = _status(ws, lambda m: "hidden" in (m["lost_reason"] or ""))
        # streaming again at ~100 Hz: the measured rate climbs above what the watchdog needs
        stop = threading.Event()

        def stream():
            seq = 1
            while not stop.is_set():
                ws.send(json.dumps({"type": "keyboard", "seq": seq, "keys": []}))
                seq += 1
                time.sleep(0.01)

        th = threading.Thread(target=stream, daemon=True)
        th.start()
        try:
            m = _status(ws, lambda m: m["lost_reason"] is None and m["rate_hz"] > m["needs_hz"])
            assert m["status"] == "deadman released"
        finally:
            stop.set()
            th.join(2.0)


def test_take_control_over_the_socket_waits_for_the_driver(server):
    """A scripted client's take_control goes through the takeover etiquette: the driver is asked first."""
    arb = server.arbiter
    arb.takeover_grace_s = 60.0
    asked = []
    arb.on_takeover_request = lambda d, r: asked.append((d, r))
    with ws_connect(server) as drv, ws_connect(server) as other:
        make_driver(server, drv)
        driver = arb.driver
        other.send(json.dumps({"type": "take_control"}))
        t_end = time.monotonic() + 60
        while True:
            m = json.loads(other.recv(timeout=max(0.1, t_end - time.monotonic())))
            if m["type"] == "reply":
                break
        assert m == {"type": "reply", "request": "take_control", "ok": False, "result": "pending"}
        assert len(asked) == 1 and asked[0][0] == driver and arb.driver == driver
        m = _status(drv, lambda m: m["takeover"] is not None)
        assert m["takeover"]["asked"] and not m["takeover"]["asking"] and m["takeover"]["remaining_s"] > 0
        assert arb.keep_control(driver)
        assert arb.driver == driver
