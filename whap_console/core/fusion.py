"""A neighbour-fusion distance estimate (beyond the paper): the obstacle's gap to the *face*, not only to each
sensor centre.

The paper estimates each sensor's distance from its own reading (Eq. 9) and remarks that "it is possible to
reconstruct the obstacle surface and range more accurately" from several sensors. A sensor alone cannot tell a
near obstacle off its axis from a far one on it: the 60 mm pipe touching the face 50 mm off a sensor's axis
reads like the pipe 70 mm away on it (Fig. 3's offset curves, :meth:`SensorPhysics.on_axis_reading`). Its
neighbours can.

**Model (pairs on one face).** The calibration object of Eq. 9 — the 60 mm pipe, parallel to the face — lies
across the segment between two neighbouring sensors ``i`` and ``j`` (centres ``s`` apart on one face),
perpendicular to it, at position ``x ∈ [−w, s + w]`` along it (``w`` = :data:`BEYOND`) and gap ``g`` from the
face. Its readings are ``V_i = V(g, |x|)``, ``V_j = V(g, |s − x|)`` with ``V(g, ρ)`` the sensor model's response
to the pipe ``ρ`` off its axis. A table over quantised ``(s, V_i, V_j)`` holds the **smallest** gap consistent
with the two readings (min over the samples of ``(g, x)`` that fall in the cell, then over the neighbouring
cells: quantisation and noise never make it larger). Where no sample falls the pair says nothing.

**Edge pairs.** Two sensors on the two faces of a convex edge of their link (e.g. the forearm's inner and
front faces): the pipe lies parallel to the edge, in front of both faces (the corner), its axis anywhere on the
corner's cross-section; its gap is its distance to the wedge of the two face planes. One table layer per pair
(its geometry is its own), from the sensor model's readings of both sensors for sampled axis positions
(2.5 mm apart; a true axis between samples may be half their diagonal nearer, so that much is taken off). This
is the stress campaign's forearm-edge case: the pipe 24–72 mm off the nearest sensor's axis, beyond the last
row, read 33–95 mm away at a true 15–55 mm; the edge pairs read it within −6 … +1.5 mm of the true clearance.

**The along-the-row veto.** The same pair readings also fit a pipe lying *along* the pair's line, on both axes
(Fig. 6's set-up: the pipe over a row of sensors), at a larger gap. A *witness* — a sensor beside ``i`` (or
``j``), across the pair's line — tells them apart: a pipe across the pair reaches the witness as it reaches
``i`` (same offset), a pipe along the row leaves the witness reading clearly weaker. A pair whose witness
reads more than :data:`VETO` [V] above its member is ignored. A pair without a witness (a single row of
sensors) cannot be vetoed.

**Estimate.** Each sensor's fused distance is the smallest of its own Eq. 9 estimate and the gaps of the
non-vetoed pairs it belongs to; it is fed to the filter as a corrected reading (Eq. 9 forward:
``c'_i = min(c_i, c_min,i + (g − d_min)(c_max,i − c_min,i)/(d_max − d_min))``). Conservative by
construction: never farther than the single-sensor estimate.

**Cost.** Pairs, witnesses and the table are precomputed (:class:`NeighbourFusion`); each period is a fixed
number of vectorised numpy operations on arrays of ``m`` readings and ``P`` pairs, ``P ≤ m · max_pairs``:
linear in sensors, no Python loop over sensors. About 14–20 µs at 49 sensors (``whap-console bench``,
stage ``fusion``).

**Assumptions and where it fails.** (1) One obstacle per neighbourhood: two obstacles in front of two
neighbours read as one pipe between them, nearer than either (a false near: the arm stops early, never late).
(2) The calibration object class: a long pipe parallel to the face. A flat plate or a wall shields every
neighbour alike and reads as a pipe between them, nearer than it is (again early). A small ball or a thin rod
between sensors shields less than the pipe would and is still seen too far (the fusion helps, it does not
reach the true gap). (3) On a single row of sensors (no witness) a pipe along the row is read as a pipe
across it, nearer than it is (early stop). (4) Readings flagged invalid by the fault monitor are used as
given (the monitor replaces them with its fail-safe value). ``tests/test_fusion.py`` shows (1)–(3).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from whap_console.core.obstacles import KIND_CODE, ObstacleArrays, rotation_with_z_along
from whap_console.core.sensor_physics import SensorPhysics

PAIR_RADIUS = 0.130  #: [m] neighbours: sensors of one face with centres at most this far apart
SPACING_BINS = np.round(np.arange(0.040, PAIR_RADIUS + 0.0051, 0.010), 3)  #: [m] pair spacings of the table
BEYOND = 0.0  #: [m] the pipe may lie this far beyond either sensor of the pair (0: between them only;
#: beyond the last sensor its far neighbour says nothing, and the near one alone cannot tell gap from offset)
GAP_MAX = 0.200  #: [m] gaps sampled in the table
GAP_STEP = 0.001  #: [m]
OFFSET_STEP = 0.001  #: [m] sampling of the offset along the pair
READING_STEP = 0.005  #: [V] table bins of each reading
VETO = 0.030  #: [V] a witness reading this much above its pair member vetoes the pair (10 σ of 3 mV noise)
FACE_COS = math.cos(math.radians(8.0))  #: same face: normals within 8°
FACE_PLANE = 0.003  #: [m] ... and centres within 3 mm of each other's plane
WITNESS_ALONG = 0.025  #: [m] a witness lies within this of the perpendicular through its pair member
WITNESS_ACROSS = (0.030, 0.110)  #: [m] ... at this distance from the pair's line
NEIGHBOURS = 8  #: each sensor's nearest same-link sensors considered for its pairs and witnesses
EDGE_RADIUS = 0.120  #: [m] edge pairs: sensors on two faces of a convex edge at most this far apart
EDGE_ANGLE_DEG = 30.0  #: [deg] ... whose normals differ by more than this
EDGE_REACH = 0.15  #: [m] the corner's cross-section is sampled this far around the pair's midpoint
EDGE_STEP = 0.0025  #: [m] ... at this pitch
PIPE_RADIUS = 0.030  #: [m] the calibration pipe (the paper's 60 mm steel pipe)
EDGE_PER_SENSOR = 2  #: each sensor's nearest edge partners kept (edge pairs ≤ 2 m)
EDGE_KEY_STEP = 0.001  #: [m] sensors' distances to the edge are rounded to this for the shared layers


@functools.lru_cache(maxsize=8)
def _table(physics_key, physics: SensorPhysics):
    """``(table (S, B, B) [m], v_lo [V], B)``: the smallest gap consistent with readings ``(V_i, V_j)`` of a pair
    ``SPACING_BINS[s]`` apart (``inf``: no consistent pipe across the pair). ``physics_key`` keys the cache."""
    v_lo = physics.params.v_bias - physics.params.full_scale - 0.1
    v_hi = physics.params.v_bias + 0.1
    bins = int(math.ceil((v_hi - v_lo) / READING_STEP)) + 1
    gaps = np.arange(0.0, GAP_MAX + 1e-9, GAP_STEP)
    offsets = np.arange(0.0, SPACING_BINS[-1] + BEYOND + OFFSET_STEP, OFFSET_STEP)
    # V(g, ρ): (offsets, gaps), Fig. 3's offset curves of the calibration object
    resp = np.stack([physics.on_axis_reading("pipe60", gaps, float(rho)) for rho in offsets])
    table = np.full((SPACING_BINS.size, bins, bins), np.inf)
    for s_idx, s in enumerate(SPACING_BINS):
        xs = np.arange(-BEYOND, s + BEYOND + 1e-9, OFFSET_STEP)
        ri = np.rint(np.abs(xs) / OFFSET_STEP).astype(int)
        rj = np.rint(np.abs(s - xs) / OFFSET_STEP).astype(int)
        qa = np.rint((resp[ri] - v_lo) / READING_STEP).astype(int)  # (x, g)
        qb = np.rint((resp[rj] - v_lo) / READING_STEP).astype(int)
        g = np.broadcast_to(gaps, qa.shape)
        for a, b in ((qa, qb), (qb, qa)):  # the pair's order does not matter
            np.minimum.at(table[s_idx], (np.clip(a, 0, bins - 1).ravel(), np.clip(b, 0, bins - 1).ravel()), g.ravel())
    from scipy.ndimage import minimum_filter

    table = minimum_filter(table, size=(1, 3, 3), mode="nearest")  # a reading in a neighbouring bin: no larger
    return table, v_lo, bins


def _pairs(skin, radius: float, k_nearest: int = NEIGHBOURS):
    """``(I, J, WI, WJ, s)`` over the same-face pairs of ``skin`` (link frame): each sensor with its
    ``k_nearest`` nearest sensors of its link within ``radius`` [m], kept if no third sensor among them is nearer
    to both (the relative-neighbourhood graph: a grid's diagonals go — a pipe across a diagonal pair lies at a
    slant to it, and the perpendicular model would read it nearer than it is). ``WI``/``WJ``: the witness beside
    each member (the member itself when there is none). Vectorised over sensors (kd-tree queries)."""
    from scipy.spatial import cKDTree

    pos, nrm = skin.position_in_link, skin.normal_in_link
    out = []
    for idx in skin.indices_by_link.values():
        idx = np.arange(skin.count)[idx]
        if idx.size < 2:
            continue
        p, n = pos[idx], nrm[idx]
        k = min(k_nearest + 1, idx.size)
        dist, nb = cKDTree(p).query(p, k=k, distance_upper_bound=radius)
        dist, nb = dist[:, 1:], nb[:, 1:]  # (m_l, k-1); missing neighbours: inf, index m_l
        nb = np.where(np.isfinite(dist), nb, -1)
        i_loc = np.repeat(np.arange(idx.size), nb.shape[1])
        j_loc = nb.ravel()
        ok = j_loc > i_loc  # each pair once (j = -1: no neighbour)
        i_loc, j_loc = i_loc[ok], j_loc[ok]
        if i_loc.size == 0:
            continue
        d = p[j_loc] - p[i_loc]
        s = np.linalg.norm(d, axis=1)
        same = ((np.einsum("ij,ij->i", n[i_loc], n[j_loc]) >= FACE_COS)
                & (np.abs(np.einsum("ij,ij->i", n[i_loc], d)) <= FACE_PLANE)
                & (np.abs(np.einsum("ij,ij->i", n[j_loc], d)) <= FACE_PLANE))
        i_loc, j_loc, d, s = i_loc[same], j_loc[same], d[same], s[same]
        if i_loc.size == 0:
            continue
        e = d / s[:, None]
        # the relative-neighbourhood test over the neighbours of i (k candidates per pair)
        cand = nb[i_loc]  # (P, k-1)
        valid = cand >= 0
        cpos = p[np.where(valid, cand, 0)]
        d_i = np.linalg.norm(cpos - p[i_loc][:, None, :], axis=-1)
        d_j = np.linalg.norm(cpos - p[j_loc][:, None, :], axis=-1)
        blocker = valid & (cand != j_loc[:, None]) & (d_i < s[:, None] - 1e-9) & (d_j < s[:, None] - 1e-9)
        blocker &= (n[np.where(valid, cand, 0)] * n[i_loc][:, None, :]).sum(-1) >= FACE_COS
        keep = ~blocker.any(axis=1)
        i_loc, j_loc, e, s = i_loc[keep], j_loc[keep], e[keep], s[keep]
        witnesses = []
        for member, other in ((i_loc, j_loc), (j_loc, i_loc)):
            cand = nb[member]
            valid = (cand >= 0) & (cand != other[:, None])
            cc = np.where(valid, cand, 0)
            r = p[cc] - p[member][:, None, :]  # (P, k-1, 3)
            nm = n[member][:, None, :]
            height = (r * nm).sum(-1)
            along = (r * e[:, None, :]).sum(-1)
            across = np.linalg.norm(r - along[..., None] * e[:, None, :] - height[..., None] * nm, axis=-1)
            fit = (valid & ((n[cc] * nm).sum(-1) >= FACE_COS) & (np.abs(height) <= FACE_PLANE)
                   & (np.abs(along) <= WITNESS_ALONG) & (across >= WITNESS_ACROSS[0])
                   & (across <= WITNESS_ACROSS[1]))
            score = np.where(fit, np.abs(along), np.inf)
            best = score.argmin(axis=1)
            has = np.isfinite(score[np.arange(score.shape[0]), best])
            witnesses.append(idx[np.where(has, cc[np.arange(cc.shape[0]), best], member)])
        out.append((idx[i_loc], idx[j_loc], witnesses[0], witnesses[1], s))
    if not out:
        return (np.zeros(0, int),) * 4 + (np.zeros(0),)
    return tuple(np.concatenate([o[c] for o in out]) for c in range(5))


def _edge_pairs(skin, radius: float = EDGE_RADIUS):
    """``(I, J)``: pairs of sensors of one link on two faces meeting at a convex edge (normals between
    :data:`EDGE_ANGLE_DEG` and 180° − it apart — not opposite faces —, each sensor behind the other's plane),
    centres at most ``radius`` [m] apart."""
    from scipy.spatial import cKDTree

    pos, nrm = skin.position_in_link, skin.normal_in_link
    cos_edge = math.cos(math.radians(EDGE_ANGLE_DEG))
    out_i, out_j = [], []
    for idx in skin.indices_by_link.values():
        idx = np.arange(skin.count)[idx]
        if idx.size < 2:
            continue
        pairs = np.array(sorted(cKDTree(pos[idx]).query_pairs(radius)), dtype=int).reshape(-1, 2)
        if pairs.size == 0:
            continue
        i, j = idx[pairs[:, 0]], idx[pairs[:, 1]]
        d = pos[j] - pos[i]
        cos_ij = np.einsum("ij,ij->i", nrm[i], nrm[j])
        ok = ((np.abs(cos_ij) < cos_edge) & (np.einsum("ij,ij->i", nrm[i], d) < -FACE_PLANE)
              & (np.einsum("ij,ij->i", nrm[j], -d) < -FACE_PLANE))
        i, j, dist = i[ok], j[ok], np.linalg.norm(d[ok], axis=1)
        # each sensor keeps its EDGE_PER_SENSOR nearest partners; a pair stays if one of its sensors keeps it
        keep = np.zeros(i.size, dtype=bool)
        for a in (i, j):
            order = np.lexsort((dist, a))
            first = np.r_[0, np.flatnonzero(np.diff(a[order])) + 1]
            rank = np.arange(order.size) - np.repeat(first, np.diff(np.r_[first, order.size]))
            keep[order[rank < EDGE_PER_SENSOR]] = True
        out_i.append(i[keep])
        out_j.append(j[keep])
    if not out_i:
        return np.zeros(0, int), np.zeros(0, int)
    return np.concatenate(out_i), np.concatenate(out_j)


def _edge_key(p_i, n_i, p_j, n_j) -> tuple:
    """The pair's geometry relative to its edge, quantised (the layer depends on nothing else): each sensor's
    distance to the edge line (:data:`EDGE_KEY_STEP`), the angle between the normals (1°), the offset along
    the edge (10 mm, unsigned)."""
    t = np.cross(n_i, n_j)
    t /= np.linalg.norm(t)
    n_mat = np.vstack([n_i, n_j])
    edge_point = np.linalg.lstsq(n_mat, np.array([n_i @ p_i, n_j @ p_j]), rcond=None)[0]

    def to_edge(p):
        r = p - edge_point
        return float(np.linalg.norm(r - (r @ t) * t))

    phi = math.degrees(math.acos(float(np.clip(n_i @ n_j, -1.0, 1.0))))
    q = EDGE_KEY_STEP
    return (round(to_edge(p_i) / q), round(to_edge(p_j) / q), round(phi), round(abs(float(t @ (p_j - p_i))) / 0.010))


def _canonical(key: tuple):
    """``(p_i, n_i, p_j, n_j)`` of :func:`_edge_key`'s geometry: the edge along z through the origin, face ``i``
    the half-plane ``y = 0, x < 0`` (normal +y), face ``j`` turned by the angle between the normals."""
    d_i, d_j, phi, delta = key[0] * EDGE_KEY_STEP, key[1] * EDGE_KEY_STEP, math.radians(key[2]), key[3] * 0.010
    n_i = np.array([0.0, 1.0, 0.0])
    n_j = np.array([math.sin(phi), math.cos(phi), 0.0])
    p_i = np.array([-d_i, 0.0, 0.0])
    p_j = np.array([d_j * math.cos(phi), -d_j * math.sin(phi), delta])
    return p_i, n_i, p_j, n_j


@functools.lru_cache(maxsize=1024)
def _edge_layer_cached(physics_key, physics, key: tuple, v_lo: float, bins: int) -> np.ndarray:
    """:func:`_edge_layer` of the canonical geometry of ``key`` (:func:`_edge_key`; float32, read-only), cached
    by the sensor model and the key: pairs alike share one layer."""
    layer = _edge_layer(physics, *_canonical(key), v_lo, bins).astype(np.float32)
    layer.setflags(write=False)
    return layer


def _edge_layer(physics: SensorPhysics, p_i, n_i, p_j, n_j, v_lo: float, bins: int) -> np.ndarray:
    """``(bins, bins)`` [m]: for readings ``(V_i, V_j)`` of two sensors on the two faces of a convex edge, the
    smallest gap between the link and the calibration pipe lying parallel to the edge, in front of both faces
    (the corner), consistent with them (``inf``: none). The link near the edge is the wedge of the two face
    planes; the pipe's axis is sampled over the corner's cross-section through the pair's midpoint."""
    t = np.cross(n_i, n_j)
    t /= np.linalg.norm(t)
    mid = 0.5 * (p_i + p_j)
    a = n_i - t * (n_i @ t)
    a /= np.linalg.norm(a)
    b = np.cross(t, a)
    r = PIPE_RADIUS
    span = np.arange(-EDGE_REACH, EDGE_REACH + 1e-9, EDGE_STEP)
    uu, vv = np.meshgrid(span, span)
    centres = mid + uu.reshape(-1, 1) * a + vv.reshape(-1, 1) * b  # (K, 3) pipe axis points
    h_i = (centres - p_i) @ n_i  # heights above each face plane
    h_j = (centres - p_j) @ n_j
    # distance from the axis to the wedge {h_i ≤ 0} ∩ {h_j ≤ 0}: a face's plane where the foot is on the other's
    # inner side, else the edge line
    foot_i = centres - h_i[:, None] * n_i
    foot_j = centres - h_j[:, None] * n_j
    ok_i = (foot_i - p_j) @ n_j <= 0
    ok_j = (foot_j - p_i) @ n_i <= 0
    n_mat = np.vstack([n_i, n_j])  # the edge line: both plane equations
    rhs = np.array([n_i @ p_i, n_j @ p_j])
    edge_point = np.linalg.lstsq(n_mat, rhs, rcond=None)[0]
    rel = centres - edge_point
    to_edge = np.linalg.norm(rel - np.outer(rel @ t, t), axis=1)
    dist = np.where(ok_i, h_i, np.where(ok_j, h_j, to_edge))
    corner = (h_i > 0) & (h_j > 0) & (dist >= r) & (dist <= r + GAP_MAX)
    centres, gap = centres[corner], dist[corner] - r
    layer = np.full((bins, bins), np.inf)
    if gap.size == 0:
        return layer
    k = centres.shape[0]
    obstacles = ObstacleArrays(np.full(k, KIND_CODE["cylinder"]), centres,
                               np.broadcast_to(rotation_with_z_along(t), (k, 3, 3)).copy(),
                               np.tile([r, 0.3, 0.0], (k, 1)))
    s = physics.shielding(np.vstack([p_i, p_j]), np.vstack([n_i, n_j]), obstacles)  # (K, 2)
    v = physics.params.v_bias - physics.params.full_scale * s
    q = np.clip(np.rint((v - v_lo) / READING_STEP).astype(int), 0, bins - 1)
    # a true axis between two samples: up to half their diagonal nearer than the nearest sample's gap
    np.minimum.at(layer, (q[:, 0], q[:, 1]), np.maximum(gap - EDGE_STEP / math.sqrt(2.0), 0.0))
    from scipy.ndimage import minimum_filter

    return minimum_filter(layer, size=3, mode="nearest")


class NeighbourFusion:
    """The neighbour-fusion estimate for one skin, sensor model and calibration (see the module docstring).

    Args:
        skin: the :class:`~whap_console.core.sensor_skin.SensorSkin` (pairs and witnesses from its link-frame
            geometry: faces are rigid, so once).
        physics: the sensor model whose response ``V(g, ρ)`` to the calibration pipe builds the table.
        calibration: the Eq. 9 :class:`~whap_console.core.sensor_physics.Calibration` (``c_min``, ``c_max``,
            ``d_min``, ``d_max``) that turns a gap back into a reading.
        pair_radius: [m] neighbourhood radius.
        edges: also pair sensors across a convex edge of their link (the pipe in the corner); only for the
            fringing-field model (:class:`SensorPhysics` readings), not for a model overriding its readings.
    """

    def __init__(self, skin, physics: SensorPhysics, calibration, pair_radius: float = PAIR_RADIUS,
                 edges: bool = True):
        table, self.v_lo, self.bins = _table((type(physics).__name__, physics.params), physics)
        I, J, WI, WJ, s = _pairs(skin, pair_radius)
        m = skin.count
        s_idx = np.clip(np.rint((s - SPACING_BINS[0]) / 0.010).astype(int), 0, SPACING_BINS.size - 1)
        layer = self.bins * self.bins
        # edge pairs: their own layer each (the corner's geometry is the pair's), no witness
        # (their layers use the model's shielding, so only for a model whose readings are that shielding: not the
        # ideal range sensor, which overrides noiseless_readings)
        standard = type(physics).noiseless_readings is SensorPhysics.noiseless_readings
        EI, EJ = _edge_pairs(skin) if edges and standard else (np.zeros(0, int), np.zeros(0, int))
        pos, nrm = skin.position_in_link, skin.normal_in_link
        key = (type(physics).__name__, physics.params)
        keys = [_edge_key(pos[i], nrm[i], pos[j], nrm[j]) for i, j in zip(EI, EJ, strict=True)]
        distinct = list(dict.fromkeys(keys))
        edge_layers = [_edge_layer_cached(key, physics, k, self.v_lo, self.bins).ravel() for k in distinct]
        self.edge_pair_count = int(EI.size)
        e_idx = table.shape[0] + np.array([distinct.index(k) for k in keys], dtype=int)
        I, J = np.concatenate([I, EI]), np.concatenate([J, EJ])
        WI, WJ = np.concatenate([WI, EI]), np.concatenate([WJ, EJ])
        s = np.concatenate([s, np.linalg.norm(pos[EJ] - pos[EI], axis=1)])
        s_idx = np.concatenate([s_idx, e_idx])
        self.pairs = (I, J, WI, WJ, s)
        self.pair_count = n = int(I.size)
        # the flat table plus one layer of inf: a dummy pair (index n) looks it up, pads every sensor's pair list
        inf_layer = table.shape[0] + len(distinct)
        self._table = np.concatenate([table.ravel(), *edge_layers, np.full(layer, np.inf)]).astype(np.float32)
        self._base = np.append(s_idx * layer, inf_layer * layer).astype(np.intp)  # (P + 1,)
        self._sentinel = np.intp(inf_layer * layer)
        # one gather of the quantised readings: [I, dummy, J, dummy, WI, dummy, WJ, dummy]
        zero = np.zeros(1, dtype=np.intp)
        self._gather = np.concatenate([I, zero, J, zero, WI, zero, WJ, zero]).astype(np.intp)
        self._n1 = n + 1
        self._veto_bins = int(round(VETO / READING_STEP))
        self._inv_step = 1.0 / READING_STEP
        self._offset = -self.v_lo / READING_STEP
        lists = [[] for _ in range(m)]
        for p, (i, j) in enumerate(zip(I, J, strict=True)):
            lists[i].append(p)
            lists[j].append(p)
        width = max([len(x) for x in lists] + [1])
        self._of_sensor = np.full((m, width), n, dtype=np.intp)  # padded with the dummy pair
        for i, x in enumerate(lists):
            self._of_sensor[i, :len(x)] = x
        self._of_sensor_t = np.ascontiguousarray(self._of_sensor.T)
        cal = calibration
        slope = (np.asarray(cal.c_max, float) - np.asarray(cal.c_min, float)) / (cal.d_max - cal.d_min)  # [V/m]
        self._slope = slope
        self._intercept = np.asarray(cal.c_min, float) - cal.d_min * slope  # Eq. 9: c = intercept + slope · d

    def gaps(self, readings: np.ndarray) -> np.ndarray:
        """``(..., m)`` [m]: each sensor's smallest consistent pair gap (``inf`` where no pair says anything).

        ``readings`` ``(..., m)`` [V]; leading dimensions are batches (e.g. the coverage map's points).
        """
        q = (np.asarray(readings, dtype=float) * self._inv_step + self._offset).astype(np.intp)
        np.minimum(np.maximum(q, 0, out=q), self.bins - 1, out=q)  # (two ufuncs: cheaper than np.clip here)
        g = q[..., self._gather]
        n1 = self._n1
        qi, qj, wi, wj = g[..., :n1], g[..., n1:2 * n1], g[..., 2 * n1:3 * n1], g[..., 3 * n1:]
        veto = ((wi - qi) > self._veto_bins) | ((wj - qj) > self._veto_bins)
        flat = np.where(veto, self._sentinel, qi * self.bins + qj + self._base)
        g = self._table[flat]
        if g.ndim == 1:  # the control step: (width, m), reduced along its first axis (contiguous)
            return np.minimum.reduce(g[self._of_sensor_t], axis=0)
        return g[..., self._of_sensor].min(axis=-1)

    def readings(self, readings: np.ndarray) -> np.ndarray:
        """``(..., m)`` [V]: the readings the filter is fed, ``min(c_i, Eq. 9 reading of the fused gap)``."""
        v = np.asarray(readings, dtype=float)
        if self.pair_count == 0:
            return v
        return np.minimum(v, self.gaps(v) * self._slope + self._intercept)

    def distance_estimate(self, readings: np.ndarray, calibration) -> np.ndarray:
        """``(..., m)`` [m]: the fused distance, ``min(Eq. 9 estimate, fused gap)``."""
        return calibration.distance_estimate(self.readings(readings))


ESTIMATES = ("single", "fusion")  #: ``SimConfig.estimate``: the paper's per-sensor Eq. 9, or this fusion
