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


def _sched(tid: int) -> tuple[int, int, int]:
    return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority, os.getpriority(os.PRIO_PROCESS, tid)


def test_raise_threads_makes_the_given_threads_fifo_and_restore_gives_each_its_own_back():
    from whap_console.console.priority import CONSOLE_THREAD_RT_PRIORITY, raise_threads, restore_threads

    stop = threading.Event()
    workers = [threading.Thread(target=stop.wait) for _ in range(2)]
    for w in workers:
        w.start()
    me, a, b = threading.get_native_id(), workers[0].native_id, workers[1].native_id
    os.setpriority(os.PRIO_PROCESS, b, os.getpriority(os.PRIO_PROCESS, b) + 3)  # a thread with its own nice
    before = {tid: _sched(tid) for tid in (me, a, b)}
    try:
        changed, why = raise_threads([a, b])
        try:
            if _os_grants_fifo():
                assert why is None and set(changed) == {a, b}
                for tid in (a, b):
                    assert _sched(tid)[:2] == (os.SCHED_FIFO, CONSOLE_THREAD_RT_PRIORITY)
            else:
                assert why
            assert _sched(me) == before[me]  # not given: untouched
        finally:
            restore_threads(changed)
        assert {tid: _sched(tid) for tid in (me, a, b)} == before
    finally:
        stop.set()
        for w in workers:
            w.join()


def test_restore_resets_a_thread_that_inherited_fifo_after_the_raise():
    from whap_console.console.priority import raise_threads, restore_threads

    granted = _os_grants_fifo()
    stop, child_tid = threading.Event(), []
    ready = threading.Event()

    def parent():
        ready.wait()
        child = threading.Thread(target=stop.wait)
        child.start()
        child_tid.append(child.native_id)
        stop.wait()
        child.join()

    p = threading.Thread(target=parent)
    p.start()
    try:
        changed, why = raise_threads([p.native_id])
        ready.set()
        wait_for(lambda: child_tid, timeout=60)
        if not granted:  # refused: nothing became real-time, so nothing needs a reset
            assert why and os.sched_getscheduler(child_tid[0]) == os.SCHED_OTHER
            return
        assert why is None
        assert os.sched_getscheduler(child_tid[0]) == os.SCHED_FIFO  # Linux: a new thread inherits its creator's
        restore_threads(changed, started_since=[p.native_id, child_tid[0]])
        assert os.sched_getscheduler(child_tid[0]) == os.SCHED_OTHER
        assert os.sched_getscheduler(p.native_id) == os.SCHED_OTHER
    finally:
        ready.set()
        stop.set()
        p.join()


def test_the_console_raises_its_own_threads_while_it_runs_and_never_the_callers():
    from whap_console.console.app import Console
    from whap_console.console.priority import CONSOLE_THREAD_RT_PRIORITY, thread_ids

    me = threading.get_native_id()
    before_me, before_ids = _sched(me), thread_ids()
    c = Console(port=0).start()
    try:
        ui = c.ui._thread.native_id
        if _os_grants_fifo():
            assert c.priority_refused is None
            assert _sched(ui)[:2] == (os.SCHED_FIFO, CONSOLE_THREAD_RT_PRIORITY)
            assert _sched(c.loop._thread.native_id)[:2] == (os.SCHED_FIFO, CONSOLE_RT_PRIORITY)
        else:
            assert c.priority_refused
        assert _sched(me) == before_me  # the caller's thread (here pytest's) keeps its priority
        for tid in before_ids & thread_ids():
            assert os.sched_getscheduler(tid) == os.SCHED_OTHER
    finally:
        c.stop()
    assert _sched(me) == before_me
    for tid in thread_ids():  # every thread the console left behind is back to normal scheduling
        assert os.sched_getscheduler(tid) == os.SCHED_OTHER, tid
    c2 = Console(port=0, realtime=False).start()
    try:
        assert c2.loop.scheduling != "SCHED_FIFO 10"
        assert all(os.sched_getscheduler(t) == os.SCHED_OTHER for t in thread_ids())
    finally:
        c2.stop()


def test_a_second_console_keeps_its_threads_raised_when_the_first_stops():
    from whap_console.console.app import Console
    from whap_console.console.priority import CONSOLE_THREAD_RT_PRIORITY

    c1 = Console(port=0).start()
    c2 = Console(port=0).start()
    try:
        ui2 = c2.ui._thread.native_id
        c1.stop()
        if _os_grants_fifo():
            assert _sched(ui2)[:2] == (os.SCHED_FIFO, CONSOLE_THREAD_RT_PRIORITY)
            assert _sched(c2.loop._thread.native_id)[:2] == (os.SCHED_FIFO, CONSOLE_RT_PRIORITY)
    finally:
        c1.stop()
        c2.stop()
    assert os.sched_getscheduler(threading.get_native_id()) == os.SCHED_OTHER
