"""One browser's control panel (viser GUI), built when the browser connects, made of one widget per folder
(:mod:`whap_console.console.widgets`).

Every browser gets its own panel (``client.gui``) so that exactly one of them can drive while the others see a
read-only mirror (their inputs are disabled and, should a message arrive anyway, refused here):

* **Status** (:mod:`~.widgets.status`) — the control rate, the true clearance (ground truth) and the sensor
  estimate (what the controller knows), warnings, CONTACT and **Acknowledge contact**; the colour legend.
* **Control** (:mod:`~.widgets.control`) — the "view only" banner, *Take control* / *Release*, the input source.
* **Motion** (:mod:`~.widgets.motion`) — **Enable motion**, **STOP** (anyone may stop) and its latch, frame,
  speeds, the six twist sliders.
* **Pose & strategy** (:mod:`~.widgets.pose`) — poses, resets, **Play Fig. 6**, strategy, estimate, the ghost.
* **Obstacles** (:mod:`~.widgets.obstacles`) — select, add, remove, position, orientation, size, download.
* **Faults** (:mod:`~.widgets.faults`), **Record / replay** (:mod:`~.widgets.record`), the embedded
  gamepad / keyboard page (:mod:`~.widgets.input_page`) and the dockable **Live plots** (:mod:`~.widgets.plots`).

Rule: callbacks only *post* commands to the control loop (:mod:`whap_console.sim.loop`) or to the thread-safe
input arbiter; they never touch the simulation. Programmatic value changes (``client_id is None``, e.g. the
UI thread mirroring the loop state) are ignored by the callbacks.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from whap_console.console.widgets.base import ROLE_DRIVER, ROLE_VIEWER
from whap_console.console.widgets.control import ControlWidget
from whap_console.console.widgets.faults import FaultsWidget
from whap_console.console.widgets.input_page import InputPageWidget
from whap_console.console.widgets.motion import AXIS_LABELS, MotionWidget
from whap_console.console.widgets.obstacles import ObstaclesWidget
from whap_console.console.widgets.plots import PlotsWidget
from whap_console.console.widgets.pose import POSES, PoseWidget
from whap_console.console.widgets.record import RecordWidget
from whap_console.console.widgets.status import StatusWidget

if TYPE_CHECKING:  # pragma: no cover
    from whap_console.console.app import Console

__all__ = ["AXIS_LABELS", "EDIT_GRACE_S", "POSES", "ROLE_DRIVER", "ROLE_VIEWER", "ClientPanel",
           "clearance_status_lines"]

EDIT_GRACE_S = 1.5  # [s] a control the user just changed is not overwritten by the mirrored state
EDIT_PENDING_MAX_S = 15.0  # [s] ... nor while its callback has not run yet (a loaded machine), at most this long


@dataclass(frozen=True)
class PendingValue:
    """A value update the GUI budget deferred: applied later by the UI thread with the element's value then."""

    fn: Callable[[Any], None]
    event: Any
    driver_only: bool


class ClientPanel:
    """The GUI of one connected browser. Created by :class:`~whap_console.console.app.Console` on connect.

    Attributes:
        status, control, motion, pose, obstacles_widget, faults, record, input_page, plots_widget: its widgets
            (``faults`` is None when the console has no fault hooks).
    """

    def __init__(self, app: Console, client, cookie_token: str | None = None):
        self.app = app
        self.cookie_token = cookie_token  # the launch token this browser proved through its cookie, if any
        self._last_refusal = 0.0
        self._force_sync = False
        self._pending: dict[int, PendingValue] = {}  # value updates deferred by the GUI budget
        self.client = client
        self.client_id = client.client_id
        self.key = app.arbiter_key(client.client_id)
        self.ready = False  # set before the panel is listed: the UI thread reads it from the list at once
        self.removed = False
        with app.panels_lock:  # listed (not yet ready) before the arbiter knows the client
            app.panels[self.client_id] = self
        self.link = app.arbiter.connect(self.key)
        self._lock = threading.RLock()
        self._role = None
        self._touched: dict[int, float] = {}
        self.highlighted: int | None = None
        try:
            self.build()
        except BaseException:
            app.arbiter.disconnect(self.key)
            with app.panels_lock:
                app.panels.pop(self.client_id, None)
            raise
        self.ready = True
        self.sync(force=True)

    # --- handles other parts (and tests) name directly --------------------------------------------------------
    @property
    def enable_cb(self):
        return self.motion.enable_cb

    @property
    def sliders(self):
        return self.motion.sliders

    @property
    def token_text(self):
        return self.control.token_text

    @property
    def replay_path(self):
        return self.record.replay_path

    @property
    def obstacle_dd(self):
        return self.obstacles_widget.obstacle_dd

    @property
    def status_md(self):
        return self.status.status_md

    @property
    def ack_btn(self):
        return self.status.ack_btn

    @property
    def pick_md(self):
        return self.status.pick_md

    @property
    def plots(self):
        return self.plots_widget.plots

    @property
    def selected(self) -> str | None:
        return self.obstacles_widget.selected

    _selected = selected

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
        :meth:`DriverPolicy.count_message` (viser keeps an element's uuid in ``handle._impl.uuid``). An edit whose
        callback has not run yet (no :meth:`_touch` since the message) stays in flight up to
        ``EDIT_PENDING_MAX_S``: on a loaded machine viser's callback pool ran an unchecked checkbox's callback
        more than ``EDIT_GRACE_S`` after the message, the mirror had put the old value back in between, and the
        callback then read it (the user's edit was lost)."""
        now = time.monotonic()
        touched = self._touched.get(id(handle))
        if touched is not None and now - touched < EDIT_GRACE_S:
            return True
        impl = getattr(handle, "_impl", None)
        t = self.app.gui_edits.get(getattr(impl, "uuid", None))
        if t is None:
            return False
        pending = touched is None or touched < t
        return now - t < (EDIT_PENDING_MAX_S if pending else EDIT_GRACE_S)

    def _driver_only(self, event) -> bool:
        if not self._from_user(event):
            return False
        if self.is_driver:
            return True  # the gate (:meth:`_on`) touches the control before its callback runs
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
        """A notification in this browser's tab; with ``throttle`` at most one per second (refusals under a
        flood). The app's :meth:`Console.notify` reaches it by arbiter key."""
        if throttle:
            now = time.monotonic()
            if now - self._last_refusal < 1.0:
                return
            self._last_refusal = now
        with contextlib.suppress(Exception):  # the browser may have gone
            self.client.add_notification(title, body, auto_close_seconds=auto_close_s, color=color)

    # --- building ----------------------------------------------------------------------------------------
    def build(self) -> None:
        gui = self.client.gui
        self.control = ControlWidget(self)  # builds the banner (order 0) and the Control folder
        self.status = StatusWidget(self)
        self.motion = MotionWidget(self)
        self.pose = PoseWidget(self)
        self.obstacles_widget = ObstaclesWidget(self)
        self.faults = FaultsWidget(self) if self.app.faults_available else None
        self.record = RecordWidget(self)
        self.input_page = InputPageWidget(self)
        self.plots_widget = PlotsWidget(self)
        for w in self.widgets:
            w.build(gui)
        self._driver_inputs = [h for w in self.widgets for h in w.driver_inputs]
        self._button_groups = [h for w in self.widgets for h in w.button_groups]
        for w in self.widgets:
            w.bind(self._on)
        self.obstacles_widget.select(None if self.obstacle_dd.value == "(none)" else self.obstacle_dd.value)

    @property
    def widgets(self) -> list:
        """In build order (the folders' ``order`` places them in the panel)."""
        return [w for w in (self.control, self.status, self.motion, self.pose, self.obstacles_widget, self.faults,
                            self.record, self.input_page, self.plots_widget) if w is not None]

    # --- callbacks ---------------------------------------------------------------------------------------
    def _on(self, register, fn, driver_only: bool = True) -> None:
        """Register ``fn(event)`` through viser's ``register`` (e.g. ``handle.on_click``) as an async callback
        behind the gate: a real browser event, within this browser's GUI message budget
        (:attr:`DriverPolicy.gui_limiter`, dropped cheaply beyond it), and from the driver unless ``driver_only``
        is False. Every callback is ``async``: viser awaits it on its websocket event loop instead of queueing it
        in its shared thread pool, so a flood of messages from one browser cannot delay anyone's STOP behind a
        FIFO of callbacks. Exceptions are recorded, never raised into viser's event loop."""

        async def cb(event) -> None:
            if not self._from_user(event):
                return
            if not self.app.gui_limiter.allow(self.client_id):
                # over budget: dropped now; a value (not a click) is applied later by the UI thread with
                # whatever the element holds then, so the latest slider position is never lost
                if not getattr(event.target, "_impl", None) or not event.target._impl.is_button:
                    self._pending[id(event.target)] = PendingValue(fn, event, driver_only)
                    self.app.request_sync()
                return
            if driver_only and not self._driver_only(event):
                return
            self._touch(event.target)  # this edit's callback runs now: its in-flight mark ends (_recently_edited)
            self._pending.pop(id(event.target), None)
            try:
                fn(event)
            except Exception as exc:
                self.app.report_error(f"gui callback: {type(exc).__name__}: {exc}")

        register(cb)

    def flush_pending(self) -> None:
        """UI thread: apply the value updates the GUI budget deferred (the element's current value)."""
        while self._pending:
            try:
                key = next(iter(self._pending))
                pending = self._pending.pop(key)
            except (StopIteration, KeyError, RuntimeError):
                return
            if pending.driver_only and not self.is_driver:
                continue
            self._touch(pending.event.target)
            try:
                pending.fn(pending.event)
            except Exception as exc:
                self.app.report_error(f"gui callback: {type(exc).__name__}: {exc}")

    def _zero_sliders(self) -> None:
        self.motion.zero_sliders()

    def camera(self) -> tuple | None:
        """This browser's camera ``(position, look_at)`` [m] (None before it reported one)."""
        try:
            cam = self.client.camera
            return tuple(cam.position), tuple(cam.look_at)
        except Exception:
            return None

    def pick_obstacle(self, name: str) -> None:
        """An obstacle's shape was clicked in this browser: select it (the selector follows)."""
        self.obstacles_widget.pick(name)

    def show_pick(self, text: str) -> None:
        """The read-out of a clicked sensor disk (markdown)."""
        self.status.show_pick(text)

    def set_highlight(self, index: int | None) -> None:
        """Sensor ``index`` highlighted in this browser (its plot line; the app rings it in 3-D)."""
        self.highlighted = index
        self.plots_widget.set_highlight(index)

    # --- mirroring the shared state (UI thread) ----------------------------------------------------------------
    def refresh_obstacles(self) -> None:
        """The obstacle list changed: update the selector and the fields of the selected obstacle."""
        self.obstacles_widget.refresh()

    def sync(self, force: bool = False) -> None:
        """Mirror the loop/arbiter state into this panel (role, switches, speeds, sliders)."""
        if not self.ready or self.removed:
            return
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
            for w in self.widgets:
                w.sync(role)

    def update_status(self, text: str, fault_text: str | None = None, contact=None) -> None:
        """Status text; ``contact`` (a latched :class:`~whap_console.sim.simulation.Contact` or None) shows the
        **Acknowledge contact** button."""
        if not self.ready or self.removed:
            return
        self.status.update(text, contact)
        if self.faults is not None:
            self.faults.update(fault_text)

    def update_plots(self, history, replay=None) -> None:
        if not self.ready or self.removed:
            return
        self.plots_widget.update(history, replay)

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
