"""Colours of the console: the sensor-reading ramp (with its legend), faults, links and obstacles.

Sensor colour is a continuous function of the *reading* (what the sensor reports, as the controller sees it),
through the per-sensor calibration of Eq. 9 (``c_max`` at ``d_max``, ``c_min`` at ``d_min``; readings decrease
as an obstacle approaches) and the no-obstacle reading ``v_far``:

``s = (c_max − c) / (c_max − c_min)`` when ``c ≤ c_max`` (0 at d_max, 1 at d_min, > 1 closer), and
``s = −(c − c_max) / (v_far − c_max)`` above ``c_max`` (−1 = nothing seen).

Ramp over ``s``: −1 blue (nothing seen) → −0.9 green (seen, beyond d_max) → 0 yellow (d_max, c_max) →
1 red (d_min, c_min) → 1.5 dark red (closer than d_min). Faulted sensors: magenta; bypassed: grey.
"""

from __future__ import annotations

import numpy as np

#: (s, (r, g, b)) stops of the reading ramp.
RAMP_STOPS: tuple[tuple[float, tuple[int, int, int]], ...] = (
    (-1.0, (45, 110, 235)),   # nothing seen
    (-0.9, (40, 190, 90)),    # seen, farther than d_max
    (0.0, (250, 215, 30)),    # d_max  (c_max)
    (0.5, (250, 130, 20)),
    (1.0, (225, 25, 25)),     # d_min  (c_min)
    (1.5, (110, 0, 10)),      # closer than d_min
)
FAULT = (235, 0, 235)       # magenta: sensor flagged faulty (treated as an obstacle at d_min)
BYPASSED = (120, 120, 120)  # grey: operator bypassed a faulted sensor
LINK_COLORS = {
    "base": (95, 98, 105), "link1": (225, 220, 200), "link2": (232, 226, 206), "link3": (232, 226, 206),
    "link4": (70, 72, 78), "link5": (70, 72, 78), "link6": (60, 62, 66),
}
LINK_DEFAULT = (200, 200, 200)
OBSTACLE_COLORS = {"cylinder": (112, 118, 128), "sphere": (135, 112, 98), "box": (138, 122, 96),
                   "plate": (110, 120, 132)}
OBSTACLE_SELECTED = (178, 186, 200)  # lighter steel (blue is taken by "far" sensors)
CLEARANCE_LINE = (255, 40, 40)
HIGHLIGHT = (15, 15, 15)  #: the highlighted sensor's ring (3-D) and plot name: black, apart from every reading colour
HIGHLIGHT_HEX = "#0f0f0f"
CONTACT = (255, 0, 110)  # link and obstacle in contact (the protective stop); distinct from the sensor ramp's reds
SERIES = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")

_S = np.array([s for s, _ in RAMP_STOPS])
_RGB = np.array([c for _, c in RAMP_STOPS], dtype=float)


def reading_level(readings: np.ndarray, c_max: np.ndarray, c_min: np.ndarray, v_far: float) -> np.ndarray:
    """The ramp coordinate ``s`` ``(m,)`` of readings [V] (see the module docstring)."""
    c = np.asarray(readings, dtype=float)
    near = (c_max - c) / np.maximum(c_max - c_min, 1e-12)
    far_span = np.maximum(v_far - c_max, 1e-12)
    far = -(c - c_max) / far_span
    s = np.where(c <= c_max, near, far)
    return np.clip(np.nan_to_num(s, nan=-1.0, posinf=1.5, neginf=-1.0), -1.0, 1.5)


def ramp_rgb(s: np.ndarray) -> np.ndarray:
    """``(m, 3)`` uint8 colours of ramp coordinates ``s`` ``(m,)``."""
    s = np.asarray(s, dtype=float)
    out = np.empty(s.shape + (3,))
    for ch in range(3):
        out[..., ch] = np.interp(s, _S, _RGB[:, ch])
    return np.rint(out).astype(np.uint8)


def sensor_colors(readings: np.ndarray, c_max: np.ndarray, c_min: np.ndarray, v_far: float,
                  faulted: np.ndarray | None = None, bypassed: np.ndarray | None = None) -> np.ndarray:
    """``(m, 3)`` uint8: the ramp colour of each reading, fault / bypass colours where flagged."""
    rgb = ramp_rgb(reading_level(readings, c_max, c_min, v_far))
    if bypassed is not None and np.any(bypassed):
        rgb[np.asarray(bypassed, bool)] = BYPASSED
    if faulted is not None and np.any(faulted):
        rgb[np.asarray(faulted, bool)] = FAULT
    return rgb


def _css(rgb) -> str:
    return "rgb({},{},{})".format(*rgb)


#: (ramp coordinate s of the swatch, text) of every band of the legend; texts take d_min / d_max [mm]
LEGEND_BANDS = (
    (-1.0, "nothing seen"),
    (-0.9, "seen, farther than d_max ({d_max} mm)"),
    (0.0, "d_max ({d_max} mm): slowing starts"),
    (0.5, "slowing"),
    (1.0, "d_min ({d_min} mm): stopped"),
    (1.5, "closer than d_min"),
)


def _swatch(rgb) -> str:
    return (f'<span style="display:inline-block;width:10px;height:10px;background:{_css(rgb)};'
            'vertical-align:middle;border-radius:2px;margin-right:3px"></span>')


def legend_html(d_min: float, d_max: float) -> str:
    """A small HTML legend of the sensor colours: the gradient bar with the calibration points, then every
    colour band with its meaning (nothing seen, seen beyond d_max, d_max, slowing, d_min, inside d_min, fault,
    bypassed), and what is drawn (each sensor's disc + ring electrodes, true size)."""
    # position of each stop along the bar, s in [-1, 1.5] -> [0, 100] %
    def pct(s: float) -> float:
        return (s + 1.0) / 2.5 * 100.0

    grad = ", ".join(f"{_css(c)} {pct(s):.1f}%" for s, c in RAMP_STOPS)
    marks = [(0.0, f"d_max {d_max * 1000:.0f} mm"), (1.0, f"d_min {d_min * 1000:.0f} mm")]
    labels = "".join(
        f'<span style="position:absolute;left:{pct(s):.1f}%;transform:translateX(-50%);'
        f'white-space:nowrap">{t}</span>' for s, t in marks)
    mm = dict(d_min=f"{d_min * 1000:.0f}", d_max=f"{d_max * 1000:.0f}")
    bands = [(ramp_rgb(np.array([s]))[0], t.format(**mm)) for s, t in LEGEND_BANDS]
    bands += [(FAULT, "fault (fail-safe: treated as d_min)"), (BYPASSED, "bypassed (ignored!)")]
    items = "".join(f'<div style="white-space:nowrap">{_swatch(tuple(int(v) for v in c))}{t}</div>'
                    for c, t in bands)
    return (
        '<div style="font-size:0.72em;line-height:1.3;padding:2px 0 4px 0">'
        '<div style="margin-bottom:2px"><b>Sensor reading</b> — each sensor drawn as its disc + ring '
        'electrodes, true size, coloured by what it reads</div>'
        f'<div style="height:10px;border-radius:3px;background:linear-gradient(to right, {grad})"></div>'
        f'<div style="position:relative;height:1.3em;margin:1px 8px 0 0">{labels}</div>'
        f'<div style="display:block">{items}</div></div>')
