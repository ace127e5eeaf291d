"""Sensor faults: every injected kind is detected in time, a faulted sensor is handled fail-safe (motion toward
its side stops, motion away does not), an explicit bypass restores motion with a warning, NaN never reaches the
controller, and a long noisy normal run raises no false alarm."""

import math

import numpy as np
import pytest

from whap_console.core.errors import ConfigError
from whap_console.core.faults import FaultInjector, FaultMonitor, install_faults
from whap_console.core.sensor_physics import Calibration
from whap_console.core.strategies.registry import strategy_names
from whap_console.sim.scenes import scene_sensors
from whap_console.sim.simulation import SimConfig, Simulation


def _facing(sim) -> int:
    """A sensor of the forearm's inner face that faces the default pipe (the second under its path)."""
    return sim.skin.names.index(scene_sensors(sim.skin)[1])


def _free(sim) -> int:
    """The upper arm's middle sensor (outer face): nothing in front of it in the default scene."""
    idx = [i for i, link in enumerate(sim.skin.link_names) if link == "link2"]
    p = sim.skin.position_in_link[idx]
    return idx[int(np.argmin(np.linalg.norm(p - p.mean(axis=0), axis=1)))]


def _moving_twist(k: int) -> np.ndarray:
    """A smooth, varying operator twist (world frame) that keeps the arm moving."""
    s = 0.01 * k
    return np.array([0.06 * math.sin(1.3 * s), 0.08 * math.sin(0.7 * s + 1.0), 0.05 * math.cos(0.9 * s),
                     0.2 * math.sin(0.5 * s), 0.15 * math.cos(1.1 * s), 0.3 * math.sin(0.8 * s)])


@pytest.fixture
def sim():
    s = Simulation.default(seed=11)
    return s


def _first_detection(sim, index, steps, twist=_moving_twist):
    """Step until sensor ``index`` is flagged; returns (kind, seconds after the first faulty sample)."""
    t0 = sim.t
    for k in range(steps):
        snap = sim.step(twist(k))
        for ev in snap.events:
            if ev[0] == "fault" and ev[1] == index:
                return ev[2], ev[3] - t0
    return None, None


@pytest.mark.parametrize("kind, value, expected, within", [
    ("dead", None, "dead", 0.0),
    ("nan", None, "non_finite", 0.0),
    ("offset", 0.5, "out_of_range", 0.0),  # above the no-obstacle reading + margin
    ("offset", -2.5, "out_of_range", 0.0),  # below the fully shielded reading − margin
    ("stuck", None, "stuck", 0.5),  # stuck_time of arm motion
    ("noisy", None, "noisy", 0.5),  # ~half the 50-sample median window
])
def test_each_fault_kind_detected_in_time(sim, kind, value, expected, within):
    injector, monitor = install_faults(sim)
    i = _free(sim)
    for k in range(20):
        sim.step(_moving_twist(k))
    injector.inject(i, kind, value)
    got, delay = _first_detection(sim, i, 200)
    assert got == expected
    assert delay <= within + 1e-9
    snap = sim.step(_moving_twist(0))
    assert (i, expected, False) in snap.faults
    assert np.isfinite(snap.readings).all()
    assert snap.readings[i] == sim.calibration.c_min[i]  # fail-safe value
    assert snap.valid[i]


def test_injection_is_logged_as_event(sim):
    injector, _ = install_faults(sim)
    injector.inject(2, "offset", 0.2)
    snap = sim.step(np.zeros(6))
    assert ("fault_injected", 2, "offset", 0.2) in snap.events


def test_stuck_needs_arm_motion_and_holds_the_injection_time_value(sim):
    injector, monitor = install_faults(sim)
    i = _free(sim)
    last = sim.step(np.zeros(6)).readings[i]
    injector.inject(i, "stuck")
    kind, _ = _first_detection(sim, i, 150, twist=lambda k: np.zeros(6))  # 1.5 s at rest: not "moving"
    assert kind is None
    raw = injector.apply(np.full(sim.skin.count, 1.5), 0.0)
    assert raw[i] == last  # the value at injection time
    kind, delay = _first_detection(sim, i, 100)
    assert kind == "stuck" and delay <= 0.5 + 1e-9


def test_offset_within_range_is_not_detectable(sim):
    """Documented limit: a small offset keeps the reading physically plausible."""
    injector, monitor = install_faults(sim)
    i = _free(sim)
    injector.inject(i, "offset", -0.2)
    assert _first_detection(sim, i, 100)[0] is None


def _toward_twist(sim, index, speed=0.1):
    """World twist whose reference joint velocity moves sensor ``index`` along its normal at ``speed``."""
    kin = sim.robot.kinematics(sim.q)
    J = sim.controller.sensor_jacobian.compute(kin)
    qd = J[index] / (J[index] @ J[index]) * speed
    return kin.ee_jacobian("world") @ qd


def _approach_speed(sim, index, qd):
    J = sim.controller.sensor_jacobian.compute(sim.robot.kinematics(sim.q))
    return float(J[index] @ qd)


#: strategies that stop at d_min. Not "none" (no avoidance) nor the MoveIt-style uniform slowdowns: with
#: θ = 20 mm < d_min the fail-safe reading (an obstacle at d_min) does not slow them at all, with θ = d_max
#: only to 0.8 % (and motion away as well) — a property of those baselines, not of the fault handling.
STOPPING = [n for n in strategy_names() if n != "none" and not n.startswith("uniform_slowdown")]


@pytest.mark.parametrize("strategy", STOPPING)
def test_failsafe_stops_motion_toward_the_faulted_side_only(strategy):
    sim = Simulation(SimConfig(seed=2, strategy=strategy), obstacles=[])  # nothing near: only the fault acts
    injector, monitor = install_faults(sim)
    i = _facing(sim)
    toward = _toward_twist(sim, i)
    # healthy: the sensor moves toward its side at the commanded speed
    q0 = sim.q.copy()
    assert _approach_speed(sim, i, sim.step(toward).qd_applied) > 0.09
    sim.reset(q0)
    injector.inject(i, "dead")
    for _ in range(30):
        snap = sim.step(toward)
        q_next = sim.q
        sim.q = q_next - snap.qd_applied * sim.config.dt  # where the speed was applied
        assert _approach_speed(sim, i, snap.qd_applied) <= 1e-9
        sim.q = q_next
    assert (i, "dead", False) in snap.faults
    # motion away from the faulted sensor's side is not restricted
    sim.reset(q0)
    snap = sim.step(-toward)
    sim.q = q0
    assert _approach_speed(sim, i, snap.qd_applied) < -0.09


def test_bypass_restores_motion_with_a_visible_warning():
    sim = Simulation(SimConfig(seed=2), obstacles=[])
    injector, monitor = install_faults(sim)
    i = _facing(sim)
    injector.inject(i, "dead")
    toward = _toward_twist(sim, i)
    snap = sim.step(toward)
    assert np.linalg.norm(snap.qd_applied) < 0.5 * np.linalg.norm(snap.qd_ref)
    monitor.bypass(i)
    snap = sim.step(toward)
    assert ("fault_bypassed", i, "dead") in snap.events
    assert (i, "dead", True) in snap.faults and not snap.valid[i]
    assert np.allclose(snap.qd_applied, snap.qd_ref)
    for _ in range(20):  # the warning stays
        snap = sim.step(toward)
        assert (i, "dead", True) in snap.faults
    # withdrawing the bypass makes it fail-safe again
    monitor.unbypass(i)
    snap = sim.step(toward)
    assert (i, "dead", False) in snap.faults and snap.valid[i]


def test_faults_are_latched_until_acknowledged(sim):
    injector, monitor = install_faults(sim)
    i = _free(sim)
    injector.inject(i, "nan")
    sim.step(np.zeros(6))
    injector.clear(i)
    for _ in range(10):
        snap = sim.step(np.zeros(6))
    assert (i, "non_finite", False) in snap.faults  # the NaN is gone, the flag stays
    monitor.acknowledge(i)
    snap = sim.step(np.zeros(6))
    assert snap.faults == [] and snap.readings[i] > sim.calibration.c_max[i]
    assert any(e[0] == "fault_acknowledged" for e in snap.events)
    # a condition still present after acknowledge is flagged again at once
    injector.inject(i, "dead")
    sim.step(np.zeros(6))
    monitor.acknowledge(i)
    assert (i, "dead", False) in sim.step(np.zeros(6)).faults
    monitor.clear()
    injector.clear_all()
    assert sim.step(np.zeros(6)).faults == []


def test_nan_never_reaches_the_controller(sim):
    injector, monitor = install_faults(sim)
    seen = []
    step = sim.controller.step

    def spy(q, twist, readings, valid=None, kin=None):
        seen.append(np.array(readings))
        return step(q, twist, readings, valid, kin)

    sim.controller.step = spy
    injector.inject(0, "nan")
    injector.inject(1, "dead")
    monitor.bypass(0)  # even a bypassed NaN sensor hands a finite value on
    for k in range(50):
        sim.step(_moving_twist(k))
    # and a reading that is +/-inf straight from the hardware
    out, valid, faults, _ = monitor.update(np.r_[np.inf, -np.inf, np.full(sim.skin.count - 2, 2.0)],
                                           sim.q, 100.0, sim.calibration)
    assert np.isfinite(out).all()
    assert all(np.isfinite(r).all() for r in seen) and len(seen) == 50
    assert np.isfinite(sim.last.q).all()


@pytest.mark.slow  # long noisy runs
@pytest.mark.parametrize("dt", [0.01, 0.001])
def test_no_false_positive_over_a_long_noisy_run(dt):
    """3,000 steps of normal motion near the pipe, including full stops by the filter, standstill, noise and
    obstacles being moved: no fault is flagged."""
    sim = Simulation.default(seed=5, dt=dt, noise_rms=0.005)  # the paper's worst measured noise
    injector, monitor = install_faults(sim)
    pipe = sim.obstacles[0]
    scale = 0.01 / dt
    for k in range(3000):
        kk = int(k / scale)
        if 1200 <= k < 1500:
            tw = np.zeros(6)  # standstill
        elif 1500 <= k < 1800:
            tw = _toward_twist(sim, _facing(sim), 0.3)  # into the pipe: the filter stops it
        else:
            tw = _moving_twist(kk)
        if k % 97 == 0:  # the operator drags the pipe around
            sim.set_obstacles([pipe.copy(position_in_world=pipe.position_in_world
                                         + 0.02 * np.array([math.sin(k), math.cos(k), 0.0]))])
        snap = sim.step(tw)
        assert snap.faults == [], (k, snap.faults)
    assert np.isfinite(snap.q).all()


def test_injector_does_not_disturb_the_simulation_noise():
    a, b = Simulation.default(seed=9), Simulation.default(seed=9)
    injector, _ = install_faults(b)
    b.fault_monitor = None  # only the corruption, no fail-safe (the motion stays identical)
    injector.inject(7, "noisy")
    injector.inject(8, "offset", 0.01)
    for _k in range(50):
        sa, sb = a.step(np.zeros(6)), b.step(np.zeros(6))
        keep = np.ones(a.skin.count, bool)
        keep[[7, 8]] = False
        assert np.array_equal(sa.readings[keep], sb.readings[keep])
    assert np.allclose(sb.readings[8] - sa.readings[8], 0.01)
    # and the injector is itself deterministic from its seed
    c = Simulation.default(seed=9)
    inj_c, _ = install_faults(c)
    c.fault_monitor = None
    inj_c.inject(7, "noisy")
    inj_c.inject(8, "offset", 0.01)
    for _k in range(50):
        sc = c.step(np.zeros(6))
    assert np.array_equal(sc.readings, sb.readings)


def test_noisy_is_ten_times_the_configured_noise():
    inj = FaultInjector(4, noise_rms=0.003, seed=1)
    inj.inject(0, "noisy")
    x = np.array([inj.apply(np.zeros(4), 0.0)[0] for _ in range(20000)])
    assert abs(x.std() ** 2 + 0.003 ** 2 - 0.03 ** 2) < 0.05 * 0.03 ** 2


def test_bad_injection_arguments():
    inj = FaultInjector(3)
    with pytest.raises(ConfigError):
        inj.inject(3, "dead")
    with pytest.raises(ConfigError):
        inj.inject(0, "melted")
    with pytest.raises(ConfigError):
        inj.inject(0, "offset")
    with pytest.raises(ConfigError):
        inj.inject(0, "offset", float("nan"))
    mon = FaultMonitor(3)
    with pytest.raises(ConfigError):
        mon.bypass(-1)
    with pytest.raises(ConfigError):
        FaultMonitor(3, stuck_time=0)


def test_monitor_standalone_without_noise_skips_stuck():
    cal = Calibration(np.full(2, 1.0), np.full(2, 1.7), 0.03, 0.1)
    mon = FaultMonitor(2, noise_rms=0.0)
    q = np.zeros(6)
    for k in range(200):
        q = q + 0.01
        out, valid, faults, _ = mon.update(np.full(2, 2.0), q, 0.01 * k, cal)
    assert faults == []  # a noise-free sensor facing nothing legitimately repeats its value
