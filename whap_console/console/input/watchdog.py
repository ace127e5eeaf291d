"""Input watchdog: silence for more than ``timeout_s`` (server clock, at receipt) stops motion.

The watchdog never looks at sender timestamps: :meth:`InputWatchdog.feed` is called when a frame is *received*
and stamps it with the server's own monotonic clock (MoveIt Servo's stamp-based timeout lets an arm run on when
the sender's clock or the network misbehaves; this one cannot).

Deadman and re-arming (the documented choice)
---------------------------------------------
Motion is allowed only while all of these hold:

* the stream is *alive*: the last frame arrived at most ``timeout_s`` ago (``now - last_receipt <= timeout_s``);
* the latest frame has the deadman held;
* the watchdog is *armed*. Arming needs a deadman **press edge seen on the live stream**: a frame with the
  deadman released followed by a frame with it held, with no loss in between.

Consequences:

* at start, after input was lost (a gap longer than ``timeout_s``, detected from receipt times), after
  :meth:`disarm` (stop button, source or driver change): the operator must **release and re-press** the deadman.
  A deadman that was held through a network drop-out therefore does not restart the arm by itself when frames
  come back, and neither does a page that (re)connects with the deadman already held.
* Releasing the deadman stops motion immediately (the next frame) and pressing it again resumes it.

States (:meth:`InputWatchdog.state`): ``"no input"`` (never fed), ``"input lost"`` (silent longer than
``timeout_s``), ``"rearm deadman"`` (live, but waiting for a release/press edge), ``"deadman released"``,
``"ok"`` (motion allowed).
"""

from __future__ import annotations

import time
from collections.abc import Callable

NO_INPUT = "no input"
INPUT_LOST = "input lost"
REARM = "rearm deadman"
DEADMAN_RELEASED = "deadman released"
OK = "ok"


class InputWatchdog:
    """Liveness + deadman arming for one input stream. Not thread-safe by itself (the arbiter holds a lock).

    Args:
        timeout_s: longest allowed silence [s] (default 0.1 s = 100 ms).
        clock: monotonic clock returning seconds [s]; injectable for tests.
    """

    def __init__(self, timeout_s: float = 0.1, clock: Callable[[], float] = time.monotonic):
        if not timeout_s > 0:
            raise ValueError("timeout_s must be > 0")
        self.timeout_s = float(timeout_s)
        self.clock = clock
        self.last_receipt_s: float | None = None  #: server time [s] of the last frame
        self.deadman = False  #: deadman state of the last frame
        self.armed = False
        self._saw_release = False
        self.losses = 0  #: number of times input was declared lost (gap > timeout at the next frame)
        self.frames = 0

    def _now(self, now: float | None) -> float:
        return self.clock() if now is None else float(now)

    def feed(self, deadman: bool = False, now: float | None = None) -> None:
        """Record a frame received at ``now`` (server clock [s]; default ``clock()``) with its deadman state."""
        now = self._now(now)
        if self.last_receipt_s is not None and now - self.last_receipt_s > self.timeout_s:
            self.losses += 1
            self.disarm()
        self.last_receipt_s = now
        self.frames += 1
        deadman = bool(deadman)
        if not deadman:
            self._saw_release = True
            self.armed = False
        elif self._saw_release:
            self.armed = True
        self.deadman = deadman

    def alive(self, now: float | None = None) -> bool:
        """True when a frame arrived at most ``timeout_s`` before ``now`` (server clock [s])."""
        if self.last_receipt_s is None:
            return False
        return self._now(now) - self.last_receipt_s <= self.timeout_s

    def motion_allowed(self, now: float | None = None) -> bool:
        """Alive, armed and the deadman held in the latest frame."""
        return self.alive(now) and self.armed and self.deadman

    def disarm(self) -> None:
        """Require a fresh deadman release + press before motion (stop button, source/driver change, loss)."""
        self.armed = False
        self._saw_release = False

    def reset(self) -> None:
        """Forget everything (as if never fed)."""
        self.last_receipt_s = None
        self.deadman = False
        self.disarm()

    def lost_since_s(self) -> float | None:
        """Server time [s] at which the stream counts as lost (``last_receipt + timeout``), None if never fed."""
        return None if self.last_receipt_s is None else self.last_receipt_s + self.timeout_s

    def state(self, now: float | None = None) -> str:
        """One of ``"no input"``, ``"input lost"``, ``"rearm deadman"``, ``"deadman released"``, ``"ok"``."""
        if self.last_receipt_s is None:
            return NO_INPUT
        if not self.alive(now):
            return INPUT_LOST
        if not self.deadman:
            return DEADMAN_RELEASED
        if not self.armed:
            return REARM
        return OK
