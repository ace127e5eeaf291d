"""core/disk_cache.py: derived tables built once per machine, not once per process; never a different result."""

from __future__ import annotations

import numpy as np
import pytest

from whap_console.core import disk_cache


def test_built_once_then_loaded_and_keyed_by_inputs_and_source(tmp_path, monkeypatch):
    monkeypatch.setenv("WHAP_CONSOLE_CACHE", str(tmp_path))
    calls = []

    def build():
        calls.append(1)
        return {"table": np.arange(5.0)}

    key = disk_cache.cache_key("t", (b"abc", 1.5, ("x", 2)), [disk_cache.__file__])
    a, loaded_a = disk_cache.cached_build(key, build)
    b, loaded_b = disk_cache.cached_build(key, build)
    assert (loaded_a, loaded_b) == (False, True) and len(calls) == 1
    assert np.array_equal(a["table"], b["table"])
    assert disk_cache.cache_key("t", (b"abc", 1.5, ("x", 3)), [disk_cache.__file__]) != key  # another input
    assert disk_cache.cache_key("t", (b"abc", 1.5, ("x", 2)), [__file__]) != key  # another source
    # a corrupt entry is rebuilt and overwritten
    (tmp_path / f"{key}.pkl").write_bytes(b"not a pickle")
    c, loaded_c = disk_cache.cached_build(key, build)
    assert not loaded_c and len(calls) == 2 and np.array_equal(c["table"], a["table"])
    assert disk_cache.cached_build(key, build)[1]


def test_off_disables_it_and_an_unwritable_folder_only_costs_the_build(tmp_path, monkeypatch):
    monkeypatch.setenv("WHAP_CONSOLE_CACHE", "off")
    assert disk_cache.cache_dir() is None
    assert disk_cache.cached_build("k", lambda: 7) == (7, False)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv("WHAP_CONSOLE_CACHE", str(blocker / "sub"))  # cannot be created
    assert disk_cache.cached_build("k", lambda: 8) == (8, False)


@pytest.mark.slow  # two guard builds (a few seconds each)
def test_the_edge_guard_from_the_cache_is_the_built_one(tmp_path, monkeypatch):
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_physics import SensorPhysics
    from whap_console.core.sensor_skin import load_skin
    from whap_console.core.strategies import edge_points

    monkeypatch.setenv("WHAP_CONSOLE_CACHE", str(tmp_path))
    robot, skin, model = RobotModel(), load_skin(), SensorPhysics()
    monkeypatch.setattr(edge_points, "_CACHE", {})
    first = edge_points.EdgePointGuard.cached(skin, robot, model, 0.003)
    assert list(tmp_path.glob("edge_guard-*.pkl"))
    monkeypatch.setattr(edge_points, "_CACHE", {})  # a new process: only the disk cache
    again = edge_points.EdgePointGuard.cached(skin, robot, model, 0.003)
    from whap_console.core.clearance import ClearanceModel

    built = edge_points.EdgePointGuard(skin, robot, model, 0.003, ClearanceModel(robot))  # as cached() builds it
    assert again is not first
    for name, value in vars(built).items():
        other = vars(again)[name]
        if isinstance(value, np.ndarray):
            assert np.array_equal(value, other), name
    assert again.points.link_names == built.points.link_names


def test_the_folder_is_bounded_least_recently_used_first(tmp_path, monkeypatch):
    """After a write, the least recently used entries go until the folder holds at most
    ``$WHAP_CONSOLE_CACHE_MAX_MB``; a read marks an entry used; the entry just written always stays."""
    import os

    monkeypatch.setenv("WHAP_CONSOLE_CACHE", str(tmp_path))
    monkeypatch.setenv("WHAP_CONSOLE_CACHE_MAX_MB", "0.25")  # 262,144 bytes: two of the ~100 kB entries below
    table = lambda: np.zeros(12_500)  # noqa: E731  (100 kB pickled)
    disk_cache.cached_build("a", table)
    disk_cache.cached_build("b", table)
    os.utime(tmp_path / "a.pkl", (1000.0, 1000.0))  # a is older than b ...
    os.utime(tmp_path / "b.pkl", (2000.0, 2000.0))
    assert disk_cache.cached_build("a", table)[1]  # ... until it is read: now b is the least recently used
    disk_cache.cached_build("c", table)  # 300 kB > the bound
    assert sorted(p.name for p in tmp_path.glob("*.pkl")) == ["a.pkl", "c.pkl"]
    monkeypatch.setenv("WHAP_CONSOLE_CACHE_MAX_MB", "0.01")  # smaller than one entry: only the new one stays
    disk_cache.cached_build("d", table)
    assert [p.name for p in tmp_path.glob("*.pkl")] == ["d.pkl"]
    assert disk_cache.max_bytes() == int(0.01 * 1024 * 1024)
    monkeypatch.setenv("WHAP_CONSOLE_CACHE_MAX_MB", "lots")
    assert disk_cache.max_bytes() == int(disk_cache.DEFAULT_MAX_MB * 1024 * 1024)  # unreadable: the default
