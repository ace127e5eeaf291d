"""The control loop's thread may run under SCHED_FIFO (the console asks for it): granted, the OS reports it for
that thread only; refused, the loop runs normally and says why."""

from __future__ import annotations

import os
import threading

import pytest
from support import wait_for

from whap_console.core.constants import CONSOLE_RT_PRIORITY
from whap_console.sim.loop import ControlLoop
from whap_console.sim.simulation import Simulation


def _os_grants_fifo() -> bool:
    """Whether this process may put a thread under SCHED_FIFO (tried in a throwaway thread)."""
    out = []

    def probe():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            out.append(True)
        except (AttributeError, OSError):
            out.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return out[0]


@pytest.fixture(scope="module")
def sim():
    return Simulation.default()


def _started(loop: ControlLoop) -> ControlLoop:
    loop.start()
    wait_for(lambda: loop.scheduling != "not started" and loop.stats.steps > 0, 30, "the loop to start")
    return loop


def test_the_loop_thread_gets_fifo_or_says_why_not(sim):
    loop = _started(ControlLoop(sim, realtime_priority=CONSOLE_RT_PRIORITY))
    try:
        tid = loop._thread.native_id
        if _os_grants_fifo():
            assert loop.scheduling == f"SCHED_FIFO {CONSOLE_RT_PRIORITY}"
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO
            assert os.sched_getparam(tid).sched_priority == CONSOLE_RT_PRIORITY
        else:
            assert loop.scheduling.startswith("normal (SCHED_FIFO refused: "), loop.scheduling
            assert os.sched_getscheduler(tid) == os.SCHED_OTHER
        assert os.sched_getscheduler(0) == os.SCHED_OTHER  # only the loop's thread, not the caller's
    finally:
        loop.stop()


def test_default_is_normal_scheduling_and_bad_priorities_are_refused(sim):
    loop = _started(ControlLoop(sim))
    try:
        assert loop.scheduling == "normal"
        assert os.sched_getscheduler(loop._thread.native_id) == os.SCHED_OTHER
    finally:
        loop.stop()
    for bad in (0, 100):
        with pytest.raises(ValueError, match="realtime_priority"):
            ControlLoop(sim, realtime_priority=bad)


def test_the_console_asks_for_it_and_its_status_line_says_so():
    from whap_console.console.app import Console

    assert Console(port=0, realtime=False).loop.realtime_priority is None
    c = Console(port=0).start()
    try:
        assert c.loop.realtime_priority == CONSOLE_RT_PRIORITY
        wait_for(lambda: c.loop.scheduling != "not started", 30, "the loop to start")
        line = c.status_text(None).splitlines()[0]
        if _os_grants_fifo():
            assert "real-time priority" in line, line
        else:
            assert "SCHED_FIFO refused" in line, line
    finally:
        c.stop()


def _may_raise_nice() -> bool:
    old = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), old - 1)
    except OSError:
        return False
    os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), old)
    return True


def test_raise_threads_raises_every_thread_and_restore_gives_each_its_own_back():
    from whap_console.console.priority import CONSOLE_NICE, raise_threads, restore_threads

    stop = threading.Event()
    worker = threading.Thread(target=stop.wait)
    worker.start()
    me, other = threading.get_native_id(), worker.native_id
    before = {tid: os.getpriority(os.PRIO_PROCESS, tid) for tid in (me, other)}
    try:
        changed, why = raise_threads()
        try:
            if _may_raise_nice():
                assert why is None and {me, other} <= set(changed)
                assert os.getpriority(os.PRIO_PROCESS, me) == CONSOLE_NICE
                assert os.getpriority(os.PRIO_PROCESS, other) == CONSOLE_NICE
            else:
                assert changed == {} and why
        finally:
            restore_threads(changed)
        assert {tid: os.getpriority(os.PRIO_PROCESS, tid) for tid in (me, other)} == before
    finally:
        stop.set()
        worker.join()


def test_the_console_raises_its_threads_while_it_runs_only():
    from whap_console.console.app import Console
    from whap_console.console.priority import CONSOLE_NICE

    me = threading.get_native_id()
    before = os.getpriority(os.PRIO_PROCESS, me)
    c = Console(port=0).start()
    try:
        if _may_raise_nice():
            assert c.priority_refused is None
            assert os.getpriority(os.PRIO_PROCESS, me) == CONSOLE_NICE
            assert os.getpriority(os.PRIO_PROCESS, c.loop._thread.native_id) <= CONSOLE_NICE
        else:
            assert c.priority_refused
    finally:
        c.stop()
    assert os.getpriority(os.PRIO_PROCESS, me) == before
    c2 = Console(port=0, realtime=False).start()
    try:
        assert os.getpriority(os.PRIO_PROCESS, me) == before and c2.loop.scheduling != "SCHED_FIFO 10"
    finally:
        c2.stop()
