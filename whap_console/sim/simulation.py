"""The headless simulation: a kinematic arm, simulated WHAP sensors and the avoidance controller.

Each :meth:`Simulation.step` (period ``dt``, 10 ms by default as in the paper's sensor update):

1. the sensor model computes every reading [V] from the current arm pose and the obstacles, plus seeded
   Gaussian noise; injected faults (if any) corrupt them; the fault monitor flags and replaces bad ones;
2. the controller (:mod:`whap_console.core.control_step`) turns the operator twist into ``q̇_f``;
3. ``q̇_f`` reaches the arm after the command-exchange delay (0 by default; the paper's SLAVE link
   exchanged positions every 28 ms) and the joints integrate ``q ← q + q̇ dt`` within their limits;
4. ground truth (exact clearance, true sensor distances) is computed for the snapshot — never shown to the
   controller;
5. the protective stop: a ground-truth clearance ≤ 0 between any link and any obstacle is a **contact**
   (:class:`Contact`). Motion stops at once (from the next period on the arm does not move and the command
   pipeline is emptied), the state is latched (``Snapshot.contact``, a ``("contact", …)`` event) and motion
   resumes only after :meth:`Simulation.acknowledge_contact` — as a real robot's collision detection would.

Everything is deterministic given the seed.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from whap_console.core.clearance import ClearanceModel
from whap_console.core.constants import D_MAX, D_MIN, DEFAULT_NOISE_RMS, SENSOR_PERIOD
from whap_console.core.control_step import Controller, FusedControlOutput
from whap_console.core.errors import ConfigError
from whap_console.core.events import SceneEvent
from whap_console.core.fusion import ESTIMATES, NeighbourFusion
from whap_console.core.obstacles import Obstacle, ObstacleArrays, distance_details
from whap_console.core.paths import PUMA560_SKIN, PUMA560_URDF
from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_physics import (
    SENSOR_MODELS,
    SensorModel,
    SensorPhysics,
    SensorPhysicsParams,
    calibrate,
    make_sensor_model,
)
from whap_console.core.sensor_skin import load_skin
from whap_console.core.strategies.registry import DEFAULT_STRATEGY

_isfinite = math.isfinite
_FK = None  # whap_console.core.fast_kernels, imported with the first fused output (it loads numba)

CALIBRATIONS = ("on_axis", "coverage")  #: see :attr:`SimConfig.calibration`
DT_RANGE = (1e-5, 1.0)  #: [s] accepted control periods (100 kHz … 1 Hz), as in scenario files
MAX_COMMAND_DELAY = 10.0  #: [s]
MAX_LINEAR_SPEED = 2.0  #: [m/s] highest operator ``v_max`` the loop accepts (the console's maximum)
MAX_ANGULAR_SPEED = 5.0  #: [rad/s] highest operator ``ω_max`` the loop accepts (the console's maximum)


@dataclass
class SimConfig:
    """Simulation settings (all SI).

    Attributes:
        dt: control and sensor period [s].
        command_delay: delay between the controller's q̇_f and the arm [s] (rounded to whole periods).
        noise_rms: sensor noise [V] (the paper measured 2–5 mV rms).
        seed: noise seed.
        d_min, d_max: calibration distances [m] (stop at d_min, slowdown from d_max).
        calibration: ``"on_axis"`` — the paper's (§5): the 60 mm pipe on each sensor's axis stops at d_min;
            ``"coverage"`` — coverage-aware: each sensor's breakpoints move out by ``max(R_i − d_min, 0)``
            (``R_i`` its cell radius on the face, :func:`whap_console.core.skin_faces.coverage_stop_offsets`), so an
            obstacle anywhere in the cell is stopped by an ideal range sensor; on the axis the arm then
            stops farther away than d_min.
        estimate: ``"single"`` — the paper's: each sensor's own Eq. 9 estimate; ``"fusion"`` — beyond the
            paper, the neighbour-fusion estimate of the obstacle's gap to the face
            (:mod:`whap_console.core.fusion`), never farther than ``"single"``.
        strategy: strategy name (see :mod:`whap_console.core.strategies.registry`); default ``whap_hold``
            (Eq. 14 with the held command tracked within its bounds, :mod:`whap_console.core.strategies.hold`);
            ``whap`` is the paper's literal Eq. 14.
        twist_frame: ``"world"`` or ``"tool"``.
        urdf, skin: robot and skin files.
        sensor: the sensor model (:data:`~whap_console.core.sensor_physics.SENSOR_MODELS`): ``"whap"`` — the
            paper's capacitive sensor (:class:`~whap_console.core.sensor_physics.SensorPhysics`); ``"ideal"`` —
            beyond the paper, an exact range sensor (:class:`~whap_console.core.ideal_sensor.IdealRangeSensor`).
    """

    dt: float = SENSOR_PERIOD
    command_delay: float = 0.0
    noise_rms: float = DEFAULT_NOISE_RMS
    seed: int = 0
    d_min: float = D_MIN
    d_max: float = D_MAX
    calibration: str = "on_axis"
    estimate: str = "single"
    strategy: str = DEFAULT_STRATEGY
    twist_frame: str = "world"
    urdf: str = str(PUMA560_URDF)
    skin: str = str(PUMA560_SKIN)
    sensor: str = "whap"

    def validate(self, source: str | None = None) -> None:
        def pos(name, v, lo=0.0):
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v) or v <= lo:
                raise ConfigError(source, name, f"got {v!r}", f"a number > {lo}")

        pos("dt", self.dt)
        if not DT_RANGE[0] <= self.dt <= DT_RANGE[1]:
            raise ConfigError(source, "dt", f"got {self.dt!r} s",
                              f"a period in [{DT_RANGE[0]:g}, {DT_RANGE[1]:g}] s (a rate of 1 Hz to 100 kHz)")
        if not (np.isfinite(self.command_delay) and 0 <= self.command_delay <= MAX_COMMAND_DELAY):
            raise ConfigError(source, "command_delay", f"got {self.command_delay!r}",
                              f"a number in [0, {MAX_COMMAND_DELAY:g}] [s]")
        if self.sensor not in SENSOR_MODELS:
            raise ConfigError(source, "sensor", f"got {self.sensor!r}", " | ".join(SENSOR_MODELS))
        if not (np.isfinite(self.noise_rms) and self.noise_rms >= 0):
            raise ConfigError(source, "noise_rms", f"got {self.noise_rms!r}", "a number ≥ 0 [V]")
        pos("d_min", self.d_min)
        pos("d_max", self.d_max)
        if self.d_max <= self.d_min:
            raise ConfigError(source, "d_max", f"d_max={self.d_max} ≤ d_min={self.d_min}", "d_max > d_min")
        if self.calibration not in CALIBRATIONS:
            raise ConfigError(source, "calibration", f"got {self.calibration!r}", " | ".join(CALIBRATIONS))
        if self.estimate not in ESTIMATES:
            raise ConfigError(source, "estimate", f"got {self.estimate!r}", " | ".join(ESTIMATES))
        if self.twist_frame not in ("world", "tool"):
            raise ConfigError(source, "twist_frame", f"got {self.twist_frame!r}", "world | tool")


@dataclass(frozen=True)
class Contact:
    """A latched contact (the protective stop): what touched what, when.

    Attributes:
        link: the robot link (URDF name); obstacle: the obstacle's name.
        clearance: [m] the ground-truth distance when detected (≤ 0: a penetration depth).
        t: [s] simulated time of the step that detected it; step: that step's index.
        point: ``(3,)`` [m] the link's point nearest the obstacle, world frame.
    """

    link: str
    obstacle: str
    clearance: float
    t: float
    step: int
    point: tuple = (0.0, 0.0, 0.0)

    def describe(self) -> str:
        return f"{self.link} ↔ {self.obstacle} ({self.clearance * 1000:.1f} mm at t {self.t:.2f} s)"


@dataclass
class Snapshot:
    """The state after one step (copies, safe to keep). ``n`` joints, ``m`` sensors, ``L`` links.

    Attributes:
        t: time [s]; step: step index.
        q: ``(n,)`` [rad]; qd_ref, qd_filtered, qd_applied: ``(n,)`` [rad/s].
        twist: ``(6,)`` commanded twist.
        readings: ``(m,)`` [V] as the controller saw them; valid: ``(m,)`` bool.
        gain_pos, gain_neg, gain: ``(n,)`` filter values (gain: in the commanded direction).
        sensor_distance: ``(m,)`` [m] true distance from each sensor centre to the nearest obstacle.
        distance_estimate: ``(m,)`` [m] the controller's distance from the reading.
        clearance: [m] true minimum link↔obstacle distance; clearance_by_link: ``(L,)``.
        closest_points: ``(2, 3)`` [m] the nearest link and obstacle points (or None).
        manipulability, damping: differential-IK diagnostics; near_singular, at_limit: warnings.
        faults: :class:`~whap_console.core.faults.FaultStatus` ``(sensor, kind, bypassed)`` of the flagged
            sensors; events: :class:`~whap_console.core.events.SceneEvent` values, the scene changes applied
            before this step (``("reset", q, seed)``, ``("obstacles", [Obstacle])``, ``("strategy", name)``,
            ``("frame", f)``, ``("set_q", q)``, fault events, ...) and warnings ``("near_singular", None)``.
            Outputs of this step: ``("contact", link, obstacle, clearance [m], t [s])`` when a contact
            latched; ``("contact_ack", link, obstacle)`` when one was acknowledged.
        contact: the latched :class:`Contact` (protective stop) or None; while set the arm does not move.
    """

    t: float
    step: int
    q: np.ndarray
    qd_ref: np.ndarray
    qd_filtered: np.ndarray
    qd_applied: np.ndarray
    twist: np.ndarray
    readings: np.ndarray
    valid: np.ndarray
    gain_pos: np.ndarray
    gain_neg: np.ndarray
    gain: np.ndarray
    sensor_distance: np.ndarray
    distance_estimate: np.ndarray
    clearance: float
    clearance_by_link: np.ndarray
    closest_points: np.ndarray | None
    manipulability: float
    damping: float
    near_singular: bool
    at_limit: np.ndarray
    strategy: str
    faults: list = field(default_factory=list)
    events: list = field(default_factory=list)
    contact: Contact | None = None


class Simulation:
    """A seeded, fixed-period simulation of the teleoperated arm with WHAP avoidance.

    Example::

        sim = Simulation.default()            # PUMA 560, its skin, the paper's pipe
        for _ in range(100):
            snap = sim.step([0, 0.2, 0, 0, 0, 0])
        print(snap.q, snap.clearance)
    """

    #: Sense with the fused compiled sensor kernel (:meth:`SensorPhysics.sense
    #: <whap_console.core.sensor_physics.SensorPhysics.sense>`, libm's exp/tanh and left-to-right sums) instead of
    #: :meth:`SensorPhysics.measure <whap_console.core.sensor_physics.SensorPhysics.measure>`. Off by default: it
    #: equals the numpy model only to round-off (~1e-14 V), and a closed loop can grow that — over the
    #: 1,000-episode stress campaign, 7 episodes end differently — while ``measure`` (the default) is bit for bit
    #: the numpy model and costs only ~2 µs more at 49 sensors × 4 obstacles.
    compiled_sensor_model: bool = False

    def __init__(self, config: SimConfig | None = None, obstacles: list[Obstacle] | None = None,
                 q0: np.ndarray | None = None, robot: RobotModel | None = None, skin=None,
                 physics: SensorModel | None = None):
        self.config = config or SimConfig()
        self.config.validate()
        self.robot = robot or RobotModel(self.config.urdf)
        self.skin = skin or load_skin(self.config.skin)
        self.physics = self._sensor_model(physics)
        if type(self.physics) is SensorPhysics:  # its measure() kernels, loaded before the first step
            self.physics.warm_up()
        self.clearance_model = ClearanceModel(self.robot)
        # Snapshot.at_limit's bounds (the robot model is read-only)
        self._near_lower = self.robot.q_lower + 1e-9
        self._near_upper = self.robot.q_upper - 1e-9
        self._all_valid = np.ones(self.skin.count, dtype=bool)
        self.skin.check_on_surface(self.robot, self.clearance_model)
        offset = None
        if self.config.calibration == "coverage":
            from whap_console.core.skin_faces import coverage_stop_offsets

            offset = coverage_stop_offsets(self.skin, self.robot, self.config.d_min,
                                           clearance_model=self.clearance_model)
        self.calibration = calibrate(self.physics, self.skin.count, self.config.d_min, self.config.d_max,
                                     stop_offset=offset)
        self.controller = Controller(self.robot, self.skin, self.calibration, self.config.strategy,
                                     self.config.dt, self.config.twist_frame)
        self.controller.attach_sensor_model(self.physics, self.config.noise_rms, self.clearance_model)
        if self.config.estimate == "fusion":
            self.controller.fusion = NeighbourFusion(self.skin, self.physics, self.calibration)
        self.fault_injector = None  # set by whap_console.core.faults (injection for tests and the GUI)
        self.fault_monitor = None  # set by whap_console.core.faults (detection + fail-safe)
        self.obstacles: list[Obstacle] = []
        self._scene_events: list = []
        self.set_obstacles(obstacles or [])
        self.reset(q0)
        self._scene_events.clear()

    # --- construction helpers -------------------------------------------------------------------
    @classmethod
    def default(cls, **config_changes) -> Simulation:
        """The built-in scene: PUMA 560 at home with the paper's 60 mm pipe near the forearm."""
        from whap_console.sim.scenes import default_obstacles

        cfg = replace(SimConfig(), **config_changes)
        return cls(cfg, default_obstacles())

    def _sensor_model(self, physics: SensorModel | None) -> SensorModel:
        """``physics`` if given (``config.sensor`` then names it), else ``config.sensor``'s model with the
        configured noise."""
        if physics is None:
            return make_sensor_model(self.config.sensor, SensorPhysicsParams(noise_rms=self.config.noise_rms))
        name = getattr(physics, "name", None)
        if name in SENSOR_MODELS:
            self.config.sensor = name
        return physics

    # --- explicit state (recording, replay, stress workers) ---------------------------------------
    def state(self) -> SimState:
        """Everything that changes while the simulation runs — pose, time, step, noise generator, the
        command-delay pipeline, obstacles, strategy, twist frame and the scene events not yet reported — as
        a :class:`SimState` (copies). Together with the configuration and the models (robot, skin, sensor
        model, calibration; fault hooks keep their own state) it determines every later step bit for bit."""
        return SimState(q=self.q.copy(), t=float(self.t), step=int(self.step_index), seed=int(self.config.seed),
                        rng_state=_copy_state(self.rng.bit_generator.state),
                        pipeline=tuple(np.array(a, dtype=float) for a in self._pipeline),
                        obstacles=tuple(o.copy() for o in self.obstacles), strategy=self.config.strategy,
                        twist_frame=self.config.twist_frame,
                        pending_events=tuple(SceneEvent.of(e) for e in self._scene_events),
                        contact=self.contact,
                        q_backoff=None if self._q_backoff is None else self._q_backoff.copy(),
                        tolerated=tuple((i, k, d) for (i, k), d in self._tolerated.items()))

    def restore(self, state: SimState) -> None:
        """Put the simulation in ``state`` (from :meth:`state`, possibly of another simulation built from the
        same configuration). The next :meth:`step` then gives what it gave after ``state()`` was taken."""
        delay_steps = int(round(self.config.command_delay / self.config.dt))
        q = np.asarray(state.q, dtype=float)
        if q.shape != (self.robot.n,):
            raise ConfigError(None, "state.q", f"has {q.size} values", f"{self.robot.n} joint values")
        if len(state.pipeline) != delay_steps:
            raise ConfigError(None, "state.pipeline", f"holds {len(state.pipeline)} commands",
                              f"{delay_steps} (command_delay / dt)")
        name = state.rng_state.get("bit_generator", "PCG64")
        bit_generator = getattr(np.random, name, None)
        if not (isinstance(bit_generator, type) and issubclass(bit_generator, np.random.BitGenerator)):
            raise ConfigError(None, "state.rng_state", f"unknown bit generator {name!r}", "PCG64")
        rng = np.random.Generator(bit_generator())
        rng.bit_generator.state = _copy_state(state.rng_state)
        if state.strategy != self.config.strategy:
            self.set_strategy(state.strategy)
        if state.twist_frame != self.config.twist_frame:
            self.set_twist_frame(state.twist_frame)
        self.set_obstacles(list(state.obstacles))
        self.config.seed = int(state.seed)
        self.rng = rng
        self.q = q.copy()
        self.t = float(state.t)
        self.step_index = int(state.step)
        self._pipeline = deque([np.array(a, dtype=float) for a in state.pipeline], maxlen=delay_steps + 1)
        self._scene_events = [SceneEvent.of(e) for e in state.pending_events]
        self.contact = state.contact
        self._q_backoff = None if state.q_backoff is None else np.asarray(state.q_backoff, dtype=float).copy()
        self._tolerated = {(int(i), int(k)): float(d) for i, k, d in state.tolerated}
        self.last = None

    # --- commands (called by the loop owner only) -----------------------------------------------
    def reset(self, q0: np.ndarray | None = None, seed: int | None = None) -> None:
        if seed is not None:
            self.config.seed = int(seed)
        self.rng = np.random.default_rng(self.config.seed)
        q = self.robot.home if q0 is None else np.asarray(q0, dtype=float).copy()
        if q.shape != (self.robot.n,):
            raise ConfigError(None, "start_pose", f"has {q.size} values", f"{self.robot.n} joint values")
        self.q = np.clip(q, self.robot.q_lower, self.robot.q_upper)
        self.t = 0.0
        self.step_index = 0
        delay_steps = int(round(self.config.command_delay / self.config.dt))
        self._pipeline: deque = deque([np.zeros(self.robot.n)] * delay_steps, maxlen=delay_steps + 1)
        self.last: Snapshot | None = None
        self._reset_contact()
        if self.fault_monitor is not None:
            self.fault_monitor.reset()
        self._scene_events.append(SceneEvent("reset", [float(v) for v in self.q], int(self.config.seed)))

    def set_obstacles(self, obstacles: list[Obstacle]) -> None:
        names = [o.name for o in obstacles]
        if len(set(names)) != len(names):
            raise ConfigError(None, "obstacles", "obstacle names must be unique")
        _check_poses(obstacles)
        self.obstacles = [o.copy() for o in obstacles]
        self._obstacle_arrays = ObstacleArrays.pack(self.obstacles)
        self.clearance_model.set_obstacles(self.obstacles)
        self._scene_events.append(SceneEvent("obstacles", [o.copy() for o in self.obstacles]))

    def set_strategy(self, name: str) -> None:
        self.controller.set_strategy(name)
        self.config.strategy = name
        self._scene_events.append(SceneEvent("strategy", name))

    def set_estimate(self, name: str) -> None:
        """Switch the distance estimate (``SimConfig.estimate``): ``"single"`` (the paper's Eq. 9 per sensor) or
        ``"fusion"`` (beyond the paper, :class:`~whap_console.core.fusion.NeighbourFusion`)."""
        if name not in ESTIMATES:
            raise ConfigError(None, "estimate", f"got {name!r}", " | ".join(ESTIMATES))
        self.controller.fusion = (NeighbourFusion(self.skin, self.physics, self.calibration)
                                  if name == "fusion" else None)
        self.config.estimate = name
        self._scene_events.append(SceneEvent("estimate", name))

    def set_twist_frame(self, frame: str) -> None:
        if frame not in ("world", "tool"):
            raise ConfigError(None, "twist_frame", f"got {frame!r}", "world | tool")
        self.controller.twist_frame = frame
        self.config.twist_frame = frame
        self._scene_events.append(SceneEvent("frame", frame))

    def set_q(self, q: np.ndarray) -> None:
        self.q = np.clip(np.asarray(q, float), self.robot.q_lower, self.robot.q_upper)
        self._scene_events.append(SceneEvent("set_q", [float(v) for v in self.q]))

    def add_event(self, kind: str, *payload) -> None:
        """Log a scene change (e.g. a fault injection) so it appears in the next snapshot's ``events``."""
        self._scene_events.append(SceneEvent(kind, *payload))

    # --- the step --------------------------------------------------------------------------------
    def kinematics(self):
        """The :class:`~whap_console.core.kinematics.KinematicState` at the current ``q``: computed once per
        step (after the joints move, for the clearance) and reused by the next step's sensors and controller.
        Recomputed whenever ``q`` has changed since (``reset``, ``set_q``, a restored state)."""
        kin = getattr(self, "_kin", None)
        q = self.q
        # the same test as np.array_equal(kin.q, q) for the finite configurations the simulation keeps, cheaper
        if kin is None or kin.q.shape != q.shape or kin.q.tobytes() != q.tobytes():
            kin = self._kin = self.robot.kinematics(q)
        return kin

    def sense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Readings at the current pose: (noisy [V] (m,), sensor positions (m,3), normals (m,3),
        true sensor distances [m] (m,))."""
        kin = self.kinematics()
        pos, nrm = self.skin.world_poses(kin)
        measure = getattr(self.physics, "measure", None)
        if measure is not None:  # SensorPhysics.measure: bit for bit the lines below, compiled where it applies
            readings, true_d = measure(pos, nrm, self._obstacle_arrays, self.rng, self.config.noise_rms,
                                       self.skin.stacked_world_poses(kin))
            return readings, pos, nrm, true_d
        readings = self.physics.readings(pos, nrm, self._obstacle_arrays, self.rng, self.config.noise_rms)
        if self._obstacle_arrays.count:  # the sensor model's own distance pass (memoised), not a second one
            true_d = distance_details(pos, self._obstacle_arrays).distance.min(axis=0)
        else:
            true_d = np.full(self.skin.count, np.inf)
        return readings, pos, nrm, true_d

    def step(self, twist) -> Snapshot:
        twist = np.asarray(twist, dtype=float).reshape(6)
        if not all(map(_isfinite, twist.tolist())):  # np.isfinite(twist).all(), without numpy's reduction layers
            twist = np.zeros(6)
        dt = self.config.dt
        if self.compiled_sensor_model and hasattr(self.physics, "sense"):  # opt-in: the compiled kernel
            readings, true_d = self.physics.sense(self.skin, self.kinematics(), self._obstacle_arrays, self.rng,
                                                  self.config.noise_rms)
        else:  # the numpy model: the readings bit for bit the readable reference
            readings, _, _, true_d = self.sense()
        events: list = self._scene_events
        self._scene_events = []
        valid = self._all_valid.copy()  # np.ones(m, bool)
        faults: list = []
        if self.fault_injector is not None:
            readings = self.fault_injector.apply(readings, self.t, self.rng)
        if self.fault_monitor is not None:
            readings, valid, faults, ev = self.fault_monitor.update(readings, self.q, self.t, self.calibration)
            valid = valid.copy()  # the monitor's own array
            events += ev
        kin = self.kinematics()
        out = self.controller.step(self.q, twist, readings, valid, kin=kin)
        qd_ref, qd_filtered, gain_pos, gain_neg, distance_estimate, manipulability, damping, near_singular, \
            command = _control_fields(out, self.robot.n)
        self._pipeline.append(command)
        qd_applied = self._pipeline.popleft()
        if self.contact is not None:  # protective stop latched: the arm does not move
            qd_applied = np.zeros_like(qd_applied)
        q_before = self.q
        robot = self.robot
        # np.clip's values (NaN-propagating min/max), without its wrapper. q_next is a fresh array of numpy's
        # own float64 dtype: q̇ may be a view of a compiled kernel's result, whose dtype numba unpickles from its
        # cache as an equal but distinct object, and the controller's fused path takes only the canonical one
        # (without this, every step after an episode's first took the generic path).
        q_next = np.multiply(qd_applied, dt, out=np.empty(robot.n))
        np.add(q_before, q_next, out=q_next)
        np.maximum(q_next, robot.q_lower, out=q_next)
        np.minimum(q_next, robot.q_upper, out=q_next)
        qd_applied = q_next - q_before
        qd_applied /= dt
        self.q = q_next
        self.t = round((self.step_index + 1) * dt, 12)
        self.step_index += 1
        kin = self._kin = self.robot.kinematics(q_next)  # the new q: for the ground truth and the next step
        clr = self.clearance_model.compute(kin, points="touching")  # the points _check_contact and closest use
        dist = clr.distance
        closest = None
        if dist.size:
            nearest = int(dist.argmin())
            pair = divmod(nearest, dist.shape[1])  # clr.nearest_pair()
            closest = np.empty((2, 3))  # np.stack([point on the link, point on the obstacle])
            closest[0] = clr.point_on_link[pair]
            closest[1] = clr.point_on_obstacle[pair]
            clearance = float(dist.flat[nearest])  # clr.minimum(): the first minimum (NaN if any, as min)
            # min over one obstacle's column is that column
            clearance_by_link = dist.min(axis=1) if dist.shape[1] > 1 else dist[:, 0].copy()
        else:
            clearance = float("inf")
            clearance_by_link = np.full(len(clr.links), np.inf)
        at_limit = (q_next <= self._near_lower) | (q_next >= self._near_upper)
        gain = np.where(qd_ref >= 0, gain_pos, gain_neg)
        if near_singular:
            events.append(SceneEvent("near_singular", None))
        self._check_contact(clr, clearance, q_before, events)
        snap = Snapshot(
            t=self.t, step=self.step_index, q=q_next.copy(), qd_ref=qd_ref,
            qd_filtered=qd_filtered, qd_applied=qd_applied, twist=twist.copy(),
            readings=np.array(readings, dtype=float), valid=valid, gain_pos=gain_pos,
            gain_neg=gain_neg, gain=gain, sensor_distance=true_d,
            distance_estimate=distance_estimate, clearance=clearance,
            clearance_by_link=clearance_by_link,
            closest_points=closest, manipulability=manipulability, damping=damping,
            near_singular=near_singular, at_limit=at_limit, strategy=self.config.strategy,
            faults=faults, events=events, contact=self.contact)
        self.last = snap
        return snap

    def run(self, twist, steps: int) -> list[Snapshot]:
        return [self.step(twist) for _ in range(steps)]

    # --- the protective stop (contact latch) ------------------------------------------------------
    def _reset_contact(self) -> None:
        self.contact: Contact | None = None
        self._q_backoff: np.ndarray | None = None  # the configuration one period before the contact
        self._tolerated: dict[tuple[int, int], float] = {}  # acknowledged touching pairs -> clearance [m]

    def _check_contact(self, clr, clearance: float, q_before: np.ndarray, events: list) -> None:
        """After a step: latch a contact when the ground-truth clearance ``clr`` (a
        :class:`~whap_console.core.clearance.ClearanceResult`, ``(L, K)``) is ≤ 0 for any link × obstacle pair,
        except a pair the operator acknowledged while it touched, as long as it gets no deeper (driving away
        from it stays possible). ``clearance`` [m] is the step's minimum over ``clr`` (nothing to latch or to
        forget while it is > 0 and no pair is tolerated); ``q_before`` the configuration before this step's
        motion."""
        if self.contact is not None or clr.distance.size == 0 or (not self._tolerated and clearance > 0.0):
            return
        d = clr.distance
        touching = d <= 0.0
        for pair in list(self._tolerated):
            if pair[0] >= d.shape[0] or pair[1] >= d.shape[1] or d[pair] > 0.0:
                del self._tolerated[pair]
            elif d[pair] >= self._tolerated[pair] - 1e-9:  # not deeper than acknowledged: allowed
                touching[pair] = False
                self._tolerated[pair] = max(self._tolerated[pair], float(d[pair]))
        if not touching.any():
            return
        i, k = np.unravel_index(int(np.argmin(np.where(touching, d, np.inf))), d.shape)
        self.contact = Contact(link=clr.links[i], obstacle=self.obstacles[k].name, clearance=float(d[i, k]),
                               t=self.t, step=self.step_index,
                               point=tuple(float(v) for v in clr.point_on_link[i, k]))
        moved = not np.array_equal(q_before, self.q)
        self._q_backoff = np.asarray(q_before, float).copy() if moved else None
        self._pipeline = deque([np.zeros(self.robot.n)] * (self._pipeline.maxlen - 1),
                               maxlen=self._pipeline.maxlen)  # nothing in flight runs after the stop
        events.append(SceneEvent("contact", self.contact.link, self.contact.obstacle, self.contact.clearance,
                                 self.contact.t))

    def acknowledge_contact(self) -> bool:
        """The operator acknowledges the protective stop (the console's **Acknowledge contact** button).

        If the arm's own motion made the contact, it backs off along the reverse of that motion: to the
        configuration one control period before the contact. The latch is then released; a link × obstacle pair
        that still touches (an obstacle moved onto the arm) is tolerated as long as it gets no deeper, so the
        operator can drive away; any new or deeper contact latches again. Returns False if nothing was latched.
        Logged as a ``("contact_ack", link, obstacle)`` event (replayed from a recording).
        """
        if self.contact is None:
            return False
        c = self.contact
        if self._q_backoff is not None:
            self.q = self._q_backoff
        self._q_backoff = None
        clr = self.clearance_model.compute(self.kinematics())
        self._tolerated = {(int(i), int(k)): float(clr.distance[i, k])
                           for i, k in zip(*np.nonzero(clr.distance <= 0.0), strict=True)}
        self.contact = None
        self._scene_events.append(SceneEvent("contact_ack", c.link, c.obstacle))
        return True


def _control_fields(out, n: int) -> tuple:
    """What a snapshot keeps of the controller's output ``out`` (``n`` joints), as copies the snapshot owns:
    ``(qd_ref, qd_filtered, gain_pos, gain_neg, distance_estimate, manipulability, damping, near_singular,
    command)``, ``command`` a further copy of ``qd_filtered`` for the command-delay pipeline.

    A :class:`~whap_console.core.control_step.FusedControlOutput` is read from the compiled kernel's flat result
    (its documented layout, :data:`~whap_console.core.fast_kernels.FUSED_JOINT_ROWS`): the four joint rows in one
    copy, the estimate in another — the values its attributes would give, without building them (issue 16: a
    speed path, bookkeeping only); any other output through its attributes."""
    if type(out) is FusedControlOutput:
        global _FK
        fk = _FK
        if fk is None:
            from whap_console.core import fast_kernels as fk

            _FK = fk
        r = out._r.view(np.float64)  # numpy's own float64 dtype (see Simulation.step)
        a = fk.FUSED_HEADER
        rows = r[a:a + 4 * n].copy()
        m = out._ctrl._fused_m[0]
        b = a + 9 * n
        return (rows[:n], rows[n:2 * n], rows[2 * n:3 * n], rows[3 * n:], r[b:b + m].copy(),
                float(r[fk.FUSED_MANIPULABILITY]), float(r[fk.FUSED_DAMPING]), bool(r[fk.FUSED_NEAR_SINGULAR]),
                r[a + n:a + 2 * n].copy())
    ik = out.ik
    qd_filtered = out.qd_filtered
    return (out.qd_ref.copy(), qd_filtered.copy(), np.array(out.gain_pos), np.array(out.gain_neg),
            np.array(out.distance_estimate), ik.manipulability, ik.damping, bool(ik.near_singular),
            qd_filtered.copy())


def _check_poses(obstacles: list[Obstacle]) -> None:
    """Refuse an obstacle whose pose is not finite or whose rotation is not a rotation (|RᵀR − I| > 1e-6,
    det R ≠ 1): a NaN from a client's drag must never become the scene (the sensors would read NaN)."""
    for o in obstacles:
        r, p = o.rotation_obstacle_to_world, o.position_in_world
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(r))):
            raise ConfigError(None, f"obstacle '{o.name}'", "non-finite pose", "finite position and rotation")
        if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(r) - 1.0) > 1e-6:
            raise ConfigError(None, f"obstacle '{o.name}'.rotation", "not a rotation matrix",
                              "an orthonormal matrix with determinant 1")


def _copy_state(d):
    """A deep copy of a bit generator's state dict (ints, strings, nested dicts)."""
    return {k: _copy_state(v) if isinstance(v, dict) else v for k, v in d.items()}


@dataclass(frozen=True)
class SimState:
    """The evolving state of a :class:`Simulation` (:meth:`Simulation.state` / :meth:`Simulation.restore`).

    Attributes:
        q: ``(n,)`` [rad]; t: time [s]; step: step index.
        seed: the noise seed (as given to the last reset); rng_state: the noise generator's
            ``bit_generator.state`` (a dict).
        pipeline: the command-delay queue, ``round(command_delay / dt)`` arrays ``(n,)`` [rad/s].
        obstacles: the scene's obstacles (copies).
        strategy, twist_frame: the controller's current strategy name and twist frame.
        pending_events: scene events logged since the last step (they go into the next snapshot).
    """

    q: np.ndarray
    t: float
    step: int
    seed: int
    rng_state: dict
    pipeline: tuple
    obstacles: tuple
    strategy: str
    twist_frame: str
    pending_events: tuple = ()
    contact: Contact | None = None  #: the latched protective stop
    q_backoff: np.ndarray | None = None  #: where acknowledging it backs off to
    tolerated: tuple = ()  #: acknowledged touching (link row, obstacle column, clearance [m]) pairs
