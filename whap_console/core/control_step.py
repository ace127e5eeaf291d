"""One controller cycle: what a real robot's avoidance controller runs every period (paper §5, Fig. 5).

readings ``c`` + joint positions ``q`` + operator twist ``x_e``
→ kinematics (pinocchio FK + Jacobians) → ``q̇_r = J_e⁻¹ x_e`` (Eq. 4, damped near singularities)
→ sensor Jacobian ``J = J_cl J_ql`` (Eq. 15–16) → strategy (by default ``whap_hold``: the WHAP filter Eq. 10–14
with the held command tracked within its bounds; ``whap`` is Eq. 14 alone) → ``q̇_f``.

Nothing here reads ground truth: the controller only knows its joints and its sensors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from whap_console.core.constants import SENSOR_PERIOD
from whap_console.core.differential_ik import IkResult, limit_joint_velocity_fast, reference_joint_velocity
from whap_console.core.kinematics import KinematicState
from whap_console.core.sensor_jacobian import SensorJacobian
from whap_console.core.strategies.base import ControlContext, StrategyOutput
from whap_console.core.strategies.registry import DEFAULT_STRATEGY, make_strategy

_kernels = None  # whap_console.core.fast_kernels, imported when the first Controller is built (numba: ~1 s)
_SIGMA_THRESHOLD = reference_joint_velocity.__kwdefaults__["sigma_threshold"]  # Eq. 4's damping onset σ
_LAMBDA_MAX = reference_joint_velocity.__kwdefaults__["lambda_max"]  # λ_max at an exact singularity


@dataclass
class ControlOutput:
    """One cycle's result. ``n`` joints, ``m`` sensors.

    Attributes:
        qd_ref: ``(n,)`` reference joint velocity q̇_r (Eq. 4) [rad/s].
        qd_filtered: ``(n,)`` filtered joint velocity q̇_f sent to the robot [rad/s].
        gain_pos, gain_neg: ``(n,)`` filter values in [0, 1] (Fig. 6b).
        ik: the differential-IK diagnostics (damping, manipulability, limits).
        sensor_jacobian: ``(m, n)`` J of Eq. 5.
        distance_estimate: ``(m,)`` [m] distances inferred from the readings (Eq. 9 inverted).
        strategy_info: the strategy's diagnostics.
    """

    qd_ref: np.ndarray
    qd_filtered: np.ndarray
    gain_pos: np.ndarray
    gain_neg: np.ndarray
    ik: IkResult
    sensor_jacobian: np.ndarray
    distance_estimate: np.ndarray
    normal_in_world: np.ndarray
    strategy_info: dict = field(default_factory=dict)


class Controller:
    """The avoidance controller for one robot + skin + calibration.

    Args:
        robot: :class:`~whap_console.core.robot_model.RobotModel`.
        skin: :class:`~whap_console.core.sensor_skin.SensorSkin` (links checked against the robot).
        calibration: per-sensor ``c_max``/``c_min`` and ``d_min``/``d_max``
            (:class:`~whap_console.core.sensor_physics.Calibration`).
        strategy: a strategy name (see :mod:`whap_console.core.strategies.registry`) or instance.
        dt: control period [s].
        twist_frame: ``"world"`` or ``"tool"``.
    """

    def __init__(self, robot, skin, calibration, strategy=DEFAULT_STRATEGY, dt: float = SENSOR_PERIOD,
                 twist_frame: str = "world"):
        skin.check_links(robot)
        self.robot = robot
        self.skin = skin
        self.calibration = calibration
        self.dt = float(dt)
        self.twist_frame = twist_frame
        self.sensor_jacobian = SensorJacobian(skin)
        self._J = np.empty((skin.count, robot.n))
        self._J_tangential = np.empty((skin.count, 2, robot.n))
        self._all_valid = np.ones(skin.count, dtype=bool)
        self._all_valid.flags.writeable = False
        self.fusion = None  # a NeighbourFusion (core/fusion.py, beyond the paper): corrects the readings first
        # the edge points of a strategy that asks for them (``needs_edge_points``, beyond the paper): built from
        # the sensor model the readings come from (attach_sensor_model; the paper's sensor until then)
        self.sensor_model = None
        self.noise_rms = None
        self.clearance_model = None
        self.edge_points = None
        self.set_strategy(strategy)
        from whap_console.core import fast_kernels

        fast_kernels.ensure_warm()  # load (or, on a cold cache, compile) the kernels now, not in the first step
        global _kernels
        if _kernels is None:
            _kernels = fast_kernels

    def set_strategy(self, strategy) -> None:
        if isinstance(strategy, str):
            strategy = make_strategy(strategy, self.calibration.d_min, self.calibration.d_max)
        self.strategy = strategy
        if getattr(self.edge_points, "veto", None) != getattr(strategy, "edge_rule", "model"):
            self.edge_points = None  # built for another edge rule
        if getattr(strategy, "needs_edge_points", False) and self.sensor_model is not None:
            self._edge_points()

    def attach_sensor_model(self, sensor_model, noise_rms: float, clearance_model=None) -> None:
        """The sensor model behind the readings (for a strategy's edge points, built now if it needs them)."""
        self.sensor_model, self.noise_rms, self.clearance_model = sensor_model, float(noise_rms), clearance_model
        self.edge_points = None
        if getattr(self.strategy, "needs_edge_points", False):
            self._edge_points()

    def _edge_points(self):
        if self.edge_points is None:
            from whap_console.core.sensor_physics import SensorPhysics
            from whap_console.core.strategies.edge_points import EdgePointGuard

            model = self.sensor_model if self.sensor_model is not None else SensorPhysics()
            noise = self.noise_rms if self.noise_rms is not None else model.params.noise_rms
            self.edge_points = EdgePointGuard.cached(self.skin, self.robot, model, noise, self.clearance_model,
                                                     self.calibration.d_min,
                                                     veto=getattr(self.strategy, "edge_rule", "model"))
        return self.edge_points

    def step(self, q: np.ndarray, twist: np.ndarray, readings: np.ndarray, valid: np.ndarray | None = None,
             kin: KinematicState | None = None) -> ControlOutput:
        """One cycle at configuration ``q`` ``(n,)`` with operator twist ``(6,)`` and readings ``(m,)`` [V].

        ``kin``: the :class:`~whap_console.core.kinematics.KinematicState` at ``q`` if the caller has it
        already (the simulation computed it for the sensors); otherwise it is computed here, once.
        """
        robot = self.robot
        raw_readings = readings
        if self.fusion is not None:  # SimConfig.estimate = "fusion": the neighbour-fusion distance estimate
            readings = self.fusion.readings(readings)
        if kin is None:
            kin = robot.kinematics(q)
        jac_ee = kin.ee_jacobian(self.twist_frame)
        twist = np.asarray(twist, float)
        ik = self._reference_velocity(jac_ee, twist, q)
        J = self.sensor_jacobian.compute(kin, self._J)
        if valid is None:
            valid = self._all_valid
        normals = self.skin.normals_in_world(kin)
        ctx = ControlContext(q=q, twist=twist, qd_ref=ik.qd, jacobian_ee=jac_ee,
                             sensor_jacobian=J, readings=readings, c_max=self.calibration.c_max,
                             c_min=self.calibration.c_min, d_min=self.calibration.d_min,
                             d_max=self.calibration.d_max,
                             distance_estimate=self.calibration.distance_estimate(readings),
                             normal_in_world=normals, valid=valid, dt=self.dt, qd_max=robot.qd_max,
                             q_lower=robot.q_lower, q_upper=robot.q_upper, limited=ik.limited_joints)
        if getattr(self.strategy, "needs_edge_points", False):
            ctx.kin, ctx.edge_points, ctx.d_far = kin, self._edge_points(), self.calibration.d_far
            ctx.raw_readings = raw_readings
        if getattr(self.strategy, "needs_tangential_jacobian", False):
            ctx.tangential_jacobian = self.sensor_jacobian.compute_tangential(kin, self._J_tangential)
        out: StrategyOutput = self.strategy(ctx)
        qd_f = self._enforce_limits(q, out.qd_filtered)
        return ControlOutput(ik.qd, qd_f, out.gain_pos, out.gain_neg, ik, J, ctx.distance_estimate, normals,
                             out.info)

    def _reference_velocity(self, jac_ee: np.ndarray, twist: np.ndarray, q: np.ndarray) -> IkResult:
        """Eq. 4 with damping and limits (:func:`~whap_console.core.differential_ik.reference_joint_velocity`);
        through the fused compiled kernel (:func:`whap_console.core.fast_kernels.reference_velocity`, bit for
        bit the same) when numba is there and the arrays are plain float64 vectors of the right size."""
        robot = self.robot
        kernels = _kernels
        if kernels.AVAILABLE and type(q) is np.ndarray and q.dtype == np.float64 and q.shape == (robot.n,) \
                and twist.dtype == np.float64 and twist.shape == (jac_ee.shape[0],):
            try:
                qd, lam2, manip, scale, limited, near = kernels.reference_velocity(
                    jac_ee, twist, q, robot.q_lower, robot.q_upper, robot.qd_max, self.dt, _SIGMA_THRESHOLD,
                    _LAMBDA_MAX)
            except Exception:  # numba's SVD refuses non-finite input or did not converge: the numpy path decides
                pass
            else:
                return IkResult(qd, lam2, manip, scale, limited, near)
        return reference_joint_velocity(jac_ee, twist, q=q, q_lower=robot.q_lower, q_upper=robot.q_upper,
                                        qd_max=robot.qd_max, dt=self.dt, check=False)

    def _enforce_limits(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Whatever the strategy said: finite, within speed limits (direction kept), no step past a limit."""
        robot = self.robot
        kernels = _kernels
        if kernels.AVAILABLE and type(qd) is np.ndarray and qd.dtype == np.float64 and qd.shape == q.shape \
                and type(q) is np.ndarray and q.dtype == np.float64:  # the robot's limits are float64 (n,)
            return kernels.limit_velocity(qd, q, robot.q_lower, robot.q_upper, robot.qd_max, self.dt, True)[0]
        return limit_joint_velocity_fast(qd, q, robot.q_lower, robot.q_upper, robot.qd_max, self.dt, True)[0]
