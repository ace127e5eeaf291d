"""Static coverage map of a sensor skin: ``whap-console coverage [--skin FILE] [--pose NAME] --out DIR``.

For an obstacle approaching each point of a sensed face along the face normal, does the skin's distance
estimate reach ``d_min`` — the stop distance of the filter — before contact, and at which gap?

The distance estimate of sensor ``i`` is the inverse of the linear calibration of Eq. 9,
``d_i = d_min + (c_i − c_min,i)(d_max − d_min)/(c_max,i − c_min,i)`` (:meth:`Calibration.distance_estimate`).
The WHAP filter's gain reaches zero when some sensor reads ``c_i = c_min,i`` (Eq. 13–14: ``K_ii e_ic = ż_r``),
i.e. when its estimate reaches ``d_min``: the motion toward the obstacle stops there. A face point is
*covered* for an obstacle kind if the minimum estimate over **all** sensors is ``≤ d_min`` with the obstacle
touching the face there (gap 0); its *stop gap* is the largest gap in ``[0, d_max]`` at which that holds — the
clearance the filter keeps when the obstacle comes straight at that point. An uncovered ("blind") point is
one where an obstacle can touch the arm before the filter ever commands a stop: the a-priori explanation of
contacts in the stress campaign (:mod:`whap_console.tools.stress`).

Method:

1. **Faces** (:func:`find_faces`): sensors on the same link whose normals are within
   :data:`FACE_ANGLE_DEG` and that lie within :data:`FACE_PLANE_TOL` of each other's plane (world frame at the
   chosen pose). Each face gets a plane frame (origin = centroid, ``u`` = principal direction of the centres,
   ``v = n × u``) and a sampled region: the bounding box of its sensor centres in ``(u, v)`` grown by half the
   face's median nearest-neighbour pitch on every side (the skin-wide median pitch for a degenerate
   direction — a single sensor or a line of sensors).
2. **Obstacles** (:data:`KINDS`, the one table of kinds): each placed with its nearest surface at gap ``g``
   from the face point along the face normal; pipes and rods lie in the face plane along ``u`` and along
   ``v`` (the worse orientation counts).
3. **Search** (:func:`evaluate_points`): noiseless readings [V] of every sensor for each point's obstacle on
   its own, vectorised over points × sensors. The bracket of the stop gap is located on a ladder of
   :data:`LADDER_STEPS` + 1 gaps over ``[0, d_max]`` (covered at the highest covered rung, not at the next; a
   point still covered at ``d_max`` gets ``stop_gap = d_max``), then :data:`BISECTION_STEPS` halvings of it
   give the stop gap to ``d_max / (8 · 2^10)`` ≈ 0.01 mm. One face's readings are monotone in the gap; the
   minimum over all sensors need not be where the obstacle reaches another face's sensors (at the elbow a
   0.6 m pipe in front of one face can cross the plane of another): such points are counted as
   ``non_monotone_points`` and their stop gap is still the largest covered gap.
4. **Report** (:func:`write_report`): ``coverage.json``, ``coverage.md``, ``coverage.png``.

Assumptions / limits: the obstacle comes along the face normal (no oblique approach), alone; sensor noise is
not modelled (the noiseless reading: a point with a stop gap of a fraction of a millimetre is marginal in
practice); the arm's own geometry is ignored (a sampled point may lie off the real link surface near a face's
edge); unsensed links have no faces and are not part of the map.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from whap_console.core.constants import PIPE_RADIUS
from whap_console.core.errors import ConfigError
from whap_console.core.obstacles import KIND_CODE, ObstacleArrays, rotation_with_z_along
from whap_console.core.paths import output_directory
from whap_console.core.skin_faces import DEFAULT_GRID, face_region, find_faces

LADDER_STEPS = 8  #: intervals of the gap ladder over [0, d_max] that locates the stop-gap bracket
BISECTION_STEPS = 10  #: halvings of that bracket in the stop-gap search
EDGE_LIFT = 0.0005  #: [m] a face point lifted this far off the face is on it if its link is this far, ±EDGE_TOL
EDGE_TOL = 0.00025  #: [m] (a point 1 mm beyond the face's edge, lifted, is about 1.1 mm from the link)
CHUNK = 2048  #: points evaluated per vectorised pass (memory ~ CHUNK × m × 3 × 8 B per array)


@dataclass(frozen=True)
class Kind:
    """An obstacle kind of the map.

    Attributes:
        shape: ``"sphere"``, ``"cylinder"``, ``"box"`` or ``"plate"`` (boxes and plates lie parallel to the face).
        radius: [m] (sphere, cylinder; for a box or plate half its thickness along the face normal).
        length: cylinder length [m] (ignored otherwise).
        axes: for a cylinder, the in-plane axis directions tried (``"u"``, ``"v"``); the worst counts.
        note: what it stands for.
        envelope: ``"in"`` if the kind is in the detection envelope (what the paper's sensor is calibrated and
            specified for), ``"out"`` if not (see :func:`whap_console.tools.stress.obstacle_class`).
        extents: box / plate full extents (u, v, normal) [m].
    """

    shape: str
    radius: float
    length: float = 0.0
    axes: tuple[str, ...] = ()
    note: str = ""
    envelope: str = "in"
    extents: tuple[float, float, float] = (0.0, 0.0, 0.0)


#: The obstacle kinds of the map (the one table: names, sizes, orientations).
KINDS: dict[str, Kind] = {
    "pipe60": Kind("cylinder", PIPE_RADIUS, 0.6, ("u", "v"), "the paper's 60 mm steel pipe, 0.6 m, in the face plane"),
    "rod": Kind("cylinder", 0.005, 0.6, ("u", "v"), "a 10 mm rod, 0.6 m, in the face plane", "out"),
    "sphere10": Kind("sphere", 0.010, note="a 20 mm ball (a finger-sized object)", envelope="out"),
    "sphere50": Kind("sphere", 0.050, note="a 100 mm ball (a head-sized object)"),
    "box100": Kind("box", 0.050, note="a 100 mm cube, a face parallel to the sensed face",
                   extents=(0.100, 0.100, 0.100)),
    "plate": Kind("plate", 0.005, note="a 400 × 400 × 10 mm plate parallel to the sensed face",
                  extents=(0.400, 0.400, 0.010)),
}
ENVELOPE_CLASSES = ("in", "out")  #: the detection envelope's classes (:attr:`Kind.envelope`)
COLOUR_KIND = "pipe60"  #: the kind shown in coverage.png


# --- readings and the stop-gap search ------------------------------------------------------------------------
def _obstacles(kind: Kind, points: np.ndarray, normal: np.ndarray, axis: np.ndarray | None,
               gap: np.ndarray) -> ObstacleArrays:
    """``P`` obstacles of ``kind``, nearest surface at ``gap`` ``(P,)`` [m] from ``points`` ``(P, 3)`` along
    ``normal``; cylinders along ``axis`` (in the face plane)."""
    p = points.shape[0]
    centre = points + (gap + kind.radius)[:, None] * normal
    if kind.shape == "cylinder":
        rot = np.broadcast_to(rotation_with_z_along(axis), (p, 3, 3)).copy()
        half = np.tile([kind.radius, 0.5 * kind.length, 0.0], (p, 1))
    elif kind.shape in ("box", "plate"):
        rot = np.broadcast_to(rotation_with_z_along(normal), (p, 3, 3)).copy()
        half = np.tile(0.5 * np.asarray(kind.extents, dtype=float), (p, 1))
    else:
        rot = np.broadcast_to(np.eye(3), (p, 3, 3)).copy()
        half = np.tile([kind.radius, 0.0, 0.0], (p, 1))
    return ObstacleArrays(np.full(p, KIND_CODE[kind.shape]), centre, rot, half)


class _Evaluator:
    """Minimum distance estimate over all sensors [m] for one obstacle per point (each alone).

    Vectorised through :meth:`SensorPhysics.shielding` (``V = v_bias − full_scale · s`` for a single
    obstacle, which is :meth:`SensorPhysics.noiseless_readings`); the first call checks that identity against
    ``noiseless_readings`` and falls back to one ``noiseless_readings`` call per obstacle if it does not hold.
    """

    def __init__(self, sim, kin=None):
        self.physics = sim.physics
        self.calibration = sim.calibration
        #: ``SimConfig.estimate = "fusion"``: the readings are fused first, as the controller does (core/fusion.py)
        self.fusion = getattr(sim.controller, "fusion", None)
        self.pos, self.nrm = sim.skin.world_poses(kin if kin is not None else sim.kinematics())
        from whap_console.core.sensor_physics import SensorPhysics

        # a model that overrides noiseless_readings (e.g. the ideal range sensor) is evaluated one by one
        standard = type(self.physics).noiseless_readings is SensorPhysics.noiseless_readings
        self.vectorised: bool | None = None if standard else False

    def _readings(self, obstacles: ObstacleArrays) -> np.ndarray:
        """``(P, m)`` readings [V]: row ``k`` with obstacle ``k`` alone."""
        if self.vectorised is not False:
            s = self.physics.shielding(self.pos, self.nrm, obstacles)
            v = self.physics.params.v_bias - self.physics.params.full_scale * s
            if self.vectorised is None:
                ref = self.physics.noiseless_readings(self.pos, self.nrm, _take(obstacles, 0))
                self.vectorised = bool(np.allclose(v[0], ref, rtol=0.0, atol=1e-9))
            if self.vectorised:
                return v
        return np.array([self.physics.noiseless_readings(self.pos, self.nrm, _take(obstacles, k))
                         for k in range(obstacles.count)])

    def min_estimate(self, kind: Kind, points: np.ndarray, normal: np.ndarray, axis, gap: np.ndarray):
        """``(P,)`` min over sensors of the Eq. 9 distance estimate [m] with the obstacle at ``gap`` [m]."""
        out = np.empty(points.shape[0])
        for a in range(0, points.shape[0], CHUNK):
            sl = slice(a, a + CHUNK)
            v = self._readings(_obstacles(kind, points[sl], normal, axis, gap[sl]))
            if self.fusion is not None:
                v = self.fusion.readings(v)
            out[sl] = self.calibration.distance_estimate(v).min(axis=1)
        return out


def _take(obstacles: ObstacleArrays, k: int) -> ObstacleArrays:
    sl = slice(k, k + 1)
    return ObstacleArrays(obstacles.kind_code[sl], obstacles.position_in_world[sl],
                          obstacles.rotation_obstacle_to_world[sl], obstacles.half_sizes[sl])


def _search(ev: _Evaluator, kind: Kind, points: np.ndarray, normal: np.ndarray, axis) -> tuple:
    """One orientation: ``(estimate_at_contact, stop_gap, covered, monotone)``, each ``(P,)``
    ([m], [m], bool, bool).

    The bracket is located on a ladder of :data:`LADDER_STEPS` + 1 gaps over ``[0, d_max]``: the highest
    covered rung and the rung above it (a point still covered at ``d_max`` stops there:
    ``stop_gap = d_max``); :data:`BISECTION_STEPS` halvings of that bracket then give the stop gap.
    ``monotone`` is False where a point covered at contact has covered rungs other than ``0 … k`` — the
    estimate is then not monotone in the gap, typically because the obstacle reaches another face's sensors
    (the placement ignores the arm's own geometry); the stop gap is still the largest covered gap found.
    Points not covered at contact are not searched (``stop_gap = 0``, ``monotone`` True).
    """
    cal = ev.calibration
    d_min, d_max = cal.d_min, cal.d_max
    p = points.shape[0]
    rungs = np.linspace(0.0, d_max, LADDER_STEPS + 1)
    at_contact = ev.min_estimate(kind, points, normal, axis, np.zeros(p))
    covered = at_contact <= d_min
    stop = np.zeros(p)
    monotone = np.ones(p, dtype=bool)
    cov = np.flatnonzero(covered)  # the ladder only for points covered at contact (the others: stop_gap 0)
    ok = np.ones((rungs.size, cov.size), dtype=bool)
    for r in range(1, rungs.size):
        ok[r] = ev.min_estimate(kind, points[cov], normal, axis, np.full(cov.size, rungs[r])) <= d_min
    top = rungs.size - 1 - np.argmax(ok[::-1], axis=0)  # highest covered rung
    monotone[cov] = ok.sum(axis=0) == top + 1
    stop[cov[top == rungs.size - 1]] = d_max
    inner = top < rungs.size - 1
    idx = cov[inner]
    lo, hi = rungs[top[inner]], rungs[top[inner] + 1]
    for _ in range(BISECTION_STEPS):
        if not idx.size:
            break
        mid = 0.5 * (lo + hi)
        yes = ev.min_estimate(kind, points[idx], normal, axis, mid) <= d_min
        lo = np.where(yes, mid, lo)
        hi = np.where(yes, hi, mid)
    stop[idx] = lo  # the largest gap known to be covered (conservative by < d_max / (8 · 2^10))
    return at_contact, stop, covered, monotone


def evaluate_points(sim, points: np.ndarray, normal: np.ndarray, u: np.ndarray, v: np.ndarray,
                    kind: str, evaluator: _Evaluator | None = None, kin=None) -> dict:
    """Coverage of world points of one face for one obstacle kind, with the sensors at the kinematic state
    ``kin`` (default: the simulation's current pose, :meth:`Simulation.kinematics`).

    Args:
        sim: a :class:`~whap_console.sim.simulation.Simulation` (its skin, physics and Eq. 9 calibration).
        points: ``(P, 3)`` face points [m]; normal: ``(3,)`` the face's outward unit normal (the approach
            direction); u, v: ``(3,)`` in-plane unit axes (pipe/rod orientations).
        kind: a key of :data:`KINDS`.

    Returns:
        ``estimate_at_contact`` ``(P,)`` [m] (the worst orientation's min estimate at gap 0),
        ``stop_gap`` ``(P,)`` [m] (the worst orientation's; 0 where not covered), ``covered`` ``(P,)`` bool
        (estimate ≤ ``d_min`` at contact, i.e. the Eq. 13–14 filter gain reaches zero before contact, for
        every orientation), ``monotone`` ``(P,)`` bool (False: in some orientation the covered gaps are not an
        interval ``[0, stop_gap]``, see :func:`_search`).
    """
    if kind not in KINDS:
        raise ConfigError(None, "kind", f"unknown obstacle kind {kind!r}", " | ".join(KINDS))
    spec = KINDS[kind]
    ev = evaluator or _Evaluator(sim, kin)
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    normal = np.asarray(normal, dtype=float)
    axes = [{"u": u, "v": v}[a] for a in spec.axes] or [None]
    est = np.full(points.shape[0], -np.inf)
    stop = np.full(points.shape[0], np.inf)
    covered = np.ones(points.shape[0], dtype=bool)
    monotone = np.ones(points.shape[0], dtype=bool)
    for ax in axes:
        e, s, c, mono = _search(ev, spec, points, normal, ax)
        est = np.maximum(est, e)
        stop = np.minimum(stop, s)
        covered &= c
        monotone &= mono
    stop = np.where(covered, stop, 0.0)
    return {"estimate_at_contact": est, "stop_gap": stop, "covered": covered, "monotone": monotone}


# --- the map ---------------------------------------------------------------------------------------------
def _mm(x) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else round(float(x) * 1000.0, 2)


def _stats(est: np.ndarray, stop: np.ndarray, covered: np.ndarray, nearest: np.ndarray,
           monotone: np.ndarray) -> dict:
    gaps = stop[covered]
    return {
        "points": int(est.size),
        "covered_fraction": round(float(covered.mean()), 4) if est.size else None,
        "blind_points": int((~covered).sum()),
        "min_stop_gap_mm": _mm(gaps.min()) if gaps.size else None,
        "median_stop_gap_mm": _mm(np.median(gaps)) if gaps.size else None,
        "worst_estimate_at_contact_mm": _mm(est.max()) if est.size else None,
        "farthest_from_sensor_mm": _mm(nearest.max()) if nearest.size else None,
        "non_monotone_points": int((~monotone).sum()),
    }


def envelope_stats(covered: dict[str, np.ndarray]) -> dict:
    """The detection envelope of one face (or of the whole skin): per class of :data:`ENVELOPE_CLASSES` that
    has kinds in ``covered`` (kind -> ``(P,)`` bool, the same points for every kind), ``kinds`` and
    ``covered_fraction`` — the fraction of the points where the estimate reaches d_min before contact for
    **every** kind of the class (the class's worst case) — and ``per_kind`` (each kind's fraction)."""
    out = {}
    for cls in ENVELOPE_CLASSES:
        ks = [k for k in covered if KINDS[k].envelope == cls]
        if not ks:
            continue
        both = np.logical_and.reduce([np.asarray(covered[k], dtype=bool) for k in ks])
        out[cls] = {"kinds": ks, "covered_fraction": round(float(both.mean()), 4) if both.size else None,
                    "per_kind": {k: round(float(np.mean(covered[k])), 4) if len(covered[k]) else None for k in ks}}
    return out


def envelope_table(report: dict) -> str:
    """Per sensed face and envelope class: the fraction of the face where the estimate reaches d_min before
    contact for every kind of the class, as a Markdown table (the last row: the whole skin)."""
    classes = [c for c in ENVELOPE_CLASSES if c in report["envelope"]]

    def cell(e, c):
        v = e.get(c, {}).get("covered_fraction")
        return "—" if v is None else f"{100 * v:.1f} %"
    head = " | ".join(f"{'in the envelope' if c == 'in' else 'outside'} ({', '.join(report['envelope'][c]['kinds'])})"
                      for c in classes)
    lines = [f"| face | link | sensors | {head} |", "|---|---|---:|" + "---:|" * len(classes)]
    for f in report["faces"]:
        lines.append(f"| {f['name']} | {f['link']} | {len(f['sensors'])} | "
                     + " | ".join(cell(f["envelope"], c) for c in classes) + " |")
    lines.append(f"| **skin** | | {report['sensors']} | " + " | ".join(cell(report["envelope"], c) for c in classes)
                 + " |")
    return "\n".join(lines)


def _resolve_pose(robot, pose) -> tuple[str, np.ndarray]:
    if isinstance(pose, str):
        if pose not in robot.named_poses:
            raise ConfigError(None, "--pose", f"unknown pose {pose!r}", " | ".join(robot.named_poses))
        return pose, robot.named_poses[pose].copy()
    q = np.asarray(pose, dtype=float).reshape(-1)
    if q.shape != (robot.n,) or not np.all(np.isfinite(q)):
        raise ConfigError(None, "pose", f"has {q.size} values", f"a pose name or {robot.n} finite joint values")
    return "custom", q


def _checked_arguments(sim, pose, grid, kinds) -> tuple[str, np.ndarray, list[str]]:
    """``(pose name, q (n,) [rad], kinds)`` after checking the arguments of :func:`coverage_map`."""
    if isinstance(grid, bool) or not isinstance(grid, (int, float)) or not math.isfinite(grid) or grid <= 0:
        raise ConfigError(None, "--grid", f"got {grid!r}", "a positive number [m]")
    kinds = list(KINDS) if kinds is None else list(kinds)
    for k in kinds:
        if k not in KINDS:
            raise ConfigError(None, "--kinds", f"unknown obstacle kind {k!r}", " | ".join(KINDS))
    if not kinds:
        raise ConfigError(None, "--kinds", "empty", " | ".join(KINDS))
    pose_name, q = _resolve_pose(sim.robot, pose)
    return pose_name, q, kinds


@dataclass
class CoverageJob:
    """The map's evaluations as a :mod:`~whap_console.tools.campaign` job: a unit is ``(face index, kind)``;
    the worker rebuilds the simulation from ``config`` (a :class:`~whap_console.sim.simulation.SimConfig`, the
    default sensor physics), puts the robot at ``q`` and evaluates that face's points (:func:`evaluate_points`).
    Arrays travel as JSON lists (floats exact)."""

    config: object
    q: list
    grid: float
    _state: tuple | None = None

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_state"} | {"_state": None}

    def setup(self) -> None:
        from whap_console.sim.simulation import Simulation

        sim = Simulation(self.config, obstacles=[])
        kin = sim.robot.kinematics(np.asarray(self.q, dtype=float))
        pos, nrm = sim.skin.world_poses(kin)
        self._state = (sim, kin, find_faces(sim.skin, pos, nrm), _Evaluator(sim, kin), {})

    def run(self, unit: tuple[int, str]) -> list[dict]:
        if self._state is None:
            self.setup()
        sim, kin, faces, ev, worlds = self._state
        fi, kind = unit
        f = faces[fi]
        if fi not in worlds:
            uv_all, _, on_face, _ = face_region(f, float(self.grid), sim.clearance_model, kin)
            worlds[fi] = f.to_world(uv_all[on_face])
        r = evaluate_points(sim, worlds[fi], f.normal, f.u, f.v, kind, evaluator=ev, kin=kin)
        return [{"face": fi, "kind": kind, "vectorised": ev.vectorised, **{k: v.tolist() for k, v in r.items()}}]


def coverage_map(sim, pose="home", grid: float = DEFAULT_GRID, kinds=None, backend=None,
                 show_progress: bool = False) -> dict:
    """The coverage map of ``sim``'s skin at ``pose``.

    Args:
        sim: a :class:`~whap_console.sim.simulation.Simulation` (robot, skin, physics, Eq. 9 calibration with
            ``d_min`` — where the Eq. 13–14 filter stops the motion — and ``d_max``).
        pose: a named pose of ``sim.robot`` (``"home"``, ``"qn"``, ...) or ``(n,)`` joint values [rad].
        grid: sampling pitch on each face [m].
        kinds: obstacle kinds (keys of :data:`KINDS`); ``None`` = all.

    Returns:
        a JSON-ready dict (``skin``, ``pose``, ``q``, ``grid_mm``, ``d_min_mm``, ``d_max_mm``, ``kinds``,
        ``faces`` — per face its geometry and ``kinds: {kind: stats}`` —, ``summary: {kind: stats}`` over all
        faces, ``elapsed_s``), except that each face also carries ``"points"``: numpy arrays for plots and
        tests — ``uv`` ``(P, 2)`` [m], ``world`` ``(P, 3)`` [m], ``shape`` ``(n_v, n_u)``, ``nearest_sensor``
        ``(P,)`` [m] (distance to the nearest sensor centre of the skin) and per kind ``estimate_at_contact``,
        ``stop_gap`` ``(P,)`` [m] and ``covered`` ``(P,)`` bool. :func:`write_report` leaves ``points`` out of
        the JSON. Stats: ``points``, ``covered_fraction`` (area fraction: the grid cells are equal),
        ``blind_points``, ``min_stop_gap_mm`` / ``median_stop_gap_mm`` (over covered points),
        ``worst_estimate_at_contact_mm``, ``farthest_from_sensor_mm``. Each face also has ``covering_radius_mm``:
        the largest in-plane distance from a face point to the nearest of that face's own sensors (what
        ``design-skin`` minimises; :func:`faces_table`).

    ``backend``: a :class:`~whap_console.tools.campaign.Backend` to spread the (face, kind) evaluations over
    workers (the simulation is rebuilt there from ``sim.config`` with the default sensor physics); None: in
    this process. The map is the same either way, to the last bit. ``show_progress``: a progress bar (stderr)
    over the (face, kind) units when ``backend`` is given.
    """
    t0 = time.perf_counter()
    pose_name, q, kinds = _checked_arguments(sim, pose, grid, kinds)
    sim.skin.check_links(sim.robot)
    kin = sim.robot.kinematics(q)  # the tool's own state at the pose: the simulation is left alone
    pos, nrm = sim.skin.world_poses(kin)
    faces = find_faces(sim.skin, pos, nrm)
    ev = _Evaluator(sim, kin)
    remote: dict = {}
    if backend is not None:
        from whap_console.tools.campaign import run_units

        units = [(fi, k) for fi in range(len(faces)) for k in kinds]
        job = CoverageJob(sim.config, [float(x) for x in q], float(grid))
        groups, _ = run_units(job, units, backend, label="coverage", progress=show_progress,
                              unit_name="face×kind")
        for (unit, g) in zip(units, groups, strict=False):
            r = g[0]
            remote[unit] = {"estimate_at_contact": np.array(r["estimate_at_contact"], dtype=float),
                            "stop_gap": np.array(r["stop_gap"], dtype=float),
                            "covered": np.array(r["covered"], dtype=bool),
                            "monotone": np.array(r["monotone"], dtype=bool)}
            if r["vectorised"] is not None:
                ev.vectorised = bool(ev.vectorised is not False and r["vectorised"])

    face_reports = []
    pooled = {k: [] for k in kinds}
    nearest_all = []
    for fi, f in enumerate(faces):
        uv_all, shape, on_face, how = face_region(f, float(grid), sim.clearance_model, kin)
        uv = uv_all[on_face]
        world = f.to_world(uv)
        nearest = np.linalg.norm(world[:, None, :] - pos[None, :, :], axis=-1).min(axis=1)
        nearest_all.append(nearest)
        pts = {"uv": uv, "world": world, "shape": shape, "nearest_sensor": nearest, "grid_uv": uv_all,
               "on_face": on_face}
        stats = {}
        for k in kinds:
            r = remote[(fi, k)] if remote else evaluate_points(sim, world, f.normal, f.u, f.v, k, evaluator=ev)
            pts[k] = r
            pooled[k].append(r)
            stats[k] = _stats(r["estimate_at_contact"], r["stop_gap"], r["covered"], nearest, r["monotone"])
        # the face's covering radius: the largest in-plane distance from a face point to the nearest of the
        # face's own sensors (the quantity skin_design minimises), over the points on the face itself — the
        # region's grid keeps a row up to its surface tolerance beyond an edge, which this drops (as
        # skin_design.surface_faces does)
        own = np.zeros(0)
        if uv.size:
            col = sim.clearance_model.links.index(f.link) if f.link in sim.clearance_model.links else None
            inside = np.ones(uv.shape[0], dtype=bool)
            if col is not None and how == "link surface":
                lifted = sim.clearance_model.point_distances(world + EDGE_LIFT * f.normal, kin)[:, col]
                inside = np.abs(lifted - EDGE_LIFT) <= EDGE_TOL
            own = np.linalg.norm(uv[inside][:, None, :] - f.sensor_uv[None, :, :], axis=-1).min(axis=1)
        face_reports.append({
            "name": f.name, "link": f.link, "sensors": [sim.skin.names[i] for i in f.sensors],
            "covering_radius_mm": _mm(float(own.max())) if own.size else None,
            "envelope": envelope_stats({k: pts[k]["covered"] for k in kinds}),
            "origin": [round(float(x), 6) for x in f.origin], "normal": [round(float(x), 6) for x in f.normal],
            "u": [round(float(x), 6) for x in f.u], "v": [round(float(x), 6) for x in f.v],
            "sensor_uv_mm": [[_mm(a), _mm(b)] for a, b in f.sensor_uv],
            "pitch_mm": _mm(f.pitch), "bounds_mm": [_mm(b) for b in f.bounds], "region": how,
            "grid_shape": list(shape), "kinds": stats, "points": pts,
        })
    nearest_cat = np.concatenate(nearest_all) if nearest_all else np.zeros(0)
    summary = {}
    for k in kinds:
        rs = pooled[k]
        def cat(key, rs=rs):
            return (np.concatenate([r[key] for r in rs]) if rs else np.zeros(0))
        summary[k] = _stats(cat("estimate_at_contact"), cat("stop_gap"), cat("covered").astype(bool), nearest_cat,
                            cat("monotone").astype(bool))
    envelope = envelope_stats({k: np.concatenate([r["covered"] for r in pooled[k]]) if pooled[k] else np.zeros(0, bool)
                               for k in kinds})
    return {
        "skin": sim.skin.source, "sensors": sim.skin.count, "pose": pose_name, "q": [round(float(x), 6) for x in q],
        "grid_mm": _mm(grid), "d_min_mm": _mm(sim.calibration.d_min), "d_max_mm": _mm(sim.calibration.d_max),
        "estimate": sim.config.estimate,
        "ladder_steps": LADDER_STEPS, "bisection_steps": BISECTION_STEPS,
        "kinds": {k: {"shape": KINDS[k].shape, "radius_mm": _mm(KINDS[k].radius),
                      "length_mm": _mm(KINDS[k].length) if KINDS[k].shape == "cylinder" else None,
                      "orientations": list(KINDS[k].axes), "note": KINDS[k].note,
                      "envelope": KINDS[k].envelope} for k in kinds},
        "faces": face_reports, "summary": summary, "envelope": envelope,
        "vectorised": bool(ev.vectorised) if ev.vectorised is not None else None,
        "elapsed_s": round(time.perf_counter() - t0, 2),
    }


# --- report ------------------------------------------------------------------------------------------------
def _json_ready(report: dict) -> dict:
    out = {k: v for k, v in report.items() if k != "faces"}
    out["faces"] = [{k: v for k, v in f.items() if k != "points"} for f in report["faces"]]
    return out


def _fmt(x) -> str:
    return "—" if x is None else (f"{x:.1f}" if isinstance(x, float) else str(x))


_COLUMNS = ("points", "covered", "min stop gap [mm]", "median stop gap [mm]", "worst estimate at contact [mm]",
            "farthest from a sensor [mm]")


def _row(label: str, s: dict) -> str:
    cov = "—" if s["covered_fraction"] is None else f"{100 * s['covered_fraction']:.1f} %"
    return (f"| {label} | {s['points']} | {cov} | {_fmt(s['min_stop_gap_mm'])} | {_fmt(s['median_stop_gap_mm'])} | "
            f"{_fmt(s['worst_estimate_at_contact_mm'])} | {_fmt(s['farthest_from_sensor_mm'])} |")


def faces_table(report: dict) -> str:
    """Per face: its sensors and covering radius (largest distance from a face point to the face's nearest
    sensor) as a Markdown table."""
    lines = ["| face | link | sensors | covering radius [mm] |", "|---|---|---:|---:|"]
    lines += [f"| {f['name']} | {f['link']} | {len(f['sensors'])} | {_fmt(f['covering_radius_mm'])} |"
              for f in report["faces"]]
    return "\n".join(lines)


def summary_table(report: dict) -> str:
    """The skin-wide summary per kind as a Markdown table."""
    lines = ["| kind | " + " | ".join(_COLUMNS) + " |", "|---" * (len(_COLUMNS) + 1) + "|"]
    lines += [_row(k, s) for k, s in report["summary"].items()]
    return "\n".join(lines)


def _markdown(report: dict) -> str:
    lines = [
        "# Sensor-skin coverage map", "",
        f"Skin `{report['skin']}` ({report['sensors']} sensors) at pose `{report['pose']}`, estimate "
        f"`{report.get('estimate', 'single')}`, grid "
        f"{report['grid_mm']:g} mm, d_min = {report['d_min_mm']:g} mm, d_max = {report['d_max_mm']:g} mm.", "",
        "A face point is *covered* for an obstacle kind if, with the obstacle touching the face there, the "
        "minimum distance estimate over all sensors (Eq. 9 inverted) is ≤ d_min, where the WHAP filter stops "
        "the motion (Eq. 13–14). The *stop gap* is the largest gap [0, d_max] at which that holds: the "
        "clearance kept when the obstacle comes straight at the point along the face normal. Pipes and rods lie "
        "in the face plane along u and along v; the worse orientation counts. Noiseless readings.", "",
        "## Covering radius per face", "", faces_table(report), "",
        "## Skin-wide summary", "", summary_table(report), "",
        "## Detection envelope", "",
        "Per sensed face, the fraction where the estimate reaches d_min before contact for every obstacle kind "
        "of the class: *in the envelope* — what the paper's sensor is calibrated and specified for (pipes of "
        "≥ 60 mm diameter, plates, boxes and balls ≥ 100 mm) — and *outside* (rods, small balls).", "",
        envelope_table(report), "",
        "## Obstacle kinds", "",
    ]
    for k, spec in report["kinds"].items():
        size = f"r = {spec['radius_mm']:g} mm" + (f", length {spec['length_mm']:g} mm" if spec["length_mm"] else "")
        lines.append(f"- `{k}`: {spec['shape']}, {size}; {spec['note']} "
                     f"({'in the envelope' if spec['envelope'] == 'in' else 'outside the envelope'})")
    lines += ["", "## Faces", ""]
    for f in report["faces"]:
        b = f["bounds_mm"]
        lines += [f"### {f['name']} ({f['link']}, {len(f['sensors'])} sensors)", "",
                  f"normal {f['normal']}, pitch {_fmt(f['pitch_mm'])} mm, region u ∈ [{b[0]:.1f}, {b[1]:.1f}] mm, "
                  f"v ∈ [{b[2]:.1f}, {b[3]:.1f}] mm, grid {f['grid_shape'][1]} × {f['grid_shape'][0]}", "",
                  "| kind | " + " | ".join(_COLUMNS) + " |", "|---" * (len(_COLUMNS) + 1) + "|"]
        lines += [_row(k, s) for k, s in f["kinds"].items()]
        odd = {k: s["non_monotone_points"] for k, s in f["kinds"].items() if s["non_monotone_points"]}
        if odd:
            lines += ["", "Points whose covered gaps are not an interval [0, stop gap] (the obstacle also reaches "
                      "another face's sensors; the arm's own geometry is ignored): "
                      + ", ".join(f"{k} {n}" for k, n in odd.items()) + "."]
        lines.append("")
    lines.append(f"Computed in {report['elapsed_s']:.1f} s.")
    return "\n".join(lines) + "\n"


def _plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    faces = report["faces"]
    kind = COLOUR_KIND if COLOUR_KIND in report["kinds"] else next(iter(report["kinds"]))
    top = max([f["points"][kind]["stop_gap"].max() * 1000.0 for f in faces if f["points"][kind]["stop_gap"].size]
              + [report["d_min_mm"]])
    vmax = min(report["d_max_mm"], top)  # colour scale: 0 … the largest stop gap (≥ d_min) [mm]
    ncols = min(2, max(1, len(faces)))
    nrows = max(1, math.ceil(len(faces) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(7.5 * ncols, 3.6 * nrows), squeeze=False)
    image = None
    for ax, f in zip(axes.ravel(), faces, strict=False):
        pts = f["points"]
        nv, nu = pts["shape"]
        on_face = pts["on_face"]
        grid_uv = pts["grid_uv"] * 1000.0
        uv = pts["uv"] * 1000.0
        gap = np.zeros(on_face.size)
        gap[on_face] = pts[kind]["stop_gap"] * 1000.0
        shown = np.zeros(on_face.size, dtype=bool)
        shown[on_face] = pts[kind]["covered"]
        u_axis, v_axis = grid_uv[:nu, 0], grid_uv[::nu, 1]
        step = float(report["grid_mm"])
        extent = (u_axis[0] - step / 2, u_axis[-1] + step / 2, v_axis[0] - step / 2, v_axis[-1] + step / 2)
        image = ax.imshow(np.ma.masked_where(~shown.reshape(nv, nu), gap.reshape(nv, nu)), origin="lower",
                          extent=extent, cmap="viridis", vmin=0.0, vmax=vmax, interpolation="nearest",
                          aspect="equal")
        blind = ~pts[kind]["covered"]
        if blind.any():
            ax.scatter(uv[blind, 0], uv[blind, 1], marker="x", s=8, c="red", linewidths=0.6, label="blind")
        sc = np.array(f["sensor_uv_mm"]).reshape(-1, 2)  # sensor centres in the face frame
        ax.scatter(sc[:, 0], sc[:, 1], marker="o", s=30, facecolors="none", edgecolors="white", linewidths=0.8)
        s = f["kinds"][kind]
        ax.set_title(f"{f['name']} ({f['link']}): {kind} covered {100 * s['covered_fraction']:.0f} %", fontsize=9)
        ax.set_xlabel("u [mm]")
        ax.set_ylabel("v [mm]")
    for ax in axes.ravel()[len(faces):]:
        ax.set_visible(False)
    if image is not None:
        fig.colorbar(image, ax=axes.ravel().tolist(), label=f"stop gap, {kind} [mm] (red x: blind)", shrink=0.8)
    fig.suptitle(f"Coverage of {Path(str(report['skin'])).name} at {report['pose']} "
                 f"(d_min {report['d_min_mm']:g} mm)", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(report: dict, out_dir) -> list[Path]:
    """Write ``coverage.json``, ``coverage.md`` and ``coverage.png`` into ``out_dir`` (created); returns the paths.

    Raises :class:`ConfigError` (``--out``) if the directory cannot be created.
    """
    out_dir = output_directory(out_dir)
    paths = [out_dir / "coverage.json", out_dir / "coverage.md", out_dir / "coverage.png"]
    paths[0].write_text(json.dumps(_json_ready(report), indent=2) + "\n")
    paths[1].write_text(_markdown(report))
    _plot(report, paths[2])
    return paths


def run_coverage(skin=None, pose: str = "home", grid: float = DEFAULT_GRID, out_dir=".", kinds=None,
                 progress=print, backend: str | None = None, workers: int | None = None,
                 ray_address: str | None = None, estimate: str = "single") -> dict:
    """The ``coverage`` sub-command: build the simulation (default PUMA 560 and skin, or ``skin``), map, write.

    ``backend`` (``"local"`` | ``"ray"``), ``workers``, ``ray_address``: spread the (face, kind) evaluations
    (:class:`~whap_console.tools.campaign.Backend`); ``backend=None``: in this process.
    """
    from whap_console.sim.simulation import SimConfig, Simulation

    where = None
    if backend is not None:
        from whap_console.tools.campaign import Backend

        where = Backend(backend, workers, ray_address).check()
    cfg = SimConfig(estimate=estimate) if skin is None else SimConfig(skin=str(skin), estimate=estimate)
    sim = Simulation(cfg, obstacles=[])
    _checked_arguments(sim, pose, grid, kinds)
    output_directory(out_dir)  # fail before the work, not after it
    report = coverage_map(sim, pose=pose, grid=grid, kinds=kinds, backend=where, show_progress=progress is not None)
    paths = write_report(report, out_dir)
    if progress:
        progress(faces_table(report))
        progress(summary_table(report))
        progress(envelope_table(report))
        progress(f"coverage: {len(report['faces'])} faces, {report['elapsed_s']:.1f} s; wrote "
                 + ", ".join(str(p) for p in paths))
    return report
