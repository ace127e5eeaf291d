"""The edge guard of the default ``whap_hold`` (beyond the paper): virtual sensors on the bare edges of the sensed
faces whose distance is the nearest obstacle beside the edge that explains the link's readings through the
sensor model (the model rule, ``core/strategies/edge_points.py``).

What is proved here: the geometry (points on each face's outline, in its plane, pointing off it), the estimate
(nothing seen → ``d_far``; a pipe beside an edge → at most its true distance; a pipe over the face → not claimed
by the edge points that cannot explain it), that the compiled search is the vectorised reference, that it
leaves ``q̇_r = 0`` at rest, that the default uses it, that the first rule's witness blocks the escape on this
layout while the model rule does not, and that it stops the upper arm's elbow end short of ``pipe_outer`` in
the ``hold_*`` cases where the hold strategy without it touches (sensing-caused contacts of issue 12)."""

from __future__ import annotations

import numpy as np
import pytest

import whap_console.tools.compare as cmp
from whap_console.core.constants import PIPE_RADIUS
from whap_console.core.skin_faces import face_edge_points, find_faces
from whap_console.core.strategies import edge_points as ep
from whap_console.core.strategies.edge_points import EdgePointGuard
from whap_console.core.strategies.registry import DEFAULT_STRATEGY, make_strategy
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


def test_point_distances_of_one_link_are_that_links_column(sim):
    """The edge guard's fit beside the link asks coal for its own link only (``links=``): the same column, the
    others left ``inf``."""
    kin = sim.robot.kinematics(sim.robot.home)
    pts = np.random.default_rng(1).normal(size=(60, 3)) * 0.3
    every = sim.clearance_model.point_distances(pts, kin)
    one = sim.clearance_model.point_distances(pts, kin, links=("link3",))
    col = sim.clearance_model.links.index("link3")
    assert np.array_equal(every[:, col], one[:, col])
    assert np.all(np.isinf(np.delete(one, col, axis=1)))


def test_point_distances_below_a_bound_are_exact_and_the_rest_at_least_the_bound(sim):
    """``below=``: the fit beside the link asks only "nearer than the pipe's radius?"; points that far from a
    shape's bounding box are not asked of coal. Every value under the bound is coal's own, every other one is a
    lower bound of it and at least the bound."""
    kin = sim.robot.kinematics(sim.robot.home)
    pos, _ = sim.skin.world_poses(kin)
    rng = np.random.default_rng(2)
    pts = np.concatenate([pos + rng.normal(size=pos.shape) * 0.03, rng.normal(size=(200, 3)) * 0.6])
    exact = sim.clearance_model.point_distances(pts, kin)
    bounded = sim.clearance_model.point_distances(pts, kin, below=PIPE_RADIUS)
    near = exact < PIPE_RADIUS
    assert near.sum() > 30 and (~near & np.isfinite(exact)).sum() > 100
    assert np.array_equal(bounded[near], exact[near])
    assert np.all(bounded[~near] >= PIPE_RADIUS) and np.all(bounded[~near] <= exact[~near] + 1e-12)


def test_the_upper_arms_elbow_end_is_an_edge(sim, guard):
    """Lead (b) of the brief: the rounded elbow end of link 2 (beyond L2_s24…s26, x > 0.5 m in the link frame) carries
    edge points pointing off the end, and each has sensors to bound it."""
    end = [g for g in range(guard.count) if guard.points.link_names[g] == "link2"
           and guard.points.position_in_link[g, 0] > 0.5]
    assert len(end) >= 6
    assert np.all(guard.points.outward_in_link[end, 0] > 0.4)  # off the end, along the arm
    assert np.all((guard.sensors[end] >= 0).any(axis=1))
    names = {sim.skin.names[i] for g in end for i in guard.check_sensors[g] if i >= 0}
    assert {"L2_s24", "L2_s25", "L2_s26"} <= names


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


def _readings_of(sim, obstacle_in_link: ep.ObstacleArrays) -> np.ndarray:
    """``(m,)`` noiseless readings of every sensor of the skin with one obstacle given in its link's frame (the
    readings of a link's sensors do not depend on the pose when the obstacle moves with the link)."""
    return ep._readings(sim.physics, sim.skin.position_in_link, sim.skin.normal_in_link, obstacle_in_link)[0]


@pytest.mark.parametrize("g_name", ["elbow_end", "forearm_end"])
@pytest.mark.parametrize("distance", [0.02, 0.05])
def test_a_pipe_beside_an_edge_is_bounded_by_its_true_distance(sim, guard, g_name, distance):
    """The calibration pipe beside an edge point (level, along the edge): the point's estimate is at most the
    true distance (conservative) — the sensors of the *other* links see nothing, which the link's own test ignores
    (the readings are the model's, noiseless)."""
    if g_name == "elbow_end":
        g = max((g for g in range(guard.count) if guard.points.link_names[g] == "link2"),
                key=lambda g: guard.points.position_in_link[g, 0])
    else:
        g = max((g for g in range(guard.count) if guard.points.face_names[g] == "L3_in"),
                key=lambda g: guard.points.position_in_link[g, 1])
    p, u, n = (guard.points.position_in_link[g], guard.points.outward_in_link[g], guard.points.normal_in_link[g])
    obs = ep._placements(p, u, n, np.array([distance]), (0.0,))
    link = guard.points.link_names[g]
    c = np.where(np.asarray(sim.skin.link_names) == link, _readings_of(sim, obs), sim.physics.v_far)
    est = guard.estimate(c, None, 1.0)[g]
    assert est <= distance + 1e-9, (g, est)
    assert est < sim.calibration.d_max


def test_a_pipe_over_the_edge_bounds_the_normal_row_not_the_row_across(sim, guard):
    """The calibration pipe directly over an edge point (elevation 90°, 40 mm, along the edge): the bound of the
    point's row along the face normal (every elevation) is at most the true 40 mm at nearly every edge point — the
    level placements alone (the bound across the edge, the rule before) refute it there and say ``d_far``."""
    links = np.asarray(sim.skin.link_names)
    across_far = normal_ok = 0
    for g in range(guard.count):
        p, u, n = (guard.points.position_in_link[g], guard.points.outward_in_link[g], guard.points.normal_in_link[g])
        obs = ep._placements(p, u, n, np.array([0.04]), (90.0,))
        c = np.where(links == guard.points.link_names[g], _readings_of(sim, obs), sim.physics.v_far)
        across, normal = guard.estimates(c, None, 1.0)
        by = guard.estimate_by_elevation(c, None, 1.0)
        assert across[g] == by[g, :ep._N_ACROSS].min() and normal[g] == by[g].min()
        across_far += across[g] >= sim.calibration.d_max
        normal_ok += normal[g] <= 0.04 + 1e-9
    assert normal_ok >= 0.95 * guard.count, (normal_ok, guard.count)
    assert across_far >= 0.9 * guard.count, (across_far, guard.count)


def test_a_pipe_over_the_face_is_not_claimed_by_the_far_edges(sim, guard):
    """The pipe 20 mm over the forearm's inner face, along it (compare's escape set-up, here in the link frame):
    the edge points at the face's far end (beyond L3_in_s6/s7, 300 mm along the face from the pipe's middle)
    claim nothing near — the readings of the sensors under the pipe refute every placement beside that end."""
    mid = np.array([0.0, 0.05, 0.105])  # over L3_in_s1/s3, the pipe along the face (link y)
    n = np.array([0.0, 0.0, -1.0])
    centre = mid + n * (0.020 + PIPE_RADIUS)
    pipe = ep.Obstacle.cylinder("over", centre, np.array([0.0, 1.0, 0.0]), PIPE_RADIUS, 0.4)
    obs = ep.ObstacleArrays(np.array([ep.KIND_CODE["cylinder"]]), centre[None], pipe.rotation_obstacle_to_world[None],
                            pipe.half_sizes()[None])
    c = np.where(np.asarray(sim.skin.link_names) == "link3", _readings_of(sim, obs), sim.physics.v_far)
    est = guard.estimate(c, None, 1.0)
    far_end = [g for g in range(guard.count) if guard.points.face_names[g] == "L3_in"
               and guard.points.position_in_link[g, 1] > 0.35]
    assert far_end and np.all(est[far_end] >= sim.calibration.d_min), est[far_end]


def test_the_compiled_search_is_the_vectorised_reference(sim, guard):
    rng = np.random.default_rng(3)
    v_far = sim.physics.v_far
    for _ in range(20):
        c = v_far - np.abs(rng.normal(0.0, 0.15, size=sim.skin.count)) * (rng.random(sim.skin.count) < 0.4)
        valid = rng.random(sim.skin.count) > 0.1
        got = guard.estimate_by_elevation(c, valid, 1.0)
        rows = np.flatnonzero(np.any(guard._has & valid[guard._idx] & (c[guard._idx] < guard.seen_below), axis=1))
        want = np.full_like(got, 1.0)
        if rows.size:
            use = guard._chk_has[rows] & valid[guard._chk_idx[rows]]
            ok = guard.consistent(c[guard._chk_idx[rows]], use, rows)
            want[rows] = np.where(ok.any(axis=2), guard.model_distances[np.argmax(ok, axis=2)], 1.0)
        assert np.array_equal(got, want)


def test_the_bounds_are_the_minima_of_the_search_by_slot(sim, guard):
    """``estimates`` (one pass, each slot searched only below the bound so far) gives exactly the minima of
    ``estimate_by_elevation``: across over the level slots, along the normal over every slot where the gate is
    open, and the across bound where it is shut."""
    rng = np.random.default_rng(5)
    links = np.asarray(sim.skin.link_names)
    found = ruled = 0
    for g in range(0, guard.count, 6):  # the 60 mm pipe over (or beside) an edge point, a little noise
        p, u, n = (guard.points.position_in_link[g], guard.points.outward_in_link[g], guard.points.normal_in_link[g])
        obs = ep._placements(p, u, n, np.array([rng.uniform(0.0, 0.08)]), (float(rng.choice([0.0, 60.0, 90.0])),))
        c = np.where(links == guard.points.link_names[g], _readings_of(sim, obs), sim.physics.v_far)
        c = c + rng.normal(0.0, 0.002, size=c.size)
        valid = rng.random(sim.skin.count) > 0.05
        gate = rng.random(guard.count) < 0.5
        by = guard.estimate_by_elevation(c, valid, 1.0)
        found += int(np.sum(by[:, ep._N_ACROSS:].min(axis=1) < by[:, :ep._N_ACROSS].min(axis=1)))
        across, normal = guard.estimates(c, valid, 1.0, gate)
        want_across = by[:, :ep._N_ACROSS].min(axis=1)
        assert np.array_equal(across, want_across)
        assert np.array_equal(normal, np.where(gate, by.min(axis=1), want_across))
        assert np.array_equal(guard.estimates(c, valid, 1.0)[1], by.min(axis=1))
        dist = rng.uniform(0.0, 0.2, size=sim.skin.count)  # the at-the-edge rule, compiled = its reference
        with_rule = guard.estimates(c, valid, 1.0, gate, dist)
        assert np.array_equal(with_rule[0], guard.at_the_edge(c, valid, dist, across, 1.0))
        assert np.array_equal(with_rule[1], normal)
        ruled += int(np.sum(with_rule[0] != across))
    assert found >= 20, found  # the readings do give normal bounds nearer than the ones across
    assert ruled >= 5, ruled  # ... and the at-the-edge rule acts


def test_the_at_the_edge_rule_bounds_the_row_across_only_for_an_obstacle_at_the_edge(sim, guard):
    """Where the model rule refutes every placement (``d_far``), an edge sensor that sees more than every sensor
    further inward of its face bounds the row across by its own near sensors' estimate; an obstacle that the
    inward sensors see as strongly (over the face) leaves it ``d_far``. Untrusted inward sensors see nothing."""
    v_far = sim.physics.v_far
    g = next(g for g in range(guard.count) if (guard.inward_sensors[g] >= 0).sum() >= 2)
    s1 = guard.edge_sensor[g]
    inward = guard.inward_sensors[g][guard.inward_sensors[g] >= 0]
    c = np.full(sim.skin.count, v_far)
    c[s1] = v_far - 1.0
    dist = np.full(sim.skin.count, 1.0)
    own = guard.sensors[g][guard.sensors[g] >= 0]
    dist[own] = np.linspace(0.05, 0.07, own.size)
    ok = np.ones(sim.skin.count, dtype=bool)
    refuted = np.full(guard.count, 1.0)
    c_edge = c.copy()
    c_edge[inward] = v_far - 0.5  # inward sees half as much: at the edge
    assert guard.at_the_edge(c_edge, ok, dist, refuted, 1.0)[g] == pytest.approx(dist[own].min())
    c_over = c.copy()
    c_over[inward[0]] = v_far - 0.9  # one inward sensor sees it about as well: over the face
    assert guard.at_the_edge(c_over, ok, dist, refuted, 1.0)[g] == 1.0
    untrusted = ok.copy()
    untrusted[inward[0]] = False
    assert guard.at_the_edge(c_over, untrusted, dist, refuted, 1.0)[g] == pytest.approx(dist[own].min())
    found = refuted.copy()
    found[g] = 0.08  # the model rule's own bound is kept
    assert guard.at_the_edge(c_edge, ok, dist, found, 1.0)[g] == 0.08
    assert np.all(guard.at_the_edge(np.full(sim.skin.count, v_far), ok, dist, refuted, 1.0) == 1.0)  # sees nothing


@pytest.mark.slow  # three console episodes of up to 5 s, twice
@pytest.mark.parametrize("index", [326, 3179, 5455])
def test_campaign_side_edge_contacts_are_stopped_by_the_at_the_edge_rule(index, monkeypatch):
    """Issue 15's campaign A9 (seed 0, fusion): the upper arm's side edge in its elbow half swept in its own
    plane into the 60 mm pipe (326, 5455) or a pipe (3179) tilted down past the edge, every placement beside the
    edge refuted. Without the at-the-edge rule (its ratio 0) the default touches; with it, it stops short."""
    from whap_console.tools.stress import replay_episode

    kw = dict(estimate="fusion", operator="console")
    new = replay_episode(0, index, DEFAULT_STRATEGY, **kw)
    monkeypatch.setattr(ep, "AT_EDGE_RATIO", 0.0)
    old = replay_episode(0, index, DEFAULT_STRATEGY, **kw)
    assert old["contact"] is not None and old["contact"]["links"] == ["link2"] and old["contact"]["on_sensed_face"]
    assert new["contact"] is None and new["min_clearance_sensed"] > 0.0


def test_an_unknown_rule_is_refused(sim):
    with pytest.raises(ValueError, match="veto"):
        EdgePointGuard(sim.skin, sim.robot, sim.physics, 0.003, sim.clearance_model, veto="nearest")


def test_zero_command_stays_zero_and_the_default_uses_edge_points():
    assert DEFAULT_STRATEGY == "whap_hold"
    assert getattr(make_strategy("whap_hold"), "needs_edge_points", False)
    assert make_strategy("whap_hold").edge_rule == "model"
    assert not getattr(make_strategy("whap_hold_no_edges"), "needs_edge_points", False)
    s = Simulation.default()
    assert s.controller.edge_points is not None and s.controller.edge_points.veto == "model"
    s.reset(s.robot.home, seed=0)
    for _ in range(20):
        snap = s.step(np.zeros(6))
        assert np.all(snap.qd_applied == 0.0)


def test_the_witness_rule_blocks_the_escape_the_model_rule_keeps_free():
    """On the optimised layout the first rule's witness is missing or weak at the forearm's inner face: with the
    pipe 20 mm over it, its edge points claim 0 mm and stop the waist (compare's escape ratio ~0). The model rule
    finds the readings explained by nothing beside those edges."""
    setups = cmp.scenario_setups()
    witness = cmp.run_scenario(setups["escape_inside_dmin"], "whap_hold_edges_witness")
    model = cmp.run_scenario(setups["escape_inside_dmin"], "whap_hold")
    assert witness["escape_speed_ratio"] < 0.1
    assert model["escape_speed_ratio"] >= 0.995


_SIMS: dict = {}


def _case(strategy, pose, frame, axis, seconds=cmp.HOLD_SECONDS, scene="both_sides_forearm"):
    s = cmp.hold_simulation(scene, strategy)
    return cmp.run_hold_case(s, scene, pose, frame, axis[:-1], 1 if axis[-1] == "+" else -1, seconds)


def test_the_elbow_end_stops_short_of_the_pipe_beside_it():
    """hold_both_sides_forearm_home_tool_vx-: without the edge guard the hold strategy meets pipe_outer with the
    upper arm's rounded elbow end (its nearest sensor reading ~98 mm at contact, 0.94 s in); with it (the default)
    it stops before and rests (the full 20 s are the slow test below)."""
    plain = _case("whap_hold_no_edges", "home", "tool", "vx-", 4.0)
    assert plain["contact_link"] == "link2" and plain["contact_cause"].startswith("sensing") and plain["contact_t"] < 2
    edges = _case("whap_hold", "home", "tool", "vx-", 4.0)
    assert edges["contact_link"] is None and edges["min_sensed_clearance_mm"] > 10.0, edges
    assert edges["settled"], edges


#: the sensing-caused sensed-link contacts of the hold matrix on the default (optimised) skin with the hold strategy
#: without edge points (29, docs/hold_matrix.md) that the edge guard removes (25: all but the four link3 contacts
#: on the forearm's inner face between L3_in_s1 and L3_in_s3, below)
FIXED = [
    ('both_sides_forearm', 'qz', 'world', 'vx-'),
    ('both_sides_forearm', 'qz', 'world', 'vz+'),
    ('both_sides_forearm', 'qz', 'world', 'wy-'),
    ('both_sides_forearm', 'qz', 'tool', 'vx-'),
    ('both_sides_forearm', 'qz', 'tool', 'vz+'),
    ('both_sides_forearm', 'qz', 'tool', 'wy-'),
    ('both_sides_forearm', 'qr', 'world', 'vx+'),
    ('both_sides_forearm', 'qr', 'tool', 'vx+'),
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
    # the default skin with the edge term (issue 15, w = 1.45 on the upper arm; L2_s25/s26 now 26 mm from the
    # elbow end's tip, before 41–46 mm): the edge point at the tip held the arm at ~10 mm for 6 s, then the readings
    # of the face's inner sensors (L2_s16…s23), stronger than a 0.4 m pipe beside the tip gives, refuted every
    # placement (d_far) and the end swept into the 2 m pipe_riser at 8.1 s; the model rule's strongest
    # explanation is now a pipe as long as fits, up to edge_points.MODEL_PIPE_LENGTH = 2 m
    ('hazardous_waste_cell', 'qz', 'world', 'vy+'),
    ('hazardous_waste_cell', 'qz', 'tool', 'vy+'),
]

#: the four that remain with the default (single) estimate: the pipe touches the forearm's inner face *between*
#: L3_in_s1 and L3_in_s3 (57 and 63 mm off their axes; they read 76–86 mm), not at an edge — the neighbour-fusion
#: estimate (SimConfig.estimate = "fusion", issue 15) sees them: no contact, all four rest short of the pipe (the
#: fourth, fig6_pipe qz tool vy+, skimmed along it 0.6 mm away without settling until the edge guard's
#: at-the-edge rule: it rests 29 mm away)
INTERIOR = [
    ('default', 'qs', 'world', 'vy+', True),
    ('default', 'qs', 'tool', 'vy+', True),
    ('fig6_pipe', 'qz', 'world', 'vy+', True),
    ('fig6_pipe', 'qz', 'tool', 'vy+', True),
]


@pytest.mark.slow
@pytest.mark.parametrize("scene,pose,frame,axis", FIXED)
def test_edge_points_remove_the_sensing_contacts(scene, pose, frame, axis):
    s = _SIMS.get(scene) or _SIMS.setdefault(scene, cmp.hold_simulation(scene, "whap_hold"))
    r = cmp.run_hold_case(s, scene, pose, frame, axis[:-1], 1 if axis[-1] == "+" else -1)
    assert r["contact_link"] not in ("link2", "link3"), r
    assert r["settled"], r


@pytest.mark.slow
@pytest.mark.parametrize("scene,pose,frame,axis,settles", INTERIOR)
def test_the_interior_contacts_are_sensing_between_sensors_and_fusion_holds_them(scene, pose, frame, axis, settles):
    single = _case("whap_hold", pose, frame, axis, 6.0, scene)
    assert single["contact_link"] == "link3" and single["contact_cause"].startswith("sensing"), single
    fused = cmp.run_hold_case(cmp.hold_simulation(scene, "whap_hold", "fusion"), scene, pose, frame, axis[:-1],
                              1 if axis[-1] == "+" else -1)
    assert fused["contact_link"] is None and fused["min_sensed_clearance_mm"] > 0.0, fused
    assert fused["settled"] == settles, fused
