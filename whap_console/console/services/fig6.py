"""**Play Fig. 6**: stage the paper's Fig. 6 experiment in one click (§5, Fig. 6).

Home pose, the Fig. 6 pipe (:func:`~whap_console.sim.scenes.fig6_pipe`), the tool-frame waist-rotation twist
(:func:`~whap_console.sim.scenes.waist_rotation_twist`) held on the driver's sliders, strategy ``whap``
(Eq. 14), motion on, plots reset. The arm slows inside d_max and rests near d_min.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from whap_console.sim import scenes
from whap_console.sim.loop import Call, ControlLoop

FIG6_SPEED = 0.200  #: [m/s] the middle speed of Fig. 6


@dataclass(frozen=True)
class Fig6Plan:
    """What :func:`stage_fig6` sets: the sliders' ``fraction`` ``(6,)`` and the maximum speeds that express the
    twist (``v_max`` [m/s], ``w_max`` [rad/s], raised only when the panel's are too small)."""

    fraction: np.ndarray
    v_max: float
    w_max: float


def fig6_plan(robot, v_max: float, w_max: float, speed: float = FIG6_SPEED) -> Fig6Plan:
    """The slider fraction of the Fig. 6 twist at ``speed`` [m/s] with maxima ``v_max`` / ``w_max``."""
    twist = scenes.waist_rotation_twist(robot, speed)
    if np.any(np.abs(twist) > np.array([v_max] * 3 + [w_max] * 3)):  # the maxima cannot express it: make room
        v_max = max(v_max, float(np.max(np.abs(twist[:3]))))
        w_max = max(w_max, float(np.max(np.abs(twist[3:]))))
    return Fig6Plan(twist / np.array([v_max] * 3 + [w_max] * 3), float(v_max), float(w_max))


def stage_fig6(app, key: str, speed: float = FIG6_SPEED) -> bool:
    """Stage Fig. 6 for the driver ``key`` (False, nothing done, when ``key`` does not drive). The sliders are
    the arbiter's (the one owner of the twist fraction); pose, pipe, strategy, frame and speeds are one loop
    command, after which motion is on."""
    arb = app.arbiter
    if not arb.is_driver(key):
        return False
    robot = app.sim.robot
    pipe = scenes.fig6_pipe(robot, app.sim.skin)
    op = app.loop.operator
    plan = fig6_plan(robot, op.v_max, op.w_max, speed)
    arb.set_active_source("sliders", key)
    arb.set_frame("tool", key)
    home = robot.home.copy()

    def fn(loop: ControlLoop) -> None:
        sim = loop.sim
        loop.operator.enabled = False
        sim.reset(home)
        sim.set_obstacles([pipe])
        sim.set_strategy("whap")
        sim.set_twist_frame("tool")
        loop.operator.speed_scale = 1.0
        loop.operator.v_max, loop.operator.w_max = plan.v_max, plan.w_max
        app.history.clear()
        loop.operator.enabled = True

    app.loop.post(Call(fn, "play fig6"))
    arb.post_sliders(key, tuple(float(v) for v in plan.fraction))
    p = app.driver_panel()
    if p is not None:
        p.motion.show_sliders(plan.fraction)
        p._touch(p.motion.enable_cb)
    return True
