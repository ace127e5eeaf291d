"""Figure 6 of the paper, headless: the forearm driven at a constant commanded Cartesian speed straight toward
the 60 mm pipe, for 50, 200 and 500 mm/s, with 3 mV rms sensor noise.

Set-up: the PUMA at its home pose (forearm vertical); the pipe stands vertical beside the forearm, parallel to
its inner face, about 200 mm away, along a line of the face 40 mm behind its centre line
(:data:`scenes.FIG6_PATH_POINT`, :func:`scenes.fig6_pipe`), over the sensors within 30 mm of it
(:func:`scenes.fig6_sensors`): L3_in_s1, s3, s5, s6 of the default skin, L3_in_r0c0 … r0c4 of the first layout
(``--skin assets/urdf/puma560_skin_grid.toml``). The figure reads the nearest sensor each period. The
operator commands a constant tool-frame twist — the tool moving at the commanded speed by a waist rotation
(joint 1), which swings the forearm's inner face straight at the pipe — and never lets go; the WHAP filter
(Eq. 14) slows the arm from ``d_max`` = 100 mm and stops it at ``d_min`` = 30 mm.

Outputs (``DIR``): ``fig6.csv`` (``speed_mm_s,time_s,distance_mm,clearance_mm,reading_v,filter``),
``fig6.png`` (panels a: raw reading, b: WHAP filter against distance, as in the paper; c–e: reading, filter
and true clearance against time, where the speeds separate) and ``fig6_summary.json`` with, per speed,
``onset_mm`` (distance where the filter first drops below 0.99), ``zero_mm`` (first ≤ 0.01),
``rest_clearance_mm`` and ``min_clearance_mm``; the summary also names the skin, the estimate (``single``, the
paper's Eq. 9, or ``fusion``) and the sensor row.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from whap_console.core.constants import DEFAULT_NOISE_RMS
from whap_console.core.paths import output_directory
from whap_console.sim.scenes import fig6_pipe, fig6_sensors, waist_rotation_twist
from whap_console.sim.simulation import SimConfig, Simulation
from whap_console.tools.progress import Progress

SPEEDS_MM_S = (50.0, 200.0, 500.0)
START_GAP = 0.20  # [m]


def fig6_scene(gap: float = START_GAP, **config):
    """A fresh :class:`Simulation` (tool-frame twists) at home with the pipe about ``gap`` [m] from the
    Fig. 6 sensors; the paper's literal Eq. 14 (strategy ``whap``) unless ``config`` says otherwise."""
    cfg = SimConfig(**{"noise_rms": DEFAULT_NOISE_RMS, "twist_frame": "tool", "strategy": "whap", **config})
    sim = Simulation(cfg)
    sim.set_obstacles([fig6_pipe(sim.robot, sim.skin, gap, sim.config.d_min)])
    return sim


def run_speed(speed_mm_s: float, seed: int = 0, duration: float | None = None, **config) -> list[dict]:
    """One approach at ``speed_mm_s``; returns one row per control step."""
    sim = fig6_scene(seed=seed, **config)
    v = speed_mm_s / 1000.0
    twist = waist_rotation_twist(sim.robot, v)
    if duration is None:
        duration = 0.9 / v + 1.0  # approach plus about five time constants of the linear slowdown
    rows = []
    for _ in range(int(round(duration / sim.config.dt))):
        snap = sim.step(twist)
        i = int(np.argmin(snap.sensor_distance))
        J_i = sim.controller.sensor_jacobian.compute(sim.kinematics())[i]
        # joints whose commanded motion drives the nearest sensor toward the pipe
        toward = (J_i * snap.qd_ref) > 1e-9
        filt = float(np.min(snap.gain[toward])) if np.any(toward) else 1.0
        rows.append(dict(speed_mm_s=speed_mm_s, time_s=snap.t, distance_mm=snap.sensor_distance[i] * 1000,
                         clearance_mm=snap.clearance * 1000, reading_v=float(snap.readings[i]), filter=filt))
    return rows


def summarise(rows: list[dict]) -> dict:
    onset = next((r["distance_mm"] for r in rows if r["filter"] < 0.99), None)
    zero = next((r["distance_mm"] for r in rows if r["filter"] <= 0.01), None)
    return dict(onset_mm=onset, zero_mm=zero, rest_clearance_mm=rows[-1]["clearance_mm"],
                min_clearance_mm=min(r["clearance_mm"] for r in rows),
                duration_s=rows[-1]["time_s"])


def _plot(path: Path, by_speed: dict[float, list[dict]], d_min: float, d_max: float) -> None:
    """Left column as the paper's Fig. 6, against distance: (a) raw reading, (b) WHAP filter — the speeds overlap
    there, which is the point (the filter depends on distance, not speed). Right column against time: (c) raw
    reading, (d) filter, (e) true clearance, so the three speeds can be told apart. ``d_min``/``d_max`` labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(12.5, 9.5))
    (ax_a, ax_c), (ax_b, ax_d), (ax_dist, ax_e) = axes
    for speed, rows in by_speed.items():
        label = f"{speed:.0f} mm/s"
        d = [r["distance_mm"] for r in rows]
        t = [r["time_s"] for r in rows]
        ax_a.plot(d, [r["reading_v"] for r in rows], lw=1.2, label=label)
        ax_b.plot(d, [r["filter"] for r in rows], lw=1.2, label=label)
        ax_dist.plot(t, d, lw=1.2, label=label)
        ax_c.plot(t, [r["reading_v"] for r in rows], lw=1.2, label=label)
        ax_d.plot(t, [r["filter"] for r in rows], lw=1.2, label=label)
        ax_e.plot(t, [r["clearance_mm"] for r in rows], lw=1.2, label=label)
    d_max_plot = max(max(r["distance_mm"] for r in rs) for rs in by_speed.values()) + 5
    for ax in (ax_a, ax_b):
        for x, name in ((d_min * 1000, "d_min"), (d_max * 1000, "d_max")):
            ax.axvline(x, color="0.5", ls="--", lw=0.8)
            ax.annotate(f"{name} = {x:.0f} mm", (x, 1.0), xycoords=("data", "axes fraction"), xytext=(3, -12),
                        textcoords="offset points", fontsize=8, color="0.3")
        ax.set_xlim(d_max_plot, 0)
    for ax in (ax_dist, ax_e):
        for y, name in ((d_min * 1000, "d_min"), (d_max * 1000, "d_max")):
            ax.axhline(y, color="0.5", ls="--", lw=0.8)
            ax.annotate(f"{name} = {y:.0f} mm", (1.0, y), xycoords=("axes fraction", "data"), xytext=(-70, 3),
                        textcoords="offset points", fontsize=8, color="0.3")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    ax_a.set_ylabel("raw WHAP reading [V]")
    ax_a.set_title("(a) raw reading of the nearest sensor vs distance", fontsize=10)
    ax_b.set_ylabel("WHAP filter value")
    ax_b.set_title("(b) WHAP filter vs distance (smallest over joints moving toward the pipe)", fontsize=10)
    ax_b.set_xlabel("distance estimate of the nearest sensor to the 60 mm pipe [mm]")
    ax_b.set_ylim(-0.05, 1.05)
    ax_dist.set_ylabel("distance estimate [mm]")
    ax_dist.set_xlabel("time [s]")
    ax_dist.set_title("nearest sensor's distance estimate vs time", fontsize=10)
    ax_c.set_ylabel("raw WHAP reading [V]")
    ax_c.set_title("(c) raw reading vs time", fontsize=10)
    ax_d.set_ylabel("WHAP filter value")
    ax_d.set_ylim(-0.05, 1.05)
    ax_d.set_title("(d) WHAP filter vs time", fontsize=10)
    ax_e.set_ylabel("true clearance [mm]")
    ax_e.set_xlabel("time [s]")
    ax_e.set_title("(e) ground-truth clearance arm ↔ pipe vs time", fontsize=10)
    fig.suptitle("Fig. 6 — approach to the 60 mm pipe at three commanded speeds", fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_fig6(out_dir: Path, speeds=SPEEDS_MM_S, progress: Callable[[str], None] | None = print, skin=None,
             estimate: str = "single") -> dict:
    """Run the three approaches and write ``fig6.csv``, ``fig6.png`` and ``fig6_summary.json``.

    ``skin``: a skin TOML file (default: the packaged skin); ``estimate``: ``"single"`` (the paper's) or
    ``"fusion"`` (beyond the paper, :mod:`whap_console.core.fusion`)."""
    out_dir = output_directory(out_dir)
    config = {"estimate": estimate, **({} if skin is None else {"skin": str(skin)})}
    sim = fig6_scene(**config)  # fails here, before the runs, on a bad skin or one without the Fig. 6 row
    row = fig6_sensors(sim.skin)
    if progress:
        progress(f"skin {Path(sim.skin.source).name if sim.skin.source else 'builtin'}, estimate {estimate}; "
                 f"the pipe runs over {', '.join(row)}")
    by_speed = {}
    summary = {}
    bar = Progress(len(speeds), "fig6", unit="speed", enabled=progress is not None)  # stderr
    for k, speed in enumerate(speeds):
        if progress:
            progress(f"[{k + 1}/{len(speeds)}] approaching the 60 mm pipe at {speed:.0f} mm/s ...")
        rows = run_speed(speed, seed=k, **config)
        by_speed[speed] = rows
        summary[f"{speed:.0f}"] = summarise(rows)
        if progress:
            s = summary[f"{speed:.0f}"]
            zero = s["zero_mm"] if s["zero_mm"] is None else round(s["zero_mm"], 1)
            progress(f"      onset {s['onset_mm']:.1f} mm, zero {zero} mm, "
                     f"rest clearance {s['rest_clearance_mm']:.1f} mm, min {s['min_clearance_mm']:.1f} mm")
        bar.update(1, speed=f"{speed:.0f} mm/s")
    bar.close()
    with open(out_dir / "fig6.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["speed_mm_s", "time_s", "distance_mm", "clearance_mm", "reading_v",
                                          "filter"])
        w.writeheader()
        for rows in by_speed.values():
            for r in rows:
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    _plot(out_dir / "fig6.png", by_speed, sim.config.d_min, sim.config.d_max)
    result = {"speeds_mm_s": list(speeds), "d_min_mm": sim.config.d_min * 1000, "d_max_mm": sim.config.d_max * 1000,
              "noise_rms_v": sim.config.noise_rms, "skin": str(sim.skin.source), "estimate": estimate,
              "sensor_row": row, "per_speed": summary}
    (out_dir / "fig6_summary.json").write_text(json.dumps(result, indent=2))
    if progress:
        progress(f"wrote {out_dir / 'fig6.csv'}, {out_dir / 'fig6.png'}, {out_dir / 'fig6_summary.json'}")
    return result
