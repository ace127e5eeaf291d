"""The console's UI thread: what the browsers see, refreshed from the control loop's snapshots.

One thread per console (:class:`UiThread`), at ``scene_hz`` (40 Hz) for the 3-D scene and ``plot_hz`` (10 Hz)
for the status lines and plots of every panel, plus a role sync of the panels every 0.25 s (or when asked).
It reads snapshots (``Console.current_snapshot``: the loop's latest, or the replay's) and the arbiter only; it
never touches the simulation. Loop events (``snap.events``, posted by the loop thread's subscriber through
:meth:`UiThread.post_events`) are applied here: the obstacle list and the estimate the status line names.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from whap_console.console.input import input_status_line
from whap_console.console.panel import clearance_status_lines


class UiThread:
    """The UI work of one :class:`~whap_console.console.app.Console` (``app``): see the module docstring."""

    def __init__(self, app):
        self.app = app
        self.estimate = app.sim.config.estimate  # then followed through the loop's "estimate" events
        self._events: list = []
        self._events_lock = threading.Lock()
        self._thread: threading.Thread | None = None

    # --- lifecycle ------------------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="whap-console-ui", daemon=True)
        self._thread.start()

    def join(self, timeout: float) -> None:
        """Wait for the thread to end (the app's stop event is set first)."""
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def post_events(self, events) -> None:
        """Loop thread: hand over a snapshot's events (applied at the next UI tick)."""
        with self._events_lock:
            self._events.extend(events)

    # --- the thread -----------------------------------------------------------------------------------------
    def _run(self) -> None:
        app = self.app
        period = 1.0 / app.scene_hz
        plot_period = 1.0 / app.plot_hz
        next_t = time.perf_counter()
        last_plot = last_sync = 0.0
        last_snap = None
        window_start, window_n = time.perf_counter(), 0
        while not app.stopping():
            now = time.perf_counter()
            try:
                self._process_events()
                replay = app.replay
                if replay is not None:
                    replay.advance(now, app.scene)
                snap = app.current_snapshot()
                if snap is not None and snap is not last_snap:
                    t0 = time.perf_counter()
                    self._update_scene(snap)
                    app.ui_stats["scene_update_ms"] = (time.perf_counter() - t0) * 1000
                    last_snap = snap
                    window_n += 1
                if now - last_plot >= plot_period:
                    last_plot = now
                    self._update_panels(snap)
                if app.take_sync_request() or now - last_sync >= 0.25:
                    last_sync = now
                    app.sync_panels()
            except Exception as exc:  # never let the UI thread die
                app.report_error(f"ui: {type(exc).__name__}: {exc}")
            app.ui_stats["ui_thread_cpu_s"] = time.thread_time()
            if now - window_start >= 1.0:
                app.ui_stats["scene_hz"] = window_n / (now - window_start)
                window_start, window_n = now, 0
            next_t += period
            delay = next_t - time.perf_counter()
            if delay < -period:
                next_t = time.perf_counter()
                delay = 0.0
            app.wait_stop(delay)

    def _process_events(self) -> None:
        app = self.app
        with self._events_lock:
            events, self._events = self._events, []
        for ev in events:
            if ev and ev[0] == "estimate":
                self.estimate = str(ev[1])
        if app.editor.apply_events(events):
            app.scene.set_obstacles(app.obstacles)
            for p in app.panel_list():
                p.refresh_obstacles()

    def _update_scene(self, snap) -> None:
        app = self.app
        faulted, bypassed = app.faults.masks(snap, app.sim.skin.count)
        app.scene.update(snap.q, snap.readings, faulted, bypassed, snap.closest_points)
        app.scene.set_contact(getattr(snap, "contact", None))
        fv = app.filter_view
        if fv is not None and (fv.visible or fv._shown):
            fv.update(snap, app.scene._last_rgb, app.calibration.d_max)
            fv._shown = fv.visible

    def _update_panels(self, snap) -> None:
        app = self.app
        text = self.status_text(snap)
        fault_text = app.faults.text(snap) if app.faults.available else None
        replay = app.replay
        for p in app.panel_list():
            try:
                p.update_status(text, fault_text, getattr(snap, "contact", None))
                p.update_plots(app.history, replay)
            except Exception as exc:
                app.report_error(f"panel update: {exc}")

    # --- the status line ------------------------------------------------------------------------------------
    def status_text(self, snap) -> str:
        """The status every panel shows (markdown): control rate and step time, clearance (true vs estimate),
        motion and input, and the warnings (singularity, limits, faults, input, d_min, loop errors)."""
        app = self.app
        st = app.loop.stats
        lines = []
        if app.replay is not None:
            lines.append(f"**REPLAY** {app.replay.describe()}")
        rtf = "" if app.real_time_factor == 1.0 else f" ({app.real_time_factor:g}× real time)"
        sched = app.loop.scheduling
        prio = " · real-time priority" if sched.startswith("SCHED_FIFO") else (
            f" · {sched}" if sched.startswith("normal (") else "")
        if app.priority_refused and sched.startswith("SCHED_FIFO"):
            refused = app.priority_refused
            prio += f" (other threads at {refused})" if refused.startswith("nice") else (
                f" (other threads at normal priority: {refused})")
        lines.append(f"**Control** {st.rate_hz:.0f} Hz{rtf} · step {st.step_time_median_ms:.2f} ms "
                     f"(max {st.step_time_max_ms:.1f}) · overruns {st.overruns_per_s:.1f}/s{prio}")
        if snap is None:
            lines.append("waiting for the first step…")
            return "  \n".join(lines)
        clr = snap.clearance
        d_min, d_max = app.calibration.d_min, app.calibration.d_max
        lines += clearance_status_lines(snap, app.sim.skin.names, d_min, d_max)
        op = app.loop.operator
        status = op.input_status
        speed = float(np.linalg.norm(snap.qd_applied))
        arbiter = app.arbiter
        now = arbiter.clock()
        lines.append(f"**Motion** {'ENABLED' if op.enabled else 'off'} · input "
                     f"{input_status_line(arbiter.current(now), now)} · frame {arbiter.frame} · "
                     f"{snap.strategy} · estimate {self.estimate} · |q̇| {speed:.2f} rad/s · t {snap.t:.1f} s")
        warn = []
        if snap.near_singular:
            warn.append("near singularity")
        if np.any(snap.at_limit):
            names = [app.sim.robot.joint_names[j] for j in np.flatnonzero(snap.at_limit)]
            warn.append("joint limit " + ", ".join(names))
        fault = app.faults.warning(snap)
        if fault:
            warn.append(fault)
        if status in ("input lost", "rearm deadman", "rearm sliders", "no input"):
            hint = {"rearm sliders": " (move a slider to resume)", "rearm deadman": " (release and press the deadman)"}
            if arbiter.active_source == "sliders" and status in ("input lost", "no input"):
                hint[status] = " (the driver's embedded input page is silent: the sliders wait for its heartbeat)"
            warn.append(f"input: {status}{hint.get(status, '')}")
        if np.isfinite(clr) and clr <= d_min:
            warn.append(f"true clearance below d_min ({d_min * 1000:.0f} mm)")
        if app.loop.errors:
            warn.append(f"loop error: {app.loop.errors[-1]}")
        lines.append("⚠ " + " · ".join(warn) if warn else "no warnings")
        return "  \n".join(lines)
