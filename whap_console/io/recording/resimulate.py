"""Re-simulation of a recording: the same run again, bit for bit, from the recorded start state and inputs.

::

    snaps = resimulate(r)                      # re-runs the simulation: q, readings, qd_filtered bit for bit
    compare_resimulation(r, snaps)             # {field: first differing frame or None}

The simulation is rebuilt from the recorded scene (``scenario_toml``), sensor model (``sensor_model``: the
capacitive model or the ideal range sensor, with their parameters) and fault hooks, put in the recorded
start state (:meth:`~whap_console.sim.simulation.Simulation.restore`), then driven by the recorded twists
with the recorded scene events applied before their frames (:data:`EVENT_HANDLERS`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from whap_console.core.errors import ConfigError
from whap_console.core.sensor_physics import SensorPhysics, SensorPhysicsParams, sensor_model_from_description
from whap_console.io.recording import codec
from whap_console.io.recording.codec import restore_state
from whap_console.io.recording.replay import Recording
from whap_console.sim.simulation import Simulation, Snapshot

#: how an input event is re-applied to a simulation: kind -> fn(sim, *payload)
EVENT_HANDLERS: dict[str, Callable] = {
    "reset": lambda sim, q, seed: sim.reset(np.asarray(q, dtype=float), seed),
    "obstacles": lambda sim, obstacles: sim.set_obstacles(list(obstacles)),
    "strategy": lambda sim, name: sim.set_strategy(name),
    "estimate": lambda sim, name: sim.set_estimate(name),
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
_HOOK_CLASSES = {"injector": "whap_console.core.faults.FaultInjector",
                 "monitor": "whap_console.core.faults.FaultMonitor"}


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
    """Put ``sim`` (built from ``rec.scenario()``) in the recorded start state (:meth:`Simulation.restore`;
    the pending scene events are dropped: they are replayed from frame 0's recorded events)."""
    state = codec.state_from_json(rec.metadata["start"])
    sim.restore(replace(state, pending_events=()))


def recorded_sensor_model(rec: Recording):
    """The recording's sensor model (version 1 stored only the capacitive model's parameters)."""
    file = None if rec.path is None else str(rec.path)
    meta = rec.metadata
    if "sensor_model" in meta:
        return sensor_model_from_description(meta["sensor_model"], file)
    try:
        return SensorPhysics(SensorPhysicsParams.from_mapping(meta.get("sensor_physics", {}), file))
    except ConfigError:
        raise
    except Exception as e:
        raise ConfigError(file, "sensor_physics", f"invalid ({e})", "the sensor parameters") from None


def _first_layout_if_recorded_on_it(sc, meta) -> None:
    """A recording made before the optimised layout became the default skin names the first layout's sensors
    under the default skin's file: re-simulate it on the first layout (``puma560_skin_grid.toml``)."""
    from pathlib import Path

    from whap_console.core.paths import PUMA560_SKIN, PUMA560_SKIN_GRID
    from whap_console.core.sensor_skin import load_skin

    if Path(sc.config.skin).resolve() != PUMA560_SKIN.resolve() or not PUMA560_SKIN_GRID.is_file():
        return
    names = meta.get("sensor_names")
    if names != load_skin(PUMA560_SKIN).names and names == load_skin(PUMA560_SKIN_GRID).names:
        sc.config.skin = str(PUMA560_SKIN_GRID)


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
    from whap_console.io.scenario import build_simulation

    file = None if rec.path is None else str(rec.path)
    meta = rec.metadata
    if meta.get("gaps"):
        raise ConfigError(file, "gaps", f"snapshots were missed before frames {meta['gaps'][:5]}",
                          "a continuous recording to re-simulate")
    apply = dict(EVENT_HANDLERS)
    apply.update(handlers or {})
    sc = rec.scenario()
    _first_layout_if_recorded_on_it(sc, meta)
    sim = build_simulation(sc, physics=recorded_sensor_model(rec))
    if sim.robot.joint_names != meta["joint_names"] or sim.skin.names != meta["sensor_names"]:
        raise ConfigError(file, "joint_names", "the robot or skin files changed since the recording",
                          "the recorded URDF and skin")
    _restore_hooks(file, sim, meta.get("fault_hooks") or {})
    restore_start(rec, sim)
    twist = rec.arrays["twist"]
    out = []
    for i in range(rec.frames):
        for ev in rec.events_at(i):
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
        same = np.array([np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
                         for x, y in zip(rec_a, sim_a, strict=False)]) \
            if rec.frames else np.ones(0, bool)
        bad = np.flatnonzero(~same)
        out[name] = int(bad[0]) if bad.size else None
    return out


