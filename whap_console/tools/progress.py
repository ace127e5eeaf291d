"""Progress of the headless commands: done/total, rate and ETA on stderr, one small helper for every tool.

Beyond the paper (tooling only). Usage::

    from whap_console.tools.progress import progress

    with progress(total=len(cases), desc="compare hold", unit="case") as bar:
        for case in cases:
            ...
            bar.update(1, contacts=n_contacts)     # postfix fields are shown after the count

Three modes, chosen when the bar is made:

* **quiet** — ``enabled=False``, or :func:`set_quiet` (the command line's ``--quiet``): nothing is written; the
  bar still counts (``bar.n``).
* **terminal** — stderr is a TTY: a tqdm bar redrawn in place (``done/total [elapsed<ETA, rate, postfix]``).
* **log** — stderr is not a TTY (a pipe, a CI log, a test's captured output): sparse plain lines
  ``desc: done/total (pct%) elapsed 0:12, ETA 0:30, postfix`` — one at the first item done, then at most one
  every :data:`LOG_INTERVAL_S` seconds, and the final count when it closes, so a log gets a handful of lines
  instead of thousands of carriage returns.

Nothing is written before the first item is done (the terminal bar appears after :data:`TERMINAL_DELAY_S`), and
a block left by an exception writes no final count: a command that fails on its arguments prints its one error
line and nothing else.

Only stdout carries a command's results; progress never goes there, so ``--json`` output stays parseable.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import IO

LOG_INTERVAL_S = 10.0  #: [s] at most one progress line this often when stderr is not a terminal
TERMINAL_DELAY_S = 0.5  #: [s] the terminal bar shows up this long after it is made (a quick failure: no bar)

_quiet = False


def set_quiet(quiet: bool = True) -> None:
    """Silence (or restore) every progress bar made from now on in this process (``--quiet``)."""
    global _quiet
    _quiet = bool(quiet)


def is_quiet() -> bool:
    return _quiet


def _clock(seconds: float) -> str:
    """``m:ss`` or ``h:mm:ss``."""
    s = int(round(max(0.0, seconds)))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def _postfix_text(postfix: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in postfix.items())


class Progress:
    """A progress counter over ``total`` items (see the module docstring for its three modes).

    Args:
        total: the number of items, e.g. cases or episodes (> 0; 0 is allowed and prints ``0/0``).
        desc: the label, e.g. ``"coverage [local ×2]"``.
        unit: what is counted (``"case"``, ``"ep"``…), shown in the rate.
        initial: items already done (a resumed campaign).
        enabled: False: quiet. None or True: on unless :func:`set_quiet` was called.
        file: where to write (default ``sys.stderr`` at construction).
        log_interval: [s] the log mode's least time between two lines.
    """

    def __init__(self, total: int, desc: str, unit: str = "it", initial: int = 0, enabled: bool | None = None,
                 file: IO[str] | None = None, log_interval: float = LOG_INTERVAL_S):
        self.total = int(total)
        self.desc = desc
        self.unit = unit
        self.n = int(initial)
        self._initial = self.n
        self.postfix: dict = {}
        self._file = file if file is not None else sys.stderr
        self._interval = float(log_interval)
        self._t0 = time.monotonic()
        self._last_line = -float("inf")
        self._closed = False
        self._tqdm = None
        on = (enabled is None or bool(enabled)) and not _quiet
        if not on:
            self.mode = "quiet"
        elif _isatty(self._file):
            from tqdm import tqdm

            self.mode = "terminal"
            self._tqdm = tqdm(total=self.total, initial=self.n, desc=desc, unit=unit, file=self._file,
                              mininterval=0.5, smoothing=0.05, dynamic_ncols=True, delay=TERMINAL_DELAY_S)
        else:
            self.mode = "log"

    # -- counting --------------------------------------------------------------------------------------------
    def update(self, n: int = 1, **postfix) -> None:
        """``n`` more items done; ``postfix`` fields (e.g. ``contacts=3``) replace the shown ones by name."""
        self.n += int(n)
        if postfix:
            self.postfix.update(postfix)
        if self._tqdm is not None:
            if postfix:
                self._tqdm.set_postfix(self.postfix, refresh=False)
            self._tqdm.update(int(n))
        elif self.mode == "log" and self.n < self.total and time.monotonic() - self._last_line >= self._interval:
            self._line()  # the first item's line, then sparse ones (the last item's line is close's)

    def write(self, message: str) -> None:
        """A message line (on the progress stream) that does not break the bar; silent when quiet."""
        if self._tqdm is not None:
            self._tqdm.write(message, file=self._file)
        elif self.mode == "log":
            print(message, file=self._file, flush=True)

    def close(self, failed: bool = False) -> None:
        """Finish: the terminal bar stays on screen, the log mode writes the final count (not when ``failed``)."""
        if self._closed:
            return
        self._closed = True
        if self._tqdm is not None:
            self._tqdm.close()
        elif self.mode == "log" and not failed:
            self._line(final=True)

    # -- the log mode's line ---------------------------------------------------------------------------------
    def eta_s(self) -> float | None:
        """[s] the remaining time at the mean rate so far (None before the first item)."""
        done = self.n - self._initial
        if done <= 0 or self.total <= 0:
            return None
        return (time.monotonic() - self._t0) / done * max(0, self.total - self.n)

    def line(self, final: bool = False) -> str:
        """The log mode's text: ``desc: done/total (pct%) elapsed m:ss, ETA m:ss, postfix``."""
        elapsed = time.monotonic() - self._t0
        pct = f" ({100.0 * self.n / self.total:.0f}%)" if self.total > 0 else ""
        parts = [f"{self.desc}: {self.n}/{self.total} {self.unit}{pct}"]
        if final:
            done = self.n - self._initial
            rate = f", {done / elapsed:.3g} {self.unit}/s" if elapsed > 0 and done > 0 else ""
            parts.append(f"{'done in' if self.n >= self.total else 'stopped after'} {_clock(elapsed)}{rate}")
        else:
            eta = self.eta_s()
            parts.append(f"elapsed {_clock(elapsed)}, ETA " + (_clock(eta) if eta is not None else "?"))
        if self.postfix:
            parts.append(_postfix_text(self.postfix))
        return ", ".join(parts)

    def _line(self, final: bool = False) -> None:
        self._last_line = time.monotonic()
        print(self.line(final), file=self._file, flush=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, kind, value, tb) -> None:
        self.close(failed=kind is not None)


def _isatty(f) -> bool:
    try:
        return bool(f.isatty())
    except (AttributeError, ValueError):
        return False


@contextmanager
def progress(total: int, desc: str, unit: str = "it", initial: int = 0, enabled: bool | None = None,
             file: IO[str] | None = None, log_interval: float = LOG_INTERVAL_S) -> Iterator[Progress]:
    """``with progress(total, desc) as bar: … bar.update(n, **postfix)`` — a :class:`Progress` closed at the end
    of the block (also on an exception)."""
    bar = Progress(total, desc, unit=unit, initial=initial, enabled=enabled, file=file, log_interval=log_interval)
    try:
        yield bar
    except BaseException:
        bar.close(failed=True)
        raise
    bar.close()
