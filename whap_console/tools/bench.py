"""``whap-console bench``: median cost of each stage of the control step and of the simulated step.

Stages (all per cycle, µs):

* ``sensor_model`` — the simulated WHAP readings for every sensor × obstacle with noise and the true sensor
  distances, as the simulation senses (:meth:`SensorPhysics.measure
  <whap_console.core.sensor_physics.SensorPhysics.measure>`, bit for bit the numpy model; poses given; the world,
  not the controller); ``sensor_model_numpy`` — the readable numpy model itself (:meth:`SensorPhysics.readings
  <whap_console.core.sensor_physics.SensorPhysics.readings>`);
* ``sensor_model_compiled`` — the compiled sensing step, poses from the link placements, readings and true
  distances (:meth:`SensorPhysics.sense <whap_console.core.sensor_physics.SensorPhysics.sense>`; equal to the
  numpy model to round-off only, so the simulation runs it only when ``Simulation.compiled_sensor_model``);
* ``kinematics`` — pinocchio FK + all joint Jacobians (:meth:`RobotModel.kinematics`);
* ``kinematics_world_poses`` — the same plus the skin's sensor poses in the world at that state
  (:meth:`SensorSkin.world_poses <whap_console.core.sensor_skin.SensorSkin.world_poses>`, one compiled call), as
  every simulated step starts;
* ``sensor_jacobian`` — Eq. 15–16, J (m, n);
* ``inverse_kinematics`` — Eq. 4 with damping and limits, as the controller runs it (compiled);
* ``filter`` — the WHAP filter, Eq. 10–14;
* ``fusion`` — the neighbour-fusion estimate (beyond the paper, :mod:`whap_console.core.fusion`): readings →
  corrected readings, run before the filter when ``SimConfig.estimate = "fusion"`` (the synthetic skins: face
  pairs only, see the comment in :func:`_run_case`);
* ``control_step`` — what a real controller runs each cycle, from readings to q̇_f (kinematics at a new q,
  sensor Jacobians, filter, inverse Jacobian), i.e. :meth:`Controller.step`, with the paper's strategy ``whap``
  (the fused compiled step, :func:`whap_console.core.fast_kernels.control_step`);
* ``control_step_whap_hold`` — the same with the default strategy ``whap_hold``: fused while Eq. 14's answer
  still goes the commanded way (κ ≥ κ_1), its own tracking branch (the compiled box solver) otherwise — at the
  bench's pose it is the latter: Eq. 14 halves the waist while the wrist keeps compensating (κ ≈ 0.52);
  ``fused_share`` in the JSON says which share of the steps ran fused;
* ``control_step_whap_hold_scipy`` (49 sensors) — ``control_step_whap_hold`` with the tracking step's box problem
  solved by scipy's ``lsq_linear(method="bvls")`` (:func:`whap_console.core.box_lsq.reference_solver`, the path
  before the compiled solver) instead of :func:`whap_console.core.box_lsq.bvls_unit_box`, interleaved with it in
  the same run; ``box_solver`` / ``box_solver_scipy`` (49 sensors) the solver alone on that step's problem
  (``A`` (6, k), ``b``); ``whap_hold_tracking`` in the JSON has the before/after medians, their ratios and
  ``tracking_share`` (the share of the bench's ``whap_hold`` steps that solve a box problem);
* ``control_step_whap_hold_away`` — ``whap_hold`` at the same readings with the twist reversed (away from the
  pipe, Eq. 14 leaves it whole, κ = 1): the cost of its first branch, for comparison (no target) — fused when the
  strategy declares a fused path (``whap_hold_no_edges`` does; the default with its edge guard does not);
* ``sim_step`` — control step plus the sensor model (``measure``) and the skin's world poses at a new ``q``, as
  :meth:`Simulation.step` runs them (no ground-truth clearance);
* ``clearance`` — the ground truth of one period: every link × obstacle distance with coal
  (:meth:`ClearanceModel.compute <whap_console.core.clearance.ClearanceModel.compute>`, the simulation's call);
* ``control_step_qp_damper`` (49 sensors only) — the same control step with the QP velocity damper, on readings
  taken with the arm moved 35 mm toward the pipe so that its damper rows bind and Clarabel runs
  (``qp_damper_status`` in the JSON says what it did);
* ``sim_step_after_idle`` (its own section of the JSON, wall clock) — the console's default simulated step after
  an idle gap of 0–9.5 ms, as the 100 Hz loop runs it, and its ratio to back to back (:func:`idle_gap_report`):
  on a shared or virtual machine a step after the loop's 9.5 ms sleep costs several times the back-to-back figure
  the stages above report.

Timing: the machine is shared, so every figure is *thread CPU time* (``time.thread_time_ns``: time spent
waiting for a core is not counted), measured over blocks of calls; the stages of a case are interleaved
round by round so that a change of load hits them alike, and each figure is the median over the blocks.
The targets of issue 16 are ratios within one run, which the bench computes itself (``ratios``), with the
control step's cost per sensor from 490 sensors up (a least-squares line through the 490…4,900 cases:
``control_step_slope``) and the first-call cost of the compiled kernels (``kernels_first_call_s``: compile
on a cold cache, load from ``__pycache__`` after).

Cases: the 49-sensor PUMA skin with 1, 4 and 16 obstacles, and synthetic skins of 490, 2,450 and 4,900 sensors
(the PUMA skin replicated with small offsets on the same faces) with 4 obstacles.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from whap_console.core import box_lsq
from whap_console.core.clearance import ClearanceModel
from whap_console.core.constants import DEFAULT_NOISE_RMS
from whap_console.core.control_step import Controller, FusedControlOutput
from whap_console.core.differential_ik import reference_joint_velocity
from whap_console.core.fusion import NeighbourFusion
from whap_console.core.obstacles import Obstacle, ObstacleArrays
from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_jacobian import SensorJacobian
from whap_console.core.sensor_physics import SensorPhysics, calibrate
from whap_console.core.sensor_skin import SensorSkin, load_skin
from whap_console.core.strategies.hold import box_problem
from whap_console.core.whap_filter import whap_filter_eq14
from whap_console.sim.scenes import fig6_sensors, pipe_facing_sensors
from whap_console.tools.progress import progress


def synthetic_skin(base: SensorSkin, factor: int, seed: int = 0) -> SensorSkin:
    """``factor`` × the sensors of ``base``, each copy shifted within its face by up to ±15 mm."""
    if factor == 1:
        return base
    rng = np.random.default_rng(seed)
    names, links, pos, nrm = [], [], [], []
    for c in range(factor):
        for i in range(base.count):
            n = base.normal_in_link[i]
            t = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
            t /= np.linalg.norm(t)
            b = np.cross(n, t)
            shift = rng.uniform(-0.015, 0.015, 2) if c else np.zeros(2)
            names.append(f"{base.names[i]}_{c}")
            links.append(base.link_names[i])
            pos.append(base.position_in_link[i] + shift[0] * t + shift[1] * b)
            nrm.append(n)
    return SensorSkin(names, links, np.array(pos), np.array(nrm))


def _obstacles(robot, skin, count: int) -> list[Obstacle]:
    obs = [pipe_facing_sensors(robot.kinematics(robot.home), skin, fig6_sensors(skin), 0.06, name="pipe0")]
    rng = np.random.default_rng(1)
    kinds = ["sphere", "box", "cylinder", "plate"]
    for k in range(1, count):
        c = rng.uniform([-0.5, -0.8, 0.2], [1.0, 0.8, 1.5])
        kind = kinds[k % 4]
        if kind == "sphere":
            obs.append(Obstacle.sphere(f"o{k}", c, 0.05))
        elif kind == "box":
            obs.append(Obstacle.box(f"o{k}", c, [0.2, 0.1, 0.3]))
        elif kind == "cylinder":
            obs.append(Obstacle.cylinder(f"o{k}", c, rng.normal(size=3), 0.03, 0.8))
        else:
            obs.append(Obstacle.plate(f"o{k}", c, rng.normal(size=3)))
    return obs


#: ratio targets of issue 16 (within one run): (numerator stage, denominator stage, bound, sense)
TARGETS = {
    "control_step_per_kinematics": ("control_step", "kinematics", 10.0, "<="),
    "control_step_whap_hold_per_kinematics": ("control_step_whap_hold", "kinematics", 10.0, "<="),
    "sim_step_per_kinematics": ("sim_step", "kinematics", 25.0, "<="),
    "qp_damper_per_whap_control_step": ("control_step_qp_damper", "control_step", 4.0, ">="),
}
CONTROL_STEP_4900_TARGET_US = 1000.0
CASES = [(1, 1), (1, 4), (1, 16), (10, 4), (50, 4), (100, 4)]  # (skin factor, obstacles)


def _time_blocks(stages: dict, rounds: int, block_us: float = 2000.0) -> dict:
    """Median thread-CPU µs per call of each stage; stages interleaved round by round, each round one block of
    calls per stage sized to about ``block_us`` (at least one call)."""
    clock = time.thread_time_ns
    sizes = {}
    for name, fn in stages.items():  # warm up and size the blocks
        for _ in range(3):
            fn()
        t0 = clock()
        fn()
        fn()
        one = max((clock() - t0) / 2000.0, 0.05)
        sizes[name] = max(1, int(block_us / one))
    samples: dict[str, list[float]] = {name: [] for name in stages}
    for _ in range(rounds):
        for name, fn in stages.items():
            k = sizes[name]
            t0 = clock()
            for _ in range(k):
                fn()
            samples[name].append((clock() - t0) / 1000.0 / k)
    return {name: float(np.median(v)) for name, v in samples.items()}


def bench_cases(quick: bool = False) -> list[dict]:
    """One row per (sensors, obstacles, stage): ``median_us`` (thread CPU time, see the module docstring)."""
    robot = RobotModel.puma560()
    base = load_skin()
    physics = SensorPhysics()
    out = []
    with progress(len(CASES), "bench", unit="case") as bar:  # stderr: the report stays alone on stdout
        for factor, n_obs in CASES:
            out += _run_case(robot, base, physics, factor, n_obs, quick)
            bar.update(1, sensors=out[-1]["sensors"], obstacles=n_obs)
    return out


def _run_case(robot, base, physics, factor: int, n_obs: int, quick: bool) -> list[dict]:
    """The rows of one (skin factor, obstacle count) case."""
    out = []
    skin = synthetic_skin(base, factor)
    m = skin.count
    rounds = (5 if quick else 41) if factor <= 10 else (3 if quick else 15)
    block = 300.0 if quick else 2000.0
    cal = calibrate(physics, m)
    obstacles = _obstacles(robot, base, n_obs)
    obs_arr = ObstacleArrays.pack(obstacles)
    q = robot.home.copy()
    state = robot.kinematics(q)
    pos, nrm = skin.world_poses(state)
    stacked = skin.stacked_world_poses(state)  # the simulation's sensing passes it (one matmul for both)
    readings = physics.noiseless_readings(pos, nrm, obs_arr)
    ctrl = Controller(robot, skin, cal, "whap")
    hold = Controller(robot, skin, cal, "whap_hold")
    # the synthetic skins' random offsets give every edge pair its own layer (a build cost, not a per-cycle
    # one: the cycle looks an edge pair up like any other pair), so there the face pairs only
    fusion = NeighbourFusion(skin, physics, cal, edges=factor == 1)
    sj = SensorJacobian(skin)
    twist = np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    jac = sj.compute(state)
    jac_ee = state.ee_jacobian("world")
    qd_ref = reference_joint_velocity(jac_ee, twist, q=q, q_lower=robot.q_lower, q_upper=robot.q_upper,
                                      qd_max=robot.qd_max, dt=0.01).qd
    q_alt = [q, q + 1e-7]  # a real controller sees a new q every cycle
    k = [0]

    def kin():
        k[0] ^= 1
        robot.kinematics(q_alt[k[0]])

    def kin_world_poses():
        k[0] ^= 1
        skin.world_poses(robot.kinematics(q_alt[k[0]]))

    def control_step(ctrl=ctrl, readings=readings, twist=twist):
        k[0] ^= 1
        ctrl.step(q_alt[k[0]], twist, readings)

    def sim_step(ctrl=ctrl, skin=skin, obs_arr=obs_arr, rng=rng):  # one kinematic state per step
        k[0] ^= 1
        s = robot.kinematics(q_alt[k[0]])
        p, n = skin.world_poses(s)
        r, _ = physics.measure(p, n, obs_arr, rng, DEFAULT_NOISE_RMS, skin.stacked_world_poses(s))
        ctrl.step(q_alt[k[0]], twist, r, kin=s)

    def sensor_jacobian(state=state, sj=sj, jac=jac):
        # the link Jacobians J_ql are memoised per state: forget them so each call extracts them again
        state._local_jacobians.clear()
        sj.compute(state, jac)

    clearance = ClearanceModel(robot)
    clearance.set_obstacles(obstacles)

    stages = {
        "sensor_model": lambda: physics.measure(pos, nrm, obs_arr, rng, DEFAULT_NOISE_RMS, stacked),
        "sensor_model_numpy": lambda: physics.readings(pos, nrm, obs_arr, rng, DEFAULT_NOISE_RMS),
        "sensor_model_compiled": lambda: physics.sense(skin, state, obs_arr, rng, DEFAULT_NOISE_RMS),
        "kinematics": kin,
        "kinematics_world_poses": kin_world_poses,
        "sensor_jacobian": sensor_jacobian,
        "inverse_kinematics": lambda: ctrl._reference_velocity(jac_ee, twist, q),  # the controller's Eq. 4
        "filter": lambda: whap_filter_eq14(jac, readings, cal.c_max, cal.c_min, qd_ref),
        "fusion": lambda: fusion.readings(readings),
        "control_step": control_step,
        "control_step_whap_hold": lambda: control_step(hold),
        "control_step_whap_hold_away": lambda: control_step(hold, twist=-twist),
        "sim_step": sim_step,
        "clearance": lambda: clearance.compute(state, points="touching"),
    }
    # which share of the control steps ran fused at the bench's readings (the rest: the generic path)
    fused = {stage: float(np.mean([type(c.step(x, sign * twist, readings)) is FusedControlOutput for x in q_alt]))
             for stage, c, sign in (("control_step", ctrl, 1.0), ("control_step_whap_hold", hold, 1.0),
                                    ("control_step_whap_hold_away", hold, -1.0))}
    extra = {}
    if factor == 1:
        qp, qp_readings, status = _qp_case(robot, skin, cal, physics, obs_arr, twist)
        stages["control_step_qp_damper"] = lambda: control_step(qp, qp_readings)
        extra["qp_damper_status"] = status
        A, b, share = _hold_box_problem(hold, q_alt, twist, readings)
        extra["tracking_share"] = share

        def hold_scipy():
            with box_lsq.reference_solver():
                control_step(hold)

        stages["control_step_whap_hold_scipy"] = hold_scipy
        stages["box_solver"] = lambda: box_lsq.unit_box_lsq(A, b)
        stages["box_solver_scipy"] = lambda: box_lsq.unit_box_lsq_reference(A, b)
    for stage, us in _time_blocks(stages, rounds, block).items():
        row = dict(sensors=m, obstacles=n_obs, stage=stage, median_us=round(us, 2), **extra)
        if stage in fused:
            row["fused_share"] = fused[stage]
        out.append(row)
    return out


def _hold_box_problem(hold, q_alt, twist, readings):
    """The box problem ``(A (6, k), b (6,))`` that ``whap_hold``'s tracking step solves at the bench's readings,
    and the share of the bench's steps (its two ``q``) that solve one (step 2 runs when Eq. 14's answer is off
    the command, κ < κ_1, and something was cut)."""
    problems = []
    for x in q_alt:
        out = hold.step(x, twist, readings)
        qd14 = out.strategy_info.get("qd_eq14")
        cut = qd14 is not None and (bool(np.any(out.ik.limited_joints)) or not np.array_equal(qd14, out.qd_ref))
        problem = box_problem(hold.robot.kinematics(x).ee_jacobian(hold.twist_frame), twist, qd14) if cut else None
        problems.append(problem)
    solved = [p for p in problems if p is not None]
    if not solved:
        raise RuntimeError("whap_hold does not reach its tracking step at the bench's readings")
    _, A, b = solved[0]
    return A, b, len(solved) / len(problems)


def _qp_case(robot, skin, cal, physics, obs_arr, twist):
    """The QP damper's controller and readings with the arm 35 mm nearer the pipe (inside its band, so the
    damper rows bind and Clarabel runs), and what the solver did there."""
    from whap_console.core.differential_ik import reference_joint_velocity as ik

    q = robot.home.copy()
    state = robot.kinematics(q)
    for _ in range(7):  # 7 × 5 mm toward the pipe along the commanded twist
        step = ik(state.ee_jacobian("world"), twist * (0.005 / 0.2), q=q, q_lower=robot.q_lower,
                  q_upper=robot.q_upper, qd_max=robot.qd_max * 100, dt=1.0).qd
        q = q + step
        state = robot.kinematics(q)
    pos, nrm = skin.world_poses(state)
    readings = physics.noiseless_readings(pos, nrm, obs_arr)
    ctrl = Controller(robot, skin, cal, "qp_damper")
    out = ctrl.step(robot.home, twist, readings)
    return ctrl, readings, str(out.strategy_info.get("status", ""))


def _fit_slope(rows: list[dict]) -> dict:
    """Least-squares line ``µs = a + b · sensors`` through the control step's cases from 490 sensors up (4
    obstacles); ``max_relative_residual`` says how straight it is."""
    pts = sorted((r["sensors"], r["median_us"]) for r in rows
                 if r["stage"] == "control_step" and r["obstacles"] == 4 and r["sensors"] >= 490)
    x = np.array([p[0] for p in pts], float)
    y = np.array([p[1] for p in pts], float)
    b, a = np.polyfit(x, y, 1)
    resid = np.abs(y - (a + b * x)) / y
    return {"sensors": [int(v) for v in x], "median_us": [float(v) for v in y], "us_per_sensor": round(float(b), 5),
            "intercept_us": round(float(a), 2), "max_relative_residual": round(float(resid.max()), 4)}


IDLE_GAPS_S = (0.0, 0.0005, 0.001, 0.002, 0.0095)  #: [s] idle before a step; 9.5 ms: the console's 100 Hz loop


def idle_gap_report(steps: int = 120, rounds: int = 2, gaps=IDLE_GAPS_S) -> dict:
    """The simulated step as the console's loop runs it — after an idle gap — against back to back.

    The loop sleeps between its steps (9.5 ms of each 10 ms period at 100 Hz), and on a shared or virtual machine
    the caches and predictors it left warm are then partly another tenant's: the same step costs more after a
    longer idle. This measures it on the console's default simulation (:meth:`Simulation.default` with the fault
    monitor, the twist held toward the pipe until the arm rests at it, so the default strategy's tracking branch
    runs): ``steps`` steps per gap and round, the gaps interleaved round by round, each step timed by wall clock
    (``time.perf_counter``: the thread runs throughout, its CPU time inflates alike) in a thread under
    ``SCHED_FIFO`` where the OS allows it, as the console's loop. A machine figure, beyond the paper (issue 16).

    Returns ``{"gaps_ms", "sim_step_median_us", "ratio_to_back_to_back", "scheduling", "steps"}``.
    """
    import threading

    from whap_console.core.constants import CONSOLE_V_MAX
    from whap_console.core.faults import install_faults
    from whap_console.sim.simulation import Simulation

    sim = Simulation.default()
    install_faults(sim)
    twist = np.array([0.0, 0.0, -0.6 * CONSOLE_V_MAX, 0.0, 0.0, 0.0])  # world -z: the forearm onto the pipe
    for _ in range(1200):
        sim.step(twist)
    times: dict[float, list[int]] = {g: [] for g in gaps}
    result: dict = {}

    def run() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            result["scheduling"] = "SCHED_FIFO 10"
        except (AttributeError, OSError):  # not Linux, or no permission
            result["scheduling"] = "normal"
        for _ in range(rounds):
            for gap in gaps:
                out = times[gap]
                for _ in range(steps):
                    if gap:
                        time.sleep(gap)
                    t0 = time.perf_counter_ns()
                    sim.step(twist)
                    out.append(time.perf_counter_ns() - t0)

    thread = threading.Thread(target=run, name="bench-idle-gap")
    thread.start()
    thread.join()
    med = [float(np.median(times[g])) / 1000.0 for g in gaps]
    base = med[list(gaps).index(0.0)] if 0.0 in gaps else med[0]
    return {"gaps_ms": [round(g * 1000.0, 3) for g in gaps], "sim_step_median_us": [round(m, 1) for m in med],
            "ratio_to_back_to_back": [round(m / base, 2) for m in med], "scheduling": result.get("scheduling"),
            "steps": steps * rounds}


def bench_report(quick: bool = False) -> dict:
    """The whole bench as one JSON-ready dict: ``cases`` (see :func:`bench_cases`), ``ratios`` against the
    targets of issue 16 (49 sensors × 4 obstacles), ``control_step_4900_us``, ``control_step_slope``, the
    kernels' first-call cost and the machine load."""
    from whap_console.core import fast_kernels

    load_before = os.getloadavg()
    first_call = fast_kernels.warm_up() if fast_kernels.AVAILABLE else None
    cases = bench_cases(quick)
    idle = idle_gap_report(steps=30 if quick else 120, rounds=1 if quick else 2)
    at = {r["stage"]: r["median_us"] for r in cases if r["sensors"] == 49 and r["obstacles"] == 4}
    ratios = {}
    for name, (num, den, bound, sense) in TARGETS.items():
        value = at[num] / at[den]
        ratios[name] = {"value": round(value, 2), "numerator": num, "denominator": den, "target": f"{sense} {bound:g}",
                        "met": bool(value <= bound if sense == "<=" else value >= bound)}
    cs4900 = next(r["median_us"] for r in cases if r["sensors"] == 4900 and r["stage"] == "control_step")
    qp_status = next(r["qp_damper_status"] for r in cases if "qp_damper_status" in r and r["obstacles"] == 4)
    tracking = {"control_step_scipy_us": at["control_step_whap_hold_scipy"],
                "control_step_compiled_us": at["control_step_whap_hold"],
                "control_step_speedup": round(at["control_step_whap_hold_scipy"] / at["control_step_whap_hold"], 2),
                "box_solver_scipy_us": at["box_solver_scipy"], "box_solver_us": at["box_solver"],
                "box_solver_speedup": round(at["box_solver_scipy"] / at["box_solver"], 2),
                "tracking_share": next(r["tracking_share"] for r in cases
                                       if "tracking_share" in r and r["obstacles"] == 4)}
    return {
        "timer": "thread CPU time, median over interleaved blocks [µs]",
        "quick": bool(quick),
        "cases": cases,
        "ratios": ratios,
        "control_step_4900_us": {"value": cs4900, "target": f"<= {CONTROL_STEP_4900_TARGET_US:g}",
                                 "met": bool(cs4900 <= CONTROL_STEP_4900_TARGET_US)},
        "control_step_slope": _fit_slope(cases),
        "qp_damper_status": qp_status,
        "whap_hold_tracking": tracking,
        "sim_step_after_idle": idle,
        "kernels": "numba" if fast_kernels.AVAILABLE else "numpy (numba not installed)",
        "kernels_first_call_s": None if first_call is None else round(first_call, 3),
        "load_average": {"before": [round(v, 2) for v in load_before],
                         "after": [round(v, 2) for v in os.getloadavg()]},
        "cpu_count": os.cpu_count(),
    }


def run_bench(as_json: bool = False, quick: bool = False) -> int:
    rep = bench_report(quick)
    if as_json:
        print(json.dumps(rep, indent=2))
        return 0
    cases = rep["cases"]
    stages = list(dict.fromkeys(c["stage"] for c in cases))
    keys = list(dict.fromkeys((c["sensors"], c["obstacles"]) for c in cases))
    print(f"median µs per call ({rep['timer']}); load average {rep['load_average']['before']} -> "
          f"{rep['load_average']['after']} on {rep['cpu_count']} cores; kernels: {rep['kernels']}, first call "
          f"{rep['kernels_first_call_s']} s")
    print(f"{'sensors':>8} {'obst':>5} " + " ".join(f"{s:>18}" for s in stages))
    for key in keys:
        row = {c["stage"]: c["median_us"] for c in cases if (c["sensors"], c["obstacles"]) == key}
        print(f"{key[0]:>8} {key[1]:>5} " + " ".join(f"{row[s]:>18.1f}" if s in row else f"{'':>18}"
                                                      for s in stages))
    print("at 49 sensors x 4 obstacles:")
    for name, r in rep["ratios"].items():
        print(f"  {name:34s} {r['value']:8.2f}  (target {r['target']}: {'met' if r['met'] else 'NOT met'})")
    c = rep["control_step_4900_us"]
    print(f"  control_step at 4,900 sensors       {c['value']:8.1f} µs (target {c['target']}: "
          f"{'met' if c['met'] else 'NOT met'})")
    sl = rep["control_step_slope"]
    print(f"  control_step slope from 490 up      {sl['us_per_sensor'] * 1000:8.2f} ns/sensor, intercept "
          f"{sl['intercept_us']} µs, max relative residual {sl['max_relative_residual']}")
    print(f"  qp_damper at the bench pose: {rep['qp_damper_status']}")
    t = rep["whap_hold_tracking"]
    print(f"  whap_hold tracking step ({t['tracking_share']:.0%} of its bench steps): control step "
          f"{t['control_step_scipy_us']:.1f} µs with scipy -> {t['control_step_compiled_us']:.1f} µs compiled "
          f"({t['control_step_speedup']:.1f}x); box solver {t['box_solver_scipy_us']:.1f} -> "
          f"{t['box_solver_us']:.1f} µs "
          f"({t['box_solver_speedup']:.1f}x)")
    shares = {c["stage"]: c["fused_share"] for c in cases
              if "fused_share" in c and c["sensors"] == 49 and c["obstacles"] == 4}
    print("  fused control step at the bench's readings: "
          + ", ".join(f"{stage} {share:.0%}" for stage, share in shares.items()))
    idle = rep["sim_step_after_idle"]
    print(f"the console's simulated step after an idle gap (wall clock, median of {idle['steps']}, "
          f"{idle['scheduling']}): " + " · ".join(
              f"{g:g} ms {us:.0f} µs ({r:.1f}×)" for g, us, r in zip(idle["gaps_ms"], idle["sim_step_median_us"],
                                                                  idle["ratio_to_back_to_back"], strict=True)))
    return 0
