"""A small on-disk cache for derived tables that take seconds to build (e.g. the edge guard's tables, built once
per skin, robot and sensor model): so that every new process — a command, a test's subprocess, a campaign
worker — does not rebuild them.

The key is a SHA-256 of everything the result depends on, which the caller passes, plus the source text of
the modules that compute it (a code change invalidates the entry). Entries are pickles written atomically.
The folder is ``$WHAP_CONSOLE_CACHE``, else ``$XDG_CACHE_HOME/whap-console``, else ``~/.cache/whap-console``;
``WHAP_CONSOLE_CACHE=off`` disables it. Any failure to read or write falls back to building (a cache never
changes a result, only when it is computed).

Its size is bounded: after each write the least recently used entries (a read marks an entry used) are removed
until the folder's entries hold at most ``$WHAP_CONSOLE_CACHE_MAX_MB`` (default :data:`DEFAULT_MAX_MB`); every
code change makes new keys, and the old entries would otherwise stay for ever (one development day here left
32 GB).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

_SOURCES: dict[str, bytes] = {}
DEFAULT_MAX_MB = 2048.0  #: [MB] the cache folder's bound unless ``$WHAP_CONSOLE_CACHE_MAX_MB`` says otherwise


def cache_dir() -> Path | None:
    """The cache folder, or None when disabled (``WHAP_CONSOLE_CACHE=off``)."""
    env = os.environ.get("WHAP_CONSOLE_CACHE")
    if env is not None:
        return None if env.strip().lower() in ("off", "0", "no", "") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "whap-console"


def _source(module_file: str) -> bytes:
    if module_file not in _SOURCES:
        try:
            _SOURCES[module_file] = Path(module_file).read_bytes()
        except OSError:
            _SOURCES[module_file] = module_file.encode()
    return _SOURCES[module_file]


def cache_key(name: str, parts: Iterable[Any], modules: Iterable[str]) -> str:
    """``name-<sha256>`` of ``parts`` (bytes as they are, anything else by ``repr``) and the source text of the
    module files ``modules``."""
    h = hashlib.sha256(name.encode())
    for p in parts:
        h.update(b"\0")
        h.update(p if isinstance(p, bytes) else repr(p).encode())
    for m in modules:
        h.update(b"\1")
        h.update(_source(m))
    return f"{name}-{h.hexdigest()[:32]}"


def cached_build(key: str, build: Callable[[], Any]) -> tuple[Any, bool]:
    """The object stored under ``key`` (``True``: loaded), else ``build()`` stored there (``False``)."""
    folder = cache_dir()
    path = None if folder is None else folder / f"{key}.pkl"
    if path is not None and path.is_file():
        try:
            with open(path, "rb") as f:
                obj = pickle.load(f)
            with contextlib.suppress(OSError):
                os.utime(path)  # used now: the last to be evicted
            return obj, True
        except Exception:  # a truncated or foreign entry: rebuild and overwrite it
            pass
    obj = build()
    if path is not None:
        tmp = None
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".pkl")
            with os.fdopen(fd, "wb") as f:
                pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, path)
            prune(folder, keep=path)
        except Exception:  # read-only home, full disk: the result stands, only uncached
            if tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
    return obj, False


def max_bytes() -> int:
    """The cache folder's bound [bytes]: ``$WHAP_CONSOLE_CACHE_MAX_MB`` (a number of MB), else
    :data:`DEFAULT_MAX_MB`."""
    env = os.environ.get("WHAP_CONSOLE_CACHE_MAX_MB")
    try:
        mb = float(env) if env is not None else DEFAULT_MAX_MB
    except ValueError:
        mb = DEFAULT_MAX_MB
    return int(max(mb, 0.0) * 1024 * 1024)


def prune(folder: Path, keep: Path | None = None, limit: int | None = None) -> list[Path]:
    """Remove the least recently used entries (``*.pkl``, by modification time: a read touches it) of ``folder``
    until they hold at most ``limit`` bytes (default :func:`max_bytes`); never ``keep``. Returns what was removed.
    Entries another process removes or replaces meanwhile are skipped."""
    limit = max_bytes() if limit is None else limit
    entries = []
    for p in folder.glob("*.pkl"):
        with contextlib.suppress(OSError):
            st = p.stat()
            entries.append((st.st_mtime, st.st_size, p))
    total = sum(size for _, size, _ in entries)
    removed = []
    for _, size, p in sorted(entries, key=lambda e: e[0]):
        if total <= limit:
            break
        if keep is not None and p == keep:
            continue
        with contextlib.suppress(OSError):
            p.unlink()
            removed.append(p)
            total -= size
    return removed


def per_skin(memo: dict, name: str, skin, robot, extra: tuple, modules: Iterable[str], build: Callable[[], Any],
             disk: bool = True) -> Any:
    """A table that depends on the robot and the skin's geometry (and ``extra``): ``build()`` once per process
    (``memo``, keyed by the URDF path, the sensors' link poses and link names, ``extra``) and, with ``disk``, once
    per machine (:func:`cached_build`, keyed also by the URDF file's bytes, numpy's version and the source of
    ``modules``). The edge guard's and the cell points' tables."""
    key = (str(robot.urdf_path), skin.position_in_link.tobytes(), skin.normal_in_link.tobytes(),
           tuple(skin.link_names), *extra)
    table = memo.get(key)
    if table is None:
        if disk:
            import numpy as np

            try:
                urdf = Path(robot.urdf_path).read_bytes()
            except (OSError, TypeError):
                urdf = repr(robot.urdf_path).encode()
            table, _ = cached_build(cache_key(name, (*key, urdf, np.__version__), modules), build)
        else:
            table = build()
        memo[key] = table
    return table
