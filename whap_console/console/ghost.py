"""What the filter does, drawn in the scene (beyond the paper: a visualisation of Eq. 14 at work).

* **Ghost arm** — a translucent copy of the arm where the *commanded* (unfiltered) joint velocity would take it
  a short time ahead: ``q_ghost = q + q̇_ref · τ`` (``τ`` = :data:`LOOKAHEAD` ≈ 0.5 s; ``q̇_ref`` [rad/s] is Eq. 4's
  inverse-Jacobian solution before the WHAP filter), clipped to the joint limits and posed with the robot
  model's :meth:`~whap_console.core.robot_model.RobotModel.kinematics`. Where the filter holds a joint back the
  ghost runs ahead of the arm; where it does not, the ghost and the arm move together.
* **Estimate rays** — for every valid sensor that sees something within ``d_max``, a segment from the sensor
  along its outward normal (its approach vector, Eq. 15-16) as long as its distance estimate (Eq. 9 inverted),
  coloured like its disk: the obstacle the controller assumes (Eq. 15-16 put it on the sensor's axis).

Both are off by default (panel checkbox *Show what the filter does*); :class:`FilterView` updates them from a
snapshot on the console's UI thread.
"""

from __future__ import annotations

import numpy as np

from whap_console.console.scene import load_link_visuals, set_pose
from whap_console.core.rotations import pose_from_transform, poses_from_se3

LOOKAHEAD = 0.5  # [s] τ: how far ahead the ghost shows the commanded motion
GHOST_COLOR = (90, 160, 255)
GHOST_OPACITY = 0.28
MIN_SPEED = 1e-4  # [rad/s] below this |q̇_ref| the ghost is hidden (it would sit inside the arm)


def ghost_configuration(q: np.ndarray, qd_ref: np.ndarray, q_lower: np.ndarray, q_upper: np.ndarray,
                        tau: float = LOOKAHEAD) -> np.ndarray:
    """``(n,)`` [rad]: ``q + q̇_ref · τ`` clipped to the joint limits (the commanded motion ``τ`` [s] ahead)."""
    g = np.asarray(q, float) + np.asarray(qd_ref, float) * float(tau)
    return np.clip(g, q_lower, q_upper)


def estimate_segments(positions: np.ndarray, normals: np.ndarray, estimate: np.ndarray, valid: np.ndarray,
                      d_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Segments ``(k, 2, 3)`` [m] from each seeing sensor along its normal, ``estimate`` [m] long, and the
    indices ``(k,)`` of those sensors (valid and ``estimate ≤ d_max``)."""
    est = np.asarray(estimate, float)
    idx = np.flatnonzero(np.asarray(valid, bool) & np.isfinite(est) & (est <= d_max))
    p0 = positions[idx]
    p1 = p0 + normals[idx] * np.maximum(est[idx], 0.0)[:, None]
    return np.stack([p0, p1], axis=1), idx


class FilterView:
    """The ghost arm and the estimate rays of one :class:`~whap_console.console.scene.SceneView`."""

    def __init__(self, scene):
        self.scene = scene
        self.visible = False
        self.frames: dict[str, object] = {}
        self.rays = None
        self._shown = False
        self.ghost_q: np.ndarray | None = None
        self.ray_sensors: np.ndarray = np.zeros(0, int)

    def build(self) -> None:
        sc, robot = self.scene.server.scene, self.scene.robot
        visuals = load_link_visuals(robot.urdf_path)
        for link in self.scene._moving_links:
            frame = sc.add_frame(f"/ghost/{link}", show_axes=False, visible=False)
            for k, (v, f, origin, _rgb) in enumerate(visuals.get(link, [])):
                wxyz, pos = pose_from_transform(origin)
                sc.add_mesh_simple(f"/ghost/{link}/visual{k}", v, f, color=GHOST_COLOR, opacity=GHOST_OPACITY,
                                   wxyz=wxyz, position=pos, flat_shading=False, cast_shadow=False,
                                   receive_shadow=False)
            self.frames[link] = frame
        self.rays = sc.add_line_segments("/estimates", points=np.zeros((1, 2, 3), np.float32),
                                         colors=(0, 0, 0), thickness=0.003, visible=False)

    def update(self, snap, rgb: np.ndarray | None, d_max: float) -> None:
        """Pose the ghost and draw the rays for snapshot ``snap`` (``rgb`` ``(m, 3)``: the disks' colours)."""
        scene = self.scene
        robot = scene.robot
        show_ghost = self.visible and snap is not None and float(np.max(np.abs(snap.qd_ref), initial=0.0)) > MIN_SPEED
        if show_ghost:
            q = np.asarray(snap.q, float)[scene._q_index]
            qd = np.asarray(snap.qd_ref, float)[scene._q_index]
            self.ghost_q = ghost_configuration(q, qd, robot.q_lower, robot.q_upper)
            poses = poses_from_se3(robot.kinematics(self.ghost_q).frame_placements(scene._moving_frame_ids))
            for n, (w, p) in zip(scene._moving_links, poses, strict=False):
                set_pose(self.frames[n], w, p)
        else:
            self.ghost_q = None
        for frame in self.frames.values():
            if frame.visible != show_ghost:
                frame.visible = show_ghost
        show_rays = False
        if self.visible and snap is not None:
            kin = robot.kinematics(np.asarray(snap.q, float)[scene._q_index])
            pos, nrm = scene.skin.world_poses(kin)
            valid = getattr(snap, "valid", np.ones(scene.skin.count, bool))
            seg, idx = estimate_segments(pos, nrm, snap.distance_estimate, valid, d_max)
            self.ray_sensors = idx
            if idx.size:
                show_rays = True
                cols = np.zeros((idx.size, 2, 3), np.uint8)
                if rgb is not None:
                    cols[:] = np.asarray(rgb, np.uint8)[idx][:, None, :]
                self.rays.points = seg.astype(np.float32)
                self.rays.colors = cols
        else:
            self.ray_sensors = np.zeros(0, int)
        if self.rays.visible != show_rays:
            self.rays.visible = show_rays
