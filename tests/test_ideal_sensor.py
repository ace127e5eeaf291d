"""The ideal range sensor (the oracle of the stress campaign): its distance estimate through the on-axis
calibration of Eq. 9 is the exact distance from each sensor centre to the nearest obstacle in front of it."""

import numpy as np
import pytest

from whap_console.core.errors import ConfigError
from whap_console.core.ideal_sensor import IdealRangeSensor
from whap_console.core.obstacles import Obstacle, ObstacleArrays, signed_distance_and_closest_point
from whap_console.core.sensor_physics import SensorPhysics, calibrate

RNG = np.random.default_rng(11)


def _sensors(m=40):
    pos = RNG.uniform(-0.2, 0.2, size=(m, 3))
    nrm = RNG.normal(size=(m, 3))
    return pos, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def test_estimate_is_the_exact_distance_for_any_shape_and_offset():
    sensor = IdealRangeSensor()
    cal = calibrate(sensor, 40)
    pos, nrm = _sensors()
    for k in range(20):
        centre = RNG.uniform(-0.3, 0.3, size=3)
        obstacle = [Obstacle.sphere("s", centre, RNG.uniform(0.005, 0.05)),
                    Obstacle.cylinder("c", centre, RNG.normal(size=3), RNG.uniform(0.004, 0.03), 0.4),
                    Obstacle.box("b", centre, RNG.uniform(0.02, 0.2, size=3))][k % 3]
        arrays = ObstacleArrays.pack([obstacle])
        dist, closest = signed_distance_and_closest_point(pos, arrays)  # (m, K), (m, K, 3)
        in_front = (np.einsum("ij,ij->i", closest[:, 0] - pos, nrm) >= 0) | (dist[:, 0] <= 0)  # inside: 0
        expected = np.where(in_front, np.clip(dist[:, 0], 0.0, None), sensor.range)
        estimate = cal.distance_estimate(sensor.noiseless_readings(pos, nrm, arrays))
        np.testing.assert_allclose(estimate, np.minimum(expected, sensor.range), atol=1e-9)


def test_obstacle_behind_the_sensor_plane_is_not_seen_and_nearest_of_several_wins():
    sensor = IdealRangeSensor()
    p, n = np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]])
    behind = Obstacle.sphere("behind", [0, 0, -0.05], 0.01)
    front = Obstacle.sphere("front", [0.03, 0, 0.06], 0.01)
    assert sensor.distances(p, n, ObstacleArrays.pack([behind]))[0] == sensor.range
    both = sensor.distances(p, n, ObstacleArrays.pack([behind, front]))[0]
    assert both == pytest.approx(np.hypot(0.03, 0.06) - 0.01)
    assert sensor.noiseless_readings(p, n, ObstacleArrays.pack([]))[0] == sensor.v_far


def test_unlike_the_fringing_field_model_a_thin_rod_between_sensors_reads_its_true_distance():
    """The difference the oracle removes: the physical model reads an off-axis thin rod far away."""
    ideal, physical = IdealRangeSensor(), SensorPhysics()
    p, n = np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]])
    rod = ObstacleArrays.pack([Obstacle.cylinder("rod", [0.04, 0.0, 0.005], [0, 1, 0], 0.005, 0.6)])  # touching
    true = np.hypot(0.04, 0.005) - 0.005
    assert calibrate(ideal, 1).distance_estimate(ideal.noiseless_readings(p, n, rod))[0] == pytest.approx(true)
    assert calibrate(physical, 1).distance_estimate(physical.noiseless_readings(p, n, rod))[0] > 0.1


def test_noise_is_seeded_and_range_is_validated():
    sensor = IdealRangeSensor()
    p, n = _sensors(5)
    arrays = ObstacleArrays.pack([Obstacle.sphere("s", [0, 0, 0.3], 0.05)])
    a = sensor.readings(p, n, arrays, np.random.default_rng(3))
    b = sensor.readings(p, n, arrays, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, sensor.noiseless_readings(p, n, arrays))
    for bad in (0.0, -1.0, float("nan"), "far"):
        with pytest.raises(ConfigError, match="ideal_sensor.range"):
            IdealRangeSensor(range_m=bad)
