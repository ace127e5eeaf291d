"""Where the console looks and where a new obstacle appears (beyond the paper: console ergonomics).

* :func:`fit_camera` — a camera that sees the whole scene (arm at its start pose + every obstacle), from the
  direction of the console's default view, for scenarios without a ``[camera]`` table.
* :func:`spawn_position` — where a new obstacle goes: on the line of sight of a browser's camera, clear of the
  arm by more than ``d_max`` (so the filter is not already active) and not hidden behind it.
"""

from __future__ import annotations

import numpy as np

from whap_console.core.obstacles import Obstacle

#: the console's hand-picked view of the built-in scene (the forearm's sensed inner face and the pipe) [m]
DEFAULT_POSITION = np.array([-0.45, 1.25, 1.45])
DEFAULT_LOOK_AT = np.array([0.30, -0.10, 0.80])
#: [rad] vertical field of view assumed by the fit (narrower than viser's 75°: a fitted scene keeps a margin)
FOV = np.deg2rad(50.0)


def obstacle_radius(o: Obstacle) -> float:
    """Radius [m] of a sphere around obstacle ``o`` (its bounding sphere)."""
    if o.kind == "sphere":
        return float(o.radius)
    if o.kind == "cylinder":
        return float(np.hypot(o.radius, o.length / 2))
    return float(np.linalg.norm(o.extents) / 2)


def scene_points(robot, q, obstacles) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(P, 3)`` [m] and radii ``(P,)`` [m] of what must be seen: every link origin at ``q`` (radius
    0.15 m, the PUMA's link size) and every obstacle's bounding sphere."""
    kin = robot.kinematics(np.asarray(q, float))
    pts = [kin.transform_link_to_world(l)[:3, 3] for l in robot.link_names]
    rad = [0.15] * len(pts)
    for o in obstacles:
        pts.append(np.asarray(o.position_in_world, float))
        rad.append(obstacle_radius(o))
    return np.array(pts), np.array(rad)


def fit_camera(robot, q, obstacles, direction: np.ndarray | None = None, fov: float = FOV,
               margin: float = 1.1) -> tuple[np.ndarray, np.ndarray]:
    """``(position (3,), look_at (3,))`` [m] of a camera that sees the arm at ``q`` and all ``obstacles``.

    Looks at the centre of the scene's bounding box along ``direction`` (default: the console's default view
    direction), from the distance at which the bounding sphere fills the field of view ``fov`` [rad] (times
    ``margin``)."""
    pts, rad = scene_points(robot, q, obstacles)
    lo, hi = (pts - rad[:, None]).min(axis=0), (pts + rad[:, None]).max(axis=0)
    centre = (lo + hi) / 2
    radius = float(np.max(np.linalg.norm(pts - centre, axis=1) + rad))
    d = DEFAULT_LOOK_AT - DEFAULT_POSITION if direction is None else np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    dist = margin * radius / np.sin(fov / 2)
    return centre - dist * d, centre


def spawn_position(robot, q, clearance_model, camera_position, look_at, size: float, d_max: float,
                   obstacles=()) -> np.ndarray:
    """Where to put a new obstacle of bounding radius ``size`` [m]: the point nearest the camera's ``look_at``
    among candidates on and around its line of sight whose ground-truth clearance to the arm at ``q`` exceeds
    ``d_max`` + 50 mm and whose sight line from the camera does not pass through the arm (nor through another
    obstacle); ``look_at`` pushed away from the arm when none qualifies.

    ``clearance_model``: a :class:`~whap_console.core.clearance.ClearanceModel` of ``robot`` owned by the
    caller (its ``point_distances`` give the distances to the links)."""
    cam = np.asarray(camera_position, float)
    look = np.asarray(look_at, float)
    ray = look - cam
    dist = float(np.linalg.norm(ray))
    ray /= dist
    up = np.array([0.0, 0.0, 1.0])
    side = np.cross(ray, up)
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-6 else np.array([0.0, 1.0, 0.0])
    up2 = np.cross(side, ray)
    cands = []
    for f in (0.8, 0.65, 0.5, 0.95):
        for a, b in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, 1), (1, -1), (-1, -1)):
            cands.append(cam + f * dist * ray + 0.25 * f * (a * side + b * up2))
    cands = np.array(cands)
    kin = robot.kinematics(np.asarray(q, float))
    need = d_max + 0.05 + size
    d_centre = clearance_model.point_distances(cands, kin).min(axis=1)  # (C,)
    steps = np.linspace(0.05, 1.0, 20)
    for i in np.argsort(np.linalg.norm(cands - look, axis=1), kind="stable"):
        p = cands[i]
        if d_centre[i] <= need or p[2] < size:  # too near the arm, or below the floor
            continue
        seg = cam + steps[:, None] * (p - cam)
        seg = seg[np.linalg.norm(seg - p, axis=1) > size]
        if len(seg) and clearance_model.point_distances(seg, kin).min() <= 0.02:
            continue  # hidden behind a link
        if any(np.min(np.linalg.norm(seg - o.position_in_world, axis=1)) < obstacle_radius(o) for o in obstacles
               if len(seg)):
            continue  # hidden behind another obstacle
        return p
    return look + up * (need + 0.1)
