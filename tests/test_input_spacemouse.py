"""SpaceMouse: absence (library or device) breaks nothing; with a fake backend, samples reach the arbiter."""

from __future__ import annotations

import importlib.util
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

import whap_console.console.input.spacemouse as sm_mod
from whap_console.console.input.arbiter import InputArbiter
from whap_console.console.input.spacemouse import SpaceMouseSource


def test_library_absent_is_clean(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyspacemouse", None)  # makes `import pyspacemouse` raise ImportError
    arb = InputArbiter()
    threads = set(threading.enumerate())
    src = SpaceMouseSource(arb)
    assert SpaceMouseSource.library_available() is False
    assert src.available() is False
    assert src.start() is False
    assert not src.running
    src.stop()
    assert set(threading.enumerate()) == threads
    assert arb.current().status == "no driver"


@pytest.mark.skipif(importlib.util.find_spec("pyspacemouse") is not None, reason="pyspacemouse is installed here")
def test_really_not_installed():
    assert SpaceMouseSource(InputArbiter()).available() is False


class FakeBackend:
    """pyspacemouse's module API: open() -> device or None, read() -> state, close()."""

    def __init__(self, device=True, fail_open=False):
        self.device, self.fail_open = device, fail_open
        self.state = SimpleNamespace(t=0.0, x=0.0, y=0.0, z=0.0, roll=0.0, pitch=0.0, yaw=0.0, buttons=[0, 0])
        self.opened = self.closed = 0

    def open(self):
        if self.fail_open:
            raise OSError("hidapi: cannot open")
        self.opened += 1
        return self.device and object()

    def read(self):
        return self.state

    def close(self):
        self.closed += 1


def test_device_absent_or_broken():
    arb = InputArbiter()
    assert SpaceMouseSource(arb, backend=FakeBackend(device=False)).available() is False
    assert SpaceMouseSource(arb, backend=FakeBackend(fail_open=True)).available() is False
    assert SpaceMouseSource(arb, backend=FakeBackend(fail_open=True)).start() is False


def test_fake_device_drives_through_arbiter():
    arb = InputArbiter(active_source="spacemouse")
    arb.connect("A")
    arb.take_control("A")
    be = FakeBackend()
    src = SpaceMouseSource(arb, backend=be, poll_hz=200, signs=(1, 1, 1, 1, 1, -1))
    assert src.available() is True
    assert src.start() is True
    try:
        be.state.x, be.state.yaw = 0.8, 0.5
        time.sleep(0.05)
        assert arb.current().status == "deadman released"       # button 0 not held
        be.state.buttons = [1, 0]
        deadline = time.monotonic() + 1.0
        while not arb.current().moving and time.monotonic() < deadline:
            time.sleep(0.005)
        tw = arb.current().twist_fraction
        assert tw[0] == pytest.approx((0.8 - 0.05) / 0.95) and tw[5] < 0 and np.all(tw[1:5] == 0)
    finally:
        src.stop()
    assert not src.running and be.closed >= 1
    time.sleep(0.15)
    assert arb.current().status == "input lost"                  # stopped device -> watchdog zeroes


def test_read_error_stops_stream(monkeypatch):
    arb = InputArbiter(active_source="spacemouse")
    be = FakeBackend()

    def boom():
        raise OSError("unplugged")

    be.read = boom
    src = SpaceMouseSource(arb, backend=be)
    assert src.start()
    deadline = time.monotonic() + 1.0
    while src.running and time.monotonic() < deadline:
        time.sleep(0.005)
    assert not src.running and src.errors == 1
    src.stop()


def test_module_import_does_not_need_pyspacemouse():
    assert sm_mod._import_backend() is None or sm_mod._import_backend().__name__ == "pyspacemouse"
