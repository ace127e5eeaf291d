"""Motion folder: Enable motion, STOP and its latch, twist frame, speeds, the six twist sliders.

STOP runs first on viser's event loop and without any permission or rate check (anyone may stop): the arbiter's
stop at once, then a priority command to the loop. The arbiter latches it (status ``"stopped"``); the line under
STOP says so and how to resume (:func:`stop_latch_text`).
"""

from __future__ import annotations

import time

import numpy as np

from whap_console.console.input.limits import TokenBucket
from whap_console.console.widgets.base import ROLE_DRIVER, Gate, Widget
from whap_console.sim.loop import SetEnabled, SetSpeed, Stop

AXIS_LABELS = ("vx", "vy", "vz", "ωx", "ωy", "ωz")
STOPPED = "stopped"


def stop_latch_text(status: str, source: str) -> str:
    """The line next to STOP: empty unless the arbiter's stop is latched (``status == "stopped"``), then what
    resumes motion for the active ``source``."""
    if status != STOPPED:
        return ""
    how = ("move a slider (the twist restarts from its new value)" if source == "sliders" else
           "release and press the deadman again" if source in ("gamepad", "keyboard") else
           "release and press the device's deadman again")
    return f"**STOP latched** — twist zero until you {how}. Enable motion is unchanged."


class MotionWidget(Widget):
    def build(self, gui) -> None:
        op = self.app.loop.operator
        self._stop_bucket = TokenBucket(20.0, 20.0)  # STOP posts to the loop (arbiter stops are never limited)
        with gui.add_folder("Motion", order=3):
            self.enable_cb = gui.add_checkbox("Enable motion", op.enabled,
                                              hint="Off: the arm never moves, whatever the input says.")
            self.stop_btn = gui.add_button("STOP", color="red", hint="Zero the twist now (anyone may stop).")
            self.stop_md = gui.add_markdown("", visible=False)
            self.frame_dd = gui.add_dropdown("Twist frame", ("world", "tool"), initial_value=self.app.current_frame())
            self.speed_sl = gui.add_slider("Speed scale", 0.0, 1.0, 0.05, op.speed_scale)
            self.vmax_num = gui.add_number("Max linear [m/s]", op.v_max, min=0.01, max=2.0, step=0.01)
            self.wmax_num = gui.add_number("Max angular [rad/s]", op.w_max, min=0.01, max=5.0, step=0.01)
            self.sliders = [gui.add_slider(lbl, -1.0, 1.0, 0.01, 0.0) for lbl in AXIS_LABELS]
            self.zero_btn = gui.add_button("Zero sliders")
        self.driver_inputs = [self.enable_cb, self.frame_dd, self.speed_sl, self.vmax_num, self.wmax_num,
                              *self.sliders, self.zero_btn]

    def bind(self, on: Gate) -> None:
        p, loop, arb = self.panel, self.app.loop, self.app.arbiter

        @self.stop_btn.on_click
        async def _(event) -> None:
            # STOP first and without any rate limit or permission check: anyone may stop, at once
            if not p._from_user(event):
                return
            now = time.monotonic()
            arb.stop(p.key)  # the next cycle's twist is zero whatever else is queued
            if self._stop_bucket.allow(now):
                loop.post_priority(Stop(received_s=now, source=p.key))
            self.zero_sliders()
            self.app.request_sync()

        on(self.enable_cb.on_update, lambda e: loop.post(SetEnabled(bool(self.enable_cb.value),
                                                                    driver_epoch=arb.current().driver_epoch)))
        on(self.frame_dd.on_update, lambda e: arb.set_frame(self.frame_dd.value, p.key))  # the loop applies it
        on(self.speed_sl.on_update, lambda e: loop.post(SetSpeed(speed_scale=float(self.speed_sl.value))))
        on(self.vmax_num.on_update, lambda e: loop.post(SetSpeed(v_max=float(self.vmax_num.value))))
        on(self.wmax_num.on_update, lambda e: loop.post(SetSpeed(w_max=float(self.wmax_num.value))))

        def slider(event) -> None:
            arb.post_sliders(p.key, tuple(float(s.value) for s in self.sliders))

        for s in self.sliders:
            on(s.on_update, slider)

        def zero(event) -> None:
            self.zero_sliders()
            arb.post_sliders(p.key, (0.0,) * 6)

        on(self.zero_btn.on_click, zero)

    def zero_sliders(self) -> None:
        for s in self.sliders:
            if s.value != 0.0:
                s.value = 0.0

    def show_sliders(self, fraction) -> None:
        """Show ``fraction`` ``(6,)`` on the sliders (what the arbiter was just given, e.g. by Play Fig. 6)."""
        for s, v in zip(self.sliders, fraction, strict=False):
            s.value = round(float(v), 2)

    def sync(self, role: str) -> None:
        app, arb = self.app, self.app.arbiter
        op = app.loop.operator
        self.mirror(self.enable_cb, op.enabled, self.enable_cb.value != op.enabled)
        self.mirror(self.speed_sl, op.speed_scale, abs(self.speed_sl.value - op.speed_scale) > 1e-9)
        self.mirror(self.vmax_num, op.v_max, abs(self.vmax_num.value - op.v_max) > 1e-9)
        self.mirror(self.wmax_num, op.w_max, abs(self.wmax_num.value - op.w_max) > 1e-9)
        frame = app.current_frame()
        self.mirror(self.frame_dd, frame, self.frame_dd.value != frame)
        out = arb.current()
        latch = stop_latch_text(out.status, out.source)
        if self.stop_md.content != latch:
            self.stop_md.content = latch
        if self.stop_md.visible != bool(latch):
            self.stop_md.visible = bool(latch)
        if role == ROLE_DRIVER:
            # the arbiter zeroes the sliders on stop / source or driver change: show that
            if out.source == "sliders" and out.status != "driving" and \
                    not any(self.panel._recently_edited(s) for s in self.sliders):
                self.zero_sliders()
        else:
            f = out.twist_fraction if out.source == "sliders" else np.zeros(6)
            for s, v in zip(self.sliders, f, strict=False):
                if abs(s.value - float(v)) > 1e-6:
                    s.value = round(float(v), 2)
