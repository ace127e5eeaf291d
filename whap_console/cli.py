"""The ``whap-console`` command.

``whap-console`` with no sub-command starts the browser console on the built-in PUMA scene. Sub-commands run
the headless tools. A user error prints one line ``whap-console: error: …`` and exits 2, without a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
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
        except ValueError:
            v = None
        if v is None or not ok(v):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return v
    return parse


_positive_int = _number(int, lambda v: v > 0, "a positive integer")
_positive_float = _number(float, lambda v: 0 < v < float("inf"), "a positive number")
_port = _number(int, lambda v: 0 <= v <= 65535, "a port number 0-65535")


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
    p.add_argument("--rate", type=_positive_float, default=None,
                   help="control rate [Hz] (default from scenario: 100)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="whap-console", description=__doc__.splitlines()[0])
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

    s = sub.add_parser("stress", help="randomised safety campaign")
    s.add_argument("--episodes", type=_positive_int, required=True)
    s.add_argument("--workers", type=_positive_int, default=None)
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--strategies", default="whap")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--skin", type=Path, default=None, help="skin TOML file (default: the paper's 49 sensors)")
    s.add_argument("--sensor", choices=("whap", "ideal"), default="whap",
                   help="sensor model: the fringing-field model, or the ideal range sensor (an oracle)")
    s.add_argument("--calibration", choices=("on_axis", "coverage"), default="on_axis",
                   help="the paper's on-axis calibration, or the coverage-aware one (stop over each sensor's cell)")

    v = sub.add_parser("validate", help="check a scenario file")
    v.add_argument("file", type=Path)

    pl = sub.add_parser("plot", help="PNG figures of a recording")
    pl.add_argument("file", type=Path)
    pl.add_argument("--out", type=Path, required=True)

    sk = sub.add_parser("soak", help="long headless run at a high rate (benchmark)")
    sk.add_argument("--seconds", type=_positive_float, default=600.0)
    sk.add_argument("--rate", type=_positive_float, default=1000.0)
    sk.add_argument("--json", action="store_true")

    cv = sub.add_parser("coverage", help="static coverage map of a sensor skin (blind spots, stop gaps)")
    cv.add_argument("--skin", type=Path, default=None, help="skin TOML file (default: the paper's 49 sensors)")
    cv.add_argument("--pose", default="home", help="named robot pose (default home)")
    cv.add_argument("--grid", type=_positive_float, default=0.005, help="sampling pitch on each face [m] (0.005)")
    cv.add_argument("--kinds", default=None, help="comma-separated obstacle kinds (default: all)")
    cv.add_argument("--out", type=Path, required=True, help="output directory")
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
        run_compare(args.out, strategies=strategies)
        return 0
    if cmd == "stress":
        from whap_console.tools.stress import run_stress

        run_stress(args.episodes, args.out, workers=args.workers, strategies=args.strategies.split(","),
                   seed=args.seed, skin=args.skin, sensor=args.sensor, calibration=args.calibration)
        return 0
    if cmd == "validate":
        from whap_console.io.scenario import load_scenario

        sc = load_scenario(args.file)
        print(f"{args.file}: ok ({len(sc.obstacles)} obstacles, strategy {sc.config.strategy})")
        return 0
    if cmd == "plot":
        from whap_console.tools.plot_recording import plot_recording

        for f in plot_recording(args.file, args.out):
            print(f)
        return 0
    if cmd == "soak":
        from whap_console.tools.soak import run_soak

        return run_soak(args.seconds, args.rate, as_json=args.json)
    if cmd == "coverage":
        from whap_console.tools.coverage import run_coverage

        run_coverage(args.skin, pose=args.pose, grid=args.grid, out_dir=args.out,
                     kinds=args.kinds.split(",") if args.kinds else None)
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
