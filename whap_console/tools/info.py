"""What is loaded: robot joints and the sensor skin in the world frame at the home pose (``whap-console info``)."""

from __future__ import annotations

from pathlib import Path

from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_skin import load_skin


def describe(scenario: Path | None = None) -> dict:
    """A JSON-ready description of the robot and skin of ``scenario`` (the built-in PUMA scene if None)."""
    if scenario is not None:
        from whap_console.io.scenario import load_scenario

        sc = load_scenario(scenario)
        robot, skin, q0 = RobotModel(sc.config.urdf), load_skin(sc.config.skin), sc.start_pose
    else:
        robot, skin, q0 = RobotModel.puma560(), load_skin(), None
    skin.check_links(robot)
    q = robot.home if q0 is None else q0
    pos, nrm = skin.world_poses(robot.kinematics(q))
    return {
        "robot": {"urdf": str(robot.urdf_path), "tool_frame": robot.tool_frame, "dof": robot.n},
        "pose": {"name": "home" if q0 is None else "start", "q": [round(float(v), 9) for v in q]},
        "joints": robot.joint_info(),
        "named_poses": {k: [round(float(x), 9) for x in v] for k, v in robot.named_poses.items()},
        "skin": {"file": skin.source, "count": skin.count, "disc_diameter": skin.disc_diameter,
                 "ring_inner_diameter": skin.ring_inner_diameter, "ring_width": skin.ring_width},
        "sensors": [
            {"name": n, "link": l, "position_world": [round(float(v), 6) for v in p],
             "normal_world": [round(float(v), 6) for v in a]}
            for n, l, p, a in zip(skin.names, skin.link_names, pos, nrm, strict=False)
        ],
    }
