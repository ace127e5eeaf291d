"""The WHAP skin: 49 sensors on the link surfaces, pointing out, 50–120 mm apart; strict loader."""

import coal
import numpy as np
import pytest

from whap_console.core.clearance import ClearanceModel
from whap_console.core.errors import ConfigError
from whap_console.core.paths import PUMA560_SKIN, URDF_DIR
from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_skin import load_skin


@pytest.fixture(scope="module")
def setup():
    robot = RobotModel.puma560()
    skin = load_skin()
    skin.check_links(robot)
    return _placed_at_home(robot, skin)


def _placed_at_home(robot, skin):
    """``(kinematic state at home, skin, clearance model with its geometry placed at home)``."""
    kin = robot.kinematics(robot.home)
    cm = ClearanceModel(robot)
    kin.update_geometry_placements(cm.geom_model, cm.geom_data)
    return kin, skin, cm


@pytest.fixture(scope="module", params=["puma560_skin.toml", "puma560_skin_grid.toml", "puma560_skin_dense.toml"])
def any_skin(request):
    """The default 49-sensor skin, the first layout and the dense what-if skin: all must sit on the arm's faces."""
    robot = RobotModel.puma560()
    skin = load_skin(URDF_DIR / request.param)
    skin.check_links(robot)
    return _placed_at_home(robot, skin)


def test_dense_skin_is_a_40_mm_grid_on_the_same_links(any_skin):
    _, skin, _ = any_skin
    if skin.count == 49:
        return
    assert skin.count > 150 and set(skin.links) == {"link2", "link3"}
    for link, idx in skin.indices_by_link.items():
        p, n = skin.position_in_link[idx], skin.normal_in_link[idx]
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        d[n @ n.T < 0.99] = np.inf  # spacing within a face
        np.fill_diagonal(d, np.inf)
        assert d.min() >= 0.038 - 1e-9, link  # 38 mm rings never overlap
        assert d.min(axis=1).max() <= 0.045, link


def _distance_to_link(cm, link, point):
    """Signed distance [m] from a world point to ``link``'s collision geometry (placed by the fixture)."""
    probe = coal.Sphere(1e-6)
    tf_p = coal.Transform3s(np.eye(3), np.asarray(point, float))
    req = coal.DistanceRequest()
    req.enable_signed_distance = True
    best = np.inf
    for g, go in enumerate(cm.geom_model.geometryObjects):
        if cm.geom_link[g] != link:
            continue
        m = cm.geom_data.oMg[g]
        res = coal.DistanceResult()
        d = coal.distance(go.geometry, coal.Transform3s(m.rotation, m.translation), probe, tf_p, req, res)
        best = min(best, d + 1e-6)
    return best


def test_counts_and_geometry(setup):
    _, skin, _ = setup
    assert skin.count == 49
    assert skin.link_names.count("link2") == 27
    assert skin.link_names.count("link3") == 22
    assert skin.disc_diameter == pytest.approx(0.020)
    assert skin.ring_inner_diameter == pytest.approx(0.030)
    assert skin.ring_width == pytest.approx(0.004)
    assert np.allclose(np.linalg.norm(skin.normal_in_link, axis=1), 1.0)


def test_centres_on_surface_and_normals_point_out(any_skin):
    kin, skin, cm = any_skin
    pos, nrm = skin.world_poses(kin)
    for i, name in enumerate(skin.names):
        link = skin.link_names[i]
        # coal's penetration depth is approximate for cylinders: probe from just outside the surface
        assert -1e-9 <= _distance_to_link(cm, link, pos[i] + 0.0005 * nrm[i]) <= 0.0025, name
        assert _distance_to_link(cm, link, pos[i] + 0.01 * nrm[i]) == pytest.approx(0.01, abs=0.002), name
        assert _distance_to_link(cm, link, pos[i] - 0.01 * nrm[i]) < 0, name


def test_whole_ring_lies_on_the_face(any_skin):
    kin, skin, cm = any_skin
    pos, nrm = skin.world_poses(kin)
    r = skin.ring_outer_radius
    for i, name in enumerate(skin.names):
        n = nrm[i]
        t1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        for ang in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            p = pos[i] + r * (np.cos(ang) * t1 + np.sin(ang) * t2)
            assert -1e-9 <= _distance_to_link(cm, skin.link_names[i], p + 0.0005 * n) <= 0.0025, name


def test_spacing_between_50_and_120_mm(setup):
    _, skin, _ = setup
    for link, idx in skin.indices_by_link.items():
        p = skin.position_in_link[idx]
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        nearest = d.min(axis=1)
        assert nearest.min() >= 0.050 - 1e-9, link
        assert nearest.max() <= 0.120 + 1e-9, link


BAD_CASES = [
    ("[[sensor]]\nname='a'\nlink='link2'\nposition=[0,0]\nnormal=[0,0,1]\n", "sensor 'a'.position"),
    ("[[sensor]]\nname='a'\nlink='link2'\nposition=[0,0,0]\nnormal=[0,0,2]\n", "sensor 'a'.normal"),
    ("[[sensor]]\nname='a'\nlink='link2'\nposition=[0,0,0]\n", "sensor 'a'.normal"),
    ("[[sensor]]\nname='a'\nlink=3\nposition=[0,0,0]\nnormal=[0,0,1]\n", "sensor 'a'.link"),
    ("[[sensor]]\nname='a'\nlink='link2'\nposition=[0,0,'x']\nnormal=[0,0,1]\n", "sensor 'a'.position"),
    ("[[sensor]]\nname='a'\nlink='link2'\nposition=[0,0,0]\nnormal=[0,0,1]\ncolour=1\n", "sensor 'a'.colour"),
    ("[skin]\nring_width=-1\n[[sensor]]\nname='a'\nlink='link2'\nposition=[0,0,0]\nnormal=[0,0,1]\n",
     "skin.ring_width"),
    ("[[sensor]]\nname='a'\nlink='link2'\nposition=[0,0,0]\nnormal=[0,0,1]\n[[sensor]]\nname='a'\n", "sensor 'a'.name"),
    ("[[sensor]\nname=", "not valid TOML"),
    ("", "sensor"),
]


@pytest.mark.parametrize("text,field", BAD_CASES)
def test_malformed_skin_names_file_sensor_field(tmp_path, text, field):
    f = tmp_path / "skin.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_skin(f)
    msg = str(e.value)
    assert str(f) in msg and field in msg


def test_unknown_link_is_rejected(tmp_path):
    f = tmp_path / "skin.toml"
    f.write_text("[[sensor]]\nname='a'\nlink='elbow'\nposition=[0,0,0]\nnormal=[0,0,1]\n")
    skin = load_skin(f)
    with pytest.raises(ConfigError) as e:
        skin.check_links(RobotModel.puma560())
    assert "sensor 'a'.link" in str(e.value) and "link3" in str(e.value)


def test_shipped_skin_round_trips(tmp_path):
    skin = load_skin(PUMA560_SKIN)
    f = tmp_path / "copy.toml"
    f.write_text(skin.to_toml())
    again = load_skin(f)
    assert again.names == skin.names and np.allclose(again.position_in_link, skin.position_in_link)
