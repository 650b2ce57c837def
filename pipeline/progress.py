"""The progress bar of every long command (detection, calibration, synthesis, reconstruction): one line
on stderr, no dependency.

On a terminal it redraws one line in place; elsewhere (logs, CI) it prints a line at each tenth of the
work, when ``LOG_INTERVAL_S`` seconds have passed since its last line, and at the end, so logs stay short.
"""

from __future__ import annotations

import sys
import threading
import time

LOG_INTERVAL_S = 5.0
BAR_WIDTH = 24
LINE_WIDTH = 110


class Progress:
    """``Progress(total, label)``; ``step(note)`` after each unit of work (thread-safe), ``close()`` at the
    end (a no-op when the last step already drew the finished bar). Disabled bars print nothing."""

    def __init__(self, total: int, label: str, enabled: bool = True, stream=None):
        self.total = max(int(total), 1)
        self.label = label
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.done = 0
        self._lock = threading.Lock()
        self._start = time.perf_counter()
        self._last = self._start
        self._finished = False
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def step(self, note: str = "", n: int = 1) -> None:
        with self._lock:
            before = self.done
            self.done = min(self.done + n, self.total)
            if not self.enabled:
                return
            now = time.perf_counter()
            final = self.done == self.total
            tenth = int(10 * self.done / self.total) > int(10 * before / self.total)
            if self._tty or final or tenth or now - self._last >= LOG_INTERVAL_S:
                self._draw(note, now, final)

    def _draw(self, note: str, now: float, final: bool) -> None:
        self._last = now
        elapsed = now - self._start
        eta = elapsed / self.done * (self.total - self.done) if self.done else 0.0
        filled = int(round(BAR_WIDTH * self.done / self.total))
        line = (f"{self.label} [{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {self.done}/{self.total} "
                f"{elapsed:6.1f} s, {eta:6.1f} s left {note}").rstrip()
        if self._tty:
            self.stream.write("\r" + line.ljust(LINE_WIDTH)[:LINE_WIDTH] + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
        self._finished = final

    def close(self, note: str = "done") -> None:
        with self._lock:
            if self.enabled and not self._finished:
                self._draw(note, time.perf_counter(), True)


def message(text: str, enabled: bool = True) -> None:
    """One status line on stderr."""
    if enabled:
        sys.stderr.write(text + "\n")
        sys.stderr.flush()
