"""The per-step kinematic state: computed once from q, then only queried; the robot model is never mutated."""

import threading

import numpy as np
import pytest

from whap_console.core.errors import ModelError
from whap_console.core.kinematics import KinematicState
from whap_console.core.robot_model import RobotModel, puma560_dh_fk
from whap_console.sim.simulation import Simulation


@pytest.fixture(scope="module")
def robot():
    return RobotModel.puma560()


def test_the_model_holds_no_configuration(robot):
    assert not hasattr(robot, "update") and not hasattr(robot, "data") and not hasattr(robot, "q")
    kin = robot.kinematics(robot.home)
    assert isinstance(kin, KinematicState)
    with pytest.raises(ModelError):
        robot.kinematics(np.zeros(robot.n + 1))


def test_states_coexist_and_do_not_change(robot):
    """A state computed later (even into a recycled buffer) leaves an earlier one exactly as it was."""
    rng = np.random.default_rng(3)
    q_a = rng.uniform(robot.q_lower, robot.q_upper)
    a = robot.kinematics(q_a)
    flange_a = a.transform_link_to_world("flange")
    jac_a = a.link_jacobian_local("link3").copy()
    ee_a = a.ee_jacobian("world")
    for _ in range(20):  # churn through the spare buffers
        robot.kinematics(rng.uniform(robot.q_lower, robot.q_upper))
    np.testing.assert_array_equal(a.transform_link_to_world("flange"), flange_a)
    np.testing.assert_array_equal(a.link_jacobian_local("link3"), jac_a)
    np.testing.assert_array_equal(a.ee_jacobian("world"), ee_a)
    np.testing.assert_allclose(flange_a, puma560_dh_fk(q_a), atol=1e-9)


def test_state_owns_a_copy_of_q_and_memoises_its_queries(robot):
    q = robot.home.copy()
    kin = robot.kinematics(q)
    q[0] += 1.0
    assert kin.q[0] == robot.home[0]
    rot, trans = kin.rotation_translation("link2")
    assert kin.rotation_translation("link2")[0] is rot  # computed once, then queried
    assert kin.link_jacobian_local("link2") is kin.link_jacobian_local("link2")
    np.testing.assert_allclose(kin.transform_link_to_world("link2")[:3, :3], rot)
    np.testing.assert_allclose(kin.transform_link_to_world("link2")[:3, 3], trans)


def test_dropped_states_recycle_their_buffer(robot):
    robot._spare_data.clear()
    kin = robot.kinematics(robot.home)
    data = kin._data
    del kin
    assert robot._spare_data and robot._spare_data[-1] is data
    assert robot.kinematics(robot.home)._data is data


def test_states_in_two_threads(robot):
    """The model is read-only: threads computing states at once each get their own, exact, kinematics."""
    rng = np.random.default_rng(5)
    qs = [rng.uniform(robot.q_lower, robot.q_upper, size=(200, robot.n)) for _ in range(2)]
    errors = []

    def work(batch):
        for q in batch:
            err = np.abs(robot.kinematics(q).transform_link_to_world("flange") - puma560_dh_fk(q)).max()
            if err > 1e-9:
                errors.append(err)

    threads = [threading.Thread(target=work, args=(b,)) for b in qs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


def test_one_state_per_simulation_step():
    """The step computes the kinematics once (after the joints move: clearance, then the next step's sensors
    and controller), and tools that query other poses do not disturb the simulation."""
    sim = Simulation.default()
    twin = Simulation.default()
    calls = []
    inner = sim.robot.kinematics

    def counting(q):
        calls.append(np.array(q))
        return inner(q)

    sim.robot.kinematics = counting
    twist = np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0])
    sim.step(twist)  # the first step also computes the start pose's state
    calls.clear()
    for _ in range(10):
        sim.step(twist)
    assert len(calls) == 10
    # someone else's state at another pose does not move the simulation's
    before = sim.kinematics()
    sim.robot.kinematics(sim.robot.named_poses["qn"])
    assert sim.kinematics() is before
    for _ in range(12):  # as many steps as sim: 1 + 10 + 1
        b = twin.step(twist)
    a = sim.step(twist)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.readings, b.readings)
    assert a.clearance == b.clearance


def test_a_changed_q_gets_a_new_state():
    sim = Simulation.default()
    kin = sim.kinematics()
    sim.set_q(sim.robot.named_poses["qn"])
    assert sim.kinematics() is not kin
    np.testing.assert_array_equal(sim.kinematics().q, sim.q)
