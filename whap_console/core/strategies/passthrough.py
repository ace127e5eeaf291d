"""The "none" strategy (the raw operator command) and small helpers shared by the baseline strategies.

The helpers (:func:`limit_joint_speed`, :func:`ratio_gains`) live here because this is the one baseline
module every other baseline may import without a cycle; they could move to ``base.py`` later.
"""

from __future__ import annotations

import numpy as np

from whap_console.core.strategies.base import ControlContext, StrategyOutput


def limit_joint_speed(qd: np.ndarray, qd_max: np.ndarray) -> tuple[np.ndarray, float]:
    """Scale a joint velocity uniformly so that ``|q̇_j| ≤ q̇_max,j`` for every joint.

    Uniform scaling keeps the direction of ``q̇`` (hence the direction of the end-effector twist).
    A non-finite ``q̇`` (overflow from an ill-conditioned solve) becomes zero: the fail-safe.

    Args:
        qd: ``(n,)`` joint velocity [rad/s].
        qd_max: ``(n,)`` joint speed limits [rad/s] (``inf`` allowed, ``0`` forbids motion of that joint).

    Returns:
        ``(qd_limited (n,), scale)`` with ``scale`` in [0, 1] (0 when ``qd`` was not finite).
    """
    qd = np.asarray(qd, dtype=float)
    if not np.all(np.isfinite(qd)):
        return np.zeros_like(qd), 0.0
    speed = np.abs(qd)
    limit = np.abs(np.asarray(qd_max, dtype=float))
    over = speed > limit
    if not np.any(over):
        return qd.copy(), 1.0
    scale = float(np.min(limit[over] / speed[over]))
    return qd * scale, scale


def ratio_gains(qd_ref: np.ndarray, qd_f: np.ndarray, eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint filter values ``(gain_pos, gain_neg)`` read off a filtered command.

    For joint j commanded in the + direction (``q̇_r,j > eps``), ``gain_pos_j = clip(q̇_f,j / q̇_r,j, 0, 1)``;
    likewise ``gain_neg`` for the − direction. The direction that was not commanded (and both directions of
    a joint with ``|q̇_r,j| ≤ eps``) report 1: the strategy's effect there is unknown, not a restriction.
    A strategy that *adds* motion (repulsion) therefore shows gain 1 on an uncommanded joint even though it
    moves.
    """
    qd_ref = np.asarray(qd_ref, dtype=float)
    qd_f = np.asarray(qd_f, dtype=float)
    gain_pos = np.ones_like(qd_ref)
    gain_neg = np.ones_like(qd_ref)
    pos = qd_ref > eps
    neg = qd_ref < -eps
    gain_pos[pos] = np.clip(qd_f[pos] / qd_ref[pos], 0.0, 1.0)
    gain_neg[neg] = np.clip(qd_f[neg] / qd_ref[neg], 0.0, 1.0)
    return gain_pos, gain_neg


class Passthrough:
    """No avoidance: ``q̇_f = q̇_r`` (only limited to ``q̇_max`` by uniform scaling, which the differential IK
    normally did already). Stateless and deterministic."""

    name = "none"

    def __call__(self, ctx: ControlContext) -> StrategyOutput:
        qd_f, scale = limit_joint_speed(ctx.qd_ref, ctx.qd_max)
        n = qd_f.shape[0]
        return StrategyOutput(
            qd_filtered=qd_f,
            gain_pos=np.ones(n),
            gain_neg=np.ones(n),
            info={"speed_scale": scale},
        )
