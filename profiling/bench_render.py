"""Benchmark: seconds per rig frame of the synthetic renderer (uwkernels.render).

The ``uwa360`` preset (four 220-degree Triple Sphere cameras in one acrylic tube) in the ``tank`` scene,
each camera rendered with S x S sub-pixel samples (every sample: lens unprojection, two refractions
through the tube, a BVH ray cast, a procedural texture, the water model) into buffers allocated once, plus
the ground-truth panorama from the rig centre.

Stages:

- ``rig_frame``: the four cameras of one frame, kernels only (what a sequence costs per frame on the device);
- ``rig_frame_to_host``: the same plus copying images, distances, points and flags back to NumPy;
- ``camera_<name>``: each camera alone;
- ``panorama``: the equirectangular ground truth (2 x height by height of the camera, at most 2048 x 1024).

Run ``python -m profiling.bench_render --device cuda:0`` (full 2028 x 1520) or ``--device cpu`` (256 x 192
by default). CPU numbers use one thread per row band (``--row-bands``, default: the CPU count).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import warp as wp

from pipeline import argtypes
from profiling.harness import StageTimer

PRESET = "uwa360"
SCENE = "tank"
WARMUP = 2
DEFAULT_REPEATS = 10
DEFAULT_SUPERSAMPLE = 4
CPU_DEFAULT_SIZE = (256, 192)
CUDA_DEFAULT_SIZE = (2028, 1520)
RESULTS_DIR = Path(__file__).resolve().parent / "results"


def device_kind(device) -> str:
    """A short file-name tag of the device: "cpu", "h100", "h200", or a slug of the CUDA device's name."""
    dev = wp.get_device(device)
    if not dev.is_cuda:
        return "cpu"
    match = re.search(r"\b([A-Z]{1,2}\d{2,4}[A-Z]?)\b", dev.name)
    if match:
        return match.group(1).lower()
    return re.sub(r"[^a-z0-9]+", "-", dev.name.lower().replace("nvidia", "")).strip("-") or "cuda"


def build(device, size, supersample: int, water: str = "clear", row_bands=None):
    """The renderer of the benchmark, built (scene uploaded, buffers allocated)."""
    from pipeline.rig import load_rig
    from pipeline.synth import render, scenes

    rig = load_rig(PRESET)
    masks = None
    if tuple(size) != (rig.cameras[0].width, rig.cameras[0].height):
        rig, masks = render.resize_rig(rig, *size)
    settings = render.SynthSettings(supersample=supersample, water=water)
    scene = scenes.make_scene(SCENE)
    return render.SceneRenderer(scene, rig, settings, device=str(device), masks=masks, row_bands=row_bands).build()


def run(device, size, supersample: int = DEFAULT_SUPERSAMPLE, repeats: int = DEFAULT_REPEATS, row_bands=None):
    """Time the stages on ``device``; returns (StageTimer, setting dict)."""
    from pipeline.synth import render

    wp.init()
    device = wp.get_device(device)
    r = build(device, size, supersample, row_bands=row_bands)
    T = np.eye(4)
    pano_w, pano_h = render.default_panorama_size(r.rig)
    cams = r.rig.cameras
    pixels = sum(c.width * c.height for c in cams)
    timer = StageTimer(device, warmup=WARMUP, repeats=repeats)
    timer.time("rig_frame", lambda: r.launch_cameras(T, 0))
    timer.time("rig_frame_to_host", lambda: r.render_cameras(T, 0))
    from uwkernels import render as kr

    for i, (c, kc) in enumerate(zip(cams, r.kernel_cameras)):
        def one(i=i, kc=kc):
            kr.render_camera(kc, T @ c.T_rig_cam, r.scene_arrays, r.options, mask=r.mask_arrays[i],
                             out=r.buffers[i], device=device, row_bands=r.row_bands)
        timer.time(f"camera_{c.name}", one)
    timer.time("panorama", lambda: r.launch_panorama(T, pano_w, pano_h))
    frame_ms = next(s["median_ms"] for s in timer.results() if s["stage"] == "rig_frame")
    setting = {
        "benchmark": "render", "rig": PRESET, "scene": SCENE, "cameras": [c.name for c in cams],
        "width": cams[0].width, "height": cams[0].height, "supersample": supersample, "water": "clear",
        "triangles": int(len(r.scene.faces)), "spheres": int(len(r.scene.spheres)),
        "panorama": [pano_w, pano_h],
        "samples_per_frame": pixels * supersample * supersample,
        "seconds_per_rig_frame": frame_ms / 1e3,
        "msamples_per_s": pixels * supersample * supersample / (frame_ms * 1e3),
        "row_bands": r.row_bands if not device.is_cuda else None,
        "warmup": WARMUP, "repeats": repeats,
    }
    return timer, setting


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m profiling.bench_render",
        description="Seconds per rig frame of the synthetic renderer: the uwa360 preset in the tank scene.")
    parser.add_argument("--device", default=None, help='Warp device (default: "cuda:0" when available, else "cpu")')
    parser.add_argument("--size", type=argtypes.size, default=None,
                        help=f"camera size WxH (default: {CUDA_DEFAULT_SIZE[0]}x{CUDA_DEFAULT_SIZE[1]} on CUDA, "
                             f"{CPU_DEFAULT_SIZE[0]}x{CPU_DEFAULT_SIZE[1]} on the CPU)")
    parser.add_argument("--supersample", type=int, default=DEFAULT_SUPERSAMPLE,
                        help=f"S x S samples per pixel (default: {DEFAULT_SUPERSAMPLE})")
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help=f"timed runs per stage (default: {DEFAULT_REPEATS})")
    parser.add_argument("--row-bands", type=int, default=None, help="CPU threads per launch (default: the CPU count)")
    parser.add_argument("--json", default=None, help="output JSON (default: profiling/results/render-<device kind>.json)")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.supersample < 1:
        parser.error("--repeats and --supersample must be at least 1")

    from pipeline.cli import init_warp, resolve_device
    from pipeline.errors import Uw360Error

    init_warp()
    try:
        device = resolve_device(args.device, wp)
    except Uw360Error as exc:
        parser.error(str(exc))
    is_cuda = wp.get_device(device).is_cuda
    size = args.size or (CUDA_DEFAULT_SIZE if is_cuda else CPU_DEFAULT_SIZE)
    timer, setting = run(device, size, args.supersample, args.repeats, row_bands=args.row_bands)
    print(timer.table())
    print(f"{setting['seconds_per_rig_frame']:.4f} s per rig frame ({len(setting['cameras'])} cameras "
          f"{size[0]}x{size[1]}, supersample {args.supersample}: {setting['msamples_per_s']:.0f} Msamples/s)")
    if not is_cuda:
        print(f"note: CPU run with {setting['row_bands']} row bands on {os.cpu_count()} cores", file=sys.stderr)
    path = Path(args.json) if args.json else RESULTS_DIR / f"render-{device_kind(device)}.json"
    print(f"wrote {timer.to_json(path, setting)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
