"""The obstacle editor: gizmo drags, the orientation field, new obstacles in view, Reset scene, download.

Every change goes to the control loop (:mod:`whap_console.sim.loop`): a drag and an orientation edit are
:class:`DragMove` values coalesced into one loop command per cycle (the latest pose of each obstacle wins); the
loop's ``obstacles`` scene event brings the result back (:meth:`ObstacleEditor.apply_events`), so the editor's
list is the simulation's as last reported, never a second owner.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from whap_console.console import camera as camera_mod
from whap_console.core.errors import ConfigError
from whap_console.core.obstacles import Obstacle
from whap_console.core.rotations import rotation_from_wxyz, validated_pose
from whap_console.sim.loop import Call, ControlLoop, UpdateObstacle

OBSTACLE_KINDS = {"pipe": "cylinder", "sphere": "sphere", "box": "box", "plate": "plate"}


@dataclass(frozen=True)
class DragMove:
    """The latest requested pose of one obstacle (a drag or an orientation edit).

    Attributes:
        position: ``(3,)`` [m] in the world, or None to keep it.
        rotation: ``(3, 3)`` obstacle-to-world rotation, or None to keep it (spheres never rotate).
    """

    position: tuple | None
    rotation: np.ndarray | None


def rotation_from_rpy_deg(rpy_deg) -> np.ndarray:
    """``(3, 3)`` rotation from roll, pitch, yaw [deg] about the fixed world x, y, z axes (applied in that
    order: ``R = Rz(yaw) Ry(pitch) Rx(roll)``, the URDF ``rpy`` convention)."""
    rpy = np.asarray(rpy_deg, float).reshape(3)
    if not np.all(np.isfinite(rpy)):
        raise ConfigError(None, "orientation", f"got {tuple(rpy)}", "finite roll, pitch, yaw [deg]")
    return Rotation.from_euler("xyz", rpy, degrees=True).as_matrix()


def rpy_deg_from_rotation(rotation: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw [deg] of a rotation (the inverse of :func:`rotation_from_rpy_deg`)."""
    return tuple(float(v) for v in Rotation.from_matrix(np.asarray(rotation, float)).as_euler("xyz", degrees=True))


class ObstacleEditor:
    """The obstacles as the console last saw them, and every edit of them (posted to the loop)."""

    def __init__(self, app, obstacles: list[Obstacle]):
        self.app = app
        self.obstacles: list[Obstacle] = [o.copy() for o in obstacles]
        self.initial: list[Obstacle] = [o.copy() for o in obstacles]  #: the scenario's, for Reset scene
        self._moves: dict[str, DragMove] = {}
        self._moves_lock = threading.Lock()
        self._moves_posted = False
        self._counter = 0
        self._spawn_lock = threading.Lock()
        self._spawn_clearance = None  # the editor's own ClearanceModel, for spawn_position

    def find(self, name: str | None) -> Obstacle | None:
        return next((o for o in self.obstacles if o.name == name), None)

    def apply_events(self, events) -> bool:
        """UI thread: take the last ``obstacles`` scene event of ``events``; True when the list changed."""
        obstacles = None
        for ev in events:
            if ev and ev[0] == "obstacles":
                obstacles = ev[1]
        if obstacles is None:
            return False
        self.obstacles = [o.copy() for o in obstacles]
        return True

    # --- drags and orientation -------------------------------------------------------------------------------
    def on_drag(self, name: str, client_id, phase: str, wxyz: np.ndarray, position: np.ndarray) -> bool:
        """A gizmo moved (viser event loop). Accepted from the driver only (:meth:`Console.may_drive`);
        coalesced into one loop command."""
        if not self.app.may_drive(client_id):
            return False
        try:  # a NaN or non-unit quaternion, or a position far out, never reaches the loop
            wxyz, position = validated_pose(wxyz, position)
        except ConfigError:
            return False
        self.post_move(name, DragMove(tuple(float(v) for v in position), rotation_from_wxyz(wxyz)))
        return True

    def set_orientation(self, name: str, rpy_deg) -> bool:
        """The orientation field: roll, pitch, yaw [deg] (:func:`rotation_from_rpy_deg`), applied through the
        loop like a drag. False (nothing posted) for non-finite angles or a sphere."""
        o = self.find(name)
        if o is None or o.kind == "sphere":
            return False
        try:
            rot = rotation_from_rpy_deg(rpy_deg)
        except ConfigError:
            return False
        self.post_move(name, DragMove(None, rot))
        return True

    def post_move(self, name: str, move: DragMove) -> None:
        with self._moves_lock:
            old = self._moves.get(name)
            if old is not None:  # keep what this move leaves unchanged
                move = DragMove(move.position if move.position is not None else old.position,
                                move.rotation if move.rotation is not None else old.rotation)
            self._moves[name] = move
            post = not self._moves_posted
            self._moves_posted = True
        if post:
            self.app.loop.post(Call(self._apply_moves, "obstacle drag"))

    def _apply_moves(self, loop: ControlLoop) -> None:
        """Loop thread: apply the latest pose of every moved obstacle."""
        with self._moves_lock:
            moves, self._moves = self._moves, {}
            self._moves_posted = False
        for name, mv in moves.items():
            o = next((x for x in loop.sim.obstacles if x.name == name), None)
            if o is not None:
                UpdateObstacle(name, position_in_world=mv.position,
                               rotation_obstacle_to_world=None if o.kind == "sphere" else mv.rotation).apply(loop)

    # --- the scene -----------------------------------------------------------------------------------------
    def reset_scene(self) -> None:
        """Obstacles back to the scenario's (the arm stays where it is)."""
        obstacles = [o.copy() for o in self.initial]
        self.app.loop.post(Call(lambda loop: loop.sim.set_obstacles([o.copy() for o in obstacles]), "reset scene"))

    def new_obstacle(self, label: str, camera: tuple | None = None) -> Obstacle:
        """A new obstacle of GUI kind ``label`` (pipe, sphere, box, plate) with a unique name, in front of the
        ``camera`` ``(position, look_at)`` [m] of the browser that asked (default: the initial camera), clear of
        the arm by more than d_max and not hidden behind it (:func:`~whap_console.console.camera.spawn_position`)."""
        app = self.app
        names = {o.name for o in self.obstacles}
        while True:
            self._counter += 1
            name = f"{label}{self._counter}"
            if name not in names:
                break
        cam_pos, look = camera if camera is not None else app.initial_camera()
        cam_pos, look = np.asarray(cam_pos, float), np.asarray(look, float)
        facing = cam_pos - look
        facing[2] = 0.0
        facing = facing / np.linalg.norm(facing) if np.linalg.norm(facing) > 1e-6 else np.array([-1.0, 0.0, 0.0])
        if label == "pipe":
            o = Obstacle.cylinder(name, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.03, 0.4)
        elif label == "sphere":
            o = Obstacle.sphere(name, (0.0, 0.0, 0.0), 0.06)
        elif label == "box":
            o = Obstacle.box(name, (0.0, 0.0, 0.0), (0.15, 0.15, 0.15))
        else:
            o = Obstacle.plate(name, (0.0, 0.0, 0.0), tuple(facing), 0.4, 0.4, 0.01)
        robot = app.sim.robot
        with self._spawn_lock:
            if self._spawn_clearance is None:
                from whap_console.core.clearance import ClearanceModel

                self._spawn_clearance = ClearanceModel(robot)
            snap = app.loop.latest()
            q = snap.q if snap is not None else app.start_configuration()
            o.position_in_world = camera_mod.spawn_position(
                robot, q, self._spawn_clearance, cam_pos, look, camera_mod.obstacle_radius(o),
                app.calibration.d_max, self.obstacles)
        return o

    def download_scenario(self, client) -> None:
        """Send the simulation's scene as a scenario file to ``client`` (built in the loop thread)."""
        from whap_console.io import scenario as scenario_io

        def fn(loop: ControlLoop) -> None:
            sc = scenario_io.scenario_from_simulation(loop.sim, name="saved", description="saved from whap-console")
            client.send_file_download("whap_scene.toml", scenario_io.scenario_to_toml(sc).encode("utf-8"))

        self.app.loop.post(Call(fn, "download scenario"))
