"""Optional SpaceMouse (3Dconnexion, the modern Force-Torque Ball) on the server machine via ``pyspacemouse``.

``pyspacemouse`` (hidapi) is *not* a dependency. When it is not importable, or no device can be opened,
:meth:`SpaceMouseSource.available` returns False, :meth:`SpaceMouseSource.start` returns False and nothing else
happens. When present, a polling thread reads the device at ``poll_hz`` and posts mapped samples to the arbiter
as the ``"spacemouse"`` stream (so the same 100 ms watchdog applies: a stalled device stops the arm).

Mapping (pyspacemouse state, each axis in [-1, 1]): ``(x, y, z, roll, pitch, yaw)`` ->
``(vx, vy, vz, wx, wy, wz)`` times ``signs`` (default all +1; the device's axis conventions vary by model and
driver, so check the live twist once and flip signs as needed), with a dead zone. Deadman: the device button
``deadman_button`` (default 0, the left button) must be held, like the gamepad's; ``deadman_button=None``
disables that requirement (not recommended). Button ``toggle_frame_button`` (default 1) toggles world/tool.

Untested against real hardware here (no device in CI): the tests cover absence and a fake backend.
"""

from __future__ import annotations

import importlib
import logging
import threading
import time
from collections.abc import Sequence
from types import ModuleType
from typing import Any

import numpy as np

from whap_console.console.input.arbiter import InputArbiter
from whap_console.io.mapping import TwistCommand, shape_value

log = logging.getLogger("whap_console.console.input.spacemouse")

_AXES = ("x", "y", "z", "roll", "pitch", "yaw")


def _import_backend() -> ModuleType | None:
    try:
        return importlib.import_module("pyspacemouse")
    except Exception:  # ImportError, or a broken hidapi raising OSError at import time
        return None


class SpaceMouseSource:
    """Polls a SpaceMouse and posts to ``arbiter`` (see the module docstring).

    Args:
        arbiter: where samples go (``post_spacemouse``).
        poll_hz: polling rate [1/s].
        dead_zone: per-axis dead zone in [0, 1).
        signs: (6,) multipliers (+1/-1) applied to ``(x, y, z, roll, pitch, yaw)``.
        deadman_button / toggle_frame_button: device button indices, or None.
        backend: a module with pyspacemouse's ``open()`` / ``read()`` / ``close()`` API (default: import it).
    """

    def __init__(self, arbiter: InputArbiter, poll_hz: float = 100.0, dead_zone: float = 0.05,
                 signs: Sequence[float] = (1, 1, 1, 1, 1, 1), deadman_button: int | None = 0,
                 toggle_frame_button: int | None = 1, backend: Any = None):
        self.arbiter = arbiter
        self.poll_hz = float(poll_hz)
        self.dead_zone = float(dead_zone)
        self.signs = np.asarray(signs, dtype=float).reshape(6)
        self.deadman_button = deadman_button
        self.toggle_frame_button = toggle_frame_button
        self._backend = backend
        self._device: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.samples = 0
        self.errors = 0

    @staticmethod
    def library_available() -> bool:
        """True when ``pyspacemouse`` can be imported."""
        return _import_backend() is not None

    def _get_backend(self) -> Any:
        if self._backend is None:
            self._backend = _import_backend()
        return self._backend

    def available(self) -> bool:
        """True when the library is importable and a device can be opened (the probe closes it again).

        Never raises: a missing library, hidapi, device or permission gives False.
        """
        if self._thread is not None:
            return True
        opened = self._open()
        if opened is None:
            return False
        self._close(*opened)
        return True

    def _open(self) -> tuple[Any, Any] | None:
        """``(backend, device)`` or None when the library, hidapi, a device or the permission is missing."""
        be = self._get_backend()
        if be is None:
            return None
        try:
            dev = be.open()
        except Exception as e:  # noqa: BLE001 - any backend failure means "not available"
            log.info("SpaceMouse not available: %s", e)
            return None
        return (be, dev) if dev else None

    @staticmethod
    def _close(be: Any, dev: Any) -> None:
        try:
            if hasattr(dev, "close"):
                dev.close()
            elif hasattr(be, "close"):
                be.close()
        except Exception:  # noqa: BLE001
            pass

    def start(self) -> bool:
        """Open the device and start the polling thread. Returns False (and does nothing) when unavailable."""
        if self._thread is not None:
            return True
        opened = self._open()
        if opened is None:
            return False
        _, dev = opened
        self._device = dev
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="whap-spacemouse", daemon=True)
        self._thread.start()
        return True

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop polling and close the device (idempotent)."""
        t = self._thread
        if t is None:
            return
        self._stop.set()
        t.join(timeout_s)
        self._thread = None
        if self._device is not None:
            self._close(self._backend, self._device)
            self._device = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def to_command(self, state: Any) -> TwistCommand:
        """Map one pyspacemouse state (``x, y, z, roll, pitch, yaw`` in [-1, 1], ``buttons``) to a command."""
        tw = np.zeros(6)
        for k, name in enumerate(_AXES):
            try:
                v = float(getattr(state, name))
            except (AttributeError, TypeError, ValueError):
                v = 0.0
            tw[k] = self.signs[k] * shape_value(v, self.dead_zone, 0.0)
        buttons = getattr(state, "buttons", None)
        if buttons is None:
            buttons = getattr(state, "button", [])
        try:
            buttons = [bool(b) for b in buttons]
        except TypeError:
            buttons = []

        def held(i: int | None) -> bool:
            return i is not None and 0 <= i < len(buttons) and buttons[i]

        deadman = True if self.deadman_button is None else held(self.deadman_button)
        return TwistCommand(np.clip(tw, -1, 1), deadman=deadman, toggle_frame=held(self.toggle_frame_button))

    def _read(self) -> Any:
        dev = self._device
        if dev is not None and hasattr(dev, "read"):
            return dev.read()
        return self._backend.read()

    def _loop(self) -> None:
        period = 1.0 / self.poll_hz
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                state = self._read()
            except Exception as e:  # noqa: BLE001 - a device error stops the stream; the watchdog zeroes
                self.errors += 1
                log.warning("SpaceMouse read failed, stopping: %s", e)
                break
            if state is not None:
                self.arbiter.post_spacemouse(self.to_command(state))
                self.samples += 1
            self._stop.wait(max(0.0, period - (time.monotonic() - t0)))
