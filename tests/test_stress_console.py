"""The console operator of the stress campaign (``--operator console``): twists within the console's limits in
the four kinds, obstacles tagged in / outside the detection envelope, impact speed and cause per contact, the
workers' state()/restore() equal to the old reset() path, and one count behind the progress bar and the summary."""

import json
import math
import re
import subprocess
import sys

import numpy as np
import pytest

from whap_console.core.constants import CONSOLE_V_MAX, CONSOLE_W_MAX
from whap_console.core.obstacles import Obstacle
from whap_console.sim.loop import OperatorState
from whap_console.tools.stress import (
    CONSOLE_KINDS,
    CONSOLE_OBSTACLES,
    HEADLINE,
    START_CLEARANCE,
    ConsoleOperator,
    Operator,
    ProgressTally,
    _contact_location,
    _place_console,
    console_limits,
    episode_steps,
    generate_episode,
    make_simulation,
    obstacle_class,
    replay_episode,
    run_episode,
    run_stress,
    sensed_face_contact,
    summarise,
)


@pytest.fixture(scope="module")
def sim():
    return make_simulation()


def test_console_limits_are_the_consoles_own():
    op = OperatorState()
    assert (op.v_max, op.w_max) == (CONSOLE_V_MAX, CONSOLE_W_MAX) == (0.25, 0.5)
    assert np.array_equal(console_limits(), [0.25] * 3 + [0.5] * 3)


def test_console_episodes_command_only_what_the_console_can(sim):
    """Every kind and both frames occur; every twist of every period is inside the console's box; held is one
    slider at full deflection toward the obstacle; the scene is one obstacle in front of a sensed face."""
    limits = console_limits()
    seen = set()
    for i in range(40):
        ep = generate_episode(9, i, sim.robot, sim.skin, sim.clearance_model, operator="console")
        assert ep.operator == "console" and ep.scenario in CONSOLE_KINDS and len(ep.obstacles) == 1
        assert sim.clearance_model.compute(ep.q0).minimum() >= START_CLEARANCE
        assert sim.skin.link_names[sim.skin.names.index(ep.target_sensor)] in ("link2", "link3")
        seen.add((ep.scenario, ep.drive.frame))
        op = ConsoleOperator(ep.drive)
        q = ep.q0.copy()
        rng = np.random.default_rng(i)
        for k in (0, 1, 57, 250, episode_steps(0.01, "console") - 1):
            tw = op.twist(k, sim.robot.kinematics(q))
            assert np.all(np.abs(tw) <= limits + 1e-12), (i, k, tw)
            q = np.clip(q + rng.normal(0, 0.05, q.size), sim.robot.q_lower, sim.robot.q_upper)
        if ep.scenario == "held":
            f = ep.drive.fraction
            assert np.count_nonzero(f) == 1 and np.max(np.abs(f)) == 1.0
            assert ep.details["approach_speed"] > 0  # the held axis drives the face toward the obstacle
        if ep.scenario in ("straight", "grazing"):
            assert np.max(np.abs(ep.drive.fraction)) == pytest.approx(ep.drive.deflection)
    assert seen == {(k, f) for k in CONSOLE_KINDS for f in ("world", "tool")}


def test_the_straight_stick_moves_the_aimed_point_toward_the_obstacle(sim):
    ep = next(e for e in (generate_episode(4, i, sim.robot, sim.skin, sim.clearance_model, operator="console")
                          for i in range(40)) if e.scenario == "straight")
    from whap_console.tools.stress import _point_jacobian_world

    kin = sim.robot.kinematics(ep.q0)
    tw = ConsoleOperator(ep.drive).twist(0, kin)
    qd = np.linalg.solve(kin.ee_jacobian(ep.drive.frame), tw)  # Eq. 4 at a regular pose
    jp = _point_jacobian_world(kin, ep.drive.aim.link, ep.drive.aim.point_in_link)
    v = jp @ qd
    n = ep.drive.aim.direction_in_world
    best = jp @ np.linalg.pinv(jp, rcond=1e-6) @ n  # the closest the link's joints can come to "straight along n"
    assert v @ n > 0
    assert np.linalg.norm(np.cross(v, best)) < 1e-6 * np.linalg.norm(v) * np.linalg.norm(best)


@pytest.mark.parametrize("obstacle,cls", [
    (Obstacle.cylinder("p", [1, 0, 0], [0, 0, 1], 0.030, 0.6), "in"),  # the paper's 60 mm pipe
    (Obstacle.cylinder("p", [1, 0, 0], [0, 0, 1], 0.029, 0.6), "out"),
    (Obstacle.cylinder("r", [1, 0, 0], [0, 0, 1], 0.005, 0.6), "out"),  # a rod
    (Obstacle.sphere("b", [1, 0, 0], 0.050), "in"),  # a 100 mm ball
    (Obstacle.sphere("b", [1, 0, 0], 0.049), "out"),
    (Obstacle("plate", "pl", [1, 0, 0], np.eye(3), extents=np.array([0.3, 0.4, 0.005])), "in"),
    (Obstacle.box("bx", [1, 0, 0], [0.1, 0.12, 0.3], np.eye(3)), "in"),
    (Obstacle.box("bx", [1, 0, 0], [0.05, 0.08, 0.3], np.eye(3)), "out"),
])
def test_obstacle_class_is_the_envelope(obstacle, cls):
    assert obstacle_class(obstacle) == cls


def test_every_console_obstacle_kind_is_drawn_in_its_class():
    rng = np.random.default_rng(0)
    n = np.array([0.0, 0.0, 1.0])
    for kind, (_, _, cls) in CONSOLE_OBSTACLES.items():
        for _ in range(200):
            assert obstacle_class(_place_console(rng, kind, np.zeros(3), n, 0.1)) == cls, kind


def _old_reset_path(sim, episode, strategy, steps):
    """The workers' way before issue 14: set_strategy, set_obstacles, reset(q0, seed), then the same loop."""
    sim.set_strategy(strategy)
    sim.set_twist_frame(episode.drive.frame if episode.drive is not None else "world")
    sim.set_obstacles(episode.obstacles)
    sim.reset(episode.q0, seed=episode.sim_seed)
    op = ConsoleOperator(episode.drive) if episode.drive is not None else Operator(episode.segments)
    out = []
    for k in range(steps):
        snap = sim.step(op.twist(k, sim.kinematics()))
        out.append((snap.q.copy(), snap.clearance))
        if snap.clearance_by_link.min() <= 0.0:
            break
    return out


@pytest.mark.parametrize("operator", ["adversarial", "console"])
def test_restore_gives_what_reset_gave(operator):
    """Workers put the reused simulation in each episode's start state with Simulation.restore (issue 14): the
    trajectory is the one the old reset() path gives, bit for bit, on a simulation used before."""
    a, b = make_simulation(), make_simulation()
    for index in (0, 1):
        ep = generate_episode(2, index, a.robot, a.skin, a.clearance_model, operator=operator)
        steps = 60
        ref = _old_reset_path(b, ep, "whap_hold", steps)
        rec = []
        from whap_console.tools.stress import episode_start_state

        a.set_strategy("whap_hold")
        a.restore(episode_start_state(a, ep, "whap_hold"))
        op = ConsoleOperator(ep.drive) if ep.drive is not None else Operator(ep.segments)
        for k in range(len(ref)):
            snap = a.step(op.twist(k, a.kinematics()))
            rec.append((snap.q.copy(), snap.clearance))
        assert all(np.array_equal(x[0], y[0]) and x[1] == y[1] for x, y in zip(rec, ref, strict=True))
        a.step(np.ones(6))  # leave it dirty for the next episode


def _straight_into_a_plate(sim):
    """An episode whose held straight stick drives a forearm sensor into a plate in front of it (``none``)."""
    for index in range(200):
        ep = generate_episode(1, index, sim.robot, sim.skin, sim.clearance_model, ("straight",), "console")
        if ep.obstacle_kinds == ["plate"] and not ep.drive.closed_loop:
            r = run_episode(sim, ep, "none", episode_steps(0.01, "console"))
            if r["contact"] is not None and r["contact"]["sensed"]:
                return ep, r
    raise AssertionError("no such episode")


def test_impact_speed_is_the_approach_speed_along_the_contact_normal(sim):
    """Against the closing rate of the touching pair's clearance over the last period (a different measure of the
    same speed): equal to a few per cent; and the cause names what the controller estimated."""
    ep, r = _straight_into_a_plate(sim)
    c = r["contact"]
    assert c["impact_speed"] > 0.01 and c["cause"] in ("sensing", "control")
    sim.set_strategy("none")
    from whap_console.tools.stress import episode_start_state

    sim.restore(episode_start_state(sim, ep, "none"))
    op = ConsoleOperator(ep.drive)
    link = sim.clearance_model.links.index(c["stop"]["link"])
    prev = None
    for k in range(c["step"]):
        snap = sim.step(op.twist(k, sim.kinematics()))
        d = snap.clearance_by_link[link]
        if k < c["step"] - 1:
            prev = d
    rate = (prev - d) / sim.config.dt
    assert c["impact_speed"] == pytest.approx(rate, rel=0.05, abs=2e-3)
    assert _contact_location(sim, snap)["on_sensed_face"] == c["on_sensed_face"]


def _record(strategy, contact, cls="in", scenario="straight"):
    return {"seed": 0, "index": 0, "strategy": strategy, "scenario": scenario, "obstacles": ["pipe60"],
            "target_sensor": "s", "gap": 0.1, "details": {}, "steps": 10, "contact": contact,
            "min_clearance_sensed": -0.001 if contact else 0.05, "min_clearance_unsensed": 0.1,
            "min_clearance_by_link": {}, "operator": "console", "frame": "world", "end": "contact",
            "obstacle_class": cls}


def test_progress_and_summary_count_the_same_thing():
    """Issue 17: 'sensed contacts 7' in the progress vs '6 on sensed faces' in the summary. A sensed link that
    touched off its sensed faces (its edge) is a sensed contact but not a contact on a sensed face: neither the
    bar nor the summary counts it."""
    on_face = {"step": 5, "links": ["link3"], "sensed": True, "unsensed": False, "on_sensed_face": True,
               "nearest_sensor": "s", "lateral_to_sensor": 0.02, "impact_speed": 0.1, "cause": "sensing",
               "estimate_at_contact": 0.05}
    edge = dict(on_face, on_sensed_face=False)
    bare = dict(on_face, links=["link5"], sensed=False, unsensed=True, on_sensed_face=True, cause="bare link")
    records = [_record("whap", on_face), _record("whap", edge), _record("whap", bare), _record("whap", None),
               _record("none", on_face), _record("none", on_face, "out")]
    tally = ProgressTally(("whap", "none"))
    text = tally.update(0, records[:3])
    text = tally.update(1, records[3:])
    summary = summarise(records, ("whap", "none"), "console")
    for s in ("whap", "none"):
        assert tally.counts[s] == summary[s]["sensed_face_contacts"] == sum(sensed_face_contact(r) for r in records
                                                                            if r["strategy"] == s)
    assert text == f"{HEADLINE}: whap 1, none 2"
    assert summary["whap"]["sensed_contacts"] == 2  # the edge contact is a sensed contact, not on a face
    assert summary["none"]["by_class"]["out"]["sensed_face_contacts"] == 1
    assert summary["whap"]["by_class"]["in"]["impact_speed"]["contacts"] == 3


@pytest.mark.slow  # a console campaign through the CLI: over 1 s, the full run keeps it
def test_cli_progress_line_and_summary_agree(tmp_path):
    r = subprocess.run([sys.executable, "-m", "whap_console.cli", "stress", "--episodes", "2", "--workers", "1",
                        "--batch-size", "1", "--out", str(tmp_path), "--strategies", "whap_hold,none", "--seed", "0"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    data = json.loads((tmp_path / "stress.json").read_text())
    last = re.findall(rf"{HEADLINE}: whap_hold (\d+), none (\d+)", r.stderr)[-1]
    for s, n in zip(("whap_hold", "none"), last, strict=True):
        v = data["strategies"][s]["sensed_face_contacts"]
        assert int(n) == v
        assert f"stress: {s}: 2 episodes, {v} {HEADLINE}," in r.stdout
    assert "in the envelope" in r.stdout and "impact speed median" in r.stdout


@pytest.mark.slow  # two console campaigns and replays
def test_console_campaign_report_is_the_same_on_two_workers_and_replays(tmp_path):
    kw = dict(strategies=("whap_hold", "none"), seed=6, progress=None, operator="console", batch_size=2)
    a = run_stress(6, tmp_path / "a", workers=1, **kw)
    b = run_stress(6, tmp_path / "b", workers=2, **kw)
    assert (tmp_path / "a" / "stress.json").read_bytes() == (tmp_path / "b" / "stress.json").read_bytes()
    assert a["operator"] == "console" and a["console_limits"] == {"v_max": 0.25, "w_max": 0.5}
    md = (tmp_path / "a" / "stress.md").read_text()
    assert "## By obstacle class" in md and "## Against `none`" in md and "operator='console'" in md
    for s in kw["strategies"]:
        v = a["strategies"][s]
        assert sum(c["episodes"] for c in v["by_class"].values()) == 6
        assert sum(c["sensed_face_contacts"] for c in v["by_class"].values()) == v["sensed_face_contacts"]
        for c in v["contacts"]:
            r = replay_episode(6, c["index"], s, operator="console")
            assert r["contact"]["step"] == c["step"] and r["contact"]["impact_speed"] == c["impact_speed"]
    assert b["strategies"] == a["strategies"]


def test_resume_shortens_a_campaign_by_whole_batches(tmp_path):
    """A killed long campaign is reported over the batches it finished: --resume with fewer episodes (whole
    batches) reuses them; a count that splits a batch is refused with one message."""
    from whap_console.core.errors import ConfigError

    kw = dict(strategies=("none",), seed=1, progress=None, operator="console", batch_size=2, workers=1)
    full = run_stress(4, tmp_path / "c", **kw)
    short = run_stress(2, tmp_path / "c", resume=True, **kw)
    run = json.loads((tmp_path / "c" / "run.json").read_text())
    assert run["units_computed"] == 0 and run["units_resumed"] == 1
    fresh = run_stress(2, tmp_path / "d", **kw)
    assert short == fresh and full["strategies"]["none"]["episodes"] == 4
    assert (tmp_path / "c" / "stress.json").read_bytes() == (tmp_path / "d" / "stress.json").read_bytes()
    with pytest.raises(ConfigError, match="multiples of the batch size"):
        run_stress(3, tmp_path / "c", resume=True, **kw)
    assert math.isfinite(full["strategies"]["none"]["min_clearance"])


@pytest.mark.slow  # several console campaigns: over 1 s, the full run keeps it
def test_campaigns_of_one_scene_set_combine_into_one_report(tmp_path):
    """``whap_hold`` and ``none`` run as two parallel campaigns report like one campaign with both."""
    from whap_console.core.errors import ConfigError
    from whap_console.tools.stress import combine_campaigns

    kw = dict(seed=3, progress=None, operator="console", batch_size=1, workers=1)
    run_stress(2, tmp_path / "hold", strategies=("whap_hold",), **kw)
    run_stress(3, tmp_path / "none", strategies=("none",), **kw)
    both = run_stress(2, tmp_path / "both", strategies=("whap_hold", "none"), **kw)
    rep = combine_campaigns([tmp_path / "hold", tmp_path / "none"], tmp_path / "combined")
    assert rep == both
    assert (tmp_path / "combined" / "stress.md").read_text() == (tmp_path / "both" / "stress.md").read_text()
    run_stress(2, tmp_path / "other", strategies=("none",), **dict(kw, seed=4))
    with pytest.raises(ConfigError, match="differs in seed"):
        combine_campaigns([tmp_path / "hold", tmp_path / "other"], tmp_path / "x")


def test_combine_names_the_default_skin_either_way(tmp_path):
    """A campaign run without ``--skin`` (manifest ``skin: null``) and one naming the default skin's file combine:
    the skins are compared as files, not as the names given; another skin file is still refused."""
    import shutil

    from whap_console.core.errors import ConfigError
    from whap_console.core.paths import PUMA560_SKIN, PUMA560_SKIN_GRID
    from whap_console.tools.stress import combine_campaigns

    kw = dict(seed=5, progress=None, operator="console", batch_size=1, workers=1)
    run_stress(1, tmp_path / "a", strategies=("none",), **kw)
    copy = tmp_path / "skin.toml"
    shutil.copyfile(PUMA560_SKIN, copy)
    run_stress(1, tmp_path / "d", strategies=("uniform_slowdown",), skin=str(copy), **kw)
    assert json.loads((tmp_path / "a" / "parts" / "manifest.json").read_text())["skin"] is None
    rep = combine_campaigns([tmp_path / "a", tmp_path / "d"], tmp_path / "ad")
    assert set(rep["strategies"]) == {"none", "uniform_slowdown"}
    run_stress(1, tmp_path / "g", strategies=("uniform_slowdown",), skin=str(PUMA560_SKIN_GRID), **kw)
    with pytest.raises(ConfigError, match="differs in skin"):
        combine_campaigns([tmp_path / "a", tmp_path / "g"], tmp_path / "x")
