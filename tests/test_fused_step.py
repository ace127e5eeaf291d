"""The fused compiled control step (``fast_kernels.control_step``, declared by ``whap`` and ``whap_hold``) against
the numpy reference, bit for bit.

The reference is the controller with every kernel switched off (``_kernels`` replaced by a numpy-only stand-in
in ``control_step``, ``whap_filter`` and ``differential_ik``): the readable implementation of Eq. 4, 9, 10–16.
Random cases cover configurations inside and at the joint limits, the named poses and near-singular ones
(wrist q5 ≈ 0, stretched elbow), both twist frames, readings beyond d_max, in the band and past d_min, partial
valid masks, fusion-corrected readings; each output field is compared with ``np.array_equal``.
"""

from __future__ import annotations

import types

import numpy as np
import pytest

from whap_console.core import control_step, differential_ik, fast_kernels, whap_filter
from whap_console.core.control_step import Controller, ControlOutput, FusedControlOutput
from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_physics import SensorPhysics, calibrate
from whap_console.core.sensor_skin import load_skin

pytestmark = pytest.mark.skipif(not fast_kernels.AVAILABLE, reason="numba not installed")

ROBOT = RobotModel.puma560()
SKIN = load_skin()
CAL = calibrate(SensorPhysics(), SKIN.count)
_NUMPY_ONLY = types.SimpleNamespace(AVAILABLE=False)
CASES = 250


@pytest.fixture
def numpy_reference(monkeypatch):
    def run(fn, *args, **kwargs):
        with monkeypatch.context() as mp:
            for module in (whap_filter, differential_ik, control_step):
                mp.setattr(module, "_kernels", _NUMPY_ONLY)
            return fn(*args, **kwargs)

    return run


def _poses(rng):
    named = [np.asarray(p, float) for p in ROBOT.named_poses.values()]
    q = named[int(rng.integers(len(named)))].copy() if rng.random() < 0.3 \
        else rng.uniform(ROBOT.q_lower, ROBOT.q_upper)
    r = rng.random()
    if r < 0.15:
        q[4] = rng.choice([0.0, 1e-4, -3e-3])  # wrist singular / near-singular
    elif r < 0.25:
        q[2] = -np.pi / 2 + rng.normal(scale=1e-3)  # elbow stretched
    elif r < 0.35:
        k = int(rng.integers(ROBOT.n))
        q[k] = ROBOT.q_lower[k] if rng.random() < 0.5 else ROBOT.q_upper[k]  # at a limit
    return np.clip(q, ROBOT.q_lower, ROBOT.q_upper)


def _case(rng):
    q = _poses(rng)
    twist = rng.normal(scale=[0.2, 0.2, 0.2, 0.5, 0.5, 0.5])
    twist[rng.random(6) < 0.3] = 0.0
    if rng.random() < 0.1:
        twist[:] = 0.0
    span = CAL.c_max - CAL.c_min
    depth = rng.uniform(-0.5, 1.3, SKIN.count)  # < 0 beyond d_max, 0..1 in the band, > 1 past d_min
    depth[rng.random(SKIN.count) < 0.6] = -1.0
    readings = CAL.c_max - depth * span
    valid = None
    u = rng.random()
    if u < 0.3:
        valid = rng.random(SKIN.count) > 0.2
    elif u < 0.5:
        valid = np.ones(SKIN.count, bool)
    return q, twist, readings, valid


def _assert_same(a, b):
    for f in ("qd_ref", "qd_filtered", "gain_pos", "gain_neg", "sensor_jacobian", "distance_estimate",
              "normal_in_world"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.shape == y.shape, f
        assert np.array_equal(x, y, equal_nan=True), f  # NaN: a NaN reading's estimate, in both
    for f in ("damping", "manipulability", "scaled_by", "near_singular"):
        assert getattr(a.ik, f) == getattr(b.ik, f), f
    assert np.array_equal(a.ik.qd, b.ik.qd, equal_nan=True)
    assert np.array_equal(a.ik.limited_joints, b.ik.limited_joints)
    assert a.ik.limited_joints.dtype == b.ik.limited_joints.dtype
    assert a.strategy_info.keys() == b.strategy_info.keys()
    for k, v in a.strategy_info.items():
        w = b.strategy_info[k]
        if isinstance(v, np.ndarray):
            assert v.dtype == w.dtype and np.array_equal(v, w, equal_nan=v.dtype.kind == "f"), k
        else:
            assert v == w, k


@pytest.mark.parametrize("products", ["loop", "blas"])
@pytest.mark.parametrize("strategy", ["whap", "whap_hold_no_edges"])  # whap_hold with its edge guard: generic
@pytest.mark.parametrize("frame", ["world", "tool"])
def test_fused_step_is_the_numpy_reference_bit_for_bit(numpy_reference, strategy, frame, products):
    """Eq. 15's products by the kernel's own loop (where this machine's BLAS sums in its order, checked once
    per process) or by BLAS itself: either way the reference's bits."""
    rng = np.random.default_rng(16 + len(strategy) + len(frame))
    fused_ctrl = Controller(ROBOT, SKIN, CAL, strategy, twist_frame=frame)
    if products == "blas":
        fused_ctrl._fused_param_buffer[fast_kernels.P_LOOP_PRODUCTS] = 0.0
    elif not fast_kernels.loop_products_match_numpy([(27, ROBOT.n), (22, ROBOT.n)]):
        pytest.skip("this machine's BLAS does not sum (k, 6) @ (6, n) in the loop's order: the kernel calls BLAS")
    else:
        assert fused_ctrl._fused_param_buffer[fast_kernels.P_LOOP_PRODUCTS] == 1.0
    ref_ctrl = Controller(ROBOT, SKIN, CAL, strategy, twist_frame=frame)
    fused_count = 0
    for _ in range(CASES):
        q, twist, readings, valid = _case(rng)
        a = fused_ctrl.step(q, twist, readings, valid)
        b = numpy_reference(ref_ctrl.step, q, twist, readings, valid)
        assert type(b) is ControlOutput
        fused_count += type(a) is FusedControlOutput
        _assert_same(a, b)
    # the fused path did run: every case for whap; whap_hold hands its off-command cases (κ < κ_1) to itself
    assert fused_count == CASES if strategy == "whap" else fused_count > CASES // 3


def test_thin_svd_is_numpys_svd_bit_for_bit_and_leaves_its_input():
    """The fused step's SVD (LAPACK's dgesdd with a workspace queried once) against ``np.linalg.svd``, which
    calls the same routine; shapes of a 6-, 7- and 3-joint arm, rank-deficient and Fortran-ordered inputs."""
    rng = np.random.default_rng(4)
    for n in (6, 7, 3):
        work, ints = fast_kernels.svd_workspace(6, n)
        for _ in range(200):
            a = rng.normal(size=(6, n))
            if rng.random() < 0.2:
                a[:, 0] = 0.0
            if rng.random() < 0.3:
                a = np.asfortranarray(a)
            before = a.copy()
            u, s, vt, info = fast_kernels.thin_svd(a, work, ints)
            U, S, VT = np.linalg.svd(a, full_matrices=False)
            assert info == 0 and np.array_equal(a, before)
            assert np.array_equal(u, U) and np.array_equal(s, S) and np.array_equal(vt, VT)


def test_the_fused_step_leaves_what_it_does_not_take_to_the_generic_path(numpy_reference):
    """Non-finite readings of trusted sensors, a non-finite q or twist, other dtypes, and whap_hold off its
    command: the generic path runs and gives the reference's answer; a subclass with its own call is not fused."""
    from whap_console.core.strategies.whap import WhapEq14

    ctrl = Controller(ROBOT, SKIN, CAL, "whap")
    ref = Controller(ROBOT, SKIN, CAL, "whap")
    q = ROBOT.home.copy()
    twist = np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0])
    readings = CAL.c_max - 0.5 * (CAL.c_max - CAL.c_min)
    assert type(ctrl.step(q, twist, readings)) is FusedControlOutput
    bad = readings.copy()
    bad[3] = np.nan
    for args in ((q, twist, bad), (q, twist, readings.astype(np.float32)), (q, twist * np.nan, readings)):
        a = ctrl.step(*args)
        assert type(a) is ControlOutput
        _assert_same(a, numpy_reference(ref.step, *args))
    masked = np.ones(SKIN.count, bool)
    masked[3] = False  # the NaN sensor untrusted: the fused path takes it and ignores the row
    a = ctrl.step(q, twist, bad, masked)
    assert type(a) is FusedControlOutput
    _assert_same(a, numpy_reference(ref.step, q, twist, bad, masked))

    class Spy(WhapEq14):
        def __call__(self, ctx):
            return super().__call__(ctx)

    ctrl.strategy = Spy()  # a plain assignment, as tests and tools do
    assert type(ctrl.step(q, twist, readings)) is ControlOutput


def test_outputs_kept_across_steps_are_not_overwritten():
    ctrl = Controller(ROBOT, SKIN, CAL, "whap")
    rng = np.random.default_rng(2)
    kept, copies = [], []
    for _ in range(5):
        q, twist, readings, valid = _case(rng)
        out = ctrl.step(q, twist, readings, valid)
        kept.append(out)
        copies.append({f: np.array(getattr(out, f)) for f in ("qd_ref", "qd_filtered", "gain_pos", "gain_neg",
                                                              "sensor_jacobian", "distance_estimate")})
    for out, c in zip(kept, copies, strict=True):
        for f, v in c.items():
            assert np.array_equal(getattr(out, f), v), f


def test_the_loop_products_are_checked_per_shape():
    """A single row goes another way through OpenBLAS than the loop here: the check must see it per shape
    (the skin's links with k ≥ 2 sensors match, which the fused path then uses)."""
    ok = fast_kernels.loop_products_match_numpy
    assert ok([]) is True
    if ok([(27, 6), (22, 6)]):
        ctrl = Controller(ROBOT, SKIN, CAL, "whap")
        assert ctrl._fused_param_buffer[fast_kernels.P_LOOP_PRODUCTS] == 1.0
    results = {k: ok([(k, 6)]) for k in (1, 2, 27)}
    assert ok([(1, 6), (27, 6)]) == (results[1] and results[27])


def test_a_new_period_reaches_the_fused_kernel(numpy_reference):
    ctrl = Controller(ROBOT, SKIN, CAL, "whap")
    ref = Controller(ROBOT, SKIN, CAL, "whap")
    q = ROBOT.q_upper - 1e-3  # at the limits: the position clamp depends on dt
    twist = np.array([0.1, 0.2, -0.1, 0.3, 0.2, 0.1])
    readings = CAL.c_max + 0.1
    for dt in (0.01, 0.001):
        ctrl.dt = ref.dt = dt
        a = ctrl.step(q, twist, readings)
        assert type(a) is FusedControlOutput
        _assert_same(a, numpy_reference(ref.step, q, twist, readings))
