"""The paper's strategy: the WHAP filter (Eq. 14), its conservative variant (Eq. 8) and, for a redundant arm,
the WHAP-weighted pseudo-inverse (Eq. 17)."""

from __future__ import annotations

import numpy as np

from whap_console.core.differential_ik import reference_joint_velocity
from whap_console.core.strategies.base import ControlContext, FusedPath, StrategyOutput
from whap_console.core.whap_filter import filter_gain, whap_filter_eq8, whap_filter_eq14


def _output(result, extra: dict | None = None) -> StrategyOutput:
    info = {"active_sensor_pos": result.active_sensor_pos, "active_sensor_neg": result.active_sensor_neg,
            "e_q_pos": result.e_q_pos, "e_q_neg": result.e_q_neg}
    if extra:
        info.update(extra)
    return StrategyOutput(result.qd_filtered, result.gain_pos, result.gain_neg, info)


class WhapEq14:
    """The WHAP filter of Eq. 10–14: column maximisation per joint and direction."""

    name = "whap"
    label = "WHAP (Eq. 14)"

    def __call__(self, ctx: ControlContext) -> StrategyOutput:
        all_valid = bool(ctx.valid.all())
        r = whap_filter_eq14(ctx.sensor_jacobian, ctx.readings, ctx.c_max, ctx.c_min, ctx.qd_ref,
                             None if all_valid else ctx.valid, check=False)
        return _output(r)

    def fused_path(self) -> FusedPath | None:
        """Eq. 14 is all of it: the fused compiled step may run it (None for a subclass with its own call)."""
        return _EQ14 if type(self).__call__ is WhapEq14.__call__ else None


_EQ14 = FusedPath("eq14")


class WhapEq8:
    """The conservative solution of Eq. 8 (with Eq. 10 for the allowed approach speeds)."""

    name = "whap_eq8"
    label = "WHAP conservative (Eq. 8)"

    def __call__(self, ctx: ControlContext) -> StrategyOutput:
        r = whap_filter_eq8(ctx.sensor_jacobian, ctx.readings, ctx.c_max, ctx.c_min, ctx.qd_ref, ctx.valid)
        return _output(r)


class WhapEq17:
    """Eq. 17 for a redundant arm: ``q̇_c = W (J_e W)⁺ ẋ_e`` with ``W`` the WHAP filter values.

    1. Eq. 14 on the operator's ``q̇_r`` gives per-joint filter values ``W_jj`` (in the commanded direction).
    2. Eq. 17 re-solves the twist with the filtered joints down-weighted, so the remaining joints take over
       the end-effector motion where the arm has spare degrees of freedom. The pseudo-inverse is the damped
       one of :func:`~whap_console.core.differential_ik.reference_joint_velocity` (damping only near a
       singularity of ``J_e W``), with the same joint limits, so an unreachable part of the twist cannot
       blow up the joint speeds.
    3. Eq. 14 is applied once more to ``q̇_c`` so no joint ever moves a sensor toward an obstacle faster than
       the WHAP filter allows (the re-solve could otherwise recruit a joint that drives another sensor in).

    On a non-redundant arm (``n ≤ 6``) there is nothing to re-solve with (§5: "for a redundant robot"):
    ``J_e W`` loses rank as soon as a weight reaches 0, so this strategy is then exactly Eq. 14.
    """

    name = "whap_eq17"
    label = "WHAP weighted pseudo-inverse (Eq. 17)"

    def __call__(self, ctx: ControlContext) -> StrategyOutput:
        first = whap_filter_eq14(ctx.sensor_jacobian, ctx.readings, ctx.c_max, ctx.c_min, ctx.qd_ref, ctx.valid)
        w = filter_gain(first)
        if np.all(w >= 1.0) or ctx.jacobian_ee.shape[1] <= ctx.jacobian_ee.shape[0]:
            return _output(first, {"weights": w})
        qd_c = reference_joint_velocity(ctx.jacobian_ee, ctx.twist, q=ctx.q, q_lower=ctx.q_lower,
                                        q_upper=ctx.q_upper, qd_max=ctx.qd_max, dt=ctx.dt, weights=w).qd
        second = whap_filter_eq14(ctx.sensor_jacobian, ctx.readings, ctx.c_max, ctx.c_min, qd_c, ctx.valid)
        out = _output(second, {"weights": w})
        # report the filter values of the first pass: how much each commanded joint was restricted
        out.gain_pos, out.gain_neg = first.gain_pos, first.gain_neg
        return out
