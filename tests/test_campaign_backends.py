"""Same answer everywhere: one seed gives byte-identical reports with the local backend in-process, on a pool of
two workers and on a real local Ray instance (started once for this module with two CPUs; no mocks). Without
Ray installed, ``--backend ray`` is one line naming the extra and exit 2. The per-episode Parquet table is
readable by pyarrow alone and agrees with the report."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from support import cli

from whap_console.tools.stress import run_stress

ROOT = Path(__file__).resolve().parents[1]
ray = pytest.importorskip("ray", reason="the test extra brings ray (whap-console[cluster])")


def _outputs(d: Path) -> dict[str, bytes]:
    return {n: (d / n).read_bytes() for n in ("stress.json", "stress.md", "episodes.parquet")}


@pytest.fixture(scope="module")
def local_runs(tmp_path_factory):
    """The same campaign in this process and on a pool of two workers (4 episodes × 2 strategies, 4 batches)."""
    root = tmp_path_factory.mktemp("same")
    kw = dict(strategies=("whap", "none"), seed=5, progress=None, batch_size=1)
    run_stress(4, root / "w1", workers=1, **kw)
    run_stress(4, root / "w2", workers=2, **kw)
    return root, kw


def test_local_in_process_equals_pool_of_two_byte_for_byte(local_runs):
    root, _ = local_runs
    a, b = _outputs(root / "w1"), _outputs(root / "w2")
    assert a == b
    ra, rb = (json.loads((root / d / "run.json").read_text()) for d in ("w1", "w2"))
    assert (ra["workers"], rb["workers"]) == (1, 2) and ra["backend"] == rb["backend"] == "local"
    assert ra["units_computed"] == rb["units_computed"] == 4
    report = json.loads(a["stress.json"])
    assert "elapsed_s" not in report and "workers" not in report  # how it ran is in run.json only


@pytest.mark.slow  # a Ray instance (~15 s of CPU); the fast lane keeps the pool of two and the no-Ray error
def test_ray_backend_equals_local_byte_for_byte(local_runs, ray_instance):
    root, kw = local_runs
    rep = run_stress(4, root / "ray", workers=2, backend="ray", **kw)
    assert _outputs(root / "ray") == _outputs(root / "w1")
    run = json.loads((root / "ray" / "run.json").read_text())
    assert run["backend"] == "ray" and run["workers"] == 2 and run["units_computed"] == 4
    assert run["compute_s"] > 0 and sorted(run["computed_units"]) == [0, 1, 2, 3]
    assert rep["strategies"]["whap"]["episodes"] == 4
    assert ray_instance.is_initialized()  # a Ray the caller started is left running


def test_parquet_is_readable_with_pyarrow_alone_and_matches_the_report(local_runs):
    root, _ = local_runs
    code = (
        "import json, sys, pyarrow.parquet as pq\n"
        "t = pq.read_table(sys.argv[1])\n"
        "print(json.dumps({'rows': t.num_rows, 'columns': t.column_names, "
        "'index': t.column('index').to_pylist(), 'strategy': t.column('strategy').to_pylist(), "
        "'contact_step': t.column('contact.step').to_pylist() if 'contact.step' in t.column_names else None, "
        "'min_sensed': t.column('min_clearance_sensed').to_pylist(), "
        "'whap_loaded': any(m.startswith('whap_console') for m in sys.modules)}))\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", code, str(root / "w1" / "episodes.parquet")], capture_output=True,
                       text=True, timeout=120, env=env, cwd="/")
    assert r.returncode == 0, r.stderr
    t = json.loads(r.stdout)
    assert not t["whap_loaded"]
    assert t["rows"] == 8 and t["index"] == [0, 0, 1, 1, 2, 2, 3, 3]
    assert t["strategy"] == ["whap", "none"] * 4
    assert {"seed", "scenario", "target_sensor", "gap", "steps", "min_clearance_by_link.link3"} <= set(t["columns"])
    report = json.loads((root / "w1" / "stress.json").read_text())
    for k, s in enumerate(t["strategy"]):
        contacts = {c["index"]: c["step"] for c in report["strategies"][s]["contacts"]}
        step = t["contact_step"][k] if t["contact_step"] else None
        assert step == contacts.get(t["index"][k])
    whap = [m for m, s in zip(t["min_sensed"], t["strategy"], strict=False) if s == "whap"]
    assert min(whap) == report["strategies"]["whap"]["min_clearance_sensed"]


def test_without_ray_the_backend_names_the_extra_in_one_line(tmp_path, monkeypatch):
    shim = tmp_path / "shim"
    shim.mkdir()
    (shim / "sitecustomize.py").write_text("import sys\nsys.modules['ray'] = None  # `import ray` fails\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(shim), str(ROOT)]))
    check = subprocess.run([sys.executable, "-c", "import ray"], capture_output=True, text=True, env=env,
                           timeout=60)
    assert check.returncode != 0  # the shim works: ray cannot be imported
    # the real command once, in a fresh interpreter without ray ...
    r = subprocess.run([sys.executable, "-m", "whap_console.cli", "stress", "--episodes", "1", "--out",
                        str(tmp_path / "o"), "--backend", "ray"], capture_output=True, text=True, env=env, timeout=120)
    results = [(["stress"], r)]
    # ... and every campaign command in this process with `import ray` failing the same way
    monkeypatch.setitem(sys.modules, "ray", None)
    for cmd in (["stress", "--episodes", "1"], ["compare"], ["coverage"]):
        results.append((cmd, cli(*cmd, "--out", tmp_path / "o", "--backend", "ray")))
    for cmd, r in results:
        assert r.returncode == 2, (cmd, r.stderr)
        lines = [l for l in r.stderr.splitlines() if l.strip()]
        assert len(lines) == 1 and "whap-console[cluster]" in lines[0], (cmd, r.stderr)
        assert "Traceback" not in r.stderr


def test_cli_progress_shows_done_total_rate_and_eta(tmp_path):
    r = cli("stress", "--episodes", "3", "--workers", "1", "--batch-size", "1", "--out", tmp_path)  # not a TTY
    assert r.returncode == 0, r.stderr
    final = r.stderr.replace("\r", "\n").splitlines()
    bars = [l for l in final if l.startswith("stress [local ×1]")]
    assert bars, r.stderr
    # done/total, elapsed<ETA, rate, then stress's status: the summary's own count by its own name
    assert re.search(r"3/3 \[\d\d:\d\d<\d\d:\d\d, +[\d.]+(ep/s|s/ep), contacts on sensed faces: whap \d+\]",
                     bars[-1]), bars[-1]
    assert "overhead" in r.stdout and "3 batch(es) computed" in r.stdout


@pytest.mark.slow
def test_cli_ray_joins_a_running_cluster_and_reports_progress_through_the_driver(tmp_path, ray_instance, local_runs):
    """``--ray-address auto`` joins this module's Ray instance; the bar is the driver's, labelled ray."""
    root, _ = local_runs
    r = subprocess.run([sys.executable, "-m", "whap_console.cli", "stress", "--episodes", "4", "--seed", "5",
                        "--operator", "adversarial",
                        "--strategies", "whap,none", "--batch-size", "1", "--backend", "ray", "--ray-address",
                        "auto", "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    bars = [l for l in r.stderr.replace("\r", "\n").splitlines() if l.startswith("stress [ray ×2]")]
    assert bars and re.search(r"4/4 \[", bars[-1]), r.stderr[-2000:]
    assert _outputs(tmp_path) == _outputs(root / "w1")
