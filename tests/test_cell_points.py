"""Issue 15's control cases: the cell points and step 7 of ``whap_hold`` (the Eq. 7 guard), beyond the paper.

A face point 40–70 mm off the sensor that reads the obstacle must not be swept into it (rotation about the
sensor); Eq. 14's answer must not leave a row nearer than d_max approaching faster than Eq. 10 allows."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from whap_console.core.skin_faces import face_region, find_faces
from whap_console.core.strategies.cell_points import CellPoints
from whap_console.core.strategies.hold import EQ7_TOLERANCE, WhapHold, eq7_scale
from whap_console.core.strategies.registry import DEFAULT_STRATEGY, make_strategy
from whap_console.core.whap_filter import whap_filter_eq14
from whap_console.sim.simulation import SimConfig, Simulation


@pytest.fixture(scope="module")
def sim():
    return Simulation(SimConfig(), obstacles=[])


@pytest.fixture(scope="module")
def cells(sim):
    return CellPoints.cached(sim.skin, sim.robot, sim.clearance_model)


def test_each_sensor_has_corners_on_its_own_face_and_link(sim, cells):
    skin = sim.skin
    assert cells.count > 4 * skin.count  # every sensor several (its cell's support points)
    assert set(cells.owner.tolist()) == set(range(skin.count))
    for s in range(skin.count):
        p = cells.position_in_link[cells.points_of([s])]
        rel = p - skin.position_in_link[s]
        assert np.all(np.abs(rel @ skin.normal_in_link[s]) < 1e-6)  # in the sensor's plane
        r = np.linalg.norm(rel, axis=1)
        assert np.all(r > 0.004) and np.all(r < 0.120)  # within its cell (the paper's widest spacing)
    assert np.array_equal(cells.normal_in_link, skin.normal_in_link[cells.owner])


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_the_corners_bound_the_whole_cell(sim, cells, seed):
    """Any rigid twist of the link: the fastest approach of any point of a sensor's cell (sampled on the link's
    real surface, 5 mm) along its normal is at most its corners' fastest, up to the sampling pitch."""
    rng = np.random.default_rng(seed)
    skin, robot = sim.skin, sim.robot
    kin = robot.kinematics(robot.home)
    pos, nrm = skin.world_poses(kin)
    face = find_faces(skin, pos, nrm)[rng.integers(len(find_faces(skin, pos, nrm)))]
    uv, _, on, _ = _region(face, sim, kin)
    uv = uv[on]
    nearest = np.linalg.norm(uv[:, None, :] - face.sensor_uv[None], axis=-1).argmin(axis=1)
    v, w = rng.normal(size=3), rng.normal(size=3)
    for k, s in enumerate(face.sensors):
        pts = face.to_world(uv[nearest == k])
        corners = _world(kin, skin.link_names[s], cells.position_in_link[cells.points_of([s])])
        speed = (v + np.cross(w, pts)) @ nrm[s]
        bound = (v + np.cross(w, corners)) @ nrm[s]
        assert speed.max() <= bound.max() + (0.0036 + 0.0015) * np.linalg.norm(w)  # grid half diagonal + SIMPLIFY


_REGIONS: dict = {}


def _region(face, sim, kin):
    if face.name not in _REGIONS:
        _REGIONS[face.name] = face_region(face, 0.005, sim.clearance_model, kin)
    return _REGIONS[face.name]


def _world(kin, link, p):
    rot, trans = kin.rotation_translation(link)
    return p @ rot.T + trans


def test_eq7_scale_catches_what_eq14_leaves():
    """Two joints moving one row (at d_min) in opposite directions, the other row near too: Eq. 14 leaves the first
    row approaching (it treats each joint alone); step 7 scales the answer until no near row approaches faster
    than Eq. 10 allows (here 0), and leaves an answer that already meets Eq. 7 alone."""
    J = np.array([[1.0, -0.5], [0.0, 1.0]])
    c = np.array([0.2, 0.6])
    c_max, c_min = np.ones(2), np.full(2, 0.2)
    qd_ref = np.array([1.0, 1.0])
    r = whap_filter_eq14(J, c, c_max, c_min, qd_ref)
    e_c = np.clip(c_max - c, 0.0, c_max - c_min)
    assert J[0] @ r.qd_filtered > 0.1  # Eq. 14: row 0 (at d_min) still approaches
    t = eq7_scale(J, c, c_max, c_min, e_c, qd_ref, r.qd_filtered)
    assert 0.0 <= t < 1.0
    assert J[0] @ (t * r.qd_filtered) <= EQ7_TOLERANCE + 1e-12
    # one row, one joint (Fig. 6): Eq. 14 is Eq. 10 exactly, step 7 leaves it
    J1 = np.array([[0.7, 0.0]])
    r1 = whap_filter_eq14(J1, c[1:], c_max[1:], c_min[1:], qd_ref)
    assert eq7_scale(J1, c[1:], c_max[1:], c_min[1:], np.array([0.4]), qd_ref, r1.qd_filtered) == 1.0


def test_the_default_has_them_and_the_old_default_stays():
    hold = make_strategy(DEFAULT_STRATEGY)
    assert isinstance(hold, WhapHold) and hold.needs_cell_points and hold.needs_edge_points and hold.edge_normal_rows
    assert hold.fused_path() is None
    old = make_strategy("whap_hold_no_cells")
    assert not old.needs_cell_points and old.needs_edge_points and not old.edge_normal_rows
    assert make_strategy("whap_hold_no_edges").fused_path() is not None  # still the fused compiled path


@pytest.mark.slow  # two console episodes of up to 5 s: ~10 s
@pytest.mark.parametrize("index", [161, 6110])
def test_campaign_control_contacts_are_stopped(index, monkeypatch):
    """Campaign A's control cases (seed 0): the 60 mm pipe at ``L3_front_s3``, 41–53 mm off its axis, read at
    0 mm at contact, swept in by the operator's tool-frame rotation. The old default touches; the default stops
    short, bit for bit replayed — by its cell points: with the edge guard's later at-the-edge rule off in both
    (which alone also stops index 161)."""
    from whap_console.core.strategies import edge_points
    from whap_console.tools.stress import replay_episode

    kw = dict(estimate="fusion", operator="console")
    now = replay_episode(0, index, DEFAULT_STRATEGY, **kw)
    assert now["contact"] is None and now["min_clearance_sensed"] > 0.0
    monkeypatch.setattr(edge_points, "AT_EDGE_RATIO", 0.0)
    old = replay_episode(0, index, "whap_hold_no_cells", **kw)
    new = replay_episode(0, index, DEFAULT_STRATEGY, **kw)
    assert old["contact"] is not None and old["contact"]["cause"] == "control"
    assert new["contact"] is None and new["min_clearance_sensed"] > 0.0
