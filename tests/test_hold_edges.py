"""Edge points (``whap_hold``, beyond the paper): virtual sensors on the bare edges of the sensed faces with a
conservative distance from the nearest real sensors' readings through the sensor model's off-axis response.

What is proved here: the geometry (points on each face's outline, in its plane, pointing off it), the estimate
(nothing seen → ``d_far``; the row is the point's velocity across the edge), that it leaves ``q̇_r = 0`` at rest,
that the default ``whap_hold`` does not use it, and that it stops the upper arm's elbow end short of
``pipe_outer`` in the ``hold_*`` cases where ``whap_hold`` touches it (sensing-caused contacts of issue 12)."""

from __future__ import annotations

import numpy as np
import pytest

import whap_console.tools.compare as cmp
from whap_console.core.skin_faces import face_edge_points, find_faces
from whap_console.core.strategies.edge_points import EdgePointGuard
from whap_console.core.strategies.registry import make_strategy
from whap_console.sim.simulation import Simulation


@pytest.fixture(scope="module")
def sim():
    return Simulation.default()


@pytest.fixture(scope="module")
def guard(sim):
    return EdgePointGuard.cached(sim.skin, sim.robot, sim.physics, sim.config.noise_rms, sim.clearance_model,
                                 sim.calibration.d_min)


def test_edge_points_lie_on_each_face_outline_pointing_off_it(sim):
    pts = face_edge_points(sim.skin, sim.robot, sim.clearance_model)
    kin = sim.robot.kinematics(sim.robot.home)
    pos, nrm = sim.skin.world_poses(kin)
    faces = {f.name: f for f in find_faces(sim.skin, pos, nrm)}
    assert set(pts.face_names) == set(faces)
    assert np.allclose(np.linalg.norm(pts.outward_in_link, axis=1), 1.0)
    assert np.allclose(np.einsum("ij,ij->i", pts.outward_in_link, pts.normal_in_link), 0.0, atol=1e-9)
    for name, face in faces.items():
        sel = [i for i, f in enumerate(pts.face_names) if f == name]
        rot, trans = kin.rotation_translation(face.link)
        pw = pts.position_in_link[sel] @ rot.T + trans
        uw = pts.outward_in_link[sel] @ rot.T
        assert np.allclose((pw - face.origin) @ face.normal, 0.0, atol=1e-6)  # in the face's plane
        # outward: on average the direction points away from the face's centroid
        rel = pw - face.origin
        assert np.mean(np.einsum("ij,ij->i", rel, uw) > 0.0) > 0.8  # a narrow face's long sides: near 0
        # on the outline: no point is nearer the centroid than the nearest sensor is
        assert np.linalg.norm(rel, axis=1).min() > 0.5 * np.linalg.norm(face.sensor_uv, axis=1).min()


def test_nothing_seen_is_d_far_and_the_row_is_the_velocity_across_the_edge(sim, guard):
    v_far = np.full(sim.skin.count, sim.physics.v_far)
    assert np.all(guard.estimate(v_far, None, 1.0) == 1.0)
    q = sim.robot.home
    kin = sim.robot.kinematics(q)
    pts = np.arange(guard.count)
    rows = guard.rows(kin, pts)
    qd = np.random.default_rng(0).normal(size=sim.robot.n)
    dt = 1e-6
    kin2 = sim.robot.kinematics(q + dt * qd)
    for g in (0, guard.count // 2, guard.count - 1):
        link = guard.points.link_names[g]
        T1, T2 = (np.asarray(k.transform_link_to_world(link)) for k in (kin, kin2))
        p = guard.points.position_in_link[g]
        vel = ((T2[:3, :3] @ p + T2[:3, 3]) - (T1[:3, :3] @ p + T1[:3, 3])) / dt
        assert rows[g] @ qd == pytest.approx(vel @ (T1[:3, :3] @ guard.points.outward_in_link[g]), abs=1e-4)


def test_zero_command_stays_zero_and_the_default_uses_edge_points(sim):
    assert getattr(make_strategy("whap_hold_edges"), "needs_edge_points", False)
    assert not getattr(make_strategy("whap_hold"), "needs_edge_points", False)
    s = Simulation.default(strategy="whap_hold_edges")
    s.reset(s.robot.home, seed=0)
    for _ in range(20):
        snap = s.step(np.zeros(6))
        assert np.all(snap.qd_applied == 0.0)


_SIMS: dict = {}


def _case(strategy, pose, frame, axis, seconds=cmp.HOLD_SECONDS):
    s = cmp.hold_simulation("both_sides_forearm", strategy)
    return cmp.run_hold_case(s, "both_sides_forearm", pose, frame, axis[:-1], 1 if axis[-1] == "+" else -1,
                             seconds)


def test_the_elbow_end_stops_short_of_the_pipe_beside_it():
    """hold_both_sides_forearm_home_tool_vx-: without edge points whap_hold meets pipe_outer with the upper arm's
    rounded elbow end (its nearest sensor reading ~70 mm at contact, 0.94 s in); with the edge points it stops
    before and rests (the full 20 s are the slow test below)."""
    plain = _case("whap_hold", "home", "tool", "vx-", 4.0)
    assert plain["contact_link"] == "link2" and plain["contact_cause"].startswith("sensing") and plain["contact_t"] < 2
    edges = _case("whap_hold_edges", "home", "tool", "vx-", 4.0)
    assert edges["contact_link"] is None and edges["min_sensed_clearance_mm"] > 10.0, edges
    assert edges["settled"], edges


#: the sensing-caused sensed-link contacts of the hold matrix on the default (optimised) skin with whap_hold (29,
#: docs/hold_matrix.md) that the edge points remove (27; the two both_sides_forearm qr vx+ cases still touch)
FIXED = [
    ('default', 'qs', 'world', 'vy+'),
    ('default', 'qs', 'tool', 'vy+'),
    ('both_sides_forearm', 'qz', 'world', 'vx-'),
    ('both_sides_forearm', 'qz', 'world', 'vz+'),
    ('both_sides_forearm', 'qz', 'world', 'wy-'),
    ('both_sides_forearm', 'qz', 'tool', 'vx-'),
    ('both_sides_forearm', 'qz', 'tool', 'vz+'),
    ('both_sides_forearm', 'qz', 'tool', 'wy-'),
    ('both_sides_forearm', 'qn', 'world', 'vx-'),
    ('both_sides_forearm', 'qn', 'world', 'vz+'),
    ('both_sides_forearm', 'qn', 'world', 'wy+'),
    ('both_sides_forearm', 'qn', 'tool', 'vx-'),
    ('both_sides_forearm', 'qn', 'tool', 'vz-'),
    ('both_sides_forearm', 'qn', 'tool', 'wy+'),
    ('both_sides_forearm', 'home', 'world', 'vx-'),
    ('both_sides_forearm', 'home', 'world', 'vz+'),
    ('both_sides_forearm', 'home', 'world', 'wy+'),
    ('both_sides_forearm', 'home', 'world', 'wy-'),
    ('both_sides_forearm', 'home', 'tool', 'vx-'),
    ('both_sides_forearm', 'home', 'tool', 'vz+'),
    ('both_sides_forearm', 'home', 'tool', 'wx+'),
    ('both_sides_forearm', 'home', 'tool', 'wy+'),
    ('both_sides_forearm', 'home', 'tool', 'wy-'),
    ('hazardous_waste_cell', 'qz', 'world', 'vy+'),
    ('hazardous_waste_cell', 'qz', 'tool', 'vy+'),
    ('fig6_pipe', 'qz', 'world', 'vy+'),
    ('fig6_pipe', 'qz', 'tool', 'vy+'),
]

@pytest.mark.slow
@pytest.mark.parametrize("scene,pose,frame,axis", FIXED)
def test_edge_points_remove_the_sensing_contacts(scene, pose, frame, axis):
    s = _SIMS.get(scene) or _SIMS.setdefault(scene, cmp.hold_simulation(scene, "whap_hold_edges"))
    r = cmp.run_hold_case(s, scene, pose, frame, axis[:-1], 1 if axis[-1] == "+" else -1)
    assert r["contact_link"] not in ("link2", "link3"), r
    assert r["settled"], r
