"""``whap-console export REC --mcap OUT.mcap``: a recording as MCAP, the log format Foxglove, PlotJuggler and
rosbag2 read.

Beyond the paper (a file format; the values are the recording's, unchanged).

Every channel carries JSON messages (``message_encoding = "json"``) with a JSON Schema (``encoding =
"jsonschema"``); per-joint, per-sensor and per-link values are objects keyed by name, so a plotting tool
shows ``/joints/position.waist`` rather than an array index. Each message's ``log_time`` and
``publish_time`` are the **simulation clock** since the recording started, in nanoseconds: frame ``i`` (0-based)
is at ``(i + 1) · dt`` (:meth:`Recording.elapsed`; the simulation's own ``t``, which restarts at a reset,
and ``step`` are in every message too). The clock is the simulation's, not the wall's: a recording of a 2 s
run spans 2 s in the viewer however long it took to compute.

Channels (one message per frame unless said otherwise):

=============================  ===========================================================================
``/joints/position``           ``q`` [rad] by joint
``/joints/velocity/commanded`` ``qd_ref`` [rad/s]: the operator's twist through the inverse Jacobian (Eq. 4)
``/joints/velocity/filtered``  ``qd_filtered`` [rad/s]: after the WHAP filter (Eq. 14)
``/joints/velocity/applied``   ``qd_applied`` [rad/s]: what reached the arm (after the command delay)
``/sensors/readings``          ``readings`` [V] and ``valid`` by sensor
``/sensors/estimates``         Eq. 9 distance estimate [m] by sensor (from the readings and the recorded
                               calibration)
``/filter/values``             ``gain`` (in the commanded direction), ``gain_pos``, ``gain_neg`` by joint
                               (Eq. 10–14)
``/clearance``                 ground-truth ``clearance`` [m], ``by_link`` [m], closest points (arm, obstacle)
``/operator/twist``            the commanded twist: ``linear`` [m/s] and ``angular`` [rad/s]
``/controller``                manipulability, damping, near_singular, at_limit by joint, strategy
``/events``                    one message per scene change (obstacles, strategy, frame, set_q, reset, fault
                               events …) and per change of the flagged faults (``kind = "faults"``)
=============================  ===========================================================================

Only :func:`~whap_console.io.recording.load_recording` and the :class:`~whap_console.io.recording.Recording`
it returns are used.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np

from whap_console.core.errors import ConfigError

PROFILE = ""  #: no ROS profile: plain JSON channels


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None  # JSON has no inf/nan; a missing value reads as null


def _named(names, values, kind=_num) -> dict:
    return {n: kind(v) for n, v in zip(names, values, strict=False)}


def _jsonable(x):
    """Event payloads (obstacles, tuples, numpy values) as plain JSON values."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return _num(x)
    if x is None or isinstance(x, str):
        return x
    return str(x)


def _object_schema(title: str, props: dict, required=None) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": props, "required": list(required if required is not None else props)}


def _named_schema(names, unit: str, item: str = "number") -> dict:
    return {"type": "object", "description": unit,
            "properties": {n: {"type": [item, "null"]} for n in names}, "required": list(names)}


_STAMP = {"t": {"type": "number", "description": "simulation time [s] (restarts at a reset)"},
          "step": {"type": "integer", "description": "simulation step"}}


def channel_schemas(joints, sensors, links) -> dict[str, dict]:
    """The JSON Schema of every channel, by topic."""
    j = lambda unit, item="number": _named_schema(joints, unit, item)  # noqa: E731
    s = lambda unit, item="number": _named_schema(sensors, unit, item)  # noqa: E731
    vec = {"type": "object", "properties": {a: {"type": "number"} for a in "xyz"}, "required": list("xyz")}
    point = {"type": ["object", "null"], "properties": {a: {"type": "number"} for a in "xyz"}}
    return {
        "/joints/position": _object_schema("whap.JointPosition", {**_STAMP, "position": j("[rad]")}),
        "/joints/velocity/commanded": _object_schema("whap.JointVelocity", {**_STAMP, "velocity": j("[rad/s]")}),
        "/joints/velocity/filtered": _object_schema("whap.JointVelocity", {**_STAMP, "velocity": j("[rad/s]")}),
        "/joints/velocity/applied": _object_schema("whap.JointVelocity", {**_STAMP, "velocity": j("[rad/s]")}),
        "/sensors/readings": _object_schema("whap.SensorReadings", {**_STAMP, "voltage": s("[V]"),
                                                                    "valid": s("bool", "boolean")}),
        "/sensors/estimates": _object_schema("whap.SensorEstimates", {**_STAMP, "distance": s("[m] (Eq. 9)")}),
        "/filter/values": _object_schema("whap.FilterValues", {**_STAMP, "gain": j("Eq. 14, commanded direction"),
                                                               "gain_pos": j("Eq. 13, +"),
                                                               "gain_neg": j("Eq. 13, -")}),
        "/clearance": _object_schema("whap.Clearance", {
            **_STAMP, "clearance": {"type": ["number", "null"], "description": "[m]"},
            "by_link": _named_schema(links, "[m]"),
            "closest_on_arm": point, "closest_on_obstacle": point}),
        "/operator/twist": _object_schema("whap.Twist", {**_STAMP, "linear": vec, "angular": vec}),
        "/controller": _object_schema("whap.ControllerState", {
            **_STAMP, "manipulability": {"type": ["number", "null"]}, "damping": {"type": ["number", "null"]},
            "near_singular": {"type": "boolean"}, "at_limit": j("bool", "boolean"), "strategy": {"type": "string"}}),
        "/events": _object_schema("whap.Event", {**_STAMP, "frame": {"type": "integer"},
                                                 "kind": {"type": "string"}, "data": {}}),
    }


def export_mcap(recording: str | Path, out: str | Path) -> Path:
    """Write ``recording`` (a ``.whaprec`` file) as MCAP at ``out`` (atomically); returns the path.

    Raises :class:`ConfigError` naming the file for an unreadable recording (from ``load_recording``) or an
    output that cannot be written.
    """
    from mcap.writer import CompressionType, Writer

    from whap_console.io.recording import load_recording

    rec = load_recording(recording)
    out = Path(out)
    if out.is_dir():
        raise ConfigError(out, "--mcap", "is a directory", "an output file name (OUT.mcap)")
    if not out.parent.exists():
        raise ConfigError(out, "--mcap", "its directory does not exist", "a file in an existing directory")
    meta = rec.metadata
    joints, sensors = rec.joint_names, rec.sensor_names
    links = list(meta.get("link_names") or [f"link{i}" for i in range(rec.arrays["clearance_by_link"].shape[1])])
    a = rec.arrays
    clock = np.round(rec.elapsed() * 1e9).astype(np.int64)
    tmp = out.with_name(out.name + ".tmp")
    counts: dict[str, int] = {}
    with open(tmp, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library="whap-console")
        ids = {}
        for topic, schema in channel_schemas(joints, sensors, links).items():
            sid = w.register_schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())
            ids[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            counts[topic] = 0

        def put(topic: str, ns: int, msg: dict) -> None:
            w.add_message(ids[topic], log_time=int(ns), publish_time=int(ns), sequence=counts[topic],
                          data=json.dumps(msg, separators=(",", ":"), allow_nan=False).encode())
            counts[topic] += 1

        calibration = rec.calibration()
        last_faults = None
        for i in range(rec.frames):
            ns = clock[i]
            stamp = {"t": float(a["t"][i]), "step": int(a["step"][i])}
            put("/joints/position", ns, {**stamp, "position": _named(joints, a["q"][i])})
            put("/joints/velocity/commanded", ns, {**stamp, "velocity": _named(joints, a["qd_ref"][i])})
            put("/joints/velocity/filtered", ns, {**stamp, "velocity": _named(joints, a["qd_filtered"][i])})
            put("/joints/velocity/applied", ns, {**stamp, "velocity": _named(joints, a["qd_applied"][i])})
            put("/sensors/readings", ns, {**stamp, "voltage": _named(sensors, a["readings"][i]),
                                          "valid": _named(sensors, a["valid"][i], bool)})
            est = calibration.distance_estimate(a["readings"][i])
            put("/sensors/estimates", ns, {**stamp, "distance": _named(sensors, est)})
            put("/filter/values", ns, {**stamp, "gain": _named(joints, a["gain"][i]),
                                       "gain_pos": _named(joints, a["gain_pos"][i]),
                                       "gain_neg": _named(joints, a["gain_neg"][i])})
            cp = a["closest_points"][i].astype(float)
            arm, obs = (None, None) if np.isnan(cp).any() else (
                {k: float(v) for k, v in zip("xyz", cp[0], strict=False)},
                {k: float(v) for k, v in zip("xyz", cp[1], strict=False)})
            put("/clearance", ns, {**stamp, "clearance": _num(a["clearance"][i]),
                                   "by_link": _named(links, a["clearance_by_link"][i].astype(float)),
                                   "closest_on_arm": arm, "closest_on_obstacle": obs})
            tw = a["twist"][i]
            put("/operator/twist", ns, {**stamp, "linear": dict(zip("xyz", map(float, tw[:3]), strict=False)),
                                        "angular": dict(zip("xyz", map(float, tw[3:]), strict=False))})
            put("/controller", ns, {**stamp, "manipulability": _num(a["manipulability"][i]),
                                    "damping": _num(a["damping"][i]), "near_singular": bool(a["near_singular"][i]),
                                    "at_limit": _named(joints, a["at_limit"][i], bool),
                                    "strategy": rec.strategy_at(i)})
            for ev in rec.events_at(i):
                ev = tuple(ev)
                data = _jsonable(ev[1] if len(ev) == 2 else list(ev[1:]))
                put("/events", ns, {**stamp, "frame": i, "kind": str(ev[0]), "data": data})
            faults = rec.faults_at(i)
            if faults != last_faults and (faults or last_faults is not None):
                put("/events", ns, {**stamp, "frame": i, "kind": "faults", "data": _jsonable(faults)})
            last_faults = faults
        w.finish()
    os.replace(tmp, out)
    return out
