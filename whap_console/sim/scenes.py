"""Built-in scenes: the paper's 60 mm pipe beside the PUMA's forearm (Fig. 6), and helpers to place
obstacles relative to a sensed face."""

from __future__ import annotations

import numpy as np

from whap_console.core.constants import D_MIN, PIPE_RADIUS  # the paper's 60 mm pipe (re-exported here)
from whap_console.core.obstacles import Obstacle
from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_skin import load_skin

PIPE_LENGTH = 0.60


def pipe_facing_sensors(kin, skin, sensor_names: list[str], gap: float,
                        radius: float = PIPE_RADIUS, length: float = PIPE_LENGTH, name: str = "pipe",
                        along: str = "y"):
    """A pipe whose axis lies parallel to the sensors' face plane, ``gap`` [m] from the face.

    The pipe passes over the mean centre of ``sensor_names`` (all on one link, one face) along the link
    frame's ``along`` axis (``"x"`` or ``"y"``; for the forearm, y is its length) projected into the face
    plane, i.e. the sensors see it on their axis. ``kin``: the kinematic state of the pose
    (:meth:`RobotModel.kinematics`).
    """
    idx = [skin.names.index(s) for s in sensor_names]
    pos, nrm = skin.world_poses(kin)
    centre = pos[idx].mean(axis=0)
    normal = nrm[idx].mean(axis=0)
    normal /= np.linalg.norm(normal)
    link = skin.link_names[idx[0]]
    rot, _ = kin.rotation_translation(link)
    axis = rot[:, {'x': 0, 'y': 1}[along]]
    across = axis - normal * (axis @ normal)
    across /= np.linalg.norm(across)
    return Obstacle.cylinder(name, centre + normal * (gap + radius), across, radius, length)


#: the forearm's inner-face sensor row the Fig. 6 pipe runs over (on their axis), parallel to the forearm
FIG6_SENSORS = ["L3_in_r1c0", "L3_in_r1c1", "L3_in_r1c2", "L3_in_r1c3", "L3_in_r1c4"]


def fig6_pipe(robot: RobotModel, skin, gap: float = 0.20, rest_gap: float = D_MIN) -> Obstacle:
    """The Fig. 6 pipe for an approach by a waist rotation (joint 1) from ``robot.home``.

    The forearm's inner-face sensors then move on a circle about the base axis. The pipe is placed where they
    will be ``rest_gap`` [m] from it after travelling ``gap − rest_gap`` along that arc, so the approach is
    straight onto the pipe's axis: within the slowdown band the pipe stays within a few mm of the sensors'
    axis (the arc's sagitta), and about ``gap`` [m] from the face at home.
    """
    q = robot.home.copy()
    pos, _ = skin.world_poses(robot.kinematics(q))
    centre = pos[[skin.names.index(n) for n in FIG6_SENSORS]].mean(axis=0)
    radius = float(np.hypot(centre[0], centre[1]))
    q[robot.joint_names.index("joint1")] += (gap - rest_gap) / radius
    return pipe_facing_sensors(robot.kinematics(q), skin, FIG6_SENSORS, rest_gap)


def waist_rotation_twist(robot: RobotModel, speed: float) -> np.ndarray:
    """``(6,)`` the tool-frame twist of a pure joint-1 rotation with tool speed ``speed`` [m/s].

    Constant in the tool frame while only joint 1 moves (the tool keeps its pose relative to the base axis).
    """
    col = robot.kinematics(robot.home).ee_jacobian("tool")[:, robot.joint_names.index("joint1")]
    return col * (speed / np.linalg.norm(col[:3]))


def default_obstacles(gap: float = 0.15) -> list[Obstacle]:
    """The default console scene: the 60 mm pipe ``gap`` [m] from the forearm's inner face at home.

    At home the forearm stands vertical, so the pipe is vertical too, placed for a waist-rotation approach
    (:func:`fig6_pipe`).
    """
    robot = RobotModel.puma560()
    skin = load_skin()
    return [fig6_pipe(robot, skin, gap)]
