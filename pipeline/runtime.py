"""The live frame pipeline: sources -> synchroniser -> stitcher -> sinks, in threads, for days.

Threads and queues::

    reader threads (one per stream: read + decode)  --\\
                                                       >-- Synchroniser --> set queue --> stitch loop
    sync timer (resolves sets a camera never sent)  --/                    (bounded)     (the run() thread)
                                                                                               |
                                             sinks (Rerun, files) <-- sink thread <-- result queue (bounded)

- Live sources (network streams, a paced synthetic source): both queues keep only the newest items and
  count what they drop, so latency cannot grow when the stitcher or a sink falls behind. Sources read on
  demand (files, an unpaced synthetic source) block instead, so every frame is stitched.
- A live stream that stops or fails is closed and reopened with exponential back-off (``reconnect_*``),
  in its own thread, while the rest of the pipeline keeps running.
- ``stop()`` (Ctrl-C, SIGTERM, ``max_frames``) ends the readers, finishes the frame being stitched,
  hands every finished result to the sinks and closes them (files are completed, not cut).

Accounting (``Counters``), exact at any time once the pipeline has stopped:
    sets_received = stitched + failed + dropped_incomplete + dropped_queue + dropped_at_stop
    frames_good[c] = (sets of camera c's frames) + frames late or duplicate (per camera, in the totals)
Frames a live stream hands over in the burst right after connecting are old; they are counted
(frames_stale) and not stitched.
Every set gets a capture-to-panorama latency: from the earliest capture time of its frames (see
``pipeline.sources``) to the panorama being on the host, with the time of each stage (decode, sync, queue,
upload, stitch, download) and of the sinks.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import os
import shutil
import threading
import time

import numpy as np

from .errors import Uw360Error
from .sources import FrameSet, Synchroniser
from .storage import one_folder_per_disk

log = logging.getLogger("uw360.live")

# Defaults, chosen for a topside PC stitching four camera streams.
DEFAULT_QUEUE_SIZE = 2           # synchronised sets waiting for the stitcher (live: older ones dropped)
DEFAULT_RESULT_QUEUE_SIZE = 8    # panoramas waiting for the sinks (live: older ones dropped)
DEFAULT_SYNC_TOLERANCE_S = 0.020  # timed keys: frames of one set arrive within this (hardware-triggered cameras)
DEFAULT_SYNC_TIMEOUT_S = 1.0     # a set still lacking a camera this long after its first frame is given up
DEFAULT_RECONNECT_INITIAL_S = 0.5
DEFAULT_RECONNECT_MAX_S = 10.0
DEFAULT_STATUS_INTERVAL_S = 5.0
STATS_WINDOW = 2048              # latency and stage-time percentiles are over the last this many sets
FPS_WINDOW_S = 2.0               # the frame rate is counted over the last this many seconds
FPS_WINDOW_MAX_SETS = 4096
MONITOR_INTERVAL_S = 1.0         # host and GPU health are sampled this often
MAX_CONSECUTIVE_FAILURES = 50    # the stitcher failing this many sets in a row stops the pipeline
MAX_CONSECUTIVE_SINK_ERRORS = 20  # a sink failing this often in a row is switched off (the rest go on)
REPORT_REPEAT_S = 30.0           # a repeated problem is logged once, then summarised at most this often
STAGES = ("decode", "sync", "queue", "upload", "stitch", "download", "sink", "latency")

_END = object()  # queue sentinel: no more items


# ------------------------------------------------------------------------------------------- queues


class BoundedQueue:
    """A bounded FIFO whose full behaviour is a choice: drop the oldest item (live) or wait (on demand).

    ``put`` returns the number of items it dropped (0 or 1); ``put(..., keep=True)`` items (status,
    events, the end marker) are never dropped and do not count towards the bound. ``close`` wakes every
    waiter; a put after close is refused (returns -1) and a get drains what is left.
    """

    def __init__(self, maxsize: int, drop_oldest: bool):
        if maxsize < 1:
            raise Uw360Error(f"queue size must be at least 1, got {maxsize}")
        self.maxsize = int(maxsize)
        self.drop_oldest = drop_oldest
        self._items = collections.deque()
        self._droppable = 0
        self._cond = threading.Condition()
        self._closed = False
        self.high_water = 0

    def put(self, item, keep: bool = False, on_drop=None) -> int:
        with self._cond:
            if self._closed:
                return -1
            dropped = 0
            if not keep:
                while self._droppable >= self.maxsize:
                    if self.drop_oldest:
                        for i, (k, old) in enumerate(self._items):
                            if not k:
                                del self._items[i]
                                self._droppable -= 1
                                dropped += 1
                                if on_drop is not None:
                                    on_drop(old)
                                break
                    else:
                        self._cond.wait(0.1)
                        if self._closed:
                            return -1
                self._droppable += 1
                self.high_water = max(self.high_water, self._droppable)
            self._items.append((keep, item))
            self._cond.notify_all()
            return dropped

    def get(self, timeout: float | None = None):
        """The oldest item, or None after ``timeout`` seconds without one."""
        with self._cond:
            end = None if timeout is None else time.monotonic() + timeout
            while not self._items:
                remaining = None if end is None else end - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)
            keep, item = self._items.popleft()
            if not keep:
                self._droppable -= 1
            self._cond.notify_all()
            return item

    def peek(self):
        """The oldest droppable item (the next set, not a marker), without taking it; None when there is none."""
        with self._cond:
            for keep, item in self._items:
                if not keep:
                    return item
            return None

    def drain(self) -> list:
        with self._cond:
            items = [item for _, item in self._items]
            self._items.clear()
            self._droppable = 0
            self._cond.notify_all()
            return items

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return self._droppable


# ------------------------------------------------------------------------------------- statistics


class RollingStats:
    """The last ``window`` values of each named series (seconds) plus running totals."""

    def __init__(self, window: int = STATS_WINDOW):
        self.window = int(window)
        self._values: dict[str, np.ndarray] = {}
        self._n: dict[str, int] = {}
        self._sum: dict[str, float] = {}
        self._max: dict[str, float] = {}
        self._lock = threading.Lock()

    def add(self, name: str, value: float) -> None:
        if value is None or not math.isfinite(value):
            return
        with self._lock:
            buf = self._values.get(name)
            if buf is None:
                buf = self._values[name] = np.zeros(self.window)
                self._n[name] = 0
                self._sum[name] = 0.0
                self._max[name] = -math.inf
            buf[self._n[name] % self.window] = value
            self._n[name] += 1
            self._sum[name] += value
            self._max[name] = max(self._max[name], value)

    def count(self, name: str) -> int:
        with self._lock:
            return self._n.get(name, 0)

    def summary(self, name: str) -> dict | None:
        """{"n", "mean_ms", "max_ms", "p50_ms", "p90_ms", "p99_ms"}: percentiles over the window, the rest
        over the whole run; None before the first value."""
        with self._lock:
            n = self._n.get(name, 0)
            if n == 0:
                return None
            recent = self._values[name][:min(n, self.window)].copy()
            mean, vmax = self._sum[name] / n, self._max[name]
        p50, p90, p99 = np.percentile(recent, [50.0, 90.0, 99.0])
        return {"n": n, "mean_ms": 1e3 * mean, "max_ms": 1e3 * vmax, "p50_ms": 1e3 * float(p50),
                "p90_ms": 1e3 * float(p90), "p99_ms": 1e3 * float(p99)}

    def names(self) -> list:
        with self._lock:
            return list(self._values)


@dataclasses.dataclass
class Counters:
    """Exact counts since the start (see the module docstring for how they add up)."""

    frames_good: list
    frames_bad: list
    frames_late: int = 0
    frames_duplicate: int = 0
    frames_stale: int = 0
    sets_received: int = 0
    sets_incomplete: int = 0
    sets_degraded: int = 0
    dropped_incomplete: int = 0
    dropped_queue: int = 0
    dropped_at_stop: int = 0
    stitched: int = 0
    failed: int = 0
    results_dropped: int = 0
    sink_errors: int = 0
    stream_errors: int = 0
    reconnects: int = 0
    connect_failures: int = 0

    @classmethod
    def for_cameras(cls, ncam: int) -> "Counters":
        return cls([0] * ncam, [0] * ncam)

    def accounted(self) -> int:
        return self.stitched + self.failed + self.dropped_incomplete + self.dropped_queue + self.dropped_at_stop

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["frames_good"] = list(self.frames_good)
        d["frames_bad"] = list(self.frames_bad)
        return d


# ---------------------------------------------------------------------------------------- health


def host_rss_bytes() -> int:
    """Resident set size of this process from /proc/self/statm (0 where there is no /proc)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


class _Nvml:
    """GPU temperature, utilisation and memory through NVML (libnvidia-ml, shipped with the driver),
    called with ctypes so that no Python package is needed; ``available`` is False without a driver."""

    def __init__(self, index: int = 0):
        import ctypes

        self.available = False
        try:
            lib = ctypes.CDLL("libnvidia-ml.so.1")
        except OSError:
            return
        self._ct = ctypes
        self._lib = lib
        if lib.nvmlInit_v2() != 0:
            return
        handle = ctypes.c_void_p()
        if lib.nvmlDeviceGetHandleByIndex_v2(ctypes.c_uint(index), ctypes.byref(handle)) != 0:
            return
        self._handle = handle
        self.available = True

    def sample(self) -> dict:
        ct, lib, h = self._ct, self._lib, self._handle
        out = {}
        temp = ct.c_uint()
        if lib.nvmlDeviceGetTemperature(h, ct.c_int(0), ct.byref(temp)) == 0:  # NVML_TEMPERATURE_GPU
            out["gpu_temperature_c"] = float(temp.value)

        class Util(ct.Structure):
            _fields_ = [("gpu", ct.c_uint), ("memory", ct.c_uint)]

        util = Util()
        if lib.nvmlDeviceGetUtilizationRates(h, ct.byref(util)) == 0:
            out["gpu_utilisation_pct"] = float(util.gpu)

        class Mem(ct.Structure):
            _fields_ = [("total", ct.c_ulonglong), ("free", ct.c_ulonglong), ("used", ct.c_ulonglong)]

        mem = Mem()
        if lib.nvmlDeviceGetMemoryInfo(h, ct.byref(mem)) == 0:
            out["gpu_memory_used_mb"] = mem.used / 1e6
            out["gpu_memory_total_mb"] = mem.total / 1e6
        power = ct.c_uint()
        if lib.nvmlDeviceGetPowerUsage(h, ct.byref(power)) == 0:
            out["gpu_power_w"] = power.value / 1e3
        return out


class HealthMonitor:
    """Host memory, the Warp device's memory, where NVML is present GPU temperature, utilisation, memory and
    power, and the free space of the disks of ``disks`` (folders; one entry per disk: disk_free_gb, then
    disk1_free_gb, ...). ``sample()`` returns a flat dict of floats (MB, degrees C, percent, watts, GB)."""

    def __init__(self, device: str = "cpu", disks=()):
        self.device = device
        self.disks = one_folder_per_disk(disks)
        self.nvml = None
        self._wp_dev = None
        try:
            import warp as wp

            dev = wp.get_device(device)
            if dev.is_cuda:
                self._wp_dev = dev
                self.nvml = _Nvml(dev.ordinal)
        except Exception:  # no Warp device of that name: host figures only
            self._wp_dev = None

    def sample(self) -> dict:
        out = {"host_rss_mb": host_rss_bytes() / 1e6}
        if self._wp_dev is not None:
            import warp as wp

            try:
                out["device_memory_used_mb"] = (self._wp_dev.total_memory - self._wp_dev.free_memory) / 1e6
                if self._wp_dev.is_mempool_enabled:
                    out["warp_mempool_mb"] = wp.get_mempool_used_mem_current(self._wp_dev) / 1e6
            except Exception:
                pass
        if self.nvml is not None and self.nvml.available:
            try:
                out.update(self.nvml.sample())
            except Exception:
                pass
        for i, folder in enumerate(self.disks):
            try:
                out["disk_free_gb" if i == 0 else f"disk{i}_free_gb"] = shutil.disk_usage(folder).free / 1e9
            except OSError:
                pass
        return out


# ------------------------------------------------------------------------------------------ stage


@dataclasses.dataclass
class StitchResult:
    """One stitched set, on the host.

    rgb (Hp, Wp, 3) uint8 RGB equirectangular panorama; distance (Hp, Wp) float32 metres from the
    panorama centre (0 = unknown); points (Hp, Wp, 3) float32 rig-frame points, or None when no sink
    asked for them this frame; frameset: the input set (images BGR); timings: seconds per stage;
    latency_s: capture to panorama on the host; t_done: time.monotonic() of that moment; measured
    (Hp, Wp) bool, True where stereo measured the distance (False: inpainted or unknown), or None when no
    sink asked for it this frame.
    """

    index: int
    frameset: FrameSet
    rgb: np.ndarray
    distance: np.ndarray
    points: np.ndarray | None
    timings: dict
    latency_s: float
    t_done: float
    measured: np.ndarray | None = None

    @property
    def degraded(self) -> bool:
        return self.frameset.degraded


UPLOADS = ("auto", "pinned", "direct")
_UPLOAD_TRIALS = 3  # uploads timed per method when the stage chooses
_DOWNLOAD_CHUNKS = 4  # row chunks per panorama array copied out of page-locked memory in parallel
_COPY_POOL = None
_COPY_POOL_LOCK = threading.Lock()


def _copy_pool():
    """Threads for the host copies of a set's images (shared by every stage; idle threads cost nothing)."""
    global _COPY_POOL
    with _COPY_POOL_LOCK:
        if _COPY_POOL is None:
            from concurrent.futures import ThreadPoolExecutor

            _COPY_POOL = ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1),
                                            thread_name_prefix="uw360-copy")
        return _COPY_POOL


def _settle(futures) -> None:
    """Wait for copies whose result nobody will read (their errors belong to a set that is not stitched)."""
    for f in futures:
        f.exception()


class HostStaging:
    """Two host buffers of a set's images, so that the copies of the next set into one run while the other's
    transfer and the stitching of its set go on.

    ``take(images)`` returns (buffer index, futures) of this set's copies: those ``prefetch`` started (for
    the very same arrays, which must not change in between), or new ones into the buffer the last set did
    not use; ``prefetch(images)`` (after ``take``) starts the next set's copies into the other buffer. A
    prefetched set that never comes (the queue dropped it) is waited for and discarded. Each future is an
    ``np.copyto`` into buffer[c] in the copy pool: its result raises what the copy raised (a camera of the
    wrong shape)."""

    def __init__(self, buffers: list):
        if len(buffers) != 2:
            raise ValueError("HostStaging takes two buffers")
        self.buffers = buffers
        self._last = 1  # the buffer the last set used
        self._pending = None  # (images, buffer index, futures) of the prefetched set
        self.prefetched = 0  # sets whose copies a prefetch had started (for reports and tests)

    def _start(self, images, index: int) -> list:
        return [_copy_pool().submit(np.copyto, self.buffers[index][c], img) for c, img in enumerate(images)]

    @staticmethod
    def _same(prefetched: tuple, images) -> bool:
        """Whether ``images`` holds the very arrays that were prefetched (a list rebuilt around them counts)."""
        return len(prefetched) == len(images) and all(a is b for a, b in zip(prefetched, images))

    def take(self, images):
        pending, self._pending = self._pending, None
        if pending is not None and self._same(pending[0], images):
            self.prefetched += 1
            index, futures = pending[1], pending[2]
        else:
            if pending is not None:
                _settle(pending[2])
            index = 1 - self._last
            futures = self._start(images, index)
        self._last = index
        return index, futures

    def prefetch(self, images) -> None:
        if self._pending is not None:
            if self._same(self._pending[0], images):
                return
            _settle(self._pending[2])
        index = 1 - self._last
        self._pending = (tuple(images), index, self._start(images, index))

    def close(self) -> None:
        """Wait for a prefetch still running (its buffer may be freed after this)."""
        if self._pending is not None:
            _settle(self._pending[2])
            self._pending = None


class HostDownload:
    """Device arrays -> new host arrays: ``download(arrays)`` (None: skipped) copies each into a host buffer
    of its own (page-locked when ``pinned``: transfers run at the bus's speed, where pageable memory halves
    it or worse; kept for the next call of the same device array), then out of it into a new array in row
    chunks by the copy threads. Every Warp call stays on the calling thread."""

    def __init__(self, device, pinned: bool = True):
        import warp as wp

        self._wp = wp
        self.device = device
        self.pinned = pinned
        self.buffers = {}  # (device pointer, shape, dtype) -> host buffer

    def __call__(self, arrays) -> list:
        wp = self._wp
        staged = []
        for a in arrays:
            if a is None:
                staged.append(None)
                continue
            key = (a.ptr, a.shape, a.dtype)
            buf = self.buffers.get(key)
            if buf is None:
                buf = self.buffers[key] = wp.empty(a.shape, dtype=a.dtype, device="cpu", pinned=self.pinned)
            wp.copy(buf, a)
            staged.append(buf)
        wp.synchronize_device(self.device)
        outs, copies = [], []
        for buf in staged:
            if buf is None:
                outs.append(None)
                continue
            src = buf.numpy()
            dst = np.empty_like(src)
            rows = max(1, -(-src.shape[0] // _DOWNLOAD_CHUNKS))
            copies += [_copy_pool().submit(np.copyto, dst[r:r + rows], src[r:r + rows])
                       for r in range(0, src.shape[0], rows)]
            outs.append(dst)
        for c in copies:
            c.result()
        return outs


class StitchStage:
    """The per-set device work around a built ``Stitcher``: upload the frames into its fixed frame
    buffer, run the kernel sequence (captured as a graph when ``graph``; default on CUDA), and copy the
    panorama back. Times each step with the device synchronised.

    ``upload`` (CUDA): "pinned" copies each camera's image into a page-locked host buffer and starts its
    asynchronous transfer before copying the next one (host copy and transfer overlap); "direct" hands
    the decoder's own (pageable) memory to the driver, with no host copy of ours; "auto" (default) times
    both at construction and keeps the faster (``upload_method``, ``upload_trials_s``), since which wins
    depends on the host's memory bandwidth and the bus. On the CPU the images are copied into the frame
    buffer itself.

    ``warm_up`` (default) stitches the frame buffer once at construction, on the constructing thread: every
    per-frame kernel is compiled (and the graph captured) before the runtime starts its reader threads,
    so no module is built while a source renders or decodes, and the first set's latency holds no
    compilation. ``warm_up_s`` is the time that took.
    """

    def __init__(self, stitcher, graph: bool | None = None, warm_up: bool = True, upload: str = "auto"):
        import warp as wp

        if upload not in UPLOADS:
            raise ValueError(f"upload must be one of {', '.join(UPLOADS)}, got {upload!r}")
        if not stitcher.built:
            stitcher.build()
        self.stitcher = stitcher
        self.device = stitcher.device
        self._wp = wp
        self.is_cuda = wp.get_device(self.device).is_cuda
        self.graph = self.is_cuda if graph is None else bool(graph)
        ncam = len(stitcher.rig.cameras)
        self.frame_shape = (stitcher.height, stitcher.width, 3)
        self.pano_shape = (stitcher.config.pano_height, stitcher.config.pano_width)
        self._host = None
        if self.is_cuda:
            self._downloads = HostDownload(self.device)
            # Two page-locked buffers: the next set's host copies (``process(..., upcoming=)``) fill one while
            # the other's transfer runs.
            self._pinned = [wp.empty((ncam, *self.frame_shape), dtype=wp.uint8, device="cpu", pinned=True)
                            for _ in range(2)]
            self._pinned_views = [[buf[c] for c in range(ncam)] for buf in self._pinned]
            self._host = HostStaging([buf.numpy() for buf in self._pinned])
            self._targets = [stitcher.frame_buffer[c] for c in range(ncam)]
            self._staging_np = self._host.buffers[0]  # "direct" uploads copy the odd camera here
        else:
            self._staging_np = stitcher.frame_buffer.numpy()  # the CPU frame buffer itself: no copy needed
        self.upload_trials_s = {}
        if not self.is_cuda:
            self.upload_method = "host"
        elif upload == "auto":
            self._choose_upload(ncam)
        else:
            self.upload_method = upload
        self.warm_up_s = 0.0
        if warm_up:
            t0 = time.perf_counter()
            self._stitch()
            self.warm_up_s = time.perf_counter() - t0

    def _choose_upload(self, ncam: int) -> None:
        """Time ``_UPLOAD_TRIALS`` uploads of a set of (pageable, freshly allocated) frames per method;
        keep the faster by median."""
        rng = np.random.default_rng(0)
        images = [rng.integers(0, 256, self.frame_shape, dtype=np.uint8) for _ in range(ncam)]
        failures = {}
        for method in ("pinned", "direct"):
            times = []
            try:
                for _ in range(_UPLOAD_TRIALS + 1):  # the first one pays the drivers' first-use costs
                    t0 = time.perf_counter()
                    self._upload(images, method)
                    times.append(time.perf_counter() - t0)
            except Exception as exc:  # a driver that refuses one way still leaves the other
                failures[method] = exc
                log.warning(f"{method} upload failed on {self.device} ({exc}); not used")
                continue
            self.upload_trials_s[method] = float(np.median(times[1:]))
        if not self.upload_trials_s:
            raise RuntimeError(f"cannot upload frames to {self.device}: " +
                               "; ".join(f"{m}: {e}" for m, e in failures.items()))
        self.upload_method = min(self.upload_trials_s, key=self.upload_trials_s.get)

    def _upload(self, images, method: str | None = None, upcoming=None) -> None:
        """The set's images into the frame buffer by ``method`` (default: the chosen one); returns when
        they are there. Host copies of the cameras run in parallel threads (NumPy releases the GIL while
        it copies; one thread alone reaches a fraction of the host's memory bandwidth), and on CUDA each
        camera's transfer starts as soon as its copy is done; every Warp call stays on this thread. With
        the pinned method, ``upcoming`` (the next set's images) starts its host copies into the other
        pinned buffer once this set's are done, to run during this set's transfer, stitching and download."""
        wp = self._wp
        method = "host" if not self.is_cuda else (method or self.upload_method)
        if method == "pinned":
            index, copies = self._host.take(images)
            sources = self._pinned_views[index]
        else:
            direct = [method == "direct" and img.shape == self.frame_shape and img.dtype == np.uint8
                      and img.flags.c_contiguous for img in images]
            copies = [None if d else _copy_pool().submit(np.copyto, self._staging_np[c], img)
                      for c, (img, d) in enumerate(zip(images, direct))]
            sources = self._pinned_views[0] if self.is_cuda else None
        try:
            for c, (img, copy) in enumerate(zip(images, copies)):
                if copy is not None:
                    copy.result()  # raises what np.copyto raised (a wrong shape: the caller's error)
                if not self.is_cuda:
                    continue
                if copy is None:
                    wp.copy(self._targets[c], wp.array(img, dtype=wp.uint8, device="cpu", copy=False))
                else:
                    wp.copy(self._targets[c], sources[c])  # from pinned memory: asynchronous
            if method == "pinned" and upcoming is not None:
                self._host.prefetch(upcoming)  # into the other buffer, whose transfer ended with the last set
        finally:
            # No copy of this set may still write into the buffers when the next begins.
            _settle([copy for copy in copies if copy is not None])
            if self.is_cuda:
                wp.synchronize_device(self.device)

    @property
    def prefetched_sets(self) -> int:
        """Sets whose host copies had started while the set before them was stitched (pinned upload)."""
        return 0 if self._host is None else self._host.prefetched

    def finish(self) -> None:
        """Wait for the host copies of a set prefetched but never stitched (before the buffers go)."""
        if self._host is not None:
            self._host.close()

    def _stitch(self):
        """The kernel sequence on the frame buffer (a captured graph when ``graph``), device synchronised."""
        wp = self._wp
        if self.graph:
            try:
                out = self.stitcher.run_graph()
            except Exception as exc:  # a device or driver that cannot capture: plain launches from now on
                log.warning(f"graph capture failed on {self.device} ({exc}); launching the kernels one by one")
                self.graph = False
                self.stitcher._graph = None
        if not self.graph:
            out = self.stitcher(self.stitcher.frame_buffer)
        wp.synchronize_device(self.device)
        return out

    def process(self, images, want_points: bool = False, want_measured: bool = False, upcoming=None) -> tuple:
        """images: per camera (H, W, 3) uint8 BGR. Returns (rgb, distance, points or None, measured or None,
        timings); measured: (Hp, Wp) bool, True where stereo measured the distance (False: inpainted or
        unknown). ``upcoming``: the images of the set expected next, if known (on CUDA with pinned upload
        their host copies run during this set's transfer, stitching and download; the next ``process`` of
        those very arrays, unchanged, uses them, any other images are copied as usual)."""
        t0 = time.perf_counter()
        self._upload(images, upcoming=upcoming)
        t1 = time.perf_counter()
        out = self._stitch()
        t2 = time.perf_counter()
        if self.is_cuda:
            mask = self.stitcher.measured_mask_device() if want_measured else None
            rgb, distance, points, measured = self._downloads(
                [out.rgb, out.distance, self.stitcher.points_device() if want_points else None, mask])
            if measured is not None:
                measured = measured.view(np.bool_)
        else:  # CPU arrays are views of buffers the next set overwrites
            rgb, distance = out.rgb.numpy().copy(), out.distance.numpy().copy()
            points = self.stitcher.points_device().numpy().copy() if want_points else None
            measured = self.stitcher.measured_mask() if want_measured else None
        if points is not None:
            points = points.reshape(*self.pano_shape, 3)
        t3 = time.perf_counter()
        return rgb, distance, points, measured, {"upload": t1 - t0, "stitch": t2 - t1, "download": t3 - t2}


class FunctionStage:
    """A stand-in stage for tests and soak runs where the stitcher is not the subject: ``fn(images)``
    returns (rgb, distance)."""

    def __init__(self, fn, frame_shape, pano_shape):
        self.fn = fn
        self.frame_shape = tuple(frame_shape)
        self.pano_shape = tuple(pano_shape)

    def process(self, images, want_points: bool = False, want_measured: bool = False, upcoming=None):
        t0 = time.perf_counter()
        rgb, distance = self.fn(images)
        t1 = time.perf_counter()
        points = np.zeros((*self.pano_shape, 3), np.float32) if want_points else None
        measured = distance > 0 if want_measured else None  # a stand-in measures what it knows
        return rgb, distance, points, measured, {"upload": 0.0, "stitch": t1 - t0, "download": 0.0}


# ---------------------------------------------------------------------------------------- reports


class Reporter:
    """Logs problems without flooding: the first of each kind at once, repeats summarised at most every
    ``repeat_s`` seconds with their count; every message also goes to the sinks as an event."""

    def __init__(self, emit=None, repeat_s: float = REPORT_REPEAT_S):
        self.emit = emit
        self.repeat_s = repeat_s
        self._seen: dict = {}
        self._lock = threading.Lock()

    def __call__(self, level: int, kind, message: str, always: bool = False) -> None:
        """Report ``message``; ``kind`` groups repeats (None with ``always``: every one is reported)."""
        now = time.monotonic()
        with self._lock:
            entry = None if always else self._seen.get(kind)
            if always or entry is None:
                if not always:
                    self._seen[kind] = [now, 0]
                text = message
            else:
                entry[1] += 1
                if now - entry[0] < self.repeat_s:
                    return
                text = f"{message} (and {entry[1]} more like it in the last {now - entry[0]:.0f} s)"
                entry[0], entry[1] = now, 0
        log.log(level, text)
        if self.emit is not None:
            self.emit(level, text)


# ---------------------------------------------------------------------------------------- runtime


@dataclasses.dataclass
class RuntimeConfig:
    """Queue sizes, synchronisation, reconnection and reporting (seconds; see the module docstring).

    sync_tolerance: None = exact frame numbers, or DEFAULT_SYNC_TOLERANCE_S for timed (live) keys;
    degraded: stitch a set that lacks cameras with each missing camera's last good image (black before
    the first), instead of dropping it; max_frames: stop after this many sets were processed.
    """

    queue_size: int = DEFAULT_QUEUE_SIZE
    result_queue_size: int = DEFAULT_RESULT_QUEUE_SIZE
    sync_tolerance: float | None = None
    sync_timeout_s: float = DEFAULT_SYNC_TIMEOUT_S
    degraded: bool = False
    max_frames: int | None = None
    reconnect_initial_s: float = DEFAULT_RECONNECT_INITIAL_S
    reconnect_max_s: float = DEFAULT_RECONNECT_MAX_S
    status_interval_s: float = DEFAULT_STATUS_INTERVAL_S
    monitor_interval_s: float = MONITOR_INTERVAL_S
    stats_window: int = STATS_WINDOW
    max_consecutive_failures: int = MAX_CONSECUTIVE_FAILURES
    disks: tuple = ()  # folders whose disk's free space the health samples chart (health/disk_free_gb)


class Runtime:
    """Runs streams through a stage into sinks until the input ends, ``max_frames`` or ``stop()``.

    streams: ``pipeline.sources.Stream`` objects covering each camera exactly once; stage: a
    ``StitchStage`` (or anything with ``process(images, want_points, want_measured)`` and ``frame_shape``);
    sinks: objects with any of ``open(info)``, ``write(result)``, ``status(snapshot)``, ``event(level,
    text)``, ``close()``, ``wants_points(index)``, ``wants_measured(index)``; on_set: optional callback
    called with every resolved FrameSet (in the reader thread, before it is queued; for tests and
    diagnostics).
    """

    def __init__(self, streams, stage, sinks=(), config: RuntimeConfig | None = None, ncam: int | None = None,
                 info: dict | None = None, on_set=None):
        self.streams = list(streams)
        self.stage = stage
        self.sinks = list(sinks)
        self.config = config or RuntimeConfig()
        carried = [c for s in self.streams for c in s.cameras]
        self.ncam = ncam if ncam is not None else len(carried)
        if sorted(carried) != list(range(self.ncam)):
            raise Uw360Error(f"the streams carry cameras {sorted(carried)}; the rig has cameras 0..{self.ncam - 1} "
                             "and each must come from exactly one stream")
        self.live = any(s.live for s in self.streams)
        timed = any(s.timed_keys for s in self.streams)
        tol = self.config.sync_tolerance
        if tol is None:
            tol = DEFAULT_SYNC_TOLERANCE_S if timed else 0.0
        # Files and on-demand sources always deliver (or end): only live sets give up waiting after a timeout.
        timeout = self.config.sync_timeout_s if self.live else math.inf
        # Sets waiting for a camera; on demand, a reader this far ahead of the slowest waits for it instead.
        self._max_ahead = max(8, 4 * self.ncam)
        self.sync = Synchroniser(self.ncam, tol, timeout, max_pending=self._max_ahead + 4)
        self.counters = Counters.for_cameras(self.ncam)
        self.stats = RollingStats(self.config.stats_window)
        self.info = dict(info or {})
        self.on_set = on_set
        self.frame_shape = tuple(stage.frame_shape)
        self.set_queue = BoundedQueue(self.config.queue_size, drop_oldest=self.live)
        self.result_queue = BoundedQueue(self.config.result_queue_size, drop_oldest=self.live)
        self.report = Reporter(self._emit_event)
        self.monitor = HealthMonitor(getattr(stage, "device", "cpu"), self.config.disks)
        self.health: dict = {}
        self.stream_state = {s.name: "starting" for s in self.streams}
        self.stop_reason: str | None = None
        self.error: str | None = None
        self._stop = threading.Event()
        self._sinks_open = threading.Event()
        self._lock = threading.Lock()          # counters
        self._sync_lock = threading.Condition()  # synchroniser and the order of sets into the queue
        self._active_readers = 0
        self._last_good = [None] * self.ncam
        self._black = np.zeros(self.frame_shape, np.uint8)
        self._t_start = None
        self._done_times = collections.deque(maxlen=FPS_WINDOW_MAX_SETS)
        self._active_sinks = list(self.sinks)
        self._sink_fail_streak = {id(s): 0 for s in self.sinks}

    # -------------------------------------------------------------------------------- control
    def stop(self, reason: str = "stopped") -> None:
        """Ask the pipeline to stop (thread- and signal-safe); ``run`` returns once outputs are flushed."""
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def _emit_event(self, level, text):
        self.result_queue.put(("event", (level, text)), keep=True)

    def _count(self, **inc) -> None:
        with self._lock:
            for k, v in inc.items():
                setattr(self.counters, k, getattr(self.counters, k) + v)

    # ---------------------------------------------------------------------------------- intake
    def _intake(self, stream, pkt) -> None:
        if pkt.stale:
            self._count(frames_stale=len(stream.cameras))
            return
        problems = pkt.problems or [None] * len(stream.cameras)
        checked = []
        for cam, img, problem in zip(stream.cameras, pkt.images, problems):
            if img is not None and (img.shape != self.frame_shape or img.dtype != np.uint8):
                h, w = self.frame_shape[:2]
                problem = (f"{stream.name}: camera {cam} {pkt.label}: image is {img.shape[1]}x{img.shape[0]} "
                           f"{img.dtype} with {img.shape[2] if img.ndim == 3 else 1} channel(s); the rig's camera is "
                           f"{w}x{h} uint8 BGR")
                img = None
                kind = ("resolution", cam)
            else:
                kind = ("decode", cam)
            with self._lock:
                if img is None:
                    self.counters.frames_bad[cam] += 1
                else:
                    self.counters.frames_good[cam] += 1
            if img is None:
                self.report(logging.WARNING, kind, problem or f"{stream.name}: camera {cam}: no image")
            checked.append((cam, img))
        self.stats.add("decode", pkt.decode_s)
        with self._sync_lock:
            if not self.live:
                # On demand a camera's reader may run ahead of a slower one; it waits rather than let sets
                # pile up (which would give them up as incomplete although every camera will deliver).
                while (len(self.sync.pending) >= self._max_ahead and not self._stop.is_set()
                       and all(self.sync.pending[0].seen[c] for c in stream.cameras)):
                    self._sync_lock.wait(0.1)
            resolved = []
            for cam, img in checked:
                late, dup = self.sync.frames_late, self.sync.frames_duplicate
                resolved += self.sync.add(cam, pkt.key, img, pkt.t_capture, pkt.decode_s, pkt.label)
                if self.sync.frames_late != late or self.sync.frames_duplicate != dup:
                    self._count(frames_late=self.sync.frames_late - late,
                                frames_duplicate=self.sync.frames_duplicate - dup)
            for fs in resolved:
                self._dispatch(fs)
            self._sync_lock.notify_all()

    def _dispatch(self, fs: FrameSet) -> None:
        """Count a resolved set and queue it (or drop it). Called with the sync lock held."""
        self._count(sets_received=1)
        if self.on_set is not None:
            try:
                self.on_set(fs)
            except Exception as exc:  # a diagnostic hook must not stop the pipeline
                self.report(logging.WARNING, "on_set", f"set callback failed: {exc}")
        last = self._last_good
        for c, img in enumerate(fs.images):
            if img is not None:
                last[c] = img
        if fs.missing:
            self._count(sets_incomplete=1)
            names = ", ".join(str(c) for c in fs.missing)
            if not self.config.degraded or len(fs.missing) == self.ncam:
                self._count(dropped_incomplete=1)
                self.report(logging.WARNING, "incomplete",
                            f"set {fs.index} (key {fs.key:g}) lacks camera(s) {names}: dropped")
                return
            fs.images = [img if img is not None else (last[c] if last[c] is not None else self._black)
                         for c, img in enumerate(fs.images)]
            fs.degraded = True
            self._count(sets_degraded=1)
            self.report(logging.WARNING, "degraded",
                        f"set {fs.index} (key {fs.key:g}) lacks camera(s) {names}: stitched with their last images")
        fs.t_ready = time.monotonic()
        self.stats.add("sync", fs.t_ready - fs.t_capture)
        dropped = self.set_queue.put(fs)
        if dropped > 0:
            self._count(dropped_queue=dropped)
        elif dropped < 0:  # the queue is closed: the pipeline is stopping
            self._count(dropped_at_stop=1)

    # --------------------------------------------------------------------------------- readers
    def _reader(self, stream) -> None:
        cfg = self.config
        backoff = cfg.reconnect_initial_s
        down_since = None
        ever_open = False
        try:
            while not self._stop.is_set():
                try:
                    stream.open()
                except Exception as exc:
                    if not stream.live:
                        self.error = self.error or str(exc)
                        self.report(logging.ERROR, ("open", stream.name), f"{exc}")
                        self.stream_state[stream.name] = "failed"
                        break
                    self._count(connect_failures=1)
                    self.stream_state[stream.name] = "reconnecting"
                    down_since = down_since or time.monotonic()
                    self.report(logging.WARNING, ("connect", stream.name),
                                f"{exc}; retrying in {backoff:.1f} s")
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2.0, cfg.reconnect_max_s)
                    continue
                if ever_open:
                    self._count(reconnects=1)
                    gone = time.monotonic() - down_since if down_since else 0.0
                    self.report(logging.WARNING, None, f"{stream.name}: reconnected after {gone:.1f} s", always=True)
                ever_open = True
                down_since = None
                backoff = cfg.reconnect_initial_s
                self.stream_state[stream.name] = "streaming"
                ended = False
                try:
                    while not self._stop.is_set():
                        pkt = stream.read()
                        if pkt is None:
                            ended = True
                            break
                        self._intake(stream, pkt)
                except Exception as exc:
                    self._count(stream_errors=1)
                    down_since = time.monotonic()
                    self.stream_state[stream.name] = "reconnecting" if stream.live else "failed"
                    self.report(logging.WARNING, None, f"{exc}" + ("; reconnecting" if stream.live else ""),
                                always=True)
                    if not stream.live:
                        ended = True
                finally:
                    try:
                        stream.close()
                    except Exception:
                        pass
                if ended:
                    self.stream_state[stream.name] = "ended" if self.stream_state[stream.name] != "failed" else "failed"
                    break
        finally:
            with self._sync_lock:
                for cam in stream.cameras:
                    for fs in self.sync.finish_camera(cam):
                        self._dispatch(fs)
                self._active_readers -= 1
                last = self._active_readers == 0
                if last:
                    for fs in self.sync.flush():
                        self._dispatch(fs)
                self._sync_lock.notify_all()
            if last:
                self.set_queue.put(_END, keep=True)

    def _sync_timer(self) -> None:
        while not self._stop.wait(0.05):
            with self._sync_lock:
                if self._active_readers == 0:
                    return
                for fs in self.sync.expire():
                    self._dispatch(fs)

    # ------------------------------------------------------------------------------------ sinks
    def _sink_loop(self) -> None:
        try:
            for sink in list(self._active_sinks):
                self._call_sink(sink, "open", self.info)
        finally:
            self._sinks_open.set()
        try:
            while True:
                item = self.result_queue.get(timeout=0.5)
                if item is None:
                    continue
                if item is _END:
                    break
                kind, payload = item
                t0 = time.perf_counter()
                args = payload if kind == "event" else (payload,)
                for sink in list(self._active_sinks):
                    self._call_sink(sink, kind, *args)
                if kind == "write":
                    self.stats.add("sink", time.perf_counter() - t0)
        finally:
            for sink in list(self.sinks):
                self._call_sink(sink, "close")

    def _call_sink(self, sink, method, *args) -> None:
        fn = getattr(sink, method, None)
        if fn is None:
            return
        try:
            fn(*args)
            self._sink_fail_streak[id(sink)] = 0
        except Exception as exc:
            self._count(sink_errors=1)
            name = type(sink).__name__
            self.report(logging.ERROR, ("sink", name, method), f"{name}.{method} failed: {exc}")
            self._sink_fail_streak[id(sink)] += 1
            if method in ("open", "close") or self._sink_fail_streak[id(sink)] >= MAX_CONSECUTIVE_SINK_ERRORS:
                if sink in self._active_sinks:
                    self._active_sinks.remove(sink)
                    if method != "close":
                        self.report(logging.ERROR, ("sink-off", name), f"{name} switched off after errors")

    # ------------------------------------------------------------------------------------ status
    def snapshot(self) -> dict:
        """Counters, rates, latency and stage percentiles, stream states and health, as plain data."""
        now = time.monotonic()
        with self._lock:
            counters = self.counters.as_dict()
        elapsed = now - self._t_start if self._t_start else 0.0
        with self._lock:
            recent = sum(1 for t in self._done_times if t >= now - FPS_WINDOW_S)
        window = min(FPS_WINDOW_S, elapsed)
        fps = recent / window if window > 1e-6 else 0.0
        return {
            "elapsed_s": elapsed,
            "counters": counters,
            "fps": fps,
            "fps_mean": counters["stitched"] / elapsed if elapsed > 0 else 0.0,
            "stages": {name: self.stats.summary(name) for name in STAGES if self.stats.summary(name)},
            "queue": {"sets": len(self.set_queue), "sets_high_water": self.set_queue.high_water,
                      "results": len(self.result_queue), "results_high_water": self.result_queue.high_water},
            "streams": dict(self.stream_state),
            "health": dict(self.health),
            "stop_reason": self.stop_reason,
            "error": self.error,
        }

    def _status_line(self, snap) -> str:
        c = snap["counters"]
        lat = snap["stages"].get("latency")
        lat_text = f"latency p50 {lat['p50_ms']:.0f} ms p99 {lat['p99_ms']:.0f} ms" if lat else "latency -"
        dropped = c["dropped_incomplete"] + c["dropped_queue"]
        health = snap["health"]
        gpu = f", GPU {health['gpu_temperature_c']:.0f} C" if "gpu_temperature_c" in health else ""
        return (f"{snap['elapsed_s']:7.1f} s: {c['stitched']} stitched ({snap['fps']:.1f} fps), {dropped} dropped, "
                f"{c['failed']} failed, {sum(c['frames_bad'])} bad frames, {c['reconnects']} reconnects; {lat_text}; "
                f"RSS {health.get('host_rss_mb', 0):.0f} MB{gpu}"
                + (f", disk {health['disk_free_gb']:.1f} GB free" if "disk_free_gb" in health else ""))

    # ------------------------------------------------------------------------------------- main
    def run(self) -> dict:
        """Run until the input ends, ``max_frames`` sets were processed or ``stop()``; returns the final
        ``snapshot()`` (after every sink was closed)."""
        cfg = self.config
        self._t_start = time.monotonic()
        self.health = self.monitor.sample()
        sink_thread = threading.Thread(target=self._sink_loop, name="uw360-sinks", daemon=True)
        sink_thread.start()
        # The sinks are ready (files open, servers listening) before the first frame is read.
        self._sinks_open.wait()
        readers = []
        self._active_readers = len(self.streams)
        for s in self.streams:
            t = threading.Thread(target=self._reader, args=(s,), name=f"uw360-read-{s.name}", daemon=True)
            readers.append(t)
        timer = threading.Thread(target=self._sync_timer, name="uw360-sync", daemon=True)
        for t in readers:
            t.start()
        timer.start()
        processed = 0
        failures_in_row = 0
        next_status = self._t_start + cfg.status_interval_s
        next_monitor = self._t_start + cfg.monitor_interval_s
        try:
            while True:
                fs = self.set_queue.get(timeout=0.1)
                now = time.monotonic()
                if now >= next_monitor:
                    self.health = self.monitor.sample()
                    self.result_queue.put(("status", self.snapshot()), keep=True)
                    next_monitor = now + cfg.monitor_interval_s
                if now >= next_status:
                    snap = self.snapshot()
                    log.info(self._status_line(snap))
                    next_status = now + cfg.status_interval_s
                if fs is _END:
                    self.stop_reason = self.stop_reason or "end of input"
                    break
                if fs is None:
                    if self._stop.is_set():
                        break
                    continue
                t_dequeue = time.monotonic()
                want_points = any(_wants(s, "wants_points", fs.index) for s in self._active_sinks)
                want_measured = any(_wants(s, "wants_measured", fs.index) for s in self._active_sinks)
                upcoming = self.set_queue.peek()  # its host copies may run while this set is stitched
                try:
                    rgb, distance, points, measured, timings = self.stage.process(
                        fs.images, want_points, want_measured,
                        upcoming=upcoming.images if isinstance(upcoming, FrameSet) else None)
                except Exception as exc:
                    self._count(failed=1)
                    failures_in_row += 1
                    self.report(logging.ERROR, ("stitch", type(exc).__name__),
                                f"set {fs.index}: stitching failed: {exc}")
                    if failures_in_row >= cfg.max_consecutive_failures:
                        self.error = f"stitching failed {failures_in_row} times in a row (last: {exc})"
                        self.stop("error")
                else:
                    failures_in_row = 0
                    t_done = time.monotonic()
                    timings = dict(timings, decode=fs.decode_s, sync=fs.t_ready - fs.t_capture,
                                   queue=t_dequeue - fs.t_ready)
                    latency = t_done - fs.t_capture
                    for k in ("queue", "upload", "stitch", "download"):
                        self.stats.add(k, timings[k])
                    self.stats.add("latency", latency)
                    self._count(stitched=1)
                    with self._lock:
                        self._done_times.append(t_done)
                    result = StitchResult(fs.index, fs, rgb, distance, points, timings, latency, t_done, measured)
                    dropped = self.result_queue.put(("write", result))
                    if dropped > 0:
                        self._count(results_dropped=dropped)
                processed += 1
                if cfg.max_frames is not None and processed >= cfg.max_frames:
                    self.stop("max frames")
                if self._stop.is_set():
                    break
        except KeyboardInterrupt:
            self.stop("interrupted")
        finally:
            self._shutdown(readers, timer, sink_thread)
        return self.snapshot()

    def _shutdown(self, readers, timer, sink_thread) -> None:
        self._stop.set()
        self.set_queue.close()
        finish = getattr(self.stage, "finish", None)
        if finish is not None:  # copies of a set prefetched but never stitched
            finish()
        for t in readers:
            # A reader blocked in a network read returns within the stream's read timeout.
            t.join(timeout=10.0)
        timer.join(timeout=2.0)
        with self._sync_lock:
            if any(t.is_alive() for t in readers):
                for fs in self.sync.flush():
                    self._dispatch(fs)
        leftover = [x for x in self.set_queue.drain() if x is not _END]
        if leftover:
            self._count(dropped_at_stop=len(leftover))
        self.health = self.monitor.sample()
        self.result_queue.put(("status", self.snapshot()), keep=True)
        self.result_queue.put(_END, keep=True)
        sink_thread.join()
        hung = [t.name for t in readers if t.is_alive()]
        if hung:
            log.warning("reader threads still blocked at exit: %s", ", ".join(hung))


def _wants(sink, name: str, index) -> bool:
    """sink.<name>(index) (wants_points, wants_measured), False where the sink has none or it fails."""
    fn = getattr(sink, name, None)
    try:
        return bool(fn(index)) if fn is not None else False
    except Exception:
        return False
