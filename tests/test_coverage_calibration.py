"""The coverage-aware calibration: each sensor's stop moves out by its cell radius beyond d_min, so an
obstacle touching the face anywhere in the cell — not only on the axis — is stopped (by an ideal range sensor).
"""

import numpy as np
import pytest

from whap_console.core.errors import ConfigError
from whap_console.core.ideal_sensor import IdealRangeSensor
from whap_console.core.obstacles import Obstacle
from whap_console.core.paths import PUMA560_SKIN_GRID, URDF_DIR
from whap_console.core.sensor_physics import SensorPhysics, SensorPhysicsParams, calibrate
from whap_console.core.skin_faces import cell_radii, coverage_stop_offsets
from whap_console.io.scenario import load_scenario, scenario_to_toml
from whap_console.sim.simulation import SimConfig, Simulation
from whap_console.tools.stress import Aim, Operator, Segment

DENSE = URDF_DIR / "puma560_skin_dense.toml"


@pytest.fixture(scope="module")
def default_sim():
    """The first layout (``puma560_skin_grid.toml``): a regular grid, so its cells are known numbers."""
    return Simulation(SimConfig(skin=str(PUMA560_SKIN_GRID)), obstacles=[])


@pytest.mark.slow  # dense face sampling; the fast lane keeps the clearance and scenario tests
def test_cell_radii_of_the_paper_skin_exceed_d_min_and_the_dense_skin_is_inside_it(default_sim):
    radii = cell_radii(default_sim.skin, default_sim.robot)
    assert radii.shape == (49,)
    assert np.all(radii > 0.040) and radii.max() < 0.080  # 78 × 80 mm grid: half-diagonal ≈ 56 mm
    dense = Simulation(SimConfig(skin=str(DENSE)), obstacles=[])
    r_dense = cell_radii(dense.skin, dense.robot)
    assert np.median(r_dense) < 0.030 < np.median(radii)
    offsets = coverage_stop_offsets(default_sim.skin, default_sim.robot, 0.030, grid=0.005)
    np.testing.assert_allclose(offsets, radii - 0.030)
    assert np.all(coverage_stop_offsets(dense.skin, dense.robot, 0.5) == 0.0)
    # over the links' real faces (collision geometry) the cells reach the face ends: the forearm's front and
    # back faces carry three sensors over 0.51 m, so the one nearest the elbow covers ~180 mm
    real = cell_radii(default_sim.skin, default_sim.robot, clearance_model=default_sim.clearance_model)
    assert np.all(real >= radii - 0.006)
    front = default_sim.skin.names.index("L3_front_c0")
    assert 0.150 < real[front] < 0.200 and real[front] > radii[front] + 0.08


@pytest.mark.parametrize("physics", [SensorPhysics(), IdealRangeSensor()], ids=["fringing_field", "ideal"])
def test_offset_breakpoints_stop_the_on_axis_pipe_at_d_min_plus_offset(physics):
    offsets = np.array([0.0, 0.01, 0.026, 0.037])
    cal = calibrate(physics, 4, 0.030, 0.100, stop_offset=offsets)
    paper = calibrate(physics, 4, 0.030, 0.100)
    assert cal.c_min[0] == paper.c_min[0] and cal.c_max[0] == paper.c_max[0]
    for i, s in enumerate(offsets):
        at_stop = physics.on_axis_reading("pipe60", 0.030 + s)
        at_start = physics.on_axis_reading("pipe60", 0.100 + s)
        est = cal.distance_estimate(np.full(4, at_stop))[i]
        assert est == pytest.approx(0.030, abs=1e-9)
        assert cal.distance_estimate(np.full(4, at_start))[i] == pytest.approx(0.100, abs=1e-9)
    for bad in (np.array([0.0, -0.01, 0.0, 0.0]), np.zeros(3), np.array([0.0, np.nan, 0.0, 0.0])):
        with pytest.raises(ConfigError, match="calibration.stop_offset"):
            calibrate(physics, 4, stop_offset=bad)


def _approach_between(calibration: str) -> float:
    """Drive the upper-arm point midway between four sensors (56 mm from each) straight at a 10 mm ball at
    0.3 m/s (ideal range sensors, no noise); return the smallest true clearance [m] over 4 s."""
    sim = Simulation(SimConfig(skin=str(PUMA560_SKIN_GRID), calibration=calibration, noise_rms=0.0), obstacles=[],
                     physics=IdealRangeSensor(SensorPhysicsParams(noise_rms=0.0)))
    robot, skin = sim.robot, sim.skin
    kin = robot.kinematics(robot.home)
    pos, nrm = skin.world_poses(kin)
    four = [skin.names.index(n) for n in ("L2_r0c4", "L2_r1c4", "L2_r0c5", "L2_r1c5")]
    a = four[0]
    mid = pos[four].mean(axis=0)
    sim.set_obstacles([Obstacle.sphere("ball", mid + nrm[a] * (0.12 + 0.005), 0.005)])
    sim.reset(robot.home)
    rot, trans = kin.rotation_translation("link2")
    point_in_link = rot.T @ (mid - trans)
    operator = Operator([Segment(0, aim=Aim("link2", point_in_link, nrm[a], 0.3, False))])
    lowest = np.inf
    for k in range(400):
        snap = sim.step(operator.twist(k, sim.kinematics()))
        lowest = min(lowest, snap.clearance)
    return lowest


@pytest.mark.slow  # two held runs: over 1 s, the full run keeps it
def test_the_coverage_calibration_keeps_more_clearance_between_sensors():
    """Closed loop: with the paper's calibration the face slides under the ball until a sensor comes within
    d_min of it (the free tangential motion of Eq. 14); with the coverage-aware one it stops well before."""
    paper, coverage = _approach_between("on_axis"), _approach_between("coverage")
    assert paper < 0.025 and coverage > paper + 0.015


@pytest.mark.slow  # dense face sampling; the fast lane keeps the clearance and scenario tests
def test_with_ideal_sensors_the_coverage_calibration_covers_every_face_point():
    """Static map (whap_console.tools.coverage): a 20 mm ball touching any sampled point of any sensed face is read at
    d_min or closer by some sensor with the coverage-aware calibration; with the paper's, points are blind."""
    from whap_console.tools.coverage import coverage_map

    covered = {}
    for mode in ("on_axis", "coverage"):
        sim = Simulation(SimConfig(calibration=mode, noise_rms=0.0), obstacles=[],
                         physics=IdealRangeSensor(SensorPhysicsParams(noise_rms=0.0)))
        report = coverage_map(sim, grid=0.02, kinds=["sphere10"])
        covered[mode] = [f["kinds"]["sphere10"]["covered_fraction"] for f in report["faces"]]
    assert min(covered["on_axis"]) < 0.7
    assert min(covered["coverage"]) == 1.0


def test_scenario_files_carry_the_mode_and_reject_an_unknown_one(tmp_path, default_sim):
    sim = Simulation(SimConfig(calibration="coverage"), obstacles=[])
    assert np.all(sim.calibration.c_min > default_sim.calibration.c_min[0])  # the stop reading of a farther pipe
    from whap_console.io.scenario import Scenario

    text = scenario_to_toml(Scenario(name="cov", config=SimConfig(calibration="coverage")))
    f = tmp_path / "cov.toml"
    f.write_text(text)
    assert 'mode = "coverage"' in text and load_scenario(f).config.calibration == "coverage"
    f.write_text(text.replace('mode = "coverage"', 'mode = "sideways"'))
    with pytest.raises(ConfigError) as e:
        load_scenario(f)
    assert "calibration.mode" in str(e.value) and "on_axis | coverage" in str(e.value)
    with pytest.raises(ConfigError, match="calibration"):
        Simulation(SimConfig(calibration="sideways"))
