"""WHAP with a tangential guard inside the stop distance — an extension beyond the paper.

Eq. 14 restricts only each sensor's velocity along its approach vector (Eq. 15–16): the obstacle is assumed to lie
on the sensor's normal, and motion along the face is free. Near a face's edge that assumption fails: an obstacle in
front of the face's plane but beyond its edge is read close by the sensors there, yet a joint that moves the
face *within its plane* (for the PUMA's upper-arm and forearm side faces: q2 and q3, whose axes are parallel to
those faces' normals) sweeps the edge into it. The stress campaign with the ideal range sensor and the
coverage-aware calibration traces its remaining contacts to exactly this.

The guard: after Eq. 14, for every trusted sensor ``i`` whose distance estimate (Eq. 9) is inside the stop
distance, ``d̂_i < d_min`` — a place an approach along the normal never reaches, since Eq. 13 stops it at
``d_min`` — each joint ``j`` may move sensor ``i`` along its face at most

    |T_ij| |q̇_j| ≤ d̂_i / τ        (τ = :data:`TANGENTIAL_TIME` [s]; ``T_ij`` ``(2,)``, the tangential Jacobian)

unless that joint's motion takes the sensor away from what it faces (``J_ij q̇_j < 0``, Eq. 5's sign), which
stays free as in the paper. At contact the tangential motion stops; at ``d_min`` the cap is ``d_min/τ`` =
0.3 m/s, and outside the stop distance the guard does nothing — the behaviour of Eq. 14 (slowdown from
``d_max``, stop at ``d_min``, free escape and sliding) is unchanged there.
"""

from __future__ import annotations

import numpy as np

from whap_console.core.strategies.base import ControlContext, StrategyOutput
from whap_console.core.strategies.whap import WhapEq14

TANGENTIAL_TIME = 0.1  #: [s] τ: inside d_min a sensor may slide along its face at d̂ / τ at most


class WhapEdgeGuard(WhapEq14):
    """Eq. 14, then the tangential guard of the module docstring (per joint, like Eq. 14)."""

    name = "whap_edge_guard"
    label = "WHAP + tangential guard inside d_min (beyond the paper)"
    needs_tangential_jacobian = True

    def __init__(self, tangential_time: float = TANGENTIAL_TIME):
        self.tangential_time = float(tangential_time)

    def __call__(self, ctx: ControlContext) -> StrategyOutput:
        out = super().__call__(ctx)
        inside = ctx.valid & (ctx.distance_estimate < ctx.d_min)
        if not inside.any() or ctx.tangential_jacobian is None:
            return out
        qd = out.qd_filtered
        sliding = np.linalg.norm(ctx.tangential_jacobian[inside], axis=1)  # (k, n) [m/s per rad/s]
        allowed = ctx.distance_estimate[inside] / self.tangential_time  # (k,) [m/s]
        retreating = ctx.sensor_jacobian[inside] * qd[None, :] < 0.0  # (k, n): this joint moves sensor i away
        with np.errstate(divide="ignore", invalid="ignore"):
            cap = np.where(retreating | (sliding <= 1e-12), np.inf, allowed[:, None] / sliding)  # (k, n) [rad/s]
        cap = cap.min(axis=0)
        guarded = np.clip(qd, -cap, cap)
        if np.array_equal(guarded, qd):
            return out
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(qd != 0.0, np.abs(guarded) / np.abs(qd), 1.0)
        out.gain_pos = np.where(qd > 0.0, out.gain_pos * ratio, out.gain_pos)
        out.gain_neg = np.where(qd < 0.0, out.gain_neg * ratio, out.gain_neg)
        out.qd_filtered = guarded
        out.info["tangential_cap"] = cap
        return out
