"""The simulation keeps the controller on its fused compiled path step after step (issue 16).

numba loads a cached kernel's result type by unpickling it, so the arrays a cached kernel returns carry a
float64 dtype that is equal to numpy's but a different object; the controller takes its fused path only for
numpy's own dtype. The simulation's joint update therefore writes ``q`` into a fresh array of numpy's dtype: here
the kernel's result is given such an unpickled dtype explicitly (whether the test process compiled the kernels or
loaded them from the cache), and every step must still be fused.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from whap_console.core import control_step, fast_kernels
from whap_console.sim.simulation import Simulation

pytestmark = pytest.mark.skipif(not fast_kernels.AVAILABLE, reason="numba not installed")

_UNPICKLED_F64 = pickle.loads(pickle.dumps(np.dtype(np.float64)))


def test_unpickled_dtype_is_equal_but_not_numpys():
    assert np.dtype(np.float64) == _UNPICKLED_F64 and _UNPICKLED_F64 is not np.dtype(np.float64)


@pytest.mark.parametrize("strategy", ["whap", "whap_hold_no_edges"])  # the strategies that declare it
def test_every_step_takes_the_fused_path(monkeypatch, strategy):
    sim = Simulation.default(strategy=strategy)
    kernel = fast_kernels.control_step
    calls = []

    def cached_like(*args):
        r = kernel(*args)
        calls.append(1)
        return r.view(_UNPICKLED_F64)  # what a kernel loaded from numba's cache returns

    monkeypatch.setattr(fast_kernels, "control_step", cached_like)
    for k in range(30):
        sim.step([0.0, 0.05, 0.0, 0.0, 0.0, 0.0])  # away from the default pipe: whap_hold stays on Eq. 14's branch
        assert sim.q.dtype is np.dtype(np.float64)
        assert len(calls) == k + 1  # the kernel ran in this step
        out = sim.controller.step(sim.q, np.zeros(6), sim.last.readings, sim.last.valid, kin=sim.kinematics())
        assert isinstance(out, control_step.FusedControlOutput)
        calls.pop()
