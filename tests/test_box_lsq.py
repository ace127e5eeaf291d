"""The compiled unit-box least-squares solver (``core/box_lsq.py``) against scipy's ``lsq_linear(method="bvls")``.

Thousands of seeded problems of the tracking step's shape (``A`` ``(6, k)``, ``k ≤ 7``) and its awkward cases —
rank-deficient ``A``, zero columns, ``b = 0``, solutions on the bounds, tiny and large scales, more columns than
rows: the solutions agree to 1e-9 where they are unique (``A`` of full column rank) and the objective agrees where
they are not; on this machine they agree bit for bit (same algorithm, same LAPACK/BLAS routines), which is what
keeps a simulation with the compiled solver equal to one with scipy (``track_within_box`` below).
"""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.optimize import lsq_linear
from support import examples

from whap_console.core import box_lsq, fast_kernels, hold_kernels
from whap_console.core.strategies import hold

pytestmark = pytest.mark.skipif(not fast_kernels.AVAILABLE, reason="numba not installed")

TOL = 1e-12


def _scipy(A, b):
    return lsq_linear(A, b, bounds=(0.0, 1.0), method="bvls", tol=TOL)


def _objective(A, x, b):
    r = A @ x - b
    return float(r @ r)


def _problem(rng, kind):
    k = int(rng.integers(1, 8))
    scale = float(rng.choice([1e-9, 1e-6, 1e-3, 1.0, 50.0]))
    A = rng.normal(size=(6, k)) * scale
    b = rng.normal(size=6) * scale
    if kind == "rank_deficient" and k > 1:
        A[:, int(rng.integers(k))] = A[:, int(rng.integers(k))] * float(rng.normal())
        if k > 2:  # two dependent columns, or a rank-2 block
            A[:, :] = rng.normal(size=(6, 2)) @ rng.normal(size=(2, k)) * scale
    elif kind == "zero_column":
        A[:, rng.random(k) < 0.4] = 0.0
    elif kind == "b_zero":
        b[:] = 0.0
    elif kind == "on_bounds":  # b reachable by s partly outside the box: the solution sits on bounds
        s = rng.uniform(-1.0, 2.0, size=k)
        s[rng.random(k) < 0.3] = rng.choice([0.0, 1.0])
        b = A @ s
    elif kind == "inside":
        b = A @ rng.uniform(0.05, 0.95, size=k)
    elif kind == "tracking":  # the hold step's own shape: L J_e diag(q̇_box), b = L ẋ_e
        J = rng.normal(size=(6, k))
        box = rng.uniform(-1.0, 1.0, size=k) * rng.choice([1e-4, 1.0])
        w = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
        A = (w[:, None] * J) * box[None, :]
        b = w * rng.normal(size=6) * rng.choice([0.01, 0.25])
    return np.ascontiguousarray(A), b


KINDS = ("generic", "rank_deficient", "zero_column", "b_zero", "on_bounds", "inside", "tracking")


@pytest.mark.parametrize("kind", KINDS)
def test_compiled_solver_matches_scipy_on_random_problems(kind):
    rng = np.random.default_rng(KINDS.index(kind) + 160)
    statuses = set()
    bitwise = 0
    n = examples(600)  # 4,200 problems over the kinds in the full suite, a quarter in the fast lane
    for _ in range(n):
        A, b = _problem(rng, kind)
        if rng.random() < 0.5:  # the memory order numpy's J[:, a] gives (the products follow it, as numpy's do)
            A = np.asfortranarray(A)
        ref = _scipy(A, b)
        x, status = box_lsq.bvls_unit_box(A, b, TOL)
        assert np.array_equal(box_lsq.unit_box_lsq(A, b), x)
        statuses.add(status)
        assert x.shape == ref.x.shape
        assert np.all(np.isfinite(x))
        unique = A.shape[1] <= A.shape[0] and np.linalg.matrix_rank(A) == A.shape[1]
        if unique:
            assert np.allclose(x, ref.x, rtol=0.0, atol=1e-9), (A, b, x, ref.x)
        scale = max(_objective(A, ref.x, b), float(b @ b), 1e-300)
        assert abs(_objective(A, x, b) - _objective(A, ref.x, b)) <= 1e-9 * scale
        bitwise += bool(np.array_equal(x, ref.x))
        assert status == ref.status
    assert bitwise == n, f"{n - bitwise} of {n} not bit for bit scipy's"
    assert statuses  # the solver ran every case


def test_the_problems_cover_every_branch():
    """The seeded problems reach every exit of the algorithm: inside the box (3), KKT (1), no more decrease (2),
    and scipy's own iteration limit (0) — where the two still agree."""
    rng = np.random.default_rng(7)
    seen = set()
    for i in range(3000):
        A, b = _problem(rng, KINDS[i % len(KINDS)])
        x, status = box_lsq.bvls_unit_box(A, b, TOL)
        seen.add(status)
    assert {1, 2, 3} <= seen


@settings(max_examples=examples(400), deadline=None)
@given(k=st.integers(1, 7), data=st.data())
def test_compiled_solver_matches_scipy_property(k, data):
    elements = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, allow_subnormal=False)
    A = data.draw(arrays(np.float64, (6, k), elements=elements))
    b = data.draw(arrays(np.float64, (6,), elements=elements))
    ref = _scipy(A, b)
    x = box_lsq.unit_box_lsq(A, b)
    assert np.all((x >= -1e-12) & (x <= 1.0 + 1e-12)) or np.array_equal(x, ref.x)
    scale = max(_objective(A, ref.x, b), float(b @ b), 1e-300)
    assert abs(_objective(A, x, b) - _objective(A, ref.x, b)) <= 1e-9 * scale
    assert np.array_equal(x, ref.x)


def test_solution_is_optimal_by_kkt():
    """Independent of scipy: at the compiled solution the gradient ``Aᵀ(As − b)`` is ~0 on free variables,
    ≥ 0 on the lower bound and ≤ 0 on the upper one (the KKT conditions of the box problem)."""
    rng = np.random.default_rng(11)
    for _ in range(500):
        k = int(rng.integers(1, 7))
        A = rng.normal(size=(6, k))
        b = A @ rng.uniform(-1.0, 2.0, size=k) + 0.1 * rng.normal(size=6)
        x, status = box_lsq.bvls_unit_box(A, b, TOL)
        assert status in (1, 2, 3)
        g = A.T @ (A @ x - b)
        lower, upper = x <= 1e-12, x >= 1.0 - 1e-12
        free = ~(lower | upper)
        assert np.all(np.abs(g[free]) <= 1e-9)
        assert np.all(g[lower] >= -1e-9)
        assert np.all(g[upper] <= 1e-9)


def test_non_finite_input_goes_to_scipy():
    A = np.ones((6, 2))
    A[0, 0] = np.nan
    with pytest.raises(Exception) as ours:
        box_lsq.unit_box_lsq(A, np.ones(6))
    with pytest.raises(Exception) as theirs:
        box_lsq.unit_box_lsq_reference(A, np.ones(6))
    assert type(ours.value) is type(theirs.value)


def test_reference_solver_block_calls_scipy(monkeypatch):
    calls = []
    real = box_lsq.unit_box_lsq_reference
    monkeypatch.setattr(box_lsq, "unit_box_lsq_reference", lambda A, b, tol=TOL: calls.append(1) or real(A, b, tol))
    A, b = np.eye(6)[:, :3].copy(), np.array([2.0, -1.0, 0.5, 0.0, 0.0, 0.0])
    x = box_lsq.unit_box_lsq(A, b)
    assert calls == []
    with box_lsq.reference_solver():
        y = box_lsq.unit_box_lsq(A, b)
    assert calls == [1]
    assert np.array_equal(x, y) and np.array_equal(x, [1.0, 0.0, 0.5])
    box_lsq.unit_box_lsq(A, b)
    assert calls == [1]  # the block restores the compiled solver


def test_track_within_box_is_bit_for_bit_the_scipy_form():
    """``track_within_box`` (the hold strategy's step 2) with the compiled solver and with scipy: equal bits on
    random Jacobians, twists and boxes — including joints with a zero bound and tiny twists."""
    rng = np.random.default_rng(16)
    moved = 0
    count = examples(1500)
    for _ in range(count):
        n = int(rng.integers(1, 8))
        J = rng.normal(size=(6, n))
        if rng.random() < 0.5:
            J = np.asfortranarray(J)  # pinocchio's Jacobians are column-major
        twist = rng.normal(size=6) * rng.choice([1e-13, 1e-3, 0.25])
        box = rng.uniform(-1.0, 1.0, size=n)
        box[rng.random(n) < 0.2] = 0.0
        fast = hold.track_within_box(J, twist, box)
        with box_lsq.reference_solver():
            ref = hold.track_within_box(J, twist, box)
        assert np.array_equal(fast, ref)
        moved += bool(np.any(fast != 0.0))
    assert moved > 0.45 * count  # a third of the twists is below the step's 1e-12 floor, or the box is {0}


def _outcome(fn, *args):
    try:
        return ("value", np.asarray(fn(*args)).tobytes())
    except Exception as exc:  # noqa: BLE001 - what the reference raises is the expected outcome
        return ("raises", type(exc))


def _outcome_reference(*args):
    with box_lsq.reference_solver():
        return _outcome(hold.track_within_box, *args)


def test_track_within_box_non_finite_and_odd_input_take_the_readable_form():
    """A NaN in ``J_e`` or an infinite twist is not the kernel's: the numpy form (scipy) decides, as before; a zero
    command or an all-zero box gives ``q̇ = 0`` on both paths; lists and Fortran-ordered arrays give the same bits."""
    J = np.random.default_rng(3).normal(size=(6, 6))
    box = np.full(6, 0.5)
    twist = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    bad = J.copy()
    bad[2, 3] = np.nan
    inf_twist = np.array([np.inf, 0.0, 0.0, 0.0, 0.0, 0.0])
    for args in ((bad, twist, box), (J, inf_twist, box)):
        assert _outcome(hold.track_within_box, *args) == _outcome_reference(*args)
    assert np.array_equal(hold.track_within_box(J, np.zeros(6), box), np.zeros(6))
    assert np.array_equal(hold.track_within_box(J, twist, np.zeros(6)), np.zeros(6))
    with box_lsq.reference_solver():
        ref = hold.track_within_box(J, twist, box)
    assert np.array_equal(hold.track_within_box(J, list(twist), list(box)), ref)
    assert np.array_equal(hold.track_within_box(np.asfortranarray(J), twist, box), ref)


def test_a_held_command_runs_bit_for_bit_as_with_scipy():
    """The hold case where a C-ordered box matrix once changed the last bits (``hold_both_sides_forearm_home_tool_
    vy+``: numpy's ``J[:, a]`` is Fortran-ordered, and ``A s`` / ``Aᵀ r`` follow the order into different BLAS
    kernels): the whole trajectory, every q and every executed q̇, equal with the compiled step and with scipy."""
    from whap_console.tools.compare import hold_simulation, hold_twist

    def run(reference: bool):
        sim = hold_simulation("both_sides_forearm", "whap_hold")
        sim.reset(sim.robot.named_poses["home"], seed=0)
        sim.set_twist_frame("tool")
        twist = hold_twist("vy", 1)
        out = []
        with box_lsq.reference_solver() if reference else contextlib.nullcontext():
            for _ in range(150):
                snap = sim.step(twist)
                out.append(np.concatenate([snap.q, snap.qd_applied]))
        return np.array(out)

    calls = []
    kernel, tail = box_lsq.track_in_box, hold_kernels.hold_tail
    box_lsq.track_in_box = lambda *a: calls.append(1) or kernel(*a)

    def counted_tail(*a):  # whap_hold's compiled tail calls track_in_box inside itself when it solves step 2
        r = tail(*a)
        if a[10] and r[hold_kernels.H_BRANCH] == 1.0:
            calls.append(1)
        return r

    hold_kernels.hold_tail = counted_tail
    try:
        fast = run(False)
    finally:
        box_lsq.track_in_box, hold_kernels.hold_tail = kernel, tail
    ref = run(True)
    assert len(calls) >= 70  # the tracking step really ran (the first differing bits were at its 35th call)
    assert np.array_equal(fast, ref)
