"""The simulated WHAP sensor: the facts of the paper it must reproduce, calibration (Eq. 9), Fig. 3."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import examples

from whap_console.core.errors import ConfigError
from whap_console.core.obstacles import Obstacle, ObstacleArrays
from whap_console.core.sensor_physics import (
    Calibration,
    SensorPhysics,
    SensorPhysicsParams,
    calibrate,
    median_cost_us,
)
from whap_console.tools.reproduce_fig3 import knee_distance, linear_fit_r2, run_fig3

SIGMA = 0.003  # [V] the paper's 2–5 mV rms, default 3 mV
THREE_SIGMA = 3 * SIGMA
PHYS = SensorPhysics()
ONE_SENSOR = (np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))  # at the origin, facing +z


def change(physics, target, d, offset=0.0):
    """Drop of the reading from v_far [V] (positive = something is seen)."""
    return physics.v_far - physics.on_axis_reading(target, d, offset)


def one_reading(obstacles, physics=PHYS, position=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0)):
    return physics.noiseless_readings(np.array([position], float), np.array([normal], float),
                                      ObstacleArrays.pack(obstacles))[0]


def skin(m=49, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.4, 0.4, size=(m, 3))
    n = rng.normal(size=(m, 3))
    return p, n / np.linalg.norm(n, axis=1, keepdims=True)


# --- parameters -----------------------------------------------------------------------------------------


def test_defaults_are_documented_values():
    p = SensorPhysicsParams()
    assert p.noise_rms == SIGMA
    assert PHYS.v_far == p.v_bias
    assert 0 < p.full_scale <= p.v_bias


@pytest.mark.parametrize("field, value", [
    ("v_bias", 0.0), ("full_scale", -1.0), ("half_shield_distance", 0.0), ("decay_exponent", -2.0),
    ("footprint_halfwidth", 0.0), ("footprint_growth", -0.1), ("directivity_width", 0.0),
    ("rear_cutoff_length", 0.0), ("noise_rms", -0.001), ("noise_rms", float("nan")), ("v_bias", "2"),
])
def test_bad_params_raise_config_error_naming_the_field(field, value):
    with pytest.raises(ConfigError) as e:
        SensorPhysicsParams(**{field: value})
    assert field in str(e.value)


def test_full_scale_above_bias_is_rejected():
    with pytest.raises(ConfigError, match="full_scale"):
        SensorPhysicsParams(v_bias=1.0, full_scale=1.5)


def test_from_mapping():
    p = SensorPhysicsParams.from_mapping({"noise_rms": 0.005, "v_bias": 2.5}, file="scene.toml")
    assert p.noise_rms == 0.005 and p.v_bias == 2.5
    with pytest.raises(ConfigError, match="scene.toml: sensor_physics.nois_rms"):
        SensorPhysicsParams.from_mapping({"nois_rms": 0.005}, file="scene.toml")
    with pytest.raises(ConfigError, match="scene.toml: sensor_physics.noise_rms"):
        SensorPhysicsParams.from_mapping({"noise_rms": -1}, file="scene.toml")


# --- noise ------------------------------------------------------------------------------------------------


def test_noise_is_gaussian_with_the_configured_rms():
    p, n = skin(49)
    obs = ObstacleArrays.pack([Obstacle.sphere("s", [0, 0, 0], 0.2)])
    clean = PHYS.noiseless_readings(p, n, obs)
    rng = np.random.default_rng(42)
    e = np.concatenate([PHYS.readings(p, n, obs, rng) - clean for _ in range(600)])
    assert abs(e.mean()) < 3 * SIGMA / np.sqrt(e.size) * 2
    assert abs(e.std() / SIGMA - 1) < 0.02
    z = np.abs(e) / e.std()
    assert abs(np.mean(z < 1) - 0.6827) < 0.01
    assert abs(np.mean(z < 2) - 0.9545) < 0.006
    assert abs(np.mean(e ** 4) / e.var() ** 2 - 3.0) < 0.15  # Gaussian kurtosis


@pytest.mark.parametrize("rms", [0.002, 0.005])
def test_noise_rms_is_configurable(rms):
    p, n = skin(49)
    obs = ObstacleArrays.pack([])
    rng = np.random.default_rng(1)
    via_call = np.concatenate([PHYS.readings(p, n, obs, rng, noise_rms=rms) for _ in range(300)]) - PHYS.v_far
    assert abs(via_call.std() / rms - 1) < 0.03
    phys = SensorPhysics(SensorPhysicsParams(noise_rms=rms))
    via_params = np.concatenate([phys.readings(p, n, obs, rng) for _ in range(300)]) - phys.v_far
    assert abs(via_params.std() / rms - 1) < 0.03


def test_noise_is_reproducible_from_a_seed():
    p, n = skin(49)
    obs = ObstacleArrays.pack([Obstacle.box("b", [0.1, 0, 0], [0.2, 0.2, 0.2])])
    a = [PHYS.readings(p, n, obs, np.random.default_rng(7)) for _ in range(2)]
    np.testing.assert_array_equal(a[0], a[1])
    rng1, rng2 = np.random.default_rng(123), np.random.default_rng(123)
    seq1 = [PHYS.readings(p, n, obs, rng1) for _ in range(5)]
    seq2 = [PHYS.readings(p, n, obs, rng2) for _ in range(5)]
    np.testing.assert_array_equal(np.array(seq1), np.array(seq2))
    assert not np.array_equal(PHYS.readings(p, n, obs, np.random.default_rng(8)), a[0])


def test_no_rng_or_zero_rms_gives_noiseless_readings():
    p, n = skin(10)
    obs = ObstacleArrays.pack([Obstacle.sphere("s", [0, 0, 0], 0.1)])
    clean = PHYS.noiseless_readings(p, n, obs)
    np.testing.assert_array_equal(PHYS.readings(p, n, obs, None), clean)
    np.testing.assert_array_equal(PHYS.readings(p, n, obs, np.random.default_rng(0), noise_rms=0.0), clean)
    with pytest.raises(ConfigError, match="noise_rms"):
        PHYS.readings(p, n, obs, np.random.default_rng(0), noise_rms=-0.1)


# --- range, knee, linearity -------------------------------------------------------------------------------


def test_plate_range_is_about_330_mm():
    d = np.arange(0.005, 0.6, 0.005)
    ch = change(PHYS, "plate", d)
    seen = d[ch > THREE_SIGMA]
    assert 0.300 <= seen.max() <= 0.360
    assert abs(seen.max() - 0.330) <= 0.010
    assert np.all(ch[d <= 0.300] > THREE_SIGMA)  # seen all the way out to 300 mm
    assert np.all(ch[d > 0.360] <= THREE_SIGMA)  # and not beyond 360 mm
    assert np.all(np.diff(ch) < 0)  # farther -> weaker, everywhere


def test_pipe_range_is_shorter_than_the_plate_range():
    d = np.arange(0.005, 0.6, 0.005)
    pipe = d[change(PHYS, "pipe60", d) > THREE_SIGMA].max()
    plate = d[change(PHYS, "plate", d) > THREE_SIGMA].max()
    assert 0.1 < pipe < plate
    assert np.all(change(PHYS, "pipe60", d) < change(PHYS, "plate", d))


def test_knee_is_closer_than_30_mm_and_30_to_100_mm_is_linear():
    x = np.linspace(0.030, 0.100, 141)
    r2, slope, _ = linear_fit_r2(x, PHYS.on_axis_reading("pipe60", x))
    assert r2 >= 0.98
    assert slope > 0  # readings rise with distance (drop as the pipe approaches)
    knee = knee_distance(PHYS)
    assert 0.0 < knee < 0.030
    # below the knee the curve really is nonlinear: it departs from the 30–100 mm line
    _, a, b = linear_fit_r2(x, PHYS.on_axis_reading("pipe60", x))
    span = a * 0.070
    assert abs(PHYS.on_axis_reading("pipe60", 0.005) - (a * 0.005 + b)) > 0.05 * span


def test_readings_decrease_as_the_pipe_approaches():
    d = np.linspace(0.0, 0.4, 401)
    for off in (0.0, 0.025, 0.050):
        v = PHYS.on_axis_reading("pipe60", d, off)
        assert np.all(np.diff(v) > 0), off  # monotone: closer is never read as farther


# --- offsets and overlapping fields ----------------------------------------------------------------------


def test_off_centre_pipe_gives_a_weaker_response():
    d = np.arange(0.005, 0.3301, 0.005)
    c0, c25, c50 = (change(PHYS, "pipe60", d, off) for off in (0.0, 0.025, 0.050))
    assert np.all(c25 < c0)
    assert np.all(c50 < c25)
    assert np.all(c50 > 0)


def test_pipe_midway_between_two_sensors_50_mm_apart():
    """Both sensors see it with similar readings, like the "25 mm off centre" curve (§3)."""
    positions = np.array([[-0.025, 0.0, 0.0], [0.025, 0.0, 0.0]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    for gap in (0.01, 0.03, 0.05, 0.1, 0.2):
        pipe = Obstacle.cylinder("pipe", [0.0, 0.0, gap + 0.03], [0.0, 1.0, 0.0], radius=0.03, length=1.0)
        v = PHYS.noiseless_readings(positions, normals, ObstacleArrays.pack([pipe]))
        ch = PHYS.v_far - v
        assert np.all(ch > THREE_SIGMA)
        assert abs(ch[0] - ch[1]) <= 0.03 * ch.mean()
        ref = change(PHYS, "pipe60", gap, 0.025)
        assert abs(ch.mean() - ref) <= 0.03 * ref
        assert ch.mean() < change(PHYS, "pipe60", gap, 0.0)


def test_on_axis_reading_shapes_and_errors():
    assert np.shape(PHYS.on_axis_reading("plate", 0.05)) == ()
    assert PHYS.on_axis_reading("pipe60", np.zeros((2, 3)) + 0.05).shape == (2, 3)
    with pytest.raises(ConfigError, match="target"):
        PHYS.on_axis_reading("pipe80", 0.05)
    # the bench pipe equals an explicit 60 mm pipe in front of a sensor
    pipe = Obstacle.cylinder("p", [0.01, 0.0, 0.07 + 0.03], [0, 1, 0], radius=0.03, length=1.0)
    assert np.isclose(one_reading([pipe]), PHYS.on_axis_reading("pipe60", 0.07, 0.01))


# --- several obstacles --------------------------------------------------------------------------------------

_coord = st.floats(-0.5, 0.5, allow_nan=False)
_size = st.floats(0.01, 0.4, allow_nan=False)
_axis = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda a: np.linalg.norm(a) > 0.1)


@st.composite
def obstacles(draw):
    kind = draw(st.sampled_from(["sphere", "cylinder", "box", "plate"]))
    pos = [draw(_coord) for _ in range(3)]
    axis = draw(_axis)
    if kind == "sphere":
        return Obstacle.sphere("s", pos, draw(_size))
    if kind == "cylinder":
        return Obstacle.cylinder("c", pos, axis, draw(_size) * 0.5, draw(_size) * 3)
    if kind == "box":
        from whap_console.core.obstacles import rotation_with_z_along
        return Obstacle.box("b", pos, [draw(_size) for _ in range(3)], rotation_with_z_along(axis))
    return Obstacle.plate("p", pos, axis, draw(_size) * 3, draw(_size) * 3, 0.005)


@settings(max_examples=examples(150), deadline=None)
@given(base=st.lists(obstacles(), min_size=0, max_size=4), extra=obstacles(), seed=st.integers(0, 1000))
def test_adding_an_obstacle_never_makes_anything_look_farther(base, extra, seed):
    p, n = skin(49, seed)
    before = PHYS.noiseless_readings(p, n, ObstacleArrays.pack(base))
    after = PHYS.noiseless_readings(p, n, ObstacleArrays.pack(base + [extra]))
    assert np.all(np.isfinite(after))
    assert np.all(after <= before + 1e-12)
    assert np.all(after >= PHYS.v_far - PHYS.params.full_scale - 1e-12)
    cal = calibrate(PHYS, 49)
    assert np.all(cal.distance_estimate(after) <= cal.distance_estimate(before) + 1e-9)


def test_combination_rule_is_one_minus_product():
    p, n = skin(20, 3)
    obs = [Obstacle.sphere("s", [0, 0, 0], 0.15), Obstacle.box("b", [0.2, 0.1, 0], [0.1, 0.3, 0.2])]
    s = PHYS.shielding(p, n, ObstacleArrays.pack(obs))
    assert s.shape == (2, 20) and np.all((s >= 0) & (s <= 1))
    v = PHYS.noiseless_readings(p, n, ObstacleArrays.pack(obs))
    np.testing.assert_allclose(v, PHYS.v_far - PHYS.params.full_scale * (1 - (1 - s[0]) * (1 - s[1])))


def test_vectorised_over_sensors_equals_one_at_a_time():
    p, n = skin(30, 5)
    obs = ObstacleArrays.pack([Obstacle.sphere("s", [0, 0, 0], 0.1),
                               Obstacle.cylinder("c", [0.1, 0.2, 0], [1, 1, 0], 0.03, 0.8),
                               Obstacle.plate("p", [0, 0, -0.45], [0, 0, 1], 2.0, 2.0)])
    v = PHYS.noiseless_readings(p, n, obs)
    one = [PHYS.noiseless_readings(p[i:i + 1], n[i:i + 1], obs)[0] for i in range(30)]
    np.testing.assert_allclose(v, one, rtol=0, atol=1e-12)


def test_no_obstacles_reads_v_far():
    p, n = skin(7)
    np.testing.assert_array_equal(PHYS.noiseless_readings(p, n, ObstacleArrays.pack([])), PHYS.v_far)


# --- every kind, in front and behind ------------------------------------------------------------------------

def _kinds_at(z_near_surface, front=True):
    """One obstacle of each kind whose nearest surface is at height ``z`` on the sensor axis."""
    s = 1.0 if front else -1.0
    z = z_near_surface
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.4), -np.sin(0.4)], [0.0, np.sin(0.4), np.cos(0.4)]])
    return {
        "sphere": Obstacle.sphere("s", [0, 0, s * (z + 0.05)], 0.05),
        "cylinder": Obstacle.cylinder("c", [0, 0, s * (z + 0.03)], [1, 1, 0], 0.03, 0.8),  # parallel to plane
        "cylinder_end_on": Obstacle.cylinder("c", [0, 0, s * (z + 0.2)], [0, 0, 1], 0.04, 0.4),
        "cylinder_oblique": Obstacle.cylinder("c", [0, 0, s * (z + 0.03 * np.sqrt(2))], [1, 0, 1], 0.03, 0.12),
        "box": Obstacle.box("b", [0, 0, s * (z + 0.05)], [0.15, 0.2, 0.1]),
        "tilted_box": Obstacle.box("b", [0, 0, s * (z + 0.09)], [0.15, 0.2, 0.1], tilt),
        "plate": Obstacle.plate("p", [0, 0, s * (z + 0.0025)], [0, 0, 1], 1.0, 1.0, 0.005),
    }


@pytest.mark.parametrize("name", list(_kinds_at(0.05)))
def test_every_kind_is_seen_in_front_and_not_behind(name):
    front = [PHYS.v_far - one_reading([_kinds_at(z)[name]]) for z in (0.02, 0.05, 0.1)]
    assert front[0] > front[1] > front[2] > THREE_SIGMA
    behind = PHYS.v_far - one_reading([_kinds_at(0.05, front=False)[name]])
    assert 0.0 <= behind < 0.001  # (almost) no change: < 1 mV, well inside the noise
    assert behind < 0.01 * front[1]


def test_any_cylinder_orientation_works():
    rng = np.random.default_rng(0)
    for _ in range(50):
        axis = rng.normal(size=3)
        pipe = Obstacle.cylinder("c", [0, 0, 0.1], axis, 0.03, 0.8)
        v = one_reading([pipe])
        assert np.isfinite(v) and PHYS.v_far - v > THREE_SIGMA


def test_sphere_size_and_box_size_matter():
    small, large = (PHYS.v_far - one_reading([Obstacle.sphere("s", [0, 0, 0.05 + r], r)]) for r in (0.01, 0.1))
    assert small < large
    narrow, wide = (PHYS.v_far - one_reading([Obstacle.box("b", [0, 0, 0.1], [w, w, 0.1])]) for w in (0.02, 0.5))
    assert narrow < wide


def test_contact_and_penetration_give_finite_saturated_readings():
    for z_centre in (0.05, 0.03, 0.0, -0.02):  # touching, centre at the sensor, inside
        for o in (Obstacle.sphere("s", [0, 0, z_centre], 0.05), Obstacle.box("b", [0, 0, z_centre], [0.1] * 3),
                  Obstacle.cylinder("c", [0, 0, z_centre], [0, 1, 0], 0.05, 0.5),
                  Obstacle.plate("p", [0, 0, z_centre - 0.0499], [0, 0, 1], 1.0, 1.0, 0.005)):
            v = one_reading([o])
            assert np.isfinite(v)
            assert v >= PHYS.v_far - PHYS.params.full_scale
    touching = one_reading([Obstacle.sphere("s", [0, 0, 0.05], 0.05)])
    near = one_reading([Obstacle.sphere("s", [0, 0, 0.051], 0.05)])
    assert touching <= near
    # exactly on a flat face (|d| = 0: the view falls back to the face normal) and just off it
    for make_obstacle in (lambda z: Obstacle.plate("p", [0, 0, z + 0.0025], [0, 0, 1], 1.0, 1.0, 0.005),
                          lambda z: Obstacle.box("b", [0, 0, z + 0.1], [0.3, 0.3, 0.2]),
                          lambda z: Obstacle.cylinder("c", [0, 0, z + 0.2], [0, 0, 1], 0.04, 0.4)):
        on_face = one_reading([make_obstacle(0.0)])
        off_face = one_reading([make_obstacle(1e-6)])
        assert np.isfinite(on_face) and abs(on_face - off_face) < 5e-4  # near field: ~0.13 V/mm at contact
        assert on_face <= one_reading([make_obstacle(0.001)])


# --- calibration (Eq. 9) ------------------------------------------------------------------------------------


def test_calibration_breakpoints_and_inverse():
    cal = calibrate(PHYS, 49)
    assert cal.c_min.shape == cal.c_max.shape == (49,)
    assert np.all(cal.c_max > cal.c_min)  # readings drop as the obstacle approaches
    np.testing.assert_allclose(cal.c_max, PHYS.on_axis_reading("pipe60", 0.100))
    np.testing.assert_allclose(cal.c_min, PHYS.on_axis_reading("pipe60", 0.030))
    np.testing.assert_allclose(cal.distance_estimate(cal.c_max), 0.100, atol=1e-12)
    np.testing.assert_allclose(cal.distance_estimate(cal.c_min), 0.030, atol=1e-12)
    est = cal.distance_estimate(np.full(49, PHYS.on_axis_reading("pipe60", 0.065)))
    assert np.all(np.abs(est - 0.065) < 0.004)
    # e_c = c_max - c >= 0 when nearer than d_max
    assert np.all(cal.c_max - PHYS.on_axis_reading("pipe60", 0.08) > 0)


def test_distance_estimate_extrapolates_and_clips():
    cal = calibrate(PHYS, 3)
    slope = (cal.c_max[0] - cal.c_min[0]) / (cal.d_max - cal.d_min)
    above = cal.c_max + 0.05 * slope  # 50 mm beyond d_max on the same line
    np.testing.assert_allclose(cal.distance_estimate(above), 0.150, atol=1e-12)
    assert np.all(cal.distance_estimate(np.full(3, PHYS.v_far)) > cal.d_max)
    assert np.all(cal.distance_estimate(np.full(3, 1e6)) == cal.d_far)
    assert np.all(cal.distance_estimate(np.full(3, -1e6)) == 0.0)
    assert np.all(cal.distance_estimate(np.full(3, PHYS.v_far - PHYS.params.full_scale)) >= 0.0)


def test_calibration_validation():
    with pytest.raises(ConfigError, match="c_max"):
        Calibration(np.array([1.0]), np.array([0.5]), 0.03, 0.1)
    with pytest.raises(ConfigError, match="d_max"):
        Calibration(np.array([0.5]), np.array([1.0]), 0.1, 0.03)
    with pytest.raises(ConfigError, match="c_min"):
        Calibration(np.array([0.5, 0.6]), np.array([1.0]), 0.03, 0.1)
    with pytest.raises(ConfigError, match="d_max"):
        calibrate(PHYS, 4, d_min=0.1, d_max=0.1)
    with pytest.raises(ConfigError, match="calibration.m"):
        calibrate(PHYS, -1)
    cal = calibrate(PHYS, 2)
    with pytest.raises(ValueError):
        cal.c_max[0] = 0.0  # read-only


# --- Fig. 3 -------------------------------------------------------------------------------------------------


def test_run_fig3_writes_csv_png_and_summary(tmp_path):
    messages = []
    summary = run_fig3(tmp_path / "out", progress=messages.append)
    out = tmp_path / "out"
    assert messages and any("fig3.csv" in m for m in messages)

    with (out / "fig3.csv").open() as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = list(reader)
    assert header == ["target", "offset_mm", "distance_mm", "reading_v"]
    keys = {(r[0], int(r[1])) for r in rows}
    assert keys == {("pipe60", 0), ("pipe60", 25), ("pipe60", 50), ("plate", 0)}
    assert len(rows) == 4 * 80
    dists = sorted({int(r[2]) for r in rows})
    assert dists == list(range(5, 401, 5))
    for r in rows[:3]:
        assert np.isclose(float(r[3]), PHYS.on_axis_reading(r[0], int(r[2]) / 1000, int(r[1]) / 1000), atol=1e-6)

    on_disk = json.loads((out / "fig3_summary.json").read_text())
    assert on_disk == summary
    for key in ("plate_range_mm", "pipe_range_mm", "linear_fit_r2_30_100mm", "noise_rms_v", "knee_mm"):
        assert key in summary
    assert 300 <= summary["plate_range_mm"] <= 360
    assert summary["pipe_range_mm"] < summary["plate_range_mm"]
    assert summary["linear_fit_r2_30_100mm"] >= 0.98
    assert summary["noise_rms_v"] == SIGMA
    assert 0 < summary["knee_mm"] < 30

    png = (out / "fig3.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(png) > 20_000


def test_run_fig3_with_other_physics_and_silent(tmp_path):
    phys = SensorPhysics(SensorPhysicsParams(noise_rms=0.005))
    summary = run_fig3(tmp_path, physics=phys, progress=None)
    assert summary["noise_rms_v"] == 0.005
    assert summary["plate_range_mm"] <= 330  # a larger 3σ threshold shortens the range


# --- cost helper, layering -----------------------------------------------------------------------------------


def test_median_cost_us_runs():
    p, n = skin(49)
    obs = ObstacleArrays.pack([Obstacle.sphere("s", [0, 0, 0.5], 0.1)])
    assert median_cost_us(PHYS, p, n, obs, repeats=20) > 0.0


def test_core_modules_do_not_import_viser():
    code = ("import sys, whap_console.core.sensor_physics, whap_console.tools.reproduce_fig3; "
            "assert 'viser' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
