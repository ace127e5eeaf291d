"""The ``whap-console`` command.

``whap-console`` with no sub-command starts the browser console on the built-in PUMA scene. Sub-commands run
the headless tools. A user error prints one line ``whap-console: error: …`` and exits 2, without a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import threading
from pathlib import Path

from whap_console.core.constants import MAX_REAL_TIME_FACTOR
from whap_console.core.errors import WhapError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one clear line, exit 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


def _number(kind, ok, expected: str):
    """An argparse type: parse with ``kind`` and accept when ``ok(value)``; otherwise say what is expected."""
    def parse(text: str):
        try:
            v = kind(text)
        except (ValueError, OverflowError):
            v = None
        if v is None or (isinstance(v, float) and not math.isfinite(v)) or not ok(v):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return v
    return parse


_positive_int = _number(int, lambda v: v > 0, "a positive integer")
_positive_float = _number(float, lambda v: 0 < v < float("inf"), "a positive number")
_port = _number(int, lambda v: 0 <= v <= 65535, "a port number 0-65535")
_seed = _number(int, lambda v: 0 <= v < 2 ** 63, "an integer seed 0 … 2**63-1")
_workers = _number(int, lambda v: 1 <= v <= 4096, "a worker count 1 … 4096")
_real_time_factor = _number(float, lambda v: 0.0 < v <= MAX_REAL_TIME_FACTOR,
                            f"a factor in (0, {MAX_REAL_TIME_FACTOR:g}]")
_rate = _number(float, lambda v: 1.0 <= v <= 100000.0, "a rate in [1, 100000] Hz")
_soak_seconds = _number(float, lambda v: 0 < v <= 7 * 86400, "a duration in (0, 604800] s")
_grid = _number(float, lambda v: 0.001 <= v <= 0.1,
                "a positive number in [0.001, 0.1] m (a finer grid has millions of points)")

HOST_CHECK_TIMEOUT_S = 3.0  #: [s] name resolution of --host before the console starts


def check_host(host: str, timeout: float = HOST_CHECK_TIMEOUT_S) -> None:
    """Raise :class:`~whap_console.core.errors.ConfigError` unless ``host`` resolves (within ``timeout``) to an
    address this machine can bind — before any server starts, so a foreign address (``8.8.8.8``) or an
    unresolvable name is one line instead of a hang. The lookup runs in a daemon thread: a stuck resolver
    cannot block Ctrl-C."""
    from whap_console.core.errors import ConfigError

    expected = "an address of this machine (127.0.0.1, 0.0.0.0, a local interface) or a name resolving to one"
    if not host or len(host) > 253:
        raise ConfigError(None, "--host", f"got {host!r}", expected)
    found: list = []

    def resolve() -> None:
        try:
            found.append(socket.getaddrinfo(host, None, type=socket.SOCK_STREAM))
        except (OSError, UnicodeError) as e:
            found.append(e)

    t = threading.Thread(target=resolve, name="whap-resolve", daemon=True)
    t.start()
    t.join(timeout)
    if not found:
        raise ConfigError(None, "--host", f"{host!r} did not resolve within {timeout:g} s", expected)
    if isinstance(found[0], Exception):
        raise ConfigError(None, "--host", f"cannot resolve {host!r} ({found[0]})", expected)
    problem = None
    for family, kind, proto, _, addr in found[0]:
        try:
            with socket.socket(family, kind, proto) as s:
                s.bind((addr[0], 0, *addr[2:]))
            return
        except OSError as e:
            problem = e.strerror or str(e)
    raise ConfigError(None, "--host", f"cannot bind {host!r} ({problem})", expected)


def _check_console_args(args) -> None:
    """Up-front checks of the console's arguments (one line, exit 2, before anything starts)."""
    check_host(args.host)
    if args.record is not None:
        from whap_console.io.recording import check_destination

        check_destination(args.record, probe=True)


class _Names:
    """The valid names of an option, read from their registry (strategy registry, scene list, pose table…) the
    first time they are needed — in ``--help`` or to check a value — so that building the parser imports
    nothing heavy and every name is written once, in its registry.

    An option carries its ``_Names`` as ``action.registry``; :func:`_check_names` checks the parsed values (a
    :class:`ConfigError`: one line, exit 2 — before any work starts) and the help lists them.
    """

    def __init__(self, what: str, load):
        self.what, self._load, self._names = what, load, None

    def names(self) -> list[str]:
        if self._names is None:
            self._names = [str(n) for n in self._load()]
        return self._names

    def __iter__(self):
        return iter(self.names())

    def __len__(self) -> int:
        return len(self.names())

    def __contains__(self, value) -> bool:
        return value in self.names()

    def __str__(self) -> str:  # ``%(registry)s`` in an option's help
        return ", ".join(self.names())

    def check(self, flag: str, value) -> None:
        """Raise :class:`ConfigError` unless ``value`` (a name, or a list of names) is valid."""
        from whap_console.core.errors import ConfigError

        for v in value if isinstance(value, list) else [value]:
            if v not in self.names():
                raise ConfigError(None, flag, f"unknown {self.what} {v!r}", " | ".join(self.names()))


def _comma_list(text: str) -> list[str]:
    """``"a, b"`` -> ``["a", "b"]`` (an argparse type: an empty list is an error)."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of names, got {text!r}")
    return items


def _strategy_names():
    from whap_console.core.strategies.registry import strategy_names

    return strategy_names()


def _hold_scene_names():
    from whap_console.tools.compare import hold_scene_names

    return hold_scene_names()


def _pose_names():
    from whap_console.core.robot_model import NAMED_POSES_6DOF

    return list(NAMED_POSES_6DOF)


def _hold_attr(name: str):
    def load():
        from whap_console.tools import compare

        return getattr(compare, name)
    return load


def _coverage_kinds():
    from whap_console.tools.coverage import KINDS

    return list(KINDS)


def _sensor_models():
    from whap_console.tools.stress import SENSORS

    return SENSORS


def _calibrations():
    from whap_console.sim.simulation import CALIBRATIONS

    return CALIBRATIONS


def _estimates():
    from whap_console.core.fusion import ESTIMATES

    return ESTIMATES


def _operators():
    from whap_console.tools.stress import OPERATORS

    return OPERATORS


def _backends():
    from whap_console.tools.campaign import BACKENDS

    return BACKENDS


STRATEGIES = _Names("strategy", _strategy_names)
SCENES = _Names("scene", _hold_scene_names)
POSES = _Names("pose", _pose_names)
HOLD_POSES = _Names("pose", _hold_attr("HOLD_POSES"))
HOLD_FRAMES = _Names("frame", _hold_attr("HOLD_FRAMES"))
HOLD_AXES = _Names("axis", _hold_attr("HOLD_AXES"))
KINDS = _Names("obstacle kind", _coverage_kinds)
SENSOR_MODELS = _Names("sensor model", _sensor_models)
CALIBRATIONS = _Names("calibration", _calibrations)
ESTIMATES = _Names("estimate", _estimates)
BACKENDS = _Names("backend", _backends)
OPERATORS = _Names("operator", _operators)

#: ``reproduce FIGURE``: figure -> (module, function, what it shows)
FIGURES = {
    "fig3": ("whap_console.tools.reproduce_fig3", "run_fig3",
             "sensor output vs distance: the 60 mm pipe 0/25/50 mm off centre and a flat plate"),
    "fig6": ("whap_console.tools.reproduce_fig6", "run_fig6",
             "approach to the pipe at 50/200/500 mm/s: readings, WHAP filter, clearance"),
}


def _csv_option(p: argparse.ArgumentParser, flag: str, names: _Names, help: str, **kw) -> None:
    """A comma-separated subset of ``names``; the help lists them (``%(registry)s``)."""
    a = p.add_argument(flag, type=_comma_list, metavar=f"{names.what.split()[-1].upper()}[,...]",
                       help=f"{help}; comma-separated, of: %(registry)s", **kw)
    a.registry = names


def _choice_option(p: argparse.ArgumentParser, flag: str, names: _Names, help: str, **kw) -> None:
    """One of ``names``; the help lists them."""
    a = p.add_argument(flag, metavar=names.what.split()[-1].upper(), help=f"{help}; one of %(registry)s", **kw)
    a.registry = names


def _check_names(parser: argparse.ArgumentParser, args) -> None:
    """Check every option that names registry entries (strategies, scenes, poses, kinds…); see :class:`_Names`."""
    actions = list(parser._actions)
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction) and args.command in a.choices:
            actions = a.choices[args.command]._actions
    for a in actions:
        names = getattr(a, "registry", None)
        value = getattr(args, a.dest, None)
        if names is not None and value is not None:
            names.check(a.option_strings[0], value)


def _add_quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", "-q", action="store_true",
                   help="no progress bar on stderr (the results are still written)")


def _add_console_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1, loopback only)")
    p.add_argument("--port", type=_port, default=8080, help="viser port (default 8080; 0 = any free port)")
    p.add_argument("--input-port", type=_port, default=0, help="port of the gamepad/keyboard page (0 = free)")
    tok = p.add_mutually_exclusive_group()
    tok.add_argument("--token", default=None,
                     help="the token required to drive (default: a fresh one per launch, printed in the link)")
    tok.add_argument("--no-token", action="store_true",
                     help="no token: the first browser drives (only sensible on loopback)")
    p.add_argument("--recordings", type=Path, default=Path("recordings"),
                   help="folder for recordings made and replayed from the GUI (default ./recordings)")
    p.add_argument("--scenario", type=Path, default=None, help="scenario TOML file to open")
    p.add_argument("--record", type=Path, default=None, help="record the session to this file")
    p.add_argument("--rate", type=_rate, default=None,
                   help="control rate [Hz], 1 … 100000 (default from scenario: 100)")
    p.add_argument("--real-time-factor", type=_real_time_factor, default=1.0,
                   help=f"simulated seconds per wall-clock second, (0, {MAX_REAL_TIME_FACTOR:g}] "
                        "(default 1: real time)")
    p.add_argument("--no-realtime", action="store_true",
                   help="run the control loop at normal priority (default: SCHED_FIFO when the OS allows it)")


def _add_backend_args(p: argparse.ArgumentParser, workers: bool = True) -> None:
    """``--backend local|ray``, ``--ray-address`` and (for campaigns) ``--workers``."""
    p.add_argument("--backend", choices=BACKENDS, default="local",
                   help="local process pool (default) or Ray (the optional extra whap-console[cluster])")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster to join ('auto': the running one; default: start a local Ray instance)")
    if workers:
        p.add_argument("--workers", type=_workers, default=None,
                       help="worker processes / Ray actors (default: every core / every CPU of the cluster)")


def _sub(sub, name: str, help: str, description: str | None = None) -> argparse.ArgumentParser:
    """A sub-command whose one-line ``help`` (in ``whap-console --help``) is also its ``--help`` description."""
    return sub.add_parser(name, help=help, description=description or (help[0].upper() + help[1:] + "."))


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="whap-console", description=(
        "Whole-arm proximity-sensor (WHAP) obstacle avoidance for teleoperation, after Feddema & Novak. "
        "With no sub-command: the browser console on the built-in PUMA 560 scene. Sub-commands run the "
        "headless tools; 'whap-console SUBCOMMAND --help' describes each."))
    _add_console_args(p)
    sub = p.add_subparsers(dest="command", parser_class=_Parser, metavar="SUBCOMMAND",
                           title="sub-commands (each has --help)")

    c = _sub(sub, "console", "start the browser console (the default)")
    _add_console_args(c)

    i = _sub(sub, "info", "print the loaded robot (joints, limits) and sensor skin (sensors at home)")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.add_argument("--scenario", type=Path, default=None,
                   help="scenario TOML file whose robot and skin to describe (default: the built-in PUMA 560)")

    r = _sub(sub, "reproduce", "reproduce a figure of the paper headless (CSV, PNG, summary JSON)")
    r.add_argument("figure", choices=list(FIGURES),
                   help="; ".join(f"{k}: {v[2]}" for k, v in FIGURES.items()))
    r.add_argument("--out", type=Path, required=True, help="output directory")
    r.add_argument("--skin", type=Path, default=None,
                   help="fig6: skin TOML file (default: the packaged skin; the first layout: "
                        "assets/urdf/puma560_skin_grid.toml)")
    _choice_option(r, "--estimate", ESTIMATES, default="single",
                   help="fig6: the paper's per-sensor Eq. 9 distance (single) or the neighbour-fusion estimate")
    _add_quiet(r)

    b = _sub(sub, "bench", "benchmark each stage of the control step for 49 … 4,900 sensors (median µs)")
    b.add_argument("--json", action="store_true", help="machine-readable output (the whole report)")
    b.add_argument("--quick", action="store_true", help="fewer repeats (for smoke tests)")
    _add_quiet(b)

    cmp_ = _sub(sub, "compare", "compare avoidance strategies on scripted scenarios, or the hold_* family")
    cmp_.add_argument("--out", type=Path, required=True, help="output directory (compare.csv/.md or hold.*)")
    _csv_option(cmp_, "--strategies", STRATEGIES, "strategies to run (default: all; hold family: whap_hold)")
    cmp_.add_argument("--family", choices=("scripted", "hold"), default="scripted",
                      help="scripted scenarios (default), or hold_*: every scene x named pose x twist axis held 20 s")
    _csv_option(cmp_, "--scenes", SCENES, "hold family: scenes (default: all)")
    _csv_option(cmp_, "--poses", HOLD_POSES, "hold family: named poses (default: all)")
    _csv_option(cmp_, "--frames", HOLD_FRAMES, "hold family: twist frames (default: all)")
    _csv_option(cmp_, "--axes", HOLD_AXES, "hold family: twist axes, each held + and - (default: all)")
    _choice_option(cmp_, "--estimate", ESTIMATES, default=None,
                   help="hold family: the distance estimate of every scene (default: each scene's own, single)")
    _add_backend_args(cmp_)
    _add_quiet(cmp_)

    s = _sub(sub, "stress", "randomised safety campaign with replayable seeds (contacts, clearances)")
    s.add_argument("--episodes", type=_positive_int, required=True, help="number of episodes (per strategy)")
    s.add_argument("--out", type=Path, required=True, help="output directory (report, parts/, run.json)")
    _csv_option(s, "--strategies", STRATEGIES, "strategies to run (default: whap, the paper's Eq. 14)",
                default="whap")
    s.add_argument("--seed", type=_seed, default=0, help="campaign seed: every episode replays from it (default 0)")
    s.add_argument("--skin", type=Path, default=None, help="skin TOML file (default: the paper's 49 sensors)")
    _choice_option(s, "--sensor", SENSOR_MODELS, default="whap",
                   help="the fringing-field model (default), or the ideal range sensor (an oracle)")
    _choice_option(s, "--calibration", CALIBRATIONS, default="on_axis",
                   help="the paper's on-axis stop (default), or coverage-aware (stop over each sensor's cell)")
    _choice_option(s, "--estimate", ESTIMATES, default="single",
                   help="the paper's per-sensor Eq. 9 distance (default), or the neighbour fusion (core/fusion.py)")
    _choice_option(s, "--operator", OPERATORS, default="console",
                   help="the console's input space (v_max/ω_max twists: straight, grazing, random, held; default), "
                        "or the adversarial aimed link point at 0.5 m/s")
    _add_backend_args(s)
    s.add_argument("--resume", action="store_true",
                   help="continue an interrupted campaign in --out (same arguments): compute only missing batches")
    s.add_argument("--batch-size", type=_positive_int, default=None, help="episodes per work unit (default 10)")
    s.add_argument("--cases", default=None, metavar="hold|HOLD_JSON",
                   help="also replay held cases once per strategy with this campaign's --estimate: 'hold' (issue 12's "
                        "sensing contacts of the hold matrix) or a compare --family hold hold.json (its sensed-link "
                        "contacts)")
    _add_quiet(s)

    sw = _sub(sub, "sweep", "one stress campaign per point of a TOML parameter grid, one combined table")
    sw.add_argument("--grid", type=Path, required=True, help="grid TOML file (see assets/sweeps/)")
    sw.add_argument("--out", type=Path, required=True, help="output directory")
    sw.add_argument("--episodes", type=_positive_int, default=None, help="episodes per point (overrides the file)")
    _add_backend_args(sw)
    sw.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    _add_quiet(sw)

    ex = _sub(sub, "export", "convert a recording for other tools (MCAP: Foxglove, PlotJuggler)")
    ex.add_argument("file", type=Path, help="recording (.whaprec)")
    ex.add_argument("--mcap", type=Path, required=True, help="output MCAP file")

    v = _sub(sub, "validate", "check a scenario or skin file (and the skin's layout rules)")
    v.add_argument("file", type=Path, help="scenario or sensor skin TOML file")

    pl = _sub(sub, "plot", "PNG figures of a recording")
    pl.add_argument("file", type=Path, help="recording (.whaprec)")
    pl.add_argument("--out", type=Path, required=True, help="output directory for the PNG files")

    sk = _sub(sub, "soak", "long headless run at a high rate: achieved rate, step times, overruns, memory growth")
    sk.add_argument("--seconds", type=_soak_seconds, default=600.0, help="[s] how long to run (default 600)")
    sk.add_argument("--rate", type=_rate, default=1000.0, help="control rate [Hz], 1 … 100000 (default 1000)")
    sk.add_argument("--json", action="store_true", help="machine-readable output")

    ds = _sub(sub, "design-skin", "a sensor layout by optimisation (smallest covering radius per face)")
    ds.add_argument("--urdf", type=Path, default=None, help="robot URDF (default: the PUMA 560)")
    ds.add_argument("--link", action="append", default=[], metavar="LINK=COUNT",
                    help="sensor budget of a link of the URDF, repeatable (e.g. --link link2=27 --link link3=22)")
    ds.add_argument("--spacing", default="0.05,0.12", help="centre-to-centre MIN,MAX [m] (default 0.05,0.12)")
    ds.add_argument("--template", type=Path, default=None,
                    help="skin marking the faces to sense (default: the PUMA 560's first layout, "
                         "puma560_skin_grid.toml)")
    ds.add_argument("--seed", type=_seed, default=0, help="seed of the optimiser's restarts (default 0)")
    ds.add_argument("--grid", type=_positive_float, default=0.005, help="face sampling pitch [m] (0.005)")
    ds.add_argument("--edge-weight", action="append", default=[], metavar="W|LINK=W",
                    help="weight w of the face edges' points in the minimax objective max(R_interior, w·E), 1 … 4; "
                         "one number for every link or LINK=W, repeatable (1: the covering radius alone; default "
                         "link2=1.45, the PUMA's default skin; links not named: 1)")
    ds.add_argument("--report", type=Path, default=None, help="coverage report directory (default: beside --out)")
    ds.add_argument("--out", type=Path, required=True, help="the skin TOML file to write")
    _add_quiet(ds)

    cv = _sub(sub, "coverage", "static coverage map of a sensor skin (blind spots, stop gaps; JSON, Markdown, PNG)")
    cv.add_argument("--skin", type=Path, default=None, help="skin TOML file (default: the paper's 49 sensors)")
    _choice_option(cv, "--pose", POSES, default="home", help="named robot pose (default home)")
    cv.add_argument("--grid", type=_grid, default=0.005, help="sampling pitch on each face [m], 0.001 … 0.1 (0.005)")
    _csv_option(cv, "--kinds", KINDS, "obstacle kinds (default: all)")
    _choice_option(cv, "--estimate", ESTIMATES, default="single",
                   help="the paper's per-sensor Eq. 9 distance (default), or the neighbour-fusion estimate")
    cv.add_argument("--out", type=Path, required=True, help="output directory")
    _add_backend_args(cv)
    _add_quiet(cv)
    return p


def _info(args) -> int:
    from whap_console.tools.info import describe

    info = describe(args.scenario)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(f"robot {info['robot']['urdf']}: {len(info['joints'])} joints")
        for j in info["joints"]:
            print(f"  {j['name']:8s} [{j['lower']:+.3f}, {j['upper']:+.3f}] rad, {j['velocity']:.2f} rad/s")
        print(f"skin {info['skin']['file']}: {len(info['sensors'])} sensors")
        for s in info["sensors"]:
            print(f"  {s['name']:14s} {s['link']:6s} p={s['position_world']} n={s['normal_world']}")
    return 0


def _dispatch(args) -> int:
    cmd = args.command or "console"
    if cmd == "console":
        _check_console_args(args)
        from whap_console.console.app import run_console

        return run_console(host=args.host, port=args.port, input_port=args.input_port, token=args.token,
                           scenario=args.scenario, record=args.record, rate=args.rate, no_token=args.no_token,
                           recordings=args.recordings, real_time_factor=args.real_time_factor,
                           realtime=not args.no_realtime)
    if cmd == "info":
        return _info(args)
    if getattr(args, "quiet", False):
        from whap_console.tools.progress import set_quiet

        set_quiet(True)
    if cmd == "reproduce":
        import importlib

        module, function, _ = FIGURES[args.figure]
        run = getattr(importlib.import_module(module), function)
        if args.figure == "fig6":
            run(args.out, skin=args.skin, estimate=args.estimate)
        else:
            run(args.out)
        return 0
    if cmd == "bench":
        from whap_console.tools.bench import run_bench

        return run_bench(as_json=args.json, quick=args.quick)
    if cmd == "compare":
        from whap_console.tools.compare import run_compare

        if args.family == "hold":
            from whap_console.tools import compare

            compare.run_hold(args.out, strategies=args.strategies, scenes=args.scenes,
                             poses=tuple(args.poses or compare.HOLD_POSES),
                             frames=tuple(args.frames or compare.HOLD_FRAMES),
                             axes=tuple(args.axes or compare.HOLD_AXES), workers=args.workers or 1,
                             estimate=args.estimate)
            return 0
        run_compare(args.out, strategies=args.strategies, backend=args.backend,
                    workers=args.workers or (1 if args.backend == "local" else None),
                    ray_address=args.ray_address)
        return 0
    if cmd == "stress":
        from whap_console.tools.stress import run_stress

        run_stress(args.episodes, args.out, workers=args.workers, strategies=args.strategies,
                   seed=args.seed, skin=args.skin, sensor=args.sensor, calibration=args.calibration,
                   backend=args.backend, ray_address=args.ray_address, resume=args.resume,
                   batch_size=args.batch_size, estimate=args.estimate, operator=args.operator, cases=args.cases)
        return 0
    if cmd == "sweep":
        from whap_console.tools.sweep import run_sweep

        run_sweep(args.grid, args.out, episodes=args.episodes, backend=args.backend, workers=args.workers,
                  ray_address=args.ray_address, resume=args.resume)
        return 0
    if cmd == "export":
        from whap_console.tools.export_mcap import export_mcap

        path = export_mcap(args.file, args.mcap)
        print(path)
        return 0
    if cmd == "validate":
        from whap_console.tools.design_skin import validate_file  # a scenario or a skin; layout rules too

        print(validate_file(args.file))
        return 0
    if cmd == "plot":
        from whap_console.tools.plot_recording import plot_recording

        for f in plot_recording(args.file, args.out):
            print(f)
        return 0
    if cmd == "soak":
        from whap_console.tools.soak import run_soak

        return run_soak(args.seconds, args.rate, as_json=args.json)
    if cmd == "design-skin":
        from whap_console.tools.design_skin import parse_budgets, parse_edge_weight, parse_spacing, run_design_skin

        run_design_skin(args.urdf, parse_budgets(args.link), args.out, parse_spacing(args.spacing), args.template,
                        args.seed, args.grid, args.report,
                        edge_weight=parse_edge_weight(args.edge_weight))
        return 0
    if cmd == "coverage":
        from whap_console.tools.coverage import run_coverage

        run_coverage(args.skin, pose=args.pose, grid=args.grid, out_dir=args.out,
                     kinds=args.kinds, backend=args.backend,
                     workers=args.workers, ray_address=args.ray_address, estimate=args.estimate)
        return 0
    raise AssertionError(cmd)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _check_names(parser, args)
        return _dispatch(args)
    except WhapError as exc:
        sys.stderr.write(f"whap-console: error: {exc}\n")
        return 2
    except OSError as exc:  # e.g. an output directory that cannot be created: one line, no traceback
        where = f"{exc.filename}: " if exc.filename else ""
        sys.stderr.write(f"whap-console: error: {where}{exc.strerror or exc} (expected a readable input and a "
                         "writable output path)\n")
        return 2
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
