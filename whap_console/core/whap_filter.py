"""The WHAP filter: sensor readings -> per-joint velocity limits (Feddema & Novak, Eq. 6–14).

Notation (``m`` sensors, ``n`` joints):

* ``J`` ``(m, n)`` — the sensor Jacobian of Eq. 5/15: row ``i`` maps ``q̇`` [rad/s] to ``ż_i`` [m/s], the
  velocity of sensor ``i`` along its outward normal (approach vector). ``ż_i > 0`` = moving toward what the
  sensor faces.
* ``c`` ``(m,)`` — readings [V]; lower = closer. ``c_max`` is the reading at ``d_max`` (slowdown starts),
  ``c_min`` the reading at ``d_min`` (motion toward the obstacle must stop), ``c_max > c_min`` (Eq. 9).
* ``q̇_r`` ``(n,)`` — the operator's reference joint velocity (Eq. 4) [rad/s]; ``ż_r = J q̇_r`` (Eq. 5).

Two solutions of the inequality ``ż_f ≥ J q̇_f`` (Eq. 7) are provided:

* :func:`whap_filter_eq14` — the paper's WHAP filter (Eq. 11–14): sensor errors ``e_c`` are mapped to
  per-joint, per-direction velocity errors ``e_q`` by a column maximisation. This is what the paper runs.
* :func:`whap_filter_eq8` — the "rather conservative" two-step solution (Eq. 10 then Eq. 8) that splits
  each sensor's allowed approach speed evenly over the ``w_i`` joints that move it.

Both are pure numpy, vectorised over sensors and joints, never produce repulsion (``q̇_r = 0`` gives
``q̇_f = 0``, §4), and only ever shrink a joint's speed toward zero without changing its sign.

What each guarantees (verified by ``tests/test_whap_filter.py``):

* Eq. 8 satisfies Eq. 7 exactly for every sensor nearer than ``d_max`` (any number of sensors), with
  ``ż_if = max(ż_ir, 0)·(c_i − c_imin)/(c_imax − c_imin)`` ≥ 0 (Eq. 10).
* Eq. 14 satisfies Eq. 7 for a *single* sensor; with several sensors it need not (a joint zeroed for one
  sensor may have been moving another sensor away), see the module tests for a concrete case. It is a
  per-joint heuristic: "a solution which considers each joint independently" (§4).
* For a single sensor whose Jacobian row has one non-zero entry both give the linear slowdown of Eq. 6/10,
  ``q̇_f = q̇_r (c − c_min)/(c_max − c_min)``. Otherwise neither is uniformly more conservative than the
  other: Eq. 14 asks *each* joint moving a sensor toward the obstacle to remove the sensor's *whole* excess
  approach speed ``K_ii e_ic`` on its own, Eq. 8 shares the allowed speed ``ż_if`` among ``w_i`` joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from whap_console.core.errors import WhapError

#: ``|J_ij|`` below this [m/rad] is treated as zero (the joint does not move the sensor).
JACOBIAN_EPS = 1e-9

#: A filtered speed within this fraction of the command is round-off of a full stop and is set to 0.
_SNAP = 1e-12


class WhapFilterInputError(WhapError, ValueError):
    """Programming misuse of the WHAP filter: wrong shapes or an impossible calibration."""


@dataclass
class WhapFilterResult:
    """Output of :func:`whap_filter_eq14` / :func:`whap_filter_eq8` (``m`` sensors, ``n`` joints).

    Attributes:
        qd_filtered: ``(n,)`` filtered joint velocity ``q̇_f`` [rad/s].
        gain_pos: ``(n,)`` filter value in [0, 1] for motion in the + direction (Fig. 6b):
            ``q̇_fj / q̇_rj`` when ``q̇_rj > 0``; 1 when the + direction is not being commanded (the
            filter's limit depends on the command through ``K = ż_r/(c_max − c_min)``, Eq. 13, so an
            uncommanded direction has no defined value and is reported unrestricted).
        gain_neg: ``(n,)`` same for the − direction (``q̇_fj / q̇_rj`` when ``q̇_rj < 0``, else 1).
        e_q_pos: ``(n,)`` ≥ 0 [rad/s]. Eq. 14: ``e_j,qpos`` itself (defined for every joint, may exceed
            ``q̇_rj``). Eq. 8: the speed removed from a + command, ``max(q̇_rj, 0) − max(q̇_fj, 0)``.
        e_q_neg: ``(n,)`` ≥ 0 [rad/s], the − direction counterpart.
        active_sensor_pos: ``(n,)`` int: the sensor that sets joint ``j``'s + limit (Eq. 14: the arg-max row
            with ``e > 0``; Eq. 8: the arg-min bounding row nearer than ``d_max``); −1 if none.
        active_sensor_neg: ``(n,)`` int, same for the − direction.
        e_c: ``(m,)`` sensor error ``c_max − c`` clipped to ``[0, c_max − c_min]`` [V] (0 for invalid rows).
        k_diag: ``(m,)`` ``K_ii = max(ż_ir, 0)/(c_imax − c_imin)`` [m/s per V] (Eq. 13; 0 for invalid rows).
        zd_ref: ``(m,)`` ``ż_r = J q̇_r`` (Eq. 5) [m/s] (0 for invalid rows).
        zd_filtered: ``(m,)`` allowed approach speed ``ż_f = max(ż_r, 0)(c − c_min)/(c_max − c_min)`` ≥ 0
            (Eq. 10) [m/s]; a constraint only for rows with ``e_c > 0`` (nearer than ``d_max``).
        qd_upper: ``(n,)`` Eq. 8 only: upper bound on ``q̇_f`` (≥ 0, ``inf`` if unbounded) [rad/s].
        qd_lower: ``(n,)`` Eq. 8 only: lower bound on ``q̇_f`` (≤ 0, ``-inf`` if unbounded) [rad/s].
    """

    qd_filtered: np.ndarray
    gain_pos: np.ndarray
    gain_neg: np.ndarray
    e_q_pos: np.ndarray
    e_q_neg: np.ndarray
    active_sensor_pos: np.ndarray
    active_sensor_neg: np.ndarray
    e_c: np.ndarray
    k_diag: np.ndarray
    zd_ref: np.ndarray | None = None
    zd_filtered: np.ndarray | None = None
    qd_upper: np.ndarray | None = None
    qd_lower: np.ndarray | None = None


@dataclass
class _Prepared:
    J: np.ndarray  # (m, n), invalid rows and |J_ij| < eps zeroed
    qd_ref: np.ndarray  # (n,)
    dc: np.ndarray  # (m,) c_max - c_min (1 for invalid rows)
    e_c: np.ndarray  # (m,) in [0, dc], 0 for invalid rows
    g: np.ndarray  # (m,) (c - c_min)/(c_max - c_min) clipped to [0, 1], 1 for invalid rows
    zd_ref: np.ndarray  # (m,)
    k_diag: np.ndarray  # (m,)
    valid: np.ndarray  # (m,) bool


def _vector(name: str, x, size: int) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (size,):
        raise WhapFilterInputError(f"{name} must have shape ({size},), got {a.shape}")
    return a


def _prepare_fast(J, c, cmax, cmin, qd, eps: float) -> _Prepared | None:
    """The common case (all sensors valid, finite readings): the same arithmetic with fewer passes."""
    if c.size == 0 or not np.isfinite(c).all():
        return None
    dc = cmax - cmin
    if not (dc > 0.0).all():
        return None
    Js = np.where(np.abs(J) >= eps, J, 0.0)
    e_c = np.minimum(np.maximum(cmax - c, 0.0), dc)
    zd_ref = Js @ qd
    k_diag = np.maximum(zd_ref, 0.0) / dc
    return _Prepared(J=Js, qd_ref=qd, dc=dc, e_c=e_c, g=None, zd_ref=zd_ref, k_diag=k_diag,
                     valid=_ALL_VALID)


_ALL_VALID = None  # marker: every row valid (the fast path)


def _prepare(sensor_jacobian, readings, c_max, c_min, qd_ref, valid, eps: float, fast: bool = True) -> _Prepared:
    if fast and (valid is None or (type(valid) is np.ndarray and valid.dtype == bool and valid.all())) \
            and type(sensor_jacobian) is np.ndarray and sensor_jacobian.ndim == 2:
        m, n = sensor_jacobian.shape
        c, cmax, cmin, qd = (v if type(v) is np.ndarray and v.dtype == np.float64 else np.asarray(v, dtype=float)
                             for v in (readings, c_max, c_min, qd_ref))
        if c.shape == cmax.shape == cmin.shape == (m,) and qd.shape == (n,) and np.isfinite(qd).all() \
                and (valid is None or valid.shape == (m,)) \
                and np.isfinite(sensor_jacobian).all():
            fast = _prepare_fast(sensor_jacobian, c, cmax, cmin, qd, eps)
            if fast is not None:
                return fast
    J = np.asarray(sensor_jacobian, dtype=float)
    if J.ndim != 2:
        raise WhapFilterInputError(f"sensor_jacobian must be 2-D (m, n), got shape {J.shape}")
    m, n = J.shape
    c = _vector("readings", readings, m)
    cmax = _vector("c_max", c_max, m)
    cmin = _vector("c_min", c_min, m)
    qd = _vector("qd_ref", qd_ref, n)
    if not np.all(np.isfinite(qd)):
        raise WhapFilterInputError("qd_ref must be finite")
    if valid is None:
        ok = np.ones(m, dtype=bool)
    else:
        ok = np.asarray(valid)
        if ok.shape != (m,):
            raise WhapFilterInputError(f"valid must have shape ({m},), got {ok.shape}")
        ok = ok.astype(bool)
    # Invalid rows may hold NaN anywhere: replace them by neutral values before any arithmetic.
    cmax_s = np.where(ok, cmax, 1.0)
    cmin_s = np.where(ok, cmin, 0.0)
    dc = cmax_s - cmin_s
    if not (np.all(np.isfinite(dc)) and np.all(dc > 0.0)):
        bad = np.flatnonzero(~(np.isfinite(dc) & (dc > 0.0)))
        raise WhapFilterInputError(f"calibration needs finite c_max > c_min for valid sensors; bad rows {bad.tolist()}")
    J_ok = ok[:, None] & np.isfinite(J)
    if np.any(ok[:, None] & ~np.isfinite(J)):
        raise WhapFilterInputError("sensor_jacobian has non-finite entries in valid rows")
    Js = np.where(J_ok & (np.abs(np.where(J_ok, J, 0.0)) >= eps), J, 0.0)
    # A non-finite reading of a sensor marked valid is handled fail-safe: as an obstacle at d_min.
    c_s = np.where(ok & np.isfinite(c), c, np.where(ok, cmin_s, cmax_s))
    e_c = np.where(ok, np.clip(cmax_s - c_s, 0.0, dc), 0.0)
    g = np.where(ok, np.clip((c_s - cmin_s) / dc, 0.0, 1.0), 1.0)
    zd_ref = Js @ qd
    k_diag = np.where(ok, np.maximum(zd_ref, 0.0) / dc, 0.0)
    return _Prepared(J=Js, qd_ref=qd, dc=dc, e_c=e_c, g=g, zd_ref=zd_ref, k_diag=k_diag, valid=ok)


def _gains(qd_ref: np.ndarray, qd_f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-direction filter values (Fig. 6b): ``q̇_f/q̇_r`` in the commanded direction, 1 otherwise."""
    ratio = np.divide(qd_f, qd_ref, out=np.ones_like(qd_ref), where=qd_ref != 0.0)
    ratio = np.minimum(np.maximum(ratio, 0.0), 1.0)
    gain_pos = np.where(qd_ref > 0.0, ratio, 1.0)
    gain_neg = np.where(qd_ref < 0.0, ratio, 1.0)
    return gain_pos, gain_neg


_kernels = None  # whap_console.core.fast_kernels, imported on first use (numba takes ~1 s to import)
_dc_cache: tuple | None = None  # (c_max, c_min, c_max − c_min) for read-only calibration arrays


def _fast_kernels():
    global _kernels
    if _kernels is None:
        from whap_console.core import fast_kernels

        _kernels = fast_kernels
    return _kernels


def _calibration_span(cmax: np.ndarray, cmin: np.ndarray) -> np.ndarray | None:
    """``c_max − c_min`` ``(m,)`` [V] if every entry is > 0, else None; memoised for read-only arrays (a
    :class:`~whap_console.core.sensor_physics.Calibration`'s, which never change)."""
    global _dc_cache
    cached = _dc_cache
    if cached is not None and cached[0] is cmax and cached[1] is cmin:
        return cached[2]
    dc = cmax - cmin
    if not (dc > 0.0).all():
        return None
    if not (cmax.flags.writeable or cmin.flags.writeable):
        dc.flags.writeable = False
        _dc_cache = (cmax, cmin, dc)
    return dc


def _eq14_compiled(J, c, cmax, cmin, qd, valid, eps: float, check: bool) -> WhapFilterResult | None:
    """Eq. 10–14 through the compiled kernels (:mod:`whap_console.core.fast_kernels`) in the common case —
    numba installed, float64 arrays of the right shapes, every sensor valid, finite readings, ``q̇_r`` (and,
    when ``check``, ``J``) finite, ``c_max > c_min``; None otherwise (the numpy path then handles it,
    including every error). Bit for bit the numpy path's result: ``J q̇_r`` stays a numpy product."""
    if valid is not None and not (type(valid) is np.ndarray and valid.dtype == bool and valid.all()):
        return None
    kernels = _kernels or _fast_kernels()
    if not kernels.AVAILABLE:
        return None
    f64 = np.float64
    for v in (J, c, cmax, cmin, qd):
        if type(v) is not np.ndarray or v.dtype != f64:
            return None
    if J.ndim != 2:
        return None
    m, n = J.shape
    if c.shape != (m,) or cmax.shape != (m,) or cmin.shape != (m,) or qd.shape != (n,) or m == 0 \
            or (valid is not None and valid.shape != (m,)):
        return None
    dc = _calibration_span(cmax, cmin)
    if dc is None:
        return None
    Js = np.empty((m, n))
    if not kernels.eq14_prepare(J, c, qd, float(eps), bool(check), Js):
        return None
    zd_ref = Js @ qd  # Eq. 5, numpy's product (see fast_kernels)
    per_joint, active, per_sensor = kernels.eq14_core(Js, zd_ref, c, cmax, dc, qd, _SNAP)
    qd_f, gp, gn, e_pos, e_neg = per_joint
    act_pos, act_neg = active
    e_c, k_diag, zd_f = per_sensor[0], per_sensor[1], per_sensor[2]
    return WhapFilterResult(qd_filtered=qd_f, gain_pos=gp, gain_neg=gn, e_q_pos=e_pos, e_q_neg=e_neg,
                            active_sensor_pos=act_pos, active_sensor_neg=act_neg, e_c=e_c, k_diag=k_diag,
                            zd_ref=zd_ref, zd_filtered=zd_f)


def whap_filter_eq14(
    sensor_jacobian,
    readings,
    c_max,
    c_min,
    qd_ref,
    valid=None,
    *,
    eps: float = JACOBIAN_EPS,
    check: bool = True,
) -> WhapFilterResult:
    """The WHAP filter, Eq. 11–14: scale ``q̇_r`` per joint and per direction from the sensor readings.

    With ``e_c = c_max − c`` clipped to ``[0, c_max − c_min]`` [V], ``ż_r = J q̇_r`` (Eq. 5) [m/s] and the
    diagonal ``K_ii = max(ż_ir, 0)/(c_imax − c_imin)`` (Eq. 13, keeping only the approaching part so that
    ``K_ii ≥ 0`` as the paper states), each joint gets (Eq. 14, column maximisation)::

        e_j,qpos = max_i ( K_ii e_ic / J_ij  |  J_ij > 0 )      [rad/s], 0 if no row qualifies
        e_j,qneg = max_i (−K_ii e_ic / J_ij  |  J_ij < 0 )

    and only the commanded direction is limited (no repulsion)::

        q̇_rj > 0:  q̇_fj = max(q̇_rj − e_j,qpos, 0)
        q̇_rj < 0:  q̇_fj = min(q̇_rj + e_j,qneg, 0)

    Args:
        sensor_jacobian: ``(m, n)`` ``J`` [m/s per rad/s]; ``|J_ij| < eps`` counts as zero.
        readings: ``(m,)`` ``c`` [V]. A non-finite reading of a *valid* sensor is treated as an obstacle at
            ``d_min`` (fail-safe).
        c_max: ``(m,)`` reading at ``d_max`` [V]. c_min: ``(m,)`` reading at ``d_min`` [V]; ``c_max > c_min``.
        qd_ref: ``(n,)`` reference joint velocity ``q̇_r`` [rad/s] (finite).
        valid: ``(m,)`` bool or None (all valid). Invalid rows are ignored entirely (they may hold NaN).
        check: validate shapes and finiteness of ``J``/``q̇_r`` (False only on the controller's hot path, whose
            caller guarantees them; non-finite readings are still caught).

    Returns:
        :class:`WhapFilterResult` (``qd_upper``/``qd_lower`` are None).

    Raises:
        WhapFilterInputError: shape mismatch, ``c_max ≤ c_min`` or non-finite ``J``/calibration in a valid
            row, non-finite ``q̇_r``.
    """
    fast = _eq14_compiled(sensor_jacobian, readings, c_max, c_min, qd_ref, valid, eps, check)
    if fast is not None:
        return fast
    p = None
    if not check and valid is None:
        p = _prepare_fast(sensor_jacobian, readings, c_max, c_min, qd_ref, eps)
    if p is None:
        p = _prepare(sensor_jacobian, readings, c_max, c_min, qd_ref, valid, eps)
    m, n = p.J.shape
    ke = p.k_diag * p.e_c  # (m,) excess approach speed K_ii e_ic [m/s], >= 0
    qd = p.qd_ref
    # Only rows with K_ii e_ic > 0 (nearer than d_max AND approaching) can limit a joint: reduce to them.
    rows = (ke > 0.0).nonzero()[0]
    e_pos = np.zeros(n)
    e_neg = np.zeros(n)
    act_pos = -np.ones(n, dtype=int)
    act_neg = -np.ones(n, dtype=int)
    if rows.size:
        Jr = p.J[rows]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = ke[rows, None] / Jr  # (r, n); zero entries of J give ±inf/nan, masked below
        cand_pos = np.where(Jr > 0.0, ratio, 0.0)
        cand_neg = np.where(Jr < 0.0, -ratio, 0.0)
        ip = cand_pos.argmax(axis=0)
        ineg = cand_neg.argmax(axis=0)
        cols = np.arange(n)
        e_pos = cand_pos[ip, cols]
        e_neg = cand_neg[ineg, cols]
        act_pos = np.where(e_pos > 0.0, rows[ip], -1)
        act_neg = np.where(e_neg > 0.0, rows[ineg], -1)
        qd_f = np.where(qd > 0.0, np.maximum(qd - e_pos, 0.0), np.where(qd < 0.0, np.minimum(qd + e_neg, 0.0), 0.0))
        # Round-off snap: at d_min a single joint gets e = (J q̇_r)/J = q̇_r only up to an ulp; the paper's
        # boundary condition (§4) is an exact stop.
        qd_f = np.where(np.abs(qd_f) <= _SNAP * np.abs(qd), 0.0, qd_f)
        # Fig. 6b filter value: 1 − min(1, e/|q̇_r|) = q̇_f/q̇_r in the commanded direction, 1 in the other.
        gain_pos, gain_neg = _gains(qd, qd_f)
    else:  # nothing near and approaching: q̇_f = q̇_r exactly
        qd_f = qd.copy()
        gain_pos = np.ones(n)
        gain_neg = gain_pos.copy()
    if p.valid is _ALL_VALID:
        g = np.minimum(np.maximum(1.0 - p.e_c / p.dc, 0.0), 1.0)
        zd_f = np.maximum(p.zd_ref, 0.0) * g
    else:
        zd_f = np.where(p.valid, np.maximum(p.zd_ref, 0.0) * p.g, 0.0)
    return WhapFilterResult(
        qd_filtered=qd_f,
        gain_pos=gain_pos,
        gain_neg=gain_neg,
        e_q_pos=e_pos,
        e_q_neg=e_neg,
        active_sensor_pos=act_pos.astype(int),
        active_sensor_neg=act_neg.astype(int),
        e_c=p.e_c,
        k_diag=p.k_diag,
        zd_ref=p.zd_ref,
        zd_filtered=zd_f,
    )


def whap_filter_eq8(
    sensor_jacobian,
    readings,
    c_max,
    c_min,
    qd_ref,
    valid=None,
    *,
    eps: float = JACOBIAN_EPS,
) -> WhapFilterResult:
    """The conservative two-step solution of Eq. 7: Eq. 10 per sensor, then Eq. 8 per joint.

    Step 1 (Eq. 10, with ``ż_ic`` read as ``ż_ir`` and only its approaching part, so ``ż_if ≥ 0`` as the
    paper states)::

        ż_if = max(ż_ir, 0) · (c_i − c_imin)/(c_imax − c_imin)      [m/s], (c_i clipped to [c_imin, c_imax])

    Step 2 (Eq. 8), over the *active* sensors ``i`` (valid and nearer than ``d_max``, i.e. ``c_i < c_imax``;
    beyond ``d_max`` motion is unconstrained, §4) with ``w_i`` = number of non-zero entries of row ``i``::

        q̇_jf ≤ u_j =  min_i ( ż_if / (w_i J_ij)  |  J_ij > 0 )        ≥ 0, +inf if no row
        q̇_jf ≥ l_j = −min_i (−ż_if / (w_i J_ij)  |  J_ij < 0 )        ≤ 0, −inf if no row

    and ``q̇_f = clip(q̇_r, l, u)``. Every term then obeys ``J_ij q̇_jf ≤ ż_if / w_i``, so summing the ``w_i``
    terms gives ``J_i q̇_f ≤ ż_if`` (Eq. 7) for every active sensor. Because ``ż_if ≥ 0`` the box always
    contains 0: no repulsion, signs kept. Note a sensor moving *away* (``ż_ir ≤ 0``) within ``d_max`` still
    gets ``ż_if = 0``, so joints that individually push it toward the obstacle are stopped — this is where
    Eq. 8 is "rather conservative". Arguments, returns and errors as :func:`whap_filter_eq14`.
    """
    p = _prepare(sensor_jacobian, readings, c_max, c_min, qd_ref, valid, eps, fast=False)
    m, n = p.J.shape
    zd_f = np.where(p.valid, np.maximum(p.zd_ref, 0.0) * p.g, 0.0)  # Eq. 10, >= 0
    active = p.valid & (p.e_c > 0.0)
    nz = p.J != 0.0
    w = nz.sum(axis=1)  # (m,) non-zero entries per row
    Ja = np.where(active[:, None] & nz, p.J, 0.0)
    denom = w[:, None] * np.abs(Ja)
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.divide(zd_f[:, None], denom, out=np.full_like(p.J, np.inf), where=denom > 0.0)  # (m, n) >= 0
    b_pos = np.where(Ja > 0.0, bound, np.inf)
    b_neg = np.where(Ja < 0.0, bound, np.inf)
    if m:
        upper = b_pos.min(axis=0)
        lower = -b_neg.min(axis=0)
        act_pos = np.where(np.isfinite(upper), b_pos.argmin(axis=0), -1)
        act_neg = np.where(np.isfinite(lower), b_neg.argmin(axis=0), -1)
    else:
        upper = np.full(n, np.inf)
        lower = np.full(n, -np.inf)
        act_pos = np.full(n, -1)
        act_neg = np.full(n, -1)
    qd = p.qd_ref
    qd_f = np.clip(qd, lower, upper)
    gain_pos, gain_neg = _gains(qd, qd_f)
    e_q_pos = np.maximum(qd, 0.0) - np.maximum(qd_f, 0.0)
    e_q_neg = np.maximum(-qd, 0.0) - np.maximum(-qd_f, 0.0)
    return WhapFilterResult(
        qd_filtered=qd_f,
        gain_pos=gain_pos,
        gain_neg=gain_neg,
        e_q_pos=e_q_pos,
        e_q_neg=e_q_neg,
        active_sensor_pos=act_pos.astype(int),
        active_sensor_neg=act_neg.astype(int),
        e_c=p.e_c,
        k_diag=p.k_diag,
        zd_ref=p.zd_ref,
        zd_filtered=zd_f,
        qd_upper=upper,
        qd_lower=lower,
    )


def filter_gain(result: WhapFilterResult) -> np.ndarray:
    """Per-joint filter value in the commanded direction, ``(n,)`` in [0, 1] (Fig. 6b; the ``W`` of Eq. 17).

    ``gain_pos`` where ``q̇_r ≥ 0`` else ``gain_neg``. Since the direction that is *not* commanded always
    reports 1 (see :class:`WhapFilterResult`), this equals ``min(gain_pos, gain_neg)`` and needs no ``q̇_r``.
    """
    return np.minimum(result.gain_pos, result.gain_neg)
