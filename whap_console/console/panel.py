"""One browser's control panel (viser GUI), built when the browser connects.

Every browser gets its own panel (``client.gui``) so that exactly one of them can drive while the others see a
read-only mirror (their inputs are disabled and, should a message arrive anyway, refused here):

* **Status** — role, control rate, loop time, the true clearance (ground truth) and the sensor estimate (what the
  controller knows), warnings, CONTACT and **Acknowledge contact** (the protective stop); the sensor-colour legend.
* **Control** — *Take control* (with the token when the console has one) / *Release*, the input source
  (sliders / gamepad / keyboard / spacemouse) and the embedded gamepad/keyboard page (an ``<iframe>`` of the
  :class:`~whap_console.console.input.InputServer`, linked to this browser's arbiter identity).
* **Motion** — **Enable motion** (off at start), **STOP** (anyone may stop), world/tool frame, speed scale and
  the maximum speeds, six twist sliders (fractions of the maximum speed).
* **Pose & strategy** — named poses (qz qr qs qn home), reset, the avoidance strategy.
* **Obstacles** — select, add (pipe, sphere, box, plate), remove, position and size; drag in the 3-D view with
  the gizmo; show the clearance line; download the scene as a scenario file.
* **Faults** (when :mod:`whap_console.core.faults` is installed) — inject dead/stuck/noisy/offset, clear, bypass.
* **Record / replay** (when :mod:`whap_console.io.recording` is available).
* A second, dockable **Plots** panel with the live uPlots (:mod:`.plots`).

Rule: callbacks only *post* commands to the control loop (:mod:`whap_console.sim.loop`) or to the thread-safe
input arbiter; they never touch the simulation. Programmatic value changes (``client_id is None``, e.g. the
UI thread mirroring the loop state) are ignored by the callbacks.
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from whap_console.console import colors, labels
from whap_console.console.input.limits import TokenBucket
from whap_console.console.plots import PlotPanel
from whap_console.core.strategies.registry import STRATEGIES
from whap_console.sim.loop import (
    AcknowledgeContact,
    AddObstacle,
    RemoveObstacle,
    ResetSim,
    SetEnabled,
    SetPose,
    SetSpeed,
    SetStrategy,
    Stop,
    UpdateObstacle,
)

if TYPE_CHECKING:  # pragma: no cover
    from whap_console.console.app import Console

AXIS_LABELS = ("vx", "vy", "vz", "ωx", "ωy", "ωz")
POSES = ("qz", "qr", "qs", "qn", "home")
OBSTACLE_KINDS = {"pipe": "cylinder", "sphere": "sphere", "box": "box", "plate": "plate"}
FAULT_KINDS = ("dead", "stuck", "noisy", "offset")
ROLE_DRIVER = "driver"
ROLE_VIEWER = "viewer"
EDIT_GRACE_S = 1.5  # [s] a control the user just changed is not overwritten by the mirrored state


class ClientPanel:
    """The GUI of one connected browser. Created by :class:`~whap_console.console.app.Console` on connect."""

    def __init__(self, app: Console, client, cookie_token: str | None = None):
        self.app = app
        self.cookie_token = cookie_token  # the launch token this browser proved through its cookie, if any
        self._stop_bucket = TokenBucket(20.0, 20.0)  # STOP posts to the loop (arbiter stops are never limited)
        self._last_refusal = 0.0
        self._force_sync = False
        self._pending: dict[int, tuple] = {}  # value updates deferred by the GUI budget
        self.client = client
        self.client_id = client.client_id
        self.key = app.arbiter_key(client.client_id)
        with app._panels_lock:  # listed (not yet ready) before the arbiter knows the client
            app.panels[self.client_id] = self
        self.link = app.arbiter.connect(self.key)
        self.ready = False
        self.removed = False
        self._lock = threading.RLock()
        self._role = None
        self._selected: str | None = None
        self._obstacle_names: tuple = ()
        self._driver_inputs: list = []
        self._last_fault_text = None
        self._touched: dict[int, float] = {}
        try:
            self.build()
        except BaseException:
            app.arbiter.disconnect(self.key)
            with app._panels_lock:
                app.panels.pop(self.client_id, None)
            raise
        self.ready = True
        self.sync(force=True)

    # --- identity / permission ---------------------------------------------------------------------------
    @property
    def is_driver(self) -> bool:
        return self.app.arbiter.is_driver(self.key)

    def _from_user(self, event) -> bool:
        """True for a real browser event (programmatic value changes carry no client id)."""
        return event is not None and event.client_id is not None

    def _touch(self, handle) -> None:
        """Remember a user edit: :meth:`sync` leaves that control alone for ``EDIT_GRACE_S`` so the loop can
        apply the command first (otherwise a slow cycle would briefly flip the control back)."""
        self._touched[id(handle)] = time.monotonic()

    def _recently_edited(self, handle) -> bool:
        """Edited by the driver within ``EDIT_GRACE_S``: by our callback (:meth:`_touch`) or, marked before
        viser applies the value (so the UI thread's mirror can never overwrite an edit in flight), by
        :meth:`Console._count_message` (viser keeps an element's uuid in ``handle._impl.uuid``)."""
        now = time.monotonic()
        t = self._touched.get(id(handle))
        if t is not None and now - t < EDIT_GRACE_S:
            return True
        impl = getattr(handle, "_impl", None)
        t = self.app.gui_edits.get(getattr(impl, "uuid", None))
        return t is not None and now - t < EDIT_GRACE_S

    def _driver_only(self, event) -> bool:
        if not self._from_user(event):
            return False
        if self.is_driver:
            self._touch(event.target)
            return True
        self.notify("View only", "Another browser is driving. Press “Take control” first.", "yellow",
                    throttle=True)
        self.request_sync(force=True)  # put the mirrored values back (UI thread)
        return False

    def request_sync(self, force: bool = False) -> None:
        """Ask the UI thread to re-sync this panel (cheap; callbacks never sync inline)."""
        if force:
            self._force_sync = True
        self.app.request_sync()

    def notify(self, title: str, body: str, color: str = "blue", throttle: bool = False,
               auto_close_s: float = 4.0) -> None:
        """A notification in this browser; with ``throttle`` at most one per second (refusals under a flood)."""
        if throttle:
            now = time.monotonic()
            if now - self._last_refusal < 1.0:
                return
            self._last_refusal = now
        with contextlib.suppress(Exception):  # the browser may have gone
            self.client.add_notification(title, body, auto_close_seconds=auto_close_s, color=color)

    # --- building ----------------------------------------------------------------------------------------
    def build(self) -> None:
        app, gui = self.app, self.client.gui
        op = app.loop.operator
        self.banner_md = gui.add_markdown("", order=0)  # "view only" for viewers (sync)
        # the driver's answer to a takeover request (issue 17), shown only while one is pending (sync)
        self.keep_btn = gui.add_button("Keep control", color="orange", visible=False, order=0.5,
                                       hint="Another browser asked to drive: keep driving (it may ask again later).")
        with gui.add_folder("Status", order=1):
            self.status_md = gui.add_markdown("starting…")
            self.ack_btn = gui.add_button("Acknowledge contact", color="red", visible=False,
                                          hint="Contact is a protective stop: the arm backs off one control period "
                                               "along the reverse of its last motion and motion resumes.")
            gui.add_html(colors.legend_html(app.calibration.d_min, app.calibration.d_max))
            self.pick_md = gui.add_markdown("<small>Click a sensor disk to read it; click an obstacle to select "
                                            "it.</small>")

        with gui.add_folder("Control", order=2):
            self.role_md = gui.add_markdown("")
            self.token_text = gui.add_text("Token", "", visible=app.arbiter.token_required,
                                           hint="The console was started with --token: enter it to drive.")
            self.take_btn = gui.add_button("Take control", color="blue", icon=None,
                                           hint="Become the one browser that drives (others become viewers).")
            self.release_btn = gui.add_button("Release control", hint="Stop driving; nobody drives then.")
            self.source_dd = gui.add_dropdown("Input source", ("sliders", "gamepad", "keyboard", "spacemouse"),
                                              initial_value=app.arbiter.active_source)

        with gui.add_folder("Motion", order=3):
            self.enable_cb = gui.add_checkbox("Enable motion", op.enabled,
                                              hint="Off: the arm never moves, whatever the input says.")
            self.stop_btn = gui.add_button("STOP", color="red", hint="Zero the twist now (anyone may stop).")
            self.frame_dd = gui.add_dropdown("Twist frame", ("world", "tool"),
                                             initial_value=app.current_frame())
            self.speed_sl = gui.add_slider("Speed scale", 0.0, 1.0, 0.05, op.speed_scale)
            self.vmax_num = gui.add_number("Max linear [m/s]", op.v_max, min=0.01, max=2.0, step=0.01)
            self.wmax_num = gui.add_number("Max angular [rad/s]", op.w_max, min=0.01, max=5.0, step=0.01)
            self.sliders = [gui.add_slider(lbl, -1.0, 1.0, 0.01, 0.0) for lbl in AXIS_LABELS]
            self.zero_btn = gui.add_button("Zero sliders")

        with gui.add_folder("Pose & strategy", order=4):
            poses = [p for p in POSES if p in app.sim.robot.named_poses] or list(app.sim.robot.named_poses)
            self.pose_bg = gui.add_button_group("Pose", tuple(labels.pose_label(p) for p in poses),
                                                hint=labels.pose_hint(poses))
            self._pose_pending: tuple[str, float] | None = None
            self.reset_btn = gui.add_button("Reset simulation", hint="Back to the start pose, sliders zero.")
            self.reset_scene_btn = gui.add_button("Reset scene", hint="Obstacles back to the scenario's.")
            self.fig6_btn = gui.add_button("Play Fig. 6", hint=(
                "The paper's experiment: home pose, the 60 mm pipe, a tool-frame waist rotation at 200 mm/s, "
                "strategy whap (Eq. 14), plots reset. The arm slows from ~100 mm and rests ~30 mm from the pipe."))
            self.strategy_dd = gui.add_dropdown("Strategy", labels.strategy_options(),
                                                initial_value=labels.strategy_label(app.current_strategy()),
                                                hint=labels.strategy_hint())
            self.strategy_md = gui.add_markdown(self._strategy_label(app.current_strategy()))
            self.filter_cb = gui.add_checkbox(
                "Show what the filter does", False,
                hint="A translucent ghost arm where the commanded (unfiltered) motion would be in 0.5 s, and each "
                     "seeing sensor's distance estimate as a ray along its normal, coloured like its disk.")

        with gui.add_folder("Obstacles", order=5):
            names = tuple(o.name for o in app.obstacles) or ("(none)",)
            self.obstacle_dd = gui.add_dropdown("Obstacle", names, initial_value=names[0])
            self._obstacle_names = names
            self.rotate_cb = gui.add_checkbox("Rotate gizmo", False,
                                              hint="Off: the gizmo only translates. On: rotation rings too.")
            self.add_bg = gui.add_button_group("Add", tuple(OBSTACLE_KINDS))
            self.remove_btn = gui.add_button("Remove selected")
            self.pos_vec = gui.add_vector3("Position [m]", (0.0, 0.0, 0.0), step=0.005)
            self.radius_num = gui.add_number("Radius [m]", 0.03, min=0.002, max=1.0, step=0.001)
            self.length_num = gui.add_number("Length [m]", 0.6, min=0.005, max=5.0, step=0.01)
            self.extents_vec = gui.add_vector3("Extents [m]", (0.2, 0.2, 0.2), min=(0.001,) * 3, step=0.005)
            self.clearance_cb = gui.add_checkbox("Show clearance line", app.scene.show_clearance,
                                                 hint="Ground truth: the closest link and obstacle points.")
            self.save_btn = gui.add_button("Download scene as scenario")

        self.fault_controls = None
        if app.faults_available:
            with gui.add_folder("Faults", order=6, expand_by_default=False):
                self.fault_sensor_dd = gui.add_dropdown("Sensor", tuple(app.sim.skin.names))
                self.fault_kind_dd = gui.add_dropdown("Kind", FAULT_KINDS)
                self.fault_value = gui.add_number("Offset [V]", 0.3, step=0.01,
                                                  hint="Only for the offset kind.")
                self.fault_bg = gui.add_button_group("Action", ("inject", "clear", "bypass", "unbypass"))
                self.fault_md = gui.add_markdown("No faults.")
                self.fault_controls = (self.fault_sensor_dd, self.fault_kind_dd, self.fault_value, self.fault_bg)

        self.record_controls = None
        with gui.add_folder("Record / replay", order=7, expand_by_default=False):
            self.record_btn = gui.add_button("Record")
            self.record_md = gui.add_markdown("Not recording.")
            self.replay_path = gui.add_text("Recording file", "")
            self.replay_load_btn = gui.add_button("Open for replay")
            self.replay_play_cb = gui.add_checkbox("Play", False)
            self.replay_slider = gui.add_slider("Timeline [s]", 0.0, 1.0, 0.01, 0.0, disabled=True)
            self.replay_exit_btn = gui.add_button("Back to live")
            self.record_controls = (self.record_btn, self.replay_load_btn, self.replay_play_cb,
                                    self.replay_slider, self.replay_exit_btn)

        # The embedded input page, at the end of the panel and outside any folder: viser unmounts a collapsed
        # folder's content, and the page's heartbeat worker is what keeps the sliders alive.
        with gui.add_folder("Gamepad / keyboard page", order=9, expand_by_default=False):
            gui.add_markdown("The page below streams a gamepad (hold the deadman button) or the keyboard (click "
                             "into it, hold Shift or Space + W/S A/D E/Q, I/K J/L O/U) once its source is "
                             "selected. It also proves this browser is alive: the sliders stop 0.2 s after it "
                             "falls silent (a frozen browser, a sleeping laptop, a lost network).")
        self.input_html = gui.add_html(app.input_iframe_html(self.link), order=10)

        self.plot_panel_handle = None
        try:
            panel = gui.add_panel()
            with panel.add_tab("Live plots"):
                self.plots = self._make_plots(gui)
            panel.dock_right()
            panel.set_width(400)
            self.plot_panel_handle = panel
        except Exception:  # older viser without standalone panels: plots in the main panel
            with gui.add_folder("Plots", order=8):
                self.plots = self._make_plots(gui)

        self._driver_inputs = [self.enable_cb, self.frame_dd, self.speed_sl, self.vmax_num, self.wmax_num,
                               *self.sliders, self.zero_btn, self.pose_bg, self.reset_btn, self.strategy_dd,
                               self.reset_scene_btn, self.fig6_btn, self.rotate_cb, self.filter_cb,
                               self.add_bg, self.remove_btn, self.pos_vec, self.radius_num, self.length_num,
                               self.extents_vec, self.clearance_cb, self.source_dd, self.release_btn]
        self._button_groups = [self.pose_bg, self.add_bg]
        if self.fault_controls:
            self._driver_inputs += list(self.fault_controls)
            self._button_groups.append(self.fault_bg)
        if self.record_controls:
            self._driver_inputs += list(self.record_controls)
        self._bind()
        self._select(self.obstacle_dd.value if self.obstacle_dd.value != "(none)" else None)

    def _make_plots(self, gui) -> PlotPanel:
        app = self.app
        return PlotPanel(gui, app.sim.robot.joint_names, app.sim.skin.names, app.calibration.c_max,
                         app.calibration.c_min, app.v_far, app.calibration.d_min, app.calibration.d_max,
                         qd_max=app.sim.robot.qd_max)

    @staticmethod
    def _strategy_label(name: str) -> str:
        label = STRATEGIES.get(name, (name,))[0]
        return f"<small>`{name}`: {label}</small>"

    # --- callbacks ---------------------------------------------------------------------------------------
    def _bind(self) -> None:
        """Attach the callbacks. Every one is ``async``: viser awaits it on its websocket event loop instead of
        queueing it in its shared thread pool, so a flood of messages from one browser cannot delay anyone's
        STOP behind a FIFO of callbacks. Each callback is therefore cheap: permission and rate checks, posts to
        the loop or the arbiter (thread-safe queues / one lock), handle updates; slow work (files) goes to the
        console's job thread, panel re-syncs to the UI thread (:meth:`Console.request_sync`)."""
        app, loop, arb = self.app, self.app.loop, self.app.arbiter
        on = self._on

        @self.stop_btn.on_click
        async def _(event) -> None:
            # STOP first and without any rate limit or permission check: anyone may stop, at once
            if not self._from_user(event):
                return
            now = time.monotonic()
            arb.stop(self.key)  # the next cycle's twist is zero whatever else is queued
            if self._stop_bucket.allow(now):
                loop.post_priority(Stop(received_s=now, source=self.key))
            self._zero_sliders()

        def take(event) -> None:
            if self.is_driver:
                return
            result = arb.request_control(self.key, self.token_text.value or self.cookie_token)
            if result == "driving":
                self.notify("Driving", "You drive now. Switch “Enable motion” on to move.", "green")
            elif result == "pending":
                self.notify("Asked the driver", f"You drive in {arb.takeover_grace_s:.0f} s unless the driver "
                            "keeps control.", "blue", auto_close_s=arb.takeover_grace_s)
            else:
                self.notify("Refused", result.removeprefix("refused: ").capitalize() + ".", "red", throttle=True)
            app.request_sync()

        on(self.take_btn.on_click, take, driver_only=False)

        def keep(event) -> None:
            arb.keep_control(self.key)
            app.request_sync()

        on(self.keep_btn.on_click, keep)

        def acknowledge(event) -> None:
            loop.post(AcknowledgeContact())

        on(self.ack_btn.on_click, acknowledge)

        def release(event) -> None:
            arb.release_control(self.key)
            app.request_sync()

        on(self.release_btn.on_click, release)

        def source(event) -> None:
            if not arb.set_active_source(self.source_dd.value, self.key):
                self.request_sync(force=True)
            self._zero_sliders()

        on(self.source_dd.on_update, source)
        on(self.enable_cb.on_update, lambda e: loop.post(SetEnabled(bool(self.enable_cb.value),
                                                                    driver_epoch=arb.current().driver_epoch)))

        on(self.frame_dd.on_update, lambda e: arb.set_frame(self.frame_dd.value, self.key))  # the loop applies it
        on(self.speed_sl.on_update, lambda e: loop.post(SetSpeed(speed_scale=float(self.speed_sl.value))))
        on(self.vmax_num.on_update, lambda e: loop.post(SetSpeed(v_max=float(self.vmax_num.value))))
        on(self.wmax_num.on_update, lambda e: loop.post(SetSpeed(w_max=float(self.wmax_num.value))))

        def slider(event) -> None:
            arb.post_sliders(self.key, tuple(float(s.value) for s in self.sliders))

        for s in self.sliders:
            on(s.on_update, slider)

        def zero(event) -> None:
            self._zero_sliders()
            arb.post_sliders(self.key, (0.0,) * 6)

        on(self.zero_btn.on_click, zero)

        def pose(event) -> None:
            code = labels.pose_code(self.pose_bg.value)
            q = app.sim.robot.named_poses.get(code)
            if q is None:
                return
            warning = labels.pose_warning(app.sim.robot, app.obstacles, q, app.calibration.d_max, code)
            pending = self._pose_pending
            if warning and not (pending and pending[0] == code and time.monotonic() - pending[1] < 10.0):
                self._pose_pending = (code, time.monotonic())  # a second press within 10 s goes there anyway
                self.notify("Pose near an obstacle", warning, "yellow")
                return
            self._pose_pending = None
            loop.post(SetPose(tuple(float(v) for v in q)))

        on(self.pose_bg.on_click, pose)

        def reset(event) -> None:
            loop.post(ResetSim(app.start_q))
            arb.post_sliders(self.key, (0.0,) * 6)
            self._zero_sliders()

        on(self.reset_btn.on_click, reset)

        def strategy(event) -> None:
            code = labels.strategy_code(self.strategy_dd.value)
            loop.post(SetStrategy(code))
            self.strategy_md.content = self._strategy_label(code)

        on(self.strategy_dd.on_update, strategy)
        on(self.reset_scene_btn.on_click, lambda e: app.reset_scene())

        def fig6(event) -> None:
            self._zero_sliders()
            arb.post_sliders(self.key, (0.0,) * 6)
            app.play_fig6(self.key)

        on(self.fig6_btn.on_click, fig6)

        def filter_view(event) -> None:
            app.filter_view.visible = bool(self.filter_cb.value)
            app.request_sync()

        on(self.filter_cb.on_update, filter_view)
        on(self.rotate_cb.on_update, lambda e: app.update_gizmo())

        # obstacles
        def select(event) -> None:
            v = self.obstacle_dd.value
            self._select(None if v == "(none)" else v)
            app.update_gizmo()

        on(self.obstacle_dd.on_update, select, driver_only=False)

        def add(event) -> None:
            o = app.new_obstacle(self.add_bg.value, camera=self._camera())
            loop.post(AddObstacle(o))
            self._pending_select = o.name  # selected once it exists (see refresh_obstacles)

        on(self.add_bg.on_click, add)

        def selected(fn):
            def cb(event) -> None:
                if self._selected:
                    loop.post(fn())
            return cb

        on(self.remove_btn.on_click, selected(lambda: RemoveObstacle(self._selected)))
        on(self.pos_vec.on_update, selected(
            lambda: UpdateObstacle(self._selected, position_in_world=tuple(self.pos_vec.value))))
        on(self.radius_num.on_update, selected(
            lambda: UpdateObstacle(self._selected, radius=float(self.radius_num.value))))
        on(self.length_num.on_update, selected(
            lambda: UpdateObstacle(self._selected, length=float(self.length_num.value))))
        on(self.extents_vec.on_update, selected(
            lambda: UpdateObstacle(self._selected, extents=tuple(self.extents_vec.value))))

        def clearance(event) -> None:
            app.scene.show_clearance = bool(self.clearance_cb.value)
            app.request_sync()

        on(self.clearance_cb.on_update, clearance)
        on(self.save_btn.on_click, lambda e: app.download_scenario(self.client), driver_only=False)

        if self.fault_controls:
            def fault(event) -> None:
                idx = app.sim.skin.names.index(self.fault_sensor_dd.value)
                app.post_fault_action(self.fault_bg.value, idx, self.fault_kind_dd.value,
                                      float(self.fault_value.value))

            on(self.fault_bg.on_click, fault)

        if self.record_controls:
            # file work runs on the console's job thread, never on viser's event loop
            on(self.record_btn.on_click, lambda e: app.run_job(lambda: app.toggle_recording(self)))
            on(self.replay_load_btn.on_click,
               lambda e: app.run_job(lambda path=self.replay_path.value: app.open_replay(path, self)))
            on(self.replay_play_cb.on_update, lambda e: app.replay_play(bool(self.replay_play_cb.value)))
            on(self.replay_slider.on_update, lambda e: app.replay_seek(float(self.replay_slider.value)))
            on(self.replay_exit_btn.on_click, lambda e: app.run_job(app.close_replay))

    def _on(self, register, fn, driver_only: bool = True) -> None:
        """Register ``fn(event)`` through viser's ``register`` (e.g. ``handle.on_click``) as an async callback
        behind the gate: a real browser event, within this browser's GUI message budget
        (:attr:`Console.gui_limiter`, dropped cheaply beyond it), and from the driver unless ``driver_only`` is
        False. Exceptions are recorded, never raised into viser's event loop."""

        async def cb(event) -> None:
            if not self._from_user(event):
                return
            if not self.app.gui_limiter.allow(self.client_id):
                # over budget: dropped now; a value (not a click) is applied later by the UI thread with
                # whatever the element holds then, so the latest slider position is never lost
                if not getattr(event.target, "_impl", None) or not event.target._impl.is_button:
                    self._pending[id(event.target)] = (fn, event, driver_only)
                    self.app.request_sync()
                return
            if driver_only and not self._driver_only(event):
                return
            self._pending.pop(id(event.target), None)
            try:
                fn(event)
            except Exception as exc:
                self.app._error(f"gui callback: {type(exc).__name__}: {exc}")

        register(cb)

    def flush_pending(self) -> None:
        """UI thread: apply the value updates the GUI budget deferred (the element's current value)."""
        while self._pending:
            try:
                key = next(iter(self._pending))
                fn, event, driver_only = self._pending.pop(key)
            except (StopIteration, KeyError, RuntimeError):
                return
            if driver_only and not self.is_driver:
                continue
            try:
                fn(event)
            except Exception as exc:
                self.app._error(f"gui callback: {type(exc).__name__}: {exc}")

    def _zero_sliders(self) -> None:
        for s in self.sliders:
            if s.value != 0.0:
                s.value = 0.0

    def _select(self, name: str | None) -> None:
        with self._lock:
            self._selected = name
            if self.is_driver or self.app.arbiter.driver is None:
                self.app.scene.select(name)
            self._fill_obstacle_fields()

    def _camera(self) -> tuple | None:
        """This browser's camera ``(position, look_at)`` [m] (None before it reported one)."""
        try:
            cam = self.client.camera
            return tuple(cam.position), tuple(cam.look_at)
        except Exception:
            return None

    def pick_obstacle(self, name: str) -> None:
        """An obstacle's shape was clicked in this browser: select it (the selector follows)."""
        with self._lock:
            if name not in self._obstacle_names:
                return
            if self.obstacle_dd.value != name:
                self.obstacle_dd.value = name
            self._select(name)

    def show_pick(self, text: str) -> None:
        """The read-out of a clicked sensor disk (markdown)."""
        if self.pick_md.content != text:
            self.pick_md.content = text

    def _fill_obstacle_fields(self) -> None:
        o = next((x for x in self.app.obstacles if x.name == self._selected), None)
        for h in (self.pos_vec, self.radius_num, self.length_num, self.extents_vec, self.remove_btn):
            h.visible = o is not None
        if o is None:
            return
        self.radius_num.visible = o.kind in ("sphere", "cylinder")
        self.length_num.visible = o.kind == "cylinder"
        self.extents_vec.visible = o.kind in ("box", "plate")
        for h, v in ((self.pos_vec, tuple(round(float(x), 4) for x in o.position_in_world)),
                     (self.radius_num, round(float(o.radius), 4)), (self.length_num, round(float(o.length), 4)),
                     (self.extents_vec, tuple(round(float(x), 4) for x in o.extents))):
            if not self._recently_edited(h):  # the user may still be typing
                h.value = v

    # --- mirroring the shared state (UI thread) ----------------------------------------------------------------
    def refresh_obstacles(self) -> None:
        """The obstacle list changed: update the dropdown and the fields of the selected obstacle."""
        with self._lock:
            names = tuple(o.name for o in self.app.obstacles) or ("(none)",)
            if names != self._obstacle_names:
                self.obstacle_dd.options = names
                self._obstacle_names = names
            pending = getattr(self, "_pending_select", None)
            if pending in names:  # a just-added obstacle (a second add may arrive before the first exists)
                self._pending_select = None
                sel = pending
            else:
                sel = self._selected if self._selected in names else (names[0] if names[0] != "(none)" else None)
            if self.obstacle_dd.value != (sel or "(none)"):
                self.obstacle_dd.value = sel or "(none)"
            if sel != self._selected:
                self._select(sel)
            else:
                self._fill_obstacle_fields()

    def sync(self, force: bool = False) -> None:
        """Mirror the loop/arbiter state into this panel (role, switches, speeds, sliders)."""
        if not self.ready or self.removed:
            return
        app, arb = self.app, self.app.arbiter
        op = app.loop.operator
        if self._force_sync:
            self._force_sync, force = False, True
        with self._lock:
            role = ROLE_DRIVER if self.is_driver else ROLE_VIEWER
            if force or role != self._role:
                self._role = role
                for h in self._driver_inputs:
                    if h in self._button_groups:
                        continue  # viser cannot disable button groups; their callbacks refuse viewers
                    h.disabled = role != ROLE_DRIVER
                self.take_btn.disabled = role == ROLE_DRIVER
            driver = arb.driver
            if role == ROLE_DRIVER:
                text = "**You are driving.**"
            elif driver is None:
                text = "**Nobody is driving.** Press *Take control* to drive."
            else:
                text = "**View only** — another browser is driving. *Take control* to drive."
            if arb.token_required and role != ROLE_DRIVER:
                text += " (token required)"
            if self.role_md.content != text:
                self.role_md.content = text
            banner = "" if role == ROLE_DRIVER else (
                "### VIEW ONLY\n<small>Another browser drives: controls are disabled and there is no gizmo. "
                "*Take control* (Control) to drive.</small>" if driver is not None else
                "### VIEW ONLY\n<small>Nobody drives. *Take control* (Control) to drive.</small>")
            if self.banner_md.content != banner:
                self.banner_md.content = banner
            if self.banner_md.visible != bool(banner):
                self.banner_md.visible = bool(banner)
            tk = arb.takeover
            asked = tk is not None and role == ROLE_DRIVER and tk.driver == self.key
            if self.keep_btn.visible != asked:
                self.keep_btn.visible = asked
            def mirror(handle, value, differs) -> None:
                if differs and not self._recently_edited(handle):
                    handle.value = value

            mirror(self.enable_cb, op.enabled, self.enable_cb.value != op.enabled)
            mirror(self.speed_sl, op.speed_scale, abs(self.speed_sl.value - op.speed_scale) > 1e-9)
            mirror(self.vmax_num, op.v_max, abs(self.vmax_num.value - op.v_max) > 1e-9)
            mirror(self.wmax_num, op.w_max, abs(self.wmax_num.value - op.w_max) > 1e-9)
            frame = app.current_frame()
            mirror(self.frame_dd, frame, self.frame_dd.value != frame)
            strategy = app.current_strategy()
            if self.strategy_dd.value != labels.strategy_label(strategy) and \
                    not self._recently_edited(self.strategy_dd):
                self.strategy_dd.value = labels.strategy_label(strategy)
                self.strategy_md.content = self._strategy_label(strategy)
            mirror(self.source_dd, arb.active_source, self.source_dd.value != arb.active_source)
            mirror(self.clearance_cb, app.scene.show_clearance, self.clearance_cb.value != app.scene.show_clearance)
            fv = getattr(app, "filter_view", None)
            if fv is not None:
                mirror(self.filter_cb, fv.visible, self.filter_cb.value != fv.visible)
            if self.record_controls:
                self._sync_record(role)
            out = arb.current()
            if role == ROLE_DRIVER:
                # the arbiter zeroes the sliders on stop / source or driver change: show that
                if out.source == "sliders" and out.status != "driving" and \
                        not any(self._recently_edited(s) for s in self.sliders):
                    self._zero_sliders()
            else:
                f = out.twist_fraction if out.source == "sliders" else np.zeros(6)
                for s, v in zip(self.sliders, f, strict=False):
                    if abs(s.value - float(v)) > 1e-6:
                        s.value = round(float(v), 2)

    def _sync_record(self, role: str) -> None:
        app = self.app
        rec = app.recorder
        replay = app.replay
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

    def update_status(self, text: str, fault_text: str | None = None, contact=None) -> None:
        """Status text; ``contact`` (a latched :class:`~whap_console.sim.simulation.Contact` or None) shows the
        **Acknowledge contact** button."""
        if not self.ready or self.removed:
            return
        if self.status_md.content != text:
            self.status_md.content = text
        if self.ack_btn.visible != (contact is not None):
            self.ack_btn.visible = contact is not None
        if self.fault_controls and fault_text is not None and fault_text != self._last_fault_text:
            self._last_fault_text = fault_text
            self.fault_md.content = fault_text

    def update_plots(self, arrays, version) -> None:
        if not self.ready or self.removed:
            return
        self.plots.update(arrays, version)

    def close(self) -> None:
        self.removed = True
        self.app.arbiter.disconnect(self.key)


def clearance_status_lines(snap, sensor_names: list[str], d_min: float, d_max: float) -> list[str]:
    """The status lines about contact and distance, for one snapshot (markdown).

    * ``CONTACT`` with link and obstacle names while the protective stop is latched;
    * **True clearance** — ground truth (coal), for the simulation user, never seen by the controller;
    * **Sensor estimate** — what the controller knows: the nearest estimate (Eq. 9 inverted) and its sensor, or
      "nothing within d_max" when no sensor sees anything (no nearest sensor is named then).
    """
    lines = []
    contact = getattr(snap, "contact", None)
    if contact is not None:
        lines.append(f"**CONTACT** {contact.link} ↔ {contact.obstacle} ({contact.clearance * 1000:.1f} mm at "
                     f"t {contact.t:.2f} s) — protective stop, motion halted: press *Acknowledge contact*")
    clr = snap.clearance
    clr_txt = f"{clr * 1000:.1f} mm" if np.isfinite(clr) else "— (no obstacles)"
    est = np.asarray(snap.distance_estimate, float)
    valid = np.asarray(getattr(snap, "valid", np.ones(est.size, bool)), bool)
    seen = np.flatnonzero(valid & (est <= d_max))
    if seen.size:
        i = int(seen[np.argmin(est[seen])])
        est_txt = f"{est[i] * 1000:.0f} mm at **{sensor_names[i]}**"
        if est[i] <= d_min:
            est_txt += f" (at or inside d_min {d_min * 1000:.0f} mm)"
    else:
        est_txt = f"nothing sensed within d_max ({d_max * 1000:.0f} mm)"
    lines.append(f"**True clearance** (ground truth) {clr_txt} · **Sensor estimate** (controller) {est_txt}")
    return lines
