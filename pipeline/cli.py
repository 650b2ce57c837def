"""The ``uw360`` command line.

Subcommands (``uw360 COMMAND --help`` explains each option):

- ``uw360 demo``: ray tables, refraction and coverage of a rig (the ``uwa360`` preset by default) written as
  PNG images, the rig as JSON and a Rerun recording. Needs no GPU, no data and no server.
- ``uw360 bench raytables``: times the ray tables of the ``uwa360`` preset (profiling/bench_raytables.py).
- ``uw360 bench stitch``: times the per-frame stitching by stage (profiling/bench_stitch.py).
- ``uw360 rig show FILE|PRESET`` and ``uw360 rig convert IN OUT --format FORMAT``.

Exit codes: 0 success, 2 usage or input error (printed as one line ``uw360: error: ...``), 130 interrupted.
Warp and Rerun are imported inside the commands, so ``uw360 --help`` and the ``rig`` commands start fast.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import re
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from .errors import Uw360Error
from .argtypes import COST_PRECISION_DEFAULT_TEXT, COST_PRECISIONS
from .argtypes import positive_float as _positive_float, positive_int as _positive_int, device as _device
from .stitching.options import add_kernel_options, kernel_overrides

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, the shell convention

DEFAULT_RIG = "uwa360"
DEFAULT_DEMO_OUT = "uw360-demo"
# Warp's CPU backend runs kernels on one thread: the demo and the benchmark shrink the images there.
CPU_DEFAULT_SCALE = 0.25
CUDA_DEFAULT_SCALE = 1.0
# The coverage panorama: equirectangular, this size at --scale 1, seen from the rig origin.
COVERAGE_WIDTH_PX, COVERAGE_HEIGHT_PX = 2048, 1024
# Distance of the test points of the coverage map from the rig origin. Refraction and the offsets of the
# cameras make coverage depend on distance; 2 m is a typical working distance of the UWA360CAM.
COVERAGE_DISTANCE_M = 2.0
# Coverage colours (RGB) for 0, 1, 2, 3, 4 cameras; 5 or more are white.
COVERAGE_COLOURS_RGB = np.array(
    [[0, 0, 0], [200, 40, 40], [255, 190, 0], [60, 200, 60], [80, 200, 255], [255, 255, 255]], dtype=np.uint8
)
COVERAGE_COLOUR_NAMES = ("black", "red", "amber", "green", "blue", "white")
# Water rays drawn in the Rerun recording: about this many across each camera's width, this long.
ARROWS_ACROSS = 24
ARROW_LENGTH_M = 0.05
CAMERA_CENTRE_RADIUS_M = 0.004
# Colour images bigger than this are JPEG-compressed in the recording (a full-size demo stays small).
RERUN_JPEG_ABOVE_PX = 1_000_000
RERUN_JPEG_QUALITY = 90
# Refraction PNGs get a printed legend only where the text fits.
LEGEND_MIN_WIDTH_PX = 256

NO_CUDA_MESSAGE = "no CUDA device: running on the CPU"
# Printed by Warp's native library at start-up on machines without a CUDA driver; the CLI says it once itself.
_WARP_NO_DRIVER_LINE = "Could not find or load the NVIDIA CUDA driver"

RIG_FORMATS = ("native", "basalt", "kalibr", "opencv")
# The settings of profiling/bench_stitch.py (its SETTINGS keys; a test checks they agree), named here so that
# building the parser imports neither Warp nor the profiling package.
BENCH_STITCH_SETTINGS = ("published", "full", "cpu", "tiny")

# Subcommands defined next to the code they drive (add_parser(subparsers) and run(args) in each).
COMMAND_MODULES = ("pipeline.synth.command", "pipeline.calibration.command", "pipeline.stitching.command",
                   "pipeline.rsfm.command", "pipeline.live")


# ------------------------------------------------------------------------------------------- helpers


def scaled_mask(cam, width: int, height: int) -> np.ndarray | None:
    """The mask of ``cam`` (full size) resized to ``width`` x ``height`` (nearest neighbour), or None."""
    from .geometry import load_mask

    mask = load_mask(cam)
    if mask is None or mask.shape == (height, width):
        return mask
    import cv2

    return cv2.resize(mask, (width, height), interpolation=cv2.INTER_NEAREST)


def init_warp(verbose: bool = False):
    """Import and initialise Warp once, quietly unless ``verbose``; returns the ``warp`` module.

    Warp's native library prints its own "no CUDA driver" warning on machines without a GPU; it is held
    back here because the CLI says "no CUDA device: running on the CPU" once, where the device is chosen.
    Everything else Warp prints at start-up is passed on.
    """
    import warp as wp

    if not verbose:
        wp.config.log_level = wp.LOG_WARNING
    with _filtered_stderr(() if verbose else (_WARP_NO_DRIVER_LINE,)):
        wp.init()
    return wp


@contextlib.contextmanager
def _filtered_stderr(drop: tuple[str, ...]):
    """Capture what is written to file descriptor 2 (native code included) and pass on the lines that
    contain none of ``drop``."""
    if not drop:
        yield
        return
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no usable descriptor 2 (an embedding host): nothing to filter
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            for line in tmp.read().decode("utf-8", errors="replace").splitlines(keepends=True):
                if not any(d in line for d in drop):
                    sys.stderr.write(line)
            sys.stderr.flush()


def resolve_device(requested: str | None, wp) -> str:
    """The Warp device alias to run on: ``requested``, or "cuda:0" when Warp sees CUDA, else "cpu" (said
    once on stderr). Raises Uw360Error for a device Warp does not have."""
    if requested is None:
        if wp.is_cuda_available():
            return "cuda:0"
        print(NO_CUDA_MESSAGE, file=sys.stderr)
        return "cpu"
    name = "cuda:0" if requested == "cuda" else requested
    available = [d.alias for d in wp.get_devices()]
    if name not in available:
        raise Uw360Error(f"device {requested!r} is not available; Warp sees: {', '.join(available)}")
    return name


def default_scale(device: str) -> float:
    return CPU_DEFAULT_SCALE if device == "cpu" else CUDA_DEFAULT_SCALE


def load_rig_arg(spec: str):
    """A rig from a ``--rig``-style argument: a preset name or a calibration file (any format load_rig reads)."""
    from . import presets
    from .rig import load_rig

    if spec in presets.PRESETS:
        return load_rig(spec)
    path = Path(spec).expanduser()
    if not path.exists():
        raise Uw360Error(f"{spec}: no such file, and not a preset name (presets: {', '.join(presets.PRESETS)})")
    return load_rig(path)


def _safe_name(name: str) -> str:
    """A camera name usable in a file name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name) or "cam"


def _write_png(path: Path, image_rgb_or_gray: np.ndarray) -> None:
    import cv2

    img = image_rgb_or_gray
    if img.ndim == 3:
        img = np.ascontiguousarray(img[..., ::-1])  # OpenCV writes BGR
    try:
        ok = cv2.imwrite(str(path), img)
    except cv2.error as exc:
        raise Uw360Error(f"{path}: cannot write the PNG ({exc})") from None
    if not ok:
        raise Uw360Error(f"{path}: cannot write the PNG (is the folder writable?)")


def _check_out_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise Uw360Error(f"{out}: exists and is not a folder; choose another --out")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise Uw360Error(
            f"{out}: the output folder exists and is not empty; pass --overwrite to replace the demo's files "
            "in it, or choose another --out"
        )


def _make_out_dir(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise Uw360Error(f"{out}: cannot create the output folder: {exc.strerror or exc}") from None


class _Steps:
    """Numbered progress lines on stderr and the wall time of each step (device work synchronised)."""

    def __init__(self, total: int, wp, device: str, quiet: bool = False):
        self.total, self.wp, self.device, self.quiet = total, wp, device, quiet
        self.index = 0
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, label: str):
        self.index += 1
        if not self.quiet:
            print(f"[{self.index}/{self.total}] {label} ...", file=sys.stderr, flush=True)
        start = time.perf_counter()
        yield
        if self.wp is not None:
            self.wp.synchronize_device(self.device)
        self.seconds[label] = time.perf_counter() - start


# ---------------------------------------------------------------------------------------------- demo


def _equirect_directions(width: int, height: int) -> np.ndarray:
    """(H, W, 3) float64 unit directions of an equirectangular panorama in the rig frame (y down, z front).

    Column u has longitude (u + 0.5) / W * 360 deg - 180 deg about the rig's y axis (0 = +z, 90 deg = +x);
    row v has latitude (v + 0.5) / H * 180 deg - 90 deg, negative upwards (-y).
    """
    lon = (np.arange(width) + 0.5) / width * 2.0 * np.pi - np.pi
    lat = (np.arange(height) + 0.5) / height * np.pi - np.pi / 2.0
    lon, lat = np.meshgrid(lon, lat)
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], axis=-1)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between unit vectors along the last axis, in degrees (atan2 form: accurate near 0)."""
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.sum(a * b, axis=-1)
    return np.degrees(np.arctan2(cross, dot))


def _length_text(metres: float) -> str:
    return f"{metres * 1e3:.1f} mm" if metres < 1.0 else f"{metres:.2f} m"


def _refraction_image(angle_deg: np.ndarray, valid: np.ndarray, vmax: float) -> np.ndarray:
    """(H, W, 3) uint8 RGB: angle colour-mapped (turbo, 0 .. vmax degrees), black where invalid."""
    import cv2

    scaled = np.zeros(angle_deg.shape, dtype=np.uint8)
    if vmax > 0.0:
        scaled = np.clip(np.nan_to_num(angle_deg) / vmax * 255.0 + 0.5, 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)[..., ::-1].copy()
    rgb[~valid] = 0
    if rgb.shape[1] >= LEGEND_MIN_WIDTH_PX:
        text = f"in-air vs water ray: 0 (blue) .. {vmax:.1f} deg (red)"
        scale = rgb.shape[1] / 1400.0
        org = (int(10 * scale) + 4, rgb.shape[0] - int(14 * scale) - 4)
        cv2.putText(rgb, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), max(1, int(2 * scale)),
                    cv2.LINE_AA)
    return rgb


def _direction_image(direction: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB = (direction * 0.5 + 0.5) * 255, black where invalid."""
    d = np.where(valid[..., None], np.nan_to_num(direction), -1.0)
    return np.clip((d * 0.5 + 0.5) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _log_demo_to_rerun(path: Path, rig, cams, results, coverage_rgb) -> None:
    import rerun as rr

    rec = rr.RecordingStream("uw360")
    rec.save(str(path))

    def image(rgb):
        img = rr.Image(rgb)
        if rgb.ndim == 3 and rgb.shape[0] * rgb.shape[1] > RERUN_JPEG_ABOVE_PX:
            img = img.compress(jpeg_quality=RERUN_JPEG_QUALITY)
        return img

    # The rig frame and every camera frame are x right, y down, z forward.
    rec.log("rig", rr.ViewCoordinates.RDF, static=True)
    centres = np.array([c.T_rig_cam[:3, 3] for c in rig.cameras])
    rec.log("rig/centres", rr.Points3D(centres, radii=CAMERA_CENTRE_RADIUS_M, labels=[c.name for c in rig.cameras]),
            static=True)
    for cam, res in zip(cams, results):
        part = rr.escape_entity_path_part(cam.name)
        rec.log(f"rig/{part}", rr.Transform3D(translation=cam.T_rig_cam[:3, 3], mat3x3=cam.T_rig_cam[:3, :3]),
                static=True)
        step = max(1, cam.width // ARROWS_ACROSS)
        sub = (slice(step // 2, None, step), slice(step // 2, None, step))
        ok = res["valid"][sub]
        origins = res["origin"][sub][ok]
        dirs = res["direction"][sub][ok]
        rec.log(f"rig/{part}/water_rays",
                rr.Arrows3D(origins=origins, vectors=dirs * ARROW_LENGTH_M, colors=res["direction_rgb"][sub][ok]),
                static=True)
        rec.log(f"cameras/{part}/valid", rr.Image(res["valid"].astype(np.uint8) * 255), static=True)
        rec.log(f"cameras/{part}/water_direction", image(res["direction_rgb"]), static=True)
        rec.log(f"cameras/{part}/refraction", image(res["refraction_rgb"]), static=True)
    rec.log("panorama/coverage", image(coverage_rgb), static=True)
    rec.flush()
    rec.disconnect()


def _demo(args) -> int:
    """uw360 demo: the live pipeline on the synthetic source (pipeline.live), or --geometry."""
    if args.geometry:
        return cmd_demo(args)
    from .live import demo_main

    return demo_main(args)


def cmd_demo(args) -> int:
    from uwkernels import camera as kc
    from uwkernels import housing as housing_mod

    from .geometry import kernel_camera

    # Input errors first, before anything is created or computed.
    out = Path(args.out).expanduser()
    _check_out_dir(out, args.overwrite)
    start = time.perf_counter()
    rig = load_rig_arg(args.rig)
    load_seconds = time.perf_counter() - start
    wp = init_warp(args.verbose)
    device = resolve_device(args.device, wp)
    _make_out_dir(out)
    scale = default_scale(device) if args.scale is None else args.scale
    steps = _Steps(7, wp, device)
    steps.seconds["load the rig"] = load_seconds

    with steps("prepare the cameras"):
        cams = [c.scaled(scale) for c in rig.cameras]
        kcams = [kernel_camera(c) for c in cams]
        # The lens alone (no housing): the in-air ray of every pixel, for the refraction angle.
        air_kcams = [dataclasses.replace(k, housing=housing_mod.NONE, housing_params=np.zeros_like(k.housing_params))
                     for k in kcams]
        masks = [scaled_mask(orig, c.width, c.height) for orig, c in zip(rig.cameras, cams)]
        wp_masks = [None if m is None else wp.array(m, dtype=wp.uint8, device=device) for m in masks]

    with steps(f"compile or load the kernels on {device}"):
        # One tiny launch of each kernel: compilation (first run) or the cache load stays out of the
        # timings of the real work below.
        for k in {(k.lens, k.housing): k for k in kcams + air_kcams}.values():
            tiny = dataclasses.replace(k, width=2, height=2)
            kc.ray_table(tiny, device, "float32")
            kc.project(tiny, wp.zeros(1, dtype=wp.vec3f, device=device))

    with steps(f"ray tables of {len(cams)} cameras (water and in-air rays, float32)"):
        tables = [kc.ray_table(k, device, "float32", mask=m) for k, m in zip(kcams, wp_masks)]
        air_tables = [kc.ray_table(k, device, "float32", mask=m) for k, m in zip(air_kcams, wp_masks)]

    with steps("refraction angles and images"):
        results = []
        for cam, t, a in zip(cams, tables, air_tables):
            valid = t.valid.numpy().astype(bool)
            direction = t.direction.numpy()
            angle = np.where(valid, _angle_deg(a.direction.numpy(), direction), np.nan)
            origin = t.origin.numpy()
            # How far from the camera the water rays leave the housing (a long tube lets grazing rays
            # travel far along it before they exit).
            exit_m = float(np.linalg.norm(origin[valid], axis=-1).max()) if valid.any() else 0.0
            results.append(dict(valid=valid, origin=origin, direction=direction, angle=angle, exit_m=exit_m,
                                direction_rgb=_direction_image(direction, valid)))
        max_angles = [float(np.nanmax(r["angle"])) if r["valid"].any() else 0.0 for r in results]
        vmax = max(max_angles)
        for r in results:
            r["refraction_rgb"] = _refraction_image(r["angle"], r["valid"], vmax)

    pano_w = max(1, int(math.floor(COVERAGE_WIDTH_PX * scale + 0.5)))
    pano_h = max(1, int(math.floor(COVERAGE_HEIGHT_PX * scale + 0.5)))
    with steps(f"coverage panorama {pano_w}x{pano_h} (points at {COVERAGE_DISTANCE_M:g} m, float32)"):
        X_rig = _equirect_directions(pano_w, pano_h).reshape(-1, 3) * COVERAGE_DISTANCE_M
        count = np.zeros(X_rig.shape[0], dtype=np.int32)
        for cam, k, m in zip(cams, kcams, wp_masks):
            T_cam_rig = np.linalg.inv(cam.T_rig_cam)
            X_cam = X_rig @ T_cam_rig[:3, :3].T + T_cam_rig[:3, 3]
            points = wp.array(X_cam.astype(np.float32), dtype=wp.vec3f, device=device)
            _, seen = kc.project(k, points, mask=m)
            seen = seen.numpy().astype(bool)
            count += seen
        count = count.reshape(pano_h, pano_w)
        coverage_rgb = COVERAGE_COLOURS_RGB[np.minimum(count, len(COVERAGE_COLOURS_RGB) - 1)]
        # Share of the sphere (solid angle, not pixels: rows near the poles cover less) seen by n cameras.
        row_weight = np.cos((np.arange(pano_h) + 0.5) / pano_h * np.pi - np.pi / 2.0)
        weights = np.broadcast_to(row_weight[:, None], count.shape)
        sphere_share = {n: float(weights[count == n].sum() / weights.sum()) for n in range(len(cams) + 1)}

    files = []
    with steps(f"write PNG images and rig.json to {out}"):
        for cam, r in zip(cams, results):
            base = _safe_name(cam.name)
            for suffix, img in (("valid", r["valid"].astype(np.uint8) * 255), ("water-direction", r["direction_rgb"]),
                                ("refraction", r["refraction_rgb"])):
                path = out / f"{base}-{suffix}.png"
                _write_png(path, img)
                files.append(path)
        path = out / "coverage.png"
        _write_png(path, coverage_rgb)
        files.append(path)
        path = out / "rig.json"
        rig.save(path)
        files.append(path)

    with steps("write the Rerun recording"):
        path = out / "demo.rrd"
        _log_demo_to_rerun(path, rig, cams, results, coverage_rgb)
        files.append(path)

    # ---- summary
    src = rig.source or args.rig
    print(f"uw360 demo: rig {rig.name!r} ({src}), {len(cams)} camera{'s' if len(cams) != 1 else ''}, device {device}, scale {scale:g}")
    for orig, cam, r, amax in zip(rig.cameras, cams, results, max_angles):
        print(f"  {cam.name}: {cam.width}x{cam.height} px (of {orig.width}x{orig.height}), "
              f"valid pixels {100.0 * r['valid'].mean():.1f} %, max refraction {amax:.2f} deg, "
              f"water rays leave the housing up to {_length_text(r['exit_m'])} from the camera")
    print(f"  max refraction angle (in-air ray vs water ray): {vmax:.2f} deg")
    shares = ", ".join(f"{n}: {100.0 * s:.1f} %" for n, s in sphere_share.items())
    print(f"  coverage at {COVERAGE_DISTANCE_M:g} m, share of the sphere seen by n cameras: {shares}")
    print("  coverage colours: " + ", ".join(f"{n} {COVERAGE_COLOUR_NAMES[n]}" for n in range(len(COVERAGE_COLOURS_RGB) - 1))
          + f", {len(COVERAGE_COLOURS_RGB) - 1}+ {COVERAGE_COLOUR_NAMES[-1]}")
    print("  timings:")
    for label, seconds in steps.seconds.items():
        print(f"    {seconds * 1e3:9.1f} ms  {label}")
    print(f"    {sum(steps.seconds.values()) * 1e3:9.1f} ms  total")
    print(f"  files in {out.resolve()}:")
    for path in files:
        print(f"    {path.name}")
    print(f"  open the recording with: rerun {out / 'demo.rrd'}")
    return EXIT_OK


# --------------------------------------------------------------------------------------------- bench


def _bench_module():
    from profiling import bench_raytables

    return bench_raytables


def _bench_outputs(args, timer, setting: dict) -> None:
    """The benchmark's --json and --rerun outputs (shared by every ``uw360 bench`` benchmark)."""
    if args.json is not None:
        path = timer.to_json(Path(args.json).expanduser(), setting)
        print(f"wrote {path}")
    if args.rerun is not None:
        import rerun as rr

        path = Path(args.rerun).expanduser()
        rec = rr.RecordingStream("uw360")
        rec.save(str(path))
        timer.log_to_rerun(rec)
        rec.flush()
        rec.disconnect()
        print(f"wrote {path}")


def cmd_bench_raytables(args) -> int:
    bench = _bench_module()
    wp = init_warp(args.verbose)
    device = resolve_device(args.device, wp)
    scale = bench.default_scale(device) if args.scale is None else args.scale
    if device == "cpu":
        print(bench.CPU_NOTE, file=sys.stderr)
    timer = bench.run(device, args.repeats, scale=scale)
    print(timer.table())
    _bench_outputs(args, timer, bench.setting(scale, args.repeats))
    return EXIT_OK


def cmd_bench_stitch(args) -> int:
    from profiling import bench_stitch

    wp = init_warp(args.verbose)
    device = resolve_device(args.device, wp)
    setting = args.setting or ("published" if device != "cpu" else "cpu")
    if device == "cpu":
        print("CPU timings are for ratios only: Warp's CPU backend runs each kernel on one thread.", file=sys.stderr)
    print(f"building the stitching plan ({setting} setting on {device}) ...", file=sys.stderr)
    timer, info = bench_stitch.run(device, setting, args.repeats, cost_precision=args.cost_precision,
                                   **kernel_overrides(args))
    print(timer.table())
    print(f"per frame: {info['frame_total_ms']:.3f} ms launched one by one, {info['frame_graph_ms']:.3f} ms "
          f"replayed as one graph; plan built in {info['plan_build_s']:.1f} s "
          f"({info['inputs']} inputs, {info['matching']}^2 matching, {info['candidates']} candidates, "
          f"{info['pano']} panorama; {info['image_precision']} images, {info['sampler']} sampler, matching by "
          f"{info['matching_order']}, "
          f"{'a sweep table of %d nodes' % info['sweep_nodes'] if info.get('sweep_nodes') else 'the sweep grid'})")
    _bench_outputs(args, timer, info)
    return EXIT_OK


# ----------------------------------------------------------------------------------------------- rig


def _pose_text(T: np.ndarray) -> str:
    """Position in mm, the frame's z axis (a camera's viewing direction) and the rotation as an angle in
    degrees about a unit axis (axis-angle has no gimbal lock, unlike Euler angles at 90 degrees)."""
    from scipy.spatial.transform import Rotation

    def vec(v, digits):  # rounded first, so that -0.0004 prints as 0.000, not -0.000
        return "(" + ", ".join(f"{x:.{digits}f}" for x in np.round(v, digits) + 0.0) + ")"

    t_mm = T[:3, 3] * 1e3
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    angle = float(np.linalg.norm(rotvec))
    z = T[:3, 2]
    text = f"position {vec(t_mm, 2)} mm, z axis {vec(z, 3)}, "
    if angle < 1e-12:
        return text + "no rotation"
    return text + f"rotation {math.degrees(angle):.2f} deg about {vec(rotvec / angle, 3)}"


def rig_summary(rig) -> str:
    """A readable description of a rig: cameras, models and parameters, housings, poses (mm, degrees)."""
    lines = [f"rig {rig.name!r} from {rig.source or 'memory'}: {len(rig)} camera{'s' if len(rig) != 1 else ''}"]
    for cam in rig.cameras:
        fov = "no field-of-view limit" if cam.fov_deg is None else f"field of view {cam.fov_deg:g} deg"
        lines.append(f"  {cam.name}: lens {cam.model}, {cam.width}x{cam.height} px, {fov}")
        lines.append("    parameters: " + ", ".join(f"{k} {v:.6g}" for k, v in cam.param_dict.items()))
        lines.append(f"    pose in the rig (T_rig_cam): {_pose_text(cam.T_rig_cam)}")
        h = cam.housing
        if h is None:
            lines.append("    housing: none (in air, or calibrated through the housing)")
        else:
            size = (f"port distance {h.distance * 1e3:.2f} mm" if h.shape == "flat"
                    else f"inner radius {h.inner_radius * 1e3:.2f} mm")
            half_length = getattr(h, "half_length", None)  # closed tubes only
            if half_length is not None:
                size += f", end caps (inner faces) at +-{half_length * 1e3:.2f} mm along the axis"
            lines.append(f"    housing: {h.shape}, {size}, wall {h.thickness * 1e3:.2f} mm, refractive indices "
                         f"air {h.n_air:g}, housing {h.n_housing:g}, water {h.n_water:g}")
            lines.append(f"    camera in the housing (T_housing_cam): {_pose_text(h.T_housing_cam)}")
        if cam.mask is not None:
            lines.append(f"    mask: {cam.mask}")
    return "\n".join(lines)


def cmd_rig_show(args) -> int:
    print(rig_summary(load_rig_arg(args.rig)))
    return EXIT_OK


def cmd_rig_convert(args) -> int:
    from . import formats

    savers = {"native": formats.save_native, "basalt": formats.save_basalt, "kalibr": formats.save_kalibr,
              "opencv": formats.save_opencv_tscm}
    rig = load_rig_arg(args.input)
    out = Path(args.output).expanduser()
    if out.exists() and not args.overwrite:
        raise Uw360Error(f"{out}: exists; pass --overwrite to replace it")
    if out.is_dir():
        raise Uw360Error(f"{out}: is a folder; give a file name")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        savers[args.format](rig, out)
    for w in caught:
        print(f"uw360: warning: {w.message}", file=sys.stderr)
    print(f"wrote {out} ({args.format}, {len(rig)} camera{'s' if len(rig) != 1 else ''} of rig {rig.name!r})")
    return EXIT_OK


# -------------------------------------------------------------------------------------------- parser








def _add_device(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", type=_device, default=None, metavar="cpu|cuda:N",
                   help='Warp device to run on (default: "cuda:0" when Warp sees a CUDA device, else "cpu", '
                        "said once on stderr)")


def _add_verbose(p: argparse.ArgumentParser) -> None:
    p.add_argument("-v", "--verbose", action="store_true",
                   help="show Warp's own messages (initialisation, kernel compilation and loading)")


def build_parser() -> argparse.ArgumentParser:
    from . import presets

    preset_list = ", ".join(presets.PRESETS)
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(
        prog="uw360", formatter_class=fmt,
        description="uw360: underwater 360-degree cameras (lens models, refractive housings, Warp kernels).",
        epilog="Run 'uw360 COMMAND --help' for the options of a command. Exit codes: 0 success, "
               "2 usage or input error, 130 interrupted.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    # demo
    p = sub.add_parser(
        "demo", formatter_class=fmt, help="ray tables, refraction and coverage of a rig as images and a Rerun recording",
        description=(
            "The main job on its embedded default: the live pipeline (pipeline.live) on the synthetic tank\n"
            "source through the stitcher, writing a Rerun recording, a panorama image and video into --out.\n"
            "With --geometry instead: compute every camera's ray table (float32) of a rig and write:\n"
            "  CAM-valid.png            the pixels that have a water ray (white)\n"
            "  CAM-water-direction.png  the water-ray direction in the camera frame as RGB = d*0.5+0.5,\n"
            "                           black where invalid\n"
            "  CAM-refraction.png       the angle between the in-air ray and the water ray (independent\n"
            "                           of distance), turbo colour map from 0 to the rig's maximum\n"
            "  coverage.png             equirectangular panorama from the rig origin: how many cameras\n"
            f"                           see the point {COVERAGE_DISTANCE_M:g} m away in each direction\n"
            "                           (0 black, 1 red, 2 amber, 3 green, 4 blue); 2048x1024 times --scale\n"
            "  rig.json                 the rig as loaded (native uw360 JSON, full resolution)\n"
            "  demo.rrd                 all of it in a Rerun recording (open with: rerun demo.rrd)\n"
            "Needs no GPU, no data and no network. Prints the valid-pixel share of each camera, the largest\n"
            "refraction angle, the coverage and the time of each step."),
    )
    p.add_argument("--rig", default=DEFAULT_RIG, metavar="PRESET|FILE",
                   help=f"a preset ({preset_list}) or a calibration file: native uw360 JSON, Basalt JSON, "
                        f"Kalibr camchain YAML or OpenCV TSCM YAML (default: {DEFAULT_RIG})")
    _add_device(p)
    p.add_argument("--out", default=DEFAULT_DEMO_OUT, metavar="DIR",
                   help=f"output folder, created if needed; an existing non-empty folder is refused unless "
                        f"--overwrite (default: ./{DEFAULT_DEMO_OUT})")
    p.add_argument("--scale", type=_positive_float, default=None, metavar="S",
                   help=f"image scale: fx, fy, cx, cy and the resolution of every camera, and the panorama size, "
                        f"are multiplied by S (default: {CPU_DEFAULT_SCALE:g} on the CPU, whose Warp backend is "
                        f"single-threaded, {CUDA_DEFAULT_SCALE:g} on CUDA)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty --out, replacing files of the same names (others are kept)")
    _add_verbose(p)
    p.add_argument("--geometry", action="store_true",
                   help="the geometry demo instead: ray tables, refraction and coverage images of the rig")
    from .live import add_demo_arguments

    add_demo_arguments(p)
    p.set_defaults(func=_demo)

    # bench
    p = sub.add_parser("bench", formatter_class=fmt, help="benchmarks (per-stage device timings)",
                       description="Benchmarks: per-stage timings on one Warp device, with achieved bandwidth.")
    bench_sub = p.add_subparsers(dest="benchmark", metavar="BENCHMARK", required=True)
    b = bench_sub.add_parser(
        "raytables", formatter_class=fmt, help="ray tables of the uwa360 preset",
        description=(
            "Time the float32 ray tables of the uwa360 preset (4 Triple Sphere cameras, 2028x1520 at scale 1, in\n"
            "an acrylic tube) into preallocated outputs: one stage for all four cameras and one per camera.\n"
            "GB/s counts the bytes written (origin, direction, moment: 3 x 12 bytes, valid: 1 byte per pixel).\n"
            "CPU numbers are for ratios only: Warp's CPU backend is single-threaded."),
    )
    _add_device(b)
    b.add_argument("--repeats", type=_positive_int, default=20, metavar="N", help="timed runs per stage (default: 20)")
    b.add_argument("--scale", type=_positive_float, default=None, metavar="S",
                   help=f"image scale of the cameras (default: {CPU_DEFAULT_SCALE:g} on the CPU, "
                        f"{CUDA_DEFAULT_SCALE:g} on CUDA)")
    b.add_argument("--json", default=None, metavar="FILE",
                   help="also write the results as JSON to FILE (python -m profiling.bench_raytables writes "
                        "profiling/results/raytables-<device>.json by default)")
    b.add_argument("--rerun", default=None, metavar="FILE.rrd",
                   help="also write each stage's median as a Rerun scalar under timings/<stage> to FILE.rrd")
    _add_verbose(b)
    b.set_defaults(func=cmd_bench_raytables)
    b = bench_sub.add_parser(
        "stitch", formatter_class=fmt, help="per-frame stitching, by stage",
        description=(
            "Time the per-frame stitching kernels by stage (prepare, match, aggregate_wta, rasterise_inpaint,\n"
            "blend), the whole frame launched kernel by kernel and replayed as one captured graph. Settings:\n"
            "published (4 x 1216x1216, 1024^2 matching, 32 candidates, 2048x1024), full (the uwa360 preset,\n"
            "4 x 2028x1520, 64 candidates), cpu (scale 0.25, 512^2, 16 candidates, 1024x512; the default on the\n"
            "CPU), tiny (a smoke run). The plan is built first (minutes on a CPU at the larger settings)."),
    )
    _add_device(b)
    b.add_argument("--setting", choices=BENCH_STITCH_SETTINGS, default=None,
                   help="benchmark setting (default: published on CUDA, cpu on the CPU)")
    b.add_argument("--cost-precision", choices=COST_PRECISIONS, default=None,
                   help=f"storage of the cost volume and its pyramid (default: {COST_PRECISION_DEFAULT_TEXT})")
    add_kernel_options(b)
    b.add_argument("--repeats", type=_positive_int, default=20, metavar="N", help="timed runs per stage (default: 20)")
    b.add_argument("--json", default=None, metavar="FILE", help="also write the results as JSON to FILE")
    b.add_argument("--rerun", default=None, metavar="FILE.rrd",
                   help="also write each stage's median as a Rerun scalar under timings/<stage> to FILE.rrd")
    _add_verbose(b)
    b.set_defaults(func=cmd_bench_stitch)

    # rig
    p = sub.add_parser("rig", formatter_class=fmt, help="show or convert a rig calibration",
                       description="Show or convert rig calibrations.")
    rig_sub = p.add_subparsers(dest="rig_command", metavar="ACTION", required=True)
    s = rig_sub.add_parser(
        "show", formatter_class=fmt, help="print a readable summary of a rig",
        description="Print a rig's cameras: lens model and parameters (pixels), image size, field of view, pose in\n"
                    "the rig (mm, degrees), housing (shape, sizes in mm, refractive indices, camera pose) and mask.")
    s.add_argument("rig", metavar="FILE|PRESET",
                   help=f"a preset ({preset_list}) or a calibration file (native, Basalt, Kalibr, OpenCV TSCM)")
    s.set_defaults(func=cmd_rig_show)
    c = rig_sub.add_parser(
        "convert", formatter_class=fmt, help="convert a rig between calibration formats",
        description=(
            "Read a rig (any format, detected from the content, or a preset) and write it in another format:\n"
            "  native  uw360 JSON: everything (models, housings, names, masks, fields of view)\n"
            "  basalt  Basalt calibration JSON: ds, kb4, pinhole without distortion, ts (uw360 extension)\n"
            "  kalibr  Kalibr camchain YAML: ds, pinhole (radtan), kb4 (equidistant)\n"
            "  opencv  OpenCV FileStorage YAML of a Triple Sphere (TSCM) calibration: ts only, millimetres\n"
            "Formats other than native have no housings: they are dropped with a warning."),
    )
    c.add_argument("input", metavar="IN", help=f"calibration file or preset ({preset_list})")
    c.add_argument("output", metavar="OUT", help="the file to write")
    c.add_argument("--format", required=True, choices=RIG_FORMATS, help="the format of OUT")
    c.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    c.set_defaults(func=cmd_rig_convert)

    # The commands of the other areas: each module has add_parser(subparsers) and run(args).
    import importlib

    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name and name.startswith(exc.name):
                continue  # that area is not part of this installation
            raise
        before = set(sub.choices)
        module.add_parser(sub)
        for added in set(sub.choices) - before:
            sub.choices[added].set_defaults(func=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``uw360`` command line with ``argv`` (default: ``sys.argv[1:]``); returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2, already printed by argparse)
        return exc.code if isinstance(exc.code, int) else (EXIT_OK if exc.code is None else EXIT_USAGE)
    if not hasattr(args, "verbose"):
        args.verbose = False
    try:
        return args.func(args)
    except Uw360Error as exc:
        print(f"uw360: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except FileNotFoundError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"uw360: error: {where}{exc.strerror or 'no such file'}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("uw360: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
