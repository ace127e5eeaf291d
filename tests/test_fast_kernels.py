"""The compiled kernels (``core/fast_kernels.py``) against the numpy reference.

The control step's kernels (Eq. 10–14, the joint-limit clamp) and ``pinv`` keep the numpy path's arithmetic:
those comparisons are exact (``np.array_equal``), so a controller with them is bit for bit the one without
them. Random inputs cover far, near and past-d_min readings, mixed signs and tiny Jacobian entries; a whole
simulated approach is compared step by step. The fused sensor model (``whap_readings``) sums left to right and
takes libm's ``exp``/``tanh`` where numpy uses BLAS products and SIMD functions: it is compared to round-off
(1e-12 V on readings of ~1–3 V), and the simulation runs it only when asked (``compiled_sensor_model``): over
a 1,000-episode stress campaign the round-off grew into different outcomes in 7 episodes.
"""

from __future__ import annotations

import types

import numpy as np
import pytest

from whap_console.core import control_step, differential_ik, fast_kernels, sensor_physics, whap_filter
from whap_console.core.differential_ik import limit_joint_velocity
from whap_console.core.whap_filter import whap_filter_eq14

pytestmark = pytest.mark.skipif(not fast_kernels.AVAILABLE, reason="numba not installed")

_NUMPY_ONLY = types.SimpleNamespace(AVAILABLE=False)


def _reference(monkeypatch, modules):
    def run(fn, *args, **kwargs):
        with monkeypatch.context() as mp:
            for module in modules:
                mp.setattr(module, "_kernels", _NUMPY_ONLY)
            return fn(*args, **kwargs)

    return run


@pytest.fixture
def numpy_reference(monkeypatch):
    """A context in which the numpy reference runs everywhere (the kernels look unavailable)."""
    return _reference(monkeypatch, (whap_filter, differential_ik, control_step, sensor_physics))


@pytest.fixture
def numpy_control(monkeypatch):
    """A context in which the control step's numpy reference runs (the sensor model keeps its kernel)."""
    return _reference(monkeypatch, (whap_filter, differential_ik, control_step))


def _random_case(rng, m, n):
    J = rng.normal(scale=0.5, size=(m, n))
    J[rng.random((m, n)) < 0.2] = 0.0
    J[rng.random((m, n)) < 0.05] = 1e-12  # below the eps: counts as zero
    c_min = rng.uniform(1.0, 2.0, m)
    c_max = c_min + rng.uniform(0.05, 0.5, m)
    # readings: beyond d_max, in the band, at/below c_min
    c = np.where(rng.random(m) < 0.4, c_max + rng.uniform(0, 0.5, m), rng.uniform(c_min - 0.1, c_max, m))
    qd = rng.normal(size=n)
    qd[rng.random(n) < 0.15] = 0.0
    return J, c, c_max, c_min, qd


_FIELDS = ("qd_filtered", "gain_pos", "gain_neg", "e_q_pos", "e_q_neg", "active_sensor_pos", "active_sensor_neg",
           "e_c", "k_diag", "zd_ref", "zd_filtered")


@pytest.mark.parametrize("check", [True, False])
def test_eq14_kernel_equals_numpy_on_random_inputs(numpy_reference, check):
    rng = np.random.default_rng(16)
    for _ in range(400):
        m, n = int(rng.integers(1, 60)), int(rng.integers(1, 8))
        args = _random_case(rng, m, n)
        ref = numpy_reference(whap_filter_eq14, *args, check=check)
        fast = whap_filter_eq14(*args, check=check)
        for f in _FIELDS:
            a, b = getattr(ref, f), getattr(fast, f)
            assert a.dtype == b.dtype and a.shape == b.shape, f
            assert np.array_equal(a, b), f
        assert fast.active_sensor_pos.dtype == np.int64


def test_eq14_kernel_takes_the_common_case_and_leaves_the_rest(monkeypatch):
    """The compiled path runs for all-valid finite inputs; invalid rows and NaN readings go to numpy (which
    handles them fail-safe) — a kernel that silently took them would have to equal numpy there too."""
    calls = []
    real = fast_kernels.eq14_core
    monkeypatch.setattr(fast_kernels, "eq14_core", lambda *a: calls.append(1) or real(*a))
    rng = np.random.default_rng(1)
    J, c, c_max, c_min, qd = _random_case(rng, 10, 6)
    whap_filter_eq14(J, c, c_max, c_min, qd)
    assert len(calls) == 1
    valid = np.ones(10, bool)
    valid[3] = False
    whap_filter_eq14(J, c, c_max, c_min, qd, valid)
    c_nan = c.copy()
    c_nan[2] = np.nan
    r = whap_filter_eq14(J, c_nan, c_max, c_min, qd)
    assert len(calls) == 1
    assert np.all(np.isfinite(r.qd_filtered))


def test_limit_kernel_equals_numpy_on_random_inputs(numpy_reference):
    rng = np.random.default_rng(5)
    for _ in range(400):
        n = int(rng.integers(1, 8))
        q = rng.uniform(-3, 3, n)
        lo, hi = q - rng.uniform(-0.01, 1, n), q + rng.uniform(-0.01, 1, n)
        lo[rng.random(n) < 0.2] = -np.inf
        hi[rng.random(n) < 0.2] = np.inf
        vmax = rng.uniform(0.1, 3, n)
        qd = rng.normal(scale=2, size=n)
        qd[rng.random(n) < 0.1] = 0.0
        dt = float(rng.choice([0.001, 0.01, 0.1]))
        ref = numpy_reference(limit_joint_velocity, qd, q, lo, hi, vmax, dt)
        fast = fast_kernels.limit_velocity(qd, q, lo, hi, vmax, dt, False)
        assert np.array_equal(ref[0], fast[0]) and np.array_equal(ref[1], fast[1]) and ref[2] == fast[2]
        bad = qd.copy()
        bad[0] = np.nan
        ref = numpy_reference(limit_joint_velocity, np.where(np.isfinite(bad), bad, 0.0), q, lo, hi, vmax, dt)
        fast = fast_kernels.limit_velocity(bad, q, lo, hi, vmax, dt, True)
        assert np.array_equal(ref[0], fast[0]) and ref[2] == fast[2]


def _approach(steps: int = 120):
    from whap_console.sim.simulation import Simulation

    sim = Simulation.default()
    return [sim.step([0.0, 0.3, 0.0, 0.0, 0.0, 0.0]) for _ in range(steps)]


def test_a_simulated_approach_is_bit_for_bit_the_numpy_one(numpy_control):
    fast = _approach()
    ref = numpy_control(_approach)
    assert min(s.gain.min() for s in fast) < 1.0  # the filter did act
    for a, b in zip(fast, ref, strict=True):
        for f in ("q", "qd_ref", "qd_filtered", "gain_pos", "gain_neg", "readings", "distance_estimate",
                  "sensor_distance"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), (a.step, f)
        assert a.clearance == b.clearance and a.manipulability == b.manipulability


@pytest.mark.slow
def test_stress_episodes_replay_bit_for_bit_with_the_numpy_reference(numpy_reference):
    from whap_console.tools.stress import make_simulation, replay_episode

    sim = make_simulation()
    for index in range(6):
        fast = replay_episode(0, index, sim=sim)
        ref = numpy_reference(replay_episode, 0, index, sim=sim)
        assert fast == ref, index


def test_by_default_a_simulation_is_bit_for_bit_the_all_numpy_one(numpy_reference):
    fast = _approach()
    ref = numpy_reference(_approach)
    for a, b in zip(fast, ref, strict=True):
        for f in ("q", "qd_ref", "qd_filtered", "readings", "sensor_distance"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), (a.step, f)
        assert a.clearance == b.clearance


def _approach_compiled_sensor(steps: int = 120):
    from whap_console.sim.simulation import Simulation

    sim = Simulation.default()
    sim.compiled_sensor_model = True
    return [sim.step([0.0, 0.3, 0.0, 0.0, 0.0, 0.0]) for _ in range(steps)]


def test_with_the_compiled_sensor_model_a_simulated_approach_is_the_numpy_one_to_round_off(numpy_reference):
    fast = _approach_compiled_sensor()
    ref = numpy_reference(_approach)
    assert min(s.gain.min() for s in fast) < 1.0
    worst = 0.0
    for a, b in zip(fast, ref, strict=True):
        np.testing.assert_allclose(a.readings, b.readings, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.sensor_distance, b.sensor_distance, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-10)
        worst = max(worst, float(np.abs(a.q - b.q).max()))
        assert abs(a.clearance - b.clearance) < 1e-10
    assert worst < 1e-10


def _random_scene(rng, pos):
    from whap_console.core.obstacles import Obstacle

    obs = []
    for k in range(int(rng.integers(1, 4))):
        c = pos[rng.integers(pos.shape[0])] + rng.normal(0.0, 0.12, 3)
        kind = int(rng.integers(4))
        if kind == 0:
            obs.append(Obstacle.sphere(f"o{k}", c, rng.uniform(0.01, 0.1)))
        elif kind == 1:
            obs.append(Obstacle.cylinder(f"o{k}", c, rng.normal(size=3), rng.uniform(0.004, 0.06),
                                         rng.uniform(0.1, 1.0)))
        elif kind == 2:
            obs.append(Obstacle.box(f"o{k}", c, rng.uniform(0.03, 0.3, 3)))
        else:
            obs.append(Obstacle.plate(f"o{k}", c, rng.normal(size=3)))
    return obs


def test_sensor_kernel_equals_the_numpy_model_to_round_off():
    from whap_console.core.obstacles import Obstacle, ObstacleArrays, distance_details
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_physics import SensorPhysics, SensorPhysicsParams
    from whap_console.core.sensor_skin import load_skin

    robot, skin = RobotModel.puma560(), load_skin()
    rng = np.random.default_rng(3)
    inside = touching = 0
    for params in (SensorPhysicsParams(), SensorPhysicsParams(decay_exponent=3.0, footprint_growth=0.3)):
        physics = SensorPhysics(params)
        for trial in range(150):
            pos, nrm = skin.world_poses(robot.kinematics(robot.home + rng.normal(0.0, 0.5, robot.n)))
            obs = _random_scene(rng, pos)
            if trial % 10 == 0:  # a sensor inside an obstacle (at a box's centre), one at a sphere's centre
                obs.append(Obstacle.box("in", pos[0], [0.05, 0.05, 0.05]))
                obs.append(Obstacle.sphere("centre", pos[2], 0.03))
            if trial % 10 == 5:  # sensors exactly on the faces and edges of a box, and inside it
                pos = np.array([[0.5, 0.1, 0.2], [0.5, 0.5, -0.1], [0.0, 0.0, -0.25], [0.2, -0.1, 0.3],
                                [0.9, 0.1, 0.0]])
                nrm = rng.normal(size=(5, 3))
                nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
                obs = [Obstacle.box("unit", [0.0, 0.0, 0.0], [1.0, 1.0, 0.5])] + obs[:1]
            arrays = ObstacleArrays.pack(obs)
            ref = physics.noiseless_readings(pos, nrm, arrays)
            det = distance_details(pos, arrays)
            ref_d = det.distance.min(axis=0)
            inside += int(det.any_inside)
            touching += int((det.distance_sq < 1e-18).any())
            v, d = physics.readings_and_distance(pos, nrm, arrays, None)
            np.testing.assert_allclose(v, ref, rtol=0, atol=1e-12)
            np.testing.assert_allclose(d, ref_d, rtol=0, atol=1e-14)
            # the noise: the same draw as readings()
            a = physics.readings_and_distance(pos, nrm, arrays, np.random.default_rng(5), 0.003)[0]
            b = physics.readings(pos, nrm, arrays, np.random.default_rng(5), 0.003)
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    assert inside and touching


def test_sensor_kernel_leaves_other_models_and_empty_scenes_to_numpy():
    from whap_console.core.ideal_sensor import IdealRangeSensor
    from whap_console.core.obstacles import Obstacle, ObstacleArrays
    from whap_console.core.sensor_physics import SensorPhysics

    pos = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    nrm = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    empty = ObstacleArrays.pack([])
    v, d = SensorPhysics().readings_and_distance(pos, nrm, empty, None)
    assert np.array_equal(v, np.full(2, SensorPhysics().v_far)) and np.all(np.isinf(d))
    ideal = IdealRangeSensor()
    arrays = ObstacleArrays.pack([Obstacle.sphere("s", [0.0, 0.0, 0.1], 0.02)])
    v, d = ideal.readings_and_distance(pos, nrm, arrays, None)
    assert np.array_equal(v, ideal.noiseless_readings(pos, nrm, arrays))
    assert d[0] == pytest.approx(0.08)


@pytest.mark.parametrize("compiled", [True, False])
def test_pinv_is_numpys_bit_for_bit(compiled, monkeypatch):
    monkeypatch.setattr(fast_kernels, "AVAILABLE", compiled)
    rng = np.random.default_rng(0)
    for shape in ((3, 6), (6, 6), (6, 3), (3, 7), (1, 6)):
        for t in range(600):
            a = rng.normal(size=shape) * 10.0 ** rng.uniform(-3, 3)
            if t % 5 == 0:
                a[0] = 2.0 * a[-1]  # rank deficient
            if t % 7 == 0:
                a[:, 0] *= 1e-9
            assert np.array_equal(fast_kernels.pinv(a, 1e-6), np.linalg.pinv(a, rcond=1e-6)), shape
    assert np.array_equal(fast_kernels.pinv(np.zeros((3, 6)), 1e-6), np.linalg.pinv(np.zeros((3, 6)), rcond=1e-6))
    ints = np.arange(6).reshape(2, 3)
    assert np.array_equal(fast_kernels.pinv(ints, 1e-6), np.linalg.pinv(ints, rcond=1e-6))
    with pytest.raises(np.linalg.LinAlgError):
        fast_kernels.pinv(np.full((3, 6), np.nan), 1e-6)


def test_aim_twist_is_the_stress_operators_numpy_bit_for_bit():
    """The stress operator's twist in one compiled call equals its numpy reference (``tools/stress.py``) on random
    configurations, links, points and directions; rank-deficient point Jacobians (a point on a joint axis at
    the base) included; non-finite input goes to the reference."""
    from whap_console.core.robot_model import RobotModel
    from whap_console.tools import stress

    robot = RobotModel.puma560()
    rng = np.random.default_rng(7)
    links = ("link1", "link2", "link3", "link4", "link5", "link6")
    cases = 0
    for t in range(400):
        kin = robot.kinematics(rng.uniform(robot.q_lower, robot.q_upper))
        point = rng.normal(scale=0.2, size=3) if t % 9 else np.zeros(3)
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        aim = stress.Aim(links[t % len(links)], point, direction, speed=float(rng.uniform(0.05, 1.0)))
        compiled = stress._aim_twist(kin, aim)
        assert compiled.dtype is np.dtype(np.float64)
        assert np.array_equal(compiled, stress._aim_twist_reference(kin, aim))
        cases += 1
    assert cases == 400
    assert fast_kernels._aim_twist_exact  # the self-check passed here: the compiled path ran above
    bad = stress.Aim("link3", np.zeros(3), np.array([np.nan, 0.0, 1.0]))
    assert fast_kernels.aim_twist(np.full((6, 6), np.nan), np.eye(3), np.zeros((3, 3)), bad.direction_in_world,
                                  0.5, np.eye(6), 1e-6) is None


def test_aim_twist_steps_aside_where_its_self_check_fails(monkeypatch):
    """A machine whose BLAS rounds otherwise: the self-check says so and the operator's numpy reference runs."""
    from whap_console.core.robot_model import RobotModel
    from whap_console.tools import stress

    monkeypatch.setattr(fast_kernels, "_aim_twist_exact", None)
    monkeypatch.setattr(fast_kernels, "_aim_twist", lambda *a: np.zeros(6))  # a kernel that rounds "otherwise"
    robot = RobotModel.puma560()
    kin = robot.kinematics(robot.home)
    aim = stress.Aim("link3", np.array([0.1, 0.0, 0.05]), np.array([0.0, 1.0, 0.0]))
    assert fast_kernels.aim_twist(kin.link_jacobian_local("link3"), kin.rotation_translation("link3")[0],
                                  stress._skew(aim.point_in_link), aim.direction_in_world, 0.5,
                                  kin.ee_jacobian("world"), 1e-6) is None
    assert fast_kernels._aim_twist_exact is False
    assert np.array_equal(stress._aim_twist(kin, aim), stress._aim_twist_reference(kin, aim))


def test_ik_kernel_is_reference_joint_velocity_bit_for_bit():
    from whap_console.core.control_step import Controller
    from whap_console.core.differential_ik import reference_joint_velocity
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_physics import SensorPhysics, calibrate
    from whap_console.core.sensor_skin import load_skin

    robot, skin = RobotModel.puma560(), load_skin()
    ctrl = Controller(robot, skin, calibrate(SensorPhysics(), skin.count), "whap")
    rng = np.random.default_rng(11)
    damped = limited = 0
    for trial in range(400):
        q = np.clip(robot.home + rng.normal(0.0, 1.0, robot.n), robot.q_lower, robot.q_upper)
        if trial % 4 == 0:  # at a joint limit
            j = int(rng.integers(robot.n))
            q[j] = robot.q_upper[j] if trial % 8 == 0 else robot.q_lower[j]
        if trial % 5 == 0:  # at or near a singularity (elbow stretched, wrist aligned)
            q[2], q[4] = rng.normal(0.0, 1e-3), rng.normal(0.0, 1e-3)
        kin = robot.kinematics(q)
        jac = kin.ee_jacobian("world" if trial % 2 else "tool")
        twist = rng.normal(0.0, 0.3, 6) * (rng.random(6) < 0.8)
        if trial % 9 == 0:
            twist = twist * 50.0  # past the speed limits
        fast = ctrl._reference_velocity(jac, twist, q)
        ref = reference_joint_velocity(jac, twist, q=q, q_lower=robot.q_lower, q_upper=robot.q_upper,
                                       qd_max=robot.qd_max, dt=ctrl.dt, check=False)
        assert np.array_equal(fast.qd, ref.qd), trial
        assert np.array_equal(fast.limited_joints, ref.limited_joints), trial
        for f in ("damping", "manipulability", "scaled_by", "near_singular"):
            assert getattr(fast, f) == getattr(ref, f), (trial, f)
            assert type(getattr(fast, f)) is type(getattr(ref, f)), (trial, f)
        damped += ref.damping > 0.0
        limited += bool(ref.limited_joints.any()) + (ref.scaled_by < 1.0)
    assert damped and limited
    bad = ctrl._reference_velocity(jac, np.full(6, np.nan), q)  # non-finite: the numpy path decides
    assert bad.qd.shape == (robot.n,)


def test_sensing_from_link_placements_equals_world_poses_and_the_numpy_model():
    from whap_console.core.obstacles import ObstacleArrays, distance_details
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_physics import SensorPhysics
    from whap_console.core.sensor_skin import load_skin

    robot, skin, physics = RobotModel.puma560(), load_skin(), SensorPhysics()
    rng = np.random.default_rng(4)
    for _ in range(100):
        kin = robot.kinematics(robot.home + rng.normal(0.0, 0.5, robot.n))
        pos, nrm = skin.world_poses(kin)
        arrays = ObstacleArrays.pack(_random_scene(rng, pos))
        v, d = physics.sense(skin, kin, arrays, None)
        np.testing.assert_allclose(v, physics.noiseless_readings(pos, nrm, arrays), rtol=0, atol=1e-12)
        np.testing.assert_allclose(d, distance_details(pos, arrays).distance.min(axis=0), rtol=0, atol=1e-14)
        a = physics.sense(skin, kin, arrays, np.random.default_rng(9), 0.003)[0]
        b = physics.readings(pos, nrm, arrays, np.random.default_rng(9), 0.003)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


WARM_THEN_RUN = r"""
import json, sys
import numpy as np
from numba.core.registry import CPUDispatcher
from whap_console.core import box_lsq, fast_kernels, fast_sensor_kernels, hold_kernels
from whap_console.core.strategies import edge_points
from whap_console.sim.simulation import Simulation

modules = (fast_kernels, fast_sensor_kernels, box_lsq, hold_kernels, edge_points)
kernels = {f"{m.__name__}.{k}": v for m in modules for k, v in vars(m).items() if isinstance(v, CPUDispatcher)}
sims = [Simulation.default(strategy=s, estimate=e)  # built: the controller and the sensor model warm up
        for s, e in (("whap_hold", "single"), ("whap_hold", "fusion"), ("whap", "single"))]
before = {k: len(v.signatures) for k, v in kernels.items()}
for sim in sims:
    for i in range(60):  # toward the pipe: its sensors see it, the edge guard and the tail run
        sim.step([0.0, 0.0, -0.3, 0.0, 0.0, 0.0] if i < 40 else np.zeros(6))
print(json.dumps({k: [str(s) for s in v.signatures[before[k]:]] for k, v in kernels.items()
                  if len(v.signatures) > before[k]}))
"""


@pytest.mark.slow  # a fresh process that builds three simulations
@pytest.mark.skipif(not fast_kernels.AVAILABLE, reason="numba missing")
def test_after_the_warm_up_a_simulation_compiles_nothing():
    """The warm-up (``ensure_warm``, run when a controller is built) passes every kernel the argument types the
    running simulation does (read-only calibration arrays, the edge guard's float32 tables): in a fresh process
    a console's first steps load nothing and compile nothing (a compile holds the GIL for seconds on a cold
    install, and a console's loop, web server and watchdog with it)."""
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", WARM_THEN_RUN], capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    compiled = json.loads(out.stdout.strip().splitlines()[-1])
    assert compiled == {}, compiled
