"""Per-kernel device time of one stitched frame (CUDA activity timing), for the budget in PERFORMANCE.md.

The stitcher of ``profiling.bench_stitch`` at a setting, fed either its smooth random texture or rendered
tank-scene frames (the renderer's synthetic source: real depth structure, so that rasterisation and
inpainting see the holes and discontinuities of a real frame). Every kernel launch of the per-frame
sequence is timed by Warp's CUDA activity timing over ``--repeats`` frames, with any copies and fills it
records between the kernels (on the GPU runs of 2026-12-21 it recorded none: the texture fills are not
among them); the table lists per kernel or copy the launches per frame and the median device time per
frame (all its launches summed); the JSON adds each launch's median (``launch_ms``, in launch order: the
pyramid's levels one by one).
Run: python -m profiling.profile_kernels --setting published --frames tank --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict

import numpy as np
import warp as wp

from pipeline.stitching.options import KERNEL_FIELDS, add_kernel_options, kernel_overrides
from profiling.harness import add_constant_option, launch_timings, set_constants
from uwkernels import coststore


# The device activities timed: kernels (Warp's and the runtime's) and the copies and fills between them.
ACTIVITIES = wp.TIMING_KERNEL | wp.TIMING_KERNEL_BUILTIN | wp.TIMING_MEMCPY | wp.TIMING_MEMSET


def tank_frames(rig, device: str) -> np.ndarray:
    from pipeline.sources import SyntheticStream

    s = SyntheticStream(rig, device, count=1)
    s.open()
    return np.stack(s.read().images)


FRAME_KINDS = ("textured", "tank")  # the frames a profile can stitch (``frames_of``)


def frames_of(kind: str, rig, device: str) -> np.ndarray:
    """The host frames (ncam, H, W, 3) uint8 of a FRAME_KINDS kind: ``bench_stitch``'s smooth random texture
    or the renderer's tank scene (``tank_frames``)."""
    from profiling.bench_stitch import textured_frames

    return tank_frames(rig, device) if kind == "tank" else textured_frames(rig)


def frame_parser(doc: str, frames: str) -> argparse.ArgumentParser:
    """The command line of a script that stitches a setting's frames on a CUDA device: --device, --setting
    and --frames (FRAME_KINDS, default ``frames``)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--setting", default="published")
    ap.add_argument("--frames", choices=FRAME_KINDS, default=frames)
    return ap


def kernel_rows(runs: list) -> tuple[list, float, float]:
    """Per kernel (or copy) of the timed runs (``harness.launch_timings``: per run, its activities in launch
    order): its launches per run, the median over runs of their summed time, and each launch's median in
    launch order (``launch_ms``; from the runs that launched it as often as the first); largest first. Also
    the median of a run's summed time, and of its copies' and fills'."""
    per_run = []
    copies = []
    for results in runs:
        each = defaultdict(list)
        for r in results:
            each[r.name].append(r.elapsed)
        per_run.append(each)
        copies.append(sum(r.elapsed for r in results if r.filter & (wp.TIMING_MEMCPY | wp.TIMING_MEMSET)))
    rows = []
    for name, first in per_run[0].items():
        launches = len(first)
        alike = [e[name] for e in per_run if len(e.get(name, ())) == launches]
        rows.append(dict(kernel=name, launches=launches,
                         median_ms=float(np.median([sum(e.get(name, ())) for e in per_run])),
                         launch_ms=[float(v) for v in np.median(np.array(alike), axis=0)]))
    rows.sort(key=lambda r: -r["median_ms"])
    total = float(np.median([sum(sum(v) for v in e.values()) for e in per_run]))
    return rows, total, float(np.median(copies))


def profile(device: str, setting_name: str, frames_kind: str, repeats: int, config_overrides: dict | None = None):
    from pipeline.stitching import Stitcher
    from profiling.bench_stitch import setting_config

    rig, cfg = setting_config(setting_name, **(config_overrides or {}))
    stitcher = Stitcher(rig, cfg, device).build()
    frames = wp.array(frames_of(frames_kind, rig, device), dtype=wp.uint8, device=device)
    for _ in range(3):
        stitcher(frames)
    wp.synchronize_device(device)
    rows, total, copies = kernel_rows(launch_timings(lambda: stitcher(frames), repeats, ACTIVITIES))
    dist = stitcher.pano_distance.numpy()
    info = dict(setting=setting_name, frames=frames_kind, device=wp.get_device(device).name,
                kernel_total_ms=total, copies_ms=copies, pano_valid_fraction=float((dist > 0).mean()),
                config={k: v for k, v in (config_overrides or {}).items()},
                **{f: getattr(stitcher.config, f) for f in KERNEL_FIELDS})
    return rows, info


def table(rows, info) -> str:
    lines = [f"{info['setting']} / {info['frames']} on {info['device']}: kernels and copies "
             f"{info['kernel_total_ms']:.3f} ms per frame (copies and fills {info['copies_ms']:.3f}), panorama "
             f"distance valid on {100 * info['pano_valid_fraction']:.1f} %",
             f"{'kernel':<48} {'launches':>8} {'ms/frame':>9}"]
    for r in rows:
        lines.append(f"{r['kernel'][:48]:<48} {r['launches']:>8} {r['median_ms']:>9.4f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = frame_parser(__doc__, "tank")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--cost-precision", choices=tuple(coststore.PRECISIONS), default=None,
                    help="StitchConfig.cost_precision (default: the config's)")
    add_kernel_options(ap)
    ap.add_argument("--json", default=None)
    add_constant_option(ap)
    args = ap.parse_args(argv)
    constants = set_constants(ap, args)
    if not wp.get_device(args.device).is_cuda:
        print("profile_kernels needs a CUDA device (Warp's activity timing is CUDA only)", file=sys.stderr)
        return 2
    overrides = kernel_overrides(args)
    if args.cost_precision is not None:
        overrides["cost_precision"] = args.cost_precision
    rows, info = profile(args.device, args.setting, args.frames, args.repeats, overrides)
    if constants:
        info["constants"] = constants
    print(table(rows, info))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(info=info, kernels=rows), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
