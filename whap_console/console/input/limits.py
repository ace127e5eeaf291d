"""Rate limits for everything a browser (or a forged client) can send: token buckets on the server's clock.

Used by the input server (frames per connection, handshakes per address, token attempts), the input arbiter
(token attempts) and the console's GUI gate (viser GUI messages per client). A refused event costs one
clock read and a few float operations, so that a flood is dropped cheaply instead of being queued.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Hashable


class TokenBucket:
    """``rate`` events per second on average, bursts of up to ``burst`` (not thread-safe by itself).

    Args:
        rate: refill rate [1/s] (> 0).
        burst: bucket size (>= 1): how many events may come at once after a quiet period.
        clock: monotonic clock [s].
    """

    __slots__ = ("rate", "burst", "clock", "_level", "_t", "allowed", "refused")

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic):
        if not rate > 0 or not burst >= 1:
            raise ValueError(f"rate must be > 0 and burst >= 1, got {rate}, {burst}")
        self.rate = float(rate)
        self.burst = float(burst)
        self.clock = clock
        self._level = float(burst)
        self._t: float | None = None
        self.allowed = 0
        self.refused = 0

    def allow(self, now: float | None = None, cost: float = 1.0) -> bool:
        """Take ``cost`` from the bucket if it holds that much (True), else refuse (False)."""
        now = self.clock() if now is None else now
        if self._t is not None:
            self._level = min(self.burst, self._level + (now - self._t) * self.rate)
        self._t = now
        if self._level >= cost:
            self._level -= cost
            self.allowed += 1
            return True
        self.refused += 1
        return False


class KeyedLimiter:
    """One :class:`TokenBucket` per key (client, address), thread-safe, forgetting idle keys.

    Args:
        rate, burst: per key, see :class:`TokenBucket`.
        max_keys: keys kept at most (the oldest idle ones are dropped first).
    """

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic,
                 max_keys: int = 4096):
        self.rate, self.burst, self.clock = float(rate), float(burst), clock
        self.max_keys = int(max_keys)
        self._buckets: dict[Hashable, TokenBucket] = {}
        self._lock = threading.Lock()
        self.refused = 0

    def allow(self, key: Hashable, now: float | None = None) -> bool:
        now = self.clock() if now is None else now
        with self._lock:
            b = self._buckets.get(key)
            if b is None:
                if len(self._buckets) >= self.max_keys:
                    self._buckets.pop(next(iter(self._buckets)))
                b = self._buckets[key] = TokenBucket(self.rate, self.burst, self.clock)
            ok = b.allow(now)
            if not ok:
                self.refused += 1
            return ok

    def forget(self, key: Hashable) -> None:
        with self._lock:
            self._buckets.pop(key, None)
