"""Kinematic edge cases of the real PUMA 560 model through the whole controller (differential IK + WHAP filter +
limit enforcement): 10,000 random configurations — among them exactly singular ones (wrist q5 = 0, elbow
stretched or folded, shoulder), ones exactly at joint limits, and double singularities — with random twists
from zero to absurdly large, in the world and the tool frame, with and without obstacles seen by the sensors.

Checked for every one: no NaN, every joint speed within its limit, never a step past a joint limit (a joint
at a limit never moves further out). From every singular configuration some commanded twist drives the arm
out: the smallest singular value of ``J_e`` grows within a few control periods.

The singular configurations are found numerically on the model itself (not from textbook formulas):
``det J_e`` of the PUMA factors into an elbow term (q3 only), a shoulder term (q2, q3) and ``sin q5``, so each
is a root of ``det J_e`` along one joint, refined by bisection to machine precision.
"""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

from whap_console.core.control_step import Controller
from whap_console.core.differential_ik import reference_joint_velocity
from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_physics import SensorPhysics, calibrate
from whap_console.core.sensor_skin import load_skin
from whap_console.core.strategies.registry import strategy_names

N_CONFIGS = 10_000
DT = 0.01
ROBOT = RobotModel.puma560()
SKIN = load_skin()
CAL = calibrate(SensorPhysics(), SKIN.count)
V_FAR = SensorPhysics().v_far
LO, HI, QD_MAX = ROBOT.q_lower, ROBOT.q_upper, ROBOT.qd_max


def jacobian(q: np.ndarray, frame: str = "world") -> np.ndarray:
    return ROBOT.kinematics(np.asarray(q, float)).ee_jacobian(frame)


def sigma_min(q: np.ndarray) -> float:
    return float(np.linalg.svd(jacobian(q), compute_uv=False)[-1])


def det_along(q: np.ndarray, j: int, x: float) -> float:
    qq = np.array(q, float)
    qq[j] = x
    return float(np.linalg.det(jacobian(qq)))


def bisect_root(f, a: float, b: float) -> float:
    fa = f(a)
    assert fa * f(b) < 0.0
    for _ in range(200):
        mid = 0.5 * (a + b)
        fm = f(mid)
        if fm == 0.0 or mid in (a, b):
            return mid
        if (fm < 0.0) == (fa < 0.0):
            a, fa = mid, fm
        else:
            b = mid
    return 0.5 * (a + b)


def roots_along(q: np.ndarray, j: int, grid: int = 721) -> list[float]:
    """All roots of ``det J_e`` along joint ``j`` within its limits (the others fixed at ``q``)."""
    xs = np.linspace(LO[j], HI[j], grid)
    ds = np.array([det_along(q, j, x) for x in xs])
    out = []
    for k in np.flatnonzero(np.sign(ds[:-1]) * np.sign(ds[1:]) < 0):
        out.append(bisect_root(lambda x: det_along(q, j, x), xs[k], xs[k + 1]))
    return out


# --- the exact singularities of this model -----------------------------------------------------------
_GENERIC = np.array([0.3, 0.4, 0.2, 0.5, -0.7, 0.1])


def elbow_term(q3: float) -> float:
    """``z₂ · ((p − o₂) × (p − o₃))``: zero when joint 2's axis, joint 3's axis and the wrist centre ``p`` lie
    in one plane (the 2×2 planar Jacobian of the wrist centre by q2, q3 is singular). Independent of q2."""
    q = _GENERIC.copy()
    q[2] = q3
    kin = ROBOT.kinematics(q)
    r2, o2 = kin.rotation_translation("link2")
    _, o3 = kin.rotation_translation("link3")
    _, p = kin.rotation_translation("link5")  # joints 4, 5, 6 intersect here
    return float(r2[:, 2] @ np.cross(p - o2, p - o3))


def _elbow_roots() -> list[float]:
    xs = np.linspace(LO[2], HI[2], 721)
    es = np.array([elbow_term(x) for x in xs])
    return [bisect_root(elbow_term, xs[k], xs[k + 1]) for k in np.flatnonzero(np.sign(es[:-1]) * np.sign(es[1:]) < 0)]


#: elbow singularities of this model within the real arm's q3 range [−225°, 45°]: stretched (≈ −87.3°) only — the
#: folded one (≈ +92.7°, or −267.3°) lies outside it (as a2 = d4 the folded arm would also put the wrist centre on
#: joint 2's axis)
ELBOW_Q3 = _elbow_roots()


def test_the_singularities_found_are_the_puma_ones():
    a3, d4 = 0.0203, 0.4318
    # elbow stretched and folded: the wrist centre on the line through joints 2 and 3
    roots = [s * math.pi / 2 + math.atan2(a3, d4) + k * 2 * math.pi for s in (-1, 1) for k in (-1, 0, 1)]
    expected = sorted(r for r in roots if LO[2] <= r <= HI[2])
    assert len(ELBOW_Q3) == len(expected) == 1  # stretched only: folded is beyond q3's real range
    assert np.allclose(sorted(ELBOW_Q3), expected, atol=1e-9)
    # shoulder: in-plane reach of the wrist centre from the joint-1 axis is zero, i.e. the wrist centre is at
    # exactly the shoulder offset d3 = 0.15005 m from the joint-1 axis (with the offset it can never be on it)
    q = _GENERIC.copy()
    q[1] = roots_along(q, 1)[0]
    _, wc = ROBOT.kinematics(q).rotation_translation("link5")
    assert math.hypot(wc[0], wc[1]) == pytest.approx(0.15005, abs=1e-9)
    assert sigma_min(q) < 1e-9


def _random_configs(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``(count, 6)`` configurations and their kind labels (0 random, 1 wrist, 2 elbow, 3 shoulder, 4 at
    limits, 5 wrist + elbow)."""
    kinds = rng.choice(6, size=count, p=[0.5, 0.1, 0.1, 0.1, 0.15, 0.05])
    q = rng.uniform(LO, HI, size=(count, 6))
    wrist = (kinds == 1) | (kinds == 5)
    q[wrist, 4] = 0.0
    elbow = (kinds == 2) | (kinds == 5)
    q[elbow, 2] = rng.choice(ELBOW_Q3, size=int(elbow.sum()))
    for r in np.flatnonzero(kinds == 3):  # shoulder: a root along q2 (resample q3 until one exists)
        for _ in range(50):
            roots = roots_along(q[r], 1, grid=61)
            if roots:
                q[r, 1] = roots[rng.integers(len(roots))]
                break
            q[r, 2] = rng.uniform(LO[2], HI[2])
        else:
            kinds[r] = 0
    at_limit = kinds == 4
    pick = rng.random((count, 6)) < 0.4
    side = rng.random((count, 6)) < 0.5
    q = np.where(at_limit[:, None] & pick & side, HI, q)
    q = np.where(at_limit[:, None] & pick & ~side, LO, q)
    return q, kinds


def _random_twists(rng, count):
    scale = rng.choice([0.0, 1e-9, 0.05, 0.5, 5.0, 1e3], size=count)
    return rng.normal(size=(count, 6)) * scale[:, None]


def _random_readings(rng, count):
    """Mostly free space; a third with a few sensors seeing something (down to below c_min)."""
    c = np.full((count, SKIN.count), V_FAR) + rng.normal(0.0, 0.003, size=(count, SKIN.count))
    near = rng.random(count) < 0.33
    mask = near[:, None] & (rng.random((count, SKIN.count)) < 0.2)
    return np.where(mask, rng.uniform(CAL.c_min - 0.1, V_FAR, size=(count, SKIN.count)), c)


@pytest.mark.slow  # sweeps; the fast lane keeps the singularity and limit tests
def test_10000_configurations_no_nan_speeds_within_limits_no_step_past_a_limit():
    rng = np.random.default_rng(20240607)
    q, kinds = _random_configs(rng, N_CONFIGS)
    twists = _random_twists(rng, N_CONFIGS)
    readings = _random_readings(rng, N_CONFIGS)
    ctrl = {f: Controller(ROBOT, SKIN, CAL, "whap", DT, f) for f in ("world", "tool")}
    qd_ref = np.empty((N_CONFIGS, 6))
    qd_f = np.empty((N_CONFIGS, 6))
    for k in range(N_CONFIGS):
        out = ctrl["world" if k % 2 == 0 else "tool"].step(q[k], twists[k], readings[k])
        qd_ref[k], qd_f[k] = out.qd_ref, out.qd_filtered
    assert np.isin([0, 1, 2, 3, 4, 5], kinds).all()
    for name, qd in (("q̇_r", qd_ref), ("q̇_f", qd_f)):
        assert np.isfinite(qd).all(), name
        assert (np.abs(qd) <= QD_MAX * (1 + 1e-12)).all(), name
        q_next = q + qd * DT
        assert (q_next <= HI + 1e-12).all() and (q_next >= LO - 1e-12).all(), name
        assert (qd[q >= HI] <= 0.0).all() and (qd[q <= LO] >= 0.0).all(), name
    # the singular ones still move when asked to (the damped inverse is not a full stop)
    moving = (np.abs(twists).max(axis=1) >= 0.05) & (kinds > 0) & (kinds < 4)
    assert (np.abs(qd_ref[moving]).max(axis=1) > 0).mean() > 0.99


@pytest.mark.parametrize("strategy", strategy_names())
def test_every_strategy_keeps_the_limits_at_edge_configurations(strategy):
    rng = np.random.default_rng(zlib.crc32(strategy.encode()))
    count = 300
    q, _ = _random_configs(rng, count)
    twists = _random_twists(rng, count)
    readings = _random_readings(rng, count)
    c = Controller(ROBOT, SKIN, CAL, strategy, DT, "world")
    for k in range(count):
        qd = c.step(q[k], twists[k], readings[k]).qd_filtered
        assert np.isfinite(qd).all()
        assert (np.abs(qd) <= QD_MAX * (1 + 1e-12)).all()
        q_next = q[k] + qd * DT
        assert (q_next <= HI + 1e-12).all() and (q_next >= LO - 1e-12).all()


def _drive(q: np.ndarray, twist: np.ndarray, steps: int) -> np.ndarray:
    """Integrate the differential IK for ``steps`` periods with a constant world twist."""
    q = q.copy()
    for _ in range(steps):
        J = jacobian(q)
        qd = reference_joint_velocity(J, twist, q=q, q_lower=LO, q_upper=HI, qd_max=QD_MAX, dt=DT).qd
        q = np.clip(q + qd * DT, LO, HI)
    return q


def _escape_twists(q: np.ndarray, rng: np.random.Generator):
    """Candidate operator twists, best guess first: the end-effector motion of the single-joint motion that
    raises σ_min most, then the ± unit twists, then random ones."""
    s0 = sigma_min(q)
    h = 1e-4
    gains = []
    for j in range(6):
        for s in (1.0, -1.0):
            qq = q.copy()
            qq[j] = np.clip(qq[j] + s * h, LO[j], HI[j])
            gains.append((sigma_min(qq) - s0, j, s))
    gains.sort(reverse=True)
    J = jacobian(q)
    for _, j, s in gains[:3]:
        e = np.zeros(6)
        e[j] = s * 0.5
        tw = J @ e
        yield tw / max(np.linalg.norm(tw[:3]) / 0.2, np.linalg.norm(tw[3:]) / 0.5, 1e-12)
    for k in range(6):
        for s in (1.0, -1.0):
            tw = np.zeros(6)
            tw[k] = s * (0.2 if k < 3 else 0.5)
            yield tw
    for _ in range(10):
        tw = rng.normal(size=6)
        yield tw * np.r_[0.2, 0.2, 0.2, 0.5, 0.5, 0.5] / np.linalg.norm(tw)


@pytest.mark.slow  # sweeps; the fast lane keeps the singularity and limit tests
def test_from_every_singular_configuration_some_twist_drives_the_arm_out():
    """σ_min of ``J_e`` rises from round-off (≤ 1e-8) to ≥ 1e-4 within 10 periods (0.1 s) — or within 40 for
    the few configurations where the folded elbow (a higher-order singularity: a2 = d4 also puts the wrist
    centre on joint 2's axis) coincides with the wrist singularity, where σ_min grows only quadratically."""
    rng = np.random.default_rng(7)
    q, kinds = _random_configs(rng, 3000)
    singular = q[(kinds > 0) & (kinds < 4) | (kinds == 5)]
    singular = singular[[sigma_min(x) < 1e-8 for x in singular]]  # exactly singular
    assert len(singular) > 500
    failures = []
    slow = 0
    for x in singular:
        if any(sigma_min(_drive(x, tw, 10)) >= 1e-4 for tw in _escape_twists(x, rng)):
            continue
        slow += 1
        if not any(sigma_min(_drive(x, tw, 40)) >= 1e-4 for tw in _escape_twists(x, rng)):
            failures.append(x)
    assert not failures, f"{len(failures)} singular configurations could not be left, e.g. {failures[0]}"
    assert slow < 0.05 * len(singular)
