"""The 3-D scene of the console: robot links, the sensor skin, obstacles with gizmos, the clearance line.

Cost model (measured, see DEVELOPERS.md and :mod:`whap_console.console.bench_scene`):

* Each link's visual mesh is sent **once**, as a child of one frame node per link (``/robot/<link>``). A live
  update sets only the link frames' ``position`` / ``wxyz`` from pinocchio placements (FK ~5 µs); no
  ``ViserUrdf.update_cfg`` (~0.8 ms).
* The sensors of a link are one ``batched_meshes_simple`` node (disc + ring geometry at true size) under the
  link frame, so they follow the link for free; a live update changes only ``batched_colors`` (~50 µs
  instead of ~2.5 ms for separate meshes).
* Unchanged poses and colours are not re-sent.
* Link poses are written through :func:`set_pose`, viser's public setters only.

Measured here (``python -m whap_console.console.bench_scene``): one full update (7 moving link frames + 49 colours,
both changing) ≈ 0.23 ms median on the server.

The scene is shared by every browser (viser's server-level scene), except the one obstacle gizmo: it exists in
the driver's own scene only, on the selected obstacle (:meth:`SceneView.set_gizmo`; viewers get none), under the
obstacle frame's name (``/obstacles/<id>``), so the obstacle's shape follows the drag in the driver's browser at
once. The application still decides whether a drag is accepted (``on_drag``); a refused one snaps back.
Obstacle shapes and sensor disks are clickable (``on_pick``: select an obstacle, read a sensor).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from whap_console.console import colors
from whap_console.core.obstacles import Obstacle
from whap_console.core.robot_model import RobotModel
from whap_console.core.rotations import (
    pose_from_transform,
    poses_from_se3,
    wxyz_from_rotation,
    wxyz_z_along,
)

DISC_SEGMENTS = 28
SENSOR_LIFT = 0.0008  # [m] disks drawn this far above the link surface (no z-fighting)
#: [m] size of the obstacle gizmo. Small enough that at the default zoom (~1.8 m away) the arrows sit on the
#: obstacle and a mouse pixel moves it ~1-2 mm along an arrow seen side-on.
GIZMO_SCALE = 0.15


# --- pose writes -----------------------------------------------------------------------------------------------
def set_pose(handle, wxyz, position) -> None:
    """Set a scene node's pose through viser's public setters (an unchanged value sends nothing).

    No private shortcut: writing viser's handle state and queueing its messages directly saved ~60 µs per node
    (public ~86 µs vs ~28 µs per node, measured on this 2-core machine under load), ~0.35 ms per arm update at
    the scene's 30 Hz, ~1 % of a core; not worth depending on viser's internals."""
    handle.wxyz = tuple(map(float, wxyz))
    handle.position = tuple(map(float, position))


# --- geometry helpers ------------------------------------------------------------------------------------------
def sensor_geometry(disc_diameter: float, ring_inner_diameter: float, ring_width: float,
                    segments: int = DISC_SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` and faces ``(F, 3)`` of one WHAP sensor: a disc and a concentric ring in the local
    xy plane (normal +z), true size [m]."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    c, s = np.cos(a), np.sin(a)
    r_disc = disc_diameter / 2
    r_in = ring_inner_diameter / 2
    r_out = r_in + ring_width
    verts = [np.zeros((1, 3))]
    verts.append(np.stack([r_disc * c, r_disc * s, np.zeros(segments)], axis=1))
    verts.append(np.stack([r_in * c, r_in * s, np.zeros(segments)], axis=1))
    verts.append(np.stack([r_out * c, r_out * s, np.zeros(segments)], axis=1))
    v = np.concatenate(verts)
    i = np.arange(segments)
    j = (i + 1) % segments
    disc = np.stack([np.zeros(segments, int), 1 + i, 1 + j], axis=1)
    inner, outer = 1 + segments, 1 + 2 * segments
    ring = np.concatenate([np.stack([inner + i, outer + i, outer + j], axis=1),
                           np.stack([inner + i, outer + j, inner + j], axis=1)])
    return v.astype(np.float32), np.concatenate([disc, ring]).astype(np.uint32)


def annulus_geometry(r_in: float, r_out: float, segments: int = DISC_SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a flat ring ``r_in`` < r < ``r_out`` [m] in the local xy plane (the highlight)."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    c, s = np.cos(a), np.sin(a)
    v = np.concatenate([np.stack([r_in * c, r_in * s, np.zeros(segments)], axis=1),
                        np.stack([r_out * c, r_out * s, np.zeros(segments)], axis=1)])
    i = np.arange(segments)
    j = (i + 1) % segments
    f = np.concatenate([np.stack([i, segments + i, segments + j], axis=1), np.stack([i, segments + j, j], axis=1)])
    return v.astype(np.float32), f.astype(np.uint32)


def obstacle_geometry(obstacle: Obstacle) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of an obstacle in its own frame (cylinder axis = local z, plate normal = local z)."""
    import trimesh

    if obstacle.kind == "sphere":
        m = trimesh.creation.icosphere(subdivisions=3, radius=obstacle.radius)
    elif obstacle.kind == "cylinder":
        m = trimesh.creation.cylinder(radius=obstacle.radius, height=obstacle.length, sections=40)
    else:
        m = trimesh.creation.box(extents=obstacle.extents)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32)


def _size_key(o: Obstacle) -> tuple:
    return (o.kind, round(o.radius, 6), round(o.length, 6), tuple(np.round(o.extents, 6)))


def load_link_visuals(urdf_path: str | Path) -> dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray, tuple]]]:
    """``{link: [(vertices (V,3), faces (F,3), transform_visual_to_link (4,4), rgb)]}`` from the URDF's visuals
    (yourdfpy parses the URDF; meshes are loaded with trimesh; box/cylinder/sphere primitives are meshed)."""
    import trimesh
    import yourdfpy

    urdf_path = Path(urdf_path)
    u = yourdfpy.URDF.load(str(urdf_path), build_scene_graph=False, load_meshes=False)
    materials = {m.name: m for m in (u.robot.materials or [])}
    out: dict[str, list] = {}
    for link in u.robot.links:
        for vis in link.visuals:
            g = vis.geometry
            if g.mesh is not None:
                fn = g.mesh.filename
                for prefix in ("package://", "file://"):
                    if fn.startswith(prefix):
                        fn = fn[len(prefix):]
                path = Path(fn) if Path(fn).is_absolute() else urdf_path.parent / fn
                mesh = trimesh.load(str(path), force="mesh")
                if g.mesh.scale is not None:
                    mesh.apply_scale(np.broadcast_to(np.asarray(g.mesh.scale, float), (3,)))
            elif g.box is not None:
                mesh = trimesh.creation.box(extents=g.box.size)
            elif g.cylinder is not None:
                mesh = trimesh.creation.cylinder(radius=g.cylinder.radius, height=g.cylinder.length)
            elif g.sphere is not None:
                mesh = trimesh.creation.icosphere(radius=g.sphere.radius)
            else:
                continue
            rgb = colors.LINK_COLORS.get(link.name, colors.LINK_DEFAULT)
            mat = vis.material
            if mat is not None:
                color = mat.color if mat.color is not None else getattr(materials.get(mat.name), "color", None)
                if color is not None:
                    rgb = tuple(int(round(255 * c)) for c in np.asarray(color.rgba)[:3])
            origin = np.eye(4) if vis.origin is None else np.asarray(vis.origin, float)
            out.setdefault(link.name, []).append(
                (np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32), origin, rgb))
    return out


# --- the scene -------------------------------------------------------------------------------------------------
class SceneView:
    """Builds and updates the shared 3-D scene.

    Args:
        server: the ``viser.ViserServer``.
        robot: the simulation's :class:`RobotModel`, used read-only (it holds no configuration: the scene
            computes its own :class:`~whap_console.core.kinematics.KinematicState` per update, so it never
            touches the loop thread's). Joint values are mapped from the simulation's joint order by name
            (``sim_joint_names``).
        skin: the sensor skin; calibration: ``c_min``/``c_max`` per sensor; v_far: reading with nothing near.

    Thread safety: call :meth:`update`, :meth:`set_obstacles` etc. from one thread (the console's UI thread).
    """

    def __init__(self, server, robot: RobotModel, skin, calibration, v_far: float,
                 sim_joint_names: list[str] | None = None):
        self.server = server
        self.robot = robot
        self.skin = skin
        self.c_min = np.asarray(calibration.c_min, float)
        self.c_max = np.asarray(calibration.c_max, float)
        self.v_far = float(v_far)
        names = sim_joint_names or robot.joint_names
        missing = [j for j in robot.joint_names if j not in names]
        if missing:
            raise ValueError(f"the simulation has no joint(s) {missing}")
        self._q_index = np.array([names.index(j) for j in robot.joint_names])  # by name, never by position
        self._lock = threading.RLock()
        self.link_frames: dict[str, object] = {}
        self._moving_links: list[str] = []
        self._moving_frame_ids: list[int] = []
        self.sensor_batches: dict[str, tuple[object, np.ndarray]] = {}
        self.obstacle_nodes: dict[str, dict] = {}
        self._obstacle_ids = 0
        self._last_q: np.ndarray | None = None
        self._last_rgb: np.ndarray | None = None
        self.clearance_line = None
        self.show_clearance = False
        self.selected: str | None = None
        self.link_meshes: dict[str, list[tuple[object, tuple]]] = {}  # link -> [(mesh handle, its own colour)]
        self.contact: tuple[str, str] | None = None  # (link, obstacle) shown in the contact colour
        self.dragging: dict[str, int] = {}  # obstacle name -> client id dragging it
        self.on_drag: Callable[[str, int | None, str, np.ndarray, np.ndarray], bool] | None = None
        #: ``on_pick(client_id, kind, name, index)``: a click on an obstacle ("obstacle", its name, None) or on a
        #: sensor disk ("sensor", the sensor's name, its skin index)
        self.on_pick: Callable[[int, str, str, int | None], None] | None = None
        self._gizmo: dict | None = None
        self._highlights: dict[int, tuple[int, object]] = {}  # client id -> (sensor index, ring handle)
        self.updates = 0

    # --- building ----------------------------------------------------------------------------------------------
    def build(self) -> None:
        sc = self.server.scene
        sc.set_up_direction("+z")
        sc.add_grid("/ground", width=3.0, height=3.0, cell_size=0.1, section_size=0.5, plane="xy",
                    cell_color=(215, 215, 215), section_color=(170, 170, 170))
        visuals = load_link_visuals(self.robot.urdf_path)
        links = [l for l in self.robot.link_names if l in visuals or l in self.skin.links
                 or l == self.robot.tool_frame]
        for link in links:
            frame = sc.add_frame(f"/robot/{link}", show_axes=(link == self.robot.tool_frame),
                                 axes_length=0.07, axes_radius=0.004)
            self.link_frames[link] = frame
            for k, (v, f, origin, rgb) in enumerate(visuals.get(link, [])):
                wxyz, pos = pose_from_transform(origin)
                h = sc.add_mesh_simple(f"/robot/{link}/visual{k}", v, f, color=rgb, wxyz=wxyz, position=pos,
                                       flat_shading=False, cast_shadow=False, receive_shadow=False)
                self.link_meshes.setdefault(link, []).append((h, rgb))
        sv, sf = sensor_geometry(self.skin.disc_diameter, self.skin.ring_inner_diameter, self.skin.ring_width)
        for link, idx in self.skin.indices_by_link.items():
            idx = np.arange(self.skin.count)[idx]  # a slice or an index array -> index array
            if link not in self.link_frames:
                self.link_frames[link] = sc.add_frame(f"/robot/{link}", show_axes=False)
            nrm = self.skin.normal_in_link[idx]
            pos = self.skin.position_in_link[idx] + SENSOR_LIFT * nrm
            handle = sc.add_batched_meshes_simple(
                f"/robot/{link}/sensors", sv, sf, batched_wxyzs=wxyz_z_along(nrm).astype(np.float32),
                batched_positions=pos.astype(np.float32),
                batched_colors=np.tile(np.array(colors.RAMP_STOPS[0][1], np.uint8), (idx.size, 1)),
                side="double", lod="off", cast_shadow=False, receive_shadow=False, material="standard")
            self.sensor_batches[link] = (handle, idx)
            self._bind_sensor_pick(handle, idx)
        # links whose placement depends on q (the others are posed once)
        lo = np.where(np.isfinite(self.robot.q_lower), self.robot.q_lower, -np.pi)
        hi = np.where(np.isfinite(self.robot.q_upper), self.robot.q_upper, np.pi)
        qa, qb = lo * 0.3 + hi * 0.7, lo * 0.6 + hi * 0.4
        ka, kb = self.robot.kinematics(qa), self.robot.kinematics(qb)
        ta = {n: ka.transform_link_to_world(n) for n in self.link_frames}
        self._moving_links = [n for n in self.link_frames
                              if not np.allclose(ta[n], kb.transform_link_to_world(n))]
        for n in self.link_frames:
            if n not in self._moving_links:
                wxyz, pos = pose_from_transform(ta[n])
                set_pose(self.link_frames[n], wxyz, pos)
        self._moving_frame_ids = [self.robot.frame_id(n) for n in self._moving_links]
        self.clearance_line = sc.add_line_segments(
            "/clearance", points=np.zeros((1, 2, 3), np.float32), colors=colors.CLEARANCE_LINE,
            thickness=0.004, visible=False)
        self.update(np.zeros(self.robot.n) if self._last_q is None else self._last_q, None)

    # --- live update -------------------------------------------------------------------------------------------
    def sensor_rgb(self, readings: np.ndarray, faulted: np.ndarray | None = None,
                   bypassed: np.ndarray | None = None) -> np.ndarray:
        return colors.sensor_colors(readings, self.c_max, self.c_min, self.v_far, faulted, bypassed)

    def update(self, q_sim: np.ndarray, readings: np.ndarray | None, faulted: np.ndarray | None = None,
               bypassed: np.ndarray | None = None, closest_points: np.ndarray | None = None) -> None:
        """Pose the links for ``q_sim`` (the simulation's joint order) and colour the sensors by ``readings``.

        Messages go out grouped in one ``server.atomic()`` block. Unchanged poses/colours are not re-sent.
        """
        with self._lock, self.server.atomic():
            q_sim = np.asarray(q_sim, float)
            if self._last_q is None or not np.array_equal(q_sim, self._last_q):
                q = q_sim[self._q_index]
                poses = poses_from_se3(self.robot.kinematics(q).frame_placements(self._moving_frame_ids))
                for n, (w, p) in zip(self._moving_links, poses, strict=False):
                    set_pose(self.link_frames[n], w, p)
                self._last_q = q_sim.copy()
            if readings is not None:
                rgb = self.sensor_rgb(readings, faulted, bypassed)
                last = self._last_rgb
                if last is None or np.max(np.abs(rgb.astype(np.int16) - last)) > 1:
                    for handle, idx in self.sensor_batches.values():
                        sub = rgb[idx]
                        if last is None or not np.array_equal(sub, last[idx]):
                            handle.batched_colors = sub
                    self._last_rgb = rgb
            line = self.clearance_line
            if line is not None:
                show = self.show_clearance and closest_points is not None
                if show:
                    pts = np.asarray(closest_points, np.float32).reshape(1, 2, 3)
                    if not np.array_equal(pts, line.points):
                        line.points = pts
                if line.visible != bool(show):
                    line.visible = bool(show)
            self.updates += 1

    # --- the highlighted sensor (per browser) -------------------------------------------------------------------
    def set_highlight(self, client, index: int | None) -> None:
        """Ring sensor ``index`` (None: no ring) in ``client``'s own scene: a flat ring around its disk, under its
        link's frame, so it follows the arm with no per-step update. Other browsers keep their own."""
        with self._lock:
            cid = client.client_id
            old = self._highlights.get(cid)
            if old is not None and old[0] == index:
                return
            if old is not None:
                self._highlights.pop(cid, None)
                with contextlib.suppress(Exception):  # the browser has gone
                    old[1].remove()
            if index is None:
                return
            link = self.skin.link_names[index]
            nrm = self.skin.normal_in_link[index]
            r_out = self.skin.ring_inner_diameter / 2 + self.skin.ring_width
            v, f = annulus_geometry(r_out + 0.004, r_out + 0.010)
            handle = client.scene.add_mesh_simple(
                f"/robot/{link}/highlight", v, f, color=colors.HIGHLIGHT, side="double",
                wxyz=wxyz_z_along(nrm[None, :])[0], position=self.skin.position_in_link[index] + 3 * SENSOR_LIFT * nrm,
                flat_shading=True, cast_shadow=False, receive_shadow=False)
            self._highlights[cid] = (int(index), handle)

    def highlight_of(self, client_id: int) -> int | None:
        """The sensor ringed in ``client_id``'s scene, or None."""
        with self._lock:
            h = self._highlights.get(client_id)
            return None if h is None else h[0]

    def forget_client(self, client_id: int) -> None:
        with self._lock:
            self._highlights.pop(client_id, None)

    # --- obstacles ---------------------------------------------------------------------------------------------
    def set_obstacles(self, obstacles: list[Obstacle]) -> None:
        """Make the scene's obstacles match ``obstacles`` (add, remove, move, resize).

        Every browser sees each obstacle as a frame (``/obstacles/o<k>``, shared scene) with its shape as a child;
        the shape is clickable (:attr:`on_pick`). The one gizmo lives in the driver's own scene under the same
        name (:meth:`set_gizmo`): viser shows a client's variant of a node instead of the shared one, so the shape
        follows the driver's drag at once while viewers have nothing to drag.
        """
        sc = self.server.scene
        with self._lock:
            wanted = {o.name: o for o in obstacles}
            for name in [n for n in self.obstacle_nodes if n not in wanted]:
                node = self.obstacle_nodes.pop(name)
                node["frame"].remove()
                self.dragging.pop(name, None)
                if self._gizmo is not None and self._gizmo["name"] == name:
                    self._remove_gizmo()
            for name, o in wanted.items():
                node = self.obstacle_nodes.get(name)
                wxyz = wxyz_from_rotation(o.rotation_obstacle_to_world)
                if node is None:
                    self._obstacle_ids += 1
                    path = f"/obstacles/o{self._obstacle_ids}"
                    frame = sc.add_frame(path, show_axes=False, wxyz=wxyz, position=o.position_in_world)
                    node = dict(path=path, frame=frame, shape=None, size=None, obstacle=o)
                    self.obstacle_nodes[name] = node
                node["obstacle"] = o
                if node["size"] != _size_key(o):
                    if node["shape"] is not None:
                        node["shape"].remove()
                    v, f = obstacle_geometry(o)
                    node["shape"] = sc.add_mesh_simple(
                        node["path"] + "/shape", v, f, color=self._obstacle_color(name, o), flat_shading=False,
                        cast_shadow=False, receive_shadow=False)
                    node["pickable"] = False
                    node["size"] = _size_key(o)
                node["frame"].wxyz = wxyz
                node["frame"].position = o.position_in_world
                g = self._gizmo
                if g is not None and g["name"] == name and name not in self.dragging:  # never fight a drag
                    g["handle"].wxyz = wxyz
                    g["handle"].position = o.position_in_world
            self.select(self.selected if self.selected in wanted else None)
            self._update_pickable()

    def _update_pickable(self) -> None:
        """Every obstacle shape is clickable except the one under the gizmo: a clickable mesh under the gizmo
        takes the mouse press in the browser, and the gizmo never sees its drag start."""
        g = self._gizmo
        for name, node in self.obstacle_nodes.items():
            want = g is None or g["name"] != name
            shape = node["shape"]
            if shape is None or node.get("pickable") == want:
                continue
            if want:
                self._bind_pick(name, shape)
            else:
                shape.remove_click_callback("all")
            node["pickable"] = want

    # --- the one gizmo ---------------------------------------------------------------------------------------
    def set_gizmo(self, client, name: str | None, rotate: bool = False) -> None:
        """Show the one gizmo on obstacle ``name`` in ``client``'s browser only (the driver), or none.

        ``rotate``: also the rotation rings (off by default: translate only, so a grab near the centre cannot
        tilt the obstacle). Spheres never rotate. Idempotent: an unchanged request sends nothing.
        """
        with self._lock:
            node = self.obstacle_nodes.get(name) if name is not None else None
            if client is None or node is None:
                self._remove_gizmo()
                self._update_pickable()
                return
            o = node["obstacle"]
            rotate = bool(rotate) and o.kind != "sphere"
            key = (client.client_id, name, rotate)
            if self._gizmo is not None and self._gizmo["key"] == key:
                return
            self._remove_gizmo()
            handle = client.scene.add_transform_controls(
                node["path"], scale=GIZMO_SCALE, line_width=2.0, depth_test=False,
                wxyz=wxyz_from_rotation(o.rotation_obstacle_to_world), position=o.position_in_world,
                disable_rotations=not rotate)
            self._gizmo = dict(key=key, name=name, handle=handle, client_id=client.client_id)
            self._bind_gizmo(name, handle)
            self._update_pickable()

    def _remove_gizmo(self) -> None:
        g, self._gizmo = self._gizmo, None
        if g is not None:
            self.dragging.pop(g["name"], None)
            with contextlib.suppress(Exception):  # the browser has gone (its scene with it)
                g["handle"].remove()

    @property
    def gizmo(self) -> tuple[int, str, bool] | None:
        """``(client id, obstacle name, rotate)`` of the shown gizmo, or None."""
        with self._lock:
            g = self._gizmo
            return None if g is None else g["key"]

    def _bind_sensor_pick(self, handle, idx: np.ndarray) -> None:
        @handle.on_click
        def _(event) -> None:
            k = event.instance_index
            if self.on_pick is not None and k is not None and 0 <= k < idx.size:
                i = int(idx[k])
                self.on_pick(event.client_id, "sensor", self.skin.names[i], i)

    def _bind_pick(self, name: str, shape) -> None:
        @shape.on_click
        def _(event) -> None:
            if self.on_pick is not None:
                self.on_pick(event.client_id, "obstacle", name, None)

    def _obstacle_color(self, name: str, o: Obstacle):
        if self.contact is not None and name == self.contact[1]:
            return colors.CONTACT
        return colors.OBSTACLE_SELECTED if name == self.selected else colors.OBSTACLE_COLORS.get(o.kind, (128,) * 3)

    def set_contact(self, contact) -> None:
        """Show a latched contact (a :class:`~whap_console.sim.simulation.Contact` or None): the link and the
        obstacle in :data:`~whap_console.console.colors.CONTACT`, back to their own colours when it clears."""
        key = None if contact is None else (contact.link, contact.obstacle)
        if key == self.contact:
            return
        with self._lock, self.server.atomic():
            old, self.contact = self.contact, key
            for link in {k[0] for k in (old, key) if k is not None}:
                for handle, rgb in self.link_meshes.get(link, ()):
                    handle.color = colors.CONTACT if key is not None and link == key[0] else rgb
            for name in {k[1] for k in (old, key) if k is not None}:
                node = self.obstacle_nodes.get(name)
                if node is not None and node["shape"] is not None:
                    node["shape"].color = self._obstacle_color(name, node["obstacle"])

    def select(self, name: str | None) -> None:
        with self._lock:
            self.selected = name
            for n, node in self.obstacle_nodes.items():
                if node["shape"] is not None:
                    node["shape"].color = self._obstacle_color(n, node["obstacle"])

    def revert_obstacle(self, name: str) -> None:
        """Put the gizmo back to the obstacle's simulated pose (a refused drag snaps back at once)."""
        with self._lock:
            node = self.obstacle_nodes.get(name)
            g = self._gizmo
            if node is None or g is None or g["name"] != name:
                return
            o = node["obstacle"]
            wxyz = tuple(map(float, wxyz_from_rotation(o.rotation_obstacle_to_world)))
            pos = tuple(map(float, o.position_in_world))
            set_pose(g["handle"], wxyz, pos)  # the handle holds the dropped pose: this sends the simulated one

    def _bind_gizmo(self, name: str, gizmo) -> None:
        # async: runs on viser's event loop in message order (thread-pool callbacks may reorder start/end)
        @gizmo.on_update
        async def _(event) -> None:
            cid = event.client_id
            phase = event.phase
            wxyz = np.array(event.target.wxyz, float)
            pos = np.array(event.target.position, float)
            ok = self.on_drag(name, cid, phase, wxyz, pos) if self.on_drag is not None else False
            with self._lock:
                if phase == "start" and ok:
                    self.dragging[name] = cid
                elif phase == "end":
                    self.dragging.pop(name, None)
                node = self.obstacle_nodes.get(name)
                if ok and node is not None:  # the viewers see the drag too
                    node["frame"].wxyz = wxyz
                    node["frame"].position = pos
            if not ok:
                # after viser's own handler has finished: it re-broadcasts the dragged pose under the same
                # redundancy key right after this callback (excluding the dragging browser), which would
                # replace a snap-back queued here, so the browser would keep the dropped pose
                asyncio.get_running_loop().call_soon(self.revert_obstacle, name)
