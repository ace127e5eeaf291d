"""Ground-truth clearance: exact minimum distance between the arm's collision geometry and the obstacles.

Used by tests, the console (the clearance line), the reproductions and the safety campaign — never by a
strategy (a real controller has only its sensors). Distances come from coal (bundled with pinocchio): the
URDF's collision primitives (boxes, cylinders and the forearm's convex prism) against the obstacles'
exact shapes. A negative distance is a penetration depth.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from whap_console.core.kinematics import KinematicState
from whap_console.core.obstacles import Obstacle


def obstacle_shape(obstacle: Obstacle):
    """The coal collision shape of ``obstacle`` (in its own frame)."""
    if obstacle.kind == "sphere":
        return coal.Sphere(obstacle.radius)
    if obstacle.kind == "cylinder":
        return coal.Cylinder(obstacle.radius, obstacle.length)
    return coal.Box(*[float(v) for v in obstacle.extents])  # box and plate: full extents


@dataclass
class ClearanceResult:
    """Distances at one configuration. ``L`` links with collision geometry, ``K`` obstacles.

    Attributes:
        links: the ``L`` link names.
        distance: ``(L, K)`` [m] minimum link↔obstacle distance (negative = penetration).
        point_on_link: ``(L, K, 3)`` closest point on the link [m], world frame.
        point_on_obstacle: ``(L, K, 3)`` closest point on the obstacle [m], world frame.
    """

    links: list[str]
    distance: np.ndarray
    point_on_link: np.ndarray
    point_on_obstacle: np.ndarray

    def minimum(self, links: list[str] | None = None) -> float:
        """Smallest distance [m] over ``links`` (all by default); ``inf`` without obstacles."""
        if self.distance.size == 0:
            return float("inf")
        rows = range(len(self.links)) if links is None else [self.links.index(l) for l in links if l in self.links]
        if not rows:
            return float("inf")
        return float(np.min(self.distance[list(rows)]))

    def nearest_pair(self) -> tuple[int, int] | None:
        if self.distance.size == 0:
            return None
        i, k = np.unravel_index(int(np.argmin(self.distance)), self.distance.shape)
        return int(i), int(k)


class ClearanceModel:
    """Exact clearance between a :class:`~whap_console.core.robot_model.RobotModel`'s links and obstacles.

    Owns its geometry data (placements are written there per call); the robot model is only read.
    """

    def __init__(self, robot):
        self.robot = robot
        self.geom_model = pin.buildGeomFromUrdf(robot.model, str(robot.urdf_path), pin.COLLISION,
                                                package_dirs=[str(robot.urdf_path.parent)])
        for go in self.geom_model.geometryObjects:
            g = go.geometry
            if isinstance(g, coal.BVHModelBase):
                g.buildConvexRepresentation(False)
                go.geometry = g.convex
        self.geom_data = pin.GeometryData(self.geom_model)
        self.geom_link = [robot.model.frames[go.parentFrame].name for go in self.geom_model.geometryObjects]
        self.links = list(dict.fromkeys(self.geom_link))
        self._link_row = np.array([self.links.index(l) for l in self.geom_link])
        self._link_row_list = [int(r) for r in self._link_row]
        # the geometries of one link are consecutive (pinocchio adds them link by link): per-link minima are then
        # one np.minimum.reduceat over the rows of (geometry, obstacle) distances
        rows = self._link_row
        self._link_slices = None
        if rows.size and np.all(np.diff(rows) >= 0) and np.array_equal(np.unique(rows), np.arange(len(self.links))):
            starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
            ends = np.r_[starts[1:], rows.size]
            self._link_starts = starts
            self._link_slices = [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]
        self._request = coal.DistanceRequest()
        self._request.enable_signed_distance = True
        self._geometries = [go.geometry for go in self.geom_model.geometryObjects]  # (boost copies per access)
        self._obstacles: list[Obstacle] = []
        self._shapes: list = []
        self._placements: list = []
        self._scene_model = self.geom_model
        self._scene_data = self.geom_data
        self._scene_results: list = []

    def set_obstacles(self, obstacles: list[Obstacle]) -> None:
        self._obstacles = list(obstacles)
        self._shapes = [obstacle_shape(o) for o in self._obstacles]
        self._placements = [coal.Transform3s(o.rotation_obstacle_to_world, o.position_in_world)
                            for o in self._obstacles]
        self._build_scene()

    def _build_scene(self) -> None:
        """The robot's geometry plus the obstacles (fixed to the universe) with one collision pair per robot
        geometry × obstacle, pair ``g · K + k``, so that :meth:`compute` runs every pair in pinocchio's C++ loop
        (``computeDistances``). Each pair's request is this model's own (signed distance, no cached GJK guess:
        the same call as ``coal.distance(geometry, placement, shape, placement, request, result)``, bit for bit,
        ``tests/test_clearance_fast.py``)."""
        scene = self.geom_model.copy()
        ng = self.geom_model.ngeoms
        for k, (o, shape) in enumerate(zip(self._obstacles, self._shapes, strict=True)):
            placement = pin.SE3(np.array(o.rotation_obstacle_to_world, dtype=float),
                                np.array(o.position_in_world, dtype=float))
            scene.addGeometryObject(pin.GeometryObject(f"__obstacle_{k}", 0, 0, placement, shape))
        nk = len(self._obstacles)
        for g in range(ng):
            for k in range(nk):
                scene.addCollisionPair(pin.CollisionPair(g, ng + k))
        data = pin.GeometryData(scene)
        with warnings.catch_warnings():  # coal 3 deprecates the flag, but pinocchio's requests still set it
            warnings.simplefilter("ignore", DeprecationWarning)
            for req in data.distanceRequests:
                req.enable_signed_distance = self._request.enable_signed_distance
                req.gjk_initial_guess = self._request.gjk_initial_guess
                req.enable_cached_gjk_guess = False
        self._scene_model = scene
        self._scene_data = data
        # element proxies of data.distanceResults, fetched once: they read the live entries that computeDistances
        # overwrites (indexing the vector anew costs ~0.8 µs per pair and step)
        self._scene_results = list(data.distanceResults)

    def _place(self, kin) -> None:
        """The collision geometry at ``kin`` (a :class:`~whap_console.core.kinematics.KinematicState` or a
        configuration ``(n,)``, whose state is computed here) into this model's own geometry data."""
        if kin is None:
            raise TypeError("a KinematicState or a configuration q is required (the robot model has no pose)")
        if not isinstance(kin, KinematicState):
            kin = self.robot.kinematics(kin)
        kin.update_geometry_placements(self.geom_model, self.geom_data)

    def compute(self, kin, points: str = "all") -> ClearanceResult:
        """Distances at the kinematic state ``kin`` (or at a configuration ``q`` ``(n,)``).

        Every robot geometry × obstacle pair in one ``pin.computeDistances`` call (C++), then per link and
        obstacle the smallest distance and its nearest points; the same numbers as :meth:`compute_reference`,
        the plain loop over ``coal.distance``, bit for bit.

        ``points``: ``"all"`` — the nearest points of every link × obstacle pair; ``"touching"`` — only those of
        the nearest pair and of the pairs at or below zero clearance (what the simulation's closest points and
        its protective stop read), the others stay 0 (a speed path: each point read costs a boost call)."""
        if kin is None:
            raise TypeError("a KinematicState or a configuration q is required (the robot model has no pose)")
        if not isinstance(kin, KinematicState):
            kin = self.robot.kinematics(kin)
        nl, nk = len(self.links), len(self._obstacles)
        if nk == 0:
            return ClearanceResult(self.links, np.full((nl, 0), np.inf), np.zeros((nl, 0, 3)), np.zeros((nl, 0, 3)))
        kin.update_geometry_placements(self._scene_model, self._scene_data)
        pin.computeDistances(self._scene_model, self._scene_data)
        results = self._scene_results
        if self._link_slices is not None:
            values = np.array([r.min_distance for r in results])
            smallest = values.min()
            if smallest == smallest:  # no NaN (NaN propagates into the minimum)
                return self._reduce(values.reshape(-1, nk), smallest, points)
        dist = np.full((nl, nk), np.inf)
        p_link = np.zeros((nl, nk, 3))
        p_obs = np.zeros((nl, nk, 3))
        values = [r.min_distance for r in results]
        best = [[-1] * nk for _ in range(nl)]
        mins = [[np.inf] * nk for _ in range(nl)]
        p = 0
        for row in self._link_row_list:
            mrow = mins[row]
            brow = best[row]
            for k in range(nk):
                d = values[p]
                if d < mrow[k]:
                    mrow[k] = d
                    brow[k] = p
                p += 1
        dist = np.array(mins)
        if points == "all":
            wanted = [(row, k) for row in range(nl) for k in range(nk)]
        else:
            i = int(dist.argmin())
            wanted = [divmod(i, nk)] + [(int(a), int(b)) for a, b in zip(*np.nonzero(dist <= 0.0), strict=True)]
        for row, k in wanted:
            p = best[row][k]
            if p >= 0:
                r = results[p]
                p_link[row, k] = r.getNearestPoint1()
                p_obs[row, k] = r.getNearestPoint2()
        return ClearanceResult(self.links, dist, p_link, p_obs)

    def _reduce(self, values: np.ndarray, smallest: float, points: str) -> ClearanceResult:
        """:meth:`compute`'s per-link reduction of the pair distances ``values`` ``(G, K)`` [m] (no NaN; ``smallest``
        their minimum) with numpy: the same minima as its loop (``np.minimum`` keeps the first of equal values, as
        the loop's strict ``<``) and, for the pairs whose points are read, the same geometry (the first that
        reaches the minimum)."""
        dist = np.minimum.reduceat(values, self._link_starts, axis=0)
        nl, nk = dist.shape
        p_link = np.zeros((nl, nk, 3))
        p_obs = np.zeros((nl, nk, 3))
        if points == "all":
            wanted = [(row, k) for row in range(nl) for k in range(nk)]
        else:
            wanted = [divmod(int(dist.argmin()), nk)]
            if smallest <= 0.0:
                wanted += [(int(a), int(b)) for a, b in zip(*np.nonzero(dist <= 0.0), strict=True)]
        results = self._scene_results
        slices = self._link_slices
        for row, k in wanted:
            start, end = slices[row]
            g = start if end - start == 1 else start + int(values[start:end, k].argmin())
            if values[g, k] < np.inf:  # the loop reads a pair only if some distance beat inf
                r = results[g * nk + k]
                p_link[row, k] = r.getNearestPoint1()
                p_obs[row, k] = r.getNearestPoint2()
        return ClearanceResult(self.links, dist, p_link, p_obs)

    def compute_reference(self, kin) -> ClearanceResult:
        """:meth:`compute` as a plain Python loop over ``coal.distance`` (the readable reference; tests)."""
        self._place(kin)
        nl, nk = len(self.links), len(self._obstacles)
        dist = np.full((nl, nk), np.inf)
        p_link = np.zeros((nl, nk, 3))
        p_obs = np.zeros((nl, nk, 3))
        res = coal.DistanceResult()
        for g, geometry in enumerate(self._geometries):
            m = self.geom_data.oMg[g]
            tf = coal.Transform3s(m.rotation, m.translation)
            row = self._link_row[g]
            for k, (shape, place) in enumerate(zip(self._shapes, self._placements, strict=False)):
                res.clear()
                d = coal.distance(geometry, tf, shape, place, self._request, res)
                if d < dist[row, k]:
                    dist[row, k] = d
                    p_link[row, k] = res.getNearestPoint1()
                    p_obs[row, k] = res.getNearestPoint2()
        return ClearanceResult(self.links, dist, p_link, p_obs)

    def _local_box(self, g: int) -> tuple[np.ndarray, np.ndarray]:
        """``(lo (3,), hi (3,))`` [m]: geometry object ``g``'s bounding box in its own frame (coal's local AABB)."""
        boxes = self.__dict__.setdefault("_boxes", {})
        if g not in boxes:
            geometry = self.geom_model.geometryObjects[g].geometry
            geometry.computeLocalAABB()
            aabb = geometry.aabb_local
            boxes[g] = (np.array(aabb.min_, dtype=float), np.array(aabb.max_, dtype=float))
        return boxes[g]

    def point_distances(self, points_in_world: np.ndarray, kin, links=None, below: float | None = None) -> np.ndarray:
        """``(P, L)`` [m]: signed distance from each world point to each link's collision geometry (coal;
        negative inside, approximate there for curved shapes), columns in the order of :attr:`links`.

        Args:
            points_in_world: ``(P, 3)`` [m].
            kin: the kinematic state (or a configuration ``(n,)``).
            links: only these link names' columns are computed (the others stay ``inf``); default all.
            below: [m] given, a point at least this far from a shape's bounding box (in the shape's frame) is not
                asked of coal for that shape: its value there is the distance to the box, a lower bound, itself
                ``≥ below``. Every value below ``below`` is exact (a caller that only asks "nearer than …?").
        """
        self._place(kin)
        pts = np.asarray(points_in_world, dtype=float).reshape(-1, 3)
        out = np.full((pts.shape[0], len(self.links)), np.inf)
        wanted = None if links is None else {self.links.index(name) for name in links}
        probe = coal.Sphere(1e-9)
        res = coal.DistanceResult()
        eye = np.eye(3)
        for g, go in enumerate(self.geom_model.geometryObjects):
            col = self._link_row[g]
            if wanted is not None and col not in wanted:
                continue
            m = self.geom_data.oMg[g]
            tf = coal.Transform3s(m.rotation, m.translation)
            ask = range(pts.shape[0])
            if below is not None:
                lo, hi = self._local_box(g)
                local = (pts - m.translation) @ m.rotation  # the shape's frame
                box = np.linalg.norm(np.maximum(np.maximum(lo - local, local - hi), 0.0), axis=1)
                far = box >= below
                out[far, col] = np.minimum(out[far, col], box[far])
                ask = np.flatnonzero(~far)
            for i in ask:
                p = pts[i]
                res.clear()
                d = coal.distance(go.geometry, tf, probe, coal.Transform3s(eye, p), self._request, res) + 1e-9
                if d < out[i, col]:
                    out[i, col] = d
        return out


    def surface_distances(self, points_in_world: np.ndarray, normals_in_world: np.ndarray, links: list[str],
                          kin=None, probe: float = 0.005) -> np.ndarray:
        """``(P,)`` [m]: how far point ``i`` lies from the surface of link ``links[i]``'s collision geometry, seen
        along its outward normal: ``min over the link's shapes of |d(p_i + probe·n_i) − probe|`` (coal's
        distance is exact outside a shape but only approximate inside curved ones, so the point is probed
        ``probe`` [m] outward). A point on a face with its normal pointing out reads ~0; a point off the
        surface, or deeper inside than ``probe``, or with its normal pointing into the link reads more.
        NaN for a link without collision geometry. Used to check that a skin's sensors lie on their links
        (:meth:`whap_console.core.sensor_skin.SensorSkin.check_on_surface`).

        Args:
            points_in_world: ``(P, 3)`` [m]; normals_in_world: ``(P, 3)`` unit vectors.
            links: ``P`` link names.
            kin: the kinematic state (or a configuration ``(n,)``) the points were computed at.
        """
        self._place(kin)
        pts = np.asarray(points_in_world, dtype=float).reshape(-1, 3) + \
            probe * np.asarray(normals_in_world, dtype=float).reshape(-1, 3)
        out = np.full(pts.shape[0], np.nan)
        probe_shape = coal.Sphere(1e-9)
        res = coal.DistanceResult()
        eye = np.eye(3)
        links = np.asarray(links)
        for g, go in enumerate(self.geom_model.geometryObjects):
            m = self.geom_data.oMg[g]
            tf = coal.Transform3s(m.rotation, m.translation)
            for i in np.flatnonzero(links == self.geom_link[g]):
                res.clear()
                d = coal.distance(go.geometry, tf, probe_shape, coal.Transform3s(eye, pts[i]), self._request, res)
                d = abs(d + 1e-9 - probe)
                if not d >= out[i]:  # NaN (first shape) or smaller
                    out[i] = d
        return out
