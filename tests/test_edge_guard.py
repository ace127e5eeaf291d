"""The tangential guard (an extension beyond the paper): outside the stop distance it is Eq. 14 exactly; inside
it each joint may slide a sensor along its face at d̂/τ at most, retreat stays free; and it removes the
edge-sweep contacts the stress campaign finds with ideal sensing."""

import numpy as np
import pytest
from test_strategies_baselines import D_MIN, make_ctx

from whap_console.core.paths import PUMA560_SKIN_GRID
from whap_console.core.strategies.edge_guard import TANGENTIAL_TIME, WhapEdgeGuard
from whap_console.core.strategies.whap import WhapEq14
from whap_console.sim.simulation import SimConfig, Simulation
from whap_console.tools.stress import replay_episode


def _with_tangential(ctx, rng, scale=0.3):
    m, n = ctx.sensor_jacobian.shape
    ctx.tangential_jacobian = rng.normal(scale=scale, size=(m, 2, n))
    return ctx


@pytest.mark.parametrize("seed", range(20))
def test_outside_the_stop_distance_it_is_eq14(seed):
    rng = np.random.default_rng(seed)
    ctx = _with_tangential(make_ctx(rng, distances=rng.uniform(D_MIN + 1e-3, 0.2, size=12)), rng)
    a, b = WhapEdgeGuard()(ctx), WhapEq14()(ctx)
    np.testing.assert_array_equal(a.qd_filtered, b.qd_filtered)
    np.testing.assert_array_equal(a.gain_pos, b.gain_pos)


@pytest.mark.parametrize("seed", range(20))
def test_inside_the_stop_distance_sliding_is_capped_and_retreat_is_free(seed):
    rng = np.random.default_rng(100 + seed)
    distances = np.full(12, 0.5)
    distances[:3] = rng.uniform(0.0, D_MIN - 1e-3, size=3)
    ctx = _with_tangential(make_ctx(rng, distances=distances), rng)
    eq14 = WhapEq14()(ctx).qd_filtered
    out = WhapEdgeGuard()(ctx)
    qd = out.qd_filtered
    assert np.all(np.abs(qd) <= np.abs(eq14) + 1e-15) and np.all(qd * eq14 >= 0)  # only ever slows, never flips
    sliding = np.linalg.norm(ctx.tangential_jacobian[:3], axis=1)  # (3, n)
    for i in range(3):
        allowed = ctx.distance_estimate[i] / TANGENTIAL_TIME
        for j in range(qd.size):
            retreat = ctx.sensor_jacobian[i, j] * eq14[j] < 0
            if not retreat:
                assert sliding[i, j] * abs(qd[j]) <= allowed + 1e-12
    for j in range(qd.size):  # a joint that retreats from every inside sensor is untouched
        if np.all(ctx.sensor_jacobian[:3, j] * eq14[j] < 0):
            assert qd[j] == eq14[j]
    # the reported filter values follow the guard
    changed = qd != eq14
    assert np.all(np.where(changed & (eq14 > 0), out.gain_pos < 1.0, True))


def test_the_controller_hands_the_tangential_jacobian_only_to_a_strategy_that_asks():
    sim = Simulation(SimConfig(strategy="whap_edge_guard"), obstacles=[])
    seen = {}
    strategy = sim.controller.strategy
    original = strategy.__call__

    class Spy(WhapEdgeGuard):
        def __call__(self, ctx):
            seen["tangential"] = ctx.tangential_jacobian
            return original(ctx)

    sim.controller.strategy = Spy()
    sim.step(np.zeros(6))
    t = seen["tangential"]
    assert t.shape == (sim.skin.count, 2, sim.robot.n)
    # the tangents are orthogonal to the normal rows: J_normal and J_tangential come from orthonormal frames
    kin = sim.robot.kinematics(sim.q)
    normal = sim.controller.sensor_jacobian.compute(kin)
    speed = np.random.default_rng(0).normal(size=sim.robot.n)
    v_n, v_t = normal @ speed, t @ speed  # (m,), (m, 2)
    from whap_console.tools.stress import _point_jacobian_world

    for i in (0, 30, 48):
        link = sim.skin.link_names[i]
        v = _point_jacobian_world(kin, link, sim.skin.position_in_link[i]) @ speed
        assert np.linalg.norm(v) ** 2 == pytest.approx(v_n[i] ** 2 + np.sum(v_t[i] ** 2), rel=1e-9)
    sim.set_strategy("whap")
    seen.clear()
    sim.step(np.zeros(6))
    assert sim.controller.strategy.name == "whap"


@pytest.mark.slow  # replays a campaign episode
def test_it_removes_an_edge_sweep_contact_of_the_campaign():
    """Episode (0, 502) with ideal range sensors and the coverage-aware calibration: Eq. 14 blocks the waist,
    but q2 moves the upper arm's face in its own plane and sweeps its edge into the ball; the guard stops it. The
    episode was found on the first (grid) layout, which it replays on."""
    grid = str(PUMA560_SKIN_GRID)
    plain = replay_episode(0, 502, "whap", sensor="ideal", calibration="coverage", skin=grid)
    guarded = replay_episode(0, 502, "whap_edge_guard", sensor="ideal", calibration="coverage", skin=grid)
    assert plain["contact"] is not None and "link2" in plain["contact"]["links"]
    assert guarded["contact"] is None and guarded["min_clearance_sensed"] > 0.003
