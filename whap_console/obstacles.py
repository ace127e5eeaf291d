"""Obstacles of the world: spheres, finite cylinders (pipes), boxes and flat plates.

An obstacle is a rigid primitive with a pose ``transform_obstacle_to_world`` (position ``[m]`` and rotation
matrix ``(3, 3)``) and its size. Local axes: a cylinder's axis is its local z; a plate is a thin box whose
local z is its thickness (normal) direction.

:class:`ObstacleArrays` packs a list of obstacles into flat arrays so that the sensor model and the
strategies can evaluate every sensor against every obstacle in one vectorised pass
(:func:`signed_distance_and_closest_point`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .errors import ConfigError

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
    def sphere(name: str, position, radius: float) -> "Obstacle":
        return Obstacle("sphere", name, np.asarray(position, float), np.eye(3), radius=radius)

    @staticmethod
    def cylinder(name: str, position, axis_in_world, radius: float, length: float) -> "Obstacle":
        """A finite cylinder (pipe) whose axis points along ``axis_in_world``."""
        return Obstacle("cylinder", name, np.asarray(position, float), rotation_with_z_along(axis_in_world),
                        radius=radius, length=length)

    @staticmethod
    def box(name: str, position, extents, rotation=None) -> "Obstacle":
        return Obstacle("box", name, np.asarray(position, float),
                        np.eye(3) if rotation is None else rotation, extents=np.asarray(extents, float))

    @staticmethod
    def plate(name: str, position, normal_in_world, width: float = 1.0, height: float = 1.0,
              thickness: float = 0.005) -> "Obstacle":
        """A flat plate whose face normal is ``normal_in_world``."""
        return Obstacle("plate", name, np.asarray(position, float), rotation_with_z_along(normal_in_world),
                        extents=np.array([width, height, thickness]))

    def copy(self, **changes) -> "Obstacle":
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
    """

    kind_code: np.ndarray
    position_in_world: np.ndarray
    rotation_obstacle_to_world: np.ndarray
    half_sizes: np.ndarray

    @property
    def count(self) -> int:
        return int(self.kind_code.shape[0])

    @staticmethod
    def pack(obstacles: list[Obstacle]) -> "ObstacleArrays":
        k = len(obstacles)
        if k == 0:
            return ObstacleArrays(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)))
        return ObstacleArrays(
            np.array([KIND_CODE[o.kind] for o in obstacles], dtype=int),
            np.array([o.position_in_world for o in obstacles]),
            np.array([o.rotation_obstacle_to_world for o in obstacles]),
            np.array([o.half_sizes() for o in obstacles]),
        )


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
    ``sqrt(max(ρ-r,0)² + max(|z|-L/2,0)²)`` outside; box: the usual clamp formula.
    """
    m = points_in_world.shape[0]
    k = obstacles.count
    if k == 0:
        return np.zeros((m, 0)), np.zeros((m, 0, 3))
    rot = obstacles.rotation_obstacle_to_world  # (K,3,3)
    rel = points_in_world[:, None, :] - obstacles.position_in_world[None, :, :]  # (m,K,3)
    local = np.einsum("kji,mkj->mki", rot, rel)  # R^T (p - c)
    h = obstacles.half_sizes[None, :, :]  # (1,K,3)
    code = obstacles.kind_code[None, :]

    closest_local = np.empty_like(local)
    dist = np.empty(local.shape[:2])

    # boxes and plates: clamp
    is_box = (code == KIND_CODE["box"]) | (code == KIND_CODE["plate"])
    if np.any(is_box):
        q = np.abs(local) - h
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(np.max(q, axis=-1), 0.0)
        d_box = outside + inside
        cp = np.clip(local, -h, h)
        # a point inside: project to the nearest face
        ins = np.all(q <= 0, axis=-1)
        if np.any(ins & is_box):
            ax = np.argmax(q, axis=-1)
            face = np.take_along_axis(h, ax[..., None], axis=-1)[..., 0] * np.sign(
                np.take_along_axis(local, ax[..., None], axis=-1)[..., 0] + 1e-300)
            cp_in = local.copy()
            np.put_along_axis(cp_in, ax[..., None], face[..., None], axis=-1)
            cp = np.where(ins[..., None], cp_in, cp)
        dist = np.where(is_box, d_box, dist)
        closest_local = np.where(is_box[..., None], cp, closest_local)

    is_cyl = code == KIND_CODE["cylinder"]
    if np.any(is_cyl):
        r = h[..., 0]
        half_l = h[..., 1]
        rho = np.hypot(local[..., 0], local[..., 1])
        az = np.abs(local[..., 2])
        dr = rho - r
        dz = az - half_l
        d_out = np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))
        d_cyl = np.where((dr <= 0) & (dz <= 0), np.maximum(dr, dz), d_out)
        safe_rho = np.where(rho > 1e-12, rho, 1.0)
        ux = np.where(rho > 1e-12, local[..., 0] / safe_rho, 1.0)
        uy = np.where(rho > 1e-12, local[..., 1] / safe_rho, 0.0)
        rad = np.minimum(rho, r)
        zc = np.clip(local[..., 2], -half_l, half_l)
        inside = (dr <= 0) & (dz <= 0)
        rad = np.where(inside & (dr > dz), r, rad)
        zc = np.where(inside & (dr <= dz), np.sign(local[..., 2] + 1e-300) * half_l, zc)
        cp = np.stack([ux * rad, uy * rad, zc], axis=-1)
        dist = np.where(is_cyl, d_cyl, dist)
        closest_local = np.where(is_cyl[..., None], cp, closest_local)

    is_sph = code == KIND_CODE["sphere"]
    if np.any(is_sph):
        r = h[..., 0]
        n = np.linalg.norm(local, axis=-1)
        safe = np.where(n > 1e-12, n, 1.0)
        u = np.where((n > 1e-12)[..., None], local / safe[..., None], np.array([0.0, 0.0, 1.0]))
        dist = np.where(is_sph, n - r, dist)
        closest_local = np.where(is_sph[..., None], u * r[..., None], closest_local)

    closest_world = np.einsum("kij,mkj->mki", rot, closest_local) + obstacles.position_in_world[None]
    return dist, closest_world
