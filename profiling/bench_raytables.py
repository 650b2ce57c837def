"""Benchmark: the float32 ray tables of the ``uwa360`` preset.

Four Triple Sphere cameras of 2028x1520 pixels (at scale 1) in one acrylic tube: every pixel is unprojected
by the lens, traced through the tube wall (two refractions) and written as water-ray origin, direction and
Plucker moment (three vec3 float32) plus a valid byte, into RayTable outputs allocated once.

Stages:

- ``raytables_uwa360``: all four cameras, one launch each (what a plan build or a calibration update costs);
- ``raytable_<camera>``: each camera alone.

``bytes_moved`` is what one run writes: H * W * (3 * 12 + 1) bytes per camera (the kernels read only their
parameters). Run with ``python -m profiling.bench_raytables`` or ``uw360 bench raytables``. On the CPU the
cameras are shrunk to scale 0.25 by default, and CPU numbers are for ratios only: Warp's CPU backend runs a
kernel on one thread.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import warp as wp

from profiling.harness import StageTimer

PRESET = "uwa360"
STAGE_ALL = f"raytables_{PRESET}"
STAGE_CAMERA = "raytable_{name}"
DTYPE = "float32"
VEC3_F32_BYTES = 12  # origin, direction and moment are each one vec3 of float32
VALID_BYTES = 1  # uint8 per pixel
BYTES_PER_PIXEL = 3 * VEC3_F32_BYTES + VALID_BYTES
WARMUP = 3
DEFAULT_REPEATS = 20
CPU_DEFAULT_SCALE = 0.25
CUDA_DEFAULT_SCALE = 1.0
RESULTS_DIR = Path(__file__).resolve().parent / "results"
CPU_NOTE = ("note: CPU numbers are for ratios only (Warp's CPU backend runs each kernel on one thread); "
            f"the CPU default scale is {CPU_DEFAULT_SCALE:g}")


def default_scale(device) -> float:
    return CUDA_DEFAULT_SCALE if wp.get_device(device).is_cuda else CPU_DEFAULT_SCALE


def cameras(scale: float = 1.0):
    """The preset's cameras at ``scale`` (pipeline.rig.Camera list)."""
    from pipeline.presets import make

    return [c.scaled(scale) for c in make(PRESET).cameras]


def setting(scale: float, repeats: int) -> dict:
    """The JSON ``setting`` of a run: what was timed, at which size."""
    cams = cameras(scale)
    return {
        "benchmark": "raytables",
        "rig": PRESET,
        "cameras": [c.name for c in cams],
        "scale": scale,
        "width": cams[0].width,
        "height": cams[0].height,
        "dtype": DTYPE,
        "lens": cams[0].model,
        "housing": None if cams[0].housing is None else cams[0].housing.shape,
        "bytes_per_pixel": BYTES_PER_PIXEL,
        "warmup": WARMUP,
        "repeats": repeats,
    }


def run(device, repeats: int = DEFAULT_REPEATS, scale: float = 1.0) -> StageTimer:
    """Time the ray tables of the uwa360 preset on ``device``; returns the StageTimer with the stages
    ``raytables_uwa360`` (all cameras) and ``raytable_cam0`` ... ``raytable_cam3``."""
    from pipeline.geometry import kernel_camera
    from uwkernels.camera import RayTable, ray_table
    from uwkernels.types import float_types

    wp.init()
    device = wp.get_device(device)
    vec3 = float_types(DTYPE)["vec3"]
    cams = cameras(scale)
    kcams = [kernel_camera(c) for c in cams]
    outs = []
    for c in cams:
        shape = (c.height, c.width)
        outs.append(RayTable(wp.empty(shape, dtype=vec3, device=device), wp.empty(shape, dtype=vec3, device=device),
                             wp.empty(shape, dtype=vec3, device=device), wp.empty(shape, dtype=wp.uint8, device=device)))
    per_camera_bytes = [c.width * c.height * BYTES_PER_PIXEL for c in cams]

    def all_cameras():
        for k, out in zip(kcams, outs):
            ray_table(k, device, DTYPE, out=out)

    timer = StageTimer(device, warmup=WARMUP, repeats=repeats)
    timer.time(STAGE_ALL, all_cameras, bytes_moved=sum(per_camera_bytes))
    for c, k, out, nbytes in zip(cams, kcams, outs, per_camera_bytes):
        timer.time(STAGE_CAMERA.format(name=c.name), lambda k=k, out=out: ray_table(k, device, DTYPE, out=out),
                   bytes_moved=nbytes)
    return timer


def device_kind(device) -> str:
    """A short file-name tag of the device: "cpu", "h100", "h200", or the CUDA device's name as a slug."""
    dev = wp.get_device(device)
    if not dev.is_cuda:
        return "cpu"
    name = dev.name
    match = re.search(r"\b([A-Z]{1,2}\d{2,4}[A-Z]?)\b", name)  # H100, H200, A100, L40S, ...
    if match:
        return match.group(1).lower()
    return re.sub(r"[^a-z0-9]+", "-", name.lower().replace("nvidia", "")).strip("-") or "cuda"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m profiling.bench_raytables",
        description="Time the float32 ray tables of the uwa360 preset (4 cameras, 2028x1520 at scale 1). "
                    "CPU numbers are for ratios only.")
    parser.add_argument("--device", default=None,
                        help='Warp device (default: "cuda:0" when available, else "cpu")')
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help=f"timed runs per stage (default: {DEFAULT_REPEATS})")
    parser.add_argument("--scale", type=float, default=None,
                        help=f"image scale (default: {CPU_DEFAULT_SCALE:g} on the CPU, {CUDA_DEFAULT_SCALE:g} on CUDA)")
    parser.add_argument("--json", default=None,
                        help="output JSON file (default: profiling/results/raytables-<device kind>.json)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    if args.scale is not None and not args.scale > 0.0:
        parser.error(f"--scale must be positive, got {args.scale}")

    from pipeline.cli import init_warp, resolve_device
    from pipeline.errors import Uw360Error

    init_warp()
    try:
        device = resolve_device(args.device, wp)
    except Uw360Error as exc:
        parser.error(str(exc))
    scale = default_scale(device) if args.scale is None else args.scale
    if not wp.get_device(device).is_cuda:
        print(CPU_NOTE, file=sys.stderr)
    timer = run(device, args.repeats, scale=scale)
    print(timer.table())
    path = Path(args.json) if args.json else RESULTS_DIR / f"raytables-{device_kind(device)}.json"
    print(f"wrote {timer.to_json(path, setting(scale, args.repeats))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
