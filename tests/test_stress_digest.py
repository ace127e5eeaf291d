"""Speed work must not change a result (issue 16): the first 20 episodes of both stress commands, digested.

The digests were computed once with main's code at commit 9bc2775 (before the issue-16 work of branch speed7:
the fused-path dtype fix, the compiled stress operator, the clearance and per-step changes) by
``StressJob(...).run((0, 20))`` and ``sha256(json.dumps(records, sort_keys=True))``:

* the campaign of ``stress --operator adversarial --strategies whap --skin assets/urdf/puma560_skin_grid.toml
  --estimate single`` (the command the issue's 3× target is measured with);
* the default ``stress`` (console operator, ``whap_hold``, the neighbour-fusion estimate, the default skin).

The console digest was re-recorded for whap_hold's steps 6–8 (issue 15's cell points and edge rows, branch
envelope7 at 1f026e1, without the speed work: the merged tree gives the same digest), and again for the default
skin regenerated with the edge term (issue 15, branch envelope8: the upper arm's sensors moved, and with them the
campaign's obstacles, which are placed in front of a random sensor), and for the edge guard's model rule explaining
readings with a pipe up to 2 m long beside an edge (issue 15, ``edge_points.MODEL_PIPE_LENGTH``; was 0.4 m), and
for the edge points' normal rows bounded by placements up to over the edge line (``ACROSS_MAX_DEG``, 45–90°), and
for the at-the-edge rule and the pipes crossing an edge (``edge_points.AT_EDGE_RATIO``, ``CROSSING_BANDS``).

A change that is meant to change results (a strategy, the fusion estimate, the sensor model) re-records them —
with the reason in its commit; a change that is only meant to be faster must leave them as they are.
"""

from __future__ import annotations

import hashlib
import json

import pytest

from whap_console.core.paths import PUMA560_SKIN_GRID
from whap_console.tools.stress import StressJob

EPISODES = 20
MAIN_DIGEST = {
    "adversarial": "70fc33d5a200b706414479a2bcf40234c9f18de88237bd1c89ff2e362623bf65",
    "console": "862f1d1acc948f3149dc0f8a11108b6a4f6fa6b82c5a5b515b2f606ed7ab9d85",
}


def _digest(records: list[dict]) -> str:
    return hashlib.sha256(json.dumps(records, sort_keys=True).encode()).hexdigest()


def test_adversarial_whap_campaign_is_mains():
    job = StressJob(0, ("whap",), str(PUMA560_SKIN_GRID), estimate="single", operator="adversarial")
    assert _digest(job.run((0, EPISODES))) == MAIN_DIGEST["adversarial"]


@pytest.mark.slow
def test_default_console_campaign_is_mains():
    job = StressJob(0, ("whap_hold",), None, estimate="fusion", operator="console")
    assert _digest(job.run((0, EPISODES))) == MAIN_DIGEST["console"]


def test_digest_sees_a_changed_record():
    """The check can fail: one changed value in one record changes the digest."""
    job = StressJob(0, ("whap",), str(PUMA560_SKIN_GRID), estimate="single", operator="adversarial")
    records = job.run((0, 2))
    before = _digest(records)
    records[1]["steps"] += 1
    assert _digest(records) != before
