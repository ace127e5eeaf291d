"""The simulation loop: steps a :class:`~whap_console.sim.simulation.Simulation` at a fixed period in its own thread.

Nothing outside this thread touches the simulation. UI callbacks and input devices :meth:`ControlLoop.post`
commands (small dataclasses with an ``apply(loop)`` method); the loop applies every pending command at the
start of a cycle, builds the operator twist, steps, and hands the snapshot to its subscribers (the viser scene
and plots, the recorder). Snapshot subscribers run in the loop thread and must be quick (they throttle
themselves).

The operator twist: ``twist = fraction ⊙ [v_max·3, ω_max·3] · speed_scale`` where ``fraction`` ``(6,)`` in
[-1, 1] comes from the loop's one input source — the console's input arbiter
(:mod:`whap_console.console.input`), or headless :class:`HeldTwist` — and motion is zero unless **Enable motion**
is on (and without a source).
"""

from __future__ import annotations

import itertools
import math
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from whap_console.core.constants import CONSOLE_V_MAX, CONSOLE_W_MAX
from whap_console.core.obstacles import Obstacle
from whap_console.sim.simulation import MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED, Simulation, Snapshot

_isfinite = math.isfinite


@dataclass
class OperatorState:
    """What the operator set in the panel (owned by the loop thread)."""

    enabled: bool = False
    speed_scale: float = 1.0
    v_max: float = CONSOLE_V_MAX  # [m/s] at full deflection
    w_max: float = CONSOLE_W_MAX  # [rad/s] at full deflection
    input_status: str = "no input"

    def twist(self, fraction: np.ndarray) -> np.ndarray:
        """``(6,)`` [m/s, rad/s]: ``fraction`` with non-finite entries zeroed and clipped to [-1, 1], times
        ``[v_max·3, ω_max·3] · speed_scale`` (clipped to [0, 1]); zero unless enabled.

        Six scalars in plain Python (the same IEEE products as the numpy form ``clip(nan_to_num(f), -1, 1) *
        (scale · s)``, bit for bit, ``tests/test_loop_operator.py``): it runs once per control period, and numpy's
        ``nan_to_num``/``clip`` wrappers cost ~20 µs here (issue 16)."""
        if not self.enabled:
            return np.zeros(6)
        s = self.speed_scale
        s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else float(s))
        v, w = self.v_max * s, self.w_max * s
        out = []
        for i, x in enumerate(np.asarray(fraction, float).reshape(6).tolist()):
            x = (-1.0 if x < -1.0 else (1.0 if x > 1.0 else x)) if _isfinite(x) else 0.0
            out.append(x * (v if i < 3 else w))
        return np.array(out)


@dataclass(frozen=True)
class HeldOutput:
    """What :meth:`HeldTwist.current` reports (the fields the loop reads from an input source)."""

    twist_fraction: np.ndarray
    status: str = "driving"
    driver_epoch: int | None = None
    frame: str | None = None


class HeldTwist:
    """A headless input source: one twist fraction ``(6,)`` in [-1, 1] held until :meth:`set` or :meth:`stop`
    (scripts, tests, recordings made without the console). Thread-safe. The console's source is its input
    arbiter instead; both own the operator's fraction, so the loop has no slider state of its own.

    Args:
        fraction: the held fraction of ``[v_max·3, ω_max·3]`` (default zero).
        frame: the twist frame to apply (``"world"`` / ``"tool"``), or None to leave the simulation's.
    """

    def __init__(self, fraction=(0.0,) * 6, frame: str | None = None):
        self._lock = threading.Lock()
        self.frame = frame
        self.set(fraction)

    def set(self, fraction) -> None:
        f = np.asarray(fraction, float).reshape(6)
        with self._lock:
            self._fraction = np.clip(np.nan_to_num(f, nan=0.0, posinf=0.0, neginf=0.0), -1.0, 1.0)

    def stop(self) -> None:
        self.set(np.zeros(6))

    def current(self, now: float | None = None) -> HeldOutput:
        with self._lock:
            f = self._fraction.copy()
        return HeldOutput(f, "driving" if np.any(f) else "holding zero", None, self.frame)


# --- commands ------------------------------------------------------------------------------------
@dataclass
class SetEnabled:
    """Enable motion on or off. ``driver_epoch``: the input source's driver epoch when the driver asked (see
    :meth:`ControlLoop.operator_twist`); switching on is ignored when the driver changed since then (an old
    driver's late "on" is never inherited by the new one), and a takeover not yet seen by the loop is applied
    first (a new driver's "on" right after its takeover is kept)."""

    enabled: bool
    driver_epoch: int | None = None

    def apply(self, loop: ControlLoop) -> None:
        if self.enabled and self.driver_epoch is not None:
            loop.observe_driver_epoch(loop.input_driver_epoch())
            if self.driver_epoch != loop._driver_epoch:
                loop.stale_enables += 1
                return
        loop.operator.enabled = bool(self.enabled)


@dataclass
class SetSpeed:
    speed_scale: float | None = None
    v_max: float | None = None
    w_max: float | None = None

    def apply(self, loop: ControlLoop) -> None:
        """Values outside (0, MAX_LINEAR_SPEED] / (0, MAX_ANGULAR_SPEED] (the console's maxima) are refused."""
        op = loop.operator
        if self.speed_scale is not None and np.isfinite(self.speed_scale):
            op.speed_scale = float(np.clip(self.speed_scale, 0.0, 1.0))
        if self.v_max is not None and np.isfinite(self.v_max) and 0 < self.v_max <= MAX_LINEAR_SPEED:
            op.v_max = float(self.v_max)
        if self.w_max is not None and np.isfinite(self.w_max) and 0 < self.w_max <= MAX_ANGULAR_SPEED:
            op.w_max = float(self.w_max)


@dataclass
class Stop:
    """Zero the twist (sliders back to 0; motion stays enabled or not as it was).

    Posted through :meth:`ControlLoop.post_priority` it jumps the command queue; ``received_s`` (server
    clock, ``time.monotonic`` [s]) is when the STOP message arrived, and the loop logs ``(received_s,
    applied_s)`` in :attr:`ControlLoop.stop_log` so that the delay is measured on the server's own clock.
    """

    received_s: float | None = None
    source: str = ""

    def apply(self, loop: ControlLoop) -> None:
        if loop.input is not None and hasattr(loop.input, "stop"):
            loop.input.stop()
        loop.stop_log.append((self.received_s, time.monotonic(), self.source))
        del loop.stop_log[:-100]


@dataclass
class SetFrame:
    frame: str

    def apply(self, loop: ControlLoop) -> None:
        loop.sim.set_twist_frame(self.frame)


@dataclass
class SetStrategy:
    name: str

    def apply(self, loop: ControlLoop) -> None:
        loop.sim.set_strategy(self.name)


@dataclass
class SetEstimate:
    """The distance estimate, ``"single"`` (the paper's) or ``"fusion"`` (:meth:`Simulation.set_estimate`)."""

    name: str

    def apply(self, loop: ControlLoop) -> None:
        loop.sim.set_estimate(self.name)


@dataclass
class SetPose:
    q: tuple

    def apply(self, loop: ControlLoop) -> None:
        loop.sim.set_q(np.asarray(self.q, float))


@dataclass
class ResetSim:
    q: tuple | None = None

    def apply(self, loop: ControlLoop) -> None:
        loop.sim.reset(None if self.q is None else np.asarray(self.q, float))


@dataclass
class AcknowledgeContact:
    """The operator acknowledges the protective stop (:meth:`Simulation.acknowledge_contact`): the arm backs off
    one period along the reverse of its last motion and the latch is released."""

    def apply(self, loop: ControlLoop) -> None:
        loop.sim.acknowledge_contact()


@dataclass
class UpdateObstacle:
    """Move or resize one obstacle by name; ``None`` fields keep their value."""

    name: str
    position_in_world: tuple | None = None
    rotation_obstacle_to_world: Any = None
    radius: float | None = None
    length: float | None = None
    extents: tuple | None = None

    def apply(self, loop: ControlLoop) -> None:
        obs = []
        for o in loop.sim.obstacles:
            if o.name == self.name:
                changes = {k: v for k, v in dict(position_in_world=self.position_in_world,
                                                 rotation_obstacle_to_world=self.rotation_obstacle_to_world,
                                                 radius=self.radius, length=self.length,
                                                 extents=self.extents).items() if v is not None}
                o = o.copy(**changes)
            obs.append(o)
        loop.sim.set_obstacles(obs)


@dataclass
class AddObstacle:
    obstacle: Obstacle

    def apply(self, loop: ControlLoop) -> None:
        loop.sim.set_obstacles(loop.sim.obstacles + [self.obstacle])


@dataclass
class RemoveObstacle:
    name: str

    def apply(self, loop: ControlLoop) -> None:
        loop.sim.set_obstacles([o for o in loop.sim.obstacles if o.name != self.name])


@dataclass
class Call:
    """Run ``fn(loop)`` in the loop thread (for extensions: faults, recording)."""

    fn: Callable
    label: str = "call"

    def apply(self, loop: ControlLoop) -> None:
        self.fn(loop)


# --- the loop ------------------------------------------------------------------------------------
STEP_LOG_LEN = 6000  #: steps kept in :attr:`ControlLoop.step_log` (60 s at the 100 Hz default)


@dataclass(frozen=True)
class StepStamp:
    """What one control step read and applied, stamped where it happened (the loop thread; beyond the paper:
    a test and diagnosis aid, so that a safety property is checked on the loop's own clock, not on a
    subscriber's clock after publication).

    Attributes:
        seq: the loop's own count of steps (never reset, unlike ``step``); step: the snapshot's step index;
            t: simulation time after the step [s] (both restart at a reset).
        input_read_s: ``time.monotonic()`` [s] (the server clock, the arbiter's) at which this step read its input
            source, the ``now`` passed to ``current(now)``; None without an input source.
        status: the input source's status at that read (``"driving"``, ``"input lost"``, ...).
        twist: ``(6,)`` the operator twist this step fed to the simulation [m/s, rad/s] (zero unless driving
            with motion enabled).
        qd_applied_norm: ``|q̇ applied|`` of the step [rad/s].
    """

    seq: int
    step: int
    t: float
    input_read_s: float | None
    status: str
    twist: np.ndarray
    qd_applied_norm: float


@dataclass
class LoopStats:
    """The control loop's own statistics (its clock: ``time.perf_counter``).

    Attributes:
        rate_hz: steps per second over the last window (about 1 s).
        step_time_median_ms, step_time_max_ms: over the last 200 steps [ms].
        overruns: periods whose step ended after the next deadline, since the start (a running total).
        overruns_per_s: overruns per second over the last window (what a status line should show).
        overruns_late_start, overruns_long_step: the overruns split by cause (since the start): the step began
            later than its scheduled start by more than it then took (the thread woke late: the OS or another
            thread held the CPU or the GIL), or the step itself took longer (incl. the GIL waits inside it).
        worst_late_start_ms, worst_step_ms: the largest start delay and step time of an overrun [ms].
        steps: steps since the start.
    """

    rate_hz: float = 0.0
    step_time_median_ms: float = 0.0
    step_time_max_ms: float = 0.0
    overruns: int = 0
    overruns_per_s: float = 0.0
    overruns_late_start: int = 0
    overruns_long_step: int = 0
    worst_late_start_ms: float = 0.0
    worst_step_ms: float = 0.0
    steps: int = 0
    _window_start: float | None = None
    _window_steps: int = 0
    _window_overruns: int = 0

    def tick(self, now: float, overrun: bool, window: float = 1.0, late_start_s: float = 0.0,
             step_s: float = 0.0) -> None:
        """Count one step that ended at ``now`` [s] (``overrun``: after its deadline; ``late_start_s`` [s]: how
        much later than scheduled it began, ``step_s`` [s]: how long it took); when the current window has
        lasted ``window`` seconds, publish its ``rate_hz`` and ``overruns_per_s`` and start anew."""
        if self._window_start is None:
            self._window_start = now
        self.steps += 1
        self._window_steps += 1
        if overrun:
            self.overruns += 1
            self._window_overruns += 1
            if late_start_s >= step_s:
                self.overruns_late_start += 1
            else:
                self.overruns_long_step += 1
            self.worst_late_start_ms = max(self.worst_late_start_ms, late_start_s * 1000.0)
            self.worst_step_ms = max(self.worst_step_ms, step_s * 1000.0)
        span = now - self._window_start
        if span >= window:
            self.rate_hz = self._window_steps / span
            self.overruns_per_s = self._window_overruns / span
            self._window_start, self._window_steps, self._window_overruns = now, 0, 0


#: [s] a SCHED_FIFO loop that is behind its schedule sleeps this long before the next step, so that an overloaded
#: loop (e.g. a high real-time factor) cannot keep a core from every normal thread
REALTIME_BEHIND_YIELD_S = 1e-4


class ControlLoop:
    """Fixed-period stepping of ``sim`` in a daemon thread.

    Args:
        sim: the simulation (owned by the loop from now on).
        rate_hz: control rate (default ``1/sim.config.dt``); the simulation's ``dt`` is the period.
        input_source: the one owner of the operator's twist fraction: an object with ``current(now: float)``
            returning an output with ``twist_fraction`` (6,), ``status``, ``driver_epoch`` and ``frame`` (the
            console's input arbiter, or :class:`HeldTwist` headless); optionally ``stop()`` (:class:`Stop`).
            Without one the twist is zero (status ``"no input"``).
        realtime_priority: ask the OS to run the loop's thread under ``SCHED_FIFO`` at this priority (1–99;
            Linux; root or ``CAP_SYS_NICE``), as real-time robot controllers do, so a busy machine (a browser's
            software WebGL, a campaign) does not wake it late; None (default): normal scheduling. Refused by the
            OS, the loop runs normally and says why in :attr:`scheduling`.

    Attributes:
        scheduling: how the loop's thread is scheduled, once it started (``"SCHED_FIFO 10"``,
            ``"normal"``, or ``"normal (SCHED_FIFO refused: …)"``).
    """

    def __init__(self, sim: Simulation, rate_hz: float | None = None, input_source=None,
                 realtime_priority: int | None = None):
        if realtime_priority is not None and not 1 <= int(realtime_priority) <= 99:
            raise ValueError(f"realtime_priority must be in 1..99 or None, got {realtime_priority!r}")
        self.realtime_priority = None if realtime_priority is None else int(realtime_priority)
        self.scheduling = "not started"
        self.sim = sim
        self.period = 1.0 / rate_hz if rate_hz else sim.config.dt
        self.operator = OperatorState()
        self.input = input_source
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._priority: queue.SimpleQueue = queue.SimpleQueue()
        self._driver_epoch = None
        self.stop_log: list[tuple[float | None, float, str]] = []  #: (received [s], applied [s], source)
        self.takeovers_disabled = 0  #: times a driver change switched Enable motion off
        self.stale_enables = 0  #: "Enable motion on" requests dropped because the driver changed since
        self._subscribers: list[Callable[[Snapshot], None]] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._paused = threading.Event()
        self._latest: Snapshot | None = None
        self._lock = threading.Lock()
        self.stats = LoopStats()
        self._step_log: deque[StepStamp] = deque(maxlen=STEP_LOG_LEN)
        self._input_read_s: float | None = None
        self._seq = -1
        self._times: list[float] = []
        self.errors: list[str] = []
        self.max_commands = 200  #: ordinary commands applied per cycle at most

    # --- public, thread-safe ----------------------------------------------------------------------
    def post(self, command) -> None:
        """Queue a command; it is applied at the start of the next cycle."""
        self._commands.put(command)

    def post_priority(self, command) -> None:
        """Queue a command ahead of every ordinary one (STOP) and wake the loop: it is applied at once (the
        loop thread does not wait for its next period), before the rest of the queue, however long that is."""
        self._priority.put(command)
        self._wake.set()

    def subscribe(self, fn: Callable[[Snapshot], None]) -> None:
        self._subscribers.append(fn)

    def latest(self) -> Snapshot | None:
        with self._lock:
            return self._latest

    def step_log(self, after_seq: int = -1) -> list[StepStamp]:
        """The :class:`StepStamp` of every kept step (the last :data:`STEP_LOG_LEN`) whose ``seq`` is greater than
        ``after_seq``, oldest first (a copy)."""
        with self._lock:
            if not self._step_log:
                return []
            skip = max(0, after_seq + 1 - self._step_log[0].seq)  # seq is contiguous in the log
            return list(itertools.islice(self._step_log, skip, None))

    @property
    def last_seq(self) -> int:
        """The ``seq`` of the last logged step (-1 before the first)."""
        with self._lock:
            return self._step_log[-1].seq if self._step_log else -1

    def pause(self, paused: bool) -> None:
        """While paused the loop applies commands but does not step (e.g. during replay)."""
        if paused:
            self._paused.set()
        else:
            self._paused.clear()

    @property
    def paused(self) -> bool:
        return self._paused.is_set()

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="whap-control-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    # --- loop thread ---------------------------------------------------------------------------
    def _sleep_until(self, t_next: float) -> None:
        """Sleep until ``t_next`` (perf_counter [s]), applying priority commands (STOP) the moment they come."""
        while not self._stop.is_set():
            delay = t_next - time.perf_counter()
            if delay <= 0:
                return
            if self._wake.wait(delay):
                self._wake.clear()
                self._drain(self._priority)

    def operator_twist(self) -> np.ndarray:
        """The twist of this cycle from the input source (the arbiter).

        The twist frame is the input source's (``out.frame``, e.g. toggled by a gamepad button): the loop
        applies it to the simulation in the same cycle, so nobody else writes the controller's frame.

        Takeover rule: when the input source reports a new driver (its ``driver_epoch`` changed since the last
        cycle), **Enable motion** is switched off in this same cycle, before the twist is computed, so a new
        driver never inherits the previous driver's Enable motion: the driver change and motion off are one
        step of this thread, not a later UI poll.
        """
        fraction, status = np.zeros(6), "no input"
        self._input_read_s = None
        if self.input is not None:
            self._input_read_s = now = time.monotonic()  # stamped for the step log: when this step read its input
            out = self.input.current(now)
            fraction, status = out.twist_fraction, out.status
            self.observe_driver_epoch(getattr(out, "driver_epoch", None))
            frame = getattr(out, "frame", None)  # the input source owns the twist frame; the loop applies it
            if frame is not None and frame != self.sim.config.twist_frame:
                self.sim.set_twist_frame(frame)
        self.operator.input_status = status
        return self.operator.twist(fraction)

    def observe_driver_epoch(self, epoch) -> None:
        """The takeover rule: a driver epoch other than the last one seen switches Enable motion off."""
        if epoch != self._driver_epoch:
            if self._driver_epoch is not None and self.operator.enabled:
                self.operator.enabled = False
                self.takeovers_disabled += 1
            self._driver_epoch = epoch

    def input_driver_epoch(self):
        """The input source's driver epoch now (None without one)."""
        current = getattr(self.input, "current", None)
        return None if current is None else getattr(current(time.monotonic()), "driver_epoch", None)

    def _drain(self, q: queue.SimpleQueue, limit: int | None = None) -> None:
        if q.empty():  # the common case each period: no exception raised and caught for an empty queue
            return
        n = 0
        while limit is None or n < limit:
            try:
                cmd = q.get_nowait()
            except queue.Empty:
                return
            n += 1
            try:
                cmd.apply(self)
            except Exception as exc:  # a bad command must never kill the loop
                self.errors.append(f"{type(cmd).__name__}: {exc}")
                del self.errors[:-200]

    def drain_commands(self) -> None:
        """Apply the priority commands (STOP) first, then the ordinary queue, at most ``max_commands`` of them
        per cycle (a flood of commands cannot stall the loop; the rest wait for the next cycle)."""
        self._wake.clear()
        self._drain(self._priority)
        self._drain(self._commands, self.max_commands)

    def step_once(self) -> Snapshot | None:
        """Apply pending commands and advance one period (also used by tests, without the thread)."""
        self.drain_commands()
        if self._paused.is_set():
            return None
        twist = self.operator_twist()
        snap = self.sim.step(twist)
        self._seq += 1
        stamp = StepStamp(self._seq, snap.step, snap.t, self._input_read_s, self.operator.input_status,
                          np.array(twist, float), float(np.linalg.norm(snap.qd_applied)))
        with self._lock:
            self._latest = snap
            self._step_log.append(stamp)
        for fn in list(self._subscribers):
            try:
                fn(snap)
            except Exception as exc:
                self.errors.append(f"subscriber: {exc}")
        return snap

    def _apply_scheduling(self) -> None:
        """In the loop's thread: ask for ``SCHED_FIFO`` (see ``realtime_priority``); record the outcome."""
        if self.realtime_priority is None:
            self.scheduling = "normal"
            return
        try:  # pid 0: the calling thread (Linux schedules threads)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime_priority))
            self.scheduling = f"SCHED_FIFO {self.realtime_priority}"
        except (AttributeError, OSError) as exc:  # not Linux, or no permission
            self.scheduling = f"normal (SCHED_FIFO refused: {getattr(exc, 'strerror', None) or exc})"

    def _run(self) -> None:
        self._apply_scheduling()
        next_t = time.perf_counter()
        while not self._stop.is_set():
            t0 = time.perf_counter()
            self.step_once()
            t1 = time.perf_counter()
            self._times.append(t1 - t0)
            if len(self._times) >= 200:
                arr = np.array(self._times)
                self.stats.step_time_median_ms = float(np.median(arr) * 1000)
                self.stats.step_time_max_ms = float(arr.max() * 1000)
                self._times.clear()
            late = max(0.0, t0 - next_t)  # next_t: this step's scheduled start
            next_t += self.period
            delay = next_t - time.perf_counter()
            self.stats.tick(t1, overrun=delay <= 0, late_start_s=late, step_s=t1 - t0)
            if delay > 0:
                self._sleep_until(next_t)
            else:
                if delay < -5 * self.period:  # fell far behind: do not try to catch up in a burst
                    next_t = time.perf_counter()
                if self.realtime_priority is not None:  # behind under SCHED_FIFO: leave the core to others a moment
                    time.sleep(REALTIME_BEHIND_YIELD_S)
