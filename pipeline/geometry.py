"""NumPy-facing camera geometry: Camera.project / unproject run the uwkernels camera kernels in float64.

This module turns a ``pipeline.rig.Camera`` into the plain ``uwkernels.camera.KernelCamera`` the
kernels take, and converts arrays at the boundary. Invalid rows come back as NaN with valid = False.
"""

from __future__ import annotations

import functools

import numpy as np

from .errors import CalibrationError


def kernel_camera(cam):
    """The uwkernels description of a pipeline Camera (lens and housing packed into their slot vectors)."""
    from uwkernels import housing as housing_mod
    from uwkernels import lens as lens_mod
    from uwkernels.camera import KernelCamera

    k = lens_mod.MODELS[cam.model].pack(cam.params)
    cos_half_fov = -1.0 if cam.fov_deg is None else float(np.cos(np.radians(cam.fov_deg) / 2.0))
    if cam.housing is None:
        return KernelCamera(cam.model, k, cam.width, cam.height, cos_half_fov=cos_half_fov)
    h = cam.housing
    hp = housing_mod.pack(h.T_housing_cam[:3, :3], h.T_housing_cam[:3, 3], h.n_air, h.n_housing, h.n_water,
                          h.size, h.thickness, h.half_length or 0.0)
    return KernelCamera(cam.model, k, cam.width, cam.height, h.shape, hp, cos_half_fov)


@functools.lru_cache(maxsize=1)
def _warp():
    import warp as wp

    wp.init()
    return wp


def load_mask(cam) -> np.ndarray | None:
    """The camera's mask as an (H, W) uint8 array (read-only), or None. Raises a clear error naming the file."""
    if cam.mask is None:
        return None
    import os

    try:
        stamp = os.stat(cam.mask).st_mtime_ns
    except OSError:
        stamp = None  # let the read below report the file
    return _read_mask(str(cam.mask), stamp, cam.name, cam.width, cam.height)


@functools.lru_cache(maxsize=32)
def _read_mask(path: str, stamp, name: str, width: int, height: int) -> np.ndarray:
    # Camera.project / unproject run per call on NumPy input: read each mask file once, not every call
    # (keyed by modification time, so an edited mask is read again).
    import cv2

    m = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise CalibrationError(f"{path}: mask of camera {name!r} could not be read as an image")
    if m.shape != (height, width):
        raise CalibrationError(
            f"{path}: mask of camera {name!r} is {m.shape[1]}x{m.shape[0]}, the camera is {width}x{height}"
        )
    out = (m > 0).astype(np.uint8)
    out.flags.writeable = False
    return out


def _mask_array(cam):
    m = load_mask(cam)
    if m is None:
        return None
    return _warp().array(m, dtype=_warp().uint8, device="cpu")


def _points(a, cols: int, what: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1 and a.shape[0] == cols:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != cols:
        raise ValueError(f"{what} must have shape (N, {cols}), got {a.shape}")
    return np.ascontiguousarray(a)


def project(cam, points):
    wp = _warp()
    from uwkernels import camera as kc

    P = _points(points, 3, "points")
    kcam = kernel_camera(cam)
    uv, valid = kc.project(kcam, wp.array(P, dtype=wp.vec3d, device="cpu"), mask=_mask_array(cam))
    ok = valid.numpy().astype(bool) & np.all(np.isfinite(P), axis=1)
    out = uv.numpy().astype(np.float64).copy()
    out[~ok] = np.nan
    return out, ok


def unproject(cam, pixels):
    wp = _warp()
    from uwkernels import camera as kc

    uv = _points(pixels, 2, "pixels")
    kcam = kernel_camera(cam)
    o, d, valid = kc.unproject(kcam, wp.array(uv, dtype=wp.vec2d, device="cpu"), mask=_mask_array(cam))
    ok = valid.numpy().astype(bool) & np.all(np.isfinite(uv), axis=1)
    origins = o.numpy().astype(np.float64).copy()
    dirs = d.numpy().astype(np.float64).copy()
    origins[~ok] = np.nan
    dirs[~ok] = np.nan
    return origins, dirs, ok
