"""Sensed faces of a skin and each sensor's cell on them: the geometry behind the coverage map
(:mod:`whap_console.tools.coverage`) and the coverage-aware calibration (``SimConfig.calibration = "coverage"``).

**Faces** (:func:`find_faces`): sensors on the same link whose normals are within :data:`FACE_ANGLE_DEG` and
that lie within :data:`FACE_PLANE_TOL` of each other's plane (world frame at the chosen pose). Each face gets a
plane frame (origin = centroid, ``u`` = principal direction of the centres, ``v = n × u``) and a sampled region
(:func:`face_region`): the link's real surface in that plane when a clearance model is given, else the bounding
box of its sensor centres grown by half the face's median nearest-neighbour pitch. **Cells**
(:func:`cell_radii`): each sensor's farthest face point whose nearest sensor it is. Beyond the paper: the paper
places its sensors by hand and does not measure their cells.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace

import numpy as np

from whap_console.core.obstacles import rotation_with_z_along

FACE_ANGLE_DEG = 8.0  #: [deg] sensors whose normals differ by less than this may share a face
FACE_PLANE_TOL = 0.003  #: [m] ... and that lie within this distance of each other's plane
DEGENERATE_EXTENT = 0.001  #: [m] a face whose centres span less than this along a direction is degenerate there
DEFAULT_GRID = 0.005  #: [m] sampling pitch of the face grid
CALIBRATION_GRID = 0.010  #: [m] sampling pitch for the cell radii of the coverage-aware calibration
FACE_REACH = 0.25  #: [m] how far beyond its sensors a face's plane is searched for the link's real surface
SURFACE_TOL = 0.0025  #: [m] a plane point lifted 0.5 mm off the face is on it if within this of the link
COVERED_BY_OTHER = 0.005  #: [m] a face point this close to another link is covered by it (not exposed)


@dataclass
class Face:
    """One sensed face at the chosen pose (world frame).

    Attributes:
        name: e.g. ``"L2"`` (the sensors' common name prefix) or ``"link3_face1"``.
        link: parent link name.
        sensors: ``(k,)`` skin indices of its sensors.
        origin: ``(3,)`` centroid of the sensor centres [m].
        normal: ``(3,)`` unit outward normal (mean of the sensors').
        u, v: ``(3,)`` unit in-plane axes (``u`` along the centres' principal direction, ``v = n × u``).
        sensor_uv: ``(k, 2)`` sensor centres in ``(u, v)`` [m].
        pitch: median nearest-neighbour distance of its sensors [m] (the skin-wide one if it has one sensor).
        bounds: ``(u_lo, u_hi, v_lo, v_hi)`` of the sampled region [m].
    """

    name: str
    link: str
    sensors: np.ndarray
    origin: np.ndarray
    normal: np.ndarray
    u: np.ndarray
    v: np.ndarray
    sensor_uv: np.ndarray
    pitch: float
    bounds: tuple[float, float, float, float]

    def to_world(self, uv: np.ndarray) -> np.ndarray:
        """``(P, 3)`` world points [m] of ``(P, 2)`` plane coordinates [m]."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        return self.origin + uv[:, :1] * self.u + uv[:, 1:] * self.v

    def axis(self, name: str) -> np.ndarray:
        return {"u": self.u, "v": self.v}[name]


# --- faces ---------------------------------------------------------------------------------------------------
def _same_face(p_i, n_i, p_j, n_j, cos_tol: float) -> bool:
    return (float(n_i @ n_j) >= cos_tol and abs(float(n_i @ (p_j - p_i))) <= FACE_PLANE_TOL
            and abs(float(n_j @ (p_i - p_j))) <= FACE_PLANE_TOL)


def _nn_distances(points: np.ndarray) -> np.ndarray:
    """``(k,)`` distance of each point to its nearest other point (``(k, d)`` input, ``k ≥ 2``)."""
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)


def _face_name(skin, idx: list[int], link: str, k: int) -> str:
    """The common prefix of the sensors' names before their last ``_`` (``L3_in_s0`` → ``L3_in``)."""
    prefix = os.path.commonprefix([skin.names[i].rsplit("_", 1)[0] for i in idx]).rstrip("_")
    return prefix if prefix and prefix != skin.names[idx[0]] else f"{link}_face{k}"


def find_faces(skin, pos: np.ndarray, nrm: np.ndarray) -> list[Face]:
    """Group the sensors into faces (see the module docstring, step 1).

    Args:
        skin: the :class:`~whap_console.core.sensor_skin.SensorSkin`.
        pos, nrm: ``(m, 3)`` sensor centres [m] and unit normals in the world frame (``skin.world_poses``).

    Returns:
        the faces, in the order of their first sensor in the skin. A sensor joins the first face all of whose
        sensors it matches (complete linkage, so the pairwise tolerances hold within every face).
    """
    cos_tol = math.cos(math.radians(FACE_ANGLE_DEG))
    groups: list[list[int]] = []
    for i in range(skin.count):
        for g in groups:
            if skin.link_names[g[0]] == skin.link_names[i] and all(
                    _same_face(pos[i], nrm[i], pos[j], nrm[j], cos_tol) for j in g):
                g.append(i)
                break
        else:
            groups.append([i])

    pitches = [_nn_distances(pos[g]) for g in groups if len(g) >= 2]
    if pitches:
        skin_pitch = float(np.median(np.concatenate(pitches)))
    else:  # only single-sensor faces: the electrode pair's diameter
        skin_pitch = 2.0 * skin.ring_outer_radius

    faces: list[Face] = []
    used: set[str] = set()
    for k, g in enumerate(groups):
        idx = np.array(g, dtype=int)
        link = skin.link_names[g[0]]
        n = nrm[idx].sum(axis=0)
        n /= np.linalg.norm(n)
        origin = pos[idx].mean(axis=0)
        rel = pos[idx] - origin
        rel_in_plane = rel - np.outer(rel @ n, n)
        if len(g) >= 2 and np.linalg.norm(rel_in_plane) > 1e-9:
            _, _, vt = np.linalg.svd(rel_in_plane, full_matrices=False)
            u = vt[0] - n * (vt[0] @ n)
            u /= np.linalg.norm(u)
            if u[np.argmax(np.abs(u))] < 0:  # deterministic sign
                u = -u
            v = np.cross(n, u)
        else:
            r = rotation_with_z_along(n)
            u, v = r[:, 0], r[:, 1]
        uv = np.column_stack([rel @ u, rel @ v])
        pitch = float(np.median(_nn_distances(uv))) if len(g) >= 2 else skin_pitch
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        margin = np.where(hi - lo < DEGENERATE_EXTENT, 0.5 * skin_pitch, 0.5 * pitch)
        bounds = (float(lo[0] - margin[0]), float(hi[0] + margin[0]), float(lo[1] - margin[1]),
                  float(hi[1] + margin[1]))
        name = _face_name(skin, g, link, k)
        if name in used:
            name = f"{name}_{k}"
        used.add(name)
        faces.append(Face(name, link, idx, origin, n, u, v, uv, pitch, bounds))
    return faces


def face_grid(face: Face, grid: float) -> tuple[np.ndarray, tuple[int, int]]:
    """The face's sample points: ``(P, 2)`` plane coordinates [m] and the grid shape ``(n_v, n_u)``.

    A regular grid of pitch ``grid`` [m], centred in the face's region; points are ordered row by row
    (``v`` slow, ``u`` fast), so ``values.reshape(n_v, n_u)`` is an image of the face.
    """
    u_lo, u_hi, v_lo, v_hi = face.bounds

    def axis(lo, hi):
        count = int(math.floor((hi - lo) / grid + 1e-9)) + 1
        mid = 0.5 * (lo + hi)
        return mid + (np.arange(count) - 0.5 * (count - 1)) * grid

    us, vs = axis(u_lo, u_hi), axis(v_lo, v_hi)
    uu, vv = np.meshgrid(us, vs)
    return np.column_stack([uu.ravel(), vv.ravel()]), (vs.size, us.size)


def face_region(face: Face, grid: float, clearance_model=None, kin=None) -> tuple[np.ndarray, tuple[int, int],
                                                                              np.ndarray, str]:
    """The face's sampled region: ``(uv (P, 2) [m], shape (n_v, n_u), on_face (P,) bool, how)``.

    With ``clearance_model`` (:class:`~whap_console.core.clearance.ClearanceModel`) and ``kin`` (the kinematic
    state of the face's pose) the region is the link's real surface in the face's plane: the plane is searched
    up to :data:`FACE_REACH` beyond the sensors and a point is kept if, lifted 0.5 mm along the normal, it lies within
    :data:`SURFACE_TOL` of the face's own link and farther than :data:`COVERED_BY_OTHER` from every other
    link (``how = "link surface"``). Without it, or if no point passes (a skin on geometry that the collision
    model does not have), the region is the sensors' bounding box grown by half the pitch (``how =
    "sensor bounding box"``, every point kept).
    """
    if clearance_model is None:
        uv, shape = face_grid(face, grid)
        return uv, shape, np.ones(uv.shape[0], dtype=bool), "sensor bounding box"
    u_lo, u_hi, v_lo, v_hi = face.bounds
    wide = replace(face, bounds=(u_lo - FACE_REACH, u_hi + FACE_REACH, v_lo - FACE_REACH, v_hi + FACE_REACH))
    uv, shape = face_grid(wide, grid)
    d = clearance_model.point_distances(wide.to_world(uv) + 0.0005 * face.normal, kin)  # (P, L) [m]
    own = clearance_model.links.index(face.link)
    others = np.delete(d, own, axis=1)
    on_face = (d[:, own] <= SURFACE_TOL) & (d[:, own] >= -1e-6)
    if others.shape[1]:
        on_face &= others.min(axis=1) > COVERED_BY_OTHER
    if not on_face.any():
        uv, shape = face_grid(face, grid)
        return uv, shape, np.ones(uv.shape[0], dtype=bool), "sensor bounding box"
    # crop the grid to the rows and columns that hold face points
    nv, nu = shape
    mask = on_face.reshape(nv, nu)
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    keep = np.zeros((nv, nu), dtype=bool)
    keep[r0:r1, c0:c1] = True
    uv = uv[keep.ravel()]
    return uv, (int(r1 - r0), int(c1 - c0)), mask[r0:r1, c0:c1].ravel(), "link surface"


# --- cells and the coverage-aware calibration ------------------------------------------------------------
def cell_radii(skin, robot, grid: float = DEFAULT_GRID, clearance_model=None) -> np.ndarray:
    """``(m,)`` [m]: each sensor's cell radius — the farthest sampled point of its face (:func:`face_region`;
    the link's real surface when ``clearance_model`` is given) whose nearest sensor centre on that face is
    this sensor's.

    A point sensor knows only how far an obstacle is from its centre, so an obstacle touching its cell may be
    this far away; the faces are rigid in their links, so the radii do not depend on the pose (computed at
    ``robot.home``). The skin's covering radius is the maximum.
    """
    kin = robot.kinematics(robot.home)
    pos, nrm = skin.world_poses(kin)
    radii = np.zeros(skin.count)
    for face in find_faces(skin, pos, nrm):
        uv, _, on_face, _ = face_region(face, grid, clearance_model, kin)
        uv = uv[on_face]
        d = np.linalg.norm(uv[:, None, :] - face.sensor_uv[None, :, :], axis=-1)  # (P, k) in the face plane
        nearest = d.argmin(axis=1)
        far = np.zeros(face.sensors.size)
        np.maximum.at(far, nearest, d[np.arange(d.shape[0]), nearest])
        radii[face.sensors] = far
    return radii


def coverage_stop_offsets(skin, robot, d_min: float, grid: float = CALIBRATION_GRID,
                          clearance_model=None) -> np.ndarray:
    """``(m,)`` [m]: ``s_i = max(R_i − d_min, 0)`` with ``R_i`` the cell radius (:func:`cell_radii`).

    Given to :func:`whap_console.core.sensor_physics.calibrate` (the coverage-aware calibration): sensor ``i``'s
    Eq. 9 estimate reaches ``d_min`` — and the filter (Eq. 13) zero — when the pipe on its axis is still
    ``d_min + s_i`` away, so an ideal range sensor stops an obstacle anywhere in its cell before contact. The
    price is the paper's behaviour on the axis: the arm stops ``s_i`` farther away there.
    """
    return np.maximum(cell_radii(skin, robot, grid, clearance_model) - float(d_min), 0.0)


# --- the faces' bare edges: where the edge guard watches (beyond the paper) --------------------------------------
EDGE_GRID = 0.010  #: [m] sampling pitch of the face region whose boundary the edge points lie on
EDGE_SPACING = 0.020  #: [m] smallest distance between two edge points of one face
EDGE_NORMAL_RADIUS = 3  #: [cells] window of the outward-direction estimate at a boundary cell


@dataclass
class EdgePoints:
    """Points on the boundary of each sensed face, in their link frames (rigid, so pose-independent).

    Attributes:
        link_names: ``P`` parent link names.
        face_names: ``P`` names of the face each point bounds.
        position_in_link: ``(P, 3)`` [m] the point on the face's edge (the face plane, at the link's real surface).
        outward_in_link: ``(P, 3)`` unit in-plane direction pointing off the face, across its edge: the
            direction in which the paper's sensors (whose normals are the face's) do not look.
        normal_in_link: ``(P, 3)`` unit outward normal of the face the point bounds.
        face_sensors: ``P`` arrays of the skin indices of that face's sensors.
    """

    link_names: list[str]
    face_names: list[str]
    position_in_link: np.ndarray
    outward_in_link: np.ndarray
    normal_in_link: np.ndarray
    face_sensors: list

    @property
    def count(self) -> int:
        return len(self.link_names)


def face_edge_points(skin, robot, clearance_model=None, grid: float = EDGE_GRID,
                     spacing: float = EDGE_SPACING) -> EdgePoints:
    """The boundary of every sensed face's region (:func:`face_region`, the link's real surface in the face's
    plane when ``clearance_model`` is given), sampled every ``spacing`` [m], with the outward in-plane direction.

    A boundary cell is a face cell with a non-face cell among its 8 neighbours (or at the grid's border); its
    outward direction is the normalised sum of the directions to the non-face cells within
    :data:`EDGE_NORMAL_RADIUS` cells (a smoothed normal of the region's outline), and the point is moved half a
    cell outward, onto the edge. Computed at ``robot.home`` and returned in the link frames. Beyond the paper.
    """
    kin = robot.kinematics(robot.home)
    pos, nrm = skin.world_poses(kin)
    links, faces_out, pts, outs, nrms, sens = [], [], [], [], [], []
    r = EDGE_NORMAL_RADIUS
    offs = [(dr, dc) for dr in range(-r, r + 1) for dc in range(-r, r + 1) if (dr, dc) != (0, 0) and
            dr * dr + dc * dc <= r * r]
    for face in find_faces(skin, pos, nrm):
        uv, (nv, nu), on_face, _ = face_region(face, grid, clearance_model, kin)
        mask = np.pad(on_face.reshape(nv, nu), r, constant_values=False)
        uvg = uv.reshape(nv, nu, 2)
        cand = []
        for i in range(nv):
            for j in range(nu):
                if not mask[i + r, j + r]:
                    continue
                if mask[i + r - 1:i + r + 2, j + r - 1:j + r + 2].all():
                    continue  # interior
                d = np.zeros(2)
                for dr, dc in offs:
                    if not mask[i + r + dr, j + r + dc]:
                        d += np.array([dc, dr], float) / math.hypot(dc, dr)
                norm = float(np.linalg.norm(d))
                if norm < 1e-9:
                    continue
                d /= norm
                cand.append((uvg[i, j] + 0.5 * grid * d, d))
        kept: list[tuple[np.ndarray, np.ndarray]] = []
        for p, d in cand:  # greedy thinning, in grid order (deterministic)
            if all(np.linalg.norm(p - q) >= spacing for q, _ in kept):
                kept.append((p, d))
        if not kept:
            continue
        rot, trans = kin.rotation_translation(face.link)
        for p, d in kept:
            pw = face.to_world(p)[0]
            dw = d[0] * face.u + d[1] * face.v
            links.append(face.link)
            faces_out.append(face.name)
            pts.append(rot.T @ (pw - trans))
            outs.append(rot.T @ dw)
            nrms.append(rot.T @ face.normal)
            sens.append(face.sensors)
    shape = (len(pts), 3)
    return EdgePoints(links, faces_out, np.array(pts).reshape(shape), np.array(outs).reshape(shape),
                      np.array(nrms).reshape(shape), sens)
