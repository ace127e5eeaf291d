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

**Its distance** is a lower bound from the readings of the :data:`K_SENSORS` nearest sensors of the point's own
face, through the sensor model's off-axis response (the paper's bench calibration, §3 Fig. 3, extended to the
edge geometry; computed once per skin): the calibration object — the 60 mm pipe, :data:`PIPE_LENGTH` long, its
axis along the edge — is placed with its nearest surface at distance ``d`` from the edge point, in directions
``cos φ u + sin φ n`` (``φ`` in :data:`ELEVATIONS_DEG`: level with the face to 30° over it); ``R_s(d)`` is the
*highest* (farthest-looking) reading sensor ``s`` gives over those placements at any distance up to ``d`` (a
non-decreasing envelope). A reading ``c_s`` then proves ``d ≥ min{d : R_s(d) ≥ c_s}`` (the grid point below it).
A reading within 5σ of ``v_far`` (``noise_rms``; at 3σ one of 49 sensors crosses it in 6 % of the periods)
says nothing (as the paper's sensor says nothing beyond ``d_max``); a sensor that sees nothing proves the pipe
farther than where its envelope drops 5σ below ``v_far``,
and a sensor whose envelope stays within 5σ of ``v_far`` closer than ``d_min`` is not used for that point. The
edge point's estimate is the largest of these bounds when at least one of its sensors sees something, else
``d_far``.

**The witness veto** (one obstacle per neighbourhood, as :mod:`~whap_console.core.fusion` assumes): a pipe *over*
the face near its edge reads at the edge sensor like one beside the edge, but it also reaches the edge sensor's
inward neighbour (the witness, at least :data:`WITNESS_STEP` further along ``−u``) about as well — a pipe beside
the edge leaves the witness far weaker (traced: witness/edge signal ``v_far − c`` 0.15–0.32 beside the upper
arm's elbow end, 0.38–1.0 with the pipe over the forearm's face). Where the witness's signal is at least
:data:`VETO_RATIO` of the edge sensor's, the obstacle is over the face — the real sensors' rows of Eq. 14 hold it,
and motion of the edge along the face (sliding) stays free — and the edge point gets ``d_far``.

**Its row in the filter**: the estimate becomes a reading of Eq. 9 with a unit span (``c = (d̂ − d_min)/(d_max −
d_min)``, ``c_max = 1``, ``c_min = 0``) appended to the real sensors' rows of Eq. 14: the edge point slows from
``d_max`` and stops at ``d_min`` when its own motion across the edge approaches, exactly as a real sensor does.
Only edge points whose estimate is below ``d_max`` get a row (a handful, near an obstacle).

What it is not: conservative for other obstacle shapes than the calibration pipe (a thin rod or a small ball is
seen later, as by the paper's sensors), nor under noise larger than 5σ; and where a sensor's envelope stays within
5σ of ``v_far`` closer than ``d_min`` (an edge point too far from every sensor) it cannot stop the point in time
— :attr:`EdgePointGuard.blind_distance` lists that per point. The witness veto trusts one obstacle per
neighbourhood: a second obstacle beside the edge while one lies over the face is hidden by it; a face edge whose
sensors have no inward neighbour (a single row across ``u``) cannot be vetoed, and an obstacle over the face near
such an edge slows the edge's motion along the face too.
"""

from __future__ import annotations

import math

import numpy as np

from whap_console.core.constants import D_MIN, PIPE_RADIUS
from whap_console.core.obstacles import KIND_CODE, Obstacle, ObstacleArrays
from whap_console.core.sensor_jacobian import sensor_rows_in_link
from whap_console.core.skin_faces import EdgePoints

K_SENSORS = 2  #: real sensors per edge point (the nearest of the face it bounds)
MAX_SENSOR_DISTANCE = 0.10  #: [m] ... within this distance of the point
ELEVATIONS_DEG = (0.0, 15.0, 30.0)  #: φ: the pipe's direction from the edge point, from ``u`` toward ``n``
PIPE_LENGTH = 0.4  #: [m] the calibration pipe's length (shorter shields less: the scenes' pipes are 0.4 m)
GRID_STEP = 0.0025  #: [m] distance grid of the envelopes
GRID_END = 0.20  #: [m]
NOISE_SIGMAS = 5.0  #: a reading within this many noise σ of v_far says nothing (3σ: 6 % of steps saw noise somewhere)
WATCHED_COS = math.cos(math.radians(30.0))  #: an edge whose ``u`` is within 30° of a real sensor's normal ...
WATCHED_DISTANCE = 0.15  #: [m] ... within this distance is watched by that sensor (a convex edge of two faces)
WITNESS_STEP = 0.02  #: [m] the witness lies at least this far inward (along −u) of the edge sensor
VETO_RATIO = 0.35  #: the witness's signal ``v_far − c`` at least this share of the edge sensor's: over the face

_CACHE: dict = {}


def _placements(p: np.ndarray, u: np.ndarray, n: np.ndarray, distances: np.ndarray) -> ObstacleArrays:
    """The calibration pipe beside the edge at every distance of ``distances`` ``(D,)`` [m] and elevation of
    :data:`ELEVATIONS_DEG`, its axis along the edge (``t = n × u``), packed ``(len(ELEVATIONS_DEG) · D)``."""
    t = np.cross(n, u)
    template = Obstacle.cylinder("edge_cal", p, t, PIPE_RADIUS, PIPE_LENGTH)
    phi = np.radians(np.asarray(ELEVATIONS_DEG))
    w = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * n  # (E, 3)
    pos = (p + (distances[None, :, None] + PIPE_RADIUS) * w[:, None, :]).reshape(-1, 3)
    k = pos.shape[0]
    return ObstacleArrays(np.full(k, KIND_CODE["cylinder"], dtype=int), pos,
                          np.repeat(template.rotation_obstacle_to_world[None], k, axis=0),
                          np.repeat(template.half_sizes()[None], k, axis=0))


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

    def __init__(self, skin, robot, sensor_model, noise_rms: float, clearance_model=None, d_min: float = D_MIN):
        from whap_console.core.skin_faces import face_edge_points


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
        for g in range(P):  # the nearest sensor of the point's own face, and its inward neighbour
            own = np.asarray(self.points.face_sensors[g], dtype=int)
            d = np.linalg.norm(skin.position_in_link[own] - self.points.position_in_link[g], axis=1)
            s1 = own[int(np.argmin(d))]
            self.edge_sensor[g] = s1
            rel = skin.position_in_link[own] - skin.position_in_link[s1]
            inward = rel @ self.points.outward_in_link[g] <= -WITNESS_STEP
            if inward.any():
                cand = own[inward]
                self.witness[g] = cand[int(np.argmin(np.linalg.norm(rel[inward], axis=1)))]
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
        self.v_far = v_far
        self.margin = margin
        self._has = self.sensors >= 0
        self._idx = np.where(self._has, self.sensors, 0)
        self.rows_by_point = sensor_rows_in_link(self.points.position_in_link, self.points.outward_in_link)
        self._links = list(dict.fromkeys(self.points.link_names))
        self._link_of = np.array([self._links.index(l) for l in self.points.link_names], dtype=int)

    @classmethod
    def cached(cls, skin, robot, sensor_model, noise_rms: float, clearance_model=None,
               d_min: float = D_MIN) -> EdgePointGuard:
        """One guard per (skin, robot, sensor model, noise) in this process (construction takes ~1–2 s)."""
        desc = sensor_model.describe() if hasattr(sensor_model, "describe") else repr(sensor_model)
        key = (str(robot.urdf_path), skin.position_in_link.tobytes(), skin.normal_in_link.tobytes(),
               tuple(skin.link_names), repr(desc), float(noise_rms), float(d_min))
        guard = _CACHE.get(key)
        if guard is None:
            if clearance_model is None:
                from whap_console.core.clearance import ClearanceModel

                clearance_model = ClearanceModel(robot)
            guard = _CACHE[key] = cls(skin, robot, sensor_model, noise_rms, clearance_model, d_min)
        return guard

    @property
    def count(self) -> int:
        return self.points.count

    def estimate(self, readings: np.ndarray, valid: np.ndarray | None, d_far: float) -> np.ndarray:
        """``(P,)`` [m] each edge point's conservative distance from the readings ``(m,)`` [V] (module docstring);
        ``d_far`` where none of its sensors sees anything. Invalid sensors are ignored."""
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

    def rows(self, kin, points: np.ndarray) -> np.ndarray:
        """``(len(points), n)`` Eq. 15–16 rows of the edge points ``points``: each point's velocity across its
        edge (along ``u``) per joint velocity [m/s per rad/s]."""
        out = np.empty((points.size, kin.robot.n))
        links = self._link_of[points]
        for li in np.unique(links):
            sel = links == li
            out[sel] = self.rows_by_point[points[sel]] @ kin.link_jacobian_local(self._links[li])
        return out
