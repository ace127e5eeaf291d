"""Recording, loading, replaying and re-simulating runs.

API::

    rec = Recorder(path, sim, scenario=None)   # captures the start state of `sim` now
    rec.append(snap)                           # every control step (a ControlLoop subscriber), O(1), ~tens of µs
    rec.close() -> Path                        # writes ONE file atomically; later append() calls are ignored
    r = load_recording(path)                   # -> Recording (ConfigError naming the file if bad or corrupt)
    r.metadata, r.frames, r.arrays[name]       # arrays are (N, ...) per frame
    r.snapshot(i)                              # a simulation.Snapshot rebuilt from frame i (same attributes)
    r.obstacles_at(i), r.obstacle_state_index(i), r.strategy_at(i), r.faults_at(i), r.events_at(i)
    r.scenario(), r.elapsed(), r.dt, r.duration, r.joint_names, r.sensor_names
    snaps = resimulate(r)                      # re-runs the simulation: q, readings, qd_filtered bit for bit
    compare_resimulation(r, snaps)             # {field: first differing frame or None}
    cur = ReplayCursor(r, speed=1.0, loop=False)   # for the console (pure logic, no viser):
    cur.play() / pause() / toggle() / seek(i) / seek_time(t) / step(k) / set_speed(s)
    cur.advance(wall_dt) -> bool               # call from a timer; True when the frame changed
    cur.index, cur.frames, cur.time, cur.at_end, cur.playing, cur.snapshot(), cur.obstacles(),
    cur.obstacles_changed()                    # rebuild obstacle meshes only when True

What is recorded, per frame (one :class:`~whap_console.sim.simulation.Snapshot` per control step):
``t, step, q, qd_ref, qd_filtered, qd_applied, twist, readings, valid, gain_pos, gain_neg, clearance,
manipulability, damping, near_singular, at_limit`` exactly (float64), the ground-truth display values
``sensor_distance, clearance_by_link, closest_points`` as float32 (µm precision), and, as JSON, the
``faults`` (stored when they change) and the ``events`` (scene changes: obstacles, strategy, frame, set_q,
reset, fault events ...; the per-step ``("near_singular", None)`` warning is rebuilt from ``near_singular``).
``gain`` and ``distance_estimate`` are recomputed exactly on load (from ``qd_ref``/gains and from the
readings with the recorded calibration).

Metadata (``Recording.metadata``): ``format``, ``format_version``, ``package_version``, ``created_utc``,
``scenario_toml`` (the scene when recording started, from :func:`scenario.scenario_from_simulation`; name,
description and input mapping from the ``scenario`` argument when given), ``source_scenario`` (the given
scenario's file and TOML, or None), ``seed``, ``dt``, ``joint_names``, ``sensor_names``, ``link_names``,
``strategy``, ``twist_frame``, ``start`` (q, t, step, noise generator state, command-delay pipeline,
obstacles — everything needed to re-simulate from the middle of a session), ``calibration``,
``sensor_physics``, ``fault_hooks`` (class and full state of the :mod:`whap_console.core.faults` injector and
monitor, so a run with injected faults re-simulates too), ``frames``, ``duration_s``, ``gaps`` (frames after which snapshots
were missed), ``arrays`` (dtype/shape/encoding of each array), ``events``, ``faults``.

File format (``FORMAT_VERSION = 1``, extension ``.whaprec`` by convention): a zip container (deflate) with
``metadata.json`` (UTF-8 JSON; floats written with repr, so exact) and one member ``arrays/<name>.bin`` per
array: the raw little-endian values, delta-coded along time as unsigned integers of the same width (lossless,
wrapping) and byte-shuffled (all first bytes, then all second bytes, ...), which lets deflate squeeze the
slowly varying high bytes. ``unzip -p run.whaprec metadata.json`` shows the metadata.

Threading (console): create the Recorder in the loop thread, where the simulation lives, and subscribe it::

    def start(loop):
        holder["rec"] = rec = Recorder(path, loop.sim, scenario)
        loop.subscribe(rec.append)
    loop.post(Call(start))
    ...
    holder["rec"].close()     # from the UI/worker thread: thread-safe, the compression runs in the caller,
                              # never blocks the loop; append() after close() is a no-op

Long recordings spill to a temporary file beside the target every 512 frames, so memory stays small.
"""

from __future__ import annotations

import bisect
import datetime as _dt
import json
import math
import os
import tempfile
import threading
import weakref
import zipfile
from collections import deque
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from whap_console.core.errors import ConfigError
from whap_console.core.obstacles import Obstacle
from whap_console.sim.simulation import Simulation, Snapshot

FORMAT_VERSION = 1
FORMAT_NAME = "whap-console recording"
CHUNK_FRAMES = 512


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

        pyproject = Path(__file__).resolve().parent.parent / "pyproject.toml"
        return str(tomllib.loads(pyproject.read_text())["project"]["version"]) + "+source"
    except Exception:
        return "unknown"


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


def _enc(v: Any, strict: bool = False) -> Any:
    """A JSON-ready, exactly invertible (:func:`_dec`) form of ``v``: obstacles, arrays (with dtype), numpy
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
    if isinstance(v, tuple):
        return {"__tuple__": [_enc(x, strict) for x in v]}
    if isinstance(v, list):
        return [_enc(x, strict) for x in v]
    if isinstance(v, (set, frozenset)):
        return {"__frozenset__" if isinstance(v, frozenset) else "__set__": [_enc(x, strict) for x in sorted(v)]}
    if isinstance(v, dict):
        if all(isinstance(k, str) for k in v) and not any(k.startswith("__") for k in v):
            return {k: _enc(x, strict) for k, x in v.items()}
        return {"__items__": [[_enc(k, strict), _enc(x, strict)] for k, x in v.items()]}
    if isinstance(v, np.random.Generator):
        return {"__generator__": _enc(v.bit_generator.state, strict)}
    if strict:
        raise TypeError(f"cannot record a {type(v).__name__}")
    return {"__repr__": repr(v)}


def _dec(v: Any) -> Any:
    if isinstance(v, list):
        return [_dec(x) for x in v]
    if isinstance(v, dict):
        if "__obstacle__" in v:
            return obstacle_from_json(v["__obstacle__"])
        if "__ndarray__" in v:
            return np.array(v["__ndarray__"], dtype=v["dtype"]).reshape(v.get("shape", -1))
        if "__tuple__" in v:
            return tuple(_dec(x) for x in v["__tuple__"])
        if "__set__" in v:
            return {_dec(x) for x in v["__set__"]}
        if "__frozenset__" in v:
            return frozenset(_dec(x) for x in v["__frozenset__"])
        if "__items__" in v:
            return {_hashable(_dec(k)): _dec(x) for k, x in v["__items__"]}
        if "__generator__" in v:
            state = _dec(v["__generator__"])
            g = np.random.Generator(getattr(np.random, state["bit_generator"])())
            g.bit_generator.state = state
            return g
        if "__repr__" in v:
            return v["__repr__"]
        return {k: _dec(x) for k, x in v.items()}
    return v


def _hashable(k: Any) -> Any:
    return tuple(_hashable(x) for x in k) if isinstance(k, list) else k


def capture_state(obj: Any, skip: tuple[str, ...] = ("on_event",)) -> dict:
    """Every attribute of ``obj`` (e.g. a fault injector or monitor) in :func:`_enc` form; ``TypeError`` if an
    attribute cannot be recorded exactly."""
    return {k: _enc(v, strict=True) for k, v in vars(obj).items() if k not in skip}


def restore_state(obj: Any, state: dict) -> None:
    for k, v in state.items():
        setattr(obj, k, _dec(v))


# --------------------------------------------------------------------------------------------- arrays


def _fields(n: int, m: int, links: int) -> list[tuple[str, str, tuple]]:
    """(name, dtype, per-frame shape) of the recorded arrays."""
    return [("t", "<f8", ()), ("step", "<i8", ()), ("q", "<f8", (n,)), ("qd_ref", "<f8", (n,)),
            ("qd_filtered", "<f8", (n,)), ("qd_applied", "<f8", (n,)), ("twist", "<f8", (6,)),
            ("readings", "<f8", (m,)), ("valid", "|b1", (m,)), ("gain_pos", "<f8", (n,)),
            ("gain_neg", "<f8", (n,)), ("clearance", "<f8", ()), ("manipulability", "<f8", ()),
            ("damping", "<f8", ()), ("near_singular", "|b1", ()), ("at_limit", "|b1", (n,)),
            ("sensor_distance", "<f4", (m,)), ("clearance_by_link", "<f4", (links,)),
            ("closest_points", "<f4", (2, 3))]


def encode_array(a: np.ndarray) -> tuple[bytes, str]:
    """Lossless delta + byte-shuffle coding of ``a`` ``(N, ...)`` (see the module docstring)."""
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


# --------------------------------------------------------------------------------------------- recorder


class Recorder:
    """Records a simulation at the control rate into one compact file.

    Args:
        path: the file to write (its folder must exist); ``.whaprec`` by convention.
        sim: the simulation; its start state (pose, noise generator, delay pipeline, obstacles, config) is
            captured now, so that :func:`resimulate` can replay from here.
        scenario: where the scene came from (name, description, input mapping and its TOML are kept); the
            recorded start scene is always the simulation's actual current one.
    """

    def __init__(self, path: str | Path, sim: Simulation, scenario=None):
        from whap_console.io.scenario import scenario_from_simulation, scenario_to_toml

        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise ConfigError(self.path, None, "folder does not exist", "a path in an existing folder")
        self._lock = threading.Lock()
        n, m = sim.robot.n, sim.skin.count
        links = list(sim.clearance_model.links)
        self._spec = _fields(n, m, len(links))
        self._dtype = np.dtype([(name, dt, shape) for name, dt, shape in self._spec])
        self._chunk = np.zeros(CHUNK_FRAMES, dtype=self._dtype)
        self._views = {name: self._chunk[name] for name, _, _ in self._spec}
        self._k = 0
        self._frames = 0
        self._spill_path: Path | None = None
        self._spill_file = None
        self._finalizer = None
        self._events: list = []
        self._faults: list = []
        self._faults_key = "[]"
        self._gaps: list[int] = []
        self._prev_step = int(sim.step_index)
        self._closed = False
        self._result: Path | None = None

        start_sc = scenario_from_simulation(sim, name=getattr(scenario, "name", None) or "recording",
                                            description=getattr(scenario, "description", "") or "")
        if scenario is not None:
            start_sc.input_mapping = scenario.input_mapping
        pipeline = getattr(sim, "_pipeline", deque())
        params = sim.physics.params
        cal = sim.calibration
        self.metadata: dict[str, Any] = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "package_version": package_version(),
            "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "scenario_toml": scenario_to_toml(start_sc),
            "source_scenario": None if scenario is None else {"source": scenario.source,
                                                               "toml": scenario_to_toml(scenario)},
            "seed": int(sim.config.seed),
            "dt": float(sim.config.dt),
            "joint_names": list(sim.robot.joint_names),
            "sensor_names": list(sim.skin.names),
            "link_names": links,
            "strategy": sim.config.strategy,
            "twist_frame": sim.config.twist_frame,
            "start": {
                "q": [float(v) for v in sim.q], "t": float(sim.t), "step": int(sim.step_index),
                "seed": int(sim.config.seed), "strategy": sim.config.strategy,
                "twist_frame": sim.config.twist_frame,
                "rng_state": _enc(sim.rng.bit_generator.state),
                "pipeline": [[float(v) for v in a] for a in pipeline],
                "obstacles": [obstacle_to_json(o) for o in sim.obstacles],
            },
            "calibration": {"c_min": [float(v) for v in cal.c_min], "c_max": [float(v) for v in cal.c_max],
                            "d_min": float(cal.d_min), "d_max": float(cal.d_max), "d_far": float(cal.d_far)},
            "sensor_physics": {f.name: float(getattr(params, f.name)) for f in fields(params)},
            "fault_hooks": _capture_hooks(sim),
        }

    # --- recording ------------------------------------------------------------------------------
    @property
    def frames(self) -> int:
        return self._frames

    @property
    def closed(self) -> bool:
        return self._closed

    def append(self, snap: Snapshot) -> None:
        """Add one step's snapshot (no-op once closed)."""
        with self._lock:
            if self._closed:
                return
            k, v, frame = self._k, self._views, self._frames
            for name in ("t", "step", "clearance", "manipulability", "damping", "near_singular"):
                v[name][k] = getattr(snap, name)
            for name in ("q", "qd_ref", "qd_filtered", "qd_applied", "twist", "readings", "valid", "gain_pos",
                         "gain_neg", "at_limit", "sensor_distance", "clearance_by_link"):
                v[name][k] = getattr(snap, name)
            v["closest_points"][k] = np.nan if snap.closest_points is None else snap.closest_points
            reset = False
            for ev in snap.events:
                kind = ev[0] if isinstance(ev, (tuple, list)) and ev else ev
                if kind == "near_singular":
                    continue
                reset = reset or kind == "reset"
                self._events.append([frame, _enc(list(ev) if isinstance(ev, (tuple, list)) else [ev])])
            fk = json.dumps(_enc(list(snap.faults)))
            if fk != self._faults_key:
                self._faults.append([frame, json.loads(fk)])
                self._faults_key = fk
            expected = 1 if reset else self._prev_step + 1
            if int(snap.step) != expected:
                self._gaps.append(frame)
            self._prev_step = int(snap.step)
            self._k += 1
            self._frames += 1
            if self._k == CHUNK_FRAMES:
                self._flush_locked()

    def _flush_locked(self) -> None:
        if self._k == 0:
            return
        if self._spill_file is None:
            fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".partial")
            self._spill_file = os.fdopen(fd, "wb")
            self._spill_path = Path(tmp)
            self._finalizer = weakref.finalize(self, _remove_quietly, self._spill_file, Path(tmp))
        self._spill_file.write(self._chunk[:self._k].tobytes())
        self._k = 0

    def discard(self) -> None:
        """Stop without writing anything (temporary data removed)."""
        with self._lock:
            self._closed = True
            if self._finalizer is not None:
                self._finalizer()

    def close(self) -> Path:
        """Write the file atomically (temp file + rename) and return its path. Idempotent."""
        with self._lock:
            if self._closed:
                if self._result is None:
                    raise ConfigError(self.path, None, "recorder was discarded")
                return self._result
            self._closed = True
            frames = self._frames
            if self._spill_file is not None:
                self._flush_locked()
                self._spill_file.flush()
                self._spill_file.close()
                data = np.memmap(self._spill_path, dtype=self._dtype, mode="r", shape=(frames,)) if frames \
                    else np.zeros(0, self._dtype)
            else:
                data = self._chunk[:self._k].copy()
        try:
            meta = dict(self.metadata)
            meta.update(frames=frames, duration_s=frames * meta["dt"], events=self._events, faults=self._faults,
                        gaps=self._gaps, arrays={})
            blobs = {}
            for name, dt, shape in self._spec:
                raw, encoding = encode_array(np.ascontiguousarray(data[name]))
                blobs[name] = raw
                meta["arrays"][name] = {"dtype": dt, "shape": [frames, *shape], "encoding": encoding}
            del data
            self._write(meta, blobs)
        finally:
            if self._finalizer is not None:
                self._finalizer()
        self.metadata = meta
        self._result = self.path
        return self.path

    def _write(self, meta: dict, blobs: dict[str, bytes]) -> None:
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
                    zf.writestr("metadata.json", json.dumps(meta, ensure_ascii=False, indent=1))
                    for name, raw in blobs.items():
                        zf.writestr(f"arrays/{name}.bin", raw)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            _remove_quietly(None, Path(tmp))
            raise

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()


def _capture_hooks(sim: Simulation) -> dict:
    """Class name and full state of the simulation's fault injector and monitor (if any)."""
    out: dict[str, Any] = {}
    for key, hook in (("injector", sim.fault_injector), ("monitor", sim.fault_monitor)):
        if hook is None:
            out[key] = None
            continue
        entry: dict[str, Any] = {"class": f"{type(hook).__module__}.{type(hook).__qualname__}"}
        try:
            entry["state"] = capture_state(hook)
        except TypeError as e:
            entry["state"] = None
            entry["problem"] = str(e)
        out[key] = entry
    return out


def _remove_quietly(fh, path: Path) -> None:
    try:
        if fh is not None and not fh.closed:
            fh.close()
    except OSError:
        pass
    try:
        path.unlink()
    except OSError:
        pass


# --------------------------------------------------------------------------------------------- recording


class Recording:
    """A loaded recording. ``arrays[name]`` is ``(frames, ...)``; ``gain`` is added (derived, exact)."""

    def __init__(self, metadata: dict, arrays: dict[str, np.ndarray], path: str | Path | None = None):
        self.metadata = metadata
        self.arrays = arrays
        self.path = None if path is None else Path(path)
        self.frames = int(metadata["frames"])
        if "gain" not in arrays and "qd_ref" in arrays:
            arrays["gain"] = np.where(arrays["qd_ref"] >= 0, arrays["gain_pos"], arrays["gain_neg"])
        self._events: dict[int, list] = {}
        for frame, ev in metadata.get("events", []):
            self._events.setdefault(int(frame), []).append(tuple(_dec(ev)))
        start = metadata["start"]
        self._obstacle_frames = [-1]
        self._obstacle_states: list[list] = [[obstacle_from_json(o) for o in start["obstacles"]]]
        self._strategy_frames = [-1]
        self._strategies = [start["strategy"]]
        for frame in sorted(self._events):
            for ev in self._events[frame]:
                if ev[0] == "obstacles":
                    if self._obstacle_frames[-1] == frame:
                        self._obstacle_states[-1] = list(ev[1])
                    else:
                        self._obstacle_frames.append(frame)
                        self._obstacle_states.append(list(ev[1]))
                elif ev[0] == "strategy":
                    if self._strategy_frames[-1] == frame:
                        self._strategies[-1] = ev[1]
                    else:
                        self._strategy_frames.append(frame)
                        self._strategies.append(ev[1])
        self._fault_frames = [int(f) for f, _ in metadata.get("faults", [])]
        self._fault_lists = [[tuple(x) if isinstance(x, list) else x for x in _dec(fl)]
                             for _, fl in metadata.get("faults", [])]
        self._calibration = None

    # --- description ----------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        return float(self.metadata["dt"])

    @property
    def duration(self) -> float:
        """Recorded time [s] (frames × dt)."""
        return self.frames * self.dt

    @property
    def joint_names(self) -> list[str]:
        return list(self.metadata["joint_names"])

    @property
    def sensor_names(self) -> list[str]:
        return list(self.metadata["sensor_names"])

    def elapsed(self) -> np.ndarray:
        """``(N,)`` time since the recording started [s], monotonic (``t`` restarts at a reset)."""
        return (np.arange(self.frames) + 1) * self.dt

    def _index(self, i: int) -> int:
        i = int(i)
        if i < 0:
            i += self.frames
        if not 0 <= i < self.frames:
            raise IndexError(f"frame {i} out of range (recording has {self.frames} frames)")
        return i

    # --- per frame ------------------------------------------------------------------------------
    def events_at(self, i: int) -> list:
        """Scene changes applied before frame ``i``'s step (as in ``Snapshot.events``, without warnings)."""
        return list(self._events.get(self._index(i), []))

    def obstacle_state_index(self, i: int) -> int:
        """A number that changes exactly when the obstacles change (for the console: rebuild meshes)."""
        return bisect.bisect_right(self._obstacle_frames, self._index(i)) - 1

    def obstacles_at(self, i: int) -> list[Obstacle]:
        """The obstacles in force at frame ``i`` (copies)."""
        return [o.copy() for o in self._obstacle_states[self.obstacle_state_index(i)]]

    def strategy_at(self, i: int) -> str:
        return self._strategies[bisect.bisect_right(self._strategy_frames, self._index(i)) - 1]

    def faults_at(self, i: int) -> list:
        k = bisect.bisect_right(self._fault_frames, self._index(i)) - 1
        return list(self._fault_lists[k]) if k >= 0 else []

    def calibration(self):
        if self._calibration is None:
            from whap_console.core.sensor_physics import Calibration

            c = self.metadata["calibration"]
            self._calibration = Calibration(np.array(c["c_min"], float), np.array(c["c_max"], float),
                                            c["d_min"], c["d_max"], c["d_far"])
        return self._calibration

    def snapshot(self, i: int) -> Snapshot:
        """Frame ``i`` as a :class:`~whap_console.sim.simulation.Snapshot` (negative indices count from the end)."""
        i = self._index(i)
        a = self.arrays
        cp = a["closest_points"][i].astype(float)
        events = self.events_at(i)
        if a["near_singular"][i]:
            events.append(("near_singular", None))
        readings = a["readings"][i].copy()
        return Snapshot(
            t=float(a["t"][i]), step=int(a["step"][i]), q=a["q"][i].copy(), qd_ref=a["qd_ref"][i].copy(),
            qd_filtered=a["qd_filtered"][i].copy(), qd_applied=a["qd_applied"][i].copy(),
            twist=a["twist"][i].copy(), readings=readings, valid=a["valid"][i].copy(),
            gain_pos=a["gain_pos"][i].copy(), gain_neg=a["gain_neg"][i].copy(), gain=a["gain"][i].copy(),
            sensor_distance=a["sensor_distance"][i].astype(float),
            distance_estimate=self.calibration().distance_estimate(readings),
            clearance=float(a["clearance"][i]), clearance_by_link=a["clearance_by_link"][i].astype(float),
            closest_points=None if np.isnan(cp).any() else cp, manipulability=float(a["manipulability"][i]),
            damping=float(a["damping"][i]), near_singular=bool(a["near_singular"][i]),
            at_limit=a["at_limit"][i].copy(), strategy=self.strategy_at(i), faults=self.faults_at(i),
            events=events)

    def scenario(self):
        """The scene when recording started (:class:`~whap_console.io.scenario.Scenario`; a recorded input mapping
        that no longer exists is dropped)."""
        from whap_console.io.scenario import _loads_toml, parse_scenario

        source = None if self.path is None else str(self.path)
        data = _loads_toml(self.metadata["scenario_toml"], source)
        mapping = data.get("input", {}).get("mapping") if isinstance(data.get("input"), dict) else None
        if isinstance(mapping, str) and not mapping.startswith("builtin:") and not Path(mapping).is_file():
            data.pop("input")  # the gamepad mapping of another machine does not matter for the scene
        return parse_scenario(data, source)


def load_recording(path: str | Path) -> Recording:
    """Read a recording file; a missing, foreign, truncated or corrupt file raises :class:`ConfigError`."""
    file = str(path)
    expected = "a whap-console recording (.whaprec)"
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise ConfigError(file, None, "file not found", expected) from None
    except IsADirectoryError:
        raise ConfigError(file, None, "is a directory", expected) from None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise ConfigError(file, None, f"not a recording or damaged ({e})", expected) from None
    member = "metadata.json"
    with zf:
        try:
            meta = json.loads(zf.read(member).decode("utf-8"))
            if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
                raise ConfigError(file, "format", "not a whap-console recording", expected)
            version = meta.get("format_version")
            if not isinstance(version, int) or version < 1:
                raise ConfigError(file, "format_version", f"invalid value {version!r}", "1")
            if version > FORMAT_VERSION:
                raise ConfigError(file, "format_version", f"version {version} is newer than this whap-console "
                                  f"reads ({FORMAT_VERSION})", "upgrade whap-console")
            frames = int(meta["frames"])
            arrays = {}
            for name, spec in meta["arrays"].items():
                member = f"arrays/{name}.bin"
                shape = tuple(int(s) for s in spec["shape"])
                if not shape or shape[0] != frames:
                    raise ValueError(f"shape {shape} does not match {frames} frames")
                arrays[name] = decode_array(zf.read(member), spec["dtype"], shape, spec["encoding"])
            member = "metadata.json"
            for need in ("t", "q", "readings", "qd_filtered", "twist"):
                if need not in arrays:
                    raise KeyError(f"array '{need}' missing")
            rec = Recording(meta, arrays, path)
        except ConfigError:
            raise
        except Exception as e:  # zlib/CRC errors, truncation, bad JSON, missing keys ...
            raise ConfigError(file, member, f"corrupt recording ({type(e).__name__}: {e})", expected) from None
    return rec


# --------------------------------------------------------------------------------------------- re-simulation

#: how an input event is re-applied to a simulation: kind -> fn(sim, *payload)
EVENT_HANDLERS: dict[str, Callable] = {
    "reset": lambda sim, q, seed: sim.reset(np.asarray(q, dtype=float), seed),
    "obstacles": lambda sim, obstacles: sim.set_obstacles(list(obstacles)),
    "strategy": lambda sim, name: sim.set_strategy(name),
    "frame": lambda sim, frame: sim.set_twist_frame(frame),
    "set_q": lambda sim, q: sim.set_q(np.asarray(q, dtype=float)),
    "contact_ack": lambda sim, link=None, obstacle=None: sim.acknowledge_contact(),  # the protective stop's release
    # fault injection and operator actions on the fault monitor (whap_console.core.faults)
    "fault_injected": lambda sim, i, kind, value: sim.fault_injector.inject(i, kind, value),
    "fault_removed": lambda sim, i: sim.fault_injector.clear(i),
    "fault_bypassed": lambda sim, i, kind=None: sim.fault_monitor.bypass(i),
    "fault_unbypassed": lambda sim, i: sim.fault_monitor.unbypass(i),
    "fault_acknowledged": lambda sim, i, kind=None: sim.fault_monitor.acknowledge(i),
    "fault_cleared": lambda sim, i: sim.fault_monitor.clear(i),
}
_HOOK_CLASSES = {"injector": "whap_console.core.faults.FaultInjector", "monitor": "whap_console.core.faults.FaultMonitor"}


def _restore_hooks(file, sim: Simulation, hooks: dict) -> None:
    if not any(hooks.get(k) for k in _HOOK_CLASSES):
        return
    for key, cls in _HOOK_CLASSES.items():
        entry = hooks.get(key)
        if entry and (entry.get("class") != cls or entry.get("state") is None):
            raise ConfigError(file, f"fault_hooks.{key}", f"{entry.get('class')} state was not recordable "
                              f"({entry.get('problem', 'unknown class')})", f"{cls} or none")
    from whap_console.core.faults import install_faults

    injector, monitor = install_faults(sim)
    for key, hook in (("injector", injector), ("monitor", monitor)):
        entry = hooks.get(key)
        if entry:
            restore_state(hook, entry["state"])
        elif key == "injector":
            sim.fault_injector = None
        else:
            sim.fault_monitor = None


def restore_start(rec: Recording, sim: Simulation) -> None:
    """Put ``sim`` (built from ``rec.scenario()``) in the recorded start state."""
    st = rec.metadata["start"]
    sim.config.seed = int(st["seed"])
    sim.q = np.array(st["q"], dtype=float)
    sim.t = float(st["t"])
    sim.step_index = int(st["step"])
    sim.rng.bit_generator.state = _dec(st["rng_state"])
    delay_steps = int(round(sim.config.command_delay / sim.config.dt))
    sim._pipeline = deque([np.array(a, dtype=float) for a in st["pipeline"]], maxlen=delay_steps + 1)
    sim.set_obstacles([obstacle_from_json(o) for o in st["obstacles"]])
    sim._scene_events.clear()


def resimulate(rec: Recording, handlers: dict[str, Callable] | None = None) -> list[Snapshot]:
    """Rebuild the simulation from the metadata, apply the recorded events at their frames and the recorded
    twists; returns one :class:`Snapshot` per frame, bit-identical in ``q``, ``readings``, ``qd_filtered``
    (and everything else) to the recorded run.

    Fault hooks (:mod:`whap_console.core.faults`) attached when recording started are rebuilt in their recorded
    state; injections and the operator's bypass/acknowledge/clear actions are replayed from their events.
    Events of kinds not in :data:`EVENT_HANDLERS` (or ``handlers``: kind -> ``fn(sim, *payload)``) are
    outputs (e.g. ``fault`` detections, warnings) and are skipped. Raises :class:`ConfigError` for a
    recording with gaps, with hooks whose state could not be recorded, or when the robot files no longer
    match. :func:`compare_resimulation` reports any difference.
    """
    from whap_console.core.sensor_physics import SensorPhysics, SensorPhysicsParams
    from whap_console.io.scenario import build_simulation

    file = None if rec.path is None else str(rec.path)
    meta = rec.metadata
    if meta.get("gaps"):
        raise ConfigError(file, "gaps", f"snapshots were missed before frames {meta['gaps'][:5]}",
                          "a continuous recording to re-simulate")
    apply = dict(EVENT_HANDLERS)
    apply.update(handlers or {})
    sc = rec.scenario()
    sim = build_simulation(sc, physics=SensorPhysics(SensorPhysicsParams(**meta["sensor_physics"])))
    if sim.robot.joint_names != meta["joint_names"] or sim.skin.names != meta["sensor_names"]:
        raise ConfigError(file, "joint_names", "the robot or skin files changed since the recording",
                          "the recorded URDF and skin")
    _restore_hooks(file, sim, meta.get("fault_hooks") or {})
    restore_start(rec, sim)
    twist = rec.arrays["twist"]
    out = []
    for i in range(rec.frames):
        for ev in rec._events.get(i, ()):
            fn = apply.get(ev[0])
            if fn is not None:
                fn(sim, *ev[1:])
        out.append(sim.step(twist[i]))
    return out


REPRODUCED_FIELDS = ("q", "readings", "qd_filtered", "qd_ref", "qd_applied", "gain_pos", "gain_neg", "valid",
                     "twist", "t", "step", "clearance")


def compare_resimulation(rec: Recording, snaps: list[Snapshot], names=REPRODUCED_FIELDS) -> dict[str, int | None]:
    """For each field, the first frame where ``snaps`` differs from the recording bit for bit (None: equal)."""
    out: dict[str, int | None] = {}
    for name in names:
        rec_a = rec.arrays[name]
        if len(snaps) != rec.frames:
            out[name] = min(len(snaps), rec.frames)
            continue
        sim_a = np.array([getattr(s, name) for s in snaps], dtype=rec_a.dtype).reshape(rec_a.shape)
        same = np.array([np.array_equal(x, y, equal_nan=x.dtype.kind == "f") for x, y in zip(rec_a, sim_a)]) \
            if rec.frames else np.ones(0, bool)
        bad = np.flatnonzero(~same)
        out[name] = int(bad[0]) if bad.size else None
    return out


# --------------------------------------------------------------------------------------------- replay


class ReplayCursor:
    """Play/pause/seek logic over a :class:`Recording` for the console (pure logic, no viser).

    ``index`` is the current frame. While playing, :meth:`advance` moves it by ``wall_dt · speed`` of
    recorded time (frame ``i`` is shown for ``dt``); at the end it stops (``loop=False``) or wraps.
    Typical UI wiring: a timeline slider ``0 … frames-1`` calls :meth:`seek`; a timer calls
    :meth:`advance` and, if it returns True, draws :meth:`snapshot` (and, when :meth:`obstacles_changed`,
    :meth:`obstacles`).
    """

    def __init__(self, recording: Recording, speed: float = 1.0, loop: bool = False):
        self.recording = recording
        self.speed = float(speed)
        self.loop = bool(loop)
        self.playing = False
        self.index = 0
        self._accum = 0.0  # recorded seconds since the current frame started
        self._shown_obstacle_state: int | None = None

    @property
    def frames(self) -> int:
        return self.recording.frames

    @property
    def at_end(self) -> bool:
        return self.frames == 0 or self.index >= self.frames - 1

    @property
    def time(self) -> float:
        """Elapsed recorded time at the current frame [s]."""
        return (self.index + 1) * self.recording.dt if self.frames else 0.0

    def set_speed(self, speed: float) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.speed = float(speed)

    def play(self) -> None:
        if self.frames == 0:
            return
        if self.at_end and not self.loop:
            self.seek(0)
        self.playing = True

    def pause(self) -> None:
        self.playing = False

    def toggle(self) -> bool:
        """Play if paused, pause if playing; returns ``playing``."""
        self.pause() if self.playing else self.play()
        return self.playing

    def seek(self, i: int) -> int:
        """Jump to frame ``i`` (clamped to the recording); returns the new index."""
        self.index = int(min(max(int(i), 0), max(self.frames - 1, 0)))
        self._accum = 0.0
        return self.index

    def seek_time(self, t: float) -> int:
        """Jump to the frame at elapsed recorded time ``t`` [s]."""
        return self.seek(int(math.floor(t / self.recording.dt + 1e-9)) - 1)

    def step(self, frames: int = 1) -> int:
        """Move ``frames`` frames (negative: back), clamped; for frame-by-frame buttons."""
        return self.seek(self.index + frames)

    def advance(self, wall_dt: float) -> bool:
        """Advance playback by ``wall_dt`` seconds of wall time; True if the frame changed."""
        if not self.playing or self.frames == 0 or not (wall_dt > 0):
            return False
        self._accum += wall_dt * self.speed
        dt = self.recording.dt
        n = int(self._accum / dt + 1e-9)  # tolerate float fuzz: 0.03 s at 10 ms is 3 frames
        if n == 0:
            return False
        self._accum = max(self._accum - n * dt, 0.0)
        old = self.index
        new = self.index + n
        if new >= self.frames:
            if self.loop:
                new %= self.frames
            else:
                new = self.frames - 1
                self.playing = False
                self._accum = 0.0
        self.index = new
        return new != old

    def snapshot(self) -> Snapshot:
        return self.recording.snapshot(self.index)

    def obstacles(self) -> list[Obstacle]:
        self._shown_obstacle_state = self.recording.obstacle_state_index(self.index)
        return self.recording.obstacles_at(self.index)

    def obstacles_changed(self) -> bool:
        """True if the obstacles at the current frame differ from those last returned by :meth:`obstacles`."""
        if self.frames == 0:
            return False
        return self.recording.obstacle_state_index(self.index) != self._shown_obstacle_state
