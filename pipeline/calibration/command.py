"""``uw360 calibrate intrinsics|rig|housing``: calibration in one command, with a report.

    uw360 calibrate intrinsics --images DIR --board SPEC --model ds|ts|kb4|pinhole --out FILE
    uw360 calibrate rig        --images DIR --board SPEC --model ds|ts|kb4|pinhole --out FILE
    uw360 calibrate housing    --images DIR --board SPEC --camera FILE --housing SPEC|FILE --out FILE

Writes the calibration as native uw360 JSON (``--basalt FILE`` also writes Basalt JSON) and a report
folder (``--report DIR``, default ``<out without .json>-report``): ``report.json`` with every figure and
PNG plots of the residuals over the image and of the error per view.

``add_parser(subparsers)`` adds the subcommand; ``run(args)`` runs it and returns the exit status.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

from ..errors import Uw360Error
from .boards import SPEC_HELP

EPILOG = f"""board SPEC: {SPEC_HELP}.

images: for 'intrinsics' and 'housing', a folder of images of the board; for 'rig', one subfolder per camera
(DIR/cam0/*.png, DIR/cam1/*.png, ...) where images with the same file name were taken at the same instant.

housing SPEC: SHAPE:key=value,... with keys inner_radius or distance, thickness, half_length (m), n_air,
n_housing, n_water, and the start pose rx, ry, rz (deg, R = Rz Ry Rx), tx, ty, tz (camera centre in the
housing frame, mm); or a rig file / preset name whose camera has a housing (its pose is the start).
Example: cylinder:inner_radius=0.046,thickness=0.004,n_housing=1.49,n_water=1.333,tz=35.
The components of the pose that no image can measure (a tube's axis position and roll) are kept from the start.
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``calibrate`` with its three modes to an argparse subparsers object."""
    p = subparsers.add_parser(
        "calibrate", help="calibrate fisheye intrinsics, rig extrinsics or a camera's housing pose",
        description="Calibrate from images of a board: one camera's intrinsics, a rig's intrinsics and "
                    "extrinsics, or the camera-to-housing pose of a camera calibrated in air (the Fukushima "
                    "back-projection method).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=("intrinsics", "rig", "housing"), help="what to calibrate")
    p.add_argument("--images", required=True, metavar="DIR", help="folder of board images (see below)")
    p.add_argument("--board", required=True, metavar="SPEC", help="the board, e.g. chessboard:9x6:0.02 (see below)")
    p.add_argument("--model", choices=("ds", "ts", "kb4", "pinhole"),
                   help="lens model (required for intrinsics and rig; for housing it must match --camera)")
    p.add_argument("--out", required=True, metavar="FILE", help="calibration to write (native uw360 JSON)")
    p.add_argument("--basalt", metavar="FILE", help="also write the calibration as Basalt JSON")
    p.add_argument("--report", metavar="DIR", help="report folder (default: next to --out, named after it)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    p.add_argument("--fix", default="", metavar="NAMES",
                   help="comma-separated lens parameters to hold at their initial values, e.g. k3")
    p.add_argument("--huber", type=float, default=None, metavar="PX",
                   help="Huber threshold of the reprojection residuals in pixels (default 2)")
    p.add_argument("--ts-search", choices=("ds", "sides", "profile"), default="sides",
                   help="Triple Sphere starts: the DS optimum only, also either side of lambda = 0 (default), "
                        "or a profile over lambda (slow; for exact data)")
    p.add_argument("--name", default="cam0", help="camera name (intrinsics)")
    p.add_argument("--rig-init", metavar="FILE",
                   help="rig: a design rig (file or preset) whose rig frame the result is expressed in")
    p.add_argument("--reference", type=int, default=0, metavar="INDEX",
                   help="rig: index of the camera whose pose is fixed (default 0)")
    p.add_argument("--camera", metavar="FILE", help="housing: the in-air calibration (any rig format)")
    p.add_argument("--camera-index", type=int, default=0, metavar="INDEX", help="housing: camera of --camera")
    p.add_argument("--housing", metavar="SPEC|FILE", help="housing: shape, size, indices and start pose")
    p.add_argument("--refine-reprojection", action="store_true",
                   help="housing: refine the back-projection solution by the reprojection error")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)
    return p


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="uw360")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return run(args)


def run(args) -> int:
    """Run ``uw360 calibrate``; returns 0 on success, 2 on a calibration or input error (message on stderr)."""
    try:
        return _run(args)
    except Uw360Error as exc:
        sys.stderr.write(f"uw360 calibrate: error: {exc}\n")
        return 2


def _outputs(args) -> tuple[Path, Path | None, Path]:
    from ..errors import CalibrationError

    out = Path(args.out)
    basalt = Path(args.basalt) if args.basalt else None
    report = Path(args.report) if args.report else out.with_name(out.stem + "-report")
    for path in (out, basalt, report / "report.json"):
        if path is not None and path.exists() and not args.overwrite:
            raise CalibrationError(f"{path}: exists; pass --overwrite to replace it")
    return out, basalt, report


def _run(args) -> int:
    from ..errors import CalibrationError
    from ..rig import Rig, load_rig
    from . import detect, report
    from .boards import parse_board

    progress = not args.quiet
    board = parse_board(args.board)
    out, basalt, report_dir = _outputs(args)
    fixed = tuple(s.strip() for s in args.fix.split(",") if s.strip())
    huber = 2.0 if args.huber is None else float(args.huber)
    if huber <= 0:
        raise CalibrationError(f"--huber must be > 0, got {huber}")
    if args.mode in ("intrinsics", "rig") and args.model is None:
        raise CalibrationError(f"calibrate {args.mode} needs --model (ds, ts, kb4 or pinhole)")
    doc = {"mode": args.mode, "images": str(args.images), "board": board.to_dict()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # warnings reach the report and stderr below
        if args.mode == "intrinsics":
            from .intrinsics import calibrate_camera

            dets = detect.detect_folder(args.images, board, progress=progress)
            cal = calibrate_camera(dets, board, args.model, name=args.name, fixed=fixed, huber_px=huber,
                                   ts_search=args.ts_search, progress=progress)
            rig = Rig([cal.camera], name=Path(args.images).name or "calibration")
            doc["cameras"] = [cal.summary()]
            _plots(report_dir, cal.camera, cal.obs.uv, cal.residuals, cal.obs.view, cal.views)
            warns = cal.info["warnings"]
        elif args.mode == "rig":
            from .extrinsics import calibrate_rig

            dets = detect.detect_rig_folder(args.images, board, progress=progress)
            rig_init = load_rig(args.rig_init) if args.rig_init else None
            cal = calibrate_rig(dets, board, args.model, reference=args.reference, huber_px=huber, rig_init=rig_init,
                                ts_search=args.ts_search, progress=progress, name=Path(args.images).name or "rig")
            rig = cal.rig
            doc.update(cal.summary())
            for c, cam in enumerate(rig.cameras):
                sel = cal.obs_cam == c
                _plots(report_dir, cam, cal.obs_uv[sel], cal.residuals[sel], cal.obs_frame[sel], cal.camera_views(c),
                       names=cal.frames)
            warns = cal.info["warnings"]
        else:
            from .housing import calibrate_housing, parse_housing

            if not args.camera or not args.housing:
                raise CalibrationError("calibrate housing needs --camera (the in-air calibration) and --housing")
            air = load_rig(args.camera)
            if not 0 <= args.camera_index < len(air):
                raise CalibrationError(f"{args.camera}: no camera {args.camera_index} (it has {len(air)})")
            camera = air.cameras[args.camera_index]
            if args.model and args.model != camera.model:
                raise CalibrationError(f"{args.camera}: camera {camera.name!r} is a {camera.model} camera, not "
                                       f"{args.model}")
            housing = _housing(args.housing, parse_housing, load_rig)
            dets = detect.detect_folder(args.images, board, progress=progress)
            cal = calibrate_housing(camera, dets, board, housing, refine_reprojection=args.refine_reprojection,
                                    huber_px=huber, progress=progress)
            rig = Rig([cal.camera], name=air.name)
            doc["housing_calibration"] = cal.summary()
            rp = np.where(np.isfinite(cal.reprojection), cal.reprojection, np.nan)
            _plots(report_dir, cal.camera, cal.obs.uv, rp, cal.obs.view,
                   doc["housing_calibration"]["views"])
            warns = []
    for w in warns:
        sys.stderr.write(f"uw360 calibrate: warning: {w}\n")
    doc["calibration_file"] = str(out)
    rig.save(out)
    if basalt is not None:
        from .. import formats

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            formats.save_basalt(rig, basalt)
        for w in caught:
            sys.stderr.write(f"uw360 calibrate: warning: {w.message}\n")
        doc["basalt_file"] = str(basalt)
    report.write_json(report_dir / "report.json", doc)
    if progress:
        _print_summary(doc, out, report_dir)
    return 0


def _housing(text, parse_housing, load_rig):
    from ..errors import CalibrationError
    from ..presets import PRESETS

    if text in PRESETS or Path(text).is_file():
        rig = load_rig(text)
        housed = [c for c in rig.cameras if c.housing is not None]
        if not housed:
            raise CalibrationError(f"{text}: no camera with a housing")
        return housed[0].housing
    return parse_housing(text)


def _plots(folder: Path, camera, corners, residuals, view_index, rows, names=None) -> None:
    from . import report

    title = f"{camera.name} ({camera.model})"
    report.plot_residuals(folder / f"residuals_{camera.name}.png", camera.width, camera.height, corners, residuals,
                          view_index, title)
    report.plot_views(folder / f"views_{camera.name}.png", rows, title)


def _print_summary(doc: dict, out: Path, report_dir: Path) -> None:
    lines = []
    for cam in doc.get("cameras", []):
        e = cam["error_px"]
        flagged = [v["view"] for v in cam["views"] if v.get("outlier_view")]
        lines.append(f"{cam['camera']} ({cam['model']}): RMS {e['rms']:.3f} px, mean {e['mean']:.3f} px over "
                     f"{e['n']} corners; {len(cam['rejected_views'])} views rejected"
                     + (f"; outlier views: {', '.join(flagged)}" if flagged else ""))
    if "housing_calibration" in doc:
        h = doc["housing_calibration"]
        r, c = h["rotation_xyz_deg"], h["centre_mm"]
        sr, sc = h["rotation_std_deg"], h["centre_std_mm"]
        lines.append("housing pose: rotation X, Y, Z = " + ", ".join(f"{a:.3f} +- {s:.3f}" for a, s in zip(r, sr))
                     + " deg; centre = " + ", ".join(f"{a:.3f} +- {s:.3f}" for a, s in zip(c, sc)) + " mm"
                     + f" (fixed by the design: {', '.join(h['gauge_fixed']) or 'none'})")
        lines.append(f"back-projection error RMS {h['backprojection_error_mm']['rms']:.3f} mm, reprojection error "
                     f"RMS {h['reprojection_error_px']['rms']:.3f} px")
    lines.append(f"wrote {out} and the report {report_dir}/")
    sys.stderr.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
