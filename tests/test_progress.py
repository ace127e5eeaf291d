"""Progress on the long commands: done/total and an ETA on stderr, through one helper (tools/progress.py) — sparse
plain lines when stderr is not a terminal, a tqdm bar when it is, nothing with ``--quiet``; stdout keeps only the
results. Every command that runs more than a few seconds reports its count (``done/total``)."""

from __future__ import annotations

import io
import re

import pytest

from whap_console import cli
from whap_console.tools import progress as pmod
from whap_console.tools.progress import Progress, progress


@pytest.fixture(autouse=True)
def _loud():
    pmod.set_quiet(False)
    yield
    pmod.set_quiet(False)


class _Clock:
    """A fake ``time.monotonic`` for the helper: the test decides when time passes."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


@pytest.fixture
def clock(monkeypatch):
    c = _Clock()
    monkeypatch.setattr(pmod.time, "monotonic", c)
    return c


def test_log_mode_is_sparse_with_count_eta_and_postfix(clock):
    out = io.StringIO()  # not a TTY
    with progress(100, "campaign", unit="ep", file=out, log_interval=10.0) as bar:
        assert bar.mode == "log" and out.getvalue() == ""  # nothing before the first item
        clock.t += 2.0
        bar.update(1, contacts=0)
        for _ in range(49):  # 49 more within the interval: no line
            clock.t += 0.1
            bar.update(1)
        clock.t += 5.2  # 10.1 s since the first line
        bar.update(25, contacts=3)
        clock.t += 1.0
        bar.update(25)  # the last item: its line is the final one
    lines = out.getvalue().splitlines()
    assert lines == [
        "campaign:   1% 1/100 [00:02<03:18,  2.00s/ep, contacts=0]",
        "campaign:  75% 75/100 [00:12<00:04,  6.20ep/s, contacts=3]",
        "campaign: 100% 100/100 [00:13<00:00,  7.63ep/s, contacts=3]",
    ]


def test_an_error_inside_the_block_writes_no_final_count(clock):
    out = io.StringIO()
    with pytest.raises(ValueError), progress(3, "design-skin", file=out):
        raise ValueError("bad --link")
    assert out.getvalue() == ""


def test_resumed_count_and_a_stopped_campaign(clock):
    out = io.StringIO()
    bar = Progress(10, "stress", unit="ep", initial=4, file=out)
    clock.t += 3.0
    bar.update(2)
    bar.close()
    assert out.getvalue().splitlines() == ["stress:  60% 6/10 [00:03<00:06,  1.50s/ep]"] * 2  # the last: closed


def test_quiet_writes_nothing_but_still_counts():
    out = io.StringIO()
    pmod.set_quiet(True)
    with progress(5, "bench", file=out) as bar:
        bar.update(5)
        bar.write("a message")
    assert bar.mode == "quiet" and bar.n == 5 and out.getvalue() == ""
    with progress(5, "bench", file=out, enabled=True) as bar:  # --quiet wins over a caller's default
        bar.update(1)
    assert out.getvalue() == ""


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_a_terminal_gets_a_tqdm_bar_with_count_rate_and_eta(monkeypatch):
    monkeypatch.setattr(pmod, "TERMINAL_DELAY_S", 0.0)
    out = _Tty()
    with progress(4, "compare hold", unit="case", file=out) as bar:
        assert bar.mode == "terminal"
        for _ in range(4):
            bar.update(1, contacts=1)
    text = out.getvalue()
    assert "compare hold" in text and "4/4" in text and "case/s" in text and "contacts=1" in text


def test_a_terminal_bar_that_fails_at_once_shows_nothing():
    out = _Tty()  # the display delay (TERMINAL_DELAY_S) has not passed: a quick error is its one line alone
    with pytest.raises(ValueError), progress(4, "design-skin", file=out):
        raise ValueError("bad --link")
    assert out.getvalue() == ""


def test_lines_printed_beside_a_terminal_bar_go_above_it_whole(monkeypatch):
    import sys

    monkeypatch.setattr(pmod, "TERMINAL_DELAY_S", 0.0)
    screen, stdout = _Tty(), _Tty()
    monkeypatch.setattr(sys, "stdout", stdout)
    with progress(2, "fig6", unit="speed", file=screen) as bar:
        assert sys.stdout is not stdout  # print goes through tqdm's external write mode while the bar is up
        bar.update(1)
        print("[2/3] approaching the pipe", end="")
        print(" ...")
        bar.update(1)
    assert sys.stdout is stdout
    assert stdout.getvalue() == "[2/3] approaching the pipe ...\n"  # one whole line, not glued to the bar
    assert "2/2" in screen.getvalue()


# --- the commands -------------------------------------------------------------------------------------
COUNT = re.compile(r" (\d+)/(\d+) \[\d\d:\d\d<\d\d:\d\d, +[\d.]+(?:\S+/s|s/\S+)")


def _final_count(err: str, desc: str) -> tuple[int, int]:
    """The ``done/total`` of the last progress line of ``desc`` (with its elapsed<remaining and rate)."""
    lines = [ln for ln in err.splitlines() if ln.startswith(desc)]
    assert lines, f"no progress line '{desc}: …' in stderr:\n{err}"
    m = COUNT.search(lines[-1])
    assert m, lines[-1]
    return int(m.group(1)), int(m.group(2))


def _run(capsys, argv) -> tuple[str, str]:
    assert cli.main(argv) == 0
    cap = capsys.readouterr()
    return cap.out, cap.err


def test_reproduce_fig3_reports_its_steps_and_quiet_silences_it(capsys, tmp_path):
    out, err = _run(capsys, ["reproduce", "fig3", "--out", str(tmp_path / "a")])
    assert _final_count(err, "fig3:") == (3, 3)
    assert "fig3:" in out and "3/3" not in out  # results on stdout, progress on stderr only
    out, err = _run(capsys, ["reproduce", "fig3", "--out", str(tmp_path / "b"), "--quiet"])
    assert err == "" and "knee" in out


@pytest.mark.slow  # ~15 s: three simulated approaches
def test_reproduce_fig6_reports_each_speed(capsys, tmp_path):
    _, err = _run(capsys, ["reproduce", "fig6", "--out", str(tmp_path)])
    assert _final_count(err, "fig6:") == (3, 3)


@pytest.mark.slow  # the bench itself is slow in test_bench.py
def test_bench_reports_each_case(capsys):
    out, err = _run(capsys, ["bench", "--quick", "--json"])
    from whap_console.tools.bench import CASES

    assert _final_count(err, "bench:") == (len(CASES), len(CASES))
    assert out.lstrip().startswith("{")  # --json stays parseable: the bar is on stderr


@pytest.mark.slow
def test_compare_reports_each_run(capsys, tmp_path):
    _, err = _run(capsys, ["compare", "--strategies", "whap", "--out", str(tmp_path)])
    done, total = _final_count(err, "compare [local ×1]:")
    assert done == total > 1


@pytest.mark.slow  # two 20 s holds
def test_compare_hold_reports_each_case_and_the_contacts(capsys, tmp_path):
    _, err = _run(capsys, ["compare", "--family", "hold", "--scenes", "default", "--poses", "home", "--frames",
                           "world", "--axes", "vy", "--out", str(tmp_path)])
    assert _final_count(err, "compare hold:") == (2, 2)
    assert "contacts=" in err


@pytest.mark.slow
def test_coverage_reports_each_face_and_kind(capsys, tmp_path):
    _, err = _run(capsys, ["coverage", "--grid", "0.05", "--kinds", "pipe60,rod", "--workers", "1",
                           "--out", str(tmp_path)])
    done, total = _final_count(err, "coverage [local ×1]:")
    assert done == total and total % 2 == 0 and total >= 4  # faces × 2 kinds


@pytest.mark.slow
def test_stress_and_sweep_report_their_episodes(capsys, tmp_path):
    _, err = _run(capsys, ["stress", "--episodes", "2", "--workers", "1", "--out", str(tmp_path / "s")])
    assert _final_count(err, "stress [local ×1]:") == (2, 2)
    grid = tmp_path / "grid.toml"
    grid.write_text('[campaign]\nepisodes = 2\nseed = 0\nbatch_size = 1\n[fixed]\nstrategy = "whap"\n'
                    "[grid]\nd_min = [0.02, 0.03]\n")
    _, err = _run(capsys, ["sweep", "--grid", str(grid), "--workers", "1", "--out", str(tmp_path / "w")])
    assert _final_count(err, "sweep [local ×1]:") == (4, 4)


@pytest.mark.slow
def test_design_skin_reports_each_link_and_the_map(capsys, tmp_path):
    _, err = _run(capsys, ["design-skin", "--link", "link3=6", "--link", "link2=6", "--grid", "0.02",
                           "--out", str(tmp_path / "skin.toml")])
    assert _final_count(err, "design-skin:") == (3, 3)
