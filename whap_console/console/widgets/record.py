"""Record / replay folder (:class:`~..services.recording.RecordingService`); file work runs on the console's job
thread, never on viser's event loop."""

from __future__ import annotations

from whap_console.console.widgets.base import ROLE_DRIVER, Gate, Widget


class RecordWidget(Widget):
    def build(self, gui) -> None:
        with gui.add_folder("Record / replay", order=7, expand_by_default=False):
            self.record_btn = gui.add_button("Record")
            self.record_md = gui.add_markdown("Not recording.")
            self.replay_path = gui.add_text("Recording file", "")
            self.replay_load_btn = gui.add_button("Open for replay")
            self.replay_play_cb = gui.add_checkbox("Play", False)
            self.replay_slider = gui.add_slider("Timeline [s]", 0.0, 1.0, 0.01, 0.0, disabled=True)
            self.replay_exit_btn = gui.add_button("Back to live")
        self.driver_inputs = [self.record_btn, self.replay_load_btn, self.replay_play_cb, self.replay_slider,
                              self.replay_exit_btn]

    def bind(self, on: Gate) -> None:
        p, app, rs = self.panel, self.app, self.app.recordings
        on(self.record_btn.on_click, lambda e: app.run_job(lambda: rs.toggle(p)))
        on(self.replay_load_btn.on_click,
           lambda e: app.run_job(lambda path=self.replay_path.value: rs.open_replay(path, p)))
        on(self.replay_play_cb.on_update, lambda e: rs.play(bool(self.replay_play_cb.value)))
        on(self.replay_slider.on_update, lambda e: rs.seek(float(self.replay_slider.value)))
        on(self.replay_exit_btn.on_click, lambda e: app.run_job(rs.close_replay))

    def sync(self, role: str) -> None:
        rs = self.app.recordings
        rec, replay = rs.recorder, rs.replay
        label = "Stop recording" if rec is not None else "Record"
        if self.record_btn.label != label:
            self.record_btn.label = label
        if replay is not None:
            text = f"**Replay** {replay.describe()}"
        elif rec is not None:
            text = f"**Recording** {rec.path.name}: {rec.frames} frames"
        else:
            text = "Not recording."
        if self.record_md.content != text:
            self.record_md.content = text
        driving = role == ROLE_DRIVER
        self.replay_slider.disabled = not (driving and replay is not None)
        self.replay_play_cb.disabled = not (driving and replay is not None)
        self.replay_exit_btn.disabled = not (driving and replay is not None)
        self.record_btn.disabled = not driving or replay is not None
        if replay is not None:
            dur = round(float(replay.recording.duration), 2)
            if self.replay_slider.max != dur:
                self.replay_slider.max = dur
            t = min(round(float(replay.time), 2), dur)
            if abs(self.replay_slider.value - t) > 1e-9:
                self.replay_slider.value = t
            if self.replay_play_cb.value != replay.cursor.playing:
                self.replay_play_cb.value = replay.cursor.playing
