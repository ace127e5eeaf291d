"""A neighbour-fusion distance estimate (beyond the paper): the obstacle's gap to the *face*, not only to each
sensor centre.

The paper estimates each sensor's distance from its own reading (Eq. 9) and remarks that "it is possible to
reconstruct the obstacle surface and range more accurately" from several sensors. A sensor alone cannot tell a
near obstacle off its axis from a far one on it: the 60 mm pipe touching the face 50 mm off a sensor's axis
reads like the pipe 70 mm away on it (Fig. 3's offset curves, :meth:`SensorPhysics.on_axis_reading`). Its
neighbours can.

**Model.** The calibration object of Eq. 9 — the 60 mm pipe, parallel to the face — lies across the segment
between two neighbouring sensors ``i`` and ``j`` (centres ``s`` apart on one face), perpendicular to it, at
position ``x ∈ [−w, s + w]`` along it (``w`` = :data:`BEYOND`) and gap ``g`` from the face. Its readings are
``V_i = V(g, |x|)``, ``V_j = V(g, |s − x|)`` with ``V(g, ρ)`` the sensor model's response to the pipe ``ρ`` off
its axis. A table over quantised ``(s, V_i, V_j)`` holds the **smallest** gap consistent with the two readings
(min over the samples of ``(g, x)`` that fall in the cell, then over the neighbouring cells: quantisation and
noise never make it larger). Where no sample falls the pair says nothing.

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
linear in sensors, no Python loop over sensors.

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

from whap_console.core.sensor_physics import SensorPhysics

PAIR_RADIUS = 0.130  #: [m] neighbours: sensors of one face with centres at most this far apart
SPACING_BINS = np.round(np.arange(0.040, PAIR_RADIUS + 0.0051, 0.010), 3)  #: [m] pair spacings of the table
BEYOND = 0.0  #: [m] the pipe may lie this far beyond either sensor of the pair (0: between them only)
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


class NeighbourFusion:
    """The neighbour-fusion estimate for one skin, sensor model and calibration (see the module docstring).

    Args:
        skin: the :class:`~whap_console.core.sensor_skin.SensorSkin` (pairs and witnesses from its link-frame
            geometry: faces are rigid, so once).
        physics: the sensor model whose response ``V(g, ρ)`` to the calibration pipe builds the table.
        calibration: the Eq. 9 :class:`~whap_console.core.sensor_physics.Calibration` (``c_min``, ``c_max``,
            ``d_min``, ``d_max``) that turns a gap back into a reading.
        pair_radius: [m] neighbourhood radius.
    """

    def __init__(self, skin, physics: SensorPhysics, calibration, pair_radius: float = PAIR_RADIUS):
        table, self.v_lo, self.bins = _table((type(physics).__name__, physics.params), physics)
        I, J, WI, WJ, s = _pairs(skin, pair_radius)
        self.pairs = (I, J, WI, WJ, s)
        self.pair_count = n = int(I.size)
        m = skin.count
        s_idx = np.clip(np.rint((s - SPACING_BINS[0]) / 0.010).astype(int), 0, SPACING_BINS.size - 1)
        layer = self.bins * self.bins
        # the flat table plus one layer of inf: a dummy pair (index n) looks it up, pads every sensor's pair list
        self._table = np.concatenate([table.ravel(), np.full(layer, np.inf)])
        self._base = np.append(s_idx * layer, table.shape[0] * layer).astype(np.intp)  # (P + 1,)
        self._sentinel = np.intp(table.shape[0] * layer)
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
        cal = calibration
        slope = (np.asarray(cal.c_max, float) - np.asarray(cal.c_min, float)) / (cal.d_max - cal.d_min)  # [V/m]
        self._slope = slope
        self._intercept = np.asarray(cal.c_min, float) - cal.d_min * slope  # Eq. 9: c = intercept + slope · d

    def gaps(self, readings: np.ndarray) -> np.ndarray:
        """``(..., m)`` [m]: each sensor's smallest consistent pair gap (``inf`` where no pair says anything).

        ``readings`` ``(..., m)`` [V]; leading dimensions are batches (e.g. the coverage map's points).
        """
        q = (np.asarray(readings, dtype=float) * self._inv_step + self._offset).astype(np.intp)
        np.clip(q, 0, self.bins - 1, out=q)
        g = q[..., self._gather]
        n1 = self._n1
        qi, qj, wi, wj = g[..., :n1], g[..., n1:2 * n1], g[..., 2 * n1:3 * n1], g[..., 3 * n1:]
        veto = ((wi - qi) > self._veto_bins) | ((wj - qj) > self._veto_bins)
        flat = np.where(veto, self._sentinel, qi * self.bins + qj + self._base)
        return self._table[flat][..., self._of_sensor].min(axis=-1)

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
