"""``whap-console sweep --grid FILE.toml --out DIR``: one stress campaign per point of a parameter grid, one table.

Beyond the paper (a study tool: each point is a :mod:`whap_console.tools.stress` campaign, unchanged).

The grid file (example: ``assets/sweeps/dmin_sensor.toml``)::

    [campaign]                 # optional
    episodes = 200             # per grid point (the command's --episodes overrides it)
    seed = 0                   # every point runs the same episode seeds (common random numbers)
    batch_size = 10            # episodes per work unit
    metric = "sensed_face_contact_rate"   # the table column shown in sweep.png

    [fixed]                    # optional: one value for every point
    calibration = "on_axis"

    [grid]                     # every combination is a point (the last key varies fastest)
    d_min = [0.02, 0.03, 0.04]
    sensor = ["whap", "ideal"]

Parameters (:data:`PARAMETERS`), in ``[fixed]`` or as lists in ``[grid]``: ``scenario`` (a stress operator
family, or ``"all"``), ``skin`` (a skin TOML file, relative to the grid file, or a file name in
``assets/urdf``), ``sensor`` (``whap`` | ``ideal``), ``strategy``, ``calibration`` (``on_axis`` |
``coverage``), ``d_min`` / ``d_max`` [m], ``noise`` [V rms], ``rate`` [Hz] (the control and sensor rate,
``dt = 1/rate``; an episode stays 3 s long) and ``delay`` [s] (the command delay).

All points' batches go through one run of the campaign engine (:mod:`whap_console.tools.campaign`: one pool or
one set of Ray actors, one progress bar, resumable as a whole with ``resume=True``).

Output in ``DIR``: ``sweep.csv``, ``sweep.md``, ``sweep.json`` (one row per point: its parameters and the
campaign's headline numbers), ``sweep.png`` (the main metric over the grid: the first varying parameter on
the x axis, one line per combination of the others), ``episodes.parquet`` (every episode of every point, with
``point`` and ``param.<name>`` columns), ``points/NNN/stress.json`` and ``stress.md`` (each point's full
report) and ``run.json`` (how it ran).
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import time
import tomllib
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

from whap_console.core.errors import ConfigError
from whap_console.core.paths import URDF_DIR, output_directory
from whap_console.core.strategies.registry import strategy_names
from whap_console.sim.simulation import CALIBRATIONS
from whap_console.tools.stress import (
    DEFAULT_BATCH,
    SCENARIOS,
    SENSORS,
    StressJob,
    _write,
    campaign_base,
    check_overrides,
    make_simulation,
    summarise,
)

#: grid parameters: name -> (kind, what)
PARAMETERS = {
    "scenario": ("choice", "stress operator family: all | " + " | ".join(SCENARIOS)),
    "skin": ("path", "skin TOML file"),
    "sensor": ("choice", " | ".join(SENSORS)),
    "strategy": ("choice", "a strategy name"),
    "calibration": ("choice", " | ".join(CALIBRATIONS)),
    "d_min": ("number", "stop distance [m]"),
    "d_max": ("number", "slowdown start distance [m]"),
    "noise": ("number", "sensor noise [V rms]"),
    "rate": ("number", "control and sensor rate [Hz]"),
    "delay": ("number", "command delay [s]"),
}
METRICS = ("sensed_face_contact_rate", "sensed_face_contacts", "sensed_contacts", "unsensed_contacts",
           "min_clearance_sensed_mm", "median_min_clearance_sensed_mm")
DEFAULT_METRIC = "sensed_face_contact_rate"


@dataclass
class Sweep:
    """A parsed grid file."""

    source: str
    episodes: int
    seed: int
    batch_size: int
    metric: str
    axes: dict[str, list]  #: the varying parameters, in file order
    fixed: dict[str, object]
    points: list[dict] = field(default_factory=list)  #: every point's full parameter set


def _choices(name: str) -> tuple[str, ...]:
    return {"scenario": ("all", *SCENARIOS), "sensor": SENSORS, "strategy": tuple(strategy_names()),
            "calibration": tuple(CALIBRATIONS)}[name]


def _check_value(source: str, name: str, v, base: Path):
    kind, what = PARAMETERS[name]
    if kind == "number":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(source, name, f"got {v!r}", f"a number: {what}")
        if name == "rate" and v <= 0:
            raise ConfigError(source, name, f"got {v!r}", "a rate > 0 [Hz]")
        return float(v)
    if not isinstance(v, str) or not v:
        raise ConfigError(source, name, f"got {v!r}", what)
    if kind == "choice":
        if v not in _choices(name):
            raise ConfigError(source, name, f"unknown value {v!r}", " | ".join(_choices(name)))
        return v
    p = Path(v)
    for candidate in ([p] if p.is_absolute() else [base / p, URDF_DIR / p]):
        if candidate.is_file():
            return str(candidate.resolve())
    raise ConfigError(source, name, f"no such skin file {v!r}", "a skin TOML file (relative to the grid file or "
                      "a file name in assets/urdf)")


def load_grid(path: str | Path, episodes: int | None = None) -> Sweep:
    """Parse and check a grid file (:class:`ConfigError` naming the file and the field)."""
    path = Path(path)
    source = str(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(source, None, f"cannot read ({exc.strerror or exc})", "a grid TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, None, f"not valid TOML ({exc})", "a grid TOML file") from None
    for k in data:
        if k not in ("campaign", "fixed", "grid"):
            raise ConfigError(source, k, "unknown table", "[campaign], [fixed], [grid]")
    camp = data.get("campaign", {})
    for k in camp:
        if k not in ("episodes", "seed", "batch_size", "metric"):
            raise ConfigError(source, f"campaign.{k}", "unknown key", "episodes | seed | batch_size | metric")

    def integer(key, default, lo):
        v = camp.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ConfigError(source, f"campaign.{key}", f"got {v!r}", f"an integer ≥ {lo}")
        return v

    n = episodes if episodes is not None else integer("episodes", None if "episodes" not in camp else 0, 1)
    if n is None:
        raise ConfigError(source, "campaign.episodes", "missing", "episodes per point (or --episodes)")
    seed = integer("seed", 0, 0)
    batch = integer("batch_size", DEFAULT_BATCH, 1)
    metric = camp.get("metric", DEFAULT_METRIC)
    if metric not in METRICS:
        raise ConfigError(source, "campaign.metric", f"unknown metric {metric!r}", " | ".join(METRICS))
    base = path.parent
    fixed = {}
    for k, v in data.get("fixed", {}).items():
        if k not in PARAMETERS:
            raise ConfigError(source, f"fixed.{k}", "unknown parameter", " | ".join(PARAMETERS))
        fixed[k] = _check_value(source, k, v, base)
    axes: dict[str, list] = {}
    grid = data.get("grid", {})
    if not isinstance(grid, dict) or not grid:
        raise ConfigError(source, "grid", "missing or empty", "[grid] with at least one parameter list")
    for k, values in grid.items():
        if k not in PARAMETERS:
            raise ConfigError(source, f"grid.{k}", "unknown parameter", " | ".join(PARAMETERS))
        if k in fixed:
            raise ConfigError(source, f"grid.{k}", "also in [fixed]", "each parameter in one table")
        if not isinstance(values, list) or not values:
            raise ConfigError(source, f"grid.{k}", f"got {values!r}", "a non-empty list of values")
        axes[k] = [_check_value(source, k, v, base) for v in values]
        if len(set(map(str, axes[k]))) != len(axes[k]):
            raise ConfigError(source, f"grid.{k}", "repeats a value", "distinct values")
    sweep = Sweep(source, int(n), int(seed), int(batch), metric, axes, fixed)
    for combo in itertools.product(*axes.values()):
        params = dict(fixed, **dict(zip(axes, combo, strict=False)))
        _job(sweep, params)  # checks the combination (e.g. d_max > d_min) before any work
        sweep.points.append(params)
    return sweep


def _job(sweep: Sweep, params: dict) -> StressJob:
    overrides = {}
    for name, field_ in (("d_min", "d_min"), ("d_max", "d_max"), ("noise", "noise_rms"), ("delay", "command_delay")):
        if name in params:
            overrides[field_] = params[name]
    if "rate" in params:
        overrides["dt"] = 1.0 / params["rate"]
    try:
        overrides = check_overrides(overrides, sweep.source)
    except ConfigError as exc:
        raise ConfigError(sweep.source, "grid", f"the point {params} is invalid: {exc.problem}", exc.expected) from None
    scenario = params.get("scenario", "all")
    return StressJob(sweep.seed, (params.get("strategy", "whap"),), params.get("skin"), params.get("sensor", "whap"),
                     params.get("calibration", "on_axis"), overrides, None if scenario == "all" else (scenario,))


@dataclass
class SweepJob:
    """Every point's campaign as one engine job: a unit is ``(point, start, stop)``; the worker keeps the
    simulations of its most recent points (units are ordered point by point)."""

    points: list[StressJob]
    keep: int = 3
    _ready: OrderedDict = field(default_factory=OrderedDict)

    _setup_s: float = 0.0

    def __getstate__(self):
        return {"points": self.points, "keep": self.keep, "_ready": OrderedDict(), "_setup_s": 0.0}

    def setup(self) -> None:
        pass  # each point's simulation is built on its first unit

    def pop_setup_s(self) -> float:
        """Time spent building simulations since the last call [s] (the engine books it as set-up)."""
        s, self._setup_s = self._setup_s, 0.0
        return s

    def run(self, unit: tuple[int, int, int]) -> list[dict]:
        p, a, b = unit
        job = self._ready.get(p)
        if job is None:
            job = StressJob(**{k: v for k, v in vars(self.points[p]).items() if k != "sim"})
            t = time.perf_counter()
            job.setup()
            self._setup_s += time.perf_counter() - t
            self._ready[p] = job
            while len(self._ready) > self.keep:
                self._ready.popitem(last=False)
        self._ready.move_to_end(p)
        return [dict(r, point=p) for r in job.run((a, b))]


def _label(params: dict, axes: dict) -> str:
    def short(k, v):
        if k == "skin":
            return Path(v).stem
        return f"{v:g}" if isinstance(v, float) else str(v)

    return ", ".join(f"{k}={short(k, params[k])}" for k in axes)


def _row(point: int, params: dict, report: dict, strategy: str) -> dict:
    s = report["strategies"][strategy]
    mm = lambda x: None if not math.isfinite(x) else round(x * 1000.0, 3)  # noqa: E731
    return {"point": point, **{k: (Path(v).name if k == "skin" else v) for k, v in params.items()},
            "strategy": strategy, "episodes": s["episodes"],
            "sensed_face_contacts": s["sensed_face_contacts"],
            "sensed_face_contact_rate": round(s["sensed_face_contacts"] / s["episodes"], 6),
            "sensed_contacts": s["sensed_contacts"], "unsensed_contacts": s["unsensed_contacts"],
            "min_clearance_sensed_mm": mm(s["min_clearance_sensed"]),
            "median_min_clearance_sensed_mm": mm(s["median_min_clearance_sensed"])}


def _plot(sweep: Sweep, rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(sweep.axes)
    x_name, rest = names[0], names[1:]
    xs = sweep.axes[x_name]
    numeric = all(isinstance(v, float) for v in xs)
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    groups: dict[tuple, list[dict]] = {}
    for r, params in zip(rows, sweep.points, strict=False):
        groups.setdefault(tuple(params[k] for k in rest), []).append((params[x_name], r[sweep.metric]))
    for key, pts in groups.items():
        label = ", ".join(f"{k}={Path(v).stem if k == 'skin' else (f'{v:g}' if isinstance(v, float) else v)}"
                          for k, v in zip(rest, key, strict=False)) or None
        px = [v if numeric else xs.index(v) for v, _ in pts]
        py = [float("nan") if y is None else y for _, y in pts]
        ax.plot(px, py, "o-", label=label)
    if not numeric:
        ax.set_xticks(range(len(xs)), [Path(v).stem if x_name == "skin" else str(v) for v in xs])
    unit = {"d_min": " [m]", "d_max": " [m]", "noise": " [V rms]", "rate": " [Hz]", "delay": " [s]"}.get(x_name, "")
    ax.set_xlabel(x_name + unit)
    ax.set_ylabel(sweep.metric.replace("_", " "))
    ax.set_title(f"{Path(sweep.source).name}: {sweep.episodes} episodes per point, seed {sweep.seed}", fontsize=10)
    ax.grid(True, alpha=0.3)
    if sweep.metric.endswith("_rate"):
        ax.set_ylim(bottom=0)
    if len(groups) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _markdown(sweep: Sweep, rows: list[dict]) -> str:
    cols = list(rows[0])
    lines = ["# WHAP stress sweep", "",
             f"Grid `{sweep.source}`: {len(sweep.points)} points × {sweep.episodes} episodes, seed {sweep.seed} "
             "(every point runs the same episode seeds). Varying: "
             + ", ".join(f"{k} ∈ {{{', '.join(Path(v).stem if k == 'skin' else str(v) for v in vs)}}}"
                         for k, vs in sweep.axes.items())
             + ("; fixed: " + ", ".join(f"{k} = {Path(v).name if k == 'skin' else v}" for k, v in sweep.fixed.items())
                if sweep.fixed else "")
             + f". Main metric: `{sweep.metric}` (sweep.png). Each point's full report: `points/NNN/stress.md`.",
             "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join("–" if r[c] is None else str(r[c]) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def run_sweep(grid: str | Path, out_dir, episodes: int | None = None, backend: str = "local",
              workers: int | None = None, ray_address: str | None = None, resume: bool = False,
              progress=print) -> list[dict]:
    """Run every point of ``grid`` and write the combined table; returns its rows (one per point)."""
    from whap_console.tools.campaign import Backend, BatchStore, run_units, write_parquet

    where = Backend(backend, workers, ray_address).check()
    sweep = load_grid(grid, episodes)
    out_dir = output_directory(out_dir)
    say = progress or (lambda _m: None)
    jobs = [_job(sweep, p) for p in sweep.points]
    units = [(p, a, min(a + sweep.batch_size, sweep.episodes)) for p in range(len(jobs))
             for a in range(0, sweep.episodes, sweep.batch_size)]
    identity = {"episodes": sweep.episodes, "seed": sweep.seed, "batch_size": sweep.batch_size,
                "points": [j.identity() for j in jobs]}
    store = BatchStore(out_dir / "parts", identity, resume=resume)
    groups, stats = run_units(SweepJob(jobs), units, where, store, sizes=[b - a for _, a, b in units],
                              label="sweep", progress=progress is not None)
    rows = []
    for p, (params, job) in enumerate(zip(sweep.points, jobs, strict=False)):
        records = [r for u, g in zip(units, groups, strict=False) if u[0] == p for r in g]
        probe = make_simulation(skin=job.skin, sensor=job.sensor, calibration=job.calibration,
                                overrides=job.overrides)
        report = dict(campaign_base(job, sweep.episodes, sweep.batch_size, probe), point=p, parameters=params,
                      strategies=summarise(records, job.strategies))
        _write(out_dir / "points" / f"{p:03d}", report)
        rows.append(_row(p, params, report, job.strategies[0]))
    params_of = [{f"param.{k}": (Path(v).name if k == "skin" else v) for k, v in sweep.points[u[0]].items()}
                 for u in units]
    write_parquet(groups, out_dir / "episodes.parquet", extra=lambda i: params_of[i])
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with open(out_dir / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    rows = [{k: r.get(k) for k in cols} for r in rows]
    (out_dir / "sweep.md").write_text(_markdown(sweep, rows))
    (out_dir / "sweep.json").write_text(json.dumps({"grid": sweep.source, "episodes": sweep.episodes,
                                                    "seed": sweep.seed, "metric": sweep.metric,
                                                    "axes": sweep.axes, "fixed": sweep.fixed, "rows": rows},
                                                   indent=1) + "\n")
    _plot(sweep, rows, out_dir / "sweep.png")
    run = stats.as_dict()
    run["resumed"] = bool(resume)
    (out_dir / "run.json").write_text(json.dumps(run, indent=1) + "\n")
    for r, params in zip(rows, sweep.points, strict=False):
        say(f"sweep: {_label(params, sweep.axes)}: {sweep.metric} = {r[sweep.metric]}")
    oh = stats.overhead_fraction
    say(f"sweep: {len(rows)} points, {stats.units_computed} batch(es) computed, {stats.units_resumed} resumed; "
        f"{stats.backend} ×{stats.workers}, {stats.wall_s:.1f} s wall"
        + (f", overhead {oh * 100:.1f} %" if oh is not None else "")
        + f"; wrote {out_dir / 'sweep.csv'}, sweep.md, sweep.png, episodes.parquet")
    return rows
