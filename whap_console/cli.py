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


def _add_backend_args(p: argparse.ArgumentParser, workers: bool = True) -> None:
    """``--backend local|ray``, ``--ray-address`` and (for campaigns) ``--workers``."""
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local process pool (default) or Ray (the optional extra whap-console[cluster])")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster to join ('auto': the running one; default: start a local Ray instance)")
    if workers:
        p.add_argument("--workers", type=_workers, default=None,
                       help="worker processes / Ray actors (default: every core / every CPU of the cluster)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="whap-console", description=(
        "Whole-arm proximity-sensor (WHAP) obstacle avoidance for teleoperation, after Feddema & Novak. "
        "With no sub-command: the browser console on the built-in PUMA 560 scene. Sub-commands run the "
        "headless tools; 'whap-console SUBCOMMAND --help' describes each."))
    _add_console_args(p)
    sub = p.add_subparsers(dest="command", parser_class=_Parser)

    c = sub.add_parser("console", help="start the browser console (the default)")
    _add_console_args(c)

    i = sub.add_parser("info", help="print the loaded robot and sensor skin")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.add_argument("--scenario", type=Path, default=None)

    r = sub.add_parser("reproduce", help="reproduce a figure of the paper headless")
    r.add_argument("figure", choices=["fig3", "fig6"])
    r.add_argument("--out", type=Path, required=True, help="output directory")

    b = sub.add_parser("bench", help="benchmark the sensor model and the control step")
    b.add_argument("--json", action="store_true")
    b.add_argument("--quick", action="store_true", help="fewer repeats (for smoke tests)")

    cmp_ = sub.add_parser("compare", help="compare avoidance strategies on scripted scenarios")
    cmp_.add_argument("--out", type=Path, required=True)
    cmp_.add_argument("--strategies", default=None, help="comma-separated subset")
    cmp_.add_argument("--family", choices=("scripted", "hold"), default="scripted",
                      help="scripted scenarios (default), or hold_*: every scene x named pose x twist axis held 20 s")
    cmp_.add_argument("--scenes", default=None, help="hold family: comma-separated scenes (default: all)")
    cmp_.add_argument("--poses", default=None, help="hold family: comma-separated named poses (default: all)")
    _add_backend_args(cmp_)

    s = sub.add_parser("stress", help="randomised safety campaign")
    s.add_argument("--episodes", type=_positive_int, required=True)
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--strategies", default="whap")
    s.add_argument("--seed", type=_seed, default=0)
    s.add_argument("--skin", type=Path, default=None, help="skin TOML file (default: the paper's 49 sensors)")
    s.add_argument("--sensor", choices=("whap", "ideal"), default="whap",
                   help="sensor model: the fringing-field model, or the ideal range sensor (an oracle)")
    s.add_argument("--calibration", choices=("on_axis", "coverage"), default="on_axis",
                   help="the paper's on-axis calibration, or the coverage-aware one (stop over each sensor's cell)")
    s.add_argument("--estimate", choices=("single", "fusion"), default="single",
                   help="the paper's per-sensor Eq. 9 distance, or the neighbour-fusion estimate (core/fusion.py)")
    s.add_argument("--operator", choices=("console", "adversarial"), default="console",
                   help="the console's input space (v_max/ω_max twists: straight, grazing, random, held; default), "
                        "or the adversarial aimed link point at 0.5 m/s")
    _add_backend_args(s)
    s.add_argument("--resume", action="store_true",
                   help="continue an interrupted campaign in --out (same arguments): compute only missing batches")
    s.add_argument("--batch-size", type=_positive_int, default=None, help="episodes per work unit (default 10)")

    sw = sub.add_parser("sweep", help="one stress campaign per point of a TOML parameter grid, one combined table")
    sw.add_argument("--grid", type=Path, required=True, help="grid TOML file (see assets/sweeps/)")
    sw.add_argument("--out", type=Path, required=True, help="output directory")
    sw.add_argument("--episodes", type=_positive_int, default=None, help="episodes per point (overrides the file)")
    _add_backend_args(sw)
    sw.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")

    ex = sub.add_parser("export", help="convert a recording for other tools (MCAP: Foxglove, PlotJuggler)")
    ex.add_argument("file", type=Path, help="recording (.whaprec)")
    ex.add_argument("--mcap", type=Path, required=True, help="output MCAP file")

    v = sub.add_parser("validate", help="check a scenario or skin file (and the skin's layout rules)")
    v.add_argument("file", type=Path)

    pl = sub.add_parser("plot", help="PNG figures of a recording")
    pl.add_argument("file", type=Path)
    pl.add_argument("--out", type=Path, required=True)

    sk = sub.add_parser("soak", help="long headless run at a high rate (benchmark)")
    sk.add_argument("--seconds", type=_soak_seconds, default=600.0)
    sk.add_argument("--rate", type=_rate, default=1000.0, help="[Hz], 1 … 100000")
    sk.add_argument("--json", action="store_true")

    ds = sub.add_parser("design-skin", help="a sensor layout by optimisation (smallest covering radius per face)")
    ds.add_argument("--urdf", type=Path, default=None, help="robot URDF (default: the PUMA 560)")
    ds.add_argument("--link", action="append", default=[], metavar="LINK=COUNT", help="sensor budget of a link")
    ds.add_argument("--spacing", default="0.05,0.12", help="centre-to-centre MIN,MAX [m] (default 0.05,0.12)")
    ds.add_argument("--template", type=Path, default=None,
                    help="skin marking the faces to sense (default: the packaged PUMA 560 skin)")
    ds.add_argument("--seed", type=int, default=0)
    ds.add_argument("--grid", type=_positive_float, default=0.005, help="face sampling pitch [m] (0.005)")
    ds.add_argument("--report", type=Path, default=None, help="coverage report directory (default: beside --out)")
    ds.add_argument("--out", type=Path, required=True, help="the skin TOML file to write")

    cv = sub.add_parser("coverage", help="static coverage map of a sensor skin (blind spots, stop gaps)")
    cv.add_argument("--skin", type=Path, default=None, help="skin TOML file (default: the paper's 49 sensors)")
    cv.add_argument("--pose", default="home", help="named robot pose (default home)")
    cv.add_argument("--grid", type=_grid, default=0.005, help="sampling pitch on each face [m], 0.001 … 0.1 (0.005)")
    cv.add_argument("--kinds", default=None, help="comma-separated obstacle kinds (default: all)")
    cv.add_argument("--estimate", choices=("single", "fusion"), default="single",
                    help="the paper's per-sensor Eq. 9 distance, or the neighbour-fusion estimate")
    cv.add_argument("--out", type=Path, required=True, help="output directory")
    _add_backend_args(cv)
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
                           recordings=args.recordings)
    if cmd == "info":
        return _info(args)
    if cmd == "reproduce":
        if args.figure == "fig3":
            from whap_console.tools.reproduce_fig3 import run_fig3

            run_fig3(args.out)
        else:
            from whap_console.tools.reproduce_fig6 import run_fig6

            run_fig6(args.out)
        return 0
    if cmd == "bench":
        from whap_console.tools.bench import run_bench

        return run_bench(as_json=args.json, quick=args.quick)
    if cmd == "compare":
        from whap_console.tools.compare import run_compare

        strategies = args.strategies.split(",") if args.strategies else None
        if args.family == "hold":
            from whap_console.tools.compare import HOLD_POSES, run_hold

            run_hold(args.out, strategies=strategies, scenes=args.scenes.split(",") if args.scenes else None,
                     poses=tuple(args.poses.split(",")) if args.poses else HOLD_POSES)
            return 0
        run_compare(args.out, strategies=strategies, backend=args.backend,
                    workers=args.workers or (1 if args.backend == "local" else None),
                    ray_address=args.ray_address)
        return 0
    if cmd == "stress":
        from whap_console.tools.stress import run_stress

        run_stress(args.episodes, args.out, workers=args.workers, strategies=args.strategies.split(","),
                   seed=args.seed, skin=args.skin, sensor=args.sensor, calibration=args.calibration,
                   backend=args.backend, ray_address=args.ray_address, resume=args.resume,
                   batch_size=args.batch_size, estimate=args.estimate, operator=args.operator)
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
        from whap_console.tools.design_skin import parse_budgets, parse_spacing, run_design_skin

        run_design_skin(args.urdf, parse_budgets(args.link), args.out, parse_spacing(args.spacing), args.template,
                        args.seed, args.grid, args.report)
        return 0
    if cmd == "coverage":
        from whap_console.tools.coverage import run_coverage

        run_coverage(args.skin, pose=args.pose, grid=args.grid, out_dir=args.out,
                     kinds=args.kinds.split(",") if args.kinds else None, backend=args.backend,
                     workers=args.workers, ray_address=args.ray_address, estimate=args.estimate)
        return 0
    raise AssertionError(cmd)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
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
