"""Gamepad and keyboard mappings: raw device state -> a normalised twist command.

A mapping turns one sample of a device into a :class:`TwistCommand`: the six twist components
``(vx, vy, vz, wx, wy, wz)`` as *fractions* of the console's maximum speeds (each in ``[-1, 1]``;
the console scales them to [m/s] and [rad/s]), plus the deadman, frame-toggle and stop buttons.

Mappings are plain TOML; the shipped default (``assets/input/gamepad_default.toml``) documents the
schema, the W3C "standard" gamepad layout and the default bindings. Both mappings are stateless:
edge detection (frame toggle, stop) and the deadman/watchdog logic live in :mod:`.arbiter` and
:mod:`.watchdog`.

Shaping of one component (``x`` raw value in ``[-1, 1]``)::

    dead zone:  |x| < d           -> 0
                otherwise         -> sign(x) * (|x| - d) / (1 - d)      (continuous at |x| = d)
    expo:       y = (1 - e) * x + e * x**3                               (e in [0, 1])
    output:     clip(sign * scale * y, -1, 1)
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from whap_console.core.errors import ConfigError
from whap_console.core.paths import ASSETS_DIR
from whap_console.core.toml_reader import TomlTable, read_toml, type_name
from whap_console.core.toml_reader import loads_toml as _loads_toml

#: Names of the six twist components, in the order of ``TwistCommand.twist_fraction``.
COMPONENTS: tuple[str, ...] = ("vx", "vy", "vz", "wx", "wy", "wz")

#: Highest axis / button index a mapping may reference (matches the websocket frame limits).
MAX_AXES = 16
MAX_BUTTONS = 32

DEFAULT_MAPPING_PATH: Path = ASSETS_DIR / "input" / "gamepad_default.toml"


@dataclass
class TwistCommand:
    """One mapped device sample.

    Attributes:
        twist_fraction: (6,) float array ``[vx, vy, vz, wx, wy, wz]``, each in ``[-1, 1]`` (fraction of the
            maximum linear [m/s] / angular [rad/s] speed). Not yet gated by the deadman: the arbiter does that.
        deadman: the enable button/key is held.
        toggle_frame: the world/tool toggle button/key is currently held (level, not edge).
        stop: the stop button/key is currently held (level, not edge).
    """

    twist_fraction: np.ndarray
    deadman: bool = False
    toggle_frame: bool = False
    stop: bool = False

    @staticmethod
    def zero() -> TwistCommand:
        """A command with zero twist and nothing held."""
        return TwistCommand(np.zeros(6))


# --------------------------------------------------------------------------------------------- helpers


def shape_value(x: float, dead_zone: float, expo: float) -> float:
    """Apply the dead zone then the expo curve to ``x`` in ``[-1, 1]``; returns a value in ``[-1, 1]``.

    Non-finite input gives 0 (validation should have rejected it already; this is a second fence).
    """
    if not math.isfinite(x):
        return 0.0
    x = max(-1.0, min(1.0, x))
    a = abs(x)
    if a < dead_zone or a == 0.0:
        return 0.0
    a = (a - dead_zone) / (1.0 - dead_zone)
    y = (1.0 - expo) * a + expo * a**3
    return math.copysign(min(1.0, y), x)


def _get(seq: Sequence[float], i: int) -> float:
    """Element ``i`` of ``seq`` as a finite float, 0 when missing or non-finite."""
    if 0 <= i < len(seq):
        v = seq[i]
        try:
            v = float(v)
        except (TypeError, ValueError):
            return 0.0
        return v if math.isfinite(v) else 0.0
    return 0.0


@dataclass(frozen=True)
class HalfInput:
    """One side of a ``plus``/``minus`` pair, producing a value in ``[0, 1]``.

    kind ``"button"``: the button value; ``"axis"``: ``max(sign * axis, 0)``;
    ``"trigger_axis"``: ``(axis + 1) / 2`` for triggers reported as an axis resting at -1.
    """

    kind: str
    index: int
    sign: int = 1

    def value(self, axes: Sequence[float], buttons: Sequence[float]) -> float:
        if self.kind == "button":
            return min(1.0, max(0.0, _get(buttons, self.index)))
        a = _get(axes, self.index)
        if self.kind == "axis":
            return min(1.0, max(0.0, self.sign * a))
        return min(1.0, max(0.0, (a + 1.0) / 2.0))  # trigger_axis

    def to_toml(self) -> str:
        if self.kind == "axis":
            return f"{{ axis = {self.index}, sign = {self.sign} }}"
        return f"{{ {self.kind} = {self.index} }}"


@dataclass(frozen=True)
class AxisBinding:
    """How one twist component is read from a gamepad.

    Exactly one of ``axis`` (a bipolar axis) or ``plus``/``minus`` (two half inputs, at least one) is set.
    """

    axis: int | None = None
    plus: HalfInput | None = None
    minus: HalfInput | None = None
    sign: int = 1
    dead_zone: float = 0.1
    expo: float = 0.0
    scale: float = 1.0

    def raw(self, axes: Sequence[float], buttons: Sequence[float]) -> float:
        """Unshaped value in ``[-1, 1]``."""
        if self.axis is not None:
            return max(-1.0, min(1.0, _get(axes, self.axis)))
        p = self.plus.value(axes, buttons) if self.plus else 0.0
        m = self.minus.value(axes, buttons) if self.minus else 0.0
        return p - m

    def value(self, axes: Sequence[float], buttons: Sequence[float]) -> float:
        """Shaped, signed and scaled value in ``[-1, 1]``."""
        y = self.sign * self.scale * shape_value(self.raw(axes, buttons), self.dead_zone, self.expo)
        return max(-1.0, min(1.0, y))

    def buttons_used(self) -> list[int]:
        return [h.index for h in (self.plus, self.minus) if h is not None and h.kind == "button"]

    def axes_used(self) -> list[int]:
        out = [self.axis] if self.axis is not None else []
        out += [h.index for h in (self.plus, self.minus) if h is not None and h.kind != "button"]
        return out


@dataclass(frozen=True)
class GamepadMapping:
    """A gamepad mapping: six component bindings (``None`` = unused) and the special buttons.

    ``apply(axes, buttons)`` takes the W3C Gamepad ``axes`` (each in ``[-1, 1]``) and button ``value``\\ s
    (each in ``[0, 1]``) and returns a :class:`TwistCommand`.
    """

    components: tuple[AxisBinding | None, ...] = field(default_factory=lambda: (None,) * 6)
    deadman_button: int = 4
    deadman_threshold: float = 0.5
    toggle_frame_button: int | None = 3
    stop_button: int | None = 1
    button_threshold: float = 0.5
    name: str = "custom"

    def apply(self, axes: Sequence[float], buttons: Sequence[float]) -> TwistCommand:
        """Map one gamepad sample. Missing indices read as 0; returns a new :class:`TwistCommand`."""
        tw = np.zeros(6)
        for k, b in enumerate(self.components):
            if b is not None:
                tw[k] = b.value(axes, buttons) + 0.0  # + 0.0 turns -0.0 into 0.0
        deadman = _get(buttons, self.deadman_button) > self.deadman_threshold
        toggle = (self.toggle_frame_button is not None
                  and _get(buttons, self.toggle_frame_button) > self.button_threshold)
        stop = self.stop_button is not None and _get(buttons, self.stop_button) > self.button_threshold
        return TwistCommand(tw, deadman=bool(deadman), toggle_frame=bool(toggle), stop=bool(stop))

    def to_toml(self) -> str:
        """The ``[gamepad]`` section (and its component tables) as TOML text; round-trips through loading."""
        lines = ["[gamepad]", f"name = {_toml_str(self.name)}", f"deadman_button = {self.deadman_button}",
                 f"deadman_threshold = {_toml_float(self.deadman_threshold)}"]
        if self.toggle_frame_button is not None:
            lines.append(f"toggle_frame_button = {self.toggle_frame_button}")
        if self.stop_button is not None:
            lines.append(f"stop_button = {self.stop_button}")
        lines.append(f"button_threshold = {_toml_float(self.button_threshold)}")
        for name, b in zip(COMPONENTS, self.components, strict=False):
            if b is None:
                continue
            lines += ["", f"[gamepad.{name}]"]
            if b.axis is not None:
                lines.append(f"axis = {b.axis}")
            if b.plus is not None:
                lines.append(f"plus = {b.plus.to_toml()}")
            if b.minus is not None:
                lines.append(f"minus = {b.minus.to_toml()}")
            lines += [f"sign = {b.sign}", f"dead_zone = {_toml_float(b.dead_zone)}",
                      f"expo = {_toml_float(b.expo)}", f"scale = {_toml_float(b.scale)}"]
        return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class KeyBinding:
    """Two keys (``KeyboardEvent.code`` strings) driving one component: ``plus`` -> +scale, ``minus`` -> -scale."""

    plus: str | None
    minus: str | None
    scale: float = 0.5


@dataclass(frozen=True)
class KeyboardMapping:
    """Held keys -> twist. Keys are ``KeyboardEvent.code`` values (``"KeyW"``, ``"ShiftLeft"``, ``"Space"``).

    Default: W/S vx, A/D vy, E/Q vz, O/U wx, I/K wy, J/L wz; deadman = Shift (either) or Space;
    T toggles the frame, X stops. See ``assets/input/gamepad_default.toml``.
    """

    components: tuple[KeyBinding | None, ...] = field(default_factory=lambda: (None,) * 6)
    deadman_keys: tuple[str, ...] = ("ShiftLeft", "ShiftRight", "Space")
    toggle_frame_key: str | None = "KeyT"
    stop_key: str | None = "KeyX"

    def keys_used(self) -> set[str]:
        """Every key code this mapping reads (the page sends only these)."""
        out = set(self.deadman_keys)
        for k in (self.toggle_frame_key, self.stop_key):
            if k:
                out.add(k)
        for b in self.components:
            if b is not None:
                out.update(k for k in (b.plus, b.minus) if k)
        return out

    def apply(self, keys: Iterable[str]) -> TwistCommand:
        """Map the set of currently held key codes; opposite keys cancel. Returns a :class:`TwistCommand`."""
        held = set(keys)
        tw = np.zeros(6)
        for k, b in enumerate(self.components):
            if b is None:
                continue
            v = int(b.plus in held) - int(b.minus in held)
            tw[k] = max(-1.0, min(1.0, b.scale * v)) + 0.0
        return TwistCommand(
            tw,
            deadman=any(k in held for k in self.deadman_keys),
            toggle_frame=self.toggle_frame_key is not None and self.toggle_frame_key in held,
            stop=self.stop_key is not None and self.stop_key in held,
        )

    def to_toml(self) -> str:
        """The ``[keyboard]`` section as TOML text; round-trips through loading."""
        lines = ["[keyboard]", "deadman_keys = [" + ", ".join(_toml_str(k) for k in self.deadman_keys) + "]"]
        if self.toggle_frame_key is not None:
            lines.append(f"toggle_frame_key = {_toml_str(self.toggle_frame_key)}")
        if self.stop_key is not None:
            lines.append(f"stop_key = {_toml_str(self.stop_key)}")
        for name, b in zip(COMPONENTS, self.components, strict=False):
            if b is None:
                continue
            lines += ["", f"[keyboard.{name}]"]
            if b.plus is not None:
                lines.append(f"plus = {_toml_str(b.plus)}")
            if b.minus is not None:
                lines.append(f"minus = {_toml_str(b.minus)}")
            lines.append(f"scale = {_toml_float(b.scale)}")
        return "\n".join(lines) + "\n"


def mappings_to_toml(gamepad: GamepadMapping, keyboard: KeyboardMapping | None = None) -> str:
    """A complete mapping file (``[gamepad]`` and optionally ``[keyboard]``) as TOML text."""
    text = gamepad.to_toml()
    if keyboard is not None:
        text += "\n" + keyboard.to_toml()
    return text


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _toml_float(x: float) -> str:
    return repr(float(x))


# --------------------------------------------------------------------------------------------- loading


class _Reader(TomlTable):
    """Typed access to one mapping table (the package's TOML reader, :class:`TomlTable`, plus the mapping's
    own forms: optional ``false``, ±1 signs, key codes) with :class:`ConfigError`\\ s naming file and field."""

    def __init__(self, file: str, prefix: str, table: Any):
        super().__init__(file, prefix, table)
        self.table = self.t

    def int(self, key: str, lo: int, hi: int, default: Any = ..., optional: bool = False) -> int | None:
        if key not in self.table:
            if default is ...:
                raise ConfigError(self.file, self.f(key), "missing", f"an integer in [{lo}, {hi}]")
            return default
        v = self.table[key]
        if optional and v is False:
            return None
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            extra = " or false (unused)" if optional else ""
            raise ConfigError(self.file, self.f(key), f"invalid value {v!r}", f"an integer in [{lo}, {hi}]{extra}")
        return v

    def float(self, key: str, lo: float, hi: float, default: Any = ..., lo_open: bool = False,
              hi_open: bool = False) -> float:
        lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
        expected = f"a number in {lb}{lo}, {hi}{rb}"
        if key not in self.table:
            if default is ...:
                raise ConfigError(self.file, self.f(key), "missing", expected)
            return default
        v = self.table[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(self.file, self.f(key), f"invalid value {v!r}", expected)
        v = float(v)
        if v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi):
            raise ConfigError(self.file, self.f(key), f"out of range: {v!r}", expected)
        return v

    def sign(self, key: str) -> int:
        v = self.table.get(key, 1)
        if isinstance(v, bool) or v not in (1, -1):
            raise ConfigError(self.file, self.f(key), f"invalid value {v!r}", "1 or -1")
        return int(v)

    def str(self, key: str, default: Any = ..., optional: bool = False, code: bool = False) -> str | None:
        expected = "a KeyboardEvent.code string such as \"KeyW\" or \"ShiftLeft\"" if code else "a string"
        if key not in self.table:
            if default is ...:
                raise ConfigError(self.file, self.f(key), "missing", expected)
            return default
        v = self.table[key]
        if optional and v is False:
            return None
        if not isinstance(v, str) or (code and not _valid_code(v)):
            raise ConfigError(self.file, self.f(key), f"invalid value {v!r}",
                              expected + (" or false" if optional else ""))
        return v


def _valid_code(s: str) -> bool:
    return 1 <= len(s) <= 24 and s.isascii() and s.isalnum()


_type = type_name


_HALF_KINDS = ("button", "axis", "trigger_axis")


def _half(file: str, fieldname: str, v: Any) -> HalfInput:
    expected = "{ button = i } | { axis = i, sign = 1|-1 } | { trigger_axis = i }"
    if not isinstance(v, dict):
        raise ConfigError(file, fieldname, f"must be an inline table, got {_type(v)}", expected)
    kinds = [k for k in v if k in _HALF_KINDS]
    if len(kinds) != 1:
        raise ConfigError(file, fieldname, "needs exactly one of button, axis, trigger_axis", expected)
    r = _Reader(file, fieldname, v)
    kind = kinds[0]
    r.check_keys([kind, "sign"] if kind == "axis" else [kind])
    if kind == "button":
        return HalfInput("button", r.int("button", 0, MAX_BUTTONS - 1))
    idx = r.int(kind, 0, MAX_AXES - 1)
    return HalfInput(kind, idx, r.sign("sign") if kind == "axis" else 1)


def _parse_gamepad(file: str, table: Any) -> GamepadMapping:
    r = _Reader(file, "gamepad", table)
    r.check_keys(["name", "deadman_button", "deadman_threshold", "toggle_frame_button", "stop_button",
                  "button_threshold", *COMPONENTS])
    comps: list[AxisBinding | None] = []
    for name in COMPONENTS:
        if name not in r.table:
            comps.append(None)
            continue
        c = _Reader(file, f"gamepad.{name}", r.table[name])
        c.check_keys(["axis", "plus", "minus", "sign", "dead_zone", "expo", "scale"])
        has_axis = "axis" in c.table
        has_pair = "plus" in c.table or "minus" in c.table
        if has_axis == has_pair:
            raise ConfigError(file, f"gamepad.{name}", "needs either `axis` or `plus`/`minus` (not both)",
                              "axis = i, or plus = {...} and/or minus = {...}")
        comps.append(AxisBinding(
            axis=c.int("axis", 0, MAX_AXES - 1) if has_axis else None,
            plus=_half(file, f"gamepad.{name}.plus", c.table["plus"]) if "plus" in c.table else None,
            minus=_half(file, f"gamepad.{name}.minus", c.table["minus"]) if "minus" in c.table else None,
            sign=c.sign("sign"),
            dead_zone=c.float("dead_zone", 0.0, 0.95, default=0.1, hi_open=True),
            expo=c.float("expo", 0.0, 1.0, default=0.0),
            scale=c.float("scale", 0.0, 1.0, default=1.0, lo_open=True),
        ))
    m = GamepadMapping(
        components=tuple(comps),
        deadman_button=r.int("deadman_button", 0, MAX_BUTTONS - 1),
        deadman_threshold=r.float("deadman_threshold", 0.0, 1.0, default=0.5, lo_open=True, hi_open=True),
        toggle_frame_button=r.int("toggle_frame_button", 0, MAX_BUTTONS - 1, default=None, optional=True),
        stop_button=r.int("stop_button", 0, MAX_BUTTONS - 1, default=None, optional=True),
        button_threshold=r.float("button_threshold", 0.0, 1.0, default=0.5, lo_open=True, hi_open=True),
        name=r.str("name", default="custom"),
    )
    # Conflicts: a button/axis used twice would make e.g. the deadman itself command motion.
    owners: dict[tuple[str, int], str] = {}

    def claim(kind: str, idx: int | None, who: str) -> None:
        if idx is None:
            return
        if (kind, idx) in owners:
            raise ConfigError(file, f"gamepad.{who}", f"{kind} {idx} is already used by gamepad.{owners[(kind, idx)]}",
                              f"a {kind} no other binding uses")
        owners[(kind, idx)] = who

    claim("button", m.deadman_button, "deadman_button")
    claim("button", m.toggle_frame_button, "toggle_frame_button")
    claim("button", m.stop_button, "stop_button")
    for name, b in zip(COMPONENTS, m.components, strict=False):
        if b is None:
            continue
        for i in sorted(set(b.buttons_used())):
            claim("button", i, name)
        for i in sorted(set(b.axes_used())):  # one axis may feed both halves of the same component
            claim("axis", i, name)
    return m


def _parse_keyboard(file: str, table: Any) -> KeyboardMapping:
    r = _Reader(file, "keyboard", table)
    r.check_keys(["deadman_keys", "toggle_frame_key", "stop_key", *COMPONENTS])
    dk = r.table.get("deadman_keys", ["ShiftLeft", "ShiftRight", "Space"])
    if not isinstance(dk, list) or not dk or not all(isinstance(k, str) and _valid_code(k) for k in dk):
        raise ConfigError(file, "keyboard.deadman_keys", f"invalid value {dk!r}",
                          'a non-empty array of KeyboardEvent.code strings, e.g. ["ShiftLeft", "Space"]')
    comps: list[KeyBinding | None] = []
    for name in COMPONENTS:
        if name not in r.table:
            comps.append(None)
            continue
        c = _Reader(file, f"keyboard.{name}", r.table[name])
        c.check_keys(["plus", "minus", "scale"])
        plus = c.str("plus", default=None, code=True)
        minus = c.str("minus", default=None, code=True)
        if plus is None and minus is None:
            raise ConfigError(file, f"keyboard.{name}", "needs `plus` and/or `minus`", 'plus = "KeyW", minus = "KeyS"')
        comps.append(KeyBinding(plus, minus, c.float("scale", 0.0, 1.0, default=0.5, lo_open=True)))
    m = KeyboardMapping(
        components=tuple(comps),
        deadman_keys=tuple(dk),
        toggle_frame_key=r.str("toggle_frame_key", default=None, optional=True, code=True),
        stop_key=r.str("stop_key", default=None, optional=True, code=True),
    )
    seen: dict[str, str] = {}
    uses = [("deadman_keys", k) for k in m.deadman_keys] + [("toggle_frame_key", m.toggle_frame_key),
                                                             ("stop_key", m.stop_key)]
    for name, b in zip(COMPONENTS, m.components, strict=False):
        if b is not None:
            uses += [(name, b.plus), (name, b.minus)]
    for who, k in uses:
        if k is None:
            continue
        if k in seen:
            raise ConfigError(file, f"keyboard.{who}", f"key {k!r} is already used by keyboard.{seen[k]}",
                              "a key no other binding uses")
        seen[k] = who
    return m


def _read_toml(path: str | Path) -> tuple[str, dict]:
    return str(path), read_toml(path, "a TOML mapping file")


def loads_toml(text: str, file: str = "<string>") -> dict:
    """Parse TOML text, turning syntax errors (and too deep nesting) into :class:`ConfigError` with the line."""
    return _loads_toml(text, file)


def loads_mapping(text: str, file: str = "<string>") -> GamepadMapping:
    """Load the ``[gamepad]`` section of mapping TOML text. Raises :class:`ConfigError`."""
    data = loads_toml(text, file)
    return _gamepad_from(file, data)


def loads_keyboard_mapping(text: str, file: str = "<string>") -> KeyboardMapping:
    """Load the ``[keyboard]`` section of mapping TOML text (absent -> the shipped default)."""
    data = loads_toml(text, file)
    return _keyboard_from(file, data)


def _check_top(file: str, data: dict) -> None:
    for k in data:
        if k not in ("gamepad", "keyboard"):
            raise ConfigError(file, k, "unknown section", "[gamepad] and/or [keyboard]")


def _gamepad_from(file: str, data: dict) -> GamepadMapping:
    _check_top(file, data)
    if "gamepad" not in data:
        raise ConfigError(file, "gamepad", "missing section", "a [gamepad] table")
    return _parse_gamepad(file, data["gamepad"])


def _keyboard_from(file: str, data: dict) -> KeyboardMapping:
    _check_top(file, data)
    if "keyboard" not in data:
        return default_keyboard_mapping()
    return _parse_keyboard(file, data["keyboard"])


def load_mapping(path: str | Path) -> GamepadMapping:
    """Load the ``[gamepad]`` section of a mapping file. Raises :class:`ConfigError` naming file and field."""
    file, data = _read_toml(path)
    return _gamepad_from(file, data)


def load_keyboard_mapping(path: str | Path) -> KeyboardMapping:
    """Load the ``[keyboard]`` section of a mapping file (absent -> the shipped default keyboard mapping)."""
    file, data = _read_toml(path)
    return _keyboard_from(file, data)


def load_mappings(path: str | Path) -> tuple[GamepadMapping, KeyboardMapping]:
    """Both sections of a mapping file: ``(gamepad, keyboard)``."""
    file, data = _read_toml(path)
    return _gamepad_from(file, data), _keyboard_from(file, data)


_DEFAULT_CACHE: dict[str, Any] = {}


def default_mapping() -> GamepadMapping:
    """The shipped default gamepad mapping (``assets/input/gamepad_default.toml``)."""
    if "gamepad" not in _DEFAULT_CACHE:
        _DEFAULT_CACHE["gamepad"] = load_mapping(DEFAULT_MAPPING_PATH)
    return _DEFAULT_CACHE["gamepad"]


def default_keyboard_mapping() -> KeyboardMapping:
    """The shipped default keyboard mapping (``[keyboard]`` of ``assets/input/gamepad_default.toml``)."""
    if "keyboard" not in _DEFAULT_CACHE:
        file, data = _read_toml(DEFAULT_MAPPING_PATH)
        _DEFAULT_CACHE["keyboard"] = _parse_keyboard(file, data["keyboard"])
    return _DEFAULT_CACHE["keyboard"]
