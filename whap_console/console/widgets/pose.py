"""Pose & strategy folder: named poses (with the near-obstacle warning), Reset simulation / scene, Play Fig. 6,
the strategy and the distance estimate (both posted to the loop), Show what the filter does."""

from __future__ import annotations

import time

from whap_console.console import labels
from whap_console.console.widgets.base import Gate, Widget
from whap_console.core.strategies.registry import STRATEGIES
from whap_console.sim.loop import ResetSim, SetEstimate, SetPose, SetStrategy

POSES = ("qz", "qr", "qs", "qn", "home")


def strategy_markdown(name: str) -> str:
    label = STRATEGIES.get(name, (name,))[0]
    return f"<small>`{name}`: {label}</small>"


class PoseWidget(Widget):
    def build(self, gui) -> None:
        app = self.app
        with gui.add_folder("Pose & strategy", order=4):
            named = app.sim.robot.named_poses
            poses = [p for p in POSES if p in named] or list(named)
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
            self.strategy_md = gui.add_markdown(strategy_markdown(app.current_strategy()))
            self.estimate_dd = gui.add_dropdown("Estimate", tuple(labels.ESTIMATE_LABELS.values()),
                                                initial_value=labels.estimate_label(app.current_estimate()),
                                                hint=labels.ESTIMATE_HINT)
            self.filter_cb = gui.add_checkbox(
                "Show what the filter does", False,
                hint="A translucent ghost arm where the commanded (unfiltered) motion would be in 0.5 s, and each "
                     "seeing sensor's distance estimate as a ray along its normal, coloured like its disk.")
        self.driver_inputs = [self.pose_bg, self.reset_btn, self.strategy_dd, self.estimate_dd, self.reset_scene_btn,
                              self.fig6_btn, self.filter_cb]
        self.button_groups = [self.pose_bg]

    def bind(self, on: Gate) -> None:
        p, app, loop, arb = self.panel, self.app, self.app.loop, self.app.arbiter

        def pose(event) -> None:
            code = labels.pose_code(self.pose_bg.value)
            q = app.sim.robot.named_poses.get(code)
            if q is None:
                return
            warning = labels.pose_warning(app.sim.robot, app.obstacles, q, app.calibration.d_max, code)
            pending = self._pose_pending
            if warning and not (pending and pending[0] == code and time.monotonic() - pending[1] < 10.0):
                self._pose_pending = (code, time.monotonic())  # a second press within 10 s goes there anyway
                p.notify("Pose near an obstacle", warning, "yellow")
                return
            self._pose_pending = None
            loop.post(SetPose(tuple(float(v) for v in q)))

        on(self.pose_bg.on_click, pose)

        def reset(event) -> None:
            loop.post(ResetSim(app.start_q))
            arb.post_sliders(p.key, (0.0,) * 6)
            p.motion.zero_sliders()

        on(self.reset_btn.on_click, reset)

        def strategy(event) -> None:
            code = labels.strategy_code(self.strategy_dd.value)
            loop.post(SetStrategy(code))
            self.strategy_md.content = strategy_markdown(code)

        on(self.strategy_dd.on_update, strategy)
        on(self.estimate_dd.on_update, lambda e: loop.post(SetEstimate(labels.estimate_code(self.estimate_dd.value))))
        on(self.reset_scene_btn.on_click, lambda e: app.reset_scene())

        def fig6(event) -> None:
            p.motion.zero_sliders()
            arb.post_sliders(p.key, (0.0,) * 6)
            app.play_fig6(p.key)

        on(self.fig6_btn.on_click, fig6)

        def filter_view(event) -> None:
            app.filter_view.visible = bool(self.filter_cb.value)
            app.request_sync()

        on(self.filter_cb.on_update, filter_view)

    def sync(self, role: str) -> None:
        app = self.app
        strategy = app.current_strategy()
        if self.strategy_dd.value != labels.strategy_label(strategy) and \
                not self.panel._recently_edited(self.strategy_dd):
            self.strategy_dd.value = labels.strategy_label(strategy)
            self.strategy_md.content = strategy_markdown(strategy)
        est = labels.estimate_label(app.current_estimate())
        self.mirror(self.estimate_dd, est, self.estimate_dd.value != est)
        fv = app.filter_view
        if fv is not None:
            self.mirror(self.filter_cb, fv.visible, self.filter_cb.value != fv.visible)
