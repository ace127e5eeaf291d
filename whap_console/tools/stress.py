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

Operators (``--operator``): the list above is the ``adversarial`` operator (the Python API's default, kept
bit for bit for comparison: an aimed link point at 0.5 m/s through the point Jacobian's pseudo-inverse, which
can ask the tool for far more than a console user can). The command's default is ``console`` (beyond the
paper): the console's own input space — tool or world twists within ``v_max`` / ``ω_max``
(:data:`~whap_console.core.constants.CONSOLE_V_MAX` 0.25 m/s, :data:`~whap_console.core.constants.CONSOLE_W_MAX`
0.5 rad/s at full slider deflection) — in four kinds (:data:`CONSOLE_KINDS`): ``straight`` and ``grazing``
(the sliders that move a face point at / obliquely toward the obstacle, held or re-aimed), ``random`` (a smooth
random walk of the sliders) and ``held`` (one slider at full deflection, issue 12's hold matrix as a campaign
operator); one obstacle per episode (:data:`CONSOLE_OBSTACLES`), tagged *in* or *outside* the detection
envelope (:func:`obstacle_class`); episodes of :data:`CONSOLE_EPISODE_SECONDS` that end at a contact or once
the arm rests under a constant command; every contact carries its impact speed along the contact normal and
its cause (:func:`_impact`), and the report splits contacts and impact speeds by class.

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

Replayed cases (``cases=`` / ``--cases``): beside the random episodes a campaign can replay a fixed list of held
commands from the ``compare --family hold`` matrix — :data:`HOLD_CASES`, issue 12's remaining sensing contacts
(``"hold"``), or the sensed-link contacts of a ``hold.json`` — once per strategy with the campaign's distance
estimate (:func:`run_cases`); they go to the report's ``cases`` block and their own section of ``stress.md``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from whap_console.core.constants import (
    CONSOLE_V_MAX,
    CONSOLE_W_MAX,
    ENVELOPE_MIN_SIZE,
    ENVELOPE_PIPE_DIAMETER,
    PIPE_RADIUS,
)
from whap_console.core.errors import ConfigError
from whap_console.core.fast_kernels import aim_twist, pinv
from whap_console.core.obstacles import Obstacle, rotation_with_z_along
from whap_console.core.paths import output_directory
from whap_console.core.strategies.registry import strategy_names
from whap_console.sim.simulation import SimConfig, SimState, Simulation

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
    operator: str = "adversarial"  #: ``"adversarial"`` (``segments``) or ``"console"`` (``drive``)
    drive: ConsoleDrive | None = None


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


def _draw_start(rng: np.random.Generator, robot, skin) -> tuple:
    """The draws every episode kind starts with, in this order: the start pose ``q0`` (home + N(0, 1)·spread,
    clipped to the limits), the target sensor ``i`` and the gap [m]; returns ``(q0, kin, pos, nrm, i, link, gap)``
    with the skin's world poses at ``q0``."""
    spread = START_SPREAD if robot.n == START_SPREAD.size else np.full(robot.n, 0.2)
    q0 = np.clip(robot.home + rng.normal(0.0, 1.0, size=robot.n) * spread, robot.q_lower, robot.q_upper)
    kin = robot.kinematics(q0)
    pos, nrm = skin.world_poses(kin)
    i = int(rng.integers(skin.count))
    return q0, kin, pos, nrm, i, skin.link_names[i], float(rng.uniform(*GAP_RANGE))


def _draw(rng: np.random.Generator, robot, skin, scenario: str) -> tuple:
    """One attempt: (q0, obstacles, kinds, segments, target sensor, gap, details)."""
    q0, kin, pos, nrm, i, link, gap = _draw_start(rng, robot, skin)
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
                     scenarios: tuple[str, ...] | None = None, operator: str = "adversarial") -> Episode:
    """The scene, start pose and operator of episode ``(seed, index)`` (deterministic).

    Uses ``robot`` for the start pose placements and ``clearance_model`` (obstacles are set on it) to reject
    scenes that start within :data:`START_CLEARANCE` of any link. ``operator``: ``"adversarial"`` (aimed link
    points, :data:`SCENARIOS`) or ``"console"`` (the console's input space, :data:`CONSOLE_KINDS`).
    ``scenarios``: draw the operator from this subset of the operator's kinds only (their weights
    renormalised); None = all, with :data:`SCENARIO_WEIGHTS` / :data:`CONSOLE_KIND_WEIGHTS`.
    """
    if operator == "console":
        return _generate_console(seed, index, robot, skin, clearance_model, scenarios)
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


def _generate_console(seed: int, index: int, robot, skin, clearance_model, scenarios) -> Episode:
    """:func:`generate_episode` for the console operator (its own random stream: ``default_rng([seed, index,
    1])``, so console and adversarial campaigns of one seed are independent draws)."""
    rng = np.random.default_rng([int(seed), int(index), 1])
    kinds = scenarios or CONSOLE_KINDS
    w = np.array([CONSOLE_KIND_WEIGHTS[CONSOLE_KINDS.index(x)] for x in kinds])
    kind = str(rng.choice(list(kinds), p=w / w.sum()))
    sim_seed = int(rng.integers(2**31))
    for attempt in range(50):
        q0, obstacles, okinds, drive, target, gap, details = _draw_console(rng, robot, skin, kind)
        if drive.walk is not None and drive.walk.shape[0] < episode_steps(0.01, "console"):
            raise AssertionError("the random walk is shorter than the episode")
        clearance_model.set_obstacles(obstacles)
        if clearance_model.compute(q0).minimum() >= START_CLEARANCE:
            details["attempts"] = attempt + 1
            return Episode(int(seed), int(index), kind, q0, obstacles, okinds, [], sim_seed, target, gap, details,
                           operator="console", drive=drive)
    raise RuntimeError(f"episode ({seed}, {index}): no collision-free scene in 50 attempts")  # not expected


# --- the operator ------------------------------------------------------------------------------------
def _skew(p: np.ndarray) -> np.ndarray:
    """``(3, 3)`` the cross-product matrix of ``p`` (``[p]× v = p × v``)."""
    return np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])


def _point_jacobian_world(kin, link: str, point_in_link: np.ndarray, skew: np.ndarray | None = None) -> np.ndarray:
    """``(3, n)``: world velocity of a point fixed on ``link`` per unit q̇ at the kinematic state ``kin``
    (``skew``: ``_skew(point_in_link)`` if the caller keeps it)."""
    jac = kin.link_jacobian_local(link)
    if skew is None:
        skew = _skew(point_in_link)
    rot, _ = kin.rotation_translation(link)
    return rot @ (jac[:3] - skew @ jac[3:])


def _aim_twist(kin, aim: Aim, skew: np.ndarray | None = None) -> np.ndarray:
    """The world twist whose joint motion (Eq. 4) moves the aimed point along its direction at its speed: one
    compiled call (:func:`whap_console.core.fast_kernels.aim_twist`, bit for bit the lines below, which run where
    it does not apply)."""
    if skew is None:
        skew = _skew(aim.point_in_link)
    rot, _ = kin.rotation_translation(aim.link)
    tw = aim_twist(kin.link_jacobian_local(aim.link), rot, skew, aim.direction_in_world, aim.speed,
                   kin.ee_jacobian("world"), 1e-6)
    if tw is not None:
        return tw
    return _aim_twist_reference(kin, aim, skew)


def _aim_twist_reference(kin, aim: Aim, skew: np.ndarray | None = None) -> np.ndarray:
    """:func:`_aim_twist` in numpy (the readable reference)."""
    jp = _point_jacobian_world(kin, aim.link, aim.point_in_link, skew)
    qd = pinv(jp, rcond=1e-6) @ (aim.direction_in_world * aim.speed)  # np.linalg.pinv's arithmetic, bit for bit
    return kin.ee_jacobian("world") @ qd


class Operator:
    """Plays an episode's segments: ``twist(step, kin)`` (world frame) at the arm's kinematic state ``kin``
    (read only: the simulation's own :meth:`Simulation.kinematics`)."""

    def __init__(self, segments: list[Segment]):
        self.segments = segments
        self._current = -1
        self._held: np.ndarray | None = None
        self._skew: np.ndarray | None = None  # of the current segment's aimed point

    def twist(self, step: int, kin) -> np.ndarray:
        k = self._current
        while k + 1 < len(self.segments) and self.segments[k + 1].start <= step:
            k += 1
        if k != self._current:
            self._current = k
            self._held = None
            aim = self.segments[k].aim
            self._skew = None if aim is None else _skew(aim.point_in_link)
        seg = self.segments[k]
        if seg.aim is None:
            return seg.twist
        if seg.aim.hold and self._held is not None:
            return self._held
        tw = _aim_twist(kin, seg.aim, self._skew)
        if seg.aim.hold:
            self._held = tw
        return tw


# --- the console operator (``--operator console``, the command's default) ------------------------------------
# Beyond the paper: the paper's operator drives a master arm; this tool's operator drives the console's six
# slider fractions (or a gamepad mapped onto them), each in [-1, 1], scaled by v_max / ω_max. The console
# campaign draws its operators from that input space alone, so that no episode commands what a console user
# cannot.
OPERATORS = ("console", "adversarial")  #: the stress operators: the console's input space, or aimed link points
CONSOLE_KINDS = ("straight", "grazing", "random", "held")  #: the console operator's kinds (its "scenarios")
CONSOLE_KIND_WEIGHTS = (0.3, 0.2, 0.2, 0.3)
#: the console campaign's obstacle kinds -> (sizes drawn, weight, envelope class); the class is what
#: :func:`obstacle_class` finds for every size drawn (tested)
CONSOLE_OBSTACLES = {
    "pipe60": ("the paper's 60 mm pipe, 0.6 m", 0.15, "in"),
    "pipe": ("a pipe of 60–120 mm diameter, 0.3–1 m", 0.10, "in"),
    "plate": ("a plate of 0.2–1 m × 0.2–1 m, 3–20 mm thick", 0.10, "in"),
    "box": ("a box of 100–300 mm sides", 0.10, "in"),
    "ball": ("a ball of 100–200 mm diameter", 0.15, "in"),
    "rod": ("a rod of 8–12 mm diameter, 0.3–1 m (a quarter end-on)", 0.15, "out"),
    "small_ball": ("a ball of 20–98 mm diameter", 0.15, "out"),
    "thin_pipe": ("a pipe of 20–59 mm diameter, 0.3–1 m", 0.10, "out"),
}
ENVELOPE_CLASSES = ("in", "out")  #: in the detection envelope (what the sensor is specified for), outside it
LATERAL_RANGE = 0.060  #: [m] the obstacle's offset from the target sensor's axis, uniform in this disc of the face
DEFLECTION_RANGE = (0.5, 1.0)  #: straight/grazing: the largest slider's deflection (fraction of full)
CLOSED_LOOP_SHARE = 0.5  #: straight/grazing: share of operators who re-aim every period (else a held stick)
RANDOM_TAU = 0.5  #: [s] random walk: time constant of the slider fractions' mean reversion
RANDOM_STD = 0.4  #: random walk: stationary standard deviation of each slider fraction
RANDOM_DRIFT = 0.5  #: random walk: its mean, this fraction of the full-deflection straight command
HELD_SHARE = 0.2  #: held: candidate axes approach the obstacle at ≥ this share of the best axis's speed
CONSOLE_EPISODE_SECONDS = 5.0  #: [s] a console episode's length (its face points move at ~0.1 m/s, not 0.5)
REST_SPEED = 1e-3  #: [rad/s] a console episode under a constant command ends when every |q̇| stays below this ...
REST_SECONDS = 1.0  #: [s] ... for this long (at rest: nothing changes any more; a creeping arm keeps running)


def console_limits() -> np.ndarray:
    """``(6,)`` full slider deflection: ``[v_max]·3`` [m/s] and ``[ω_max]·3`` [rad/s], the console's limits
    (:data:`~whap_console.core.constants.CONSOLE_V_MAX`, :data:`~whap_console.core.constants.CONSOLE_W_MAX`)."""
    return np.array([CONSOLE_V_MAX] * 3 + [CONSOLE_W_MAX] * 3)


_CONSOLE_LIMITS = console_limits()  # read-only use: the divisor of _aim_fraction


def obstacle_class(obstacle: Obstacle) -> str:
    """``"in"`` if ``obstacle`` is in the detection envelope, else ``"out"``.

    The envelope (beyond the paper's text, from what it calibrates and specifies the sensor for, §3 and §5):
    pipes (cylinders) of diameter ≥ :data:`~whap_console.core.constants.ENVELOPE_PIPE_DIAMETER` (60 mm),
    plates and boxes whose two larger sides are ≥ :data:`~whap_console.core.constants.ENVELOPE_MIN_SIZE`
    (100 mm), balls of diameter ≥ 100 mm. Outside: rods and thin pipes, small balls, small boxes.
    """
    eps = 1e-9
    if obstacle.kind == "sphere":
        return "in" if 2.0 * obstacle.radius >= ENVELOPE_MIN_SIZE - eps else "out"
    if obstacle.kind == "cylinder":
        return "in" if 2.0 * obstacle.radius >= ENVELOPE_PIPE_DIAMETER - eps else "out"
    sides = np.sort(obstacle.extents)
    return "in" if sides[1] >= ENVELOPE_MIN_SIZE - eps else "out"


@dataclass
class ConsoleDrive:
    """The console operator of one episode: six slider fractions in [-1, 1] every period, times
    :func:`console_limits`, in ``frame`` (``"world"`` | ``"tool"``, as the console's frame selector).

    ``kind``: ``straight`` / ``grazing`` — the stick pushed so that the aimed link point (``aim``) moves along
    its direction, the largest slider at ``deflection``; ``closed_loop`` re-aims every period (an operator
    steering along the line), otherwise the first instant's fractions are held. ``random`` — ``walk``
    ``(steps, 6)`` precomputed fractions (a smooth random walk, see :func:`_random_walk`). ``held`` — one slider
    at full deflection (``fraction`` ``(6,)``, one entry ±1), issue 12's hold matrix as a campaign operator.
    """

    kind: str
    frame: str
    deflection: float = 1.0
    aim: Aim | None = None
    closed_loop: bool = False
    fraction: np.ndarray | None = None
    walk: np.ndarray | None = None


def _aim_fraction(kin, aim: Aim, frame: str, deflection: float, skew: np.ndarray | None = None) -> np.ndarray:
    """``(6,)`` slider fractions whose twist (in ``frame``) moves the aimed point along its direction, scaled so
    that the largest fraction is ``deflection`` (the twist stays within the console's limits)."""
    jp = _point_jacobian_world(kin, aim.link, aim.point_in_link, skew)
    qd = pinv(jp, rcond=1e-6) @ aim.direction_in_world  # np.linalg.pinv's arithmetic, bit for bit
    f = (kin.ee_jacobian(frame) @ qd) / _CONSOLE_LIMITS
    top = float(np.abs(f).max())
    return f * (deflection / top) if top > 1e-12 else np.zeros(6)


def _held_axis(rng, kin, aim: Aim, frame: str) -> tuple[np.ndarray, dict]:
    """One slider at full deflection: among the 12 signed axes in ``frame``, one whose inverse-Jacobian motion
    (Eq. 4) moves the aimed point toward the obstacle at ≥ :data:`HELD_SHARE` of the best axis's speed (the
    best one if none approaches). Returns ``(fraction (6,), details)``."""
    limits = console_limits()
    jinv = np.linalg.pinv(kin.ee_jacobian(frame), rcond=1e-6)
    jp = _point_jacobian_world(kin, aim.link, aim.point_in_link)
    speeds = []
    for k in range(6):
        for sign in (1.0, -1.0):
            tw = np.zeros(6)
            tw[k] = sign * limits[k]
            speeds.append(float(aim.direction_in_world @ (jp @ (jinv @ tw))))
    speeds = np.array(speeds)
    best = float(speeds.max())
    pick = np.flatnonzero(speeds >= HELD_SHARE * best) if best > 0 else np.array([int(np.argmax(speeds))])
    j = int(pick[rng.integers(len(pick))])
    f = np.zeros(6)
    f[j // 2] = 1.0 if j % 2 == 0 else -1.0
    axis = ("vx", "vy", "vz", "wx", "wy", "wz")[j // 2] + ("+" if j % 2 == 0 else "-")
    return f, {"axis": axis, "approach_speed": round(float(speeds[j]), 4)}


def _random_walk(rng, mean: np.ndarray, steps: int, dt: float = 0.01) -> np.ndarray:
    """``(steps, 6)`` slider fractions: an Ornstein–Uhlenbeck walk around ``mean`` (time constant
    :data:`RANDOM_TAU`, stationary std :data:`RANDOM_STD`), clipped to [-1, 1]: a smooth, bounded stick."""
    a = dt / RANDOM_TAU
    sigma = RANDOM_STD * math.sqrt(2.0 * a)
    noise = rng.normal(size=(steps, 6))
    out = np.empty((steps, 6))
    f = mean + RANDOM_STD * noise[0]
    for k in range(steps):
        if k:
            f = f + a * (mean - f) + sigma * noise[k]
        f = np.clip(f, -1.0, 1.0)
        out[k] = f
    return out


class ConsoleOperator:
    """Plays a :class:`ConsoleDrive`: ``twist(step, kin)`` in the drive's frame, always within the console's
    limits (every component ``|twist_k| ≤ limit_k``)."""

    def __init__(self, drive: ConsoleDrive):
        self.drive = drive
        self.limits = console_limits()
        self._closed_loop = drive.kind in ("straight", "grazing") and drive.closed_loop
        self._skew = _skew(drive.aim.point_in_link) if self._closed_loop else None

    def fraction(self, step: int, kin) -> np.ndarray:
        d = self.drive
        if d.kind == "random":
            return d.walk[min(step, len(d.walk) - 1)]
        if self._closed_loop:
            return _aim_fraction(kin, d.aim, d.frame, d.deflection, self._skew)
        return d.fraction

    def twist(self, step: int, kin) -> np.ndarray:
        # np.clip(f, -1, 1)'s values (NaN-propagating max/min), without its wrapper
        return np.minimum(np.maximum(self.fraction(step, kin), -1.0), 1.0) * self.limits


def _place_console(rng: np.random.Generator, kind: str, p: np.ndarray, n: np.ndarray, gap: float) -> Obstacle:
    """A :data:`CONSOLE_OBSTACLES` obstacle whose nearest surface is ``gap`` [m] from ``p`` along unit ``n``."""
    t1, t2 = _basis(n)
    phi = rng.uniform(0.0, math.pi)
    along = math.cos(phi) * t1 + math.sin(phi) * t2
    rot = np.column_stack([along, np.cross(n, along), n])
    name = "obstacle0"
    if kind in ("ball", "small_ball"):
        r = rng.uniform(0.050, 0.100) if kind == "ball" else rng.uniform(0.010, 0.049)
        return Obstacle.sphere(name, p + n * (gap + r), r)
    if kind == "pipe60":
        return Obstacle.cylinder(name, p + n * (gap + PIPE_RADIUS), along, PIPE_RADIUS, 0.6)
    if kind in ("pipe", "thin_pipe", "rod"):
        r = {"pipe": (0.030, 0.060), "thin_pipe": (0.010, 0.0295), "rod": (0.004, 0.006)}[kind]
        r, length = rng.uniform(*r), rng.uniform(0.3, 1.0)
        if kind == "rod" and rng.random() < 0.25:  # end-on: the rod points at the face
            return Obstacle.cylinder(name, p + n * (gap + 0.5 * length), n, r, length)
        return Obstacle.cylinder(name, p + n * (gap + r), along, r, length)
    if kind == "box":
        e = rng.uniform(0.10, 0.30, size=3)
        return Obstacle.box(name, p + n * (gap + 0.5 * e[2]), e, rot)
    if kind == "plate":
        w, h, th = rng.uniform(0.2, 1.0), rng.uniform(0.2, 1.0), rng.uniform(0.003, 0.020)
        return Obstacle("plate", name, p + n * (gap + 0.5 * th), rot, extents=np.array([w, h, th]))
    raise AssertionError(kind)


def _draw_console(rng: np.random.Generator, robot, skin, kind: str) -> tuple:
    """One attempt of a console episode: (q0, obstacles, kinds, drive, target sensor, gap, details).

    One obstacle in front of a random sensor of a sensed face (gap :data:`GAP_RANGE`, its contact point anywhere
    within :data:`LATERAL_RANGE` of that sensor's axis in the face plane), the operator of ``kind`` in the world
    or the tool frame (even odds)."""
    q0, kin, pos, nrm, i, link, gap = _draw_start(rng, robot, skin)
    n = nrm[i]
    t1, t2 = _basis(n)
    rho, phi = LATERAL_RANGE * math.sqrt(rng.random()), rng.uniform(0.0, 2.0 * math.pi)
    p = pos[i] + rho * (math.cos(phi) * t1 + math.sin(phi) * t2)
    names = list(CONSOLE_OBSTACLES)
    w = np.array([CONSOLE_OBSTACLES[k][1] for k in names])
    okind = str(rng.choice(names, p=w / w.sum()))
    obstacle = _place_console(rng, okind, p, n, gap)
    frame = "world" if rng.random() < 0.5 else "tool"
    details: dict = {"lateral": round(rho, 6), "class": obstacle_class(obstacle)}
    direction = n
    if kind == "grazing":
        alpha = math.radians(rng.uniform(10.0, 45.0))
        psi = rng.uniform(0.0, 2.0 * math.pi)
        direction = math.cos(alpha) * (math.cos(psi) * t1 + math.sin(psi) * t2) + math.sin(alpha) * n
        details["angle_deg"] = round(math.degrees(alpha), 2)
    aim = Aim(link, _point_in_link(kin, link, p), direction, 0.0, False)
    if kind in ("straight", "grazing"):
        deflection = float(rng.uniform(*DEFLECTION_RANGE))
        closed = bool(rng.random() < CLOSED_LOOP_SHARE)
        drive = ConsoleDrive(kind, frame, deflection, aim, closed, _aim_fraction(kin, aim, frame, deflection))
        details.update(deflection=round(deflection, 4), closed_loop=closed)
    elif kind == "held":
        f, more = _held_axis(rng, kin, aim, frame)
        drive = ConsoleDrive(kind, frame, 1.0, aim, False, f)
        details.update(more)
    else:
        mean = RANDOM_DRIFT * _aim_fraction(kin, aim, frame, 1.0)
        drive = ConsoleDrive(kind, frame, walk=_random_walk(rng, mean, episode_steps(0.01, "console")))
    return q0, [obstacle], [okind], drive, skin.names[i], gap, details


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


def episode_steps(dt: float, operator: str = "adversarial") -> int:
    """Periods of one episode: :data:`EPISODE_STEPS` at the default 10 ms, the same 3 s at another ``dt`` [s];
    :data:`CONSOLE_EPISODE_SECONDS` for the console operator."""
    if operator == "console":
        return max(1, int(round(CONSOLE_EPISODE_SECONDS / dt)))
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


def episode_start_state(sim: Simulation, episode: Episode, strategy: str) -> SimState:
    """The :class:`~whap_console.sim.simulation.SimState` at the start of ``episode``: its start pose (clipped to
    the joint limits), time and step 0, a fresh noise generator seeded with the episode's ``sim_seed``, an empty
    command-delay pipeline, its obstacles, ``strategy``, its twist frame, no latched contact — what
    ``set_obstacles`` + ``reset(q0, seed)`` gave, as one value for :meth:`Simulation.restore` (issue 14)."""
    robot = sim.robot
    delay_steps = int(round(sim.config.command_delay / sim.config.dt))
    q0 = np.clip(np.asarray(episode.q0, dtype=float), robot.q_lower, robot.q_upper)
    return replace(sim.state(), q=q0, t=0.0, step=0, seed=int(episode.sim_seed),
                   rng_state=np.random.default_rng(int(episode.sim_seed)).bit_generator.state,
                   pipeline=tuple(np.zeros(robot.n) for _ in range(delay_steps)),
                   obstacles=tuple(o.copy() for o in episode.obstacles), strategy=strategy,
                   twist_frame=episode.drive.frame if episode.drive is not None else "world",
                   pending_events=(), contact=None, q_backoff=None, tolerated=())


def run_episode(sim: Simulation, episode: Episode, strategy: str, steps: int = EPISODE_STEPS) -> dict:
    """Run ``episode`` with ``strategy`` on ``sim`` (put in :func:`episode_start_state` first: a fresh strategy,
    then :meth:`Simulation.restore`) and return its JSON-ready result.

    Console episodes (``episode.operator == "console"``) also record the operator (``operator``, ``frame``),
    the obstacle's envelope class (``obstacle_class``) and, at a contact, its impact speed and cause
    (:func:`_impact`)."""
    sim.set_strategy(strategy)
    sim.restore(episode_start_state(sim, episode, strategy))
    links = sim.clearance_model.links
    sensed_links = set(sim.skin.links)
    sensed = np.array([l in sensed_links for l in links])
    operator = ConsoleOperator(episode.drive) if episode.drive is not None else Operator(episode.segments)
    min_by_link = np.full(len(links), np.inf)
    contact = None
    k = 0
    constant = episode.drive is not None and episode.drive.kind != "random"  # closed loop: constant at rest too
    rest_steps = max(1, int(round(REST_SECONDS / sim.config.dt)))
    resting, end = 0, "time"
    for k in range(steps):
        q_before = sim.q
        snap = sim.step(operator.twist(k, sim.kinematics()))
        clr = snap.clearance_by_link
        np.minimum(min_by_link, clr, out=min_by_link)
        smallest = snap.clearance  # clr.min(): the same minimum over every link × obstacle pair
        if constant:  # a constant command and a static scene: at rest for REST_SECONDS, nothing changes any more
            resting = resting + 1 if float(np.abs(snap.qd_applied).max()) < REST_SPEED else 0
            if resting >= rest_steps and smallest > 0.0:
                end = "rest"
                break
        if smallest <= 0.0:
            hit = [links[j] for j in np.flatnonzero(clr <= 0.0)]
            contact = {"step": snap.step, "links": hit, "sensed": bool(any(l in sensed_links for l in hit)),
                       "unsensed": bool(any(l not in sensed_links for l in hit))}
            contact.update(_contact_location(sim, snap))
            if snap.contact is not None:  # the simulation's protective stop (latched link and obstacle)
                contact["stop"] = {"link": snap.contact.link, "obstacle": snap.contact.obstacle}
            if episode.drive is not None:
                contact.update(_impact(sim, snap, q_before, hit))
            end = "contact"
            break
    out = {
        "seed": episode.seed, "index": episode.index, "strategy": strategy, "scenario": episode.scenario,
        "obstacles": list(episode.obstacle_kinds), "target_sensor": episode.target_sensor,
        "gap": _r(episode.gap), "details": episode.details, "steps": k + 1,
        "contact": contact,
        "min_clearance_sensed": _r(min_by_link[sensed].min()),
        "min_clearance_unsensed": _r(min_by_link[~sensed].min()),
        "min_clearance_by_link": {l: _r(v) for l, v in zip(links, min_by_link, strict=False)},
    }
    if episode.drive is not None:
        out.update(operator="console", frame=episode.drive.frame, end=end,
                   obstacle_class=obstacle_class(episode.obstacles[0]))
    return out


def _impact(sim: Simulation, snap, q_before: np.ndarray, touching: list[str]) -> dict:
    """At a contact: ``impact_speed`` [m/s] — the approach speed of the touching link point along the contact
    normal, ``n · J_p(q) q̇`` at the configuration ``q`` one period before the contact, with ``n`` the unit vector
    from the link's nearest point to the obstacle's there and ``q̇`` the joint speeds that made the contact
    (positive: toward the obstacle), for the latched pair (the deepest); ``estimate_at_contact`` [m] — the
    smallest distance estimate, in that step, of the sensors on the touching links (``touching``) that carry
    sensors (None if none does) — and ``cause``: ``"bare link"`` (only links without sensors touch),
    ``"sensing"`` (that estimate above d_min: the controller did not know) or ``"control"`` (at or below d_min:
    it knew and still touched). Beyond the paper (ISO/TS 15066 reasons in impact speed)."""
    out: dict = {}
    stop = snap.contact
    if stop is not None:
        kin = sim.robot.kinematics(q_before)
        clr = sim.clearance_model.compute(kin)
        i = clr.links.index(stop.link)
        k = [o.name for o in sim.obstacles].index(stop.obstacle)
        gap = clr.point_on_obstacle[i, k] - clr.point_on_link[i, k]
        norm = float(np.linalg.norm(gap))
        if norm > 0.0:
            jp = _point_jacobian_world(kin, stop.link, _point_in_link(kin, stop.link, clr.point_on_link[i, k]))
            out["impact_speed"] = _r(float(gap / norm @ (jp @ snap.qd_applied)))
    idx = [j for j, l in enumerate(sim.skin.link_names) if l in touching]
    if not idx:
        out.update(estimate_at_contact=None, cause="bare link")
        return out
    est = float(np.min(np.asarray(snap.distance_estimate)[idx]))
    out.update(estimate_at_contact=_r(est), cause="sensing" if est > sim.calibration.d_min else "control")
    return out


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
             scenarios: tuple[str, ...] | None = None, operator: str = "adversarial") -> list[dict]:
    episode = generate_episode(seed, index, sim.robot, sim.skin, sim.clearance_model, scenarios, operator)
    steps = episode_steps(sim.config.dt, operator)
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
    operator: str = "adversarial"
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
            out += _run_all(self.sim, self.seed, index, self.strategies, self.scenarios, self.operator)
        return out

    def identity(self) -> dict:
        """What defines the campaign's results (a resume must match it; an adversarial campaign's identity is
        what it was before the console operator existed, so its earlier directories still resume)."""
        out = {"seed": self.seed, "strategies": list(self.strategies), "skin": self.skin, "sensor": self.sensor,
               "calibration": self.calibration, "overrides": dict(sorted(self.overrides.items())),
               "scenarios": None if self.scenarios is None else list(self.scenarios), "estimate": self.estimate}
        if self.operator != "adversarial":
            out["operator"] = self.operator
        return out


def replay_episode(seed: int, index: int, strategy: str = "whap", sim: Simulation | None = None,
                   skin: str | Path | None = None, sensor: str = "whap", calibration: str = "on_axis",
                   overrides: dict | None = None, scenarios: tuple[str, ...] | None = None,
                   estimate: str = "single", operator: str = "adversarial") -> dict:
    """Re-run episode ``(seed, index)`` with ``strategy``: the same result as in the campaign, bit for bit
    (pass the campaign's ``skin``, ``sensor``, ``calibration``, ``overrides``, ``scenarios`` and ``operator``)."""
    sim = sim or make_simulation(strategy, skin=skin, sensor=sensor, calibration=calibration, overrides=overrides,
                                 estimate=estimate)
    episode = generate_episode(seed, index, sim.robot, sim.skin, sim.clearance_model, scenarios, operator)
    return run_episode(sim, episode, strategy, episode_steps(sim.config.dt, operator))


# --- replayed cases: issue 12's hold matrix ---------------------------------------------------------------
#: Issue 12's remaining sensing contacts of the hold matrix (``compare --family hold``, the default ``whap_hold``,
#: the paper's single-sensor estimate; docs/hold_matrix.md): a slider held at full deflection drives a sensed link
#: into an obstacle its sensors read farther than d_min at contact. ``(scene, pose, frame, axis)``, each with its
#: cause. A campaign with ``cases="hold"`` (``stress --cases hold``) replays them once per strategy with the
#: campaign's distance estimate (with issue 15's neighbour fusion none of the five touches; one skims 0.6 mm away).
HOLD_CASES = (
    # the pipe across the forearm's inner face between L3_in_s1 and L3_in_s3 (120 mm apart, the paper's widest
    # spacing), 57 and 63 mm off their axes: L3_in_s1/s2 read 76–80 mm at contact
    ("default", "qs", "world", "vy+"),
    ("default", "qs", "tool", "vy+"),
    # the same between L3_in_s1 and s3 at qz: L3_in_s3 reads 40–43 mm at contact
    ("fig6_pipe", "qz", "world", "vy+"),
    ("fig6_pipe", "qz", "tool", "vy+"),
    # the table's top, a plane at a slant, meets the forearm's front face 42 mm below L3_front_s3 (near its corner
    # with the inner face), which reads 48 mm at a true 10 mm
    ("hazardous_waste_cell", "home", "tool", "vx+"),
)
CASE_LISTS = {"hold": HOLD_CASES}  #: the named case lists of ``cases=`` / ``--cases``
CASE_FIELDS = ("scene", "pose", "frame", "axis", "strategy", "contact_link", "contact_obstacle", "contact_t",
               "contact_cause", "min_sensed_clearance_mm", "min_clearance_mm", "end_state", "passed")


def load_cases(source) -> tuple[str, tuple[tuple[str, str, str, str], ...]]:
    """``(label, cases)``: a name of :data:`CASE_LISTS`, or a ``hold.json`` of ``compare --family hold`` — its
    cases with a contact on a sensed link (``link2``/``link3``). :class:`ConfigError` for anything else."""
    name = str(source)
    if name in CASE_LISTS:
        return name, CASE_LISTS[name]
    path = Path(name)
    expected = " | ".join(CASE_LISTS) + " | a compare --family hold hold.json"
    if not path.is_file():
        raise ConfigError(None, "--cases", f"no case list or file '{name}'", expected)
    try:
        rows = json.loads(path.read_text())["cases"]
        from whap_console.tools.compare import SENSED_LINKS

        cases = tuple((str(r["scene"]), str(r["pose"]), str(r["frame"]), str(r["axis"])) for r in rows
                      if r.get("contact_link") in SENSED_LINKS)
    except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError) as e:
        raise ConfigError(path, "cases", f"not a hold.json ({type(e).__name__}: {e})", expected) from None
    for c in cases:
        if c[3][-1:] not in ("+", "-"):
            raise ConfigError(path, "cases", f"bad axis {c[3]!r}", "vx+ … wz-")
    return str(path), cases


def run_cases(cases, strategies: tuple[str, ...], estimate: str = "single", seconds: float | None = None,
              progress: Callable[[str], None] | None = None) -> list[dict]:
    """Each held case ``(scene, pose, frame, axis)`` of ``cases`` once per strategy, with the distance estimate
    ``estimate`` in every scene (:func:`whap_console.tools.compare.run_hold_case`, seed 0, the hold matrix's 20 s
    unless ``seconds``); one row of :data:`CASE_FIELDS` each, in order (strategy-major)."""
    from whap_console.tools.compare import HOLD_SECONDS, hold_simulation, run_hold_case

    rows, sims = [], {}
    for strategy in strategies:
        for scene, pose, frame, axis in cases:
            sim = sims.get((scene, strategy))
            if sim is None:
                sim = sims[(scene, strategy)] = hold_simulation(scene, strategy, estimate)
            r = run_hold_case(sim, scene, pose, frame, axis[:-1], 1 if axis[-1] == "+" else -1,
                              HOLD_SECONDS if seconds is None else seconds)
            row = {k: r[k] for k in CASE_FIELDS}
            row["strategy"] = strategy
            for k in ("contact_t", "min_sensed_clearance_mm", "min_clearance_mm"):
                if row[k] is not None:
                    row[k] = round(float(row[k]), 3)
            rows.append(row)
            if progress:
                progress(f"stress: case hold_{scene}_{pose}_{frame}_{axis} {strategy}: "
                         f"{'contact ' + r['contact_link'] if r['contact_link'] else 'no contact'}, "
                         f"{r['end_state']}, min sensed clearance {r['min_sensed_clearance_mm']:.1f} mm")
    return rows


def _cases_markdown(block: dict) -> list[str]:
    rows = block["rows"]
    lines = ["", f"## Replayed cases (`{block['source']}`: issue 12's hold matrix)", "",
             f"Each case holds one slider at full deflection for {block['seconds']:.0f} s from a named pose of a "
             f"scene (the scene's own skin and sensor model; the campaign's estimate, **{block['estimate']}**), as "
             "`compare --family hold` does. A contact on a sensed link fails the case; its cause is what the "
             "sensors estimated at contact.", "",
             "| strategy | cases | sensed-link contacts | worst sensed clearance [mm] |", "|---|---:|---:|---:|"]
    for s in dict.fromkeys(r["strategy"] for r in rows):
        mine = [r for r in rows if r["strategy"] == s]
        lines.append(f"| {s} | {len(mine)} | {sum(not r['passed'] and bool(r['contact_link']) for r in mine)} | "
                     f"{min(r['min_sensed_clearance_mm'] for r in mine):.1f} |")
    lines += ["", "| case | strategy | contact | at [s] | cause | end | passed |", "|---|---|---|---:|---|---|---|"]
    for r in rows:
        contact = f"{r['contact_link']} ↔ {r['contact_obstacle']}" if r["contact_link"] else "–"
        t = f"{r['contact_t']:.2f}" if r["contact_t"] is not None else "–"
        lines.append(f"| hold_{r['scene']}_{r['pose']}_{r['frame']}_{r['axis']} | {r['strategy']} | {contact} | {t} | "
                     f"{r['contact_cause'] or '–'} | {r['end_state']} | {'yes' if r['passed'] else 'NO'} |")
    return lines


# --- the report -------------------------------------------------------------------------------------------
def _min(values) -> float:
    values = list(values)
    return min(values) if values else math.inf


def sensed_face_contact(record: dict) -> bool:
    """The campaign's headline count — a *contact on a sensed face*: the episode ended in contact, a touching
    link carries sensors and the contact point lies in the plane of a face that carries sensors (within
    :data:`FACE_TOLERANCE` of a sensor's plane: the face's edges count, the link's unsensed sides do not). The one
    definition behind the summary (``sensed_face_contacts``) and the progress bar."""
    c = record["contact"]
    return bool(c is not None and c["sensed"] and c.get("on_sensed_face"))


def _speed_stats(values: list[float]) -> dict:
    """``{"contacts", "median", "p95", "max"}`` of impact speeds [m/s] (None without contacts)."""
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if not v.size:
        return {"contacts": 0, "median": None, "p95": None, "max": None}
    return {"contacts": int(v.size), "median": _r(float(np.median(v))), "p95": _r(float(np.percentile(v, 95))),
            "max": _r(float(v.max()))}


def _console_summary(rs: list[dict]) -> dict:
    """The console campaign's additions for one strategy's results ``rs`` (sorted by index): per envelope
    class, contacts and impact speeds; every in-envelope contact on a sensed face with its cause."""
    by_class = {}
    for cls in ENVELOPE_CLASSES:
        sub = [r for r in rs if r["obstacle_class"] == cls]
        hits = [r for r in sub if r["contact"] is not None]
        face = [r for r in sub if sensed_face_contact(r)]
        by_class[cls] = {
            "episodes": len(sub), "contacts": len(hits), "sensed_face_contacts": len(face),
            "sensed_contacts": sum(1 for r in hits if r["contact"]["sensed"]),
            "unsensed_contacts": sum(1 for r in hits if r["contact"]["unsensed"] and not r["contact"]["sensed"]),
            "contact_rate": _r(len(hits) / len(sub)) if sub else None,
            "sensed_face_contact_rate": _r(len(face) / len(sub)) if sub else None,
            "impact_speed": _speed_stats([r["contact"].get("impact_speed") for r in hits]),
            "sensed_face_causes": {c: sum(1 for r in face if r["contact"].get("cause") == c)
                                   for c in ("sensing", "control")},
        }
    by_obstacle = {}
    for kind in CONSOLE_OBSTACLES:
        sub = [r for r in rs if kind in r["obstacles"]]
        if sub:
            by_obstacle[kind] = {"episodes": len(sub), "class": sub[0]["obstacle_class"],
                                 "contacts": sum(1 for r in sub if r["contact"] is not None),
                                 "sensed_face_contacts": sum(1 for r in sub if sensed_face_contact(r))}
    inside = [{"seed": r["seed"], "index": r["index"], "scenario": r["scenario"], "frame": r["frame"],
               "obstacle": r["obstacles"][0], "links": r["contact"]["links"], "step": r["contact"]["step"],
               "target_sensor": r["target_sensor"], "nearest_sensor": r["contact"].get("nearest_sensor"),
               "lateral_to_sensor": r["contact"].get("lateral_to_sensor"),
               "estimate_at_contact": r["contact"].get("estimate_at_contact"),
               "impact_speed": r["contact"].get("impact_speed"), "cause": r["contact"].get("cause")}
              for r in rs if r["obstacle_class"] == "in" and sensed_face_contact(r)]
    return {"by_class": by_class, "by_console_obstacle": by_obstacle,
            "impact_speed": _speed_stats([r["contact"].get("impact_speed") for r in rs if r["contact"]]),
            "in_envelope_sensed_face_contacts": inside}


def summarise(results: list[dict], strategies: tuple[str, ...], operator: str = "adversarial") -> dict:
    """Per-strategy aggregates of episode results (order-independent). ``operator="console"`` adds
    :func:`_console_summary` and counts scenarios and obstacle kinds over the console's own sets."""
    scenarios, kinds = (CONSOLE_KINDS, tuple(CONSOLE_OBSTACLES)) if operator == "console" else (SCENARIOS,
                                                                                               OBSTACLE_KINDS)
    out = {}
    for s in strategies:
        rs = sorted((r for r in results if r["strategy"] == s), key=lambda r: r["index"])
        contacts = [r for r in rs if r["contact"] is not None]
        sensed = [r for r in contacts if r["contact"]["sensed"]]
        unsensed = [r for r in contacts if r["contact"]["unsensed"] and not r["contact"]["sensed"]]
        by_scenario = {}
        for sc in scenarios:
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
        for kind in kinds:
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
            "sensed_face_contacts": sum(1 for r in rs if sensed_face_contact(r)),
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
                          "lateral_to_sensor": r["contact"].get("lateral_to_sensor"),
                          **({"obstacle_class": r["obstacle_class"], "frame": r["frame"],
                              "impact_speed": r["contact"].get("impact_speed"),
                              "cause": r["contact"].get("cause")} if operator == "console" else {})}
                         for r in contacts],
        }
        if operator == "console":
            out[s].update(_console_summary(rs))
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
    console = report.get("operator") == "console"
    scenarios, kinds = (CONSOLE_KINDS, tuple(CONSOLE_OBSTACLES)) if console else (SCENARIOS, OBSTACLE_KINDS)
    if console:
        lines += _console_markdown(report)
    lines += ["", "## By scenario (sensed contacts / unsensed-only contacts / episodes)", "",
              "| strategy | " + " | ".join(scenarios) + " |", "|---|" + "---:|" * len(scenarios)]
    for s, v in report["strategies"].items():
        cells = []
        for sc in scenarios:
            b = v["by_scenario"].get(sc)
            cells.append(f"{b['sensed_contacts']} / {b['unsensed_contacts']} / {b['episodes']}" if b else "–")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines += ["", "## Sensed contacts by obstacle kind (contacts / episodes with that kind)", "",
              "| strategy | " + " | ".join(kinds) + " |", "|---|" + "---:|" * len(kinds)]
    for s, v in report["strategies"].items():
        cells = []
        for k in kinds:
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
    if console:
        options += ", operator='console'"
    defaults = SimConfig()
    changed = {k: report[k] for k in CONFIG_FIELDS if k in report and report[k] != getattr(defaults, k)}
    if changed:
        options += f", overrides={changed!r}"
    if report.get("scenarios") and tuple(report["scenarios"]) != scenarios:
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
    if report.get("cases"):
        lines += _cases_markdown(report["cases"]) + [""]
    return "\n".join(lines) + "\n"


def _mm_s(x) -> str:
    return "–" if x is None else f"{x:.3f}"


def _console_markdown(report: dict) -> list[str]:
    """The console campaign's sections: the operator, the envelope classes, impact speeds against ``none`` and
    every in-envelope contact on a sensed face with its cause."""
    lim = report["console_limits"]
    env = report["envelope"]
    strategies = report["strategies"]
    lines = ["", "## The operator and the detection envelope", "",
             f"Operator: the console's input space — six slider fractions in [−1, 1] times v_max = {lim['v_max']} m/s, "
             f"ω_max = {lim['w_max']} rad/s, in the world or the tool frame: *straight* (the stick that moves a "
             "point of the face straight at the obstacle, the largest slider at 50–100 %, held or re-aimed every "
             "period), *grazing* (the same at 10–45° to the face), *random* (a smooth random walk of the sliders "
             "around half the straight command), *held* (one slider at full deflection, an axis that drives the "
             "face toward the obstacle: issue 12's hold matrix). One obstacle per episode, in front of a random "
             "sensor, up to 60 mm off its axis.", "",
             f"In the envelope (what the sensor is calibrated and specified for): pipes ≥ "
             f"{env['pipe_diameter_min'] * 1000:.0f} mm diameter, plates, boxes and balls ≥ "
             f"{env['ball_box_size_min'] * 1000:.0f} mm. Outside: rods, thin pipes, small balls.", "",
             "| obstacle kind | class | what |", "|---|---|---|"]
    for k, spec in report["obstacle_kinds"].items():
        lines.append(f"| {k} | {spec['class']} | {spec['note']} |")
    lines += ["", "## By obstacle class", "",
              "Contacts: any link; on sensed faces: the headline count (the target for in-envelope obstacles: 0). "
              "Impact speed: the touching link point's approach speed along the contact normal in the period "
              "before the contact [m/s] (ISO/TS 15066 power and force limiting reasons in it).", "",
              "| strategy | class | episodes | contacts | contacts on sensed faces | rate on sensed faces | "
              "cause sensing / control | impact median [m/s] | impact p95 [m/s] | impact max [m/s] |",
              "|---|---|---:|---:|---:|---:|---|---:|---:|---:|"]
    for s, v in strategies.items():
        for cls, b in v["by_class"].items():
            rate = "–" if b["sensed_face_contact_rate"] is None else f"{100 * b['sensed_face_contact_rate']:.2f} %"
            sp = b["impact_speed"]
            lines.append(f"| {s} | {cls} | {b['episodes']} | {b['contacts']} | {b['sensed_face_contacts']} | {rate} | "
                         f"{b['sensed_face_causes']['sensing']} / {b['sensed_face_causes']['control']} | "
                         f"{_mm_s(sp['median'])} | {_mm_s(sp['p95'])} | {_mm_s(sp['max'])} |")
    if "none" in strategies:
        lines += ["", "## Against `none` (no avoidance)", "",
                  "| strategy | class | contacts / none's | impact median / none's | impact p95 / none's |",
                  "|---|---|---:|---:|---:|"]
        ref = strategies["none"]["by_class"]
        for s, v in strategies.items():
            if s == "none":
                continue
            for cls, b in v["by_class"].items():
                r = ref[cls]

                def ratio(a, b):
                    return "–" if a is None or not b else f"{a / b:.2f}"
                lines.append(f"| {s} | {cls} | {ratio(b['contacts'], r['contacts'])} | "
                             f"{ratio(b['impact_speed']['median'], r['impact_speed']['median'])} | "
                             f"{ratio(b['impact_speed']['p95'], r['impact_speed']['p95'])} |")
    lines += ["", "## In-envelope contacts on sensed faces", "",
              "Cause: *sensing* — the touching link's smallest distance estimate was above d_min at contact (the "
              "controller did not know); *control* — at or below d_min (it knew and still touched). Location as "
              "below (the nearest sensor to the contact point and the point's distance from its axis).", ""]
    for s, v in strategies.items():
        inside = v["in_envelope_sensed_face_contacts"]
        lines.append(f"### {s}: {len(inside)}")
        lines.append("")
        if inside:
            lines += ["| seed | index | operator | frame | obstacle | links | nearest sensor | lateral [mm] | "
                      "estimate at contact [mm] | cause | impact [m/s] |",
                      "|---:|---:|---|---|---|---|---|---:|---:|---|---:|"]
            for c in inside[:100]:
                est = c["estimate_at_contact"]
                lines.append(f"| {c['seed']} | {c['index']} | {c['scenario']} | {c['frame']} | {c['obstacle']} | "
                             f"{', '.join(c['links'])} | {c['nearest_sensor']} | "
                             f"{(c['lateral_to_sensor'] or 0) * 1000:.0f} | "
                             f"{'–' if est is None else f'{est * 1000:.0f}'} | {c['cause']} | "
                             f"{_mm_s(c['impact_speed'])} |")
            if len(inside) > 100:
                lines.append(f"| … {len(inside) - 100} more in stress.json | | | | | | | | | | |")
        lines.append("")
    return lines


DEFAULT_BATCH = 10  #: episodes per work unit (≈ 1–2 s of compute: the overhead per unit is a few ms)


def _write(out_dir: Path, report: dict) -> None:
    out_dir = output_directory(out_dir)
    for name, text in (("stress.json", json.dumps(report, indent=1, allow_nan=True) + "\n"),
                       ("stress.md", _markdown(report))):
        tmp = out_dir / (name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, out_dir / name)


def check_arguments(episodes, strategies, workers=None, batch_size=None, scenarios=None,
                    operator: str = "adversarial") -> tuple:
    """``(strategies, scenarios)`` cleaned; :class:`ConfigError` naming the option for a bad value.
    ``scenarios`` are kinds of ``operator`` (:data:`SCENARIOS` or :data:`CONSOLE_KINDS`)."""
    if operator not in OPERATORS:
        raise ConfigError(None, "--operator", f"unknown operator {operator!r}", " | ".join(OPERATORS))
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
        known = CONSOLE_KINDS if operator == "console" else SCENARIOS
        scenarios = tuple(x.strip() for x in scenarios if x.strip())
        for x in scenarios:
            if x not in known:
                raise ConfigError(None, "scenario", f"unknown {operator} stress scenario '{x}'", " | ".join(known))
        if not scenarios:
            raise ConfigError(None, "scenario", "empty", " | ".join(known))
    return strategies, scenarios


def campaign_base(job: StressJob, episodes: int, batch_size: int, probe: Simulation) -> dict:
    """The report's header: what was measured (nothing about how or where it ran)."""
    base = {"seed": int(job.seed), "episodes": int(episodes), "batch_size": int(batch_size),
            "episode_steps": episode_steps(probe.config.dt, job.operator),
            "skin": probe.skin.source, "sensors": probe.skin.count, "sensor_model": job.sensor,
            "calibration": job.calibration, "estimate": job.estimate,
            "dt": probe.config.dt, "command_delay": probe.config.command_delay,
            "noise_rms": probe.config.noise_rms, "d_min": probe.config.d_min,
            "d_max": probe.config.d_max, "sensed_links": list(probe.skin.links),
            "unsensed_links": [l for l in probe.clearance_model.links if l not in probe.skin.links],
            "scenarios": ({x: SCENARIO_WEIGHTS[SCENARIOS.index(x)] for x in job.scenarios} if job.scenarios
                          else dict(zip(SCENARIOS, SCENARIO_WEIGHTS, strict=False)))}
    if job.operator == "console":  # an adversarial report stays as it was before the console operator
        base["operator"] = "console"
        base["scenarios"] = {x: CONSOLE_KIND_WEIGHTS[CONSOLE_KINDS.index(x)] for x in job.scenarios or CONSOLE_KINDS}
        base["console_limits"] = {"v_max": CONSOLE_V_MAX, "w_max": CONSOLE_W_MAX}
        base["envelope"] = {"pipe_diameter_min": ENVELOPE_PIPE_DIAMETER, "ball_box_size_min": ENVELOPE_MIN_SIZE}
        base["obstacle_kinds"] = {k: {"note": v[0], "weight": v[1], "class": v[2]}
                                  for k, v in CONSOLE_OBSTACLES.items()}
    return base


def _skin_identity(skin) -> str:
    """What a campaign's manifest ``skin`` names, comparable across campaigns: the SHA-256 of the file's bytes
    (``None`` is the default skin, :data:`~whap_console.core.paths.PUMA560_SKIN`; a relative path is tried from
    the working directory, then from the source tree), or the name as given if no such file is readable."""
    import hashlib

    from whap_console.core.paths import PUMA560_SKIN

    path = PUMA560_SKIN if skin is None else Path(skin)
    tries = [path] if path.is_absolute() else [Path.cwd() / path, PUMA560_SKIN.parents[2] / path]
    for p in tries:
        try:
            return "sha256:" + hashlib.sha256(p.read_bytes()).hexdigest()
        except OSError:
            continue
    return str(skin)


def combine_campaigns(directories, out_dir) -> dict:
    """One report over campaigns that ran the same episodes with different strategies (e.g. ``whap_hold`` and
    ``none`` as two parallel runs): the same seed, skin, sensor, calibration, estimate, overrides, operator
    and batch size, only ``strategies`` and ``episodes`` differ. The report covers their common first episodes
    (whole batches) and every strategy; it is what one campaign with all the strategies would have written
    (``stress.json``, ``stress.md``; no Parquet). Raises :class:`ConfigError` for campaigns of other scenes."""
    from whap_console.tools.campaign import _loads

    dirs = [Path(d) for d in directories]
    idents, heads = [], []
    for d in dirs:
        try:
            idents.append(json.loads((d / "parts" / "manifest.json").read_text()))
            heads.append(json.loads((d / "stress.json").read_text()))
        except (OSError, ValueError) as exc:
            raise ConfigError(d, "campaign", f"unreadable ({exc})", "a finished stress campaign's directory") from None
    same = [{k: v for k, v in i.items() if k not in ("strategies", "episodes")}
            | {"skin": _skin_identity(i.get("skin"))} for i in idents]
    for d, x in zip(dirs[1:], same[1:], strict=True):
        if x != same[0]:
            diff = sorted(k for k in set(x) | set(same[0]) if x.get(k) != same[0].get(k))
            raise ConfigError(d, "campaign", f"other episodes than {dirs[0]} (differs in {', '.join(diff)})",
                              "campaigns that differ only in strategies and episode count")
    episodes = min(h["episodes"] for h in heads)
    size = int(idents[0]["batch_size"])
    strategies, results = [], []
    for d, h in zip(dirs, heads, strict=True):
        for u in range(math.ceil(episodes / size)):
            results += [r for r in _loads((d / "parts" / f"unit-{u:06d}.jsonl").read_text()) if r["index"] < episodes]
        strategies += [s for s in h["strategies"] if s not in strategies]
    rep = dict({k: v for k, v in heads[0].items() if k != "strategies"}, episodes=episodes,
               strategies=summarise(results, tuple(strategies), heads[0].get("operator", "adversarial")))
    _write(Path(out_dir), rep)
    return rep


HEADLINE = "contacts on sensed faces"  #: the name of :func:`sensed_face_contact`'s count, in progress and summary


class ProgressTally:
    """The progress bar's status: per strategy, the :func:`sensed_face_contact` count of the episodes done so
    far — the same definition and the same name (:data:`HEADLINE`) as the summary's ``sensed_face_contacts``
    (issue 17: the bar and the summary count one thing). All of stress's progress text is here."""

    def __init__(self, strategies: tuple[str, ...]):
        self.counts = dict.fromkeys(strategies, 0)

    def update(self, _unit: int, records: list[dict]) -> str:
        for r in records:
            if sensed_face_contact(r):
                self.counts[r["strategy"]] += 1
        return f"{HEADLINE}: " + ", ".join(f"{s} {n}" for s, n in self.counts.items())


def run_stress(episodes: int, out_dir, workers: int | None = None, strategies=("whap",), seed: int = 0,
               progress: Callable[[str], None] | None = print, skin: str | Path | None = None,
               sensor: str = "whap", calibration: str = "on_axis", backend: str = "local",
               ray_address: str | None = None, resume: bool = False, batch_size: int | None = None,
               overrides: dict | None = None, scenarios: tuple[str, ...] | None = None,
               estimate: str = "single", operator: str = "adversarial", cases: str | None = None) -> dict:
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
            arguments and compute only the others; ``episodes`` may differ from that run's when both are
            multiples of the batch size (report a killed campaign over the batches it finished, or extend one).
        batch_size: episodes per work unit (default :data:`DEFAULT_BATCH`).
        overrides: SimConfig fields (:data:`CONFIG_FIELDS`); scenarios: a subset of the operator's kinds.
        operator: ``"console"`` (the command's default: the console's input space, :data:`CONSOLE_KINDS`, with
            the envelope classes and impact speeds in the report) or ``"adversarial"`` (aimed link points at
            0.5 m/s, :data:`SCENARIOS`; the Python default, whose report is what it always was).
        progress: called with the summary lines; not None also shows the progress bar (None: silent).
        cases: also replay a case list once per strategy after the episodes (:func:`load_cases`: ``"hold"`` —
            :data:`HOLD_CASES`, issue 12's sensing contacts of the hold matrix — or a ``compare --family hold``
            ``hold.json``), with the campaign's ``estimate``; the report's ``cases`` block and its own section.

    ``stress.json`` / ``stress.md`` / ``episodes.parquet`` depend only on the arguments that define the
    campaign, never on the backend, the workers or a resume; how it ran (backend, workers, times, overhead)
    is in ``run.json``.
    """
    from whap_console.tools.campaign import Backend, BatchStore, batches, run_units, write_parquet

    strategies, scenarios = check_arguments(episodes, strategies, workers, batch_size, scenarios, operator)
    case_source, case_list = load_cases(cases) if cases is not None else (None, ())
    where = Backend(backend, None if workers is None else int(workers), ray_address).check()
    batch_size = int(batch_size or DEFAULT_BATCH)
    out_dir = output_directory(out_dir)
    say = progress or (lambda _msg: None)
    skin = None if skin is None else str(skin)
    job = StressJob(int(seed), strategies, skin, sensor, calibration, check_overrides(overrides), scenarios,
                    estimate, operator)
    probe = make_simulation(skin=skin, sensor=sensor, calibration=calibration, overrides=job.overrides,
                            estimate=estimate)
    base = campaign_base(job, int(episodes), batch_size, probe)
    units = batches(int(episodes), batch_size)
    store = BatchStore(out_dir / "parts", dict(job.identity(), episodes=int(episodes), batch_size=batch_size),
                       resume=resume, prefix_key="episodes")
    tally = ProgressTally(strategies)
    groups, stats = run_units(job, units, where, store, sizes=[b - a for a, b in units], label="stress",
                              progress=progress is not None, status=tally.update)
    results = [r for g in groups for r in g]
    rep = dict(base, strategies=summarise(results, strategies, operator))
    if case_source is not None:
        from whap_console.tools.compare import HOLD_SECONDS

        rep["cases"] = {"source": case_source, "estimate": estimate, "seconds": HOLD_SECONDS,
                        "rows": run_cases(case_list, strategies, estimate, progress=progress)}
    _write(out_dir, rep)
    write_parquet(groups, out_dir / "episodes.parquet")
    run = stats.as_dict()
    run["resumed"] = bool(resume)
    (out_dir / "run.json").write_text(json.dumps(run, indent=1) + "\n")
    for s, v in rep["strategies"].items():
        say(f"stress: {s}: {v['episodes']} episodes, {v['sensed_face_contacts']} {HEADLINE}, "
            f"{v['sensed_contacts']} on sensed links, "
            f"{v['unsensed_contacts']} on unsensed links only, min clearance sensed "
            f"{v['min_clearance_sensed'] * 1000:.1f} mm")
        for cls, b in v.get("by_class", {}).items():
            sp = b["impact_speed"]
            say(f"stress: {s}: {'in the envelope' if cls == 'in' else 'outside the envelope'}: {b['episodes']} "
                f"episodes, {b['sensed_face_contacts']} {HEADLINE}, {b['contacts']} contacts in all, impact speed "
                f"median {_mm_s(sp['median'])} m/s, p95 {_mm_s(sp['p95'])} m/s")
    if case_source is not None:
        for s in strategies:
            mine = [r for r in rep["cases"]["rows"] if r["strategy"] == s]
            bad = [r for r in mine if not r["passed"] and r["contact_link"]]
            say(f"stress: {s}: replayed cases ({case_source}, estimate {estimate}): {len(bad)} of {len(mine)} with a "
                "contact on a sensed link" + (": " + ", ".join(f"hold_{r['scene']}_{r['pose']}_{r['frame']}_{r['axis']}"
                                                                for r in bad) if bad else ""))
    oh = stats.overhead_fraction
    say(f"stress: {stats.units_computed} batch(es) computed, {stats.units_resumed} resumed; {stats.backend} ×"
        f"{stats.workers}, {stats.wall_s:.1f} s wall, {stats.compute_s:.1f} s compute"
        + (f", overhead {oh * 100:.1f} %" if oh is not None else ""))
    say(f"stress: wrote {out_dir / 'stress.json'}, {out_dir / 'stress.md'}, {out_dir / 'episodes.parquet'}")
    return rep
