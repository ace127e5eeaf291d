"""Scenario files: a whole scene (robot, skin, obstacles, calibration, noise, control, input, start pose) in TOML.

API (used by the CLI ``validate`` / ``--scenario``, the console's "save scene as scenario" download, and
:mod:`whap_console.io.recording`)::

    sc  = load_scenario(path)                    # read + validate -> Scenario (ConfigError naming file and field)
    sc  = parse_scenario(data: dict, source)     # the same from already-parsed TOML (source = the file, or None)
    txt = scenario_to_toml(sc)                   # TOML text; load -> save -> load gives the same scene, bit for bit
    sc  = scenario_from_simulation(sim, name="saved", description="")   # the current scene of a Simulation
    sim = build_simulation(sc)                   # a ready Simulation at the start pose
    shipped_scenarios()                          # assets/scenarios/*.toml (whap_console.core.paths.SCENARIO_DIR)
    save_scenario(sc, path)                      # atomically write a file (paths relative to its folder)
    same_scene(a, b)                             # True if two scenarios describe the same scene

:class:`Scenario` fields: ``name``, ``description``, ``config`` (:class:`~whap_console.sim.simulation.SimConfig`,
with ``urdf`` / ``skin`` as absolute paths), ``obstacles`` (list of :class:`~whap_console.core.obstacles.Obstacle`),
``start_pose`` (``(n,)`` [rad], resolved even when given by name; ``None`` = the robot's home pose),
``start_pose_name`` (e.g. ``"home"``, or ``None``), ``input_mapping`` (absolute path of a gamepad mapping
TOML, or ``None``), ``source`` (the file it was read from, or ``None``).

TOML layout (every section and key is optional; defaults are :class:`SimConfig`'s)::

    [scenario]
    name = "fig6_pipe"                  # default: the file's stem
    description = "free text"

    [robot]
    urdf = "builtin:puma560"            # or "builtin:puma560_rail", or a path relative to this file's folder
    skin = "builtin:puma560_skin"       # the default layout; "builtin:puma560_skin_grid" (the first); or a path
    start_pose = "home"                 # a named pose (qz, qr, qs, qn, home) or [q1, ..., qn] [rad]

    [calibration]
    d_min = 0.03                        # [m] motion toward an obstacle stops here (0 < d_min < d_max <= 1)
    d_max = 0.1                         # [m] the slowdown starts here
    mode = "on_axis"                    # "on_axis" (the paper's, §5) or "coverage" (stop over each sensor's cell)

    [sensors]
    model = "whap"                      # "whap" (the paper's capacitive sensor) | "ideal" (an exact range sensor)
    noise_rms = 0.003                   # [V] Gaussian reading noise (paper: 2-5 mV rms)
    seed = 0                            # noise seed (integer >= 0)

    [control]
    strategy = "whap"                   # see whap_console.core.strategies.registry.strategy_names()
    estimate = "single"                 # "single" (the paper's Eq. 9 per sensor) | "fusion" (core/fusion.py)
    rate_hz = 100.0                     # control/sensor rate [Hz]  (or dt = 0.01 [s], not both)
    command_delay = 0.0                 # [s] q̇_f -> arm delay, rounded to whole periods (paper: 0.028)
    twist_frame = "world"               # "world" | "tool"

    [input]
    mapping = "my_pad.toml"             # a gamepad mapping TOML (see assets/input/gamepad_default.toml),
                                        # relative to this file's folder, or "builtin:gamepad_default"

    [camera]                            # optional: the console's initial camera [m], world frame (both keys;
    position = [2.2, -1.6, 1.6]         # without it the console fits the scene)
    look_at = [0.4, 0.0, 0.6]

    [[obstacle]]                        # one table per obstacle
    type = "cylinder"                   # "sphere" | "cylinder" | "box" | "plate"
    name = "pipe"                       # unique; default "obstacle_<k>"
    position = [0.4, 0.1, 1.0]          # centre [m], world frame
    axis = [1.0, 0.0, 0.0]              # orientation, at most one of:
                                        #   axis = [x, y, z]             the local z axis (cylinder axis, plate normal)
                                        #   rpy = [roll, pitch, yaw]     [rad], URDF convention R = Rz(y) Ry(p) Rx(r)
                                        #   quaternion_wxyz = [w, x, y, z]   (normalised on load)
                                        #   rotation = [[r00, r01, r02], [r10, ...], [...]]   a rotation matrix
                                        #                                (written by save when nothing shorter is exact)
                                        # none of them: identity
    radius = 0.03                       # sizes [m], > 0:  sphere: radius | cylinder: radius, length
    length = 0.6                        #   box: extents = [x, y, z] (full) | plate: width, height, thickness (0.005)

Validation: unknown sections or keys, wrong types, NaN/inf, non-positive sizes, implausibly large values
(sizes and positions above 20 m, distances above 1 m: usually millimetres typed as metres), unknown obstacle
types, strategies, named poses or twist frames, a start pose outside the joint limits, missing or invalid
files (URDF, skin, mapping) raise :class:`~whap_console.core.errors.ConfigError` whose message names the scenario
file, the field (e.g. ``obstacle 'pipe'.radius``) and what is expected. TOML syntax errors give the line.

Exactness: :func:`scenario_to_toml` writes every float with ``repr`` and picks, per obstacle, the first
orientation form among ``axis`` / ``rpy`` / ``quaternion_wxyz`` / ``rotation`` that reproduces the rotation
matrix bit for bit, so a saved scene reloads identically.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from whap_console.core.errors import ConfigError, ModelError
from whap_console.core.obstacles import KINDS, Obstacle, rotation_with_z_along
from whap_console.core.paths import (
    ASSETS_DIR,
    PUMA560_RAIL_URDF,
    PUMA560_SKIN,
    PUMA560_SKIN_GRID,
    PUMA560_URDF,
    SCENARIO_DIR,
)
from whap_console.core.rotations import rotation_from_wxyz, wxyz_from_rotation
from whap_console.core.sensor_physics import SENSOR_MODELS
from whap_console.core.toml_reader import TomlTable, is_number, loads_toml, read_toml, type_name
from whap_console.sim.simulation import CALIBRATIONS, SimConfig, Simulation

#: ``builtin:`` names, per path field.
BUILTIN_URDF = {"builtin:puma560": PUMA560_URDF, "builtin:puma560_rail": PUMA560_RAIL_URDF}
BUILTIN_SKIN = {"builtin:puma560_skin": PUMA560_SKIN, "builtin:puma560_skin_grid": PUMA560_SKIN_GRID}
BUILTIN_MAPPING = {"builtin:gamepad_default": ASSETS_DIR / "input" / "gamepad_default.toml"}

MAX_SIZE = 20.0  # [m] sanity bound on obstacle sizes and |position| components
_SECTION_KEYS: dict[str, tuple[str, ...]] = {
    "scenario": ("name", "description"),
    "robot": ("urdf", "skin", "start_pose"),
    "calibration": ("d_min", "d_max", "mode"),
    "sensors": ("model", "noise_rms", "seed"),
    "control": ("strategy", "estimate", "rate_hz", "dt", "command_delay", "twist_frame"),
    "input": ("mapping",),
    "camera": ("position", "look_at"),
}
_ORIENTATION_KEYS = ("axis", "rpy", "quaternion_wxyz", "rotation")
_SIZE_KEYS = {"sphere": ("radius",), "cylinder": ("radius", "length"), "box": ("extents",),
              "plate": ("width", "height", "thickness")}
_COMMON_OBSTACLE_KEYS = ("type", "name", "position") + _ORIENTATION_KEYS
PLATE_THICKNESS_DEFAULT = 0.005

# Orientation forms read from files, by the bytes of the rotation they produced: lets scenario_to_toml write
# back the form the user wrote (rpy, a quaternion, an unnormalised axis) instead of a rotation matrix, when
# the rotation is unchanged. Verified before use, bounded, per process.
_ORIENTATION_MEMO: OrderedDict[bytes, tuple[str, tuple[float, ...]]] = OrderedDict()
_MEMO_SIZE = 4096


def _orientation_matrix(key: str, values) -> np.ndarray:
    if key == "axis":
        return rotation_with_z_along(values)
    if key == "rpy":
        return rpy_to_matrix(values)
    if key == "quaternion_wxyz":
        return quaternion_wxyz_to_matrix(values)
    return np.array(values, dtype=float).reshape(3, 3)


def _remember(key: str, values: np.ndarray, rot: np.ndarray) -> np.ndarray:
    _ORIENTATION_MEMO[rot.tobytes()] = (key, tuple(float(v) for v in values))
    _ORIENTATION_MEMO.move_to_end(rot.tobytes())
    while len(_ORIENTATION_MEMO) > _MEMO_SIZE:
        _ORIENTATION_MEMO.popitem(last=False)
    return rot


@dataclass(eq=False)
class Scenario:
    """A complete scene. See the module docstring for the file layout. Compare with :func:`same_scene`."""

    name: str
    description: str = ""
    config: SimConfig = field(default_factory=SimConfig)
    obstacles: list[Obstacle] = field(default_factory=list)
    start_pose: np.ndarray | None = None
    start_pose_name: str | None = None
    input_mapping: str | None = None
    source: str | None = None
    #: optional ``[camera]``: the console's initial camera ``(position (3,), look_at (3,))`` [m], world frame
    camera: tuple[np.ndarray, np.ndarray] | None = None


# --------------------------------------------------------------------------------------------- rotations


def rpy_to_matrix(rpy) -> np.ndarray:
    """``(3, 3)`` rotation from roll, pitch, yaw [rad], URDF convention ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def matrix_to_rpy(rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix` (``(3,)`` [rad])."""
    rot = np.asarray(rot, float)
    pitch = math.atan2(-rot[2, 0], math.hypot(rot[0, 0], rot[1, 0]))
    if math.hypot(rot[0, 0], rot[1, 0]) < 1e-12:  # gimbal lock: put everything in roll
        return np.array([math.atan2(-rot[1, 2], rot[1, 1]), pitch, 0.0])
    return np.array([math.atan2(rot[2, 1], rot[2, 2]), pitch, math.atan2(rot[1, 0], rot[0, 0])])


def quaternion_wxyz_to_matrix(qwxyz) -> np.ndarray:
    """``(3, 3)`` rotation of the (normalised) quaternion ``[w, x, y, z]`` (see :mod:`whap_console.core.rotations`)."""
    return rotation_from_wxyz(np.asarray(qwxyz, float))


def matrix_to_quaternion_wxyz(rot: np.ndarray) -> np.ndarray:
    """``(4,)`` unit quaternion ``[w, x, y, z]`` (w >= 0) of a rotation matrix
    (see :mod:`whap_console.core.rotations`)."""
    return wxyz_from_rotation(np.asarray(rot, float))


# --------------------------------------------------------------------------------------------- reading


_type = type_name
_is_num = is_number
_Table = TomlTable  # the package's one typed TOML reader (whap_console.core.toml_reader)


def _loads_toml(text: str, file: str | None) -> dict:
    return loads_toml(text, file)


def _resolve_path(file: str | None, fld: str, value: str, builtins: dict[str, Path], what: str) -> Path:
    expected = f"an existing {what} (relative to the scenario's folder) or " + " | ".join(builtins)
    if value.startswith("builtin:"):
        if value not in builtins:
            raise ConfigError(file, fld, f"unknown built-in '{value}'", " | ".join(builtins))
        p = Path(builtins[value])
    else:
        if not value.strip():
            raise ConfigError(file, fld, "empty path", expected)
        p = Path(value).expanduser()
        if not p.is_absolute():
            base = Path(file).resolve().parent if file else Path.cwd()
            p = base / p
    if not p.is_file():
        raise ConfigError(file, fld, f"file not found: {p}", expected)
    return p.resolve()


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file (see the module docstring). Raises :class:`ConfigError`."""
    return parse_scenario(read_toml(path, "a scenario TOML file"), str(path))


def loads_scenario(text: str, source: str | None = None) -> Scenario:
    """Parse and validate scenario TOML text (relative paths resolve against ``source``'s folder, else cwd)."""
    return parse_scenario(_loads_toml(text, source), source)


def parse_scenario(data: dict, source: str | Path | None) -> Scenario:
    """Validate parsed TOML ``data`` into a :class:`Scenario`; ``source`` names the file in errors and is the
    base for relative paths (``None``: the current directory)."""
    file = None if source is None else str(source)
    if not isinstance(data, dict):
        raise ConfigError(file, None, f"must be a TOML document, got {_type(data)}")
    for k in data:
        if k not in _SECTION_KEYS and k != "obstacle":
            raise ConfigError(file, k, "unknown section",
                              "[" + "], [".join(_SECTION_KEYS) + "] and [[obstacle]] tables")
    sec = {name: _Table(file, name, data.get(name, {}), keys) for name, keys in _SECTION_KEYS.items()}

    s = sec["scenario"]
    name = s.string("name", Path(file).stem if file else "scenario")
    description = s.string("description", "")

    # --- robot ---
    r = sec["robot"]
    urdf = _resolve_path(file, "robot.urdf", r.string("urdf", "builtin:puma560"), BUILTIN_URDF, "URDF file")
    skin_path = _resolve_path(file, "robot.skin", r.string("skin", "builtin:puma560_skin"), BUILTIN_SKIN,
                              "sensor skin TOML file")
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_skin import load_skin

    try:
        robot = RobotModel(urdf)
        skin = load_skin(skin_path)
        skin.check_links(robot)
        skin.check_on_surface(robot)  # every sensor on its link's surface (its errors name the skin file)
    except ModelError as e:
        raise ConfigError(file, "robot.urdf", str(e)) from None
    start_pose, start_pose_name = None, None
    if r.has("start_pose"):
        start_pose, start_pose_name = _parse_start_pose(file, r.t["start_pose"], robot)

    # --- calibration, sensors, control ---
    c = sec["calibration"]
    d_min = c.number("d_min", SimConfig.d_min, lo=0.0, lo_open=True, hi=1.0, unit="m")
    d_max = c.number("d_max", SimConfig.d_max, lo=0.0, lo_open=True, hi=1.0, unit="m")
    if d_max <= d_min:
        raise ConfigError(file, "calibration.d_max", f"d_max = {d_max!r} is not above d_min = {d_min!r}",
                          "d_min < d_max [m]")
    calibration_mode = c.string("mode", SimConfig.calibration, list(CALIBRATIONS))
    sn = sec["sensors"]
    sensor_model = sn.string("model", SimConfig.sensor, list(SENSOR_MODELS))
    noise_rms = sn.number("noise_rms", SimConfig.noise_rms, lo=0.0, hi=1.0, unit="V")
    seed = sn.integer("seed", SimConfig.seed, 0, 2 ** 63 - 1)
    ct = sec["control"]
    from whap_console.core.strategies.registry import strategy_names

    strategy = ct.string("strategy", SimConfig.strategy, strategy_names())
    from whap_console.core.fusion import ESTIMATES

    estimate = ct.string("estimate", SimConfig.estimate, list(ESTIMATES))
    if ct.has("rate_hz") and ct.has("dt"):
        raise ConfigError(file, "control.dt", "both rate_hz and dt are given", "one of them")
    if ct.has("dt"):
        dt = ct.number("dt", lo=0.0, lo_open=True, hi=1.0, unit="s")
    else:
        rate = ct.number("rate_hz", 1.0 / SimConfig.dt, lo=1.0, hi=100000.0, unit="Hz")
        dt = 1.0 / rate
    command_delay = ct.number("command_delay", SimConfig.command_delay, lo=0.0, hi=10.0, unit="s")
    twist_frame = ct.string("twist_frame", SimConfig.twist_frame, ["world", "tool"])

    # --- input ---
    mapping = None
    i = sec["input"]
    if i.has("mapping"):
        mp = _resolve_path(file, "input.mapping", i.string("mapping"), BUILTIN_MAPPING, "gamepad mapping TOML")
        from whap_console.io.mapping import load_mappings

        load_mappings(mp)  # its errors name the mapping file and field
        mapping = str(mp)

    camera = None
    cam = sec["camera"]
    if cam.has("position") or cam.has("look_at"):
        if not (cam.has("position") and cam.has("look_at")):
            missing = "camera.look_at" if cam.has("position") else "camera.position"
            raise ConfigError(file, missing, "missing", "both camera.position and camera.look_at [m]")
        camera = (cam.vector("position", 3, "m", MAX_SIZE), cam.vector("look_at", 3, "m", MAX_SIZE))
        if np.linalg.norm(camera[0] - camera[1]) < 1e-3:
            raise ConfigError(file, "camera.look_at", "is the camera position", "a point away from the camera")

    obstacles = _parse_obstacles(file, data.get("obstacle", []))
    config = SimConfig(dt=dt, command_delay=command_delay, noise_rms=noise_rms, seed=seed, d_min=d_min,
                       d_max=d_max, calibration=calibration_mode, estimate=estimate, strategy=strategy,
                       twist_frame=twist_frame, urdf=str(urdf), skin=str(skin_path), sensor=sensor_model)
    config.validate(file)
    return Scenario(name=name, description=description, config=config, obstacles=obstacles, start_pose=start_pose,
                    start_pose_name=start_pose_name, input_mapping=mapping, source=file, camera=camera)


def _parse_start_pose(file, v, robot) -> tuple[np.ndarray, str | None]:
    fld = "robot.start_pose"
    expected = f"a named pose ({' | '.join(robot.named_poses)}) or a list of {robot.n} joint values [rad]"
    if isinstance(v, str):
        if v not in robot.named_poses:
            raise ConfigError(file, fld, f"unknown pose '{v}'", expected)
        return robot.named_poses[v].copy(), v
    if not isinstance(v, list) or len(v) != robot.n or not all(_is_num(x) for x in v):
        raise ConfigError(file, fld, f"got {v!r}", expected)
    q = np.array([float(x) for x in v])
    for k, (val, lo, hi, jn) in enumerate(zip(q, robot.q_lower, robot.q_upper, robot.joint_names, strict=False)):
        if not math.isfinite(val):
            raise ConfigError(file, f"{fld}[{k}]", f"{jn} = {val!r}", "a finite number [rad]")
        if not lo <= val <= hi:
            raise ConfigError(file, f"{fld}[{k}]", f"{jn} = {val!r} is outside its limits",
                              f"a value in [{lo:.6g}, {hi:.6g}]")
    return q, None


def _parse_obstacles(file, items) -> list[Obstacle]:
    if isinstance(items, dict):
        raise ConfigError(file, "obstacle", "must be an array of tables", "[[obstacle]] (double brackets)")
    if not isinstance(items, list):
        raise ConfigError(file, "obstacle", f"got {_type(items)}", "[[obstacle]] tables")
    out: list[Obstacle] = []
    names: set[str] = set()
    for k, item in enumerate(items):
        label = f"obstacle #{k + 1}"
        if not isinstance(item, dict):
            raise ConfigError(file, label, f"must be a table, got {_type(item)}", "an [[obstacle]] table")
        if "name" in item:
            if not isinstance(item["name"], str) or not item["name"].strip():
                raise ConfigError(file, f"{label}.name", f"got {item['name']!r}", "a non-empty string")
            name = item["name"]
        else:
            name = f"obstacle_{k + 1}"
        label = f"obstacle '{name}'"
        if name in names:
            raise ConfigError(file, f"{label}.name", "duplicate obstacle name", "unique names")
        names.add(name)
        kind = item.get("type")
        if kind is None:
            raise ConfigError(file, f"{label}.type", "missing", " | ".join(KINDS))
        if not isinstance(kind, str) or kind not in KINDS:
            raise ConfigError(file, f"{label}.type", f"unknown obstacle type {kind!r}", " | ".join(KINDS))
        t = _Table(file, label, item, _COMMON_OBSTACLE_KEYS + _SIZE_KEYS[kind])
        if not t.has("position"):
            raise ConfigError(file, t.f("position"), "missing", "[x, y, z] centre [m]")
        position = t.vector("position", 3, "m", MAX_SIZE)
        rotation = _parse_orientation(t)

        def size(key, default=..., t=t):
            return t.number(key, default, lo=0.0, lo_open=True, hi=MAX_SIZE, unit="m")

        kw: dict[str, Any] = {}
        if kind == "sphere":
            kw["radius"] = size("radius")
        elif kind == "cylinder":
            kw["radius"] = size("radius")
            kw["length"] = size("length")
        elif kind == "box":
            if not t.has("extents"):
                raise ConfigError(file, t.f("extents"), "missing", "[x, y, z] full extents [m], each > 0")
            ext = t.vector("extents", 3, "m")
            if np.any(ext <= 0) or np.any(ext > MAX_SIZE):
                raise ConfigError(file, t.f("extents"), f"got {t.t['extents']!r}",
                                  f"three full extents in (0, {MAX_SIZE}] [m]")
            kw["extents"] = ext
        else:
            kw["extents"] = np.array([size("width"), size("height"), size("thickness", PLATE_THICKNESS_DEFAULT)])
        try:
            out.append(Obstacle(kind, name, position, rotation, **kw))
        except ConfigError as e:
            raise ConfigError(file, e.field, e.problem, e.expected) from None
    return out


def _parse_orientation(t: _Table) -> np.ndarray:
    given = [k for k in _ORIENTATION_KEYS if t.has(k)]
    if len(given) > 1:
        raise ConfigError(t.file, t.f(given[1]), f"orientation given twice ({' and '.join(given)})",
                          "at most one of " + ", ".join(_ORIENTATION_KEYS))
    if not given:
        return np.eye(3)
    key = given[0]
    if key == "axis":
        a = t.vector("axis", 3)
        if np.linalg.norm(a) < 1e-9:
            raise ConfigError(t.file, t.f("axis"), "is a zero vector", "a non-zero [x, y, z] direction")
        return _remember("axis", a, rotation_with_z_along(a))
    if key == "rpy":
        rpy = t.vector("rpy", 3, "rad", 1000.0)
        return _remember("rpy", rpy, rpy_to_matrix(rpy))
    if key == "quaternion_wxyz":
        qv = t.vector("quaternion_wxyz", 4)
        if np.linalg.norm(qv) < 1e-9:
            raise ConfigError(t.file, t.f(key), "is a zero quaternion", "[w, x, y, z], non-zero")
        return _remember("quaternion_wxyz", qv, quaternion_wxyz_to_matrix(qv))
    v = t.t["rotation"]
    expected = "a 3x3 rotation matrix [[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]]"
    if not isinstance(v, list) or len(v) != 3 or not all(
            isinstance(row, list) and len(row) == 3 and all(_is_num(x) for x in row) for row in v):
        raise ConfigError(t.file, t.f(key), f"got {v!r}", expected)
    m = np.array(v, dtype=float)
    if not np.all(np.isfinite(m)) or not np.allclose(m @ m.T, np.eye(3), atol=1e-9) or np.linalg.det(m) < 0:
        raise ConfigError(t.file, t.f(key), "is not a rotation matrix", expected + ", orthonormal, det +1")
    return m


# --------------------------------------------------------------------------------------------- writing


def _s(text: str) -> str:
    """A TOML basic string."""
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _f(x: float) -> str:
    return repr(float(x))


def _vec(v) -> str:
    return "[" + ", ".join(_f(x) for x in np.asarray(v, float).reshape(-1)) + "]"


def _path_text(path: str | None, builtins: dict[str, Path], relative_to: Path | None) -> str | None:
    if path is None:
        return None
    p = Path(path).resolve()
    for key, b in builtins.items():
        if Path(b).resolve() == p:
            return key
    if relative_to is not None:
        try:
            return Path(os.path.relpath(p, Path(relative_to).resolve())).as_posix()
        except ValueError:  # another drive (Windows)
            pass
    return p.as_posix()


def orientation_toml(rot: np.ndarray) -> tuple[str | None, str]:
    """``(key, value text)`` of an orientation form that reproduces ``rot`` bit for bit (``(None, "")`` for the
    identity): the form it was read with (if read from a scenario in this process), else the first exact one of
    ``axis``, ``rpy``, ``quaternion_wxyz``, else the ``rotation`` matrix."""
    rot = np.asarray(rot, float)
    if np.array_equal(rot, np.eye(3)):
        return None, ""
    memo = _ORIENTATION_MEMO.get(rot.tobytes())
    if memo is not None and np.array_equal(_orientation_matrix(*memo), rot):
        return memo[0], _vec(memo[1])
    try:
        if np.array_equal(rotation_with_z_along(rot[:, 2]), rot):
            return "axis", _vec(rot[:, 2])
    except ConfigError:
        pass
    rpy = matrix_to_rpy(rot)
    if np.array_equal(rpy_to_matrix(rpy), rot):
        return "rpy", _vec(rpy)
    quat = matrix_to_quaternion_wxyz(rot)
    if np.array_equal(quaternion_wxyz_to_matrix(quat), rot):
        return "quaternion_wxyz", _vec(quat)
    return "rotation", "[" + ", ".join(_vec(row) for row in rot) + "]"


_HEADER = """\
# whap-console scenario (load: whap-console --scenario FILE; check: whap-console validate FILE).
# Layout: [scenario] name, description | [robot] urdf, skin ("builtin:puma560", "builtin:puma560_rail",
# "builtin:puma560_skin", "builtin:puma560_skin_grid" (the first layout) or paths relative to this file),
# start_pose (named pose or joint values [rad]) |
# [calibration] d_min, d_max [m], mode (on_axis | coverage) | [sensors] noise_rms [V], seed |
# [control] strategy, rate_hz [Hz] (or dt [s]), command_delay [s], twist_frame (world|tool) |
# [input] mapping (gamepad mapping TOML, optional) |
# [[obstacle]] type (sphere|cylinder|box|plate), name, position [m], orientation (axis = local z: cylinder
# axis / plate normal, or rpy [rad] = Rz(y) Ry(p) Rx(r), or quaternion_wxyz, or rotation = 3x3 matrix),
# sizes [m]: sphere radius | cylinder radius, length | box extents [x, y, z] | plate width, height, thickness.
# Full reference: the docstring of whap_console/scenario.py.
"""


def _start_pose_text(sc: Scenario) -> str | None:
    if sc.start_pose_name is not None:
        if sc.start_pose is None:
            return _s(sc.start_pose_name)
        try:
            from whap_console.core.robot_model import RobotModel

            named = RobotModel(sc.config.urdf).named_poses.get(sc.start_pose_name)
        except Exception:
            named = None
        if named is not None and np.array_equal(named, np.asarray(sc.start_pose, float)):
            return _s(sc.start_pose_name)
    if sc.start_pose is None:
        return None
    return _vec(sc.start_pose)


def scenario_to_toml(sc: Scenario, relative_to: str | Path | None = None, header: bool = True) -> str:
    """The scenario as TOML text (floats written with ``repr``: exact).

    Paths equal to a built-in are written as ``builtin:...``; others as absolute paths, or relative to
    ``relative_to`` (a folder) when given (:func:`save_scenario` passes the target's folder).
    """
    cfg = sc.config
    rel = Path(relative_to) if relative_to is not None else None
    out: list[str] = [_HEADER] if header else []
    out += ["[scenario]", f"name = {_s(sc.name)}", f"description = {_s(sc.description or '')}", ""]
    out += ["[robot]", f"urdf = {_s(_path_text(cfg.urdf, BUILTIN_URDF, rel))}",
            f"skin = {_s(_path_text(cfg.skin, BUILTIN_SKIN, rel))}"]
    pose = _start_pose_text(sc)
    if pose is not None:
        out.append(f"start_pose = {pose}")
    out += ["", "[calibration]", f"d_min = {_f(cfg.d_min)}", f"d_max = {_f(cfg.d_max)}",
            f"mode = {_s(cfg.calibration)}", ""]
    out += ["[sensors]"] + ([f"model = {_s(cfg.sensor)}"] if cfg.sensor != SimConfig.sensor else [])
    out += [f"noise_rms = {_f(cfg.noise_rms)}", f"seed = {int(cfg.seed)}", ""]
    out += ["[control]", f"strategy = {_s(cfg.strategy)}"]
    if cfg.estimate != "single":
        out.append(f"estimate = {_s(cfg.estimate)}")
    dt = float(cfg.dt)
    rate = 1.0 / dt
    out.append(f"rate_hz = {_f(rate)}" if 1.0 / rate == dt else f"dt = {_f(dt)}")
    out += [f"command_delay = {_f(cfg.command_delay)}", f"twist_frame = {_s(cfg.twist_frame)}", ""]
    if sc.input_mapping is not None:
        out += ["[input]", f"mapping = {_s(_path_text(sc.input_mapping, BUILTIN_MAPPING, rel))}", ""]
    for o in sc.obstacles:
        out += ["[[obstacle]]", f"type = {_s(o.kind)}", f"name = {_s(o.name)}",
                f"position = {_vec(o.position_in_world)}"]
        key, text = orientation_toml(o.rotation_obstacle_to_world)
        if key == "rotation":
            out.append(f"# axis (local z) ≈ {_vec(np.round(o.rotation_obstacle_to_world[:, 2], 6))}")
        if key is not None:
            out.append(f"{key} = {text}")
        if o.kind == "sphere":
            out.append(f"radius = {_f(o.radius)}")
        elif o.kind == "cylinder":
            out += [f"radius = {_f(o.radius)}", f"length = {_f(o.length)}"]
        elif o.kind == "box":
            out.append(f"extents = {_vec(o.extents)}")
        else:
            out += [f"width = {_f(o.extents[0])}", f"height = {_f(o.extents[1])}",
                    f"thickness = {_f(o.extents[2])}"]
        out.append("")
    return "\n".join(out).rstrip("\n") + "\n"


def save_scenario(sc: Scenario, path: str | Path) -> Path:
    """Write ``sc`` to ``path`` atomically (paths relative to its folder); returns the path."""
    path = Path(path)
    text = scenario_to_toml(sc, relative_to=path.resolve().parent)
    _atomic_write_bytes(path, text.encode("utf-8"))
    return path


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.resolve().parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


# --------------------------------------------------------------------------------------------- simulation


def scenario_from_simulation(sim: Simulation, name: str = "saved", description: str = "") -> Scenario:
    """The simulation's current scene: its config (strategy, frame, seed, ...), obstacles and the arm's current
    configuration as the start pose (by name when it equals a named pose). Call it where the simulation is
    stepped (the console: in the loop thread, via ``loop.post(Call(...))``); for the download, pass the
    result to :func:`scenario_to_toml`."""
    q = np.array(sim.q, dtype=float)
    pose_name = next((k for k, v in sim.robot.named_poses.items() if np.array_equal(v, q)), None)
    return Scenario(name=name, description=description, config=replace(sim.config),
                    obstacles=[o.copy() for o in sim.obstacles], start_pose=q, start_pose_name=pose_name,
                    input_mapping=None, source=None)


def build_simulation(sc: Scenario, **kwargs) -> Simulation:
    """A new :class:`Simulation` of the scenario, at its start pose (``None``: the robot's home).
    ``kwargs`` go to :class:`Simulation` (e.g. ``physics=``)."""
    return Simulation(replace(sc.config), [o.copy() for o in sc.obstacles],
                      q0=None if sc.start_pose is None else np.array(sc.start_pose, float), **kwargs)


def shipped_scenarios() -> list[Path]:
    """The example scenarios shipped with the package (``assets/scenarios/*.toml``), sorted."""
    return sorted(Path(SCENARIO_DIR).glob("*.toml"))


def _obstacle_key(o: Obstacle) -> tuple:
    return (o.kind, o.name, o.position_in_world.tobytes(), o.rotation_obstacle_to_world.tobytes(),
            o.half_sizes().tobytes())


def same_scene(a: Scenario, b: Scenario) -> bool:
    """True if ``a`` and ``b`` describe the same scene bit for bit: config, obstacles (kind, name, pose, the
    sizes that matter for the kind), start pose, input mapping, name and description."""
    def pose(sc):
        return None if sc.start_pose is None else np.asarray(sc.start_pose, float).tobytes()

    return (a.name == b.name and a.description == b.description and a.config == b.config
            and [_obstacle_key(o) for o in a.obstacles] == [_obstacle_key(o) for o in b.obstacles]
            and pose(a) == pose(b) and a.start_pose_name == b.start_pose_name
            and a.input_mapping == b.input_mapping)
