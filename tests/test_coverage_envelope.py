"""The detection envelope of the coverage map: per sensed face and obstacle class, the fraction where the estimate
reaches d_min before contact (issue 15 §3)."""

from __future__ import annotations

import numpy as np
import pytest

from whap_console.core.obstacles import Obstacle
from whap_console.sim.simulation import SimConfig, Simulation
from whap_console.tools import coverage as cov
from whap_console.tools.stress import obstacle_class

COARSE = 0.020  # [m]


@pytest.fixture(scope="module")
def report():
    sim = Simulation(SimConfig(), obstacles=[])
    return cov.coverage_map(sim, grid=COARSE, kinds=["pipe60", "plate", "rod", "sphere10"])


def test_the_kinds_classes_are_the_campaigns():
    """The map's kinds carry the same class as the stress campaign gives an obstacle of that size."""
    n = np.array([0.0, 0.0, 1.0])
    for name, k in cov.KINDS.items():
        if k.shape == "sphere":
            o = Obstacle.sphere(name, n, k.radius)
        elif k.shape == "cylinder":
            o = Obstacle.cylinder(name, n, [1.0, 0.0, 0.0], k.radius, k.length)
        else:
            o = Obstacle(k.shape, name, n, np.eye(3), extents=np.array(k.extents))
        assert obstacle_class(o) == k.envelope, name


def test_envelope_per_face_is_the_worst_kind_of_each_class(report):
    assert set(report["envelope"]) == {"in", "out"}
    assert report["envelope"]["in"]["kinds"] == ["pipe60", "plate"]
    assert report["envelope"]["out"]["kinds"] == ["rod", "sphere10"]
    for f in report["faces"]:
        pts = f["points"]
        for cls, kinds in (("in", ["pipe60", "plate"]), ("out", ["rod", "sphere10"])):
            both = np.logical_and.reduce([pts[k]["covered"] for k in kinds])
            e = f["envelope"][cls]
            assert e["covered_fraction"] == round(float(both.mean()), 4)
            assert e["covered_fraction"] <= min(e["per_kind"].values())
            assert e["per_kind"]["pipe60" if cls == "in" else "rod"] == f["kinds"][kinds[0]]["covered_fraction"]
    # a 400 mm plate parallel to a face shields its sensors at least as much as the 60 mm pipe does
    assert report["envelope"]["in"]["per_kind"]["plate"] >= report["envelope"]["in"]["per_kind"]["pipe60"]
    # a 10 mm rod is seen less than the 60 mm pipe (the envelope is a real boundary)
    assert report["envelope"]["out"]["per_kind"]["rod"] < report["envelope"]["in"]["per_kind"]["pipe60"]


def test_envelope_is_in_the_markdown_and_json(report, tmp_path):
    import json

    paths = cov.write_report(report, tmp_path)
    md = paths[1].read_text()
    assert "## Detection envelope" in md and "| **skin** |" in md
    assert "in the envelope (pipe60, plate)" in md
    data = json.loads(paths[0].read_text())
    assert data["envelope"]["in"]["kinds"] == ["pipe60", "plate"]
    assert all("envelope" in f for f in data["faces"])


@pytest.mark.slow  # a fused coverage map: over 1 s, the full run keeps it
def test_fusion_estimate_map_uses_the_controllers_fused_readings():
    """``coverage --estimate fusion``: the map evaluates what the controller would see with the neighbour-fusion
    estimate (never farther than the single estimate, so never less covered)."""
    single = cov.coverage_map(Simulation(SimConfig(), obstacles=[]), grid=0.03, kinds=["pipe60"])
    fused = cov.coverage_map(Simulation(SimConfig(estimate="fusion"), obstacles=[]), grid=0.03, kinds=["pipe60"])
    assert single["estimate"] == "single" and fused["estimate"] == "fusion"
    for a, b in zip(single["faces"], fused["faces"], strict=True):
        ea, eb = a["points"]["pipe60"]["estimate_at_contact"], b["points"]["pipe60"]["estimate_at_contact"]
        assert np.all(eb <= ea + 1e-12)
        assert b["kinds"]["pipe60"]["covered_fraction"] >= a["kinds"]["pipe60"]["covered_fraction"]
    assert fused["envelope"]["in"]["covered_fraction"] > single["envelope"]["in"]["covered_fraction"]
