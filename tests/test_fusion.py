"""The neighbour-fusion distance estimate (core/fusion.py, beyond the paper): conservative, informative between
sensors, neutral on Fig. 6's set-up, an option of the simulation and of scenario files — and where it fails."""

from __future__ import annotations

import numpy as np
import pytest

from whap_console.core.errors import ConfigError
from whap_console.core.fusion import NEIGHBOURS, NeighbourFusion
from whap_console.core.obstacles import Obstacle, ObstacleArrays
from whap_console.core.paths import PUMA560_SKIN_GRID
from whap_console.io.scenario import load_scenario
from whap_console.sim.scenes import fig6_sensors, pipe_facing_sensors
from whap_console.sim.simulation import SimConfig, Simulation
from whap_console.tools.reproduce_fig6 import run_speed, summarise

# the geometric cases are laid out on the first layout (puma560_skin_grid.toml): a regular grid of rows and columns
BETWEEN = ["L3_in_r0c1", "L3_in_r1c1", "L3_in_r0c2", "L3_in_r1c2"]  # a pipe across the forearm between columns


@pytest.fixture(scope="module")
def sim():
    s = Simulation(SimConfig(skin=str(PUMA560_SKIN_GRID)), obstacles=[])
    return s


@pytest.fixture(scope="module")
def fusion(sim):
    return NeighbourFusion(sim.skin, sim.physics, sim.calibration)


def _estimates(sim, fusion, obstacles):
    pos, nrm = sim.skin.world_poses(sim.robot.kinematics(sim.robot.home))
    v = sim.physics.noiseless_readings(pos, nrm, ObstacleArrays.pack(obstacles))
    return sim.calibration.distance_estimate(v), fusion.distance_estimate(v, sim.calibration)


def test_neighbourhoods_are_linear_in_sensors(fusion, sim):
    """Precomputed pairs: a bounded number per sensor (no all-pairs), each sensor in a handful of them."""
    assert 0 < fusion.pair_count <= sim.skin.count * NEIGHBOURS
    assert fusion.edge_pair_count > 0
    assert fusion._of_sensor.shape[0] == sim.skin.count and fusion._of_sensor.shape[1] <= 2 * NEIGHBOURS


def test_never_farther_than_the_single_sensor_estimate(sim, fusion):
    """Any readings (noise, faults, several obstacles): the fused distance is ≤ each sensor's own Eq. 9 one."""
    rng = np.random.default_rng(0)
    pos, nrm = sim.skin.world_poses(sim.robot.kinematics(sim.robot.home))
    obstacles = [Obstacle.sphere(f"s{k}", pos[rng.integers(sim.skin.count)] + nrm[0] * 0, 0.05) for k in range(3)]
    base = sim.physics.noiseless_readings(pos, nrm, ObstacleArrays.pack(obstacles))
    batch = np.vstack([base + rng.normal(0, 0.003, (200, sim.skin.count)),
                       rng.uniform(0.5, 3.5, (200, sim.skin.count))])  # arbitrary, out-of-range readings too
    single = sim.calibration.distance_estimate(batch)
    fused = fusion.distance_estimate(batch, sim.calibration)
    assert fused.shape == single.shape
    assert np.all(fused <= single + 1e-12)
    assert np.any(fused < single - 0.005)  # and it does something


@pytest.mark.parametrize("gap", [0.010, 0.030, 0.050])
def test_a_pipe_between_sensors_is_seen_near(sim, fusion, gap):
    """The 60 mm pipe across the forearm midway between two columns (50 mm off every sensor's axis): alone,
    every sensor reads it ≥ 70 mm away; the pairs across it read its true gap, conservatively within 8 mm."""
    pipe = pipe_facing_sensors(sim.robot.kinematics(sim.robot.home), sim.skin, BETWEEN, gap, along="x")
    single, fused = _estimates(sim, fusion, [pipe])
    print(f"gap {gap * 1000:.0f} mm: single {single.min() * 1000:.1f} mm, fusion {fused.min() * 1000:.1f} mm")
    assert single.min() >= 0.070
    assert gap - 0.008 <= fused.min() <= gap + 1e-9


@pytest.mark.parametrize("off", [0.024, 0.048, 0.072])
@pytest.mark.parametrize("clearance", [0.015, 0.030, 0.055])
def test_a_pipe_at_the_forearm_edge_is_seen_near(sim, fusion, off, clearance):
    """The stress campaign's contacts: the pipe along the forearm beyond the inner face's outer row, 24–72 mm
    off its axis, toward the front face. Alone, the nearest sensor reads it 33–95 mm away at a true clearance of
    15–55 mm; the edge pairs (inner face × front face) read the true clearance within −6 … +1.5 mm."""
    pos, nrm = sim.skin.world_poses(sim.robot.kinematics(sim.robot.home))
    rot, _ = sim.robot.kinematics(sim.robot.home).rotation_translation("link3")
    row = [sim.skin.names.index(f"L3_in_r1c{c}") for c in range(5)]
    n = nrm[row[0]]
    base = pos[row].mean(axis=0) + rot[:, 0] * off
    # place the pipe at the wanted clearance to the link (its real geometry), searching its height
    heights = np.linspace(0.0, 0.10, 401)
    pipes = [Obstacle.cylinder("p", base + n * (h + 0.03), rot[:, 1], 0.03, 0.6) for h in heights]
    clr = []
    for p in pipes:
        sim.clearance_model.set_obstacles([p])
        clr.append(sim.clearance_model.compute(sim.robot.home).minimum())
    k = int(np.argmin(np.abs(np.array(clr) - clearance)))
    true = clr[k]
    single, fused = _estimates(sim, fusion, [pipes[k]])
    print(f"off {off * 1000:.0f} mm, clearance {true * 1000:.1f} mm: single {single.min() * 1000:.1f} mm, "
          f"fusion {fused.min() * 1000:.1f} mm")
    assert single.min() >= true + 0.006
    assert true - 0.006 <= fused.min() <= true + 0.0015  # the corner as a wedge of the two face planes


@pytest.mark.parametrize("gap", [0.030, 0.060, 0.100, 0.120])
def test_fig6_setup_is_unchanged(sim, fusion, gap):
    """The pipe along a row, on the sensors' axes (Fig. 6): the witnesses of the other row veto the
    'pipe across' reading, so the fused estimate is the single one (within 1 mm)."""
    pipe = pipe_facing_sensors(sim.robot.kinematics(sim.robot.home), sim.skin, fig6_sensors(sim.skin), gap)
    single, fused = _estimates(sim, fusion, [pipe])
    assert abs(fused.min() - single.min()) <= 0.001


@pytest.mark.parametrize("speed", [pytest.param(v, marks=pytest.mark.slow) for v in (50.0, 200.0)] + [500.0])
def test_fig6_reproduces_with_fusion(speed):
    s = summarise(run_speed(speed, estimate="fusion"))
    assert 90 <= s["onset_mm"] <= 110
    assert 25 <= s["zero_mm"] <= 35
    assert 25 <= s["rest_clearance_mm"] <= 40
    assert s["min_clearance_mm"] >= 25


def test_fig6_reproduces_with_single():
    s = summarise(run_speed(200.0, estimate="single"))
    assert 90 <= s["onset_mm"] <= 110 and 25 <= s["zero_mm"] <= 35 and 25 <= s["rest_clearance_mm"] <= 40


# --- where it fails (documented in core/fusion.py): always toward "too near", never "too far" ---------------
def test_fails_two_obstacles_in_one_neighbourhood(sim, fusion):
    """Two pipes, one over each of two neighbouring columns, 80 mm away: read as one pipe between them,
    nearer than either (a false near: the arm would stop early)."""
    a = pipe_facing_sensors(sim.robot.kinematics(sim.robot.home), sim.skin, ["L3_in_r0c1", "L3_in_r1c1"], 0.080,
                            along="x", name="a")
    b = pipe_facing_sensors(sim.robot.kinematics(sim.robot.home), sim.skin, ["L3_in_r0c2", "L3_in_r1c2"], 0.080,
                            along="x", name="b")
    single, fused = _estimates(sim, fusion, [a, b])
    assert abs(single.min() - 0.080) < 0.008
    assert fused.min() < 0.080 - 0.015


def test_fails_a_plate_reads_nearer(sim, fusion):
    """A flat plate parallel to the inner face 80 mm away shields every neighbour alike: read nearer still."""
    pos, nrm = sim.skin.world_poses(sim.robot.kinematics(sim.robot.home))
    i = sim.skin.names.index("L3_in_r1c2")
    plate = Obstacle.plate("plate", pos[i] + nrm[i] * (0.080 + 0.0025), nrm[i], 0.6, 0.6, 0.005)
    single, fused = _estimates(sim, fusion, [plate])
    assert fused.min() < single.min() - 0.010


def test_fails_a_pipe_along_a_single_row(sim, fusion):
    """The forearm's front face has one row of three sensors (no witness): a pipe along that row, on their
    axes, 80 mm away, is read as a pipe across between two of them — nearer than it is."""
    pipe = pipe_facing_sensors(sim.robot.kinematics(sim.robot.home), sim.skin,
                               ["L3_front_c0", "L3_front_c1", "L3_front_c2"], 0.080)
    single, fused = _estimates(sim, fusion, [pipe])
    assert abs(single.min() - 0.080) < 0.008
    assert fused.min() < 0.080 - 0.015


# --- the option -------------------------------------------------------------------------------------------
def test_estimate_is_an_option_with_single_the_default():
    assert SimConfig().estimate == "single"
    assert Simulation(SimConfig(), obstacles=[]).controller.fusion is None
    assert Simulation(SimConfig(estimate="fusion"), obstacles=[]).controller.fusion is not None
    with pytest.raises(ConfigError, match="estimate"):
        Simulation(SimConfig(estimate="magic"), obstacles=[])


def test_fusion_reaches_the_filter(sim):
    """In the control step the filter sees the fused distance: a pipe between sensors 30 mm away is at d_min
    (where Eq. 13–14 stop the motion) with fusion, beyond 70 mm without."""
    nearest = {}
    for est in ("single", "fusion"):
        s = Simulation(SimConfig(skin=str(PUMA560_SKIN_GRID), estimate=est, noise_rms=0.0), obstacles=[])
        s.set_obstacles([pipe_facing_sensors(s.robot.kinematics(s.robot.home), s.skin, BETWEEN, 0.030, along="x")])
        out = s.step(np.zeros(6))
        nearest[est] = float(out.distance_estimate.min())
    assert nearest["single"] >= 0.070 and nearest["fusion"] <= 0.030


def test_scenario_key(tmp_path):
    text = "[scenario]\nname = \"f\"\n\n[control]\nestimate = \"fusion\"\n"
    path = tmp_path / "s.toml"
    path.write_text(text)
    assert load_scenario(path).config.estimate == "fusion"
    path.write_text(text.replace("fusion", "both"))
    with pytest.raises(ConfigError, match="control.estimate"):
        load_scenario(path)


def test_edge_pairs_only_for_the_fringing_field_model(sim):
    """The ideal range sensor overrides the readings: its edge layers would not match it, so none."""
    from whap_console.core.ideal_sensor import IdealRangeSensor
    from whap_console.core.sensor_physics import calibrate

    ideal = IdealRangeSensor()
    f = NeighbourFusion(sim.skin, ideal, calibrate(ideal, sim.skin.count))
    assert f.edge_pair_count == 0 and f.pair_count > 0
