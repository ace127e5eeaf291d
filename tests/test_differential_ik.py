"""Differential IK (Eq. 1, 4, 17): inverse, damped least squares near singularities, joint limits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import examples

from whap_console.core.differential_ik import (
    IkInputError,
    IkResult,
    damping_from_sigma,
    reference_joint_velocity,
    weighted_pseudo_inverse_velocity,
)
from whap_console.core.errors import WhapError

SETTINGS = settings(max_examples=examples(120), deadline=None)
seeds = st.integers(0, 2**32 - 1)


def free_limits(n, qd_max=1e6):
    """Keyword arguments with no position limit in reach and speed limits out of the way."""
    return dict(q=np.zeros(n), q_lower=np.full(n, -np.inf), q_upper=np.full(n, np.inf), qd_max=np.full(n, qd_max),
                dt=0.01)


def with_singular_values(rng, s, n):
    """A ``(6, n)`` matrix ``U diag(s) Vᵀ`` with random orthonormal ``U``, ``V``."""
    k = len(s)
    U, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return U[:, :k] @ np.diag(s) @ V[:, :k].T


def singular_jacobian(rng, n):
    """An exactly rank-deficient ``(6, n)`` Jacobian of one of several kinds."""
    kind = rng.integers(4)
    if kind == 0:  # low-rank product
        r = rng.integers(0, min(6, n))
        J = rng.normal(size=(6, r)) @ rng.normal(size=(r, n))
    elif kind == 1:  # zero columns (joints that do not move the end effector)
        J = rng.normal(size=(6, n))
        J[:, rng.choice(n, size=rng.integers(1, n + 1), replace=False)] = 0.0
        if n > 6:
            J[:, : n - 5] = 0.0  # make sure the rank drops below 6
    elif kind == 2 and n >= 2:  # duplicated column (aligned joint axes, e.g. wrist singularity)
        J = rng.normal(size=(6, n))
        J[:, 1] = J[:, 0]
        if n > 6:
            J[:, 2:n - 4] = J[:, :1]
    else:  # the zero matrix (also kind 2 for a single joint)
        J = np.zeros((6, n))
    assert np.linalg.matrix_rank(J) < 6
    return J


# ---------------------------------------------------------------- Eq. 4 away from singularities


@SETTINGS
@given(seed=seeds)
def test_six_joints_is_the_inverse(seed):
    rng = np.random.default_rng(seed)
    J = with_singular_values(rng, rng.uniform(0.2, 2.0, 6), 6)
    x = rng.normal(size=6)
    r = reference_joint_velocity(J, x, **free_limits(6))
    np.testing.assert_allclose(r.qd, np.linalg.solve(J, x), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(J @ r.qd, x, atol=1e-9)
    assert r.damping == 0.0 and not r.near_singular and r.scaled_by == 1.0
    assert not r.limited_joints.any()
    assert r.manipulability == pytest.approx(abs(np.linalg.det(J)), rel=1e-9)


@pytest.mark.parametrize("n", [7, 5, 3])
def test_other_joint_counts_use_the_pseudo_inverse(n):
    rng = np.random.default_rng(n)
    s = rng.uniform(0.3, 2.0, min(6, n))
    J = with_singular_values(rng, s, n)
    x = rng.normal(size=6)
    r = reference_joint_velocity(J, x, **free_limits(n))
    np.testing.assert_allclose(r.qd, np.linalg.pinv(J) @ x, rtol=1e-9, atol=1e-9)
    assert r.manipulability == pytest.approx(np.prod(s), rel=1e-9)
    if n == 7:
        np.testing.assert_allclose(J @ r.qd, x, atol=1e-9)


# ---------------------------------------------------------------- singularities


def test_damping_schedule():
    assert damping_from_sigma(0.05, 0.04, 0.05) == 0.0
    assert damping_from_sigma(0.04, 0.04, 0.05) == 0.0
    assert damping_from_sigma(0.0, 0.04, 0.05) == pytest.approx(0.05**2)
    assert damping_from_sigma(0.02, 0.04, 0.05) == pytest.approx(0.75 * 0.05**2)
    sig = np.linspace(0.0, 0.08, 200)
    lam = np.array([damping_from_sigma(s, 0.04, 0.05) for s in sig])
    assert np.all(np.diff(lam) <= 0.0)  # grows only toward the singularity
    assert damping_from_sigma(0.0, 0.0, 0.05) == 0.0


def test_speed_is_continuous_through_the_damping_threshold():
    rng = np.random.default_rng(3)
    x = rng.normal(size=6)
    sig = np.linspace(0.03, 0.05, 401)
    U, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    V, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    qds = np.array([reference_joint_velocity(U @ np.diag([1, 1, 1, 1, 1, s]) @ V.T, x, **free_limits(6)).qd
                    for s in sig])
    assert np.max(np.abs(np.diff(qds, axis=0))) < 0.5  # no jump at sigma = 0.04 (1/sigma ~ 25 here)


@SETTINGS
@given(seed=seeds, n=st.integers(1, 8))
def test_exact_singularities_give_finite_bounded_speeds(seed, n):
    rng = np.random.default_rng(seed)
    J = singular_jacobian(rng, n) if n >= 1 else None
    x = rng.normal(size=6) * rng.choice([1e-3, 1.0, 1e3])
    qd_max = rng.uniform(0.1, 3.0, n)
    r = reference_joint_velocity(J, x, q=np.zeros(n), q_lower=-np.ones(n), q_upper=np.ones(n), qd_max=qd_max, dt=0.01)
    assert isinstance(r, IkResult)
    assert np.all(np.isfinite(r.qd))
    assert np.all(np.abs(r.qd) <= qd_max)
    assert r.near_singular or n < 6
    assert np.isfinite(r.manipulability) and np.isfinite(r.damping) and 0.0 < r.scaled_by <= 1.0


@SETTINGS
@given(seed=seeds, n=st.integers(2, 8))
def test_the_operator_can_drive_out_of_an_exact_singularity(seed, n):
    """At an exactly singular J every twist in J's column space moves the arm, and J q̇ points (nearly)
    along it: the still-available directions keep working."""
    rng = np.random.default_rng(seed)
    rank = int(rng.integers(1, min(6, n)))
    s = np.concatenate([rng.uniform(0.3, 2.0, rank), np.zeros(min(6, n) - rank)])
    J = with_singular_values(rng, s, n)
    x = J @ rng.normal(size=n)
    r = reference_joint_velocity(J, x, **free_limits(n))
    assert r.near_singular and r.damping > 0.0
    assert np.linalg.norm(r.qd) > 0.0
    xd = J @ r.qd
    cos = xd @ x / (np.linalg.norm(xd) * np.linalg.norm(x))
    assert cos > np.cos(np.radians(5.0))


@SETTINGS
@given(seed=seeds, n=st.integers(1, 8))
def test_every_singular_jacobian_has_a_twist_that_moves_the_arm(seed, n):
    rng = np.random.default_rng(seed)
    J = singular_jacobian(rng, n)
    if not J.any():
        return  # the zero Jacobian: no twist can move the end effector
    x = J @ rng.normal(size=n)
    if np.linalg.norm(x) < 1e-9:
        x = J[:, np.argmax(np.linalg.norm(J, axis=0))]
    r = reference_joint_velocity(J, x, **free_limits(n))
    assert np.linalg.norm(r.qd) > 0.0
    assert (J @ r.qd) @ x > 0.0


def test_lost_direction_is_bounded_not_amplified():
    """Along the direction a singularity removes, the gain [rad/s per m/s] never exceeds 1/σ_threshold
    (its value where damping starts) and drops to 0 at the exact singularity instead of 1/σ → ∞."""
    x = np.zeros(6)
    x[5] = 1.0
    gains = []
    for sigma in np.linspace(0.0, 0.1, 501):
        J = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, sigma])
        r = reference_joint_velocity(J, x, **free_limits(6))
        np.testing.assert_allclose(r.qd[:5], 0.0, atol=1e-15)
        gains.append(abs(r.qd[5]))
    gains = np.array(gains)
    assert gains[0] == 0.0
    assert gains.max() <= 1.0 / 0.04 + 1e-9


# ---------------------------------------------------------------- joint limits


@SETTINGS
@given(seed=seeds, n=st.integers(1, 8))
def test_speed_limits_scale_the_whole_vector(seed, n):
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(6, n))
    x = rng.normal(size=6) * 10.0
    qd_max = rng.uniform(0.1, 2.0, n)
    free = reference_joint_velocity(J, x, **free_limits(n))
    lim = reference_joint_velocity(J, x, **{**free_limits(n), "qd_max": qd_max})
    assert np.all(np.abs(lim.qd) <= qd_max)
    np.testing.assert_allclose(lim.qd, free.qd * lim.scaled_by, rtol=1e-12, atol=1e-15)
    ratio = np.abs(free.qd) / qd_max
    assert lim.scaled_by == pytest.approx(min(1.0, 1.0 / ratio.max()), rel=1e-12)


@SETTINGS
@given(seed=seeds, n=st.integers(1, 8))
def test_position_limits_are_never_crossed(seed, n):
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(6, n))
    x = rng.normal(size=6) * rng.choice([0.1, 10.0])
    lo = -rng.uniform(0.1, 2.0, n)
    hi = rng.uniform(0.1, 2.0, n)
    q = rng.uniform(lo, hi)
    at = rng.random(n) < 0.3  # some joints exactly at a limit
    q[at] = np.where(rng.random(at.sum()) < 0.5, lo[at], hi[at])
    dt = 0.01
    r = reference_joint_velocity(J, x, q=q, q_lower=lo, q_upper=hi, qd_max=np.full(n, 5.0), dt=dt)
    nxt = q + r.qd * dt
    assert np.all(nxt <= hi + 1e-12) and np.all(nxt >= lo - 1e-12)
    assert np.all(np.abs(r.qd) <= 5.0)


def test_joint_over_its_limit_can_only_move_back_and_is_never_pushed():
    J = np.eye(6)
    lo, hi = -np.ones(6), np.ones(6)
    q = np.zeros(6)
    q[2] = 1.2  # beyond the upper limit (e.g. after a model change)
    kw = dict(q=q, q_lower=lo, q_upper=hi, qd_max=np.full(6, 1.0), dt=0.01)
    out = reference_joint_velocity(J, np.array([0, 0, 0.5, 0, 0, 0.3]), **kw)
    np.testing.assert_allclose(out.qd, [0, 0, 0, 0, 0, 0.3])
    np.testing.assert_array_equal(out.limited_joints, [False, False, True, False, False, False])
    back = reference_joint_velocity(J, np.array([0, 0, -0.5, 0, 0, 0]), **kw)
    np.testing.assert_allclose(back.qd, [0, 0, -0.5, 0, 0, 0])
    assert not back.limited_joints.any()
    still = reference_joint_velocity(J, np.zeros(6), **kw)
    np.testing.assert_array_equal(still.qd, 0.0)  # no repulsion out of the violated limit


def test_approaching_a_limit_stops_exactly_on_it():
    J = np.eye(6)
    q = np.full(6, 0.995)
    r = reference_joint_velocity(J, np.ones(6), q=q, q_lower=-np.ones(6), q_upper=np.ones(6), qd_max=np.full(6, 10.0),
                                 dt=0.01)
    np.testing.assert_allclose(q + r.qd * 0.01, 1.0)
    assert r.limited_joints.all()


# ---------------------------------------------------------------- Eq. 17


@SETTINGS
@given(seed=seeds, n=st.integers(1, 8))
def test_unit_weights_are_the_least_squares_solution(seed, n):
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(6, n))
    x = rng.normal(size=6)
    np.testing.assert_allclose(weighted_pseudo_inverse_velocity(J, x, np.ones(n)), np.linalg.pinv(J) @ x,
                               rtol=1e-8, atol=1e-10)


@SETTINGS
@given(seed=seeds, n=st.integers(1, 8), j=st.integers(0, 7))
def test_zero_weight_stops_that_joint_exactly(seed, n, j):
    rng = np.random.default_rng(seed)
    j = j % n
    w = rng.uniform(0.0, 1.0, n)
    w[j] = 0.0
    qd = weighted_pseudo_inverse_velocity(rng.normal(size=(6, n)), rng.normal(size=6), w,
                                          damping=rng.choice([0.0, 1e-3]))
    assert qd[j] == 0.0
    assert np.all(np.isfinite(qd))


@pytest.mark.parametrize("seed", range(10))
def test_redundant_arm_keeps_the_twist_with_one_joint_stopped(seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=6)
    w = np.ones(7)
    w[rng.integers(7)] = 0.0
    J7 = rng.normal(size=(6, 7))
    qd7 = weighted_pseudo_inverse_velocity(J7, x, w)
    np.testing.assert_allclose(J7 @ qd7, x, atol=1e-9)  # redundant: the twist is still reproduced
    assert qd7[w == 0.0] == 0.0
    J6 = J7[:, :6]
    w6 = w[:6].copy()
    w6[np.argmin(w6)] = 0.0
    qd6 = weighted_pseudo_inverse_velocity(J6, x, w6)
    assert np.linalg.norm(J6 @ qd6 - x) > 1e-3  # a 6-joint arm cannot (the paper's "inadequate DOF")


def test_fractional_weight_reduces_that_joint():
    rng = np.random.default_rng(1)
    J = rng.normal(size=(6, 7))
    x = rng.normal(size=6)
    full = weighted_pseudo_inverse_velocity(J, x, np.ones(7))
    w = np.ones(7)
    w[3] = 0.2
    assert abs(weighted_pseudo_inverse_velocity(J, x, w)[3]) < abs(full[3])


def test_weights_in_reference_joint_velocity_are_eq17():
    rng = np.random.default_rng(5)
    J = rng.normal(size=(6, 7))
    x = rng.normal(size=6)
    w = np.array([1, 0.5, 0, 1, 0.8, 1, 1.0])
    r = reference_joint_velocity(J, x, **free_limits(7), weights=w)
    if not r.near_singular:
        np.testing.assert_allclose(r.qd, weighted_pseudo_inverse_velocity(J, x, w), rtol=1e-9, atol=1e-12)
    assert r.qd[2] == 0.0


# ---------------------------------------------------------------- misuse


def test_misuse_raises_whap_error():
    J = np.ones((6, 3))
    kw = free_limits(3)
    with pytest.raises(IkInputError):
        reference_joint_velocity(J, np.zeros(5), **kw)
    with pytest.raises(IkInputError):
        reference_joint_velocity(J, np.zeros(6), **{**kw, "q": np.zeros(4)})
    with pytest.raises(IkInputError):
        reference_joint_velocity(np.ones(6), np.zeros(6), **kw)
    with pytest.raises(IkInputError):
        reference_joint_velocity(J, np.zeros(6), **{**kw, "dt": 0.0})
    with pytest.raises(IkInputError):
        reference_joint_velocity(J, np.zeros(6), **{**kw, "q_lower": np.ones(3), "q_upper": -np.ones(3)})
    with pytest.raises(WhapError):
        reference_joint_velocity(J, np.full(6, np.nan), **kw)
    with pytest.raises(WhapError):
        weighted_pseudo_inverse_velocity(J, np.zeros(6), np.array([1.0, 2.0, 0.0]))
    with pytest.raises(WhapError):
        weighted_pseudo_inverse_velocity(J, np.zeros(6), np.ones(2))
