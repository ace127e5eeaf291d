"""The input server: serves the browser input page and receives its gamepad/keyboard stream over a websocket.

One ``websockets`` (asyncio) server on its own port and in its own thread:

* ``GET /`` (= ``/input.html``), ``/input.js``, ``/input.css``, ``/heartbeat.js`` (its heartbeat worker): the
  input page from ``static/``
  (:data:`whap_console.core.paths.STATIC_DIR`). Nothing else is served.
* ``GET /open?token=<secret>`` (when ``open_redirect`` is set, i.e. under the console): the link the console
  prints, as Jupyter does. With the right token it answers ``303 See Other`` to the console's page with an
  ``HttpOnly; SameSite=Strict`` cookie holding the token (cookies do not depend on the port, so the browser
  sends it on the console's own websocket handshake); otherwise 403. Attempts are rate limited.
* ``GET /ws`` (websocket upgrade): the frame stream, validated by :mod:`.validation`, mapped by
  :mod:`.mapping` and posted to the :class:`~whap_console.console.input.arbiter.InputArbiter` with the server's
  receipt time. Query parameters: ``link=<key>`` (from :meth:`InputArbiter.connect`, makes the page act as that
  client, e.g. its viser session), ``token=<secret>``.

Who may connect: the websocket handshake is accepted only when the ``Origin`` header is one of

* the input server's own origin: ``http://127.0.0.1:<port>``, ``http://localhost:<port>``,
  ``http://[::1]:<port>``, ``http://<host>:<port>`` for a specific bind host, or ``http://<Host header>`` when
  that Host is an IP literal with our port (safe against DNS rebinding, which needs a host *name*);
* one of ``allowed_origins`` (e.g. the viser console's own ``http://host:port``);

or when the query carries the valid token. Everything else gets HTTP 403 (counted). Connecting does not
mean driving: that is :meth:`InputArbiter.take_control`, token-protected when a token is configured.

Limits (a non-browser client can forge any Origin, so these hold for everyone; all on the server's clock,
:mod:`.limits`): at most ``max_frame_rate`` frames per second per connection (bursts of ``frame_burst``):
frames beyond it are dropped before validation, and a connection that keeps flooding (``flood_close_after``
dropped frames within one second) is aborted at the TCP level (no close handshake to wait for); at most
``max_connections_per_address`` open websockets per remote address and ``max_connections_per_client`` per
arbiter client (link key); new handshakes per address at ``handshake_rate`` (HTTP 429 beyond; every attempt
counts, so a client hammering the port stays locked out - and, on a shared address such as loopback, so does
a page trying to reconnect meanwhile: fail-safe); token attempts in the query at ``token_rate`` per address
(the arbiter limits ``take_control`` attempts too).

Server -> page messages: ``{"type": "config", ...}`` once (mapping facts the page needs: deadman button, keys to
send, the console's URL), ``{"type": "status", ...}`` every ``status_interval_s`` (role, source, status, frame,
twist; for the driver's page the measured stream rate ``rate_hz`` against ``needs_hz`` and ``lost_reason``; a
pending takeover), and ``{"type": "reply", "request": ..., "ok": bool}`` for control requests (scripted
clients: ``take_control`` goes through :meth:`InputArbiter.request_control`, ``"result"`` says ``"driving"``,
``"pending"`` or why it was refused; the page itself has no control buttons, the console panel has them).

The page is served with ``Origin-Agent-Cluster: ?1``: Chromium then runs the embedded page in its own renderer
process. Without it the iframe (same site as the console, another port) shares the console page's main thread,
which software-rendered WebGL (SwiftShader) blocks for hundreds of ms per frame: the page's 10 ms timer fired
at 2 Hz and the keyboard/gamepad watchdog (100 ms) read "input lost" while keys were held (issue 17; measured in
``tests/test_input_rate_browser.py``).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import itertools
import json
import logging
import threading
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, quote, urlsplit

from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from whap_console.console.input.arbiter import InputArbiter
from whap_console.console.input.limits import KeyedLimiter, TokenBucket
from whap_console.console.input.validation import (
    MAX_FRAME_BYTES,
    FrameValidator,
    GamepadFrame,
    HeartbeatFrame,
    HelloFrame,
    InputRejected,
    KeyboardFrame,
    PageStateFrame,
    ReleaseControlFrame,
    SelectSourceFrame,
    StopFrame,
    TakeControlFrame,
)
from whap_console.core import paths
from whap_console.core.errors import WhapError
from whap_console.io.mapping import GamepadMapping, KeyboardMapping, default_keyboard_mapping, default_mapping

log = logging.getLogger("whap_console.console.input.server")

STATIC_ROUTES = {"/": "input.html", "/input.html": "input.html", "/input.js": "input.js", "/input.css": "input.css",
                 "/heartbeat.js": "heartbeat.js"}
_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                  ".css": "text/css; charset=utf-8"}
_WILDCARD_HOSTS = ("", "0.0.0.0", "::", "[::]")

#: The limits the console runs its input server with (see the module docstring). The page sends at most
#: ~100 Hz gamepad + ~100 Hz keyboard + 50 Hz heartbeat frames, well inside 400/s.
#: A page never exceeds the frame budget, so a connection that had 100 frames dropped within a second is a flood
#: and is closed; reconnections are held to 2/s (bursts of 5) per address.
CONSOLE_LIMITS = dict(max_frame_rate=400.0, frame_burst=200.0, flood_close_after=100,
                      max_connections_per_address=16, max_connections_per_client=4, handshake_rate=(2.0, 5.0),
                      token_rate=(2.0, 5.0))


class _ServerLog(logging.LoggerAdapter):
    """websockets' logger: malformed HTTP (port scanners, junk) is counted and logged at DEBUG, not as an ERROR
    traceback; everything else passes through."""

    def __init__(self, server: InputServer):
        super().__init__(log, {})
        self.server = server

    def log(self, level, msg, *args, **kwargs):  # noqa: D102
        if msg == "opening handshake failed":
            with self.server._lock:
                self.server._refused["bad_http"] += 1
            level = logging.DEBUG
        super().log(level, msg, *args, **kwargs)


@dataclass
class _Conn:
    """Book-keeping for one websocket connection."""

    client_id: Any
    origin: str | None
    token: str | None
    bucket: TokenBucket | None = None
    address: str = ""
    frames: int = 0
    rejected: int = 0
    dropped: int = 0  #: frames dropped by the rate limit (never parsed)
    window_start: float = 0.0
    window_dropped: int = 0
    receipts: deque = field(default_factory=lambda: deque(maxlen=4096))
    pad_id: str = ""
    pad_mapping: str = ""

    def rate_hz(self, now: float) -> float:
        """Frames received in the last second [1/s]."""
        return float(sum(1 for t in self.receipts if now - t <= 1.0))


def _is_ip_literal(host: str) -> bool:
    try:
        ipaddress.ip_address(host.strip("[]"))
        return True
    except ValueError:
        return False


def _norm_origin(o: str) -> str:
    return o.strip().rstrip("/").lower()


class InputServer:
    """Websocket + tiny HTTP server for the browser input page (see the module docstring).

    Args:
        arbiter: where mapped input goes.
        host: bind address (default loopback only).
        port: TCP port, 0 = pick a free one (read :attr:`port` after :meth:`start`).
        static_dir: folder holding ``input.html``/``input.js``/``input.css`` (default ``paths.STATIC_DIR``).
        allowed_origins: further page origins allowed to open the websocket, e.g. the viser console's
            ``"http://127.0.0.1:8080"``.
        token: secret accepted instead of a good origin (``?token=``); default: the arbiter's token, if any.
        gamepad_mapping, keyboard_mapping: default :func:`default_mapping` / :func:`default_keyboard_mapping`.
        status_interval_s: period of the status messages to each page [s].
        max_frame_bytes: frames larger than this are rejected (``"oversize"``) but the connection stays up.
        transport_max_bytes: frames larger than this close the connection (code 1009, counted as oversize).
        allow_missing_origin: accept handshakes without an ``Origin`` header (non-browser clients). Default False.
        max_frame_rate, frame_burst, flood_close_after, max_connections_per_address, max_connections_per_client,
            handshake_rate, token_rate: the limits of the module docstring (rates as ``(per second, burst)``;
            None = unlimited, the default for a bare server; :data:`CONSOLE_LIMITS` is what the console uses).
    """

    def __init__(self, arbiter: InputArbiter, host: str = "127.0.0.1", port: int = 0,
                 static_dir: str | Path | None = None, allowed_origins: Iterable[str] | None = None,
                 token: str | None = None, gamepad_mapping: GamepadMapping | None = None,
                 keyboard_mapping: KeyboardMapping | None = None, status_interval_s: float = 0.1,
                 max_frame_bytes: int = MAX_FRAME_BYTES, transport_max_bytes: int = 65536,
                 allow_missing_origin: bool = False, max_frame_rate: float | None = None, frame_burst: float = 200.0,
                 flood_close_after: int = 1000, max_connections_per_address: int | None = None,
                 max_connections_per_client: int | None = None,
                 handshake_rate: tuple[float, float] | None = None, token_rate: tuple[float, float] = (2.0, 5.0),
                 open_redirect: str | None = None, cookie_name: str = "whap_token"):
        self.arbiter = arbiter
        self.host = host
        self._req_port = int(port)
        self.static_dir = Path(static_dir) if static_dir is not None else paths.STATIC_DIR
        self.extra_origins = {_norm_origin(o) for o in (allowed_origins or ())}
        self._token = token
        self.gamepad_mapping = gamepad_mapping or default_mapping()
        self.keyboard_mapping = keyboard_mapping or default_keyboard_mapping()
        self.status_interval_s = float(status_interval_s)
        self.transport_max_bytes = int(transport_max_bytes)
        self.allow_missing_origin = bool(allow_missing_origin)
        self.validator = FrameValidator(max_frame_bytes)
        self.max_frame_rate, self.frame_burst = max_frame_rate, float(frame_burst)
        self.flood_close_after = int(flood_close_after)
        self.max_connections_per_address = max_connections_per_address
        self.max_connections_per_client = max_connections_per_client
        self._handshakes = None if handshake_rate is None else KeyedLimiter(*handshake_rate, clock=arbiter.clock)
        self._token_attempts = KeyedLimiter(*token_rate, clock=arbiter.clock)
        self.open_redirect = open_redirect
        self.origin_agent_cluster = True  #: serve the page as its own agent cluster (module docstring)
        self.cookie_name = cookie_name
        self._lock = threading.Lock()
        self._conns: dict[int, _Conn] = {}
        self._dropped_closed = 0
        self._refused: Counter[str] = Counter()
        self._http_served: Counter[str] = Counter()
        self._closed_by_transport: Counter[str] = Counter()
        self._anon = itertools.count(1)
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._port: int | None = None
        self._own_origins: set[str] = set()

    # ----------------------------------------------------------------------------------------- lifecycle

    def start(self, timeout_s: float = 5.0) -> InputServer:
        """Bind and serve in a background thread; returns once listening. Raises WhapError if binding fails."""
        if self._thread is not None:
            return self
        self._ready.clear()
        self._start_error = None
        self._thread = threading.Thread(target=self._run, name="whap-input-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise WhapError("input server did not start in time")
        if self._start_error is not None:
            self._thread.join(1.0)
            self._thread = None
            raise WhapError(f"input server cannot listen on {self.host}:{self._req_port}: {self._start_error}")
        return self

    def stop(self, timeout_s: float = 3.0) -> None:
        """Close every connection and the listening socket, and join the thread (idempotent)."""
        t = self._thread
        if t is None:
            return
        loop, ev = self._loop, self._stop_event
        if loop is not None and ev is not None:
            with contextlib.suppress(RuntimeError):  # loop already closed
                loop.call_soon_threadsafe(ev.set)
        t.join(timeout_s)
        if t.is_alive():
            log.warning("input server thread did not stop within %.1f s", timeout_s)
        self._thread = None
        self._loop = None

    def __enter__(self) -> InputServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def port(self) -> int:
        """The bound TCP port (after :meth:`start`)."""
        if self._port is None:
            raise WhapError("input server not started")
        return self._port

    @property
    def url_host(self) -> str:
        """Host for URLs: the bind host, or 127.0.0.1 when bound to a wildcard address."""
        if self.host in _WILDCARD_HOSTS:
            return "127.0.0.1"
        return f"[{self.host}]" if ":" in self.host and not self.host.startswith("[") else self.host

    def page_url(self, link: str | None = None, token: str | None = None, host: str | None = None) -> str:
        """URL of the input page, e.g. ``http://127.0.0.1:PORT/?link=KEY``.

        ``host``: the host name the operator's browser uses to reach this machine (default :attr:`url_host`).
        """
        q = []
        if link:
            q.append("link=" + quote(link, safe=""))
        if token:
            q.append("token=" + quote(token, safe=""))
        return f"http://{host or self.url_host}:{self.port}/" + ("?" + "&".join(q) if q else "")

    def iframe_html(self, link: str | None = None, token: str | None = None, host: str | None = None,
                    height_px: int = 330) -> str:
        """An ``<iframe>`` snippet embedding the input page (for ``viser``'s ``gui.add_html``)."""
        src = self.page_url(link, token, host).replace("&", "&amp;").replace('"', "&quot;")
        return (f'<iframe src="{src}" allow="gamepad" title="whap-console input" '
                f'style="width:100%;height:{int(height_px)}px;border:0;"></iframe>')

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as e:  # pragma: no cover - reported through start()
            self._start_error = self._start_error or e
            self._ready.set()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        try:
            server = await serve(
                self._handler, self.host if self.host not in ("",) else None, self._req_port,
                process_request=self._process_request, max_size=self.transport_max_bytes, max_queue=16,
                compression=None, ping_interval=5, ping_timeout=5, close_timeout=0.5, open_timeout=5,
                server_header="whap-console", logger=_ServerLog(self),
            )
        except OSError as e:
            self._start_error = e
            self._ready.set()
            return
        self._port = server.sockets[0].getsockname()[1]
        self._own_origins = self._compute_own_origins()
        self._ready.set()
        try:
            await self._stop_event.wait()
        finally:
            server.close(close_connections=True)
            await server.wait_closed()

    def _compute_own_origins(self) -> set[str]:
        p = self._port
        out = {f"http://127.0.0.1:{p}", f"http://localhost:{p}", f"http://[::1]:{p}"}
        if self.host not in _WILDCARD_HOSTS:
            out.add(_norm_origin(f"http://{self.url_host}:{p}"))
        return out

    # ----------------------------------------------------------------------------------------- HTTP + handshake

    def _token_ok(self, token: str | None, address: str = "") -> bool:
        if not isinstance(token, str) or not token:
            return False
        if not self._token_attempts.allow(address):
            with self._lock:
                self._refused["token_rate_limited"] += 1
            return False
        if self._token is not None:
            return hmac.compare_digest(token.encode("utf-8", "surrogatepass"), self._token.encode())
        return self.arbiter.token_required and self.arbiter.check_token(token)

    def origin_allowed(self, origin: str, host_header: str | None = None) -> bool:
        """Whether a page at ``origin`` may open the websocket (see the module docstring)."""
        o = _norm_origin(origin)
        if o in self._own_origins or o in self.extra_origins:
            return True
        if host_header:
            hh = host_header.strip().lower()
            parts = urlsplit("//" + hh)
            try:
                port = parts.port
            except ValueError:
                return False
            if parts.hostname and port == self._port and _is_ip_literal(parts.hostname) and o == f"http://{hh}":
                return True
        return False

    def _refuse(self, connection: ServerConnection, status: int, reason: str, text: str) -> Response:
        with self._lock:
            self._refused[reason] += 1
        return connection.respond(status, text + "\n")

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        parts = urlsplit(request.path)
        route = parts.path
        if route in STATIC_ROUTES:
            return self._serve_static(STATIC_ROUTES[route], request)
        if route == "/open" and self.open_redirect is not None:
            return self._open(connection, parts.query)
        if route == "/favicon.ico":
            return Response(204, "No Content", Headers([("Content-Length", "0")]))
        if route != "/ws":
            return self._refuse(connection, 404, "not_found", "not found")
        address = self._address(connection)
        if self._handshakes is not None and not self._handshakes.allow(address):
            return self._refuse(connection, 429, "handshake_rate", "too many connections, slow down")
        if self.max_connections_per_address is not None:
            with self._lock:
                open_here = sum(1 for c in self._conns.values() if c.address == address)
            if open_here >= self.max_connections_per_address:
                return self._refuse(connection, 429, "connections_per_address", "too many connections")
        query = parse_qs(parts.query, max_num_fields=8)
        link = (query.get("link") or [None])[0]
        client = self.arbiter.client_for_link(link) if link else None
        if client is not None and self.max_connections_per_client is not None:
            with self._lock:
                per_client = sum(1 for c in self._conns.values() if c.client_id == client)
            if per_client >= self.max_connections_per_client:
                return self._refuse(connection, 429, "connections_per_client", "too many connections")
        token = (query.get("token") or [None])[0]
        if self._token_ok(token, address):
            return None
        origins = request.headers.get_all("Origin")
        if not origins:
            if self.allow_missing_origin:
                return None
            return self._refuse(connection, 403, "missing_origin", "origin required")
        if len(origins) != 1:
            return self._refuse(connection, 403, "bad_origin", "one origin expected")
        host = request.headers.get_all("Host")
        if self.origin_allowed(origins[0], host[0] if len(host) == 1 else None):
            return None
        return self._refuse(connection, 403, "bad_origin", "origin not allowed")

    def _open(self, connection: ServerConnection, query_text: str) -> Response:
        """``/open?token=…``: trade the launch token for a cookie and go to the console (see the module doc)."""
        from http.cookies import SimpleCookie

        query = parse_qs(query_text, max_num_fields=8)
        token = (query.get("token") or [None])[0]
        if not (self.arbiter.token_required and self._token_ok(token, self._address(connection))):
            return self._refuse(connection, 403, "bad_open_token", "wrong or missing token")
        jar = SimpleCookie()
        jar[self.cookie_name] = token
        jar[self.cookie_name]["httponly"] = True
        jar[self.cookie_name]["samesite"] = "Strict"
        jar[self.cookie_name]["path"] = "/"
        headers = Headers([("Location", self.open_redirect), ("Set-Cookie", jar[self.cookie_name].OutputString()),
                           ("Cache-Control", "no-store"), ("Referrer-Policy", "no-referrer"),
                           ("Content-Length", "0"), ("Connection", "close")])
        with self._lock:
            self._http_served["open"] += 1
        return Response(303, "See Other", headers)

    @staticmethod
    def _address(connection: ServerConnection) -> str:
        try:
            return str(connection.remote_address[0])
        except (TypeError, IndexError, AttributeError):
            return ""

    def _serve_static(self, name: str, request: Request) -> Response:
        path = self.static_dir / name
        try:
            body = path.read_bytes()
        except OSError:
            return Response(404, "Not Found", Headers([("Content-Length", "0")]))
        hosts = request.headers.get_all("Host")
        host = hosts[0].strip() if len(hosts) == 1 else f"{self.url_host}:{self._port}"
        ancestors = ["'self'", *sorted(self.extra_origins)]
        hostname = urlsplit("//" + host).hostname or ""
        if hostname and (_is_ip_literal(hostname) or hostname == "localhost"):
            ancestors.append(f"http://{hostname if ':' not in hostname else '[' + hostname + ']'}:*")
        csp = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
               f"connect-src 'self' ws://{host}; frame-ancestors {' '.join(ancestors)}; base-uri 'none'; "
               "form-action 'none'")
        headers = Headers([
            ("Content-Type", _CONTENT_TYPES.get(path.suffix, "application/octet-stream")),
            ("Content-Length", str(len(body))),
            ("Cache-Control", "no-store"),
            ("X-Content-Type-Options", "nosniff"),
            ("Referrer-Policy", "no-referrer"),
            ("Content-Security-Policy", csp),
            ("Connection", "close"),
        ])
        if self.origin_agent_cluster:
            headers["Origin-Agent-Cluster"] = "?1"
        with self._lock:
            self._http_served[name] += 1
        return Response(200, "OK", headers, body)

    # ----------------------------------------------------------------------------------------- websocket

    async def _handler(self, ws: ServerConnection) -> None:
        query = parse_qs(urlsplit(ws.request.path).query, max_num_fields=8)
        link = (query.get("link") or [None])[0]
        token = (query.get("token") or [None])[0]
        client_id = self.arbiter.client_for_link(link) if link else None
        if client_id is None:
            client_id = f"page-{next(self._anon)}"
        origins = ws.request.headers.get_all("Origin")
        conn = _Conn(client_id, origins[0] if origins else None, token,
                     bucket=None if self.max_frame_rate is None else
                     TokenBucket(self.max_frame_rate, self.frame_burst, self.arbiter.clock),
                     address=self._address(ws))
        self.arbiter.connect(client_id)
        with self._lock:
            self._conns[id(ws)] = conn
        status_task: asyncio.Task | None = None
        try:
            await ws.send(json.dumps(self._config_message(conn)))
            status_task = asyncio.create_task(self._status_loop(ws, conn))
            clock, bucket = self.arbiter.clock, conn.bucket
            async for message in ws:
                if bucket is not None and not bucket.allow(now := clock()):  # over budget: dropped unparsed
                    conn.dropped += 1
                    if now - conn.window_start > 1.0:
                        conn.window_start, conn.window_dropped = now, 0
                    conn.window_dropped += 1
                    if conn.window_dropped >= self.flood_close_after:
                        with self._lock:
                            self._closed_by_transport["flood"] += 1
                        ws.transport.abort()  # at once: what it already sent is discarded unread
                        break
                    continue
                reply = self._on_message(conn, message)
                if reply is not None:
                    await ws.send(json.dumps(reply))
        except ConnectionClosed as e:
            code = e.sent.code if e.sent is not None else (e.rcvd.code if e.rcvd is not None else None)
            if code == 1009:
                self.validator.count_rejection("oversize")
                with self._lock:
                    self._closed_by_transport["oversize"] += 1
            elif code == 1007:
                self.validator.count_rejection("not_text")
                with self._lock:
                    self._closed_by_transport["invalid_utf8"] += 1
            elif code not in (1000, 1001, None):
                with self._lock:
                    self._closed_by_transport[f"code_{code}"] += 1
        finally:
            if status_task is not None:
                status_task.cancel()
            self.arbiter.disconnect(client_id)
            with self._lock:
                self._conns.pop(id(ws), None)
                self._dropped_closed += conn.dropped

    def _config_message(self, conn: _Conn) -> dict:
        g, k = self.gamepad_mapping, self.keyboard_mapping
        return {
            "type": "config", "client": str(conn.client_id), "role": self.arbiter.role(conn.client_id),
            "token_required": self.arbiter.token_required, "mapping": g.name,
            "deadman_button": g.deadman_button, "toggle_frame_button": g.toggle_frame_button,
            "stop_button": g.stop_button, "deadman_keys": list(k.deadman_keys), "keys": sorted(k.keys_used()),
            "sources": ["gamepad", "keyboard", "sliders", "spacemouse"], "send_hz": 100,
            "timeout_ms": round(self.arbiter.timeout_s * 1000), "stop_key": k.stop_key,
            "console_url": self.open_redirect,
        }

    def _status_message(self, conn: _Conn) -> dict:
        out = self.arbiter.current()
        with self._lock:
            frames, rejected = conn.frames, conn.rejected
        tk, me = out.takeover, conn.client_id
        return {
            "type": "status", "role": self.arbiter.role(me), "driver_present": out.driver is not None,
            "source": out.source, "status": out.status, "frame": out.frame,
            "twist": [round(float(x), 4) for x in out.twist_fraction], "frames": frames, "rejected": rejected,
            "rate_hz": round(out.rate_hz, 1) if out.driver == me else None, "needs_hz": round(out.needs_hz, 1),
            "lost_reason": out.lost_reason if out.driver == me else None,
            "takeover": None if tk is None else {
                "asked": tk.driver == me, "asking": tk.requester == me,
                "remaining_s": round(tk.remaining_s(self.arbiter.clock()), 1)},
        }

    async def _status_loop(self, ws: ServerConnection, conn: _Conn) -> None:
        try:
            while True:
                await ws.send(json.dumps(self._status_message(conn)))
                await asyncio.sleep(self.status_interval_s)
        except (ConnectionClosed, asyncio.CancelledError):
            pass

    def _on_message(self, conn: _Conn, message: Any) -> dict | None:
        """Validate, map and post one message (receipt time = the arbiter's clock now)."""
        now = self.arbiter.clock()
        try:
            frame = self.validator.parse(message)
        except InputRejected:
            with self._lock:
                conn.rejected += 1
            return None
        with self._lock:
            conn.frames += 1
            conn.receipts.append(now)
        cid = conn.client_id
        if isinstance(frame, GamepadFrame):
            cmd = self.gamepad_mapping.apply(frame.axes, frame.buttons)
            conn.pad_id, conn.pad_mapping = frame.id, frame.mapping
            self.arbiter.post_gamepad(cid, cmd, now=now, info={"id": frame.id, "mapping": frame.mapping})
        elif isinstance(frame, KeyboardFrame):
            self.arbiter.post_keyboard(cid, self.keyboard_mapping.apply(frame.keys), now=now)
        elif isinstance(frame, HeartbeatFrame):
            self.arbiter.heartbeat(cid, now=now)
        elif isinstance(frame, HelloFrame):
            if frame.token is not None:
                conn.token = frame.token
        elif isinstance(frame, PageStateFrame):
            self.arbiter.page_state(cid, frame.hidden, frame.focused, frame.gamepad, now=now)
        elif isinstance(frame, TakeControlFrame):  # scripted clients: the page has no such button (the panel has)
            result = self.arbiter.request_control(cid, frame.token if frame.token is not None else conn.token)
            return {"type": "reply", "request": "take_control", "ok": result == "driving", "result": result}
        elif isinstance(frame, ReleaseControlFrame):
            return {"type": "reply", "request": "release_control", "ok": self.arbiter.release_control(cid)}
        elif isinstance(frame, SelectSourceFrame):
            return {"type": "reply", "request": "select_source",
                    "ok": self.arbiter.set_active_source(frame.source, cid)}
        elif isinstance(frame, StopFrame):
            self.arbiter.stop(cid)
            return {"type": "reply", "request": "stop", "ok": True}
        return None

    # ----------------------------------------------------------------------------------------- counters

    @property
    def accepted(self) -> int:
        """Valid frames accepted so far (all connections)."""
        return self.validator.accepted

    def rejected(self) -> dict[str, int]:
        """Rejected frames by reason (see :data:`validation.REASONS`)."""
        return self.validator.rejected()

    def stats(self) -> dict:
        """Counters: accepted frames, rejected by reason, refused handshakes, per-connection rate [1/s], pads."""
        now = self.arbiter.clock()
        with self._lock:
            conns = [{"client": c.client_id, "origin": c.origin, "frames": c.frames, "rejected": c.rejected,
                      "dropped": c.dropped,
                      "rate_hz": c.rate_hz(now), "pad_id": c.pad_id, "pad_mapping": c.pad_mapping}
                     for c in self._conns.values()]
            refused, served, closed = dict(self._refused), dict(self._http_served), dict(self._closed_by_transport)
        return {"accepted": self.validator.accepted, "rejected": self.validator.rejected(),
                "dropped_by_rate_limit": self._dropped_total(),
                "refused_handshakes": refused, "http_served": served, "closed_by_transport": closed,
                "connections": conns}

    def _dropped_total(self) -> int:
        return self._dropped_closed + sum(c.dropped for c in self._conns.values())

    def connections(self) -> list[dict]:
        """Per-connection info (client id, pad id, message rate [1/s]) for the panel."""
        return self.stats()["connections"]
