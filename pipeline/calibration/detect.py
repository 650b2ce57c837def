"""Board corner detection: chessboards (OpenCV's findChessboardCornersSB), ChArUco boards and Kalibr
AprilGrids (cv2.aruco), each corner with its board id so that partly visible boards still count.

A ``Detection`` holds one view: corner ids (K,) int64 into ``Board.object_points``, pixels (K, 2)
float64 (pixel centres at integer coordinates, OpenCV's convention), the image size, and, for a view that
cannot be used, ``rejected`` with the reason (no board, too few corners, corners on one line, unreadable
image, ...). Rejected views are kept so that reports can say why each one was left out.

Chessboard corners are refined with ``cv2.cornerSubPix`` in a window scaled to the local square size
(on the GoPro fisheye set this lowers the calibrated RMS from 0.63 to 0.61 px at a fraction of the cost
of findChessboardCornersSB's CALIB_CB_ACCURACY mode). Detection runs on several threads (OpenCV releases
the GIL).
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..errors import CalibrationError
from .boards import Board
from ..progress import Progress

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
# A view needs this many corners (and at least this share of a chessboard) to constrain a pose well.
MIN_CORNERS = 8
# Corners whose spread across the smaller principal axis is below this fraction of the larger are nearly
# collinear: the pose (and everything else) is ill-determined from them.
MIN_CORNER_SPREAD = 0.05
# cornerSubPix half-window as a fraction of the smallest neighbour spacing on the board (px), and its range.
SUBPIX_WINDOW_FRACTION = 0.15
SUBPIX_HALF_WINDOW_RANGE = (2, 10)
SUBPIX_CRITERIA = (3, 50, 1e-4)  # cv2.TERM_CRITERIA_EPS + MAX_ITER, iterations, epsilon (px)
# A refined chessboard corner that moved further than this (px) is left where the detector put it.
SUBPIX_MAX_SHIFT_PX = 2.0


@dataclasses.dataclass
class Detection:
    """Corners of one board view. ids: (K,) int64; corners: (K, 2) float64 pixels; image_size (w, h)."""

    name: str
    ids: np.ndarray
    corners: np.ndarray
    image_size: tuple
    rejected: str | None = None

    @property
    def ok(self) -> bool:
        return self.rejected is None

    @property
    def n(self) -> int:
        return int(self.ids.shape[0])

    def subset(self, keep: np.ndarray) -> "Detection":
        return Detection(self.name, self.ids[keep], self.corners[keep], self.image_size, self.rejected)


def empty(name: str, image_size, reason: str) -> Detection:
    return Detection(name, np.zeros(0, dtype=np.int64), np.zeros((0, 2)), tuple(image_size), reason)


def check_view(det: Detection, board: Board, min_corners: int = MIN_CORNERS) -> Detection:
    """Mark a detection rejected (with the reason) when it cannot constrain a calibration."""
    if not det.ok:
        return det
    if det.n < min_corners:
        det.rejected = f"only {det.n} board corners found (at least {min_corners} needed)"
        return det
    if len(np.unique(det.ids)) != det.n:
        det.rejected = "duplicate corner ids (another board or a misread marker in view)"
        return det
    P = det.corners - det.corners.mean(axis=0)
    s = np.linalg.svd(P, compute_uv=False)
    if s[0] <= 0 or s[1] / s[0] < MIN_CORNER_SPREAD:
        det.rejected = "the corners found lie nearly on one line (the view does not constrain a pose)"
        return det
    Q = board.object_points[det.ids, :2]
    sq = np.linalg.svd(Q - Q.mean(axis=0), compute_uv=False)
    if sq[0] <= 0 or sq[1] / sq[0] < MIN_CORNER_SPREAD:
        det.rejected = "the corners found belong to one row of the board (the view does not constrain a pose)"
    return det


def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    image = np.asarray(image)
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating):
            scale = 255.0 if image.max() <= 1.0 else 1.0
            image = np.clip(image * scale, 0, 255).astype(np.uint8)
        else:
            image = np.clip(image / max(1, image.max()) * 255.0, 0, 255).astype(np.uint8)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return image


def _refine_chessboard(gray: np.ndarray, corners: np.ndarray, board: Board) -> np.ndarray:
    import cv2

    grid = corners.reshape(board.rows, board.cols, 2)
    spacing = min(np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
                  np.linalg.norm(np.diff(grid, axis=0), axis=2).min())
    lo, hi = SUBPIX_HALF_WINDOW_RANGE
    half = int(np.clip(round(SUBPIX_WINDOW_FRACTION * spacing), lo, hi))
    refined = cv2.cornerSubPix(gray, corners.astype(np.float32).reshape(-1, 1, 2).copy(), (half, half), (-1, -1),
                               SUBPIX_CRITERIA).reshape(-1, 2).astype(np.float64)
    moved = np.linalg.norm(refined - corners, axis=1) > SUBPIX_MAX_SHIFT_PX
    refined[moved] = corners[moved]
    return refined


def detect_image(image: np.ndarray, board: Board, name: str = "image", min_corners: int = MIN_CORNERS) -> Detection:
    """Find the board's corners in one image (uint8 grey or BGR, (H, W[, C])). Never raises for a board
    that is not found: the Detection is marked rejected with the reason instead."""
    import cv2

    gray = _gray(image)
    size = (gray.shape[1], gray.shape[0])
    if board.kind == "chessboard":
        found, corners = cv2.findChessboardCornersSB(gray, (board.cols, board.rows), flags=cv2.CALIB_CB_EXHAUSTIVE)
        if not found or corners is None:
            return empty(name, size, f"no {board.cols}x{board.rows} chessboard found (the whole board must be visible)")
        corners = _refine_chessboard(gray, corners.reshape(-1, 2).astype(np.float64), board)
        det = Detection(name, np.arange(board.n_points, dtype=np.int64), corners, size)
    elif board.kind == "charuco":
        detector = cv2.aruco.CharucoDetector(board.cv_charuco_board())
        ch_corners, ch_ids, _, marker_ids = detector.detectBoard(gray)
        if ch_ids is None or len(ch_ids) == 0:
            n_markers = 0 if marker_ids is None else len(marker_ids)
            return empty(name, size, f"no ChArUco corners found ({n_markers} markers of {board.dictionary} seen)")
        det = Detection(name, ch_ids.reshape(-1).astype(np.int64), ch_corners.reshape(-1, 2).astype(np.float64), size)
    else:
        det = _detect_aprilgrid(gray, board, name, size)
        if not det.ok:
            return det
    order = np.argsort(det.ids, kind="stable")
    det = det.subset(order)
    return check_view(det, board, min_corners)


def _detect_aprilgrid(gray: np.ndarray, board: Board, name: str, size) -> Detection:
    import cv2

    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(board.aruco_dictionary(), params)
    marker_corners, marker_ids, _ = detector.detectMarkers(gray)
    if marker_ids is None or len(marker_ids) == 0:
        return empty(name, size, f"no AprilTags of family {board.dictionary} found")
    n_tags = board.cols * board.rows
    # OpenCV returns each tag's corners top-left, top-right, bottom-right, bottom-left of the printed tag;
    # Kalibr numbers them bottom-left, bottom-right, top-right, top-left: cv2 corner j is Kalibr corner
    # KALIBR_FROM_CV[j].
    kalibr_from_cv = np.array([3, 2, 1, 0])
    ids, pts = [], []
    for c, i in zip(marker_corners, marker_ids.reshape(-1)):
        if 0 <= i < n_tags:
            ids.append(4 * int(i) + kalibr_from_cv)
            pts.append(np.asarray(c, dtype=np.float64).reshape(4, 2))
    if not ids:
        return empty(name, size, f"AprilTags found, but none with an id of this {board.cols}x{board.rows} grid")
    return Detection(name, np.concatenate(ids).astype(np.int64), np.concatenate(pts), size)


def list_images(folder) -> list:
    """Image files directly in ``folder``, sorted by name. Raises CalibrationError naming the folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: not a folder of images")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    return files


def detect_files(files, board: Board, min_corners: int = MIN_CORNERS, progress: bool = True,
                 label: str = "detecting corners", workers: int | None = None) -> list:
    """Detect the board in each image file (on ``workers`` threads). Returns Detections in file order,
    named after the file; unreadable images and images of another size than the first are rejected."""
    import cv2

    files = [Path(f) for f in files]
    bar = Progress(len(files), label, enabled=progress)

    def one(path: Path) -> Detection:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            det = empty(path.name, (0, 0), "the file could not be read as an image")
        else:
            det = detect_image(image, board, path.name, min_corners)
        bar.step(path.name)
        return det

    workers = workers or max(1, min(len(files), os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        dets = list(pool.map(one, files))
    bar.close()
    sizes = [d.image_size for d in dets if d.image_size != (0, 0)]
    if sizes:
        first = sizes[0]
        for d in dets:
            if d.image_size not in ((0, 0), first) and d.ok:
                d.rejected = f"image is {d.image_size[0]}x{d.image_size[1]}, the others {first[0]}x{first[1]}"
    return dets


def detect_folder(folder, board: Board, **kwargs) -> list:
    """Detect the board in every image of ``folder`` (sorted by name). Raises when there are no images."""
    files = list_images(folder)
    if not files:
        raise CalibrationError(f"{folder}: no images found (looked for {', '.join(IMAGE_SUFFIXES)})")
    return detect_files(files, board, **kwargs)


def detect_rig_folder(folder, board: Board, **kwargs) -> dict:
    """A rig's views: ``folder/<camera>/<frame>.<ext>``, one subfolder per camera (sorted by name); images
    with the same file stem in different subfolders were taken at the same time.

    Returns {camera name: {frame stem: Detection}}.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: not a folder (expected one subfolder of images per camera)")
    cams = sorted(p for p in folder.iterdir() if p.is_dir() and list_images(p))
    if not cams:
        raise CalibrationError(f"{folder}: no camera subfolders with images (expected {folder}/cam0/*.png, "
                               f"{folder}/cam1/*.png, ...; images with the same name are one instant)")
    out = {}
    for cam in cams:
        files = list_images(cam)
        dets = detect_files(files, board, label=f"detecting corners ({cam.name})", **kwargs)
        out[cam.name] = {Path(f).stem: d for f, d in zip(files, dets)}
    return out
