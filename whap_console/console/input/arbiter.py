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

Thread safety: every public method takes one re-entrant lock; the websocket thread posts, the control loop reads.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections import Counter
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


class _Stream:
    """State of one streaming source (the driver's latest command, its watchdog, edge memory)."""

    def __init__(self, timeout_s: float, clock: Callable[[], float]):
        self.watchdog = InputWatchdog(timeout_s, clock)
        self.command = TwistCommand.zero()
        self.prev_toggle = False
        self.info: dict = {}

    def reset(self) -> None:
        self.watchdog.reset()
        self.command = TwistCommand.zero()
        self.prev_toggle = False
        self.info = {}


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
    """

    def __init__(self, token: str | None = None, timeout_s: float = 0.1, clock: Callable[[], float] = time.monotonic,
                 active_source: str = "sliders", auto_driver: bool = False, slider_timeout_s: float | None = None,
                 token_rate: tuple[float, float] = (2.0, 5.0), token_rate_total: tuple[float, float] = (10.0, 20.0)):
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
            for key in [k for k in self._prev_stop if k[0] == client_id]:
                del self._prev_stop[key]
            if n <= 1:
                del self._clients[client_id]
                key = self._link_of.pop(client_id, None)
                if key is not None:
                    self._links.pop(key, None)
                self._token_per_client.forget(client_id)
                if client_id == self._driver:
                    self._driver = None
                    self._epoch += 1
                    self._disarm_all()
            else:
                self._clients[client_id] = n - 1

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
        with self._lock:
            return self._driver

    def is_driver(self, client_id: ClientId) -> bool:
        with self._lock:
            return self._driver is not None and client_id == self._driver

    def role(self, client_id: ClientId) -> str:
        """``"driver"`` or ``"viewer"``."""
        return "driver" if self.is_driver(client_id) else "viewer"

    def take_control(self, client_id: ClientId, token: str | None = None) -> bool:
        """Make ``client_id`` the driver. Needs the token when one is configured; the client must be connected.

        Returns True on success (also when already driving). The previous driver becomes a viewer; every stream is
        reset so the new driver has to press the deadman afresh.
        """
        with self._lock:
            if client_id not in self._clients:
                self.counters["take_control_denied_unknown"] += 1
                return False
            if self._driver == client_id:
                return True
            if self._token_digest is not None:
                now = self.clock()
                if not (self._token_per_client.allow(client_id, now) and self._token_total.allow(now)):
                    self.counters["take_control_rate_limited"] += 1
                    return False
            if not self.check_token(token):
                self.counters["take_control_denied_token"] += 1
                return False
            if self._driver == client_id:
                return True
            if self._driver is not None:
                self.counters["takeovers"] += 1
            self._set_driver(client_id)
            return True

    def release_control(self, client_id: ClientId) -> bool:
        """The driver gives up driving (twist zero, no driver). False if ``client_id`` was not the driver."""
        with self._lock:
            if not self.is_driver(client_id):
                return False
            self._driver = None
            self._epoch += 1
            self._disarm_all()
            for s in self._streams.values():
                s.reset()
            return True

    def _set_driver(self, client_id: ClientId) -> None:
        self._driver = client_id
        self._epoch += 1
        self._beat = None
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
            if client_id is not None and not self.is_driver(client_id):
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
            if client_id is not None and not self.is_driver(client_id):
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
            if source != "spacemouse" and not self.is_driver(client_id):
                self.counters["posts_from_viewer"] += 1
                return False
            st = self._streams[source]
            st.watchdog.feed(deadman=command.deadman, now=now)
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
            if not self.is_driver(client_id):
                self.counters["heartbeats_from_viewer"] += 1
                return False
            self._check_slider_liveness(now)
            self._beat = now
            self.counters["heartbeats"] += 1
            return True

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
            if not self.is_driver(client_id):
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
            src = self._source
            zero = np.zeros(6)
            if src == "sliders":
                self._check_slider_liveness(now)
                alive, deadman, last = self._slider_alive(now), True, self._beat
            else:
                wd = self._streams[src].watchdog
                alive, deadman, last = wd.alive(now), wd.deadman, wd.last_receipt_s
            base = dict(source=src, frame=self._frame, driver=self._driver, input_alive=alive, deadman=deadman,
                        last_receipt_s=last, driver_epoch=self._epoch)
            if self._driver is None:
                return ArbiterOutput(zero, NO_DRIVER, moving=False, **base)
            if self._stopped:
                return ArbiterOutput(zero, STOPPED, moving=False, **base)
            if src == "sliders":
                if self.slider_timeout_s is not None:
                    if self._beat is None:
                        return ArbiterOutput(zero, NO_INPUT, moving=False, **base)
                    if not alive:
                        return ArbiterOutput(zero, INPUT_LOST, moving=False, **base)
                    if self._sliders_lost:
                        return ArbiterOutput(zero, REARM_SLIDERS, moving=False, **base)
                return ArbiterOutput(self._sliders.copy(), DRIVING, moving=True, **base)
            st = self._streams[src]
            state = st.watchdog.state(now)
            if state != OK:
                return ArbiterOutput(zero, state, moving=False, **base)
            return ArbiterOutput(st.command.twist_fraction.copy(), DRIVING, moving=True, **base)

    def current_twist_fraction(self, now: float | None = None) -> tuple[np.ndarray, str]:
        """``(twist_fraction (6,) in [-1, 1], status)`` at ``now`` - see :meth:`current`."""
        out = self.current(now)
        return out.twist_fraction, out.status

    def stats(self) -> dict:
        """Counters (posts per source, ignored viewer posts, denials, stops, ...) and the current roles."""
        with self._lock:
            return {"counters": dict(self.counters), "driver": self._driver, "driver_epoch": self._epoch,
                    "clients": list(self._clients),
                    "source": self._source, "frame": self._frame, "stopped": self._stopped,
                    "losses": {s: st.watchdog.losses for s, st in self._streams.items()}}
