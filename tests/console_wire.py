"""Test clients that act as parts of a browser, over the real wire protocols (no mocks).

* :class:`PageHeartbeat` — the embedded input page of a viser browser: it finds the iframe's ``?link=`` key
  in the messages a viser client received and beats on the input server's websocket at 50 Hz, as
  ``static/input.js`` does (the console's sliders count only while the driver's page beats). ``freeze()``
  stops sending with the TCP connection left open (a frozen browser).
* :func:`viser_frame` / :func:`decode_window` — viser's client-to-server and server-to-client framing.
"""

from __future__ import annotations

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
        try:
            self.ws.close()
        except Exception:
            pass
        for t in self._threads:
            t.join(2.0)
