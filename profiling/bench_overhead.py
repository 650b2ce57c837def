"""The frame's time outside its kernels: what a captured graph spends on launches and on the texture fills.

The per-kernel profile (``profile_kernels``) sums the kernels' device time; a frame replayed as a graph
takes longer. This benchmark times, each as its own captured graph replayed (median after warm-up, inputs
on the device), at a ``bench_stitch`` setting:
- ``frame``: the stitcher's whole per-frame sequence;
- ``kernels``: the sum of its kernels' device time (Warp's CUDA activity timing, one frame);
- ``empty_launches``: as many launches of an empty one-thread kernel as the frame makes, in sequence
  (the graph's cost per dependent launch, which no kernel fusion below that count can avoid);
- ``texture_fills``: copies of prepared float16 images into the stitcher's textures
  (``sample.fill_textures``), which the frame no longer makes on CUDA: its preparation writes the textures
  through their surfaces (``sample.prepare_textures``); timed as what that saves;
- ``prepare``: the frame's preparation stage.
Run: python -m profiling.bench_overhead --setting published
"""

from __future__ import annotations

import json
import sys

import numpy as np
import warp as wp

from profiling.harness import StageTimer, launch_timings
from profiling.profile_kernels import frame_parser, frames_of


@wp.kernel(enable_backward=False)
def _empty(out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if i < 0:
        out[0] = 1


def _graph(device, fn):
    fn()  # compile and allocate outside the capture
    with wp.ScopedCapture(device=device) as capture:
        fn()
    return capture.graph


def run(device: str, setting_name: str, repeats: int = 30, frames_kind: str = "textured"):
    """(StageTimer of the four graphs, info dict with the frame's split)."""
    from pipeline.stitching import Stitcher
    from profiling.bench_stitch import setting_config
    from uwkernels import sample

    if not wp.get_device(device).is_cuda:
        raise SystemExit("bench_overhead times CUDA graphs: it needs a CUDA device")
    rig, cfg = setting_config(setting_name)
    stitcher = Stitcher(rig, cfg, device).build()
    wp.copy(stitcher.frame_buffer, wp.array(frames_of(frames_kind, rig, device), dtype=wp.uint8, device=device))
    stages = dict(stitcher.stages(stitcher.frame_buffer))
    stitcher.run_graph()  # compiles and captures the frame's graph
    kernels = launch_timings(lambda: stitcher(stitcher.frame_buffer), 3)
    launches = len(kernels[-1])
    kernel_ms = float(np.median([sum(r.elapsed for r in run) for run in kernels]))
    flag = wp.zeros(1, dtype=wp.int32, device=device)
    # The frame keeps no image array on CUDA (its textures are written directly): the fills copy these.
    images = wp.zeros((len(rig.cameras), stitcher.height, stitcher.width), dtype=wp.vec4h, device=device)

    def empties():
        for _ in range(launches):
            wp.launch(_empty, dim=1, inputs=[flag], device=device)

    graphs = {
        "empty_launches": _graph(device, empties),
        "texture_fills": _graph(device, lambda: sample.fill_textures(stitcher.textures, images)),
        "prepare": _graph(device, stages["prepare"]),
    }
    timer = StageTimer(device, warmup=5, repeats=repeats)
    timer.time("frame", stitcher.run_graph)  # replays the stitcher's own graph
    for name, graph in graphs.items():
        timer.time(name, lambda g=graph: wp.capture_launch(g))
    medians = {r["stage"]: r["median_ms"] for r in timer.results()}
    info = dict(setting=setting_name, frames=frames_kind, sampler=stitcher.config.sampler, launches=launches,
                kernels_ms=round(kernel_ms, 4), frame_ms=medians["frame"],
                outside_kernels_ms=round(medians["frame"] - kernel_ms, 4),
                per_empty_launch_us=round(1e3 * medians["empty_launches"] / launches, 3),
                texture_fills_ms=medians["texture_fills"], prepare_ms=medians["prepare"],
                texture_bytes=int(sum(t.width * t.height * 8 for t in stitcher.textures)))
    return timer, info


def main(argv=None) -> int:
    ap = frame_parser(__doc__, "textured")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    timer, info = run(args.device, args.setting, args.repeats, args.frames)
    print(timer.table())
    print(json.dumps(info))
    if args.json:
        timer.to_json(args.json, info)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
