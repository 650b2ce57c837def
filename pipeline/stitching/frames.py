"""Frame folders for stitching: ``camN/<frame>.<ext>`` (the layout ``uw360 synth`` writes, with optional
``camN/mask.png``) or one 2x2 mosaic image per frame (cameras in reading order: top-left cam0, top-right
cam1, bottom-left cam2, bottom-right cam3)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..errors import FormatError, Uw360Error

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


@dataclasses.dataclass
class FrameSet:
    """Where the frames of one rig are. ``frames`` lists frame names; ``load(name)`` gives BGR images."""

    root: Path
    ncam: int
    frames: list
    mosaic: bool
    camera_dirs: list
    masks: list  # per camera: path of a mask.png or None

    def paths(self, frame: str) -> list:
        if self.mosaic:
            return [self._find(self.root, frame)]
        return [self._find(d, frame) for d in self.camera_dirs]

    @staticmethod
    def _find(folder: Path, frame: str):
        for ext in IMAGE_EXTENSIONS:
            p = folder / f"{frame}{ext}"
            if p.exists():
                return p
        return folder / f"{frame}.png"

    def load(self, frame: str, size: tuple) -> list:
        """The frame's images as (H, W, 3) uint8 BGR, checked against the rig's (width, height)."""
        import cv2

        width, height = size
        paths = self.paths(frame)
        images = []
        for p in paths:
            if not p.exists():
                raise FormatError(p, f"missing image of frame {frame!r}")
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise FormatError(p, "unreadable or corrupt image")
            images.append(img)
        if self.mosaic:
            img = images[0]
            if img.shape[:2] != (2 * height, 2 * width):
                raise FormatError(paths[0], f"mosaic is {img.shape[1]}x{img.shape[0]}, expected {2 * width}x{2 * height} "
                                            f"(2x2 cameras of {width}x{height})")
            images = [img[r * height:(r + 1) * height, c * width:(c + 1) * width] for r in range(2) for c in range(2)]
        for p, img in zip(paths * (4 if self.mosaic else 1), images):
            if img.shape[:2] != (height, width):
                raise FormatError(p, f"image is {img.shape[1]}x{img.shape[0]}, the rig's camera is {width}x{height}")
        return [np.ascontiguousarray(i) for i in images]


def discover(root, ncam: int, mosaic: bool = False) -> FrameSet:
    """Find the frames under ``root``. Frames missing in some camera folder are still listed (loading them
    reports which file is missing), so a dropped camera is reported per frame, not silently skipped."""
    root = Path(root)
    if not root.is_dir():
        raise Uw360Error(f"{root}: input folder does not exist")
    if mosaic:
        if ncam != 4:
            raise Uw360Error(f"--mosaic needs a four-camera rig, this one has {ncam}")
        frames = sorted(p.stem for p in root.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.stem != "mask")
        if not frames:
            raise Uw360Error(f"{root}: no mosaic images ({', '.join(IMAGE_EXTENSIONS)})")
        return FrameSet(root, ncam, frames, True, [], [None] * ncam)
    dirs = [root / f"cam{i}" for i in range(ncam)]
    missing = [str(d) for d in dirs if not d.is_dir()]
    if missing:
        raise Uw360Error(f"{root}: expected camera folders cam0..cam{ncam - 1}; missing {', '.join(missing)}")
    names = set()
    for d in dirs:
        names |= {p.stem for p in d.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.stem != "mask"}
    if not names:
        raise Uw360Error(f"{root}: no frames in the camera folders")
    masks = [(d / "mask.png") if (d / "mask.png").exists() else None for d in dirs]
    return FrameSet(root, ncam, sorted(names), False, dirs, masks)
