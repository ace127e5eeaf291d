"""The loop's operator twist (``OperatorState.twist``): six scalars in plain Python, bit for bit the numpy form
``clip(nan_to_num(f), -1, 1) * ([v_max·3, ω_max·3] · clip(speed_scale, 0, 1))`` it replaced (issue 16)."""

from __future__ import annotations

import numpy as np

from whap_console.sim.loop import OperatorState


def _numpy_form(op: OperatorState, fraction) -> np.ndarray:
    if not op.enabled:
        return np.zeros(6)
    f = np.clip(np.nan_to_num(np.asarray(fraction, float), nan=0.0, posinf=0.0, neginf=0.0), -1.0, 1.0)
    scale = np.array([op.v_max] * 3 + [op.w_max] * 3) * float(np.clip(op.speed_scale, 0.0, 1.0))
    return f * scale


def test_twist_is_bit_for_bit_the_numpy_form():
    rng = np.random.default_rng(7)
    specials = [np.nan, np.inf, -np.inf, -0.0, 0.0, 1.0, -1.0, 1.0 + 1e-16, -3.0, 1e300, 5e-324]
    for trial in range(3000):
        op = OperatorState(enabled=bool(trial % 7), speed_scale=float(rng.choice([0.0, 0.3, 1.0, 1.7, -0.2,
                                                                                      rng.uniform()])),
                           v_max=float(rng.uniform(0.01, 2.0)), w_max=float(rng.uniform(0.01, 3.0)))
        f = rng.uniform(-1.5, 1.5, 6)
        if trial % 3 == 0:
            f[rng.integers(0, 6, 2)] = rng.choice(specials, 2)
        got, want = op.twist(f), _numpy_form(op, f)
        assert got.shape == (6,) and got.dtype == np.float64
        assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want)), (f, got, want)
    assert np.array_equal(OperatorState(enabled=True).twist((1, -1, 0.5, 2, -2, 0)),
                          _numpy_form(OperatorState(enabled=True), (1, -1, 0.5, 2, -2, 0)))  # a tuple of ints
