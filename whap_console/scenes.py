"""Built-in scenes: the paper's 60 mm pipe beside the PUMA's forearm (Fig. 6), and helpers to place
obstacles relative to a sensed face."""

from __future__ import annotations

import numpy as np

from .obstacles import Obstacle
from .robot_model import RobotModel
from .sensor_skin import load_skin

PIPE_RADIUS = 0.030  # the paper's 60 mm diameter steel pipe [m]
PIPE_LENGTH = 0.60


def pipe_facing_sensors(robot: RobotModel, skin, sensor_names: list[str], gap: float,
                        radius: float = PIPE_RADIUS, length: float = PIPE_LENGTH, name: str = "pipe"):
    """A pipe whose axis lies in the sensors' face plane, across the link, ``gap`` [m] from the face.

    The pipe passes over the mean centre of ``sensor_names`` (all on one link, one face) along the link
    frame's x axis projected into the face plane, i.e. the sensors see it on their axis.
    Uses the robot's current placement (call ``robot.update(q)`` first).
    """
    idx = [skin.names.index(s) for s in sensor_names]
    pos, nrm = skin.world_poses(robot)
    centre = pos[idx].mean(axis=0)
    normal = nrm[idx].mean(axis=0)
    normal /= np.linalg.norm(normal)
    link = skin.link_names[idx[0]]
    rot, _ = robot.rotation_translation(link)
    across = rot[:, 0] - normal * (rot[:, 0] @ normal)
    across /= np.linalg.norm(across)
    return Obstacle.cylinder(name, centre + normal * (gap + radius), across, radius, length)


FIG6_SENSORS = ["L3_in_r0c2", "L3_in_r1c2"]


def default_obstacles(gap: float = 0.15) -> list[Obstacle]:
    """The default console scene: the 60 mm pipe ``gap`` [m] from the forearm's inner face at home."""
    robot = RobotModel.puma560()
    skin = load_skin()
    robot.update(robot.home)
    return [pipe_facing_sensors(robot, skin, FIG6_SENSORS, gap)]
