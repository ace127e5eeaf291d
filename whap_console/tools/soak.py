"""Soak benchmark: ``whap-console soak [--seconds 600] [--rate 1000] [--json]``.

Steps the default :class:`~whap_console.sim.simulation.Simulation` (the PUMA 560 with its 49-sensor skin, the pipe,
sensor noise, the WHAP filter, and the fault monitor of :mod:`whap_console.core.faults` installed) headless at a fixed
rate like :class:`~whap_console.sim.loop.ControlLoop` does — sleep until the next period, no catch-up bursts after
falling more than five periods behind — with ``dt = 1/rate``, for ``seconds`` of wall time. The operator twist
varies all the time: the tool tracks a slow Lissajous figure around its home pose (so the arm keeps moving
near the pipe, the filter engages and releases) and every 30 s the pipe is moved a little (scene events).

Reported: steps done and the achieved rate against the target, the step time (median, 99th percentile,
maximum), overruns (periods whose step ended after its deadline) and the worst overrun beyond the deadline,
the memory at start and end — resident set size from ``/proc/self/statm`` (sampled every second; the growth
and a least-squares slope over the run) and the Python heap traced by ``tracemalloc`` (only when
``trace_memory`` is on: it slows every allocation) — and any fault flagged by the monitor (there should be
none: the sensors are healthy). The first second is a warm-up and not counted.

The exit code is 0 when the run stayed finite and no fault was flagged, 1 otherwise.
"""

from __future__ import annotations

import gc
import json
import math
import os
import sys
import time
import tracemalloc

import numpy as np

from whap_console.core.errors import ConfigError

WARMUP_S = 1.0
MIN_RATE, MAX_RATE = 1.0, 100000.0  #: [Hz] accepted rates (the simulation's period range)
MAX_STEPS = 20_000_000  #: seconds × rate bound (the per-step measurement buffers are 16 bytes a step)


def _rss_bytes() -> int:
    """Resident set size [bytes] of this process (0 where /proc is not available)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _skew_log(rot: np.ndarray) -> np.ndarray:
    """The rotation vector of ``rot`` (3, 3) [rad] (small-angle safe)."""
    c = max(-1.0, min(1.0, (np.trace(rot) - 1.0) * 0.5))
    angle = math.acos(c)
    w = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    return w * (angle / (2.0 * math.sin(angle))) if angle < math.pi - 1e-6 else w * 0.0


class LissajousOperator:
    """A varying twist [world frame]: the tool tracks ``p0 + A ⊙ sin(ω t + φ)`` and wobbles its orientation,
    with proportional feedback so the arm stays near its start pose for any duration."""

    AMPLITUDE = np.array([0.08, 0.12, 0.06])  # [m]
    PERIOD = np.array([6.0, 9.0, 7.0])  # [s]
    PHASE = np.array([0.0, 1.0, 2.0])
    W_AMPLITUDE = np.array([0.15, 0.15, 0.2])  # [rad]
    W_PERIOD = np.array([11.0, 13.0, 17.0])  # [s]
    GAIN = 2.0  # [1/s]
    V_MAX, W_MAX = 0.25, 0.5  # the console's full-deflection speeds [m/s], [rad/s]

    def __init__(self, kin):
        pose = kin.tool_pose()
        self.p0 = pose[:3, 3].copy()
        self.r0 = pose[:3, :3].copy()

    def twist(self, kin, t: float) -> np.ndarray:
        """The twist at time ``t`` [s] for the arm's kinematic state ``kin`` (read only)."""
        w = 2.0 * math.pi / self.PERIOD
        p_ref = self.p0 + self.AMPLITUDE * np.sin(w * t + self.PHASE)
        v_ref = self.AMPLITUDE * w * np.cos(w * t + self.PHASE)
        ww = 2.0 * math.pi / self.W_PERIOD
        ang = self.W_AMPLITUDE * np.sin(ww * t)
        pose = kin.tool_pose()
        v = v_ref + self.GAIN * (p_ref - pose[:3, 3])
        # orientation: track r0 rotated by the small angles `ang` (world axes)
        r_ref = _rot(ang) @ self.r0
        omega = self.W_AMPLITUDE * ww * np.cos(ww * t) + self.GAIN * _skew_log(r_ref @ pose[:3, :3].T)
        nv, nw = np.linalg.norm(v), np.linalg.norm(omega)
        if nv > self.V_MAX:
            v *= self.V_MAX / nv
        if nw > self.W_MAX:
            omega *= self.W_MAX / nw
        return np.r_[v, omega]


def _rot(a: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``a`` [rad] (Rodrigues)."""
    th = float(np.linalg.norm(a))
    if th < 1e-12:
        return np.eye(3)
    k = a / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def soak(seconds: float = 600.0, rate: float = 1000.0, trace_memory: bool = False, progress=None) -> dict:
    """Run the soak and return its measurements (see the module docstring)."""
    from whap_console.core.faults import install_faults
    from whap_console.sim.simulation import Simulation

    for name, v in (("--seconds", seconds), ("--rate", rate)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ConfigError(None, name, f"got {v!r}", "a positive number")
    if not MIN_RATE <= rate <= MAX_RATE:
        raise ConfigError(None, "--rate", f"got {rate!r} Hz", f"a rate in [{MIN_RATE:g}, {MAX_RATE:g}] Hz")
    if seconds * rate > MAX_STEPS:
        raise ConfigError(None, "--seconds", f"{seconds!r} s at {rate!r} Hz is {seconds * rate:.3g} steps",
                          f"at most {MAX_STEPS:.0e} steps (seconds × rate)")
    period = 1.0 / float(rate)
    sim = Simulation.default(dt=period)
    _, monitor = install_faults(sim)
    operator = LissajousOperator(sim.kinematics())
    pipe = sim.obstacles[0]
    max_steps = int(math.ceil(seconds * rate)) + 16
    # measurement buffers, filled now so that their pages are resident before the start RSS is taken (an
    # untouched np.empty is committed page by page while the run writes it: 16 bytes per step would look
    # like a leak)
    step_time = np.full(max_steps, np.nan)
    lateness = np.full(max_steps, np.nan)
    n_samples = int(seconds) + 2
    rss_t = np.full(n_samples, np.nan)
    rss_v = np.full(n_samples, np.nan)
    faults_seen: set = set()
    min_clearance = math.inf
    finite = True

    def one_step() -> None:
        nonlocal min_clearance, finite
        snap = sim.step(operator.twist(sim.kinematics(), sim.t))
        if snap.faults:
            faults_seen.update((i, k) for i, k, _ in snap.faults)
        if snap.clearance < min_clearance:
            min_clearance = snap.clearance
        if not np.isfinite(snap.q).all():
            finite = False

    # warm-up (caches, first allocations), not measured
    t_end = time.perf_counter() + WARMUP_S
    while time.perf_counter() < t_end:
        one_step()
    gc.collect()
    if trace_memory:
        tracemalloc.start()
        heap0 = tracemalloc.get_traced_memory()[0]
    objects0 = len(gc.get_objects())
    rss0 = _rss_bytes()

    t0 = time.perf_counter()
    stop_at = t0 + float(seconds)
    next_t = t0
    steps = overruns = resyncs = 0
    n_rss = 0
    next_sample = t0
    next_move = t0 + 30.0
    moves = 0
    now = t0
    while now < stop_at and steps < max_steps:
        deadline = next_t + period
        a = time.perf_counter()
        one_step()
        b = time.perf_counter()
        step_time[steps] = b - a
        lateness[steps] = b - deadline
        if b > deadline:
            overruns += 1
        steps += 1
        if b >= next_sample and n_rss < n_samples:
            rss_t[n_rss] = b - t0
            rss_v[n_rss] = _rss_bytes()
            n_rss += 1
            next_sample += 1.0
            if progress is not None and n_rss % 60 == 0:
                progress(f"soak: {b - t0:.0f} s, {steps} steps, rss {rss_v[n_rss - 1] / 2**20:.1f} MiB")
        if b >= next_move:  # the operator drags the pipe: scene events through the loop
            moves += 1
            off = 0.01 * np.array([math.sin(moves), math.cos(moves), 0.0])
            sim.set_obstacles([pipe.copy(position_in_world=pipe.position_in_world + off)])
            next_move += 30.0
        next_t += period
        now = time.perf_counter()
        delay = next_t - now
        if delay > 0:
            time.sleep(delay)
            now = time.perf_counter()
        elif delay < -5 * period:  # fell far behind: do not try to catch up in a burst
            next_t = now
            resyncs += 1
    elapsed = time.perf_counter() - t0
    gc.collect()
    rss1 = _rss_bytes()
    objects1 = len(gc.get_objects())
    heap = None
    if trace_memory:
        heap1, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        heap = {"start_bytes": int(heap0), "end_bytes": int(heap1), "growth_bytes": int(heap1 - heap0),
                "peak_bytes": int(peak)}
    st = step_time[:steps]
    late = lateness[:steps]
    slope = 0.0
    if n_rss >= 3:
        slope = float(np.polyfit(rss_t[:n_rss] / 60.0, rss_v[:n_rss], 1)[0])  # bytes per minute
    return {
        "target_rate_hz": float(rate), "period_ms": period * 1e3, "seconds": round(elapsed, 3), "steps": steps,
        "achieved_rate_hz": round(steps / elapsed, 2) if elapsed > 0 else 0.0,
        "achieved_fraction": round(steps / elapsed / rate, 4) if elapsed > 0 else 0.0,
        "sim_time_s": round(sim.t, 3),
        "step_ms": {"median": round(float(np.median(st)) * 1e3, 4), "p99": round(float(np.percentile(st, 99)) * 1e3, 4),
                    "max": round(float(st.max()) * 1e3, 3)},
        "overruns": int(overruns), "overrun_fraction": round(overruns / steps, 4) if steps else 0.0,
        "worst_overrun_ms": round(max(0.0, float(late.max())) * 1e3, 3), "resyncs": int(resyncs),
        "worst_overrun_at_s": round(float(np.argmax(late)) / steps * elapsed, 1) if steps else 0.0,
        "slow_steps": {"over_1_period": int((st > period).sum()), "over_2_periods": int((st > 2 * period).sum()),
                       "over_10_ms": int((st > 0.010).sum())},
        "rss": {"start_mib": round(rss0 / 2**20, 2), "end_mib": round(rss1 / 2**20, 2),
                "growth_mib": round((rss1 - rss0) / 2**20, 3), "slope_kib_per_min": round(slope / 1024, 2),
                "samples": int(n_rss)},
        "python_objects": {"start": objects0, "end": objects1, "growth": objects1 - objects0},
        "tracemalloc": heap,
        "faults_flagged": sorted([list(x) for x in faults_seen]),
        "min_clearance_m": round(min_clearance, 6), "finite": bool(finite), "obstacle_moves": moves,
    }


def _table(r: dict) -> str:
    st = r["step_ms"]
    rows = [
        ("target rate", f"{r['target_rate_hz']:.0f} Hz (period {r['period_ms']:.3f} ms)"),
        ("wall time / steps", f"{r['seconds']:.1f} s / {r['steps']} steps (sim time {r['sim_time_s']:.1f} s)"),
        ("achieved rate", f"{r['achieved_rate_hz']:.1f} Hz ({r['achieved_fraction'] * 100:.1f} % of target)"),
        ("step time", f"median {st['median']:.3f} ms, p99 {st['p99']:.3f} ms, max {st['max']:.2f} ms"),
        ("overruns", f"{r['overruns']} ({r['overrun_fraction'] * 100:.2f} %), worst {r['worst_overrun_ms']:.2f} ms "
                     f"past the deadline (at {r['worst_overrun_at_s']:.0f} s), {r['resyncs']} resyncs"),
        ("slow steps", f"{r['slow_steps']['over_1_period']} > 1 period, {r['slow_steps']['over_2_periods']} > 2 "
                       f"periods, {r['slow_steps']['over_10_ms']} > 10 ms"),
        ("RSS", f"{r['rss']['start_mib']:.1f} → {r['rss']['end_mib']:.1f} MiB (growth {r['rss']['growth_mib']:+.2f} "
                f"MiB, slope {r['rss']['slope_kib_per_min']:+.1f} KiB/min)"),
        ("Python objects", f"{r['python_objects']['start']} → {r['python_objects']['end']} "
                           f"({r['python_objects']['growth']:+d})"),
    ]
    if r["tracemalloc"]:
        h = r["tracemalloc"]
        rows.append(("traced heap", f"{h['start_bytes'] / 2**20:.2f} → {h['end_bytes'] / 2**20:.2f} MiB "
                                    f"(growth {h['growth_bytes'] / 1024:+.1f} KiB, "
                                    f"peak {h['peak_bytes'] / 2**20:.2f} MiB)"))
    rows += [("faults flagged", str(r["faults_flagged"] or "none")),
             ("min clearance", f"{r['min_clearance_m'] * 1000:.1f} mm"), ("finite", str(r["finite"]))]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def run_soak(seconds: float = 600.0, rate: float = 1000.0, as_json: bool = False, trace_memory: bool = False) -> int:
    """The ``soak`` command: run, print a table (or JSON), return the exit code (0 = healthy)."""
    result = soak(seconds, rate, trace_memory=trace_memory,
                  progress=None if as_json else (lambda m: print(m, file=sys.stderr)))
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        print(_table(result))
    return 0 if result["finite"] and not result["faults_flagged"] else 1
