"""Contact is a protective stop: ground-truth clearance ≤ 0 latches, the arm stops at once, an acknowledgement
backs it off and releases it; the console shows it (colours, CONTACT, true clearance vs sensor estimate)."""

from __future__ import annotations

import numpy as np

from whap_console.core.obstacles import Obstacle
from whap_console.sim.scenes import fig6_pipe, fig6_sensors, waist_rotation_twist
from whap_console.sim.simulation import Contact, SimConfig, Simulation


def _raw_into_pipe(**cfg) -> tuple[Simulation, np.ndarray]:
    """The raw command (strategy none) turning the forearm's inner face into the Fig. 6 pipe, 40 mm away."""
    sim = Simulation(SimConfig(strategy="none", twist_frame="tool", **cfg))
    sim.set_obstacles([fig6_pipe(sim.robot, sim.skin, 0.040, 0.040)])
    return sim, waist_rotation_twist(sim.robot, 0.25)


def _until_contact(sim, twist, steps=200):
    for _ in range(steps):
        snap = sim.step(twist)
        if snap.contact is not None:
            return snap
    raise AssertionError("no contact")


def test_contact_latches_and_the_arm_stops_at_once():
    sim, twist = _raw_into_pipe()
    snap = _until_contact(sim, twist)
    c = snap.contact
    assert isinstance(c, Contact) and c.link == "link3" and c.obstacle == "pipe"
    assert c.clearance <= 0.0 and c.clearance > -0.0025 - 1e-9  # one period's travel at 0.25 m/s at most
    assert c.t == snap.t and c.step == snap.step
    assert ("contact", "link3", "pipe", c.clearance, c.t) in snap.events
    q_stop = snap.q.copy()
    for _ in range(50):  # the operator keeps pushing: nothing moves, the latch stays
        s = sim.step(twist)
        assert np.array_equal(s.q, q_stop) and not np.any(s.qd_applied)
        assert s.contact == c
        assert not any(e[0] == "contact" for e in s.events)  # latched once, not re-reported


def test_nothing_in_flight_moves_after_the_stop():
    sim, twist = _raw_into_pipe(command_delay=0.05)  # 5 periods of commands in the pipeline
    snap = _until_contact(sim, twist)
    for _ in range(10):
        assert np.array_equal(sim.step(np.zeros(6)).q, snap.q)


def test_acknowledge_backs_off_one_period_and_releases():
    sim, twist = _raw_into_pipe()
    before = None
    for _ in range(200):
        q_prev = sim.q.copy()
        snap = sim.step(twist)
        if snap.contact is not None:
            before = q_prev
            break
    assert before is not None
    assert sim.contact is not None
    assert sim.acknowledge_contact() is True
    assert sim.contact is None and np.array_equal(sim.q, before)  # reverse of the last motion: one period back
    assert sim.clearance_model.compute(sim.kinematics()).minimum() > 0.0
    away = sim.step(-twist)
    assert away.contact is None and away.clearance > 0.0 and ("contact_ack", "link3", "pipe") in away.events
    assert sim.acknowledge_contact() is False  # nothing latched
    again = _until_contact(sim, twist)  # pushing in again is a new contact
    assert again.contact.link == "link3"


def test_an_obstacle_moved_onto_the_arm_latches_and_the_operator_can_drive_away():
    sim = Simulation.default(strategy="none", twist_frame="tool")
    pipe = fig6_pipe(sim.robot, sim.skin, -0.010, -0.010)  # 10 mm inside the forearm's inner face
    sim.set_obstacles([pipe])
    snap = sim.step(np.zeros(6))
    assert snap.contact is not None and snap.contact.obstacle == "pipe"
    depth = snap.contact.clearance
    assert sim.acknowledge_contact()
    assert np.array_equal(sim.q, snap.q)  # the arm did not move into it: nothing to back off
    toward = waist_rotation_twist(sim.robot, 0.1)
    s = sim.step(-toward)  # away: allowed although still touching
    assert s.contact is None and s.clearance > depth
    s = sim.step(toward)  # deeper than acknowledged: latched again
    for _ in range(3):
        if s.contact is not None:
            break
        s = sim.step(toward)
    assert s.contact is not None


def test_reset_clears_the_latch():
    sim, twist = _raw_into_pipe()
    _until_contact(sim, twist)
    sim.reset()
    assert sim.contact is None and sim.step(np.zeros(6)).contact is None


def test_loop_command_and_recording_carry_the_contact(tmp_path):
    from whap_console.io.recording import Recorder, compare_resimulation, load_recording, resimulate
    from whap_console.sim.loop import AcknowledgeContact

    sim, twist = _raw_into_pipe()
    path = tmp_path / "contact.whaprec"
    rec = Recorder(path, sim)
    snaps = []
    for _ in range(200):
        snaps.append(sim.step(twist))
        rec.append(snaps[-1])
        if snaps[-1].contact is not None:
            break

    class _Loop:  # what AcknowledgeContact.apply needs of a ControlLoop
        pass

    loop = _Loop()
    loop.sim = sim
    AcknowledgeContact().apply(loop)
    assert sim.contact is None
    for _ in range(20):
        snaps.append(sim.step(-twist))
        rec.append(snaps[-1])
    rec.close()
    back = load_recording(path)
    kinds = [ev[0] for i in range(back.frames) for ev in back.events_at(i)]
    assert "contact" in kinds and "contact_ack" in kinds
    again = resimulate(back)
    assert all(v is None or v == 0 for v in compare_resimulation(back, again).values())
    assert any(s.contact is not None for s in again) and again[-1].contact is None


# --- the console's status section ------------------------------------------------------------------------
def test_status_separates_true_clearance_and_sensor_estimate():
    from whap_console.console.panel import clearance_status_lines

    sim = Simulation.default()
    snap = sim.step(np.zeros(6))
    names = sim.skin.names
    far = sim.calibration.d_far
    # nothing near: the estimate says nothing about a nearest sensor
    snap_far = type(snap)(**{**snap.__dict__, "distance_estimate": np.full(len(names), far)})
    (line,) = clearance_status_lines(snap_far, names, 0.03, 0.10)
    assert "**True clearance** (ground truth)" in line and "**Sensor estimate** (controller)" in line
    assert "nothing sensed within d_max (100 mm)" in line
    assert not any(n in line for n in names)
    # one sensor at 45 mm: named, with its estimate
    est = np.full(len(names), far)
    one = names[len(names) // 2]  # any sensor
    est[names.index(one)] = 0.045
    (line,) = clearance_status_lines(type(snap)(**{**snap.__dict__, "distance_estimate": est}), names, 0.03, 0.10)
    assert f"45 mm at **{one}**" in line and f"{snap.clearance * 1000:.1f} mm" in line
    # a contact: CONTACT with link and obstacle first
    c = Contact("link3", "pipe", -0.001, 1.23, 123)
    lines = clearance_status_lines(type(snap)(**{**snap.__dict__, "contact": c}), names, 0.03, 0.10)
    assert lines[0].startswith("**CONTACT** link3 ↔ pipe") and "Acknowledge contact" in lines[0]


def test_console_colours_the_contact_and_the_button_acknowledges():
    from support import wait_for
    from test_console_server import ViserWire

    from whap_console.console import colors
    from whap_console.console.app import Console
    from whap_console.sim.loop import Call

    c = Console(port=0).start()
    try:
        w = ViserWire(c.url)
        wait_for(lambda: c.arbiter.driver == "viser-0", 10, "the first browser to drive")
        ack = w.find_gui("Acknowledge contact", "GuiButtonMessage")
        robot = c.scene.robot
        pipe = fig6_pipe(robot, c.sim.skin, -0.010, -0.010)  # onto the forearm's inner face
        c.loop.post(Call(lambda lp: lp.sim.set_obstacles([pipe]), "the pipe onto the forearm"))
        wait_for(lambda: c.loop.latest() is not None and c.loop.latest().contact is not None, 10, "the contact")
        link = c.loop.latest().contact.link  # the deepest touching link (the pipe lies along forearm and wrist)
        wait_for(lambda: c.scene.contact == (link, "pipe"), 10, "the scene to show the contact")
        assert all(tuple(h.color) == colors.CONTACT for h, _ in c.scene.link_meshes[link])
        assert tuple(c.scene.obstacle_nodes["pipe"]["shape"].color) == colors.CONTACT
        wait_for(lambda: f"**CONTACT** {link} ↔ pipe" in next(iter(c.panels.values())).status_md.content, 10,
                 "the status line")
        wait_for(lambda: next(iter(c.panels.values())).ack_btn.visible, 10, "the button")
        w.click(ack)
        wait_for(lambda: c.loop.latest().contact is None, 10, "the acknowledgement")
        wait_for(lambda: c.scene.contact is None, 10, "the colours back")
        assert all(tuple(h.color) == tuple(rgb) for h, rgb in c.scene.link_meshes[link])
        wait_for(lambda: "CONTACT" not in next(iter(c.panels.values())).status_md.content, 10,
                 "the status line without CONTACT")
    finally:
        c.stop()


def test_obstacle_names_in_contact_come_from_the_scene():
    sim = Simulation(SimConfig(strategy="none", twist_frame="tool"))
    pos, _ = sim.skin.world_poses(sim.kinematics())
    ball = Obstacle.sphere("ball", pos[sim.skin.names.index(fig6_sensors(sim.skin)[1])], 0.02)  # on the forearm's
    # inner face, on a sensor of the Fig. 6 row
    sim.set_obstacles([fig6_pipe(sim.robot, sim.skin, 0.3, 0.3), ball])
    snap = sim.step(np.zeros(6))
    assert snap.contact is not None and snap.contact.obstacle == "ball" and snap.contact.link == "link3"
