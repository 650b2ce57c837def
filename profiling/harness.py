"""Stage timing for benchmarks, on CPU and CUDA devices.

A :class:`StageTimer` runs each stage a few times to warm up (module load, kernel compilation and
allocation stay out of the numbers), then times it ``repeats`` times and keeps robust statistics:

- on a CUDA device each run is bracketed by two timing events recorded on the device's current stream
  (``wp.get_stream(device)``), so the numbers are device time of the work queued on that stream;
- on the CPU each run is bracketed by ``wp.synchronize_device`` and read with ``time.perf_counter``.

Example::

    timer = StageTimer("cuda:0")
    timer.time("remap", lambda: remap(src, table, dst), bytes_moved=src_bytes + table_bytes + dst_bytes)
    print(timer.table())
    timer.to_json(path, setting={"width": 2048, "height": 1024})

Rerun is imported only inside :meth:`StageTimer.log_to_rerun`, so this module works where Rerun is not
installed.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import time as _time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import warp as wp

__all__ = ["StageTimer", "device_name", "summarize"]

# Entity path under which log_to_rerun writes one scalar time series per stage.
RERUN_TIMINGS_PATH = "timings"

# 1 GB/s = 1e9 bytes per second (decimal, as bandwidth datasheets quote it).
BYTES_PER_GB = 1.0e9
FLOPS_PER_GFLOP = 1.0e9


def device_name(device: Any) -> str:
    """Describe a Warp device for reports: ``"cpu"`` or ``"cuda:0 (NVIDIA H100 80GB HBM3)"``.

    Args:
        device: Anything ``wp.get_device`` accepts (``"cpu"``, ``"cuda:0"``, a ``wp.context.Device``).
    """
    dev = wp.get_device(device)
    if dev.is_cuda:
        return f"{dev.alias} ({dev.name})"
    return dev.alias


def add_constant_option(ap) -> None:
    """``--set MODULE.NAME=VALUE`` (repeatable) on an argparse parser: a module constant that the per-frame
    code reads when it runs (``sweep.GUIDES_IN_MATCHING``, ``depth.VERTICES_IN_SELECTION``, the stitcher's
    ``INPAINT_WITH_BLEND``, ...), set before the benchmark (``set_constants``), so that one tree times its
    variants."""
    ap.add_argument("--set", action="append", default=[], metavar="MODULE.NAME=VALUE",
                    help="set a module constant before the run (e.g. uwkernels.sweep.GUIDES_IN_MATCHING=0); "
                         "only those read at run time, not those compiled into a kernel; repeatable")


def apply_constants(settings: Sequence[str]) -> dict[str, Any]:
    """Set each ``MODULE.NAME=VALUE`` of ``settings`` (VALUE a Python literal); {MODULE.NAME: value}.
    ValueError naming the setting where it is malformed, the module does not import, or the module has no
    such constant (a typo must not time the default under another name)."""
    import ast
    import importlib

    applied = {}
    for item in settings:
        target, sep, text = item.partition("=")
        module_name, dot, name = target.strip().rpartition(".")
        if not sep or not dot or not name:
            raise ValueError(f"--set {item!r}: expected MODULE.NAME=VALUE")
        try:
            value = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            raise ValueError(f"--set {item!r}: the value {text!r} is no Python literal") from None
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise ValueError(f"--set {item!r}: cannot import {module_name}: {exc}") from None
        if not hasattr(module, name):
            raise ValueError(f"--set {item!r}: {module_name} has no constant {name}")
        setattr(module, name, value)
        applied[target.strip()] = value
    return applied


def set_constants(ap, args) -> dict[str, Any]:
    """``apply_constants`` of the ``--set`` items of parsed ``args``, a bad one reported as ``ap``'s usage
    error."""
    try:
        return apply_constants(args.set)
    except ValueError as exc:
        ap.error(str(exc))


def launch_timings(fn: Callable[[], Any], repeats: int, cuda_filter: int = wp.TIMING_KERNEL) -> list[list]:
    """Warp's CUDA activity timing of ``repeats`` runs of ``fn`` (warm it up first): per run, the list of
    its timed activities (``wp.timing_end``'s results: kernels by default, ``cuda_filter`` for others), in
    the order they ran."""
    runs = []
    for _ in range(repeats):
        wp.timing_begin(cuda_filter=cuda_filter, synchronize=True)
        fn()
        runs.append(wp.timing_end(synchronize=True))
    return runs


def summarize(times_ms: Sequence[float]) -> dict[str, float]:
    """Statistics of a list of run times in milliseconds.

    Percentiles use linear interpolation between order statistics (NumPy's default), so for 11 samples
    1..11 the p10 is 2, the median 6 and the p90 10.

    Returns:
        dict with ``median_ms``, ``p10_ms``, ``p90_ms``, ``min_ms``, ``max_ms``, ``mean_ms``.
    """
    samples = np.asarray(times_ms, dtype=np.float64)
    if samples.ndim != 1 or samples.size == 0:
        raise ValueError(f"summarize needs a non-empty 1-D sequence of times, got shape {samples.shape}")
    p10, median, p90 = np.percentile(samples, [10.0, 50.0, 90.0])
    return {
        "median_ms": float(median),
        "p10_ms": float(p10),
        "p90_ms": float(p90),
        "min_ms": float(samples.min()),
        "max_ms": float(samples.max()),
        "mean_ms": float(samples.mean()),
    }


def _cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo on Linux, else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _host_info() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


class StageTimer:
    """Time named stages on one Warp device and report medians, spread and achieved bandwidth.

    Args:
        device: The Warp device the stages run on (``"cpu"``, ``"cuda:0"``, ...).
        warmup: Untimed runs before timing each stage (>= 0).
        repeats: Timed runs per stage (>= 1); the statistics are over these runs.
    """

    def __init__(self, device: Any, warmup: int = 3, repeats: int = 20):
        if int(warmup) != warmup or warmup < 0:
            raise ValueError(f"warmup must be a non-negative integer, got {warmup!r}")
        if int(repeats) != repeats or repeats < 1:
            raise ValueError(f"repeats must be a positive integer, got {repeats!r}")
        self.device = wp.get_device(device)
        self.warmup = int(warmup)
        self.repeats = int(repeats)
        self._stages: list[dict[str, Any]] = []

    # --- timing -------------------------------------------------------------------------------------

    def time(
        self,
        name: str,
        fn: Callable[[], Any],
        *,
        bytes_moved: float | None = None,
        flops: float | None = None,
    ) -> dict[str, Any]:
        """Run ``fn()`` ``warmup`` times untimed, then ``repeats`` times timed, and record the stage.

        ``fn`` takes no arguments and should only queue work on the timer's device (and its current
        stream, on CUDA): on CUDA, host time spent inside ``fn`` that does not delay the stream is not
        counted.

        Args:
            name: Stage name, unique within this timer.
            fn: The work of one run.
            bytes_moved: Fewest bytes one run must move through device memory (inputs read once plus
                outputs written once); gives ``gb_per_s`` from the median.
            flops: Floating-point operations of one run; gives ``gflop_per_s`` from the median.

        Returns:
            The stage's record (also kept for :meth:`results`): ``stage``, ``repeats``, ``warmup``,
            the statistics of :func:`summarize`, ``samples_ms``, ``bytes_moved``, ``gb_per_s``,
            ``flops``, ``gflop_per_s`` (the last four ``None`` when not given).
        """
        if any(s["stage"] == name for s in self._stages):
            raise ValueError(f"stage {name!r} was already timed by this StageTimer")
        if not callable(fn):
            raise TypeError(f"fn for stage {name!r} must be callable, got {type(fn).__name__}")
        for label, value in (("bytes_moved", bytes_moved), ("flops", flops)):
            if value is not None and value < 0:
                raise ValueError(f"{label} for stage {name!r} must be >= 0, got {value!r}")

        for _ in range(self.warmup):
            fn()
        if self.device.is_cuda:
            samples = self._time_cuda(fn)
        else:
            samples = self._time_cpu(fn)

        stats = summarize(samples)
        seconds = stats["median_ms"] * 1.0e-3
        record: dict[str, Any] = {
            "stage": name,
            "repeats": self.repeats,
            "warmup": self.warmup,
            **stats,
            "samples_ms": samples,
            "bytes_moved": None if bytes_moved is None else float(bytes_moved),
            "gb_per_s": None,
            "flops": None if flops is None else float(flops),
            "gflop_per_s": None,
        }
        if seconds > 0.0:
            if bytes_moved is not None:
                record["gb_per_s"] = float(bytes_moved) / seconds / BYTES_PER_GB
            if flops is not None:
                record["gflop_per_s"] = float(flops) / seconds / FLOPS_PER_GFLOP
        self._stages.append(record)
        return record

    def _time_cpu(self, fn: Callable[[], Any]) -> list[float]:
        samples = []
        for _ in range(self.repeats):
            wp.synchronize_device(self.device)
            start = _time.perf_counter()
            fn()
            wp.synchronize_device(self.device)
            samples.append((_time.perf_counter() - start) * 1.0e3)
        return samples

    def _time_cuda(self, fn: Callable[[], Any]) -> list[float]:
        # All events are recorded first and read once at the end, so no host synchronisation sits
        # between runs and the stream stays busy as it would in the pipeline.
        stream = wp.get_stream(self.device)
        pairs = [
            (wp.Event(self.device, enable_timing=True), wp.Event(self.device, enable_timing=True))
            for _ in range(self.repeats)
        ]
        wp.synchronize_device(self.device)
        for start, end in pairs:
            stream.record_event(start)
            fn()
            stream.record_event(end)
        wp.synchronize_device(self.device)
        return [float(wp.get_event_elapsed_time(start, end, synchronize=False)) for start, end in pairs]

    # --- reporting ----------------------------------------------------------------------------------

    def results(self) -> list[dict[str, Any]]:
        """The records of all timed stages, in the order they were timed (copies)."""
        return [dict(s, samples_ms=list(s["samples_ms"])) for s in self._stages]

    def table(self) -> str:
        """An aligned text table: stage, median / p10 / p90 in ms, share of the summed medians, GB/s.

        A GFLOP/s column is added when any stage was given ``flops``.
        """
        total = sum(s["median_ms"] for s in self._stages)
        with_flops = any(s["gflop_per_s"] is not None for s in self._stages)
        header = ["stage", "median ms", "p10 ms", "p90 ms", "share %", "GB/s"]
        if with_flops:
            header.append("GFLOP/s")
        rows = []
        for s in self._stages:
            share = 100.0 * s["median_ms"] / total if total > 0.0 else 0.0
            row = [
                s["stage"],
                f"{s['median_ms']:.4f}",
                f"{s['p10_ms']:.4f}",
                f"{s['p90_ms']:.4f}",
                f"{share:.1f}",
                "-" if s["gb_per_s"] is None else f"{s['gb_per_s']:.2f}",
            ]
            if with_flops:
                row.append("-" if s["gflop_per_s"] is None else f"{s['gflop_per_s']:.2f}")
            rows.append(row)
        total_row = ["total", f"{total:.4f}", "", "", "100.0" if self._stages else "", ""]
        if with_flops:
            total_row.append("")
        rows.append(total_row)

        widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

        def fmt(cells: list[str]) -> str:
            # Stage names left-aligned, numbers right-aligned.
            return "  ".join(
                c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))
            ).rstrip()

        rule = "  ".join("-" * w for w in widths)
        title = f"{device_name(self.device)}, warmup {self.warmup}, repeats {self.repeats}"
        lines = [title, fmt(header), rule, *(fmt(r) for r in rows[:-1]), rule, fmt(rows[-1])]
        return "\n".join(lines)

    def to_json(self, path: str | os.PathLike, setting: dict[str, Any], extra: dict[str, Any] | None = None) -> Path:
        """Write the results as JSON and return the path.

        The file holds ``device`` (:func:`device_name`), ``warp`` (version), ``host`` (platform, CPU
        model and count, Python and NumPy versions), ``setting`` (the caller's description of what was
        run: sizes, options; must be JSON-serialisable), ``stages`` (:meth:`results`) and ``timestamp``
        (ISO 8601, UTC), and the keys of ``extra`` (further results of the caller; JSON-serialisable).
        Parent folders are created.
        """
        extra = dict(extra or {})
        doc = {
            "device": device_name(self.device),
            "warp": wp.__version__,
            "host": _host_info(),
            "setting": dict(setting),
            "stages": self.results(),
            "timestamp": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        }
        clash = sorted(set(doc) & set(extra))
        if clash:
            raise ValueError(f"extra keys {clash} would replace the report's own")
        doc.update(extra)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(doc, indent=2)  # serialise before opening: a bad setting leaves no file
        path.write_text(text + "\n", encoding="utf-8")
        return path

    def log_to_rerun(self, recording: Any, *, sequence: int | None = None) -> None:
        """Log each stage's median (ms) as ``rr.Scalars`` under ``timings/<stage>``.

        Args:
            recording: A ``rerun.RecordingStream`` (with a sink set by the caller).
            sequence: If given, the values are logged at this step of the ``bench_run`` timeline, so
                several runs form a time series.
        """
        import rerun as rr  # here, not at module level: the GPU machines have no Rerun

        if sequence is not None:
            recording.set_time("bench_run", sequence=int(sequence))
        for s in self._stages:
            entity = f"{RERUN_TIMINGS_PATH}/{rr.escape_entity_path_part(s['stage'])}"
            recording.log(entity, rr.Scalars(s["median_ms"]))
