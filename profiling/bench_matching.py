"""The matching cost alone (``uwkernels.sweep.launch_matching``, both references), by thread layout and by
how the other cameras are sampled: float32 or float16 images with the kernel's bilinear, or float16
textures through the texture units.

The published setting (or ``--setting``) with bench_stitch's textured frames; on CUDA each variant's launch
(both references at once, as the stitcher runs it) is captured as a graph and the replays timed. Every
variant's costs are compared with the float32, one-thread-per-candidate costs (reported: the largest and
the mean absolute difference, 0-255).
Run: python -m profiling.bench_matching --device cuda:0 [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np
import warp as wp


def _prepare_and_match(stitcher, frames) -> None:
    """The stitcher's first two stages on the frames: its textures (or images) and the guides' colours, which
    the timed matching reads."""
    stages = dict(stitcher.stages(frames))
    stages["prepare"]()
    stages["match"]()


def run(device: str, setting_name: str, repeats: int, precision: str, sweep_nodes: int = 0):
    from pipeline.stitching import Stitcher
    from profiling.bench_stitch import setting_config, textured_frames
    from profiling.harness import StageTimer
    from uwkernels import coststore, sample, sweep

    rig, cfg = setting_config(setting_name, cost_precision=precision, image_precision="half", sampler="texture",
                              sweep_nodes=sweep_nodes)
    frames = wp.array(textured_frames(rig), dtype=wp.uint8, device=device)
    texture_error = None
    try:
        st = Stitcher(rig, cfg, device).build()
        _prepare_and_match(st, frames)
        wp.synchronize_device(device)
    except Exception as exc:  # the other variants are still worth timing
        texture_error = f"{type(exc).__name__}: {exc}"
        print(f"texture sampler unavailable ({texture_error}); timing the others", file=sys.stderr)
        st = Stitcher(rig, dataclasses.replace(cfg, sampler="kernel"), device).build()
        _prepare_and_match(st, frames)
    # The two image arrays (the stitcher keeps none on CUDA, where its preparation writes the textures).
    sources = {}
    for name, dtype in (("single", wp.vec3), ("half", wp.vec4h)):
        sources[name] = wp.empty((len(rig.cameras), st.height, st.width), dtype=dtype, device=device)
        wp.launch(sample.prepare_images, dim=sources[name].shape, device=device,
                  inputs=[frames, st.inv_gains, st.vignetting, 0], outputs=[sources[name]])
    if texture_error is None:
        sources["texture"] = st.sampled
    dtype = coststore.dtype_of(precision)
    out = coststore.empty(coststore.slice_count(st.costs), *st.costs.shape[1:], dtype, device)  # both references
    timer = StageTimer(device, warmup=3, repeats=repeats)
    is_cuda = wp.get_device(device).is_cuda
    baseline = None
    for images in sources:
        for order in sweep.MATCHING_ORDERS:
            def step(images=sources[images], order=order):  # one launch for the references, as the stitcher
                st.matching_into(images, out, order)

            step()  # compiles
            fn = step
            if is_cuda:
                with wp.ScopedCapture(device=device) as capture:
                    step()
                fn = lambda graph=capture.graph: wp.capture_launch(graph)  # noqa: E731
            record = timer.time(f"{images} images, one thread per {order[:-1]}", fn)
            costs = coststore.decode(out.numpy())
            if baseline is None:
                baseline = costs
            diff = np.abs(costs - baseline)
            record["max_cost_difference"] = float(diff.max())
            record["mean_cost_difference"] = float(diff.mean())
    info = dict(setting=setting_name, matching=cfg.matching_size, candidates=cfg.candidates, cost_precision=precision,
                sweep_nodes=sweep_nodes,
                inputs=f"{len(rig.cameras)}x{rig.cameras[0].width}x{rig.cameras[0].height}", texture_error=texture_error)
    return timer, info


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda:0" if wp.get_cuda_device_count() else "cpu")
    p.add_argument("--setting", default=None, help="a bench_stitch setting (default: published on CUDA, tiny on the CPU)")
    from uwkernels import coststore

    p.add_argument("--precision", default=coststore.DEFAULT_PRECISION, choices=tuple(coststore.PRECISIONS),
                   help=f"cost storage (default {coststore.DEFAULT_PRECISION}, the stitcher's at 32 and 64 candidates)")
    p.add_argument("--sweep-nodes", type=int, default=0, metavar="K",
                   help="the plan's matching pixels: 0, the sweep grid (default), or a sweep table of K nodes")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    wp.init()
    setting = a.setting or ("published" if wp.get_device(a.device).is_cuda else "tiny")
    timer, info = run(a.device, setting, a.repeats, a.precision, a.sweep_nodes)
    print(timer.table())
    for s in timer.results():
        print(f"{s['stage']}: cost difference max {s['max_cost_difference']:.3g}, mean {s['mean_cost_difference']:.3g}")
    if a.json:
        timer.to_json(a.json, setting=info)
    return 0


if __name__ == "__main__":
    sys.exit(main())
