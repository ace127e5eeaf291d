"""Resumable campaigns: a stress campaign really killed with SIGKILL (the whole process group, workers too) and
restarted with the same arguments and ``--resume`` finishes with the report of an uninterrupted run; the
restart computes only the batches that were not on disk, and the kill lost at most one batch per worker."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from support import cli

from whap_console.tools.stress import run_stress

EPISODES, BATCH, WORKERS, SEED = 40, 2, 2, 8
UNITS = EPISODES // BATCH


def _cli(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "whap_console.cli", "stress", "--episodes", str(EPISODES), "--batch-size",
            str(BATCH), "--workers", str(WORKERS), "--seed", str(SEED), "--operator", "adversarial", "--out",
            str(out), *extra]  # the Python API's operator (the reference below); the CLI's default is console


def _units_on_disk(out: Path) -> set[int]:
    return {int(p.stem.split("-")[1]) for p in (out / "parts").glob("unit-*.jsonl")}


def _wait_for(condition, deadline_s: float, proc: subprocess.Popen) -> None:
    end = time.monotonic() + deadline_s
    while not condition():
        assert proc.poll() is None, "the campaign ended before the condition held"
        assert time.monotonic() < end, "condition not reached before the (generous) deadline"
        time.sleep(0.02)


@pytest.mark.slow
def test_sigkilled_campaign_resumes_to_the_same_report(tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen(_cli(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_for(lambda: len(_units_on_disk(out)) >= 1, 600, proc)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its pool workers, mid-campaign
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    saved = _units_on_disk(out)
    dispatched = [int(x) for x in (out / "parts" / "dispatch.log").read_text().split()]
    assert 1 <= len(saved) < UNITS, "the kill must land mid-campaign"
    assert not (out / "stress.json").exists()
    lost = set(dispatched) - saved  # handed to a worker but not on disk when the process group died
    assert len(lost) <= WORKERS
    assert saved <= set(dispatched)

    r = subprocess.run(_cli(out, "--resume"), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    run = json.loads((out / "run.json").read_text())
    assert run["units_resumed"] == len(saved)
    assert run["units_computed"] == UNITS - len(saved)
    assert set(run["computed_units"]) == set(range(UNITS)) - saved  # nothing on disk is recomputed
    assert set(run["computed_units"]) >= lost

    reference = tmp_path / "reference"
    run_stress(EPISODES, reference, workers=1, seed=SEED, batch_size=BATCH, progress=None)
    for name in ("stress.json", "stress.md", "episodes.parquet"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name


def _session_processes(sid: int) -> set[int]:
    """The processes of session ``sid`` still alive (Linux ``/proc``; zombies, whose exit is only not collected
    yet, are not alive)."""
    alive = set()
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":  # state, ppid, pgrp, session
            alive.add(int(p.name))
    return alive


@pytest.mark.slow  # a campaign's pool started and orphaned: ~5 s
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc (Linux)")
def test_pool_workers_end_when_the_driver_is_killed_alone(tmp_path):
    """The driver killed by SIGKILL without its process group (a scheduler that kills one PID): its pool
    workers notice within a poll and end, instead of computing on (they once ran 40 minutes after their
    driver). Waits for the condition, not for a time."""
    out = tmp_path / "orphaned"
    proc = subprocess.Popen(_cli(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_for(lambda: len(_session_processes(proc.pid)) >= 1 + WORKERS, 600, proc)  # the pool is up
    finally:
        proc.kill()  # the driver only
        proc.wait(timeout=60)
    end = time.monotonic() + 120
    while _session_processes(proc.pid):  # the workers, and the resource tracker they kept open
        assert time.monotonic() < end, f"pool workers outlived their driver: {_session_processes(proc.pid)}"
        time.sleep(0.05)


def test_resume_with_other_arguments_is_refused_in_one_line(tmp_path):
    run_stress(2, tmp_path, workers=1, seed=1, batch_size=1, progress=None)
    r = cli("stress", "--episodes", "2", "--batch-size", "1", "--workers", "1", "--seed", "2", "--out", tmp_path,
            "--resume")
    assert r.returncode == 2
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and "--resume" in lines[0] and "seed" in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_resume_of_a_finished_campaign_computes_nothing(tmp_path):
    a = run_stress(3, tmp_path, workers=1, seed=4, batch_size=1, progress=None)
    first = (tmp_path / "stress.json").read_bytes()
    b = run_stress(3, tmp_path, workers=1, seed=4, batch_size=1, progress=None, resume=True)
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["units_computed"] == 0 and run["units_resumed"] == 3
    assert a == b and (tmp_path / "stress.json").read_bytes() == first
    c = run_stress(3, tmp_path, workers=1, seed=4, batch_size=1, progress=None)  # no --resume: afresh
    assert json.loads((tmp_path / "run.json").read_text())["units_computed"] == 3 and c == a
