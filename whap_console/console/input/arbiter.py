"""Arbitration of operator input: who drives, from which source, and the twist the control loop may use.

Model
-----
* **Clients** are browser sessions (a viser client, an input page, or both sharing one id through a *link key*).
  :meth:`InputArbiter.connect` registers one connection of a client and returns the client's secret link key;
  connections are reference-counted, so a viser session and its embedded input page can share an id.
* Exactly one client at most is the **driver**. Everyone else is a viewer until they call
  :meth:`InputArbiter.take_control` explicitly (with the token when one is configured). Taking control moves the
  driver role (the previous driver becomes a viewer) and disarms every stream, so the new driver must press the
  deadman afresh. With ``auto_driver=True`` and no token, the first client to connect becomes the driver.
* **Sources**: ``"sliders"``, ``"gamepad"``, ``"keyboard"``, ``"spacemouse"``. Exactly one is active, chosen
  explicitly with :meth:`InputArbiter.set_active_source`. Only the active source moves the arm; only the
  driver's gamepad/keyboard/slider input counts (viewers' frames are ignored and counted). The SpaceMouse is a
  device on the server machine; it needs a driver too.
* **Gating**: gamepad, keyboard and SpaceMouse are *streams*, each with an :class:`InputWatchdog` (100 ms,
  server clock at receipt, deadman release/re-press after loss; see :mod:`.watchdog`). Sliders are *latched*
  values set from the panel (no deadman); they are zeroed on stop, source change, driver change and driver
  disconnect - the panel should then show its sliders at zero too.
* **Slider liveness** (``slider_timeout_s``, the console uses 0.2 s): the sliders count only while the
  driver's page proves it is alive: :meth:`InputArbiter.heartbeat` from the driver's input page (the embedded
  iframe runs JavaScript, viser's panel does not) at >= 20 Hz. Silence longer than ``slider_timeout_s``
  (server clock) zeroes the sliders (status ``"input lost"``) and only a fresh slider value received while the
  heartbeat is alive again resumes (status ``"rearm sliders"`` until then) - as the gamepad watchdog does.
* **Driver epoch**: every driver change (take-over, release, the driver's disconnect) increments
  :attr:`ArbiterOutput.driver_epoch`; the control loop switches Enable motion off in the cycle that sees a new
  epoch (a new driver never inherits Enable motion).
* **Token attempts** are rate limited (per client and overall, :mod:`.limits`): a refused attempt is not even
  compared with the token.
* **Stop**: a stop button/key press on *any* connected client's stream, or :meth:`InputArbiter.stop`, latches a
  stop: twist zero, status ``"stopped"``, every stream disarmed. A stream resumes after a deadman
  release/re-press; sliders after the next :meth:`post_sliders`.
* **Frame toggle**: a press of the frame button/key on the driver's active stream flips ``frame`` between
  ``"world"`` and ``"tool"``.
* The driver's disconnect (any of its connections closing) resets its streams and zeroes the sliders; when its
  last connection closes there is no driver (twist zero, status ``"no driver"``).
* **Takeover etiquette** (beyond the paper; issue 17): :meth:`InputArbiter.request_control` by a viewer while
  someone drives does not take over at once: it opens one pending :class:`TakeoverRequest`, calls
  ``on_takeover_request(driver_id, requester_id)`` (the console notifies the driver's tab), and the driver has
  ``takeover_grace_s`` (3 s, server clock) to answer: :meth:`InputArbiter.keep_control` refuses (the requester
  may not ask again for ``refusal_holdoff_s``, 3 s), :meth:`InputArbiter.release_control` hands over at once;
  with no answer the takeover completes at the deadline, checked by every :meth:`InputArbiter.current` (the
  control loop asks every period, so it completes within one period of the deadline). The driver leaving hands
  over at once; the requester leaving cancels. ``on_takeover_resolved(driver_id, requester_id, outcome)`` reports
  the end (``"timeout"``, ``"released"``, ``"refused"``, ``"driver_left"``, ``"requester_left"``,
  ``"superseded"``). :meth:`InputArbiter.take_control` remains the immediate take (nobody driving, tests,
  scripted use). Both callbacks run on the caller's thread after the lock is released: keep them cheap.
* **Stream rate and why input is lost**: the arbiter counts the driver's frames per stream (and heartbeats for
  the sliders) at receipt over the last ``RATE_WINDOW_S`` of its clock: :attr:`ArbiterOutput.rate_hz` against
  :attr:`ArbiterOutput.needs_hz` (``1 / timeout``: a slower stream cannot keep its watchdog alive). When input is
  lost :attr:`ArbiterOutput.lost_reason` says why: the input page's socket closed, the page is hidden, it lost the
  keyboard focus, it sees no gamepad (as the page reports with :meth:`InputArbiter.page_state`), or only
  "no messages for N ms".

Thread safety: every public method takes one re-entrant lock; the websocket thread posts, the control loop reads.
"""

from __future__ import annotations

import bisect
import hashlib
import hmac
import secrets
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Hashable
from dataclasses import dataclass

import numpy as np

from whap_console.console.input.limits import KeyedLimiter, TokenBucket
from whap_console.console.input.watchdog import INPUT_LOST, NO_INPUT, OK, InputWatchdog
from whap_console.io.mapping import TwistCommand

SOURCES = ("sliders", "gamepad", "keyboard", "spacemouse")
STREAM_SOURCES = ("gamepad", "keyboard", "spacemouse")
FRAMES = ("world", "tool")

# Status strings (besides the watchdog's "no input", "input lost", "rearm deadman", "deadman released").
NO_DRIVER = "no driver"
STOPPED = "stopped"
DRIVING = "driving"
REARM_SLIDERS = "rearm sliders"

ClientId = Hashable

TAKEOVER_GRACE_S = 3.0  #: [s] the driver's time to keep control or release before a takeover completes
RATE_WINDOW_S = 1.0  #: [s] window of the measured stream rate


@dataclass(frozen=True)
class TakeoverRequest:
    """A pending takeover: ``requester`` asked at ``requested_s``; it drives at ``deadline_s`` [s, arbiter clock]
    unless ``driver`` keeps control first."""

    requester: ClientId
    driver: ClientId
    requested_s: float
    deadline_s: float

    def remaining_s(self, now: float) -> float:
        """[s] until the takeover completes (>= 0)."""
        return max(0.0, self.deadline_s - now)


@dataclass(frozen=True)
class ArbiterOutput:
    """What the control loop reads each cycle.

    Attributes:
        twist_fraction: (6,) ``[vx, vy, vz, wx, wy, wz]`` in [-1, 1], already zeroed unless motion is allowed.
        status: ``"driving"``, ``"no driver"``, ``"stopped"``, ``"no input"``, ``"input lost"``,
            ``"rearm deadman"`` or ``"deadman released"``.
        source: the active source.
        frame: ``"world"`` or ``"tool"`` - the frame the twist is expressed in.
        driver: the driving client id or None.
        moving: ``twist_fraction`` may be non-zero (status is "driving").
        input_alive: the active stream is within its timeout (always True for sliders).
        deadman: the active stream's latest deadman state (True for sliders).
        last_receipt_s: server time [s] of the active stream's last frame (for sliders: of the driver's last
            heartbeat; None if never).
        driver_epoch: incremented on every driver change (see the module docstring).
        rate_hz: [1/s] the driver's frames of the active stream received in the last ``RATE_WINDOW_S`` (for
            sliders: the driver's heartbeats); server clock at receipt.
        needs_hz: [1/s] the least rate that keeps the active source's watchdog alive (``1 / timeout``; 0 for
            sliders without a liveness requirement).
        lost_reason: why there is no live input (status "input lost" / "no input"), e.g. ``"the input page is
            hidden · no messages for 1250 ms"``; None otherwise.
        takeover: the pending :class:`TakeoverRequest`, if any.
    """

    twist_fraction: np.ndarray
    status: str
    source: str
    frame: str
    driver: ClientId | None
    moving: bool
    input_alive: bool
    deadman: bool
    last_receipt_s: float | None
    driver_epoch: int = 0
    rate_hz: float = 0.0
    needs_hz: float = 0.0
    lost_reason: str | None = None
    takeover: TakeoverRequest | None = None


class _Stream:
    """State of one streaming source (the driver's latest command, its watchdog, edge memory)."""

    def __init__(self, timeout_s: float, clock: Callable[[], float]):
        self.watchdog = InputWatchdog(timeout_s, clock)
        self.command = TwistCommand.zero()
        self.prev_toggle = False
        self.info: dict = {}
        self.receipts: deque[float] = deque(maxlen=1024)  # server times [s] of the driver's frames

    def reset(self) -> None:
        self.watchdog.reset()
        self.command = TwistCommand.zero()
        self.prev_toggle = False
        self.info = {}
        self.receipts.clear()


def _rate(receipts: deque, now: float) -> float:
    """[1/s] receipts within the last ``RATE_WINDOW_S`` before ``now`` (receipts are in time order: only the
    newest ones are visited)."""
    # the receipts t with now - W < t <= now, by bisection (the control loop reads this every period; a 100 Hz
    # stream keeps ~100 receipts in the window); the window's test is ``now - t < W`` as computed (rounding
    # included), and ``-(now - t)`` grows with ``t``; every receipt before ``first`` is also before ``now``
    first = bisect.bisect_right(receipts, -RATE_WINDOW_S, key=lambda t: -(now - t))
    return (bisect.bisect_right(receipts, now) - first) / RATE_WINDOW_S


def _finite_fraction(v) -> np.ndarray | None:
    try:
        a = np.asarray(v, dtype=float).reshape(6)
    except (TypeError, ValueError):
        return None
    if not np.all(np.isfinite(a)):
        return None
    return np.clip(a, -1.0, 1.0)


class InputArbiter:
    """Chooses the one twist the control loop may use. See the module docstring for the rules.

    Args:
        token: optional secret protecting :meth:`take_control` (None = anyone connected may take control).
        timeout_s: watchdog timeout for every stream [s] (default 0.1 s).
        clock: monotonic clock [s] used for receipt times and by default in :meth:`current`.
        active_source: initial source (default ``"sliders"``).
        auto_driver: make the first client to connect the driver (only when no token is set). Default False:
            someone must take control explicitly.
        slider_timeout_s: longest silence of the driver's heartbeat [s] before the sliders stop counting (None:
            no liveness requirement, for headless use; the console passes 0.2 s).
        token_rate: ``(per second, burst)`` token attempts allowed per client; ``token_rate_total`` overall.
        takeover_grace_s: [s] the driver's time to answer a takeover request (:meth:`request_control`).
        refusal_holdoff_s: [s] a refused requester may not ask again for this long (no notification spam).

    Attributes:
        on_takeover_request: ``callback(driver_id, requester_id)`` when a takeover request opens (the console
            notifies the driver's tab), or None.
        on_takeover_resolved: ``callback(driver_id, requester_id, outcome)`` when it ends, or None.
    """

    def __init__(self, token: str | None = None, timeout_s: float = 0.1, clock: Callable[[], float] = time.monotonic,
                 active_source: str = "sliders", auto_driver: bool = False, slider_timeout_s: float | None = None,
                 token_rate: tuple[float, float] = (2.0, 5.0), token_rate_total: tuple[float, float] = (10.0, 20.0),
                 takeover_grace_s: float = TAKEOVER_GRACE_S, refusal_holdoff_s: float = TAKEOVER_GRACE_S):
        if active_source not in SOURCES:
            raise ValueError(f"active_source must be one of {SOURCES}, got {active_source!r}")
        self._lock = threading.RLock()
        self.clock = clock
        self.timeout_s = float(timeout_s)
        self._token_digest = None if token is None else hashlib.sha256(token.encode()).digest()
        self.auto_driver = bool(auto_driver)
        self._clients: dict[ClientId, int] = {}  # client -> open connections
        self._links: dict[str, ClientId] = {}
        self._link_of: dict[ClientId, str] = {}
        self._driver: ClientId | None = None
        self._source = active_source
        self._frame = "world"
        self._streams = {s: _Stream(timeout_s, clock) for s in STREAM_SOURCES}
        self._sliders = np.zeros(6)
        self._stopped = False
        self._prev_stop: dict[tuple[ClientId, str], bool] = {}
        self.counters: Counter[str] = Counter()
        if slider_timeout_s is not None and not slider_timeout_s > 0:
            raise ValueError("slider_timeout_s must be > 0 or None")
        self.slider_timeout_s = None if slider_timeout_s is None else float(slider_timeout_s)
        self._beat: float | None = None  # server time [s] of the driver's last heartbeat
        self._sliders_lost = False
        self._epoch = 0
        self._token_per_client = KeyedLimiter(*token_rate, clock=clock)
        self._token_total = TokenBucket(*token_rate_total, clock=clock)
        self._beats: deque[float] = deque(maxlen=1024)  # server times [s] of the driver's heartbeats
        self._page: dict[ClientId, dict] = {}  # client -> what its input page last reported (page_state)
        self._closed_at: dict[ClientId, float] = {}  # driver -> server time [s] one of its sockets closed
        if not takeover_grace_s > 0:
            raise ValueError("takeover_grace_s must be > 0")
        self.takeover_grace_s = float(takeover_grace_s)
        self.refusal_holdoff_s = float(refusal_holdoff_s)
        self._takeover: TakeoverRequest | None = None
        self._refused_until: dict[ClientId, float] = {}  # requester -> server time [s] it may ask again
        self._events: list[tuple] = []  # callbacks to run once the lock is released
        self.on_takeover_request: Callable[[ClientId, ClientId], None] | None = None
        self.on_takeover_resolved: Callable[[ClientId, ClientId, str], None] | None = None

    # ----------------------------------------------------------------------------------------- clients

    @property
    def token_required(self) -> bool:
        return self._token_digest is not None

    def check_token(self, token: str | None) -> bool:
        """True when no token is configured or ``token`` matches it (constant-time comparison)."""
        if self._token_digest is None:
            return True
        if not isinstance(token, str):
            return False
        return hmac.compare_digest(hashlib.sha256(token.encode("utf-8", "surrogatepass")).digest(),
                                   self._token_digest)

    def connect(self, client_id: ClientId) -> str:
        """Register one connection of ``client_id``; returns the client's link key (stable while connected).

        Pass the link key to the input page (``?link=<key>``) so its websocket acts as the same client.
        """
        with self._lock:
            self._clients[client_id] = self._clients.get(client_id, 0) + 1
            if client_id not in self._link_of:
                key = secrets.token_urlsafe(18)
                self._link_of[client_id] = key
                self._links[key] = client_id
            if self._driver is None and self.auto_driver and self._token_digest is None:
                self._set_driver(client_id)
            return self._link_of[client_id]

    def disconnect(self, client_id: ClientId) -> None:
        """One connection of ``client_id`` closed. A driver's streams reset at once; its last one ends driving."""
        with self._lock:
            n = self._clients.get(client_id)
            if n is None:
                return
            if client_id == self._driver:
                self.counters["driver_disconnects"] += 1
                for s in self._streams.values():
                    if s is not self._streams["spacemouse"]:
                        s.reset()
                self._sliders = np.zeros(6)
                self._beat = None
                self._beats.clear()
                self._closed_at[client_id] = self.clock()
            for key in [k for k in self._prev_stop if k[0] == client_id]:
                del self._prev_stop[key]
            if n <= 1:
                del self._clients[client_id]
                key = self._link_of.pop(client_id, None)
                if key is not None:
                    self._links.pop(key, None)
                self._token_per_client.forget(client_id)
                self._page.pop(client_id, None)
                self._closed_at.pop(client_id, None)
                self._refused_until.pop(client_id, None)
                tk = self._takeover
                if client_id == self._driver:
                    self._driver = None
                    self._epoch += 1
                    self._disarm_all()
                    if tk is not None and tk.driver == client_id:  # the driver left: the requester drives now
                        self._complete_takeover("driver_left")
                elif tk is not None and tk.requester == client_id:
                    self._end_takeover("requester_left")
            else:
                self._clients[client_id] = n - 1
        self._run_events()

    def client_for_link(self, key: str | None) -> ClientId | None:
        """The client id a link key belongs to (None if unknown)."""
        if not isinstance(key, str):
            return None
        with self._lock:
            return self._links.get(key)

    def clients(self) -> list[ClientId]:
        with self._lock:
            return list(self._clients)

    @property
    def driver(self) -> ClientId | None:
        """The driving client (a pending takeover past its deadline is completed first)."""
        with self._lock:
            self._resolve_takeover(self.clock())
            d = self._driver
        self._run_events()
        return d

    def is_driver(self, client_id: ClientId) -> bool:
        return client_id is not None and self.driver == client_id

    def _is_driver(self, client_id: ClientId) -> bool:  # under the lock, as it stands
        return self._driver is not None and client_id == self._driver

    def role(self, client_id: ClientId) -> str:
        """``"driver"`` or ``"viewer"``."""
        return "driver" if self.is_driver(client_id) else "viewer"

    def take_control(self, client_id: ClientId, token: str | None = None) -> bool:
        """Make ``client_id`` the driver at once (no etiquette: nobody driving, tests, scripted use; the console's
        *Take control* uses :meth:`request_control`). Needs the token when one is configured; the client must be
        connected.

        Returns True on success (also when already driving). The previous driver becomes a viewer; every stream is
        reset so the new driver has to press the deadman afresh; a pending takeover request is superseded.
        """
        with self._lock:
            if client_id in self._clients and self._driver == client_id:
                return True
            if self._token_allowed(client_id, token) is not None:
                return False
            if self._driver is not None:
                self.counters["takeovers"] += 1
            self._set_driver(client_id)
        self._run_events()
        return True

    def _token_allowed(self, client_id: ClientId, token: str | None) -> str | None:
        """None when ``client_id`` may take control with ``token``, else the refusal (counted)."""
        if client_id not in self._clients:
            self.counters["take_control_denied_unknown"] += 1
            return "unknown client"
        if self._token_digest is not None:
            now = self.clock()
            if not (self._token_per_client.allow(client_id, now) and self._token_total.allow(now)):
                self.counters["take_control_rate_limited"] += 1
                return "too many attempts"
        if not self.check_token(token):
            self.counters["take_control_denied_token"] += 1
            return "wrong or missing token"
        return None

    def request_control(self, client_id: ClientId, token: str | None = None, now: float | None = None) -> str:
        """Ask to drive, with the takeover etiquette of the module docstring.

        Returns ``"driving"`` (nobody drove, or ``client_id`` already drives: it drives now), ``"pending"``
        (the driver is asked; ``client_id`` drives at :attr:`TakeoverRequest.deadline_s` unless the driver keeps
        control) or ``"refused: <why>"`` (unknown client, token, rate limit, another takeover pending, refused
        less than ``refusal_holdoff_s`` ago).
        """
        with self._lock:
            now = self.clock() if now is None else float(now)
            self._resolve_takeover(now)
            if client_id in self._clients and self._driver == client_id:
                result = "driving"
            elif (tk := self._takeover) is not None and tk.requester == client_id:
                result = "pending"
            elif (why := self._token_allowed(client_id, token)) is not None:
                result = f"refused: {why}"
            elif self._driver is None:
                self._set_driver(client_id)
                result = "driving"
            elif self._takeover is not None:
                self.counters["takeover_busy"] += 1
                result = "refused: another takeover is pending"
            elif now < self._refused_until.get(client_id, float("-inf")):
                self.counters["takeover_cooldown"] += 1
                result = (f"refused: the driver kept control "
                          f"(ask again in {self._refused_until[client_id] - now:.1f} s)")
            else:
                self._takeover = TakeoverRequest(client_id, self._driver, now, now + self.takeover_grace_s)
                self.counters["takeover_requests"] += 1
                self._events.append(("request", self._driver, client_id))
                result = "pending"
        self._run_events()
        return result

    def keep_control(self, client_id: ClientId, now: float | None = None) -> bool:
        """The driver refuses the pending takeover (before its deadline): it keeps driving, the requester is
        refused and may not ask again for ``refusal_holdoff_s``. False when ``client_id`` is not the driver
        asked or nothing is pending (any more)."""
        with self._lock:
            now = self.clock() if now is None else float(now)
            self._resolve_takeover(now)
            tk = self._takeover
            if tk is None or tk.driver != client_id or self._driver != client_id:
                return False
            self._refused_until[tk.requester] = now + self.refusal_holdoff_s
            self.counters["takeovers_refused"] += 1
            self._end_takeover("refused")
        self._run_events()
        return True

    @property
    def takeover(self) -> TakeoverRequest | None:
        """The pending takeover request, if any (resolved against the clock first)."""
        with self._lock:
            self._resolve_takeover(self.clock())
            tk = self._takeover
        self._run_events()
        return tk

    def _resolve_takeover(self, now: float) -> None:
        tk = self._takeover
        if tk is not None and now >= tk.deadline_s:
            self._complete_takeover("timeout")

    def _complete_takeover(self, outcome: str) -> None:
        tk = self._takeover
        self._takeover = None
        if tk is None or tk.requester not in self._clients:
            return
        self.counters["takeovers"] += 1
        self._set_driver(tk.requester)
        self._events.append(("resolved", tk.driver, tk.requester, outcome))

    def _end_takeover(self, outcome: str) -> None:
        tk, self._takeover = self._takeover, None
        if tk is not None:
            self._events.append(("resolved", tk.driver, tk.requester, outcome))

    def _run_events(self) -> None:
        """Run the takeover callbacks queued under the lock (never while holding it)."""
        if not self._events:
            return
        with self._lock:
            events, self._events = self._events, []
        for ev in events:
            cb = self.on_takeover_request if ev[0] == "request" else self.on_takeover_resolved
            if cb is None:
                continue
            try:
                cb(*ev[1:])
            except Exception as exc:  # a notification failing must never break arbitration
                self.counters["callback_errors"] += 1
                self.last_callback_error = f"{type(exc).__name__}: {exc}"

    def release_control(self, client_id: ClientId) -> bool:
        """The driver gives up driving (twist zero, no driver; a pending takeover's requester drives at once).
        False if ``client_id`` was not the driver."""
        with self._lock:
            self._resolve_takeover(self.clock())
            if not self._is_driver(client_id):
                result = False
            else:
                tk = self._takeover
                if tk is not None and tk.driver == client_id:
                    self._complete_takeover("released")
                else:
                    self._driver = None
                    self._epoch += 1
                    self._disarm_all()
                    for s in self._streams.values():
                        s.reset()
                result = True
        self._run_events()
        return result

    def _set_driver(self, client_id: ClientId) -> None:
        if self._takeover is not None:  # a forced take (take_control) or the completion itself
            self._end_takeover("superseded")
        self._driver = client_id
        self._epoch += 1
        self._beat = None
        self._beats.clear()
        self._closed_at.pop(client_id, None)
        self._sliders_lost = False
        for s in self._streams.values():
            if s is self._streams["spacemouse"]:
                s.watchdog.disarm()  # the device stays, but its button must be re-pressed
            else:
                s.reset()
        self._sliders = np.zeros(6)
        self.counters["driver_changes"] += 1

    def _disarm_all(self) -> None:
        for s in self._streams.values():
            s.watchdog.disarm()
        self._sliders = np.zeros(6)

    # ----------------------------------------------------------------------------------------- sources

    @property
    def active_source(self) -> str:
        with self._lock:
            return self._source

    def set_active_source(self, source: str, client_id: ClientId | None = None) -> bool:
        """Choose the active source. With ``client_id`` given, only the driver may change it.

        Changing source disarms every stream and zeroes the sliders. Returns False when refused.
        """
        if source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
        with self._lock:
            if client_id is not None and not self._is_driver(client_id):
                self.counters["select_source_denied"] += 1
                return False
            if source != self._source:
                self._source = source
                self._disarm_all()
            return True

    @property
    def frame(self) -> str:
        with self._lock:
            return self._frame

    def set_frame(self, frame: str, client_id: ClientId | None = None) -> bool:
        """Set ``"world"`` or ``"tool"``; with ``client_id`` only the driver may."""
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
        with self._lock:
            if client_id is not None and not self._is_driver(client_id):
                return False
            self._frame = frame
            return True

    # ----------------------------------------------------------------------------------------- posting

    def stop(self, client_id: ClientId | None = None) -> None:
        """Latch a stop (anyone may stop; ``client_id`` is only recorded). See the module docstring."""
        with self._lock:
            self._stopped = True
            self._disarm_all()
            self.counters["stops"] += 1

    def post(self, source: str, client_id: ClientId | None, command: TwistCommand, now: float | None = None) -> bool:
        """Post one mapped sample of a streaming source, received now (server clock [s], default ``clock()``).

        Returns True when it was taken as the driver's input. Viewers' samples are ignored (but their stop
        presses still stop). ``client_id`` is ignored for ``"spacemouse"`` (a server-side device).
        """
        if source not in STREAM_SOURCES:
            raise ValueError(f"source must be one of {STREAM_SOURCES}, got {source!r}")
        tw = _finite_fraction(command.twist_fraction)
        with self._lock:
            now = self.clock() if now is None else float(now)
            if tw is None:
                self.counters["posts_non_finite"] += 1
                return False
            if source != "spacemouse" and client_id not in self._clients:
                self.counters["posts_unknown_client"] += 1
                return False
            # Stop edges count from anyone connected (stopping is always safe).
            key = (client_id if source != "spacemouse" else None, source)
            if command.stop and not self._prev_stop.get(key, False):
                self.stop(client_id)
            self._prev_stop[key] = bool(command.stop)
            if source != "spacemouse" and not self._is_driver(client_id):
                self.counters["posts_from_viewer"] += 1
                return False
            st = self._streams[source]
            st.watchdog.feed(deadman=command.deadman, now=now)
            st.receipts.append(now)
            st.command = TwistCommand(tw, bool(command.deadman), bool(command.toggle_frame), bool(command.stop))
            if command.toggle_frame and not st.prev_toggle and source == self._source \
                    and (source != "spacemouse" or self._driver is not None):
                self._frame = "tool" if self._frame == "world" else "world"
                self.counters["frame_toggles"] += 1
            st.prev_toggle = bool(command.toggle_frame)
            if self._stopped and source == self._source and st.watchdog.armed:
                self._stopped = False  # released and re-pressed the deadman since the stop
            self.counters[f"posts_{source}"] += 1
            return True

    def post_gamepad(self, client_id: ClientId, command: TwistCommand, now: float | None = None,
                     info: dict | None = None) -> bool:
        """A mapped gamepad sample from ``client_id``; ``info`` (e.g. pad id) is kept for display."""
        ok = self.post("gamepad", client_id, command, now)
        if ok and info is not None:
            with self._lock:
                self._streams["gamepad"].info = dict(info)
        return ok

    def post_keyboard(self, client_id: ClientId, command: TwistCommand, now: float | None = None) -> bool:
        """A mapped keyboard sample (held keys) from ``client_id``."""
        return self.post("keyboard", client_id, command, now)

    def post_spacemouse(self, command: TwistCommand, now: float | None = None) -> bool:
        """A mapped SpaceMouse sample from the server-side device."""
        return self.post("spacemouse", None, command, now)

    def heartbeat(self, client_id: ClientId, now: float | None = None) -> bool:
        """The page of ``client_id`` is alive at ``now`` (server clock [s] at receipt). Only the driver's count
        (True); a gap longer than ``slider_timeout_s`` since the previous one marks the sliders lost."""
        with self._lock:
            now = self.clock() if now is None else float(now)
            if not self._is_driver(client_id):
                self.counters["heartbeats_from_viewer"] += 1
                return False
            self._check_slider_liveness(now)
            self._beat = now
            self._beats.append(now)
            self.counters["heartbeats"] += 1
            return True

    def page_state(self, client_id: ClientId, hidden: bool, focused: bool, gamepad: bool,
                   now: float | None = None) -> None:
        """What the input page of ``client_id`` reports on every change: the page is ``hidden``
        (``document.hidden``), has the keyboard ``focused`` (``document.hasFocus()``), sees a ``gamepad``.
        Used only to say why input is lost (:attr:`ArbiterOutput.lost_reason`)."""
        with self._lock:
            if client_id not in self._clients:
                return
            self._page[client_id] = {"hidden": bool(hidden), "focused": bool(focused), "gamepad": bool(gamepad),
                                     "t": self.clock() if now is None else float(now)}

    def _lost_reason(self, src: str, last: float | None, now: float) -> str:
        """Why the driver's active source has no live input (see :attr:`ArbiterOutput.lost_reason`)."""
        page = self._page.get(self._driver, {})
        closed = self._closed_at.get(self._driver)
        why = []
        if src == "spacemouse":
            why.append("the SpaceMouse on the server sends nothing")
        elif closed is not None and (last is None or closed >= last):
            why.append("the input page's socket closed")
        elif page.get("hidden"):
            why.append("the input page is hidden (another tab, minimised)")
        elif src == "keyboard" and page and not page.get("focused"):
            why.append("the input page lost the keyboard focus (click into it)")
        elif src == "gamepad" and page and not page.get("gamepad"):
            why.append("the input page sees no gamepad (press a button on it)")
        why.append("no messages yet" if last is None else f"no messages for {(now - last) * 1000:.0f} ms")
        return " · ".join(why)

    def _slider_alive(self, now: float) -> bool:
        return self.slider_timeout_s is None or (self._beat is not None and now - self._beat <= self.slider_timeout_s)

    def _check_slider_liveness(self, now: float) -> None:
        if self.slider_timeout_s is not None and self._beat is not None and not self._slider_alive(now):
            if not self._sliders_lost:
                self.counters["slider_losses"] += 1
            self._sliders_lost = True
            self._sliders = np.zeros(6)

    def post_sliders(self, client_id: ClientId, twist_fraction) -> bool:
        """Latch the panel sliders' twist (6,) in [-1, 1] from ``client_id``; only the driver's count.

        Non-finite values are refused (returns False). Clears a latched stop when sliders are active, and
        re-arms the sliders after a heartbeat loss when the heartbeat is alive again.
        """
        tw = _finite_fraction(twist_fraction)
        with self._lock:
            if tw is None:
                self.counters["posts_non_finite"] += 1
                return False
            if not self._is_driver(client_id):
                self.counters["posts_from_viewer"] += 1
                return False
            now = self.clock()
            self._check_slider_liveness(now)
            self._sliders = tw
            if self._sliders_lost and self._beat is not None and self._slider_alive(now):
                self._sliders_lost = False
            if self._source == "sliders":
                self._stopped = False
            self.counters["posts_sliders"] += 1
            return True

    # ----------------------------------------------------------------------------------------- reading

    def watchdog(self, source: str) -> InputWatchdog:
        """The watchdog of a streaming source (read-only use: display, tests)."""
        return self._streams[source].watchdog

    def current(self, now: float | None = None) -> ArbiterOutput:
        """The twist the control loop may use at ``now`` (server clock [s], same clock as ``self.clock``)."""
        with self._lock:
            now = self.clock() if now is None else float(now)
            self._resolve_takeover(now)
            out = self._current(now)
        self._run_events()
        return out

    def _current(self, now: float) -> ArbiterOutput:
        src = self._source
        zero = np.zeros(6)
        if src == "sliders":
            self._check_slider_liveness(now)
            alive, deadman, last = self._slider_alive(now), True, self._beat
            rate = _rate(self._beats, now)
            needs = 0.0 if self.slider_timeout_s is None else 1.0 / self.slider_timeout_s
        else:
            wd = self._streams[src].watchdog
            alive, deadman, last = wd.alive(now), wd.deadman, wd.last_receipt_s
            rate, needs = _rate(self._streams[src].receipts, now), 1.0 / wd.timeout_s
        base = dict(source=src, frame=self._frame, driver=self._driver, input_alive=alive, deadman=deadman,
                    last_receipt_s=last, driver_epoch=self._epoch, rate_hz=rate, needs_hz=needs,
                    takeover=self._takeover)

        def out(status: str, twist: np.ndarray | None = None) -> ArbiterOutput:
            lost = self._lost_reason(src, last, now) if status in (INPUT_LOST, NO_INPUT) else None
            return ArbiterOutput(zero if twist is None else twist, status, moving=twist is not None,
                                 lost_reason=lost, **base)

        if self._driver is None:
            return out(NO_DRIVER)
        if self._stopped:
            return out(STOPPED)
        if src == "sliders":
            if self.slider_timeout_s is not None:
                if self._beat is None:
                    return out(NO_INPUT)
                if not alive:
                    return out(INPUT_LOST)
                if self._sliders_lost:
                    return out(REARM_SLIDERS)
            return out(DRIVING, self._sliders.copy())
        st = self._streams[src]
        state = st.watchdog.state(now)
        if state != OK:
            return out(state)
        return out(DRIVING, st.command.twist_fraction.copy())

    def current_twist_fraction(self, now: float | None = None) -> tuple[np.ndarray, str]:
        """``(twist_fraction (6,) in [-1, 1], status)`` at ``now`` - see :meth:`current`."""
        out = self.current(now)
        return out.twist_fraction, out.status

    def stats(self) -> dict:
        """Counters (posts per source, ignored viewer posts, denials, stops, ...) and the current roles."""
        with self._lock:
            return {"counters": dict(self.counters), "driver": self._driver, "driver_epoch": self._epoch,
                    "takeover": self._takeover,
                    "clients": list(self._clients),
                    "source": self._source, "frame": self._frame, "stopped": self._stopped,
                    "losses": {s: st.watchdog.losses for s, st in self._streams.items()}}


def input_status_line(out: ArbiterOutput, now: float | None = None) -> str:
    """One line for the console's status: the active source and its state, the measured stream rate against what
    the watchdog needs, why input is lost, a pending takeover. E.g. ``"keyboard: driving · 98 Hz (watchdog needs
    ≥ 10 Hz)"`` or ``"keyboard: input lost — the input page lost the keyboard focus (click into it) · no messages
    for 1250 ms · 0 Hz (watchdog needs ≥ 10 Hz)"``. ``now``: the arbiter's clock [s], for the takeover countdown."""
    text = f"{out.source}: {out.status}"
    if out.lost_reason:
        text += f" — {out.lost_reason}"
    if out.driver is not None and out.needs_hz > 0:
        what = "page heartbeat " if out.source == "sliders" else ""
        low = " — too slow" if out.rate_hz < out.needs_hz else ""
        text += f" · {what}{out.rate_hz:.0f} Hz (watchdog needs ≥ {out.needs_hz:.0f} Hz){low}"
    tk = out.takeover
    if tk is not None:
        left = f" in {tk.remaining_s(now):.1f} s" if now is not None else ""
        text += f" · takeover by {tk.requester} pending{left}"
    return text
