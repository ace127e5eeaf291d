"""The console's threads ahead of the machine's normal work while it runs.

The control loop's own thread asks for ``SCHED_FIFO`` (:class:`~whap_console.sim.loop.ControlLoop`
``realtime_priority``, :data:`~whap_console.core.constants.CONSOLE_RT_PRIORITY`), but it shares the interpreter's
lock with the console's other threads (viser's event loop and its callback pool, the UI thread, the input server):
when one of them holds the lock and the OS preempts it for another process, the loop waits for it however high
its own priority. A nice value cannot prevent that: Linux groups the processes of each session (autogroup, on by
default), nice only orders threads *within* a group, and every group gets an equal share of a busy CPU — traced on
this 2-core machine with ``perf sched`` as console threads at nice −10 runnable for 42–72 ms while other sessions'
processes ran, and the loop woken every 0.5 ms (the switch interval) to find the lock still held.

So while the console runs, the threads *it started* (not the caller's: a test's or a script's main thread keeps
its priority) run under ``SCHED_FIFO`` at :data:`CONSOLE_THREAD_RT_PRIORITY`, below the loop's, and threads they
start inherit it (Linux). These threads sleep between short pieces of work (about 15 % of a core at 100 Hz with
one browser), so normal work keeps the CPU; the kernel's real-time throttling (95 % per second by default) bounds a
runaway. Where the OS refuses (no root or ``CAP_SYS_NICE``; not Linux) the threads get nice :data:`CONSOLE_NICE`
if that is allowed, else nothing changes and :func:`raise_threads` says why. On stop each thread gets its own
scheduling back. Linux only (threads are tasks under ``/proc/self/task``).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

CONSOLE_THREAD_RT_PRIORITY = 5  #: SCHED_FIFO priority of the console's threads (the control loop's is higher)
CONSOLE_NICE = -10  #: the fallback when SCHED_FIFO is refused: the nice value of the console's threads
_TASKS = Path("/proc/self/task")
_RAISED: set[int] = set()  # threads some running console raised and has not restored yet (two consoles in a process)


@dataclass(frozen=True)
class ThreadScheduling:
    """What a thread had before :func:`raise_threads` changed it (``policy`` as ``os.sched_getscheduler``)."""

    policy: int
    priority: int
    nice: int


def thread_ids() -> set[int]:
    """The kernel thread ids of this process now (empty where ``/proc/self/task`` does not exist)."""
    try:
        return {int(t) for t in os.listdir(_TASKS)}
    except OSError:
        return set()


def _state(tid: int) -> ThreadScheduling:
    return ThreadScheduling(os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority,
                            os.getpriority(os.PRIO_PROCESS, tid))


def raise_threads(tids: Iterable[int], rt_priority: int = CONSOLE_THREAD_RT_PRIORITY,
                  nice: int = CONSOLE_NICE) -> tuple[dict[int, ThreadScheduling], str | None]:
    """Run each thread in ``tids`` under ``SCHED_FIFO`` at ``rt_priority`` (one already real-time is left alone);
    refused, give each nice ``nice`` where it is higher.

    Returns ``(what each changed thread had before, None)``, ``(…, "nice N (SCHED_FIFO refused: why)")`` after the
    fallback, or ``({}, why)`` when the OS refused both."""
    changed: dict[int, ThreadScheduling] = {}
    refused: str | None = None
    for tid in sorted(set(tids)):
        try:
            before = _state(tid)
            if before.policy in (os.SCHED_FIFO, os.SCHED_RR):
                continue
            if refused is None:
                try:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(rt_priority))
                    changed[tid] = before
                    continue
                except PermissionError as exc:
                    refused = exc.strerror or str(exc)
            if before.nice > nice:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
                changed[tid] = before
        except ProcessLookupError:  # the thread ended meanwhile
            continue
        except (AttributeError, OSError) as exc:  # not Linux, or no permission for the nice value either
            restore_threads(changed)
            return {}, getattr(exc, "strerror", None) or str(exc)
    _RAISED.update(changed)
    return changed, None if refused is None else f"nice {nice} (SCHED_FIFO refused: {refused})"


def restore_threads(changed: dict[int, ThreadScheduling], started_since: Iterable[int] = (),
                    rt_priority: int = CONSOLE_THREAD_RT_PRIORITY) -> None:
    """Give each thread in ``changed`` (from :func:`raise_threads`) its previous scheduling, if it still runs, and
    each thread of ``started_since`` that inherited ``SCHED_FIFO`` ``rt_priority`` from one of them normal
    scheduling (a control loop's own higher priority is its own).

    A thread another running console raised is left to that console. Lowering a priority needs no permission, so
    this cannot be refused."""
    _RAISED.difference_update(changed)
    for tid, old in changed.items():
        try:
            os.sched_setscheduler(tid, old.policy, os.sched_param(old.priority))
            os.setpriority(os.PRIO_PROCESS, tid, old.nice)
        except OSError:  # the thread ended
            continue
    for tid in set(started_since) - set(changed) - _RAISED:
        try:
            if (os.sched_getscheduler(tid) == os.SCHED_FIFO
                    and os.sched_getparam(tid).sched_priority == rt_priority):  # inherited, not a loop's own
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            continue
