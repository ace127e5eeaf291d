"""``whap_hold``'s faster step (issue 16) is the readable one, bit for bit.

* :func:`whap_console.core.hold_kernels.hold_tail` (steps 3–4b and 7 compiled) against the numpy form
  ``WhapHold._tail`` on seeded random inputs, every branch of it reached;
* ``WhapHold.__call__`` (the one-pass rows of :func:`~whap_console.core.strategies.hold.filter_rows` and the
  compiled tail) against ``WhapHold.reference_call`` (``with_edge_rows``, ``with_cell_rows`` and one function per
  step) at every step of the console's default simulation driven into the pipe, edge and cell rows present;
* numpy's signed-zero semantics of ``maximum``, ``minimum`` and ``clip``, which the kernel copies.
"""

from __future__ import annotations

import numpy as np
import pytest

from whap_console.core import box_lsq, hold_kernels
from whap_console.core.strategies.hold import WhapHold, filter_rows, with_cell_rows, with_edge_rows

pytestmark = pytest.mark.skipif(not hold_kernels.AVAILABLE, reason="numba not installed: the numpy form runs")


def _bits(a) -> np.ndarray:
    return np.asarray(a, np.float64).view(np.int64)


def test_elementwise_helpers_are_numpys_to_the_sign_of_zero():
    special = [-0.0, 0.0, np.nan, np.inf, -np.inf, 1.0, 0.5, 1.5, -1.0, 5e-324]
    for a in special:
        assert _bits(hold_kernels._clip(a, 0.0, 1.0)) == _bits(np.clip(a, 0.0, 1.0))
        for b in special:
            assert _bits(hold_kernels._maximum(a, b)) == _bits(np.maximum(np.array([a]), np.array([b]))[0])
            assert _bits(hold_kernels._minimum(a, b)) == _bits(np.minimum(np.array([a]), np.array([b]))[0])


def test_the_compiled_tail_is_the_numpy_form_bit_for_bit():
    rng = np.random.default_rng(2026)
    seen = {"first_branch": 0, "tracking": 0, "factor_0": 0, "approach_cut": 0, "eq7_cut": 0, "creep_stop": 0,
            "single_near_row": 0}
    for i in range(1500):
        case = hold_kernels.random_case(rng)
        cells = bool(i % 2)
        got, want = hold_kernels.compare_case(case, cells)
        assert got is not None, "the kernel refused a plain float64 input"
        assert hold_kernels.same(got, want), f"case {i}: {got} != {want}"
        info = want[3]
        seen["first_branch"] += "qd_eq14" not in info
        seen["tracking"] += "qd_eq14" in info
        seen["factor_0"] += info.get("direction_factor", 1.0) == 0.0
        seen["approach_cut"] += 0.0 < info.get("approach_scale", 1.0) < 1.0
        seen["eq7_cut"] += info.get("eq7_scale", 1.0) < 1.0
        seen["creep_stop"] += "qd_eq14" in info and info["direction_factor"] > 0.0 and not want[0].any()
        seen["single_near_row"] += int(np.count_nonzero(case["c"] < case["c_max"])) == 1
    assert all(v > 0 for v in seen.values()), seen  # every branch of the tail was compared


def test_the_numpy_form_runs_where_the_kernel_does_not_apply():
    case = hold_kernels.random_case(np.random.default_rng(5))
    with box_lsq.reference_solver():  # the bench's scipy "before": step 2 must be scipy's, so no kernel
        got, want = hold_kernels.compare_case(case, cells=True)
    assert got is None and want is not None
    assert hold_kernels.matches_numpy()  # on this machine the kernel is numpy's form: the default path uses it


@pytest.fixture(scope="module")
def console_contexts():
    """The contexts ``whap_hold`` sees in the console's default simulation, twists held into the pipe and off."""
    from whap_console.console.app import Console
    from whap_console.sim.loop import OperatorState

    sim = Console(port=0).sim
    q0 = sim.q.copy()  # the console's start, beside the pipe
    strategy = sim.controller.strategy
    assert type(strategy) is WhapHold and strategy.needs_cell_points and strategy.edge_normal_rows
    contexts = []
    original = WhapHold.__call__

    def keep(self, ctx):
        contexts.append(ctx)
        return original(self, ctx)

    WhapHold.__call__ = keep
    try:
        for twist in ([0, 0, -0.6, 0, 0, 0], [0, 0.5, -0.3, 0, 0, 0], [-0.5, 0, -0.4, 0, 0.4, 0]):  # edges, cells
            sim.reset(q0)
            for _ in range(500):
                sim.step(OperatorState(enabled=True).twist(twist))
    finally:
        WhapHold.__call__ = original
    return strategy, contexts


def _same_output(a, b) -> bool:
    if not all(np.array_equal(_bits(x), _bits(y)) for x, y in ((a.qd_filtered, b.qd_filtered),
                                                               (a.gain_pos, b.gain_pos), (a.gain_neg, b.gain_neg))):
        return False
    if list(a.info) != list(b.info):
        return False
    for k, x in a.info.items():
        y = b.info[k]
        if isinstance(x, np.ndarray):
            if x.dtype != y.dtype or not np.array_equal(x, y):
                return False
        elif type(x) is not type(y) or _bits(x) != _bits(y):
            return False
    return True


def test_the_strategy_is_its_reference_along_the_console_simulation(console_contexts):
    strategy, contexts = console_contexts
    edge = cells = tracking = 0
    for ctx in contexts:
        assert _same_output(strategy(ctx), strategy.reference_call(ctx))
        info = strategy.reference_call(ctx).info
        edge += "edge_points" in info
        tracking += "qd_eq14" in info
        valid = None if ctx.valid.all() else ctx.valid
        J, c, c_max, c_min, _, _, k = filter_rows(ctx, valid, True)
        J2, c2, c_max2, c_min2, _ = with_edge_rows(ctx, valid, True)
        J2, c2, c_max2, c_min2, k2 = with_cell_rows(ctx, J2, c2, c_max2, c_min2, valid)
        assert k == k2 and all(np.array_equal(_bits(x), _bits(y)) for x, y in
                               ((J, J2), (c, c2), (c_max, c_max2), (c_min, c_min2)))
        cells += k > 0
    assert edge and cells and tracking  # edge rows, cell rows and the tracking branch were all compared
