"""Validation of incoming websocket frames from the input page.

Every frame is one JSON object (a text frame, at most :data:`MAX_FRAME_BYTES` UTF-8 bytes). Anything else is
rejected with :class:`InputRejected` carrying a reason code from :data:`REASONS`; nothing invalid is ever
passed on. Accepted frame types (extra fields are rejected too)::

    {"type": "hello",          "token": str | null}
    {"type": "gamepad",        "seq": int, "id": str, "axes": [num, ... <= 16], "buttons": [num, ... <= 32],
                               "mapping": str (optional, the W3C Gamepad.mapping, "standard" or "")}
    {"type": "keyboard",       "keys": [str, ... <= 32], "seq": int (optional)}
    {"type": "take_control",   "token": str | null (optional)}
    {"type": "release_control"}
    {"type": "select_source",  "source": "sliders" | "gamepad" | "keyboard" | "spacemouse"}
    {"type": "stop"}
    {"type": "heartbeat",      "seq": int (optional)}     the page is alive (>= 20 Hz, slider liveness)
    {"type": "page",           "hidden": bool, "focused": bool, "gamepad": bool}   the page's state, on change
                                                           (to say why input is lost)

Ranges: every axis in ``[-1, 1]``, every button value in ``[0, 1]``, all finite (``NaN``/``Infinity`` literals
and overflowing numbers such as ``1e999`` are rejected); ``seq`` in ``[0, 2**53]``; key strings are
``KeyboardEvent.code`` values (ASCII letters/digits, 1..24 chars); ``id`` printable, <= 128 chars; tokens
<= 256 chars. Booleans are not numbers here (``true`` is a wrong type for an axis).

Sender timestamps are deliberately not part of the schema: liveness is judged by the server's clock at receipt.
"""

from __future__ import annotations

import json
import math
import threading
from collections import Counter
from dataclasses import dataclass
from typing import Any

from whap_console.core.errors import WhapError

MAX_FRAME_BYTES = 4096
MAX_AXES = 16
MAX_BUTTONS = 32
MAX_KEYS = 32
MAX_ID_CHARS = 128
MAX_TOKEN_CHARS = 256
MAX_SEQ = 2**53

SOURCES = ("sliders", "gamepad", "keyboard", "spacemouse")

#: Every reason code :class:`InputRejected` can carry.
REASONS = (
    "binary",           # a binary websocket frame (only text JSON is accepted)
    "not_text",         # not str at all (internal misuse)
    "oversize",         # more than MAX_FRAME_BYTES bytes
    "not_json",         # not parseable JSON (also pathological nesting)
    "non_finite",       # NaN / Infinity / -Infinity literal or a number overflowing to inf
    "not_object",       # valid JSON but not an object
    "duplicate_field",  # the same key twice in one object
    "unknown_type",     # "type" missing or not one of the types above
    "missing_field",
    "unknown_field",
    "wrong_type",
    "out_of_range",
    "too_many",         # more axes / buttons / keys than allowed
)


class InputRejected(WhapError):
    """A frame was rejected. ``reason`` is one of :data:`REASONS`; ``detail`` is human-readable."""

    def __init__(self, reason: str, detail: str = ""):
        assert reason in REASONS, reason
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclass(frozen=True)
class HelloFrame:
    token: str | None


@dataclass(frozen=True)
class GamepadFrame:
    """One gamepad sample: ``axes`` each in [-1, 1], ``buttons`` each in [0, 1] (W3C Gamepad values)."""

    seq: int
    id: str
    axes: tuple[float, ...]
    buttons: tuple[float, ...]
    mapping: str = ""


@dataclass(frozen=True)
class KeyboardFrame:
    """The set of held keys (``KeyboardEvent.code`` strings)."""

    keys: tuple[str, ...]
    seq: int | None = None


@dataclass(frozen=True)
class TakeControlFrame:
    token: str | None = None


@dataclass(frozen=True)
class ReleaseControlFrame:
    pass


@dataclass(frozen=True)
class SelectSourceFrame:
    source: str


@dataclass(frozen=True)
class StopFrame:
    pass


@dataclass(frozen=True)
class HeartbeatFrame:
    """The page's JavaScript is running (sent at >= 20 Hz whatever the devices do)."""

    seq: int | None = None


@dataclass(frozen=True)
class PageStateFrame:
    """The input page's state: ``document.hidden``, ``document.hasFocus()``, a gamepad connected."""

    hidden: bool
    focused: bool
    gamepad: bool


Frame = (HelloFrame | GamepadFrame | KeyboardFrame | TakeControlFrame | ReleaseControlFrame | SelectSourceFrame
         | StopFrame | HeartbeatFrame | PageStateFrame)


class _NonFinite(Exception):
    pass


class _Duplicate(Exception):
    pass


def _parse_constant(name: str) -> Any:
    raise _NonFinite(name)


def _parse_float(s: str) -> float:
    v = float(s)
    if not math.isfinite(v):
        raise _NonFinite(s)
    return v


def _pairs(pairs: list[tuple[str, Any]]) -> dict:
    d: dict = {}
    for k, v in pairs:
        if k in d:
            raise _Duplicate(k)
        d[k] = v
    return d


_DECODER = json.JSONDecoder(parse_constant=_parse_constant, parse_float=_parse_float, object_pairs_hook=_pairs)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _num_list(obj: dict, key: str, lo: float, hi: float, max_n: int) -> tuple[float, ...]:
    v = obj[key]
    if not isinstance(v, list):
        raise InputRejected("wrong_type", f"{key} must be an array")
    if len(v) > max_n:
        raise InputRejected("too_many", f"{key} has {len(v)} entries (max {max_n})")
    out = []
    for i, x in enumerate(v):
        if not _is_num(x):
            raise InputRejected("wrong_type", f"{key}[{i}] must be a number")
        try:
            x = float(x)
        except OverflowError:  # an integer literal too large for a float
            raise InputRejected("non_finite", f"{key}[{i}] overflows") from None
        if not math.isfinite(x):
            raise InputRejected("non_finite", f"{key}[{i}]")
        if not lo <= x <= hi:
            raise InputRejected("out_of_range", f"{key}[{i}] = {x!r} not in [{lo}, {hi}]")
        out.append(x)
    return tuple(out)


def _string(obj: dict, key: str, max_chars: int, nullable: bool = False) -> str | None:
    v = obj[key]
    if v is None and nullable:
        return None
    if not isinstance(v, str):
        raise InputRejected("wrong_type", f"{key} must be a string" + (" or null" if nullable else ""))
    if len(v) > max_chars:
        raise InputRejected("out_of_range", f"{key} longer than {max_chars} characters")
    if not v.isprintable():  # also rejects lone surrogates and control characters
        raise InputRejected("wrong_type", f"{key} has non-printable characters")
    return v


def _seq(obj: dict) -> int:
    v = obj["seq"]
    if not isinstance(v, int) or isinstance(v, bool):
        raise InputRejected("wrong_type", "seq must be an integer")
    if not 0 <= v <= MAX_SEQ:
        raise InputRejected("out_of_range", "seq")
    return v


def _valid_code(s: str) -> bool:
    return 1 <= len(s) <= 24 and s.isascii() and s.isalnum()


_FIELDS: dict[str, tuple[frozenset, frozenset]] = {  # type -> (required, optional) besides "type"
    "hello": (frozenset(), frozenset({"token"})),
    "gamepad": (frozenset({"seq", "id", "axes", "buttons"}), frozenset({"mapping"})),
    "keyboard": (frozenset({"keys"}), frozenset({"seq"})),
    "take_control": (frozenset(), frozenset({"token"})),
    "release_control": (frozenset(), frozenset()),
    "select_source": (frozenset({"source"}), frozenset()),
    "stop": (frozenset(), frozenset()),
    "heartbeat": (frozenset(), frozenset({"seq"})),
    "page": (frozenset({"hidden", "focused", "gamepad"}), frozenset()),
}


def parse_frame(data: Any, max_bytes: int = MAX_FRAME_BYTES) -> Frame:
    """Validate one websocket message and return a typed frame.

    Args:
        data: the message as received: ``str`` for a text frame, ``bytes`` for a binary one.
        max_bytes: largest accepted frame, UTF-8 bytes.

    Raises:
        InputRejected: for anything not matching the schema above; never any other exception.
    """
    if isinstance(data, (bytes, bytearray, memoryview)):
        raise InputRejected("binary", "binary frames are not accepted")
    if not isinstance(data, str):
        raise InputRejected("not_text", type(data).__name__)
    if len(data) > max_bytes or len(data.encode("utf-8", "surrogatepass")) > max_bytes:
        raise InputRejected("oversize", f"more than {max_bytes} bytes")
    try:
        obj = _DECODER.decode(data)
    except _NonFinite as e:
        raise InputRejected("non_finite", str(e)) from None
    except _Duplicate as e:
        raise InputRejected("duplicate_field", str(e)[:40]) from None
    except (ValueError, RecursionError, TypeError, OverflowError, MemoryError) as e:
        raise InputRejected("not_json", type(e).__name__) from None
    if not isinstance(obj, dict):
        raise InputRejected("not_object", type(obj).__name__)
    t = obj.get("type")
    if not isinstance(t, str) or t not in _FIELDS:
        raise InputRejected("unknown_type", repr(t)[:40])
    required, optional = _FIELDS[t]
    for k in obj:
        if k != "type" and k not in required and k not in optional:
            raise InputRejected("unknown_field", repr(k)[:40])
    for k in required:
        if k not in obj:
            raise InputRejected("missing_field", k)

    if t == "gamepad":
        return GamepadFrame(
            seq=_seq(obj),
            id=_string(obj, "id", MAX_ID_CHARS),
            axes=_num_list(obj, "axes", -1.0, 1.0, MAX_AXES),
            buttons=_num_list(obj, "buttons", 0.0, 1.0, MAX_BUTTONS),
            mapping=_string(obj, "mapping", 32) if "mapping" in obj else "",
        )
    if t == "keyboard":
        keys = obj["keys"]
        if not isinstance(keys, list):
            raise InputRejected("wrong_type", "keys must be an array")
        if len(keys) > MAX_KEYS:
            raise InputRejected("too_many", f"keys has {len(keys)} entries (max {MAX_KEYS})")
        for i, k in enumerate(keys):
            if not isinstance(k, str) or not _valid_code(k):
                raise InputRejected("wrong_type", f"keys[{i}] must be a KeyboardEvent.code string")
        return KeyboardFrame(keys=tuple(dict.fromkeys(keys)), seq=_seq(obj) if "seq" in obj else None)
    if t == "hello":
        return HelloFrame(token=_string(obj, "token", MAX_TOKEN_CHARS, nullable=True) if "token" in obj else None)
    if t == "take_control":
        return TakeControlFrame(
            token=_string(obj, "token", MAX_TOKEN_CHARS, nullable=True) if "token" in obj else None)
    if t == "select_source":
        s = obj["source"]
        if not isinstance(s, str):
            raise InputRejected("wrong_type", "source must be a string")
        if s not in SOURCES:
            raise InputRejected("out_of_range", f"source must be one of {', '.join(SOURCES)}")
        return SelectSourceFrame(source=s)
    if t == "release_control":
        return ReleaseControlFrame()
    if t == "heartbeat":
        return HeartbeatFrame(seq=_seq(obj) if "seq" in obj else None)
    if t == "page":
        for k in ("hidden", "focused", "gamepad"):
            if not isinstance(obj[k], bool):
                raise InputRejected("wrong_type", f"{k} must be true or false")
        return PageStateFrame(hidden=obj["hidden"], focused=obj["focused"], gamepad=obj["gamepad"])
    return StopFrame()


class FrameValidator:
    """:func:`parse_frame` plus thread-safe counters of accepted frames and rejections by reason."""

    def __init__(self, max_bytes: int = MAX_FRAME_BYTES):
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._accepted = 0
        self._rejected: Counter[str] = Counter()

    def parse(self, data: Any) -> Frame:
        """Validate and count. Raises :class:`InputRejected` (counted under its reason)."""
        try:
            frame = parse_frame(data, self.max_bytes)
        except InputRejected as e:
            self.count_rejection(e.reason)
            raise
        with self._lock:
            self._accepted += 1
        return frame

    def count_rejection(self, reason: str) -> None:
        """Count a rejection decided outside :func:`parse_frame` (e.g. a frame too large for the transport)."""
        with self._lock:
            self._rejected[reason] += 1

    @property
    def accepted(self) -> int:
        with self._lock:
            return self._accepted

    def rejected(self) -> dict[str, int]:
        """Rejections so far, ``{reason: count}``."""
        with self._lock:
            return dict(self._rejected)

    @property
    def rejected_total(self) -> int:
        with self._lock:
            return sum(self._rejected.values())
