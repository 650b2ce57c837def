"""Disk policy of a long recording: segments, a size limit and a free-space reserve.

A service that records for days must not fill its disk. Writers (``pipeline.sinks``) hand every file they
complete to one ``DiskBudget``: closed video and Rerun segments, per-set stills. The budget keeps those
files oldest first and deletes the oldest

- when their total, with the files still being written, exceeds ``max_bytes`` (``uw360 run --keep-gb``);
- when the file system's free space falls below ``min_free_bytes`` (``--min-free-gb``).

Files being written are never deleted, nor are the files a writer completes as it closes (the end of a
run deletes nothing; the limits apply again once more is written). When nothing is left to delete and space is still short, writing
pauses: ``may_write()`` answers False (writers skip, and count, what they would have written) until the
reserve is back; the stitching and the live viewer go on. Every deletion and pause is reported once
through ``report(level, kind, text)`` (the runtime's reporter) and counted in ``summary()``.

Checks touch the disk at most every ``check_every_s`` seconds (one statvfs and a stat of the open files).
"""

from __future__ import annotations

import collections
import logging
import shutil
import threading
import time
from pathlib import Path

DEFAULT_MIN_FREE_BYTES = 1_000_000_000
CHECK_EVERY_S = 1.0

log = logging.getLogger("uw360.live")


def segment_path(path, seq: int) -> Path:
    """The name of segment ``seq`` of an output ``path``: panorama.mp4 -> panorama-0000.mp4."""
    path = Path(path)
    return path.with_name(f"{path.stem}-{seq:04d}{path.suffix}")


def segment_pattern(path) -> Path:
    """The glob pattern of the segments of ``path``: panorama.mp4 -> panorama-*.mp4."""
    path = Path(path)
    return path.with_name(f"{path.stem}-*{path.suffix}")


def disk_of(folder):
    """The disk (file system, ``st_dev``) that ``folder`` lies on, or None when it cannot be read."""
    try:
        return Path(folder).stat().st_dev
    except OSError:
        return None


def one_folder_per_disk(folders) -> list:
    """The first folder of ``folders`` on each readable disk, in their order."""
    out: dict = {}
    for folder in folders:
        disk = disk_of(folder)
        if disk is not None:
            out.setdefault(disk, Path(folder))
    return list(out.values())


def _free_bytes(folder: Path) -> int:
    return shutil.disk_usage(folder).free


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


class DiskBudget:
    """Keeps the completed outputs of a run within ``max_bytes`` (None: no limit) and every disk they are
    written to above ``min_free_bytes`` free (0: no reserve); a disk short of its reserve gives up the
    oldest completed files that lie on it. ``free_bytes(folder)`` and ``clock`` can be replaced (tests).
    Thread-safe."""

    def __init__(self, max_bytes: int | None = None, min_free_bytes: int = DEFAULT_MIN_FREE_BYTES,
                 check_every_s: float = CHECK_EVERY_S, report=None, free_bytes=_free_bytes, clock=time.monotonic):
        if max_bytes is not None and not max_bytes > 0:
            raise ValueError("max_bytes must be positive (None for no limit)")
        if not min_free_bytes >= 0:
            raise ValueError("min_free_bytes must be >= 0")
        self.max_bytes = None if max_bytes is None else int(max_bytes)
        self.min_free_bytes = int(min_free_bytes)
        self.check_every_s = float(check_every_s)
        self.report = report
        self._free_bytes = free_bytes
        self._clock = clock
        self._lock = threading.RLock()
        self._done: collections.deque = collections.deque()  # [path, bytes, disk], oldest first
        self._done_bytes = 0
        self._open: dict = {}   # path -> disk
        self._disks: dict = {}  # disk (st_dev) -> a folder on it
        self._last_check = -float("inf")
        self.paused = False
        self.deleted_files = 0
        self.deleted_bytes = 0
        self.skipped_writes = 0
        self.pauses = 0

    # ------------------------------------------------------------------------------ writers' side
    def opened(self, path) -> None:
        """A file being written (counted in the total, never deleted)."""
        path = Path(path)
        with self._lock:
            self._open[path] = self._disk(path)

    def completed(self, path, enforce: bool = True) -> None:
        """A file that is complete: from now on it may be deleted, oldest first. ``enforce`` applies the
        limits at once; writers that are closing pass False, so that the end of a run deletes nothing
        (its last files are kept even on a short disk; the limits apply again when it writes more)."""
        path = Path(path)
        with self._lock:
            disk = self._open.pop(path, None)
            if disk is None:
                disk = self._disk(path)
            size = _size(path)
            self._done.append((path, size, disk))
            self._done_bytes += size
        if enforce:
            self.check(force=True)

    def may_write(self) -> bool:
        """Whether writers should write now (False while a disk is short of its reserve and nothing is left
        to delete). A writer that skips because of it calls ``skipped()``."""
        self.check()
        return not self.paused

    def skipped(self, n: int = 1) -> None:
        with self._lock:
            self.skipped_writes += n

    # ------------------------------------------------------------------------------ policy
    def _disk(self, path: Path):
        folder = path.parent
        disk = disk_of(folder)
        if disk not in self._disks:
            self._disks[disk] = folder
            self._last_check = -float("inf")  # a disk not seen before is checked at the next write
        return disk

    def total_bytes(self) -> int:
        """Completed files kept plus the files being written."""
        with self._lock:
            return self._done_bytes + sum(_size(p) for p in self._open)

    def check(self, force: bool = False) -> None:
        """Delete the oldest completed files while over the limit or while a disk is short of the reserve;
        pause or resume writing. At most every ``check_every_s`` seconds unless ``force``."""
        with self._lock:
            now = self._clock()
            if not force and now - self._last_check < self.check_every_s:
                return
            self._last_check = now
            if self.max_bytes is not None:
                total = self.total_bytes()
                while total > self.max_bytes and self._done:
                    total -= self._delete(0, f"the recording is over its limit of {self.max_bytes / 1e9:.3g} GB")
            short = []
            if self.min_free_bytes > 0:
                for disk, folder in self._disks.items():
                    free = self._free(folder)
                    while free < self.min_free_bytes:
                        i = next((k for k, entry in enumerate(self._done) if entry[2] == disk), None)
                        if i is None:
                            break
                        self._delete(i, f"less than {self.min_free_bytes / 1e9:.3g} GB free on the disk of {folder}")
                        free = self._free(folder)
                    if free < self.min_free_bytes:
                        short.append((folder, free))
            if short and not self.paused:
                self.paused = True
                self.pauses += 1
                folder, free = short[0]
                self._say(logging.ERROR, ("disk", "pause"),
                          f"{folder}: only {free / 1e9:.3g} GB free on the disk and no completed output of this run "
                          f"left to delete there: file outputs paused (stitching and the viewer go on) until "
                          f"{self.min_free_bytes / 1e9:.3g} GB are free")
            elif not short and self.paused:
                self.paused = False
                self._say(logging.WARNING, ("disk", "resume"),
                          f"the disk has {self.min_free_bytes / 1e9:.3g} GB free again: file outputs resumed "
                          f"({self.skipped_writes} writes skipped so far)")

    def _free(self, folder: Path) -> int:
        try:
            return int(self._free_bytes(folder))
        except OSError:
            return self.min_free_bytes  # unknown: do not pause on a failed query

    def _delete(self, i: int, why: str) -> int:
        """Delete the i-th oldest completed file; returns its size."""
        path, size, _ = self._done[i]
        del self._done[i]
        self._done_bytes -= size
        try:
            path.unlink()
        except FileNotFoundError:
            return size
        except OSError as exc:
            self._say(logging.ERROR, ("disk", "unlink"), f"{path}: could not delete ({exc})")
            return size
        self.deleted_files += 1
        self.deleted_bytes += size
        self._say(logging.WARNING, ("disk", "delete"), f"{why}: deleted the oldest output, {path}")
        return size

    def _say(self, level: int, kind, text: str) -> None:
        if self.report is not None:
            self.report(level, kind, text)
        else:
            log.log(level, text)

    def summary(self) -> dict:
        with self._lock:
            return {"kept_files": len(self._done), "kept_bytes": self._done_bytes, "deleted_files": self.deleted_files,
                    "deleted_bytes": self.deleted_bytes, "skipped_writes": self.skipped_writes,
                    "pauses": self.pauses, "paused": self.paused, "max_bytes": self.max_bytes,
                    "min_free_bytes": self.min_free_bytes}


class Segments:
    """When a writer starts its next segment: every ``segment_s`` seconds of ``clock`` (None: never)."""

    def __init__(self, segment_s: float | None = None, clock=time.monotonic):
        if segment_s is not None and not segment_s > 0:
            raise ValueError("segment_s must be positive (None for one file)")
        self.segment_s = segment_s
        self._clock = clock
        self.seq = -1
        self._start = None

    @property
    def enabled(self) -> bool:
        return self.segment_s is not None

    def due(self) -> bool:
        """True when no segment is open yet or the open one is ``segment_s`` old."""
        return self._start is None or (self.segment_s is not None and self._clock() - self._start >= self.segment_s)

    def start(self) -> int:
        """Start the next segment; returns its number (0, 1, ...)."""
        self.seq += 1
        self._start = self._clock()
        return self.seq

    def path(self, base) -> Path:
        """The current segment's file: ``base`` itself when not segmenting, else base-NNNN.ext."""
        return segment_path(base, self.seq) if self.enabled else Path(base)


__all__ = ["DEFAULT_MIN_FREE_BYTES", "DiskBudget", "Segments", "disk_of", "segment_path", "segment_pattern"]
