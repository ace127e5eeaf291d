"""Baseline strategies (none, uniform slowdown, QP velocity damper, least-squares repulsion) on synthetic
ControlContexts: no robot model needed, everything arrives in the context."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import examples

from whap_console.core.strategies.base import ControlContext
from whap_console.core.strategies.ls_repulsion import LeastSquaresRepulsion, null_space_basis
from whap_console.core.strategies.passthrough import Passthrough, limit_joint_speed, ratio_gains
from whap_console.core.strategies.qp_damper import QPVelocityDamper
from whap_console.core.strategies.uniform_slowdown import UniformSlowdown

D_MIN, D_MAX, D_FAR = 0.030, 0.100, 1.0  # [m]


def make_ctx(
    rng: np.random.Generator | None = None,
    *,
    m: int = 12,
    n: int = 6,
    distances=None,
    sensor_jacobian=None,
    jacobian_ee=None,
    twist=None,
    qd_ref=None,
    valid=None,
    qd_max=None,
    d_min: float = D_MIN,
    d_max: float = D_MAX,
) -> ControlContext:
    """A synthetic ControlContext.

    Readings come from the distances through the linear map of Eq. 9,
    ``c = c_min + (c_max − c_min)(d − d_min)/(d_max − d_min)``, and ``distance_estimate`` is that map inverted
    and clipped to ``[0, D_FAR]`` — what the control step would hand a strategy. Unspecified Jacobians are
    random (``J_e`` made well conditioned); ``qd_ref = J_e⁺ twist`` unless given.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    if sensor_jacobian is None:
        sensor_jacobian = rng.normal(scale=0.3, size=(m, n))
    sensor_jacobian = np.asarray(sensor_jacobian, dtype=float)
    m, n = sensor_jacobian.shape
    if jacobian_ee is None:
        jacobian_ee = rng.normal(size=(6, n)) + 2.0 * np.eye(6, n)
    jacobian_ee = np.asarray(jacobian_ee, dtype=float)
    if twist is None:
        twist = rng.normal(scale=0.1, size=6)
    twist = np.asarray(twist, dtype=float)
    if qd_ref is None:
        qd_ref = np.linalg.pinv(jacobian_ee) @ twist
    distances = np.full(m, D_FAR) if distances is None else np.asarray(distances, dtype=float)
    c_max = rng.uniform(2.0, 3.0, size=m)
    c_min = c_max - rng.uniform(0.5, 1.5, size=m)
    readings = c_min + (c_max - c_min) * (distances - d_min) / (d_max - d_min)
    estimate = np.clip(d_min + (readings - c_min) * (d_max - d_min) / (c_max - c_min), 0.0, D_FAR)
    normals = rng.normal(size=(m, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return ControlContext(
        q=np.zeros(n),
        twist=twist,
        qd_ref=np.asarray(qd_ref, dtype=float),
        jacobian_ee=jacobian_ee,
        sensor_jacobian=sensor_jacobian,
        readings=readings,
        c_max=c_max,
        c_min=c_min,
        d_min=d_min,
        d_max=d_max,
        distance_estimate=estimate,
        normal_in_world=normals,
        valid=np.ones(m, dtype=bool) if valid is None else np.asarray(valid, dtype=bool),
        dt=0.01,
        qd_max=np.full(n, 10.0) if qd_max is None else np.asarray(qd_max, dtype=float),
    )


ALL_STRATEGIES = [
    Passthrough(),
    UniformSlowdown(),
    UniformSlowdown.matched(D_MIN, D_MAX),
    QPVelocityDamper(),
    QPVelocityDamper(on_infeasible="relax"),
    LeastSquaresRepulsion(form="stacked"),
    LeastSquaresRepulsion(form="eq3"),
    LeastSquaresRepulsion(form="stacked", ee_reference="twist"),
]


# --- helpers ---------------------------------------------------------------------------------------------


def test_limit_joint_speed_scales_uniformly_and_zeroes_non_finite():
    qd, s = limit_joint_speed(np.array([2.0, -1.0, 0.5]), np.array([1.0, 1.0, 1.0]))
    assert s == pytest.approx(0.5)
    np.testing.assert_allclose(qd, [1.0, -0.5, 0.25])
    qd, s = limit_joint_speed(np.array([np.inf, 1.0]), np.array([1.0, 1.0]))
    assert s == 0.0 and np.all(qd == 0.0)


def test_ratio_gains_only_restrict_the_commanded_direction():
    gp, gn = ratio_gains(np.array([1.0, -1.0, 0.0]), np.array([0.25, -0.5, 0.3]))
    np.testing.assert_allclose(gp, [0.25, 1.0, 1.0])
    np.testing.assert_allclose(gn, [1.0, 0.5, 1.0])


def test_make_ctx_distance_estimate_round_trips():
    d = np.array([0.0, 0.02, 0.05, 0.1, 0.5])
    ctx = make_ctx(sensor_jacobian=np.ones((5, 6)), distances=d)
    np.testing.assert_allclose(ctx.distance_estimate, d, atol=1e-12)


# --- none ------------------------------------------------------------------------------------------------


def test_passthrough_is_identity_within_limits():
    ctx = make_ctx(distances=np.full(12, 0.0))
    out = Passthrough()(ctx)
    np.testing.assert_array_equal(out.qd_filtered, ctx.qd_ref)
    assert np.all(out.gain_pos == 1.0) and np.all(out.gain_neg == 1.0)
    assert Passthrough.name == "none"


# --- uniform slowdown ------------------------------------------------------------------------------------


def test_uniform_slowdown_law():
    us = UniformSlowdown(theta=0.020)
    assert us.scale(0.020) == pytest.approx(1.0)
    assert us.scale(0.5) == 1.0 and us.scale(math.inf) == 1.0
    assert us.scale(0.0) == pytest.approx(0.001)
    assert us.k == pytest.approx(-math.log(0.001) / 0.020)
    d = np.linspace(0.0, 0.03, 301)
    s = np.array([us.scale(x) for x in d])
    assert np.all(np.diff(s) >= 0.0) and np.all(np.diff(s[d < 0.02]) > 0.0)
    assert UniformSlowdown(zero_at_contact=True).scale(0.0) == 0.0


def test_uniform_slowdown_same_scale_on_all_joints_from_nearest_valid_sensor():
    d = np.full(12, 0.5)
    d[3] = 0.010  # nearest valid
    d[7] = 0.001  # nearer, but invalid
    valid = np.ones(12, dtype=bool)
    valid[7] = False
    ctx = make_ctx(distances=d, valid=valid)
    us = UniformSlowdown()
    out = us(ctx)
    s = us.scale(0.010)
    np.testing.assert_allclose(out.qd_filtered, s * ctx.qd_ref)
    np.testing.assert_allclose(out.gain_pos, s)
    np.testing.assert_allclose(out.gain_neg, s)
    assert out.info["nearest_sensor"] == 3


def test_uniform_slowdown_ignores_direction():
    """Moving straight away from the obstacle is slowed exactly like the approach (MoveIt behaviour)."""
    row = np.zeros((1, 6))
    row[0, 0] = 1.0
    away = make_ctx(sensor_jacobian=row, distances=[0.01], qd_ref=-np.eye(6)[0])
    toward = make_ctx(sensor_jacobian=row, distances=[0.01], qd_ref=np.eye(6)[0])
    us = UniformSlowdown()
    assert us(away).info["scale"] == us(toward).info["scale"] < 0.1


def test_uniform_slowdown_matched_uses_d_max():
    us = UniformSlowdown.matched(D_MIN, D_MAX)
    assert us.theta == D_MAX and us.name == "uniform_slowdown_matched"
    assert us.scale(D_MAX) == pytest.approx(1.0)
    assert us.scale(D_MIN) == pytest.approx(math.exp(-math.log(1000) * (D_MAX - D_MIN) / D_MAX))
    with pytest.raises(ValueError):
        UniformSlowdown.matched(0.1, 0.05)


# --- QP velocity damper ----------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(8))
def test_qp_damper_satisfies_its_constraints(seed):
    rng = np.random.default_rng(seed)
    d = rng.uniform(D_MIN, 0.2, size=20)  # ≥ d_s: q̇ = 0 feasible, so the QP must solve
    ctx = make_ctx(rng, m=20, distances=d, qd_ref=rng.normal(scale=2.0, size=6), qd_max=np.full(6, 5.0))
    qp = QPVelocityDamper()
    out = qp(ctx)
    active, rows, bounds = qp.constraints(ctx)
    assert active.size > 0 and out.info["status"] == "Solved"
    assert np.all(rows @ out.qd_filtered <= bounds + 1e-6)
    assert np.all(np.abs(out.qd_filtered) <= 5.0)
    # the bound really binds somewhere for a random command (else the test would be vacuous)
    assert np.any(rows @ ctx.qd_ref > bounds)
    # optimality sanity: never farther from q̇_r than the feasible point 0
    assert np.linalg.norm(out.qd_filtered - ctx.qd_ref) <= np.linalg.norm(ctx.qd_ref) + 1e-9


def test_qp_damper_bound_formula():
    ctx = make_ctx(sensor_jacobian=np.ones((3, 6)), distances=[0.03, 0.065, 0.2])
    active, _, bounds = QPVelocityDamper(xi=1.0).constraints(ctx)
    np.testing.assert_array_equal(active, [0, 1])
    np.testing.assert_allclose(bounds, [0.0, 0.5], atol=1e-12)


def test_qp_damper_equals_reference_without_active_sensor():
    ctx = make_ctx(distances=np.full(12, 0.15))
    out = QPVelocityDamper()(ctx)
    np.testing.assert_array_equal(out.qd_filtered, ctx.qd_ref)
    assert out.info["solver"] == "skipped"
    # invalid sensors are ignored even when "close"
    ctx = make_ctx(distances=np.full(12, 0.04), valid=np.zeros(12, dtype=bool))
    np.testing.assert_array_equal(QPVelocityDamper()(ctx).qd_filtered, ctx.qd_ref)


def test_qp_damper_zero_command_stays_zero_outside_d_s():
    ctx = make_ctx(distances=np.linspace(D_MIN, D_MAX, 12), qd_ref=np.zeros(6), twist=np.zeros(6))
    out = QPVelocityDamper()(ctx)
    np.testing.assert_array_equal(out.qd_filtered, 0.0)
    # and through the solver (q̇_r infeasible only via one far-away joint): joint 0 alone is commanded and
    # blocked by the sensor at d_s, so the answer is still ≈ 0 for every joint
    row = np.eye(6)[:1]
    ctx = make_ctx(sensor_jacobian=row, distances=[D_MIN], qd_ref=np.eye(6)[0], twist=None)
    out = QPVelocityDamper()(ctx)
    assert out.info["status"] == "Solved"
    np.testing.assert_allclose(out.qd_filtered, 0.0, atol=1e-4)


def test_qp_damper_inside_d_s_repels_unless_disabled():
    rng = np.random.default_rng(7)
    ctx = make_ctx(rng, m=1, distances=[0.01], qd_ref=np.zeros(6), twist=np.zeros(6))
    pushed = QPVelocityDamper()(ctx)
    _, rows, bounds = QPVelocityDamper().constraints(ctx)
    assert bounds[0] < 0.0 and pushed.info["status"] == "Solved"
    assert (rows @ pushed.qd_filtered)[0] == pytest.approx(bounds[0], abs=1e-6)  # NEO's own push
    still = QPVelocityDamper(allow_repulsion=False)(ctx)
    np.testing.assert_array_equal(still.qd_filtered, 0.0)


def test_qp_damper_infeasible_is_fail_safe_zero():
    row = np.eye(6)[:1]
    # the same joint must both retreat from an obstacle on each side, beyond what qd_max allows
    ctx = make_ctx(sensor_jacobian=np.vstack([row, -row]), distances=[0.0, 0.0], qd_ref=np.ones(6))
    out = QPVelocityDamper()(ctx)
    assert "fail_safe" in out.info and out.info["status"] != "Solved"
    np.testing.assert_array_equal(out.qd_filtered, np.zeros(6))
    relaxed = QPVelocityDamper(on_infeasible="relax")(ctx)
    assert relaxed.info["relaxed"] and "fail_safe" not in relaxed.info
    assert abs(relaxed.qd_filtered[0]) < 1e-6  # blocked both ways
    np.testing.assert_allclose(relaxed.qd_filtered[1:], 1.0, atol=1e-6)  # the other joints stay free


# --- least-squares repulsion -----------------------------------------------------------------------------


def test_ls_repulsion_target_velocities():
    ls = LeastSquaresRepulsion(v_rep=0.2)
    ctx = make_ctx(sensor_jacobian=np.ones((4, 6)), distances=[0.0, D_MIN, 0.065, 0.2])
    active, j_o, xd_o = ls.obstacle_task(ctx)
    np.testing.assert_array_equal(active, [0, 1, 2])
    np.testing.assert_allclose(xd_o, [-0.2, -0.2, -0.1], atol=1e-12)


def test_ls_stacked_pushes_the_arm_under_zero_command():
    rng = np.random.default_rng(3)
    ctx = make_ctx(rng, m=1, distances=[0.05], qd_ref=np.zeros(6), twist=np.zeros(6))
    ls = LeastSquaresRepulsion(form="stacked")
    out = ls(ctx)
    assert np.linalg.norm(out.qd_filtered) > 1e-3  # the push §4 criticises
    assert (ctx.sensor_jacobian @ out.qd_filtered)[0] < 0.0  # ... away from the obstacle
    auto = LeastSquaresRepulsion()
    assert auto.resolved_form(6) == "stacked" and auto.resolved_form(7) == "eq3"
    assert LeastSquaresRepulsion()(ctx).info["form"] == "stacked"


def test_ls_stacked_opposite_obstacles_cancel():
    rng = np.random.default_rng(4)
    row = rng.normal(size=(1, 6))
    ctx = make_ctx(rng, sensor_jacobian=np.vstack([row, -row]), distances=[0.05, 0.05], qd_ref=np.zeros(6),
                   twist=np.zeros(6))
    out = LeastSquaresRepulsion(form="stacked")(ctx)
    np.testing.assert_allclose(out.info["repulsion_joint"], 0.0, atol=1e-12)
    np.testing.assert_allclose(out.qd_filtered, 0.0, atol=1e-12)
    # a single one of them alone does push
    alone = make_ctx(rng, sensor_jacobian=row, distances=[0.05], qd_ref=np.zeros(6), twist=np.zeros(6))
    assert np.linalg.norm(LeastSquaresRepulsion(form="stacked")(alone).qd_filtered) > 1e-3


@pytest.mark.parametrize("form", ["stacked", "eq3"])
def test_ls_without_obstacle_is_the_reference(form):
    ctx = make_ctx(distances=np.full(12, 0.2))
    np.testing.assert_allclose(LeastSquaresRepulsion(form=form)(ctx).qd_filtered, ctx.qd_ref, atol=1e-12)


def test_eq3_on_a_6x6_arm_reduces_to_the_inverse_jacobian():
    rng = np.random.default_rng(5)
    ctx = make_ctx(rng, distances=np.full(12, 0.04))  # all sensors active
    assert null_space_basis(ctx.jacobian_ee).shape == (6, 0)
    expected = np.linalg.solve(ctx.jacobian_ee, ctx.twist)
    for ref in ("qd_ref", "twist"):
        out = LeastSquaresRepulsion(form="eq3", ee_reference=ref)(ctx)
        np.testing.assert_allclose(out.qd_filtered, expected, atol=1e-10)  # the obstacles are ignored
        assert out.info["null_space_dim"] == 0


@pytest.mark.parametrize("ref", ["qd_ref", "twist"])
def test_eq3_on_a_redundant_arm_tracks_the_twist_and_moves_the_point_away(ref):
    rng = np.random.default_rng(6)
    ctx = make_ctx(rng, m=1, n=7, distances=[0.05])
    ls = LeastSquaresRepulsion(form="eq3", ee_reference=ref)
    out = ls(ctx)
    _, j_o, xd_o = ls.obstacle_task(ctx)
    assert out.info["null_space_dim"] == 1 and out.info["speed_scale"] == 1.0
    np.testing.assert_allclose(ctx.jacobian_ee @ out.qd_filtered, ctx.twist, atol=1e-10)
    np.testing.assert_allclose(j_o @ out.qd_filtered, xd_o, atol=1e-10)
    assert xd_o[0] < 0.0  # away
    # LeastSquaresRepulsion() picks eq3 on its own for n = 7
    np.testing.assert_allclose(LeastSquaresRepulsion(ee_reference=ref)(ctx).qd_filtered, out.qd_filtered)


# --- contract properties for every strategy ---------------------------------------------------------------


@settings(max_examples=examples(40), deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.sampled_from([6, 7]),
    m=st.integers(0, 30),
    scale=st.sampled_from([1e-6, 1.0, 1e3]),
    limit=st.sampled_from([0.0, 0.1, 3.0, np.inf]),
)
def test_every_strategy_is_finite_bounded_deterministic_and_ignores_invalid(seed, n, m, scale, limit):
    rng = np.random.default_rng(seed)
    j = rng.normal(scale=scale, size=(m, n))
    j[rng.random(size=(m, n)) < 0.3] = 0.0
    j_e = rng.normal(scale=scale, size=(6, n))
    if rng.random() < 0.3:
        j_e[:, 0] = 0.0  # singular J_e
    d = rng.choice([0.0, 0.02, 0.05, 0.099, 0.3], size=m)
    valid = rng.random(size=m) < 0.8
    qd_max = np.full(n, limit)
    ctx = make_ctx(rng, sensor_jacobian=j, jacobian_ee=j_e, distances=d, valid=valid, qd_max=qd_max,
                   qd_ref=rng.normal(scale=scale, size=n), twist=rng.normal(size=6))
    # an altered copy where only invalid sensors change (Jacobian rows, readings, distance estimates)
    j2 = j.copy()
    j2[~valid] = rng.normal(size=(int((~valid).sum()), n))
    est2 = ctx.distance_estimate.copy()
    est2[~valid] = 0.0
    ctx2 = dataclasses.replace(ctx, sensor_jacobian=j2, distance_estimate=est2)
    for strategy in ALL_STRATEGIES:
        out = strategy(ctx)
        qd = out.qd_filtered
        assert qd.shape == (n,) and np.all(np.isfinite(qd)), strategy.name
        assert np.all(np.abs(qd) <= qd_max * (1 + 1e-12)), strategy.name
        for g in (out.gain_pos, out.gain_neg):
            assert g.shape == (n,) and np.all((g >= 0.0) & (g <= 1.0)), strategy.name
        np.testing.assert_array_equal(strategy(ctx).qd_filtered, qd, err_msg=strategy.name)
        np.testing.assert_allclose(strategy(ctx2).qd_filtered, qd, rtol=0, atol=0, err_msg=strategy.name)
