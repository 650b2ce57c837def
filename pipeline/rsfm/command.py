"""``uw360 reconstruct``: refractive structure from motion from frames of one housed camera.

``add_parser(subparsers)`` adds the subcommand (with its complete --help); ``run(args)`` executes it and
returns the exit code. Errors reach the user as ``pipeline.errors.Uw360Error`` naming the file and the
problem.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import FormatError, Uw360Error
from ..argtypes import positive_float as _positive_float, positive_int as _positive_int

# Rerun: dense clouds are subsampled to at most this many points in the recording.
RERUN_MAX_POINTS = 500_000
RERUN_POINT_RADIUS_M = 0.002

DESCRIPTION = """\
Reconstruct a scene from two or more frames of one housed camera, with refraction modelled (the RSfM
paper's refractive structure from motion, extended to many views).

Steps: underwater colour and contrast enhancement (grey-world white balance and CLAHE; --no-enhance
skips it), SIFT matches between consecutive frames, water rays of every match through the calibrated
camera and housing, the relative pose of the first two frames from the generalized epipolar constraint
(central 5-point hypotheses, RANSAC, refinement of the ray-to-ray error), triangulation, registration of
every further frame by generalized absolute pose and a refractive bundle adjustment over all poses and
points. --dense adds a coloured point cloud from DIS optical flow between consecutive frames (each
point with its standard deviation); --conventional runs the textbook pinhole pipeline on the same
matches and flow, for comparison.

Files written into --out:
  points.ply              sparse points (metres; per-point 'sigma' property, metres)
  dense.ply               with --dense: the dense cloud (colours from the images, 'sigma' per point)
  poses.json              camera poses T_world_cam (world = the first camera's frame)
  report.json, report.md  what was done: matches, inliers, errors, metric-scale flag, warnings, timings
  conventional.ply        with --conventional: the pinhole pipeline's points (scaled to the refractive
                          baseline); conventional_dense.ply as well with --dense

Metric scale: the housing's ray offsets make the baseline length observable in principle; with real
noise it usually is not (the report says which). Give --baseline to fix it (the distance between the
first two camera centres, metres); otherwise lengths are in units of the first baseline.
Exit codes: 0 success, 2 input error or a reconstruction that the data do not support (the message
gives the reason: too few matches, pure rotation, degenerate configuration), 130 interrupted."""






def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``reconstruct`` to an argparse subparsers object; returns the new parser."""
    from .. import presets

    p = subparsers.add_parser("reconstruct", formatter_class=argparse.RawDescriptionHelpFormatter,
                              help="refractive structure from motion from frames of a housed camera",
                              description=DESCRIPTION)
    p.add_argument("--rig", required=True, metavar="FILE|PRESET",
                   help=f"the calibration: a preset ({', '.join(presets.PRESETS)}) or a rig file (native uw360 JSON, "
                        "Basalt, Kalibr, OpenCV TSCM); the camera's housing is modelled")
    p.add_argument("--camera", default=None, metavar="NAME",
                   help="which camera of the rig took the images (default: the rig's first camera)")
    p.add_argument("--images", required=True, nargs="+", metavar="IMAGE",
                   help="two or more frames of that camera, in order (PNG, JPEG, ... of the camera's size)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder, created if needed; a non-empty folder is refused unless --overwrite")
    p.add_argument("--dense", action="store_true",
                   help="also a dense coloured point cloud from optical flow between consecutive frames")
    p.add_argument("--dense-step", type=_positive_int, default=1, metavar="N",
                   help="keep every N-th pixel of the dense cloud in each direction (default: 1, every pixel)")
    p.add_argument("--conventional", nargs="?", const="water", default=None, choices=("water", "air"),
                   help="also run the conventional pinhole pipeline on the same matches (and flow): 'water' "
                        "(default) calibrates a pinhole with distortion through the housing, as an in-water "
                        "checkerboard calibration would; 'air' uses the in-air lens calibration alone")
    p.add_argument("--baseline", type=_positive_float, default=None, metavar="METRES",
                   help="the known distance between the first two camera centres, to fix the metric scale")
    p.add_argument("--threshold-px", type=_positive_float, default=2.0, metavar="PX",
                   help="inlier bound on the ray-to-ray error, in pixels (default: 2)")
    p.add_argument("--features", choices=("sift", "orb"), default="sift", help="feature detector (default: sift)")
    p.add_argument("--max-features", type=_positive_int, default=8000, metavar="N",
                   help="features per image (default: 8000)")
    p.add_argument("--no-enhance", action="store_true", help="match the raw images (no colour and contrast correction)")
    p.add_argument("--device", default=None, metavar="cpu|cuda:N",
                   help='Warp device for the dense triangulation (default: "cuda:0" when Warp sees a GPU, else "cpu")')
    p.add_argument("--rerun", default=None, metavar="FILE.rrd",
                   help="also write a Rerun recording: cameras, images, sparse and dense points")
    p.add_argument("--seed", type=int, default=0, help="random seed of the robust estimators (default: 0)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty --out, replacing files")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="show Warp's own messages")
    p.set_defaults(func=run)
    return p


def _read_image(path: str) -> np.ndarray:
    import cv2

    p = Path(path).expanduser()
    if not p.is_file():
        raise FormatError(p, "no such image file")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise FormatError(p, "cannot be read as an image")
    return np.ascontiguousarray(img[..., ::-1])


def _pick_camera(rig, name):
    if name is None:
        return rig.cameras[0]
    for cam in rig.cameras:
        if cam.name == name:
            return cam
    raise Uw360Error(f"rig {rig.name!r} has no camera {name!r}; cameras: {', '.join(c.name for c in rig.cameras)}")


def _device(requested, verbose):
    try:
        from ..cli import init_warp, resolve_device
    except ImportError:  # the CLI helpers are optional for this module
        import warp as wp

        wp.init()
        return requested or ("cuda:0" if wp.is_cuda_available() else "cpu")
    wp = init_warp(verbose)
    return resolve_device(requested, wp)


def run(args) -> int:
    """Execute ``uw360 reconstruct`` (see DESCRIPTION); returns the exit code."""
    from ..cli import load_rig_arg
    from . import io
    from .reconstruct import Options, reconstruct_images

    out = Path(args.out).expanduser()
    if out.exists() and not out.is_dir():
        raise Uw360Error(f"{out}: exists and is not a folder; choose another --out")
    if out.is_dir() and any(out.iterdir()) and not args.overwrite:
        raise Uw360Error(f"{out}: the output folder exists and is not empty; pass --overwrite or choose another --out")
    if len(args.images) < 2:
        raise Uw360Error(f"--images needs at least two frames, got {len(args.images)}")
    rig = load_rig_arg(args.rig)
    cam = _pick_camera(rig, args.camera)
    if cam.housing is None:
        print(f"uw360: warning: camera {cam.name!r} has no housing: the reconstruction is a plain pinhole one "
              "without metric scale", file=sys.stderr)
    images = [_read_image(p) for p in args.images]
    for path, img in zip(args.images, images):
        if img.shape[:2] != (cam.height, cam.width):
            raise FormatError(path, f"image is {img.shape[1]}x{img.shape[0]}, camera {cam.name!r} is "
                                    f"{cam.width}x{cam.height}")
    device = _device(args.device, getattr(args, "verbose", False)) if args.dense else "cpu"
    opts = Options(threshold_px=args.threshold_px, enhance=not args.no_enhance, method=args.features,
                   max_features=args.max_features, dense=args.dense, dense_step=args.dense_step,
                   conventional=args.conventional, baseline=args.baseline, device=device, seed=args.seed,
                   progress=not args.quiet)
    start = time.perf_counter()
    import warnings

    from .errors import ReconstructionWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ReconstructionWarning)
        rec = reconstruct_images(cam, images, opts)
    notes = [str(w.message) for w in caught if issubclass(w.category, ReconstructionWarning)]
    for n in notes:
        print(f"uw360: warning: {n}", file=sys.stderr)

    out.mkdir(parents=True, exist_ok=True)
    files = [io.write_cloud(out / "points.ply", rec.points, rec.colors, rec.sigma)]
    if rec.dense:
        pts = np.concatenate([d.points for d in rec.dense])
        cols = np.concatenate([d.colors for d in rec.dense])
        sig = np.concatenate([d.sigma for d in rec.dense])
        files.append(io.write_cloud(out / "dense.ply", pts, cols, sig))
    if rec.conventional is not None:
        files.append(io.write_cloud(out / "conventional.ply", rec.conventional["points"]))
        if rec.conventional["dense"] is not None:
            X, px = rec.conventional["dense"]
            cols = images[0][px[:, 1].astype(int), px[:, 0].astype(int)]
            files.append(io.write_cloud(out / "conventional_dense.ply", X, cols))
    calib = rig.source or args.rig
    files.append(io.write_poses(out / "poses.json", rec.T_world_cam, images=args.images, metric_scale=rec.metric_scale,
                                calibration=calib, camera=cam.name))
    report = dict(rec.report)
    report.update(calibration=calib, camera=cam.name, images=list(args.images), warnings=notes,
                  total_s=time.perf_counter() - start, device=device,
                  options={k: getattr(opts, k) for k in ("threshold_px", "enhance", "method", "max_features", "dense",
                                                         "dense_step", "conventional", "baseline", "seed")})
    files.append(io.write_json(out / "report.json", report))
    (out / "report.md").write_text(_report_md(report, rec), encoding="utf-8")
    files.append(out / "report.md")
    if args.rerun:
        files.append(_log_rerun(Path(args.rerun).expanduser(), cam, images, rec))
    print(f"reconstructed {len(report.get('registered_frames', []))} of {len(images)} frames, {rec.points.shape[0]} "
          f"sparse points" + (f", {sum(d.points.shape[0] for d in rec.dense)} dense points" if rec.dense else "")
          + (" (metric scale)" if rec.metric_scale else " (no metric scale: units of the first baseline)"))
    for f in files:
        print(f"  wrote {f}")
    return 0


def _fmt(v, digits=4):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _report_md(report: dict, rec) -> str:
    ip = report.get("initial_pair", {})
    lines = ["# uw360 reconstruct", "",
             f"- calibration: `{report.get('calibration')}`, camera `{report.get('camera')}`",
             f"- frames: {report.get('frames')}, registered: {report.get('registered_frames')}",
             f"- metric scale: {'yes' if rec.metric_scale else 'no (units of the first baseline)'}",
             f"- first pair: {ip.get('matches')} matches, {ip.get('inliers')} inliers, {ip.get('points')} points, "
             f"RMS ray error {_fmt(ip.get('rms_deg'))} deg, median parallax {_fmt(ip.get('median_parallax_deg'))} deg, "
             f"std of log scale {_fmt(ip.get('scale_log_std'))}",
             f"- sparse points: {rec.points.shape[0]}, median sigma {_fmt(float(np.median(rec.sigma)) if rec.sigma.size else None)} m"]
    if "enhancement" in report:
        e = report["enhancement"]
        lines.append(f"- enhancement: {e['matches_raw_pair_0_1']} matches without, {e['matches_enhanced_pair_0_1']} with "
                     "(frames 0-1)")
    if "bundle" in report:
        b = report["bundle"]
        lines.append(f"- bundle adjustment: {b['observations']} observations, RMS {_fmt(b['rms_before_deg'])} -> "
                     f"{_fmt(b['rms_after_deg'])} deg, {b['removed_observations']} observations removed")
    for d in report.get("dense", []):
        lines.append(f"- dense {d['pair']}: {d['points']} points, pose refined on {d['pose_refined_on']} flow matches, "
                     f"median sigma {_fmt(d['median_sigma_m'])} m")
    if "conventional" in report:
        c = report["conventional"]
        lines.append(f"- conventional ({c['pinhole']} pinhole, fit RMS {_fmt(c['fit_rms_px'])} px): {c['inliers']} inliers, "
                     f"rotation {_fmt(c['rotation_vs_refractive_deg'])} deg and translation direction "
                     f"{_fmt(c['direction_vs_refractive_deg'])} deg from the refractive pose")
    for w in report.get("warnings", []):
        lines.append(f"- warning: {w}")
    t = report.get("timings", {})
    if t:
        lines.append("- timings: " + ", ".join(f"{k[:-2]} {v:.2f} s" for k, v in t.items()))
    return "\n".join(lines) + "\n"


def _log_rerun(path: Path, cam, images, rec) -> Path:
    import rerun as rr

    stream = rr.RecordingStream("uw360")
    stream.save(str(path))
    stream.log("world", rr.ViewCoordinates.RDF, static=True)
    stream.log("world/points", rr.Points3D(rec.points, colors=rec.colors, radii=RERUN_POINT_RADIUS_M), static=True)
    if rec.dense:
        pts = np.concatenate([d.points for d in rec.dense])
        cols = np.concatenate([d.colors for d in rec.dense])
        if pts.shape[0] > RERUN_MAX_POINTS:
            sel = np.random.default_rng(0).choice(pts.shape[0], RERUN_MAX_POINTS, replace=False)
            pts, cols = pts[sel], cols[sel]
        stream.log("world/dense", rr.Points3D(pts, colors=cols, radii=RERUN_POINT_RADIUS_M), static=True)
    if rec.conventional is not None:
        stream.log("conventional/points", rr.Points3D(rec.conventional["points"], radii=RERUN_POINT_RADIUS_M), static=True)
    focal = None
    if cam.model == "pinhole":
        focal = [float(cam.params[0]), float(cam.params[1])]
    for i, (T, img) in enumerate(zip(rec.T_world_cam, images)):
        if T is None:
            continue
        stream.set_time("frame", sequence=i)
        stream.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        if focal is not None:
            stream.log("world/camera/image", rr.Pinhole(focal_length=focal, width=cam.width, height=cam.height))
        stream.log("world/camera/image", rr.Image(img).compress(jpeg_quality=85))
    stream.flush()
    stream.disconnect()
    return path
