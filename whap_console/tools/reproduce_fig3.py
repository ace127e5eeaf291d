"""Reproduce the paper's Fig. 3 ("WHAP output versus distance") with the simulated sensor.

The bench: one sensor facing the 60 mm diameter steel pipe on centre and 25 mm / 50 mm off centre, and a
large flat metal plate (§3: range ≈ 330 mm with the plate). Outputs in ``out_dir``:

* ``fig3.csv`` — ``target,offset_mm,distance_mm,reading_v``; distances 5..400 mm in 5 mm steps;
* ``fig3.png`` — the curves, the ``d_min``–``d_max`` band of Eq. 9 and the 3σ detection threshold;
* ``fig3_summary.json`` — ranges, linearity, noise and knee (see :func:`summarize`).

Run ``python -m whap_console.tools.reproduce_fig3 --out DIR``.
"""

from __future__ import annotations

import argparse
import csv
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from whap_console.core.constants import D_MAX, D_MIN, PIPE_OFFSETS
from whap_console.core.paths import output_directory
from whap_console.core.sensor_physics import SensorPhysics, calibrate
from whap_console.tools.progress import Progress

DISTANCES_MM = np.arange(5, 401, 5)  #: the Fig. 3 distance grid [mm]
PIPE_OFFSETS_MM = tuple(int(round(1000 * o)) for o in PIPE_OFFSETS)  #: (0, 25, 50) [mm], Fig. 3
KNEE_TOLERANCE = 0.05  #: fraction of the Eq. 9 span (c_max − c_min) used by :func:`knee_distance`
KNEE_DEFINITION = (
    "largest distance <= d_max at which the on-axis 60 mm pipe reading departs from its 30-100 mm "
    f"straight-line fit by more than {KNEE_TOLERANCE:.0%} of the fitted span between d_min and d_max "
    "(searched on a 0.5 mm grid from 0): below it the linear model of Eq. 9 no longer holds")


def detection_range(distances: np.ndarray, change: np.ndarray, threshold: float) -> float:
    """Largest distance (same unit as ``distances``) where ``|change| > threshold``; 0 if none."""
    hit = np.abs(np.asarray(change, dtype=float)) > threshold
    return float(np.asarray(distances)[hit].max()) if np.any(hit) else 0.0


def linear_fit_r2(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Least-squares line ``y ≈ a x + b``: returns ``(r2, a, b)``."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    a, b = np.polyfit(x, y, 1)
    resid = y - (a * x + b)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid ** 2)) / ss_tot if ss_tot > 0 else 0.0
    return r2, float(a), float(b)


def knee_distance(physics: SensorPhysics, d_min: float = D_MIN, d_max: float = D_MAX,
                  tolerance: float = KNEE_TOLERANCE) -> float:
    """The knee [m] of the on-axis pipe curve (see ``KNEE_DEFINITION``); 0 if the line holds down to 0."""
    fit_d = np.linspace(d_min, d_max, 141)
    _, a, b = linear_fit_r2(fit_d, physics.on_axis_reading("pipe60", fit_d))
    span = abs(a) * (d_max - d_min)
    grid = np.arange(0.0, d_max + 1e-9, 0.0005)
    departure = np.abs(physics.on_axis_reading("pipe60", grid) - (a * grid + b))
    bad = departure > tolerance * span
    return float(grid[bad].max()) if np.any(bad) else 0.0


def fig3_curves(physics: SensorPhysics) -> list[tuple[str, int, np.ndarray]]:
    """``[(target, offset_mm, readings (len(DISTANCES_MM),) [V])]`` of the Fig. 3 bench (noiseless)."""
    d = DISTANCES_MM / 1000.0
    curves = [("pipe60", off, physics.on_axis_reading("pipe60", d, off / 1000.0)) for off in PIPE_OFFSETS_MM]
    curves.append(("plate", 0, physics.on_axis_reading("plate", d, 0.0)))
    return curves


def summarize(physics: SensorPhysics, curves: list[tuple[str, int, np.ndarray]]) -> dict:
    """The summary of ``fig3_summary.json``.

    ``plate_range_mm`` / ``pipe_range_mm`` (on-axis pipe): largest grid distance where the change from
    ``v_far`` exceeds 3σ (σ = ``noise_rms``); ``linear_fit_r2_30_100mm``: R² of a straight line through the
    on-axis pipe curve between 30 and 100 mm; ``knee_mm``: see ``KNEE_DEFINITION``.
    """
    sigma = physics.params.noise_rms
    threshold = 3.0 * sigma
    by_key = {(t, o): r for t, o, r in curves}
    fit_d = np.linspace(D_MIN, D_MAX, 141)
    r2, _, _ = linear_fit_r2(fit_d, physics.on_axis_reading("pipe60", fit_d))
    cal = calibrate(physics, 1, D_MIN, D_MAX)
    out = {
        "plate_range_mm": detection_range(DISTANCES_MM, physics.v_far - by_key[("plate", 0)], threshold),
        "pipe_range_mm": detection_range(DISTANCES_MM, physics.v_far - by_key[("pipe60", 0)], threshold),
        "pipe_offset25_range_mm": detection_range(DISTANCES_MM, physics.v_far - by_key[("pipe60", 25)],
                                                  threshold),
        "pipe_offset50_range_mm": detection_range(DISTANCES_MM, physics.v_far - by_key[("pipe60", 50)],
                                                  threshold),
        "linear_fit_r2_30_100mm": r2,
        "noise_rms_v": sigma,
        "threshold_v": threshold,
        "knee_mm": 1000.0 * knee_distance(physics),
        "knee_definition": KNEE_DEFINITION,
        "v_far_v": physics.v_far,
        "c_min_v": float(cal.c_min[0]),
        "c_max_v": float(cal.c_max[0]),
        "d_min_mm": 1000.0 * D_MIN,
        "d_max_mm": 1000.0 * D_MAX,
    }
    return out


def _plot(path: Path, physics: SensorPhysics, curves, summary: dict) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12.0, 5.0), dpi=110)
    FigureCanvasAgg(fig)
    ax, ax_log = fig.subplots(1, 2, gridspec_kw={"width_ratios": [3, 2]})
    styles = {("pipe60", 0): ("C0", "-", "60 mm pipe, on centre"),
              ("pipe60", 25): ("C1", "--", "60 mm pipe, 25 mm off centre"),
              ("pipe60", 50): ("C2", "-.", "60 mm pipe, 50 mm off centre"),
              ("plate", 0): ("C3", ":", "flat plate")}
    threshold = summary["threshold_v"]
    for target, off, readings in curves:
        color, ls, label = styles[(target, off)]
        ax.plot(DISTANCES_MM, readings, color=color, linestyle=ls, linewidth=1.8, label=label)
        change_mv = 1000.0 * np.maximum(physics.v_far - readings, 1e-6)
        ax_log.semilogy(DISTANCES_MM, change_mv, color=color, linestyle=ls, linewidth=1.6)
    ax.axvspan(summary["d_min_mm"], summary["d_max_mm"], color="0.85", alpha=0.6, zorder=0,
               label=r"$d_{min}$–$d_{max}$ (Eq. 9)")
    ax.axhline(physics.v_far, color="k", linewidth=0.8)
    ax.axhline(physics.v_far - threshold, color="k", linestyle="--", linewidth=0.8,
               label=rf"$v_{{far}} - 3\sigma$ ($\sigma$ = {1000 * summary['noise_rms_v']:.0f} mV)")
    ax.plot([summary["d_min_mm"], summary["d_max_mm"]], [summary["c_min_v"], summary["c_max_v"]], "ko",
            markersize=4, label=r"$c_{min}$, $c_{max}$")
    ax.set_xlabel("distance from sensor face [mm]")
    ax.set_ylabel("WHAP output [V]")
    ax.set_title("WHAP output versus distance (simulated; cf. paper Fig. 3)", fontsize=10)
    ax.set_xlim(0, float(DISTANCES_MM[-1]))
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="lower right", fontsize=8)

    ax_log.axhline(1000.0 * threshold, color="k", linestyle="--", linewidth=0.8)
    ax_log.axvspan(summary["d_min_mm"], summary["d_max_mm"], color="0.85", alpha=0.6, zorder=0)
    for key, color in (("plate_range_mm", "C3"), ("pipe_range_mm", "C0")):
        ax_log.axvline(summary[key], color=color, linewidth=0.8, alpha=0.7)
        ax_log.annotate(f"{summary[key]:.0f} mm", xy=(summary[key], 1000.0 * threshold), xytext=(4, 30),
                        textcoords="offset points", fontsize=8, color=color, rotation=90, ha="right")
    ax_log.text(8, 1000.0 * threshold * 1.15, r"3$\sigma$ detection threshold", fontsize=8)
    ax_log.set_xlabel("distance from sensor face [mm]")
    ax_log.set_ylabel(r"change from $v_{far}$ [mV]")
    ax_log.set_title("range: change above 3σ", fontsize=10)
    ax_log.set_xlim(0, float(DISTANCES_MM[-1]))
    ax_log.set_ylim(0.1, 2000.0)
    ax_log.grid(True, which="both", linewidth=0.3)
    fig.tight_layout()
    fig.savefig(path)


def run_fig3(out_dir: Path, physics: SensorPhysics | None = None,
             progress: Callable[[str], None] | None = print) -> dict:
    """Write ``fig3.csv``, ``fig3.png`` and ``fig3_summary.json`` into ``out_dir``; return the summary."""
    say = progress if progress is not None else (lambda _msg: None)
    physics = physics if physics is not None else SensorPhysics()
    out_dir = output_directory(out_dir)

    say("fig3: evaluating the bench curves (pipe 0/25/50 mm off centre, plate)")
    bar = Progress(3, "fig3", unit="step", enabled=progress is not None)  # curves, summary, figure (stderr)
    curves = fig3_curves(physics)
    bar.update(1, step="curves")
    csv_path = out_dir / "fig3.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["target", "offset_mm", "distance_mm", "reading_v"])
        for target, off, readings in curves:
            for d_mm, v in zip(DISTANCES_MM, readings, strict=False):
                w.writerow([target, int(off), int(d_mm), f"{float(v):.6f}"])
    say(f"fig3: wrote {csv_path}")

    summary = summarize(physics, curves)
    bar.update(1, step="summary")
    json_path = out_dir / "fig3_summary.json"
    json_path.write_text(json.dumps(summary, indent=2) + "\n")
    say(f"fig3: wrote {json_path}")

    png_path = out_dir / "fig3.png"
    _plot(png_path, physics, curves, summary)
    bar.update(1, step="figure")
    bar.close()
    say(f"fig3: wrote {png_path}")
    say(f"fig3: plate range {summary['plate_range_mm']:.0f} mm, pipe range {summary['pipe_range_mm']:.0f} mm, "
        f"R²(30–100 mm) {summary['linear_fit_r2_30_100mm']:.4f}, knee {summary['knee_mm']:.1f} mm")
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Reproduce Fig. 3 (WHAP output versus distance).")
    parser.add_argument("--out", type=Path, default=Path("out/fig3"), help="output directory")
    args = parser.parse_args(argv)
    run_fig3(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
