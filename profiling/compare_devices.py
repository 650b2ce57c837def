"""Where two devices' panoramas differ, kernel choice by kernel choice.

The rendered tank seen by the uwa360 rig (cameras scaled by ``--scale``, the frames of
tests/pipeline/test_stitch_accuracy.py by default), stitched on two devices (default: the CPU and cuda:0)
with each combination of the kernel fields (``StitchConfig.image_precision``, ``sampler``,
``matching_order``) in turn. For each: both devices' metrics against the truth, the cells whose distance
only one of them knows, the fractions of the others whose distances agree to 0.1 %, 1 % and 5 %, the
histogram of the disagreeing cells (over 1 %) by panorama row and column band, and the colour differences.
The same kernels on two devices should agree to float rounding; where they do not, this says which choice
parts them (2026-12-23: the texture units' 8-bit weights, profiling/results/2026-12-23-h200/diag.txt).
Run: python -m profiling.compare_devices [--devices cpu cuda:0] [--choice single,kernel,candidates ...]
[--json FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import numpy as np

# (image_precision, sampler, matching_order): the CPU's defaults, the same kernels one cell a thread, the
# float16 images, then the texture units (CUDA's defaults), and those one candidate a thread.
CHOICES = (("single", "kernel", "candidates"), ("single", "kernel", "cells"), ("half", "kernel", "cells"),
           ("half", "texture", "cells"), ("half", "texture", "candidates"))
BANDS = 8  # the histogram's row and column bands


def agreement(a: dict, b: dict) -> dict:
    """How panoramas ``a`` and ``b`` (``Stitcher.stitch_numpy``'s outputs) agree: the fractions of cells
    with a distance in both, in one only and measured (not inpainted) in one only; over the cells with a
    distance in both, the median and largest relative difference and the fractions within 0.1, 1 and 5 %;
    where those over 1 % lie (cells per band of rows and of columns); the colours' fractions within 1 and 3
    levels and their largest difference."""
    da, db = a["distance"], b["distance"]
    both = (da > 0) & (db > 0)
    rel = np.abs(da[both] - db[both]) / da[both]
    ys, xs = np.nonzero(both)
    far = rel > 1e-2
    h, w = da.shape
    diff = np.abs(a["rgb"].astype(int) - b["rgb"].astype(int))
    out = {"both": float(both.mean()), "only_one": float(np.mean((da > 0) != (db > 0))),
           "measured_differ": float(np.mean(a["measured"] != b["measured"]))}
    if rel.size:
        out.update(rel_median=float(np.median(rel)), rel_max=float(rel.max()),
                   **{f"within_{t}": float(np.mean(rel < t)) for t in (1e-3, 1e-2, 5e-2)})
    out.update(far_rows=np.histogram(ys[far], bins=BANDS, range=(0, h))[0].tolist(),
               far_cols=np.histogram(xs[far], bins=BANDS, range=(0, w))[0].tolist(),
               rgb_within_1=float(np.mean(diff <= 1)), rgb_within_3=float(np.mean(diff <= 3)),
               rgb_max=int(diff.max()))
    return out


def scene(scale: float, pano: tuple[int, int]):
    """The uwa360 rig scaled by ``scale``, its frames of the clear-water tank and the truth panorama."""
    from pipeline.presets import make
    from pipeline.rig import Rig
    from pipeline.synth import scenes
    from pipeline.synth.render import SynthSettings
    from profiling import eval_stitch

    rig = Rig([c.scaled(scale) for c in make("uwa360").cameras], name="uwa360")
    renderer, frames = eval_stitch.render(rig, scenes.tank(), SynthSettings(supersample=2, water="clear"), "cpu",
                                          np.eye(4))
    truth = eval_stitch.truth_panorama(renderer, rig.panorama_centre(), *pano, "cpu")
    return rig, frames, truth


def run(devices=("cpu", "cuda:0"), choices=CHOICES, scale: float = 0.12, matching: int = 96,
        candidates: int = 24, pano: tuple[int, int] = (256, 128)) -> list[dict]:
    """One row per choice: the choice, each device's metrics (``eval_stitch.evaluate``, in the order of
    ``devices``) and their ``agreement``."""
    from pipeline.stitching import StitchConfig
    from profiling import eval_stitch

    rig, frames, truth = scene(scale, pano)
    base = StitchConfig(candidates=candidates, matching_size=matching, pano_width=pano[0], pano_height=pano[1])
    rows = []
    for image_precision, sampler, order in choices:
        cfg = dataclasses.replace(base, image_precision=image_precision, sampler=sampler, matching_order=order)
        outs, metrics = [], []
        for dev in devices:
            m, out, _ = eval_stitch.evaluate(rig, frames, *truth, cfg, dev, dev)
            metrics.append(dict(device=dev, **{k: v for k, v in m.items() if isinstance(v, (int, float))}))
            outs.append(out)
        rows.append(dict(choice=dict(image_precision=image_precision, sampler=sampler, matching_order=order),
                         metrics=metrics, agreement=agreement(*outs)))
    return rows


def _parse_choice(text: str) -> tuple[str, str, str]:
    parts = tuple(text.split(","))
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"a choice is IMAGE_PRECISION,SAMPLER,MATCHING_ORDER, got {text!r}")
    return parts


def main(argv=None) -> int:
    import warp as wp

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", nargs=2, default=["cpu", "cuda:0"])
    ap.add_argument("--choice", type=_parse_choice, action="append", default=None,
                    help="IMAGE_PRECISION,SAMPLER,MATCHING_ORDER (repeatable; default: five, see CHOICES)")
    ap.add_argument("--scale", type=float, default=0.12)
    ap.add_argument("--matching", type=int, default=96)
    ap.add_argument("--candidates", type=int, default=24)
    ap.add_argument("--pano", default="256x128", help="WxH")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    try:
        pano = tuple(int(v) for v in args.pano.lower().split("x"))
        if len(pano) != 2:
            raise ValueError
    except ValueError:
        print(f"compare_devices: --pano must be WxH, got {args.pano!r}", file=sys.stderr)
        return 2
    rows = run(tuple(args.devices), tuple(args.choice or CHOICES), args.scale, args.matching, args.candidates, pano)
    for row in rows:
        c, a = row["choice"], row["agreement"]
        print(f"{c['image_precision']} {c['sampler']} {c['matching_order']}:")
        for m in row["metrics"]:
            print(f"  {m['device']}: " + " ".join(f"{k} {m[k]:.5g}"
                                                  for k in ("coverage", "inv_mae", "bad_0.1", "psnr", "ssim")))
        print("  agree: " + " ".join(f"{k} {v}" if isinstance(v, list) else f"{k} {v:.4g}" for k, v in a.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(devices=args.devices, scale=args.scale, matching=args.matching,
                           candidates=args.candidates, pano=list(pano), rows=rows), f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
