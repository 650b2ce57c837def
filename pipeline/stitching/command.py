"""``uw360 stitch`` (folders of rig frames -> panoramas) and ``uw360 remap`` (rectified camera views)."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import Uw360Error
from ..argtypes import DefaultsHelpFormatter, size
from ..sinks import measured_annotation, measured_png
from .options import PUBLISHED_SIZES, add_stitch_options, plan_cache, stitch_config

# The sizes of ``uw360 stitch``: the published setting whatever the device (recorded frames, full quality).
STITCH_DEFAULTS = PUBLISHED_SIZES


def add_parser(sub, fmt=None) -> None:
    import argparse

    fmt = fmt or DefaultsHelpFormatter
    p = sub.add_parser(
        "stitch", formatter_class=fmt, help="stitch folders of rig frames into 360-degree RGB-D panoramas",
        description="Stitch synchronised frames of a fisheye rig into equirectangular colour and distance "
                    "panoramas with the refraction-aware sphere sweep (UWA360CAM IV.C). Input: camN/<frame>.<ext> "
                    "folders (optional camN/mask.png), or one 2x2 mosaic per frame with --mosaic. Output: "
                    "pano/<frame>.png, distance/<frame>.npy (metres from the panorama centre, 0 = unknown; .exr with "
                    "--exr), measured/<frame>.png (255 where the distance was measured by stereo, 0 where it was "
                    "inpainted along the parallax or is unknown), optional PLY point clouds and a Rerun recording.")
    p.add_argument("--rig", required=True, help="rig calibration file or preset name (uwa360, fukushima)")
    p.add_argument("--input", required=True, type=Path, help="folder of frames")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--device", default=None, help="cpu or cuda:0 (default: cuda:0 when present, else cpu)")
    p.add_argument("--mosaic", action="store_true", help="each frame is one 2x2 mosaic image of four cameras")
    p.add_argument("--ply", action="store_true", help="also write ply/<frame>.ply coloured point clouds")
    p.add_argument("--exr", action="store_true", help="write distance maps as OpenEXR instead of .npy")
    p.add_argument("--rerun", type=Path, default=None, help="write a Rerun recording (.rrd)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty output folder")
    add_stitch_options(p.add_argument_group("stitching"), {"": STITCH_DEFAULTS})

    r = sub.add_parser(
        "remap", formatter_class=fmt, help="rectified views of each camera (equirect, perspective, cube map)",
        description="Resample every camera of a rig frame to a rectified view through its exact model (lens and "
                    "housing), with the sampling kernels of the sweep.")
    r.add_argument("--rig", required=True, help="rig calibration file or preset name")
    r.add_argument("--input", required=True, type=Path, help="folder of frames (camN/<frame>.<ext>)")
    r.add_argument("--out", required=True, type=Path, help="output folder")
    r.add_argument("--view", choices=("equirect", "perspective", "cubemap"), default="equirect", help="view type")
    r.add_argument("--size", type=size, default=(1024, 512), metavar="WxH",
                   help="output size (cube map: face size = H; default: 1024x512)")
    r.add_argument("--focal", type=float, default=None, help="perspective focal length in pixels (default: 90 deg wide)")
    r.add_argument("--distance", type=float, default=10.0, help="distance (m) at which view rays meet the scene")
    r.add_argument("--device", default=None, help="cpu or cuda:0")
    r.add_argument("--overwrite", action="store_true", help="write into a non-empty output folder")


def _prepare_out(out: Path, overwrite: bool):
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise Uw360Error(f"{out}: output folder is not empty (use --overwrite)")
    out.mkdir(parents=True, exist_ok=True)


def _rig_with_masks(rig, frameset):
    """Masks found next to the frames (camN/mask.png) apply to cameras whose calibration has none."""
    cams = []
    for cam, mask in zip(rig.cameras, frameset.masks):
        if cam.mask is None and mask is not None:
            cam = dataclasses.replace(cam, mask=str(mask))
        cams.append(cam)
    return dataclasses.replace(rig, cameras=cams)


def run_stitch(args) -> int:
    import cv2

    from ..cli import init_warp, load_rig_arg, resolve_device
    from . import frames as frames_mod
    from .stitcher import Stitcher

    wp = init_warp()
    device = resolve_device(args.device, wp)
    rig = load_rig_arg(args.rig)
    frameset = frames_mod.discover(args.input, len(rig.cameras), args.mosaic)
    rig = _rig_with_masks(rig, frameset)
    cfg = stitch_config(STITCH_DEFAULTS, args)
    _prepare_out(args.out, args.overwrite)
    t0 = time.perf_counter()
    stitcher = Stitcher(rig, cfg, device).build(cache_dir=plan_cache(args))
    wp.synchronize_device(device)
    print(f"plan built in {time.perf_counter() - t0:.2f} s on {device}", file=sys.stderr)
    for sub in ("pano", "distance", "measured") + (("ply",) if args.ply else ()):
        (args.out / sub).mkdir(exist_ok=True)
    rec = None
    if args.rerun is not None:
        import rerun as rr

        rec = rr.RecordingStream("uw360")
        rec.save(str(args.rerun))
        rec.log("pano/measured", measured_annotation(rr), static=True)
    failed = 0
    size = (stitcher.width, stitcher.height)
    for k, name in enumerate(frameset.frames):
        try:
            images = frameset.load(name, size)
        except Uw360Error as exc:
            failed += 1
            print(f"uw360: frame {name} skipped: {exc}", file=sys.stderr)
            continue
        t1 = time.perf_counter()
        out = stitcher.stitch_numpy(images)
        dt = time.perf_counter() - t1
        cv2.imwrite(str(args.out / "pano" / f"{name}.png"), out["rgb"])
        dist = out["distance"].astype(np.float32)
        if args.exr:
            from ..sinks import write_exr

            write_exr(args.out / "distance" / f"{name}.exr", dist)
        else:
            np.save(args.out / "distance" / f"{name}.npy", dist)
        measured = out["measured"]
        cv2.imwrite(str(args.out / "measured" / f"{name}.png"), measured_png(measured))
        valid = dist > 0
        if args.ply:
            from ..ply import write_ply

            write_ply(args.out / "ply" / f"{name}.ply", out["points"][valid], out["rgb"][valid][:, ::-1])
        if rec is not None:
            import rerun as rr

            rec.set_time("frame", sequence=k)
            rec.log("pano/rgb", rr.Image(out["rgb"][..., ::-1]))
            rec.log("pano/distance", rr.DepthImage(dist, meter=1.0))
            rec.log("pano/measured", rr.SegmentationImage(measured.astype(np.uint8)))
            pts = out["points"][valid][::16]
            rec.log("pano/points", rr.Points3D(pts, colors=out["rgb"][valid][::16, ::-1]))
        print(f"[{k + 1}/{len(frameset.frames)}] {name}: {dt * 1e3:.0f} ms, distance known on "
              f"{100 * valid.mean():.1f} % of the panorama (measured on {100 * measured.mean():.1f} %)", file=sys.stderr)
    if failed:
        print(f"uw360: {failed} of {len(frameset.frames)} frames could not be stitched", file=sys.stderr)
        return 1
    print(f"panoramas in {args.out / 'pano'}, distances in {args.out / 'distance'}, "
          f"measured-distance masks in {args.out / 'measured'}")
    return 0


def run_remap(args) -> int:
    import cv2
    import math

    from ..cli import init_warp, load_rig_arg, resolve_device
    from ..geometry import kernel_camera, load_mask
    from . import frames as frames_mod
    from uwkernels import remap as remap_mod
    from uwkernels import sample
    from uwkernels.camera import device_params

    wp = init_warp()
    device = resolve_device(args.device, wp)
    rig = load_rig_arg(args.rig)
    frameset = frames_mod.discover(args.input, len(rig.cameras))
    rig = _rig_with_masks(rig, frameset)
    _prepare_out(args.out, args.overwrite)
    w, h = args.size
    if args.view == "cubemap":
        w = 6 * h
    focal = args.focal if args.focal is not None else 0.5 * (w - 1) / math.tan(math.radians(45.0))
    cams = rig.cameras
    width, height = cams[0].width, cams[0].height
    masks = np.ones((len(cams), height, width), np.uint8)
    for i, c in enumerate(cams):
        m = load_mask(c)
        if m is not None:
            masks[i] = m
    masks_wp = wp.array(masks, dtype=wp.uint8, device=device)
    ones = wp.array(np.ones((len(cams), 3), np.float32), dtype=wp.vec3, device=device)
    vig = wp.zeros((len(cams), 5), dtype=wp.float32, device=device)
    out_img = wp.empty((h, w), dtype=wp.vec3, device=device)
    valid = wp.empty((h, w), dtype=wp.uint8, device=device)
    images = wp.empty((len(cams), height, width), dtype=wp.vec3, device=device)
    for name in frameset.frames:
        try:
            raw = frameset.load(name, (width, height))
        except Uw360Error as exc:
            print(f"uw360: frame {name} skipped: {exc}", file=sys.stderr)
            continue
        wp.launch(sample.prepare_images, dim=images.shape, device=device,
                  inputs=[wp.array(np.stack(raw), dtype=wp.uint8, device=device), ones, vig, 0], outputs=[images])
        for i, cam in enumerate(cams):
            kc = kernel_camera(cam)
            k, hh = device_params(kc, "float32")
            wp.launch(remap_mod.REMAP_KERNELS[(kc.lens, kc.housing)], dim=(h, w), device=device,
                      inputs=[k, hh, float(kc.cos_half_fov), remap_mod.VIEWS[args.view], float(focal), args.distance,
                              i, images, masks_wp], outputs=[out_img, valid])
            rgb = np.clip(out_img.numpy() + 0.5, 0, 255).astype(np.uint8)[..., ::-1]
            (args.out / f"cam{i}").mkdir(exist_ok=True)
            cv2.imwrite(str(args.out / f"cam{i}" / f"{name}_{args.view}.png"), rgb)
    print(f"{args.view} views in {args.out}")
    return 0


def run(args) -> int:
    return run_remap(args) if args.command == "remap" else run_stitch(args)
