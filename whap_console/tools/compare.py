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
``twist_tracking_error`` (mean ‖J_e q̇ − x_e‖/‖x_e‖ over the run, redundant scenario) and
``step_median_us`` (the controller's step, measured inside the same run).
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from whap_console.core.obstacles import Obstacle
from whap_console.core.paths import PUMA560_RAIL_URDF, output_directory
from whap_console.core.strategies.registry import strategy_names
from whap_console.sim.scenes import FIG6_SENSORS, fig6_pipe, pipe_facing_sensors, waist_rotation_twist
from whap_console.sim.simulation import SimConfig, Simulation

SPEED = 0.5  # [m/s]
METRICS = ["rest_clearance_mm", "min_clearance_mm", "contact", "peak_decel_m_s2", "peak_jerk_m_s3",
           "escape_speed_ratio", "tangential_speed_ratio", "drift_mm", "twist_tracking_error", "step_median_us"]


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
    sim.robot.update(sim.q)
    rot = sim.robot.tool_pose()[:3, :3]
    return np.concatenate([rot.T @ twist_world[:3], rot.T @ twist_world[3:]])


def scenario_setups() -> dict[str, Callable[[str], ScenarioRun]]:
    def approach(obstacle_kind: str):
        def make(strategy):
            sim = _sim(strategy)
            pipe = fig6_pipe(sim.robot, sim.skin, 0.20, sim.config.d_min)
            if obstacle_kind == "plate":
                sim.robot.update(sim.q)
                axis = pipe.rotation_obstacle_to_world[:, 2]
                _, nrm = sim.skin.world_poses(sim.robot)
                n = nrm[[sim.skin.names.index(s) for s in FIG6_SENSORS]].mean(axis=0)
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
        sim.robot.update(sim.q)
        outer = pipe_facing_sensors(sim.robot, sim.skin, ["L3_out_r1c1", "L3_out_r1c2"], 0.060,
                                    length=0.16, name="pipe_outer")  # short: clear of the upper-arm plate
        sim.set_obstacles(sim.obstacles + [outer])
        return ScenarioRun(sim, waist_rotation_twist(sim.robot, SPEED), 150, "approach")

    def zero(strategy):
        sim = pipe_at(0.050, strategy)
        return ScenarioRun(sim, np.zeros(6), 200, "zero")

    def two(strategy):
        sim = pipe_at(0.150, strategy)
        sim.robot.update(sim.q)
        pos, nrm = sim.skin.world_poses(sim.robot)
        i = sim.skin.names.index("L3_front_c2")
        sphere = Obstacle.sphere("sphere", pos[i] + nrm[i] * (0.150 + 0.05), 0.05)
        sim.set_obstacles(sim.obstacles + [sphere])
        fwd = _tool_twist_world_to_tool(sim, np.concatenate([nrm[i] * SPEED * 0.5, np.zeros(3)]))
        return ScenarioRun(sim, waist_rotation_twist(sim.robot, SPEED * 0.5) + fwd, 300, "approach")

    def redundant(urdf):
        def make(strategy):
            sim = pipe_at(0.040, strategy, urdf)
            diagonal = _tool_twist_world_to_tool(sim, np.array([0.15, 0.15, 0, 0, 0, 0]))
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
    sim.robot.update(sim.q)
    tool = [sim.robot.tool_pose()[:3, 3].copy()]
    clear, track = [], []
    cmd_speed = float(np.linalg.norm(run.twist[:3]))
    for _ in range(run.steps):
        snap = sim.step(run.twist)
        clear.append(snap.clearance)
        sim.robot.update(snap.q)
        tool.append(sim.robot.tool_pose()[:3, 3].copy())
        if run.kind == "redundant":
            achieved = sim.robot.ee_jacobian("tool") @ snap.qd_applied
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
