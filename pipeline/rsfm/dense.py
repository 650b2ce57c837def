"""Dense two-view reconstruction: optical flow between two frames, triangulated ray by ray on the device.

``dense_reconstruction(camera, image1, image2, R, t)`` computes DIS optical flow both ways (OpenCV, on the
CPU), keeps the pixels whose forward-backward flow returns within ``fb_max_px``, and triangulates every
remaining pixel of view 1 with its flow target through the exact camera model (``uwkernels.triangulate``,
on "cpu" or "cuda:N"). Each point carries its colour from image 1 and its standard deviation (metres)
for ``sigma_px`` pixels of matching noise, converted to an angle by the local angular size of a pixel.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import features

# Matching noise of dense flow on textured surfaces (pixels, 1 sigma) and the forward-backward bound.
DENSE_SIGMA_PX = 0.5
FB_MAX_PX = 1.0
MAX_ERROR_FACTOR = 4.0  # largest angular error per ray, in units of the angular noise
MIN_PARALLAX_DEG = 0.5


@dataclasses.dataclass
class DenseCloud:
    """points (M,3) float64 in frame 1 (metres when the pose is metric); colors (M,3) uint8 RGB; sigma (M,)
    metres; pixels (M,2) of view 1; plus the per-pixel flow (H,W,2) and valid mask (H,W)."""

    points: np.ndarray
    colors: np.ndarray
    sigma: np.ndarray
    pixels: np.ndarray
    flow: np.ndarray
    valid: np.ndarray
    timings: dict


def angular_pixel_size(camera) -> float:
    """Median angle (radians) between the water rays of horizontally and vertically adjacent pixels of a
    grid over the image: the angle one pixel of matching error turns a ray."""
    W, H = camera.width, camera.height
    us, vs = np.meshgrid(np.linspace(1, W - 2, 9), np.linspace(1, H - 2, 7))
    base = np.stack([us.ravel(), vs.ravel()], axis=1)
    _, d0, ok0 = camera.unproject(base)
    _, dx, okx = camera.unproject(base + [1.0, 0.0])
    _, dy, oky = camera.unproject(base + [0.0, 1.0])
    ok = ok0 & okx & oky
    ax = np.arccos(np.clip(np.sum(d0[ok] * dx[ok], axis=1), -1.0, 1.0))
    ay = np.arccos(np.clip(np.sum(d0[ok] * dy[ok], axis=1), -1.0, 1.0))
    return float(np.median(np.concatenate([ax, ay])))


def dense_reconstruction(camera, image1, image2, R, t, *, device: str = "cpu", flow=None, flow_back=None,
                         sigma_px: float = DENSE_SIGMA_PX, fb_max_px: float = FB_MAX_PX,
                         min_parallax_deg: float = MIN_PARALLAX_DEG, step: int = 1, preset: str = "medium",
                         prewarp=None, dtype: str = "float32", row_bands: int | None = None) -> DenseCloud:
    """A coloured point cloud with per-point uncertainty from two frames of ``camera`` and their pose.

    image1, image2: (H,W,3) uint8 RGB (or (H,W) grey). R, t: X1 = R X2 + t. flow / flow_back: optional
    precomputed (H,W,2) flows 1 -> 2 and 2 -> 1 (DIS otherwise). prewarp: optional homography (3,3) from
    image-1 to image-2 pixels for frames far apart (``features.homography_from_matches`` of the sparse
    inliers); the backward flow uses its inverse. step: keep every step-th pixel in each direction.
    row_bands: CPU threads for the triangulation (default: the CPU count). Returns a DenseCloud (points in
    frame 1).
    """
    import time

    import warp as wp

    from uwkernels.triangulate import dense_triangulate

    from ..geometry import kernel_camera

    timings = {}
    H, W = camera.height, camera.width
    img1 = np.asarray(image1)
    if img1.shape[:2] != (H, W):
        raise ValueError(f"image 1 is {img1.shape[1]}x{img1.shape[0]}, the camera is {W}x{H}")
    if np.asarray(image2).shape[:2] != (H, W):
        raise ValueError(f"image 2 is {np.asarray(image2).shape[1]}x{np.asarray(image2).shape[0]}, the camera is {W}x{H}")
    start = time.perf_counter()
    back_warp = None if prewarp is None else np.linalg.inv(prewarp)
    if flow is None:
        flow = features.dense_flow(image1, image2, preset=preset, prewarp=prewarp)
    if flow_back is None and fb_max_px is not None:
        flow_back = features.dense_flow(image2, image1, preset=preset, prewarp=back_warp)
    timings["flow"] = time.perf_counter() - start
    start = time.perf_counter()
    fb = np.ones((H, W), dtype=bool) if fb_max_px is None else features.flow_consistency(flow, flow_back, fb_max_px)
    timings["consistency"] = time.perf_counter() - start

    start = time.perf_counter()
    pitch = angular_pixel_size(camera)
    sigma_rad = sigma_px * pitch
    kcam = kernel_camera(camera)
    np_dtype = np.float32 if dtype == "float32" else np.float64
    vec2 = wp.vec2f if dtype == "float32" else wp.vec2d
    flow_dev = wp.array(np.ascontiguousarray(flow, dtype=np_dtype), dtype=vec2, device=device)
    import os

    pts, sig, val = dense_triangulate(kcam, flow_dev, R, t, sigma_rad, MAX_ERROR_FACTOR * sigma_rad + 1e-6,
                                      np.radians(min_parallax_deg), dtype=dtype,
                                      row_bands=row_bands if row_bands is not None else (os.cpu_count() or 1))
    wp.synchronize_device(device)
    timings["triangulate"] = time.perf_counter() - start
    start = time.perf_counter()
    P = pts.numpy().reshape(H, W, 3).astype(np.float64)
    S = sig.numpy().reshape(H, W).astype(np.float64)
    V = val.numpy().reshape(H, W).astype(bool) & fb
    if step > 1:
        sub = np.zeros_like(V)
        sub[::step, ::step] = True
        V &= sub
    rows, cols = np.nonzero(V)
    colors = img1[rows, cols] if img1.ndim == 3 else np.repeat(img1[rows, cols][:, None], 3, axis=1)
    timings["gather"] = time.perf_counter() - start
    return DenseCloud(points=P[rows, cols], colors=np.asarray(colors, dtype=np.uint8), sigma=S[rows, cols],
                      pixels=np.stack([cols, rows], axis=1).astype(np.float64), flow=flow, valid=V, timings=timings)
