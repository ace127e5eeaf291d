"""The simulated WHAP sensor model, compiled and **bit for bit** the numpy reference (beyond the paper: speed).

:meth:`SensorPhysics.noiseless_readings <whap_console.core.sensor_physics.SensorPhysics.noiseless_readings>`
(the readable form of the model, with :func:`whap_console.core.obstacles.distance_details`) costs ~70 µs at
49 sensors × 4 obstacles, almost all of it the Python overhead of ~60 small numpy calls. The older compiled
kernel (:func:`whap_console.core.fast_kernels.whap_readings`) is ~5× cheaper but equal only to ~1e-14 V, which
a closed loop grows into different campaign outcomes. This module keeps numpy's rounding exactly:

* **numpy's products stay numpy's.** The rotations into the obstacles' frames, ``R^T p`` and ``R^T n``, are
  OpenBLAS products (FMA, the kernel's own order); they are computed by the same numpy expressions as in the
  reference, on the same arrays, before the kernels run (:func:`rotated_inputs`).
* **numpy's transcendental functions stay numpy's.** numpy's ``exp``/``tanh`` are SIMD implementations
  that round differently from libm's. :func:`stage_arguments` writes every argument of an ``exp`` (2 per
  sensor × obstacle) and of a ``tanh`` (7) into two contiguous buffers; one ``np.exp(buf, out=buf)`` and one
  ``np.tanh(buf, out=buf)`` then evaluate them all (numpy's SIMD result does not depend on an element's
  position in the buffer: ``tests/test_fast_sensor_kernels.py`` checks it), and :func:`stage_readings`
  finishes.
* **The rest is IEEE arithmetic in the reference's order**: +, −, ×, ÷ and √ round the same in a loop as in
  a ufunc (numba does not contract ``a*b + c`` into an FMA without ``fastmath``). The reference's sums over
  3 axes are BLAS products with 0/1 matrices (``group_matrix_t @ (local*local)``, ``ones_row @ offset_sq``):
  every product is exact, so only the order of the additions matters, and OpenBLAS adds left to right
  (``(x0 + x1) + x2``; tested on random inputs, and the whole model is tested equal to the reference).
  ``np.multiply.reduce(·, axis=0)`` over obstacles is sequential in ``k``.

Not covered (the caller falls back to the reference, which is then exact by construction): a sensor centre
inside or on an obstacle (``|d| = 0``, the reference's nearest-face branch), a decay exponent ``p`` whose
half is not 1, 2, 3 or 4 (the reference calls ``np.power``), no obstacles, numba missing.
"""

from __future__ import annotations

import numpy as np

try:  # numba is a dependency (pyproject); without it the numpy reference runs everywhere
    import numba as _numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _numba = None

AVAILABLE = _numba is not None

from whap_console.core.fast_kernels import _jit, _jit_fma, _maximum  # noqa: E402  (one jit policy, np.maximum)

#: indices of :func:`kernel_constants`
FAR_SHARE, NEAR_SHARE, INV_D_HALF_SQ, HALF_P, NEG_INV_NEAR, W0_SQ, KAPPA_SQ, NEG_HALF_INV_GAMMA_SQ, \
    NEG_INV_REAR, V_BIAS, FULL_SCALE = range(11)


@_jit
def _power_half_p(x, half_p):
    """``_power(half_p)`` of :mod:`sensor_physics` for its multiplication cases (1, 2, 3, 4)."""
    if half_p == 1.0:
        return x
    if half_p == 2.0:
        return x * x
    if half_p == 3.0:
        return x * x * x
    x2 = x * x
    return x2 * x2


#: columns of :func:`obstacle_table`
T_HALF, T_EXTENT, T_ROUND_RADIUS, T_ROUND_SELECT, T_GROUP, T_EDGED, T_ROUND, T_TANH_SLOT, T_COLUMNS = \
    0, 3, 6, 7, 8, 11, 14, 15, 16


def obstacle_table(axis_group: np.ndarray, group_half: np.ndarray, extent: np.ndarray, round_radius: np.ndarray,
                   round_select: np.ndarray) -> np.ndarray:
    """``(K, 16)`` the per-obstacle constants in one array: half size per distance group ``[0:3]`` [m] (unused
    groups: huge), straight-edged half-extent per local axis ``[3:6]`` [m] (``inf``: none), the round
    cross-section's radius ``[6]`` [m] and selector ``[7]`` (see ``sensor_physics._coverage_constants``), the
    group of each local axis ``[8:11]``; then which tanh arguments exist: per axis 1 if its extent is finite
    ``[11:14]``, 1 if the round radius is ``[14]``, and the obstacle's first tanh slot ``[15]`` (small integers,
    exact as floats). An infinite extent or radius makes the reference's ``tanh`` exactly 1 and its factor of Φ
    exactly 1 (``1 − lat·((2 − 1) − 1)``, ``1·(1 − b·0)``): those arguments are not evaluated."""
    k = axis_group.shape[0]
    out = np.empty((k, T_COLUMNS))
    out[:, T_HALF:T_HALF + 3] = group_half
    out[:, T_EXTENT:T_EXTENT + 3] = extent
    out[:, T_ROUND_RADIUS] = round_radius
    out[:, T_ROUND_SELECT] = round_select
    out[:, T_GROUP:T_GROUP + 3] = axis_group
    edged = np.isfinite(extent)
    rounded = np.isfinite(round_radius)
    out[:, T_EDGED:T_EDGED + 3] = edged
    out[:, T_ROUND] = rounded
    slots = 2 * edged.sum(axis=1) + rounded
    out[:, T_TANH_SLOT] = np.concatenate([[0], np.cumsum(slots)[:-1]])
    return out


def tanh_slots(table: np.ndarray) -> int:
    """How many tanh arguments per sensor the obstacles of ``table`` have (the tanh block is that × m)."""
    return int(2 * table[:, T_EDGED:T_EDGED + 3].sum() + table[:, T_ROUND].sum())


@_jit
def _layout(table, m):
    """Offsets in a :class:`Workspace` buffer: exp ``(2, K, m)``, tanh ``(S, m)``, d² ``(K, m)``, far ``(K, m)``,
    lat ``(3, K, m)``."""
    nk = table.shape[0]
    n_tanh = 0
    for k in range(nk):
        n_tanh += int(2.0 * (table[k, T_EDGED] + table[k, T_EDGED + 1] + table[k, T_EDGED + 2])
                      + table[k, T_ROUND])
    tanh0 = 2 * nk * m
    dsq0 = tanh0 + n_tanh * m
    far0 = dsq0 + nk * m
    lat0 = far0 + nk * m
    return tanh0, dsq0, far0, lat0


@_jit
def stage_arguments(rotated, obstacle_rot, table, consts, work):
    """The exact distance pass and every argument of an ``exp``/``tanh`` of the model, per obstacle ``k`` and
    sensor ``i``, in the reference's arithmetic order.

    Args:
        rotated: ``(2, 3K, m)`` ``(R^T stacked) @ p^T`` and ``(R^T stacked) @ n^T`` — numpy's products.
        obstacle_rot: ``(K, 3)`` ``R^T c`` of each obstacle's centre — numpy's product [m].
        table: ``(K, 16)`` :func:`obstacle_table`.
        consts: the model's constants (:data:`FAR_SHARE` …).
        work: out, flat, the layout of :class:`Workspace`: the exp arguments ``(2, K, m)`` (directivity G,
            near-field amplitude), the tanh arguments ``(S, m)`` (per obstacle, for each edged axis ``e − c`` and
            ``e + c``, then ``r/w``), ``d²`` ``(K, m)`` [m²], the far-field amplitude term ``(K, m)`` and
            ``(1 − u_a²)/2`` ``(3, K, m)``.

    Returns:
        False if some sensor centre is inside or on an obstacle (``d² == 0``: outputs incomplete, use the
        reference), else True.
    """
    nk = obstacle_rot.shape[0]
    m = rotated.shape[2]
    far_share = consts[FAR_SHARE]
    inv_d_half_sq = consts[INV_D_HALF_SQ]
    half_p = consts[HALF_P]
    neg_inv_near = consts[NEG_INV_NEAR]
    w0_sq = consts[W0_SQ]
    kappa_sq = consts[KAPPA_SQ]
    neg_half_inv_gamma_sq = consts[NEG_HALF_INV_GAMMA_SQ]
    neg_inv_rear = consts[NEG_INV_REAR]
    tanh0, dsq0, far0, lat0 = _layout(table, m)
    exp1 = nk * m
    km = nk * m
    for k in range(nk):
        g0 = int(table[k, T_GROUP])
        g1 = int(table[k, T_GROUP + 1])
        g2 = int(table[k, T_GROUP + 2])
        h0 = table[k, T_HALF]
        h1 = table[k, T_HALF + 1]
        h2 = table[k, T_HALF + 2]
        ext0 = table[k, T_EXTENT]
        ext1 = table[k, T_EXTENT + 1]
        ext2 = table[k, T_EXTENT + 2]
        edged0 = table[k, T_EDGED] > 0.0
        edged1 = table[k, T_EDGED + 1] > 0.0
        edged2 = table[k, T_EDGED + 2] > 0.0
        rounded = table[k, T_ROUND] > 0.0
        slot0 = tanh0 + int(table[k, T_TANH_SLOT]) * m
        round_radius = table[k, T_ROUND_RADIUS]
        o0 = obstacle_rot[k, 0]
        o1 = obstacle_rot[k, 1]
        o2 = obstacle_rot[k, 2]
        row = 3 * k
        for i in range(m):
            x0 = rotated[0, row, i] - o0
            x1 = rotated[0, row + 1, i] - o1
            x2 = rotated[0, row + 2, i] - o2
            s0 = x0 * x0
            s1 = x1 * x1
            s2 = x2 * x2
            # group norms: a 0/1 product, the squares added left to right over the axes (0 + s is s exactly)
            q0 = 0.0
            q1 = 0.0
            q2 = 0.0
            if g0 == 0:
                q0 = q0 + s0
            elif g0 == 1:
                q1 = q1 + s0
            else:
                q2 = q2 + s0
            if g1 == 0:
                q0 = q0 + s1
            elif g1 == 1:
                q1 = q1 + s1
            else:
                q2 = q2 + s1
            if g2 == 0:
                q0 = q0 + s2
            elif g2 == 1:
                q1 = q1 + s2
            else:
                q2 = q2 + s2
            c0 = h0 / _maximum(np.sqrt(q0), h0)
            c1 = h1 / _maximum(np.sqrt(q1), h1)
            c2 = h2 / _maximum(np.sqrt(q2), h2)
            # closest point: each axis scaled by its group's factor
            y0 = x0 * (c0 if g0 == 0 else (c1 if g0 == 1 else c2))
            y1 = x1 * (c0 if g1 == 0 else (c1 if g1 == 1 else c2))
            y2 = x2 * (c0 if g2 == 0 else (c1 if g2 == 1 else c2))
            f0 = y0 - x0
            f1 = y1 - x1
            f2 = y2 - x2
            fs0 = f0 * f0
            fs1 = f1 * f1
            fs2 = f2 * f2
            dsq = (fs0 + fs1) + fs2
            if dsq == 0.0:
                return False
            j = k * m + i
            work[dsq0 + j] = dsq
            height = (f0 * rotated[1, row, i] + f1 * rotated[1, row + 1, i]) + f2 * rotated[1, row + 2, i]
            lateral_sq = _maximum(dsq - height * height, 0.0)
            w_sq = dsq * kappa_sq + w0_sq
            work[j] = lateral_sq * (neg_half_inv_gamma_sq / w_sq) - _maximum(height * neg_inv_rear, 0.0)
            work[far0 + j] = far_share / (1.0 + _power_half_p(dsq * inv_d_half_sq, half_p))
            work[exp1 + j] = np.sqrt(dsq) * neg_inv_near
            inv_w = 1.0 / np.sqrt(w_sq)
            half_inv_d_sq = 0.5 / dsq
            work[lat0 + j] = 0.5 - fs0 * half_inv_d_sq
            work[lat0 + km + j] = 0.5 - fs1 * half_inv_d_sq
            work[lat0 + 2 * km + j] = 0.5 - fs2 * half_inv_d_sq
            t = slot0 + i
            if edged0:
                e = ext0 * inv_w
                c = y0 * inv_w
                work[t] = e - c
                work[t + m] = e + c
                t += 2 * m
            if edged1:
                e = ext1 * inv_w
                c = y1 * inv_w
                work[t] = e - c
                work[t + m] = e + c
                t += 2 * m
            if edged2:
                e = ext2 * inv_w
                c = y2 * inv_w
                work[t] = e - c
                work[t + m] = e + c
                t += 2 * m
            if rounded:
                work[t] = round_radius * inv_w
    return True


@_jit
def stage_readings(table, consts, work, out):
    """The shielding ``s = A·G·Φ`` from the evaluated ``exp``/``tanh`` blocks of ``work`` (after
    :func:`stage_arguments`, ``np.exp`` and ``np.tanh``), the product over obstacles and the noiseless readings
    ``V = (v_bias − full_scale) + full_scale · Π_k (1 − s_k)`` [V] ``out[0]`` ``(m,)``; and each sensor's true
    distance ``min_k d`` [m] ``out[1]`` ``(m,)``. A factor of Φ without a tanh argument (an infinite extent or
    radius) is the reference's exact 1."""
    nk = table.shape[0]
    m = out.shape[1]
    tanh0, dsq0, far0, lat0 = _layout(table, m)
    km = nk * m
    near_share = consts[NEAR_SHARE]
    base = consts[V_BIAS] - consts[FULL_SCALE]
    full_scale = consts[FULL_SCALE]
    for i in range(m):
        unshielded = 1.0
        dmin = np.inf
        for k in range(nk):
            j = k * m + i
            amp = work[far0 + j] + near_share * work[km + j]
            g = work[j]
            lat2 = work[lat0 + 2 * km + j]
            t = tanh0 + int(table[k, T_TANH_SLOT]) * m + i
            e0 = 1.0
            e1 = 1.0
            e2 = 1.0
            if table[k, T_EDGED] > 0.0:
                e0 = 1.0 - work[lat0 + j] * ((2.0 - work[t]) - work[t + m])
                t += 2 * m
            if table[k, T_EDGED + 1] > 0.0:
                e1 = 1.0 - work[lat0 + km + j] * ((2.0 - work[t]) - work[t + m])
                t += 2 * m
            if table[k, T_EDGED + 2] > 0.0:
                e2 = 1.0 - lat2 * ((2.0 - work[t]) - work[t + m])
                t += 2 * m
            round_term = 1.0
            if table[k, T_ROUND] > 0.0:
                tr = work[t]
                b = 1.0 - table[k, T_ROUND_SELECT] * lat2
                round_term = tr * (1.0 - b * (1.0 - tr))
            cov = ((e0 * e1) * e2) * round_term
            s = (amp * g) * cov
            if k == 0:
                unshielded = 1.0 - s
            else:
                unshielded = unshielded * (1.0 - s)
            d = np.sqrt(work[dsq0 + j])
            if d < dmin or d != d:
                dmin = d
        out[0, i] = base + full_scale * unshielded
        out[1, i] = dmin


@_jit_fma
def skin_world_poses_homogeneous(in_link, link_start, placements, out):
    """The skin's sensor centres and normals in the world (:meth:`SensorSkin.world_poses
    <whap_console.core.sensor_skin.SensorSkin.world_poses>`) into ``out`` ``(2, m, 3)``: for the sensors
    ``link_start[l] ≤ i < link_start[l + 1]`` of link ``l``, ``out[0, i] = R_l p_i + t_l`` [m] and
    ``out[1, i] = R_l n_i`` from ``in_link`` ``(2, m, 3)`` (positions, normals in the link frame) and each link's
    placement as its ``(4, 4)`` homogeneous matrix (``R`` its upper left block, ``t`` its last column; a tuple, one
    per link — one pinocchio call per link).

    Each component is one fused multiply-add chain over the 3 axes in axis order, then ``+ t`` — the order and
    rounding of OpenBLAS's dgemm kernel behind numpy's ``in_link @ R.T`` on the machines measured, so bit for bit
    the numpy form; :func:`world_poses_match_numpy` checks that once per process and size, and the skin runs
    the numpy form where it does not hold."""
    for l in range(len(placements)):
        h = placements[l]
        for p in range(2):
            for i in range(link_start[l], link_start[l + 1]):
                for c in range(3):
                    acc = 0.0
                    for k in range(3):
                        acc += in_link[p, i, k] * h[c, k]
                    if p == 0:
                        acc = acc + h[c, 3]
                    out[p, i, c] = acc


_poses_ok: dict = {}  # sensors on one link -> the loop gives numpy's bits on this machine


def world_poses_match_numpy(sizes, trials: int = 60) -> bool:
    """Whether :func:`skin_world_poses_homogeneous` gives numpy's
    ``np.matmul(stack (2, m_l, 3), R.T[None]); [0] += t`` bit for bit for every per-link sensor count ``m_l`` of
    ``sizes``, on seeded random rotations (pinocchio's column-major layout), translations and link-frame points of
    mixed scales; once per size and process."""
    ok = AVAILABLE
    for size in sizes:
        key = int(size)
        hit = _poses_ok.get(key)
        if hit is None:
            rng = np.random.default_rng(16)
            hit = True
            for _ in range(trials):
                quat = rng.normal(size=4)
                w, x, y, z = quat / np.linalg.norm(quat)
                rot = np.asfortranarray([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
                trans = rng.normal(size=3) * rng.choice([0.01, 1.0])
                stack = rng.normal(size=(2, key, 3)) * rng.choice([1e-3, 0.1, 1.0])
                ref = np.empty((2, key, 3))
                np.matmul(stack, rot.T[None], out=ref)
                ref[0] += trans
                homogeneous = np.eye(4)  # pinocchio's SE3.homogeneous: row-major (4, 4)
                homogeneous[:3, :3] = rot
                homogeneous[:3, 3] = trans
                out_h = np.empty((2, key, 3))
                skin_world_poses_homogeneous(stack, np.array([0, key], np.int64), (homogeneous,), out_h)
                if not np.array_equal(out_h, ref):
                    hit = False
                    break
            _poses_ok[key] = hit
        ok = ok and hit
    return ok


class Workspace:
    """The preallocated flat buffer of one problem size (``K`` obstacles with ``S`` tanh arguments per sensor,
    ``m`` sensors; reused every step) and its contiguous ``exp`` ``(2·K·m)`` and ``tanh`` ``(S·m)`` blocks."""

    __slots__ = ("shape", "work", "exp", "tanh")

    def __init__(self, k: int, s: int, m: int):
        self.shape = (k, s, m)
        self.work = np.empty((7 * k + s) * m)
        self.exp = self.work[:2 * k * m]
        self.tanh = self.work[2 * k * m:(2 * k + s) * m]


def warm_up() -> None:
    """Compile (first run) or load from the on-disk cache every kernel of this module."""
    if not AVAILABLE:
        return
    consts = np.array([0.55, 0.45, 100.0, 2.0, -140.0, 2e-4, 0.36, -0.5, -250.0, 3.0, 2.05])
    table = obstacle_table(np.array([[0, 1, 2]]), np.full((1, 3), 0.1), np.full((1, 3), 0.1), np.full(1, np.inf),
                           np.zeros(1))
    ws = Workspace(1, tanh_slots(table), 1)
    stage_arguments(np.full((2, 3, 1), 0.5), np.zeros((1, 3)), table, consts, ws.work)
    stage_readings(table, consts, ws.work, np.empty((2, 1)))
    world_poses_match_numpy([1], trials=1)
