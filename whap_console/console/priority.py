"""The console process's CPU priority: its threads ahead of the machine's normal work.

The control loop's own thread asks for ``SCHED_FIFO`` (:class:`~whap_console.sim.loop.ControlLoop`
``realtime_priority``), but it shares the interpreter's lock with the console's other threads (viser's event
loop, the UI thread): when one of them holds the lock and the OS preempts it for another process, the loop waits
for it however high its own priority — measured on this 2-core machine as overruns that start late. So while the
console runs, every thread of its process gets a higher priority (a lower nice value, :data:`CONSOLE_NICE`); on
stop each thread gets its own back. Linux only (threads are tasks under ``/proc/self/task``); needs root or
``CAP_SYS_NICE`` — refused, nothing changes and :func:`raise_threads` says so.
"""

from __future__ import annotations

import os
from pathlib import Path

CONSOLE_NICE = -10  #: the nice value of the console's threads while it runs (normal work runs at 0)
_TASKS = Path("/proc/self/task")


def _tids() -> list[int]:
    try:
        return [int(t) for t in os.listdir(_TASKS)]
    except OSError:
        return []


def raise_threads(nice: int = CONSOLE_NICE) -> tuple[dict[int, int], str | None]:
    """Set every thread of this process to ``nice`` where it is higher (lower priority).

    Returns ``(previous nice per thread id that was changed, None)``, or ``({}, why)`` when the OS refused (no
    permission) or cannot (no ``/proc/self/task``)."""
    changed: dict[int, int] = {}
    tids = _tids()
    if not tids:
        return changed, "no /proc/self/task"
    for tid in tids:
        try:
            old = os.getpriority(os.PRIO_PROCESS, tid)
            if old > nice:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
                changed[tid] = old
        except ProcessLookupError:  # the thread ended meanwhile
            continue
        except OSError as exc:
            restore_threads(changed)
            return {}, exc.strerror or str(exc)
    return changed, None


def restore_threads(changed: dict[int, int]) -> None:
    """Give each thread in ``changed`` (from :func:`raise_threads`) its previous nice value, if it still runs.

    Lowering a priority needs no permission, so this cannot be refused."""
    for tid, old in changed.items():
        try:
            os.setpriority(os.PRIO_PROCESS, tid, old)
        except OSError:  # the thread ended
            continue
