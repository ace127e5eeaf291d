"""The PUMA 560 model against the reference users compare with: roboticstoolbox-python's ``models.DH.Puma560``.

Frame conventions (derived once, here): the URDF's link ``i`` is the DH frame ``i−1`` rotated by ``θ_i``
(scripts/generate_puma_assets.py), and the toolbox's Puma560 has an identity base and tool and zero joint
offsets, so

* the URDF ``flange`` frame **is** the toolbox's end-effector frame, ``T_base = I``, ``T_tool = I``;
* the URDF ``tool0`` frame is ``flange · Tz(0.05625 m)``, i.e. the toolbox with ``tool = SE3.Tz(0.05625)``;
* joint angles are equal (URDF joint ``jointK`` = toolbox ``qK``), both in radians.

The Jacobian compared is the world-frame one of ``tool0`` (pinocchio ``LOCAL_WORLD_ALIGNED`` = the toolbox's
``jacob0`` with that tool): rows (v [m/s], ω [rad/s]) per rad/s.

Limits: q1, q2, q3, q5, q6 equal the toolbox's ``qlim``. q4 is the one documented difference: the toolbox has
[−110°, 170°]; this project keeps Unimation's 532° wrist rotation, ±266° (the same range as q6).
"""

import numpy as np
import pytest

from whap_console.core.robot_model import RobotModel

rtb = pytest.importorskip("roboticstoolbox")
from spatialmath import SE3  # noqa: E402  (installed with roboticstoolbox)

TOOL_OFFSET = 0.05625  # [m] flange -> tool0 along the flange z axis


@pytest.fixture(scope="module")
def robot():
    return RobotModel.puma560()


@pytest.fixture(scope="module")
def reference():
    return rtb.models.DH.Puma560()


def _random_configurations(reference, count=200, seed=12):
    rng = np.random.default_rng(seed)
    return rng.uniform(reference.qlim[0], reference.qlim[1], size=(count, 6))


def test_forward_kinematics_matches_the_toolbox_at_200_configurations(robot, reference):
    worst_p, worst_r = 0.0, 0.0
    for q in _random_configurations(reference):
        ours = robot.kinematics(q).transform_link_to_world("flange")
        ref = reference.fkine(q).A
        worst_p = max(worst_p, float(np.abs(ours[:3, 3] - ref[:3, 3]).max()))
        worst_r = max(worst_r, float(np.abs(ours[:3, :3] - ref[:3, :3]).max()))
    assert worst_p < 1e-9 and worst_r < 1e-9, (worst_p, worst_r)


def test_tool_frame_and_jacobian_match_the_toolbox_with_its_tool_transform(robot, reference):
    ref = rtb.models.DH.Puma560()
    ref.tool = SE3.Tz(TOOL_OFFSET)
    worst_t, worst_j = 0.0, 0.0
    for q in _random_configurations(reference):
        kin = robot.kinematics(q)
        worst_t = max(worst_t, float(np.abs(kin.tool_pose() - ref.fkine(q).A).max()))
        worst_j = max(worst_j, float(np.abs(kin.ee_jacobian("world") - ref.jacob0(q)).max()))
    assert worst_t < 1e-9 and worst_j < 1e-9, (worst_t, worst_j)


def test_limits_are_the_real_arms(robot, reference):
    lo, hi = reference.qlim
    same = [0, 1, 2, 4, 5]  # q1, q2, q3, q5, q6
    assert np.allclose(robot.q_lower[same], lo[same], atol=1e-9)
    assert np.allclose(robot.q_upper[same], hi[same], atol=1e-9)
    # q4: Unimation's 532° wrist rotation, not the toolbox's [-110°, 170°] (documented above)
    assert np.allclose(np.rad2deg([robot.q_lower[3], robot.q_upper[3]]), [-266.0, 266.0])
    assert np.allclose(np.rad2deg([lo[3], hi[3]]), [-110.0, 170.0])  # what the toolbox says, for the record


@pytest.mark.parametrize("name", ["qz", "qr", "qs", "qn"])
def test_named_poses_are_the_toolbox_values(robot, reference, name):
    assert np.allclose(robot.named_poses[name], getattr(reference, name), atol=1e-12)
    q = robot.named_poses[name]
    assert np.all(q >= robot.q_lower) and np.all(q <= robot.q_upper)
