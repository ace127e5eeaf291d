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
  ``desc:  75% 75/100 [00:12<00:04,  6.20ep/s, contacts=3]`` (tqdm's meter without the bar: done/total
  [elapsed<remaining, rate, postfix]) — one at the first item done, then at most one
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
#: the log mode's line: ``desc:  75% 75/100 [00:12<00:04,  6.20ep/s, contacts=3]`` (elapsed<remaining, rate)
LOG_FORMAT = "{desc}: {percentage:3.0f}% {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}{postfix}]"
TERMINAL_DELAY_S = 0.5  #: [s] the terminal bar shows up this long after it is made (a quick failure: no bar)

_quiet = False


def set_quiet(quiet: bool = True) -> None:
    """Silence (or restore) every progress bar made from now on in this process (``--quiet``)."""
    global _quiet
    _quiet = bool(quiet)


def is_quiet() -> bool:
    return _quiet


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
        self.status = ""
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
            self._stdout = None
            if _isatty(sys.stdout) and not isinstance(sys.stdout, _AboveTheBar):
                self._stdout, sys.stdout = sys.stdout, _AboveTheBar(sys.stdout, self._file)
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

    def set_status(self, text: str) -> None:
        """A free-text status shown after the rate in place of the ``key=value`` fields (e.g. a campaign's
        "contacts on sensed faces: whap 1, none 2"); the next line or bar refresh shows it."""
        self.status = str(text)
        if self._tqdm is not None:
            self._tqdm.set_postfix_str(self.status, refresh=False)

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
            if self._stdout is not None:
                if isinstance(sys.stdout, _AboveTheBar):
                    sys.stdout.release()
                sys.stdout, self._stdout = self._stdout, None
        elif self.mode == "log" and not failed:
            self._line()

    # -- the log mode's line ---------------------------------------------------------------------------------
    def line(self) -> str:
        """The log mode's text, tqdm's meter without the bar (:data:`LOG_FORMAT`): the same count, elapsed time,
        remaining time (at the mean rate so far) and rate as the terminal bar."""
        from tqdm import tqdm

        return tqdm.format_meter(self.n, self.total, time.monotonic() - self._t0, prefix=self.desc, unit=self.unit,
                                 initial=self._initial, postfix=self.status or _postfix_text(self.postfix) or None,
                                 bar_format=LOG_FORMAT)

    def _line(self) -> None:
        self._last_line = time.monotonic()
        print(self.line(), file=self._file, flush=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, kind, value, tb) -> None:
        self.close(failed=kind is not None)


class _AboveTheBar:
    """``sys.stdout`` while a terminal bar is shown on ``bar_file`` (the same terminal): each line the command
    prints is written in tqdm's ``external_write_mode``, which lifts the bar, lets the line through and redraws
    the bar under it, instead of appending the line to the bar's."""

    def __init__(self, file, bar_file):
        self.file, self.bar_file, self._partial = file, bar_file, ""

    def write(self, text: str) -> int:
        """Whole lines go out at once (``print`` writes the text and its newline separately)."""
        self._partial += text
        if "\n" in self._partial:
            from tqdm import tqdm

            lines, _, self._partial = self._partial.rpartition("\n")
            with tqdm.external_write_mode(file=self.bar_file):
                self.file.write(lines + "\n")
                self.file.flush()
        return len(text)

    def release(self):
        """The wrapped stdout back, with any unfinished line written to it."""
        if self._partial:
            self.file.write(self._partial)
            self._partial = ""
        return self.file

    def flush(self) -> None:
        self.file.flush()

    def isatty(self) -> bool:
        return True

    def __getattr__(self, name):
        return getattr(self.file, name)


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
