"""Loaded recordings and replay: :class:`Recording`, :func:`load_recording`, :class:`ReplayCursor`.

::

    r = load_recording(path)                   # -> Recording (ConfigError naming the file if bad or corrupt)
    r.metadata, r.frames, r.arrays[name]       # arrays are (N, ...) per frame
    r.complete                                 # False: the recorder was killed; the frames written so far
    r.snapshot(i)                              # a simulation.Snapshot rebuilt from frame i (same attributes)
    r.obstacles_at(i), r.obstacle_state_index(i), r.strategy_at(i), r.faults_at(i), r.events_at(i)
    r.scenario(), r.elapsed(), r.dt, r.duration, r.joint_names, r.sensor_names
    cur = ReplayCursor(r, speed=1.0, loop=False)   # for the console (pure logic, no viser):
    cur.play() / pause() / toggle() / seek(i) / seek_time(t) / step(k) / set_speed(s)
    cur.advance(wall_dt) -> bool               # call from a timer; True when the frame changed
    cur.index, cur.frames, cur.time, cur.at_end, cur.playing, cur.snapshot(), cur.obstacles(),
    cur.obstacles_changed()                    # rebuild obstacle meshes only when True

Both file versions load (:mod:`.codec`: 2, crash-safe; 1, the zip of earlier releases). The metadata is
checked before use: a recording without calibration, with fewer sensor or joint names than its arrays have
columns, or with a period that is zero, negative or not a number is one :class:`ConfigError` naming the
file and the field, never a ``KeyError`` or ``IndexError`` later.
"""

from __future__ import annotations

import bisect
import math
from pathlib import Path

import numpy as np

from whap_console.core.errors import ConfigError
from whap_console.core.events import SceneEvent
from whap_console.core.faults import FaultStatus
from whap_console.core.obstacles import Obstacle
from whap_console.io.recording import codec
from whap_console.io.recording.codec import EXPECTED, MAGIC, dec, obstacle_from_json
from whap_console.sim.simulation import DT_RANGE, Snapshot

#: arrays every recording must have
REQUIRED_ARRAYS = ("t", "step", "q", "qd_ref", "qd_filtered", "qd_applied", "twist", "readings", "valid",
                   "gain_pos", "gain_neg", "clearance", "manipulability", "damping", "near_singular", "at_limit",
                   "sensor_distance", "clearance_by_link", "closest_points")


def _fault_status(x):
    x = tuple(x) if isinstance(x, list) else x
    return FaultStatus(*x) if isinstance(x, tuple) and len(x) == 3 else x


class Recording:
    """A loaded recording. ``arrays[name]`` is ``(frames, ...)``; ``gain`` is added (derived, exact).

    ``events_at(i)`` are :class:`~whap_console.core.events.SceneEvent` values, ``faults_at(i)``
    :class:`~whap_console.core.faults.FaultStatus` values, as in the snapshots they were recorded from.
    """

    def __init__(self, metadata: dict, arrays: dict[str, np.ndarray], path: str | Path | None = None):
        self.metadata = metadata
        self.arrays = arrays
        self.path = None if path is None else Path(path)
        self.frames = int(metadata["frames"])
        if "gain" not in arrays and "qd_ref" in arrays:
            arrays["gain"] = np.where(arrays["qd_ref"] >= 0, arrays["gain_pos"], arrays["gain_neg"])
        self._events: dict[int, list] = {}
        for frame, ev in metadata.get("events", []):
            self._events.setdefault(int(frame), []).append(codec.event_from_json(ev))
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
        self._fault_lists = [[_fault_status(x) for x in dec(fl)]
                             for _, fl in metadata.get("faults", [])]
        self._calibration = None

    # --- description ----------------------------------------------------------------------------
    @property
    def complete(self) -> bool:
        """False if the recorder never closed the file (the process was killed): the frames are those written
        until then."""
        return bool(self.metadata.get("complete", True))

    @property
    def format_version(self) -> int:
        return int(self.metadata["format_version"])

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
            events.append(SceneEvent("near_singular", None))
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
        from whap_console.core.toml_reader import loads_toml
        from whap_console.io.scenario import parse_scenario

        source = None if self.path is None else str(self.path)
        data = loads_toml(self.metadata["scenario_toml"], source)
        mapping = data.get("input", {}).get("mapping") if isinstance(data.get("input"), dict) else None
        if isinstance(mapping, str) and not mapping.startswith("builtin:") and not Path(mapping).is_file():
            data.pop("input")  # the gamepad mapping of another machine does not matter for the scene
        return parse_scenario(data, source)


def validate_recording(file: str | None, meta: dict, arrays: dict[str, np.ndarray]) -> None:
    """Check what :class:`Recording` relies on; :class:`ConfigError` naming the field otherwise."""
    def bad(field, problem, expected):
        raise ConfigError(file, field, problem, expected)

    for need in REQUIRED_ARRAYS:
        if need not in arrays:
            bad(f"arrays.{need}", "missing", "every recorded array")
    frames = int(meta.get("frames", -1))
    for name, a in arrays.items():
        if a.shape[:1] != (frames,):
            bad(f"arrays.{name}", f"has {a.shape[0] if a.ndim else 0} rows", f"{frames} (the frame count)")
    dt = meta.get("dt")
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) \
            or not DT_RANGE[0] <= dt <= DT_RANGE[1]:
        bad("dt", f"invalid value {dt!r}", f"a period in [{DT_RANGE[0]:g}, {DT_RANGE[1]:g}] s")
    n, m = arrays["q"].shape[1], arrays["readings"].shape[1]
    for key, count in (("joint_names", n), ("sensor_names", m)):
        names = meta.get(key)
        if not isinstance(names, list) or not all(isinstance(s, str) for s in names):
            bad(key, f"got {type(names).__name__}", "a list of names")
        if len(names) != count:
            bad(key, f"has {len(names)} names for {count} columns", f"{count} names")
    for name in ("qd_ref", "qd_filtered", "qd_applied", "gain_pos", "gain_neg", "at_limit"):
        if arrays[name].shape[1:] != (n,):
            bad(f"arrays.{name}", f"shape {arrays[name].shape[1:]}", f"({n},) per frame")
    for name in ("valid", "sensor_distance"):
        if arrays[name].shape[1:] != (m,):
            bad(f"arrays.{name}", f"shape {arrays[name].shape[1:]}", f"({m},) per frame")
    cal = meta.get("calibration")
    if not isinstance(cal, dict):
        bad("calibration", "missing", "c_min, c_max, d_min, d_max, d_far")
    for key in ("c_min", "c_max"):
        v = cal.get(key)
        if not isinstance(v, list) or len(v) != m or not all(isinstance(x, (int, float)) for x in v):
            bad(f"calibration.{key}", f"got {type(v).__name__} of {len(v) if isinstance(v, list) else 0}",
                f"{m} numbers [V]")
    for key in ("d_min", "d_max", "d_far"):
        v = cal.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            bad(f"calibration.{key}", f"invalid value {v!r}", "a finite distance [m]")
    start = meta.get("start")
    if not isinstance(start, dict):
        bad("start", "missing", "the start state")
    for key in ("q", "t", "step", "seed", "strategy", "twist_frame", "rng_state", "pipeline", "obstacles"):
        if key not in start:
            bad(f"start.{key}", "missing", "the start state")
    if not isinstance(meta.get("scenario_toml"), str):
        bad("scenario_toml", "missing", "the start scene as TOML")
    for key in ("events", "faults"):
        v = meta.get(key, [])
        if not isinstance(v, list) or not all(isinstance(e, list) and len(e) == 2 and isinstance(e[0], int)
                                              and 0 <= e[0] < max(frames, 1) for e in v):
            bad(key, "malformed", "[[frame, value], ...]")


def load_recording(path: str | Path) -> Recording:
    """Read a recording file (version 2, or 1); a missing, foreign, corrupt or inconsistent file raises
    :class:`ConfigError`. A file whose recorder was killed loads the frames written before (``complete``
    False)."""
    file = str(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(MAGIC))
            data = head + fh.read() if head == MAGIC else None
    except FileNotFoundError:
        raise ConfigError(file, None, "file not found", EXPECTED) from None
    except IsADirectoryError:
        raise ConfigError(file, None, "is a directory", EXPECTED) from None
    except OSError as e:
        raise ConfigError(file, None, f"cannot read: {e.strerror or e}", EXPECTED) from None
    if data is not None:
        meta, arrays = codec.read_v2(data, file)
    elif head.startswith(b"PK"):
        meta, arrays = codec.read_v1(path, file)
    elif not head:
        raise ConfigError(file, None, "empty file", EXPECTED)
    else:
        raise ConfigError(file, None, "not a recording", EXPECTED)
    validate_recording(file, meta, arrays)
    try:
        return Recording(meta, arrays, path)
    except ConfigError:
        raise
    except Exception as e:  # a malformed event, obstacle or fault list
        raise ConfigError(file, "events", f"corrupt recording ({type(e).__name__}: {e})", EXPECTED) from None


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
