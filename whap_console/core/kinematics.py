"""The arm's kinematics at one configuration, computed once and then only queried.

In the spirit of pink's ``Configuration``: :meth:`RobotModel.kinematics(q) <whap_console.core.robot_model.
RobotModel.kinematics>` runs pinocchio's forward kinematics, all joint Jacobians and the frame placements
*once* for ``q`` ``(n,)`` and returns a :class:`KinematicState`; everything a control step needs at ``q`` is a
query on it — link placements for the skin (``world_poses``), link Jacobians ``J_ql`` for the sensor Jacobian
(Eq. 15), the end-effector Jacobian ``J_e`` for the inverse kinematics (Eq. 1, 4), joint placements for the
clearance. The robot model itself holds no configuration and is never mutated, so any number of states (of
one model, in any thread) coexist: a tool that probes other poses makes its own states and leaves the
simulation's alone.

Each state owns its pinocchio ``Data`` (nobody else writes it). Allocating a ``Data`` costs ~15 µs, five times
the FK itself, so a dropped state hands its buffer back to its model for the next state (CPython frees the
state as soon as its last reference goes).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from whap_console.core.errors import ConfigError, ModelError

_frame_jacobian, _LOCAL = pin.getFrameJacobian, pin.LOCAL

#: spare pinocchio Data buffers kept per model (a step keeps one or two states alive at a time)
_SPARE_LIMIT = 8


class KinematicState:
    """Kinematics of ``robot`` at ``q``: computed at construction, read-only afterwards.

    Do not construct directly: use :meth:`RobotModel.kinematics`. Queries return fresh arrays or memoised
    ones (a link's placement and local Jacobian are computed on first use and then reused by the skin, the
    sensor Jacobian and the tangential Jacobian of the same step): treat every returned array as read-only.
    (They are not flagged read-only: on this hot path the flag costs as much as the query.)

    Attributes:
        robot: the :class:`~whap_console.core.robot_model.RobotModel` (read-only: names, limits, frame ids).
        q: ``(n,)`` the configuration [rad] ([m] for a prismatic joint), the state's own copy.
    """

    __slots__ = ("robot", "q", "_data", "_omf", "_placements", "_local_jacobians", "memo")

    def __init__(self, robot, q: np.ndarray, data):
        self.robot = robot
        self.q = q
        self._data = data
        self._omf = data.oMf  # pinocchio builds this wrapper anew on every attribute access
        self._placements: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._local_jacobians: dict[str, np.ndarray] = {}
        self.memo: dict = {}  # what others derive from this state once (a skin's world poses), by their key

    def __del__(self):
        try:
            spare = self.robot._spare_data
            if len(spare) < _SPARE_LIMIT:
                spare.append(self._data)
        except Exception:  # interpreter shutdown: nothing to recycle
            pass

    # --- placements ---------------------------------------------------------------------------------------
    def rotation_translation(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """``(3, 3)`` rotation and ``(3,)`` translation [m] of ``link`` in the world frame (memoised)."""
        rt = self._placements.get(link)
        if rt is None:
            m = self._omf[self.robot.frame_id(link)]  # pinocchio's indexing returns a copy
            rt = self._placements[link] = (m.rotation, m.translation)
        return rt

    def placements_homogeneous(self, frame_ids: tuple) -> tuple:
        """The ``(4, 4)`` world placements of the frames ``frame_ids`` (fresh arrays, one pinocchio call each: the
        skin's compiled world poses read ``R`` and ``t`` from them)."""
        omf = self._omf
        return tuple([omf[f].homogeneous for f in frame_ids])

    def transform_link_to_world(self, link: str) -> np.ndarray:
        """``(4, 4)`` homogeneous placement of ``link`` in the world frame."""
        return self._omf[self.robot.frame_id(link)].homogeneous

    def frame_placements(self, frame_ids) -> list:
        """``pin.SE3`` world placements of the frames ``frame_ids`` (copies; the viser scene's fast path)."""
        omf = self._omf
        return [omf[i] for i in frame_ids]  # pinocchio's indexing returns a copy

    def tool_pose(self) -> np.ndarray:
        """``(4, 4)`` placement of the tool frame in the world."""
        return self._omf[self.robot.tool_frame_id].homogeneous

    # --- Jacobians ----------------------------------------------------------------------------------------
    def link_jacobian_local(self, link: str) -> np.ndarray:
        """``(6, n)`` J_ql of Eq. 15: the link's twist (v [m/s], ω [rad/s]) in its own frame per unit q̇
        (memoised)."""
        jac = self._local_jacobians.get(link)
        if jac is None:
            jac = self._local_jacobians[link] = pin.getFrameJacobian(self.robot.model, self._data,
                                                                     self.robot.frame_id(link), pin.LOCAL)
        return jac

    def link_jacobians_local(self, links: tuple, frame_ids: tuple) -> tuple:
        """:meth:`link_jacobian_local` of several links at once, ``frame_ids`` their frames (the fused control
        step's call: one Python layer less per link); memoised alike."""
        memo = self._local_jacobians
        if memo:  # some are there already: one by one, sharing them
            return tuple([self.link_jacobian_local(link) for link in links])
        model, data = self.robot.model, self._data
        jacs = tuple([_frame_jacobian(model, data, f, _LOCAL) for f in frame_ids])
        memo.update(zip(links, jacs, strict=True))
        return jacs

    def ee_jacobian(self, frame: str = "world") -> np.ndarray:
        """``(6, n)`` J_e of Eq. 1 for the tool frame (memoised: treat as read-only).

        ``frame="world"``: velocity of the tool point and angular velocity, both in world axes;
        ``frame="tool"``: both in the tool frame's own axes.
        """
        key = ("ee_jacobian", frame)
        jac = self.memo.get(key)
        if jac is not None:  # memoised (the operator of a campaign and the controller ask for it in one step)
            return jac
        if frame == "world":
            ref = pin.LOCAL_WORLD_ALIGNED
        elif frame == "tool":
            ref = pin.LOCAL
        else:
            raise ConfigError(None, "frame", f"unknown twist frame '{frame}'", "world | tool")
        jac = self.memo[key] = pin.getFrameJacobian(self.robot.model, self._data, self.robot.tool_frame_id, ref)
        return jac

    # --- collision geometry -------------------------------------------------------------------------------
    def update_geometry_placements(self, geom_model, geom_data) -> None:
        """World placements of ``geom_model``'s objects at this state into ``geom_data`` (the caller's own:
        :class:`~whap_console.core.clearance.ClearanceModel` owns its geometry data). Reads the state only."""
        pin.updateGeometryPlacements(self.robot.model, self._data, geom_model, geom_data)

    def __repr__(self) -> str:
        return f"KinematicState(q={np.array2string(self.q, precision=4)})"


def compute_state(robot, q) -> KinematicState:
    """FK, all joint Jacobians and the frame placements of ``robot`` at ``q`` ``(n,)``, into a ``Data`` that
    belongs to the returned state alone (a recycled spare of ``robot`` or a new one)."""
    q = np.array(q, dtype=float)  # a copy: the caller may go on mutating its array
    if q.shape != (robot.n,):
        raise ModelError(f"configuration has shape {q.shape}, the robot has {robot.n} joints")
    try:
        data = robot._spare_data.pop()
    except IndexError:
        data = robot.model.createData()
    pin.computeJointJacobians(robot.model, data, q)  # also runs forwardKinematics
    pin.updateFramePlacements(robot.model, data)
    return KinematicState(robot, q, data)
