"""The randomised safety campaign: ``whap-console stress --episodes N [--workers K] --out DIR``.

Each episode is a short headless run of the :class:`~whap_console.sim.simulation.Simulation` (10 ms period, sensor
noise on) on a random scene, driven by a random or adversarial operator, once per strategy. Ground truth is
the exact link↔obstacle clearance of the collision geometry (:mod:`whap_console.core.clearance`, coal); a
*contact* is a clearance ≤ 0 on any link. The episode ends at the first contact (a real collision ends the
run) or after :data:`EPISODE_STEPS` periods.

Scenes — one to three obstacles, each placed *in front of a sensed face*: at a random gap of 60–250 mm along
the outward normal of a random sensor (on ``link2`` / ``link3``, the links that carry the skin), with random
kinds and sizes (spheres 10–100 mm radius, pipes 10–60 mm radius, boxes, plates, thin rods of ~10 mm
diameter), from a random start pose near ``home``. A scene whose obstacles come within 50 mm of any link at
the start is redrawn (every obstacle must be approached; none starts inside the slowdown band of an unseen
part of the arm).

Operators (:data:`SCENARIOS`):

* ``pipe60`` — the paper's calibration object, the 60 mm steel pipe (0.6 m long), lying parallel to a sensed
  face on a sensor's axis, that sensor driven straight into it at full speed (the condition of Fig. 6);
* ``straight`` — drive a sensor straight into the obstacle in front of it along the sensor's normal at full
  speed (0.5 m/s), either closed-loop (the operator keeps aiming that point of the link along the line) or
  as a constant stick deflection (the twist of the first instant held);
* ``grazing`` — the same point driven at 0.5 m/s at 10–45° to the face, so the obstacle slides across the
  face while it comes closer and is seen obliquely;
* ``between`` — the obstacle centred between two neighbouring sensors of one face (seen off-axis by both),
  approached along their mean normal at full speed;
* ``thin_rod`` — a rod of 8–12 mm diameter across or end-on in front of a sensor (or between two),
  approached at full speed;
* ``random`` — piecewise-constant random twists (up to 0.5 m/s and 0.5 rad/s), interleaved with full-speed
  approaches toward one of the obstacles.

Every episode is fully determined by ``(seed, index)`` (scene, start pose, operator and sensor-noise seed all
come from ``numpy.random.default_rng([seed, index])``), so any reported contact can be replayed with
:func:`replay_episode`. Episodes run in batches of :data:`DEFAULT_BATCH` on the campaign engine
(:mod:`whap_console.tools.campaign`): a local process pool (one :class:`Simulation` per worker, reused across
episodes) or Ray (``backend="ray"``); each batch is written to ``DIR/parts`` as it completes, so a killed
campaign restarted with ``resume=True`` (``--resume``) computes only the missing batches. The report depends
on neither the backend, the number of workers nor a resume.

Output: ``DIR/stress.json`` and ``DIR/stress.md`` — per strategy the episode count, contacts on sensed links
and, separately, on unsensed ones (the wrist and link 1 carry no sensors in the paper: coverage holes), the
minimum clearance, a breakdown by scenario and obstacle kind, and every contact's ``(seed, index)``;
``DIR/episodes.parquet`` — one row per episode and strategy (the :func:`run_episode` result, nested fields
flattened to ``contact.step`` …; readable by pyarrow or pandas alone); ``DIR/run.json`` — how it ran
(backend, workers, wall and compute time, overhead). The per-episode result is a dict: fields added to it
later (e.g. by a new outcome measure) flow into the Parquet table as new columns without changes here.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from whap_console.core.constants import PIPE_RADIUS
from whap_console.core.errors import ConfigError
from whap_console.core.fast_kernels import pinv
from whap_console.core.obstacles import Obstacle, rotation_with_z_along
from whap_console.core.paths import output_directory
from whap_console.core.strategies.registry import strategy_names
from whap_console.sim.simulation import SimConfig, Simulation

SCENARIOS = ("pipe60", "straight", "grazing", "between", "thin_rod", "random")
SCENARIO_WEIGHTS = (0.1, 0.25, 0.15, 0.15, 0.15, 0.2)
OBSTACLE_KINDS = ("pipe60", "sphere", "pipe", "box", "plate", "rod")
EPISODE_STEPS = 300  #: 3 s at the 10 ms period
FULL_SPEED = 0.5  #: [m/s] the operator's full-speed approach of a link point
GAP_RANGE = (0.060, 0.250)  #: [m] initial gap between a sensor and the obstacle placed in front of it
START_CLEARANCE = 0.050  #: [m] minimum clearance of every link to every obstacle at the start
FACE_TOLERANCE = 0.002  #: [m] a contact point this close to a sensor's plane is "on a sensed face"
SENSOR_RADIUS = 0.019  #: [m] outer radius of a sensor's ring electrode: a contact "over a sensor"
BETWEEN_RADIUS = 0.060  #: [m] ≈ the farthest a point inside the 75 × 90 mm grid is from a sensor centre
START_SPREAD = np.array([0.35, 0.2, 0.25, 0.6, 0.4, 0.6])  #: [rad] std of the start pose around home


# --- scene generation ----------------------------------------------------------------------------------
@dataclass
class Aim:
    """The operator drives the link point ``point_in_link`` of ``link`` along ``direction_in_world`` at
    ``speed`` [m/s]; ``hold`` = the twist of the first instant held constant, otherwise re-aimed every period."""

    link: str
    point_in_link: np.ndarray
    direction_in_world: np.ndarray
    speed: float = FULL_SPEED
    hold: bool = False


@dataclass
class Segment:
    """From step ``start`` on: either a constant world twist ``twist`` or an :class:`Aim`."""

    start: int
    twist: np.ndarray | None = None
    aim: Aim | None = None


@dataclass
class Episode:
    """One generated episode (everything needed to run it)."""

    seed: int
    index: int
    scenario: str
    q0: np.ndarray
    obstacles: list[Obstacle]
    obstacle_kinds: list[str]
    segments: list[Segment]
    sim_seed: int
    target_sensor: str
    gap: float
    details: dict = field(default_factory=dict)


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = rotation_with_z_along(n)
    return r[:, 0], r[:, 1]


def _place(rng: np.random.Generator, kind: str, name: str, p: np.ndarray, n: np.ndarray, gap: float,
           across: np.ndarray | None = None) -> Obstacle:
    """An obstacle of ``kind`` whose nearest surface is ``gap`` [m] from point ``p`` along unit ``n``.

    ``across``: for pipes/rods, an axis direction in the face plane (random if None).
    """
    t1, t2 = _basis(n)
    phi = rng.uniform(0.0, math.pi)
    in_plane = math.cos(phi) * t1 + math.sin(phi) * t2 if across is None else across
    if kind == "sphere":
        r = rng.uniform(0.010, 0.100)
        return Obstacle.sphere(name, p + n * (gap + r), r)
    if kind == "pipe60":
        return Obstacle.cylinder(name, p + n * (gap + PIPE_RADIUS), in_plane, PIPE_RADIUS, 0.6)
    if kind in ("pipe", "rod"):
        if kind == "pipe":
            r, length = rng.uniform(0.010, 0.060), rng.uniform(0.2, 1.0)
        else:
            r, length = rng.uniform(0.004, 0.006), rng.uniform(0.3, 1.0)
            if across is None and rng.random() < 0.25:  # end-on: the rod points at the face
                return Obstacle.cylinder(name, p + n * (gap + 0.5 * length), n, r, length)
        return Obstacle.cylinder(name, p + n * (gap + r), in_plane, r, length)
    if kind == "box":
        e = rng.uniform(0.03, 0.30, size=3)
        rot = np.column_stack([in_plane, np.cross(n, in_plane), n])
        return Obstacle.box(name, p + n * (gap + 0.5 * e[2]), e, rot)
    if kind == "plate":
        w, h, th = rng.uniform(0.2, 1.0), rng.uniform(0.2, 1.0), rng.uniform(0.003, 0.020)
        rot = np.column_stack([in_plane, np.cross(n, in_plane), n])
        return Obstacle("plate", name, p + n * (gap + 0.5 * th), rot, extents=np.array([w, h, th]))
    raise AssertionError(kind)


def _neighbour(rng, skin, pos, nrm, i: int) -> int | None:
    """A sensor next to ``i`` on the same link and face (closest centre), or None."""
    same = [j for j in range(skin.count) if j != i and skin.link_names[j] == skin.link_names[i]
            and nrm[j] @ nrm[i] > 0.99]
    if not same:
        return None
    d = np.array([np.linalg.norm(pos[j] - pos[i]) for j in same])
    close = [same[k] for k in np.flatnonzero(d <= d.min() * 1.05)]
    return int(close[rng.integers(len(close))])


def _point_in_link(kin, link: str, point_in_world: np.ndarray) -> np.ndarray:
    rot, trans = kin.rotation_translation(link)
    return rot.T @ (point_in_world - trans)


def _draw(rng: np.random.Generator, robot, skin, scenario: str) -> tuple:
    """One attempt: (q0, obstacles, kinds, segments, target sensor, gap, details)."""
    spread = START_SPREAD if robot.n == START_SPREAD.size else np.full(robot.n, 0.2)
    q0 = np.clip(robot.home + rng.normal(0.0, 1.0, size=robot.n) * spread, robot.q_lower, robot.q_upper)
    kin = robot.kinematics(q0)
    pos, nrm = skin.world_poses(kin)
    i = int(rng.integers(skin.count))
    link = skin.link_names[i]
    gap = float(rng.uniform(*GAP_RANGE))
    p, n = pos[i], nrm[i]
    details: dict = {}
    obstacles: list[Obstacle] = []
    kinds: list[str] = []
    segments: list[Segment] = []

    if scenario in ("pipe60", "straight", "grazing"):
        kind = "pipe60" if scenario == "pipe60" else str(rng.choice(["sphere", "pipe", "box", "plate"]))
        obstacles.append(_place(rng, kind, "obstacle0", p, n, gap))
        kinds.append(kind)
        if scenario != "grazing":
            direction = n
            hold = scenario == "straight" and bool(rng.random() < 0.3)
        else:
            t1, t2 = _basis(n)
            phi = rng.uniform(0.0, 2.0 * math.pi)
            alpha = math.radians(rng.uniform(10.0, 45.0))
            direction = math.cos(alpha) * (math.cos(phi) * t1 + math.sin(phi) * t2) + math.sin(alpha) * n
            hold = False
            details["angle_deg"] = round(math.degrees(alpha), 2)
        details["hold"] = hold
        segments.append(Segment(0, aim=Aim(link, _point_in_link(kin, link, p), direction, FULL_SPEED, hold)))
    elif scenario in ("between", "thin_rod"):
        j = _neighbour(rng, skin, pos, nrm, i)
        between = scenario == "between" or (j is not None and rng.random() < 0.5)
        if between and j is not None:
            mid = 0.5 * (pos[i] + pos[j])
            n = nrm[i] + nrm[j]
            n /= np.linalg.norm(n)
            line = pos[j] - pos[i]
            line -= n * (line @ n)
            line /= np.linalg.norm(line)
            across = np.cross(n, line)  # a pipe/rod runs in the gap between the two sensors
            p = mid
            details["between"] = [skin.names[i], skin.names[j]]
        else:
            across = None
        kind = "rod" if scenario == "thin_rod" else str(rng.choice(["sphere", "pipe", "rod", "box"]))
        obstacles.append(_place(rng, kind, "obstacle0", p, n, gap, across=across))
        kinds.append(kind)
        segments.append(Segment(0, aim=Aim(link, _point_in_link(kin, link, p), n, FULL_SPEED, False)))
    else:  # random
        count = int(rng.integers(1, 4))
        anchors = []
        for k in range(count):
            s = i if k == 0 else int(rng.integers(skin.count))
            kind = str(rng.choice(OBSTACLE_KINDS))
            g = gap if k == 0 else float(rng.uniform(*GAP_RANGE))
            obstacles.append(_place(rng, kind, f"obstacle{k}", pos[s], nrm[s], g))
            kinds.append(kind)
            anchors.append(s)
        step = 0
        while step < EPISODE_STEPS:
            if rng.random() < 0.4:
                s = anchors[int(rng.integers(len(anchors)))]
                l = skin.link_names[s]
                segments.append(Segment(step, aim=Aim(l, skin.position_in_link[s].copy(),
                                                      nrm[s], float(rng.uniform(0.1, FULL_SPEED)), False)))
            else:
                v = rng.normal(size=3)
                w = rng.normal(size=3)
                tw = np.r_[v / np.linalg.norm(v) * rng.uniform(0.0, FULL_SPEED),
                           w / np.linalg.norm(w) * rng.uniform(0.0, 0.5)]
                segments.append(Segment(step, twist=tw))
            step += int(rng.integers(30, 101))
    return q0, obstacles, kinds, segments, skin.names[i], gap, details


def generate_episode(seed: int, index: int, robot, skin, clearance_model,
                     scenarios: tuple[str, ...] | None = None) -> Episode:
    """The scene, start pose and operator of episode ``(seed, index)`` (deterministic).

    Uses ``robot`` for the start pose placements and ``clearance_model`` (obstacles are set on it) to reject
    scenes that start within :data:`START_CLEARANCE` of any link. ``scenarios``: draw the operator from this
    subset of :data:`SCENARIOS` only (their weights renormalised); None = all, with :data:`SCENARIO_WEIGHTS`.
    """
    rng = np.random.default_rng([int(seed), int(index)])
    if scenarios is None:
        scenario = str(rng.choice(SCENARIOS, p=SCENARIO_WEIGHTS))
    else:
        w = np.array([SCENARIO_WEIGHTS[SCENARIOS.index(x)] for x in scenarios])
        scenario = str(rng.choice(list(scenarios), p=w / w.sum()))
    sim_seed = int(rng.integers(2**31))
    for attempt in range(50):
        q0, obstacles, kinds, segments, target, gap, details = _draw(rng, robot, skin, scenario)
        clearance_model.set_obstacles(obstacles)
        if clearance_model.compute(q0).minimum() >= START_CLEARANCE:
            details["attempts"] = attempt + 1
            return Episode(int(seed), int(index), scenario, q0, obstacles, kinds, segments, sim_seed, target,
                           gap, details)
    raise RuntimeError(f"episode ({seed}, {index}): no collision-free scene in 50 attempts")  # not expected


# --- the operator ------------------------------------------------------------------------------------
def _point_jacobian_world(kin, link: str, point_in_link: np.ndarray) -> np.ndarray:
    """``(3, n)``: world velocity of a point fixed on ``link`` per unit q̇ at the kinematic state ``kin``."""
    jac = kin.link_jacobian_local(link)
    p = point_in_link
    skew = np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
    rot, _ = kin.rotation_translation(link)
    return rot @ (jac[:3] - skew @ jac[3:])


def _aim_twist(kin, aim: Aim) -> np.ndarray:
    """The world twist whose joint motion (Eq. 4) moves the aimed point along its direction at its speed."""
    jp = _point_jacobian_world(kin, aim.link, aim.point_in_link)
    qd = pinv(jp, rcond=1e-6) @ (aim.direction_in_world * aim.speed)  # np.linalg.pinv's arithmetic, bit for bit
    return kin.ee_jacobian("world") @ qd


class Operator:
    """Plays an episode's segments: ``twist(step, kin)`` (world frame) at the arm's kinematic state ``kin``
    (read only: the simulation's own :meth:`Simulation.kinematics`)."""

    def __init__(self, segments: list[Segment]):
        self.segments = segments
        self._current = -1
        self._held: np.ndarray | None = None

    def twist(self, step: int, kin) -> np.ndarray:
        k = self._current
        while k + 1 < len(self.segments) and self.segments[k + 1].start <= step:
            k += 1
        if k != self._current:
            self._current = k
            self._held = None
        seg = self.segments[k]
        if seg.aim is None:
            return seg.twist
        if seg.aim.hold and self._held is not None:
            return self._held
        tw = _aim_twist(kin, seg.aim)
        if seg.aim.hold:
            self._held = tw
        return tw


# --- running --------------------------------------------------------------------------------------------
SENSORS = ("whap", "ideal")  #: the fringing-field model, or the ideal range sensor (the oracle)


#: SimConfig fields a campaign (or a sweep's grid) may set: name -> what it is
CONFIG_FIELDS = {"d_min": "stop distance [m]", "d_max": "slowdown start distance [m]",
                 "noise_rms": "sensor noise [V]", "dt": "control and sensor period [s]",
                 "command_delay": "command delay [s]"}


def check_overrides(overrides: dict | None, source=None) -> dict:
    """``overrides`` (SimConfig fields of :data:`CONFIG_FIELDS` -> numbers) checked, as a plain dict of floats."""
    out = {}
    for k, v in (overrides or {}).items():
        if k not in CONFIG_FIELDS:
            raise ConfigError(source, k, "not a campaign parameter", " | ".join(CONFIG_FIELDS))
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(source, k, f"got {v!r}", f"a number: {CONFIG_FIELDS[k]}")
        out[k] = float(v)
    cfg = SimConfig(**out)
    cfg.validate(source)
    return out


def episode_steps(dt: float) -> int:
    """Periods of one episode: :data:`EPISODE_STEPS` at the default 10 ms, the same 3 s at another ``dt`` [s]."""
    return max(1, int(round(EPISODE_STEPS * 0.01 / dt)))


def make_simulation(strategy: str = "whap", skin: str | Path | None = None, sensor: str = "whap",
                    calibration: str = "on_axis", overrides: dict | None = None,
                    estimate: str = "single") -> Simulation:
    """The campaign's simulation: the default PUMA 560, 10 ms period, 3 mV sensor noise.

    Args:
        skin: a skin TOML file (default: the paper's 49-sensor skin).
        sensor: ``"whap"`` — the fringing-field model (:mod:`whap_console.core.sensor_physics`); ``"ideal"`` — the
            exact per-sensor distance (:mod:`whap_console.core.ideal_sensor`), which leaves only the filter and the
            skin's layout to fail.
        calibration: ``"on_axis"`` (the paper's) or ``"coverage"`` (see :class:`SimConfig`).
        overrides: other :class:`SimConfig` fields (:data:`CONFIG_FIELDS`: ``d_min``, ``d_max``, ``noise_rms``,
            ``dt``, ``command_delay``), e.g. a sweep's grid point.
        estimate: ``"single"`` (the paper's) or ``"fusion"`` (see :class:`SimConfig`).
    """
    if sensor not in SENSORS:
        raise ConfigError(None, "--sensor", f"unknown sensor model '{sensor}'", " | ".join(SENSORS))
    config = SimConfig(strategy=strategy, calibration=calibration, estimate=estimate, **check_overrides(overrides))
    if skin is not None:
        config.skin = str(skin)
    physics = None
    if sensor == "ideal":
        from whap_console.core.ideal_sensor import IdealRangeSensor
        from whap_console.core.sensor_physics import SensorPhysicsParams

        physics = IdealRangeSensor(SensorPhysicsParams(noise_rms=config.noise_rms))
    return Simulation(config, obstacles=[], physics=physics)


def _r(x: float) -> float:
    """Rounded to 1 µm / 1e-6 for the report; ``+ 0.0`` drops the sign of a zero, so a value within 5e-7 of 0 reads
    the same whichever side of zero its last bits fell (the report is compared byte for byte)."""
    return float(x) if not math.isfinite(x) else round(float(x), 6) + 0.0


def run_episode(sim: Simulation, episode: Episode, strategy: str, steps: int = EPISODE_STEPS) -> dict:
    """Run ``episode`` with ``strategy`` on ``sim`` (reset first) and return its JSON-ready result."""
    sim.set_strategy(strategy)
    sim.set_obstacles(episode.obstacles)
    sim.reset(episode.q0, seed=episode.sim_seed)
    links = sim.clearance_model.links
    sensed_links = set(sim.skin.links)
    sensed = np.array([l in sensed_links for l in links])
    operator = Operator(episode.segments)
    min_by_link = np.full(len(links), np.inf)
    contact = None
    k = 0
    for k in range(steps):
        snap = sim.step(operator.twist(k, sim.kinematics()))
        clr = snap.clearance_by_link
        np.minimum(min_by_link, clr, out=min_by_link)
        if clr.min() <= 0.0:
            hit = [links[j] for j in np.flatnonzero(clr <= 0.0)]
            contact = {"step": snap.step, "links": hit, "sensed": bool(any(l in sensed_links for l in hit)),
                       "unsensed": bool(any(l not in sensed_links for l in hit))}
            contact.update(_contact_location(sim, snap))
            if snap.contact is not None:  # the simulation's protective stop (latched link and obstacle)
                contact["stop"] = {"link": snap.contact.link, "obstacle": snap.contact.obstacle}
            break
    return {
        "seed": episode.seed, "index": episode.index, "strategy": strategy, "scenario": episode.scenario,
        "obstacles": list(episode.obstacle_kinds), "target_sensor": episode.target_sensor,
        "gap": _r(episode.gap), "details": episode.details, "steps": k + 1,
        "contact": contact,
        "min_clearance_sensed": _r(min_by_link[sensed].min()),
        "min_clearance_unsensed": _r(min_by_link[~sensed].min()),
        "min_clearance_by_link": {l: _r(v) for l, v in zip(links, min_by_link, strict=False)},
    }


def _contact_location(sim: Simulation, snap) -> dict:
    """Where on the arm the contact is: the nearest sensor to the contact point, the point's offset along that
    sensor's normal and across it [m], and whether it lies on a face that carries sensors."""
    if snap.closest_points is None:
        return {}
    point = snap.closest_points[0]
    pos, nrm = sim.skin.world_poses(sim.robot.kinematics(snap.q))
    rel = point - pos
    along = np.einsum("ij,ij->i", rel, nrm)
    lateral = np.linalg.norm(rel - along[:, None] * nrm, axis=1)
    on_face = np.abs(along) <= FACE_TOLERANCE
    j = int(np.argmin(np.where(on_face, lateral, np.inf))) if on_face.any() \
        else int(np.argmin(np.linalg.norm(rel, axis=1)))
    return {"on_sensed_face": bool(on_face.any()), "nearest_sensor": sim.skin.names[j],
            "lateral_to_sensor": _r(float(lateral[j])), "normal_offset": _r(float(along[j]))}


def _run_all(sim: Simulation, seed: int, index: int, strategies: tuple[str, ...],
             scenarios: tuple[str, ...] | None = None) -> list[dict]:
    episode = generate_episode(seed, index, sim.robot, sim.skin, sim.clearance_model, scenarios)
    steps = episode_steps(sim.config.dt)
    return [run_episode(sim, episode, s, steps) for s in strategies]


@dataclass
class StressJob:
    """One stress campaign as a :mod:`~whap_console.tools.campaign` job: a unit is an episode range
    ``(start, stop)``; its records are :func:`run_episode` results (one per episode and strategy, in order).
    The simulation is built in the worker (:meth:`setup`) and never pickled."""

    seed: int
    strategies: tuple[str, ...]
    skin: str | None = None
    sensor: str = "whap"
    calibration: str = "on_axis"
    overrides: dict = field(default_factory=dict)
    scenarios: tuple[str, ...] | None = None
    estimate: str = "single"
    sim: Simulation | None = field(default=None, repr=False, compare=False)

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "sim"} | {"sim": None}

    def setup(self) -> None:
        self.sim = make_simulation(skin=self.skin, sensor=self.sensor, calibration=self.calibration,
                                   overrides=self.overrides, estimate=self.estimate)

    def run(self, unit: tuple[int, int]) -> list[dict]:
        if self.sim is None:
            self.setup()
        out: list[dict] = []
        for index in range(*unit):
            out += _run_all(self.sim, self.seed, index, self.strategies, self.scenarios)
        return out

    def identity(self) -> dict:
        """What defines the campaign's results (a resume must match it)."""
        return {"seed": self.seed, "strategies": list(self.strategies), "skin": self.skin, "sensor": self.sensor,
                "calibration": self.calibration, "overrides": dict(sorted(self.overrides.items())),
                "scenarios": None if self.scenarios is None else list(self.scenarios), "estimate": self.estimate}


def replay_episode(seed: int, index: int, strategy: str = "whap", sim: Simulation | None = None,
                   skin: str | Path | None = None, sensor: str = "whap", calibration: str = "on_axis",
                   overrides: dict | None = None, scenarios: tuple[str, ...] | None = None,
                   estimate: str = "single") -> dict:
    """Re-run episode ``(seed, index)`` with ``strategy``: the same result as in the campaign, bit for bit
    (pass the campaign's ``skin``, ``sensor``, ``calibration``, ``overrides`` and ``scenarios``)."""
    sim = sim or make_simulation(strategy, skin=skin, sensor=sensor, calibration=calibration, overrides=overrides,
                                 estimate=estimate)
    episode = generate_episode(seed, index, sim.robot, sim.skin, sim.clearance_model, scenarios)
    return run_episode(sim, episode, strategy, episode_steps(sim.config.dt))


# --- the report -------------------------------------------------------------------------------------------
def _min(values) -> float:
    values = list(values)
    return min(values) if values else math.inf


def summarise(results: list[dict], strategies: tuple[str, ...]) -> dict:
    """Per-strategy aggregates of episode results (order-independent)."""
    out = {}
    for s in strategies:
        rs = sorted((r for r in results if r["strategy"] == s), key=lambda r: r["index"])
        contacts = [r for r in rs if r["contact"] is not None]
        sensed = [r for r in contacts if r["contact"]["sensed"]]
        unsensed = [r for r in contacts if r["contact"]["unsensed"] and not r["contact"]["sensed"]]
        by_scenario = {}
        for sc in SCENARIOS:
            sub = [r for r in rs if r["scenario"] == sc]
            if not sub:
                continue
            by_scenario[sc] = {
                "episodes": len(sub),
                "sensed_contacts": sum(1 for r in sub if r["contact"] and r["contact"]["sensed"]),
                "unsensed_contacts": sum(1 for r in sub if r["contact"] and r["contact"]["unsensed"]
                                         and not r["contact"]["sensed"]),
                "min_clearance_sensed": _r(_min(r["min_clearance_sensed"] for r in sub)),
            }
        by_kind = {}
        for kind in OBSTACLE_KINDS:
            sub = [r for r in rs if kind in r["obstacles"]]
            if sub:
                by_kind[kind] = {"episodes": len(sub),
                                 "sensed_contacts": sum(1 for r in sub if r["contact"] and r["contact"]["sensed"])}
        where = {"over_a_sensor": 0, "between_sensors": 0, "beyond_the_sensor_grid": 0, "off_the_sensed_faces": 0}
        for r in sensed:
            c = r["contact"]
            if not c.get("on_sensed_face"):
                where["off_the_sensed_faces"] += 1
            elif c["lateral_to_sensor"] <= SENSOR_RADIUS:
                where["over_a_sensor"] += 1
            elif c["lateral_to_sensor"] <= BETWEEN_RADIUS:
                where["between_sensors"] += 1
            else:
                where["beyond_the_sensor_grid"] += 1
        by_link: dict[str, int] = {}
        for r in contacts:
            for l in r["contact"]["links"]:
                by_link[l] = by_link.get(l, 0) + 1
        msens = sorted(r["min_clearance_sensed"] for r in rs)
        out[s] = {
            "episodes": len(rs),
            "sensed_contacts": len(sensed),
            "sensed_face_contacts": len(sensed) - where["off_the_sensed_faces"],
            "unsensed_contacts": len(unsensed),
            "contact_links": dict(sorted(by_link.items())),
            "sensed_contact_location": where,
            "min_clearance": _r(_min(min(r["min_clearance_sensed"], r["min_clearance_unsensed"]) for r in rs)),
            "min_clearance_sensed": _r(_min(msens)),
            "min_clearance_unsensed": _r(_min(r["min_clearance_unsensed"] for r in rs)),
            "median_min_clearance_sensed": _r(float(np.median(msens))) if msens else math.inf,
            "by_scenario": by_scenario,
            "by_obstacle_kind": by_kind,
            "contacts": [{"seed": r["seed"], "index": r["index"], "scenario": r["scenario"],
                          "obstacles": r["obstacles"], "links": r["contact"]["links"],
                          "sensed": r["contact"]["sensed"], "step": r["contact"]["step"],
                          "target_sensor": r["target_sensor"], "gap": r["gap"],
                          "on_sensed_face": r["contact"].get("on_sensed_face"),
                          "nearest_sensor": r["contact"].get("nearest_sensor"),
                          "lateral_to_sensor": r["contact"].get("lateral_to_sensor")} for r in contacts],
        }
    return out


def _markdown(report: dict) -> str:
    lines = ["# WHAP stress campaign", "",
             f"{report['episodes']} episodes × {len(report['strategies'])} strategies, seed {report['seed']}. "
             f"Episode: ≤ {report['episode_steps']} "
             f"periods of {report['dt'] * 1000:.0f} ms, sensor noise {report['noise_rms'] * 1000:.0f} mV rms, "
             f"d_min = {report['d_min'] * 1000:.0f} mm, d_max = {report['d_max'] * 1000:.0f} mm. "
             "A contact is a ground-truth clearance ≤ 0 (coal, collision geometry); the episode ends there.",
             "", f"Skin: `{report.get('skin')}` ({report.get('sensors')} sensors); sensor model: "
             f"{report.get('sensor_model', 'whap')}"
             + (" — the ideal range sensor (exact distance from each sensor centre; an oracle that leaves only the "
                "filter and the skin layout to fail)" if report.get("sensor_model") == "ideal" else
                " — the fringing-field model") + "; calibration: "
             + ("coverage-aware (each sensor's stop moved out to cover its cell of the face)"
                if report.get("calibration") == "coverage" else "on the sensor axis (the paper's, §5)") + ".",
             "", f"Sensed links: {', '.join(report['sensed_links'])}. Unsensed links (no sensors, as in the paper): "
             f"{', '.join(report['unsensed_links'])}.", "",
             "| strategy | episodes | contacts on sensed faces (the target: 0) | contacts on sensed links | "
             "contacts on unsensed links only | "
             "min clearance sensed [mm] | median min clearance sensed [mm] | min clearance unsensed [mm] |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for s, v in report["strategies"].items():
        lines.append(f"| {s} | {v['episodes']} | {v['sensed_face_contacts']} | {v['sensed_contacts']} | "
                     f"{v['unsensed_contacts']} | "
                     f"{v['min_clearance_sensed'] * 1000:.1f} | {v['median_min_clearance_sensed'] * 1000:.1f} | "
                     f"{v['min_clearance_unsensed'] * 1000:.1f} |")
    lines += ["", "## Where the contacts on sensed links are", "",
              "Contact point on the link relative to the nearest sensor of a face that carries sensors (the point "
              f"within {FACE_TOLERANCE * 1000:.0f} mm of that sensor's plane): over the sensor's own electrodes "
              f"(≤ {SENSOR_RADIUS * 1000:.0f} mm from its centre), between sensors (≤ {BETWEEN_RADIUS * 1000:.0f} mm), "
              "beyond the sensor grid (face ends and margins); or off the sensed faces (edges, unsensed sides).", "",
              "| strategy | over a sensor | between sensors | beyond the grid | off the sensed faces |",
              "|---|---:|---:|---:|---:|"]
    for s, v in report["strategies"].items():
        w = v["sensed_contact_location"]
        lines.append(f"| {s} | {w['over_a_sensor']} | {w['between_sensors']} | {w['beyond_the_sensor_grid']} | "
                     f"{w['off_the_sensed_faces']} |")
    lines += ["", "## By scenario (sensed contacts / unsensed-only contacts / episodes)", "",
              "| strategy | " + " | ".join(SCENARIOS) + " |", "|---|" + "---:|" * len(SCENARIOS)]
    for s, v in report["strategies"].items():
        cells = []
        for sc in SCENARIOS:
            b = v["by_scenario"].get(sc)
            cells.append(f"{b['sensed_contacts']} / {b['unsensed_contacts']} / {b['episodes']}" if b else "–")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines += ["", "## Sensed contacts by obstacle kind (contacts / episodes with that kind)", "",
              "| strategy | " + " | ".join(OBSTACLE_KINDS) + " |", "|---|" + "---:|" * len(OBSTACLE_KINDS)]
    for s, v in report["strategies"].items():
        cells = []
        for k in OBSTACLE_KINDS:
            b = v["by_obstacle_kind"].get(k)
            cells.append(f"{b['sensed_contacts']} / {b['episodes']}" if b else "–")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines += ["", "## Notes", "",
              "* *Sensed links* carry sensors somewhere; a contact on a sensed link can still be on a part of it "
              "without sensors (its edges, the unsensed sides): the location table above tells which.",
              "* The wrist (link4–link6) and link1 carry no sensors, as in the paper: contacts there are coverage "
              "holes of the skin, not failures of the filter.",
              "* Every contact below replays bit for bit from its (seed, index) with the same code.", ""]
    options = ""
    if report.get("skin") and Path(report["skin"]).name != "puma560_skin.toml":
        options += f", skin={str(report['skin'])!r}"
    if report.get("sensor_model", "whap") != "whap":
        options += f", sensor={report['sensor_model']!r}"
    if report.get("calibration", "on_axis") != "on_axis":
        options += f", calibration={report['calibration']!r}"
    if report.get("estimate", "single") != "single":
        options += f", estimate={report['estimate']!r}"
    defaults = SimConfig()
    changed = {k: report[k] for k in CONFIG_FIELDS if k in report and report[k] != getattr(defaults, k)}
    if changed:
        options += f", overrides={changed!r}"
    if report.get("scenarios") and tuple(report["scenarios"]) != SCENARIOS:
        options += f", scenarios={tuple(report['scenarios'])!r}"
    lines += ["## Contacts", "",
              "Replay one with `python -c \"from whap_console.tools.stress import replay_episode; "
              f"print(replay_episode(SEED, INDEX, 'STRATEGY'{options}))\"`.", ""]
    for s, v in report["strategies"].items():
        lines.append(f"### {s}: {len(v['contacts'])} contact(s)")
        lines.append("")
        if v["contacts"]:
            lines += ["| seed | index | scenario | obstacles | links | sensed | step | target sensor | gap [mm] | "
                      "nearest sensor to the contact | lateral [mm] |",
                      "|---:|---:|---|---|---|---|---:|---|---:|---|---:|"]
            shown = v["contacts"][:200]
            for c in shown:
                lines.append(f"| {c['seed']} | {c['index']} | {c['scenario']} | {', '.join(c['obstacles'])} | "
                             f"{', '.join(c['links'])} | {'yes' if c['sensed'] else 'no'} | {c['step']} | "
                             f"{c['target_sensor']} | {c['gap'] * 1000:.0f} | "
                             f"{c['nearest_sensor'] if c['on_sensed_face'] else '(not on a sensed face)'} | "
                             f"{c['lateral_to_sensor'] * 1000 if c['on_sensed_face'] else float('nan'):.0f} |")
            if len(v["contacts"]) > len(shown):
                lines.append(f"| … {len(v['contacts']) - len(shown)} more in stress.json | | | | | | | | | | |")
        lines.append("")
    return "\n".join(lines) + "\n"


DEFAULT_BATCH = 10  #: episodes per work unit (≈ 1–2 s of compute: the overhead per unit is a few ms)


def _write(out_dir: Path, report: dict) -> None:
    out_dir = output_directory(out_dir)
    for name, text in (("stress.json", json.dumps(report, indent=1, allow_nan=True) + "\n"),
                       ("stress.md", _markdown(report))):
        tmp = out_dir / (name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, out_dir / name)


def check_arguments(episodes, strategies, workers=None, batch_size=None, scenarios=None) -> tuple:
    """``(strategies, scenarios)`` cleaned; :class:`ConfigError` naming the option for a bad value."""
    def positive(name, v):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0):
            raise ConfigError(None, name, f"got {v!r}", "a positive integer")

    if episodes is None:
        raise ConfigError(None, "--episodes", "missing", "a positive integer")
    positive("--episodes", episodes)
    positive("--workers", workers)
    positive("--batch-size", batch_size)
    strategies = tuple(s.strip() for s in strategies if s.strip())
    known = strategy_names()
    for s in strategies:
        if s not in known:
            raise ConfigError(None, "--strategies", f"unknown strategy '{s}'", " | ".join(known))
    if not strategies:
        raise ConfigError(None, "--strategies", "empty", " | ".join(known))
    if scenarios is not None:
        scenarios = tuple(x.strip() for x in scenarios if x.strip())
        for x in scenarios:
            if x not in SCENARIOS:
                raise ConfigError(None, "scenario", f"unknown stress scenario '{x}'", " | ".join(SCENARIOS))
        if not scenarios:
            raise ConfigError(None, "scenario", "empty", " | ".join(SCENARIOS))
    return strategies, scenarios


def campaign_base(job: StressJob, episodes: int, batch_size: int, probe: Simulation) -> dict:
    """The report's header: what was measured (nothing about how or where it ran)."""
    return {"seed": int(job.seed), "episodes": int(episodes), "batch_size": int(batch_size),
            "episode_steps": episode_steps(probe.config.dt),
            "skin": probe.skin.source, "sensors": probe.skin.count, "sensor_model": job.sensor,
            "calibration": job.calibration, "estimate": job.estimate,
            "dt": probe.config.dt, "command_delay": probe.config.command_delay,
            "noise_rms": probe.config.noise_rms, "d_min": probe.config.d_min,
            "d_max": probe.config.d_max, "sensed_links": list(probe.skin.links),
            "unsensed_links": [l for l in probe.clearance_model.links if l not in probe.skin.links],
            "scenarios": ({x: SCENARIO_WEIGHTS[SCENARIOS.index(x)] for x in job.scenarios} if job.scenarios
                          else dict(zip(SCENARIOS, SCENARIO_WEIGHTS, strict=False)))}


def run_stress(episodes: int, out_dir, workers: int | None = None, strategies=("whap",), seed: int = 0,
               progress: Callable[[str], None] | None = print, skin: str | Path | None = None,
               sensor: str = "whap", calibration: str = "on_axis", backend: str = "local",
               ray_address: str | None = None, resume: bool = False, batch_size: int | None = None,
               overrides: dict | None = None, scenarios: tuple[str, ...] | None = None,
               estimate: str = "single") -> dict:
    """Run the campaign and write ``out_dir/stress.json``, ``stress.md``, ``episodes.parquet`` and ``run.json``;
    returns the report.

    Args:
        episodes: number of episodes (each run once per strategy).
        out_dir: output directory (created).
        workers: processes or Ray actors (default: every local core / every CPU of the Ray cluster; 1 with the
            local backend runs in this process).
        strategies: registry names.
        seed: campaign seed; episode ``i`` is determined by ``(seed, i)``.
        skin: skin TOML file (default: the paper's 49 sensors); sensor: ``"whap"`` | ``"ideal"``
            (see :func:`make_simulation`); calibration: ``"on_axis"`` | ``"coverage"``.
        backend: ``"local"`` | ``"ray"``; ray_address: see :class:`~whap_console.tools.campaign.Backend`.
        resume: keep the episode batches already in ``out_dir/parts`` from an interrupted run with the same
            arguments and compute only the others.
        batch_size: episodes per work unit (default :data:`DEFAULT_BATCH`).
        overrides: SimConfig fields (:data:`CONFIG_FIELDS`); scenarios: a subset of :data:`SCENARIOS`.
        progress: called with the summary lines; not None also shows the progress bar (None: silent).

    ``stress.json`` / ``stress.md`` / ``episodes.parquet`` depend only on the arguments that define the
    campaign, never on the backend, the workers or a resume; how it ran (backend, workers, times, overhead)
    is in ``run.json``.
    """
    from whap_console.tools.campaign import Backend, BatchStore, batches, run_units, write_parquet

    strategies, scenarios = check_arguments(episodes, strategies, workers, batch_size, scenarios)
    where = Backend(backend, None if workers is None else int(workers), ray_address).check()
    batch_size = int(batch_size or DEFAULT_BATCH)
    out_dir = output_directory(out_dir)
    say = progress or (lambda _msg: None)
    skin = None if skin is None else str(skin)
    job = StressJob(int(seed), strategies, skin, sensor, calibration, check_overrides(overrides), scenarios,
                    estimate)
    probe = make_simulation(skin=skin, sensor=sensor, calibration=calibration, overrides=job.overrides,
                            estimate=estimate)
    base = campaign_base(job, int(episodes), batch_size, probe)
    units = batches(int(episodes), batch_size)
    store = BatchStore(out_dir / "parts", dict(job.identity(), episodes=int(episodes), batch_size=batch_size),
                       resume=resume)
    groups, stats = run_units(job, units, where, store, sizes=[b - a for a, b in units], label="stress",
                              progress=progress is not None)
    results = [r for g in groups for r in g]
    rep = dict(base, strategies=summarise(results, strategies))
    _write(out_dir, rep)
    write_parquet(groups, out_dir / "episodes.parquet")
    run = stats.as_dict()
    run["resumed"] = bool(resume)
    (out_dir / "run.json").write_text(json.dumps(run, indent=1) + "\n")
    for s, v in rep["strategies"].items():
        say(f"stress: {s}: {v['episodes']} episodes, {v['sensed_face_contacts']} contacts on sensed faces, "
            f"{v['sensed_contacts']} on sensed links, "
            f"{v['unsensed_contacts']} on unsensed links only, min clearance sensed "
            f"{v['min_clearance_sensed'] * 1000:.1f} mm")
    oh = stats.overhead_fraction
    say(f"stress: {stats.units_computed} batch(es) computed, {stats.units_resumed} resumed; {stats.backend} ×"
        f"{stats.workers}, {stats.wall_s:.1f} s wall, {stats.compute_s:.1f} s compute"
        + (f", overhead {oh * 100:.1f} %" if oh is not None else ""))
    say(f"stress: wrote {out_dir / 'stress.json'}, {out_dir / 'stress.md'}, {out_dir / 'episodes.parquet'}")
    return rep
