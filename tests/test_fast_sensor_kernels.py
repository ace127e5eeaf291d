"""The compiled sensor model (``SensorPhysics.measure``, core/fast_sensor_kernels.py) is bit for bit the numpy
reference (``noiseless_readings`` + noise, ``distance_details(...).distance.min(axis=0)``), and the facts its
exactness rests on hold on this machine: numpy's SIMD ``exp``/``tanh`` give an element the same value wherever it
sits in a contiguous buffer, and the reference's 3-term BLAS sums (products with 0/1 matrices) add left to right."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from whap_console.core import fast_sensor_kernels
from whap_console.core.ideal_sensor import IdealRangeSensor
from whap_console.core.obstacles import _GROUP_MATRIX, Obstacle, ObstacleArrays, distance_details
from whap_console.core.sensor_physics import SensorPhysics, SensorPhysicsParams

pytestmark = pytest.mark.skipif(not fast_sensor_kernels.AVAILABLE, reason="numba is not installed")


def _random_obstacles(rng, k: int) -> list[Obstacle]:
    out = []
    for j in range(k):
        kind = rng.choice(["sphere", "cylinder", "box", "plate"])
        p = rng.uniform(-0.5, 0.5, 3)
        if kind == "sphere":
            out.append(Obstacle.sphere(f"o{j}", p, rng.uniform(0.01, 0.2)))
        elif kind == "cylinder":
            out.append(Obstacle.cylinder(f"o{j}", p, rng.standard_normal(3), rng.uniform(0.005, 0.1),
                                         rng.uniform(0.1, 1.0)))
        elif kind == "box":
            rot = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
            out.append(Obstacle.box(f"o{j}", p, rng.uniform(0.05, 0.5, 3), rot))
        else:
            out.append(Obstacle.plate(f"o{j}", p, rng.standard_normal(3), *rng.uniform(0.1, 1.0, 2),
                                      rng.uniform(0.003, 0.02)))
    return out


def _random_sensors(rng, m: int):
    pos = rng.uniform(-0.7, 0.7, (m, 3))
    nrm = rng.standard_normal((m, 3))
    return pos, nrm / np.linalg.norm(nrm, axis=1)[:, None]


def _reference(physics, pos, nrm, arrays, rng, noise):
    v = physics.readings(pos, nrm, arrays, rng, noise)
    d = distance_details(pos, arrays).distance.min(axis=0) if arrays.count else np.full(pos.shape[0], np.inf)
    return v, d


def test_numpy_exp_and_tanh_do_not_depend_on_the_position_in_the_buffer():
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-40.0, 1.0, 997), rng.uniform(-1e-3, 1e-3, 50), [0.0, -0.0, np.inf, -np.inf]])
    tx = np.concatenate([rng.uniform(-30.0, 30.0, 997), rng.uniform(-1e-3, 1e-3, 50), [0.0, np.inf, -np.inf, 1.0]])
    for f, v in ((np.exp, x), (np.tanh, tx)):
        whole = f(v)
        for shift in (1, 2, 3, 5, 7, 8, 13):  # other SIMD lane and tail positions
            buf = np.empty(v.shape[0] + shift)
            buf[shift:] = v
            f(buf, out=buf)
            assert np.array_equal(buf[shift:], whole)
        single = np.array([f(v[i:i + 1])[0] for i in range(v.shape[0])])
        assert np.array_equal(single, whole)
        assert np.array_equal(f(v[::-1].copy())[::-1], whole)
    for n in (1, 3, 8, 17, 49, 343):  # the kernels skip tanh(inf) = 1 (an infinite extent's factor of Φ is 1)
        assert np.all(np.tanh(np.full(n, np.inf)) == 1.0)


def test_the_references_three_term_blas_sums_add_left_to_right():
    rng = np.random.default_rng(2)
    ones = np.ones((1, 3))
    group_t = np.ascontiguousarray(_GROUP_MATRIX[[0, 1, 2, 3]].transpose(0, 2, 1))  # sphere, cylinder, box, plate
    for _ in range(50):
        x = rng.standard_normal((4, 3, 49)) * 10.0 ** rng.uniform(-4, 3, (4, 3, 49))
        assert np.array_equal((ones @ x)[:, 0, :], (x[:, 0] + x[:, 1]) + x[:, 2])
        sq = x * x
        g = group_t @ sq
        assert np.array_equal(g[0, 0], (sq[0, 0] + sq[0, 1]) + sq[0, 2])  # sphere: one group of 3
        assert np.array_equal(g[1, 0], sq[1, 0] + sq[1, 1])  # cylinder: radial, axial
        assert np.array_equal(g[1, 1], sq[1, 2])
        assert np.array_equal(g[2], sq[2])


def test_measure_is_bit_for_bit_the_numpy_reference_on_random_scenes():
    rng = np.random.default_rng(3)
    physics = SensorPhysics()
    compiled = 0
    for _ in range(300):
        arrays = ObstacleArrays.pack(_random_obstacles(rng, int(rng.integers(1, 6))))
        pos, nrm = _random_sensors(rng, int(rng.integers(1, 80)))
        seed = int(rng.integers(1 << 30))
        want = _reference(physics, pos, nrm, arrays, np.random.default_rng(seed), 0.003)
        compiled += physics._measure_compiled(pos, nrm, arrays) is not None
        got = physics.measure(pos, nrm, arrays, np.random.default_rng(seed), 0.003)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        assert np.array_equal(physics.measure(pos, nrm, arrays, None)[0], physics.noiseless_readings(pos, nrm, arrays))
    assert compiled > 150  # most scenes took the compiled path (the others have a sensor inside an obstacle)


def test_measure_near_contact_and_far_away_is_the_reference():
    """Sensors a few nm to 10 m from the surface (the knee, the tails of exp/tanh), on and off the axes."""
    physics = SensorPhysics()
    pipe = Obstacle.cylinder("pipe", [0.0, 0.0, 0.03], [0.0, 1.0, 0.0], 0.03, 1.0)
    plate = Obstacle.plate("plate", [0.1, 0.2, 0.4], [0.3, 0.1, 1.0], 0.5, 0.4, 0.01)
    ball = Obstacle.sphere("ball", [-0.2, 0.0, 0.1], 0.05)
    arrays = ObstacleArrays.pack([pipe, plate, ball])
    gaps = np.concatenate([[1e-9, 1e-6, 1e-3], np.linspace(0.005, 0.4, 40), [1.0, 3.0, 10.0]])
    for lateral in (0.0, 0.025, 0.05, 0.49, 0.5, 0.51):
        pos = np.column_stack([np.full(gaps.shape, lateral), np.zeros_like(gaps), -gaps])
        nrm = np.tile([0.0, 0.0, 1.0], (gaps.shape[0], 1))
        assert physics._measure_compiled(pos, nrm, arrays) is not None
        got = physics.measure(pos, nrm, arrays, None)
        want = _reference(physics, pos, nrm, arrays, None, None)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_measure_falls_back_to_the_reference_where_the_kernels_do_not_apply():
    rng = np.random.default_rng(4)
    arrays = ObstacleArrays.pack([Obstacle.box("box", [0.0, 0.0, 0.0], [0.4, 0.4, 0.4])])
    pos, nrm = _random_sensors(rng, 30)
    pos = np.abs(pos) + 0.25  # outside the box ...
    pos[3] = [0.05, 0.0, 0.0]  # inside the box
    physics = SensorPhysics()
    assert physics._measure_compiled(pos, nrm, arrays) is None
    odd = SensorPhysics(SensorPhysicsParams(decay_exponent=3.0))  # np.power in the reference
    ideal = IdealRangeSensor()
    empty = ObstacleArrays.pack([])
    pos[3] = [1.0, 1.0, 1.0]
    for model, arr in ((physics, arrays), (odd, arrays), (ideal, arrays), (physics, empty)):
        got = model.measure(pos, nrm, arr, np.random.default_rng(7), 0.003)
        want = _reference(model, pos, nrm, arr, np.random.default_rng(7), 0.003)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert odd._measure_compiled(pos, nrm, arrays) is None
    assert physics._measure_compiled(pos, nrm, arrays) is not None


def test_a_simulated_approach_senses_bit_for_bit_as_the_reference():
    from whap_console.sim.simulation import Simulation

    sim = Simulation.default()
    twist = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.4])
    for _ in range(60):
        state = sim.rng.bit_generator.state
        pos, nrm = sim.skin.world_poses(sim.kinematics())
        readings, _, _, true_d = sim.sense()
        rng = np.random.default_rng()
        rng.bit_generator.state = state
        want = _reference(sim.physics, pos, nrm, sim._obstacle_arrays, rng, sim.config.noise_rms)
        assert np.array_equal(readings, want[0]) and np.array_equal(true_d, want[1])
        sim.rng.bit_generator.state = state  # the step draws the same noise again
        sim.step(twist)


def test_measure_follows_obstacles_moved_in_place():
    """The products of the obstacle poses are kept between calls only while the poses are bit for bit the same."""
    rng = np.random.default_rng(5)
    physics = SensorPhysics()
    arrays = ObstacleArrays.pack(_random_obstacles(rng, 3))
    pos, nrm = _random_sensors(rng, 49)
    pos = pos * 0.2 + 1.2  # away from the obstacles
    for step in range(6):
        if step % 2:
            arrays.position_in_world[1] += 0.01 * step
        else:
            arrays.rotation_obstacle_to_world[2] = Rotation.random(random_state=step).as_matrix()
        got = physics.measure(pos, nrm, arrays, None)
        want = _reference(physics, pos, nrm, arrays, None, None)
        assert physics._measure_compiled(pos, nrm, arrays) is not None
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_world_poses_are_bit_for_bit_the_per_link_products():
    """SensorSkin.world_poses stacks each link's positions and normals into one matmul call (two BLAS products of
    the same shapes); the result is that of ``position_in_link[idx] @ R.T + t`` and ``normal_in_link[idx] @ R.T``."""
    from whap_console.core.paths import PUMA560_SKIN, PUMA560_SKIN_GRID
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_skin import SensorSkin, load_skin

    robot = RobotModel.puma560()
    rng = np.random.default_rng(6)
    skins = [load_skin(PUMA560_SKIN), load_skin(PUMA560_SKIN_GRID)]
    base = skins[0]
    order = rng.permutation(base.count)  # links interleaved: index arrays, the per-product path
    skins.append(SensorSkin([base.names[i] for i in order], [base.link_names[i] for i in order],
                            base.position_in_link[order], base.normal_in_link[order]))
    for sk in skins:
        for _ in range(40):
            q = np.clip(robot.home + rng.normal(0.0, 1.0, robot.n), robot.q_lower, robot.q_upper)
            kin = robot.kinematics(q)
            pos, nrm = sk.world_poses(kin)
            for link, idx in sk.indices_by_link.items():
                rot, trans = kin.rotation_translation(link)
                assert np.array_equal(pos[idx], sk.position_in_link[idx] @ rot.T + trans)
                assert np.array_equal(nrm[idx], sk.normal_in_link[idx] @ rot.T)
            assert np.array_equal(sk.normals_in_world(robot.kinematics(q)), nrm)


def test_measure_with_the_stacked_poses_is_the_reference():
    """``measure(..., stacked=skin.stacked_world_poses(kin))``: both rotations in one matmul call, bit for bit."""
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_skin import load_skin

    robot = RobotModel.puma560()
    skin = load_skin()
    physics = SensorPhysics()
    rng = np.random.default_rng(8)
    compiled = 0
    for _ in range(60):
        q = np.clip(robot.home + rng.normal(0.0, 0.7, robot.n), robot.q_lower, robot.q_upper)
        kin = robot.kinematics(q)
        pos, nrm = skin.world_poses(kin)
        stacked = skin.stacked_world_poses(kin)
        assert stacked is not None and stacked[0] is not None
        assert np.shares_memory(stacked, pos) and np.array_equal(stacked[0], pos) and np.array_equal(stacked[1], nrm)
        centre = pos[int(rng.integers(skin.count))] + rng.normal(0.0, 0.15, 3)
        arrays = ObstacleArrays.pack(_random_obstacles(rng, int(rng.integers(1, 5))))
        arrays.position_in_world[0] = centre
        seed = int(rng.integers(1 << 30))
        got = physics.measure(pos, nrm, arrays, np.random.default_rng(seed), 0.003, stacked)
        want = _reference(physics, pos, nrm, arrays, np.random.default_rng(seed), 0.003)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        compiled += physics._measure_compiled(pos, nrm, arrays, stacked) is not None
    assert compiled > 30


def test_the_self_check_finds_the_compiled_sensing_exact_here():
    """SensorPhysics.warm_up checks the kernels against the numpy model on a fixed scene; on a machine whose numpy
    or BLAS rounded otherwise it would switch measure() to the numpy model (and this test would say so)."""
    assert SensorPhysics.compiled_sensing_is_exact()


def _campaign(operator: str, episodes: int, estimate: str = "single") -> list[dict]:
    from whap_console.tools import stress

    job = stress.StressJob(seed=0, strategies=("whap",), operator=operator, estimate=estimate)
    return job.run((0, episodes))


def _campaign_with_the_numpy_model(monkeypatch, operator: str, episodes: int, estimate: str = "single"):
    from whap_console.core import sensor_physics

    SensorPhysics.warm_up()
    with monkeypatch.context() as mp:
        mp.setattr(sensor_physics, "_sensor_kernels_exact", False)  # measure() runs the readable numpy model
        assert SensorPhysics()._measure_compiled(np.zeros((1, 3)), np.ones((1, 3)), ObstacleArrays.pack(
            [Obstacle.sphere("s", [1.0, 1.0, 1.0], 0.1)])) is None
        return _campaign(operator, episodes, estimate)


@pytest.mark.parametrize("operator, episodes", [("adversarial", 12), ("console", 3)])
def test_a_stress_campaign_is_the_same_with_the_compiled_sensing(monkeypatch, operator, episodes):
    """End to end: every episode record of a stress campaign (contacts, steps, minimum clearances to 1 µm) is
    the same whether measure() runs its kernels or the numpy model."""
    assert _campaign(operator, episodes) == _campaign_with_the_numpy_model(monkeypatch, operator, episodes)


@pytest.mark.slow
@pytest.mark.parametrize("operator, episodes, estimate", [("adversarial", 150, "single"), ("console", 40, "single"),
                                                          ("adversarial", 60, "fusion")])
def test_a_long_stress_campaign_is_the_same_with_the_compiled_sensing(monkeypatch, operator, episodes, estimate):
    assert _campaign(operator, episodes, estimate) == _campaign_with_the_numpy_model(monkeypatch, operator,
                                                                                    episodes, estimate)


def test_the_kept_scene_follows_reassigned_and_moved_pose_arrays():
    """``measure`` keeps the obstacle poses' products with the obstacle arrays (issue 16): an obstacle moved in
    place, a pose array replaced by another with other values, and a model for which the compiled path does
    not apply, sharing the same arrays, each read as the reference does."""
    rng = np.random.default_rng(11)
    physics = SensorPhysics()
    odd = SensorPhysics(SensorPhysicsParams(decay_exponent=3.0))
    arrays = ObstacleArrays.pack(_random_obstacles(rng, 3))
    pos, nrm = _random_sensors(rng, 40)
    for step in range(12):
        if step % 3 == 1:
            arrays.position_in_world[0] += 0.004  # moved in place
        elif step % 3 == 2:
            arrays.position_in_world = arrays.position_in_world + rng.normal(scale=0.01, size=(3, 3))  # replaced
            arrays.rotation_obstacle_to_world = arrays.rotation_obstacle_to_world[::-1].copy()
        for model in (physics, odd):
            got = model.measure(pos, nrm, arrays, np.random.default_rng(step), 0.003)
            want = _reference(model, pos, nrm, arrays, np.random.default_rng(step), 0.003)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
