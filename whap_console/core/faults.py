"""Sensor faults: injection (for tests and the GUI) and detection with a fail-safe response.

The paper's premise (§1) is that the avoidance layer must create no new hazard. A WHAP sensor whose reading
cannot be trusted would otherwise be read as "nothing near" or as a random distance. This module provides:

* :class:`FaultInjector` — corrupts chosen sensors' readings the way real hardware fails:

  ========  =======================================================================================
  kind      effect on the reading ``c_i`` [V]
  ========  =======================================================================================
  dead      ``0 V`` — a disconnected charge amplifier (its output rests at ground)
  stuck     holds the value the sensor output at injection time (or ``value`` if given)
  noisy     ×10 noise: adds independent Gaussian noise of rms ``√(10² − 1)·σ ≈ 9.95 σ`` so the *total*
            rms is ``10 σ`` (``σ`` the configured sensor noise; independent variances add — adding
            ``9 σ`` would give only ``√82 σ ≈ 9.06 σ``)
  offset    ``+ value`` [V] (a drifted amplifier bias or a bad calibration)
  nan       NaN (a corrupted sample on the bus; not one of the GUI kinds, used by tests)
  ========  =======================================================================================

  The injector never draws from the simulation's random generator: the extra noise of ``noisy`` comes
  from the injector's own ``numpy.random.Generator`` seeded with ``seed``. Injecting a fault therefore
  does not shift the simulation's own noise sequence; a run with faults is still fully determined by the
  simulation seed, the injector seed and the injection times.

* :class:`FaultMonitor` — runs every cycle between the sensors and the controller and flags, per sensor:

  ============  ============================================================  ============================
  kind          condition                                                     detected within
  ============  ============================================================  ============================
  non_finite    NaN or ±Inf                                                   the same sample
  dead          ``|c| ≤ dead_threshold`` (0.05 V: the amplifier reads ground)  the same sample
  out_of_range  ``c < v_low − margin`` or ``c > v_high + margin``, where       the same sample
                ``[v_low, v_high]`` is the physically possible range (from
                the sensor physics: ``[v_bias − full_scale, v_bias]``; the
                upper end is the no-obstacle reading)
  stuck         no change at all (``|Δc| ≤ stuck_tolerance``) during          ``stuck_time`` of arm motion
                ``stuck_time`` [s] of arm motion (``|q̇|`` from successive
                ``q`` above ``motion_threshold``); needs sensor noise > 0
  noisy         the median of ``|Δ²c|`` over the last ``noise_window``         ≈ ``0.7 noise_window``
                samples exceeds ``noise_factor`` × its expected value for      samples
                the configured noise (``0.6745·√6·σ``); needs noise > 0
  ============  ============================================================  ============================

  A flagged sensor is **latched** (it stays flagged after the condition disappears, until
  :meth:`FaultMonitor.acknowledge` or :meth:`FaultMonitor.clear`) and treated **fail-safe**: its reading
  is replaced by its ``c_min`` — what it would read with an obstacle at ``d_min`` along its normal — so the
  WHAP filter stops any motion that moves that sensor toward its side, and leaves motion away from it free.
  Only an explicit :meth:`FaultMonitor.bypass` by the operator lifts this: the sensor is then ignored
  (``valid = False``, its reading replaced by the neutral ``c_max``), and it keeps being listed in
  ``faults`` with ``bypassed = True`` on every cycle as a visible warning. No NaN or Inf ever leaves
  :meth:`FaultMonitor.update`.

  What cannot be detected by a single sensor's self-check: an ``offset`` (or a slowly drifting bias) that
  keeps the reading inside the physically possible range — it is indistinguishable from a real obstacle
  (negative offset: the sensor sees a phantom, which is safe) or from free space (positive offset: the
  sensor sees obstacles too far, which is not). Offsets that push the reading out of range are caught.

Typical use (headless)::

    sim = Simulation.default()
    injector, monitor = install_faults(sim)
    injector.inject(3, "dead")
    snap = sim.step(twist)            # snap.faults == [(3, "dead", False)], snap.valid[3] is True
    monitor.bypass(3)                 # operator override, with a warning that stays in snap.faults

All methods must be called from the thread that steps the simulation (the console posts them to the loop
with :class:`whap_console.sim.loop.Call`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from whap_console.core.constants import DEFAULT_NOISE_RMS
from whap_console.core.errors import ConfigError
from whap_console.core.events import SceneEvent

#: kinds the injector knows (``nan`` is for tests, the GUI offers the first four)
INJECT_KINDS = ("dead", "stuck", "noisy", "offset", "nan")

#: kinds the monitor reports, in order of precedence (index + 1 is the internal code)
FAULT_KINDS = ("non_finite", "dead", "out_of_range", "stuck", "noisy")
_CODE = {k: i + 1 for i, k in enumerate(FAULT_KINDS)}
_MANUAL = "manual"  # a sensor bypassed by the operator without a detected fault


class FaultStatus(NamedTuple):
    """One flagged sensor in ``Snapshot.faults`` (a tuple: equal to ``(sensor, kind, bypassed)``)."""

    sensor: int  #: sensor index
    kind: str  #: one of FAULT_KINDS, or "manual" (bypassed by the operator without a detected fault)
    bypassed: bool  #: the operator ignores it (its reading is treated as "nothing near")

#: median of |x| for x ~ N(0, 1)
_MEDIAN_ABS_NORMAL = 0.6744897501960817


def _check_index(index, count: int, what: str = "sensor_index") -> int:
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= int(index) < count:
        raise ConfigError(None, what, f"got {index!r}", f"an integer in [0, {count - 1}]")
    return int(index)


class FaultInjector:
    """Corrupts chosen sensors' readings (see the module docstring for the kinds).

    Args:
        sensor_count: ``m``.
        noise_rms: the sensor noise ``σ`` [V] the ``noisy`` kind multiplies (the simulation's ``noise_rms``).
        seed: seed of the injector's own random generator (the ``noisy`` kind's extra noise).
        on_event: optional callback ``on_event(kind, *payload)`` (e.g. ``Simulation.add_event``), called with
            ``("fault_injected", index, kind, value)`` and ``("fault_removed", index)``.
    """

    def __init__(self, sensor_count: int, noise_rms: float = DEFAULT_NOISE_RMS, seed: int = 0,
                 on_event: Callable | None = None):
        if isinstance(sensor_count, bool) or not isinstance(sensor_count, (int, np.integer)) or sensor_count < 0:
            raise ConfigError(None, "sensor_count", f"got {sensor_count!r}", "an integer ≥ 0")
        if not (isinstance(noise_rms, (int, float)) and math.isfinite(noise_rms) and noise_rms >= 0):
            raise ConfigError(None, "noise_rms", f"got {noise_rms!r}", "a number ≥ 0 [V]")
        self.count = int(sensor_count)
        self.noise_rms = float(noise_rms)
        self.seed = int(seed)
        self.rng = np.random.default_rng([self.seed, 0xFA17])
        self.on_event = on_event
        self._faults: dict[int, tuple[str, float | None]] = {}
        self._held: dict[int, float] = {}
        self._last_output: np.ndarray | None = None

    @property
    def active(self) -> dict[int, tuple[str, float | None]]:
        """``{sensor index: (kind, value)}`` of the injected faults."""
        return dict(self._faults)

    def inject(self, sensor_index: int, kind: str, value: float | None = None) -> None:
        """Inject fault ``kind`` on ``sensor_index`` (replacing any fault already there).

        ``value``: the offset [V] for ``offset`` (required); the held reading [V] for ``stuck`` (optional —
        by default the sensor's last output, i.e. its value at injection time); unused otherwise.
        """
        i = _check_index(sensor_index, self.count)
        if kind not in INJECT_KINDS:
            raise ConfigError(None, "fault kind", f"unknown fault kind {kind!r}", " | ".join(INJECT_KINDS))
        if value is not None:
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(float(value)):
                raise ConfigError(None, f"fault {kind}.value", f"got {value!r}", "a finite number [V]")
            value = float(value)
        if kind == "offset" and value is None:
            raise ConfigError(None, "fault offset.value", "missing", "the offset in volts")
        self._faults[i] = (kind, value)
        self._held.pop(i, None)
        if kind == "stuck":
            if value is not None:
                self._held[i] = value
            elif self._last_output is not None:
                self._held[i] = float(self._last_output[i])
            # else: captured at the next apply()
        if self.on_event is not None:
            self.on_event("fault_injected", i, kind, value)

    def clear(self, sensor_index: int) -> None:
        """Remove the injected fault of ``sensor_index`` (no-op if none)."""
        i = _check_index(sensor_index, self.count)
        if self._faults.pop(i, None) is not None and self.on_event is not None:
            self.on_event("fault_removed", i)
        self._held.pop(i, None)

    def clear_all(self) -> None:
        for i in sorted(self._faults):
            self.clear(i)

    def apply(self, readings: np.ndarray, t: float, rng: np.random.Generator | None = None) -> np.ndarray:
        """The corrupted readings ``(m,)`` [V] (a new array). ``t`` [s] is unused (faults act immediately).

        ``rng`` (the simulation's generator) is accepted for the hook's signature but never drawn from, so
        the simulation's noise stream is the same with or without faults (see the module docstring).
        """
        out = np.array(readings, dtype=float, copy=True)
        if self._faults:
            for i, (kind, value) in self._faults.items():
                if kind == "dead":
                    out[i] = 0.0
                elif kind == "stuck":
                    if i not in self._held:
                        self._held[i] = float(out[i])
                    out[i] = self._held[i]
                elif kind == "noisy":
                    out[i] += self.rng.normal(0.0, math.sqrt(99.0) * self.noise_rms)
                elif kind == "offset":
                    out[i] += value
                elif kind == "nan":
                    out[i] = np.nan
        self._last_output = out.copy()
        return out


class FaultMonitor:
    """Per-sensor fault detection with a latched, fail-safe response (see the module docstring).

    Args:
        sensor_count: ``m``.
        stuck_time: arm-motion time [s] without any change of a reading after which it is "stuck".
        reading_range: ``(v_low, v_high)`` [V], the physically possible readings (``v_high`` = the reading
            with no obstacle). Default ``(0, 2)``; :func:`install_faults` takes it from the sensor physics.
        margin: tolerance [V] outside ``reading_range`` (noise, amplifier tolerance); default
            ``max(0.1, 10 σ)``.
        dead_threshold: ``|c|`` at or below this [V] is a dead/disconnected amplifier.
        noise_rms: the sensor noise ``σ`` [V] of a healthy sensor; 0 disables the ``stuck`` and ``noisy``
            checks (a noise-free simulated sensor legitimately repeats its value).
        motion_threshold: the arm "moves" when ``max_j |q̇_j|`` (from successive ``q``) exceeds this [rad/s].
        stuck_tolerance: a change ``|Δc|`` at or below this [V] counts as no change (0: bit-identical; use an
            ADC step for quantised hardware).
        noise_window: samples in the ``noisy`` median (≥ 5); noise_factor: its threshold factor.
        checks: subset of :data:`FAULT_KINDS` to run (all by default).
    """

    def __init__(self, sensor_count: int, stuck_time: float = 0.5, *, reading_range=(0.0, 2.0),
                 margin: float | None = None, dead_threshold: float = 0.05, noise_rms: float = DEFAULT_NOISE_RMS,
                 motion_threshold: float = 1e-3, stuck_tolerance: float = 0.0, noise_window: int = 50,
                 noise_factor: float = 5.0, checks=FAULT_KINDS):
        if isinstance(sensor_count, bool) or not isinstance(sensor_count, (int, np.integer)) or sensor_count < 0:
            raise ConfigError(None, "sensor_count", f"got {sensor_count!r}", "an integer ≥ 0")

        def num(name, v, lo=0.0, strict=True):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(float(v)) or (float(v) <= lo if strict else float(v) < lo):
                raise ConfigError(None, f"fault_monitor.{name}", f"got {v!r}",
                                  f"a finite number {'>' if strict else '≥'} {lo}")
            return float(v)

        self.count = int(sensor_count)
        self.stuck_time = num("stuck_time", stuck_time)
        lo, hi = reading_range
        self.v_low = num("reading_range[0]", lo, -math.inf, strict=False)
        self.v_high = num("reading_range[1]", hi, self.v_low, strict=False)
        self.noise_rms = num("noise_rms", noise_rms, strict=False)
        self.margin = num("margin", max(0.1, 10.0 * self.noise_rms) if margin is None else margin, strict=False)
        self.dead_threshold = num("dead_threshold", dead_threshold, strict=False)
        self.motion_threshold = num("motion_threshold", motion_threshold, strict=False)
        self.stuck_tolerance = num("stuck_tolerance", stuck_tolerance, strict=False)
        if isinstance(noise_window, bool) or not isinstance(noise_window, (int, np.integer)) or noise_window < 5:
            raise ConfigError(None, "fault_monitor.noise_window", f"got {noise_window!r}", "an integer ≥ 5")
        self.noise_window = int(noise_window)
        self.noise_factor = num("noise_factor", noise_factor)
        unknown = [c for c in checks if c not in FAULT_KINDS]
        if unknown:
            raise ConfigError(None, "fault_monitor.checks", f"unknown check {unknown[0]!r}", " | ".join(FAULT_KINDS))
        self.checks = frozenset(checks)
        self._noise_on = "noisy" in self.checks and self.noise_rms > 0
        self._stuck_on = "stuck" in self.checks and self.noise_rms > 0
        self._noise_every = max(1, self.noise_window // 5)
        self._noise_limit = self.noise_factor * _MEDIAN_ABS_NORMAL * math.sqrt(6.0) * self.noise_rms
        # readings outside [lo, hi] need a closer look (out of range, or dead when 0 V is below lo)
        self._range_lo = self.v_low - self.margin
        self._range_hi = self.v_high + self.margin
        self._gate_lo = max(self._range_lo, self.dead_threshold * (1 + 1e-12) + 1e-300)
        #: ``(m,)`` latched fault code (0 = healthy), see :data:`FAULT_KINDS`
        self.latched = np.zeros(self.count, dtype=np.int8)
        #: ``(m,)`` True where the operator bypassed the sensor
        self.bypassed = np.zeros(self.count, dtype=bool)
        self._pending_events: list = []
        self.reset()

    # --- operator actions ------------------------------------------------------------------------
    def bypass(self, sensor_index: int) -> None:
        """Ignore ``sensor_index`` from the next cycle on (operator override; a warning stays visible)."""
        i = _check_index(sensor_index, self.count)
        if not self.bypassed[i]:
            self.bypassed[i] = True
            self._pending_events.append(SceneEvent("fault_bypassed", i, self._kind_name(i)))

    def unbypass(self, sensor_index: int) -> None:
        """Withdraw a bypass: a still-latched fault is treated fail-safe again."""
        i = _check_index(sensor_index, self.count)
        if self.bypassed[i]:
            self.bypassed[i] = False
            self._pending_events.append(SceneEvent("fault_unbypassed", i))

    def acknowledge(self, sensor_index: int) -> None:
        """Release the latch (and any bypass) of ``sensor_index``. A condition still present is flagged again
        on the next cycle (a still-stuck sensor at once: its stuck timer is not reset)."""
        i = _check_index(sensor_index, self.count)
        if self.latched[i] or self.bypassed[i]:
            self._pending_events.append(SceneEvent("fault_acknowledged", i, self._kind_name(i)))
        self.latched[i] = 0
        self.bypassed[i] = False

    def clear(self, sensor_index: int | None = None) -> None:
        """Forget everything about ``sensor_index`` (all sensors if None): latch, bypass and detection
        history — e.g. after the sensor was repaired."""
        idx = range(self.count) if sensor_index is None else [_check_index(sensor_index, self.count)]
        for i in idx:
            if self.latched[i] or self.bypassed[i]:
                self._pending_events.append(SceneEvent("fault_cleared", i))
            self.latched[i] = 0
            self.bypassed[i] = False
            self._unchanged_time[i] = 0.0
            self._d2[i] = 0.0
            if self._last is not None:
                self._last[i] = np.nan
                self._prev[i] = np.nan
        if sensor_index is None:
            self._d2_filled = 0

    def reset(self) -> None:
        """Forget the detection history (time goes back to 0 on a simulation reset). Latched faults and
        bypasses are kept: a fault is only ever released by the operator (:meth:`acknowledge`,
        :meth:`clear`)."""
        self._q_prev: np.ndarray | None = None
        self._t_prev: float | None = None
        self._last: np.ndarray | None = None  # previous reading
        self._prev: np.ndarray | None = None  # the one before
        self._unchanged_time = np.zeros(self.count)
        self._d2 = np.zeros((self.count, self.noise_window))  # |Δ²c| history, one row per sensor
        self._d2_pos = 0
        self._d2_filled = 0
        self._d2_count = 0
        self._noisy: np.ndarray | None = None
        self._any_unchanged = False

    # --- queries ---------------------------------------------------------------------------------
    def _kind_name(self, i: int) -> str:
        code = int(self.latched[i])
        return FAULT_KINDS[code - 1] if code else _MANUAL

    @property
    def flagged(self) -> np.ndarray:
        """``(m,)`` bool: latched faults."""
        return self.latched > 0

    def faults(self) -> list[FaultStatus]:
        """``[FaultStatus(sensor, kind, bypassed)]`` of every latched or bypassed sensor."""
        idx = np.flatnonzero((self.latched > 0) | self.bypassed)
        return [FaultStatus(int(i), self._kind_name(int(i)), bool(self.bypassed[i])) for i in idx]

    # --- the cycle -------------------------------------------------------------------------------
    def detect(self, readings: np.ndarray, moving_time: float) -> np.ndarray | None:
        """Fault codes ``(m,)`` (0 = healthy) of this sample, or None when every sensor is healthy, and update
        the history. ``moving_time`` [s] is the time since the previous sample if the arm moved in it, else 0.

        Written for the 1 kHz loop: a handful of vectorised operations on the healthy path; the ``noisy``
        median is evaluated every ``noise_window // 5`` samples.
        """
        c = readings
        checks = self.checks
        finite = np.isfinite(c)
        all_finite = bool(finite.all())
        cf = c if all_finite else np.where(finite, c, 0.0)
        code = None

        def mark(mask: np.ndarray, kind: str) -> None:
            nonlocal code
            if code is None:
                code = np.zeros(self.count, dtype=np.int8)
            code[mask] = _CODE[kind]

        # precedence: later marks overwrite earlier (less severe) ones
        last, prev = self._last, self._prev
        if self._noise_on and prev is not None:
            row = cf - last
            row -= last
            row += prev
            np.abs(row, out=row)
            if not all_finite:
                row[~np.isfinite(row)] = 0.0
            self._d2[:, self._d2_pos] = row
            self._d2_pos = (self._d2_pos + 1) % self.noise_window
            self._d2_filled = min(self._d2_filled + 1, self.noise_window)
            self._d2_count += 1
            if self._d2_filled >= self.noise_window and self._d2_count % self._noise_every == 0:
                k = self.noise_window // 2  # the (upper) median of each sensor's row
                self._noisy = np.partition(self._d2, k, axis=1)[:, k] > self._noise_limit
            if self._noisy is not None and self._noisy.any():
                mark(self._noisy, "noisy")
        if self._stuck_on and last is not None:
            same = np.abs(cf - last) <= self.stuck_tolerance
            if not all_finite:
                same &= finite
            if same.any():
                self._unchanged_time[same] += moving_time
                self._unchanged_time[~same] = 0.0
                self._any_unchanged = True
                stuck = self._unchanged_time >= self.stuck_time - 1e-9
                if stuck.any():
                    mark(stuck, "stuck")
            elif self._any_unchanged:
                self._unchanged_time.fill(0.0)
                self._any_unchanged = False
        lo, hi = self._range_lo, self._range_hi
        if float(cf.min()) <= self._gate_lo or float(cf.max()) > hi:
            if "out_of_range" in checks:
                bad = (cf < lo) | (cf > hi)
                if not all_finite:
                    bad &= finite
                if bad.any():
                    mark(bad, "out_of_range")
            if "dead" in checks:
                dead = np.abs(cf) <= self.dead_threshold
                if not all_finite:
                    dead &= finite
                if dead.any():
                    mark(dead, "dead")
        if not all_finite:
            mark(~finite, "non_finite")  # always checked: NaN must never reach the controller
        if prev is None or last is None:
            self._prev = cf.copy() if last is None else last
        else:
            self._prev = last
        self._last = cf.copy()
        return code

    def update(self, readings: np.ndarray, q: np.ndarray, t: float, calibration):
        """One cycle: detect, latch, and produce what the controller may see.

        Args:
            readings: ``(m,)`` [V] as the sensors (and any injected fault) delivered them.
            q: ``(n,)`` joint positions [rad] at this sample (motion is measured from successive ``q``).
            t: time [s] of this sample.
            calibration: with ``c_min``, ``c_max`` ``(m,)`` [V]
                (:class:`~whap_console.core.sensor_physics.Calibration`).

        Returns:
            ``(readings_for_control (m,), valid (m,) bool, faults, events)``: readings with every flagged,
            non-bypassed sensor replaced by its ``c_min`` (fail-safe) and every bypassed one by its ``c_max``
            (ignored, ``valid = False``) — always finite; ``faults`` as :meth:`faults`; ``events`` the new
            ``("fault", index, kind, t)`` detections and the operator actions since the last cycle.
        """
        c = np.asarray(readings, dtype=float).reshape(-1)
        if c.shape[0] != self.count:
            raise ConfigError(None, "readings", f"has {c.shape[0]} values", f"{self.count} sensor readings")
        q = np.asarray(q, dtype=float).reshape(-1)
        t = float(t)
        if self._t_prev is not None and t < self._t_prev:
            self.reset()  # time went back: a new run
        moving_time = 0.0
        if self._q_prev is not None and self._q_prev.shape == q.shape and t > self._t_prev:
            dt = t - self._t_prev
            step = float(np.abs(q - self._q_prev).max()) if q.size else 0.0
            if math.isfinite(step) and step > self.motion_threshold * dt:
                moving_time = dt
        self._q_prev = q.copy()
        self._t_prev = t

        code = self.detect(c, moving_time)
        events = self._pending_events
        self._pending_events = []
        if code is not None:
            for i in np.flatnonzero((code > 0) & (self.latched == 0)):
                self.latched[i] = code[i]
                events.append(SceneEvent("fault", int(i), FAULT_KINDS[code[i] - 1], t))
        flagged = self.latched > 0
        if not (flagged.any() or self.bypassed.any()):
            return (c.copy() if code is None else np.where(np.isfinite(c), c, calibration.c_min),
                    np.ones(self.count, dtype=bool), [], events)
        c_min = np.asarray(calibration.c_min, dtype=float)
        c_max = np.asarray(calibration.c_max, dtype=float)
        out = np.where(np.isfinite(c), c, c_min)
        out = np.where(flagged & ~self.bypassed, c_min, out)
        out = np.where(self.bypassed, c_max, out)
        return out, ~self.bypassed, self.faults(), events


def install_faults(sim, stuck_time: float = 0.5, seed: int | None = None, **monitor_options):
    """Create a :class:`FaultInjector` and a :class:`FaultMonitor` for ``sim`` and set its two hooks.

    The monitor's physically possible range comes from ``sim.physics`` (``[v_bias − full_scale, v_bias]``)
    and its noise level from ``sim.config.noise_rms``; the injector's seed defaults to the simulation seed.
    Injections and operator actions appear in the snapshots' ``events``.

    Returns:
        ``(injector, monitor)``.
    """
    params = sim.physics.params
    monitor_options.setdefault("reading_range", (params.v_bias - params.full_scale, params.v_bias))
    monitor_options.setdefault("noise_rms", float(sim.config.noise_rms))
    monitor = FaultMonitor(sim.skin.count, stuck_time, **monitor_options)
    injector = FaultInjector(sim.skin.count, float(sim.config.noise_rms),
                             seed=sim.config.seed if seed is None else seed, on_event=sim.add_event)
    sim.fault_injector = injector
    sim.fault_monitor = monitor
    return injector, monitor
