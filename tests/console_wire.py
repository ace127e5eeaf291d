"""Test clients that act as parts of a browser, over the real wire protocols (no mocks).

* :class:`PageHeartbeat` — the embedded input page of a viser browser: it finds the iframe's ``?link=`` key
  in the messages a viser client received and beats on the input server's websocket at 50 Hz, as
  ``static/input.js`` does (the console's sliders count only while the driver's page beats). ``freeze()``
  stops sending with the TCP connection left open (a frozen browser).
* :func:`viser_frame` / :func:`decode_window` — viser's client-to-server and server-to-client framing.
"""

from __future__ import annotations

import contextlib
import json
import re
import threading
import time
from urllib.parse import unquote

import msgspec
from websockets.sync.client import connect

_IFRAME = re.compile(r'<iframe src="http://([^/"]+)/\?link=([^"&]+)')


def iframe_link(messages: list[dict]) -> tuple[str, str] | None:
    """``(host:port, link key)`` of the input-page iframe among viser messages, or None."""
    for m in reversed(messages):
        props = m.get("props") if isinstance(m, dict) else None
        content = props.get("content") if isinstance(props, dict) else None
        if isinstance(content, str) and "<iframe" in content:
            found = _IFRAME.search(content)
            if found:
                return found.group(1), unquote(found.group(2).replace("&amp;", "&"))
    return None


def decode_window(raw: bytes, dctx) -> list[dict]:
    """The messages of one server frame (zstd-compressed msgpack + binary buffers)."""
    n_inner = int.from_bytes(raw[:8], "little")
    n_comp = int.from_bytes(raw[8:16], "little")
    inner = dctx.decompress(raw[16:16 + n_comp], max_output_size=n_inner)
    return msgspec.msgpack.decode(inner)["messages"]


class PageHeartbeat:
    """The input page of one browser (see the module docstring)."""

    def __init__(self, hostport: str, link: str, hz: float = 50.0):
        self.url = f"ws://{hostport}/ws?link={link}"
        self.ws = connect(self.url, origin=f"http://{hostport}", open_timeout=10)
        self.period = 1.0 / hz
        self.sent = 0
        self.frozen = threading.Event()
        self._closed = threading.Event()
        self._send_lock = threading.Lock()
        self._threads = [threading.Thread(target=self._beat, daemon=True),
                         threading.Thread(target=self._drain, daemon=True)]
        for t in self._threads:
            t.start()

    @classmethod
    def for_wire(cls, wire, timeout: float = 10.0) -> PageHeartbeat:
        """Wait for the iframe in what ``wire`` (a viser client with ``messages`` and ``_lock``) received."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with wire._lock:
                found = iframe_link(wire.messages)
            if found:
                return cls(*found)
            time.sleep(0.02)
        raise AssertionError("no input-page iframe in the panel")

    def send(self, obj: dict) -> None:
        with self._send_lock:
            self.ws.send(json.dumps(obj))

    def _beat(self) -> None:
        nxt = time.monotonic()
        while not self._closed.is_set():
            if not self.frozen.is_set():
                try:
                    self.send({"type": "heartbeat", "seq": self.sent})
                    self.sent += 1
                except Exception:
                    return
            nxt += self.period
            self._closed.wait(max(0.0, nxt - time.monotonic()))

    def _drain(self) -> None:  # a page reads its status messages; a frozen one stops reading too
        while not self._closed.is_set():
            if self.frozen.is_set():
                time.sleep(0.01)
                continue
            try:
                self.ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:
                return

    def freeze(self) -> None:
        self.frozen.set()

    def thaw(self) -> None:
        self.frozen.clear()

    def close(self) -> None:
        self._closed.set()
        with contextlib.suppress(Exception):
            self.ws.close()
        for t in self._threads:
            t.join(2.0)


# --- attack processes (run in a subprocess so that the attacker does not share the server's GIL) ------------
def _viser_client(url: str):
    import viser
    import zstandard

    ws = connect(url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"], open_timeout=10,
                 max_size=None)
    ws.send(msgspec.msgpack.encode({
        "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [2.0, -2.0, 1.5], "fov": 1.3,
        "near": 0.01, "far": 100.0, "image_height": 800, "image_width": 1280, "look_at": [0.3, 0.0, 0.8],
        "up_direction": [0.0, 0.0, 1.0]}))
    return ws, zstandard.ZstdDecompressor()


def _viser_button(url: str, label: str, timeout: float = 30.0):
    """A new viser client and the uuid of its own ``label`` button (None if no panel came)."""
    ws, dctx = _viser_client(url)
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            raw = ws.recv(timeout=max(0.1, t_end - time.monotonic()))
        except Exception:
            return ws, None
        if isinstance(raw, bytes):
            for m in decode_window(raw, dctx):
                props = m.get("props")
                if isinstance(props, dict) and props.get("label") == label and m["type"] == "GuiButtonMessage":
                    return ws, m["uuid"]
    return ws, None


def viser_flood(url: str, rate: float, seconds: float, clients: int, label: str = "Take control") -> dict:
    """``clients`` viser clients each find their own ``label`` button and click it, ``rate`` clicks per second
    in total, for ``seconds``; a client that is disconnected reconnects (as an attacker's script would).
    Returns how many clicks were sent and how many reconnections it took."""
    conns: list = [None] * clients
    reconnects = 0

    def open_one(i: int) -> bool:
        ws, uuid = _viser_button(url, label)
        if uuid is None:
            ws.close()
            return False
        conns[i] = (ws, msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": uuid,
                                                "updates": {"value": True}}))
        threading.Thread(target=drain, args=(ws,), daemon=True).start()
        return True

    stop = threading.Event()

    def drain(ws):
        while not stop.is_set():
            try:
                ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                return

    for i in range(clients):
        if not open_one(i):
            raise SystemExit(f"no {label!r} button")
    print("ready", flush=True)
    sent, batch = 0, max(1, int(rate * 0.01 / clients))
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        for i in range(clients):
            if conns[i] is None:
                reconnects += 1
                open_one(i)
                continue
            ws, msg = conns[i]
            try:
                for _ in range(batch):
                    ws.send(msg)
            except Exception:
                conns[i] = None
                continue
            sent += batch
        ahead = t0 + sent / rate - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)
    elapsed = time.monotonic() - t0
    stop.set()
    for c in conns:
        if c is not None:
            c[0].close()
    return {"sent": sent, "seconds": elapsed, "rate": sent / elapsed, "reconnects": reconnects}


def input_flood(hostport: str, rate: float, seconds: float, origin: str) -> dict:
    """One websocket to the input server with a forged ``Origin``, ``rate`` gamepad frames per second; it
    reconnects when closed, as an attacker would. Returns frames sent, connections made and refused."""
    # valid frames without the stop button (anyone's stop press stops the arm, by design: stopping is safe)
    frame = json.dumps({"type": "gamepad", "seq": 0, "id": "x", "axes": [0.5] * 4, "buttons": [0.0] * 8})
    sent = connects = refused = 0
    print("ready", flush=True)
    t0 = time.monotonic()
    ws = None
    while time.monotonic() - t0 < seconds:
        if ws is None:
            try:
                ws = connect(f"ws://{hostport}/ws", origin=origin, open_timeout=5)
                connects += 1
            except Exception:
                refused += 1
                time.sleep(0.01)
                continue
        try:
            for _ in range(max(1, int(rate * 0.005))):
                ws.send(frame)
                sent += 1
        except Exception:
            ws = None
            continue
        ahead = t0 + sent / rate - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)
    elapsed = time.monotonic() - t0
    if ws is not None:
        with contextlib.suppress(Exception):
            ws.close()
    return {"sent": sent, "seconds": elapsed, "rate": sent / elapsed, "connects": connects, "refused": refused}


def keyboard_stream(url: str, seconds: float) -> dict:
    """A driver's input page in its own process: 100 Hz keyboard frames on ``url`` (ws://…/ws?link=…), deadman
    held after one released frame, W and S alternating each second, and the deadman released for one frame at
    each change (as a hand does): a gap of a starved process longer than the watchdog's timeout disarms the
    deadman, and only a release and re-press re-arms it (``watchdog.py``), as it would for an operator."""
    hostport = url.split("/")[2]
    ws = connect(url, origin=f"http://{hostport}", open_timeout=10, max_queue=None)
    print("ready", flush=True)
    seq, t0, prev = 0, time.monotonic(), None
    while time.monotonic() - t0 < seconds:
        key = "KeyW" if int(time.monotonic() - t0) % 2 == 0 else "KeyS"
        held = seq > 0 and key == prev
        ws.send(json.dumps({"type": "keyboard", "seq": seq, "keys": ["ShiftLeft", key] if held else []}))
        seq, prev = seq + 1, key
        time.sleep(0.01)
    ws.close()
    return {"sent": seq}


if __name__ == "__main__":
    import sys

    kind, *args = sys.argv[1:]
    if kind == "keyboard":
        out = keyboard_stream(args[0], float(args[1]))
    elif kind == "viser":
        out = viser_flood(args[0], float(args[1]), float(args[2]), int(args[3]), *args[4:5])
    else:
        out = input_flood(args[0], float(args[1]), float(args[2]), args[3])
    print(json.dumps(out), flush=True)
