"""Compiled kernels for the control step's hot path (numba, ``cache=True``), beyond the paper.

The control step at 49 sensors is dominated by the Python overhead of ~80 small numpy calls (each costs
about as much as the arithmetic it does). The element-wise parts of the WHAP filter (Eq. 11–14, with Eq. 10's
``ż_f``) and of the joint-limit clamp run here as two loops each, compiled once by numba and cached on disk
(``__pycache__``), so a later process only loads them.

What stays in numpy, on purpose: every matrix product (``J q̇_r`` of Eq. 5, the SVD solve of Eq. 4, Eq. 15's
``J_cl J_ql``). numpy's products go through its BLAS, whose summation order a loop (or numba's own BLAS
binding) does not reproduce to the last bit; keeping them there keeps every result of the control step —
and so a whole simulation — bit for bit equal to the numpy reference (``tests/test_fast_kernels.py``).

The readable, vectorised form of each equation stays in :mod:`whap_console.core.whap_filter` and
:mod:`whap_console.core.differential_ik`; it is what runs when numba is not installed (``AVAILABLE`` is then
False), for invalid rows, non-finite inputs and checked calls. The loops below follow numpy's element-wise
semantics exactly: ``np.maximum(a, b)`` is ``a if a >= b or a is NaN else b`` and ``np.minimum`` likewise.
"""

from __future__ import annotations

import time

import numpy as np

try:  # numba is a dependency (pyproject); without it the numpy reference runs everywhere
    import numba as _numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _numba = None

AVAILABLE = _numba is not None


def _jit(fn):
    if _numba is None:
        return fn
    return _numba.njit(cache=True, nogil=True)(fn)


@_jit
def _maximum(a, b):
    return a if (a >= b or a != a) else b  # np.maximum, NaN-propagating


@_jit
def _minimum(a, b):
    return a if (a <= b or a != a) else b  # np.minimum, NaN-propagating


@_jit
def mask_small(J, eps, out):
    """``out = where(|J| >= eps, J, 0)`` ``(m, n)``: entries of the sensor Jacobian below ``eps`` [m/rad]
    count as zero (the joint does not move the sensor)."""
    m, n = J.shape
    for i in range(m):
        for j in range(n):
            v = J[i, j]
            out[i, j] = v if abs(v) >= eps else 0.0
    return out


@_jit
def eq14_prepare(J, c, qd, eps, check_jacobian, out):
    """:func:`mask_small` into ``out``, and whether the inputs suit :func:`eq14_core`: every reading ``c``
    ``(m,)`` and every ``q̇_r`` ``(n,)`` finite (and ``J`` when ``check_jacobian``). False: leave it to numpy."""
    for i in range(c.shape[0]):
        if not np.isfinite(c[i]):
            return False
    for j in range(qd.shape[0]):
        if not np.isfinite(qd[j]):
            return False
    m, n = J.shape
    for i in range(m):
        for j in range(n):
            v = J[i, j]
            if check_jacobian and not np.isfinite(v):
                return False
            out[i, j] = v if abs(v) >= eps else 0.0
    return True


@_jit
def eq14_core(Js, zd_ref, c, c_max, dc, qd, snap):
    """Eq. 10–14 for valid sensors with finite readings, given ``J`` (masked, ``(m, n)``) and
    ``ż_r = J q̇_r`` ``(m,)`` [m/s] computed by numpy.

    Per sensor ``i``: ``e_ic = clip(c_imax − c_i, 0, Δc_i)`` [V], ``K_ii = max(ż_ir, 0)/Δc_i`` (Eq. 13),
    ``ż_if = max(ż_ir, 0) · clip(1 − e_ic/Δc_i, 0, 1)`` (Eq. 10). Per joint ``j`` and direction (Eq. 14)::

        e_j,qpos = max_i ( K_ii e_ic / J_ij | J_ij > 0, K_ii e_ic > 0 )   (first arg-max row is the active one)
        e_j,qneg = max_i (−K_ii e_ic / J_ij | J_ij < 0, K_ii e_ic > 0 )
        q̇_fj = max(q̇_rj − e_j,qpos, 0) if q̇_rj > 0;  min(q̇_rj + e_j,qneg, 0) if q̇_rj < 0;  0 otherwise

    with the round-off snap ``|q̇_fj| ≤ snap |q̇_rj| → 0`` and the Fig. 6b gains ``q̇_fj/q̇_rj`` clipped to
    ``[0, 1]`` in the commanded direction (1 in the other). If no sensor is both nearer than ``d_max`` and
    approaching, ``q̇_f = q̇_r`` exactly.

    Returns ``(qd_f, gain_pos, gain_neg, e_pos, e_neg, act_pos, act_neg, e_c, k_diag, zd_f)``.
    """
    m, n = Js.shape
    e_c = np.empty(m)
    k_diag = np.empty(m)
    zd_f = np.empty(m)
    ke = np.empty(m)
    any_row = False
    for i in range(m):
        e = _minimum(_maximum(c_max[i] - c[i], 0.0), dc[i])
        e_c[i] = e
        zp = _maximum(zd_ref[i], 0.0)
        k = zp / dc[i]
        k_diag[i] = k
        ke[i] = k * e
        if ke[i] > 0.0:
            any_row = True
        zd_f[i] = zp * _minimum(_maximum(1.0 - e / dc[i], 0.0), 1.0)
    qd_f = np.empty(n)
    gain_pos = np.ones(n)
    gain_neg = np.ones(n)
    e_pos = np.zeros(n)
    e_neg = np.zeros(n)
    act_pos = np.full(n, -1, dtype=np.int64)
    act_neg = np.full(n, -1, dtype=np.int64)
    if not any_row:
        for j in range(n):
            qd_f[j] = qd[j]
        return qd_f, gain_pos, gain_neg, e_pos, e_neg, act_pos, act_neg, e_c, k_diag, zd_f
    for j in range(n):
        best_p = 0.0
        best_n = 0.0
        for i in range(m):
            if ke[i] > 0.0:
                a = Js[i, j]
                if a > 0.0:
                    r = ke[i] / a
                    if r > best_p:
                        best_p = r
                        act_pos[j] = i
                elif a < 0.0:
                    r = -(ke[i] / a)
                    if r > best_n:
                        best_n = r
                        act_neg[j] = i
        e_pos[j] = best_p
        e_neg[j] = best_n
        q = qd[j]
        if q > 0.0:
            v = _maximum(q - best_p, 0.0)
        elif q < 0.0:
            v = _minimum(q + best_n, 0.0)
        else:
            v = 0.0
        if abs(v) <= snap * abs(q):
            v = 0.0
        qd_f[j] = v
        if q != 0.0:
            ratio = _minimum(_maximum(v / q, 0.0), 1.0)
            if q > 0.0:
                gain_pos[j] = ratio
            else:
                gain_neg[j] = ratio
    return qd_f, gain_pos, gain_neg, e_pos, e_neg, act_pos, act_neg, e_c, k_diag, zd_f


@_jit
def limit_velocity(qd, q, q_lower, q_upper, qd_max, dt, zero_non_finite):
    """Joint position then speed limits on ``q̇`` ``(n,)`` [rad/s], as
    :func:`~whap_console.core.differential_ik.limit_joint_velocity`: clamp to
    ``[min((q_lower − q)/dt, 0), max((q_upper − q)/dt, 0)]``, then scale the whole vector by
    ``min(1, min_j qd_max_j/|q̇_j|)``. ``zero_non_finite``: a non-finite ``q̇_j`` becomes 0 first.

    Returns ``(q̇, limited (n,) bool, scale)``.
    """
    n = qd.shape[0]
    out = np.empty(n)
    limited = np.zeros(n, dtype=np.bool_)
    scale = np.inf
    for j in range(n):
        v = qd[j]
        if zero_non_finite and not np.isfinite(v):
            v = 0.0
        up = _maximum((q_upper[j] - q[j]) / dt, 0.0)
        down = _minimum((q_lower[j] - q[j]) / dt, 0.0)
        cl = _minimum(_maximum(v, down), up)
        limited[j] = cl != v
        out[j] = cl
        a = abs(cl)
        if a > qd_max[j]:
            s = qd_max[j] / a
            if s < scale:
                scale = s
    if scale == np.inf:
        scale = 1.0
    else:
        for j in range(n):
            out[j] = out[j] * scale
    for j in range(n):
        out[j] = _minimum(_maximum(out[j], -qd_max[j]), qd_max[j])
    return out, limited, scale


def warm_up() -> float:
    """Compile (first run) or load from the cache (later runs) every kernel; returns the seconds it took."""
    t0 = time.perf_counter()
    J = np.array([[0.1, -0.2], [1e-12, 0.3]])
    out = np.empty_like(J)
    mask_small(J, 1e-9, out)
    v = np.ones(2)
    eq14_prepare(J, v, v, 1e-9, True, out)
    eq14_prepare(J, v, v, 1e-9, False, out)
    eq14_core(out, out @ v, v * 0.5, v, v, v, 1e-12)
    limit_velocity(v, v * 0.0, -v, v, v, 0.01, True)
    return time.perf_counter() - t0


_warm = False


def ensure_warm() -> None:
    """:func:`warm_up` once per process (the controller calls it when it is built, so that its first step —
    e.g. a console's first period — does not pay for loading the kernels)."""
    global _warm
    if AVAILABLE and not _warm:
        warm_up()
        _warm = True
