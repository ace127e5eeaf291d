"""THE one place where quaternion conventions meet (see docs/architecture.md): used by the viser UI and by the
scenario files (``quaternion_wxyz``). Core module: numpy only (pinocchio imported lazily), never viser.

* viser: ``wxyz`` (scalar first), unit quaternions, ``(4,)`` or ``(N, 4)``;
* pinocchio / Eigen: ``xyzw`` (scalar last), ``pin.Quaternion.coeffs()``;
* the core: rotation matrices ``(3, 3)`` / ``(N, 3, 3)`` and homogeneous transforms ``(4, 4)``.

Every function is vectorised (batched leading axis allowed) and pure numpy, so the scene update can convert the
placements of all links in one call. Conventions are spelled out in names: ``wxyz_from_rotation``,
``rotation_from_wxyz``, ``xyzw_from_wxyz``, ...
"""

from __future__ import annotations

import numpy as np

from whap_console.core.errors import ConfigError

UNIT_TOLERANCE = 1e-3  #: |‖q‖ − 1| above this is not a unit quaternion (viser sends them normalised to ~1e-7)
MAX_POSITION = 20.0  #: [m] bound on a pose's coordinates handed to the loop (as for scenario files)


# --- validation where a pose enters the loop (the console's gizmo drags) ---------------------------------------
def validated_wxyz(wxyz, field: str = "wxyz", tolerance: float = UNIT_TOLERANCE) -> np.ndarray:
    """The unit quaternion ``wxyz`` ``(4,)``, renormalised, or :class:`ConfigError` if it has not 4 finite values
    or its norm is off 1 by more than ``tolerance`` (a NaN or a zero quaternion from a client is refused, never
    turned into a rotation)."""
    try:
        q = np.asarray(wxyz, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(None, field, f"got {wxyz!r}", "4 finite numbers (w, x, y, z)") from None
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ConfigError(None, field, f"got {q.tolist()!r}", "4 finite numbers (w, x, y, z)")
    n = float(np.linalg.norm(q))
    if not abs(n - 1.0) <= tolerance:
        raise ConfigError(None, field, f"norm {n:.6g}", f"a unit quaternion (norm 1 ± {tolerance:g})")
    return q / n


def validated_position(position, field: str = "position", bound: float = MAX_POSITION) -> np.ndarray:
    """``(3,)`` finite coordinates within ``±bound`` [m], or :class:`ConfigError`."""
    try:
        p = np.asarray(position, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(None, field, f"got {position!r}", "3 finite numbers [m]") from None
    if p.shape != (3,) or not np.all(np.isfinite(p)) or not np.all(np.abs(p) <= bound):
        raise ConfigError(None, field, f"got {p.tolist()!r}", f"3 finite numbers within ±{bound:g} m")
    return p


def validated_pose(wxyz, position) -> tuple[np.ndarray, np.ndarray]:
    """``(wxyz (4,), position (3,) [m])`` checked by :func:`validated_wxyz` and :func:`validated_position` —
    call it where a client's pose is handed to the control loop (a drag) and drop the pose on ConfigError."""
    return validated_wxyz(wxyz), validated_position(position)


# --- rotation matrix <-> viser wxyz ----------------------------------------------------------------------------
def wxyz_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) ``wxyz`` of rotation matrix/matrices ``(..., 3, 3)`` -> ``(..., 4)``, ``w >= 0``.

    Shepperd's method, branch chosen per matrix for numerical stability (no NaN for 180° rotations).
    """
    r = np.asarray(rotation, dtype=float)
    batch = r.shape[:-2]
    r = r.reshape(-1, 3, 3)
    m00, m11, m22 = r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]
    trace = m00 + m11 + m22
    # candidates for 4*q_k^2 (k = w, x, y, z); pick the largest per matrix
    cand = np.stack([1.0 + trace, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22], axis=1)
    k = np.argmax(cand, axis=1)
    s = 2.0 * np.sqrt(np.maximum(cand[np.arange(r.shape[0]), k], 1e-300))  # = 4 |q_k|
    q = np.empty((r.shape[0], 4))
    d21, d02, d10 = r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]
    s21, s02, s10 = r[:, 2, 1] + r[:, 1, 2], r[:, 0, 2] + r[:, 2, 0], r[:, 1, 0] + r[:, 0, 1]
    # k == 0 (w largest)
    q0 = np.stack([0.25 * s, d21 / s, d02 / s, d10 / s], axis=1)
    q1 = np.stack([d21 / s, 0.25 * s, s10 / s, s02 / s], axis=1)
    q2 = np.stack([d02 / s, s10 / s, 0.25 * s, s21 / s], axis=1)
    q3 = np.stack([d10 / s, s02 / s, s21 / s, 0.25 * s], axis=1)
    q = np.where((k == 0)[:, None], q0, np.where((k == 1)[:, None], q1, np.where((k == 2)[:, None], q2, q3)))
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)  # canonical sign: w >= 0
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(*batch, 4)


def rotation_from_wxyz(wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix/matrices ``(..., 3, 3)`` of quaternion(s) ``wxyz`` ``(..., 4)`` (normalised first)."""
    q = np.asarray(wxyz, dtype=float)
    batch = q.shape[:-1]
    q = q.reshape(-1, 4)
    n = np.linalg.norm(q, axis=1, keepdims=True)
    n[n < 1e-300] = 1.0
    w, x, y, z = (q / n).T
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r.reshape(*batch, 3, 3)


# --- viser wxyz <-> pinocchio xyzw -----------------------------------------------------------------------------
def xyzw_from_wxyz(wxyz: np.ndarray) -> np.ndarray:
    """viser ``wxyz`` -> pinocchio/Eigen ``xyzw`` (``(..., 4)``)."""
    q = np.asarray(wxyz, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def wxyz_from_xyzw(xyzw: np.ndarray) -> np.ndarray:
    """pinocchio/Eigen ``xyzw`` (e.g. ``pin.Quaternion(R).coeffs()``) -> viser ``wxyz`` (``(..., 4)``)."""
    q = np.asarray(xyzw, dtype=float)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def wxyz_from_se3(placement) -> np.ndarray:
    """viser ``wxyz`` of a ``pin.SE3`` placement (through pinocchio's own quaternion, ``xyzw``)."""
    import pinocchio as pin

    q = wxyz_from_xyzw(np.asarray(pin.Quaternion(placement.rotation).coeffs()))
    return -q if q[0] < 0 else q  # canonical sign, as wxyz_from_rotation


def poses_from_se3(placements) -> list[tuple[tuple[float, float, float, float], tuple[float, float, float]]]:
    """``[(wxyz, position), ...]`` as plain float tuples of ``pin.SE3`` placements (the live scene path:
    pinocchio's quaternion (``xyzw``) is ~2 µs per link, several times faster than the batched numpy route
    for a handful of links)."""
    import pinocchio as pin

    out = []
    for m in placements:
        x, y, z, w = pin.Quaternion(m.rotation).coeffs()
        if w < 0.0:
            x, y, z, w = -x, -y, -z, -w
        t = m.translation
        out.append(((float(w), float(x), float(y), float(z)), (float(t[0]), float(t[1]), float(t[2]))))
    return out


# --- poses -----------------------------------------------------------------------------------------------------
def pose_from_transform(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(wxyz (..., 4), position (..., 3))`` of homogeneous transform(s) ``(..., 4, 4)``."""
    t = np.asarray(transform, dtype=float)
    return wxyz_from_rotation(t[..., :3, :3]), t[..., :3, 3].copy()


def wxyz_z_along(direction: np.ndarray) -> np.ndarray:
    """``wxyz`` ``(..., 4)`` of the shortest rotation taking local +z onto unit ``direction`` ``(..., 3)``.

    Used to orient the sensor disks (their geometry faces +z) along the sensors' outward normals.
    """
    d = np.asarray(direction, dtype=float)
    batch = d.shape[:-1]
    d = d.reshape(-1, 3)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    # q = (1 + z·d, z × d) normalised; z × d = (-d_y, d_x, 0)
    w = 1.0 + d[:, 2]
    q = np.stack([w, -d[:, 1], d[:, 0], np.zeros(d.shape[0])], axis=1)
    opposite = w < 1e-9  # d = -z: rotate 180° about x
    q[opposite] = (0.0, 1.0, 0.0, 0.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(*batch, 4)
