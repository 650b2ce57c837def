"""A small progress bar on stderr for long calibration steps (no dependency).

On a terminal it redraws one line; elsewhere (logs, CI) it prints a line at most every
``LOG_INTERVAL_S`` seconds and at the end, so logs stay short.
"""

from __future__ import annotations

import sys
import threading
import time

LOG_INTERVAL_S = 5.0
BAR_WIDTH = 28


class Progress:
    """``Progress(total, label)``; call ``step(note)`` per item (thread-safe) and ``close()`` at the end."""

    def __init__(self, total: int, label: str, enabled: bool = True, stream=None):
        self.total = max(0, int(total))
        self.label = label
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.done = 0
        self._lock = threading.Lock()
        self._last = 0.0
        self._start = time.perf_counter()
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def step(self, note: str = "", n: int = 1) -> None:
        with self._lock:
            self.done += n
            if self.enabled:
                self._draw(note)

    def _draw(self, note: str, final: bool = False) -> None:
        now = time.perf_counter()
        if not self._tty and not final and now - self._last < LOG_INTERVAL_S:
            return
        self._last = now
        frac = self.done / self.total if self.total else 1.0
        filled = int(round(BAR_WIDTH * min(1.0, frac)))
        bar = "#" * filled + "-" * (BAR_WIDTH - filled)
        text = f"{self.label}: [{bar}] {self.done}/{self.total} {now - self._start:5.1f}s {note}"
        if self._tty:
            self.stream.write("\r" + text[:120].ljust(120))
            if final:
                self.stream.write("\n")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self, note: str = "done") -> None:
        if self.enabled:
            with self._lock:
                self._draw(note, final=True)


def message(text: str, enabled: bool = True) -> None:
    """One status line on stderr."""
    if enabled:
        sys.stderr.write(text + "\n")
        sys.stderr.flush()
