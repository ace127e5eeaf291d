"""The one TOML reader of the package: scenarios, sensor skins and input mappings are read through it.

API::

    data = loads_toml(text, file)            # dict; ConfigError naming the file and the line on a syntax error
    data = read_toml(path, what="a scenario TOML file")   # the same from a file (missing, a folder, unreadable)
    t = TomlTable(file, "control", data.get("control", {}), allowed=("strategy", "rate_hz"))
    t.number("rate_hz", 100.0, lo=1.0, hi=1e5, unit="Hz"); t.integer(...); t.string(...); t.vector(...)

Every error is a :class:`~whap_console.core.errors.ConfigError` naming the file and the dotted field, so the
command line prints one line and exits 2. A document nested deeper than :data:`MAX_DEPTH` tables/arrays (no
file of ours needs more than 4) is refused in one line instead of a ``RecursionError`` in the parser or in
whoever walks the result.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from whap_console.core.errors import ConfigError

MAX_DEPTH = 32  #: deepest nesting of tables and arrays accepted in a TOML document
MAX_BYTES = 64 * 1024 * 1024  #: larger files are refused before parsing


def type_name(v: Any) -> str:
    """``a table``, ``an array``, ``a string`` ... (for error messages)."""
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean", int: "an integer",
            float: "a float"}.get(type(v), type(v).__name__)


def is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def nesting_depth(data: Any) -> int:
    """Deepest nesting of dicts and lists in ``data`` (iterative: safe on any depth); a scalar is 0."""
    deepest = 0
    stack = [(data, 1)] if isinstance(data, (dict, list)) else []
    while stack:
        v, d = stack.pop()
        deepest = max(deepest, d)
        children = v.values() if isinstance(v, dict) else v
        stack.extend((c, d + 1) for c in children if isinstance(c, (dict, list)))
    return deepest


def loads_toml(text: str, file: str | Path | None = None, max_depth: int = MAX_DEPTH) -> dict:
    """Parse TOML ``text``; a syntax error names the line, a too deep document says so (both ConfigError)."""
    file = None if file is None else str(file)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = str(e)
        if "(at line " in msg:
            line = "line " + msg.split("(at line ", 1)[1].split(",", 1)[0].rstrip(")")
        else:  # "(at end of document)"
            line = f"line {text.count(chr(10)) + 1}"
        raise ConfigError(file, line, f"TOML syntax error (not valid TOML): {msg}", "valid TOML") from None
    except RecursionError:
        raise ConfigError(file, None, "nesting too deep for the TOML parser",
                          f"tables and arrays nested at most {max_depth} deep") from None
    depth = nesting_depth(data)
    if depth > max_depth:
        raise ConfigError(file, None, f"tables and arrays nested {depth} deep",
                          f"at most {max_depth} levels")
    return data


def read_toml(path: str | Path, what: str = "a TOML file", max_depth: int = MAX_DEPTH) -> dict:
    """Read and parse the TOML file ``path`` (``what`` describes it in errors: "a sensor skin TOML file")."""
    file = str(path)
    p = Path(path)
    try:
        if p.stat().st_size > MAX_BYTES:
            raise ConfigError(file, None, f"file of {p.stat().st_size} bytes is too large",
                              f"{what} under {MAX_BYTES // (1024 * 1024)} MiB")
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(file, None, "file not found", f"an existing {what.removeprefix('a ')}") from None
    except IsADirectoryError:
        raise ConfigError(file, None, "is a directory", what) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(file, None, f"cannot read: {e}", f"{what}, readable, UTF-8") from None
    return loads_toml(text, file, max_depth)


class TomlTable:
    """Typed access to one TOML table; every error names the file and the dotted field.

    Args:
        file: the file (for errors), or None.
        prefix: the table's dotted name (``"control"``, ``"obstacle 'pipe'"``; ``""`` for the document).
        table: the parsed table (anything else: ConfigError "must be a table").
        allowed: the keys it may hold (None: any).
    """

    def __init__(self, file: str | Path | None, prefix: str, table: Any, allowed: tuple[str, ...] | None = None):
        self.file = None if file is None else str(file)
        self.prefix = prefix
        if not isinstance(table, dict):
            raise ConfigError(self.file, prefix or None, f"must be a table, got {type_name(table)}",
                              f"a [{prefix}] table" if prefix else "a TOML table")
        self.t = table
        if allowed is not None:
            self.check_keys(allowed)

    def f(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def has(self, key: str) -> bool:
        return key in self.t

    def check_keys(self, allowed) -> None:
        allowed = list(allowed)
        for k in self.t:
            if k not in allowed:
                raise ConfigError(self.file, self.f(k), "unknown key", "one of " + ", ".join(allowed))

    def number(self, key: str, default: Any = ..., *, lo: float | None = None, lo_open: bool = False,
               hi: float | None = None, unit: str = "") -> float:
        lo_s = "" if lo is None else (f"> {lo}" if lo_open else f">= {lo}")
        hi_s = "" if hi is None else f"<= {hi}"
        expected = "a finite number" + (" " + " and ".join(s for s in (lo_s, hi_s) if s) if lo_s or hi_s else "")
        expected += f" [{unit}]" if unit else ""
        if key not in self.t:
            if default is ...:
                raise ConfigError(self.file, self.f(key), "missing", expected)
            return default
        v = self.t[key]
        if not is_number(v):
            raise ConfigError(self.file, self.f(key), f"must be a number, got {type_name(v)} {v!r}", expected)
        v = float(v)
        if not math.isfinite(v) or (lo is not None and (v < lo or (lo_open and v == lo))) \
                or (hi is not None and v > hi):
            raise ConfigError(self.file, self.f(key), f"invalid value {v!r}", expected)
        return v

    def integer(self, key: str, default: Any, lo: int, hi: int) -> int:
        if key not in self.t:
            if default is ...:
                raise ConfigError(self.file, self.f(key), "missing", f"an integer in [{lo}, {hi}]")
            return default
        v = self.t[key]
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ConfigError(self.file, self.f(key), f"invalid value {v!r}", f"an integer in [{lo}, {hi}]")
        return v

    def string(self, key: str, default: Any = ..., choices: list[str] | tuple[str, ...] | None = None) -> str:
        expected = " | ".join(choices) if choices else "a string"
        if key not in self.t:
            if default is ...:
                raise ConfigError(self.file, self.f(key), "missing", expected)
            return default
        v = self.t[key]
        if not isinstance(v, str):
            raise ConfigError(self.file, self.f(key), f"must be a string, got {type_name(v)} {v!r}", expected)
        if choices is not None and v not in choices:
            raise ConfigError(self.file, self.f(key), f"unknown value '{v}'", expected)
        return v

    def vector(self, key: str, n: int, unit: str = "", bound: float | None = None) -> np.ndarray:
        expected = f"a list of {n} finite numbers" + (f" [{unit}]" if unit else "")
        if key not in self.t:
            raise ConfigError(self.file, self.f(key), "missing", expected)
        v = self.t[key]
        if not isinstance(v, list) or len(v) != n or not all(is_number(x) for x in v):
            raise ConfigError(self.file, self.f(key), f"got {v!r}", expected)
        arr = np.array([float(x) for x in v])
        if not np.all(np.isfinite(arr)):
            raise ConfigError(self.file, self.f(key), f"got {v!r}", expected)
        if bound is not None and np.any(np.abs(arr) > bound):
            raise ConfigError(self.file, self.f(key), f"implausibly large {v!r}",
                              f"values within ±{bound} m (coordinates are in metres, not millimetres)")
        return arr
