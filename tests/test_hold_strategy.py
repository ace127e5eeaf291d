"""The default strategy ``whap_hold``: Eq. 14's per-joint bounds, the commanded twist tracked within them.

Properties (against random inputs), the paper's cases it must leave as they are (Fig. 6 identical, escape and
sliding free, no push under zero command), and the held commands of issue 12 in the fast lane (the exhaustive
hold matrix is ``tests/test_hold_matrix.py``, slow)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import examples

from whap_console.core.strategies.base import ControlContext
from whap_console.core.strategies.hold import WhapHold, approach_scale
from whap_console.core.strategies.registry import DEFAULT_STRATEGY, make_strategy
from whap_console.core.whap_filter import whap_filter_eq14
from whap_console.sim.simulation import SimConfig, Simulation


def _ctx(J, readings, qd_ref, jac_ee, twist, limited=None):
    m, n = J.shape
    return ControlContext(q=np.zeros(n), twist=twist, qd_ref=qd_ref, jacobian_ee=jac_ee, sensor_jacobian=J,
                          readings=readings, c_max=np.full(m, 1.0), c_min=np.full(m, 0.2), d_min=0.03,
                          d_max=0.1, distance_estimate=np.full(m, 0.05), normal_in_world=np.zeros((m, 3)),
                          valid=np.ones(m, bool), dt=0.01, qd_max=np.full(n, 3.0), limited=limited)


@st.composite
def _cases(draw):
    n, m = 6, draw(st.integers(1, 8))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    J = rng.normal(size=(m, n)) * (rng.random((m, n)) < 0.6)
    readings = rng.uniform(0.0, 1.3, size=m)  # beyond d_max, inside the band and inside d_min
    jac_ee = rng.normal(size=(6, n))
    qd_ref = rng.normal(size=n) * (rng.random(n) < 0.8)
    return J, readings, qd_ref, jac_ee, jac_ee @ qd_ref


def test_it_is_the_default():
    assert DEFAULT_STRATEGY == "whap_hold" and SimConfig().strategy == "whap_hold"
    assert Simulation.default().controller.strategy.name == "whap_hold"
    assert make_strategy("whap").name == "whap"  # the paper's literal Eq. 14 stays available


@settings(max_examples=examples(300), deadline=None)
@given(_cases())
def test_never_more_than_eq14_per_joint_and_never_a_faster_approach(case):
    J, readings, qd_ref, jac_ee, twist = case
    out = WhapHold()(_ctx(J, readings, qd_ref, jac_ee, twist))
    qd14 = whap_filter_eq14(J, readings, np.full(J.shape[0], 1.0), np.full(J.shape[0], 0.2), qd_ref).qd_filtered
    qd = out.qd_filtered
    assert np.all(np.abs(qd) <= np.abs(qd14) + 1e-12)  # each joint within Eq. 14's bound ...
    assert np.all(qd * qd_ref >= -1e-15)  # ... and in the operator's direction (never reversed: no push)
    near = np.clip(1.0 - readings, 0.0, 0.8) > 0.0  # e_c > 0: nearer than d_max
    assert np.all(J[near] @ qd <= np.maximum(J[near] @ qd14, 0.0) + 1e-9)  # no sensor approaches faster
    assert np.all((out.gain_pos >= 0) & (out.gain_pos <= 1) & (out.gain_neg >= 0) & (out.gain_neg <= 1))


@settings(max_examples=examples(100), deadline=None)
@given(_cases())
def test_zero_command_gives_zero(case):
    J, readings, _, jac_ee, _ = case
    out = WhapHold()(_ctx(J, readings, np.zeros(6), jac_ee, np.zeros(6)))
    assert np.array_equal(out.qd_filtered, np.zeros(6))


@settings(max_examples=examples(100), deadline=None)
@given(_cases())
def test_nothing_near_is_the_reference_exactly(case):
    J, _, qd_ref, jac_ee, twist = case
    readings = np.full(J.shape[0], 1.2)  # every sensor beyond d_max
    out = WhapHold()(_ctx(J, readings, qd_ref, jac_ee, twist))
    assert np.array_equal(out.qd_filtered, qd_ref)


def test_a_blocked_joint_stops_the_joints_that_only_served_it():
    # joint 0 drives the twist's first component, joint 1 only compensates joint 0's side effect on component 2
    jac_ee = np.eye(6)
    jac_ee[1, 0] = 1.0  # joint 0 also moves component 1 ...
    qd_ref = np.array([1.0, -1.0, 0, 0, 0, 0])  # ... which joint 1 cancels: J_e q̇_r = e_0
    twist = jac_ee @ qd_ref
    J = np.array([[1.0, 0, 0, 0, 0, 0]])  # a sensor that joint 0 drives into an obstacle, at d_min
    out = WhapHold()(_ctx(J, np.array([0.2]), qd_ref, jac_ee, twist))
    eq14 = make_strategy("whap")(_ctx(J, np.array([0.2]), qd_ref, jac_ee, twist))
    assert eq14.qd_filtered[0] == 0.0 and eq14.qd_filtered[1] == -1.0  # Eq. 14: joint 1 keeps compensating
    assert np.array_equal(out.qd_filtered, np.zeros(6))  # held: nothing left to do, nothing moves


def test_approach_scale():
    J = np.array([[1.0, 1.0]])
    assert approach_scale(J, np.array([0.5]), np.array([1.0, -1.0]), np.array([1.0, 0.0])) == 0.0
    assert approach_scale(J, np.array([0.5]), np.array([1.0, 0.0]), np.array([0.5, 0.0])) == 1.0
    assert approach_scale(J, np.array([0.0]), np.array([1.0, -1.0]), np.array([1.0, 0.0])) == 1.0  # beyond d_max


def test_fig6_numbers_are_identical_to_eq14():
    from whap_console.tools.reproduce_fig6 import run_speed, summarise

    for speed in (500.0,):
        paper = run_speed(speed, seed=1, duration=2.5)
        held = run_speed(speed, seed=1, duration=2.5, strategy="whap_hold")
        assert len(paper) == len(held)
        # the same numbers to 12 digits (whap_hold drops round-off joint speeds of ~1e-17 rad/s that Eq. 14 passes on)
        for a, b in zip(paper, held, strict=True):
            for k in a:
                assert a[k] == pytest.approx(b[k], rel=1e-12, abs=1e-12), k
        s = summarise(paper)
        assert 90 <= s["onset_mm"] <= 105 and 25 <= s["zero_mm"] <= 35 and 25 <= s["rest_clearance_mm"] <= 40


def test_compare_keeps_escape_sliding_and_no_push():
    from whap_console.tools.compare import run_scenario, scenario_setups

    setups = scenario_setups()
    esc = run_scenario(setups["escape_inside_dmin"], "whap_hold")
    slide = run_scenario(setups["slide_along_pipe"], "whap_hold")
    zero = run_scenario(setups["zero_command"], "whap_hold")
    approach = run_scenario(setups["approach_pipe"], "whap_hold")
    assert esc["escape_speed_ratio"] >= 0.995  # 1.00
    assert slide["tangential_speed_ratio"] >= 0.9
    assert zero["drift_mm"] == 0.0
    assert not approach["contact"] and 25 <= approach["rest_clearance_mm"] <= 40


# --- held commands (issue 12), fast lane -------------------------------------------------------------------
@pytest.mark.parametrize("strategy", ["whap_hold", pytest.param("whap", marks=pytest.mark.slow)])
def test_held_world_vy_comes_to_rest_at_the_pipe(strategy):
    """The issue's trace: world vy held at 0.25 m/s in the default scene. Eq. 14 winds the wrist up and ends in
    the protective stop; whap_hold rests at the pipe."""
    from whap_console.tools.compare import run_hold_case

    sim = Simulation.default(strategy=strategy)
    r = run_hold_case(sim, "default", "home", "world", "vy", 1)
    if strategy == "whap":
        assert r["contact_link"] is not None and r["end_state"] == "stopped (contact)"  # the defect, now a stop
        return
    assert r["contact_link"] is None and r["end_state"] == "rest", r
    assert 25.0 <= r["min_clearance_mm"] <= 40.0
    # the wrist did not wind up
    assert abs(sim.q[3]) < 1.0


@pytest.mark.slow  # the fast lane keeps the held world vy (test_held_world_vy_comes_to_rest_at_the_pipe)
def test_held_diagonal_and_tool_frame_commands_rest():
    from whap_console.tools.compare import run_hold_case

    sim = Simulation.default()
    diag = run_hold_case(sim, "default", "home", "world", "vx", 1, twist=np.array([-0.15, 0.2, 0, 0, 0, 0]))
    assert diag["contact_link"] is None and diag["end_state"] == "rest" and diag["min_clearance_mm"] >= 25.0


@pytest.mark.slow
def test_held_commands_at_a_singular_pose_do_not_drift():
    """At qz a tool-frame vz held: the damped IK stretches the arm to qr and then turned the waist slowly toward
    the pipe (0.01 rad/s, unsensed); the direction check stops that drift."""
    from whap_console.tools.compare import run_hold_case

    r = run_hold_case(Simulation.default(), "default", "qz", "tool", "vz", 1)
    assert r["passed"] and r["end_state"] == "rest", r


def test_command_progress_is_the_share_of_the_command_executed_along_it():
    from whap_console.core.strategies.hold import command_progress

    jac = np.eye(6)
    tw = np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert command_progress(jac, tw, tw) == pytest.approx(1.0)
    assert command_progress(jac, tw, 0.5 * tw) == pytest.approx(0.5)
    assert command_progress(jac, tw, np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0])) == pytest.approx(0.0)
    assert command_progress(jac, np.zeros(6), tw) == 1.0


def test_a_leftover_of_a_blocked_command_stops():
    """Step 3b: off the command (κ < κ_1) and executing under MIN_PROGRESS of it → q̇_f = 0; executing more → kept."""
    from whap_console.core.strategies.hold import MIN_PROGRESS

    jac = np.eye(6)
    tw = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])  # a rotation about z
    J = np.zeros((1, 6))
    # the joint that carries the command is at its limit (limited), the rest is a leftover: 1 % along the
    # command and a sideways part (κ between κ_0 and κ_1)
    leftover = np.array([0.0, 0.0, 0.0, 0.0, 0.006, 0.005])  # κ ≈ 0.64
    out = WhapHold(edge_points=False)(_ctx(J, np.ones(1), leftover, jac, tw,
                                           limited=np.array([0, 0, 0, 1, 0, 0], bool)))
    assert out.info["progress"] < MIN_PROGRESS and np.all(out.qd_filtered == 0.0)
    partial = np.array([0.0, 0.0, 0.0, 0.0, 0.3, 0.25])  # half the command, the same direction mix
    out = WhapHold(edge_points=False)(_ctx(J, np.ones(1), partial, jac, tw,
                                           limited=np.array([0, 0, 0, 1, 0, 0], bool)))
    assert out.info["progress"] >= MIN_PROGRESS and np.any(out.qd_filtered != 0.0)


@pytest.mark.slow
def test_the_wrist_at_its_limit_leaves_nothing_creeping():
    """hold_both_sides_forearm_qz_world_ωz+ (issue 12's one unsettled case): at qz the reference spins q4 and q6;
    at their limit the waist and q5 were left creeping at 0.002–0.003 rad/s, 95 mm from pipe_outer, for ever."""
    from whap_console.tools.compare import hold_simulation, run_hold_case

    sim = hold_simulation("both_sides_forearm", "whap_hold")
    r = run_hold_case(sim, "both_sides_forearm", "qz", "world", "wz", 1)
    assert r["settled"] and r["contact_link"] is None, r
    # after the wrist reached its limit (~18.7 s) every joint is at rest
    sim.reset(sim.robot.named_poses["qz"], seed=0)
    sim.set_twist_frame("world")
    tw = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    last = [np.abs(sim.step(tw).qd_applied).max() for _ in range(2000)][-100:]
    assert max(last) < 1e-3



def _approach_cut_case(qd4: float, qd5: float):
    """A held ωy (0.5 rad/s) whose joint 4 (``qd4`` [rad/s] of it) drives a sensor toward an obstacle in the
    slowdown band, beside a leftover ωx (joint 3) and an ωz (joint 5, ``qd5``) that moves the sensor away:
    Eq. 14 leaves κ < κ_1, tracking keeps joint 4 alone, and step 4 (no approach faster than under Eq. 14's
    answer, where joint 5's retreat made room) cuts it."""
    J = np.array([[0.0, 0.0, 0.0, 0.0, 1.0, -1.0]])
    return _ctx(J, np.array([0.3]), np.array([0.0, 0.0, 0.0, 0.4, qd4, qd5]), np.eye(6),
                np.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.0]))


def test_what_the_approach_guard_leaves_of_a_command_is_no_creep():
    """Step 4b (issue 12's two unsettled hold cases, hazardous_waste_cell home ωy−: an edge row's noise let step 4
    pass 0–27 % of a tracked q2 that executed 5.6 % of the command, a creep at 0.0013 rad/s for ever): when
    step 4 leaves less than MIN_PROGRESS of the command executed, the result is 0; when it leaves more, it moves."""
    from whap_console.core.strategies.hold import MIN_PROGRESS

    out = WhapHold(edge_points=False)(_approach_cut_case(0.2, 0.04))
    info = out.info
    assert info["direction_cos"] < 0.7 and 0.0 < info["approach_scale"] < 1.0  # the case is what it says
    assert info["progress"] >= MIN_PROGRESS > info["progress"] * info["approach_scale"]
    assert np.all(out.qd_filtered == 0.0)
    out = WhapHold(edge_points=False)(_approach_cut_case(0.4, 0.02))
    info = out.info
    assert info["direction_cos"] < 0.7 and 0.0 < info["approach_scale"] < 1.0
    assert info["progress"] * info["approach_scale"] >= MIN_PROGRESS
    assert out.qd_filtered[4] == pytest.approx(info["qd_eq14"][4] * info["approach_scale"])
    assert np.all(np.delete(out.qd_filtered, 4) == 0.0)


@pytest.mark.slow
@pytest.mark.parametrize("frame", ["world", "tool"])
def test_the_held_pitch_in_the_cell_rests_instead_of_creeping(frame):
    """hold_hazardous_waste_cell_home_{world,tool}_ωy− (the hold matrix's two unsettled cases before step 4b): the
    arm rests (every joint's mean |q̇| over the last 2 s below 1e-3 rad/s) without contact, 40+ mm from the cell."""
    from whap_console.tools.compare import hold_simulation, run_hold_case

    r = run_hold_case(hold_simulation("hazardous_waste_cell", "whap_hold"), "hazardous_waste_cell", "home", frame,
                      "wy", -1)
    assert r["contact_link"] is None and r["end_state"] == "rest" and r["passed"], r
    assert r["min_clearance_mm"] > 40.0, r
