"""Per-frame stitching time, by stage, at the published and the full uwa360 settings.

Settings (inputs already on the device, the plan built once, median after warm-up):
- published: four 1216x1216 fisheye inputs, 1024x1024 matching, 32 candidates, 2048x1024 panorama
  (the uwa360 rig's lenses re-centred on a square 1216 px sensor, 110 deg at 600 px);
- full: the uwa360 preset (four 2028x1520 inputs), 1024x1024 matching, 64 candidates, 2048x1024 panorama;
- cpu: the reduced setting for the CPU (uwa360 at scale 0.25, 512x512 matching, 16 candidates, 1024x512).
Run: python -m profiling.bench_stitch --device cuda:0 --setting published
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import warp as wp

from pipeline.argtypes import COST_PRECISION_DEFAULT_TEXT
from pipeline.stitching.options import add_kernel_options, kernel_overrides
from profiling.harness import StageTimer, add_constant_option, set_constants
from uwkernels import coststore

RESULTS_DIR = Path(__file__).resolve().parent / "results"
SETTINGS = {
    "published": dict(size=(1216, 1216), matching=1024, candidates=32, pano=(2048, 1024), scale=None),
    "full": dict(size=(2028, 1520), matching=1024, candidates=64, pano=(2048, 1024), scale=1.0),
    "cpu": dict(size=None, matching=512, candidates=16, pano=(1024, 512), scale=0.25),
    "tiny": dict(size=None, matching=64, candidates=8, pano=(128, 64), scale=0.05),
}


def rig_for(setting: dict):
    from pipeline.presets import make
    from pipeline.rig import Rig

    rig = make("uwa360")
    if setting["scale"] is not None:
        return Rig([c.scaled(setting["scale"]) for c in rig.cameras], name=rig.name)
    w, h = setting["size"]
    cams = []
    for c in rig.cameras:
        p = c.params.copy()
        f_scale = 600.0 / 740.0  # the 110-degree ray at 600 px instead of 740 px
        p[0] *= f_scale
        p[1] *= f_scale
        p[2], p[3] = (w - 1) / 2.0, (h - 1) / 2.0
        cams.append(dataclasses.replace(c, params=p, width=w, height=h))
    return Rig(cams, name=f"uwa360-{w}x{h}")


def setting_config(setting_name: str, **fields):
    """(rig, StitchConfig) of a setting: its rig, matching grid, candidates and panorama, with ``fields``
    (other StitchConfig fields) set."""
    from pipeline.stitching import StitchConfig

    setting = SETTINGS[setting_name]
    cfg = StitchConfig(candidates=setting["candidates"], matching_size=setting["matching"],
                       pano_width=setting["pano"][0], pano_height=setting["pano"][1], **fields)
    return rig_for(setting), cfg


def textured_frames(rig, seed: int = 0) -> np.ndarray:
    """Smooth random texture per camera (uint8 BGR), so that sampling and aggregation see real variation."""
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    for c in rig.cameras:
        noise = rng.uniform(0, 255, size=(c.height // 8 + 1, c.width // 8 + 1, 3)).astype(np.float32)
        out.append(np.clip(cv2.resize(noise, (c.width, c.height), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8))
    return np.stack(out)


def run(device: str, setting_name: str, repeats: int = 20, warmup: int = 3,
        cost_precision: str | None = None, row_bands: int | None = None, **kernel_fields):
    """kernel_fields: StitchConfig's fields of ``stitching.options.KERNEL_FIELDS`` (None: the device's choice)."""
    from pipeline.stitching import Stitcher

    rig, cfg = setting_config(setting_name, cost_precision=cost_precision, **kernel_fields)
    timer = StageTimer(device, warmup=warmup, repeats=repeats)
    stitcher = Stitcher(rig, cfg, device, row_bands=row_bands)
    cfg = stitcher.config  # with the device's kernel choices
    import time

    t0 = time.perf_counter()
    stitcher.build()
    wp.synchronize_device(device)
    plan_s = time.perf_counter() - t0
    frames = wp.array(textured_frames(rig), dtype=wp.uint8, device=device)
    stages = stitcher.stages(frames)
    for _, fn in stages:  # compile everything before timing
        fn()
    wp.synchronize_device(device)

    def whole():
        for _, fn in stages:
            fn()

    total = StageTimer(device, warmup=warmup, repeats=repeats)
    total.time("frame_total", whole)
    wp.copy(stitcher.frame_buffer, frames)
    total.time("frame_graph", lambda: stitcher.run_graph())
    for name, fn in stages:
        timer.time(name, fn)
    info = dict(setting=setting_name, inputs=f"{len(rig.cameras)}x{rig.cameras[0].width}x{rig.cameras[0].height}",
                matching=cfg.matching_size, candidates=cfg.candidates, pano=f"{cfg.pano_width}x{cfg.pano_height}",
                cost_precision=cfg.cost_precision, image_precision=cfg.image_precision, sampler=cfg.sampler,
                matching_order=cfg.matching_order, sweep_nodes=cfg.sweep_nodes, row_bands=stitcher.row_bands,
                plan_build_s=round(plan_s, 3),
                frame_total_ms=total.results()[0]["median_ms"],
                frame_total_p90_ms=total.results()[0]["p90_ms"], frame_graph_ms=total.results()[1]["median_ms"],
                frame_graph_p90_ms=total.results()[1]["p90_ms"])
    return timer, info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0" if wp.is_cuda_available() else "cpu")
    ap.add_argument("--setting", choices=sorted(SETTINGS), default=None)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--cost-precision", choices=tuple(coststore.PRECISIONS), default=None,
                    help=f"storage of the cost volume (StitchConfig.cost_precision; default: "
                         f"{COST_PRECISION_DEFAULT_TEXT})")
    add_kernel_options(ap)
    ap.add_argument("--row-bands", type=int, default=None,
                    help="CPU threads for the banded per-frame kernels (default: the CPU count)")
    ap.add_argument("--json", default=None)
    add_constant_option(ap)
    args = ap.parse_args(argv)
    constants = set_constants(ap, args)
    setting = args.setting or ("published" if wp.get_device(args.device).is_cuda else "cpu")
    timer, info = run(args.device, setting, args.repeats, cost_precision=args.cost_precision,
                      row_bands=args.row_bands, **kernel_overrides(args))
    if constants:
        info["constants"] = constants
    print(timer.table())
    print(json.dumps(info))
    kind = "cpu" if args.device == "cpu" else wp.get_device(args.device).name.replace(" ", "-").lower()
    path = args.json or RESULTS_DIR / f"stitch-{setting}-{kind}.json"
    timer.to_json(path, info)
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
