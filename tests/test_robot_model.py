"""The PUMA 560 URDF: loads in pinocchio and yourdfpy, matches Corke's DH table, sane limits and poses."""

import math

import numpy as np
import pytest
import yourdfpy

from whap_console.core.paths import PUMA560_RAIL_URDF, PUMA560_URDF
from whap_console.core.robot_model import RobotModel, puma560_dh_fk


@pytest.fixture(scope="module")
def robot():
    return RobotModel.puma560()


def test_both_libraries_load_both_urdfs():
    for path, n in ((PUMA560_URDF, 6), (PUMA560_RAIL_URDF, 7)):
        r = RobotModel(path)
        assert r.n == n
        u = yourdfpy.URDF.load(str(path))
        # joints are mapped by name, not position
        assert sorted(u.actuated_joint_names) == sorted(r.joint_names)


def test_forward_kinematics_matches_dh_formula(robot):
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(300):
        q = rng.uniform(robot.q_lower, robot.q_upper)
        err = np.abs(robot.kinematics(q).transform_link_to_world("flange") - puma560_dh_fk(q))
        worst = max(worst, float(err[:3, 3].max()))
        assert err[:3, :3].max() < 1e-9
    assert worst < 1e-9


def test_yourdfpy_fk_agrees_by_joint_name(robot):
    u = yourdfpy.URDF.load(str(PUMA560_URDF))
    q = np.deg2rad([10, 20, -30, 40, 50, 60])
    u.update_cfg({name: q[i] for i, name in enumerate(robot.joint_names)})
    assert np.allclose(u.get_transform("tool0", "world"), robot.kinematics(q).tool_pose(), atol=1e-9)


def test_limits_and_speeds(robot):
    # the real arm's ranges (roboticstoolbox-python's Puma560; q4 ±266°), see tests/test_puma_reference.py
    assert np.allclose(np.rad2deg(robot.q_lower), [-160, -45, -225, -266, -100, -266])
    assert np.allclose(np.rad2deg(robot.q_upper), [160, 225, 45, 266, 100, 266])
    assert np.all(robot.qd_max > 0.5) and np.all(robot.qd_max < 6)


def test_named_poses_within_limits(robot):
    for name in ("qz", "qr", "qs", "qn", "home"):
        q = robot.named_poses[name]
        assert np.all(q >= robot.q_lower) and np.all(q <= robot.q_upper), name


def test_home_pose_is_far_from_singularities(robot):
    q = robot.home
    kin = robot.kinematics(q)
    sv = np.linalg.svd(kin.ee_jacobian("tool"), compute_uv=False)
    assert sv.min() > 0.1
    assert abs(math.sin(q[4])) > 0.5  # wrist: q5 far from 0
    assert abs(math.cos(q[2] + math.pi / 2)) < 0.9  # elbow not stretched (q3 far from -90°)
    wrist = kin.transform_link_to_world("link5")[:3, 3]
    assert np.hypot(wrist[0], wrist[1]) > 0.3  # wrist far from the joint-1 axis
    for singular in ("qz", "qr", "qs"):
        jac = robot.kinematics(robot.named_poses[singular]).ee_jacobian("tool")
        assert np.linalg.svd(jac, compute_uv=False).min() < 1e-6


def test_bad_urdf_is_a_config_error(tmp_path):
    from whap_console.core.errors import ConfigError

    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(ConfigError) as e:
        RobotModel(bad)
    assert "bad.urdf" in str(e.value)
