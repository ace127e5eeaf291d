"""04 — a custom avoidance strategy, registered through the strategy contract.

Run:  python examples/04_custom_strategy.py

A strategy is any callable ``ControlContext -> StrategyOutput`` (``whap_console.core.strategies.base``): it
sees what a real controller has (q, the operator's q̇_r of Eq. 4, the sensor Jacobian of Eq. 15, readings
and their calibration) and returns the filtered q̇_f. Registered under a name, it is selectable like the
built-ins (SimConfig, Simulation.set_strategy, scenario files). This one runs the paper's filter (Eq. 14)
and, in addition, caps the whole arm at half speed while any sensor reads closer than d_max.
"""

import numpy as np

from whap_console.core.strategies.base import ControlContext, StrategyOutput
from whap_console.core.strategies.passthrough import ratio_gains
from whap_console.core.strategies.registry import register_strategy
from whap_console.core.whap_filter import whap_filter_eq14
from whap_console.sim.simulation import Simulation


class CautiousWhap:
    """Eq. 14, then q̇_f scaled by 1/2 while an obstacle is inside d_max (beyond the paper)."""

    name = "cautious_whap"

    def __call__(self, ctx: ControlContext) -> StrategyOutput:
        res = whap_filter_eq14(ctx.sensor_jacobian, ctx.readings, ctx.c_max, ctx.c_min, ctx.qd_ref, ctx.valid)
        near = bool(np.any(ctx.valid & (ctx.distance_estimate < ctx.d_max)))
        qd_f = res.qd_filtered * (0.5 if near else 1.0)
        gain_pos, gain_neg = ratio_gains(ctx.qd_ref, qd_f)
        return StrategyOutput(qd_f, gain_pos, gain_neg, {"near": near})


register_strategy("cautious_whap", "WHAP + half speed inside d_max", lambda d_min, d_max: CautiousWhap())

twist = np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0])
for name in ("whap", "cautious_whap"):
    sim = Simulation.default(strategy=name)  # the name resolves through the registry
    reached = None
    for _ in range(400):
        snap = sim.step(twist)
        if reached is None and snap.clearance < 0.040:
            reached = snap.t
    print(f"{name:14s}: within 40 mm after {reached:.2f} s, rests {snap.clearance * 1000:.1f} mm from the pipe")
