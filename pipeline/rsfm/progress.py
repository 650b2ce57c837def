"""A one-line progress bar on stderr: redrawn in place on a terminal, one line per step otherwise."""

from __future__ import annotations

import sys
import time

BAR_WIDTH = 24


class Progress:
    """``step(what)`` after each of ``total`` units of work; disabled bars print nothing."""

    def __init__(self, total: int, label: str, enabled: bool = True, stream=None):
        self.total = max(int(total), 1)
        self.label = label
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.done = 0
        self.start = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def step(self, what: str = "") -> None:
        self.done = min(self.done + 1, self.total)
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        eta = elapsed / self.done * (self.total - self.done)
        filled = int(round(BAR_WIDTH * self.done / self.total))
        line = (f"{self.label} [{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {self.done}/{self.total} "
                f"{elapsed:6.1f} s, {eta:6.1f} s left {what}")
        if self.tty:
            self.stream.write("\r" + line.ljust(110)[:110])
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(line.rstrip() + "\n")
        self.stream.flush()
