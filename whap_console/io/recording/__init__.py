"""Recording, loading, replaying and re-simulating runs, in four parts:

* :mod:`.codec` — the file format (version 2: a crash-safe append-only stream; version 1, the zip of earlier
  releases, still loads), exact JSON values, lossless array coding;
* :mod:`.recorder` — :class:`Recorder`: writes a simulation's snapshots as they come (metadata first, a chunk
  at least every 0.5 s: at most that much is lost on ``kill -9``);
* :mod:`.replay` — :class:`Recording` / :func:`load_recording` (what is there, also from a killed recorder)
  and :class:`ReplayCursor` (play/pause/seek for the console);
* :mod:`.resimulate` — :func:`resimulate` / :func:`compare_resimulation`: the same run again, bit for bit.

API::

    rec = Recorder(path, sim, scenario=None)   # checks the destination, captures sim.state(), writes metadata
    rec.append(snap)                           # every control step (a ControlLoop subscriber)
    rec.close() -> Path                        # last chunk + end record; later append() calls are ignored
    r = load_recording(path)                   # -> Recording (ConfigError naming the file if bad or corrupt)
    r.metadata, r.frames, r.arrays[name], r.complete, r.snapshot(i), r.scenario(), ...
    snaps = resimulate(r); compare_resimulation(r, snaps)
    cur = ReplayCursor(r)

Threading (console): create the Recorder in the loop thread, where the simulation lives, and subscribe it::

    def start(loop):
        holder["rec"] = rec = Recorder(path, loop.sim, scenario)
        loop.subscribe(rec.append)
    loop.post(Call(start))
    ...
    holder["rec"].close()     # from any thread; append() after close() is a no-op
"""

from whap_console.io.recording.codec import (
    FORMAT_NAME,
    FORMAT_VERSION,
    capture_state,
    decode_array,
    encode_array,
    obstacle_from_json,
    obstacle_to_json,
    package_version,
    restore_state,
    state_from_json,
    state_to_json,
)
from whap_console.io.recording.recorder import CHUNK_FRAMES, FLUSH_INTERVAL_S, Recorder, check_destination
from whap_console.io.recording.replay import Recording, ReplayCursor, load_recording, validate_recording
from whap_console.io.recording.resimulate import (
    EVENT_HANDLERS,
    REPRODUCED_FIELDS,
    compare_resimulation,
    recorded_sensor_model,
    resimulate,
    restore_start,
)

__all__ = ["CHUNK_FRAMES", "EVENT_HANDLERS", "FLUSH_INTERVAL_S", "FORMAT_NAME", "FORMAT_VERSION", "REPRODUCED_FIELDS",
           "Recorder", "Recording", "ReplayCursor", "capture_state", "check_destination", "compare_resimulation",
           "decode_array", "encode_array", "load_recording", "obstacle_from_json", "obstacle_to_json",
           "package_version", "recorded_sensor_model", "restore_start", "restore_state", "resimulate",
           "state_from_json", "state_to_json", "validate_recording"]
