"""WHAP that holds the line: Eq. 14's per-joint limits, then the twist tracked within them — beyond the paper.

Why: Eq. 14 (§4) treats each joint on its own. When it blocks one joint, the other joints keep executing their
share of the reference solution ``q̇_r = J_e⁻¹ ẋ_e`` (Eq. 4) — including the parts that only compensated the
blocked joint's motion. Traced on the default scene (world vy held toward the pipe): joint 1 rests at the pipe
with filter value 0 while the wrist keeps counter-rotating for a rotation that no longer happens, winds up to
its limit in ~4 s, the reference solution changes there, and the forearm is driven into the pipe.

The rule (strategy ``whap_hold``, the default):

1. Eq. 14 on ``q̇_r`` gives ``q̇_14`` ``(n,)``: per joint, at most what the paper allows, same sign as ``q̇_r``.
   If the tool twist it executes, ``J_e q̇_14``, still goes the commanded way (κ ≥ κ_1, step 3), that is the
   answer: Eq. 14 itself (the paper's slowdown, sliding and escape stay exactly as they are).
2. Otherwise, if Eq. 14 (or the IK's joint-position clamp, ``ctx.limited``) cut anything, re-solve the operator's
   twist within that box — a bounded least-squares problem in per-joint scale factors ``s`` ``(n,)``::

       minimise ‖ L (J_e diag(q̇_14) s − ẋ_e) ‖²   subject to  0 ≤ s_j ≤ 1,      q̇ = diag(q̇_14) s

   (``L = diag(1, 1, 1, ℓ, ℓ, ℓ)``, ℓ = :data:`ROTATION_LENGTH` [m] weighs a rotation error against a
   translation error; bounded-variable least squares, compiled in :mod:`~whap_console.core.box_lsq` and bit for
   bit scipy's ``lsq_linear(method="bvls")``, the readable reference). Each joint keeps its
   reference sign and never exceeds Eq. 14's speed, so nothing moves that the operator's reference and the
   paper's filter did not allow — but a joint whose motion no longer serves the commanded twist (the wrist
   compensating a blocked waist) is reduced with it.
3. Task-space check: the executed twist ``ẋ_f = J_e q̇`` must go the commanded way. With
   ``κ = ⟨Lẋ_f, Lẋ_e⟩ / (‖Lẋ_f‖ ‖Lẋ_e‖)`` the result is scaled by ``clip((κ − κ_0)/(κ_1 − κ_0), 0, 1)``
   (κ_0 = :data:`COS_STOP`, κ_1 = :data:`COS_FULL`; below :data:`MIN_FACTOR` it is 0, so the arm stops in finite
   time instead of creeping toward κ_0): motion that has drifted far from the command's
   direction (what is left of a blocked command) stops, motion close to it (sliding along an obstacle, the
   free part of a diagonal command) continues. The check also applies when nothing was cut: near a singularity
   the damped inverse of Eq. 4 can drift the arm in a direction the operator did not command (traced: at
   qz with a tool-frame vz held, the arm stretches to qr and then turns the waist at 0.01 rad/s toward the
   pipe, 63 mm away and unsensed); away from singularities and limits ``J_e q̇_r = ẋ_e`` and κ = 1.
   Step 3b: off the command (κ < κ_1, so never in the paper's cases of the next paragraph), a result that executes
   less than :data:`MIN_PROGRESS` of the command along its direction (``⟨Lẋ_f, Lẋ_e⟩/‖Lẋ_e‖²``) stops too:
   what is left when the joints that carried the command are blocked — traced in ``hold_both_sides_forearm_qz_
   world_ωz+``: at qz (q5 = 0, the wrist singular) the reference spins q4 and q6 together; at their limit
   (±266°) the clamp leaves the waist and q5 creeping at 0.002–0.003 rad/s (κ ≈ 0.5, 1 % of the command)
   95 mm from ``pipe_outer``, for ever.
4. No sensor may approach faster than under Eq. 14's own answer: a joint reduced in step 2 may have been
   moving a sensor *away*, so for every trusted sensor nearer than ``d_max`` (``e_ic > 0``) the result is
   scaled down (one factor for all joints, keeping the direction) until ``J_i q̇_f ≤ max(J_i q̇_14, 0)``.
   Step 4b: if what step 4 leaves executes less than :data:`MIN_PROGRESS` of the command (step 3b's share, before
   the direction factor, times step 4's), the result is 0 — the ramp of step 4 otherwise never reaches zero. Traced in
   ``hold_hazardous_waste_cell_home_world_ωy−`` (and ``tool``): with q5 at its limit the tracked answer is q2
   alone at 5.6 % of the command, just above step 3b's bound; an edge row near d_min, flickering with the
   sensor noise, lets step 4 pass 0–27 % of it, and the arm crept toward the cell at a mean 0.0013 rad/s, 44 mm
   away, for ever (never settling, by the hold matrix's 1e-3 rad/s). With step 4b it rests there.

5. The edge guard (on by default; ``whap_hold_no_edges`` without it): the rows that steps 1–4 filter are the
   real sensors' plus one per *edge point* nearer than ``d_max`` — a virtual sensor on the bare edge of a
   sensed face looking across it, where the paper's sensors (which look along the face's normal) do not
   (:mod:`~whap_console.core.strategies.edge_points`, :func:`with_edge_rows`). Its distance is the nearest
   obstacle beside the edge that explains every reading of the link near it through the sensor model (the
   model rule); where the readings are explained only by an obstacle over a face, the edge point claims
   nothing and the paper's rows act alone — unless the point's edge sensor sees the obstacle more strongly than
   every sensor of its face further inward (the at-the-edge rule: then its own near sensors' estimate bounds
   the row). Traced in the ``hold_*`` matrix: the upper arm's rounded elbow end,
   swung in its own plane by q2/q3 into ``pipe_outer`` while its nearest sensors still read ~100 mm, now stops
   short and rests (25 of the 29 sensing contacts; ``docs/hold_matrix.md``).

6. The cell points (on by default; ``whap_hold_no_cells`` without them and step 7): for every trusted sensor
   nearer than ``d_max`` the filter also gets one row per corner of the sensor's *cell* on its face, with the
   sensor's reading (:mod:`~whap_console.core.strategies.cell_points`, :func:`with_cell_rows`): a rotation about
   the sensor that sweeps a face point 40–70 mm off its axis into the obstacle slows and stops as the centre's
   approach does. Traced in issue 15's console campaign (seed 0, fusion): 17 of 179 in-envelope contacts on sensed
   faces had an estimate of 0–29 mm at contact (e.g. index 161: the 60 mm pipe 41 mm off ``L3_front_s3``'s axis).
7. The Eq. 7 guard (with the cell points): Eq. 14 treats each joint alone, so two joints moving one row in
   opposite directions each leave the other's share (index 161: q2 and q3 drive a corner of ``L3_front_s3``'s cell
   at 0.08–0.2 m/s with its reading at ``d_min``). The result of steps 1–6, in either branch, is scaled by the
   largest factor that keeps every row nearer than ``d_max`` within Eq. 10's allowed approach
   ``max(ż_r, 0)(c − c_min)/(c_max − c_min)`` (+ :data:`EQ7_TOLERANCE`), its direction kept (:func:`eq7_scale`).
   Where Eq. 14's answer meets Eq. 7 (one row and one joint, Fig. 6's waist approach) it is untouched.

8. The edge points along the normal too (with the cell points, in the default): each edge point nearer than
   ``d_max`` one of whose own sensors reads something nearer than ``d_max`` gets a second row, its approach along
   its face's normal, with the same estimate (step 5 gives it only the row across the edge). Traced in issue 15's
   campaign: 124 of 132 upper-arm contacts were on the face's long side edges in its elbow half, 29–61 mm (median
   45) from the nearest sensor, the obstacle in front of the face and over the edge, the face driven along its
   normal into it while the sensors read 35–110 mm; where the edge points' model places an obstacle beside the
   edge, its normal approach now slows and stops as well. The normal row's distance is the nearest placement at
   any elevation up to over the edge line (0–90°, :meth:`EdgePointGuard.estimates`), the row across the edge keeps
   the level ones (0–30°): an obstacle over the edge is approached along the normal (on A8's 77 in-envelope
   contacts, replayed: 43 remain with the over-the-edge placements, 74 without; letting them bound the motion
   across the edge too left 39 but slowed ``compare``'s escape to 0.98).

What it keeps of the paper: wherever Eq. 14's answer still executes the commanded direction (κ ≥ κ_1) it *is*
the answer, bit for bit — nothing near (``q̇_f = q̇_r``), the Fig. 6 waist approach (one joint filtered, κ = 1),
sliding along an obstacle, escaping; ``q̇_r = 0`` gives ``q̇_f = 0`` (the box is ``{0}``: no repulsion). Where it
departs: Eq. 14 is "a solution which considers each joint independently" (§4); when its answer has drifted
from the command (κ < κ_1) this one couples the joints through the commanded twist and may slow or stop a
joint Eq. 14 left free; and where an edge point is nearer than ``d_max`` its row joins Eq. 14's (step 5), so the
motion of that edge across it slows and stops as a real sensor's approach would (measured on the paper's cases:
Fig. 6, the escape and the slide are unchanged — no edge point claims anything there). The literal Eq. 14 stays
available as strategy ``whap``.
"""

from __future__ import annotations

import math

import numpy as np

from whap_console.core import box_lsq, hold_kernels
from whap_console.core.box_lsq import unit_box_lsq
from whap_console.core.strategies.base import ControlContext, FusedPath, StrategyOutput
from whap_console.core.strategies.whap import _output
from whap_console.core.whap_filter import _gains, whap_filter_eq14

ROTATION_LENGTH = 0.5  #: [m] ℓ: 1 rad/s of rotation error weighs as 0.5 m/s of translation error (v_max/ω_max)
COS_STOP = 0.4  #: κ_0: executed twist ~66° or more off the command → stop
COS_FULL = 0.7  #: κ_1: within ~46° → full speed (linear ramp between)
MIN_FACTOR = 0.1  #: a direction factor below this is 0: the ramp would otherwise creep toward κ_0 for ever
MIN_PROGRESS = 0.05  #: off the command (κ < κ_1), executing less than this share of it along its direction → stop
_TINY = 1e-12
_F64 = np.dtype(np.float64)
EQ7_TOLERANCE = 0.002  #: [m/s] step 7: a row may approach this much faster than Eq. 10 allows (round-off, sliding)


def box_problem(jacobian_ee: np.ndarray, twist: np.ndarray, qd_box: np.ndarray,
                rotation_length: float = ROTATION_LENGTH):
    """Step 2's bounded least-squares problem in the scale factors: ``(active (n,) bool, A (6, k), b (6,))`` with
    ``A = L J_e[:, a] diag(q̇_box[a])`` over the ``k`` joints ``a`` with a nonzero bound and ``b = L ẋ_e``; None
    when there is nothing to solve (every bound 0, or a zero command: the answer is ``q̇ = 0``)."""
    qd_box = np.asarray(qd_box, float)
    active = np.abs(qd_box) > _TINY
    if not active.any():
        return None
    w = np.array([1.0, 1.0, 1.0, rotation_length, rotation_length, rotation_length])[: jacobian_ee.shape[0]]
    A = (w[:, None] * jacobian_ee[:, active]) * qd_box[active][None, :]
    b = w * np.asarray(twist, float)
    if not np.any(np.abs(b) > _TINY):
        return None
    return active, A, b


def track_within_box(jacobian_ee: np.ndarray, twist: np.ndarray, qd_box: np.ndarray,
                     rotation_length: float = ROTATION_LENGTH) -> np.ndarray:
    """Step 2: ``(n,)`` joint velocity ``diag(q̇_box) s`` with ``s ∈ [0, 1]ⁿ`` minimising the weighted twist error.

    Args:
        jacobian_ee: ``(6, n)`` ``J_e`` in the twist's frame. twist: ``(6,)`` ``ẋ_e`` [m/s, rad/s].
        qd_box: ``(n,)`` the per-joint bound [rad/s] (each joint between 0 and its value).

    The box problem in ``s`` (:func:`box_problem`) is solved by Stark–Parker BVLS; with numba the whole step is one
    compiled call (:func:`~whap_console.core.box_lsq.track_in_box`), bit for bit the readable form below, whose
    solver is scipy's ``lsq_linear(A, b, bounds=(0, 1), method="bvls", tol=1e-12)`` (the reference; it also runs
    inside :func:`~whap_console.core.box_lsq.reference_solver` and for input the kernel does not take).
    """
    qd_box = np.asarray(qd_box, float)
    if box_lsq.compiled() and type(jacobian_ee) is np.ndarray and jacobian_ee.dtype == np.float64 \
            and jacobian_ee.ndim == 2 and qd_box.ndim == 1 and qd_box.shape[0] == jacobian_ee.shape[1]:
        tw = np.asarray(twist, float)
        if tw.shape == (jacobian_ee.shape[0],):
            out, ok = box_lsq.track_in_box(jacobian_ee, tw, qd_box, float(rotation_length), _TINY, 1e-12)
            if ok:
                return out
    out = np.zeros_like(qd_box)
    problem = box_problem(jacobian_ee, twist, qd_box, rotation_length)
    if problem is None:
        return out
    active, A, b = problem
    x = np.clip(unit_box_lsq(A, b, tol=1e-12), 0.0, 1.0)
    x = np.where(x > 1.0 - 1e-12, 1.0, np.where(x < 1e-12, 0.0, x))  # round-off of an active bound: exactly on it
    out[active] = qd_box[active] * x
    return out


def direction_factor(jacobian_ee: np.ndarray, twist: np.ndarray, qd: np.ndarray,
                     rotation_length: float = ROTATION_LENGTH, cos_stop: float = COS_STOP,
                     cos_full: float = COS_FULL) -> tuple[float, float]:
    """Step 3: ``(factor in [0, 1], κ)`` for the executed twist ``J_e q̇`` against the command ``ẋ_e``."""
    w = np.array([1.0, 1.0, 1.0, rotation_length, rotation_length, rotation_length])[: jacobian_ee.shape[0]]
    done = w * (jacobian_ee @ qd)
    want = w * np.asarray(twist, float)
    nd, nw = float(np.linalg.norm(done)), float(np.linalg.norm(want))
    if nd <= _TINY or nw <= _TINY:
        return (1.0 if nd <= _TINY else 0.0), 1.0
    kappa = float(done @ want) / (nd * nw)
    f = float(np.clip((kappa - cos_stop) / (cos_full - cos_stop), 0.0, 1.0))
    return (f if f >= MIN_FACTOR else 0.0), kappa


def command_progress(jacobian_ee: np.ndarray, twist: np.ndarray, qd: np.ndarray,
                     rotation_length: float = ROTATION_LENGTH) -> float:
    """Step 3b: ``⟨Lẋ_f, Lẋ_e⟩ / ‖Lẋ_e‖²`` — the share of the commanded twist the joint velocity ``qd`` ``(n,)``
    executes along the command's direction (1 = all of it, 0 = none or across it); 1 for a zero command."""
    w = np.array([1.0, 1.0, 1.0, rotation_length, rotation_length, rotation_length])[: jacobian_ee.shape[0]]
    want = w * np.asarray(twist, float)
    nw2 = float(want @ want)
    if nw2 <= _TINY * _TINY:
        return 1.0
    return float((w * (jacobian_ee @ qd)) @ want) / nw2


def approach_scale(sensor_jacobian: np.ndarray, e_c: np.ndarray, qd_eq14: np.ndarray, qd: np.ndarray) -> float:
    """Step 4: the largest ``t ∈ [0, 1]`` with ``J_i (t q̇) ≤ max(J_i q̇_14, 0)`` for every row with ``e_ic > 0``.

    Args:
        sensor_jacobian: ``(m, n)`` ``J`` (Eq. 15). e_c: ``(m,)`` sensor errors [V] (0 = beyond d_max or invalid).
        qd_eq14, qd: ``(n,)`` [rad/s].
    """
    rows = e_c > 0.0
    if not rows.any():
        return 1.0
    return _approach_scale_rows(sensor_jacobian[rows], qd_eq14, qd)


def _approach_scale_rows(J: np.ndarray, qd_eq14: np.ndarray, qd: np.ndarray) -> float:
    """:func:`approach_scale` on its rows ``J`` ``(r, n)`` (those with ``e_ic > 0``, ``r ≥ 1``)."""
    z = J @ qd
    allowed = np.maximum(J @ qd_eq14, 0.0)
    over = z > allowed + 1e-12
    if not over.any():
        return 1.0
    return float(np.clip(np.min(allowed[over] / z[over]), 0.0, 1.0))


def eq7_scale(J: np.ndarray, c: np.ndarray, c_max: np.ndarray, c_min: np.ndarray, e_c: np.ndarray,
              qd_ref: np.ndarray, qd: np.ndarray, tol: float = EQ7_TOLERANCE) -> float:
    """Step 7: the largest ``t ∈ [0, 1]`` with ``J_i (t q̇) ≤ ż_if + tol`` for every row with ``e_ic > 0``.

    ``ż_if = max(J_i q̇_r, 0) (c_i − c_imin)/(c_imax − c_imin)`` is Eq. 10's allowed approach speed [m/s]: the
    inequality of Eq. 7, which Eq. 8 meets for every row and Eq. 14 only for a single one (two joints moving a
    row in opposite directions each leave the other's share; ``whap_filter``'s module docstring). Beyond the paper:
    Eq. 14's answer is kept when it meets Eq. 7 (Fig. 6's one-joint approach does, exactly) and scaled down, its
    direction kept, when it does not.

    Args:
        J: ``(r, n)`` the rows [m/s per rad/s]. c, c_max, c_min: ``(r,)`` [V]. e_c: ``(r,)`` Eq. 11's errors [V]
            (0: beyond ``d_max`` or untrusted). qd_ref, qd: ``(n,)`` [rad/s]. tol: [m/s] approach tolerated.
    """
    rows = e_c > 0.0
    if not rows.any():
        return 1.0
    return _eq7_scale_rows(J[rows], rows, c, c_max, c_min, qd_ref, qd, tol)


def _eq7_scale_rows(Jr: np.ndarray, rows: np.ndarray, c: np.ndarray, c_max: np.ndarray, c_min: np.ndarray,
                    qd_ref: np.ndarray, qd: np.ndarray, tol: float = EQ7_TOLERANCE) -> float:
    """:func:`eq7_scale` on its rows: ``Jr = J[rows]`` ``(r, n)``, ``rows`` ``(m,)`` the mask ``e_ic > 0`` (any)."""
    z = Jr @ qd
    g = np.clip((c[rows] - c_min[rows]) / (c_max[rows] - c_min[rows]), 0.0, 1.0)
    allowed = np.maximum(Jr @ qd_ref, 0.0) * g + tol
    over = z > allowed
    if not over.any():
        return 1.0
    return float(np.clip(np.min(allowed[over] / z[over]), 0.0, 1.0))


def _edge_normal_rows(guard, kin, points: np.ndarray) -> np.ndarray:
    """``(len(points), n)`` the edge points' Eq. 15–16 rows along their face's normal (not across the edge)."""
    from whap_console.core.sensor_jacobian import sensor_rows_in_link

    P = guard.points
    jcl = sensor_rows_in_link(P.position_in_link[points], P.normal_in_link[points])
    out = np.empty((points.size, kin.robot.n))
    links = guard._link_of[points]
    for li in np.unique(links):
        sel = links == li
        out[sel] = jcl[sel] @ kin.link_jacobian_local(guard._links[li])
    return out


def _normal_gate(guard, ctx: ControlContext) -> np.ndarray:
    """``(P,)`` bool: the edge points one of whose own near sensors reads nearer than ``d_max`` (below its
    ``c_max``): only these get a row along their face's normal (``whap_hold``'s step 8)."""
    return (guard._has & (ctx.readings[guard._idx] < ctx.c_max[guard._idx])).any(axis=1)


def with_edge_rows(ctx: ControlContext, valid: np.ndarray | None, normal: bool = False):
    """The filter's rows: the real sensors' ``J``, ``c``, ``c_max``, ``c_min`` plus one row per edge point nearer
    than ``d_max`` (:mod:`~whap_console.core.strategies.edge_points`, beyond the paper) — its Eq. 15–16 row along
    ``u`` and its conservative estimate as a unit-span Eq. 9 reading ``(d̂ − d_min)/(d_max − d_min)``. The
    estimate is computed from the sensors' own readings (``ctx.raw_readings``: before the neighbour fusion's
    correction, which the edge points' sensor model does not know).
    Returns ``(J (m + a, n), c, c_max, c_min, edge points (a,) or None)``; without edge points the context's
    own arrays (the paper's rows)."""
    guard = ctx.edge_points
    if guard is None or ctx.kin is None:
        return ctx.sensor_jacobian, ctx.readings, ctx.c_max, ctx.c_min, None
    d_far = ctx.d_far if ctx.d_far is not None else 1.0
    own = ctx.raw_readings if ctx.raw_readings is not None else ctx.readings
    # the points' approach along the face normal too (beyond the paper), with the bound of every slot up to over
    # the edge, where one of the point's own sensors reads something nearer than d_max (a faint reading everywhere
    # leaves a near placement unrefuted: across the edge that errs toward stopping early, along the normal it would
    # slow Fig. 6's approach)
    gate = _normal_gate(guard, ctx) if normal else guard._no_points
    across, along = guard.estimates(own, valid, d_far, gate, ctx.distance_estimate)
    act = np.flatnonzero(across < ctx.d_max)
    est = across[act]
    extra_rows = guard.rows(ctx.kin, act) if act.size else np.empty((0, ctx.sensor_jacobian.shape[1]))
    if normal:
        nrm = np.flatnonzero(gate & (along < ctx.d_max))
        if nrm.size:
            extra_rows = np.vstack([extra_rows, _edge_normal_rows(guard, ctx.kin, nrm)])
            est, act = np.concatenate([est, along[nrm]]), np.concatenate([act, nrm])
    if act.size == 0:
        return ctx.sensor_jacobian, ctx.readings, ctx.c_max, ctx.c_min, None
    span = ctx.d_max - ctx.d_min
    J = np.vstack([ctx.sensor_jacobian, extra_rows])
    c = np.concatenate([ctx.readings, (est - ctx.d_min) / span])
    c_max = np.concatenate([ctx.c_max, np.ones(act.size)])
    c_min = np.concatenate([ctx.c_min, np.zeros(act.size)])
    return J, c, c_max, c_min, act


def with_cell_rows(ctx: ControlContext, J, c, c_max, c_min, valid: np.ndarray | None):
    """The filter's rows plus one per cell corner of every trusted sensor nearer than ``d_max`` (reading below
    ``c_max``; :mod:`~whap_console.core.strategies.cell_points`, beyond the paper): the corner's Eq. 15–16 row
    along its sensor's normal with its sensor's reading, ``c_max`` and ``c_min``. ``J, c, c_max, c_min``: the rows
    so far (the real sensors' first, as :func:`with_edge_rows` returns them). Returns ``(J, c, c_max, c_min,
    count)``; without cell points or a near sensor the arrays as given and 0."""
    cells = ctx.cell_points
    if cells is None or ctx.kin is None:
        return J, c, c_max, c_min, 0
    m = ctx.readings.shape[0]
    near = ctx.readings < ctx.c_max
    if valid is not None:
        near &= valid[:m]
    sensors = np.flatnonzero(near)
    if sensors.size == 0:
        return J, c, c_max, c_min, 0
    pts = cells.points_of(sensors)
    if pts.size == 0:
        return J, c, c_max, c_min, 0
    own = cells.owner[pts]
    return (np.vstack([J, cells.rows(ctx.kin, pts)]), np.concatenate([c, ctx.readings[own]]),
            np.concatenate([c_max, ctx.c_max[own]]), np.concatenate([c_min, ctx.c_min[own]]), int(pts.size))


_NO_POINTS = np.empty(0, dtype=np.intp)  # no edge point (filter_rows)


def filter_rows(ctx: ControlContext, valid: np.ndarray | None, normal: bool = False):
    """:func:`with_edge_rows` then :func:`with_cell_rows` in one pass, bit for bit theirs (their readable form is
    the reference, ``tests/test_hold_strategy.py``): the rows are written once into one block each (``J``, ``c``,
    ``c_max``, ``c_min``) instead of stacked twice, the trust mask extended with them. Beyond the paper.

    Returns ``(J (m + a + k, n), c, c_max, c_min, valid or None, edge points (a,) or None, cell rows k)``; without
    edge or cell rows the context's own arrays and ``valid`` as given."""
    m = ctx.readings.shape[0]
    kin = ctx.kin
    guard = ctx.edge_points
    act = nrm = _NO_POINTS  # the edge points with a row across their edge / along their face's normal
    if guard is not None and kin is not None:
        d_far = ctx.d_far if ctx.d_far is not None else 1.0
        own = ctx.raw_readings if ctx.raw_readings is not None else ctx.readings
        gate = _normal_gate(guard, ctx) if normal else guard._no_points  # with_edge_rows' rule
        across, along = guard.estimates(own, valid, d_far, gate, ctx.distance_estimate)
        act = np.flatnonzero(across < ctx.d_max)
        if normal:
            nrm = np.flatnonzero(gate & (along < ctx.d_max))
    pts = None
    cells = ctx.cell_points
    if cells is not None and kin is not None:
        near = ctx.readings < ctx.c_max
        if valid is not None:
            near &= valid[:m]
        sensors = np.flatnonzero(near)
        if sensors.size:
            pts = cells.points_of(sensors)
            if pts.size == 0:
                pts = None
    a, s = act.size, nrm.size
    if a + s == 0 and pts is None:
        return ctx.sensor_jacobian, ctx.readings, ctx.c_max, ctx.c_min, valid, None, 0
    k = 0 if pts is None else pts.size
    total = m + a + s + k
    J = np.empty((total, ctx.sensor_jacobian.shape[1]))
    c, c_max, c_min = np.empty(total), np.empty(total), np.empty(total)
    J[:m], c[:m], c_max[:m], c_min[:m] = ctx.sensor_jacobian, ctx.readings, ctx.c_max, ctx.c_min
    edge = None
    if a + s:
        o = m + a
        span = ctx.d_max - ctx.d_min
        if a:
            guard.rows(kin, act, J[m:o])
            c[m:o] = (across[act] - ctx.d_min) / span
        if s:
            guard.normal_rows(kin, nrm, J[o:o + s])
            c[o:o + s] = (along[nrm] - ctx.d_min) / span
        edge = np.concatenate([act, nrm])
        c_max[m:o + s] = 1.0
        c_min[m:o + s] = 0.0
    if pts is not None:
        o = m + a + s
        cells.rows(kin, pts, J[o:])
        owner = cells.owner[pts]
        c[o:], c_max[o:], c_min[o:] = ctx.readings[owner], ctx.c_max[owner], ctx.c_min[owner]
    if valid is not None:
        full = np.ones(total, dtype=bool)
        full[:m] = valid
        valid = full
    return J, c, c_max, c_min, valid, edge, k


def _sensor_indices_only(result, m: int):
    """The active-sensor indices of Eq. 14's result with edge-point rows (``≥ m``) shown as ``-1``."""
    for a in (result.active_sensor_pos, result.active_sensor_neg):  # fresh arrays of this result: in place
        a[a >= m] = -1
    return result


class WhapHold:
    """Eq. 14, then the commanded twist tracked within Eq. 14's per-joint bounds (module docstring)."""

    name = "whap_hold"
    label = "WHAP, held command tracked within Eq. 14's bounds (beyond the paper)"

    def __init__(self, rotation_length: float = ROTATION_LENGTH, cos_stop: float = COS_STOP,
                 cos_full: float = COS_FULL, edge_points: bool = True, edge_rule: str = "model",
                 cell_points: bool = False, edge_normal_rows: bool = False):
        self.rotation_length = float(rotation_length)
        self.cos_stop = float(cos_stop)
        self.cos_full = float(cos_full)
        self.needs_edge_points = bool(edge_points)
        self.edge_rule = str(edge_rule)  # the edge points' over-the-face rule (edge_points.VETO_RULES)
        self.needs_cell_points = bool(cell_points)  # step 6: each near sensor's cell corners get rows too
        self.edge_normal_rows = bool(edge_normal_rows)  # step 5: the edge points' normal approach limited too
        self._weights: dict = {}  # rows of J_e -> L's diagonal (1, 1, 1, ℓ, ℓ, ℓ)[:rows]

    def fused_path(self) -> FusedPath | None:
        """The first branch (Eq. 14's answer when κ ≥ κ_1) in the fused compiled step; None with edge or cell
        points or for a subclass with its own call. Keep it in step with ``__call__``'s first branch."""
        if self.needs_edge_points or self.needs_cell_points or type(self).__call__ is not WhapHold.__call__:
            return None
        return FusedPath("eq14_direction", self.rotation_length, self.cos_full)

    def __call__(self, ctx: ControlContext) -> StrategyOutput:
        """Steps 1–8 (module docstring). The same arithmetic as :meth:`reference_call` — bit for bit,
        ``tests/test_hold_strategy.py`` — with fewer numpy calls: the rows built in one pass (:func:`filter_rows`),
        then steps 3–4b and 7 in one compiled call (:func:`~whap_console.core.hold_kernels.hold_tail`) where it
        applies, else in numpy (:meth:`_tail`: the executed twist ``L J_e q̇`` computed once per candidate ``q̇``
        and shared by steps 3 and 3b, the rows nearer than ``d_max`` selected once for steps 4 and 7)."""
        m = ctx.readings.shape[0]
        valid = None if ctx.valid.all() else ctx.valid
        J, c, c_max, c_min, valid, edge, _ = filter_rows(ctx, valid, self.edge_normal_rows)
        qd_ref = ctx.qd_ref
        first = whap_filter_eq14(J, c, c_max, c_min, qd_ref, valid, check=False)
        if J.shape[0] > m:  # edge or cell rows
            first = _sensor_indices_only(first, m)
        qd14 = first.qd_filtered
        limited = ctx.limited
        limited = limited is not None and bool(limited.any() if type(limited) is np.ndarray else np.any(limited))
        cut = limited or not (qd14.shape == qd_ref.shape and (qd14 == qd_ref).all())  # np.array_equal
        jac = ctx.jacobian_ee
        weights = self.__dict__.setdefault("_weights", {})  # (a subclass may not call __init__)
        w = weights.get(jac.shape[0])
        if w is None:
            w = weights[jac.shape[0]] = np.array([1.0, 1.0, 1.0, self.rotation_length, self.rotation_length,
                                                   self.rotation_length])[: jac.shape[0]]
        twist = ctx.twist if type(ctx.twist) is np.ndarray and ctx.twist.dtype == np.float64 \
            else np.asarray(ctx.twist, float)
        out = self._tail_compiled(ctx, first, J, c, c_max, c_min, edge, qd14, cut, jac, twist, w)
        if out is None:
            out = self._tail(ctx, first, J, c, c_max, c_min, edge, qd14, cut, jac, twist, w)
        return out

    def _tail_compiled(self, ctx, first, J, c, c_max, c_min, edge, qd14, cut, jac, twist, w, check: bool = True):
        """Steps 3–4b and 7 through :func:`~whap_console.core.hold_kernels.hold_tail`, or None where it does not
        apply (numba missing, the box solver's reference in effect, other dtypes or layouts, or the kernel not
        equal to numpy's form on this machine: :func:`~whap_console.core.hold_kernels.matches_numpy`)."""
        kernels = hold_kernels
        if not (kernels.AVAILABLE and box_lsq.compiled() and (not check or kernels.matches_numpy())):
            return None
        qd_ref, e_c = ctx.qd_ref, first.e_c
        f64 = _F64
        for a in (J, c, c_max, c_min, e_c, qd_ref, qd14, jac, twist):
            if type(a) is not np.ndarray or a.dtype != f64:  # (a numba result's dtype is equal, not the same object)
                return None
        n = qd14.shape[0]
        r = J.shape[0] if J.ndim == 2 else -1
        # shapes, and contiguous operands (the strides numpy's products see; np.ndarray.flags costs more)
        if J.strides != (8 * n, 8) or jac.shape != (twist.shape[0], n) or jac.strides not in ((8, 8 * jac.shape[0]),
                                                                                            (8 * n, 8)) \
                or qd_ref.shape != (n,) or not c.shape == c_max.shape == c_min.shape == e_c.shape == (r,) \
                or not c.strides == c_max.strides == c_min.strides == e_c.strides == qd_ref.strides \
                == qd14.strides == twist.strides == (8,):
            return None
        params = self.__dict__.get("_tail_params")
        if params is None:
            params = self._tail_params = np.array([self.cos_stop, self.cos_full, MIN_FACTOR, MIN_PROGRESS, _TINY,
                                                   1e-12, EQ7_TOLERANCE, self.rotation_length,
                                                   1.0 if self.needs_cell_points else 0.0])
        r = kernels.hold_tail(J, c, c_max, c_min, e_c, qd_ref, qd14, jac, twist, w, bool(cut), params)
        if r[kernels.H_STATUS] != kernels.OK:
            return None
        h = kernels.HEADER
        kappa = float(r[kernels.H_KAPPA])
        extra = {"direction_cos": kappa} if edge is None else {"direction_cos": kappa, "edge_points": edge}
        if r[kernels.H_BRANCH] == 0.0:
            out = _output(first, extra)
        else:
            extra.update({"qd_eq14": qd14, "direction_factor": float(r[kernels.H_FACTOR]),
                          "approach_scale": float(r[kernels.H_GUARD]), "progress": float(r[kernels.H_PROGRESS])})
            out = _output(first, extra)
        if self.needs_cell_points:
            out.info["eq7_scale"] = float(r[kernels.H_EQ7])
        if r[kernels.H_NEW_GAINS] != 0.0:
            out.qd_filtered, out.gain_pos, out.gain_neg = r[h:h + n], r[h + n:h + 2 * n], r[h + 2 * n:h + 3 * n]
        return out

    def _tail(self, ctx, first, J, c, c_max, c_min, edge, qd14, cut, jac, twist, w):
        """Steps 3–4b and 7 in numpy (:meth:`reference_call`'s operations, fewer calls)."""
        qd_ref = ctx.qd_ref
        want = w * twist  # L ẋ_e
        want2 = float(want @ want)
        nw = math.sqrt(want2)  # np.linalg.norm's arithmetic: the square root of the dot product
        done = w * (jac @ qd14)  # L J_e q̇_14
        along = float(done @ want)
        factor, kappa = self._direction(done, along, nw)
        extra = {"direction_cos": kappa} if edge is None else {"direction_cos": kappa, "edge_points": edge}
        if kappa >= self.cos_full:  # Eq. 14's answer still goes the commanded way: it is the answer
            out = _output(first, extra)
            if not self.needs_cell_points:
                return out
            near = first.e_c > 0.0
            return self._eq7_fast(out, ctx, J[near] if near.any() else None, near, c, c_max, c_min)
        near = first.e_c > 0.0
        Jr = J[near] if near.any() else None  # the rows nearer than d_max (steps 4 and 7)
        if cut:
            qd = track_within_box(jac, twist, qd14, self.rotation_length)
            done = w * (jac @ qd)
            along = float(done @ want)
            factor, kappa = self._direction(done, along, nw)
        else:
            qd = qd14
        progress = 1.0 if want2 <= _TINY * _TINY else along / want2  # command_progress
        out = _steps_3b_to_4b(first, extra, qd14, qd, factor, progress, qd_ref,
                              lambda qd_f: 1.0 if Jr is None else _approach_scale_rows(Jr, qd14, qd_f))
        return self._eq7_fast(out, ctx, Jr, near, c, c_max, c_min) if self.needs_cell_points else out

    def _direction(self, done: np.ndarray, along: float, nw: float) -> tuple[float, float]:
        """:func:`direction_factor` from ``L ẋ_f`` ``(6,)``, ``⟨Lẋ_f, Lẋ_e⟩`` and ``‖Lẋ_e‖`` (plain floats, the same
        operations in the same order)."""
        nd = math.sqrt(float(done @ done))
        if nd <= _TINY or nw <= _TINY:
            return (1.0 if nd <= _TINY else 0.0), 1.0
        kappa = along / (nd * nw)
        f = min(max((kappa - self.cos_stop) / (self.cos_full - self.cos_stop), 0.0), 1.0)  # np.clip (no −0 here)
        return (f if f >= MIN_FACTOR else 0.0), kappa

    def _eq7_fast(self, out: StrategyOutput, ctx: ControlContext, Jr, near, c, c_max, c_min) -> StrategyOutput:
        """:meth:`_eq7_guard` with the rows nearer than ``d_max`` already selected (``Jr`` None: there are none)."""
        t = 1.0 if Jr is None else _eq7_scale_rows(Jr, near, c, c_max, c_min, ctx.qd_ref, out.qd_filtered)
        out.info["eq7_scale"] = t
        if t < 1.0:
            out.qd_filtered = out.qd_filtered * t
            out.gain_pos, out.gain_neg = _gains(ctx.qd_ref, out.qd_filtered)
        return out

    def reference_call(self, ctx: ControlContext) -> StrategyOutput:
        """Steps 1–8 in their readable form, one function per step (the reference :meth:`__call__` is tested
        equal to, bit for bit)."""
        valid = None if bool(ctx.valid.all()) else ctx.valid
        J, c, c_max, c_min, edge = with_edge_rows(ctx, valid, self.edge_normal_rows)
        if edge is not None and valid is not None:
            valid = np.concatenate([valid, np.ones(edge.size, dtype=bool)])
        J, c, c_max, c_min, cells = with_cell_rows(ctx, J, c, c_max, c_min, valid)
        if cells and valid is not None:
            valid = np.concatenate([valid, np.ones(cells, dtype=bool)])
        first = whap_filter_eq14(J, c, c_max, c_min, ctx.qd_ref, valid, check=False)
        if edge is not None or cells:
            first = _sensor_indices_only(first, ctx.sensor_jacobian.shape[0])
        qd14 = first.qd_filtered
        limited = ctx.limited is not None and bool(np.any(ctx.limited))
        cut = limited or not np.array_equal(qd14, ctx.qd_ref)
        factor, kappa = direction_factor(ctx.jacobian_ee, ctx.twist, qd14, self.rotation_length, self.cos_stop,
                                         self.cos_full)
        extra = {"direction_cos": kappa} if edge is None else {"direction_cos": kappa, "edge_points": edge}
        if kappa >= self.cos_full:  # Eq. 14's answer still goes the commanded way: it is the answer
            out = _output(first, extra)
            return self._eq7_guard(out, ctx, J, c, c_max, c_min, first) if self.needs_cell_points else out
        qd = track_within_box(ctx.jacobian_ee, ctx.twist, qd14, self.rotation_length) if cut else qd14
        if cut:
            factor, kappa = direction_factor(ctx.jacobian_ee, ctx.twist, qd, self.rotation_length, self.cos_stop,
                                             self.cos_full)
        progress = command_progress(ctx.jacobian_ee, ctx.twist, qd, self.rotation_length)
        out = _steps_3b_to_4b(first, extra, qd14, qd, factor, progress, ctx.qd_ref,
                              lambda qd_f: approach_scale(J, first.e_c, qd14, qd_f))
        return self._eq7_guard(out, ctx, J, c, c_max, c_min, first) if self.needs_cell_points else out

    def _eq7_guard(self, out: StrategyOutput, ctx: ControlContext, J, c, c_max, c_min, first) -> StrategyOutput:
        """Step 7 (with the cell points): Eq. 7 for every row nearer than ``d_max`` — the result scaled down
        (:func:`eq7_scale`) until no row approaches faster than Eq. 10 allows."""
        t = eq7_scale(J, c, c_max, c_min, first.e_c, ctx.qd_ref, out.qd_filtered)
        out.info["eq7_scale"] = t
        if t < 1.0:
            out.qd_filtered = out.qd_filtered * t
            out.gain_pos, out.gain_neg = _gains(ctx.qd_ref, out.qd_filtered)
        return out


def _steps_3b_to_4b(first, extra: dict, qd14, qd, factor: float, progress: float, qd_ref, guard_of) -> StrategyOutput:
    """Steps 3b–4b of :class:`WhapHold` on the tracked ``qd`` ``(n,)`` [rad/s] with step 3's ``factor`` and its
    ``progress``: 3b zeroes the factor below :data:`MIN_PROGRESS`, step 4 scales by ``guard_of(q̇_f)`` (the
    approach scale), 4b zeroes a creep; the output with Fig. 6b's filter values ``q̇_f/q̇_r`` (one piece for
    the fast call and :meth:`WhapHold.reference_call`)."""
    if progress < MIN_PROGRESS:  # step 3b: a leftover of a blocked command, not a slower execution of it
        factor = 0.0
    qd_f = qd * factor
    guard = guard_of(qd_f)
    qd_f = qd_f * guard
    if progress * guard < MIN_PROGRESS:  # step 4b: what step 4 leaves of the command is a creep, not progress
        qd_f = np.zeros_like(qd_f)
    out = _output(first, {**extra, "qd_eq14": qd14, "direction_factor": factor, "approach_scale": guard,
                          "progress": progress})
    out.qd_filtered = qd_f
    out.gain_pos, out.gain_neg = _gains(qd_ref, qd_f)  # Fig. 6b's filter value q̇_f/q̇_r, as Eq. 14's
    return out
