"""The recorder: writes a simulation's snapshots crash-safe, as they come (format: :mod:`.codec`).

::

    rec = Recorder(path, sim, scenario=None)   # checks the destination, writes the metadata now (fsync)
    rec.append(snap)                           # every control step (a ControlLoop subscriber), O(1), ~tens of µs
    rec.close() -> Path                        # the last chunk and the end record; later append() calls are ignored
    rec.discard()                              # stop and delete the file

What is recorded, per frame (one :class:`~whap_console.sim.simulation.Snapshot` per control step):
``t, step, q, qd_ref, qd_filtered, qd_applied, twist, readings, valid, gain_pos, gain_neg, clearance,
manipulability, damping, near_singular, at_limit`` exactly (float64), the ground-truth display values
``sensor_distance, clearance_by_link, closest_points`` as float32 (µm precision), and, as JSON, the
``faults`` (stored when they change) and the ``events`` (scene changes; the per-step ``near_singular``
warning is rebuilt from ``near_singular``).

Crash safety: frames are buffered in memory and a background thread appends them to the file as one chunk
every :data:`FLUSH_INTERVAL_S` (0.5 s; a full buffer of :data:`CHUNK_FRAMES` is written at once), so a
``kill -9`` loses at most the last half second. The file is the target itself (no temporary file), so
whatever was written is found under the name the user gave.

Threading (console): create the Recorder in the loop thread, where the simulation lives, and subscribe it;
``close()`` may be called from any thread (the last chunk is written in the caller, not in the loop).
"""

from __future__ import annotations

import os
import threading
import weakref
from pathlib import Path
from typing import Any

import numpy as np

from whap_console.core.errors import ConfigError
from whap_console.io.recording import codec
from whap_console.sim.simulation import Simulation, Snapshot

CHUNK_FRAMES = 512  #: frames buffered at most before a chunk is written from append()
FLUSH_INTERVAL_S = 0.5  #: [s] the background thread writes buffered frames at least this often


def check_destination(path: str | Path, probe: bool = False) -> Path:
    """Raise :class:`ConfigError` unless ``path`` can be written as a recording file: not a folder, in an
    existing folder where this process may create files. ``probe``: also open it for writing (creating and
    removing it if it did not exist; an existing file is left as it is) — the CLI does this before it starts
    the console, which catches read-only file systems and permission rules ``os.access`` does not see."""
    p = Path(path)
    expected = "a file path in an existing, writable folder (e.g. run.whaprec)"
    if p.is_dir():
        raise ConfigError(p, None, "is a folder, not a file", expected)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(p, None, "folder does not exist", expected)
    if p.exists() and not os.access(p, os.W_OK):
        raise ConfigError(p, None, "file is not writable", expected)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(p, None, "folder is not writable", expected)
    if probe:
        existed = p.exists()
        try:
            with open(p, "ab"):
                pass
            if not existed:
                p.unlink()
        except OSError as e:
            raise ConfigError(p, None, f"cannot write: {e.strerror or e}", expected) from None
    return p


class Recorder:
    """Records a simulation at the control rate into one crash-safe file.

    Args:
        path: the file to write (its folder must exist and be writable); ``.whaprec`` by convention. An
            existing file is replaced.
        sim: the simulation; its start state (:meth:`Simulation.state`), configuration, sensor model and fault
            hooks are captured now, so that :func:`~whap_console.io.recording.resimulate` can replay from here.
        scenario: where the scene came from (name, description, input mapping and its TOML are kept); the
            recorded start scene is always the simulation's actual current one.
        flush_interval: [s] the longest buffered frames wait before they are written (≤ 1 s).
    """

    def __init__(self, path: str | Path, sim: Simulation, scenario=None, flush_interval: float = FLUSH_INTERVAL_S):
        from whap_console.io.scenario import scenario_from_simulation, scenario_to_toml

        self.path = check_destination(path)
        if not 0 < flush_interval <= 1.0:
            raise ConfigError(None, "flush_interval", f"got {flush_interval!r}", "0 < interval ≤ 1 s")
        self._lock = threading.Lock()  # the buffer (append / swap)
        self._io_lock = threading.Lock()  # the file (chunks in order)
        n, m = sim.robot.n, sim.skin.count
        links = list(sim.clearance_model.links)
        self._spec = codec.record_fields(n, m, len(links))
        self._dtype = np.dtype([(name, dt, shape) for name, dt, shape in self._spec])
        self._chunk_frames = int(CHUNK_FRAMES)
        self._buf = np.zeros(self._chunk_frames, dtype=self._dtype)
        self._views = {name: self._buf[name] for name, _, _ in self._spec}
        self._k = 0
        self._frames = 0  # appended
        self._first = 0  # first frame of the buffer
        self._side = self._new_side()
        self._faults_key = "[]"
        self._prev_step = int(sim.step_index)
        self._closed = False
        self._result: Path | None = None
        self.error: Exception | None = None  #: a write error of the background thread (close() raises it)

        start_sc = scenario_from_simulation(sim, name=getattr(scenario, "name", None) or "recording",
                                            description=getattr(scenario, "description", "") or "")
        if scenario is not None:
            start_sc.input_mapping = scenario.input_mapping
        cal = sim.calibration
        state = sim.state()
        self.metadata: dict[str, Any] = {
            "format": codec.FORMAT_NAME,
            "format_version": codec.FORMAT_VERSION,
            "package_version": codec.package_version(),
            "created_utc": codec.utc_now(),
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
            "start": codec.state_to_json(state),
            "calibration": {"c_min": [float(v) for v in cal.c_min], "c_max": [float(v) for v in cal.c_max],
                            "d_min": float(cal.d_min), "d_max": float(cal.d_max), "d_far": float(cal.d_far)},
            "sensor_model": sim.physics.describe(),
            "sensor_physics": dict(sim.physics.describe()["params"]),  # as in version 1
            "fault_hooks": _capture_hooks(sim),
            "record_fields": {name: {"dtype": dt, "shape": list(shape)} for name, dt, shape in self._spec},
        }
        try:
            self._fh = open(self.path, "wb")  # noqa: SIM115 (kept open while recording)
            self._fh.write(codec.MAGIC + codec.metadata_record(self.metadata))
            self._fh.flush()
            os.fsync(self._fh.fileno())
        except OSError as e:
            raise ConfigError(self.path, None, f"cannot write: {e.strerror or e}",
                              "a file path in an existing, writable folder") from None
        self._finalizer = weakref.finalize(self, _close_quietly, self._fh)
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=_flush_loop, args=(weakref.ref(self), self._stop, flush_interval),
                                         name="whap-recorder-flush", daemon=True)
        self._flusher.start()

    @staticmethod
    def _new_side() -> dict:
        return {"events": [], "faults": [], "gaps": []}

    # --- recording ------------------------------------------------------------------------------
    @property
    def frames(self) -> int:
        return self._frames

    @property
    def closed(self) -> bool:
        return self._closed

    def append(self, snap: Snapshot) -> None:
        """Add one step's snapshot (no-op once closed)."""
        full = False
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
                self._side["events"].append([frame, codec.event_to_json(ev)])
            fk = codec.enc(list(snap.faults))
            key = repr(fk)
            if key != self._faults_key:
                self._side["faults"].append([frame, fk])
                self._faults_key = key
            expected = 1 if reset else self._prev_step + 1
            if int(snap.step) != expected:
                self._side["gaps"].append(frame)
            self._prev_step = int(snap.step)
            self._k += 1
            self._frames += 1
            full = self._k == self._chunk_frames
        if full:
            self.flush()

    def flush(self) -> None:
        """Write the buffered frames as one chunk now (the background thread calls it every interval)."""
        with self._io_lock:
            with self._lock:
                if self._k == 0 or self._fh.closed:
                    return
                data = self._buf[:self._k].copy()
                side = {"first": self._first, "frames": self._k, **self._side}
                self._first += self._k
                self._k = 0
                self._side = self._new_side()
            record = codec.chunk_record(self._spec, data, side)
            self._fh.write(record)
            self._fh.flush()

    def discard(self) -> None:
        """Stop and delete the file."""
        with self._lock:
            self._closed = True
        self._stop.set()
        with self._io_lock:
            self._finalizer()
        self.path.unlink(missing_ok=True)

    def close(self) -> Path:
        """Write the last frames and the end record, sync the file and return its path. Idempotent."""
        with self._lock:
            if self._closed:
                if self._result is None:
                    raise ConfigError(self.path, None, "recorder was discarded")
                return self._result
            self._closed = True
        self._stop.set()
        try:
            self.flush()
            with self._io_lock:
                self._fh.write(codec.end_record(self._frames))
                self._fh.flush()
                os.fsync(self._fh.fileno())
        except OSError as e:
            self.error = self.error or e
        finally:
            with self._io_lock:
                self._finalizer()
        if self.error is not None:
            raise ConfigError(self.path, None, f"recording incomplete, a write failed: {self.error}",
                              "a writable folder with free space")
        self._result = self.path
        return self.path

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()


def _flush_loop(ref: weakref.ref, stop: threading.Event, interval: float) -> None:
    while not stop.wait(interval):
        rec = ref()
        if rec is None:
            return
        try:
            rec.flush()
        except (OSError, ValueError) as e:  # disk full, file closed under us: close() reports it
            rec.error = rec.error or e
            return
        finally:
            del rec


def _close_quietly(fh) -> None:
    try:
        if not fh.closed:
            fh.close()
    except OSError:
        pass


def _capture_hooks(sim: Simulation) -> dict:
    """Class name and full state of the simulation's fault injector and monitor (if any)."""
    out: dict[str, Any] = {}
    for key, hook in (("injector", sim.fault_injector), ("monitor", sim.fault_monitor)):
        if hook is None:
            out[key] = None
            continue
        entry: dict[str, Any] = {"class": f"{type(hook).__module__}.{type(hook).__qualname__}"}
        try:
            entry["state"] = codec.capture_state(hook)
        except TypeError as e:
            entry["state"] = None
            entry["problem"] = str(e)
        out[key] = entry
    return out
