"""``uw360 synth``: render a synthetic underwater sequence with ground truth (``add_parser`` / ``run``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ..errors import FormatError, Uw360Error
from . import render
from .catalogue import DEFAULT_BEAM_ANGLE_DEG, SCENES
from ..argtypes import SIZE_PATTERN as _SIZE, positive_int as _positive_int, device as _device


def _size(text: str) -> tuple[int, int]:
    m = _SIZE.match(text)
    if not m or int(m.group(1)) < 8 or int(m.group(2)) < 8:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT of at least 8x8 pixels, e.g. 640x480, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _grid(text: str) -> tuple[int, int]:
    m = _SIZE.match(text)
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise argparse.ArgumentTypeError(f"expected COLSxROWS of at least 2x2 inner corners, e.g. 9x6, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _pano_size(text: str):
    if text in ("none", "auto"):
        return text
    w, h = _size(text)
    return w, h






def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``synth`` to the ``uw360`` subcommands."""
    p = subparsers.add_parser(
        "synth", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="render synthetic underwater images with ground truth (distances, poses, corners, panorama)",
        description=(
            "Ray-trace a scene through the exact camera models of a rig (any lens, any housing) and write\n"
            "images with their ground truth into --out:\n"
            "  camN/000000.png ...         8-bit RGB images, one folder per camera in rig order\n"
            "  camN/mask.png               each camera's valid mask (255 where the pixel has a water ray)\n"
            "  rig.json, rig_basalt.json   the rig as rendered (native uw360 JSON; Basalt when it can hold it)\n"
            "  gt/poses.json               T_world_rig and T_world_cam of every frame (metres)\n"
            "  gt/camN/000000_distance.npy float32 distance along each pixel's water ray (m, 0 = invalid),\n"
            "                              with _distance.png (preview), _points.npy (camera frame),\n"
            "                              _valid.png and _object.png (object index + 1)\n"
            "  gt/panorama/000000.png ...  equirectangular colour and distance seen from the rig centre in\n"
            "                              water without a housing (the stitcher's target)\n"
            "  gt/corners.json             board scene: inner corners in the world and in every image\n"
            "  gt/scene.json, manifest.json  scene facts (dimensions, beam angle) and what was rendered\n"
            "Scenes:\n"
            + "".join(f"  {k:7s} {v}\n" for k, v in SCENES.items())
            + "Frames follow the scene's path (tank, pcv) or random board views (board), or --poses.\n"
            "Conventions: metres; world y down; camera x right, y down, z forward; pixel centres at integers."),
    )
    p.add_argument("--scene", required=True, choices=tuple(SCENES), help="the scene to render")
    p.add_argument("--rig", default="uwa360", metavar="uwa360|fukushima|FILE",
                   help="a preset or a calibration file (native uw360 JSON, Basalt JSON, Kalibr YAML, OpenCV TSCM "
                        "YAML) (default: uwa360)")
    p.add_argument("--frames", type=_positive_int, default=None, metavar="N",
                   help="number of frames along the scene's path (default: 1; with --poses: all of them, or the first N)")
    p.add_argument("--size", type=_size, default=None, metavar="WxH",
                   help="resample every camera to W x H pixels (focal lengths and centres scaled; default: the "
                        "rig's own sizes)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (created; a non-empty one is refused unless --overwrite)")
    p.add_argument("--supersample", type=_positive_int, default=2, metavar="S",
                   help="S x S sub-pixel samples per pixel for antialiasing (default: 2)")
    p.add_argument("--psf", type=float, default=0.0, metavar="SIGMA",
                   help="optical blur: spread the sub-pixel samples as a Gaussian of SIGMA pixels (0 = each pixel "
                        "averages its own area; with SIGMA > 0 use --supersample 6 or more; default: 0)")
    p.add_argument("--water", choices=tuple(render.WATER_TYPES), default=None,
                   help="water type: per-channel attenuation and backscatter, I = J exp(-beta d) + B (1 - exp(-beta d)); "
                        "'none' turns the water model off (default: clear for tank and board, coastal for pcv)")
    p.add_argument("--noise", action="store_true",
                   help=f"add sensor noise: read noise sigma {render.DEFAULT_NOISE_SIGMA} plus shot noise of variance "
                        f"{render.DEFAULT_NOISE_GAIN} * I (seeded by --seed, frame and camera)")
    p.add_argument("--noise-sigma", type=float, default=render.DEFAULT_NOISE_SIGMA, metavar="SIGMA",
                   help=f"read-noise standard deviation on [0, 1] colours with --noise (default: {render.DEFAULT_NOISE_SIGMA})")
    p.add_argument("--vignetting", action="store_true",
                   help="darken towards the corners: V = 1 + v1 r^2 + v2 r^4 (r = radius / half diagonal, "
                        f"v = {render.DEFAULT_VIGNETTING[:2]})")
    p.add_argument("--ambient", type=float, default=render.DEFAULT_AMBIENT, metavar="A",
                   help="share of ambient light in [0, 1]; the rest is a fixed light from above (1 = bare texture; "
                        f"default: {render.DEFAULT_AMBIENT})")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise and of random board poses (default: 0)")
    p.add_argument("--beam-angle", type=float, default=DEFAULT_BEAM_ANGLE_DEG, metavar="DEG",
                   help=f"pcv scene: angle between the two beams in degrees (default: {DEFAULT_BEAM_ANGLE_DEG:g})")
    p.add_argument("--board", type=_grid, default=(9, 6), metavar="COLSxROWS",
                   help="board scene: inner corners of the chessboard (default: 9x6)")
    p.add_argument("--board-square", type=float, default=0.05, metavar="M",
                   help="board scene: square size in metres (default: 0.05)")
    p.add_argument("--poses", default=None, metavar="FILE",
                   help="JSON file of rig poses to render instead of the scene's own: a list of 4x4 T_world_rig "
                        "matrices (metres), or an object with such a list under 'T_world_rig' (gt/poses.json of an "
                        "earlier render works too)")
    p.add_argument("--panorama", type=_pano_size, default="auto", metavar="WxH|auto|none",
                   help="size of the ground-truth panorama (default auto: height = the tallest camera's, at most "
                        "1024, width = 2 x height; none: no panorama)")
    p.add_argument("--no-points", action="store_true", help="do not write the 3-D point maps (_points.npy)")
    p.add_argument("--device", type=_device, default=None, metavar="cpu|cuda:N",
                   help='Warp device (default: "cuda:0" when Warp sees a CUDA device, else "cpu", said once)')
    p.add_argument("--overwrite", action="store_true",
                   help="replace the outputs of an earlier render in --out (other files there are kept)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="show Warp's own messages (kernel compilation)")
    p.set_defaults(func=run)
    return p


def load_poses(path) -> list[np.ndarray]:
    """Rig poses from JSON: a list of 4x4 matrices, {"T_world_rig": [...]}, or gt/poses.json of a render."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FormatError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(path, f"cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise FormatError(path, f"not valid JSON (line {exc.lineno}: {exc.msg})") from None
    if isinstance(doc, dict) and "frames" in doc and isinstance(doc["frames"], list):
        items = [f.get("T_world_rig") if isinstance(f, dict) else None for f in doc["frames"]]
    elif isinstance(doc, dict) and "T_world_rig" in doc:
        items = doc["T_world_rig"]
    else:
        items = doc
    if not isinstance(items, list) or not items:
        raise FormatError(path, "expected a non-empty list of 4x4 T_world_rig matrices")
    poses = []
    for i, T in enumerate(items):
        try:
            T = np.asarray(T, dtype=np.float64)
        except (TypeError, ValueError):
            raise FormatError(path, f"pose {i}: not a numeric matrix") from None
        if T.shape == (3, 4):
            T = np.vstack([T, [0, 0, 0, 1]])
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise FormatError(path, f"pose {i}: expected a finite 4x4 matrix, got shape {T.shape}")
        R = T[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise FormatError(path, f"pose {i}: the rotation part is not a proper rotation")
        poses.append(T)
    return poses


def run(args) -> int:
    """Run ``uw360 synth`` with parsed ``args``; returns the exit code (errors raise Uw360Error)."""
    from ..cli import init_warp, load_rig_arg, resolve_device
    from . import scenes

    if not 0.0 <= args.ambient <= 1.0:
        raise Uw360Error(f"--ambient must be in [0, 1], got {args.ambient}")
    if not 0.0 <= args.psf <= 5.0:
        raise Uw360Error(f"--psf must be between 0 and 5 pixels, got {args.psf}")
    if not args.noise_sigma >= 0.0:
        raise Uw360Error(f"--noise-sigma must be >= 0, got {args.noise_sigma}")
    if not args.board_square > 0.0:
        raise Uw360Error(f"--board-square must be > 0 metres, got {args.board_square}")
    wp = init_warp(getattr(args, "verbose", False))
    device = resolve_device(args.device, wp)
    rig = load_rig_arg(args.rig)
    masks = None
    if args.size is not None:
        rig, masks = render.resize_rig(rig, *args.size)
    scene = scenes.make_scene(args.scene, beam_angle_deg=args.beam_angle, board_cols=args.board[0],
                              board_rows=args.board[1], board_square=args.board_square)
    if args.poses is not None:
        poses = load_poses(args.poses)[:args.frames]
    else:
        poses = scenes.default_poses(scene, rig, args.frames or 1, seed=args.seed)
    settings = render.SynthSettings(
        supersample=args.supersample, psf_sigma=args.psf, water=args.water or scene.default_water, noise=args.noise,
        noise_sigma=args.noise_sigma, vignetting=args.vignetting, seed=args.seed, ambient=args.ambient)
    pano = None if args.panorama == "none" else args.panorama
    options = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()
               if k not in ("func", "command") and not callable(v)}
    manifest = render.synthesize(
        scene, rig, poses, Path(args.out), settings, device=device, masks=masks, panorama_size=pano,
        write_points=not args.no_points, overwrite=args.overwrite, progress=not args.quiet,
        command=options)
    notes = manifest["rig"]["basalt_notes"]
    for n in notes:
        print(f"uw360 synth: Basalt rig: {n}", file=sys.stderr)
    t = manifest["timing"]
    n_images = manifest["frames"] * len(manifest["cameras"])
    print(f"wrote {n_images} images of {len(manifest['cameras'])} cameras x {manifest['frames']} frames "
          f"({scene.name}, {device}) to {args.out} in {t['total_s']:.1f} s (rendering {t['render_s']:.1f} s)")
    return 0


def main(argv=None) -> int:
    """Stand-alone entry point (``python -m pipeline.synth.command ...``), same behaviour as ``uw360 synth``."""
    parser = argparse.ArgumentParser(prog="uw360")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(["synth", *argv] if argv[:1] != ["synth"] else argv)
    try:
        return run(args)
    except Uw360Error as exc:
        print(f"uw360: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
