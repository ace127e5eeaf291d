"""Obstacles of the world: spheres, finite cylinders (pipes), boxes and flat plates.

An obstacle is a rigid primitive with a pose ``transform_obstacle_to_world`` (position ``[m]`` and rotation
matrix ``(3, 3)``) and its size. Local axes: a cylinder's axis is its local z; a plate is a thin box whose
local z is its thickness (normal) direction.

:class:`ObstacleArrays` packs a list of obstacles into flat arrays so that the sensor model and the
strategies can evaluate every sensor against every obstacle in one vectorised pass
(:func:`signed_distance_and_closest_point`; :func:`distance_details` is the same exact pass, component-major
``(K, 3, m)``, with the local-frame quantities the sensor model uses).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from whap_console.core.errors import ConfigError

KINDS = ("sphere", "cylinder", "box", "plate")
KIND_CODE = {k: i for i, k in enumerate(KINDS)}

_DEFAULT_SIZE = {
    "sphere": (0.05, 0.05, 0.05),
    "cylinder": (0.03, 0.03, 1.0),
    "box": (0.2, 0.2, 0.2),
    "plate": (1.0, 1.0, 0.005),
}


@dataclass
class Obstacle:
    """One obstacle.

    Attributes:
        kind: one of ``KINDS``.
        name: unique name in its scene.
        position_in_world: ``(3,)`` centre ``[m]``.
        rotation_obstacle_to_world: ``(3, 3)`` rotation matrix.
        radius: sphere / cylinder radius ``[m]`` (ignored for box, plate).
        length: cylinder length along local z ``[m]``.
        extents: box / plate full extents along local x, y, z ``[m]`` (plate: z is the thickness).
    """

    kind: str
    name: str = "obstacle"
    position_in_world: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation_obstacle_to_world: np.ndarray = field(default_factory=lambda: np.eye(3))
    radius: float = 0.03
    length: float = 1.0
    extents: np.ndarray = field(default_factory=lambda: np.array([0.2, 0.2, 0.2]))

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(None, f"obstacle '{self.name}'.type", f"unknown obstacle type '{self.kind}'",
                              " | ".join(KINDS))
        self.position_in_world = np.asarray(self.position_in_world, dtype=float).reshape(3)
        self.rotation_obstacle_to_world = np.asarray(self.rotation_obstacle_to_world, dtype=float).reshape(3, 3)
        self.extents = np.asarray(self.extents, dtype=float).reshape(3)
        self.radius = float(self.radius)
        self.length = float(self.length)
        for label, v in (("radius", self.radius), ("length", self.length)):
            if not np.isfinite(v) or v <= 0:
                raise ConfigError(None, f"obstacle '{self.name}'.{label}", f"must be a positive number, got {v}")
        if not np.all(np.isfinite(self.extents)) or np.any(self.extents <= 0):
            raise ConfigError(None, f"obstacle '{self.name}'.extents", "must be three positive numbers")
        if not np.all(np.isfinite(self.position_in_world)):
            raise ConfigError(None, f"obstacle '{self.name}'.position", "must be three finite numbers")

    # --- constructors -------------------------------------------------------------------------
    @staticmethod
    def sphere(name: str, position, radius: float) -> Obstacle:
        return Obstacle("sphere", name, np.asarray(position, float), np.eye(3), radius=radius)

    @staticmethod
    def cylinder(name: str, position, axis_in_world, radius: float, length: float) -> Obstacle:
        """A finite cylinder (pipe) whose axis points along ``axis_in_world``."""
        return Obstacle("cylinder", name, np.asarray(position, float), rotation_with_z_along(axis_in_world),
                        radius=radius, length=length)

    @staticmethod
    def box(name: str, position, extents, rotation=None) -> Obstacle:
        return Obstacle("box", name, np.asarray(position, float),
                        np.eye(3) if rotation is None else rotation, extents=np.asarray(extents, float))

    @staticmethod
    def plate(name: str, position, normal_in_world, width: float = 1.0, height: float = 1.0,
              thickness: float = 0.005) -> Obstacle:
        """A flat plate whose face normal is ``normal_in_world``."""
        return Obstacle("plate", name, np.asarray(position, float), rotation_with_z_along(normal_in_world),
                        extents=np.array([width, height, thickness]))

    def copy(self, **changes) -> Obstacle:
        out = replace(self, **changes)
        out.position_in_world = np.array(out.position_in_world, dtype=float)
        out.rotation_obstacle_to_world = np.array(out.rotation_obstacle_to_world, dtype=float)
        out.extents = np.array(out.extents, dtype=float)
        return out

    def half_sizes(self) -> np.ndarray:
        """``(3,)`` the shape parameters used by the distance code (see :class:`ObstacleArrays`)."""
        if self.kind == "sphere":
            return np.array([self.radius, 0.0, 0.0])
        if self.kind == "cylinder":
            return np.array([self.radius, 0.5 * self.length, 0.0])
        return 0.5 * self.extents


def rotation_with_z_along(axis) -> np.ndarray:
    """``(3, 3)`` a rotation whose third column is the unit vector along ``axis``."""
    z = np.asarray(axis, dtype=float).reshape(3)
    n = np.linalg.norm(z)
    if not np.isfinite(n) or n < 1e-12:
        raise ConfigError(None, "axis", "must be a non-zero 3-vector")
    z = z / n
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = helper - z * (helper @ z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


@dataclass
class ObstacleArrays:
    """A list of obstacles packed for vectorised evaluation.

    Attributes:
        kind_code: ``(K,)`` index into ``KINDS``.
        position_in_world: ``(K, 3)`` [m].
        rotation_obstacle_to_world: ``(K, 3, 3)``.
        half_sizes: ``(K, 3)`` sphere ``(r, 0, 0)``, cylinder ``(r, L/2, 0)``, box/plate half extents [m].

    ``position_in_world`` and ``rotation_obstacle_to_world`` may be updated in place (moving obstacles).
    ``kind_code`` and ``half_sizes`` are stored read-only: arrays derived from them are cached
    (:meth:`derived`); assign a new array (or re-pack) to change them.
    """

    kind_code: np.ndarray
    position_in_world: np.ndarray
    rotation_obstacle_to_world: np.ndarray
    half_sizes: np.ndarray

    def __setattr__(self, name, value):
        if name == "kind_code":
            value = np.array(value, dtype=np.intp).reshape(-1)
            value.setflags(write=False)
        elif name == "half_sizes":
            value = np.array(value, dtype=float).reshape(-1, 3)
            value.setflags(write=False)
        object.__setattr__(self, name, value)
        if name in ("kind_code", "half_sizes"):
            self.__dict__["_derived"] = {}

    @property
    def count(self) -> int:
        return int(self.kind_code.shape[0])

    def derived(self, key: str, build):
        """``build(self)``, cached until ``kind_code`` or ``half_sizes`` is reassigned (shape data only)."""
        cache = self.__dict__.setdefault("_derived", {})
        try:
            return cache[key]
        except KeyError:
            value = cache[key] = build(self)
            return value

    @staticmethod
    def pack(obstacles: list[Obstacle]) -> ObstacleArrays:
        k = len(obstacles)
        if k == 0:
            return ObstacleArrays(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)))
        return ObstacleArrays(
            np.array([KIND_CODE[o.kind] for o in obstacles], dtype=int),
            np.array([o.position_in_world for o in obstacles]),
            np.array([o.rotation_obstacle_to_world for o in obstacles]),
            np.array([o.half_sizes() for o in obstacles]),
        )


# --- exact distance: one formula for every kind --------------------------------------------------------
#
# Every primitive is written as a partition of its local axes into "groups"; the signed distance is
#   q_g = |p_g| - H_g  (norm of the point's coordinates in group g minus that group's half size),
#   d   = |max(q, 0)| + min(max_g q_g, 0),
# and the closest surface point scales each group with q_g > 0 onto its boundary (for a point inside, the
# group of the largest q_g, i.e. the nearest face); |d| is then |closest - point|. Box/plate: groups
# {x},{y},{z} -> the clamp formula; cylinder: {x,y} (radial, H = r), {z} (axial, H = L/2); sphere: {x,y,z}
# (H = r). Unused groups get H = +inf-like so they never count.

_BIG = 1e30
#: ``(4, 3)`` group of each local axis, by kind code (sphere, cylinder, box, plate).
AXIS_GROUP = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 2], [0, 1, 2]], dtype=np.intp)
_GROUP_MATRIX = (AXIS_GROUP[:, :, None] == np.arange(3)[None, None, :]).astype(float)  # (4, axis, group)
_UNUSED_GROUP = np.array([[False, True, True], [False, False, True], [False, False, False],
                          [False, False, False]])
_FIRST_AXIS_OF_GROUP = np.array([[0, 0, 0], [0, 2, 0], [0, 1, 2], [0, 1, 2]], dtype=np.intp)
_ONES_ROW = np.ones((1, 3))


class DistanceDetails:
    """Everything the distance pass computes, component-major: ``(K, 3, m)`` = (obstacle, local axis,
    point) for vectors and ``(K, m)`` for scalars (``K`` obstacles, ``m`` points).

    Attributes:
        distance: ``(K, m)`` signed distance [m], negative inside.
        distance_sq: ``(K, m)`` its square [m²].
        point_in_obstacle: ``(K, 3, m)`` the query point in each obstacle's local frame [m].
        closest_in_obstacle: ``(K, 3, m)`` the closest surface point in the local frame [m].
        offset_in_obstacle: ``(K, 3, m)`` ``closest − point`` in the local frame [m] (length ``|distance|``).
        offset_sq: ``(K, 3, m)`` its squared components [m²].
        axis_group: ``(K, 3)`` ``AXIS_GROUP`` row of each obstacle.
        rotation_obstacle_to_world: ``(K, 3, 3)``; position_in_world: ``(K, 3)`` [m].
        rotation_flat_t: ``(3K, 3)`` the transposed rotations stacked (world → local of all obstacles in one
            product: ``(rotation_flat_t @ v.T).reshape(K, 3, m)``).
        inside: ``(K, m)`` True where the point is inside or exactly on the obstacle (``distance <= 0``);
            any_inside: whether any is.
        face_group: ``(K, m)`` the axis group of the face the closest point lies on (box/plate: the
            face-normal axis; cylinder: 0 = side, 1 = cap; sphere: 0) — computed on first access.
        closest_in_world: ``(K, 3, m)`` the closest surface point in the world [m] — on first access.
    """

    __slots__ = ("distance", "distance_sq", "point_in_obstacle", "closest_in_obstacle", "offset_in_obstacle",
                 "offset_sq", "axis_group", "rotation_obstacle_to_world", "position_in_world", "rotation_flat_t",
                 "inside", "any_inside", "_excess", "_face_group", "_closest_in_world")

    def __init__(self, distance, distance_sq, point_in_obstacle, closest_in_obstacle, offset_in_obstacle,
                 offset_sq, axis_group, rotation_obstacle_to_world, position_in_world, group_norm_and_half,
                 rotation_flat_t, inside, any_inside):
        self.distance = distance
        self.distance_sq = distance_sq
        self.point_in_obstacle = point_in_obstacle
        self.closest_in_obstacle = closest_in_obstacle
        self.offset_in_obstacle = offset_in_obstacle
        self.offset_sq = offset_sq
        self.axis_group = axis_group
        self.rotation_obstacle_to_world = rotation_obstacle_to_world
        self.position_in_world = position_in_world
        self.rotation_flat_t = rotation_flat_t  # (3K, 3): the R^T stacked, for (3K,3) @ (3,m) rotations
        self.inside = inside
        self.any_inside = any_inside
        self._excess = group_norm_and_half  # (|p_g| (K,3,m), H_g (K,3,1)): q_g = |p_g| - H_g
        self._face_group = None
        self._closest_in_world = None

    @property
    def face_group(self) -> np.ndarray:
        if self._face_group is None:
            norm_g, half = self._excess
            self._face_group = (norm_g - half).argmax(axis=1)
        return self._face_group

    @property
    def closest_in_world(self) -> np.ndarray:
        if self._closest_in_world is None:
            self._closest_in_world = (self.rotation_obstacle_to_world @ self.closest_in_obstacle
                                      + self.position_in_world[:, :, None])
        return self._closest_in_world


def _distance_groups(obstacles: ObstacleArrays):
    """Per-obstacle constants of the group formula: group matrix ``(K, 3 axes, 3 groups)``, its transpose,
    half size per group ``(K, 3, 1)`` [m] (unused groups: huge), ``AXIS_GROUP`` rows ``(K, 3)``."""
    kc = obstacles.kind_code
    gm = _GROUP_MATRIX[kc]
    half = np.where(_UNUSED_GROUP[kc], _BIG, obstacles.half_sizes)[:, :, None]
    return gm, np.ascontiguousarray(gm.transpose(0, 2, 1)), half, AXIS_GROUP[kc]


def distance_details(points_in_world: np.ndarray, obstacles: ObstacleArrays) -> DistanceDetails:
    """The exact distance pass behind :func:`signed_distance_and_closest_point`, with the local-frame
    quantities a sensor model needs.

    Args:
        points_in_world: ``(m, 3)`` [m].
        obstacles: ``K`` packed obstacles.

    Returns:
        :class:`DistanceDetails`, component-major ``(K, 3, m)``.

    Fully vectorised: a fixed number of numpy operations, whatever the kinds (no Python loop).

    The last result is memoised on ``obstacles``: a second call with bit-identical points and obstacle poses
    (the simulation's sensor model, then its ground truth, in one step) returns the same object. Treat the
    result's arrays as read-only.
    """
    points_in_world = np.asarray(points_in_world, dtype=float)
    key = (points_in_world.shape, points_in_world.tobytes(), obstacles.position_in_world.tobytes(),
           obstacles.rotation_obstacle_to_world.tobytes(), id(obstacles.kind_code), id(obstacles.half_sizes))
    memo = obstacles.__dict__.get("_last_details")
    if memo is not None and memo[0] == key:
        return memo[1]
    det = _distance_details(points_in_world, obstacles)
    obstacles.__dict__["_last_details"] = (key, det, obstacles.kind_code, obstacles.half_sizes)
    return det


def _distance_details(points_in_world: np.ndarray, obstacles: ObstacleArrays) -> DistanceDetails:
    m = points_in_world.shape[0]
    k = obstacles.count
    if k == 0:
        z3, z = np.zeros((0, 3, m)), np.zeros((0, m))
        return DistanceDetails(z, z.copy(), z3, z3.copy(), z3.copy(), z3.copy(), np.zeros((0, 3), np.intp),
                               np.zeros((0, 3, 3)), np.zeros((0, 3)), (z3.copy(), np.zeros((0, 3, 1))),
                               np.zeros((0, 3)), np.zeros((0, m), bool), False)
    kc = obstacles.kind_code
    rot = obstacles.rotation_obstacle_to_world  # (K,3,3)
    pos = obstacles.position_in_world  # (K,3)
    group_matrix, group_matrix_t, half, axis_group = obstacles.derived("distance_groups", _distance_groups)
    rot_t = rot.transpose(0, 2, 1)
    rot_flat_t = rot_t.reshape(3 * k, 3)  # the R^T stacked: (3K, 3)
    # (K,3,m) = R^T (p - c), as one (3K, 3) @ (3, m) product
    local = (rot_flat_t @ points_in_world.T).reshape(k, 3, m) - rot_t @ pos[:, :, None]
    norm_g = np.sqrt(group_matrix_t @ (local * local))  # (K,3 groups,m) norm of each group's coordinates
    scale_g = half / np.maximum(norm_g, half)  # H/|p_g| where the group is outside its boundary, else 1
    closest = local * (group_matrix @ scale_g)
    offset = closest - local
    offset_sq = offset * offset
    dist_sq = (_ONES_ROW @ offset_sq)[:, 0, :]  # (K,m): |c - p|²
    # outside, some group is moved onto its boundary (|c - p| > 0); inside or on the surface nothing moved
    any_inside = bool(dist_sq.min() == 0.0)
    if any_inside:
        inside = dist_sq == 0.0
        q = norm_g - half  # q_g; the largest is the nearest face of an inside point
        face = (np.arange(3)[None, :, None] == q.argmax(axis=1)[:, None, :]) & inside[:, None, :]
        scale_g = np.where(face, half / np.maximum(norm_g, 1e-12), scale_g)
        closest = local * (group_matrix @ scale_g)
        # a point inside at the exact centre of its nearest group (sphere centre, cylinder axis, box
        # mid-plane): every direction in that group is nearest; take the group's first axis, + side.
        degenerate = face & (norm_g <= 1e-12)
        if degenerate.any():
            kk, gg, mm = np.nonzero(degenerate)
            ax = _FIRST_AXIS_OF_GROUP[kc[kk], gg]
            closest[kk, :, mm] = np.where(group_matrix[kk, :, gg] > 0, 0.0, local[kk, :, mm])
            closest[kk, ax, mm] = half[kk, gg, 0]
        offset = closest - local
        offset_sq = offset * offset
        dist_sq = (_ONES_ROW @ offset_sq)[:, 0, :]  # inside too: |c - p|² = d²
        dist = np.where(inside, -np.sqrt(dist_sq), np.sqrt(dist_sq))
    else:
        inside = np.zeros(dist_sq.shape, dtype=bool)
        dist = np.sqrt(dist_sq)
    return DistanceDetails(dist, dist_sq, local, closest, offset, offset_sq, axis_group, rot, pos,
                           (norm_g, half), rot_flat_t, inside, any_inside)


def signed_distance_and_closest_point(points_in_world: np.ndarray, obstacles: ObstacleArrays):
    """Exact signed distance from each point to each obstacle's surface, and the closest surface point.

    Args:
        points_in_world: ``(m, 3)`` [m].
        obstacles: ``K`` packed obstacles.

    Returns:
        distance: ``(m, K)`` [m], negative inside the obstacle.
        closest_in_world: ``(m, K, 3)`` [m] the closest point on the obstacle's surface (for a point inside,
        the nearest surface point).

    Sphere: ``|p| - r``; finite cylinder (axis z): with radial ``ρ`` and axial ``|z|``,
    ``sqrt(max(ρ-r,0)² + max(|z|-L/2,0)²)`` outside, ``max(ρ-r, |z|-L/2)`` inside; box: the usual clamp
    formula. All kinds go through one vectorised formula (see :func:`distance_details`).
    """
    det = distance_details(points_in_world, obstacles)
    return (np.ascontiguousarray(det.distance.T),
            np.ascontiguousarray(det.closest_in_world.transpose(2, 0, 1)))
