"""``coverage`` and ``compare`` on the campaign backends: the same map and the same metrics in this process, on a
local pool of two workers and on Ray (a real local instance with two CPUs; no mocks)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from whap_console.sim.simulation import SimConfig, Simulation
from whap_console.tools import coverage as cov
from whap_console.tools.campaign import Backend
from whap_console.tools.compare import run_compare

ray = pytest.importorskip("ray", reason="the test extra brings ray (whap-console[cluster])")
COARSE = 0.03


def _coverage(backend):
    sim = Simulation(SimConfig(calibration="coverage"), obstacles=[])
    rep = cov.coverage_map(sim, grid=COARSE, kinds=["pipe60", "sphere10"], backend=backend)
    js = cov._json_ready(rep)
    js.pop("elapsed_s")
    arrays = {(f["name"], k): f["points"][k] for f in rep["faces"] for k in ("pipe60", "sphere10")}
    return json.dumps(js, sort_keys=True), arrays


def _same_arrays(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        for name in ("estimate_at_contact", "stop_gap", "covered", "monotone"):
            assert a[key][name].dtype == b[key][name].dtype
            assert np.array_equal(a[key][name], b[key][name]), (key, name)


@pytest.mark.slow
def test_coverage_map_is_the_same_in_process_on_a_pool_and_on_ray(ray_instance):
    here, arrays = _coverage(None)
    pool, pool_arrays = _coverage(Backend("local", 2))
    on_ray, ray_arrays = _coverage(Backend("ray", 2))
    assert here == pool == on_ray
    _same_arrays(arrays, pool_arrays)
    _same_arrays(arrays, ray_arrays)
    assert json.loads(here)["vectorised"] is True
    assert json.loads(here)["summary"]["pipe60"]["points"] > 0


@pytest.mark.slow
def test_compare_metrics_are_the_same_on_every_backend(tmp_path, ray_instance):
    def rows(**kw):
        out = run_compare(tmp_path / kw.get("backend", "x") / str(kw.get("workers")), strategies=["whap", "none"],
                          progress=None, **kw)
        return [{k: v for k, v in r.items() if k != "step_median_us"} for r in out]  # a wall-clock measurement

    serial = rows()
    assert rows(backend="local", workers=2) == serial
    assert rows(backend="ray", workers=2) == serial
    assert {r["strategy"] for r in serial} == {"whap", "none"} and len(serial) % 2 == 0
    csv = (tmp_path / "ray" / "2" / "compare.csv").read_text().splitlines()
    assert len(csv) == len(serial) + 1
