"""Edge points: a conservative distance at the bare edges of the sensed faces — beyond the paper.

Why: every WHAP sensor looks along its face's normal, and Eq. 15–16 restrict only each sensor's velocity along
that normal. A joint whose axis is parallel to a face's normal (the PUMA's q2 and q3 for the upper arm's and
forearm's side faces) moves the face *within its plane*, and sweeps the face's edge — the rounded end of the upper
arm, the forearm's tip — sideways into an obstacle beside it. The sensors nearest the edge see such an obstacle
only at a slant: traced in the ``hold_*`` matrix, the upper arm's elbow end met ``pipe_outer`` while its nearest
sensor (25 mm from the contact point) still read 67–73 mm, 100 mm at a true 25 mm. The paper's estimate (Eq. 9)
assumes the obstacle on the sensor's axis; off it, it is too far.

**Edge points** (:func:`~whap_console.core.skin_faces.face_edge_points`): the boundary of each face's region on
the link's real surface, every ~20 mm, each with its outward in-plane direction ``u`` (across the edge) — a
virtual sensor that looks where the real ones do not, with its own Eq. 15–16 row (``u`` in place of the
approach vector, the point's velocity from the link Jacobian). An edge across which a real sensor of the same link
looks (its normal within 30° of ``u``, within :data:`WATCHED_DISTANCE`: the convex edge between two sensed faces)
gets none: Eq. 14 has it.

**Its distance — the model rule** (``veto="model"``, the default; computed once per skin from the sensor
model, layout-independent): the point's bound is the nearest placement of an obstacle *beside the edge* that
explains what the sensors read. A placement is the calibration object of Eq. 9 — the 60 mm pipe — with its
nearest surface ``d`` from the edge point in the direction ``cos φ u + sin φ n`` (``φ`` in
:data:`CHECK_ELEVATIONS_DEG`: level with the face up to 90° over it, over the edge line; ``d`` every 2.5 mm up to
:data:`MODEL_GRID_END`). For every sensor of the point's link within :data:`CHECK_RADIUS` (any face) the
sensor model gives two readings per placement: the *strongest* an in-envelope obstacle there gives it — the
pipe lying along the edge, :data:`MODEL_PIPE_LENGTH` (2 m) long or as long as fits beside the link
(:func:`_fitting_half_lengths`: a straight pipe along the tangent of a concave outline runs into the link, and
its readings would explain anything) — and the *weakest* — a ball of the pipe's radius. A reading outside that
interval is an excess (in noise σ, :attr:`EdgePointGuard.sigma`); a placement whose summed squared excess over
the sensors exceeds :data:`REFUTE_CHI2` (one sensor 5σ off, or several a little) is refuted. The point's estimate
is the smallest ``d`` over the placements not refuted; ``d_far`` when none of its own near sensors sees anything
(a reading 5σ below ``v_far``), or when every placement is refuted: what the sensors see is then not beside the
edge — it is over a face, where the real sensors' rows of Eq. 14 hold it (the escape and the slide along the
pipe stay free: ``compare``'s ``escape_inside_dmin`` 1.00, ``slide_along_pipe`` 0.90), and the bound, which
assumed it beside the edge, is not trusted. Both extremes agree on the far sensors that see nothing: a
placement that the sensors beside it would see, but do not, is refuted too. The search runs as a compiled loop
(:func:`_edge_estimates`, the vectorised :meth:`EdgePointGuard.consistent` is its reference), sensors nearest
first, so a refuted placement is usually left after one or two sensors.

This replaces the first rule's witness (``veto="witness"``, strategy ``whap_hold_edges_witness``, kept for
comparison): there, a reading ``c_s`` of the :data:`K_SENSORS` nearest sensors of the point's own face proved
``d ≥ min{d : R_s(d) ≥ c_s}`` through the pipe's farthest-looking envelope ``R_s``, and the obstacle was taken
as over the face when the edge sensor's inward neighbour (the witness, :data:`WITNESS_STEP` further along
``−u``) saw at least :data:`VETO_RATIO` of the edge sensor's signal. On the optimised layout the witness is
missing or weak at the forearm's inner face (``compare``'s escape 0.00, slide 0.003); the model rule needs no
particular neighbour: every sensor near the point tests the hypothesis, on the point's face or another.

**Pipes crossing the edge** (the slots after the elevations; the bound along the normal only): an obstacle
over the face that reaches across the edge — a pipe crossing it, tilted or level — reads stronger at the face's
inner sensors than any placement along the edge explains, and every placement beside the edge is refuted. Each
crossing slot is one pipe axis through the point ``PIPE_RADIUS + d`` over the edge point
(:data:`CROSSING_ANGLES_DEG` from the edge's tangent, rising inward by :data:`CROSSING_TILTS_DEG`), from
:data:`CROSSING_OUTSIDE` beyond the edge line to an inward end in one band of :data:`CROSSING_BANDS`: the
strongest reading of the slot is the pipe ending at the band's far bound, the weakest at its near bound — one
family per slot, so a sensor cannot be explained by the long pipe and its neighbour by a short one (a test per
sensor across all bands, tried first, took the Fig. 6 pipe along the inner face for a pipe crossing its end
60 mm nearer, and stopped Fig. 6's approach 96 mm from the pipe).

**The at-the-edge rule** (:meth:`EdgePointGuard.at_the_edge`, the bound across the edge): where the model rule
refutes every placement, what the sensors see may still reach beyond the edge — a pipe tilted down past it, a
box over it — where the real sensors' rows (along their normals) do not hold the face's motion in its own
plane. When the point's edge sensor sees something that every sensor of its face further inward
(:data:`WITNESS_STEP`) sees less than :data:`AT_EDGE_RATIO` as strongly — the obstacle is nearer the edge than
over the face — the bound across the edge is the smallest distance estimate of the point's own near sensors
(the one the filter uses: fused under ``estimate = "fusion"``). An obstacle over the face (the escape and the
slide of ``compare``: the Fig. 6 pipe along the face, over the sensor row and both ends) reads about as strongly
inward (0.79–0.92 of the edge sensor's signal) and keeps the motion across the edge free.

**Its row in the filter**: the estimate becomes a reading of Eq. 9 with a unit span (``c = (d̂ − d_min)/(d_max −
d_min)``, ``c_max = 1``, ``c_min = 0``) appended to the real sensors' rows of Eq. 14 along ``u``: the edge point
slows from ``d_max`` and stops at ``d_min`` when its own motion across the edge approaches, exactly as a real
sensor does. Only edge points whose estimate is below ``d_max`` get a row (a handful, near an obstacle). That
row's estimate is the nearest placement level with the face (0–:data:`ACROSS_MAX_DEG`); ``whap_hold``'s step 8
adds a row along the face's normal whose estimate is the nearest at any elevation, up to over the edge line
(:meth:`EdgePointGuard.estimates`): an obstacle over the edge is approached along the normal, not across the edge.
Where the real sensors see the obstacle on their axes (the paper's Fig. 6 approach) the placements beside the
edge are refuted and Fig. 6 stays exact (onset, zero and rest as with Eq. 14, ``tests/test_hold_strategy.py``).

Its price: the bound is the *nearest* placement that explains the readings, and near a bare edge many do. The
calibration pipe alone, noiseless, on the default skin's 128 edge points (median, p90): directly over the edge
the normal row reaches d_min when the pipe is still 120, 150 mm away; at 60° over the face 100, 110 mm; level
beside the edge the row across it 60, 70 mm — the arm's approach toward an obstacle over or beside a bare edge
stops earlier than the paper's 30 mm over a sensor.

What it is not: conservative for obstacles that shield less than the ball (a thin rod, a ball under 60 mm is
seen later, as by the paper's sensors), nor under noise larger than the test allows. It assumes one
obstacle per neighbourhood (:data:`CHECK_RADIUS`, as :mod:`~whap_console.core.fusion` does): a second obstacle
beside the edge while one lies over the face near it is explained away by the first. A large flat obstacle
(a wall) beside the edge reads stronger than the long pipe at the far sensors, so it may be taken as over the
face. Where the sensors barely see the space beside an edge (a faint reading at all of them), a near placement
there is not refuted and the point slows its motion across the edge: the guard errs toward stopping early.
"""

from __future__ import annotations

import math

import numpy as np

from whap_console.core.constants import D_MIN, PIPE_RADIUS
from whap_console.core.fast_kernels import _jit
from whap_console.core.obstacles import KIND_CODE, Obstacle, ObstacleArrays
from whap_console.core.sensor_jacobian import point_rows, sensor_rows_in_link
from whap_console.core.skin_faces import EdgePoints

K_SENSORS = 2  #: real sensors per edge point (the nearest of the face it bounds)
MAX_SENSOR_DISTANCE = 0.10  #: [m] ... within this distance of the point
ELEVATIONS_DEG = (0.0, 15.0, 30.0)  #: φ: the pipe's direction from the edge point, from ``u`` toward ``n``
PIPE_LENGTH = 0.4  #: [m] the calibration pipe's length (shorter shields less: the scenes' pipes are 0.4 m)
#: [m] the model rule's strongest explanation: a pipe this long beside the edge, or as long as fits (an in-envelope
#: pipe may be long: ``hazardous_waste_cell``'s 2 m ``pipe_riser`` beside the upper arm's elbow end reads stronger
#: at the face's inner sensors than the 0.4 m pipe can, and refuted every placement there while the end swept in)
MODEL_PIPE_LENGTH = 2.0
GRID_STEP = 0.0025  #: [m] distance grid of the envelopes
GRID_END = 0.20  #: [m]
NOISE_SIGMAS = 5.0  #: a reading within this many noise σ of v_far says nothing (3σ: 6 % of steps saw noise somewhere)
WATCHED_COS = math.cos(math.radians(30.0))  #: an edge whose ``u`` is within 30° of a real sensor's normal ...
WATCHED_DISTANCE = 0.15  #: [m] ... within this distance is watched by that sensor (a convex edge of two faces)
WITNESS_STEP = 0.02  #: [m] the witness lies at least this far inward (along −u) of the edge sensor
VETO_RATIO = 0.35  #: the witness's signal ``v_far − c`` at least this share of the edge sensor's: over the face
CHECK_RADIUS = 0.25  #: [m] the model rule tests every sensor of the point's link within this distance of it ...
#: ... the nearest this many of them (the default skin has at most 22 there; a dense skin — the bench's 4,900 sensors —
#: would otherwise make the tables of every placement gigabytes)
CHECK_MAX = 24
#: φ of the model rule's placements: level with the face to 30° over it — the bound across the edge, the nearest of
#: these — and on up to 90°, over the edge line itself — with the level ones, the bound along the face's normal
#: (:meth:`EdgePointGuard.estimates`)
CHECK_ELEVATIONS_DEG = (0.0, 10.0, 20.0, 30.0, 45.0, 60.0, 75.0, 90.0)
ACROSS_MAX_DEG = 30.0  #: [deg] the placements up to this elevation bound the motion across the edge (along ``u``)
_N_ACROSS = sum(1 for e in CHECK_ELEVATIONS_DEG if e <= ACROSS_MAX_DEG)  # the first ones (the tuple is ascending)
#: [deg] the model rule's pipes *crossing* the edge, directly over the edge line: their axis this far from the edge's
#: tangent toward across it (90°: straight across, over the face); each is one more slot after the elevations, and
#: bounds the row along the normal only
CROSSING_ANGLES_DEG = (45.0, 90.0, 135.0)
CROSSING_TILTS_DEG = (0.0, 20.0)  #: [deg] ... rising from the face's plane this much as it runs inward
CROSSING_OUTSIDE = 0.3  #: [m] a crossing pipe reaches this far beyond the edge line
#: [m] the bands of a crossing pipe's inward end, from the edge line over the face (capped where it would enter the
#: link): one slot per band and axis, whose readings must all lie between the pipe ending at the band's two bounds
CROSSING_BANDS = ((0.0, 0.05), (0.05, 0.1), (0.1, 0.2), (0.2, 0.4), (0.4, 1.0))
PRECHECK_SENSORS = 3  #: the nearest check sensors whose prefix envelopes can refute a whole slot at once
_N_CROSSING = len(CROSSING_ANGLES_DEG) * len(CROSSING_TILTS_DEG)  # crossing axes
N_SLOTS = len(CHECK_ELEVATIONS_DEG) + _N_CROSSING * len(CROSSING_BANDS)  #: placement slots per edge point
#: [m] the weakest explanation: a ball of the 60 mm pipe's radius. Not the campaign envelope's smallest ball
#: (100 mm): measured, a 50 mm radius refutes placements that the 60 mm pipe beside the elbow end at another
#: orientation than along the edge does give, and 6 of the 25 elbow-end hold cases touch again
BALL_RADIUS = PIPE_RADIUS
REFUTE_CHI2 = NOISE_SIGMAS ** 2  #: Σ (excess/σ)² over the check sensors above this refutes a placement
MODEL_GRID_END = 0.10  #: [m] the model rule's farthest placement (an edge row acts only below d_max = 100 mm)
FIT_STEP = 0.02  #: [m] the model rule's pipe axis sampled this often for the fit beside the link
FIT_TOL = 0.001  #: [m] a pipe axis sample nearer than PIPE_RADIUS − this to the link enters it
FIT_DISTANCES = (0.0, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15)  #: [m] coarse distances of the fit
#: the at-the-edge rule: an edge sensor whose face's inward sensors all see its obstacle less than this share as
#: strongly reads an obstacle at the edge, not over the face (measured: the Fig. 6 pipe along the inner face, over
#: the sensor row and the face's ends, gives 0.79–0.92 at the edge points the model rule refutes)
AT_EDGE_RATIO = 0.7
VETO_RULES = ("model", "witness")  #: the over-the-face test: the sensor model's own response (default) or a witness

_CACHE: dict = {}
_NONE = np.empty(0)  # no sensor distances: the at-the-edge rule off (_edge_bounds)


def _consistent_py(strongest, weakest, chk_idx, chk_has, readings, valid, inv_sigma, chi2, g, o):
    """Whether placement ``o`` of edge point ``g`` explains the trusted readings (:meth:`EdgePointGuard.consistent`
    for one placement): the summed squared excess in σ over its check sensors, nearest first, at most ``chi2``
    (left as soon as it is exceeded)."""
    chi = 0.0
    for j in range(chk_idx.shape[1]):
        if not chk_has[g, j]:
            continue
        i = chk_idx[g, j]
        if not valid[i]:
            continue
        x = readings[i]
        v = strongest[g, o, j] - x
        w = x - weakest[g, o, j]
        if w > v:
            v = w
        if v > 0.0:
            v *= inv_sigma
            chi += v * v
            if chi > chi2:
                return False
    return True


_consistent = _jit(_consistent_py)


def _sees_py(near_idx, near_has, seen_below, readings, valid, g):
    """Whether one of edge point ``g``'s own near sensors sees something: a trusted reading below ``seen_below``."""
    for j in range(near_idx.shape[1]):
        if near_has[g, j]:
            i = near_idx[g, j]
            if valid[i] and readings[i] < seen_below[g, j]:
                return True
    return False


_sees = _jit(_sees_py)


def _edge_estimates_py(strongest, weakest, chk_idx, chk_has, near_idx, near_has, seen_below, readings, valid,
                       distances, inv_sigma, chi2, d_far, out):
    """The model rule for every edge point and elevation, written to ``out`` ``(P, E)`` [m]: ``d_far`` unless one
    of the point's near sensors sees something (a trusted reading below ``seen_below``), else the first distance
    of ``distances`` ``(Dm,)`` whose placement is consistent (:meth:`EdgePointGuard.consistent`: summed squared
    excess in σ at most ``chi2``), ``d_far`` if none is. Sensors in the order of ``chk_idx`` (nearest first), so a
    refuted placement is usually left after one or two of them. ``valid`` ``(m,)`` bool."""
    P = chk_idx.shape[0]
    E = out.shape[1]
    Dm = distances.shape[0]
    for g in range(P):
        seen = _sees(near_idx, near_has, seen_below, readings, valid, g)
        for e in range(E):
            out[g, e] = d_far
        if not seen:
            continue
        for e in range(E):
            for d in range(Dm):
                if _consistent(strongest, weakest, chk_idx, chk_has, readings, valid, inv_sigma, chi2, g, e * Dm + d):
                    out[g, e] = distances[d]
                    break
    return out


_edge_estimates = _jit(_edge_estimates_py)  # the kernels' jit policy (plain Python without numba)


def _edge_bounds_py(strongest, weakest, prefix_strongest, prefix_weakest, chk_idx, chk_has, near_idx, near_has,
                    seen_below, normal_gate, readings, valid, distances, inv_sigma, chi2, d_far, n_across,
                    edge_sensor, inward, sensor_distance, v_far, margin, ratio, across, normal):
    """:meth:`EdgePointGuard.estimates` in one pass, written to ``across`` and ``normal`` ``(P,)`` [m]: the
    smallest distance of :func:`_edge_estimates_py` over the first ``n_across`` slots, and over every slot —
    each slot searched only below the bound found so far (the same minima, fewer placements), the slots
    past ``n_across`` only at the points of ``normal_gate`` ``(P,)`` bool (elsewhere ``normal`` is ``across``).
    ``prefix_strongest``/``prefix_weakest`` ``(P, E, Dm, J)``: the slot's strongest / weakest reading at the first
    ``J`` check sensors up to each distance; one of them more than ``sqrt(chi2)`` σ outside refutes every
    placement of the slot still to be searched, which is then skipped. With ``sensor_distance`` ``(m,)`` [m] (not
    empty), the at-the-edge rule of :meth:`EdgePointGuard.at_the_edge` (its reference) where nothing explains
    the readings beside the edge: ``edge_sensor`` ``(P,)``, ``inward`` ``(P, I)`` (``-1`` = none), ``ratio``."""
    P = chk_idx.shape[0]
    J = prefix_strongest.shape[3]
    thr = math.sqrt(chi2) / inv_sigma * (1.0 + 1e-9)  # a reading clearly outside (round-off never skips)
    K = near_idx.shape[1]
    Dm = distances.shape[0]
    E = strongest.shape[1] // Dm
    for g in range(P):
        seen = _sees(near_idx, near_has, seen_below, readings, valid, g)
        best = Dm
        best_across = -1  # the bound across, once the slots up to n_across are searched
        for e in range(E if seen else 0):
            if e == n_across:
                best_across = best
                if not normal_gate[g]:
                    break
            if best == 0:
                break
            skip = False
            for j in range(J):
                if chk_has[g, j] and valid[chk_idx[g, j]]:
                    x = readings[chk_idx[g, j]]
                    if prefix_strongest[g, e, best - 1, j] - x > thr or x - prefix_weakest[g, e, best - 1, j] > thr:
                        skip = True
                        break
            if skip:
                continue
            for d in range(best):
                if _consistent(strongest, weakest, chk_idx, chk_has, readings, valid, inv_sigma, chi2, g, e * Dm + d):
                    best = d
                    break
        if best_across < 0:  # the search ended before n_across (nothing seen, or a placement at 0)
            best_across = best
        across[g] = d_far if best_across == Dm else distances[best_across]
        normal[g] = d_far if best == Dm else distances[best]
        if best_across == Dm and sensor_distance.shape[0] > 0:
            i = edge_sensor[g]
            sig = v_far - readings[i] if valid[i] else 0.0
            if sig > margin:
                at_edge = True
                for j in range(inward.shape[1]):
                    k = inward[g, j]
                    if k >= 0 and valid[k] and v_far - readings[k] >= ratio * sig:
                        at_edge = False
                        break
                if at_edge:
                    own = d_far
                    for j in range(K):
                        k = near_idx[g, j]
                        if near_has[g, j] and valid[k] and sensor_distance[k] < own:
                            own = sensor_distance[k]
                    across[g] = own
    return across, normal


_edge_bounds = _jit(_edge_bounds_py)


def warm_up() -> None:
    """Compile (first run) or load from the cache (later runs) :func:`_edge_bounds` and :func:`_edge_estimates`
    with the argument types :class:`EdgePointGuard` passes (its tables ``float32``, its indices ``int64``): one
    edge point, one check sensor, one slot — a console's first step then compiles nothing."""
    f32 = np.float32
    one = np.ones((1, 1, 1), f32)
    idx, has = np.zeros((1, 1), np.int64), np.ones((1, 1), np.bool_)
    seen_below, readings, valid = np.full((1, 1), 2.0), np.ones(1), np.ones(1, np.bool_)
    distances = np.array([0.05])
    across, normal = np.empty(1), np.empty(1)
    _edge_bounds(one, one, np.ones((1, 1, 1, 1), f32), np.ones((1, 1, 1, 1), f32), idx, has, idx, has, seen_below,
                 valid, readings, valid, distances, 25.0, 9.0, 0.1, 1, np.zeros(1, np.int64), np.full((1, 1), -1),
                 np.full(1, 0.08), 4.0, 0.1, AT_EDGE_RATIO, across, normal)
    _edge_estimates(one, one, idx, has, idx, has, seen_below, readings, valid, distances, 25.0, 9.0, 0.1,
                    np.empty((1, 1)))


def _placements(p: np.ndarray, u: np.ndarray, n: np.ndarray, distances: np.ndarray,
                elevations_deg=ELEVATIONS_DEG, half_lengths: np.ndarray | None = None) -> ObstacleArrays:
    """The calibration pipe beside the edge at every distance of ``distances`` ``(D,)`` [m] and elevation of
    ``elevations_deg`` (``E``), its axis along the edge (``t = n × u``), packed ``(E · D)`` (elevation-major).
    ``half_lengths``: ``(E, D)`` [m] each placement's half-length (default ``PIPE_LENGTH / 2``)."""
    centres = _beside_centres(p, u, n, distances, elevations_deg)
    axes = np.repeat(np.cross(n, u)[None], centres.shape[0], axis=0)
    half = np.full(centres.shape[:2], 0.5 * PIPE_LENGTH) if half_lengths is None else half_lengths
    return _pipes(centres, axes, half)


def _fitting_half_lengths(clearance_model, kin, link: str, rot: np.ndarray, trans: np.ndarray,
                          centres: np.ndarray, axes: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """``(E, D)`` [m]: the half-length of the longest calibration pipe centred at ``centres`` ``(E, C, 3)`` (in
    the link's frame, on the coarse distance grid :data:`FIT_DISTANCES` ``(C,)``) along ``axes`` ``(E, 3)`` that
    stays out of the link ``link``'s collision geometry (its axis sampled every :data:`FIT_STEP` and kept
    :data:`PIPE_RADIUS` from the link), at most ``MODEL_PIPE_LENGTH / 2``, for every distance of ``distances``
    ``(D,)`` (each takes the fit of the coarse distance at or below it). A straight pipe along the edge's tangent
    runs into the link where its outline turns concave (and, at a corner, across the link): such a placement is
    not an obstacle beside the edge, and its readings would explain anything."""
    s = np.arange(-0.5 * MODEL_PIPE_LENGTH, 0.5 * MODEL_PIPE_LENGTH + 1e-9, FIT_STEP)  # (A,)
    coarse = np.asarray(FIT_DISTANCES)
    axis_pts = centres[:, :, None, :] + s[None, None, :, None] * axes[:, None, None, :]  # (E, C, A, 3)
    world = axis_pts.reshape(-1, 3) @ rot.T + trans
    col = clearance_model.links.index(link)
    d = clearance_model.point_distances(world, kin, links=(link,), below=PIPE_RADIUS)[:, col]
    d = d.reshape(axes.shape[0], coarse.size, s.size)
    inside = d < PIPE_RADIUS - FIT_TOL
    abs_s = np.broadcast_to(np.abs(s), inside.shape)
    first = np.where(inside, abs_s, np.inf).min(axis=2)  # (E, C): nearest sample along the axis that enters
    half_c = np.clip(first - 0.5 * FIT_STEP, FIT_STEP, 0.5 * MODEL_PIPE_LENGTH)
    which = np.clip(np.searchsorted(coarse, distances, side="right") - 1, 0, coarse.size - 1)  # (D,)
    return half_c[:, which]


def _beside_centres(p: np.ndarray, u: np.ndarray, n: np.ndarray, distances: np.ndarray, elevations_deg):
    """``(E, D, 3)``: the centre of the calibration pipe (or ball) beside the edge point ``p`` whose nearest
    surface is ``distances`` ``(D,)`` [m] from it in the direction ``cos φ u + sin φ n`` (φ: ``elevations_deg``)."""
    phi = np.radians(np.asarray(elevations_deg))
    w = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * n  # (E, 3)
    return p + (distances[None, :, None] + PIPE_RADIUS) * w[:, None, :]


def _crossing_axes(u: np.ndarray, n: np.ndarray, angles_deg, tilts_deg) -> np.ndarray:
    """``(K, 3)``: the axes of the pipes crossing the edge over it, for every angle of ``angles_deg`` (from the
    edge's tangent ``t = n × u`` toward ``−u``, into the face; 90°: straight across) and tilt of ``tilts_deg``
    (rising from the face's plane toward ``n`` as the pipe runs inward), ``K = len(angles) · len(tilts)``
    (angle-major). Each axis points inward, over the face."""
    t = np.cross(n, u)
    th = np.radians(np.asarray(angles_deg, float))[:, None]
    al = np.radians(np.asarray(tilts_deg, float))[None, :]
    flat = np.cos(th)[..., None] * t - np.sin(th)[..., None] * u  # (A, 1, 3)
    axes = np.cos(al)[..., None] * flat + np.sin(al)[..., None] * n  # (A, T, 3)
    return axes.reshape(-1, 3)


def _pipes(centres: np.ndarray, axes: np.ndarray, half_lengths: np.ndarray) -> ObstacleArrays:
    """The calibration pipes (radius :data:`PIPE_RADIUS`) centred at ``centres`` ``(K, D, 3)`` along ``axes``
    ``(K, 3)`` with ``half_lengths`` ``(K, D)`` [m], packed ``(K · D)`` (``K``-major)."""
    k, dn = centres.shape[:2]
    rot = np.stack([Obstacle.cylinder("cal", np.zeros(3), a, PIPE_RADIUS, PIPE_LENGTH).rotation_obstacle_to_world
                    for a in axes])  # (K, 3, 3)
    half = np.zeros((k * dn, 3))
    half[:, 0] = PIPE_RADIUS
    half[:, 1] = np.asarray(half_lengths, float).reshape(-1)
    return ObstacleArrays(np.full(k * dn, KIND_CODE["cylinder"], dtype=int), centres.reshape(-1, 3),
                          np.repeat(rot, dn, axis=0), half)


def _readings(sensor_model, positions: np.ndarray, normals: np.ndarray, obstacles: ObstacleArrays) -> np.ndarray:
    """``(K_obstacles, m)`` noiseless reading [V] of each sensor with each obstacle alone."""
    shielding = getattr(sensor_model, "shielding", None)
    if shielding is not None and hasattr(sensor_model, "params"):
        s = shielding(positions, normals, obstacles)
        return sensor_model.params.v_bias - sensor_model.params.full_scale * s
    out = []
    for i in range(obstacles.kind_code.shape[0]):
        one = ObstacleArrays(obstacles.kind_code[i:i + 1], obstacles.position_in_world[i:i + 1],
                             obstacles.rotation_obstacle_to_world[i:i + 1], obstacles.half_sizes[i:i + 1])
        out.append(sensor_model.noiseless_readings(positions, normals, one))
    return np.array(out)


class EdgePointGuard:
    """The edge points of a skin, their sensors and envelopes (module docstring); built once per skin.

    Attributes:
        points: :class:`~whap_console.core.skin_faces.EdgePoints` ``P``.
        sensors: ``(P, K)`` skin indices of each point's sensors (``-1`` = none).
        envelope: ``(P, K, D)`` [V] ``R_s(d)`` on :attr:`distances` ``(D,)`` [m].
        seen_below: ``(P, K)`` [V] a reading below this sees something (``v_far − 5σ``).
        blind_distance: ``(P, K)`` [m] the distance up to which sensor ``s`` may not see the pipe at point
            ``p`` (its envelope within 5σ of ``v_far``): a sensor that sees nothing proves ``d ≥`` this.
    """

    def __init__(self, skin, robot, sensor_model, noise_rms: float, clearance_model=None, d_min: float = D_MIN,
                 veto: str = "model"):
        from whap_console.core.skin_faces import face_edge_points

        if veto not in VETO_RULES:
            raise ValueError(f"veto must be one of {VETO_RULES}, not {veto!r}")
        self.veto = veto


        pts = face_edge_points(skin, robot, clearance_model)
        links = np.asarray(skin.link_names)
        keep = []
        for g in range(pts.count):  # drop the edges a real sensor looks across (Eq. 14 has them)
            same = np.flatnonzero(links == pts.link_names[g])
            near = np.linalg.norm(skin.position_in_link[same] - pts.position_in_link[g], axis=1) <= WATCHED_DISTANCE
            facing = skin.normal_in_link[same] @ pts.outward_in_link[g] >= WATCHED_COS
            if not np.any(near & facing):
                keep.append(g)
        keep = np.array(keep, dtype=int)
        self.points = EdgePoints([pts.link_names[g] for g in keep], [pts.face_names[g] for g in keep],
                                 pts.position_in_link[keep], pts.outward_in_link[keep], pts.normal_in_link[keep],
                                 [pts.face_sensors[g] for g in keep])
        P = self.points.count
        self.edge_sensor = -np.ones(P, dtype=int)
        self.witness = -np.ones(P, dtype=int)
        inward = []  # per point: the sensors of its own face at least WITNESS_STEP inward of its edge sensor
        for g in range(P):  # the nearest sensor of the point's own face, and its inward neighbour (the witness)
            own = np.asarray(self.points.face_sensors[g], dtype=int)
            d = np.linalg.norm(skin.position_in_link[own] - self.points.position_in_link[g], axis=1)
            s1 = own[int(np.argmin(d))]
            self.edge_sensor[g] = s1
            rel = skin.position_in_link[own] - skin.position_in_link[s1]
            further_in = rel @ self.points.outward_in_link[g] <= -WITNESS_STEP
            if further_in.any():
                cand = own[further_in]
                self.witness[g] = cand[int(np.argmin(np.linalg.norm(rel[further_in], axis=1)))]
            inward.append(own[further_in & (d <= CHECK_RADIUS)])
        self.inward_sensors = -np.ones((P, max([1] + [a.size for a in inward])), dtype=int)
        for g, a in enumerate(inward):
            self.inward_sensors[g, :a.size] = a
        self.distances = np.arange(0.0, GRID_END + 0.5 * GRID_STEP, GRID_STEP)
        D = self.distances.size
        self.sensors = -np.ones((P, K_SENSORS), dtype=int)
        self.envelope = np.full((P, K_SENSORS, D), np.inf)
        v_far = float(sensor_model.v_far)
        margin = NOISE_SIGMAS * float(noise_rms)
        self.seen_below = np.full((P, K_SENSORS), v_far - margin)
        self.blind_distance = np.zeros((P, K_SENSORS))
        for g in range(P):
            same = np.asarray(self.points.face_sensors[g], dtype=int)
            dist = np.linalg.norm(skin.position_in_link[same] - self.points.position_in_link[g], axis=1)
            order = np.argsort(dist, kind="stable")
            near = same[order][dist[order] <= MAX_SENSOR_DISTANCE][:K_SENSORS]
            if near.size == 0:
                continue
            obs = _placements(self.points.position_in_link[g], self.points.outward_in_link[g],
                              self.points.normal_in_link[g], self.distances)
            r = _readings(sensor_model, skin.position_in_link[near], skin.normal_in_link[near], obs)  # (O, k)
            r = r.reshape(-1, D, near.size).max(axis=0)  # (D, k): the farthest-looking placement per distance
            env = np.maximum.accumulate(r, axis=0).T  # (k, D), non-decreasing in d
            self.sensors[g, :near.size] = near
            self.envelope[g, :near.size] = env
            for j in range(near.size):
                blind = env[j] >= v_far - margin
                self.blind_distance[g, j] = self.distances[int(np.argmax(blind))] if blind.any() else GRID_END
            useless = self.blind_distance[g, :near.size] < d_min  # it may not see the pipe before d_min here
            self.sensors[g, :near.size][useless] = -1
        # the model rule's tables (module docstring): every sensor of the link within CHECK_RADIUS, the noiseless
        # reading each in-envelope extreme gives it at every placement beside the edge (CHECK_ELEVATIONS_DEG ×
        # model_distances): the long calibration pipe fitted beside the link (the strongest), a ball of its
        # radius (the weakest)
        self.model_distances = np.arange(0.0, MODEL_GRID_END + 0.5 * GRID_STEP, GRID_STEP)
        Dm, E = self.model_distances.size, N_SLOTS
        S = 1
        check_lists = []
        for g in range(P):
            same = np.flatnonzero(links == self.points.link_names[g])  # every sensor of the link, any face
            dist = np.linalg.norm(skin.position_in_link[same] - self.points.position_in_link[g], axis=1)
            order = np.argsort(dist, kind="stable")
            check_lists.append(same[order][dist[order] <= CHECK_RADIUS][:CHECK_MAX])
            S = max(S, check_lists[-1].size)
        self.check_sensors = -np.ones((P, S), dtype=int)
        self.strongest = np.zeros((P, E * Dm, S), dtype=np.float32)  # (P, O, S) [V], O slot-major
        self.weakest = np.full((P, E * Dm, S), np.float32(v_far + 1.0), dtype=np.float32)
        self.placement_half_length = np.full((P, E, Dm), 0.5 * MODEL_PIPE_LENGTH)
        if self.veto == "model":
            if clearance_model is None:
                from whap_console.core.clearance import ClearanceModel

                clearance_model = ClearanceModel(robot)
            kin = robot.kinematics(robot.home)
            coarse = np.asarray(FIT_DISTANCES)
            for g, chk in enumerate(check_lists):
                if chk.size == 0:
                    continue
                p, u, n = (self.points.position_in_link[g], self.points.outward_in_link[g],
                           self.points.normal_in_link[g])
                link = self.points.link_names[g]
                rot, trans = kin.rotation_translation(link)
                # beside the edge (slots 0 … E_b − 1): the long pipe along the edge (strongest), the ball (weakest)
                along = np.repeat(np.cross(n, u)[None], len(CHECK_ELEVATIONS_DEG), axis=0)
                half = _fitting_half_lengths(clearance_model, kin, link, rot, trans,
                                             _beside_centres(p, u, n, coarse, CHECK_ELEVATIONS_DEG), along,
                                             self.model_distances)
                centres = _beside_centres(p, u, n, self.model_distances, CHECK_ELEVATIONS_DEG)
                pipe = _pipes(centres, along, half)
                ball = ObstacleArrays(np.full(centres.shape[0] * Dm, KIND_CODE["sphere"], dtype=int),
                                      centres.reshape(-1, 3), np.repeat(np.eye(3)[None], centres.shape[0] * Dm, axis=0),
                                      np.tile(np.array([BALL_RADIUS, 0.0, 0.0]), (centres.shape[0] * Dm, 1)))
                sp, sn = skin.position_in_link[chk], skin.normal_in_link[chk]
                self.check_sensors[g, :chk.size] = chk
                nb = len(CHECK_ELEVATIONS_DEG) * Dm
                self.placement_half_length[g, :len(CHECK_ELEVATIONS_DEG)] = half
                self.strongest[g, :nb, :chk.size] = _readings(sensor_model, sp, sn, pipe)
                self.weakest[g, :nb, :chk.size] = _readings(sensor_model, sp, sn, ball)
                if not CROSSING_ANGLES_DEG:
                    continue
                # over the edge line, crossing it (the remaining slots): a pipe whose axis passes PIPE_RADIUS +
                # d over the edge point, from CROSSING_OUTSIDE beyond the edge line to its inward end over the face;
                # one slot per axis and band of that end (CROSSING_EXTENTS): the strongest ends at the band's
                # farther bound, the weakest at its nearer one (the fit beside the link caps both)
                axes = _crossing_axes(u, n, CROSSING_ANGLES_DEG, CROSSING_TILTS_DEG)
                k = axes.shape[0]
                up = np.repeat(_beside_centres(p, u, n, coarse, (90.0,)), k, axis=0)
                fit = _fitting_half_lengths(clearance_model, kin, link, rot, trans, up, axes, self.model_distances)
                q = np.repeat(_beside_centres(p, u, n, self.model_distances, (90.0,)), k, axis=0)  # (k, Dm, 3)
                ends = sorted({x for band in CROSSING_BANDS for x in band})  # a band's bound is its neighbour's
                for x in ends:
                    end = np.minimum(x, fit)  # (k, Dm)
                    half = 0.5 * (end + CROSSING_OUTSIDE)
                    centre = q + (0.5 * (end - CROSSING_OUTSIDE))[..., None] * axes[:, None, :]
                    r = _readings(sensor_model, sp, sn, _pipes(centre, axes, half))
                    for b, (near_end, far_end) in enumerate(CROSSING_BANDS):
                        slots = slice(nb + b * k * Dm, nb + (b + 1) * k * Dm)
                        if far_end == x:
                            self.strongest[g, slots, :chk.size] = r
                            e0 = len(CHECK_ELEVATIONS_DEG) + b * k
                            self.placement_half_length[g, e0:e0 + k] = half
                        if near_end == x:
                            self.weakest[g, slots, :chk.size] = r
        self._chk_has = self.check_sensors >= 0
        self._chk_idx = np.where(self._chk_has, self.check_sensors, 0)
        # per slot and nearest check sensors, the strongest reading any placement up to each distance gives and
        # the weakest (prefix min / max over d): a reading outside by more than the refutation's 5σ refutes every
        # placement of the slot up to there at once (:func:`_edge_bounds_py` skips the slot)
        J = min(PRECHECK_SENSORS, S)
        st = self.strongest[:, :, :J].reshape(P, E, Dm, J)
        wk = self.weakest[:, :, :J].reshape(P, E, Dm, J)
        self._prefix_strongest = np.minimum.accumulate(st, axis=2)
        self._prefix_weakest = np.maximum.accumulate(wk, axis=2)
        self.v_far = v_far
        self.margin = margin
        self.sigma = max(float(noise_rms), 1e-6)
        self._all_valid = np.ones(skin.count, dtype=np.bool_)
        self._all_points = np.ones(P, dtype=np.bool_)
        self._no_points = np.zeros(P, dtype=np.bool_)
        self._has = self.sensors >= 0
        self._idx = np.where(self._has, self.sensors, 0)
        self.rows_by_point = sensor_rows_in_link(self.points.position_in_link, self.points.outward_in_link)
        self._links = list(dict.fromkeys(self.points.link_names))
        self._link_of = np.array([self._links.index(l) for l in self.points.link_names], dtype=int)

    @classmethod
    def cached(cls, skin, robot, sensor_model, noise_rms: float, clearance_model=None,
               d_min: float = D_MIN, veto: str = "model") -> EdgePointGuard:
        """One guard per (skin, robot, sensor model, noise, veto rule) in this process (construction takes a few
        seconds)."""
        desc = sensor_model.describe() if hasattr(sensor_model, "describe") else repr(sensor_model)
        from whap_console.core import clearance, disk_cache, sensor_physics, skin_faces

        def build():
            model = clearance.ClearanceModel(robot) if clearance_model is None else clearance_model
            return cls(skin, robot, sensor_model, noise_rms, model, d_min, veto)

        # across processes too (core/disk_cache.py) for this class: the build takes seconds
        extra = (repr(desc), float(noise_rms), float(d_min), veto, MODEL_PIPE_LENGTH, CHECK_ELEVATIONS_DEG, CHECK_MAX,
                 CROSSING_ANGLES_DEG, CROSSING_TILTS_DEG, CROSSING_OUTSIDE, CROSSING_BANDS)
        return disk_cache.per_skin(_CACHE, "edge_guard", skin, robot, extra,
                                   (__file__, skin_faces.__file__, clearance.__file__, sensor_physics.__file__),
                                   build, disk=cls is EdgePointGuard)

    @property
    def count(self) -> int:
        return self.points.count

    def estimate(self, readings: np.ndarray, valid: np.ndarray | None, d_far: float) -> np.ndarray:
        """``(P,)`` [m] each edge point's conservative distance from the readings ``(m,)`` [V] (module docstring);
        ``d_far`` where none of its sensors sees anything. Invalid sensors are ignored."""
        if self.veto == "model":
            return self._estimate_model(readings, valid, d_far)
        c = readings[self._idx]  # (P, K)
        use = self._has if valid is None else self._has & valid[self._idx]
        seen = use & (c < self.seen_below)
        out = np.full(self.count, float(d_far))
        rows = np.flatnonzero(seen.any(axis=1))
        if rows.size == 0:
            return out
        env = self.envelope[rows]  # (r, K, D)
        cr = c[rows]
        hit = env >= cr[:, :, None]
        first = np.argmax(hit, axis=2)  # first grid index whose envelope reaches the reading
        bound = np.where(hit.any(axis=2), self.distances[np.maximum(first - 1, 0)], GRID_END)
        bound = np.where(seen[rows], bound, np.where(use[rows], self.blind_distance[rows], 0.0))
        est = bound.max(axis=1)
        # the witness veto: an inward neighbour that sees the obstacle about as well as the edge sensor means it
        # lies over the face (Eq. 14's rows have it), not beside the edge
        s1, w = self.edge_sensor[rows], self.witness[rows]
        sig1 = self.v_far - readings[s1]
        sigw = self.v_far - readings[np.maximum(w, 0)]
        ok_w = w >= 0
        if valid is not None:
            ok_w &= valid[np.maximum(w, 0)] & valid[s1]
        over_face = ok_w & (sig1 > self.margin) & (sigw >= VETO_RATIO * sig1)
        out[rows] = np.where(over_face, float(d_far), est)
        return out

    def estimates(self, readings: np.ndarray, valid: np.ndarray | None, d_far: float,
                  normal_points: np.ndarray | None = None,
                  sensor_distance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(across (P,), normal (P,))`` [m]: each edge point's bound for its motion across the edge (along ``u``:
        the nearest placement up to :data:`ACROSS_MAX_DEG` over the face plane) and along its face's normal (the
        nearest of every slot, up to over the edge line and the pipes crossing it: an obstacle over the edge is
        approached along the normal, not across the edge) — the minima of :meth:`estimate_by_elevation`, found
        in one pass (:func:`_edge_bounds`).

        Args:
            readings: ``(m,)`` the sensors' own readings [V].
            valid: ``(m,)`` bool, trusted readings (None: all).
            d_far: the bound where nothing is near [m].
            normal_points: ``(P,)`` bool; given, the normal bound is searched only there (``whap_hold``'s step 8
                gives the points that get a normal row), elsewhere it is the bound across.
            sensor_distance: ``(m,)`` [m] the sensors' own distance estimates; given, the *at-the-edge rule*
                (module docstring) bounds the motion across the edge where the model rule found nothing.

        The witness rule has one bound for both."""
        if self.veto != "model":
            est = self.estimate(readings, valid, d_far)
            return est, est
        ok = self._all_valid if valid is None else np.asarray(valid, dtype=np.bool_)
        gate = self._all_points if normal_points is None else np.asarray(normal_points, dtype=np.bool_)
        across, normal = np.empty(self.count), np.empty(self.count)
        _edge_bounds(self.strongest, self.weakest, self._prefix_strongest, self._prefix_weakest, self._chk_idx,
                     self._chk_has, self._idx, self._has,
                     self.seen_below, gate, np.asarray(readings, np.float64), ok, self.model_distances,
                     1.0 / self.sigma, float(REFUTE_CHI2), float(d_far), _N_ACROSS, self.edge_sensor,
                     self.inward_sensors, _NONE if sensor_distance is None else np.asarray(sensor_distance, np.float64),
                     self.v_far, self.margin, float(AT_EDGE_RATIO), across, normal)
        return across, normal

    def at_the_edge(self, readings: np.ndarray, valid: np.ndarray, sensor_distance: np.ndarray,
                    across: np.ndarray, d_far: float) -> np.ndarray:
        """``(P,)`` [m] the bound across each edge with the at-the-edge rule (module docstring): where ``across``
        is ``d_far`` (nothing beside the edge explains the readings) and the point's edge sensor sees something
        (its signal ``v_far − c`` above the 5σ margin) that every sensor of its face further inward sees less
        than :data:`AT_EDGE_RATIO` as strongly, the smallest ``sensor_distance`` ``(m,)`` [m] of the point's
        own near sensors. ``valid`` ``(m,)`` bool: an untrusted sensor sees nothing. The readable reference of
        the rule as :meth:`estimates` runs it (compiled in :func:`_edge_bounds`)."""
        sig = np.where(valid, self.v_far - np.asarray(readings, np.float64), 0.0)
        edge = sig[self.edge_sensor]
        inward = np.where(self.inward_sensors >= 0, sig[np.maximum(self.inward_sensors, 0)], 0.0).max(axis=1)
        at_edge = (across >= d_far) & (edge > self.margin) & (inward < AT_EDGE_RATIO * edge)
        if not at_edge.any():
            return across
        own = np.where(self._has & valid[self._idx], np.asarray(sensor_distance)[self._idx], d_far).min(axis=1)
        return np.where(at_edge, np.minimum(own, d_far), across)

    def _estimate_model(self, readings: np.ndarray, valid: np.ndarray | None, d_far: float) -> np.ndarray:
        """``(P,)`` the model rule's estimate: the smallest over the elevations of :meth:`estimate_by_elevation`."""
        return self.estimate_by_elevation(readings, valid, d_far).min(axis=1)

    def estimate_by_elevation(self, readings: np.ndarray, valid: np.ndarray | None, d_far: float) -> np.ndarray:
        """``(P, E)`` [m], the model rule (module docstring): per edge point and elevation φ of
        :data:`CHECK_ELEVATIONS_DEG`, the nearest distance (up to :data:`MODEL_GRID_END`) at which an obstacle
        beside the edge in the direction ``cos φ u + sin φ n`` explains every reading of the point's link within
        :data:`CHECK_RADIUS` (:meth:`consistent`); ``d_far`` where none of the point's own near sensors sees
        anything, or where nothing there explains what the sensors see (then what they see is not beside the
        edge: over a face, where the real sensors' rows of Eq. 14 hold it)."""
        out = np.empty((self.count, N_SLOTS))
        ok = self._all_valid if valid is None else np.asarray(valid, dtype=np.bool_)
        return _edge_estimates(self.strongest, self.weakest, self._chk_idx, self._chk_has, self._idx, self._has,
                               self.seen_below, np.asarray(readings, np.float64), ok, self.model_distances,
                               1.0 / self.sigma, float(REFUTE_CHI2), float(d_far), out)

    def consistent(self, c: np.ndarray, use: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """``(r, E, Dm)``: which placements beside edge points ``rows`` explain the readings ``c`` ``(r, S)`` [V]
        of their check sensors (``use`` ``(r, S)``: trusted). Each sensor's reading should lie between what the
        long calibration pipe along the edge (fitted beside the link) gives there — the strongest an in-envelope
        obstacle there gives — and what a ball of the pipe's radius gives (the weakest); its excess outside that
        interval, in noise σ, is summed in squares over the sensors, and a placement whose sum exceeds
        :data:`REFUTE_CHI2` (one sensor 5σ outside, or several a little) is refuted."""
        cc = c.astype(np.float32)[:, None, :]
        over = np.maximum(np.maximum(self.strongest[rows] - cc, cc - self.weakest[rows]), np.float32(0.0))
        over = np.where(use[:, None, :], over, np.float32(0.0)) * np.float32(1.0 / self.sigma)
        ok = np.einsum("ros,ros->ro", over, over) <= REFUTE_CHI2
        return ok.reshape(rows.size, N_SLOTS, self.model_distances.size)

    def rows(self, kin, points: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``(len(points), n)`` Eq. 15–16 rows of the edge points ``points``: each point's velocity across its
        edge (along ``u``) per joint velocity [m/s per rad/s] (into ``out`` if given)."""
        return point_rows(kin, self.rows_by_point, self._links, self._link_of, points, out)

    def normal_rows(self, kin, points: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``(len(points), n)`` the edge points' Eq. 15–16 rows along their face's normal ``n`` (not across the
        edge; ``whap_hold``'s step 8) [m/s per rad/s], into ``out`` if given. Eq. 16's rows ``[n, p × n]`` are
        built once per guard (row by row the same numbers as :func:`sensor_rows_in_link` of a subset)."""
        table = self.__dict__.get("_normal_rows_by_point")
        if table is None:  # not in a guard pickled before it existed: built on first use
            table = self._normal_rows_by_point = sensor_rows_in_link(self.points.position_in_link,
                                                                     self.points.normal_in_link)
        return point_rows(kin, table, self._links, self._link_of, points, out)
