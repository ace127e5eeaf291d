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
from numpy.linalg import _umath_linalg

try:  # numba is a dependency (pyproject); without it the numpy reference runs everywhere
    import numba as _numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _numba = None

AVAILABLE = _numba is not None

if AVAILABLE:  # LAPACK's dgesdd (scipy's, the library numba's own np.linalg.svd calls), with the caller's workspace
    import llvmlite.binding as _llvm
    from numba import types as _nt
    from numba.extending import get_cython_function_address as _cython_address

    # a named symbol, not a pointer constant: compiled code that calls it stays cacheable across processes
    _llvm.add_symbol("whap_console_dgesdd", _cython_address("scipy.linalg.cython_lapack", "dgesdd"))
    _i32p, _f64p = _nt.CPointer(_nt.int32), _nt.CPointer(_nt.float64)
    _dgesdd = _nt.ExternalFunction("whap_console_dgesdd", _nt.void(
        _nt.CPointer(_nt.int8), _i32p, _i32p, _f64p, _i32p, _f64p, _f64p, _i32p, _f64p, _i32p, _f64p, _i32p, _i32p,
        _i32p))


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

    Returns ``(per_joint (5, n), active (2, n), per_sensor (4, m))``: rows ``(qd_f, gain_pos, gain_neg, e_pos,
    e_neg)``, ``(act_pos, act_neg)`` and ``(e_c, k_diag, zd_f, ·)`` (three blocks instead of ten arrays: each
    array handed back to Python costs about as much as a row view).
    """
    m, n = Js.shape
    per_sensor = np.empty((4, m))  # one block per result kind: fewer arrays to hand back to Python
    e_c = per_sensor[0]
    k_diag = per_sensor[1]
    zd_f = per_sensor[2]
    ke = per_sensor[3]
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
    per_joint = np.empty((5, n))
    qd_f = per_joint[0]
    gain_pos = per_joint[1]
    gain_neg = per_joint[2]
    e_pos = per_joint[3]
    e_neg = per_joint[4]
    gain_pos[:] = 1.0
    gain_neg[:] = 1.0
    e_pos[:] = 0.0
    e_neg[:] = 0.0
    active = np.full((2, n), -1, dtype=np.int64)
    act_pos = active[0]
    act_neg = active[1]
    if not any_row:
        for j in range(n):
            qd_f[j] = qd[j]
        return per_joint, active, per_sensor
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
    return per_joint, active, per_sensor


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

# --- the sensor model (sensor_physics.SensorPhysics.shielding + noiseless_readings), fused -------------------
_AXIS_GROUP = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 2], [0, 1, 2]], dtype=np.int64)  # obstacles.AXIS_GROUP
_GROUP_USED = np.array([[1, 0, 0], [1, 1, 0], [1, 1, 1], [1, 1, 1]], dtype=np.int64)
_FIRST_AXIS = np.array([[0, 0, 0], [0, 2, 0], [0, 1, 2], [0, 1, 2]], dtype=np.int64)
_BIG = 1e30  # obstacles._BIG: the half size of an unused group


@_jit
def _whap_distance_pass(pos, rot, opos, kind, half_sizes, local, closest, dist_sq, inside, face):
    """The exact distance of :func:`whap_console.core.obstacles.distance_details` per obstacle ``k`` and point
    ``i``: ``local (K, 3, m)`` the point in the obstacle frame, ``closest (K, 3, m)`` its closest surface point,
    ``dist_sq (K, m)``, ``inside (K, m)``, ``face (K, m)`` (the group of the largest ``|p_g| − H_g``).
    Returns whether any point is inside."""
    k_count = rot.shape[0]
    m = pos.shape[0]
    any_inside = False
    norm = np.empty(3)
    half = np.empty(3)
    scale = np.empty(3)
    for k in range(k_count):
        kc = kind[k]
        for g in range(3):
            half[g] = half_sizes[k, g] if _GROUP_USED[kc, g] else _BIG
        c0 = rot[k, 0, 0] * opos[k, 0] + rot[k, 1, 0] * opos[k, 1] + rot[k, 2, 0] * opos[k, 2]
        c1 = rot[k, 0, 1] * opos[k, 0] + rot[k, 1, 1] * opos[k, 1] + rot[k, 2, 1] * opos[k, 2]
        c2 = rot[k, 0, 2] * opos[k, 0] + rot[k, 1, 2] * opos[k, 1] + rot[k, 2, 2] * opos[k, 2]
        for i in range(m):
            px, py, pz = pos[i, 0], pos[i, 1], pos[i, 2]
            l0 = (rot[k, 0, 0] * px + rot[k, 1, 0] * py + rot[k, 2, 0] * pz) - c0
            l1 = (rot[k, 0, 1] * px + rot[k, 1, 1] * py + rot[k, 2, 1] * pz) - c1
            l2 = (rot[k, 0, 2] * px + rot[k, 1, 2] * py + rot[k, 2, 2] * pz) - c2
            local[k, 0, i] = l0
            local[k, 1, i] = l1
            local[k, 2, i] = l2
            norm[0] = 0.0
            norm[1] = 0.0
            norm[2] = 0.0
            norm[_AXIS_GROUP[kc, 0]] += l0 * l0
            norm[_AXIS_GROUP[kc, 1]] += l1 * l1
            norm[_AXIS_GROUP[kc, 2]] += l2 * l2
            best = 0
            for g in range(3):
                norm[g] = np.sqrt(norm[g])
                scale[g] = half[g] / _maximum(norm[g], half[g])
                if norm[g] - half[g] > norm[best] - half[best]:
                    best = g
            face[k, i] = best
            dsq = 0.0
            for a in range(3):
                la = local[k, a, i]
                ca = la * scale[_AXIS_GROUP[kc, a]]
                closest[k, a, i] = ca
                o = ca - la
                dsq += o * o
            if dsq == 0.0:  # inside or on the surface: onto the nearest face
                any_inside = True
                inside[k, i] = True
                scale[best] = half[best] / _maximum(norm[best], 1e-12)
                dsq = 0.0
                for a in range(3):
                    la = local[k, a, i]
                    ca = la * scale[_AXIS_GROUP[kc, a]]
                    if norm[best] <= 1e-12 and _AXIS_GROUP[kc, a] == best:  # at the group's centre
                        ca = half[best] if a == _FIRST_AXIS[kc, best] else 0.0
                    closest[k, a, i] = ca
                    o = ca - la
                    dsq += o * o
            else:
                inside[k, i] = False
            dist_sq[k, i] = dsq
    return any_inside


@_jit
def whap_readings(pos, nrm, rot, opos, kind, half_sizes, extent, round_radius, round_select, consts,
                  readings, distance):
    """Noiseless WHAP readings ``(m,)`` [V] into ``readings`` and the true signed distance of each sensor
    centre to the nearest obstacle ``(m,)`` [m] into ``distance``: the formulas of
    :meth:`whap_console.core.sensor_physics.SensorPhysics.shielding` (``s_ik = A(d) · G(ρ, h) · Φ``) and
    :meth:`~whap_console.core.sensor_physics.SensorPhysics.noiseless_readings`
    (``V_i = v_bias − full_scale · (1 − Π_k (1 − s_ik))``), one loop over obstacles × sensors.

    ``consts``: ``(far_share, near_share, inv_d_half_sq, half_p, neg_inv_near, w0_sq, kappa_sq,
    neg_half_inv_gamma_sq, neg_inv_rear, v_bias, full_scale)``; ``extent (K, 3)``, ``round_radius (K,)``,
    ``round_select (K,)``: the coverage constants of ``sensor_physics._coverage_constants``.

    Equal to the numpy reference to round-off, not bit for bit: the reference sums its 3-vectors in BLAS
    products and takes numpy's SIMD ``exp``/``tanh``, this loop sums left to right and takes libm's
    (``tests/test_fast_kernels.py`` bounds the difference).
    """
    k_count = rot.shape[0]
    m = pos.shape[0]
    local = np.empty((k_count, 3, m))
    closest = np.empty((k_count, 3, m))
    dist_sq = np.empty((k_count, m))
    inside = np.empty((k_count, m), dtype=np.bool_)
    face = np.empty((k_count, m), dtype=np.int64)
    any_inside = _whap_distance_pass(pos, rot, opos, kind, half_sizes, local, closest, dist_sq, inside, face)
    touching_possible = False
    if any_inside:
        for k in range(k_count):
            for i in range(m):
                if dist_sq[k, i] < 1e-18:
                    touching_possible = True
    far_share, near_share, inv_d_half_sq, half_p = consts[0], consts[1], consts[2], consts[3]
    neg_inv_near, w0_sq, kappa_sq, neg_half_inv_gamma_sq = consts[4], consts[5], consts[6], consts[7]
    neg_inv_rear, v_bias, full_scale = consts[8], consts[9], consts[10]
    for i in range(m):
        readings[i] = 1.0
        distance[i] = np.inf
    lat = np.empty(3)
    for k in range(k_count):
        kc = kind[k]
        r = rot[k]
        for i in range(m):
            nx, ny, nz = nrm[i, 0], nrm[i, 1], nrm[i, 2]
            dsq = dist_sq[k, i]
            d = np.sqrt(dsq)
            if inside[k, i]:
                d = -d
            if d < distance[i] or distance[i] != distance[i]:
                distance[i] = d
            o0 = closest[k, 0, i] - local[k, 0, i]
            o1 = closest[k, 1, i] - local[k, 1, i]
            o2 = closest[k, 2, i] - local[k, 2, i]
            n0 = r[0, 0] * nx + r[1, 0] * ny + r[2, 0] * nz
            n1 = r[0, 1] * nx + r[1, 1] * ny + r[2, 1] * nz
            n2 = r[0, 2] * nx + r[1, 2] * ny + r[2, 2] * nz
            height = o0 * n0 + o1 * n1 + o2 * n2
            dpos_sq = dsq
            if inside[k, i]:
                dpos_sq = 0.0
                height = 0.0
            lateral_sq = _maximum(dpos_sq - height * height, 0.0)
            w_sq = dpos_sq * kappa_sq + w0_sq
            g = np.exp(lateral_sq * (neg_half_inv_gamma_sq / w_sq) - _maximum(height * neg_inv_rear, 0.0))
            x = dpos_sq * inv_d_half_sq
            if half_p == 1.0:
                xp = x
            elif half_p == 2.0:
                xp = x * x
            elif half_p == 3.0:
                xp = x * x * x
            elif half_p == 4.0:
                x2 = x * x
                xp = x2 * x2
            else:
                xp = x ** half_p
            amp = far_share / (1.0 + xp) + near_share * np.exp(np.sqrt(dpos_sq) * neg_inv_near)
            inv_w = 1.0 / np.sqrt(w_sq)
            oo0, oo1, oo2 = o0 * o0, o1 * o1, o2 * o2
            if touching_possible:
                f = 0.5 / _maximum(dsq, 1e-18)
                lat[0] = 0.5 - oo0 * f
                lat[1] = 0.5 - oo1 * f
                lat[2] = 0.5 - oo2 * f
                if dsq < 1e-18:
                    for a in range(3):
                        lat[a] = 0.0 if _AXIS_GROUP[kc, a] == face[k, i] else 0.5
            else:
                f = 0.5 / dsq
                lat[0] = 0.5 - oo0 * f
                lat[1] = 0.5 - oo1 * f
                lat[2] = 0.5 - oo2 * f
            cov = 1.0
            for a in range(3):
                e = extent[k, a] * inv_w
                c = closest[k, a, i] * inv_w
                edge = 1.0 - lat[a] * ((2.0 - np.tanh(e - c)) - np.tanh(e + c))
                cov = edge if a == 0 else cov * edge
            t = np.tanh(round_radius[k] * inv_w)
            b = 1.0 - round_select[k] * lat[2]
            cov = cov * (t * (1.0 - b * (1.0 - t)))
            s = amp * g * cov
            readings[i] = readings[i] * (1.0 - s) if k else 1.0 - s
    for i in range(m):
        readings[i] = (v_bias - full_scale) + full_scale * readings[i]
    return readings, distance


@_jit
def whap_readings_on_links(link_index, position_in_link, normal_in_link, link_rotation, link_translation, rot,
                           opos, kind, half_sizes, extent, round_radius, round_select, consts, readings, distance):
    """:func:`whap_readings` with the sensor poses computed here from their links' placements: sensor ``i`` on
    link ``link_index[i]`` sits at ``R p_i + t`` facing ``R a_i`` (``link_rotation (L, 3, 3)``,
    ``link_translation (L, 3)``; :meth:`~whap_console.core.sensor_skin.SensorSkin.world_poses` to round-off)."""
    m = position_in_link.shape[0]
    pos = np.empty((m, 3))
    nrm = np.empty((m, 3))
    for i in range(m):
        r = link_rotation[link_index[i]]
        t = link_translation[link_index[i]]
        p0, p1, p2 = position_in_link[i, 0], position_in_link[i, 1], position_in_link[i, 2]
        a0, a1, a2 = normal_in_link[i, 0], normal_in_link[i, 1], normal_in_link[i, 2]
        for j in range(3):
            pos[i, j] = (r[j, 0] * p0 + r[j, 1] * p1 + r[j, 2] * p2) + t[j]
            nrm[i, j] = r[j, 0] * a0 + r[j, 1] * a1 + r[j, 2] * a2
    return whap_readings(pos, nrm, rot, opos, kind, half_sizes, extent, round_radius, round_select, consts,
                         readings, distance)



@_jit
def _pinv(a, rcond):
    u, s, vt = np.linalg.svd(a, full_matrices=False)  # LAPACK dgesdd, thin
    cutoff = rcond * s.max()
    for i in range(s.shape[0]):
        s[i] = 1.0 / s[i] if s[i] > cutoff else 0.0
    return vt.T @ (s.reshape(-1, 1) * u.T)


def pinv(a: np.ndarray, rcond: float) -> np.ndarray:
    """``np.linalg.pinv(a, rcond=rcond)`` for a real 2-D float64 ``a`` ``(r, c)``, with numpy's arithmetic — the
    thin SVD (LAPACK's dgesdd), the cutoff ``rcond · σ_max``, the reciprocals and the products ``Vᵀ (σ⁺ Uᵀ)``
    — without its wrapper layers (errstate, dispatch, type promotion: most of a 12 µs call at 3 × 6): compiled
    when numba is there, else numpy's own gufunc called directly. Bit for bit ``np.linalg.pinv``
    (``tests/test_fast_kernels.py``); anything else (other dtypes, stacks, empty arrays, an SVD that did not
    converge or non-finite input) goes to ``np.linalg.pinv`` itself."""
    if type(a) is not np.ndarray or a.dtype != np.float64 or a.ndim != 2 or a.size == 0:
        return np.linalg.pinv(a, rcond=rcond)
    if AVAILABLE:
        try:
            return _pinv(a, float(rcond))
        except Exception:  # non-finite input or no convergence: numpy says what happens
            return np.linalg.pinv(a, rcond=rcond)
    with np.errstate(invalid="ignore"):  # non-convergence fills NaN: then numpy's pinv raises as it would
        u, s, vt = _umath_linalg.svd_s(a, signature="d->ddd")
    if s[0] != s[0]:
        return np.linalg.pinv(a, rcond=rcond)
    cutoff = np.asarray(rcond, dtype=float) * s.max()
    large = s > cutoff
    s = np.divide(1, s, where=large, out=s)
    s[~large] = 0
    return np.matmul(vt.T, np.multiply(s[:, None], u.T))


@_jit
def _aim_twist(jac, rot, skew, direction, speed, jac_ee, rcond):
    jp = np.dot(rot, jac[:3] - np.dot(skew, jac[3:]))
    qd = np.dot(_pinv(jp, rcond), direction * speed)
    return np.dot(jac_ee, qd)


def aim_twist(jac: np.ndarray, rot: np.ndarray, skew: np.ndarray, direction: np.ndarray, speed: float,
              jac_ee: np.ndarray, rcond: float) -> np.ndarray | None:
    """The stress operator's twist (:func:`whap_console.tools.stress._aim_twist`, its readable reference) in one
    compiled call: the world velocity Jacobian of a point ``p`` fixed on a link, ``J_p = R (J_v − [p]× J_ω)``
    ``(3, n)`` (``jac`` the link's ``(6, n)`` Jacobian in its own frame, ``rot`` ``(3, 3)`` its world rotation,
    ``skew`` ``[p]×``), the joint speeds ``q̇ = J_p⁺ (d · speed)`` (``d`` ``(3,)``, :func:`pinv`'s arithmetic) and
    the twist ``J_e q̇`` ``(6,)`` (``jac_ee`` the tool's world Jacobian) — every product numba's BLAS call, as
    numpy's ``@`` (bit for bit, ``tests/test_fast_kernels.py``). None where it does not apply (numba missing,
    other dtypes, non-finite input or an SVD that does not converge): the caller then runs the reference."""
    global _aim_twist_exact
    if not AVAILABLE:
        return None
    if _aim_twist_exact is None:
        _aim_twist_exact = _aim_twist_matches_numpy()
    if not _aim_twist_exact:
        return None
    try:
        return _aim_twist(jac, rot, skew, direction, float(speed), jac_ee, float(rcond)).view(np.float64)
    except Exception:  # types numba does not take, non-finite input, no convergence: the numpy reference decides
        return None


_aim_twist_exact = None  # aim_twist's once-per-process self-check (None: not run yet)


def _aim_twist_matches_numpy(trials: int = 40) -> bool:
    """Whether :func:`aim_twist` gives numpy's bits on this machine (numba's BLAS, scipy's, against numpy's
    own), on seeded random inputs in pinocchio's layouts (row-major Jacobians, a column-major rotation); where it
    does not, the caller's numpy reference runs."""
    rng = np.random.default_rng(16)
    for _ in range(trials):
        jac = rng.normal(size=(6, 6))
        rot = np.asfortranarray(np.linalg.qr(rng.normal(size=(3, 3)))[0])
        p = rng.normal(scale=0.2, size=3)
        skew = np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
        direction = rng.normal(size=3)
        jac_ee = rng.normal(size=(6, 6))
        want = jac_ee @ (np.linalg.pinv(rot @ (jac[:3] - skew @ jac[3:]), rcond=1e-6) @ (direction * 0.5))
        try:
            got = _aim_twist(jac, rot, skew, direction, 0.5, jac_ee, 1e-6)
        except Exception:
            return False
        if not np.array_equal(got, want):
            return False
    return True


@_jit
def reference_velocity(J, x, q, q_lower, q_upper, qd_max, dt, sigma_threshold, lambda_max):
    """Eq. 4 with damping near singularities and the joint limits, as
    :func:`~whap_console.core.differential_ik.reference_joint_velocity` (``weights=None``): the thin SVD
    ``J_e = U Σ Vᵀ`` (LAPACK's dgesdd, the routine scipy's wrapper calls), ``λ²`` from ``σ_min``
    (:func:`~whap_console.core.differential_ik.damping_from_sigma`), ``q̇ = V diag(σ/(σ² + λ²)) Uᵀ ẋ_e`` (BLAS
    products, as numpy's), then :func:`limit_velocity`. Bit for bit the numpy path
    (``tests/test_fast_kernels.py``).

    Returns ``(q̇ (n,), λ², manipulability, scale, limited (n,), near_singular)``.
    """
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    return _damped_solve_limited(J, U, s, Vt, x, q, q_lower, q_upper, qd_max, dt, sigma_threshold, lambda_max)


def svd_workspace(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """The workspace of :func:`thin_svd` for a ``(rows, cols)`` matrix: ``(work (lwork,), ints (8 + 8k,) int32)``
    with LAPACK's own optimal ``lwork`` (the query numba's ``np.linalg.svd`` makes on every call)."""
    from scipy.linalg.lapack import dgesdd_lwork

    lwork, info = dgesdd_lwork(rows, cols, compute_uv=1, full_matrices=0)
    if info != 0:
        raise ValueError(f"dgesdd workspace query failed (info {info})")
    return np.empty(max(int(lwork), 1)), np.zeros(8 + 8 * min(rows, cols), dtype=np.int32)


def pack_fused_constants(rows_in_link, row_index, link_start, sensor_consts, joint_limits, params):
    """The three constant arrays of :func:`control_step` for ``m`` sensors on ``L`` links and ``n`` joints:
    ``(consts float64, ints int32, scratch float64)``; ``consts[:FUSED_PARAMS]`` is the parameter block (a view
    the caller may update: ``P_DT``, ``P_COS_FULL``, ``P_W``…)."""
    m, n = sensor_consts.shape[1], joint_limits.shape[1]
    consts = np.concatenate([np.asarray(params, float).ravel(), np.asarray(joint_limits, float).ravel(),
                             np.asarray(sensor_consts, float).ravel(), np.asarray(rows_in_link, float).ravel()])
    work, svd_ints = svd_workspace(6, n)
    k = min(6, n)
    head = np.zeros(16, dtype=np.int32)
    head[8], head[9], head[10], head[11] = m, n, len(link_start) - 1, work.shape[0]
    ints = np.concatenate([head, np.asarray(link_start, np.int32), np.asarray(row_index, np.int32),
                           np.zeros(8 * k, np.int32)])
    scratch = np.zeros(m * n + work.shape[0] + 6 * n + k + 6 * k + k * n)
    return consts, ints, scratch


@_jit
def thin_svd(a, work, ints):
    """``np.linalg.svd(a, full_matrices=False)`` for a finite ``(r, c)`` float64 ``a``: the same LAPACK dgesdd
    call (``JOBZ = 'S'``, ``a`` copied in Fortran order, ``U``/``Vᵀ`` Fortran-ordered, the optimal ``lwork``),
    bit for bit, without the per-call workspace query (``work``, ``ints`` from :func:`svd_workspace`). Returns
    ``(U (r, k), σ (k,), Vᵀ (k, c), info)``; ``info ≠ 0``: no convergence."""
    m, n = a.shape
    k = min(m, n)
    acpy = np.empty((n, m)).T
    s = np.empty(k)
    u = np.empty((k, m)).T
    vt = np.empty((n, k)).T
    info = _thin_svd_into(a, acpy, s, u, vt, work, ints[:8], ints[8:])
    return u, s, vt, info


@_jit
def _thin_svd_into(a, acpy, s, u, vt, work, lapack_ints, iwork):
    """:func:`thin_svd` into the caller's arrays: ``acpy`` ``(r, c)``, ``u`` ``(r, k)``, ``vt`` ``(k, c)`` Fortran
    ordered, ``s`` ``(k,)``, ``work`` ``(lwork,)``, ``lapack_ints`` (8,) and ``iwork`` (8k,) int32; returns info."""
    m, n = a.shape
    k = min(m, n)
    for i in range(m):  # LAPACK overwrites its input: a copy, in Fortran order
        for j in range(n):
            acpy[i, j] = a[i, j]
    jobz = np.empty(1, dtype=np.int8)
    jobz[0] = 83  # 'S'
    lapack_ints[0], lapack_ints[1], lapack_ints[2], lapack_ints[3] = m, n, m, m
    lapack_ints[4], lapack_ints[5], lapack_ints[6] = k, work.shape[0], 0
    _dgesdd(jobz.ctypes, lapack_ints[0:].ctypes, lapack_ints[1:].ctypes, acpy.ctypes, lapack_ints[2:].ctypes,
            s.ctypes, u.ctypes, lapack_ints[3:].ctypes, vt.ctypes, lapack_ints[4:].ctypes, work.ctypes,
            lapack_ints[5:].ctypes, iwork.ctypes, lapack_ints[6:].ctypes)
    return lapack_ints[6]


@_jit
def _damped_solve_limited(J, U, s, Vt, x, q, q_lower, q_upper, qd_max, dt, sigma_threshold, lambda_max):
    """:func:`reference_velocity` from the SVD ``J = U Σ Vᵀ``."""
    manipulability = 1.0
    for v in s:
        manipulability = manipulability * v
    sigma_min = s[s.shape[0] - 1]
    if sigma_threshold <= 0.0 or sigma_min >= sigma_threshold:
        lam2 = 0.0
    else:
        lam2 = (1.0 - (sigma_min / sigma_threshold) ** 2) * lambda_max ** 2
    rows, cols = J.shape
    s0 = s[0]
    tol = max(rows, cols) * 2.220446049250313e-16 * (s0 if s0 > 0.0 else 1.0)
    f = np.zeros_like(s)
    for i in range(s.shape[0]):
        if s[i] > tol:
            f[i] = s[i] / (s[i] * s[i] + lam2)
    qd = Vt.T @ (f * (U.T @ x))
    out, limited, scale = limit_velocity(qd, q, q_lower, q_upper, qd_max, dt, False)
    return out, lam2, manipulability, scale, limited, sigma_min < sigma_threshold


# --- the fused control step (Controller.step for the strategies that declare it) ---------------------------
#: layout of the fused step's flat result (see :func:`control_step`)
FUSED_STATUS, FUSED_DAMPING, FUSED_MANIPULABILITY, FUSED_SCALE, FUSED_NEAR_SINGULAR, FUSED_KAPPA = 0, 1, 2, 3, 4, 5
FUSED_HEADER = 8
#: per-joint rows after the header, ``n`` values each
FUSED_JOINT_ROWS = ("qd_ref", "qd_filtered", "gain_pos", "gain_neg", "e_q_pos", "e_q_neg", "active_sensor_pos",
                    "active_sensor_neg", "limited")
#: status values: the fused result stands / the generic path must decide (input it does not take, or the
#: strategy's own rule leaves the fast case)
FUSED_OK, FUSED_GENERIC = 0.0, 1.0
#: kernel kinds a strategy may declare (:class:`~whap_console.core.strategies.base.FusedPath`)
FUSED_EQ14, FUSED_EQ14_DIRECTION = 0, 1
#: indices into the fused step's float parameters
P_DT, P_SIGMA, P_LAMBDA, P_EPS, P_SNAP, P_D_MIN, P_D_FAR, P_COS_FULL, P_TINY, P_W = 0, 1, 2, 3, 4, 5, 6, 7, 8, 9
P_LOOP_PRODUCTS = P_W + 6  # 1.0: Eq. 15's products by _rows_times_jacobian (equal to numpy's here), 0.0: BLAS
FUSED_PARAMS = P_LOOP_PRODUCTS + 1

_loop_products_ok: dict = {}  # (k, n) -> the loop gives numpy's bits on this machine


def loop_products_match_numpy(shapes, trials: int = 100) -> bool:
    """Whether :func:`_rows_times_jacobian` gives numpy's ``(k, 6) @ (6, n)`` bit for bit on this machine for
    every ``(k, n)`` of ``shapes`` (its BLAS's dgemm kernel sums in that order — measured here for k ≥ 2; a
    single row goes another way), on seeded random blocks with zero, tiny and large entries; once per shape
    and process."""
    ok = True
    for k, n in shapes:
        key = (int(k), int(n))
        hit = _loop_products_ok.get(key)
        if hit is None:
            rng = np.random.default_rng(15)
            hit = True
            for _ in range(trials):
                rows = rng.normal(scale=rng.choice([1e-3, 1.0, 50.0]), size=key[:1] + (6,))
                jql = rng.normal(size=(6, key[1])) * (rng.random((6, key[1])) > 0.2)
                out = np.empty(key)
                _rows_times_jacobian(rows, 0, key[0], jql, np.arange(key[0]), out)
                if not np.array_equal(out, rows @ jql):
                    hit = False
                    break
            _loop_products_ok[key] = hit
        ok = ok and hit
    return ok


def _jit_fma(fn):
    if _numba is None:
        return fn
    return _numba.njit(cache=True, nogil=True, fastmath={"contract"})(fn)


@_jit_fma
def _rows_times_jacobian(rows, s, e, jql, row_index, J):
    """``J[row_index[r]] = rows[r] @ jql`` for ``r`` in ``[s, e)`` (Eq. 15 for one link: ``J_cl`` rows ``(·, 6)``
    times ``J_ql`` ``(6, n)``), each entry one fused multiply-add chain over the 6 twist components — the order
    OpenBLAS's dgemm kernels sum in, so the same bits as numpy's ``@`` where :func:`loop_products_match_numpy`
    says so (the fused step checks it once per process and otherwise calls BLAS itself)."""
    n = jql.shape[1]
    for r in range(s, e):
        dst = row_index[r]
        for j in range(n):
            acc = 0.0
            for k in range(6):
                acc += rows[r, k] * jql[k, j]
            J[dst, j] = acc


@_jit
def control_step(jac_ee, link_jacobians, readings, valid, q, twist, kind, consts, ints, scratch):
    """One control cycle in one call (beyond the paper: the same equations, fused), ``m`` sensors, ``n`` joints:

    1. Eq. 4 (:func:`reference_velocity`: damped SVD inverse of ``J_e`` ``(6, n)``, joint limits) → ``q̇_r``;
    2. Eq. 15–16 per link ``l``: ``J[rows of l] = J_cl J_ql`` — ``rows_in_link (m, 6)`` the constant ``J_cl``
       rows grouped by link (``link_start (L + 1,)``), ``link_jacobians`` the ``L`` ``(6, n)`` ``J_ql`` (frame
       LOCAL), ``row_index (m,)`` where each grouped row goes in sensor order;
    3. Eq. 9 inverted: the distance estimate ``d_i = d_min + (c_i − c_min,i)·slope_i`` clipped to ``[0, d_far]``;
    4. Eq. 5 and Eq. 10–14 (:func:`eq14_core` on ``J`` with ``|J_ij| < eps`` and the rows of untrusted sensors
       (``valid`` False) zeroed, and ``ż_r = J q̇_r``) → ``q̇_14``;
    5. ``kind`` :data:`FUSED_EQ14_DIRECTION` (strategy ``whap_hold``): the direction cosine κ of the executed
       twist ``L J_e q̇_14`` against the command ``L ẋ_e`` (``L`` = ``params[P_W:]``); κ < κ_1 leaves the case
       to the strategy itself (status :data:`FUSED_GENERIC`);
    6. the controller's final clamp (:func:`limit_velocity`, non-finite → 0) → ``q̇_f``.

    The per-cycle inputs come first, then the controller's constants and scratch in three arrays
    (:func:`pack_fused_constants`: fewer arguments, a cheaper call). Every matrix product is a BLAS call
    (numba's ``np.dot``), as numpy's ``@`` in the reference, so the result is bit for bit the numpy path's
    (``tests/test_fused_step.py``). Inputs it does not take — sizes that are
    not the controller's, a non-finite ``q``, twist or trusted reading, an SVD that does not converge — give
    status :data:`FUSED_GENERIC`.

    Inside ``consts``: ``params`` (see ``P_*``), ``joint_limits (3, n)`` (``q_lower, q_upper, qd_max``),
    ``sensor_consts (4, m)`` (``c_max, c_min, c_max − c_min, slope`` [V, V, V, m/V]) and ``rows_in_link``; in
    ``ints``: LAPACK's scalars, ``m, n, L, lwork``, ``link_start``, ``row_index``, dgesdd's ``iwork``; in
    ``scratch``: the masked ``J`` ``(m, n)`` and the SVD's workspace and results.

    Returns one fresh flat float64 array: the header (``FUSED_*`` scalars), the per-joint rows
    :data:`FUSED_JOINT_ROWS` (indices and flags as floats), the distance estimate ``(m,)`` and ``J`` ``(m, n)``
    (row-major, unmasked).
    """
    m, n, n_links, lwork = np.intp(ints[8]), np.intp(ints[9]), np.intp(ints[10]), np.intp(ints[11])
    base = FUSED_HEADER + 9 * n
    out = np.zeros(base + m + m * n)
    k = min(6, n)
    sizes_ok = readings.shape[0] == m and valid.shape[0] == m and q.shape[0] == n and twist.shape[0] == 6 \
        and jac_ee.shape[0] == 6 and jac_ee.shape[1] == n and len(link_jacobians) == n_links \
        and consts.shape[0] == FUSED_PARAMS + 3 * n + 10 * m and ints.shape[0] == 16 + n_links + 1 + m + 8 * k \
        and scratch.shape[0] == m * n + lwork + 6 * n + k + 6 * k + k * n
    for link in range(len(link_jacobians)):
        sizes_ok = sizes_ok and link_jacobians[link].shape[0] == 6 and link_jacobians[link].shape[1] == n
    if not sizes_ok:  # not the controller's robot and skin: the generic path says what happens
        out[FUSED_STATUS] = FUSED_GENERIC
        return out
    for j in range(n):
        if not np.isfinite(q[j]):
            out[FUSED_STATUS] = FUSED_GENERIC
            return out
    for j in range(twist.shape[0]):
        if not np.isfinite(twist[j]):
            out[FUSED_STATUS] = FUSED_GENERIC
            return out
    all_valid = True
    for i in range(m):
        if valid[i]:
            if not np.isfinite(readings[i]):
                out[FUSED_STATUS] = FUSED_GENERIC
                return out
        else:
            all_valid = False
    # the controller's constants (pack_fused_constants)
    params = consts[:FUSED_PARAMS]
    o = FUSED_PARAMS
    joint_limits = consts[o:o + 3 * n].reshape((3, n))
    o += 3 * n
    sensor_consts = consts[o:o + 4 * m].reshape((4, m))
    o += 4 * m
    rows_in_link = consts[o:o + 6 * m].reshape((m, 6))
    link_start = ints[16:17 + n_links]
    row_index = ints[17 + n_links:17 + n_links + m]
    iwork = ints[17 + n_links + m:]
    Js = scratch[:m * n].reshape((m, n))
    o = m * n
    svd_work = scratch[o:o + lwork]
    o += lwork
    acpy = scratch[o:o + 6 * n].reshape((n, 6)).T
    o += 6 * n
    sv = scratch[o:o + k]
    o += k
    U = scratch[o:o + 6 * k].reshape((k, 6)).T
    o += 6 * k
    Vt = scratch[o:o + k * n].reshape((n, k)).T
    dt = params[P_DT]
    q_lower = joint_limits[0]
    q_upper = joint_limits[1]
    qd_max = joint_limits[2]
    # 1. Eq. 4 (reference_velocity, with the SVD's workspace handed in)
    for i in range(jac_ee.shape[0]):
        for j in range(n):
            if not np.isfinite(jac_ee[i, j]):
                out[FUSED_STATUS] = FUSED_GENERIC
                return out
    info = _thin_svd_into(jac_ee, acpy, sv, U, Vt, svd_work, ints[:8], iwork)
    if info != 0:  # no convergence: numpy's path says what happens
        out[FUSED_STATUS] = FUSED_GENERIC
        return out
    qd_ref, lam2, manip, scale, limited, near = _damped_solve_limited(jac_ee, U, sv, Vt, twist, q, q_lower, q_upper,
                                                                      qd_max, dt, params[P_SIGMA], params[P_LAMBDA])
    # 2. Eq. 15-16, J (m, n) into the result
    J = out[base + m:].reshape((m, n))
    for link in range(len(link_jacobians)):
        s, e = link_start[link], link_start[link + 1]
        if params[P_LOOP_PRODUCTS] != 0.0:  # checked equal to numpy's product on this machine
            _rows_times_jacobian(rows_in_link, s, e, link_jacobians[link], row_index, J)
        else:
            block = np.dot(rows_in_link[s:e], link_jacobians[link])
            for r in range(e - s):
                dst = row_index[s + r]
                for j in range(n):
                    J[dst, j] = block[r, j]
    # 3. Eq. 9 inverted
    c_max = sensor_consts[0]
    c_min = sensor_consts[1]
    dc = sensor_consts[2]
    slope = sensor_consts[3]
    d_min, d_far = params[P_D_MIN], params[P_D_FAR]
    for i in range(m):
        d = d_min + (readings[i] - c_min[i]) * slope[i]
        out[base + i] = _minimum(_maximum(d, 0.0), d_far)
    # 4. Eq. 5, 10-14
    eps = params[P_EPS]
    for i in range(m):
        ok = valid[i]
        for j in range(n):
            v = J[i, j]
            Js[i, j] = v if (ok and abs(v) >= eps) else 0.0
    zd_ref = np.dot(Js, qd_ref)
    if all_valid:
        c_used = readings
    else:  # an untrusted row limits nothing: e_ic = 0 (its J row is 0 too, so K_ii = 0)
        c_used = readings.copy()
        for i in range(m):
            if not valid[i]:
                c_used[i] = c_max[i]
    per_joint, active, _ = eq14_core(Js, zd_ref, c_used, c_max, dc, qd_ref, params[P_SNAP])
    qd14 = per_joint[0]
    # 5. whap_hold's test: does Eq. 14's answer still execute the commanded direction?
    kappa = 1.0
    if kind == FUSED_EQ14_DIRECTION:
        w = params[P_W:P_W + jac_ee.shape[0]]
        done = w * np.dot(jac_ee, qd14)
        want = w * twist
        nd = np.sqrt(np.dot(done, done))
        nw = np.sqrt(np.dot(want, want))
        tiny = params[P_TINY]
        if not (nd <= tiny or nw <= tiny):
            kappa = np.dot(done, want) / (nd * nw)
        if not kappa >= params[P_COS_FULL]:
            out[FUSED_STATUS] = FUSED_GENERIC
            return out
    # 6. the controller's clamp
    qd_f, _, _ = limit_velocity(qd14, q, q_lower, q_upper, qd_max, dt, True)
    out[FUSED_STATUS] = FUSED_OK
    out[FUSED_DAMPING] = lam2
    out[FUSED_MANIPULABILITY] = manip
    out[FUSED_SCALE] = scale
    out[FUSED_NEAR_SINGULAR] = 1.0 if near else 0.0
    out[FUSED_KAPPA] = kappa
    h = FUSED_HEADER
    for j in range(n):
        out[h + j] = qd_ref[j]
        out[h + n + j] = qd_f[j]
        out[h + 2 * n + j] = per_joint[1, j]
        out[h + 3 * n + j] = per_joint[2, j]
        out[h + 4 * n + j] = per_joint[3, j]
        out[h + 5 * n + j] = per_joint[4, j]
        out[h + 6 * n + j] = active[0, j]
        out[h + 7 * n + j] = active[1, j]
        out[h + 8 * n + j] = 1.0 if limited[j] else 0.0
    return out


def warm_up() -> float:
    """Compile (first run) or load from the cache (later runs) every kernel; returns the seconds it took."""
    t0 = time.perf_counter()
    J = np.array([[0.1, -0.2], [1e-12, 0.3]])
    out = np.empty_like(J)
    mask_small(J, 1e-9, out)
    v = np.ones(2)
    eq14_prepare(J, v, v, 1e-9, True, out)
    eq14_prepare(J, v, v, 1e-9, False, out)
    fixed = v.copy()
    fixed.setflags(write=False)  # c_max and its span are a skin's calibration: read-only arrays
    eq14_core(out, out @ v, v * 0.5, fixed, fixed, v, 1e-12)
    limit_velocity(v, v * 0.0, -v, v, v, 0.01, True)
    jac = np.eye(6)
    reference_velocity(jac, np.ones(6), np.zeros(6), -np.ones(6), np.ones(6), np.ones(6), 0.01, 0.04, 0.05)
    pinv(np.ones((3, 6)), 1e-6)
    loop_products_match_numpy([(2, 6)], trials=1)
    params = np.zeros(FUSED_PARAMS)
    params[P_DT], params[P_SIGMA], params[P_LAMBDA], params[P_D_FAR], params[P_W:] = 0.01, 0.04, 0.05, 1.0, 1.0
    packed = pack_fused_constants(np.ones((2, 6)), np.arange(2), np.arange(3), np.ones((4, 2)), np.ones((3, 6)), params)
    for kind in (FUSED_EQ14, FUSED_EQ14_DIRECTION):  # the skin on two links (the PUMA's), every sensor valid
        control_step(jac, (jac.copy(), jac.copy()), np.ones(2), np.ones(2, np.bool_), np.zeros(6), np.ones(6), kind,
                     *packed)
    pos = np.zeros((1, 3))
    whap_readings(pos, pos + 1.0, np.eye(3)[None], pos + 0.5, np.zeros(1, np.int64), pos + 0.1, pos + 0.1,
                  np.ones(1), np.zeros(1), np.ones(11), np.empty(1), np.empty(1))
    whap_readings_on_links(np.zeros(1, np.int64), pos, pos + 1.0, np.eye(3)[None], pos, np.eye(3)[None],
                           pos + 0.5, np.zeros(1, np.int64), pos + 0.1, pos + 0.1, np.ones(1), np.zeros(1),
                           np.ones(11), np.empty(1), np.empty(1))
    from whap_console.core import box_lsq, hold_kernels  # whap_hold's (their own modules: they import this one)
    from whap_console.core.strategies import edge_points

    box_lsq.warm_up()
    hold_kernels.matches_numpy()  # whap_hold's tail: compiled or loaded, and checked once against numpy's form
    edge_points.warm_up()  # whap_hold's edge guard
    return time.perf_counter() - t0


_warm = False


def ensure_warm() -> None:
    """:func:`warm_up` once per process (the controller calls it when it is built, so that its first step —
    e.g. a console's first period — does not pay for loading the kernels)."""
    global _warm
    if AVAILABLE and not _warm:
        warm_up()
        _warm = True
