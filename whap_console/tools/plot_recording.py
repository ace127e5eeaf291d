"""PNG figures of a recording (``whap-console plot FILE --out DIR``).

``plot_recording(path, out_dir) -> list[Path]`` writes, named after the recording's stem:

* ``<stem>_readings_filter.png`` — as in the paper's Fig. 6: (a) the raw readings [V] of the most active
  sensors (largest drop below ``c_max``) over time, with their ``c_max`` / ``c_min`` calibration levels;
  (b) the WHAP filter values per joint in the commanded direction, and their minimum over the joints being
  commanded (bold); (c) the most active sensor's reading and that minimum filter value against its true
  distance to the nearest obstacle [mm], with ``d_min`` / ``d_max`` marked (Fig. 6a/b's axes).
* ``<stem>_joint_velocities.png`` — per joint: commanded ``q̇_r`` vs filtered ``q̇_f`` (and applied) [rad/s].
* ``<stem>_clearance.png`` — true minimum link↔obstacle clearance and nearest sensor distance [mm] over time,
  with ``d_min`` / ``d_max``.

Scene changes (obstacles, strategy, frame, pose, reset) are marked as vertical lines. Uses matplotlib's Agg
canvas directly (no pyplot state; safe from any thread).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from whap_console.core.errors import ConfigError
from whap_console.core.paths import output_directory
from whap_console.io.recording import Recording, load_recording

N_ACTIVE = 4
_EVENT_LABEL = {"obstacles": "obstacles", "strategy": "strategy", "frame": "frame", "set_q": "pose",
                "reset": "reset"}


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def _event_marks(rec: Recording) -> list[tuple[float, str]]:
    marks = []
    t = rec.elapsed()
    for frame in range(rec.frames):
        evs = rec._events.get(frame)
        if not evs:
            continue
        labels = []
        for ev in evs:
            kind = ev[0]
            if kind in _EVENT_LABEL:
                labels.append(f"strategy → {ev[1]}" if kind == "strategy" else _EVENT_LABEL[kind])
        if labels and frame > 0:
            marks.append((float(t[frame]), ", ".join(dict.fromkeys(labels))))
    return marks


def _mark(ax, marks, label: bool = False) -> None:
    for x, text in marks:
        ax.axvline(x, color="tab:purple", lw=0.8, ls=":", alpha=0.8)
        if label:
            ann = ax.annotate(text, (x, 1.0), xycoords=("data", "axes fraction"), xytext=(2, -2),
                              textcoords="offset points", fontsize=7, color="tab:purple", va="top", rotation=90)
            ann.set_in_layout(False)


def _min_commanded_gain(rec: Recording) -> np.ndarray:
    gain, qd_ref = rec.arrays["gain"], rec.arrays["qd_ref"]
    commanded = np.abs(qd_ref) > 1e-9
    g = np.where(commanded, gain, np.inf).min(axis=1)
    return np.where(np.isfinite(g), g, np.nan)


def plot_recording(path: str | Path, out_dir: str | Path) -> list[Path]:
    """Write the PNG figures of the recording at ``path`` into ``out_dir`` (created); returns their paths."""
    rec = load_recording(path)
    if rec.frames == 0:
        raise ConfigError(path, None, "the recording has no frames", "a recording of at least one step")
    out = output_directory(out_dir)
    stem = Path(path).name.split(".")[0] or "recording"
    t = rec.elapsed()
    marks = _event_marks(rec)
    title = f"{Path(path).name} — {rec.metadata.get('strategy', '?')}, {rec.frames} frames, {rec.duration:.2f} s"
    if not rec.complete:  # the recorder was killed: the frames written until then (crash-safe format)
        title += " (incomplete: the recorder did not close it)"
    written = [_plot_readings(rec, t, marks, out / f"{stem}_readings_filter.png", title),
               _plot_joint_velocities(rec, t, marks, out / f"{stem}_joint_velocities.png", title),
               _plot_clearance(rec, t, marks, out / f"{stem}_clearance.png", title)]
    return written


def _plot_readings(rec: Recording, t, marks, path: Path, title: str) -> Path:
    a = rec.arrays
    cal = rec.metadata["calibration"]
    c_max, c_min = np.array(cal["c_max"]), np.array(cal["c_min"])
    readings = a["readings"]
    drop = (c_max[None, :] - readings).max(axis=0)
    active = np.argsort(-drop, kind="stable")[:N_ACTIVE]
    names = rec.sensor_names
    g_min = _min_commanded_gain(rec)
    fig = _figure(8.5, 10.0)
    ax_a, ax_b, ax_c = fig.subplots(3, 1)
    for k in active:
        ax_a.plot(t, readings[:, k], lw=1.0, label=f"{names[k]} (min {readings[:, k].min():.3f} V)")
    ax_a.axhline(float(np.median(c_max)), color="0.4", ls="--", lw=0.8,
                 label=f"c_max (d_max = {cal['d_max'] * 1000:.0f} mm)")
    ax_a.axhline(float(np.median(c_min)), color="0.2", ls="-.", lw=0.8,
                 label=f"c_min (d_min = {cal['d_min'] * 1000:.0f} mm)")
    ax_a.set_ylabel("raw WHAP reading [V]")
    ax_a.set_xlabel("time [s]")
    ax_a.set_title("(a) readings of the most active sensors")
    ax_a.legend(fontsize=7, loc="lower left")
    _mark(ax_a, marks, label=True)

    gain = a["gain"]
    for j, jn in enumerate(rec.joint_names):
        ax_b.plot(t, gain[:, j], lw=0.8, alpha=0.8, label=jn)
    ax_b.plot(t, g_min, color="k", lw=1.6, label="min over commanded joints")
    ax_b.set_ylim(-0.05, 1.05)
    ax_b.set_ylabel("filter value")
    ax_b.set_xlabel("time [s]")
    ax_b.set_title("(b) WHAP filter values (commanded direction)")
    ax_b.legend(fontsize=7, ncol=4, loc="lower left")
    _mark(ax_b, marks)

    k = int(active[0])
    d_mm = a["sensor_distance"][:, k].astype(float) * 1000.0
    finite = np.isfinite(d_mm)
    ax_c.plot(d_mm[finite], readings[finite, k], ".", ms=2.5, color="tab:blue", label=f"{names[k]} reading")
    ax_c.set_xlabel(f"true distance of {names[k]} to the nearest obstacle [mm]")
    ax_c.set_ylabel("reading [V]", color="tab:blue")
    ax_f = ax_c.twinx()
    ax_f.plot(d_mm[finite], g_min[finite], ".", ms=2.5, color="k", label="min filter value")
    ax_f.set_ylim(-0.05, 1.05)
    ax_f.set_ylabel("filter value")
    for x in (cal["d_min"] * 1000, cal["d_max"] * 1000):
        ax_c.axvline(x, color="0.5", ls="--", lw=0.8)
    if finite.any():
        ax_c.set_xlim(min(float(d_mm[finite].max()) + 5.0, 400.0), 0.0)
    ax_c.set_title("(c) as in Fig. 6: reading and filter against distance")
    for ax in (ax_a, ax_b, ax_c):
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path


def _plot_joint_velocities(rec: Recording, t, marks, path: Path, title: str) -> Path:
    a = rec.arrays
    n = len(rec.joint_names)
    fig = _figure(8.5, 1.6 * n + 1.0)
    axes = np.atleast_1d(fig.subplots(n, 1, sharex=True))
    for j, ax in enumerate(axes):
        ax.plot(t, a["qd_ref"][:, j], lw=1.2, color="tab:gray", label="commanded q̇_r")
        ax.plot(t, a["qd_filtered"][:, j], lw=1.0, color="tab:red", label="filtered q̇_f")
        ax.plot(t, a["qd_applied"][:, j], lw=0.7, ls="--", color="tab:blue", label="applied")
        peak = max(float(np.nanmax(np.abs(a[k][:, j]))) for k in ("qd_ref", "qd_filtered", "qd_applied"))
        lim = max(peak * 1.1, 0.01)  # a still joint shows as flat, not as round-off noise
        ax.set_ylim(-lim, lim)
        ax.set_ylabel(f"{rec.joint_names[j]}\n[rad/s]", fontsize=8)
        ax.grid(alpha=0.3)
        _mark(ax, marks)
    axes[0].legend(fontsize=7, ncol=3, loc="upper right")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title + "\njoint velocities: commanded vs filtered", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path


def _plot_clearance(rec: Recording, t, marks, path: Path, title: str) -> Path:
    a = rec.arrays
    cal = rec.metadata["calibration"]
    clr = a["clearance"] * 1000.0
    sd = a["sensor_distance"].astype(float).min(axis=1) * 1000.0
    fig = _figure(8.5, 4.5)
    ax = fig.subplots(1, 1)
    ax.plot(t, np.where(np.isfinite(clr), clr, np.nan), lw=1.4, color="tab:red", label="clearance (links, exact)")
    ax.plot(t, np.where(np.isfinite(sd), sd, np.nan), lw=1.0, color="tab:blue", label="nearest sensor distance")
    ax.axhline(cal["d_max"] * 1000, color="0.5", ls="--", lw=0.8, label="d_max")
    ax.axhline(cal["d_min"] * 1000, color="0.2", ls="-.", lw=0.8, label="d_min")
    ax.axhline(0.0, color="k", lw=0.8)
    finite = np.isfinite(clr)
    if finite.any():
        ax.set_title(f"clearance over time (min {np.nanmin(clr[finite]):.1f} mm)")
    else:
        ax.set_title("clearance over time (no obstacles)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance [mm]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    _mark(ax, marks, label=True)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path
