"""``whap-console compare``: every strategy on the same scripted scenarios, measured in one run.

Scenarios (the PUMA at home, forearm vertical; "toward" = the waist rotation that swings the forearm's inner
face at the obstacle, tool speed 0.5 m/s unless said otherwise):

* ``approach_pipe`` — straight approach to the 60 mm pipe from 200 mm (the Fig. 6 set-up);
* ``approach_plate`` — the same approach to a flat 350 × 350 mm plate (large compared with the sensor field);
* ``slide_along_pipe`` — the pipe 40 mm from the inner face; the operator moves the tool straight up, parallel
  to the pipe (tangential motion must stay free);
* ``escape_inside_dmin`` — the pipe 20 mm from the face (inside d_min); the operator drives away;
* ``opposite_sides`` — pipes 60 mm from both faces of the forearm (inner and outer); the operator drives
  toward the inner one;
* ``zero_command`` — the pipe 50 mm from the face and the operator lets go (zero twist): any motion is drift;
* ``two_obstacles`` — the pipe at 150 mm plus a sphere 150 mm in front of the forearm's front face; the
  operator drives toward both at once (waist rotation plus a forward tool motion);
* ``diagonal_6dof`` / ``diagonal_rail_7dof`` — the pipe 40 mm from the inner face and a diagonal tool
  translation (0.15 m/s toward the pipe, 0.15 m/s along the world x axis, no rotation), on the 6-DOF PUMA
  and on the PUMA on its linear rail (x): how closely each strategy keeps the tool on the commanded twist
  (Eq. 17 re-solves with the rail; on 6 DOF it equals Eq. 14).

Metrics per scenario and strategy: ``rest_clearance_mm`` and ``min_clearance_mm`` (ground truth, all links),
``contact`` (min clearance ≤ 0), ``peak_decel_m_s2`` and ``peak_jerk_m_s3`` of the tool speed,
``escape_speed_ratio`` (achieved / commanded tool speed while escaping), ``tangential_speed_ratio``
(achieved / commanded tool speed while sliding), ``drift_mm`` (tool displacement under zero command),
``twist_tracking_error`` (mean ‖J_e q̇ − x_e‖/‖x_e‖ over the run, redundant scenario),
``step_median_us`` (the controller's step, measured inside the same run) and ``stopped_by`` (the protective
stop's contact, link ↔ obstacle: the simulation latches a contact and the arm does not move after it).

The ``hold_*`` family (:func:`run_hold`, ``whap-console compare --family hold``): every scene × named pose × signed
twist axis × frame held at full slider deflection for 20 s; see the section below.
"""

from __future__ import annotations

import csv
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from whap_console.core.obstacles import Obstacle
from whap_console.core.paths import PUMA560_RAIL_URDF, output_directory
from whap_console.core.strategies.hold import COS_FULL, direction_factor
from whap_console.core.strategies.registry import strategy_names
from whap_console.sim.scenes import fig6_pipe, fig6_sensors, pipe_over_point, waist_rotation_twist
from whap_console.sim.simulation import SimConfig, Simulation
from whap_console.tools.progress import Progress

SPEED = 0.5  # [m/s]
METRICS = ["rest_clearance_mm", "min_clearance_mm", "contact", "peak_decel_m_s2", "peak_jerk_m_s3",
           "escape_speed_ratio", "tangential_speed_ratio", "drift_mm", "twist_tracking_error", "step_median_us",
           "stopped_by"]


@dataclass
class ScenarioRun:
    sim: Simulation
    twist: np.ndarray
    steps: int
    kind: str  # which ratio metric applies: approach | slide | escape | zero | redundant


def _sim(strategy: str, urdf=None, seed: int = 0) -> Simulation:
    cfg = SimConfig(strategy=strategy, twist_frame="tool", seed=seed)
    if urdf is not None:
        cfg.urdf = str(urdf)
    return Simulation(cfg)


def _tool_twist_world_to_tool(sim: Simulation, twist_world: np.ndarray) -> np.ndarray:
    rot = sim.robot.kinematics(sim.q).tool_pose()[:3, :3]
    return np.concatenate([rot.T @ twist_world[:3], rot.T @ twist_world[3:]])


# fixed places on the forearm (link-3 frame [m]), the same whatever the skin (the first layout's sensors sat there):
OUTER_PIPE_POINT = (0.0523, 0.3025, 0.19505)  #: outer face, over the first layout's L3_out_r1c1 … r1c2
FRONT_POINT = (0.075692, 0.30, 0.15005)  #: front face, the first layout's L3_front_c2
FRONT_NORMAL = (0.99880069, 0.04896098, 0.0)  #: the front face's outward normal


def scenario_setups() -> dict[str, Callable[[str], ScenarioRun]]:
    def approach(obstacle_kind: str):
        def make(strategy):
            sim = _sim(strategy)
            pipe = fig6_pipe(sim.robot, sim.skin, 0.20, sim.config.d_min)
            if obstacle_kind == "plate":
                axis = pipe.rotation_obstacle_to_world[:, 2]
                _, nrm = sim.skin.world_poses(sim.robot.kinematics(sim.q))
                n = nrm[[sim.skin.names.index(s) for s in fig6_sensors(sim.skin)]].mean(axis=0)
                n /= np.linalg.norm(n)
                centre = pipe.position_in_world - n * pipe.radius  # the plate's face where the pipe's was
                obs = Obstacle.plate("plate", centre - n * 0.0025, -n, 0.35, 0.35)
                obs = obs.copy(rotation_obstacle_to_world=_frame(axis, -n))
            else:
                obs = pipe
            sim.set_obstacles([obs])
            return ScenarioRun(sim, waist_rotation_twist(sim.robot, SPEED), 250, "approach")
        return make

    def pipe_at(gap, strategy, urdf=None):
        sim = _sim(strategy, urdf)
        sim.set_obstacles([fig6_pipe(sim.robot, sim.skin, gap, gap)])
        return sim

    def slide(strategy):
        sim = pipe_at(0.040, strategy)
        return ScenarioRun(sim, _tool_twist_world_to_tool(sim, np.array([0, 0, 0.2, 0, 0, 0])), 100, "slide")

    def escape(strategy):
        sim = pipe_at(0.020, strategy)
        return ScenarioRun(sim, -waist_rotation_twist(sim.robot, SPEED), 60, "escape")

    def opposite(strategy):
        sim = pipe_at(0.060, strategy)
        outer = pipe_over_point(sim.robot.kinematics(sim.q), "link3", OUTER_PIPE_POINT, (0.0, 0.0, 1.0), 0.060,
                                length=0.16, name="pipe_outer")  # short: clear of the upper-arm plate
        sim.set_obstacles(sim.obstacles + [outer])
        return ScenarioRun(sim, waist_rotation_twist(sim.robot, SPEED), 150, "approach")

    def zero(strategy):
        sim = pipe_at(0.050, strategy)
        return ScenarioRun(sim, np.zeros(6), 200, "zero")

    def two(strategy):
        sim = pipe_at(0.150, strategy)
        rot, trans = sim.robot.kinematics(sim.q).rotation_translation("link3")
        p, n = rot @ np.array(FRONT_POINT) + trans, rot @ np.array(FRONT_NORMAL)
        sphere = Obstacle.sphere("sphere", p + n * (0.150 + 0.05), 0.05)
        sim.set_obstacles(sim.obstacles + [sphere])
        fwd = _tool_twist_world_to_tool(sim, np.concatenate([n * SPEED * 0.5, np.zeros(3)]))
        return ScenarioRun(sim, waist_rotation_twist(sim.robot, SPEED * 0.5) + fwd, 300, "approach")

    def redundant(urdf):
        def make(strategy):
            sim = pipe_at(0.040, strategy, urdf)
            # a world diagonal partly into the Fig. 6 pipe (on the default skin's inner-face back row, where the
            # world −x, +y diagonal drives the forearm toward it; the first layout's front row took +x, +y)
            diagonal = _tool_twist_world_to_tool(sim, np.array([-0.15, 0.15, 0, 0, 0, 0]))
            return ScenarioRun(sim, diagonal, 60, "redundant")
        return make

    return {"approach_pipe": approach("pipe"), "approach_plate": approach("plate"), "slide_along_pipe": slide,
            "escape_inside_dmin": escape, "opposite_sides": opposite, "zero_command": zero,
            "two_obstacles": two, "diagonal_6dof": redundant(None),
            "diagonal_rail_7dof": redundant(PUMA560_RAIL_URDF)}


def _frame(x_axis, z_axis) -> np.ndarray:
    z = np.asarray(z_axis, float) / np.linalg.norm(z_axis)
    x = np.asarray(x_axis, float) - z * (np.dot(x_axis, z))
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def run_scenario(make: Callable[[str], ScenarioRun], strategy: str) -> dict:
    run = make(strategy)
    sim = run.sim
    ctrl = sim.controller
    step_times: list[float] = []
    inner = ctrl.step

    def timed(*a, **k):
        t0 = time.perf_counter_ns()
        out = inner(*a, **k)
        step_times.append(time.perf_counter_ns() - t0)
        return out

    ctrl.step = timed
    dt = sim.config.dt
    tool = [sim.robot.kinematics(sim.q).tool_pose()[:3, 3]]
    clear, track = [], []
    stop = None
    cmd_speed = float(np.linalg.norm(run.twist[:3]))
    for _ in range(run.steps):
        snap = sim.step(run.twist)
        clear.append(snap.clearance)
        if stop is None and snap.contact is not None:
            stop = f"{snap.contact.link} ↔ {snap.contact.obstacle}"
        kin = sim.robot.kinematics(snap.q)  # the tool's own state: the simulation's is left alone
        tool.append(kin.tool_pose()[:3, 3])
        if run.kind == "redundant":
            achieved = kin.ee_jacobian("tool") @ snap.qd_applied
            track.append(np.linalg.norm(achieved - run.twist) / np.linalg.norm(run.twist))
    ctrl.step = inner
    tool = np.array(tool)
    vel = np.diff(tool, axis=0) / dt
    speed = np.linalg.norm(vel, axis=1)
    acc = np.diff(speed) / dt
    jerk = np.diff(acc) / dt
    clear_mm = np.array(clear) * 1000
    res = {
        "rest_clearance_mm": float(clear_mm[-1]),
        "min_clearance_mm": float(clear_mm.min()),
        "contact": bool(clear_mm.min() <= 0.0),
        "peak_decel_m_s2": float(max(0.0, -acc.min())) if acc.size else 0.0,
        "peak_jerk_m_s3": float(np.abs(jerk).max()) if jerk.size else 0.0,
        "escape_speed_ratio": None, "tangential_speed_ratio": None, "drift_mm": None,
        "twist_tracking_error": None,
        "step_median_us": float(np.median(step_times) / 1000.0),
        "stopped_by": stop,  # the protective stop's contact (link ↔ obstacle), None if there was none
    }
    if run.kind == "escape":
        res["escape_speed_ratio"] = float(np.mean(speed) / cmd_speed)
    elif run.kind == "slide":
        res["tangential_speed_ratio"] = float(np.mean(speed) / cmd_speed)
    elif run.kind == "zero":
        res["drift_mm"] = float(np.linalg.norm(tool[-1] - tool[0]) * 1000)
    elif run.kind == "redundant":
        res["twist_tracking_error"] = float(np.mean(track))
    return res


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


@dataclass
class CompareJob:
    """The comparison as a :mod:`~whap_console.tools.campaign` job: a unit is ``(scenario, strategy)``."""

    def setup(self) -> None:
        pass

    def run(self, unit: tuple[str, str]) -> list[dict]:
        name, strategy = unit
        return [{"scenario": name, "strategy": strategy, **run_scenario(scenario_setups()[name], strategy)}]


def run_compare(out_dir: Path, strategies: list[str] | None = None,
                progress: Callable[[str], None] | None = print, backend: str = "local", workers: int | None = 1,
                ray_address: str | None = None) -> list[dict]:
    """Run every scenario × strategy; write ``compare.csv`` and ``compare.md``; return the rows.

    ``backend`` / ``workers`` / ``ray_address``: where the (scenario, strategy) runs go
    (:class:`~whap_console.tools.campaign.Backend`; default: one after the other in this process). Every
    metric but ``step_median_us`` (a wall-clock measurement) is the same on every backend.
    """
    from whap_console.tools.campaign import Backend, run_units

    where = Backend(backend, workers, ray_address).check()
    out_dir = output_directory(out_dir)
    strategies = strategies or strategy_names()
    for s in strategies:
        if s not in strategy_names():
            from whap_console.core.errors import ConfigError

            raise ConfigError(None, "--strategies", f"unknown strategy '{s}'", " | ".join(strategy_names()))
    setups = scenario_setups()
    units = [(name, strategy) for name in setups for strategy in strategies]
    groups, _ = run_units(CompareJob(), units, where, label="compare", progress=progress is not None,
                          unit_name="run")
    rows = [r for g in groups for r in g]
    with open(out_dir / "compare.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["scenario", "strategy"] + METRICS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    lines = ["# Strategy comparison", "", "Generated by `whap-console compare`; every number measured in this run "
             "(ground-truth clearance from coal; step cost = the controller's step, median).", ""]
    for name in setups:
        lines += [f"## {name}", "", "| strategy | " + " | ".join(METRICS) + " |",
                  "|---|" + "---|" * len(METRICS)]
        for r in rows:
            if r["scenario"] == name:
                lines.append(f"| {r['strategy']} | " + " | ".join(_fmt(r[m]) for m in METRICS) + " |")
        lines.append("")
    (out_dir / "compare.md").write_text("\n".join(lines))
    (out_dir / "compare.json").write_text(json.dumps(rows, indent=2))
    if progress:
        progress(f"wrote {out_dir / 'compare.csv'} and {out_dir / 'compare.md'}")
    return rows


# --- the hold_* family: a held command comes to rest and stays there ------------------------------------------
#
# Every scene (the default console scene and every shipped scenario) × every named pose × each of the 12 signed
# twist axes (vx … ωz, ±) in the world and in the tool frame, held at full slider deflection (the console's
# v_max = 0.25 m/s, ω_max = 0.5 rad/s) for 20 s of simulated time. Per case: the protective stop's contact (link,
# obstacle) if any, the worst ground-truth clearance of the sensed links (2, 3) and of all links, and how the arm
# ends. Over the last 2 s it must be
#   * at rest: every joint's mean |q̇| < 1e-3 rad/s (a mean, because 3 mV of sensor noise lets a joint stopped at
#     d_min twitch by single steps), or
#   * moving away: the true clearance larger at the end of the window than at its start, or
#   * executing the command: the tool's twist J_e q̇ within ~46° of the commanded one throughout the window (the
#     weighted cosine κ ≥ COS_FULL of strategies.hold; e.g. sliding along an obstacle, spinning about the
#     tool axis at qr) — motion the operator asked for, not a remnant of a blocked one (the wind-up of issue 12
#     rotated the wrist for a commanded translation: κ ≈ 0), or
#   * in free space: true clearance ≥ d_max throughout (nothing near).
# A latched contact is at rest by construction. Acceptance: no contact on a sensed link, and settled.

HOLD_SECONDS = 20.0  #: [s] simulated time each command is held
HOLD_SETTLE = 2.0  #: [s] every joint at rest or moving away this long before the end
REST_SPEED = 1e-3  #: [rad/s] "at rest"
HOLD_V_MAX, HOLD_W_MAX = 0.25, 0.5  #: full slider deflection [m/s], [rad/s] (console defaults, sim.loop.OperatorState)
SENSED_LINKS = ("link2", "link3")  #: the links the paper's skin covers
HOLD_AXES = ("vx", "vy", "vz", "wx", "wy", "wz")
HOLD_POSES = ("qz", "qr", "qs", "qn", "home")
HOLD_FRAMES = ("world", "tool")
HOLD_METRICS = ["scene", "pose", "frame", "axis", "strategy", "start_clearance_mm", "min_clearance_mm",
                "min_sensed_clearance_mm", "contact_link", "contact_obstacle", "contact_t", "contact_cause",
                "end_state", "end_mean_qd_max", "settled", "passed"]


def hold_scene_names() -> list[str]:
    from whap_console.io.scenario import shipped_scenarios

    return ["default"] + [p.stem for p in shipped_scenarios()]


def hold_simulation(scene: str, strategy: str, estimate: str | None = None) -> Simulation:
    """The simulation of ``scene`` (``"default"`` = :meth:`Simulation.default`, else a shipped scenario's stem)
    with ``strategy``; ``estimate`` (``"single"`` | ``"fusion"``) overrides the scene's distance estimate."""
    if scene == "default":
        sim = Simulation.default(strategy=strategy)
        if estimate is not None:
            sim.set_estimate(estimate)
        return sim
    from whap_console.io.scenario import build_simulation, load_scenario, shipped_scenarios

    paths = {p.stem: p for p in shipped_scenarios()}
    if scene not in paths:
        from whap_console.core.errors import ConfigError

        raise ConfigError(None, "scene", f"unknown scene '{scene}'", " | ".join(hold_scene_names()))
    sc = load_scenario(paths[scene])
    sc.config.strategy = strategy
    if estimate is not None:
        sc.config.estimate = estimate
    return build_simulation(sc)


def hold_twist(axis: str, sign: int) -> np.ndarray:
    """``(6,)`` full deflection of one slider: ``sign`` · v_max on a linear axis, · ω_max on an angular one."""
    k = HOLD_AXES.index(axis)
    tw = np.zeros(6)
    tw[k] = sign * (HOLD_V_MAX if k < 3 else HOLD_W_MAX)
    return tw


def _contact_cause(sim: Simulation, snap, link: str) -> str:
    """Why a sensed link touched: what its sensors estimated at the contact (the controller's view), and with the
    edge points (:mod:`whap_console.core.strategies.edge_points`) what the edge point nearest the contact saw."""
    idx = [i for i, l in enumerate(sim.skin.link_names) if l == link]
    if not idx:
        return "bare link (no sensors)"
    est = np.asarray(snap.distance_estimate)[idx]
    i = idx[int(np.argmin(est))]
    d_min = sim.calibration.d_min
    kind = "sensing" if est.min() > d_min else "filter"
    text = (f"{kind}: nearest estimate {sim.skin.names[i]} {est.min() * 1000:.0f} mm "
            f"({'above' if est.min() > d_min else 'at or below'} d_min {d_min * 1000:.0f} mm) at contact")
    guard = getattr(sim.controller, "edge_points", None)
    if guard is not None and getattr(sim.controller.strategy, "needs_edge_points", False) and snap.contact:
        text += "; " + _edge_point_at_contact(sim, snap, guard)
    return text


def _edge_point_at_contact(sim: Simulation, snap, guard) -> str:
    kin = sim.robot.kinematics(snap.q)
    mine = [g for g in range(guard.count) if guard.points.link_names[g] == snap.contact.link]
    if not mine:
        return "no edge point on this link"
    T = np.stack([np.asarray(kin.transform_link_to_world(guard.points.link_names[g])) for g in mine])
    pw = np.einsum("pij,pj->pi", T[:, :3, :3], guard.points.position_in_link[mine]) + T[:, :3, 3]
    gap = np.linalg.norm(pw - np.asarray(snap.contact.point), axis=1)
    g = mine[int(np.argmin(gap))]
    d_hat = guard.estimate(np.asarray(snap.readings), None, sim.calibration.d_far)[g]
    usable = int(np.sum(guard.sensors[g] >= 0))
    seen = "nothing seen" if d_hat >= sim.calibration.d_far else f"estimate {d_hat * 1000:.0f} mm"
    return (f"nearest edge point ({guard.points.face_names[g]}, {gap.min() * 1000:.0f} mm from the contact point): "
            f"{seen}, {usable} usable sensor{'s' if usable != 1 else ''}")


def _tracking_cos(sim: Simulation, snap, twist: np.ndarray) -> float:
    """κ of the executed tool twist ``J_e q̇_applied`` against the command (1 when nothing moves)."""
    jac = sim.robot.kinematics(snap.q).ee_jacobian(sim.config.twist_frame)
    if float(np.max(np.abs(snap.qd_applied))) < REST_SPEED:
        return 1.0
    return direction_factor(jac, twist, snap.qd_applied)[1]


def run_hold_case(sim: Simulation, scene: str, pose: str, frame: str, axis: str, sign: int,
                  seconds: float = HOLD_SECONDS, twist: np.ndarray | None = None) -> dict:
    """One held command on ``sim`` (reset to ``pose`` with seed 0). ``twist`` overrides the axis's twist."""
    if pose not in sim.robot.named_poses:
        from whap_console.core.errors import ConfigError

        raise ConfigError(None, "--poses", f"unknown pose '{pose}'", " | ".join(sim.robot.named_poses))
    q0 = sim.robot.named_poses[pose]
    sim.reset(q0, seed=0)
    sim.set_twist_frame(frame)
    tw = hold_twist(axis, sign) if twist is None else np.asarray(twist, float)
    rows = [sim.clearance_model.links.index(l) for l in SENSED_LINKS if l in sim.clearance_model.links]
    start = sim.clearance_model.compute(sim.q)
    clr0 = start.minimum()
    res = {"scene": scene, "pose": pose, "frame": frame, "axis": f"{axis}{'+' if sign > 0 else '-'}",
           "strategy": sim.config.strategy, "start_clearance_mm": clr0 * 1000, "min_clearance_mm": clr0 * 1000,
           "min_sensed_clearance_mm": float(start.distance[rows].min()) * 1000 if start.distance.size else np.inf,
           "contact_link": None, "contact_obstacle": None, "contact_t": None, "contact_cause": None,
           "end_state": None, "end_mean_qd_max": 0.0, "settled": True, "passed": True}
    if clr0 <= 0.0:
        res.update(contact_link="(start)", contact_cause="touching at the start pose: case skipped",
                   end_state="skipped")
        return res
    steps = int(round(seconds / sim.config.dt))
    window = int(round(HOLD_SETTLE / sim.config.dt))
    lo, lo_sensed = clr0, res["min_sensed_clearance_mm"] / 1000
    clr_hist, qd_hist, kappa_hist = [], [], []
    for k in range(steps):
        snap = sim.step(tw)
        if k >= steps - window:
            kappa_hist.append(_tracking_cos(sim, snap, tw))
        lo = min(lo, snap.clearance)
        if rows:
            lo_sensed = min(lo_sensed, float(np.min(snap.clearance_by_link[rows])))
        clr_hist.append(snap.clearance)
        qd_hist.append(np.abs(snap.qd_applied))
        if snap.contact is not None:  # the protective stop: latched, the arm stays where it is (at rest)
            res.update(contact_link=snap.contact.link, contact_obstacle=snap.contact.obstacle,
                       contact_t=snap.contact.t, contact_cause=_contact_cause(sim, snap, snap.contact.link))
            break
    res.update(min_clearance_mm=lo * 1000, min_sensed_clearance_mm=lo_sensed * 1000)
    if res["contact_link"] is not None:
        res["end_state"] = "stopped (contact)"
    else:
        c = np.array(clr_hist[-window:])
        mean_qd = np.mean(np.array(qd_hist[-window:]), axis=0)
        res["end_mean_qd_max"] = float(mean_qd.max())
        if mean_qd.max() < REST_SPEED:
            res["end_state"] = "rest"
        elif c[-1] > c[0]:
            res["end_state"] = "away"
        elif kappa_hist and min(kappa_hist) >= COS_FULL:
            res["end_state"] = "executing the command"
        elif c.min() >= sim.calibration.d_max:
            res["end_state"] = "free"
        else:
            res["end_state"] = "moving near an obstacle"
    res["settled"] = res["end_state"] in ("rest", "away", "executing the command", "free", "stopped (contact)")
    res["passed"] = bool(res["settled"] and res["contact_link"] not in SENSED_LINKS)
    return res


def hold_cases(scenes=None, poses=HOLD_POSES, frames=HOLD_FRAMES, axes=HOLD_AXES):
    """Every (scene, pose, frame, axis, sign) of the family, in a fixed order."""
    for scene in scenes or hold_scene_names():
        for pose in poses:
            for frame in frames:
                for axis in axes:
                    for sign in (1, -1):
                        yield scene, pose, frame, axis, sign


def _run_hold_chunk(chunk: list[tuple], seconds: float, estimate: str | None = None,
                    sims: dict | None = None) -> list[dict]:
    """One worker's share of :func:`run_hold`: ``(strategy, scene, pose, frame, axis, sign)`` cases, in order,
    with one simulation per (scene, strategy) kept in ``sims`` (a fresh dict per call by default)."""
    sims = {} if sims is None else sims
    rows = []
    for strategy, scene, pose, frame, axis, sign in chunk:
        sim = sims.get((scene, strategy))
        if sim is None:
            sim = sims[(scene, strategy)] = hold_simulation(scene, strategy, estimate)
        rows.append(run_hold_case(sim, scene, pose, frame, axis, sign, seconds))
    return rows


def run_hold(out_dir: Path | None = None, strategies: list[str] | None = None, scenes=None, poses=HOLD_POSES,
             frames=HOLD_FRAMES, axes=HOLD_AXES, seconds: float = HOLD_SECONDS,
             progress: Callable[[str], None] | None = print, workers: int | None = 1,
             estimate: str | None = None) -> list[dict]:
    """The ``hold_*`` family; writes ``hold.csv``, ``hold.json`` and ``hold.md`` (summary first) to ``out_dir``.
    ``estimate``: ``"single"`` | ``"fusion"`` for every scene (default: each scene's own).

    ``workers``: local processes (``None``: every core); the cases are dealt out round-robin, each worker keeps
    one simulation per (scene, strategy), and the rows come back in the family's order (the same as with 1)."""
    from whap_console.core.strategies.registry import DEFAULT_STRATEGY

    strategies = strategies or [DEFAULT_STRATEGY]
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers <= 0):
        from whap_console.core.errors import ConfigError

        raise ConfigError(None, "--workers", f"got {workers!r}", "a positive integer")
    cases = [(strategy, *case) for case in hold_cases(scenes, poses, frames, axes) for strategy in strategies]
    if cases:  # fail fast on a bad scene or pose (a ConfigError here, not in a worker)
        from whap_console.core.errors import ConfigError

        known = hold_scene_names()
        for scene in dict.fromkeys(c[1] for c in cases):
            if scene not in known:
                raise ConfigError(None, "scene", f"unknown scene '{scene}'", " | ".join(known))
        sim = hold_simulation(cases[0][1], cases[0][0], estimate)
        for pose in poses:
            if pose not in sim.robot.named_poses:
                raise ConfigError(None, "--poses", f"unknown pose '{pose}'", " | ".join(sim.robot.named_poses))
    workers = min(workers or os.cpu_count() or 1, max(len(cases), 1))
    bar = Progress(len(cases), "compare hold", unit="case", enabled=progress is not None)
    rows: list[dict] = []

    def report(r):
        rows.append(r)
        if progress and (not r["passed"] or r["contact_link"]):
            progress(f"hold_{r['scene']}_{r['pose']}_{r['frame']}_{r['axis']} {r['strategy']}: contact "
                     f"{r['contact_link']} {r['contact_obstacle']} end {r['end_state']} "
                     f"(mean |q̇| {r['end_mean_qd_max']:.2g})")
        bar.update(1, contacts=sum(bool(x["contact_link"]) for x in rows))

    if workers <= 1:
        sims: dict[tuple[str, str], Simulation] = {}
        for case in cases:
            report(_run_hold_chunk([case], seconds, estimate, sims)[0])
    else:
        from concurrent.futures import ProcessPoolExecutor

        # round-robin in small slices, so every worker gets a mix of scenes and the bar moves
        slices = [cases[i:i + 4] for i in range(0, len(cases), 4)]
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for part in pool.map(_run_hold_chunk, slices, [seconds] * len(slices), [estimate] * len(slices)):
                for r in part:
                    report(r)
    bar.close()
    if out_dir is not None:
        write_hold_report(rows, out_dir, estimate)
        if progress:
            progress(f"wrote {Path(out_dir) / 'hold.md'}")
    return rows


def hold_summary(rows: list[dict]) -> dict:
    """Counts per strategy: cases, contacts by link, unsettled cases, worst clearances [mm]."""
    out: dict = {}
    for r in rows:
        s = out.setdefault(r["strategy"], {"cases": 0, "skipped": 0, "contacts_by_link": {}, "unsettled": 0,
                                           "failed": 0, "worst_sensed_clearance_mm": np.inf,
                                           "worst_clearance_mm": np.inf})
        s["cases"] += 1
        if r["contact_link"] == "(start)":
            s["skipped"] += 1
            continue
        if r["contact_link"]:
            s["contacts_by_link"][r["contact_link"]] = s["contacts_by_link"].get(r["contact_link"], 0) + 1
        s["unsettled"] += 0 if r["settled"] else 1
        s["failed"] += 0 if r["passed"] else 1
        s["worst_sensed_clearance_mm"] = min(s["worst_sensed_clearance_mm"], r["min_sensed_clearance_mm"])
        s["worst_clearance_mm"] = min(s["worst_clearance_mm"], r["min_clearance_mm"])
    return out


def write_hold_report(rows: list[dict], out_dir, estimate: str | None = None) -> None:
    out_dir = output_directory(out_dir)
    with open(out_dir / "hold.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=HOLD_METRICS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else r[k]) for k in HOLD_METRICS})
    summary = hold_summary(rows)
    (out_dir / "hold.json").write_text(json.dumps({"summary": summary, "cases": rows}, indent=2, default=float))
    lines = ["# Hold the line: held commands (`hold_*`)", "",
             f"Each case holds one slider at full deflection ({HOLD_V_MAX} m/s or {HOLD_W_MAX} rad/s) for "
             f"{HOLD_SECONDS:.0f} s of simulated time. Passed: no contact on a sensed link ({', '.join(SENSED_LINKS)}) "
             f"and, over the last {HOLD_SETTLE:.0f} s, the arm at rest (every joint's mean |q̇| < {REST_SPEED} rad/s), "
             "moving away (true clearance growing), executing the command (tool twist within ~46° of it) or in free "
             "space (true clearance ≥ d_max). A contact is the protective stop (latched, at rest); a contact on a "
             "sensed link whose sensors read farther than d_min at contact is a sensing case (cause listed; "
             "`whap-console stress --cases DIR/hold.json` replays the sensed-link contacts in a campaign). "
             + (f"Distance estimate: **{estimate}** in every scene." if estimate else
                "Distance estimate: each scene's own (the paper's single-sensor Eq. 9 in all shipped ones)."), "",
             "| strategy | cases | skipped (touching at start) | contacts by link | unsettled | failed | "
             "worst clearance, sensed links [mm] | worst clearance, all links [mm] |",
             "|---|---|---|---|---|---|---|---|"]
    for name, s in summary.items():
        by_link = ", ".join(f"{k} {v}" for k, v in sorted(s["contacts_by_link"].items())) or "none"
        lines.append(f"| {name} | {s['cases']} | {s['skipped']} | {by_link} | {s['unsettled']} | {s['failed']} | "
                     f"{s['worst_sensed_clearance_mm']:.1f} | {s['worst_clearance_mm']:.1f} |")
    listed = [r for r in rows if (r["contact_link"] and r["contact_link"] != "(start)") or not r["settled"]]
    if listed:
        lines += ["", "## Cases with a contact or not settled", "",
                  "| case | strategy | contact | at [s] | cause | end | passed |", "|---|---|---|---|---|---|---|"]
        for r in listed:
            contact = f"{r['contact_link']} ↔ {r['contact_obstacle']}" if r["contact_link"] else "–"
            t = f"{r['contact_t']:.2f}" if r["contact_t"] is not None else "–"
            lines.append(f"| hold_{r['scene']}_{r['pose']}_{r['frame']}_{r['axis']} | {r['strategy']} | {contact} | "
                         f"{t} | {r['contact_cause'] or '–'} | {r['end_state']} | {'yes' if r['passed'] else 'NO'} |")
    (out_dir / "hold.md").write_text("\n".join(lines) + "\n")
