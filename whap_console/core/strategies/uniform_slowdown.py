"""Uniform slowdown, the baseline of MoveIt Servo's collision checking.

MoveIt Servo (``collision_check.cpp``) multiplies the *whole* outgoing command by one scalar computed from
the nearest robot↔scene distance ``d``:

    s(d) = 1                      for d ≥ θ
    s(d) = exp(k (d − θ))         for d < θ,   k = −ln(0.001) / θ

so ``s(θ) = 1`` and ``s(0) = 0.001``; their default scene threshold is θ = 20 mm. (MoveIt additionally sets
``s = 0`` when its collision checker reports an actual collision; a proximity sensor cannot tell contact
from "at zero estimated distance", so here that is the opt-in ``zero_at_contact``.)

Our ``d`` is the nearest *estimated* distance: ``min(ctx.distance_estimate)`` over valid sensors,
**regardless of direction** — like MoveIt, which looks at the distance only, not at whether the arm is moving
toward or away from the obstacle. Consequences, by design of the baseline: motion away from an obstacle and
tangential motion are slowed exactly as much as the approach, and the arm never stops completely
(``s ≥ 0.001``) except with ``zero_at_contact``.
"""

from __future__ import annotations

import math

import numpy as np

from whap_console.core.strategies.base import ControlContext, StrategyOutput
from whap_console.core.strategies.passthrough import limit_joint_speed


class UniformSlowdown:
    """One scalar ``s(d)`` on all joint velocities: ``q̇_f = s · q̇_r`` (MoveIt Servo style).

    Args:
        theta: proximity threshold θ [m] where slowing starts (MoveIt's default scene threshold 0.020).
        zero_at_contact: if True, ``s = 0`` when the nearest estimated distance is ≤ 0 (MoveIt's
            "in collision → halt"); default False, so ``s(0) = 0.001`` as in the exponential law.

    Stateless and deterministic. With no valid sensor, ``d = inf`` and ``s = 1`` (nothing to slow for).
    """

    name = "uniform_slowdown"

    def __init__(self, theta: float = 0.020, zero_at_contact: bool = False, name: str | None = None):
        if not (theta > 0.0 and math.isfinite(theta)):
            raise ValueError(f"theta must be a positive finite distance [m], got {theta!r}")
        self.theta = float(theta)
        self.k = -math.log(0.001) / self.theta  # [1/m]
        self.zero_at_contact = bool(zero_at_contact)
        if name is not None:
            self.name = name

    @classmethod
    def matched(cls, d_min: float, d_max: float, **kwargs) -> UniformSlowdown:
        """The variant with θ matched to our band: θ = ``d_max`` (slowing starts where WHAP's does).

        ``d_min`` is accepted for symmetry and validation only: the MoveIt law has a single parameter, so the
        scale at ``d_min`` is ``exp(−ln(1000)(d_max − d_min)/d_max)`` (≈ 0.008 for 30/100 mm), not zero.
        """
        if not d_max > d_min:
            raise ValueError(f"need d_max > d_min, got d_min={d_min!r}, d_max={d_max!r}")
        kwargs.setdefault("name", "uniform_slowdown_matched")
        return cls(theta=d_max, **kwargs)

    def scale(self, d: float) -> float:
        """MoveIt's velocity scale ``s(d)`` for a nearest distance ``d`` [m]: 1 at d ≥ θ, 0.001 at d = 0."""
        if not d < self.theta:  # also catches d = inf
            return 1.0
        if self.zero_at_contact and d <= 0.0:
            return 0.0
        return float(math.exp(self.k * (d - self.theta)))

    def __call__(self, ctx: ControlContext) -> StrategyOutput:
        valid = np.asarray(ctx.valid, dtype=bool)
        dist = np.where(valid, np.nan_to_num(np.asarray(ctx.distance_estimate, dtype=float), nan=math.inf), math.inf)
        nearest = int(np.argmin(dist)) if dist.size else -1
        d = float(dist[nearest]) if dist.size else math.inf
        if not d < math.inf:
            nearest = -1
        s = self.scale(d)
        qd_f, speed_scale = limit_joint_speed(s * np.asarray(ctx.qd_ref, dtype=float), ctx.qd_max)
        n = qd_f.shape[0]
        return StrategyOutput(
            qd_filtered=qd_f,
            gain_pos=np.full(n, s),
            gain_neg=np.full(n, s),
            info={"scale": s, "nearest_distance": d, "nearest_sensor": nearest, "speed_scale": speed_scale},
        )
