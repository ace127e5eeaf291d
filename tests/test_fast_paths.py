"""The trusted hot paths give what the checked paths give, on random inputs (hypothesis).

* the WHAP filter's ``check=False`` and ``_prepare_fast`` against its general, validating preparation;
* the differential IK's ``check=False`` against ``check=True``; its direct-LAPACK SVD against numpy's;
* the sensor model's integer-power shortcut against ``np.power``;
* the skin's contiguous-slice indexing against index arrays (a permuted skin);
* the controller's all-valid marker against an explicit all-true mask.
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from support import examples

from whap_console.core import whap_filter as wf
from whap_console.core.control_step import Controller
from whap_console.core.differential_ik import _svd, reference_joint_velocity
from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_physics import SensorPhysics, _power, calibrate
from whap_console.core.sensor_skin import SensorSkin, load_skin

SETTINGS = settings(max_examples=examples(120), deadline=None)
ROBOT = RobotModel.puma560()
SKIN = load_skin()

finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
entry = st.one_of(st.just(0.0), st.just(1e-13), finite)  # exact zeros and sub-eps entries matter


@st.composite
def filter_problems(draw):
    m = draw(st.integers(1, 12))
    n = draw(st.integers(1, 7))
    J = draw(hnp.arrays(float, (m, n), elements=entry))
    c_min = draw(hnp.arrays(float, m, elements=st.floats(0.5, 3.0)))
    span = draw(hnp.arrays(float, m, elements=st.floats(0.1, 3.0)))
    c_max = c_min + span
    readings = draw(hnp.arrays(float, m, elements=st.floats(0.0, 7.0)))
    if draw(st.booleans()):  # now and then a non-finite reading: the fast path must hand over
        readings[draw(st.integers(0, m - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    qd = draw(hnp.arrays(float, n, elements=finite))
    return J, readings, c_max, c_min, qd


def _general_eq14(J, c, c_max, c_min, qd):
    """Eq. 14 through the general, validating preparation only (the fast preparation disabled)."""
    fast = wf._prepare_fast
    wf._prepare_fast = lambda *a, **k: None
    try:
        return wf.whap_filter_eq14(J, c, c_max, c_min, qd)
    finally:
        wf._prepare_fast = fast


def _assert_same_result(a, b):
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if x is None or y is None:
            assert x is y, f.name
        elif np.asarray(x).dtype.kind in "iub":
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12, err_msg=f.name)


@SETTINGS
@given(filter_problems())
def test_whap_filter_fast_paths_equal_the_checked_path(p):
    J, c, c_max, c_min, qd = p
    reference = _general_eq14(J, c, c_max, c_min, qd)
    _assert_same_result(wf.whap_filter_eq14(J, c, c_max, c_min, qd, check=False), reference)
    _assert_same_result(wf.whap_filter_eq14(J, c, c_max, c_min, qd), reference)  # check=True, fast inside
    # an explicit all-true mask is the same as "all valid"
    _assert_same_result(wf.whap_filter_eq14(J, c, c_max, c_min, qd, np.ones(c.size, bool)), reference)


def test_the_general_path_really_is_taken():
    """The reference above is not the fast path in disguise: with it disabled the result carries ``g``."""
    J, c = np.eye(2), np.array([1.0, 4.0])
    fast = wf._prepare(J, c, np.full(2, 5.0), np.full(2, 2.0), np.ones(2), None, wf.JACOBIAN_EPS)
    general = wf._prepare(J, c, np.full(2, 5.0), np.full(2, 2.0), np.ones(2), None, wf.JACOBIAN_EPS, fast=False)
    assert fast.valid is None and fast.g is None
    assert general.valid is not None and general.g is not None


@st.composite
def ik_problems(draw):
    n = draw(st.integers(1, 8))
    J = draw(hnp.arrays(float, (6, n), elements=st.floats(-1.0, 1.0)))
    twist = draw(hnp.arrays(float, 6, elements=st.floats(-0.5, 0.5)))
    lo = draw(hnp.arrays(float, n, elements=st.floats(-3.0, 0.0)))
    hi = lo + draw(hnp.arrays(float, n, elements=st.floats(0.0, 6.0)))
    q = lo + (hi - lo) * draw(hnp.arrays(float, n, elements=st.floats(0.0, 1.0)))
    qd_max = draw(hnp.arrays(float, n, elements=st.floats(0.0, 5.0)))
    return J, twist, q, lo, hi, qd_max


@SETTINGS
@given(ik_problems(), st.sampled_from([0.001, 0.01, 0.1]))
def test_ik_unchecked_equals_checked(p, dt):
    J, twist, q, lo, hi, qd_max = p
    kw = dict(q=q, q_lower=lo, q_upper=hi, qd_max=qd_max, dt=dt)
    a = reference_joint_velocity(J, twist, check=False, **kw)
    b = reference_joint_velocity(J, twist, check=True, **kw)
    np.testing.assert_array_equal(a.qd, b.qd)
    np.testing.assert_array_equal(a.limited_joints, b.limited_joints)
    assert (a.damping, a.manipulability, a.scaled_by, a.near_singular) == (
        b.damping, b.manipulability, b.scaled_by, b.near_singular)


@SETTINGS
@given(hnp.arrays(float, st.tuples(st.integers(1, 7), st.integers(1, 9)), elements=st.floats(-2.0, 2.0)))
def test_direct_lapack_svd_equals_numpy(a):
    u, s, vt = _svd(a)
    s_ref = np.linalg.svd(a, compute_uv=False)
    np.testing.assert_allclose(s, s_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose((u * s) @ vt, a, rtol=1e-10, atol=1e-12)


@SETTINGS
@given(st.sampled_from([1.0, 2.0, 3.0, 4.0, 2.5]),
       hnp.arrays(float, st.integers(1, 20), elements=st.floats(0.0, 1e3)))
def test_integer_power_shortcut_equals_np_power(p, x):
    np.testing.assert_allclose(_power(p)(x), np.power(x, p), rtol=1e-14, atol=0.0)


@SETTINGS
@given(st.permutations(list(range(SKIN.count))),
       hnp.arrays(float, ROBOT.n, elements=st.floats(-1.0, 1.0)))
def test_skin_slice_indexing_equals_index_arrays(order, q):
    """The shipped skin's links are contiguous (slices); a permuted copy indexes with arrays."""
    order = np.array(order)
    permuted = SensorSkin([SKIN.names[i] for i in order], [SKIN.link_names[i] for i in order],
                          SKIN.position_in_link[order], SKIN.normal_in_link[order])
    kin = ROBOT.kinematics(np.clip(q, ROBOT.q_lower, ROBOT.q_upper))
    pos, nrm = SKIN.world_poses(kin)
    pos_p, nrm_p = permuted.world_poses(kin)
    np.testing.assert_array_equal(pos_p, pos[order])
    np.testing.assert_array_equal(nrm_p, nrm[order])


@pytest.fixture(scope="module")
def controller():
    return Controller(ROBOT, SKIN, calibrate(SensorPhysics(), SKIN.count), "whap")


@settings(max_examples=examples(60), deadline=None)
@given(hnp.arrays(float, ROBOT.n, elements=st.floats(-1.0, 1.0)),
       hnp.arrays(float, 6, elements=st.floats(-0.3, 0.3)),
       st.floats(0.0, 1.0))
def test_controller_all_valid_marker_equals_an_explicit_mask(controller, q, twist, depth):
    """``valid=None`` (the hot path's read-only all-true marker, check=False filter) against a fresh mask."""
    q = np.clip(q, ROBOT.q_lower, ROBOT.q_upper)
    cal = controller.calibration
    readings = cal.c_max - depth * (cal.c_max - cal.c_min) * np.linspace(0.0, 1.2, SKIN.count)
    a = controller.step(q, twist, readings)
    b = controller.step(q, twist, readings, np.ones(SKIN.count, bool))
    c = controller.step(q, twist, readings, kin=ROBOT.kinematics(q))  # a state handed in == computed inside
    for other in (b, c):
        np.testing.assert_allclose(a.qd_filtered, other.qd_filtered, rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(a.gain_pos, other.gain_pos)
        np.testing.assert_array_equal(a.gain_neg, other.gain_neg)
