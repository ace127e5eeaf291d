"""A sensor layout by optimisation, and the layout rules every skin must keep.

**The paper's rules** (Feddema & Novak §3): 49 sensors, 27 on link 2's large planar region and 22 on link 3,
centre-to-centre 50–120 mm, "positioned to provide enough overlap of the sensing fields to provide redundant
information". The paper places them by hand. Beyond the paper, :func:`design_skin` places a budget of sensors
per link so that the **covering radius** of every sensed face — the largest distance from a point of the face
(on the link's collision geometry) to the nearest sensor centre of that face — is as small as it can make it:

1. **Faces** (:func:`surface_faces`): the faces a *template* skin marks (any skin with at least one sensor on
   each face to sense; the PUMA's first layout, ``puma560_skin_grid.toml``, by default), found with
   :func:`whap_console.core.skin_faces.find_faces` and sampled on the link's real surface with
   :func:`whap_console.core.skin_faces.face_region` (the clearance model at ``robot.home``; points covered by
   another link are not part of a face). A sensor's centre must keep its ring on the face: the *candidate*
   points are the face points at least the ring's outer radius from the face's edge.
2. **Allocation** (:func:`design_link`): each face starts from its share of the link's area (at least one
   sensor); then, one sensor at a time, the face with the largest covering radius gets the next one.
3. **Placement** (:func:`design_face`, a discrete k-centre problem): farthest-point initialisation (the first
   centre seeded), then minimax Lloyd iterations — every face point goes to its nearest centre, every centre
   moves to the candidate point that minimises the largest distance to its cell (the cell's 1-centre projected
   onto the surface) — until the layout stops changing; several seeded restarts, the best kept. Candidates
   closer than ``spacing_min`` to another sensor of the same link (any face) are excluded, so rings never
   overlap and the paper's 50 mm minimum holds.

   **The edge term (beyond the paper).** With face points ``p`` (``(P, 2)`` [m]) and centres ``c_j`` (``(k, 2)``
   [m]), ``d_p = min_j ‖p − c_j‖`` [m]:

   * Eq. R, the covering radius: ``R = max_p d_p``;
   * Eq. E, the edge distance: ``E = max_{p ∈ ∂F} d_p`` over the points of the face region's outline ``∂F``
     (:func:`edge_points`: a face point with a 4-neighbour of the sampling grid off the face — the face's own
     edges and where another link covers it);
   * Eq. W, the minimised objective: ``J = max(max_{p ∉ ∂F} d_p, w·E)`` — a weighted k-centre, the outline's
     points weighing ``w`` ≥ 1 (``edge_weight``; Lloyd's cell 1-centre minimises the largest *weighted* distance
     to its cell, the farthest-point start is weighted too). ``w = 1`` is the plain covering radius (Eq. R, the
     layout before this term, bit for bit); ``w > 1`` bounds the outline by ``E ≤ J / w`` and pulls the outer
     sensors toward the edges, at the price of a larger ``R`` (``R ≤ J``). Why: an obstacle over a face's edge
     is read by the outer sensors only, and a minimax layout leaves slack where the covering radius does not
     bind — the PUMA's upper arm with ``w = 1`` had the last four outer sensors of its elbow half 40–56 mm
     inside the long edges (``R`` 60.8 mm, side edges up to 60 mm); with ``w = 1.45`` (:data:`EDGE_WEIGHT`) ``R`` is
     71.1 mm and the side edges are within 50 mm (median 32 mm). On faces where the covering radius already
     binds at the outline (the forearm's: ``R = E``) the term does not lower ``R`` or ``E``, but it changes the
     Lloyd path and so the layout (on the forearm's inner face it moved Fig. 6's row: the fusion estimate's zero
     then 36.9 mm, outside Fig. 6's 30 ± 5 mm); the weight is per link, and the PUMA's default skin weighs the
     upper arm only (:data:`EDGE_WEIGHTS`).
4. **Spacing repair**: faces are designed one after another on a link, each avoiding the sensors already
   placed; a second pass redesigns every face against all the others.

Deterministic for a given seed (``numpy.random.default_rng(seed)``).

:func:`check_layout` is the rule check for any skin (used by ``validate`` and ``design-skin``): unit normals,
no overlapping rings, every sensor on its link's surface; it raises :class:`ConfigError` naming the sensor.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from whap_console.core.errors import ConfigError
from whap_console.core.sensor_skin import SensorSkin
from whap_console.core.skin_faces import DEFAULT_GRID, face_region, find_faces

SPACING = (0.050, 0.120)  #: [m] the paper's centre-to-centre spacing range (§3)
EDGE_WEIGHT = 1.45  #: ``w`` of the edge term (Eq. W) on the PUMA's upper arm (link 2)
#: per link, the edge weights of the PUMA's default skin and ``design-skin``'s default (links not named: 1)
EDGE_WEIGHTS = {"link2": EDGE_WEIGHT}

RESTARTS = 12  #: seeded restarts of the minimax Lloyd iterations per face and count
MAX_ROUNDS = 40  #: Lloyd rounds per restart (it usually stops changing within 10–20)
SURFACE_TOL = 0.003  #: [m] a sensor centre farther than this from its link's collision geometry is off it
EDGE_TOL = 0.0005  #: [m] a face point lifted 0.5 mm off the face is on it if within 0.5 mm + this of its link
NORMAL_TOL = 1e-3  #: |‖n‖ − 1| above this is not a unit normal
NORMAL_SURFACE_COS = math.cos(math.radians(20.0))  #: a normal must be within 20° of the surface normal


@dataclass
class DesignFace:
    """One sensed face, sampled on the link's surface, rigid in its link (frames: link frame).

    Attributes:
        name, link: the face (the template's name, e.g. ``"L3_in"``) and its link.
        origin, normal, u, v: ``(3,)`` the face plane in the link frame [m] (``v = n × u``).
        points: ``(P, 2)`` face points in ``(u, v)`` [m] (the demand points of the covering radius).
        candidates: ``(C, 2)`` the points where a sensor centre keeps its ring on the face [m].
        area: [m²] (points × grid²).
        edge: ``(P,)`` bool, the points on the face region's outline (:func:`edge_points`; computed from
            ``points`` when not given) — the demand points of the edge distance.
    """

    name: str
    link: str
    origin: np.ndarray
    normal: np.ndarray
    u: np.ndarray
    v: np.ndarray
    points: np.ndarray
    candidates: np.ndarray
    area: float
    edge: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.edge is None:
            self.edge = edge_points(self.points)
        self.edge = np.asarray(self.edge, dtype=bool).reshape(-1)
        if self.edge.shape[0] != self.points.shape[0]:
            raise ValueError(f"face {self.name}: edge mask of {self.edge.shape[0]} for {self.points.shape[0]} points")

    def to_link(self, uv: np.ndarray) -> np.ndarray:
        """``(k, 3)`` link-frame points [m] of ``(k, 2)`` face coordinates [m]."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        return self.origin + uv[:, :1] * self.u + uv[:, 1:] * self.v


@dataclass
class FaceLayout:
    """The designed sensors of one face: ``uv (k, 2)`` [m], the covering radius ``radius`` [m] (Eq. R below),
    the edge distance ``edge`` [m] (Eq. E) and the minimised ``objective`` [m] (``max(radius, w·edge)``, Eq. W).
    """

    face: DesignFace
    uv: np.ndarray
    radius: float
    edge: float = math.nan
    objective: float = math.nan


@dataclass
class DesignResult:
    """What :func:`design_skin` returns.

    Attributes:
        skin: the designed :class:`SensorSkin`.
        layouts: per face, in the template's face order.
        spacing: ``(min, max)`` [m] of each sensor's nearest same-link neighbour distance over the skin.
        log: the progress lines printed.
        edge_weight: per link, ``w`` of the edge term it was designed with (Eq. W).
    """

    skin: SensorSkin
    layouts: list[FaceLayout]
    spacing: tuple[float, float]
    log: list[str] = field(default_factory=list)
    edge_weight: dict[str, float] = field(default_factory=dict)

    def radii(self) -> dict[str, float]:
        """Covering radius per face [m]."""
        return {lay.face.name: lay.radius for lay in self.layouts}

    def edge_distances(self) -> dict[str, float]:
        """Edge distance per face [m] (the largest distance from a point of the face's outline to its nearest
        sensor)."""
        return {lay.face.name: lay.edge for lay in self.layouts}


# --- faces ---------------------------------------------------------------------------------------------
def surface_faces(template: SensorSkin, robot, clearance_model, ring_radius: float, links=None,
                  grid: float = DEFAULT_GRID) -> list[DesignFace]:
    """The sensed faces of ``template`` (restricted to ``links``), sampled on the link surface at ``robot.home``.

    Args:
        template: the skin that marks the faces (its sensors' planes).
        robot, clearance_model: the robot and its :class:`~whap_console.core.clearance.ClearanceModel`.
        ring_radius: [m] the electrode ring's outer radius (a candidate centre is this far inside the face).
        links: link names to keep (``None``: every link of the template).
        grid: [m] sampling pitch.
    """
    kin = robot.kinematics(robot.home)
    pos, nrm = template.world_poses(kin)
    out = []
    for f in find_faces(template, pos, nrm):
        if links is not None and f.link not in links:
            continue
        uv, shape, on_face, how = face_region(f, grid, clearance_model, kin)
        if how != "link surface":
            raise ConfigError(template.source, f"face {f.name}", "its plane does not meet the link's collision "
                              "geometry", "template sensors on the link's surface")
        # tighter than face_region's test: a point of its grid up to SURFACE_TOL beyond a face's edge can
        # pass it (e.g. a row just under the elbow housing); on the face itself the lifted point is `lift` away
        lift = 0.0005
        keep = np.flatnonzero(on_face)
        own = clearance_model.links.index(f.link)
        d = clearance_model.point_distances(f.to_world(uv[keep]) + lift * f.normal, kin)[:, own]
        on_face = on_face.copy()
        on_face[keep[d > lift + EDGE_TOL]] = False
        mask = on_face.reshape(shape)
        inside = ndimage.distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1] * grid - 0.5 * grid
        cand = uv[(inside.ravel() >= ring_radius - 1e-9) & on_face]
        rot, trans = kin.rotation_translation(f.link)
        to_link = rot.T
        origin = (f.origin - trans) @ rot
        out.append(DesignFace(f.name, f.link, origin, to_link @ f.normal, to_link @ f.u, to_link @ f.v,
                              uv[on_face], cand, float(on_face.sum()) * grid * grid))
    return out


# --- one face ------------------------------------------------------------------------------------------
def edge_points(points: np.ndarray) -> np.ndarray:
    """``(P,)`` bool: the points of a face sampled on a regular grid (``points (P, 2)`` [m], the pitch their
    nearest-neighbour distance) that lie on the region's outline — a 4-neighbour of the grid is not a face point
    (the face's own edges, and where another link covers it)."""
    points = np.asarray(points, float).reshape(-1, 2)
    if points.shape[0] < 2:
        return np.ones(points.shape[0], dtype=bool)
    pitch = float(cKDTree(points).query(points, k=2)[0][:, 1].min())
    ij = np.round((points - points.min(axis=0)) / pitch).astype(int)
    img = np.zeros(tuple(ij.max(axis=0) + 3), dtype=bool)
    img[ij[:, 0] + 1, ij[:, 1] + 1] = True
    inner = ndimage.binary_erosion(img)  # the default structure: the 4-neighbourhood
    return ~inner[ij[:, 0] + 1, ij[:, 1] + 1]


def covering_radius(points: np.ndarray, centres: np.ndarray,
                    weights: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """``(R, nearest)``: the largest distance [m] from ``points (P, 2)`` to their nearest of ``centres (k, 2)``,
    and each point's nearest centre index ``(P,)`` (Eq. R: ``R = max_p min_j ‖p − c_j‖``); with ``weights (P,)``
    the weighted radius ``max_p w_p·d_p`` (Eq. W)."""
    d, idx = cKDTree(centres).query(points)
    return float((d if weights is None else weights * d).max()), idx


def face_measures(face: DesignFace, centres: np.ndarray, edge_weight: float = 1.0) -> tuple[float, float, float]:
    """``(R, E, J)`` [m] of ``centres (k, 2)`` on ``face``: the covering radius (Eq. R), the edge distance
    ``E = max_{p on the outline} min_j ‖p − c_j‖`` (Eq. E) and the objective ``J = max(R_interior, w·E)``
    (Eq. W, ``w = edge_weight``)."""
    d, _ = cKDTree(centres).query(face.points)
    weights = np.where(face.edge, float(edge_weight), 1.0)
    edge = float(d[face.edge].max()) if face.edge.any() else 0.0
    return float(d.max()), edge, float((weights * d).max())


def _allowed(candidates: np.ndarray, others: np.ndarray, spacing_min: float) -> np.ndarray:
    """``(C,)`` bool: candidates at least ``spacing_min`` from every point of ``others (q, 2)``."""
    if others.shape[0] == 0:
        return np.ones(candidates.shape[0], dtype=bool)
    d, _ = cKDTree(others).query(candidates)
    return d >= spacing_min - 1e-12


def _lloyd(points, weights, candidates, cand_tree, idx, spacing_min, blocked, rounds):
    """Minimax Lloyd iterations from candidate indices ``idx (k,)`` on the weighted covering radius
    ``max_p w_p·d_p`` (``weights (P,)``; all 1: the plain covering radius); returns ``(idx, objective)``."""
    k = idx.size
    best_r, best_idx = math.inf, idx.copy()
    for _ in range(rounds):
        r, nearest = covering_radius(points, candidates[idx], weights)
        if r < best_r - 1e-12:
            best_r, best_idx = r, idx.copy()
        new = idx.copy()
        for j in range(k):
            mine = nearest == j
            cell, cell_w = points[mine], weights[mine]
            if cell.shape[0] == 0:
                continue
            lo, hi = cell.min(axis=0), cell.max(axis=0)
            centre = 0.5 * (lo + hi)
            near = np.asarray(cand_tree.query_ball_point(centre, 0.5 * float(np.linalg.norm(hi - lo)) + 1e-9),
                              dtype=int)
            if near.size == 0:
                continue
            ok = ~blocked[near]
            others = candidates[np.delete(new, j)]
            if others.shape[0]:
                ok &= _allowed(candidates[near], others, spacing_min)
            near = near[ok]
            if near.size == 0:
                continue
            # the cell's discrete (weighted) 1-centre: the candidate minimising the largest weighted distance to
            # the cell; it lies in the cell's convex hull, so within the circle around its bounding box
            far = (np.linalg.norm(candidates[near][:, None, :] - cell[None, :, :], axis=-1) * cell_w).max(axis=1)
            new[j] = near[int(np.argmin(far))]
        if np.array_equal(new, idx):
            break
        idx = new
    r, _ = covering_radius(points, candidates[idx], weights)
    if r < best_r - 1e-12:
        best_r, best_idx = r, idx.copy()
    return best_idx, best_r


def design_face(face: DesignFace, k: int, spacing_min: float = SPACING[0], fixed: np.ndarray | None = None,
                seed: int = 0, restarts: int = RESTARTS, rounds: int = MAX_ROUNDS,
                edge_weight: float = 1.0) -> FaceLayout:
    """Place ``k`` sensors on ``face`` minimising its covering radius (module docstring, step 3), with the edge
    term: the objective is ``J = max(R_interior, w·E)`` (Eq. W), ``w = edge_weight`` ≥ 1; ``w = 1`` is the plain
    covering radius (Eq. R, the previous layout, bit for bit).

    Args:
        face: the sampled face.
        k: sensor count (≥ 1).
        spacing_min: [m] minimum centre distance to any other sensor (this face's and ``fixed``).
        fixed: ``(q, 3)`` link-frame centres [m] of sensors already placed on other faces of the link.
        seed: seeds the restarts (restart 0 starts from the candidate nearest the face's centroid).
        edge_weight: ``w`` [-], the weight of the face outline's points (:attr:`DesignFace.edge`).
    """
    w = check_edge_weight(edge_weight)
    if k < 1:
        raise ConfigError(None, f"face {face.name}", f"needs at least one sensor, got {k}")
    cand = face.candidates
    if cand.shape[0] == 0:
        raise ConfigError(None, f"face {face.name}", "no point keeps a sensor's ring on the face",
                          "a face wider than the sensor ring")
    blocked = np.zeros(cand.shape[0], dtype=bool)
    if fixed is not None and len(fixed):
        world = face.to_link(cand)
        d, _ = cKDTree(np.asarray(fixed, float).reshape(-1, 3)).query(world)
        blocked = d < spacing_min - 1e-12
    if blocked.all():
        raise ConfigError(None, f"face {face.name}", "every candidate is within the minimum spacing of another "
                          "face's sensors")
    tree = cKDTree(cand)
    weights = np.where(face.edge, w, 1.0)
    rng = np.random.default_rng(seed)
    best = None
    for r in range(max(1, restarts)):
        free = np.flatnonzero(~blocked)
        if r == 0:
            first = free[int(np.argmin(np.linalg.norm(cand[free] - face.points.mean(axis=0), axis=1)))]
        else:
            first = int(rng.choice(free))
        idx = [first]
        dist = weights * np.linalg.norm(face.points - cand[first], axis=1)
        while len(idx) < k:  # (weighted) farthest-point initialisation, snapped to an allowed candidate
            target = face.points[int(np.argmax(dist))]
            ok = ~blocked & _allowed(cand, cand[idx], spacing_min)
            if not ok.any():
                raise ConfigError(None, f"face {face.name}", f"{k} sensors do not fit {spacing_min * 1000:.0f} mm "
                                  "apart", "fewer sensors or a smaller minimum spacing")
            choice = np.flatnonzero(ok)
            j = int(choice[np.argmin(np.linalg.norm(cand[choice] - target, axis=1))])
            idx.append(j)
            dist = np.minimum(dist, weights * np.linalg.norm(face.points - cand[j], axis=1))
        idx, objective = _lloyd(face.points, weights, cand, tree, np.array(idx), spacing_min, blocked, rounds)
        if best is None or objective < best[1] - 1e-12:
            best = (idx, objective)
    uv = cand[best[0]]
    order = np.lexsort((np.round(uv[:, 1], 6), np.round(uv[:, 0], 6)))  # names follow u, then v
    radius, edge, objective = face_measures(face, uv, w)
    return FaceLayout(face, uv[order], radius, edge, objective)


def check_edge_weight(edge_weight) -> float:
    """The edge weight ``w`` of Eq. W as a float from 1 to 4, or :class:`ConfigError` (``--edge-weight``)."""
    try:
        w = float(edge_weight)
    except (TypeError, ValueError):
        w = math.nan
    if not (math.isfinite(w) and 1.0 <= w <= 4.0):
        raise ConfigError(None, "--edge-weight", f"got {edge_weight!r}",
                          f"a number from 1 (the covering radius alone) to 4, e.g. {EDGE_WEIGHT:g}")
    return w


# --- one link ------------------------------------------------------------------------------------------
def _fixed_except(layouts: dict[str, FaceLayout], name: str) -> np.ndarray:
    pts = [lay.face.to_link(lay.uv) for n, lay in layouts.items() if n != name]
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def _spaced(points: np.ndarray, fixed: np.ndarray, spacing_min: float) -> bool:
    """Whether every one of ``points (k, 3)`` is at least ``spacing_min`` [m] from every one of ``fixed (q, 3)``."""
    if fixed.shape[0] == 0:
        return True
    return bool(cKDTree(fixed).query(points)[0].min() >= spacing_min - 1e-12)


def design_link(faces: list[DesignFace], n: int, spacing_min: float = SPACING[0], seed: int = 0,
                progress=None, restarts: int = RESTARTS, edge_weight: float = 1.0) -> list[FaceLayout]:
    """``n`` sensors over one link's ``faces`` (module docstring, steps 2–4); layouts in the faces' order.

    Allocation: each face's covering radius is computed for counts around its area share (share − 1 …
    share + 2, at least 1), and the split of ``n`` with the smallest largest radius (then the smallest sum) is
    kept (the radius here is each face's objective, Eq. W, with ``edge_weight``; with 1 the covering radius);
    then the faces are designed in turn, each avoiding the sensors already placed, and once more each
    against all the others (the spacing repair).
    """
    if n < len(faces):
        raise ConfigError(None, f"--link {faces[0].link}", f"{n} sensors for {len(faces)} faces",
                          "at least one sensor per face")
    total = sum(f.area for f in faces)
    table: dict[tuple[str, int], FaceLayout] = {}
    options = []
    for f in faces:
        share = max(1, int(round(n * f.area / total)))
        ks = [k for k in range(max(1, share - 1), share + 3) if k <= n - (len(faces) - 1)]
        for k in ks:
            try:
                table[f.name, k] = design_face(f, k, spacing_min, None, seed, restarts, edge_weight=edge_weight)
            except ConfigError:  # does not fit: not an option
                continue
            if progress:
                lay = table[f.name, k]
                progress(f"  {f.link}: {f.name} with {k} sensors: covering radius {lay.radius * 1000:.1f} mm, "
                         f"edge distance {lay.edge * 1000:.1f} mm")
        options.append([k for k in ks if (f.name, k) in table])
    best = None
    for combo in itertools.product(*options):
        if sum(combo) != n:
            continue
        radii = [table[f.name, k].objective for f, k in zip(faces, combo, strict=True)]
        key = (max(radii), sum(radii))
        if best is None or key < best[0]:
            best = (key, combo)
    if best is None:  # the shares do not add up to n within their ranges: the area split
        counts = [max(1, int(math.floor(n * f.area / total))) for f in faces]
        while sum(counts) < n:
            counts[int(np.argmax([f.area / c for f, c in zip(faces, counts, strict=True)]))] += 1
        while sum(counts) > n:
            counts[int(np.argmax(counts))] -= 1
    else:
        counts = list(best[1])
    if progress:
        progress(f"  {faces[0].link}: allocation "
                 + ", ".join(f"{f.name} {k}" for f, k in zip(faces, counts, strict=True)))
    layouts: dict[str, FaceLayout] = {}
    # in turn: a face keeps its best layout unless it crowds the others
    for f, k in zip(faces, counts, strict=True):
        fixed = _fixed_except(layouts, f.name)
        lay = table.get((f.name, k))
        if lay is None or not _spaced(f.to_link(lay.uv), fixed, spacing_min):
            lay = design_face(f, k, spacing_min, fixed, seed, restarts, edge_weight=edge_weight)
        layouts[f.name] = lay
    for f, k in zip(faces, counts, strict=True):  # the repair pass: every face against all the others
        fixed = _fixed_except(layouts, f.name)
        if not _spaced(f.to_link(layouts[f.name].uv), fixed, spacing_min):
            layouts[f.name] = design_face(f, k, spacing_min, fixed, seed, restarts, edge_weight=edge_weight)
    return [layouts[f.name] for f in faces]


def _nearest_same_link(skin: SensorSkin) -> np.ndarray:
    """``(m,)`` [m] each sensor's nearest other sensor on its link (``inf`` if alone)."""
    out = np.full(skin.count, np.inf)
    for idx in skin.indices_by_link.values():
        idx = np.arange(skin.count)[idx]
        if idx.size < 2:
            continue
        d, _ = cKDTree(skin.position_in_link[idx]).query(skin.position_in_link[idx], k=2)
        out[idx] = d[:, 1]
    return out


def design_skin(robot, template: SensorSkin, budgets: dict[str, int], clearance_model=None,
                spacing: tuple[float, float] = SPACING, grid: float = DEFAULT_GRID, seed: int = 0,
                progress=None, edge_weight: float | dict[str, float] = 1.0) -> DesignResult:
    """Design a skin: ``budgets[link]`` sensors on the faces ``template`` marks on each link.

    Args:
        robot: :class:`~whap_console.core.robot_model.RobotModel`.
        template: a skin with at least one sensor on every face to sense (its ring geometry is kept).
        budgets: ``{link: sensor count}``; links not named keep no sensors.
        clearance_model: the robot's clearance model (built if ``None``).
        spacing: ``(min, max)`` centre-to-centre [m]; the minimum is a constraint, the maximum is checked
            (each sensor's nearest same-link neighbour) and reported.
        grid: [m] sampling pitch of the faces.
        seed: the restarts' seed.
        progress: a callable taking one line (``print``), or ``None``.
        edge_weight: ``w`` of the edge term (Eq. W; module docstring, step 3): 1 minimises the covering radius
            alone; above 1 the face's outline must also be within ``J / w`` of a sensor. One number for every
            link, or ``{link: w}`` (links not named: 1; e.g. :data:`EDGE_WEIGHTS`).

    Returns:
        a :class:`DesignResult`; sensors are named ``<face>_s<k>`` in face order, ``k`` along ``u`` then ``v``.
    """
    log: list[str] = []

    def say(line: str) -> None:
        log.append(line)
        if progress:
            progress(line)

    if isinstance(edge_weight, dict):
        for link in edge_weight:
            if link not in budgets:
                raise ConfigError(None, f"--edge-weight {link}", f"link '{link}' has no sensor budget",
                                  " | ".join(budgets) or "a --link of the budget")
        weights = {link: check_edge_weight(edge_weight.get(link, 1.0)) for link in budgets}
    else:
        weights = dict.fromkeys(budgets, check_edge_weight(edge_weight))
    lo, hi = float(spacing[0]), float(spacing[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ConfigError(None, "--spacing", f"got {spacing!r}", "min,max in metres with 0 < min < max")
    if lo < 2 * template.ring_outer_radius:
        raise ConfigError(None, "--spacing", f"minimum {lo * 1000:.0f} mm lets rings of "
                          f"{2000 * template.ring_outer_radius:.0f} mm overlap", "min ≥ the ring's outer diameter")
    for link, n in budgets.items():
        if link not in robot.link_names:
            raise ConfigError(None, f"--link {link}", f"unknown link '{link}'", " | ".join(robot.link_names))
        if link not in template.links:
            raise ConfigError(template.source, f"--link {link}", "the template skin marks no face on this link",
                              "a template sensor on every face to sense")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(None, f"--link {link}", f"got {n!r}", "a positive sensor count")
    if clearance_model is None:
        from whap_console.core.clearance import ClearanceModel

        clearance_model = ClearanceModel(robot)
    faces = surface_faces(template, robot, clearance_model, template.ring_outer_radius, set(budgets), grid)
    layouts: list[FaceLayout] = []
    for link, n in budgets.items():
        mine = [f for f in faces if f.link == link]
        say(f"{link}: {n} sensors over {len(mine)} faces (" + ", ".join(
            f"{f.name} {f.area * 1e4:.0f} cm²" for f in mine) + f"), edge weight {weights[link]:g}")
        layouts += design_link(mine, n, lo, seed, say, edge_weight=weights[link])
        for lay in layouts[-len(mine):]:
            say(f"  {lay.face.name}: {lay.uv.shape[0]} sensors, covering radius {lay.radius * 1000:.1f} mm, "
                f"edge distance {lay.edge * 1000:.1f} mm")
    names, links, pos, nrm = [], [], [], []
    for lay in layouts:
        for k, p in enumerate(lay.face.to_link(lay.uv)):
            names.append(f"{lay.face.name}_s{k}")
            links.append(lay.face.link)
            pos.append(p)
            nrm.append(lay.face.normal / np.linalg.norm(lay.face.normal))
    skin = SensorSkin(names, links, np.array(pos), np.array(nrm), template.disc_diameter,
                      template.ring_inner_diameter, template.ring_width)
    nn = _nearest_same_link(skin)
    finite = nn[np.isfinite(nn)]
    span = (float(finite.min()), float(finite.max())) if finite.size else (math.inf, math.inf)
    say(f"spacing: nearest neighbour {span[0] * 1000:.1f}–{span[1] * 1000:.1f} mm "
        f"(the paper's range {lo * 1000:.0f}–{hi * 1000:.0f} mm"
        + ("" if span[1] <= hi + 1e-9 else f"; {int((finite > hi + 1e-9).sum())} sensors beyond it") + ")")
    return DesignResult(skin, layouts, span, log, weights)


# --- measuring and checking any skin ------------------------------------------------------------------
def assign_to_faces(skin: SensorSkin, faces: list[DesignFace]) -> list[np.ndarray]:
    """Per face of ``faces``, the ``(k,)`` indices of ``skin``'s sensors on it: same link, normal within 8° of the
    face's, centre within 3 mm of its plane."""
    cos_tol = math.cos(math.radians(8.0))
    out = []
    for f in faces:
        rel = skin.position_in_link - f.origin
        on = (np.array([link == f.link for link in skin.link_names]) & (skin.normal_in_link @ f.normal >= cos_tol)
              & (np.abs(rel @ f.normal) <= 0.003))
        out.append(np.flatnonzero(on))
    return out


def face_covering_radii(skin: SensorSkin, faces: list[DesignFace]) -> dict[str, float]:
    """``{face name: covering radius [m]}`` of ``skin`` on the reference ``faces`` (:func:`surface_faces`): the
    largest in-plane distance from a point of the face to the nearest of the skin's sensors on that face
    (:func:`assign_to_faces`); ``inf`` for a face without sensors. The same surface samples for every skin,
    so two skins compare point for point."""
    return _face_radii(skin, faces, lambda f: f.points)


def _face_radii(skin: SensorSkin, faces: list[DesignFace], demand) -> dict[str, float]:
    """``{face name: the largest distance [m] from a point of demand(face) (k, 2) to the nearest of the skin's
    sensors on that face}``; ``inf`` for a face without sensors."""
    out = {}
    for f, idx in zip(faces, assign_to_faces(skin, faces), strict=True):
        if idx.size == 0:
            out[f.name] = math.inf
            continue
        rel = skin.position_in_link[idx] - f.origin
        out[f.name] = covering_radius(demand(f), np.column_stack([rel @ f.u, rel @ f.v]))[0]
    return out


def face_edge_distances(skin: SensorSkin, faces: list[DesignFace]) -> dict[str, float]:
    """``{face name: edge distance [m]}`` of ``skin`` on the reference ``faces`` (Eq. E of the module docstring):
    the largest in-plane distance from a point of the face's outline (:attr:`DesignFace.edge`) to the nearest of
    the skin's sensors on that face; ``inf`` for a face without sensors."""
    return _face_radii(skin, faces, lambda f: f.points[f.edge])


def reference_faces(robot, clearance_model=None, template: SensorSkin | None = None,
                    grid: float = DEFAULT_GRID) -> list[DesignFace]:
    """The sensed faces of ``template`` on ``robot``'s surface.

    Default template: the PUMA's first layout (``puma560_skin_grid.toml``), the faces the default skin was
    designed on — so the default skin's radii here are the ones its header prints, and every skin is measured
    on the same surface samples."""
    if template is None:
        from whap_console.core.paths import PUMA560_SKIN_GRID
        from whap_console.core.sensor_skin import load_skin

        template = load_skin(PUMA560_SKIN_GRID)
    if clearance_model is None:
        from whap_console.core.clearance import ClearanceModel

        clearance_model = ClearanceModel(robot)
    return surface_faces(template, robot, clearance_model, template.ring_outer_radius, None, grid)


def check_layout(skin: SensorSkin, robot, clearance_model=None, spacing_min: float | None = None) -> None:
    """Raise :class:`ConfigError` naming the first sensor that breaks a layout rule.

    Rules: (1) every normal is a unit vector; (2) no two rings overlap — sensors of one face have centres at least
    the ring's outer diameter apart (with ``spacing_min`` [m]: any two sensors of a link at least that far);
    (3) every sensor is on its link's surface
    — its centre within :data:`SURFACE_TOL` of the link's collision geometry (needs ``clearance_model``; built
    if ``None``) and its normal within 20° of the surface's outward normal there. Links are checked against the
    robot first.
    """
    skin.check_links(robot)
    src = skin.source
    norms = np.linalg.norm(skin.normal_in_link, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > NORMAL_TOL)
    if bad.size:
        i = int(bad[0])
        raise ConfigError(src, f"sensor '{skin.names[i]}'.normal", f"has length {norms[i]:.4g}", "a unit vector")
    gap = 2.0 * skin.ring_outer_radius if spacing_min is None else float(spacing_min)
    cos_face = math.cos(math.radians(8.0))
    p, n = skin.position_in_link, skin.normal_in_link
    for idx in skin.indices_by_link.values():
        idx = np.arange(skin.count)[idx]
        if idx.size < 2:
            continue
        for a_pos, a in enumerate(idx):
            others = idx[a_pos + 1:]
            d = np.linalg.norm(p[others] - p[a], axis=1)
            if spacing_min is None:  # rings overlap on a face (coplanar); across an edge they do not meet
                d = np.where((n[others] @ n[a] >= cos_face) & (np.abs((p[others] - p[a]) @ n[a]) <= 0.003), d, np.inf)
            if d.size and d.min() < gap - 1e-9:
                b = int(others[int(np.argmin(d))])
                what = f"its ring overlaps sensor '{skin.names[b]}'" if spacing_min is None else \
                    f"it is too close to sensor '{skin.names[b]}'"
                raise ConfigError(src, f"sensor '{skin.names[a]}'.position",
                                  f"{what} (centres {d.min() * 1000:.1f} mm apart)",
                                  f"centres at least {gap * 1000:.0f} mm apart")
    if clearance_model is None:
        from whap_console.core.clearance import ClearanceModel

        clearance_model = ClearanceModel(robot)
    kin = robot.kinematics(robot.home)
    pos, nrm = skin.world_poses(kin)
    links = clearance_model.links
    for i in range(skin.count):
        link = skin.link_names[i]
        if link not in links:
            raise ConfigError(src, f"sensor '{skin.names[i]}'.link", f"link '{link}' has no collision geometry",
                              "a link with collision geometry")
    # lifted 0.5 mm along the normal and against it, as face_region tests its points (coal's depth inside a union of
    # primitives is approximate; just outside, every distance is exact)
    lift = 0.0005
    col = np.array([links.index(link) for link in skin.link_names])
    rows = np.arange(skin.count)
    # either side (an inward normal is the next rule's to report): on the surface, one side is `lift` out
    own = np.maximum(clearance_model.point_distances(pos + lift * nrm, kin)[rows, col],
                     clearance_model.point_distances(pos - lift * nrm, kin)[rows, col]) - lift
    off = np.flatnonzero(np.abs(own) > SURFACE_TOL)
    if off.size:
        i = int(off[0])
        raise ConfigError(src, f"sensor '{skin.names[i]}'.position",
                          f"is {abs(own[i]) * 1000:.1f} mm {'inside' if own[i] < 0 else 'off'} link "
                          f"'{skin.link_names[i]}''s surface", f"a centre within {SURFACE_TOL * 1000:.0f} mm of it")
    # the outward normal: 4 mm along it, the link is about 4 mm away (cos 20° of it at least)
    step = 0.004
    ahead = clearance_model.point_distances(pos + step * nrm, kin)[rows, col]
    wrong = np.flatnonzero(ahead - own < step * NORMAL_SURFACE_COS - lift)
    if wrong.size:
        i = int(wrong[0])
        raise ConfigError(src, f"sensor '{skin.names[i]}'.normal", "does not point out of its link's surface",
                          "the outward surface normal")


# --- writing ------------------------------------------------------------------------------------------
def sensors_near_line(skin: SensorSkin, link: str, point: np.ndarray, direction: np.ndarray,
                      normal: np.ndarray, tol: float = 0.030) -> list[str]:
    """Names of ``skin``'s sensors on ``link`` facing ``normal`` (within 8°) whose centres lie within ``tol`` [m]
    of the line ``point + t·direction`` (link frame), ordered along it — e.g. the row under Fig. 6's pipe."""
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    rel = skin.position_in_link - np.asarray(point, float)
    t = rel @ direction
    off = np.linalg.norm(rel - np.outer(t, direction), axis=1)
    ok = (np.array([lk == link for lk in skin.link_names]) & (off <= tol)
          & (skin.normal_in_link @ np.asarray(normal, float) >= math.cos(math.radians(8.0))))
    idx = np.flatnonzero(ok)
    return [skin.names[i] for i in idx[np.argsort(t[idx])]]


def designed_skin_toml(result: DesignResult, title: str, notes: list[str] = (),
                       robot_name: str | None = None) -> str:
    """The designed skin as a skin TOML file (the format of
    :mod:`whap_console.core.sensor_skin`), with a header of its per-face covering radii and ``notes``."""
    skin = result.skin
    lines = [f"# {title}",
             "# Generated by whap_console.core.skin_design (minimax k-centre layout on the link surfaces; edge weight "
             + ", ".join(f"{k} {v:g}" for k, v in result.edge_weight.items()) + ").",
             "# Per-face covering radius (largest distance from a face point to its nearest sensor on the face) and",
             "# edge distance (the same from a point of the face's outline):"]
    for lay in result.layouts:
        lines.append(f"#   {lay.face.name} ({lay.face.link}): {lay.uv.shape[0]} sensors, {lay.radius * 1000:.1f} mm, "
                     f"edge {lay.edge * 1000:.1f} mm")
    lines.append(f"# Nearest-neighbour spacing {result.spacing[0] * 1000:.1f}–{result.spacing[1] * 1000:.1f} mm.")
    lines += [f"# {n}" for n in notes]
    lines += ["", "[skin]"]
    if robot_name:
        lines.append(f'robot = "{robot_name}"')
    lines += [f"disc_diameter = {skin.disc_diameter}", f"ring_inner_diameter = {skin.ring_inner_diameter}",
              f"ring_width = {skin.ring_width}", ""]
    for n, lk, p, a in zip(skin.names, skin.link_names, skin.position_in_link, skin.normal_in_link, strict=True):
        lines += ["[[sensor]]", f'name = "{n}"', f'link = "{lk}"',
                  "position = [" + ", ".join(f"{v:.6f}" for v in p) + "]",
                  "normal = [" + ", ".join(f"{v:.6f}" for v in a) + "]", ""]
    return "\n".join(lines)


def generate_optimised_puma_skin(path, template_path, fig6_row=None, progress=print,
                                 edge_weight: float | dict[str, float] | None = None) -> DesignResult:
    """Write the PUMA 560's default skin — the optimised layout: the paper's counts (27 on link 2, 22 on link 3) on
    the faces the first layout ``template_path`` marks, seed 0, the edge term with ``edge_weight`` (Eq. W;
    default :data:`EDGE_WEIGHTS`: 1.45 on the upper arm, 1 on the forearm, whose covering radius already binds at
    its outline) — to ``path``. Called by ``scripts/generate_puma_assets.py``.

    ``fig6_row``: a callable ``skin -> [sensor names]`` (:func:`whap_console.sim.scenes.fig6_sensors`), whose
    answer for the new layout the file's header names as the sensors under Fig. 6's pipe path."""
    from pathlib import Path

    from whap_console.core.clearance import ClearanceModel
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_skin import load_skin

    robot = RobotModel.puma560()
    clearance_model = ClearanceModel(robot)
    template = load_skin(template_path)
    if edge_weight is None:
        edge_weight = EDGE_WEIGHTS
    result = design_skin(robot, template, {"link2": 27, "link3": 22}, clearance_model, progress=progress,
                         edge_weight=edge_weight)
    check_layout(result.skin, robot, clearance_model, spacing_min=SPACING[0])
    notes = [f"The faces are those of {Path(template_path).name} (the first layout, kept for comparison)."]
    if fig6_row is not None:
        row = fig6_row(result.skin)
        notes.append("Fig. 6's pipe runs along the forearm's inner face over " + (", ".join(row) if row else
                                                                                  "no sensor") + ".")
    text = designed_skin_toml(result, "WHAP sensor skin of the PUMA 560 (the default): the paper's counts (27 on "
                              "link 2, 22 on link 3) and 50–120 mm spacing, the smallest covering radius found"
                              + (" with the face edges weighted." if any(w != 1.0 for w in
                                                                          result.edge_weight.values()) else "."),
                              notes, "puma560")
    Path(path).write_text(text)
    if progress:
        for n in notes:
            progress(n)
    return result
