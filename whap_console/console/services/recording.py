"""Recording and replay from the console: the recorder fed by the loop's snapshots, GUI recording names kept
inside one folder, and the replay cursor advanced by the UI thread.

* Recording: the :class:`~whap_console.io.recording.Recorder` is created in the loop thread (where the simulation
  lives) and appended to by the console's snapshot subscriber.
* Names from the GUI are plain file names inside :attr:`RecordingService.folder`; a name that is not one, leaves
  the folder (symlinks included) or does not exist gets the same answer.
* Replay: the loop pauses (motion off first), the scene and the plots follow the recording.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from whap_console.io import recording as recording_io
from whap_console.sim.loop import Call, SetEnabled


class RecordingPathError(ValueError):
    """A recording name from the GUI that is not a plain name inside the recordings folder."""


class Replay:
    """Console-side replay state: a :class:`whap_console.io.recording.ReplayCursor` advanced by the UI thread."""

    def __init__(self, cursor, recording, m: int):
        self.cursor = cursor
        self.recording = recording
        self.m = m
        self._last_wall: float | None = None

    def advance(self, now: float, scene) -> None:
        if self._last_wall is not None:
            self.cursor.advance(now - self._last_wall)
        self._last_wall = now
        if self.cursor.obstacles_changed():
            scene.set_obstacles(self.cursor.obstacles())

    def current(self):
        return self.cursor.snapshot()

    @property
    def time(self) -> float:
        return self.cursor.time

    def describe(self) -> str:
        c = self.cursor
        name = self.recording.path.name if self.recording.path is not None else "recording"
        return (f"{name}: {c.time:.2f} / {self.recording.duration:.2f} s, "
                f"{'playing' if c.playing else 'paused'}")

    def plot_arrays(self, window_s: float = 8.0, rate_hz: float = 25.0) -> dict:
        """The plotted signals of the last ``window_s`` [s] before the cursor (the keys of
        :meth:`whap_console.console.plots.PlotHistory.arrays`)."""
        rec, i = self.recording, self.cursor.index
        a = rec.arrays
        step = max(1, int(round(1.0 / (rate_hz * rec.dt))))
        lo = max(0, i - int(window_s / rec.dt))
        idx = np.arange(lo, i + 1)[::-1][::step][::-1]
        readings = a["readings"][idx]
        cal = rec.calibration()
        return dict(t=rec.elapsed()[idx], readings=readings, gain=a["gain"][idx], qd_ref=a["qd_ref"][idx],
                    qd_f=a["qd_filtered"][idx], clearance=a["clearance"][idx] * 1000.0,
                    nearest=np.min(cal.distance_estimate(readings), axis=1) * 1000.0)


class RecordingService:
    """Record / replay of one console.

    Args:
        app: the :class:`~whap_console.console.app.Console` (its loop, scene, history and error log).
        folder: the one folder GUI recordings are written to and replayed from.
    """

    def __init__(self, app, folder: Path):
        self.app = app
        self.folder = Path(folder)
        self.recorder = None
        self.replay: Replay | None = None
        self.saved: Path | None = None  #: the last file a stop saved

    @property
    def recording(self) -> bool:
        return self.recorder is not None

    def on_snapshot(self, snap) -> None:
        """Loop thread: append to the recorder (a failing recorder stops, with an error logged)."""
        rec = self.recorder
        if rec is not None:
            try:
                rec.append(snap)
            except Exception as exc:
                self.recorder = None
                self.app.report_error(f"recorder stopped: {exc}")

    def start(self, path) -> None:
        """Start recording to ``path`` (the Recorder is created in the loop thread, where the simulation lives)."""
        loop = self.app.loop
        path = Path(path)
        done = threading.Event()
        err: list = []

        def fn(lp) -> None:
            try:
                self.recorder = recording_io.Recorder(path, lp.sim, getattr(self.app, "scenario", None))
            except Exception as exc:  # e.g. the folder does not exist
                err.append(exc)
            finally:
                done.set()

        if loop._thread is None:  # not running yet (--record at start-up): create it here
            fn(loop)
        else:
            loop.post(Call(fn, "start recording"))
            done.wait(2.0)
        if err:
            raise err[0]

    def stop(self) -> Path | None:
        rec, self.recorder = self.recorder, None
        if rec is None:
            return None
        try:
            self.saved = rec.close()
            return self.saved
        except Exception as exc:
            self.app.report_error(f"recorder: {exc}")
            return None

    def toggle(self, panel) -> None:
        """The panel's Record button (job thread): stop and download, or start under the typed name."""
        if self.recording:
            path = self.stop()
            if path is not None:
                panel.notify("Recording saved", str(path), "green")
                try:
                    panel.client.send_file_download(Path(path).name, Path(path).read_bytes())
                except Exception as exc:
                    self.app.report_error(f"download: {exc}")
        else:
            text = panel.replay_path.value.strip() or time.strftime("whap-%Y%m%d-%H%M%S.whaprec")
            try:
                path = self.path(text, for_writing=True)
                self.start(path)
                panel.notify("Recording", f"to {path.name} in the recordings folder", "blue")
            except RecordingPathError as exc:
                panel.notify("Cannot record", str(exc), "red")
            except Exception as exc:
                panel.notify("Cannot record", f"{text}: {type(exc).__name__}", "red")
        self.app.request_sync()

    def path(self, name: str, for_writing: bool = False) -> Path:
        """The file a recording name from the GUI stands for: a plain file name inside :attr:`folder` (no
        folders, no ``..``, not hidden; ``.whaprec`` added when missing). Reading: it must exist inside the
        folder after resolving symlinks. Writing: it must not exist yet (nothing is overwritten). Every refusal
        of a name for reading says the same, so the GUI cannot tell which files exist elsewhere.

        Raises:
            RecordingPathError: one message for reading (missing and forbidden alike), a precise one for writing.
        """
        name = str(name).strip()
        if not name.endswith(".whaprec"):
            name += ".whaprec"
        folder = self.folder
        missing = RecordingPathError(f"no recording named {name!r} in the recordings folder")
        plain = (name not in (".whaprec",) and not name.startswith(".") and "/" not in name and "\\" not in name
                 and "\x00" not in name and len(name) <= 200 and name.isprintable())
        if not plain:
            raise missing if not for_writing else RecordingPathError(
                "a recording name is a plain file name (no folders), saved in the recordings folder")
        path = folder / name
        if for_writing:
            folder.mkdir(parents=True, exist_ok=True)
            if path.exists() or path.is_symlink():
                raise RecordingPathError(f"{name!r} exists in the recordings folder; choose another name")
            if path.resolve().parent != folder.resolve():
                raise RecordingPathError("the recordings folder is not a plain folder")
            return path
        try:
            real, root = path.resolve(strict=True), folder.resolve(strict=True)
        except (OSError, RuntimeError):
            raise missing from None
        if real.parent != root or not real.is_file():
            raise missing
        return real

    # --- replay ------------------------------------------------------------------------------------------------
    def open_replay(self, name: str, panel) -> None:
        """Replay a recording (job thread): the loop pauses, the scene and plots follow the recording."""
        app = self.app
        try:
            rec = recording_io.load_recording(self.path(name))
        except RecordingPathError as exc:
            panel.notify("Cannot open recording", str(exc), "red")
            return
        except Exception as exc:
            panel.notify("Cannot open recording", f"{Path(name).name}: {exc}", "red")
            return
        if rec.frames == 0:
            panel.notify("Empty recording", name, "yellow")
            return
        app.loop.post(SetEnabled(False))  # leaving replay must not start the arm moving
        app.loop.pause(True)
        self.replay = Replay(recording_io.ReplayCursor(rec), rec, app.sim.skin.count)
        app.request_sync()

    def play(self, playing: bool) -> None:
        r = self.replay
        if r is not None:
            r.cursor.play() if playing else r.cursor.pause()

    def seek(self, t: float) -> None:
        r = self.replay
        if r is not None:
            r.cursor.seek_time(t)

    def close_replay(self) -> None:
        app = self.app
        if self.replay is None:
            return
        self.replay = None
        app.scene.set_obstacles(app.obstacles)
        app.history.clear()
        app.loop.pause(False)
        app.request_sync()
