"""Differential inverse kinematics: the operator's twist -> reference joint velocity (Eq. 1, 4, 17).

``ẋ_e = J_e q̇`` (Eq. 1) with ``J_e`` ``(6, n)`` and the twist ``ẋ_e = (v [m/s], ω [rad/s])``. The reference
joint velocity of Eq. 4 is ``q̇_r = J_e⁺ ẋ_e`` (``J_e⁻¹`` for a 6-joint arm). This module adds what a real
controller needs around it:

* singularities: a damped least-squares inverse whose damping is switched on only near a singularity
  (Nakamura & Hanafusa; Maciejewski & Klein), computed from the SVD so that speeds stay finite at an exact
  singularity and the still-available directions keep working (the operator can drive out);
* joint speed limits: the whole vector is scaled by one factor, keeping its direction in joint space;
* joint position limits: a joint at or beyond a limit cannot move further out, motion back is allowed;
* Eq. 17, the weighted pseudo-inverse ``q̇_c = W (J_e W)⁺ ẋ_e`` for a redundant arm, with the WHAP filter
  values as ``W``.

Pure numpy; the row count of ``J_e`` is normally 6 but any ``(k, n)`` with a ``(k,)`` twist is accepted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dgesdd as _dgesdd

from whap_console.core.errors import WhapError

_EPS = float(np.finfo(float).eps)


def _svd(a: np.ndarray):
    """Thin SVD ``(U, σ, Vᵀ)`` straight from LAPACK's dgesdd (numpy's wrapper costs more than the
    decomposition itself for a 6 × 6 matrix); falls back to numpy if LAPACK reports a problem."""
    u, s, vt, info = _dgesdd(a, full_matrices=0)
    if info != 0:
        return np.linalg.svd(a, full_matrices=False)
    return u, s, vt


class IkInputError(WhapError, ValueError):
    """Programming misuse of the differential IK: wrong shapes, non-finite or impossible arguments."""


@dataclass
class IkResult:
    """Output of :func:`reference_joint_velocity`.

    Attributes:
        qd: ``(n,)`` reference joint velocity ``q̇_r`` [rad/s] (prismatic joints [m/s]), within the speed
            limits and such that ``q + q̇ dt`` does not leave ``[q_lower, q_upper]`` further.
        damping: the ``λ²`` used in the damped least-squares inverse [(m/s per rad/s)²]; 0 away from
            singularities.
        manipulability: Yoshikawa's ``√det(J_e J_eᵀ)`` (product of the singular values of ``J_e``; for
            ``n < 6`` the product of the ``n`` singular values).
        scaled_by: the factor ≤ 1 applied to the whole vector for the joint speed limits (1 = none).
        limited_joints: ``(n,)`` bool, True where a position limit cut the joint's velocity.
        near_singular: True when the smallest singular value is below ``sigma_threshold`` (damping on).
    """

    qd: np.ndarray
    damping: float
    manipulability: float
    scaled_by: float
    limited_joints: np.ndarray
    near_singular: bool


def _matrix_and_twist(jacobian_ee, twist) -> tuple[np.ndarray, np.ndarray]:
    J = np.asarray(jacobian_ee, dtype=float)
    if J.ndim != 2 or J.shape[0] == 0 or J.shape[1] == 0:
        raise IkInputError(f"jacobian_ee must be a non-empty 2-D (6, n) array, got shape {J.shape}")
    x = np.asarray(twist, dtype=float)
    if x.shape != (J.shape[0],):
        raise IkInputError(f"twist must have shape ({J.shape[0]},), got {x.shape}")
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(x))):
        raise IkInputError("jacobian_ee and twist must be finite")
    return J, x


def _vector(name: str, x, n: int, *, allow_inf: bool = False) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (n,):
        raise IkInputError(f"{name} must have shape ({n},), got {a.shape}")
    if np.any(np.isnan(a)) or (not allow_inf and not np.all(np.isfinite(a))):
        raise IkInputError(f"{name} must be {'not NaN' if allow_inf else 'finite'}")
    return a


def _weights(weights, n: int) -> np.ndarray:
    w = _vector("weights", weights, n)
    if np.any(w < 0.0) or np.any(w > 1.0):
        raise IkInputError("weights must lie in [0, 1]")
    return w


def _damped_solve(A: np.ndarray, x: np.ndarray, s: np.ndarray, U: np.ndarray, Vt: np.ndarray,
                  lam2: float) -> np.ndarray:
    """``V diag(σ/(σ² + λ²)) Uᵀ x``; singular values at round-off level are dropped (pseudo-inverse)."""
    if s.size == 0:
        return np.zeros(A.shape[1])
    s0 = float(s[0])
    tol = max(A.shape) * _EPS * (s0 if s0 > 0.0 else 1.0)
    if float(s[-1]) > tol:
        f = s / (s * s + lam2)
    else:
        keep = s > tol
        f = np.zeros_like(s)
        f[keep] = s[keep] / (s[keep] ** 2 + lam2)
    return Vt.T @ (f * (U.T @ x))


def limit_joint_velocity(qd: np.ndarray, q: np.ndarray, q_lower: np.ndarray, q_upper: np.ndarray,
                         qd_max: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Joint position and speed limits on a joint velocity ``(n,)`` [rad/s]; returns
    ``(q̇, limited (n,) bool, scale)``.

    1. Position limits: ``q̇_j`` is clamped to ``[min((q_lower − q)/dt, 0), max((q_upper − q)/dt, 0)]``, so
       ``q + q̇ dt`` never crosses a limit, a joint at/over a limit can only move back, and nothing is ever
       pushed back (the interval contains 0). ``limited`` marks the clamped joints.
    2. Speed limits: the whole vector is scaled by ``scale = min(1, min_j qd_max_j / |q̇_j|)``, keeping its
       direction (and the position clamp, an interval containing 0).
    """
    with np.errstate(invalid="ignore"):
        up = np.maximum((q_upper - q) / dt, 0.0)
        down = np.minimum((q_lower - q) / dt, 0.0)
    clamped = np.minimum(np.maximum(qd, down), up)
    limited = clamped != qd
    qd = clamped
    absq = np.abs(qd)
    over = absq > qd_max
    if over.any():
        scale = float(np.min(qd_max[over] / absq[over]))
        qd = qd * scale
    else:
        scale = 1.0
    qd = np.minimum(np.maximum(qd, -qd_max), qd_max)  # round-off guard only
    return qd, limited, scale


_kernels = None  # whap_console.core.fast_kernels, imported on first use


def _fast_kernels():
    global _kernels
    if _kernels is None:
        from whap_console.core import fast_kernels

        _kernels = fast_kernels
    return _kernels


def _float_vectors(*arrays) -> bool:
    f64 = np.float64
    for v in arrays:  # noqa: SIM110 - a plain loop: all() over a generator costs more on the hot path
        if type(v) is not np.ndarray or v.dtype != f64 or v.ndim != 1:
            return False
    return True


def limit_joint_velocity_fast(qd, q, q_lower, q_upper, qd_max, dt: float, zero_non_finite: bool = False):
    """:func:`limit_joint_velocity` (after replacing non-finite entries of ``q̇`` by 0 when
    ``zero_non_finite``), through the compiled kernel when numba is there and every argument is a float64
    ``(n,)`` array — the same result bit for bit (``tests/test_fast_kernels.py``)."""
    kernels = _kernels or _fast_kernels()
    if kernels.AVAILABLE and _float_vectors(qd, q, q_lower, q_upper, qd_max):
        return kernels.limit_velocity(qd, q, q_lower, q_upper, qd_max, float(dt), zero_non_finite)
    if zero_non_finite:
        qd = np.where(np.isfinite(qd), qd, 0.0)
    return limit_joint_velocity(qd, q, q_lower, q_upper, qd_max, dt)


def damping_from_sigma(sigma_min: float, sigma_threshold: float, lambda_max: float) -> float:
    """The variable damping ``λ²`` of the damped least-squares inverse (Nakamura / Maciejewski).

    ``λ² = 0`` if ``σ_min ≥ σ_threshold``, else ``λ² = (1 − (σ_min/σ_threshold)²) λ_max²``: it grows
    smoothly from 0 at the threshold to ``λ_max²`` at an exact singularity.
    """
    if sigma_threshold <= 0.0 or sigma_min >= sigma_threshold:
        return 0.0
    return float((1.0 - (sigma_min / sigma_threshold) ** 2) * lambda_max**2)


def weighted_pseudo_inverse_velocity(jacobian_ee, twist, weights, damping: float = 0.0) -> np.ndarray:
    """Eq. 17: ``q̇_c = W (J_e W)⁺ ẋ_e`` with ``W = diag(weights)`` ``(n, n)``.

    ``weights`` ``(n,)`` in [0, 1] are the WHAP filter values per joint. All 1 gives the unconstrained
    least-squares (minimum-norm) solution ``J_e⁺ ẋ_e``; a weight of 0 zeroes column ``j`` of ``J_e W`` and
    hence ``q̇_j = 0`` exactly, the other joints taking over the twist where the arm is redundant.

    Args:
        jacobian_ee: ``(6, n)`` ``J_e`` [m/s or rad/s per rad/s].
        twist: ``(6,)`` ``ẋ_e`` [m/s, rad/s].
        weights: ``(n,)`` in [0, 1].
        damping: ``λ² ≥ 0``; with ``λ² > 0`` ``(J_e W)⁺`` is the damped inverse
            ``(J_e W)ᵀ[(J_e W)(J_e W)ᵀ + λ² I]⁻¹`` (0 = the exact pseudo-inverse of Eq. 17, computed by SVD so
            a rank-deficient ``J_e W`` is fine).

    Returns:
        ``(n,)`` joint velocity [rad/s].
    """
    J, x = _matrix_and_twist(jacobian_ee, twist)
    w = _weights(weights, J.shape[1])
    if not (np.isfinite(damping) and damping >= 0.0):
        raise IkInputError("damping (λ²) must be finite and ≥ 0")
    A = J * w[None, :]
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    return w * _damped_solve(A, x, s, U, Vt, float(damping))


def reference_joint_velocity(
    jacobian_ee,
    twist,
    *,
    q,
    q_lower,
    q_upper,
    qd_max,
    dt: float,
    weights=None,
    sigma_threshold: float = 0.04,
    lambda_max: float = 0.05,
    check: bool = True,
) -> IkResult:
    """Eq. 4 with singularity handling and joint limits: ``q̇_r`` from the operator's twist.

    1. Solve ``J_e q̇ = ẋ_e`` by the SVD ``J_e = U Σ Vᵀ``: ``q̇ = V diag(σ/(σ² + λ²)) Uᵀ ẋ_e``. Away from
       singularities (``σ_min ≥ sigma_threshold``) ``λ² = 0`` and this is exactly ``J_e⁻¹ ẋ_e`` for
       ``n = 6`` (Eq. 4), the minimum-norm ``J_e⁺ ẋ_e`` for ``n > 6`` and the least-squares solution for
       ``n < 6``. Near a singularity ``λ²`` of :func:`damping_from_sigma` bounds the gain along the
       vanishing direction by ``1/(2λ_max)`` while the other directions pass almost unchanged, so the
       speeds stay finite and the operator can still drive the arm out. With ``weights`` the same is done
       on ``J_e W`` and ``q̇ = W (…)`` (Eq. 17).
    2. Position limits: ``q̇_j`` is clamped to ``[min((q_lower − q)/dt, 0), max((q_upper − q)/dt, 0)]`` so
       the next step ``q + q̇ dt`` never crosses a limit and a joint at/over a limit can only move back
       (never pushed back: no repulsion). The blocked component is simply cut, the task is *not*
       re-solved with the remaining joints (for a redundant arm, call again with that joint's weight 0).
    3. Speed limits: the whole vector is scaled by ``scaled_by = min(1, min_j qd_max_j / |q̇_j|)``, keeping
       its direction (and the position-limit clamp, which is an interval containing 0).

    Args:
        jacobian_ee: ``(6, n)`` ``J_e`` in the twist's frame.
        twist: ``(6,)`` ``ẋ_e`` (v [m/s], ω [rad/s]).
        q: ``(n,)`` joint positions [rad]. q_lower, q_upper: ``(n,)`` limits [rad] (±inf allowed).
        qd_max: ``(n,)`` joint speed limits ≥ 0 [rad/s].
        dt: control period [s] > 0.
        weights: optional ``(n,)`` in [0, 1], the ``W`` of Eq. 17.
        sigma_threshold: ``σ`` below which damping starts. lambda_max: ``λ_max`` at an exact singularity.

    Raises:
        IkInputError: shape mismatch or non-finite / impossible arguments.
    """
    if check:
        J, x = _matrix_and_twist(jacobian_ee, twist)
        n = J.shape[1]
        q = _vector("q", q, n)
        lo_q = _vector("q_lower", q_lower, n, allow_inf=True)
        hi_q = _vector("q_upper", q_upper, n, allow_inf=True)
        vmax = _vector("qd_max", qd_max, n)
        if np.any(lo_q > hi_q):
            raise IkInputError("q_lower must be ≤ q_upper")
        if np.any(vmax < 0.0):
            raise IkInputError("qd_max must be ≥ 0")
        if not (np.isfinite(dt) and dt > 0.0):
            raise IkInputError("dt must be finite and > 0")
        if not (np.isfinite(sigma_threshold) and sigma_threshold >= 0.0 and np.isfinite(lambda_max)
                and lambda_max >= 0.0):
            raise IkInputError("sigma_threshold and lambda_max must be finite and ≥ 0")
    else:  # the controller's hot path: the caller guarantees shapes and finiteness
        J, x, lo_q, hi_q, vmax = jacobian_ee, twist, q_lower, q_upper, qd_max
        n = J.shape[1]

    if weights is None:
        A = J
        U, s, Vt = _svd(A)
        manipulability = float(s.prod())
        sigma_min = float(s[-1])
        lam2 = damping_from_sigma(sigma_min, sigma_threshold, lambda_max)
        qd = _damped_solve(A, x, s, U, Vt, lam2)
    else:
        manipulability = float(np.prod(np.linalg.svd(J, compute_uv=False)))
        w = _weights(weights, n)
        A = J * w[None, :]
        U, s, Vt = np.linalg.svd(A, full_matrices=False)
        sigma_min = float(s[-1])
        lam2 = damping_from_sigma(sigma_min, sigma_threshold, lambda_max)
        qd = w * _damped_solve(A, x, s, U, Vt, lam2)

    qd, limited, scale = limit_joint_velocity_fast(qd, q, lo_q, hi_q, vmax, dt)
    return IkResult(
        qd=qd,
        damping=lam2,
        manipulability=manipulability,
        scaled_by=scale,
        limited_joints=limited,
        near_singular=bool(sigma_min < sigma_threshold),
    )
