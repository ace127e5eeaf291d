"""The compiled kernels of the control step (``core/fast_kernels.py``) against the numpy reference.

Every comparison is exact (``np.array_equal``): the kernels keep the numpy path's arithmetic, so a simulation
with them is bit for bit the one without them. Random inputs cover far, near and past-d_min readings, mixed
signs and tiny Jacobian entries; a whole simulated approach is compared step by step.
"""

from __future__ import annotations

import types

import numpy as np
import pytest

from whap_console.core import differential_ik, fast_kernels, whap_filter
from whap_console.core.differential_ik import limit_joint_velocity
from whap_console.core.whap_filter import whap_filter_eq14

pytestmark = pytest.mark.skipif(not fast_kernels.AVAILABLE, reason="numba not installed")

_NUMPY_ONLY = types.SimpleNamespace(AVAILABLE=False)


@pytest.fixture
def numpy_reference(monkeypatch):
    """A context in which the numpy reference runs (the kernels look unavailable)."""

    def run(fn, *args, **kwargs):
        with monkeypatch.context() as mp:
            mp.setattr(whap_filter, "_kernels", _NUMPY_ONLY)
            mp.setattr(differential_ik, "_kernels", _NUMPY_ONLY)
            return fn(*args, **kwargs)

    return run


def _random_case(rng, m, n):
    J = rng.normal(scale=0.5, size=(m, n))
    J[rng.random((m, n)) < 0.2] = 0.0
    J[rng.random((m, n)) < 0.05] = 1e-12  # below the eps: counts as zero
    c_min = rng.uniform(1.0, 2.0, m)
    c_max = c_min + rng.uniform(0.05, 0.5, m)
    # readings: beyond d_max, in the band, at/below c_min
    c = np.where(rng.random(m) < 0.4, c_max + rng.uniform(0, 0.5, m), rng.uniform(c_min - 0.1, c_max, m))
    qd = rng.normal(size=n)
    qd[rng.random(n) < 0.15] = 0.0
    return J, c, c_max, c_min, qd


_FIELDS = ("qd_filtered", "gain_pos", "gain_neg", "e_q_pos", "e_q_neg", "active_sensor_pos", "active_sensor_neg",
           "e_c", "k_diag", "zd_ref", "zd_filtered")


@pytest.mark.parametrize("check", [True, False])
def test_eq14_kernel_equals_numpy_on_random_inputs(numpy_reference, check):
    rng = np.random.default_rng(16)
    for _ in range(400):
        m, n = int(rng.integers(1, 60)), int(rng.integers(1, 8))
        args = _random_case(rng, m, n)
        ref = numpy_reference(whap_filter_eq14, *args, check=check)
        fast = whap_filter_eq14(*args, check=check)
        for f in _FIELDS:
            a, b = getattr(ref, f), getattr(fast, f)
            assert a.dtype == b.dtype and a.shape == b.shape, f
            assert np.array_equal(a, b), f
        assert fast.active_sensor_pos.dtype == np.int64


def test_eq14_kernel_takes_the_common_case_and_leaves_the_rest(monkeypatch):
    """The compiled path runs for all-valid finite inputs; invalid rows and NaN readings go to numpy (which
    handles them fail-safe) — a kernel that silently took them would have to equal numpy there too."""
    calls = []
    real = fast_kernels.eq14_core
    monkeypatch.setattr(fast_kernels, "eq14_core", lambda *a: calls.append(1) or real(*a))
    rng = np.random.default_rng(1)
    J, c, c_max, c_min, qd = _random_case(rng, 10, 6)
    whap_filter_eq14(J, c, c_max, c_min, qd)
    assert len(calls) == 1
    valid = np.ones(10, bool)
    valid[3] = False
    whap_filter_eq14(J, c, c_max, c_min, qd, valid)
    c_nan = c.copy()
    c_nan[2] = np.nan
    r = whap_filter_eq14(J, c_nan, c_max, c_min, qd)
    assert len(calls) == 1
    assert np.all(np.isfinite(r.qd_filtered))


def test_limit_kernel_equals_numpy_on_random_inputs(numpy_reference):
    rng = np.random.default_rng(5)
    for _ in range(400):
        n = int(rng.integers(1, 8))
        q = rng.uniform(-3, 3, n)
        lo, hi = q - rng.uniform(-0.01, 1, n), q + rng.uniform(-0.01, 1, n)
        lo[rng.random(n) < 0.2] = -np.inf
        hi[rng.random(n) < 0.2] = np.inf
        vmax = rng.uniform(0.1, 3, n)
        qd = rng.normal(scale=2, size=n)
        qd[rng.random(n) < 0.1] = 0.0
        dt = float(rng.choice([0.001, 0.01, 0.1]))
        ref = numpy_reference(limit_joint_velocity, qd, q, lo, hi, vmax, dt)
        fast = fast_kernels.limit_velocity(qd, q, lo, hi, vmax, dt, False)
        assert np.array_equal(ref[0], fast[0]) and np.array_equal(ref[1], fast[1]) and ref[2] == fast[2]
        bad = qd.copy()
        bad[0] = np.nan
        ref = numpy_reference(limit_joint_velocity, np.where(np.isfinite(bad), bad, 0.0), q, lo, hi, vmax, dt)
        fast = fast_kernels.limit_velocity(bad, q, lo, hi, vmax, dt, True)
        assert np.array_equal(ref[0], fast[0]) and ref[2] == fast[2]


def _approach(steps: int = 120):
    from whap_console.sim.simulation import Simulation

    sim = Simulation.default()
    return [sim.step([0.0, 0.3, 0.0, 0.0, 0.0, 0.0]) for _ in range(steps)]


def test_a_simulated_approach_is_bit_for_bit_the_numpy_one(numpy_reference):
    fast = _approach()
    ref = numpy_reference(_approach)
    assert min(s.gain.min() for s in fast) < 1.0  # the filter did act
    for a, b in zip(fast, ref, strict=True):
        for f in ("q", "qd_ref", "qd_filtered", "gain_pos", "gain_neg", "readings", "distance_estimate",
                  "sensor_distance"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), (a.step, f)
        assert a.clearance == b.clearance and a.manipulability == b.manipulability


@pytest.mark.slow
def test_stress_episodes_replay_bit_for_bit_with_the_numpy_reference(numpy_reference):
    from whap_console.tools.stress import make_simulation, replay_episode

    sim = make_simulation()
    for index in range(6):
        fast = replay_episode(0, index, sim=sim)
        ref = numpy_reference(replay_episode, 0, index, sim=sim)
        assert fast == ref, index
