"""The WHAP filter (Eq. 6–14) against the paper's claims (§4), many as property tests."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from support import examples

from whap_console.core.errors import WhapError
from whap_console.core.whap_filter import (
    WhapFilterInputError,
    filter_gain,
    whap_filter_eq8,
    whap_filter_eq14,
)

FILTERS = [whap_filter_eq14, whap_filter_eq8]
SETTINGS = settings(max_examples=examples(150), deadline=None)

C_MAX, C_MIN = 5.0, 2.0  # [V]: reading at d_max and at d_min


# ---------------------------------------------------------------- strategies

finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
entry = st.one_of(st.just(0.0), finite)


@st.composite
def problems(draw, m_max: int = 8, n_max: int = 7, m_min: int = 1):
    """Random (J (m,n), readings (m,), c_max, c_min, qd_ref (n,))."""
    m = draw(st.integers(m_min, m_max))
    n = draw(st.integers(1, n_max))
    J = draw(hnp.arrays(float, (m, n), elements=entry))
    c_min = draw(hnp.arrays(float, (m,), elements=st.floats(0.0, 3.0)))
    span = draw(hnp.arrays(float, (m,), elements=st.floats(0.1, 5.0)))
    c_max = c_min + span
    # readings from well below c_min to well above c_max
    frac = draw(hnp.arrays(float, (m,), elements=st.floats(-0.5, 1.5)))
    readings = c_min + frac * span
    qd = draw(hnp.arrays(float, (n,), elements=entry))
    return J, readings, c_max, c_min, qd


def single(reading, qd, a=0.7):
    """One joint, one sensor whose row is ``[a]`` (a > 0: + joint motion moves the sensor toward)."""
    return np.array([[a]]), np.array([reading]), np.array([C_MAX]), np.array([C_MIN]), np.array([qd])


# ---------------------------------------------------------------- boundary conditions (§4)


@pytest.mark.parametrize("f", FILTERS)
@SETTINGS
@given(p=problems())
def test_no_obstacle_passes_command_through_exactly(f, p):
    J, _, c_max, c_min, qd = p
    readings = c_max + np.abs(J[:, 0])  # every reading at or beyond c_max
    r = f(J, readings, c_max, c_min, qd)
    np.testing.assert_array_equal(r.qd_filtered, qd)
    np.testing.assert_array_equal(r.gain_pos, 1.0)
    np.testing.assert_array_equal(r.gain_neg, 1.0)
    assert np.all(r.e_c == 0.0)
    np.testing.assert_array_equal(r.active_sensor_pos, -1)
    np.testing.assert_array_equal(r.active_sensor_neg, -1)


@pytest.mark.parametrize("f", FILTERS)
@SETTINGS
@given(p=problems())
def test_zero_command_gives_zero_output_no_repulsion(f, p):
    J, readings, c_max, c_min, qd = p
    r = f(J, readings, c_max, c_min, np.zeros_like(qd))
    np.testing.assert_array_equal(r.qd_filtered, 0.0)


@pytest.mark.parametrize("f", FILTERS)
@pytest.mark.parametrize("reading", [C_MIN, C_MIN - 0.5, C_MIN - 10.0])
def test_at_or_inside_d_min_toward_is_stopped_away_is_free(f, reading):
    toward = f(*single(reading, 0.8))
    assert toward.qd_filtered[0] == 0.0
    assert toward.gain_pos[0] == 0.0
    assert toward.active_sensor_pos[0] == 0
    away = f(*single(reading, -0.8))
    assert away.qd_filtered[0] == -0.8
    assert away.gain_neg[0] == 1.0
    # the same with the sensor facing the other way (row -a)
    J, c, cmax, cmin, _ = single(reading, 0.0)
    assert f(-J, c, cmax, cmin, np.array([-0.8])).qd_filtered[0] == 0.0
    assert f(-J, c, cmax, cmin, np.array([0.8])).qd_filtered[0] == 0.8


@pytest.mark.parametrize("f", FILTERS)
@given(
    frac=st.floats(0.0, 1.0),
    qd=st.floats(0.01, 3.0),
    a=st.floats(0.01, 3.0),
    sign=st.sampled_from([1.0, -1.0]),
)
@SETTINGS
def test_linear_slowdown_between_c_max_and_c_min(f, frac, qd, a, sign):
    """Eq. 6/10: gain = (c − c_min)/(c_max − c_min) for motion toward, for one joint and one sensor."""
    # (speeds within 1e-12·|q̇_r| of a stop are snapped to an exact stop, hence abs=1e-11)
    reading = C_MIN + frac * (C_MAX - C_MIN)
    J, c, cmax, cmin, q = single(reading, sign * qd, a=sign * a)  # always moving toward
    r = f(J, c, cmax, cmin, q)
    assert r.qd_filtered[0] == pytest.approx(sign * qd * frac, rel=1e-9, abs=1e-11)
    assert filter_gain(r)[0] == pytest.approx(frac, rel=1e-9, abs=1e-11)
    assert (r.gain_pos if sign > 0 else r.gain_neg)[0] == pytest.approx(frac, rel=1e-9, abs=1e-11)
    assert (r.gain_neg if sign > 0 else r.gain_pos)[0] == 1.0


def test_gain_curve_matches_fig6b_shape():
    """The filter value as the obstacle approaches: 1 beyond d_max, linear, 0 at and inside d_min."""
    readings = np.linspace(C_MAX + 1.0, C_MIN - 1.0, 41)
    gains = np.array([filter_gain(whap_filter_eq14(*single(c, 0.5)))[0] for c in readings])
    expected = np.clip((readings - C_MIN) / (C_MAX - C_MIN), 0.0, 1.0)
    np.testing.assert_allclose(gains, expected, atol=1e-12)
    assert np.all(np.diff(gains) <= 0.0)


def test_hand_computed_eq14_example():
    J = np.array([[1.0, 0.5], [0.0, -2.0]])
    c = np.array([3.5, 2.0])  # sensor 0 halfway, sensor 1 at d_min
    qd = np.array([0.4, -0.2])
    r = whap_filter_eq14(J, c, np.full(2, C_MAX), np.full(2, C_MIN), qd)
    # ż_r = [0.4 - 0.1, 0.4] = [0.3, 0.4]; K = ż_r / 3; e_c = [1.5, 3]; K e_c = [0.15, 0.4]
    np.testing.assert_allclose(r.zd_ref, [0.3, 0.4])
    np.testing.assert_allclose(r.k_diag, [0.1, 0.4 / 3])
    np.testing.assert_allclose(r.e_c, [1.5, 3.0])
    # joint 0: e_pos = 0.15/1; joint 1: e_pos = 0.15/0.5 = 0.3, e_neg = -0.4/-2 = 0.2
    np.testing.assert_allclose(r.e_q_pos, [0.15, 0.3])
    np.testing.assert_allclose(r.e_q_neg, [0.0, 0.2])
    np.testing.assert_allclose(r.qd_filtered, [0.25, 0.0])
    np.testing.assert_array_equal(r.active_sensor_pos, [0, 0])
    np.testing.assert_array_equal(r.active_sensor_neg, [-1, 1])
    np.testing.assert_allclose(r.gain_pos, [0.625, 1.0])
    np.testing.assert_allclose(r.gain_neg, [1.0, 0.0])
    np.testing.assert_allclose(filter_gain(r), [0.625, 0.0])


def test_hand_computed_eq8_example():
    J = np.array([[1.0, 0.5], [0.0, -2.0]])
    c = np.array([3.5, 2.0])
    qd = np.array([0.4, -0.2])
    r = whap_filter_eq8(J, c, np.full(2, C_MAX), np.full(2, C_MIN), qd)
    # ż_f = [0.3 * 0.5, 0.4 * 0] = [0.15, 0]; w = [2, 1]
    np.testing.assert_allclose(r.zd_filtered, [0.15, 0.0])
    np.testing.assert_allclose(r.qd_upper, [0.075, 0.15])
    np.testing.assert_allclose(r.qd_lower, [-np.inf, 0.0])
    np.testing.assert_allclose(r.qd_filtered, [0.075, 0.0])
    np.testing.assert_array_equal(r.active_sensor_pos, [0, 0])
    np.testing.assert_array_equal(r.active_sensor_neg, [-1, 1])


# ---------------------------------------------------------------- multiple obstacles


@pytest.mark.parametrize("f", FILTERS)
@given(c0=st.floats(C_MIN - 1.0, C_MAX - 0.3), c1=st.floats(C_MIN - 1.0, C_MAX - 0.3), qd=st.floats(0.05, 2.0))
@SETTINGS
def test_obstacles_on_opposite_sides_do_not_cancel(f, c0, c1, qd):
    """Two sensors facing opposite ways, both seeing an obstacle: motion toward *either* is reduced
    (a least-squares repulsion would cancel the two and leave the command untouched, §4)."""
    J = np.array([[0.6, 0.0], [-0.6, 0.0]])
    c = np.array([c0, c1])
    cmax, cmin = np.full(2, C_MAX), np.full(2, C_MIN)
    plus = f(J, c, cmax, cmin, np.array([qd, 0.0]))
    minus = f(J, c, cmax, cmin, np.array([-qd, 0.0]))
    assert plus.qd_filtered[0] < qd
    assert minus.qd_filtered[0] > -qd
    g0 = np.clip((c0 - C_MIN) / (C_MAX - C_MIN), 0, 1)
    g1 = np.clip((c1 - C_MIN) / (C_MAX - C_MIN), 0, 1)
    assert plus.qd_filtered[0] == pytest.approx(qd * g0, abs=1e-12)
    assert minus.qd_filtered[0] == pytest.approx(-qd * g1, abs=1e-12)


@pytest.mark.parametrize("f", FILTERS)
def test_unrelated_joint_is_unrestricted(f):
    """Only joints that move a sensor toward its obstacle are limited (unconstrained elsewhere, §4)."""
    J = np.array([[0.8, 0.0, 0.0]])
    r = f(J, np.array([C_MIN]), np.array([C_MAX]), np.array([C_MIN]), np.array([0.5, 0.3, -0.4]))
    np.testing.assert_allclose(r.qd_filtered, [0.0, 0.3, -0.4])


# ---------------------------------------------------------------- general properties


@pytest.mark.parametrize("f", FILTERS)
@SETTINGS
@given(p=problems())
def test_only_shrinks_never_flips(f, p):
    J, readings, c_max, c_min, qd = p
    r = f(J, readings, c_max, c_min, qd)
    qf = r.qd_filtered
    assert qf.shape == qd.shape and np.all(np.isfinite(qf))
    assert np.all(np.abs(qf) <= np.abs(qd))
    assert np.all(qf * qd >= 0.0)
    for g in (r.gain_pos, r.gain_neg, filter_gain(r)):
        assert np.all((g >= 0.0) & (g <= 1.0))
    assert np.all(r.e_q_pos >= 0.0) and np.all(r.e_q_neg >= 0.0)
    assert np.all(r.k_diag >= 0.0) and np.all(r.e_c >= 0.0) and np.all(r.e_c <= c_max - c_min + 1e-12)
    # gain in the commanded direction reproduces q̇_f
    moving = qd != 0.0
    np.testing.assert_allclose(filter_gain(r)[moving] * qd[moving], qf[moving], rtol=1e-9, atol=1e-12)
    assert np.all((r.active_sensor_pos >= -1) & (r.active_sensor_pos < J.shape[0]))


@pytest.mark.parametrize("f", FILTERS)
@SETTINGS
@given(p=problems(), drop=st.data())
def test_monotone_in_proximity(f, p, drop):
    """Lowering any reading (obstacle closer) never increases any |q̇_f,j|."""
    J, readings, c_max, c_min, qd = p
    m = J.shape[0]
    lower = drop.draw(hnp.arrays(float, (m,), elements=st.floats(0.0, 3.0)))
    before = f(J, readings, c_max, c_min, qd).qd_filtered
    after = f(J, readings - lower, c_max, c_min, qd).qd_filtered
    assert np.all(np.abs(after) <= np.abs(before) + 1e-12)


@pytest.mark.parametrize("f", FILTERS)
@SETTINGS
@given(p=problems(), mask=st.data())
def test_invalid_rows_are_ignored_even_if_nan(f, p, mask):
    J, readings, c_max, c_min, qd = p
    m = J.shape[0]
    valid = mask.draw(hnp.arrays(bool, (m,)))
    J2, c2, cmax2, cmin2 = J.copy(), readings.copy(), c_max.copy(), c_min.copy()
    for a in (c2, cmax2, cmin2):
        a[~valid] = np.nan
    J2[~valid] = np.nan
    r = f(J2, c2, cmax2, cmin2, qd, valid)
    ref = f(J[valid], readings[valid], c_max[valid], c_min[valid], qd)
    np.testing.assert_allclose(r.qd_filtered, ref.qd_filtered, rtol=1e-12, atol=1e-15)  # BLAS order: ulps
    for field in ("e_c", "k_diag", "zd_ref", "zd_filtered"):
        assert np.all(np.isfinite(getattr(r, field)))
    assert np.all(r.e_c[~valid] == 0.0)


@pytest.mark.parametrize("f", FILTERS)
def test_non_finite_reading_of_a_valid_sensor_is_fail_safe(f):
    r = f(*single(np.nan, 0.8))
    assert r.qd_filtered[0] == 0.0
    assert f(*single(np.nan, -0.8)).qd_filtered[0] == -0.8


@pytest.mark.parametrize("f", FILTERS)
def test_tiny_jacobian_entries_count_as_zero(f):
    J = np.array([[1e-12]])
    r = f(J, np.array([C_MIN]), np.array([C_MAX]), np.array([C_MIN]), np.array([0.5]))
    assert r.qd_filtered[0] == 0.5


@pytest.mark.parametrize("f", FILTERS)
def test_no_sensors(f):
    r = f(np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0), np.array([0.1, -0.2, 0.0]))
    np.testing.assert_array_equal(r.qd_filtered, [0.1, -0.2, 0.0])
    np.testing.assert_array_equal(r.active_sensor_pos, -1)


@pytest.mark.parametrize("f", FILTERS)
def test_misuse_raises_whap_error(f):
    J = np.ones((2, 3))
    good = dict(readings=np.full(2, 3.0), c_max=np.full(2, C_MAX), c_min=np.full(2, C_MIN), qd_ref=np.zeros(3))
    with pytest.raises(WhapFilterInputError):
        f(J, **{**good, "qd_ref": np.zeros(2)})
    with pytest.raises(WhapFilterInputError):
        f(J, **{**good, "readings": np.zeros(3)})
    with pytest.raises(WhapFilterInputError):
        f(np.ones(3), **good)
    with pytest.raises(WhapError):
        f(J, **{**good, "c_min": np.full(2, C_MAX)})  # c_max <= c_min
    with pytest.raises(WhapError):
        f(J, **good, valid=np.ones(3, bool))


# ---------------------------------------------------------------- Eq. 7: ż_f ≥ J q̇_f


@SETTINGS
@given(p=problems())
def test_eq8_satisfies_eq7_for_every_sensor_within_d_max(p):
    J, readings, c_max, c_min, qd = p
    r = whap_filter_eq8(J, readings, c_max, c_min, qd)
    active = readings < c_max
    Jz = np.where(np.abs(J) >= 1e-9, J, 0.0)
    zf_achieved = Jz @ r.qd_filtered
    assert np.all(zf_achieved[active] <= r.zd_filtered[active] + 1e-9)
    # and for approaching rows ż_f is Eq. 10 exactly
    g = np.clip((readings - c_min) / (c_max - c_min), 0.0, 1.0)
    appr = active & (r.zd_ref > 0)
    np.testing.assert_allclose(r.zd_filtered[appr], r.zd_ref[appr] * g[appr], rtol=1e-12, atol=1e-12)


@SETTINGS
@given(p=problems(m_max=1))
def test_eq14_satisfies_eq7_for_a_single_sensor(p):
    J, readings, c_max, c_min, qd = p
    r = whap_filter_eq14(J, readings, c_max, c_min, qd)
    zd_f = r.zd_ref * np.clip((readings - c_min) / (c_max - c_min), 0.0, 1.0)  # Eq. 10 with the sign of ż_r
    Jz = np.where(np.abs(J) >= 1e-9, J, 0.0)
    assert np.all(Jz @ r.qd_filtered <= zd_f + 1e-9)


def test_eq14_can_violate_eq7_with_two_sensors_but_eq8_does_not():
    """Joint 2 moves sensor 0 away but sensor 1 (at d_min) toward; Eq. 14 stops joint 2, which removes
    the part of the motion that kept sensor 0's approach below its Eq. 10 bound. Documented limitation."""
    J = np.array([[1.0, 1.0], [0.0, -1.0]])
    c = np.array([0.5 * (C_MAX + C_MIN), C_MIN])
    cmax, cmin = np.full(2, C_MAX), np.full(2, C_MIN)
    qd = np.array([2.0, -1.0])
    r14 = whap_filter_eq14(J, c, cmax, cmin, qd)
    np.testing.assert_allclose(r14.qd_filtered, [1.5, 0.0])
    np.testing.assert_allclose(r14.zd_filtered, [0.5, 0.0])
    assert (J @ r14.qd_filtered)[0] > r14.zd_filtered[0]  # 1.5 > 0.5: Eq. 7 violated
    r8 = whap_filter_eq8(J, c, cmax, cmin, qd)
    np.testing.assert_allclose(r8.qd_filtered, [0.25, 0.0])
    assert np.all(J @ r8.qd_filtered <= r8.zd_filtered + 1e-12)


# ---------------------------------------------------------------- Eq. 8 vs Eq. 14


@SETTINGS
@given(p=problems(m_max=1, n_max=1))
def test_eq8_equals_eq14_for_one_sensor_one_joint(p):
    J, readings, c_max, c_min, qd = p
    a = whap_filter_eq8(J, readings, c_max, c_min, qd).qd_filtered
    b = whap_filter_eq14(J, readings, c_max, c_min, qd).qd_filtered
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


@SETTINGS
@given(p=problems(m_max=1))
def test_eq8_at_least_as_conservative_as_eq14_for_one_sensor_whose_row_has_one_entry(p):
    """With w_i = 1 (one joint moves the sensor) Eq. 8 and Eq. 14 coincide on that joint; the others are
    untouched by both."""
    J, readings, c_max, c_min, qd = p
    J = J.copy()
    keep = np.argmax(np.abs(J[0]))
    J[0, np.arange(J.shape[1]) != keep] = 0.0
    a = whap_filter_eq8(J, readings, c_max, c_min, qd).qd_filtered
    b = whap_filter_eq14(J, readings, c_max, c_min, qd).qd_filtered
    assert np.all(np.abs(a) <= np.abs(b) + 1e-11)  # Eq. 14 snaps speeds within 1e-12·|q̇_r| of a stop
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-11)


def test_neither_eq8_nor_eq14_dominates_in_general():
    """One sensor, several joints: neither solution is uniformly more conservative (see module doc)."""
    cmax, cmin = np.array([C_MAX]), np.array([C_MIN])
    mid = np.array([0.5 * (C_MAX + C_MIN)])
    # five joints each contributing 0.1 m/s toward: Eq. 14 asks each to remove the whole excess -> stops all
    J = np.ones((1, 5))
    qd = np.full(5, 0.1)
    a8 = whap_filter_eq8(J, mid, cmax, cmin, qd).qd_filtered
    a14 = whap_filter_eq14(J, mid, cmax, cmin, qd).qd_filtered
    np.testing.assert_allclose(a14, 0.0)
    np.testing.assert_allclose(a8, 0.05)  # shares ż_f = 0.25 evenly: exactly the Eq. 10 bound
    # one dominant joint and one small one: Eq. 8 is tighter on the dominant joint
    J = np.array([[1.0, 1.0]])
    qd = np.array([1.0, 0.1])
    b8 = whap_filter_eq8(J, mid, cmax, cmin, qd).qd_filtered
    b14 = whap_filter_eq14(J, mid, cmax, cmin, qd).qd_filtered
    np.testing.assert_allclose(b8, [0.275, 0.1])
    np.testing.assert_allclose(b14, [0.45, 0.0])
