"""One stitched frame's kernels, for Nsight Compute: what limits each kernel (throughput against the card's
peaks, occupancy, registers, where the warps stall), which the per-kernel times of ``profile_kernels`` do not
say.

The stitcher of ``profiling.bench_stitch`` at a setting, fed ``profile_kernels``' frames (tank or textured),
runs a few frames to compile and warm up, then one frame with the profiler started (``cuProfilerStart``) and
stopped around it, so that ``ncu --profile-from-start off`` measures that frame's launches only. The frame is
launched kernel by kernel (``Stitcher.__call__``), not replayed as a graph: Nsight Compute replays every
kernel many times to read its counters, which a graph's replay would not allow for a single node.
Run (CUDA device, Nsight Compute on the PATH):
    ncu --profile-from-start off --clock-control none --section SpeedOfLight --section Occupancy \
        --section LaunchStats --section WarpStateStats -o frame python -m profiling.ncu_frame --setting published
    ncu --import frame.ncu-rep --page details > frame.txt
    python -m profiling.ncu_frame --summarise frame.txt     # one line per launch (any machine)
"""

from __future__ import annotations

import ctypes
import re
import sys

import warp as wp

from profiling.profile_kernels import frame_parser, frames_of


def _profiler(start: bool) -> None:
    cuda = ctypes.CDLL("libcuda.so.1")
    status = cuda.cuProfilerStart() if start else cuda.cuProfilerStop()
    if status != 0:
        raise RuntimeError(f"cuProfiler{'Start' if start else 'Stop'} returned CUDA error {status}")


# The summary's columns: (heading, the metric's name on the details page).
SUMMARY_METRICS = (
    ("us", "Duration"), ("SM %", "Compute (SM) Throughput"), ("mem %", "Memory Throughput"),
    ("DRAM %", "DRAM Throughput"), ("L2 %", "L2 Cache Throughput"), ("regs", "Registers Per Thread"),
    ("occ %", "Achieved Occupancy"), ("theor %", "Theoretical Occupancy"), ("IPC", "Executed Ipc Active"),
    ("threads/warp", "Avg. Active Threads Per Warp"), ("blocks", "Grid Size"),
)


def summarise(details: str) -> list[dict]:
    """The launches of an ``ncu --page details`` text, in order: kernel name (Warp's hash and suffix dropped)
    and the SUMMARY_METRICS found (None where a section was not collected)."""
    rows = []
    for block in re.split(r"\n  (?=\S+_cuda_kernel_forward)", details)[1:]:
        name = re.sub(r"_[0-9a-f]{8}$", "", block.split()[0].replace("_cuda_kernel_forward", ""))
        row = {"kernel": name}
        for heading, metric in SUMMARY_METRICS:
            m = re.search(re.escape(metric) + r"[ \t]+(?:\S+[ \t]+)?([\d,.]+)[ \t]*\n", block)
            row[heading] = float(m.group(1).replace(",", "")) if m else None
        rows.append(row)
    return rows


def summary_table(rows: list[dict]) -> str:
    """``summarise``'s rows as a Markdown table."""
    heads = ["kernel"] + [h for h, _ in SUMMARY_METRICS]
    lines = ["| " + " | ".join(heads) + " |", "|" + " --- |" * len(heads)]
    for r in rows:
        cells = [r["kernel"]] + ["-" if r[h] is None else f"{r[h]:g}" for h, _ in SUMMARY_METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _print_summary(path: str) -> int:
    """``--summarise``: the table of a details text, or a message naming the file and the problem."""
    try:
        with open(path) as f:
            rows = summarise(f.read())
    except OSError as e:
        print(f"cannot read the Nsight Compute details {path}: {e.strerror}", file=sys.stderr)
        return 2
    if not rows:
        print(f"{path} holds no kernel launch of an 'ncu --page details' report", file=sys.stderr)
        return 2
    print(summary_table(rows))
    return 0


def main(argv=None) -> int:
    ap = frame_parser(__doc__, "tank")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--summarise", metavar="DETAILS.txt", default=None,
                    help="print the one-line-per-launch table of an 'ncu --page details' text instead (any machine)")
    args = ap.parse_args(argv)
    if args.summarise is not None:
        return _print_summary(args.summarise)
    from pipeline.stitching import Stitcher
    from profiling.bench_stitch import setting_config

    if not wp.get_device(args.device).is_cuda:
        print("ncu_frame profiles CUDA kernels: it needs a CUDA device", file=sys.stderr)
        return 2
    rig, cfg = setting_config(args.setting)
    stitcher = Stitcher(rig, cfg, args.device).build()
    frames = wp.array(frames_of(args.frames, rig, args.device), dtype=wp.uint8, device=args.device)
    for _ in range(args.warmup):
        stitcher(frames)
    wp.synchronize_device(args.device)
    with wp.ScopedDevice(args.device):
        _profiler(True)
        stitcher(frames)
        wp.synchronize_device(args.device)
        _profiler(False)
    print(f"profiled one {args.setting} frame ({args.frames}) on {wp.get_device(args.device).name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
