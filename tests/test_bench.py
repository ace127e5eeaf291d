"""``whap-console bench``: the structure of its JSON (never its timings: the machine is shared) and the control
loop's per-second overrun statistics."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from support import wait_for

from whap_console.sim.loop import LoopStats
from whap_console.tools import bench

STAGES = {"sensor_model", "sensor_model_numpy", "sensor_model_compiled", "kinematics", "kinematics_world_poses",
          "sensor_jacobian", "inverse_kinematics", "filter", "fusion", "control_step", "control_step_whap_hold",
          "control_step_whap_hold_away", "sim_step", "clearance"}


#: the 49-sensor cases' own stages: the QP damper, and whap_hold's tracking step before (scipy) / after (compiled)
AT_49 = {"control_step_qp_damper", "control_step_whap_hold_scipy", "box_solver", "box_solver_scipy"}
FUSED_STAGES = {"control_step", "control_step_whap_hold", "control_step_whap_hold_away"}


def _check_report(rep: dict) -> None:
    assert rep["timer"].startswith("thread CPU time")
    idle = rep["sim_step_after_idle"]  # the console's step after the loop's idle gaps, against back to back
    assert idle["gaps_ms"] == [g * 1000.0 for g in bench.IDLE_GAPS_S] and idle["gaps_ms"][0] == 0.0
    assert all(isinstance(v, float) and v > 0.0 for v in idle["sim_step_median_us"])
    assert idle["ratio_to_back_to_back"][0] == 1.0 and len(idle["ratio_to_back_to_back"]) == len(idle["gaps_ms"])
    assert idle["scheduling"] in ("SCHED_FIFO 10", "normal") and idle["steps"] > 0
    cases = rep["cases"]
    keys = {(c["sensors"], c["obstacles"]) for c in cases}
    assert keys == {(49, 1), (49, 4), (49, 16), (490, 4), (2450, 4), (4900, 4)}
    for key in keys:
        stages = {c["stage"] for c in cases if (c["sensors"], c["obstacles"]) == key}
        assert stages == (STAGES | AT_49 if key[0] == 49 else STAGES)
    for c in cases:
        assert isinstance(c["median_us"], float) and c["median_us"] > 0.0
        # the share of fused control steps at the bench's readings: on the control steps, and only there
        assert ("fused_share" in c) == (c["stage"] in FUSED_STAGES)
        if "fused_share" in c:
            assert 0.0 <= c["fused_share"] <= 1.0
    if rep["kernels"] == "numba":  # Eq. 14 always takes the fused path; whap_hold moving away (κ = 1) does when
        # it declares one (with its edge guard on, the default, it does not: its guard rows are not in the kernel)
        from whap_console.core.strategies.registry import make_strategy

        hold_fused = make_strategy("whap_hold", 0.03, 0.1).fused_path() is not None
        assert all(c["fused_share"] == 1.0 for c in cases if c["stage"] == "control_step")
        assert all(c["fused_share"] == (1.0 if hold_fused else 0.0) for c in cases
                   if c["stage"] == "control_step_whap_hold_away")
    at = {c["stage"]: c["median_us"] for c in cases if (c["sensors"], c["obstacles"]) == (49, 4)}
    assert set(rep["ratios"]) == set(bench.TARGETS)
    for name, r in rep["ratios"].items():
        num, den, bound, sense = bench.TARGETS[name]
        assert (r["numerator"], r["denominator"]) == (num, den)
        assert r["value"] == pytest.approx(at[num] / at[den], abs=0.006)
        assert r["met"] == (r["value"] <= bound if sense == "<=" else r["value"] >= bound)
    cs = rep["control_step_4900_us"]
    assert cs["value"] == next(c["median_us"] for c in cases if c["sensors"] == 4900 and c["stage"] == "control_step")
    assert cs["met"] == (cs["value"] <= bench.CONTROL_STEP_4900_TARGET_US)
    slope = rep["control_step_slope"]
    assert slope["sensors"] == [490, 2450, 4900] and len(slope["median_us"]) == 3
    assert isinstance(slope["us_per_sensor"], float) and slope["max_relative_residual"] >= 0.0
    # the QP damper must really solve at the bench pose, or its ratio would measure a shortcut
    assert rep["qp_damper_status"] == "Solved"
    # whap_hold's tracking step, measured side by side: the bench's steps really solve the box problem
    t = rep["whap_hold_tracking"]
    assert t["tracking_share"] == 1.0
    assert t["control_step_scipy_us"] == at["control_step_whap_hold_scipy"]
    assert t["control_step_compiled_us"] == at["control_step_whap_hold"]
    assert t["box_solver_scipy_us"] == at["box_solver_scipy"] and t["box_solver_us"] == at["box_solver"]
    assert t["control_step_speedup"] == pytest.approx(at["control_step_whap_hold_scipy"] / at["control_step_whap_hold"],
                                                      abs=0.006)
    assert t["box_solver_speedup"] == pytest.approx(at["box_solver_scipy"] / at["box_solver"], abs=0.006)
    assert rep["kernels"] in ("numba", "numpy (numba not installed)")
    assert len(rep["load_average"]["before"]) == 3 and rep["cpu_count"] >= 1
    json.dumps(rep)  # JSON-ready


@pytest.mark.slow
def test_bench_report_structure():
    _check_report(bench.bench_report(quick=True))


@pytest.mark.slow
def test_bench_cli_json_is_the_report():
    out = subprocess.run([sys.executable, "-m", "whap_console.cli", "bench", "--json", "--quick"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    _check_report(json.loads(out.stdout))


def test_fit_slope_is_a_least_squares_line():
    rows = [dict(sensors=m, obstacles=4, stage="control_step", median_us=10.0 + 0.1 * m) for m in (490, 2450, 4900)]
    rows.append(dict(sensors=49, obstacles=4, stage="control_step", median_us=1.0))  # below 490: not in the fit
    fit = bench._fit_slope(rows)
    assert fit["sensors"] == [490, 2450, 4900]
    assert fit["us_per_sensor"] == pytest.approx(0.1) and fit["intercept_us"] == pytest.approx(10.0)
    assert fit["max_relative_residual"] == pytest.approx(0.0, abs=1e-9)


def test_loop_stats_overruns_are_per_second_over_the_last_window():
    st = LoopStats()
    t = 100.0
    for k in range(200):  # 2 s at 100 Hz, every other step late
        st.tick(t + 0.01 * k, overrun=k % 2 == 1, window=2.0)
    st.tick(t + 2.0, overrun=False, window=2.0)  # closes the window
    assert st.rate_hz == pytest.approx(201 / 2.0)
    assert st.overruns_per_s == pytest.approx(100 / 2.0)
    assert st.overruns == 100 and st.steps == 201
    for k in range(1, 201):  # the next 2 s: nothing late
        st.tick(t + 2.0 + 0.01 * k, overrun=False, window=2.0)
    assert st.overruns_per_s == 0.0  # a rate over the window, not the running total
    assert st.overruns == 100


def test_loop_stats_split_overruns_by_cause():
    st = LoopStats()
    st.tick(1.0, overrun=True, late_start_s=0.012, step_s=0.0005)  # woke 12 ms late, a short step
    st.tick(1.01, overrun=True, late_start_s=0.001, step_s=0.015)  # on time, a 15 ms step
    st.tick(1.02, overrun=False, late_start_s=0.030, step_s=0.040)  # not an overrun: not counted
    assert (st.overruns, st.overruns_late_start, st.overruns_long_step) == (2, 1, 1)
    assert st.worst_late_start_ms == pytest.approx(12.0) and st.worst_step_ms == pytest.approx(15.0)


@pytest.mark.slow  # a default simulation (~1.5 s); the classification itself is tested above
def test_a_running_loop_attributes_each_overrun_to_one_cause():
    from whap_console.sim.loop import ControlLoop
    from whap_console.sim.simulation import Simulation

    loop = ControlLoop(Simulation.default(), rate_hz=2000.0)  # 0.5 ms periods: overruns will happen
    loop.start()
    try:
        wait_for(lambda: loop.stats.overruns >= 5, 60, "some overruns at 2 kHz")
    finally:
        loop.stop()
    st = loop.stats
    assert st.overruns_late_start + st.overruns_long_step == st.overruns
    assert st.worst_step_ms > 0.0


def test_bench_hold_case_reaches_the_tracking_step():
    """The bench's whap_hold stage measures the branch that solves the box problem (Eq. 14 cuts, κ < κ_1), on
    both of its q, and the captured problem has the compiled solver's answer equal to scipy's."""
    import numpy as np

    from whap_console.core import box_lsq
    from whap_console.core.control_step import Controller
    from whap_console.core.obstacles import ObstacleArrays
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_physics import SensorPhysics, calibrate
    from whap_console.core.sensor_skin import load_skin

    robot, skin, physics = RobotModel.puma560(), load_skin(), SensorPhysics()
    cal = calibrate(physics, skin.count)
    q = robot.home.copy()
    pos, nrm = skin.world_poses(robot.kinematics(q))
    readings = physics.noiseless_readings(pos, nrm, ObstacleArrays.pack(bench._obstacles(robot, skin, 4)))
    hold = Controller(robot, skin, cal, "whap_hold")
    twist = np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0])
    A, b, share = bench._hold_box_problem(hold, [q, q + 1e-7], twist, readings)
    assert share == 1.0 and A.shape[0] == 6 and 1 <= A.shape[1] <= 6
    s = box_lsq.unit_box_lsq(A, b)
    assert np.array_equal(s, box_lsq.unit_box_lsq_reference(A, b))
    assert 0.0 < s.min() < 1.0 or 0.0 < s.max() < 1.0  # a real box problem: not every joint at a bound
