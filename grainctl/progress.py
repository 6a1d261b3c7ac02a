"""The one progress bar of the commands (collect, evaluate, train), on stderr.

On a terminal the line is rewritten in place (at most every ``tty_every_s``); off a
terminal (a log file, a pipe) a plain line is written every ``every_s``, or never when
``every_s`` is None. A command builds its own text and calls :meth:`ProgressBar.show`.
"""

from __future__ import annotations

import math
import sys
import time
from typing import IO


def hms(seconds: float) -> str:
    """``1h05m`` or ``4m07s``."""
    s = max(0, round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def bar(done: int, total: int, width: int) -> str:
    """``[####....]``: ``done`` of ``total`` in ``width`` characters."""
    frac = min(done / total, 1.0) if total else 1.0
    fill = round(frac * width)
    return "[" + "#" * fill + "." * (width - fill) + "]"


class ProgressBar:
    """One line on ``stream`` (default stderr), see the module docstring."""

    def __init__(
        self,
        *,
        stream: IO[str] | None = None,
        tty: bool | None = None,
        every_s: float | None = 10.0,
        tty_every_s: float = 0.2,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.every_s = every_s
        self.tty_every_s = tty_every_s
        self._last = -math.inf
        self._shown = False  # a line is on the terminal, not ended yet
        self._line = ""
        self._pending = False  # the last line given is not shown yet

    def show(self, line: str, *, force: bool = False) -> None:
        """Show ``line`` now unless the last one is more recent than the bar's rate."""
        self._line, self._pending = line, True
        now = time.monotonic()
        every = self.tty_every_s if self.tty else self.every_s
        if every is None or (not force and now - self._last < every):
            return
        self._pending = False
        if self.tty:
            self.stream.write("\r" + line + "\x1b[K")
            self._shown = True
        else:
            self.stream.write(line + "\n")
        self._last = now
        self.stream.flush()

    def print(self, text: str) -> None:
        """A line that stays (an epoch's result, say), above the bar on a terminal."""
        self.stream.write(("\r" if self._shown else "") + text + ("\x1b[K" if self.tty else ""))
        self.stream.write("\n")
        self._shown = False
        self.stream.flush()

    def close(self) -> None:
        """Show the last line given if it is not shown yet, and end it."""
        if self._pending:
            self.show(self._line, force=True)
        if self.tty and self._shown:
            self.stream.write("\n")
            self.stream.flush()
            self._shown = False
