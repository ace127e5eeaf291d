"""``whap-console design-skin``: a sensor layout by optimisation for your robot and sensor budget, with the
coverage map as its report; and the layout-rule check behind ``whap-console validate``.

    whap-console design-skin --urdf FILE --link link2=27 --link link3=22 [--spacing 0.05,0.12]
                             [--template SKIN] [--seed N] [--grid M] [--edge-weight W] [--report DIR]
                             --out skin.toml

The faces to sense are the ones a *template* skin marks (at least one sensor on each face; default: the
PUMA 560's first layout, ``puma560_skin_grid.toml``, the template the default skin was designed on — so the
defaults with ``--link link2=27 --link link3=22`` place the default skin's sensors).
:func:`whap_console.core.skin_design.design_skin` places each link's budget so that the largest distance
from a face point to its nearest sensor is as small as it finds, with centres at least the minimum spacing apart
(see that module); ``--edge-weight W`` weighs the points of each face's outline by ``W`` (the edge term, beyond
the paper: minimise ``max(R_interior, W·E)``, ``E`` the largest distance from the outline to the nearest sensor;
1 is the covering radius alone; ``--edge-weight LINK=W`` per link, repeatable; default
:data:`~whap_console.core.skin_design.EDGE_WEIGHTS`, ``link2=1.45``, the PUMA's default skin). The report gives
each face's covering radius and edge distance. The result is checked with
:func:`~whap_console.core.skin_design.check_layout`, written as a skin TOML file, and mapped with
:func:`whap_console.tools.coverage.coverage_map` (``coverage.json``/``.md``/``.png`` in ``--report``, default
``<out stem>_coverage`` beside ``--out``).
"""

from __future__ import annotations

import math
from pathlib import Path

from whap_console.core.errors import ConfigError
from whap_console.core.paths import PUMA560_SKIN_GRID, PUMA560_URDF, output_directory
from whap_console.core.skin_design import (
    EDGE_WEIGHTS,
    SPACING,
    check_edge_weight,
    check_layout,
    design_skin,
    designed_skin_toml,
)
from whap_console.core.skin_faces import DEFAULT_GRID
from whap_console.tools.progress import Progress

REPORT_GRID = 0.010  #: [m] grid of the coverage map in the report
REPORT_KINDS = ("pipe60", "sphere50", "rod")  #: obstacle kinds of the report


def parse_budgets(items: list[str]) -> dict[str, int]:
    """``["link2=27", "link3=22"]`` → ``{"link2": 27, "link3": 22}``; :class:`ConfigError` (``--link``) otherwise."""
    out: dict[str, int] = {}
    for item in items or []:
        link, sep, count = item.partition("=")
        try:
            n = int(count)
        except ValueError:
            n = 0
        if not sep or not link or n < 1:
            raise ConfigError(None, "--link", f"got {item!r}", "LINK=COUNT with a positive count, e.g. link2=27")
        if link in out:
            raise ConfigError(None, "--link", f"link '{link}' given twice", "one --link per link")
        out[link] = n
    if not out:
        raise ConfigError(None, "--link", "no sensor budget", "at least one --link LINK=COUNT")
    return out


def parse_spacing(text: str) -> tuple[float, float]:
    """``"0.05,0.12"`` → ``(0.05, 0.12)`` [m]; :class:`ConfigError` (``--spacing``) otherwise."""
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        lo = hi = math.nan
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ConfigError(None, "--spacing", f"got {text!r}", "MIN,MAX in metres with 0 < MIN < MAX, e.g. 0.05,0.12")
    return lo, hi


def parse_edge_weight(items) -> float | dict[str, float] | None:
    """``--edge-weight`` values → the edge weights of Eq. W: ``["1.2"]`` → 1.2 for every link,
    ``["link2=1.45", "link3=1.1"]`` → per link (links not named: 1); none (``None`` or ``[]``): ``None``, the
    default (:func:`run_design_skin`). :class:`ConfigError` (``--edge-weight``) for a weight
    outside 1 … 4, a link given twice, or a plain number mixed with ``LINK=W``."""
    if not items:
        return None
    if isinstance(items, str):
        items = [items]
    plain = [i for i in items if "=" not in i]
    if plain:
        if len(items) > 1:
            raise ConfigError(None, "--edge-weight", f"got {items!r}", "one number for every link, or LINK=W per link")
        return check_edge_weight(plain[0])
    out: dict[str, float] = {}
    for item in items:
        link, _, w = item.partition("=")
        if not link or link in out:
            raise ConfigError(None, "--edge-weight", f"got {item!r}", "LINK=W once per link, e.g. link2=1.45")
        out[link] = check_edge_weight(w)
    return out


def run_design_skin(urdf, budgets: dict[str, int], out, spacing: tuple[float, float] = SPACING, template=None,
                    seed: int = 0, grid: float = DEFAULT_GRID, report=None, progress=print,
                    edge_weight: float | dict[str, float] | None = None) -> dict:
    """The ``design-skin`` sub-command. Returns ``{"skin": path, "radii_mm": {face: R}, "edge_mm": {face: E},
    "spacing_mm": (lo, hi), "report": [paths]}`` (``edge_weight``: ``w`` of the edge term, Eq. W of
    :mod:`whap_console.core.skin_design`; one number or ``{link: w}``; ``None``:
    :data:`~whap_console.core.skin_design.EDGE_WEIGHTS` for the links of the budget)."""
    if edge_weight is None:
        edge_weight = {link: w for link, w in EDGE_WEIGHTS.items() if link in budgets}
    from whap_console.core.clearance import ClearanceModel
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_skin import load_skin
    from whap_console.sim.simulation import SimConfig, Simulation
    from whap_console.tools.coverage import coverage_map, summary_table, write_report

    out = Path(out)
    if out.suffix != ".toml":
        raise ConfigError(None, "--out", f"got {str(out)!r}", "a .toml file name")
    report_dir = Path(report) if report is not None else out.with_name(out.stem + "_coverage")
    urdf = Path(urdf) if urdf is not None else PUMA560_URDF
    if not urdf.is_file():
        raise ConfigError(None, "--urdf", f"no such file '{urdf}'", "a URDF file")
    robot = RobotModel(str(urdf))
    tpl = load_skin(template if template is not None else PUMA560_SKIN_GRID)
    clearance_model = ClearanceModel(robot)
    check_layout(tpl, robot, clearance_model)  # a template that breaks the rules: one line naming the sensor
    output_directory(out.parent if str(out.parent) else ".")
    output_directory(report_dir)
    if progress:
        progress(f"design-skin: {urdf.name}, faces of {Path(tpl.source).name}, budget "
                 + ", ".join(f"{k}={v}" for k, v in budgets.items())
                 + f", spacing {spacing[0] * 1000:.0f}–{spacing[1] * 1000:.0f} mm, seed {seed}")
    bar = Progress(len(budgets) + 1, "design-skin", unit="step", enabled=progress is not None)  # links, map
    links = list(budgets)
    ends = dict(zip([f"{b}: " for b in links[1:]] + ["spacing:"], links, strict=False))

    def say(line: str) -> None:  # the optimiser's lines: the next link's start (or the spacing) ends a link
        if progress:
            progress(line)
        done = next((link for head, link in ends.items() if line.startswith(head)), None)
        if done is not None:
            bar.update(1, link=done)

    result = design_skin(robot, tpl, budgets, clearance_model, spacing, grid, seed, say, edge_weight=edge_weight)
    check_layout(result.skin, robot, clearance_model, spacing_min=spacing[0])
    text = designed_skin_toml(result, f"WHAP sensor skin designed by whap-console design-skin for {urdf.name} ("
                              + ", ".join(f"{k}={v}" for k, v in budgets.items())
                              + f", seed {seed}).")
    out.write_text(text)
    if progress:
        progress(f"wrote {out} ({result.skin.count} sensors); coverage map ...")
    sim = Simulation(SimConfig(urdf=str(urdf), skin=str(out)), obstacles=[])
    cov = coverage_map(sim, grid=REPORT_GRID, kinds=list(REPORT_KINDS))
    paths = write_report(cov, report_dir)
    bar.update(1, link="coverage map")
    bar.close()
    radii = {k: round(v * 1000.0, 1) for k, v in result.radii().items()}
    edges = {k: round(v * 1000.0, 1) for k, v in result.edge_distances().items()}
    if progress:
        progress("| face | link | sensors | covering radius [mm] | edge distance [mm] |\n|---|---|---:|---:|---:|\n"
                 + "\n".join(f"| {lay.face.name} | {lay.face.link} | {lay.uv.shape[0]} | {lay.radius * 1000:.1f} | "
                              f"{lay.edge * 1000:.1f} |" for lay in result.layouts))
        progress(summary_table(cov))
        progress("report: " + ", ".join(str(p) for p in paths))
    return {"skin": str(out), "radii_mm": radii, "edge_mm": edges,
            "spacing_mm": (round(result.spacing[0] * 1000, 1), round(result.spacing[1] * 1000, 1)),
            "report": [str(p) for p in paths]}


def validate_file(path) -> str:
    """``whap-console validate FILE``: a scenario file, or a skin file (``[[sensor]]`` tables: checked on the
    PUMA 560). Both get the layout rules
    (:func:`~whap_console.core.skin_design.check_layout`). Returns the one-line verdict; raises
    :class:`ConfigError` naming the file, the sensor and the field."""
    from whap_console.core.robot_model import RobotModel
    from whap_console.core.sensor_skin import load_skin
    from whap_console.core.toml_reader import read_toml

    path = Path(path)
    data = read_toml(path, "a scenario or sensor skin TOML file")  # one line for a missing, bad or too deep file
    if "sensor" in data:
        skin = load_skin(path)
        robot = RobotModel(str(PUMA560_URDF))
        check_layout(skin, robot)
        return f"{path}: ok (skin, {skin.count} sensors on {', '.join(skin.links)}; layout rules hold)"
    from whap_console.io.scenario import load_scenario

    sc = load_scenario(path)
    skin = load_skin(sc.config.skin)
    check_layout(skin, RobotModel(sc.config.urdf))
    return f"{path}: ok ({len(sc.obstacles)} obstacles, strategy {sc.config.strategy})"
