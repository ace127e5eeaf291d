"""The recording file format: exact JSON values, lossless array coding, and the crash-safe record stream.

Format version 2 (``FORMAT_VERSION``; extension ``.whaprec`` by convention) is an append-only stream, so a
recording survives the process being killed (``kill -9``, a crash, a power cut after the OS wrote it)::

    b"WHAPREC2"                                        8-byte magic
    record*                                            each: type (1 byte) | length (u32 LE) | crc32 (u32 LE) | payload
      b"M"  metadata     UTF-8 JSON, written (and fsync'ed) when recording starts: everything but the frames
      b"C"  chunk        zlib( u32 LE json length | JSON side info | arrays ) — one per flush (≥ 1 per second):
                         side info {"first", "frames", "events", "faults", "gaps"}; arrays: for each recorded
                         field in metadata order, its ``frames`` rows coded by :func:`encode_array`
      b"E"  end          UTF-8 JSON {"frames", "closed_utc"} — written by a clean close

A reader takes every whole record: a file without ``E`` (the recorder was killed) loads with
``metadata["complete"] = False`` and the frames of its last whole chunk; a torn last record (shorter than
its header says) is dropped. A record that is whole but whose CRC does not match is corruption (an error).
``head -c 4096 run.whaprec | tail -c +18`` shows the start of the metadata JSON.

Version 1 (before the crash-safe format: a zip with ``metadata.json`` and ``arrays/<name>.bin``, written
once at the end) is still read (:func:`read_v1`).

JSON values (:func:`enc` / :func:`dec`) are exactly invertible: floats by ``repr``; obstacles, arrays (with
dtype), tuples, sets, dicts with non-string keys and random generators are tagged objects.
"""

from __future__ import annotations

import datetime as _dt
import json
import struct
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from whap_console.core.errors import ConfigError
from whap_console.core.events import SceneEvent
from whap_console.core.obstacles import Obstacle
from whap_console.sim.simulation import SimState

FORMAT_VERSION = 2
FORMAT_NAME = "whap-console recording"
MAGIC = b"WHAPREC2"
_HEADER = struct.Struct("<cII")  # type, payload length, crc32
MAX_RECORD = 1 << 30  #: [bytes] a record header claiming more is corruption
EXPECTED = "a whap-console recording (.whaprec)"


def package_version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("whap-console")
        except PackageNotFoundError:
            pass
    except ImportError:  # pragma: no cover
        pass
    try:  # a source checkout
        import tomllib

        pyproject = Path(__file__).resolve().parents[3] / "pyproject.toml"
        return str(tomllib.loads(pyproject.read_text())["project"]["version"]) + "+source"
    except Exception:
        return "unknown"


def utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


# --------------------------------------------------------------------------------------------- JSON values


def obstacle_to_json(o: Obstacle) -> dict:
    """Every field of an obstacle, exactly (JSON floats are written with repr)."""
    return {"type": o.kind, "name": o.name, "position": [float(v) for v in o.position_in_world],
            "rotation": [[float(v) for v in row] for row in o.rotation_obstacle_to_world],
            "radius": float(o.radius), "length": float(o.length), "extents": [float(v) for v in o.extents]}


def obstacle_from_json(d: dict) -> Obstacle:
    return Obstacle(d["type"], d["name"], np.array(d["position"], dtype=float),
                    np.array(d["rotation"], dtype=float), radius=d["radius"], length=d["length"],
                    extents=np.array(d["extents"], dtype=float))


def enc(v: Any, strict: bool = False) -> Any:
    """A JSON-ready, exactly invertible (:func:`dec`) form of ``v``: obstacles, arrays (with dtype), numpy
    scalars, tuples, sets, dicts with non-string keys, random generators. Other objects: their ``repr``
    (``strict``: ``TypeError``)."""
    if isinstance(v, Obstacle):
        return {"__obstacle__": obstacle_to_json(v)}
    if isinstance(v, np.ndarray):
        return {"__ndarray__": v.tolist(), "dtype": v.dtype.str, "shape": list(v.shape)}
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    if v is None or isinstance(v, str):
        return v
    if isinstance(v, tuple):  # SceneEvent and FaultStatus too: decoded as tuples, typed again by the reader
        return {"__tuple__": [enc(x, strict) for x in v]}
    if isinstance(v, list):
        return [enc(x, strict) for x in v]
    if isinstance(v, (set, frozenset)):
        return {"__frozenset__" if isinstance(v, frozenset) else "__set__": [enc(x, strict) for x in sorted(v)]}
    if isinstance(v, dict):
        if all(isinstance(k, str) for k in v) and not any(k.startswith("__") for k in v):
            return {k: enc(x, strict) for k, x in v.items()}
        return {"__items__": [[enc(k, strict), enc(x, strict)] for k, x in v.items()]}
    if isinstance(v, np.random.Generator):
        return {"__generator__": enc(v.bit_generator.state, strict)}
    if strict:
        raise TypeError(f"cannot record a {type(v).__name__}")
    return {"__repr__": repr(v)}


def dec(v: Any) -> Any:
    if isinstance(v, list):
        return [dec(x) for x in v]
    if isinstance(v, dict):
        if "__obstacle__" in v:
            return obstacle_from_json(v["__obstacle__"])
        if "__ndarray__" in v:
            return np.array(v["__ndarray__"], dtype=v["dtype"]).reshape(v.get("shape", -1))
        if "__tuple__" in v:
            return tuple(dec(x) for x in v["__tuple__"])
        if "__set__" in v:
            return {dec(x) for x in v["__set__"]}
        if "__frozenset__" in v:
            return frozenset(dec(x) for x in v["__frozenset__"])
        if "__items__" in v:
            return {_hashable(dec(k)): dec(x) for k, x in v["__items__"]}
        if "__generator__" in v:
            state = dec(v["__generator__"])
            g = np.random.Generator(getattr(np.random, state["bit_generator"])())
            g.bit_generator.state = state
            return g
        if "__repr__" in v:
            return v["__repr__"]
        return {k: dec(x) for k, x in v.items()}
    return v


def _hashable(k: Any) -> Any:
    return tuple(_hashable(x) for x in k) if isinstance(k, list) else k


def capture_state(obj: Any, skip: tuple[str, ...] = ("on_event",)) -> dict:
    """Every attribute of ``obj`` (e.g. a fault injector or monitor) in :func:`enc` form; ``TypeError`` if an
    attribute cannot be recorded exactly."""
    return {k: enc(v, strict=True) for k, v in vars(obj).items() if k not in skip}


def restore_state(obj: Any, state: dict) -> None:
    for k, v in state.items():
        setattr(obj, k, dec(v))


def event_to_json(ev: Any) -> Any:
    """A scene event ``(kind, *payload)`` as recorded (a list in :func:`enc` form)."""
    return enc(list(ev) if isinstance(ev, (tuple, list)) else [ev])


def event_from_json(v: Any) -> SceneEvent:
    return SceneEvent.of(dec(v))


def state_to_json(state: SimState) -> dict:
    """A :class:`~whap_console.sim.simulation.SimState` as the recording's ``start`` (exact)."""
    return {"q": [float(v) for v in state.q], "t": float(state.t), "step": int(state.step), "seed": int(state.seed),
            "strategy": state.strategy, "twist_frame": state.twist_frame, "rng_state": enc(state.rng_state),
            "pipeline": [[float(v) for v in a] for a in state.pipeline],
            "obstacles": [obstacle_to_json(o) for o in state.obstacles],
            "pending_events": [event_to_json(e) for e in state.pending_events]}


def state_from_json(d: dict) -> SimState:
    """The inverse of :func:`state_to_json` (also reads version-1 ``start`` entries)."""
    return SimState(q=np.array(d["q"], dtype=float), t=float(d["t"]), step=int(d["step"]), seed=int(d["seed"]),
                    rng_state=dec(d["rng_state"]), pipeline=tuple(np.array(a, dtype=float) for a in d["pipeline"]),
                    obstacles=tuple(obstacle_from_json(o) for o in d["obstacles"]), strategy=str(d["strategy"]),
                    twist_frame=str(d["twist_frame"]),
                    pending_events=tuple(event_from_json(e) for e in d.get("pending_events", [])))


# --------------------------------------------------------------------------------------------- arrays


def record_fields(n: int, m: int, links: int) -> list[tuple[str, str, tuple]]:
    """(name, dtype, per-frame shape) of the recorded arrays."""
    return [("t", "<f8", ()), ("step", "<i8", ()), ("q", "<f8", (n,)), ("qd_ref", "<f8", (n,)),
            ("qd_filtered", "<f8", (n,)), ("qd_applied", "<f8", (n,)), ("twist", "<f8", (6,)),
            ("readings", "<f8", (m,)), ("valid", "|b1", (m,)), ("gain_pos", "<f8", (n,)),
            ("gain_neg", "<f8", (n,)), ("clearance", "<f8", ()), ("manipulability", "<f8", ()),
            ("damping", "<f8", ()), ("near_singular", "|b1", ()), ("at_limit", "|b1", (n,)),
            ("sensor_distance", "<f4", (m,)), ("clearance_by_link", "<f4", (links,)),
            ("closest_points", "<f4", (2, 3))]


def encode_array(a: np.ndarray) -> tuple[bytes, str]:
    """Lossless coding of ``a`` ``(N, ...)``: the raw little-endian values, delta-coded along time as unsigned
    integers of the same width (wrapping, exactly invertible) and byte-shuffled (all first bytes, then all
    second bytes, ...), which lets deflate squeeze the slowly varying high bytes. 1-byte values: raw."""
    a = np.ascontiguousarray(a)
    k = a.dtype.itemsize
    if k == 1 or a.shape[0] == 0:
        return a.tobytes(), "raw"
    n = a.shape[0]
    u = a.reshape(n, -1).view(f"<u{k}")
    d = np.empty_like(u)
    d[0] = u[0]
    np.subtract(u[1:], u[:-1], out=d[1:])  # unsigned: wraps, exactly invertible
    planes = d.view(np.uint8).reshape(n, -1, k).transpose(2, 1, 0)  # (byte, column, time)
    return np.ascontiguousarray(planes).tobytes(), "delta-shuffle"


def decode_array(raw: bytes, dtype: str, shape: tuple, encoding: str) -> np.ndarray:
    dt = np.dtype(dtype)
    count = int(np.prod(shape, dtype=np.int64))
    if len(raw) != count * dt.itemsize:
        raise ValueError(f"{len(raw)} bytes for {count} values of {dt}")
    if encoding == "raw":
        return np.frombuffer(raw, dtype=dt).reshape(shape).copy()
    if encoding != "delta-shuffle":
        raise ValueError(f"unknown encoding {encoding!r}")
    k = dt.itemsize
    n = shape[0]
    cols = count // n if n else 0
    planes = np.frombuffer(raw, dtype=np.uint8).reshape(k, cols, n)
    d = np.ascontiguousarray(planes.transpose(2, 1, 0)).view(f"<u{k}").reshape(n, cols)
    u = np.cumsum(d, axis=0, dtype=f"<u{k}")
    return u.view(dt).reshape(shape)


def _encoding_of(dtype: str) -> str:
    return "raw" if np.dtype(dtype).itemsize == 1 else "delta-shuffle"


# --------------------------------------------------------------------------------------------- records


def record_bytes(kind: bytes, payload: bytes) -> bytes:
    return _HEADER.pack(kind, len(payload), zlib.crc32(payload)) + payload


def metadata_record(meta: dict) -> bytes:
    return record_bytes(b"M", json.dumps(meta, ensure_ascii=False).encode("utf-8"))


def chunk_record(spec: list[tuple[str, str, tuple]], data: np.ndarray, side: dict, level: int = 6) -> bytes:
    """One chunk: ``data`` (a structured array of ``k`` frames) and its side info (events, faults, gaps)."""
    head = json.dumps(side, ensure_ascii=False).encode("utf-8")
    parts = [struct.pack("<I", len(head)), head]
    parts += [encode_array(np.ascontiguousarray(data[name]))[0] for name, _, _ in spec]
    return record_bytes(b"C", zlib.compress(b"".join(parts), level))


def end_record(frames: int) -> bytes:
    return record_bytes(b"E", json.dumps({"frames": int(frames), "closed_utc": utc_now()}).encode("utf-8"))


def _decode_chunk(payload: bytes, spec: list, frames_so_far: int) -> tuple[dict, dict[str, np.ndarray]]:
    raw = zlib.decompress(payload)
    (hl,) = struct.unpack_from("<I", raw, 0)
    side = json.loads(raw[4:4 + hl].decode("utf-8"))
    k = int(side["frames"])
    if int(side["first"]) != frames_so_far or k < 0:
        raise ValueError(f"chunk starts at frame {side['first']}, expected {frames_so_far}")
    pos = 4 + hl
    arrays = {}
    for name, dtype, shape in spec:
        size = k * int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
        arrays[name] = decode_array(raw[pos:pos + size], dtype, (k, *shape), _encoding_of(dtype))
        pos += size
    if pos != len(raw):
        raise ValueError(f"chunk has {len(raw) - pos} bytes beyond its arrays")
    return side, arrays


def spec_from_metadata(meta: dict) -> list[tuple[str, str, tuple]]:
    return [(name, d["dtype"], tuple(int(s) for s in d["shape"])) for name, d in meta["record_fields"].items()]


def read_v2(data: bytes, file: str) -> tuple[dict, dict[str, np.ndarray]]:
    """Parse a version-2 stream (``data`` starts with :data:`MAGIC`): ``(metadata, arrays)``; whole records only."""
    pos = len(MAGIC)
    meta = None
    spec: list = []
    chunks: dict[str, list[np.ndarray]] = {}
    frames = 0
    events: list = []
    faults: list = []
    gaps: list = []
    end = None
    torn = 0
    where = "metadata"
    try:
        while pos < len(data):
            if len(data) - pos < _HEADER.size:
                torn = len(data) - pos
                break
            kind, length, crc = _HEADER.unpack_from(data, pos)
            if length > MAX_RECORD or kind not in (b"M", b"C", b"E"):
                raise ValueError(f"bad record header at byte {pos}")
            body = pos + _HEADER.size
            if body + length > len(data):  # the process died while writing this record
                torn = len(data) - pos
                break
            payload = data[body:body + length]
            if zlib.crc32(payload) != crc:
                raise ValueError(f"checksum mismatch in the record at byte {pos}")
            pos = body + length
            if meta is None:
                if kind != b"M":
                    raise ValueError("the first record is not the metadata")
                meta = json.loads(payload.decode("utf-8"))
                if not isinstance(meta, dict):
                    raise ValueError("metadata is not a JSON object")
                check_format(meta, file)
                spec = spec_from_metadata(meta)
                chunks = {name: [] for name, _, _ in spec}
                where = "chunk"
            elif kind == b"C":
                side, arrays = _decode_chunk(payload, spec, frames)
                for name in chunks:
                    chunks[name].append(arrays[name])
                frames += int(side["frames"])
                events += side.get("events", [])
                faults += side.get("faults", [])
                gaps += side.get("gaps", [])
            elif kind == b"E":
                end = json.loads(payload.decode("utf-8"))
            else:
                raise ValueError("a second metadata record")
    except ConfigError:
        raise
    except Exception as e:
        raise ConfigError(file, where, f"corrupt recording ({type(e).__name__}: {e})", EXPECTED) from None
    if meta is None:
        raise ConfigError(file, "metadata", "the recording stopped before its metadata was written", EXPECTED)
    arrays = {}
    for name, dtype, shape in spec:
        parts = chunks[name]
        arrays[name] = np.concatenate(parts) if parts else np.zeros((0, *shape), dtype=dtype)
    meta = dict(meta)
    meta.update(frames=frames, duration_s=frames * float(meta["dt"]), events=events, faults=faults, gaps=gaps,
                complete=end is not None, torn_bytes=torn,
                arrays={name: {"dtype": dt, "shape": [frames, *shape], "encoding": _encoding_of(dt)}
                        for name, dt, shape in spec})
    if end is not None:
        meta["closed_utc"] = end.get("closed_utc")
    return meta, arrays


def check_format(meta: dict, file: str) -> int:
    """The metadata's format version (ConfigError for a foreign file or a version this build cannot read)."""
    if meta.get("format") != FORMAT_NAME:
        raise ConfigError(file, "format", "not a whap-console recording", EXPECTED)
    version = meta.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ConfigError(file, "format_version", f"invalid value {version!r}", f"1 … {FORMAT_VERSION}")
    if version > FORMAT_VERSION:
        raise ConfigError(file, "format_version", f"version {version} is newer than this whap-console reads "
                          f"({FORMAT_VERSION})", "upgrade whap-console")
    return version


def read_v1(path, file: str) -> tuple[dict, dict[str, np.ndarray]]:
    """Read a version-1 recording (a zip written once at the end of the session)."""
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise ConfigError(file, None, f"not a recording or damaged ({e})", EXPECTED) from None
    member = "metadata.json"
    with zf:
        try:
            meta = json.loads(zf.read(member).decode("utf-8"))
            if not isinstance(meta, dict):
                raise ConfigError(file, "format", "not a whap-console recording", EXPECTED)
            version = check_format(meta, file)
            if version != 1:
                raise ConfigError(file, "format_version", f"a zip container of version {version}",
                                  "version 1 in a zip container")
            frames = int(meta["frames"])
            arrays = {}
            for name, spec in meta["arrays"].items():
                member = f"arrays/{name}.bin"
                shape = tuple(int(s) for s in spec["shape"])
                if not shape or shape[0] != frames:
                    raise ValueError(f"shape {shape} does not match {frames} frames")
                arrays[name] = decode_array(zf.read(member), spec["dtype"], shape, spec["encoding"])
        except ConfigError:
            raise
        except Exception as e:  # zlib/CRC errors, truncation, bad JSON, missing keys ...
            raise ConfigError(file, member, f"corrupt recording ({type(e).__name__}: {e})", EXPECTED) from None
    meta.setdefault("complete", True)
    return meta, arrays
