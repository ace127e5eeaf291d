"""Eq. 15–16: the sensor Jacobian equals finite differences of each sensor's velocity along its normal."""

import numpy as np
import pytest

from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_jacobian import SensorJacobian, sensor_rows_in_link
from whap_console.core.sensor_skin import load_skin


@pytest.mark.parametrize("rail", [False, True])
def test_matches_finite_differences(rail):
    robot = RobotModel.puma560_rail() if rail else RobotModel.puma560()
    skin = load_skin()
    sj = SensorJacobian(skin)
    rng = np.random.default_rng(7)
    eps = 1e-7
    for _ in range(20):
        q = rng.uniform(robot.q_lower, robot.q_upper)
        kin = robot.kinematics(q)
        J = sj.compute(kin)
        assert J.shape == (49, robot.n)
        p0, n0 = skin.world_poses(kin)
        for j in range(robot.n):
            dq = np.zeros(robot.n)
            dq[j] = eps
            p1, _ = skin.world_poses(robot.kinematics(q + dq))
            fd = np.einsum("ij,ij->i", (p1 - p0) / eps, n0)
            np.testing.assert_allclose(J[:, j], fd, atol=2e-6)


def test_rows_are_eq16():
    p = np.array([[0.1, 0.2, 0.3]])
    a = np.array([[0.0, 0.0, 1.0]])
    row = sensor_rows_in_link(p, a)[0]
    np.testing.assert_allclose(row, [0, 0, 1, 0.2, -0.1, 0])  # [a, p × a]


def test_triangular_structure():
    """Sensors on link l are not moved by joints after l (§4: J is triangular)."""
    robot = RobotModel.puma560()
    skin = load_skin()
    J = SensorJacobian(skin).compute(robot.kinematics(robot.home))
    for i, link in enumerate(skin.link_names):
        last = int(link[-1])
        assert np.all(J[i, last:] == 0.0), skin.names[i]
