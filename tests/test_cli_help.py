"""Every sub-command and option of ``whap-console`` says what it is for in one line, and every option with a fixed
set of valid values lists them all in its help — taken from the registries, so a new strategy, scene or pose
shows up without touching the command line. Walks the argparse tree in-process (no subprocess: fast lane)."""

from __future__ import annotations

import argparse

import pytest

from whap_console import cli


def _subparsers(parser: argparse.ArgumentParser):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a
    return None


def _walk(parser, path=("whap-console",)):
    """``(path, parser)`` for the top-level parser and every sub-command, recursively."""
    yield path, parser
    sub = _subparsers(parser)
    if sub is not None:
        for name, child in sub.choices.items():
            yield from _walk(child, (*path, name))


def _options(parser):
    return [a for a in parser._actions
            if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))]


def _action_text(parser, action) -> str:
    """What ``--help`` prints for ``action``: its invocation and its expanded, wrapped help."""
    formatter = parser._get_formatter()
    return formatter._format_action(action)


PARSER = cli.build_parser()
ALL = list(_walk(PARSER))


def test_the_tree_is_complete():
    names = {p[-1] for p, _ in ALL[1:]}
    assert {"console", "info", "reproduce", "bench", "compare", "stress", "sweep", "export", "validate", "plot",
            "soak", "design-skin", "coverage"} <= names


def _problems(parser) -> list[str]:
    problems = []
    for a in _options(parser):
        name = "/".join(a.option_strings) or a.dest
        if not a.help or a.help is argparse.SUPPRESS or not a.help.strip():
            problems.append(f"{name}: no help")
            continue
        if "\n" in a.help:
            problems.append(f"{name}: help is more than one line")
        names = a.choices if a.choices is not None else getattr(a, "registry", None)  # registry: see cli._Names
        if names is not None:
            text = " ".join(_action_text(parser, a).split())
            missing = [str(c) for c in names if str(c) not in text]
            if missing:
                problems.append(f"{name}: choices not shown: {missing}")
    return problems


@pytest.mark.parametrize("path, parser", ALL, ids=[" ".join(p) for p, _ in ALL])
def test_every_option_has_one_line_help_and_shows_its_choices(path, parser):
    problems = _problems(parser)
    assert not problems, f"{' '.join(path)}: " + "; ".join(problems)


def test_the_check_catches_a_missing_help_and_hidden_choices():
    p = argparse.ArgumentParser()
    p.add_argument("--bare")
    p.add_argument("--hidden", choices=["a", "bb"], metavar="X", help="a choice")
    p.add_argument("--shown", choices=["a", "bb"], help="a choice")
    assert _problems(p) == ["--bare: no help", "--hidden: choices not shown: ['bb']"]


@pytest.mark.parametrize("path, parser", ALL[1:], ids=[" ".join(p) for p, _ in ALL[1:]])
def test_every_subcommand_has_help_and_a_description(path, parser):
    sub = _subparsers(dict(ALL)[path[:-1]])
    listed = {a.dest: a.help for a in sub._choices_actions}
    assert listed.get(path[-1]), f"{path[-1]} has no one-line help in 'whap-console --help'"
    assert parser.description, f"{' '.join(path)} --help has no description"


def test_choices_come_from_the_registries():
    from whap_console.core.fusion import ESTIMATES
    from whap_console.core.robot_model import NAMED_POSES_6DOF
    from whap_console.core.strategies.registry import strategy_names
    from whap_console.sim.simulation import CALIBRATIONS
    from whap_console.tools.compare import HOLD_AXES, HOLD_FRAMES, hold_scene_names
    from whap_console.tools.coverage import KINDS
    from whap_console.tools.stress import SENSORS

    sub = _subparsers(PARSER).choices

    def choices(cmd, flag):
        a = next(a for a in sub[cmd]._actions if flag in a.option_strings)
        return [str(c) for c in (a.choices if a.choices is not None else a.registry)]

    assert choices("stress", "--strategies") == strategy_names()
    assert choices("compare", "--strategies") == strategy_names()
    assert choices("compare", "--scenes") == hold_scene_names()
    assert choices("compare", "--frames") == list(HOLD_FRAMES)
    assert choices("compare", "--axes") == list(HOLD_AXES)
    assert choices("coverage", "--pose") == list(NAMED_POSES_6DOF)
    assert choices("coverage", "--kinds") == list(KINDS)
    assert choices("stress", "--sensor") == list(SENSORS)
    assert choices("stress", "--calibration") == list(CALIBRATIONS)
    assert choices("stress", "--estimate") == list(ESTIMATES)


def test_comma_separated_names_are_parsed():
    p = cli.build_parser()
    args = p.parse_args(["compare", "--out", "x", "--strategies", "whap, none", "--family", "hold", "--axes", "vy"])
    assert args.strategies == ["whap", "none"] and args.axes == ["vy"]
    assert p.parse_args(["stress", "--episodes", "1", "--out", "x"]).strategies == ["whap"]  # the default, parsed


@pytest.mark.parametrize("argv, expect", [
    (["coverage", "--kinds", "pipe60,brick"], ["--kinds: unknown obstacle kind 'brick'", "rod", "sphere50"]),
    (["coverage", "--pose", "sitting"], ["--pose: unknown pose 'sitting'", "qz | qr"]),
    (["compare", "--strategies", "whap,bogus"], ["--strategies: unknown strategy 'bogus'", "whap_hold"]),
    (["compare", "--family", "hold", "--frames", "base"], ["--frames: unknown frame 'base'", "world | tool"]),
    (["stress", "--episodes", "1", "--sensor", "sonar"], ["--sensor: unknown sensor model 'sonar'", "ideal"]),
])
def test_an_unknown_name_is_one_line_and_exit_2_before_any_work(argv, expect, capsys, tmp_path):
    out = tmp_path / "o"
    assert cli.main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("whap-console: error: "), err
    for e in expect:
        assert e in err[0], (e, err[0])
    assert not out.exists()


def test_building_the_parser_imports_no_registry():
    """``whap-console --help`` and argument errors stay quick: the registries load only when a value is checked
    or the help is printed."""
    import subprocess
    import sys

    code = ("import sys; from whap_console import cli; cli.build_parser(); "
            "heavy = [m for m in ('pinocchio', 'whap_console.core.strategies.registry', 'whap_console.tools.compare')"
            " if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_python_dash_m_whap_console_is_the_command():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "whap_console", "console", "--real-time-factor", "99"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--real-time-factor" in r.stderr and "Traceback" not in r.stderr, r.stderr
