"""The robot: kinematics and Jacobians from a URDF, through pinocchio.

:class:`RobotModel` wraps a pinocchio model of a serial arm (the PUMA 560, optionally on a linear rail):
joint names, limits, frames, named poses. It holds no configuration and is never mutated after construction;
:meth:`RobotModel.kinematics` computes a :class:`~whap_console.core.kinematics.KinematicState` at ``q``
(link placements, joint Jacobians) that is then queried. Joints are identified by their URDF names.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin

from whap_console.core.errors import ConfigError, ModelError
from whap_console.core.kinematics import KinematicState, compute_state
from whap_console.core.paths import PUMA560_RAIL_URDF, PUMA560_URDF

_DEG = math.pi / 180.0

# Named poses of the 6-DOF PUMA 560, [rad]: qz, qr, qs, qn are roboticstoolbox-python 1.5.0's
# ``models.DH.Puma560`` values (the URDF's joint angles are the DH angles θ_i, no offsets; checked by
# tests/test_puma_reference.py).
#   qz: zero angles (upper arm horizontal, forearm up) — wrist singular (q5 = 0)
#   qr: "ready", arm straight up — singular
#   qs: "stretch", arm stretched horizontally — singular
#   qn: "nominal", non-singular (q3 = −180°, within the real arm's joint-3 range [−225°, 45°])
#   home: this project's default start pose, well away from every singularity (elbow 70° from stretched,
#       q5 = −45°, wrist 0.43 m from the joint-1 axis), forearm vertical beside the default pipe.
NAMED_POSES_6DOF: dict[str, np.ndarray] = {
    "qz": np.zeros(6),
    "qr": np.array([0.0, math.pi / 2, -math.pi / 2, 0.0, 0.0, 0.0]),
    "qs": np.array([0.0, 0.0, -math.pi / 2, 0.0, 0.0, 0.0]),
    "qn": np.array([0.0, math.pi / 4, -math.pi, 0.0, math.pi / 4, 0.0]),
    "home": np.array([0.0, 20.0 * _DEG, -20.0 * _DEG, 0.0, -45.0 * _DEG, 0.0]),
}


class RobotModel:
    """A serial arm loaded from a URDF.

    Args:
        urdf_path: the URDF file.
        tool_frame: the frame the operator's twist refers to (default ``tool0``).

    Attributes:
        joint_names: actuated joint names in pinocchio's order, ``n`` of them.
        q_lower, q_upper: ``(n,)`` position limits [rad] ([m] for a prismatic joint).
        qd_max: ``(n,)`` speed limits [rad/s] ([m/s]).
    """

    def __init__(self, urdf_path: str | Path = PUMA560_URDF, tool_frame: str = "tool0"):
        self.urdf_path = Path(urdf_path)
        if not self.urdf_path.is_file():
            raise ConfigError(self.urdf_path, None, "URDF file not found")
        _check_urdf_xml(self.urdf_path)
        try:
            self.model, _ = _quiet_native_stderr(pin.buildModelFromUrdf, str(self.urdf_path))
        except _NativeError as exc:  # pinocchio raises plain RuntimeError/ValueError; urdfdom prints to fd 2
            raise ConfigError(self.urdf_path, None, f"not a valid URDF: {exc}",
                              "a URDF robot with links and joints (parent, child, limits)") from None
        self._spare_data: list = []  # pinocchio Data buffers recycled by dropped KinematicStates
        if self.model.nq != self.model.nv:
            raise ModelError(f"{self.urdf_path}: only revolute/prismatic joints are supported (nq != nv)")
        self.n = self.model.nv
        self.joint_names: list[str] = [self.model.names[i] for i in range(1, self.model.njoints)]
        self.q_lower = np.array(self.model.lowerPositionLimit, dtype=float)
        self.q_upper = np.array(self.model.upperPositionLimit, dtype=float)
        self.qd_max = np.array(self.model.velocityLimit, dtype=float)
        if np.any(self.qd_max <= 0):
            bad = [self.joint_names[i] for i in np.flatnonzero(self.qd_max <= 0)]
            raise ConfigError(self.urdf_path, f"joint {bad[0]}.limit.velocity",
                              f"got {float(self.qd_max[self.joint_names.index(bad[0])])!r}",
                              "a speed limit > 0 [rad/s or m/s]")
        self.joint_is_prismatic = np.array(
            [self.model.joints[i].shortname().startswith("JointModelP") for i in range(1, self.model.njoints)])
        self.link_names = [f.name for f in self.model.frames if f.type == pin.FrameType.BODY]
        if not self.model.existFrame(tool_frame):
            raise ConfigError(self.urdf_path, "tool_frame", f"no frame named '{tool_frame}'",
                              ", ".join(self.link_names))
        self.tool_frame = tool_frame
        self.tool_frame_id = self.model.getFrameId(tool_frame)
        self._frame_ids: dict[str, int] = {}  # filled here once: the model stays read-only afterwards
        for f in self.model.frames:
            self._frame_ids.setdefault(f.name, self.model.getFrameId(f.name))
        self.named_poses = self._build_named_poses()

    # --- constructors -------------------------------------------------------------------------
    @classmethod
    def puma560(cls) -> RobotModel:
        return cls(PUMA560_URDF)

    @classmethod
    def puma560_rail(cls) -> RobotModel:
        return cls(PUMA560_RAIL_URDF)

    def _build_named_poses(self) -> dict[str, np.ndarray]:
        arm = [f"joint{i}" for i in range(1, 7)]
        if all(j in self.joint_names for j in arm):
            poses = {}
            for name, q6 in NAMED_POSES_6DOF.items():
                q = np.zeros(self.n)
                for j, v in zip(arm, q6, strict=False):
                    q[self.joint_names.index(j)] = v
                poses[name] = np.clip(q, self.q_lower, self.q_upper)
            return poses
        return {"zero": np.clip(np.zeros(self.n), self.q_lower, self.q_upper)}

    @property
    def home(self) -> np.ndarray:
        return self.named_poses.get("home", next(iter(self.named_poses.values()))).copy()

    # --- kinematics ---------------------------------------------------------------------------
    def frame_id(self, name: str) -> int:
        fid = self._frame_ids.get(name)
        if fid is None:
            raise ModelError(f"{self.urdf_path}: no link or frame named '{name}' "
                             f"(links: {', '.join(self.link_names)})")
        return fid

    def kinematics(self, q: np.ndarray) -> KinematicState:
        """The :class:`~whap_console.core.kinematics.KinematicState` at ``q`` ``(n,)``: forward kinematics,
        all joint Jacobians and the frame placements, computed once; query it for placements and Jacobians.

        The model is not changed (it holds no configuration): states of one model coexist, in any thread.
        """
        return compute_state(self, q)

    def joint_info(self) -> list[dict]:
        return [dict(name=n, lower=float(lo), upper=float(hi), velocity=float(v),
                     type="prismatic" if p else "revolute")
                for n, lo, hi, v, p in zip(self.joint_names, self.q_lower, self.q_upper, self.qd_max,
                                           self.joint_is_prismatic, strict=False)]


class _NativeError(Exception):
    """A native (C++) loader failed; the message is its first meaningful line."""


def _quiet_native_stderr(fn, *args):
    """Call ``fn(*args)`` with the process's stderr (fd 2) captured, so native libraries (urdfdom) cannot print
    multi-line diagnostics around our one-line error. Returns ``(result, captured text)``; captured text of a
    successful call is written back to stderr. Raises :class:`_NativeError` with the most useful line."""
    import os
    import sys
    import tempfile

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable fd 2 (embedded interpreter): just call
        try:
            return fn(*args), ""
        except Exception as exc:
            msg = str(exc).strip()
            raise _NativeError(msg.splitlines()[0] if msg else type(exc).__name__) from exc
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        error = None
        try:
            result = fn(*args)
        except Exception as exc:
            error = exc
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", errors="replace")
    if error is None:
        if text:
            sys.stderr.write(text)
        return result, text
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("at line ")]
    native = lines[0].removeprefix("Error:").strip() if lines else ""
    own = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
    raise _NativeError(f"{native}; {own}" if native else own)


def _check_urdf_xml(path: Path) -> None:
    """Well-formed XML with a ``<robot>`` root, or a :class:`ConfigError` naming the line."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        line = exc.position[0] if getattr(exc, "position", None) else None
        msg = str(exc).split(":")[0]
        raise ConfigError(path, f"line {line}" if line else None, f"not well-formed XML ({msg})",
                          "a URDF robot description (XML)") from None
    except OSError as exc:
        raise ConfigError(path, None, f"cannot read the URDF ({exc.strerror})") from None
    if root.tag != "robot":
        raise ConfigError(path, f"<{root.tag}>", "the root element is not <robot>", "a URDF <robot> element")


def dh_standard_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """``(4, 4)`` standard DH link transform ``Rz(θ) Tz(d) Tx(a) Rx(α)``."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


PUMA560_DH = dict(d=(0.67183, 0.0, 0.15005, 0.4318, 0.0, 0.0), a=(0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0),
                  alpha=(math.pi / 2, 0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, 0.0))


def puma560_dh_fk(q: np.ndarray) -> np.ndarray:
    """``(4, 4)`` T_0^6 of Corke's standard DH PUMA 560 at ``q`` ``(6,)`` [rad] (roboticstoolbox-python 1.5.0
    ``models.DH.Puma560``'s table: d1 = 0.67183 m, d3 = 0.15005 m, a2 = d4 = 0.4318 m, a3 = 0.0203 m)."""
    t = np.eye(4)
    for i in range(6):
        t = t @ dh_standard_transform(q[i], PUMA560_DH["d"][i], PUMA560_DH["a"][i], PUMA560_DH["alpha"][i])
    return t
