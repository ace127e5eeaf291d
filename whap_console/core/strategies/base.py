"""The contract every avoidance strategy implements.

The control step (see ``control_step.py``) computes, each cycle, the operator's reference joint velocity
``qd_ref = J_e⁻¹ x_e`` (Eq. 4) and everything a strategy may use about the sensors; a strategy returns the
filtered joint velocity ``qd_f`` that is sent to the robot. A strategy never reads ground truth: only
what a real controller has (joint positions, Jacobians, sensor readings and their calibration).

Staying fast (the WHAP control step costs a few tens of µs, so a strategy's own overhead shows): read the
context's arrays, never copy them (they are fresh per cycle or read-only); vectorise over sensors, never loop
over them in Python; do the expensive work (a QP, ``scipy.optimize.lsq_linear``) only when something binds —
first reduce to the rows that can (``e_c > 0``: nearer than ``d_max``, and approaching), and return ``q̇_r``
itself when there are none; call :func:`~whap_console.core.whap_filter.whap_filter_eq14` with
``check=False`` and ``valid=None`` when every sensor is valid (its compiled path); return fresh arrays in
:class:`StrategyOutput` (the snapshot keeps them).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np


@dataclass
class ControlContext:
    """What a strategy sees in one control cycle. ``n`` joints, ``m`` sensors.

    Attributes:
        q: ``(n,)`` joint positions [rad] (a prismatic rail joint in [m]).
        twist: ``(6,)`` commanded end-effector twist ``x_e`` = (v [m/s], ω [rad/s]) in the frame of
            ``jacobian_ee``.
        qd_ref: ``(n,)`` reference joint velocity ``q̇_r`` from the differential IK (Eq. 4) [rad/s].
        jacobian_ee: ``(6, n)`` manipulator Jacobian ``J_e`` in the twist's frame (Eq. 1).
        sensor_jacobian: ``(m, n)`` ``J`` of Eq. 5/15: row i maps q̇ to the velocity of sensor i along its
            outward normal (approach vector) [m/s per rad/s]. Positive = moving toward what the sensor faces.
        readings: ``(m,)`` sensor readings ``c`` [V] (lower = closer; faulted sensors already replaced by
            their fail-safe value, see ``valid``).
        c_max: ``(m,)`` reading at ``d_max`` [V] (Eq. 9).
        c_min: ``(m,)`` reading at ``d_min`` [V] (Eq. 9).
        d_min: distance where motion toward an obstacle must stop [m].
        d_max: distance where the slowdown begins [m].
        distance_estimate: ``(m,)`` distance [m] from the reading through the linear map of Eq. 9,
            clipped to ``[0, d_far]``; ``d_far`` (a large number) where the reading is above ``c_max``'s
            linear extrapolation range.
        normal_in_world: ``(m, 3)`` each sensor's outward unit normal in the world frame.
        valid: ``(m,)`` True where the sensor reading is trusted.
        dt: control period [s].
        qd_max: ``(n,)`` joint speed limits [rad/s].
        q_lower, q_upper: ``(n,)`` joint position limits [rad].
        tangential_jacobian: ``(m, 2, n)`` how each joint moves each sensor along two unit tangents of its
            face [m/s per rad/s] (:meth:`~whap_console.core.sensor_jacobian.SensorJacobian.compute_tangential`);
            computed only for a strategy whose ``needs_tangential_jacobian`` is True, else None.
        limited: ``(n,)`` bool, True where the differential IK's joint-position clamp cut ``q̇_r`` (the joint is
            at a limit), or None when unknown.
        kin, edge_points, d_far, raw_readings: for a strategy whose ``needs_edge_points`` is True (else None):
            the :class:`~whap_console.core.kinematics.KinematicState` at ``q``, the skin's
            :class:`~whap_console.core.strategies.edge_points.EdgePointGuard`, the estimate's ceiling [m] and the
            sensors' own readings ``(m,)`` [V] before the neighbour fusion's correction (``readings`` is
            corrected under ``SimConfig.estimate = "fusion"``; the edge points' model is of the sensors' own).
        cell_points: for a strategy whose ``needs_cell_points`` is True (else None): the skin's
            :class:`~whap_console.core.strategies.cell_points.CellPoints` (each sensor's cell corners, beyond the
            paper); ``kin`` is set then too.
    """

    q: np.ndarray
    twist: np.ndarray
    qd_ref: np.ndarray
    jacobian_ee: np.ndarray
    sensor_jacobian: np.ndarray
    readings: np.ndarray
    c_max: np.ndarray
    c_min: np.ndarray
    d_min: float
    d_max: float
    distance_estimate: np.ndarray
    normal_in_world: np.ndarray
    valid: np.ndarray
    dt: float
    qd_max: np.ndarray
    q_lower: np.ndarray | None = None
    q_upper: np.ndarray | None = None
    tangential_jacobian: np.ndarray | None = None
    limited: np.ndarray | None = None
    kin: object | None = None
    edge_points: object | None = None
    d_far: float | None = None
    raw_readings: np.ndarray | None = None
    cell_points: object | None = None


@dataclass
class StrategyOutput:
    """A strategy's answer.

    Attributes:
        qd_filtered: ``(n,)`` filtered joint velocity ``q̇_f`` [rad/s].
        gain_pos: ``(n,)`` per-joint filter value in [0, 1] for motion in the + direction (Fig. 6b);
            1 = unrestricted.
        gain_neg: ``(n,)`` same for the − direction.
        info: free-form diagnostics (e.g. the active sensor per joint, solver status).
    """

    qd_filtered: np.ndarray
    gain_pos: np.ndarray
    gain_neg: np.ndarray
    info: dict = field(default_factory=dict)


class FusedPath(NamedTuple):
    """A strategy's declaration that the controller may run its common case in the fused compiled step
    (:func:`whap_console.core.fast_kernels.control_step`, beyond the paper: the same equations in one call).

    Attributes:
        kind: ``"eq14"`` — the strategy *is* Eq. 14 on the context (strategy ``whap``); ``"eq14_direction"`` —
            Eq. 14's answer whenever the direction cosine κ of the executed twist against the command is
            ≥ ``cos_full`` (strategy ``whap_hold``'s first branch), the strategy itself otherwise.
        rotation_length: ``ℓ`` [m] of the direction cosine's weighting ``diag(1, 1, 1, ℓ, ℓ, ℓ)``.
        cos_full: κ_1.
    """

    kind: str
    rotation_length: float = 0.0
    cos_full: float = 0.0


class Strategy(Protocol):
    """An avoidance strategy. ``name`` is its registry key (e.g. ``"whap"``).

    Optional: ``fused_path() -> FusedPath | None`` — the fused compiled path for its common case (the controller
    then skips the context and calls the strategy only where the declaration says so). A declaration must give
    exactly what ``__call__`` returns, bit for bit (``tests/test_fused_step.py``); a subclass that overrides
    ``__call__`` gets None unless it declares again. Without it the controller builds the context and calls
    the strategy every cycle (the generic path).
    """

    name: str

    def __call__(self, ctx: ControlContext) -> StrategyOutput: ...
