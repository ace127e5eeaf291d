"""Readable labels for the console's controls (pose buttons, strategy selector), the code names kept in hints,
and the warning a named pose gives when it would put the arm near an obstacle.

The GUI shows the readable label; callbacks map it back to the code name with :func:`pose_code` /
:func:`strategy_code` (a code name is accepted too, so scripts and tests may send either).
"""

from __future__ import annotations

import threading

import numpy as np

from whap_console.core.strategies.registry import DEFAULT_STRATEGY, STRATEGIES, strategy_names

#: code name -> readable label of the named poses (roboticstoolbox's Puma560 poses + the console's home)
POSE_LABELS = {
    "qz": "zero (qz)",
    "qr": "ready (qr)",
    "qs": "stretch (qs)",
    "qn": "nominal (qn)",
    "home": "home",
}

#: code name -> short readable label of the strategies (the registry's long description goes in the hint)
STRATEGY_LABELS = {
    "whap_hold": "WHAP hold (default)",
    "whap": "WHAP filter, Eq. 14",
    "whap_eq8": "WHAP conservative, Eq. 8",
    "whap_eq17": "WHAP weighted, Eq. 17",
    "whap_edge_guard": "WHAP + edge guard",
    "uniform_slowdown": "Uniform slowdown (MoveIt Servo)",
    "uniform_slowdown_matched": "Uniform slowdown, θ = d_max",
    "qp_damper": "QP velocity damper",
    "ls_repulsion": "LS repulsion, Eq. 3",
    "none": "None (raw command)",
}


#: code name -> readable label of the distance estimates (``SimConfig.estimate``, issue 15 §2)
ESTIMATE_LABELS = {
    "single": "single sensor, Eq. 9 (paper)",
    "fusion": "neighbour fusion (beyond the paper)",
}
ESTIMATE_HINT = ("How the controller turns readings into distances: `single` — each sensor's own Eq. 9 estimate "
                 "(the paper's); `fusion` — the neighbour-fusion estimate of the obstacle's gap to the face, never "
                 "farther than `single` (core/fusion.py).")


def estimate_label(code: str) -> str:
    return ESTIMATE_LABELS.get(code, code)


def estimate_code(label: str) -> str:
    """The estimate code name of a selector label (or of a code name)."""
    return next((code for code, text in ESTIMATE_LABELS.items() if label == text), label)


def pose_label(code: str) -> str:
    return POSE_LABELS.get(code, code)


def pose_code(label: str) -> str:
    """The pose code name of a button label (or of a code name)."""
    for code, text in POSE_LABELS.items():
        if label == text:
            return code
    return label


def strategy_label(code: str) -> str:
    """Readable label of strategy ``code``; a strategy without one (e.g. registered by the user) keeps its name,
    and the default is marked "(default)"."""
    text = STRATEGY_LABELS.get(code, code)
    if code == DEFAULT_STRATEGY and "(default)" not in text:
        text += " (default)"
    return text


def strategy_code(label: str) -> str:
    """The strategy code name of a selector label (or of a code name)."""
    for code in strategy_names():
        if label == strategy_label(code):
            return code
    return label


def strategy_options() -> tuple[str, ...]:
    return tuple(strategy_label(n) for n in strategy_names())


def strategy_hint() -> str:
    """Tooltip of the strategy selector: every label with its code name and description."""
    return "; ".join(f"{strategy_label(n)} = `{n}`: {STRATEGIES[n][0]}" for n in strategy_names())


def pose_hint(codes) -> str:
    return "Named poses (code names): " + ", ".join(f"{pose_label(c)} = {c}" for c in codes) + \
        ". A pose that puts the arm within d_max of an obstacle warns first."


def pose_clearance(robot, obstacles, q) -> float:
    """Ground-truth minimum link↔obstacle clearance [m] of the arm at joint values ``q`` (coal, its own
    :class:`~whap_console.core.clearance.ClearanceModel`, never the simulation's); ``inf`` without obstacles."""
    from whap_console.core.clearance import ClearanceModel

    if not obstacles:
        return float("inf")
    with _models_lock:
        model = _models.get(id(robot))
        if model is None or model.robot is not robot:
            model = _models[id(robot)] = ClearanceModel(robot)
        model.set_obstacles(list(obstacles))
        return float(model.compute(robot.kinematics(np.asarray(q, float))).minimum())


_models: dict = {}  # one ClearanceModel per robot model, for pose_clearance (callbacks of any thread)
_models_lock = threading.Lock()


def pose_warning(robot, obstacles, q, d_max: float, code: str) -> str | None:
    """A one-line warning when pose ``code`` (joint values ``q``) puts the arm within ``d_max`` [m] of an
    obstacle (the teleport skips the WHAP slowdown), else None."""
    c = pose_clearance(robot, obstacles, q)
    if not np.isfinite(c) or c > d_max:
        return None
    where = "in contact with" if c <= 0 else f"{c * 1000:.0f} mm from"
    return (f"Pose {pose_label(code)} puts the arm {where} an obstacle (inside d_max {d_max * 1000:.0f} mm): "
            "the jump skips the WHAP slowdown. Press the pose again to go there anyway.")
