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


def pipe_over_point(kin, link: str, point_in_link, normal_in_link, gap: float, radius: float = PIPE_RADIUS,
                    length: float = PIPE_LENGTH, name: str = "pipe", along: str = "y"):
    """A pipe like :func:`pipe_facing_sensors`'s, placed over a fixed point of a link's face rather than over
    sensors: ``gap`` [m] from ``point_in_link`` (``(3,)`` [m], link frame) along the face's outward
    ``normal_in_link``, its axis the link's ``along`` axis projected into the face plane. The scene is then
    the same whatever the skin."""
    rot, trans = kin.rotation_translation(link)
    normal = rot @ np.asarray(normal_in_link, float)
    normal /= np.linalg.norm(normal)
    centre = rot @ np.asarray(point_in_link, float) + trans
    axis = rot[:, {'x': 0, 'y': 1}[along]]
    across = axis - normal * (axis @ normal)
    across /= np.linalg.norm(across)
    return Obstacle.cylinder(name, centre + normal * (gap + radius), across, radius, length)


#: Fig. 6's pipe path in the forearm's frame (link 3) [m]: along the forearm (y) over its inner face (normal −z),
#: 40 mm behind (−x) the face's centre line (x = 0.0203). Under it: L3_in_s1, s3, s5, s6 of the default skin
#: (2–18 mm off their axes) and L3_in_r0c0 … r0c4 of the first layout (``puma560_skin_grid.toml``, 8 mm off).
#: Beyond the paper's words (which give no position on the face). The first layout's Fig. 6 used its other row
#: (x = 0.0523, L3_in_r1c*); the default skin's row there (L3_in_s0, s2, s4, s7) lies near the front edge,
#: where the fusion estimate's edge pairs with the front face read the 3 mV noise at 110–130 mm as a corner pipe
#: inside d_max (the filter then starts at up to 131 mm); this row keeps both estimates on the paper's numbers.
FIG6_LINK = "link3"
FIG6_PATH_POINT = (-0.020, 0.14, 0.10505)
FIG6_PATH_DIRECTION = (0.0, 1.0, 0.0)
FIG6_FACE_NORMAL = (0.0, 0.0, -1.0)
FIG6_PATH_TOL = 0.030  #: [m] a sensor whose centre is this close to the path reads the pipe near its axis


#: the default scene's pipe path (link-3 frame [m]): along the forearm's inner face, 32 mm to the front (+x) of its
#: centre line, where the pipe always stood (the first layout's Fig. 6 row L3_in_r1c*; L3_in_s0, s2, s4, s7 of the
#: default skin, within 6 mm of their axes). A world-frame push held onto it rests 29.6 mm from the pipe; on
#: Fig. 6's path, nearer the back edge, 21 mm (the edge leads once the wrist compensates the blocked waist).
SCENE_PATH_POINT = (0.0523, 0.14, 0.10505)


def sensors_under_path(skin, point=FIG6_PATH_POINT) -> list[str]:
    """The names of ``skin``'s sensors under a pipe path along the forearm's inner face through ``point``
    (link-3 frame [m]), ordered along the forearm: the inner-face sensors whose centres lie within
    :data:`FIG6_PATH_TOL` of it. A skin without such a sensor is a
    :class:`~whap_console.core.errors.ConfigError`."""
    from whap_console.core.errors import ConfigError
    from whap_console.core.skin_design import sensors_near_line

    if FIG6_LINK not in skin.links:
        row = []
    else:
        row = sensors_near_line(skin, FIG6_LINK, np.array(point), np.array(FIG6_PATH_DIRECTION),
                                np.array(FIG6_FACE_NORMAL), FIG6_PATH_TOL)
    if not row:
        raise ConfigError(getattr(skin, "source", None), "sensor", "no sensor lies under Fig. 6's pipe path (the "
                          f"forearm's inner face, along it, through {tuple(point)} m in the {FIG6_LINK} frame)",
                          f"a {FIG6_LINK} sensor facing −z within {FIG6_PATH_TOL * 1000:.0f} mm of that line")
    return row


def fig6_sensors(skin) -> list[str]:
    """The sensors under Fig. 6's pipe path (:data:`FIG6_PATH_POINT`; :func:`sensors_under_path`). The Fig. 6
    pipe (:func:`fig6_pipe`) runs along the path; ``reproduce fig6`` reads the nearest sensor each period."""
    return sensors_under_path(skin, FIG6_PATH_POINT)


def scene_sensors(skin) -> list[str]:
    """The sensors under the default scene's pipe path (:data:`SCENE_PATH_POINT`; :func:`sensors_under_path`)."""
    return sensors_under_path(skin, SCENE_PATH_POINT)


def fig6_pipe(robot: RobotModel, skin, gap: float = 0.20, rest_gap: float = D_MIN,
              point=FIG6_PATH_POINT) -> Obstacle:
    """The Fig. 6 pipe for an approach by a waist rotation (joint 1) from ``robot.home``.

    The forearm's inner-face sensors then move on a circle about the base axis. The pipe lies along Fig. 6's
    path (``point``, default :data:`FIG6_PATH_POINT`, over the row :func:`fig6_sensors`), where its centre will be
    ``rest_gap`` [m] from it after travelling ``gap − rest_gap`` along that arc, so the approach is straight onto
    the pipe's axis: within the slowdown band the pipe stays within a few mm of the path (the arc's sagitta),
    and about ``gap`` [m] from the face at home. A skin with no sensor under the path is a ConfigError.
    """
    sensors_under_path(skin, point)  # a skin without sensors under the path cannot reproduce Fig. 6: say so here
    q = robot.home.copy()
    rot, trans = robot.kinematics(q).rotation_translation(FIG6_LINK)
    centre = rot @ np.array(point) + trans
    radius = float(np.hypot(centre[0], centre[1]))
    q[robot.joint_names.index("joint1")] += (gap - rest_gap) / radius
    return pipe_over_point(robot.kinematics(q), FIG6_LINK, point, FIG6_FACE_NORMAL, rest_gap)


def waist_rotation_twist(robot: RobotModel, speed: float) -> np.ndarray:
    """``(6,)`` the tool-frame twist of a pure joint-1 rotation with tool speed ``speed`` [m/s].

    Constant in the tool frame while only joint 1 moves (the tool keeps its pose relative to the base axis).
    """
    col = robot.kinematics(robot.home).ee_jacobian("tool")[:, robot.joint_names.index("joint1")]
    return col * (speed / np.linalg.norm(col[:3]))


def default_obstacles(gap: float = 0.15) -> list[Obstacle]:
    """The default console scene: the 60 mm pipe ``gap`` [m] from the forearm's inner face at home.

    At home the forearm stands vertical, so the pipe is vertical too, placed for a waist-rotation approach
    (:func:`fig6_pipe`) along the default scene's path (:data:`SCENE_PATH_POINT`, over :func:`scene_sensors`).
    """
    robot = RobotModel.puma560()
    skin = load_skin()
    return [fig6_pipe(robot, skin, gap, point=SCENE_PATH_POINT)]
