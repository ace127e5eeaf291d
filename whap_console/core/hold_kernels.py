"""``whap_hold``'s steps 3–4b and 7 after Eq. 14, in one compiled call — beyond the paper (speed only).

The readable form is :class:`~whap_console.core.strategies.hold.WhapHold`'s own code (``direction_factor``,
``track_within_box``, ``command_progress``, ``approach_scale``, ``eq7_scale``, ``whap_filter._gains``: about
forty small numpy calls per control step at an obstacle, each costing more than the arithmetic it does). The
kernel :func:`hold_tail` runs the same operations in the same order on the same operands:

* every matrix product is numba's ``np.dot`` — a BLAS call, as numpy's ``@`` — on an operand of the same shape
  and memory order as numpy's: ``J_e q̇`` (``(6, n)``, as pinocchio gives it), ``⟨·,·⟩`` of 6-vectors (ddot),
  ``J_r q̇`` for the rows nearer than ``d_max`` (a C-ordered copy ``(r, n)``: dgemv, and for a single row a dot
  product, as numpy's ``matmul`` does for ``(1, n) @ (n,)``);
* the element-wise parts follow numpy's semantics exactly (``np.maximum``/``np.minimum`` NaN-propagating,
  ``np.clip`` as ``lo if x < lo else hi if x > hi else x``, which keeps ``−0.0`` as numpy does);
* step 2's box problem is :func:`~whap_console.core.box_lsq.track_in_box` itself (the compiled twin of
  ``track_within_box``).

So its result is bit for bit the numpy form's (``tests/test_hold_kernels.py`` on seeded random inputs; the
console campaign's digest in ``tests/test_stress_digest.py``), and once per process :func:`matches_numpy` checks
it on seeded random inputs against the numpy form on this machine's BLAS; where it does not match (or numba is
missing) the numpy form runs.
"""

from __future__ import annotations

import numpy as np

from whap_console.core import fast_kernels
from whap_console.core.box_lsq import track_in_box
from whap_console.core.fast_kernels import _jit

#: the result's header (then ``q̇_f``, ``gain_pos``, ``gain_neg``, ``(n,)`` each)
H_STATUS, H_KAPPA, H_FACTOR, H_GUARD, H_PROGRESS, H_EQ7, H_BRANCH, H_NEW_GAINS = 0, 1, 2, 3, 4, 5, 6, 7
HEADER = 8
#: status: the result stands / the numpy form must decide (step 2's solver did not take the input)
OK, GENERIC = 0.0, 1.0
#: the parameter block of :func:`hold_tail`
(P_COS_STOP, P_COS_FULL, P_MIN_FACTOR, P_MIN_PROGRESS, P_TINY, P_BOX_TOL, P_EQ7_TOL, P_ROTATION_LENGTH,
 P_EQ7) = range(9)
PARAMS = 9


@_jit
def _maximum(a, b):
    """``np.maximum(a, b)`` for floats, the sign of zero too: ``a`` if ``a > b`` or ``a`` is NaN, else ``b``
    (numpy gives ``b`` for equal operands: ``np.maximum(-0.0, 0.0)`` is ``0.0``, ``np.maximum(0.0, -0.0)``
    is ``−0.0``)."""
    return a if (a > b or a != a) else b


@_jit
def _minimum(a, b):
    """``np.minimum(a, b)`` for floats, the sign of zero too (``b`` for equal operands, as numpy)."""
    return a if (a < b or a != a) else b


@_jit
def _clip(x, lo, hi):
    """``np.clip(x, lo, hi)`` for a float (NaN stays NaN, −0.0 stays −0.0)."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@_jit
def _rows_dot(Jr, v):
    """``Jr @ v`` ``(r,)`` as numpy's ``matmul`` computes it: a dot product for one row, else dgemv."""
    if Jr.shape[0] == 1:
        out = np.empty(1)
        out[0] = np.dot(Jr[0], v)
        return out
    return np.dot(Jr, v)


@_jit
def _direction(done, along, nw, cos_stop, cos_full, min_factor, tiny):
    """``direction_factor``'s ``(factor, κ)`` from ``L ẋ_f``, ``⟨L ẋ_f, L ẋ_e⟩`` and ``‖L ẋ_e‖``."""
    nd = np.sqrt(np.dot(done, done))
    if nd <= tiny or nw <= tiny:
        return (1.0 if nd <= tiny else 0.0), 1.0
    kappa = along / (nd * nw)
    f = _clip((kappa - cos_stop) / (cos_full - cos_stop), 0.0, 1.0)
    return (f if f >= min_factor else 0.0), kappa


@_jit
def _approach(Jr, qd14, qd):
    """``approach_scale`` on the rows ``Jr`` (``e_ic > 0``)."""
    z = _rows_dot(Jr, qd)
    allowed = _rows_dot(Jr, qd14)
    best = np.inf
    found = False
    for i in range(z.shape[0]):
        a = _maximum(allowed[i], 0.0)
        if z[i] > a + 1e-12:  # a row that approaches faster than under Eq. 14 (z > 0 finite: no NaN ratio)
            r = a / z[i]
            if not found or r < best:  # np.min
                best = r
                found = True
    if not found:
        return 1.0
    return _clip(best, 0.0, 1.0)


@_jit
def _eq7(Jr, rows, c, c_max, c_min, qd_ref, qd, tol):
    """``eq7_scale`` on the rows ``Jr = J[rows]``."""
    z = _rows_dot(Jr, qd)
    zr = _rows_dot(Jr, qd_ref)
    best = np.inf
    found = False
    k = 0
    for i in range(rows.shape[0]):
        if not rows[i]:
            continue
        g = _clip((c[i] - c_min[i]) / (c_max[i] - c_min[i]), 0.0, 1.0)
        allowed = _maximum(zr[k], 0.0) * g + tol
        if z[k] > allowed:  # faster than Eq. 10 allows (z > 0 finite: no NaN ratio)
            r = allowed / z[k]
            if not found or r < best:  # np.min
                best = r
                found = True
        k += 1
    if not found:
        return 1.0
    return _clip(best, 0.0, 1.0)


@_jit
def _gains_into(qd_ref, qd_f, gp, gn):
    """``whap_filter._gains``: ``q̇_f/q̇_r`` clipped to ``[0, 1]`` in the commanded direction, 1 otherwise."""
    for j in range(qd_ref.shape[0]):
        q = qd_ref[j]
        ratio = qd_f[j] / q if q != 0.0 else 1.0
        ratio = _minimum(_maximum(ratio, 0.0), 1.0)
        gp[j] = ratio if q > 0.0 else 1.0
        gn[j] = ratio if q < 0.0 else 1.0


@_jit
def hold_tail(J, c, c_max, c_min, e_c, qd_ref, qd14, jac, twist, w, cut, params):
    """Steps 3–4b and 7 of ``whap_hold`` after Eq. 14 (``WhapHold.__call__``'s numpy form, bit for bit).

    Args:
        J: ``(r_all, n)`` the filter's rows [m/s per rad/s]; c, c_max, c_min: ``(r_all,)`` [V]; e_c: ``(r_all,)``
            Eq. 11's errors [V] (Eq. 14's result). qd_ref, qd14: ``(n,)`` ``q̇_r`` and Eq. 14's ``q̇_14`` [rad/s].
        jac: ``(6, n)`` ``J_e``; twist: ``(6,)`` ``ẋ_e`` [m/s, rad/s]; w: ``(6,)`` ``L``'s diagonal.
        cut: whether Eq. 14 or the joint clamp cut anything (step 2 runs then). params: see ``P_*``.

    Returns one fresh array: the header (``H_*``: status, κ of ``q̇_14``, the direction factor, step 4's
    scale, the progress, step 7's scale, the branch (0: Eq. 14's answer, κ ≥ κ_1; 1: the tracking branch),
    whether the gains below replace Eq. 14's) and ``q̇_f``, ``gain_pos``, ``gain_neg`` ``(n,)`` each.
    """
    n = qd14.shape[0]
    out = np.zeros(HEADER + 3 * n)
    qd_f = out[HEADER:HEADER + n]
    gp = out[HEADER + n:HEADER + 2 * n]
    gn = out[HEADER + 2 * n:HEADER + 3 * n]
    cos_stop, cos_full, min_factor = params[P_COS_STOP], params[P_COS_FULL], params[P_MIN_FACTOR]
    min_progress, tiny = params[P_MIN_PROGRESS], params[P_TINY]
    want = w * twist
    want2 = np.dot(want, want)
    nw = np.sqrt(want2)
    done = w * np.dot(jac, qd14)
    along = np.dot(done, want)
    factor, kappa = _direction(done, along, nw, cos_stop, cos_full, min_factor, tiny)
    out[H_KAPPA] = kappa  # κ of Eq. 14's answer (the strategy reports it, also after step 2)
    rows = e_c > 0.0
    r = 0
    for i in range(rows.shape[0]):
        if rows[i]:
            r += 1
    Jr = np.empty((r, J.shape[1]))
    k = 0
    for i in range(rows.shape[0]):
        if rows[i]:
            for j in range(J.shape[1]):
                Jr[k, j] = J[i, j]
            k += 1
    do_eq7 = params[P_EQ7] != 0.0
    if kappa >= cos_full:  # Eq. 14's answer still goes the commanded way: it is the answer
        out[H_BRANCH] = 0.0
        t = 1.0
        if do_eq7 and r > 0:
            t = _eq7(Jr, rows, c, c_max, c_min, qd_ref, qd14, params[P_EQ7_TOL])
        out[H_EQ7] = t
        for j in range(n):
            qd_f[j] = qd14[j]
        if t < 1.0:
            for j in range(n):
                qd_f[j] = qd14[j] * t
            _gains_into(qd_ref, qd_f, gp, gn)
            out[H_NEW_GAINS] = 1.0
        return out
    out[H_BRANCH] = 1.0
    if cut:
        qd, ok = track_in_box(jac, twist, qd14, params[P_ROTATION_LENGTH], tiny, params[P_BOX_TOL])
        if not ok:
            out[H_STATUS] = GENERIC
            return out
        done = w * np.dot(jac, qd)
        along = np.dot(done, want)
        factor, _ = _direction(done, along, nw, cos_stop, cos_full, min_factor, tiny)
    else:
        qd = qd14
    progress = 1.0 if want2 <= tiny * tiny else along / want2
    if progress < min_progress:
        factor = 0.0
    for j in range(n):
        qd_f[j] = qd[j] * factor
    guard = 1.0 if r == 0 else _approach(Jr, qd14, qd_f)
    for j in range(n):
        qd_f[j] = qd_f[j] * guard
    if progress * guard < min_progress:
        for j in range(n):
            qd_f[j] = 0.0
    _gains_into(qd_ref, qd_f, gp, gn)
    out[H_NEW_GAINS] = 1.0
    t = 1.0
    if do_eq7:
        if r > 0:
            t = _eq7(Jr, rows, c, c_max, c_min, qd_ref, qd_f, params[P_EQ7_TOL])
        if t < 1.0:
            for j in range(n):
                qd_f[j] = qd_f[j] * t
            _gains_into(qd_ref, qd_f, gp, gn)
    out[H_FACTOR] = factor
    out[H_GUARD] = guard
    out[H_PROGRESS] = progress
    out[H_EQ7] = t
    return out


AVAILABLE = fast_kernels.AVAILABLE

_matches: bool | None = None  # matches_numpy's once-per-process answer (None: not checked yet)


def random_case(rng: np.random.Generator, n: int = 6) -> dict:
    """A seeded random input of ``whap_hold``'s tail (the self-check's and the tests'): ``m`` sensor rows plus
    a few extra rows, readings spread over ``[c_min, c_max]`` and beyond (some rows nearer than ``d_max``, one
    or several), ``J_e`` in pinocchio's memory order (Fortran) or C order, a twist that Eq. 14 may leave on or
    off its direction, and ``limited`` set now and then."""
    m = int(rng.integers(1, 40))
    J = rng.normal(scale=rng.choice([0.05, 0.3, 1.0]), size=(m, n)) * (rng.random((m, n)) > 0.15)
    c_max = rng.uniform(3.0, 4.0, m)
    c_min = c_max - rng.uniform(0.5, 2.0, m)
    near = rng.random(m) < rng.choice([0.05, 0.2, 0.6])
    c = np.where(near, rng.uniform(c_min - 0.2, c_max, m), c_max + rng.uniform(0.0, 1.0, m))
    jac = rng.normal(size=(6, n))
    if rng.random() < 0.7:
        jac = np.asfortranarray(jac)
    twist = rng.normal(size=6) * (rng.random(6) > 0.3)
    if rng.random() < 0.05:
        twist = np.zeros(6)
    qd_ref = np.linalg.lstsq(jac, twist, rcond=None)[0] * (rng.random(n) > 0.1)
    limited = rng.random(n) < 0.05
    for a in (c_max, c_min):  # as a skin's calibration is (SensorPhysics)
        a.setflags(write=False)
    return {"J": J, "c": c, "c_max": c_max, "c_min": c_min, "qd_ref": qd_ref, "jac": jac, "twist": twist,
            "limited": limited}


def compare_case(case: dict, cells: bool, strategy=None) -> tuple:
    """``(compiled, numpy)``: ``whap_hold``'s tail on ``case`` (:func:`random_case`) through :func:`hold_tail`
    and through its numpy form, each as ``(q̇_f, gain_pos, gain_neg, info)``; ``(None, numpy)`` where the kernel
    does not apply."""
    from types import SimpleNamespace

    from whap_console.core.strategies.hold import WhapHold
    from whap_console.core.whap_filter import whap_filter_eq14

    hold = strategy if strategy is not None else WhapHold(cell_points=cells, edge_normal_rows=cells)
    J, c, c_max, c_min = case["J"], case["c"], case["c_max"], case["c_min"]
    first = whap_filter_eq14(J, c, c_max, c_min, case["qd_ref"], None, check=False)
    qd14 = first.qd_filtered
    cut = bool(case["limited"].any()) or not np.array_equal(qd14, case["qd_ref"])
    ctx = SimpleNamespace(qd_ref=case["qd_ref"])
    jac, twist = case["jac"], case["twist"]
    w = np.array([1.0, 1.0, 1.0, hold.rotation_length, hold.rotation_length, hold.rotation_length])
    results = []
    for fn in (hold._tail_compiled, hold._tail):
        o = fn(ctx, first, J, c, c_max, c_min, None, qd14, cut, jac, twist, w, **({"check": False}
                                                                                 if fn == hold._tail_compiled else {}))
        results.append(None if o is None else (o.qd_filtered, o.gain_pos, o.gain_neg, o.info))
    return results[0], results[1]


def same(a, b) -> bool:
    """Bit for bit: equal arrays (NaN where NaN, the sign of zero too) and equal info."""
    if a is None or b is None:
        return False
    for x, y in zip(a[:3], b[:3], strict=True):
        if x.shape != y.shape or not np.array_equal(x.view(np.int64), y.view(np.int64)):
            return False
    if a[3].keys() != b[3].keys():
        return False
    for k in a[3]:
        x, y = a[3][k], b[3][k]
        if isinstance(x, np.ndarray):
            if not np.array_equal(x, y):
                return False
        elif np.float64(x).view(np.int64) != np.float64(y).view(np.int64):
            return False
    return True


def matches_numpy(trials: int = 24) -> bool:
    """Whether :func:`hold_tail` gives the numpy form's bits on this machine (numba's BLAS, scipy's, against
    numpy's own) on seeded random inputs (:func:`random_case`, with and without step 7); once per process."""
    global _matches
    if _matches is None:
        if not AVAILABLE:
            _matches = False
            return False
        rng = np.random.default_rng(16)
        ok = True
        for i in range(trials):
            got, want = compare_case(random_case(rng), cells=bool(i % 2))
            if not same(got, want):
                ok = False
                break
        _matches = ok
    return _matches
