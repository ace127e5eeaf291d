"""The headless simulation: deterministic, no obstacle = no effect, no repulsion, command delay."""

import numpy as np

from whap_console.core.obstacles import Obstacle
from whap_console.sim.simulation import SimConfig, Simulation

TWIST = np.array([0.0, 0.15, 0.05, 0.0, 0.0, 0.1])


def test_deterministic_from_seed():
    a, b = Simulation.default(seed=3), Simulation.default(seed=3)
    for _ in range(50):
        sa, sb = a.step(TWIST), b.step(TWIST)
    assert np.array_equal(sa.q, sb.q) and np.array_equal(sa.readings, sb.readings)
    c = Simulation.default(seed=4)
    for _ in range(50):
        sc = c.step(TWIST)
    assert not np.array_equal(sa.readings, sc.readings)


def test_no_obstacle_filter_is_identity():
    sim = Simulation(SimConfig(), obstacles=[])
    for _ in range(20):
        s = sim.step(TWIST)
        assert np.allclose(s.qd_filtered, s.qd_ref)
        assert np.all(s.gain == 1.0)


def test_zero_command_zero_motion_next_to_obstacle():
    sim = Simulation.default()
    q0 = sim.q.copy()
    # put the pipe inside d_min of the forearm
    from whap_console.sim.scenes import fig6_pipe

    sim.set_obstacles([fig6_pipe(sim.robot, sim.skin, gap=0.02, rest_gap=0.02)])
    for _ in range(100):
        s = sim.step(np.zeros(6))
    assert np.array_equal(s.q, q0)  # no repulsion (§4)
    assert s.sensor_distance.min() < 0.03


def test_command_delay_shifts_motion():
    steps = 3  # 28 ms at 10 ms -> 3 periods
    sim = Simulation(SimConfig(command_delay=0.028), obstacles=[])
    qs = [sim.step(TWIST).q.copy() for _ in range(6)]
    assert np.array_equal(qs[steps - 1], sim.robot.home)
    assert not np.array_equal(qs[steps], sim.robot.home)


def test_joint_limits_hold():
    sim = Simulation(SimConfig(), obstacles=[])
    for _ in range(400):
        s = sim.step(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    assert np.all(s.q <= sim.robot.q_upper + 1e-12) and np.all(s.q >= sim.robot.q_lower - 1e-12)


def test_snapshot_reports_clearance_and_events():
    sim = Simulation(SimConfig(), obstacles=[Obstacle.sphere("s", [0.5, 0.0, 1.0], 0.05)])
    s = sim.step(np.zeros(6))
    assert np.isfinite(s.clearance) and s.closest_points.shape == (2, 3)
    sim.set_strategy("none")
    s = sim.step(np.zeros(6))
    assert ("strategy", "none") in s.events
