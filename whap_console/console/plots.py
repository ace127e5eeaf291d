"""Live plots (viser's uPlot) of the control loop, refreshed at ~10 Hz.

* **Readings** (Fig. 6a): raw readings [V] of the most active sensors (largest drop below the no-obstacle
  reading over the window), with the calibration lines ``c_max`` (d_max) and ``c_min`` (d_min).
* **Filter values** (Fig. 6b): per joint, the WHAP filter value in the commanded direction, in [0, 1].
* **Joint velocities**: commanded ``q̇_r`` (dashed) vs filtered ``q̇_f`` (solid) [rad/s].
* **Clearance**: true minimum link↔obstacle clearance and the controller's nearest sensor distance [mm], with
  the ``d_min`` / ``d_max`` lines.

:class:`PlotHistory` is filled by the control loop's snapshot subscriber (cheap: a few array copies into ring
buffers, decimated to at most ``max_rate_hz``; the console keeps 60 s); :class:`PlotPanel` holds one browser's
uPlot handles and is refreshed from :meth:`PlotHistory.window` by the console's UI thread: the last
:data:`VIEW_S` seconds, or, when that browser paused its plots, the :data:`VIEW_S` seconds before the time it
scrubbed to (the loop keeps running; see :class:`~whap_console.console.widgets.plots.PlotsWidget`).

Highlight: viser's uPlot element reports no clicks (``GuiUplotHandle`` has no callbacks in viser 1.1), so a
line is highlighted from the buttons next to the plot, or by clicking its sensor's disk in 3-D; the highlighted
sensor is kept on a line (:func:`most_active` ``pinned``) and marked ★ in the line names. Its 3-D ring is
:meth:`~whap_console.console.scene.SceneView.set_highlight`.
"""

from __future__ import annotations

import threading

import numpy as np

from whap_console.console import colors

N_ACTIVE = 4  # sensors in the readings plot
VIEW_S = 8.0  #: [s] of history a plot shows


class PlotHistory:
    """Ring buffers of the last ``window_s`` seconds of snapshots (thread-safe)."""

    def __init__(self, n_joints: int, n_sensors: int, window_s: float = 8.0, max_rate_hz: float = 25.0):
        self.n, self.m = n_joints, n_sensors
        self.size = int(round(window_s * max_rate_hz))
        self.min_dt = 1.0 / max_rate_hz
        self._lock = threading.Lock()
        self.t = np.zeros(self.size)
        self.readings = np.zeros((self.size, n_sensors))
        self.gain = np.zeros((self.size, n_joints))
        self.qd_ref = np.zeros((self.size, n_joints))
        self.qd_f = np.zeros((self.size, n_joints))
        self.clearance = np.zeros(self.size)
        self.nearest = np.zeros(self.size)
        self.count = 0
        self.pos = 0
        self._last_t = -np.inf
        self.version = 0

    def clear(self) -> None:
        with self._lock:
            self.count = 0
            self.pos = 0
            self._last_t = -np.inf
            self.version += 1

    def push(self, snap) -> None:
        """Add one snapshot (called in the loop thread; skips samples closer than ``1/max_rate_hz``)."""
        t = float(snap.t)
        if t < self._last_t:  # the simulation was reset: start over
            self.clear()
        if t - self._last_t < self.min_dt - 1e-9:
            return
        with self._lock:
            i = self.pos
            self.t[i] = t
            self.readings[i] = snap.readings
            self.gain[i] = snap.gain
            self.qd_ref[i] = snap.qd_ref
            self.qd_f[i] = snap.qd_filtered
            c = snap.clearance
            self.clearance[i] = c * 1000.0 if np.isfinite(c) else np.nan
            d = np.min(snap.distance_estimate) if len(snap.distance_estimate) else np.nan
            self.nearest[i] = d * 1000.0 if np.isfinite(d) else np.nan
            self.pos = (i + 1) % self.size
            self.count = min(self.count + 1, self.size)
            self._last_t = t
            self.version += 1

    @property
    def window_s(self) -> float:
        return self.size * self.min_dt

    def latest_t(self) -> float | None:
        """Simulated time [s] of the newest sample, or None when empty."""
        with self._lock:
            return None if self.count == 0 else float(self.t[(self.pos - 1) % self.size])

    def window(self, end_t: float | None = None, span_s: float = VIEW_S) -> dict[str, np.ndarray] | None:
        """The samples with ``end_t - span_s < t <= end_t`` (``end_t`` None: the newest sample's time), as
        :meth:`arrays`; None when there are none."""
        a = self.arrays()
        if a is None:
            return None
        t = a["t"]
        end = float(t[-1]) if end_t is None else float(end_t)
        keep = (t > end - span_s) & (t <= end + 1e-9)
        if not np.any(keep):
            return None
        return {k: v[keep] for k, v in a.items()}

    def arrays(self) -> dict[str, np.ndarray] | None:
        """Chronological copies of the buffers (``None`` when empty)."""
        with self._lock:
            if self.count == 0:
                return None
            if self.count < self.size:
                idx = np.arange(self.count)
            else:
                idx = (np.arange(self.size) + self.pos) % self.size
            return dict(t=self.t[idx], readings=self.readings[idx], gain=self.gain[idx], qd_ref=self.qd_ref[idx],
                        qd_f=self.qd_f[idx], clearance=self.clearance[idx], nearest=self.nearest[idx])


ACTIVE_DROP = 0.010  # [V] a sensor whose reading fell this far below v_far in the window is "active"


def most_active(readings: np.ndarray, v_far: float, previous: list[int] | None, k: int = N_ACTIVE,
                active_drop: float = ACTIVE_DROP, pinned: int | None = None) -> list[int]:
    """The sensor plotted on each of the ``k`` lines (#1..#k), from the window of readings ``(T, m)`` [V].

    Stable assignment: a line keeps its sensor while that sensor stays active (its largest drop below
    ``v_far`` over the window exceeds ``active_drop``); only lines whose sensor went quiet take the most
    active sensors not yet plotted. With nothing active the lines keep their sensors (no reshuffle at rest).
    Line ``j`` is ``out[j]``: the order is the lines' order, not sorted. ``pinned`` (a highlighted sensor) is
    always on a line: its own if it has one, else the line of the least active sensor."""
    drop = v_far - np.min(readings, axis=0)
    k = min(k, drop.size)
    prev = [int(i) for i in (previous or [])][:k]
    if len(prev) < k:  # first call or more sensors: fill with the most active ones
        prev += [int(i) for i in np.argsort(-drop, kind="stable") if int(i) not in prev][:k - len(prev)]
    keep = [drop[i] > active_drop for i in prev]
    candidates = [int(i) for i in np.argsort(-drop, kind="stable")
                  if drop[i] > active_drop and int(i) not in prev]
    out = list(prev)
    for j in range(k):
        if not keep[j] and candidates:
            out[j] = candidates.pop(0)
    if pinned is not None and 0 <= pinned < drop.size and k > 0 and pinned not in out:
        j = min(range(k), key=lambda j: drop[out[j]])
        out[j] = int(pinned)
    return out


def _series(label: str, color: str, width: float = 1.5, dash: tuple | None = None, scale: str = "y") -> dict:
    s = {"label": label, "stroke": color, "width": width, "scale": scale}
    if dash:
        s["dash"] = dash
    return s


_X = {"label": "t [s]"}
_SCALES_X = {"x": {"time": False, "auto": True}}


class PlotPanel:
    """One browser's four live uPlots (create inside the GUI container they belong to)."""

    def __init__(self, gui, joint_names: list[str], sensor_names: list[str], c_max: np.ndarray,
                 c_min: np.ndarray, v_far: float, d_min: float, d_max: float, height: int = 150,
                 qd_max: np.ndarray | None = None):
        self.joint_names = [j.replace("joint", "q") for j in joint_names]
        self.sensor_names = sensor_names
        self.c_max, self.c_min, self.v_far = np.asarray(c_max), np.asarray(c_min), float(v_far)
        self.d_min, self.d_max = d_min, d_max
        self.active: list[int] = list(range(min(N_ACTIVE, len(sensor_names))))
        self.highlighted: int | None = None
        n = len(joint_names)
        empty = np.zeros(2)
        legend = {"show": True, "live": False}
        #: fixed y ranges (no autoscale): filter values 0-1 (a 5 % margin keeps the 1.0 line and label in view),
        #: joint speed ± the fastest joint's limit, clearance from below zero (contact shows) to 1.5 d_max
        self.qd_limit = float(np.max(qd_max)) if qd_max is not None and len(qd_max) else 3.0
        self.y_ranges = {"gain": (-0.05, 1.05), "velocity": (-self.qd_limit, self.qd_limit),
                         "clearance": (-20.0, 1.5 * d_max * 1000.0)}
        self._off_chart = 10.0 * d_max * 1000.0  # [mm] where a missing value goes (beyond the fixed range)
        # fixed series labels (#1..#4): changing a uPlot's series config on the fly froze the chart in the
        # browser, so the names of the plotted sensors go in a line of text under it, in the lines' colours
        self.readings = gui.add_uplot(
            data=(empty,) * (len(self.active) + 3),
            series=self._reading_series(),
            title="Readings [V] of the most active sensors (Fig. 6a)", scales={**_SCALES_X, "y": {"auto": True}},
            height=height, legend=legend, cursor={"show": False})
        self.reading_names = gui.add_markdown(self._names_text())
        self.gains = gui.add_uplot(
            data=(empty,) * (n + 1),
            series=({"label": "t"},) + tuple(_series(self.joint_names[j], colors.SERIES[j % 8]) for j in range(n)),
            title="WHAP filter value per joint (Fig. 6b)",
            scales={**_SCALES_X, "y": {"auto": False, "range": self.y_ranges["gain"]}},
            height=height, legend=legend, cursor={"show": False})
        vel_series = [{"label": "t"}]
        for j in range(n):
            vel_series.append(_series(self.joint_names[j] + " cmd", colors.SERIES[j % 8], 1.0, (4, 3)))
            vel_series.append(_series(self.joint_names[j] + " filt", colors.SERIES[j % 8], 1.8))
        self.velocities = gui.add_uplot(
            data=(empty,) * (2 * n + 1), series=tuple(vel_series),
            title=f"Joint velocity [rad/s] (± {self.qd_limit:.1f}, the joint-speed limit): commanded (dashed) vs "
                  "filtered", scales={**_SCALES_X, "y": {"auto": False, "range": self.y_ranges["velocity"]}},
            height=height, legend=legend, cursor={"show": False})
        self.clearance = gui.add_uplot(
            data=(empty,) * 5,
            series=({"label": "t"}, _series("clearance", "#d62728", 2.0), _series("nearest sensor est.", "#1f77b4"),
                    _series("d_max", "#bbbb00", 1.0, (5, 4)), _series("d_min", "#cc0000", 1.0, (5, 4))),
            title="Minimum clearance [mm] (below 0 = contact)",
            scales={**_SCALES_X, "y": {"auto": False, "range": self.y_ranges["clearance"]}}, height=height,
            legend=legend, cursor={"show": False})
        self._last_version = -1

    def _names_text(self) -> str:
        def name(k: int, i: int) -> str:
            text = f'<span style="color:{colors.SERIES[k % 8]}">■</span> #{k + 1} <b>{self.sensor_names[i]}</b>'
            if i == self.highlighted:
                text = f'<span style="background:{colors.HIGHLIGHT_HEX}33;outline:2px solid {colors.HIGHLIGHT_HEX}">' \
                       f"★ {text}</span>"
            return text

        return "<small>" + " · ".join(name(k, i) for k, i in enumerate(self.active)) + "</small>"

    def set_highlight(self, index: int | None) -> None:
        """Highlight sensor ``index`` (None: none): it is kept on a line and marked ★ (applied at the next
        :meth:`update`)."""
        if index != self.highlighted:
            self.highlighted = index
            self._last_version = -1

    def _reading_series(self) -> tuple:
        out = [{"label": "t"}]
        for k in range(len(self.active)):
            out.append(_series(f"#{k + 1}", colors.SERIES[k % 8]))
        out.append(_series("c_max", "#bbbb00", 1.0, (5, 4)))
        out.append(_series("c_min", "#cc0000", 1.0, (5, 4)))
        return tuple(out)

    def update(self, a: dict[str, np.ndarray] | None, version: int | None = None) -> None:
        if a is None or (version is not None and version == self._last_version):
            return
        self._last_version = version if version is not None else self._last_version
        t = a["t"]
        active = most_active(a["readings"], self.v_far, self.active, len(self.active), pinned=self.highlighted)
        names = self._names_text() if active == self.active else None
        self.active = active
        text = self._names_text() if names is None else names
        if self.reading_names.content != text:
            self.reading_names.content = text
        ones = np.ones_like(t)
        self.readings.data = (t, *[a["readings"][:, i] for i in self.active],
                              ones * float(np.mean(self.c_max[self.active])),
                              ones * float(np.mean(self.c_min[self.active])))
        self.gains.data = (t, *a["gain"].T)
        vel = []
        for j in range(a["qd_ref"].shape[1]):
            vel += [a["qd_ref"][:, j], a["qd_f"][:, j]]
        self.velocities.data = (t, *vel)
        off = self._off_chart  # no obstacle / nothing sensed: beyond the range, never drawn as 0 mm
        self.clearance.data = (t, np.nan_to_num(a["clearance"], nan=off, posinf=off),
                               np.nan_to_num(a["nearest"], nan=off, posinf=off),
                               ones * self.d_max * 1000.0, ones * self.d_min * 1000.0)
