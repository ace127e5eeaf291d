"""The stress campaign: a small run writes its report, every episode replays bit for bit from (seed, index),
the report does not depend on the number of worker processes, and the scenes are what they claim to be."""

import json

import numpy as np
import pytest
from support import cli

from whap_console.core.obstacles import ObstacleArrays, signed_distance_and_closest_point
from whap_console.tools.stress import (
    EPISODE_STEPS,
    SCENARIOS,
    START_CLEARANCE,
    episode_steps,
    generate_episode,
    make_simulation,
    replay_episode,
    run_stress,
)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("stress")
    report = run_stress(20, out, workers=1, strategies=("whap", "none"), seed=3, progress=None)
    return out, report


@pytest.mark.slow  # campaign run; the fast lane keeps test_cli_stress and the scene checks
def test_small_campaign_writes_the_report(campaign):
    out, report = campaign
    data = json.loads((out / "stress.json").read_text())
    md = (out / "stress.md").read_text()
    assert data["episodes"] == 20 and data["sensed_links"] == ["link2", "link3"]
    assert set(data["unsensed_links"]) >= {"link1", "link4", "link5", "link6"}
    for name in ("whap", "none"):
        s = data["strategies"][name]
        assert s["episodes"] == 20
        assert s["sensed_contacts"] + s["unsensed_contacts"] == len(s["contacts"])
        assert sum(s["sensed_contact_location"].values()) == s["sensed_contacts"]
        assert sum(b["episodes"] for b in s["by_scenario"].values()) == 20
        for c in s["contacts"]:
            assert c["seed"] == 3 and 0 <= c["index"] < 20 and c["links"]
        assert f"| {name} | 20 | {s['sensed_face_contacts']} | {s['sensed_contacts']} |" in md
        assert s["sensed_face_contacts"] == s["sensed_contacts"] - s["sensed_contact_location"]["off_the_sensed_faces"]
    assert data["strategies"] == report["strategies"]


@pytest.mark.slow  # campaign run; the fast lane keeps test_cli_stress and the scene checks
def test_replay_gives_the_identical_result(campaign):
    out, _ = campaign
    data = json.loads((out / "stress.json").read_text())
    picks = [(0, "whap"), (7, "none")]
    picks += [(c["index"], "whap") for c in data["strategies"]["whap"]["contacts"][:1]]
    picks += [(c["index"], "none") for c in data["strategies"]["none"]["contacts"][:1]]
    sim = make_simulation()
    for index, strategy in picks:
        a = replay_episode(3, index, strategy)
        b = replay_episode(3, index, strategy)  # a fresh simulation each time
        c = replay_episode(3, index, strategy, sim=sim)  # and a reused one, as in the workers
        assert a == b == c
    contacts = {(c["index"]) for c in data["strategies"]["none"]["contacts"]}
    if contacts:
        i = min(contacts)
        r = replay_episode(3, i, "none")
        assert r["contact"] is not None
        assert r["min_clearance_sensed"] <= 0 or r["min_clearance_unsensed"] <= 0


@pytest.mark.slow  # campaign run; the fast lane keeps test_cli_stress and the scene checks
def test_parallel_report_equals_serial(tmp_path):
    a = run_stress(4, tmp_path / "a", workers=1, strategies=("whap",), seed=11, progress=None)
    b = run_stress(4, tmp_path / "b", workers=2, strategies=("whap",), seed=11, progress=None)
    assert a["strategies"] == b["strategies"]


def test_scenes_are_in_front_of_sensed_faces_and_start_clear():
    sim = make_simulation()
    seen = set()
    for i in range(40):
        ep = generate_episode(5, i, sim.robot, sim.skin, sim.clearance_model)
        seen.add(ep.scenario)
        assert 0.060 <= ep.gap <= 0.250
        assert sim.clearance_model.compute(ep.q0).minimum() >= START_CLEARANCE
        assert sim.skin.link_names[sim.skin.names.index(ep.target_sensor)] in ("link2", "link3")
        if ep.scenario in ("pipe60", "straight", "grazing") or "between" not in ep.details:
            pos, nrm = sim.skin.world_poses(sim.robot.kinematics(ep.q0))
            k = sim.skin.names.index(ep.target_sensor)
            d, _ = signed_distance_and_closest_point(pos[k:k + 1], ObstacleArrays.pack(ep.obstacles[:1]))
            end_on = ep.obstacles[0].kind == "cylinder" and abs(
                ep.obstacles[0].rotation_obstacle_to_world[:, 2] @ nrm[k]) > 0.99
            assert d[0, 0] == pytest.approx(ep.gap, abs=1e-9 if not end_on else 1e-6)
        assert ep.segments and ep.segments[0].start == 0
    assert seen == set(SCENARIOS)
    # different indices give different scenes, the same index the same one
    a = generate_episode(5, 1, sim.robot, sim.skin, sim.clearance_model)
    b = generate_episode(5, 1, sim.robot, sim.skin, sim.clearance_model)
    c = generate_episode(5, 2, sim.robot, sim.skin, sim.clearance_model)
    assert np.array_equal(a.q0, b.q0) and not np.array_equal(a.q0, c.q0)


def test_cli_stress(tmp_path):
    from whap_console.cli import main  # in this process: test_cli_errors runs the command as a subprocess

    assert main(["stress", "--episodes", "2", "--workers", "1", "--out", str(tmp_path), "--strategies", "whap,none",
                 "--seed", "1"]) == 0
    data = json.loads((tmp_path / "stress.json").read_text())
    assert set(data["strategies"]) == {"whap", "none"}
    assert all(v["episodes"] == 2 for v in data["strategies"].values())
    assert data["operator"] == "console"  # the command's default operator
    assert data["episode_steps"] == episode_steps(0.01, "console") > EPISODE_STEPS


@pytest.mark.slow  # a soak run (~2.5 s): over 1 s, the full run keeps it
def test_soak_smoke(capsys):
    """The soak benchmark (``whap-console soak``) runs, reports its numbers and stays healthy."""
    from whap_console.cli import main  # in this process (the subprocess start-up cost more than the soak)

    assert main(["soak", "--seconds", "0.8", "--rate", "200", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["finite"] and data["faults_flagged"] == []
    assert data["steps"] > 100 and data["target_rate_hz"] == 200
    assert data["step_ms"]["median"] > 0 and data["rss"]["start_mib"] > 0
    assert {"worst_overrun_ms", "overruns", "achieved_rate_hz", "python_objects"} <= set(data)


@pytest.mark.slow  # campaign run; the fast lane keeps test_cli_stress and the scene checks
def test_ideal_sensor_and_custom_skin_campaign_is_recorded_and_replays(tmp_path):
    """``--sensor ideal --skin FILE``: the workers build the same simulation as the parent (serial = parallel),
    the report says which skin and sensor model it measured, and contacts replay with the same options."""
    from whap_console.core.paths import URDF_DIR

    dense = URDF_DIR / "puma560_skin_dense.toml"
    a = run_stress(4, tmp_path / "a", workers=1, seed=2, progress=None, skin=dense, sensor="ideal")
    b = run_stress(4, tmp_path / "b", workers=2, seed=2, progress=None, skin=dense, sensor="ideal")
    assert a["strategies"] == b["strategies"]
    assert a["sensor_model"] == "ideal" and a["sensors"] == 190 and a["skin"].endswith("puma560_skin_dense.toml")
    md = (tmp_path / "a" / "stress.md").read_text()
    assert "ideal range sensor" in md
    assert f"replay_episode(SEED, INDEX, 'STRATEGY', skin={str(dense)!r}, sensor='ideal'))" in md
    default = run_stress(4, tmp_path / "c", workers=1, seed=2, progress=None)
    assert default["sensor_model"] == "whap" and default["sensors"] == 49
    assert default["strategies"] != a["strategies"]  # a different campaign: other scenes, other sensing
    for index in range(4):
        r = replay_episode(2, index, "whap", skin=dense, sensor="ideal")
        assert r == replay_episode(2, index, "whap", skin=dense, sensor="ideal")
        in_report = [c for c in a["strategies"]["whap"]["contacts"] if c["index"] == index]
        assert (r["contact"] is not None) == bool(in_report)
        assert r["target_sensor"] in make_simulation(skin=dense, sensor="ideal").skin.names


@pytest.mark.parametrize("args,needle", [(["--sensor", "sonar"], "--sensor"),
                                          (["--skin", "/nonexistent/skin.toml"], "skin.toml")])
def test_cli_stress_rejects_a_bad_sensor_or_skin_in_one_line(tmp_path, args, needle):
    r = cli("stress", "--episodes", "1", "--workers", "1", "--out", tmp_path, *args)
    assert r.returncode == 2
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr
