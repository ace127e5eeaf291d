"""The clearance's C++ pair loop (``pin.computeDistances`` over a scene model) against the plain ``coal.distance``
loop it replaced: the same distances and nearest points, bit for bit, on random poses and obstacles of every kind."""

from __future__ import annotations

import numpy as np
import pytest

from whap_console.core.clearance import ClearanceModel
from whap_console.core.obstacles import Obstacle
from whap_console.core.robot_model import RobotModel


@pytest.fixture(scope="module")
def model():
    return ClearanceModel(RobotModel.puma560())


def _random_obstacles(rng, count):
    obs = []
    for k in range(count):
        c = rng.uniform([-0.6, -0.8, -0.2], [1.0, 0.8, 1.4])
        kind = ("sphere", "cylinder", "box", "plate")[rng.integers(4)]
        if kind == "sphere":
            obs.append(Obstacle.sphere(f"o{k}", c, rng.uniform(0.01, 0.2)))
        elif kind == "cylinder":
            obs.append(Obstacle.cylinder(f"o{k}", c, rng.normal(size=3), rng.uniform(0.004, 0.1),
                                         rng.uniform(0.1, 1.0)))
        elif kind == "box":
            obs.append(Obstacle.box(f"o{k}", c, rng.uniform(0.02, 0.4, size=3)))
        else:
            obs.append(Obstacle.plate(f"o{k}", c, rng.normal(size=3)))
    return obs


def test_compute_equals_the_coal_loop_bit_for_bit(model):
    rng = np.random.default_rng(7)
    robot = model.robot
    touching = 0
    for _ in range(60):
        model.set_obstacles(_random_obstacles(rng, int(rng.integers(1, 5))))
        for _pose in range(5):
            q = np.clip(robot.home + rng.normal(0.0, 0.8, robot.n), robot.q_lower, robot.q_upper)
            kin = robot.kinematics(q)
            fast = model.compute(kin)
            ref = model.compute_reference(kin)
            assert fast.links == ref.links
            np.testing.assert_array_equal(fast.distance, ref.distance)
            np.testing.assert_array_equal(fast.point_on_link, ref.point_on_link)
            np.testing.assert_array_equal(fast.point_on_obstacle, ref.point_on_obstacle)
            touching += int((ref.distance <= 0.0).any())
            few = model.compute(kin, points="touching")
            np.testing.assert_array_equal(few.distance, ref.distance)
            i, k = np.unravel_index(int(ref.distance.argmin()), ref.distance.shape)
            for a, b in [(i, k)] + list(zip(*np.nonzero(ref.distance <= 0.0), strict=True)):
                np.testing.assert_array_equal(few.point_on_link[a, b], ref.point_on_link[a, b])
                np.testing.assert_array_equal(few.point_on_obstacle[a, b], ref.point_on_obstacle[a, b])
    assert touching > 0  # penetrations (signed distances) were among the cases


def test_no_obstacles_and_a_configuration(model):
    model.set_obstacles([])
    res = model.compute(model.robot.home)
    assert res.distance.shape == (len(model.links), 0) and res.minimum() == float("inf")
    model.set_obstacles([Obstacle.sphere("s", [0.5, 0.0, 0.5], 0.05)])
    a = model.compute(model.robot.home)
    b = model.compute_reference(model.robot.kinematics(model.robot.home))
    np.testing.assert_array_equal(a.distance, b.distance)
