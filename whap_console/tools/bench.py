"""``whap-console bench``: median cost of each stage of the control step and of the simulated step.

Stages (all per cycle, median µs over many single calls, ``time.perf_counter_ns``):

* ``sensor_model`` — the simulated WHAP readings for every sensor × obstacle (the world, not the controller);
* ``kinematics`` — pinocchio FK + all joint Jacobians;
* ``sensor_jacobian`` — Eq. 15–16, J (m, n);
* ``inverse_kinematics`` — Eq. 4 with damping and limits;
* ``filter`` — the WHAP filter, Eq. 10–14;
* ``fusion`` — the neighbour-fusion estimate (beyond the paper, :mod:`whap_console.core.fusion`): readings →
  corrected readings, run before the filter when ``SimConfig.estimate = "fusion"`` (the synthetic skins: face
  pairs only, see the comment in :func:`bench_cases`);
* ``control_step`` — what a real controller runs each cycle, from readings to q̇_f (kinematics, sensor
  Jacobians, filter, inverse Jacobian), i.e. :meth:`Controller.step`;
* ``sim_step`` — control step plus the sensor model (no ground-truth clearance).

Cases: the 49-sensor PUMA skin with 1, 4 and 16 obstacles, and synthetic skins of 490 and 4,900 sensors
(the PUMA skin replicated with small offsets on the same faces) with 4 obstacles.
"""

from __future__ import annotations

import json
import time

import numpy as np

from whap_console.core.constants import DEFAULT_NOISE_RMS
from whap_console.core.control_step import Controller
from whap_console.core.differential_ik import reference_joint_velocity
from whap_console.core.fusion import NeighbourFusion
from whap_console.core.obstacles import Obstacle, ObstacleArrays
from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_jacobian import SensorJacobian
from whap_console.core.sensor_physics import SensorPhysics, calibrate
from whap_console.core.sensor_skin import SensorSkin, load_skin
from whap_console.core.whap_filter import whap_filter_eq14
from whap_console.sim.scenes import FIG6_SENSORS, pipe_facing_sensors


def _median_us(fn, repeats: int) -> float:
    for _ in range(min(50, repeats)):
        fn()
    times = np.empty(repeats)
    for k in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        times[k] = time.perf_counter_ns() - t0
    return float(np.median(times) / 1000.0)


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
    obs = [pipe_facing_sensors(robot.kinematics(robot.home), skin, FIG6_SENSORS, 0.06, name="pipe0")]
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


def bench_cases(quick: bool = False) -> list[dict]:
    repeats = 300 if quick else 3000
    robot = RobotModel.puma560()
    base = load_skin()
    physics = SensorPhysics()
    out = []
    cases = [(1, 1), (1, 4), (1, 16), (10, 4), (100, 4)]
    for factor, n_obs in cases:
        skin = synthetic_skin(base, factor)
        m = skin.count
        reps = max(30, repeats // max(1, factor // 3)) if factor > 1 else repeats
        cal = calibrate(physics, m)
        obs_arr = ObstacleArrays.pack(_obstacles(robot, base, n_obs))
        q = robot.home.copy()
        state = robot.kinematics(q)
        pos, nrm = skin.world_poses(state)
        readings = physics.noiseless_readings(pos, nrm, obs_arr)
        ctrl = Controller(robot, skin, cal, "whap")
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

        def control_step():
            k[0] ^= 1
            ctrl.step(q_alt[k[0]], twist, readings)

        def sim_step():  # one kinematic state per step, shared by the sensors and the controller
            k[0] ^= 1
            s = robot.kinematics(q_alt[k[0]])
            p, n = skin.world_poses(s)
            r = physics.readings(p, n, obs_arr, rng, DEFAULT_NOISE_RMS)
            ctrl.step(q_alt[k[0]], twist, r, kin=s)

        stages = {
            "sensor_model": lambda: physics.readings(pos, nrm, obs_arr, rng, DEFAULT_NOISE_RMS),
            "kinematics": kin,
            # the link Jacobians J_ql are memoised per state: forget them so each call extracts them again
            "sensor_jacobian": lambda: (state._local_jacobians.clear(), sj.compute(state, jac)),
            "inverse_kinematics": lambda: reference_joint_velocity(
                jac_ee, twist, q=q, q_lower=robot.q_lower, q_upper=robot.q_upper, qd_max=robot.qd_max, dt=0.01,
                check=False),
            "filter": lambda: whap_filter_eq14(jac, readings, cal.c_max, cal.c_min, qd_ref),
            "fusion": lambda: fusion.readings(readings),
            "control_step": control_step,
            "sim_step": sim_step,
        }
        for stage, fn in stages.items():
            out.append(dict(sensors=m, obstacles=n_obs, stage=stage, median_us=round(_median_us(fn, reps), 2)))
    return out


def run_bench(as_json: bool = False, quick: bool = False) -> int:
    cases = bench_cases(quick)
    if as_json:
        print(json.dumps(cases, indent=2))
        return 0
    stages = list(dict.fromkeys(c["stage"] for c in cases))
    keys = list(dict.fromkeys((c["sensors"], c["obstacles"]) for c in cases))
    print("median µs per call (single calls, perf_counter_ns)")
    print(f"{'sensors':>8} {'obst':>5} " + " ".join(f"{s:>18}" for s in stages))
    for key in keys:
        row = {c["stage"]: c["median_us"] for c in cases if (c["sensors"], c["obstacles"]) == key}
        print(f"{key[0]:>8} {key[1]:>5} " + " ".join(f"{row[s]:>18.1f}" for s in stages))
    return 0
