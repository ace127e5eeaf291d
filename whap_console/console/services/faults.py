"""Fault injection from the panel and the fault read-outs (:mod:`whap_console.core.faults`).

Snapshots carry :class:`~whap_console.core.faults.FaultStatus` values ``(sensor, kind, bypassed)``; this service
turns them into the scene's masks and the panel's text, and posts the panel's actions to the loop.
"""

from __future__ import annotations

import numpy as np

from whap_console.core import faults as faults_core
from whap_console.core.faults import FaultStatus
from whap_console.sim.loop import Call

FAULT_ACTIONS = ("inject", "clear", "bypass", "unbypass")


def fault_status(f) -> FaultStatus:
    """A snapshot's fault entry as a :class:`FaultStatus` (recordings may hold plain tuples)."""
    if isinstance(f, FaultStatus):
        return f
    return FaultStatus(int(f[0]), str(f[1]) if len(f) > 1 else "fault", bool(f[2]) if len(f) > 2 else False)


class FaultService:
    """The injector and monitor of the console's simulation (installed when it has none)."""

    def __init__(self, app, sim):
        self.app = app
        self.names = list(sim.skin.names)
        if sim.fault_monitor is None:
            self.injector, self.monitor = faults_core.install_faults(sim)
        else:
            self.injector, self.monitor = sim.fault_injector, sim.fault_monitor

    @property
    def available(self) -> bool:
        return self.injector is not None and self.monitor is not None

    def masks(self, snap, m: int) -> tuple[np.ndarray, np.ndarray]:
        """``(faulted (m,), bypassed (m,))`` boolean masks of a snapshot's flagged sensors."""
        faulted = np.zeros(m, bool)
        bypassed = np.zeros(m, bool)
        for f in map(fault_status, snap.faults or ()):
            if 0 <= f.sensor < m:
                (bypassed if f.bypassed else faulted)[f.sensor] = True
        return faulted, bypassed

    def name(self, i: int) -> str:
        return self.names[i] if 0 <= i < len(self.names) else str(i)

    def warning(self, snap) -> str | None:
        """The status line's part about sensor faults, or None."""
        if not snap.faults:
            return None
        items = [f"{self.name(f.sensor)} ({f.kind}{', BYPASSED' if f.bypassed else ''})"
                 for f in map(fault_status, snap.faults)]
        return "sensor fault " + ", ".join(items)

    def text(self, snap) -> str:
        """The Faults folder's markdown."""
        if snap is None or not snap.faults:
            injected = self.injector.active if self.injector is not None else {}
            if injected:
                return "Injected: " + ", ".join(f"{self.name(i)} {k}" for i, (k, _) in injected.items())
            return "No faults."
        return "\n".join(f"- {self.name(f.sensor)}: {f.kind}"
                         f"{' — **bypassed** (ignored!)' if f.bypassed else ' — fail-safe (d_min)'}"
                         for f in map(fault_status, snap.faults))

    def post_action(self, action: str, index: int, kind: str, value: float) -> None:
        """Apply a panel action in the loop thread: ``inject`` (``value`` [V] for ``offset``), ``clear``,
        ``bypass``, ``unbypass``."""
        inj, mon = self.injector, self.monitor
        if inj is None or mon is None or action not in FAULT_ACTIONS:
            return

        def fn(loop) -> None:
            if action == "inject":
                inj.inject(index, kind, value if kind == "offset" else None)
            elif action == "clear":
                inj.clear(index)
                mon.clear(index)
            elif action == "bypass":
                mon.bypass(index)
            elif action == "unbypass":
                mon.unbypass(index)

        self.app.loop.post(Call(fn, f"fault {action}"))
