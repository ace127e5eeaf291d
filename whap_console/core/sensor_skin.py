"""The WHAP sensor skin: where each proximity sensor sits on the arm and which way it looks.

The skin is a human-editable TOML file beside the URDF (``assets/urdf/puma560_skin.toml``)::

    [skin]
    disc_diameter = 0.020        # [m]
    ring_inner_diameter = 0.030  # [m]
    ring_width = 0.004           # [m]

    [[sensor]]
    name = "L2_s0"
    link = "link2"               # a URDF link name
    position = [x, y, z]         # centre in the link frame [m]
    normal = [nx, ny, nz]        # outward unit normal (approach vector a_i of Eq. 16), link frame

:func:`load_skin` validates it and names the file, the sensor and the field of any error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from whap_console.core import fast_sensor_kernels as _fsk
from whap_console.core.constants import DISC_DIAMETER, RING_INNER_DIAMETER, RING_WIDTH
from whap_console.core.errors import ConfigError
from whap_console.core.paths import PUMA560_SKIN
from whap_console.core.toml_reader import read_toml

MAX_COORDINATE = 20.0  #: [m] bound on a sensor's link-frame coordinates (the file is in metres)
SURFACE_TOLERANCE = 0.005  #: [m] how far a sensor centre may lie from its link's collision surface


@dataclass
class SensorSkin:
    """``m`` sensors grouped by parent link.

    Attributes:
        names: ``m`` unique sensor names.
        link_names: ``m`` parent link names.
        position_in_link: ``(m, 3)`` sensor centres in their link frame [m].
        normal_in_link: ``(m, 3)`` outward unit normals in their link frame.
        disc_diameter, ring_inner_diameter, ring_width: electrode geometry [m].
        source: the file it came from (or ``None``).
    """

    names: list[str]
    link_names: list[str]
    position_in_link: np.ndarray
    normal_in_link: np.ndarray
    disc_diameter: float = DISC_DIAMETER
    ring_inner_diameter: float = RING_INNER_DIAMETER
    ring_width: float = RING_WIDTH
    source: str | None = None
    links: list[str] = field(init=False)
    link_index: np.ndarray = field(init=False, repr=False)
    indices_by_link: dict[str, np.ndarray | slice] = field(init=False)

    def __post_init__(self) -> None:
        self.position_in_link = np.asarray(self.position_in_link, dtype=float).reshape(-1, 3)
        self.normal_in_link = np.asarray(self.normal_in_link, dtype=float).reshape(-1, 3)
        self.links = list(dict.fromkeys(self.link_names))
        #: ``(m,)`` index of each sensor's link in :attr:`links` (the compiled sensor model's)
        self.link_index = np.array([self.links.index(n) for n in self.link_names], dtype=np.int64)
        self.indices_by_link = {}
        for l in self.links:
            idx = np.array([i for i, n in enumerate(self.link_names) if n == l], dtype=int)
            # contiguous groups index as slices (views, several times faster on the hot path)
            contiguous = idx.size and np.array_equal(idx, np.arange(idx[0], idx[-1] + 1))
            self.indices_by_link[l] = slice(int(idx[0]), int(idx[-1]) + 1) if contiguous else idx
        self._stacked = None  # world_poses' per-link stacks, built on first use (_stacked_in_link)
        self._frames = None  # (robot model, links, their frame ids): world_poses' compiled path

    def _stacked_in_link(self):
        """Per link ``(name, slice, (2, m_l, 3) positions and normals in the link)`` when every link's sensors are
        one slice (world_poses' fast path), else None; rebuilt if ``position_in_link`` or ``normal_in_link`` is
        reassigned (the arrays themselves are read-only by convention, like the rest of the skin)."""
        return self._stacks()[2]

    def _stacks(self):
        """``(position_in_link, normal_in_link, per-link stacks or None, compiled or None)``: the per-link stacks
        of :meth:`_stacked_in_link` and, where the compiled world poses give numpy's bits for these link sizes
        (:func:`~whap_console.core.fast_sensor_kernels.world_poses_match_numpy`), their arguments ``(links,
        (2, m, 3) positions and normals in their links, link_start (L + 1,))``."""
        st = self._stacked
        if st is None or st[0] is not self.position_in_link or st[1] is not self.normal_in_link:
            per_link = compiled = None
            if all(isinstance(ix, slice) for ix in self.indices_by_link.values()):
                per_link = [(l, ix, np.stack([self.position_in_link[ix], self.normal_in_link[ix]]))
                            for l, ix in self.indices_by_link.items()]
                starts = [ix.start for _, ix, _ in per_link]
                if (_fsk.AVAILABLE and sorted(starts) == starts and per_link and starts[0] == 0
                        and _fsk.world_poses_match_numpy({ix.stop - ix.start for _, ix, _ in per_link})):
                    compiled = (tuple(l for l, _, _ in per_link),
                                np.ascontiguousarray(np.stack([self.position_in_link, self.normal_in_link])),
                                np.array(starts + [per_link[-1][1].stop], dtype=np.int64))
            st = self._stacked = (self.position_in_link, self.normal_in_link, per_link, compiled)
        return st

    @property
    def count(self) -> int:
        return len(self.names)

    @property
    def ring_outer_radius(self) -> float:
        return self.ring_inner_diameter / 2 + self.ring_width

    def world_poses(self, kin) -> tuple[np.ndarray, np.ndarray]:
        """Sensor centres ``(m, 3)`` [m] and outward normals ``(m, 3)`` in the world frame at the kinematic
        state ``kin`` (:meth:`RobotModel.kinematics(q) <whap_console.core.robot_model.RobotModel.kinematics>`),
        computed once per state and skin and then memoised on the state: treat them as read-only.
        """
        memo = getattr(kin, "memo", None)
        if memo is not None:  # memoised on the state (the sensor model and the controller share it)
            poses = memo.get(id(self))
            if poses is not None and poses[0] is self:
                return poses[1], poses[2]
        _, _, stacked, compiled = self._stacks()
        if compiled is not None:  # one compiled call, bit for bit the numpy form below (fast_sensor_kernels)
            links, in_link, link_start = compiled
            robot = kin.robot
            frames = self._frames
            if frames is None or frames[0] is not robot or frames[1] is not links:  # the links' frames in this model
                frames = self._frames = (robot, links, tuple(robot.frame_id(link) for link in links))
            both = np.empty(in_link.shape)  # (2, m, 3)
            _fsk.skin_world_poses_homogeneous(in_link, link_start, kin.placements_homogeneous(frames[2]), both)
            pos, nrm = both
        elif stacked is not None:  # each link's sensors in one slice: both products of a link in one call
            both = np.empty((2, self.count, 3))
            for link, idx, in_link in stacked:
                rot, trans = kin.rotation_translation(link)
                # a stack of two (m_l, 3) @ (3, 3) products, each the BLAS call of the lines below, bit for bit
                out = both[:, idx, :]
                np.matmul(in_link, rot.T[None], out=out)
                out[0] += trans
            pos, nrm = both[0], both[1]
        else:
            both = None
            pos = np.empty((self.count, 3))
            for link, idx in self.indices_by_link.items():
                rot, trans = kin.rotation_translation(link)
                pos[idx] = self.position_in_link[idx] @ rot.T + trans
            nrm = self._normals(kin)
        if memo is not None:
            memo[id(self)] = (self, pos, nrm, both)
        return pos, nrm

    def stacked_world_poses(self, kin) -> np.ndarray | None:
        """``(2, m, 3)``: :meth:`world_poses`' positions ``[0]`` [m] and normals ``[1]`` at ``kin`` as the one array
        they are views of, if :meth:`world_poses` was called at ``kin`` and made them so (else None). Read-only."""
        poses = kin.memo.get(id(self)) if getattr(kin, "memo", None) is not None else None
        if poses is not None and poses[0] is self:
            return poses[3]
        return None

    def normals_in_world(self, kin) -> np.ndarray:
        """Outward unit normals ``(m, 3)`` in the world frame at the kinematic state ``kin`` (memoised on the
        state with :meth:`world_poses`: treat as read-only)."""
        memo = getattr(kin, "memo", None)
        if memo is not None:
            poses = memo.get(id(self))
            if poses is not None and poses[0] is self:
                return poses[2]
        return self._normals(kin)

    def _normals(self, kin) -> np.ndarray:
        nrm = np.empty((self.count, 3))
        for link, idx in self.indices_by_link.items():
            rot, _ = kin.rotation_translation(link)
            nrm[idx] = self.normal_in_link[idx] @ rot.T
        return nrm

    def check_links(self, robot) -> None:
        """Raise :class:`ConfigError` if a sensor names a link the robot does not have."""
        for i, link in enumerate(self.link_names):
            if link not in robot.link_names:
                raise ConfigError(self.source, f"sensor '{self.names[i]}'.link", f"unknown link '{link}'",
                                  " | ".join(robot.link_names))

    def check_on_surface(self, robot, clearance_model=None, tolerance: float = SURFACE_TOLERANCE) -> np.ndarray:
        """Raise :class:`ConfigError` if a sensor centre lies more than ``tolerance`` [m] from its link's surface.

        Beyond the paper (its sensors are glued to the arm): a sensor 5 m from its link would read "nothing
        near" forever without any fault, so a skin must put every sensor on the collision geometry of its
        link, facing out (coal, via :meth:`whap_console.core.clearance.ClearanceModel.surface_distances`). The
        distance does not depend on the configuration (the sensor is fixed in its link frame); links without
        collision geometry are not checked. Returns the distances ``(m,)`` [m] (NaN: unchecked).
        """
        self.check_links(robot)
        if clearance_model is None:
            from whap_console.core.clearance import ClearanceModel

            clearance_model = ClearanceModel(robot)
        far = np.flatnonzero(~np.all(np.abs(self.position_in_link) <= MAX_COORDINATE, axis=1))
        if far.size:
            i = int(far[0])
            raise ConfigError(self.source, f"sensor '{self.names[i]}'.position",
                              f"{self.position_in_link[i].tolist()} is not on link '{self.link_names[i]}'",
                              f"a point on the link's surface (within {tolerance * 1000:g} mm)")
        kin = robot.kinematics(robot.home)
        pos, nrm = self.world_poses(kin)
        d = clearance_model.surface_distances(pos, nrm, self.link_names, kin, probe=tolerance)
        bad = np.flatnonzero(d > tolerance)
        if bad.size:
            i = int(bad[np.argmax(d[bad])])
            raise ConfigError(self.source, f"sensor '{self.names[i]}'.position",
                              f"lies {d[i] * 1000:.4g} mm from the surface of link '{self.link_names[i]}'",
                              f"a point on the link's collision surface (within {tolerance * 1000:g} mm)")
        return d

    def to_toml(self) -> str:
        lines = ["[skin]", f"disc_diameter = {self.disc_diameter}",
                 f"ring_inner_diameter = {self.ring_inner_diameter}", f"ring_width = {self.ring_width}", ""]
        for n, l, p, a in zip(self.names, self.link_names, self.position_in_link, self.normal_in_link, strict=False):
            lines += ["[[sensor]]", f'name = "{n}"', f'link = "{l}"',
                      "position = [" + ", ".join(f"{v:.9g}" for v in p) + "]",
                      "normal = [" + ", ".join(f"{v:.9g}" for v in a) + "]", ""]
        return "\n".join(lines)


def _vec3(file, where: str, value) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 3 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise ConfigError(file, where, f"got {value!r}", "a list of three numbers")
    arr = np.array(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(file, where, f"got {value!r}", "three finite numbers")
    if np.any(np.abs(arr) > MAX_COORDINATE):
        raise ConfigError(file, where, f"implausibly large {value!r}",
                          f"values within ±{MAX_COORDINATE} m of the link frame (metres, not millimetres)")
    return arr


def parse_skin(data: dict, source: str | None = None) -> SensorSkin:
    """Build a :class:`SensorSkin` from parsed TOML ``data``; errors name ``source``, the sensor, the field."""
    skin = data.get("skin", {})
    if not isinstance(skin, dict):
        raise ConfigError(source, "skin", "must be a table")
    geom = {}
    for key, default in (("disc_diameter", DISC_DIAMETER), ("ring_inner_diameter", RING_INNER_DIAMETER),
                         ("ring_width", RING_WIDTH)):
        v = skin.get(key, default)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
            raise ConfigError(source, f"skin.{key}", f"got {v!r}", "a positive number in metres")
        geom[key] = float(v)
    sensors = data.get("sensor")
    if not isinstance(sensors, list) or not sensors:
        raise ConfigError(source, "sensor", "no [[sensor]] entries", "one [[sensor]] table per sensor")
    names, links, pos, nrm = [], [], [], []
    allowed = {"name", "link", "position", "normal"}
    for k, s in enumerate(sensors):
        label = f"sensor #{k + 1}"
        if not isinstance(s, dict):
            raise ConfigError(source, label, "must be a table")
        name = s.get("name")
        if not isinstance(name, str) or not name:
            raise ConfigError(source, f"{label}.name", f"got {name!r}", "a non-empty string")
        label = f"sensor '{name}'"
        if name in names:
            raise ConfigError(source, f"{label}.name", "duplicate sensor name", "unique names")
        extra = set(s) - allowed
        if extra:
            raise ConfigError(source, f"{label}.{sorted(extra)[0]}", "unknown field", " | ".join(sorted(allowed)))
        link = s.get("link")
        if not isinstance(link, str) or not link:
            raise ConfigError(source, f"{label}.link", f"got {link!r}", "a URDF link name")
        if "position" not in s:
            raise ConfigError(source, f"{label}.position", "missing", "[x, y, z] in metres")
        if "normal" not in s:
            raise ConfigError(source, f"{label}.normal", "missing", "[nx, ny, nz] unit vector")
        p = _vec3(source, f"{label}.position", s["position"])
        a = _vec3(source, f"{label}.normal", s["normal"])
        norm = float(np.linalg.norm(a))
        if abs(norm - 1.0) > 1e-3:
            raise ConfigError(source, f"{label}.normal", f"has length {norm:.4g}", "a unit vector")
        names.append(name)
        links.append(link)
        pos.append(p)
        nrm.append(a / norm)
    return SensorSkin(names, links, np.array(pos), np.array(nrm), source=source, **geom)


def load_skin(path: str | Path = PUMA560_SKIN) -> SensorSkin:
    """Load and validate a skin TOML file (:func:`whap_console.core.toml_reader.read_toml`: a missing, unreadable,
    malformed or absurdly nested file is one :class:`ConfigError`)."""
    try:
        data = read_toml(path, "a sensor skin TOML file")
    except ConfigError as e:
        if e.field is None and not Path(path).is_file():
            raise ConfigError(path, None, f"cannot read skin file ({e.problem})", e.expected) from None
        raise
    return parse_skin(data, str(path))
