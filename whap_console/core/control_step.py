"""One controller cycle: what a real robot's avoidance controller runs every period (paper §5, Fig. 5).

readings ``c`` + joint positions ``q`` + operator twist ``x_e``
→ kinematics (pinocchio FK + Jacobians) → ``q̇_r = J_e⁻¹ x_e`` (Eq. 4, damped near singularities)
→ sensor Jacobian ``J = J_cl J_ql`` (Eq. 15–16) → strategy (by default ``whap_hold``: the WHAP filter Eq. 10–14
with the held command tracked within its bounds; ``whap`` is Eq. 14 alone) → ``q̇_f``.

Nothing here reads ground truth: the controller only knows its joints and its sensors.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from whap_console.core.constants import SENSOR_PERIOD
from whap_console.core.differential_ik import IkResult, limit_joint_velocity_fast, reference_joint_velocity
from whap_console.core.kinematics import KinematicState
from whap_console.core.sensor_jacobian import SensorJacobian
from whap_console.core.strategies.base import ControlContext, StrategyOutput
from whap_console.core.strategies.hold import _TINY
from whap_console.core.strategies.registry import DEFAULT_STRATEGY, make_strategy
from whap_console.core.whap_filter import _SNAP, JACOBIAN_EPS

_kernels = None  # whap_console.core.fast_kernels, imported when the first Controller is built (numba: ~1 s)
_FK = None  # the same module, for the fused output's layout (tests swap _kernels for a numpy-only stand-in)
_HEADER = 0  # fast_kernels.FUSED_HEADER, set with _kernels
_FUSED_KINDS = {"eq14": 0, "eq14_direction": 1}
_F64, _BOOL, _TWIST = np.dtype(np.float64), np.dtype(np.bool_), (6,)  # fast_kernels.FUSED_EQ14, FUSED_EQ14_DIRECTION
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


class FusedControlOutput:
    """A :class:`ControlOutput` of the fused compiled step, built on access (beyond the paper: bookkeeping only).

    The kernel (:func:`whap_console.core.fast_kernels.control_step`) hands back one fresh flat array per cycle;
    each attribute is a view of it (or, for the normals and the diagnostics, computed from it) made on first
    access and kept, so a cycle pays only for what its caller reads. Nothing is shared with the controller or a
    later cycle: an output kept across steps stays as it was. Same attributes, shapes and dtypes as
    :class:`ControlOutput` (``tests/test_fused_step.py`` compares them bit for bit).
    """

    def __init__(self, result: np.ndarray, kin: KinematicState, controller: Controller, kind: int):
        self._r = result  # the kernel's flat result (fast_kernels.control_step)
        self._kin = kin
        self._ctrl = controller  # for n, m and the skin (constants)
        self._kind = kind

    def _row(self, k: int) -> np.ndarray:
        n = self._ctrl._fused_n[0]
        a = _HEADER + k * n
        return self._r[a:a + n]

    @cached_property
    def qd_ref(self) -> np.ndarray:
        return self._row(0)

    @cached_property
    def qd_filtered(self) -> np.ndarray:
        return self._row(1)

    @cached_property
    def gain_pos(self) -> np.ndarray:
        return self._row(2)

    @cached_property
    def gain_neg(self) -> np.ndarray:
        return self._row(3)

    @cached_property
    def ik(self) -> IkResult:
        r = self._r
        return IkResult(self.qd_ref, float(r[_FK.FUSED_DAMPING]), float(r[_FK.FUSED_MANIPULABILITY]),
                        float(r[_FK.FUSED_SCALE]), self._row(8) != 0.0, bool(r[_FK.FUSED_NEAR_SINGULAR]))

    @cached_property
    def distance_estimate(self) -> np.ndarray:
        n, m = self._ctrl._fused_n[0], self._ctrl._fused_m[0]
        a = _HEADER + 9 * n
        return self._r[a:a + m]

    @cached_property
    def sensor_jacobian(self) -> np.ndarray:
        n, m = self._ctrl._fused_n[0], self._ctrl._fused_m[0]
        return self._r[_HEADER + 9 * n + m:].reshape(m, n)

    @cached_property
    def normal_in_world(self) -> np.ndarray:
        return self._ctrl.skin.normals_in_world(self._kin)

    @cached_property
    def strategy_info(self) -> dict:
        info = {"active_sensor_pos": self._row(6).astype(np.int64),
                "active_sensor_neg": self._row(7).astype(np.int64),
                "e_q_pos": self._row(4), "e_q_neg": self._row(5)}
        if self._kind == _FK.FUSED_EQ14_DIRECTION:
            info["direction_cos"] = float(self._r[_FK.FUSED_KAPPA])
        return info

    def __repr__(self) -> str:
        return f"FusedControlOutput(qd_filtered={self.qd_filtered!r})"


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
        self.cell_points = None  # the skin's cell corners, for a strategy with needs_cell_points (built on first use)
        self._fused_setup(robot, skin, calibration)
        self.set_strategy(strategy)
        from whap_console.core import fast_kernels

        fast_kernels.ensure_warm()  # load (or, on a cold cache, compile) the kernels now, not in the first step
        global _kernels, _FK, _HEADER
        if _kernels is None:
            _kernels = _FK = fast_kernels
            _HEADER = fast_kernels.FUSED_HEADER
        params = np.zeros(fast_kernels.FUSED_PARAMS)
        params[fast_kernels.P_DT] = self.dt
        params[fast_kernels.P_SIGMA] = _SIGMA_THRESHOLD
        params[fast_kernels.P_LAMBDA] = _LAMBDA_MAX
        params[fast_kernels.P_EPS] = JACOBIAN_EPS
        params[fast_kernels.P_SNAP] = _SNAP
        params[fast_kernels.P_D_MIN] = calibration.d_min
        params[fast_kernels.P_D_FAR] = calibration.d_far
        params[fast_kernels.P_TINY] = _TINY
        params[fast_kernels.P_W:fast_kernels.P_W + 3] = 1.0
        params[fast_kernels.P_COS_FULL] = np.nan  # set from the strategy's declaration
        shapes = [(int(b - a), robot.n) for a, b in zip(self._fused_start[:-1], self._fused_start[1:], strict=True)]
        params[fast_kernels.P_LOOP_PRODUCTS] = 1.0 if fast_kernels.loop_products_match_numpy(shapes) else 0.0
        self._fused_constants = fast_kernels.pack_fused_constants(self._fused_rows, self._fused_index,
                                                                  self._fused_start, self._fused_sensor,
                                                                  self._fused_limits, params)
        self._fused_param_buffer = self._fused_constants[0][:fast_kernels.FUSED_PARAMS]  # a view: dt, strategy

    @property
    def dt(self) -> float:
        """Control period [s] (a new value reaches the fused kernel's parameters too)."""
        return self._dt

    @dt.setter
    def dt(self, value: float) -> None:
        self._dt = float(value)
        params = getattr(self, "_fused_param_buffer", None)
        if params is not None:
            params[_FK.P_DT] = self._dt

    def _fused_setup(self, robot, skin, calibration) -> None:
        """The fused step's constants (beyond the paper: the same numbers, laid out for one compiled call)."""
        links, rows, index = [], [], []
        for link, (idx, jcl) in self.sensor_jacobian.rows_by_link.items():
            links.append(link)
            rows.append(jcl)
            index.append(np.arange(skin.count)[idx])
        self._fused_links = tuple(links)
        self._fused_frames = tuple(robot.frame_id(link) for link in links)
        self._fused_rows = np.ascontiguousarray(np.vstack(rows)) if rows else np.empty((0, 6))
        self._fused_index = np.concatenate(index).astype(np.int64) if index else np.empty(0, np.int64)
        self._fused_start = np.cumsum([0] + [len(i) for i in index]).astype(np.int64)
        c_max, c_min = calibration.c_max, calibration.c_min
        self._fused_sensor = np.ascontiguousarray(np.vstack([c_max, c_min, c_max - c_min, calibration._slope]))
        self._fused_limits = np.ascontiguousarray(np.vstack([robot.q_lower, robot.q_upper, robot.qd_max]))
        self._fused_valid = np.ones(skin.count, dtype=bool)  # writable, as the simulation's masks (one signature)
        self._fused_n, self._fused_m = (robot.n,), (skin.count,)
        self._fused_for = None  # the strategy object _fused_kind was read from
        self._fused_kind = -1

    def _fused_params(self, strategy) -> int:
        """The fused kernel's kind for ``strategy`` (-1: the generic path), from its ``fused_path()``
        declaration, read when the controller first steps with this strategy object (``set_strategy`` or a
        plain assignment to ``self.strategy``); its parameters go into the kernel's parameter buffer."""
        declare = getattr(strategy, "fused_path", None)
        fp = declare() if declare is not None else None
        self._fused_for = strategy
        self._fused_kind = kind = -1
        if fp is None or not self._fused_links or getattr(strategy, "needs_edge_points", False) \
                or getattr(strategy, "needs_cell_points", False) \
                or getattr(strategy, "needs_tangential_jacobian", False):
            return kind
        kind = _FUSED_KINDS.get(fp.kind, -1)
        params = self._fused_param_buffer
        params[_FK.P_COS_FULL] = fp.cos_full
        params[_FK.P_W + 3:_FK.P_W + 6] = fp.rotation_length
        self._fused_kind = kind
        return kind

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

    def _cell_points(self):
        if self.cell_points is None:
            from whap_console.core.strategies.cell_points import CellPoints

            self.cell_points = CellPoints.cached(self.skin, self.robot, self.clearance_model)
        return self.cell_points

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
        if type(twist) is not np.ndarray or twist.dtype is not _F64:
            twist = np.asarray(twist, float)
        if _kernels.AVAILABLE:  # a strategy that declares the fused compiled path: one call, if it takes the case
            strategy = self.strategy
            kind = self._fused_kind if strategy is self._fused_for else self._fused_params(strategy)
            # plain float64 / bool arrays only (a dtype that is merely equal takes the generic path); the kernel
            # checks the sizes itself
            if kind >= 0 and type(q) is np.ndarray and q.dtype is _F64 and type(readings) is np.ndarray \
                    and readings.dtype is _F64 and (valid is None or (type(valid) is np.ndarray
                                                                      and valid.dtype is _BOOL)):
                try:
                    r = _kernels.control_step(jac_ee, kin.link_jacobians_local(self._fused_links, self._fused_frames),
                                              readings, self._fused_valid if valid is None else valid, q, twist,
                                              kind, *self._fused_constants)
                except Exception:  # numba's dispatch refused the types, or no compiled kernel: the numpy path
                    r = None
                if r is not None and r[0] == 0.0:  # FUSED_OK, else the generic path decides
                    return FusedControlOutput(r, kin, self, kind)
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
        if getattr(self.strategy, "needs_cell_points", False):  # each sensor's cell corners (beyond the paper)
            ctx.kin, ctx.cell_points = kin, self._cell_points()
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
