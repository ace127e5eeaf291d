"""Bounded least squares on the unit box, compiled — beyond the paper (the ``whap_hold`` tracking step).

``min ‖A s − b‖²  subject to  0 ≤ s_j ≤ 1``, ``A`` ``(m, k)`` (``m = 6`` twist rows, ``k ≤ 7`` joints), is the
problem :func:`~whap_console.core.strategies.hold.track_within_box` solves whenever Eq. 14's answer has drifted
from the command (``whap_hold``'s step 2). The readable reference is scipy's
``lsq_linear(A, b, bounds=(0, 1), method="bvls", tol=1e-12)`` (:func:`unit_box_lsq_reference`); its Python
layers cost 0.6–1.7 ms per call, where the arithmetic is a handful of 6 × k least-squares solves.

The method is Stark & Parker's *bounded-variable least squares* (P. B. Stark, R. L. Parker, "Bounded-Variable
Least-Squares: an Algorithm and Applications", Computational Statistics 10 (1995) 129–141): an active-set method
— variables held on a bound, the rest solved by unconstrained least squares; the free variable with the most
promising gradient is released (loop A); a free solution outside the box is stepped back along the segment
to the first bound it crosses, which joins the bound set (loop B) — until the KKT conditions hold. The compiled
:func:`bvls_unit_box` runs it in the form and order scipy's variant does (its initialisation from the
unconstrained solution with violators put on their bound, its iteration limit ``k`` and its two stopping tests
with ``tol``), with the same LAPACK least-squares routine (dgelsd, minimum-norm, the rcond numpy's ``lstsq``
uses) and BLAS products, so that it reproduces the reference's result bit for bit on this machine — a
simulation or campaign run with it gives the same report as with scipy (``tests/test_box_lsq.py``).

:func:`unit_box_lsq` is the entry point: the compiled solver when numba is there and the input is finite,
scipy otherwise (and while :func:`reference_solver` is in effect — the bench measures both in one process).
"""

from __future__ import annotations

import contextlib

import numpy as np

from whap_console.core import fast_kernels
from whap_console.core.fast_kernels import _jit

TOL = 1e-12  #: the stopping tolerance the tracking step has always used (``lsq_linear(tol=1e-12)``)
_EPS = 2.220446049250313e-16  # float64 machine epsilon: numpy's default ``lstsq`` rcond is eps · max(m, k)

_use_compiled = fast_kernels.AVAILABLE

if fast_kernels.AVAILABLE:  # LAPACK's dgelsd (scipy's cython binding: a named symbol keeps the kernels cacheable)
    import llvmlite.binding as _llvm
    from numba import types as _nt
    from numba.extending import get_cython_function_address as _cython_address

    _llvm.add_symbol("whap_console_dgelsd", _cython_address("scipy.linalg.cython_lapack", "dgelsd"))
    _i32p, _f64p = _nt.CPointer(_nt.int32), _nt.CPointer(_nt.float64)
    #: dgelsd(M, N, NRHS, A, LDA, B, LDB, S, RCOND, RANK, WORK, LWORK, IWORK, INFO)
    _dgelsd = _nt.ExternalFunction("whap_console_dgelsd", _nt.void(
        _i32p, _i32p, _i32p, _f64p, _i32p, _f64p, _i32p, _f64p, _f64p, _i32p, _f64p, _i32p, _i32p, _i32p))
else:  # pragma: no cover - exercised only where numba is missing
    _dgelsd = None


def unit_box_lsq_reference(A: np.ndarray, b: np.ndarray, tol: float = TOL) -> np.ndarray:
    """The reference: ``(k,)`` ``s`` of scipy's ``lsq_linear(A, b, bounds=(0, 1), method="bvls", tol=tol)``."""
    from scipy.optimize import lsq_linear

    return lsq_linear(A, b, bounds=(0.0, 1.0), method="bvls", tol=tol).x


@_jit
def _lstsq(A, b, rcond, ints):
    """``np.linalg.lstsq(A, b, rcond)[0]`` ``(k,)`` for ``A`` ``(m, k)``, ``b`` ``(m,)``: LAPACK dgelsd (SVD,
    minimum norm) as numpy calls it — ``A`` copied in Fortran order, ``b`` into ``max(m, k)`` rows, the
    workspace sizes from LAPACK's own query. ``ints`` ``(8,)`` int32 scratch; ``ints[7]`` is LAPACK's info."""
    m, k = A.shape
    ld = max(m, k)
    a = np.empty((k, m)).T  # Fortran order
    for i in range(m):
        for j in range(k):
            a[i, j] = A[i, j]
    bb = np.zeros(ld)
    for i in range(m):
        bb[i] = b[i]
    s = np.empty(min(m, k))
    rc = np.empty(1)
    rc[0] = rcond
    ints[0], ints[1], ints[2], ints[3], ints[4], ints[5] = m, k, 1, m, ld, -1
    query = np.empty(1)
    iquery = np.zeros(1, dtype=np.int32)
    _dgelsd(ints[0:].ctypes, ints[1:].ctypes, ints[2:].ctypes, a.ctypes, ints[3:].ctypes, bb.ctypes,
            ints[4:].ctypes, s.ctypes, rc.ctypes, ints[6:].ctypes, query.ctypes, ints[5:].ctypes, iquery.ctypes,
            ints[7:].ctypes)
    lwork = int(query[0])
    work = np.empty(max(lwork, 1))
    iwork = np.empty(max(iquery[0], 1), dtype=np.int32)
    ints[5] = lwork
    _dgelsd(ints[0:].ctypes, ints[1:].ctypes, ints[2:].ctypes, a.ctypes, ints[3:].ctypes, bb.ctypes,
            ints[4:].ctypes, s.ctypes, rc.ctypes, ints[6:].ctypes, work.ctypes, ints[5:].ctypes, iwork.ctypes,
            ints[7:].ctypes)
    return bb[:k].copy()


@_jit
def _columns(A, cols, count):
    """``A[:, cols[:count]]`` as a C-ordered copy ``(m, count)``."""
    m = A.shape[0]
    out = np.empty((m, count))
    for i in range(m):
        for j in range(count):
            out[i, j] = A[i, cols[j]]
    return out


@_jit
def _residual(A, x, b):
    """``A x − b`` ``(m,)`` (the product in BLAS, as numpy's ``A.dot(x)``)."""
    return A @ x - b


@_jit
def _kkt_violation(g, on_bound):
    """The largest violation of the KKT conditions: ``|g_j|`` free, ``g_j · on_bound_j`` on a bound."""
    worst = -np.inf
    for j in range(g.shape[0]):
        v = abs(g[j]) if on_bound[j] == 0.0 else g[j] * on_bound[j]
        if v > worst or v != v:
            worst = v
    return worst


@_jit
def bvls_unit_box(A, b, tol):
    """Stark & Parker's BVLS on the unit box (module docstring): ``(s (k,), status)`` minimising ``‖A s − b‖²``
    over ``0 ≤ s ≤ 1`` for a finite C-ordered ``A`` ``(m, k)`` and ``b`` ``(m,)``.

    ``A``'s memory order matters as it does to numpy: the products ``A s`` and ``Aᵀ r`` are BLAS dgemv calls
    whose kernel (and so summation order) follows it, C-ordered or Fortran-ordered alike — pass the array scipy
    would get (``track_in_box`` builds it in Fortran order, as numpy's ``J[:, a]`` is).

    ``status`` as scipy's: 3 the unconstrained solution is inside the box, 1 the KKT conditions hold within
    ``tol``, 2 the cost fell by less than ``tol`` of itself, 0 the iteration limit (``k`` releases); −1 a LAPACK
    failure (the caller then asks scipy). The steps, their order and their arithmetic follow scipy's
    ``lsq_linear(method="bvls")``, so the two agree bit for bit (the LAPACK and BLAS routines being equal).
    Variables a loop-B step puts on a bound keep that step's value (within round-off of the bound), as there.
    """
    m, k = A.shape
    ints = np.zeros(8, dtype=np.int32)
    x = _lstsq(A, b, -1.0, ints)  # lsq_linear: the unconstrained solution first (rcond = −1: LAPACK's eps)
    if ints[7] != 0:
        return x, -1
    inside = True
    for j in range(k):
        if not (x[j] >= 0.0 and x[j] <= 1.0):
            inside = False
    if inside:
        return x, 3
    on_bound = np.zeros(k)
    for j in range(k):  # violators onto their bound
        if x[j] <= 0.0:
            x[j] = 0.0
            on_bound[j] = -1.0
        elif x[j] >= 1.0:
            x[j] = 1.0
            on_bound[j] = 1.0
    free = np.empty(k, dtype=np.int64)
    nfree = 0
    for j in range(k):
        if on_bound[j] == 0.0:
            free[nfree] = j
            nfree += 1
    xa = np.empty(k)
    iteration = 0
    while nfree > 0:  # initialisation: the free least-squares solution must be feasible before loop A
        iteration += 1
        for j in range(k):
            xa[j] = x[j] * (1.0 if on_bound[j] != 0.0 else 0.0)  # x · active_set, as scipy multiplies
        b_free = b - A @ xa
        z = _lstsq(_columns(A, free, nfree), b_free, _EPS * max(m, nfree), ints)
        if ints[7] != 0:
            return x, -1
        kept = 0
        for f in range(nfree):
            j = free[f]
            if z[f] < 0.0:
                x[j] = 0.0
                on_bound[j] = -1.0
            elif z[f] > 1.0:
                x[j] = 1.0
                on_bound[j] = 1.0
            else:
                x[j] = z[f]
                free[kept] = j
                kept += 1
        if kept == nfree:
            break
        nfree = kept
    r = _residual(A, x, b)
    cost = 0.5 * np.dot(r, r)
    g = A.T @ r
    optimality = _kkt_violation(g, on_bound)
    status = 0
    x_free = np.empty(k)
    for _ in range(iteration, iteration + k):  # loop A: at most k releases (scipy's max_iter = n)
        if optimality < tol:
            status = 1
        if status != 0:
            break
        best, move = -np.inf, 0  # np.argmax(g * on_bound): the first largest
        for j in range(k):
            v = g[j] * on_bound[j]
            if v > best or (v != v and best == best):
                best, move = v, j
        on_bound[move] = 0.0
        while True:  # loop B
            nfree = 0
            for j in range(k):
                if on_bound[j] == 0.0:
                    free[nfree] = j
                    nfree += 1
            for f in range(nfree):
                x_free[f] = x[free[f]]
            for j in range(k):
                xa[j] = x[j] * (1.0 if on_bound[j] != 0.0 else 0.0)
            b_free = b - A @ xa
            z = _lstsq(_columns(A, free, nfree), b_free, _EPS * max(m, nfree), ints)
            if ints[7] != 0:
                return x, -1
            # the violators in scipy's order (below the box first, then above) and the first smallest step
            best_alpha, best_f, best_low, any_v = np.inf, -1, False, False
            for low in (True, False):
                for f in range(nfree):
                    if (z[f] < 0.0) if low else (z[f] > 1.0):
                        bound = 0.0 if low else 1.0
                        alpha = (bound - x_free[f]) / (z[f] - x_free[f])
                        if not any_v or alpha < best_alpha:
                            best_alpha, best_f, best_low = alpha, f, low
                        any_v = True
            if any_v:
                for f in range(nfree):
                    xf = x_free[f] * (1.0 - best_alpha)
                    xf += best_alpha * z[f]
                    x[free[f]] = xf
                on_bound[free[best_f]] = -1.0 if best_low else 1.0
            else:
                for f in range(nfree):
                    x[free[f]] = z[f]
                break
        r = _residual(A, x, b)
        cost_new = 0.5 * np.dot(r, r)
        if cost - cost_new < tol * cost:
            status = 2
        cost = cost_new
        g = A.T @ r
        optimality = _kkt_violation(g, on_bound)
    return x, status


@_jit
def track_in_box(J, twist, qd_box, rotation_length, tiny, tol):
    """``whap_hold``'s step 2 in one call (:func:`whap_console.core.strategies.hold.track_within_box`, whose
    numpy form is the reference, bit for bit): ``A = L J[:, a] diag(q̇_box[a])`` ``(6, k)`` over the joints with
    ``|q̇_box| > tiny``, ``b = L ẋ_e`` (``L = diag(1, 1, 1, ℓ, ℓ, ℓ)``, ℓ = ``rotation_length`` [m]), ``s`` by
    :func:`bvls_unit_box`, bounds within 1e-12 snapped onto them, ``q̇ = q̇_box[a] s`` ``(n,)`` [rad/s].

    Returns ``(q̇ (n,), ok)``; ``ok`` False (non-finite ``A`` or ``b``, a LAPACK failure): the caller runs the
    reference, which says what happens."""
    rows, n = J.shape
    out = np.zeros(n)
    cols = np.empty(n, dtype=np.int64)
    k = 0
    for j in range(n):
        if abs(qd_box[j]) > tiny:
            cols[k] = j
            k += 1
    if k == 0:
        return out, True
    w = np.empty(rows)
    for i in range(rows):
        w[i] = 1.0 if i < 3 else rotation_length
    b = np.empty(rows)
    moving = False
    finite = True
    for i in range(rows):
        b[i] = w[i] * twist[i]
        if abs(b[i]) > tiny:
            moving = True
        if not np.isfinite(b[i]):
            finite = False
    if not moving:
        return out, True
    A = np.empty((k, rows)).T  # Fortran order, as numpy's ``J[:, a]`` gives it: the products' BLAS calls follow
    for i in range(rows):
        for c in range(k):
            v = (w[i] * J[i, cols[c]]) * qd_box[cols[c]]
            A[i, c] = v
            if not np.isfinite(v):
                finite = False
    if not finite:
        return out, False
    s, status = bvls_unit_box(A, b, tol)
    if status < 0:
        return out, False
    upper = 1.0 - 1e-12
    for c in range(k):
        v = s[c]
        v = 1.0 if v > upper else (0.0 if v < 1e-12 else v)
        out[cols[c]] = qd_box[cols[c]] * v
    return out, True


def unit_box_lsq(A: np.ndarray, b: np.ndarray, tol: float = TOL) -> np.ndarray:
    """``(k,)`` ``s`` minimising ``‖A s − b‖²`` over ``0 ≤ s ≤ 1`` for ``A`` ``(m, k)``, ``b`` ``(m,)``: the
    compiled :func:`bvls_unit_box` for finite float64 input (bit for bit the reference here), else — numba
    absent, other input, a LAPACK failure, or inside :func:`reference_solver` — scipy's
    :func:`unit_box_lsq_reference`, which also says what happens to bad input."""
    A = np.asarray(A)
    b = np.asarray(b)
    if (_use_compiled and A.dtype == np.float64 and b.dtype == np.float64 and A.ndim == 2 and b.ndim == 1
            and A.shape[0] == b.shape[0] and A.shape[1] > 0 and np.isfinite(A).all() and np.isfinite(b).all()):
        if not (A.flags.c_contiguous or A.flags.f_contiguous):
            A = np.ascontiguousarray(A)  # what numpy's products do with a strided matrix: a C-ordered copy
        x, status = bvls_unit_box(A, np.ascontiguousarray(b), float(tol))
        if status >= 0:
            return x
    return unit_box_lsq_reference(A, b, tol)


def compiled() -> bool:
    """Whether the compiled solver runs (numba is there and no :func:`reference_solver` block is in effect)."""
    return _use_compiled


@contextlib.contextmanager
def reference_solver():
    """Within this block :func:`unit_box_lsq` (and the hold strategy's step 2) calls scipy (the bench's *before*,
    measured in the same process)."""
    global _use_compiled
    before = _use_compiled
    _use_compiled = False
    try:
        yield
    finally:
        _use_compiled = before


def warm_up() -> None:
    """Compile (first run) or load from the cache (later runs) the solver."""
    if fast_kernels.AVAILABLE:
        A = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
        bvls_unit_box(A, np.array([2.0, -1.0, 0.5]), TOL)
        track_in_box(np.eye(6), np.ones(6), np.ones(6), 0.5, 1e-12, TOL)
