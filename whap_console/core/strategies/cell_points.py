"""Cell points: the approach of each sensor's whole cell limited, not only of its centre — beyond the paper.

Why: Eq. 15–16 give each sensor one row, the velocity of its *centre* along its normal, and Eq. 14 stops that
motion at ``d_min``. A rigid face also rotates: a point ``r`` off the sensor's centre moves along the normal at
``a · (v + ω × (p + r))``, and a rotation about the sensor (``ω × r``) sweeps a face point 40–70 mm off its
axis into the obstacle the sensor reads while the sensor's own row is at rest. Traced in issue 15's console
campaign (fusion estimate, optimised layout, seed 0): 17 of the 179 in-envelope contacts on sensed faces were
of this kind — the estimate at contact 0–29 mm (at or below ``d_min``), the contact point 21–68 mm off the
sensor that read it (e.g. index 161: the 60 mm pipe at ``L3_front_s3``, 41 mm off its axis, estimate 0 mm,
driven in by the random operator in the tool frame).

**The points**: each sensor's *cell* — the points of its face's region on the link's real surface
(:func:`~whap_console.core.skin_faces.face_region`, sampled at :data:`GRID`) whose nearest sensor of the face it
is — reduced to the corners of its convex hull (:func:`_corners`; a polygon that holds the cell to within
:data:`SIMPLIFY` and the sampling pitch). The normal velocity of a rigid plane is affine in the point, so its
largest value over the cell is at one of these corners.

**Their rows** (Eq. 15–16 at the corner, :func:`~whap_console.core.sensor_jacobian.sensor_rows_in_link`): the
corner's velocity along its sensor's normal, with its sensor's reading, ``c_max`` and ``c_min`` (so its
sensor's distance estimate — the fused one under ``estimate = "fusion"``). They join the filter's rows for
every trusted sensor nearer than ``d_max``: the whole cell slows from ``d_max`` and stops at ``d_min`` as its
centre does. With a single joint moving the face (the paper's Fig. 6: the waist), a corner's Eq. 14 term
``K_ii e_ic / J_ij`` equals its sensor's, so Fig. 6 is unchanged; the paper's literal form (one row per
sensor) stays as strategy ``whap`` and ``whap_hold_no_cells``.

Conservative, not exact: the corner is given the distance its sensor reads, though it may be farther from the
obstacle (a ball on the sensor's axis): tilting the face toward an obstacle near ``d_min`` stops, also where
the tilt would have cleared it. It only ever removes motion (Eq. 14 never repels).
"""

from __future__ import annotations

import numpy as np

from whap_console.core.sensor_jacobian import point_rows, sensor_rows_in_link

GRID = 0.005  #: [m] sampling pitch of the face regions the cells are cut from
SIMPLIFY = 0.0015  #: [m] a hull vertex this close to the chord of its two neighbours is dropped (8 a cell on average)


def _corners(cell: np.ndarray, simplify: float) -> np.ndarray:
    """``(k, 2)`` the vertices of the convex hull of the points ``cell`` ``(Q, 2)`` [m], less those within
    ``simplify`` of the chord of their neighbours (the grid's staircase along a slanted side): the polygon
    still holds every point of ``cell`` to within ``simplify``."""
    if cell.shape[0] < 3:
        return cell
    from scipy.spatial import ConvexHull, QhullError

    try:
        v = [p for p in cell[ConvexHull(cell).vertices]]
    except QhullError:  # collinear points: their two extremes
        d = cell - cell.mean(axis=0)
        axis = np.linalg.svd(d, full_matrices=False)[2][0]
        t = d @ axis
        return cell[[int(t.argmin()), int(t.argmax())]]
    changed = True
    while changed and len(v) > 3:
        changed = False
        for i in range(len(v)):
            a, b, p = v[i - 1], v[(i + 1) % len(v)], v[i]
            ab, ap = b - a, p - a
            if abs(ab[0] * ap[1] - ab[1] * ap[0]) <= simplify * float(np.hypot(*ab)):
                v.pop(i)
                changed = True
                break
    return np.array(v)

_CACHE: dict = {}


class CellPoints:
    """Each sensor's cell corners, in their link frames (rigid, so pose-independent); built once per skin.

    Attributes:
        owner: ``(P,)`` skin index of each point's sensor.
        position_in_link, normal_in_link: ``(P, 3)`` the corners [m] and their sensors' normals.
        rows_by_point: ``(P, 6)`` their Eq. 16 ``J_cl`` rows.
        of_sensor: ``(m, w)`` point indices per sensor, padded with ``-1``.
    """

    def __init__(self, skin, robot, clearance_model=None, grid: float = GRID, simplify: float = SIMPLIFY):
        from whap_console.core.skin_faces import face_region, find_faces

        kin = robot.kinematics(robot.home)
        pos, nrm = skin.world_poses(kin)
        owner, points = [], []
        for face in find_faces(skin, pos, nrm):
            uv, _, on_face, _ = face_region(face, grid, clearance_model, kin)
            uv = uv[on_face]
            if uv.shape[0] == 0:
                continue
            d = np.linalg.norm(uv[:, None, :] - face.sensor_uv[None, :, :], axis=-1)  # (Q, k)
            nearest = d.argmin(axis=1)
            for k, s in enumerate(face.sensors):
                cell = uv[nearest == k]
                if cell.shape[0] == 0:
                    continue
                kept = _corners(cell, simplify)
                world = face.to_world(kept)
                rot, trans = kin.rotation_translation(skin.link_names[s])
                owner += [int(s)] * len(kept)
                points.append((world - trans) @ rot)  # world → link frame
        self.owner = np.array(owner, dtype=np.intp)
        self.count = int(self.owner.size)
        self.position_in_link = np.vstack(points) if points else np.zeros((0, 3))
        self.normal_in_link = np.asarray(skin.normal_in_link, float)[self.owner]
        self.rows_by_point = sensor_rows_in_link(self.position_in_link, self.normal_in_link)
        self.link_names = tuple(skin.link_names[s] for s in self.owner)
        self._links = tuple(dict.fromkeys(self.link_names))
        self._link_of = np.array([self._links.index(l) for l in self.link_names], dtype=np.intp)
        width = max([int(np.sum(self.owner == s)) for s in range(skin.count)] + [1])
        self.of_sensor = np.full((skin.count, width), -1, dtype=np.intp)
        for s in range(skin.count):
            idx = np.flatnonzero(self.owner == s)
            self.of_sensor[s, :idx.size] = idx

    @classmethod
    def cached(cls, skin, robot, clearance_model=None) -> CellPoints:
        """One per (robot, skin geometry) in this process (the face regions take a second or two)."""
        from whap_console.core import clearance, disk_cache, skin_faces

        def build():
            return cls(skin, robot, clearance.ClearanceModel(robot) if clearance_model is None else clearance_model)

        # across processes too (core/disk_cache.py) for this class: the face regions take seconds
        return disk_cache.per_skin(_CACHE, "cell_points", skin, robot, (), (__file__, skin_faces.__file__,
                                   clearance.__file__), build, disk=cls is CellPoints)

    def points_of(self, sensors: np.ndarray) -> np.ndarray:
        """``(k,)`` the cell points of the skin indices ``sensors``, sensor by sensor."""
        p = self.of_sensor[np.asarray(sensors, dtype=np.intp)].ravel()
        return p[p >= 0]

    def rows(self, kin, points: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``(len(points), n)`` Eq. 15–16 rows of the cell points ``points``: each corner's velocity along its
        sensor's normal per joint velocity [m/s per rad/s] (into ``out`` if given)."""
        return point_rows(kin, self.rows_by_point, self._links, self._link_of, points, out)
