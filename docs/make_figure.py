"""The README's picture: the four rendered fisheye inputs, the stitched colour panorama, its distance
panorama and the ground-truth distance, from the outputs of

    uw360 synth --scene tank --rig uwa360 --size 1014x760 --frames 1 --out synth --panorama 1024x512
    uw360 stitch --rig synth/rig.json --input synth --out pano --matching-size 512 --pano-size 1024x512 --device cpu

Usage: python docs/make_figure.py SYNTH_DIR STITCH_DIR OUT.jpg|OUT.png
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from pipeline.sinks import distance_preview_bgr

WIDTH = 1024  # the figure's width, that of the panorama
LABEL_PX = 22


def _read(path: Path, flags=cv2.IMREAD_COLOR) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise SystemExit(f"{path}: missing or not an image")
    return img


def _load(path: Path) -> np.ndarray:
    try:
        return np.load(path)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"{path}: missing or not a NumPy array ({exc})")


def _labelled(img: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((LABEL_PX, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (6, LABEL_PX - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, img])


def main(synth: Path, stitched: Path, out: Path) -> None:
    cams = sorted(p for p in synth.glob("cam*") if p.is_dir())
    if not cams:
        raise SystemExit(f"{synth}: no camN/ folders (the output of uw360 synth)")
    tile_w = WIDTH // len(cams)
    inputs = []
    for cam in cams:
        img = _read(cam / "000000.png")
        h = round(img.shape[0] * tile_w / img.shape[1])
        inputs.append(cv2.resize(img, (tile_w, h), interpolation=cv2.INTER_AREA))
    row = np.hstack(inputs)
    row = np.pad(row, ((0, 0), (0, WIDTH - row.shape[1]), (0, 0)), constant_values=255)
    pano = _read(stitched / "pano" / "000000.png")
    distance = _load(stitched / "distance" / "000000.npy")
    truth = _load(synth / "gt" / "panorama" / "000000_distance.npy")
    known = 100.0 * float(np.mean(distance > 0))
    parts = [
        _labelled(row, f"inputs: {len(cams)} Triple Sphere fisheye cameras (220 deg) in an acrylic tube, rendered"),
        _labelled(pano, "stitched 360 x 180 deg panorama (colour)"),
        _labelled(distance_preview_bgr(distance), f"stitched distance, 0.5 m red .. far blue, black unknown ({known:.0f} % known)"),
        _labelled(distance_preview_bgr(truth), "ground-truth distance"),
    ]
    fig = np.vstack([cv2.resize(p, (WIDTH, round(p.shape[0] * WIDTH / p.shape[1]))) for p in parts])
    params = [cv2.IMWRITE_JPEG_QUALITY, 88] if out.suffix.lower() in (".jpg", ".jpeg") else [cv2.IMWRITE_PNG_COMPRESSION, 9]
    if not cv2.imwrite(str(out), fig, params):
        raise SystemExit(f"{out}: could not write")
    print(f"wrote {out} ({fig.shape[1]}x{fig.shape[0]})")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]))
