"""Driver policy: which browser may drive, which may connect, and how much any of them may send.

The input arbiter (:class:`~whap_console.console.input.InputArbiter`) decides who drives; this policy is the
console's side of it (see the module docstring of :mod:`whap_console.console.app`, "Under attack"):

* **Origin** — a browser page whose ``Origin`` is not this console's own is disconnected at connect.
* **Token cookie** — a browser whose viser handshake carries the launch token's cookie may drive.
* **GUI budget** — :attr:`DriverPolicy.gui_limiter` (100 messages/s per browser, bursts of 200) and
  :attr:`DriverPolicy.panel_builds` (panels built per second, all browsers together).
* **Flood cut-off** — a client sending more than :data:`GUI_KICK_PER_S` GUI, camera or gizmo messages within one
  second is disconnected (:meth:`DriverPolicy.count_message`, on viser's event loop before any callback).
* **Edits in flight** — the driver's GUI edits are marked (:attr:`DriverPolicy.gui_edits`) so that the UI
  thread's mirror never overwrites a value the user is changing.
"""

from __future__ import annotations

import asyncio
import ipaddress
import time
from http.cookies import CookieError, SimpleCookie

from whap_console.console.input.limits import KeyedLimiter

COOKIE_NAME = "whap_token"
GUI_RATE = (100.0, 200.0)  #: GUI messages per second per browser, burst (a slider drag sends ~60/s)
GUI_KICK_PER_S = 400  #: a browser sending more GUI/camera/gizmo messages than this within one second is cut off
PANEL_BUILDS = (2.0, 6.0)  #: panels built per second (all browsers together), burst
WILDCARD = ("", "0.0.0.0", "::", "[::]")


def is_loopback(host: str) -> bool:
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def lan_address() -> str:
    """This machine's address on its default route (no packet is sent), for pages served on a wildcard bind;
    127.0.0.1 when there is none."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.connect(("10.255.255.255", 1))
        return sock.getsockname()[0]
    except OSError:
        return "127.0.0.1"
    finally:
        sock.close()


def arbiter_key(client_id: int) -> str:
    """The input arbiter's name of viser client ``client_id``."""
    return f"viser-{client_id}"


class DriverPolicy:
    """Permissions and budgets of the browsers of one console (thread-safe where viser calls it).

    Args:
        arbiter: the console's :class:`~whap_console.console.input.InputArbiter`.
    """

    def __init__(self, arbiter):
        self.arbiter = arbiter
        self.gui_limiter = KeyedLimiter(*GUI_RATE)
        self.panel_builds = KeyedLimiter(*PANEL_BUILDS)
        self.allowed_origins: set[str] = set()
        self._flood_window: dict[int, list] = {}  # client id -> [window start [s], messages]
        self.kicked = 0  #: clients cut off for flooding
        self.messages_counted = 0  #: GUI/camera/gizmo messages received from all clients
        self.gui_edits: dict[str, float] = {}  #: GUI element uuid -> time [s] of the driver's last edit
        self.origins_refused = 0
        self.server = None

    def attach(self, server, origins: set[str]) -> None:
        """Bind to a started viser server; ``origins``: the console's own page origins."""
        self.server = server
        port = server.get_port()
        self.allowed_origins = {o.lower() for o in origins} | {f"http://[::1]:{port}"}

    # --- connections ----------------------------------------------------------------------------------------
    def handshake_headers(self, client_id: int):
        """The websockets handshake headers of a viser client (viser keeps the connection in
        ``_websock_server._live_connections``); None if it is gone."""
        conn = getattr(self.server._websock_server, "_live_connections", {}).get(client_id)
        return None if conn is None else conn.request.headers

    def origin_allowed(self, origin: str | None) -> bool:
        """A browser page may open the GUI socket only from this console's own origin; a client sending no
        Origin (not a browser) is let in to view."""
        return origin is None or origin.strip().rstrip("/").lower() in self.allowed_origins

    def admit(self, client_id: int):
        """At connect: ``(admitted, headers)``; a wrong Origin or a reconnect flood disconnects the client."""
        headers = self.handshake_headers(client_id)
        origins = headers.get_all("Origin") if headers is not None else []
        if len(origins) > 1 or not self.origin_allowed(origins[0] if origins else None):
            self.origins_refused += 1
            self.disconnect(client_id, "origin not allowed")
            return False, headers
        if not self.panel_builds.allow("all"):
            self.disconnect(client_id, "too many connections, try again")  # browsers retry
            return False, headers
        return True, headers

    def disconnect(self, client_id: int, reason: str, abort: bool = False) -> None:
        """Close a viser client's websocket (code 1008), or with ``abort`` drop its TCP connection at once
        (what it already sent is discarded unread: the only way to stop paying for a flood)."""
        conn = getattr(self.server._websock_server, "_live_connections", {}).get(client_id)
        if conn is None:
            return
        if abort:
            self.server._event_loop.call_soon_threadsafe(conn.transport.abort)
        else:
            asyncio.run_coroutine_threadsafe(conn.close(1008, reason), self.server._event_loop)

    def forget(self, client_id: int) -> None:
        self._flood_window.pop(client_id, None)

    def count_message(self, client_id: int, message) -> None:
        """viser's event loop, for every GUI/camera/gizmo message of every client (before any callback): mark the
        driver's edits, cut off a client that floods."""
        now = time.monotonic()
        self.messages_counted += 1
        uuid = getattr(message, "uuid", None)
        if uuid is not None and type(message).__name__ == "GuiUpdateMessage" \
                and self.arbiter.is_driver(arbiter_key(client_id)):
            # the driver's edit, marked before viser applies it: the UI thread's mirror leaves it alone
            if len(self.gui_edits) > 4096:
                self.gui_edits.clear()
            self.gui_edits[uuid] = now
        w = self._flood_window.get(client_id)
        if w is None or now - w[0] > 1.0:
            if w is None and len(self._flood_window) > 1024:
                self._flood_window.clear()
            w = self._flood_window[client_id] = [now, 0]
        w[1] += 1
        if w[1] == GUI_KICK_PER_S + 1:
            self.kicked += 1
            self.disconnect(client_id, "too many messages", abort=True)

    def cookie_token(self, headers) -> str | None:
        """The launch token carried by the handshake's cookie, if it is the right one."""
        if headers is None or not self.arbiter.token_required:
            return None
        for raw in headers.get_all("Cookie"):
            try:
                jar = SimpleCookie(raw)
            except CookieError:
                continue
            morsel = jar.get(COOKIE_NAME)
            if morsel is not None and self.arbiter.check_token(morsel.value):
                return morsel.value
        return None

    def is_driver(self, client_id: int | None) -> bool:
        return client_id is not None and self.arbiter.is_driver(arbiter_key(client_id))
