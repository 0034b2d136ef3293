"""The progress bar of a running campaign: runs done, failed, unstable, rate and ETA (on stderr).

On a terminal the line is redrawn in place at most :data:`REDRAW_S` apart; in a log (not a terminal) a new line
is written at most every :data:`LOG_EVERY_S` seconds and at the end, so a ``nohup`` log stays readable.
:func:`progress_line` is the pure formatter.
"""
from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

__all__ = ["progress_line", "ProgressBar", "clock_text"]

BAR_WIDTH = 24
REDRAW_S = 0.2
LOG_EVERY_S = 1.0


def clock_text(seconds: float) -> str:
    """``h:mm:ss`` (or ``m:ss`` under an hour)."""
    s = int(round(max(seconds, 0.0)))
    h, rest = divmod(s, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"


def progress_line(done: int, total: int, failed: int, unstable: int, elapsed_s: float) -> str:
    """``[#####-----] 37/120 runs, 2 failed, 5 unstable, 1.9 runs/s, elapsed 0:19, ETA 0:43``."""
    filled = BAR_WIDTH * done // total if total else BAR_WIDTH
    rate = done / elapsed_s if elapsed_s > 0 else 0.0
    eta = clock_text((total - done) / rate) if rate > 0 else "?"
    return (f"[{'#' * filled}{'-' * (BAR_WIDTH - filled)}] {done}/{total} runs, {failed} failed, {unstable} unstable, "
            f"{rate:.2f} runs/s, elapsed {clock_text(elapsed_s)}, ETA {eta}")


class ProgressBar:
    """Counts the rows handed to :meth:`update` and shows :func:`progress_line` for them."""

    def __init__(self, total: int, stream: TextIO | None = None, clock: Callable[[], float] = time.monotonic):
        self.total, self.stream, self.clock = total, stream or sys.stderr, clock
        self.done = self.failed = self.unstable = 0
        self.start = clock()
        self._last, self._shown = -float("inf"), -1
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def update(self, row: dict) -> None:
        self.done += 1
        self.failed += row.get("status") == "failed"
        self.unstable += bool(row.get("unstable"))
        self._show(final=self.done >= self.total)

    def finish(self) -> None:
        if self._shown != self.done:
            self._show(final=True)
        if self._tty:
            self.stream.write("\n")
            self.stream.flush()

    def _show(self, final: bool) -> None:
        now = self.clock()
        if not final and now - self._last < (REDRAW_S if self._tty else LOG_EVERY_S):
            return
        self._last, self._shown = now, self.done
        line = progress_line(self.done, self.total, self.failed, self.unstable, now - self.start)
        self.stream.write(f"\r{line}\033[K" if self._tty else line + "\n")
        self.stream.flush()
