"""Dense two-view triangulation of a housed camera: every pixel of view 1 and its flow target in view 2.

Per pixel (row, col) of view 1: the water ray of the pixel centre u1 = (col, row) and of u2 = u1 + flow,
both through the composed lens + housing unprojection of ``uwkernels.camera`` (compile-time specialised
per lens and housing); ray 2 moved into frame 1 by (R, t) (X1 = R X2 + t); the midpoint of the common
perpendicular; validity: both rays valid, u2 inside the image, a positive distance along each ray
(cheirality), parallax at least ``min_parallax_cos`` and the angular error in each view at most
``max_error`` (radians). The uncertainty is the square root of the largest eigenvalue of
sigma^2 (sum_k P_k / lambda_k^2)^-1 (P_k = I - d_k d_k^T, lambda_k the distance along ray k), the
Gauss-Newton covariance for angular noise sigma on both rays (see pipeline.rsfm.triangulation).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from . import housing as housing_mod
from . import lens as lens_mod
from .bands import launch_rows
from .camera import KERNELS, KernelCamera, _params, in_image
from .types import float_types


@wp.func
def _angle_between(a: Any, b: Any):
    return wp.atan2(wp.length(wp.cross(a, b)), wp.dot(a, b))


@wp.func
def _sym_min_eig(a00: Any, a01: Any, a02: Any, a11: Any, a12: Any, a22: Any):
    """Smallest eigenvalue of a symmetric 3x3 matrix (closed form, trigonometric)."""
    one = type(a00)(1.0)
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / type(a00)(3.0)
    b00 = a00 - q
    b11 = a11 - q
    b22 = a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + type(a00)(2.0) * p1
    p = wp.sqrt(p2 / type(a00)(6.0))
    result = q
    if p > type(a00)(0.0):
        inv = one / p
        c00 = b00 * inv
        c11 = b11 * inv
        c22 = b22 * inv
        c01 = a01 * inv
        c02 = a02 * inv
        c12 = a12 * inv
        det = c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02)
        r = wp.clamp(det / type(a00)(2.0), -one, one)
        phi = wp.acos(r) / type(a00)(3.0)
        # Eigenvalues q + 2p cos(phi + 2 pi k / 3); the smallest is k = 1.
        result = q + type(a00)(2.0) * p * wp.cos(phi + type(a00)(2.0943951023931953))
    return result


def _make_dense_kernel(lens_name: str, shape: str):
    unproject_pixel = KERNELS[(lens_name, shape)]["unproject_pixel"]

    @wp.kernel(enable_backward=False, module="unique")
    def dense_triangulate(k: Any, h: Any, cos_half_fov: Any, width: int, height: int,
                          flow: wp.array2d(dtype=Any), R: Any, t: Any, sigma_rad: Any, max_error: Any,
                          min_parallax_cos: Any, row0: int, points: wp.array2d(dtype=Any), sigma: wp.array2d(dtype=Any),
                          valid: wp.array2d(dtype=wp.uint8)):
        r, col = wp.tid()
        row = r + row0
        zero = type(sigma_rad)(0.0)
        one = type(sigma_rad)(1.0)
        f = flow[row, col]
        uv1 = wp.vector(type(sigma_rad)(col), type(sigma_rad)(row))
        uv2 = uv1 + wp.vector(type(sigma_rad)(f[0]), type(sigma_rad)(f[1]))
        o1, d1, ok1 = wp.static(unproject_pixel)(k, h, uv1, cos_half_fov)
        o2c, d2c, ok2 = wp.static(unproject_pixel)(k, h, uv2, cos_half_fov)
        ok = ok1 and ok2 and in_image(uv2, width, height)
        o2 = R * o2c + t
        d2 = R * d2c
        w = o1 - o2
        b = wp.dot(d1, d2)
        dd = wp.dot(d1, w)
        e = wp.dot(d2, w)
        den = one - b * b
        ok = ok and den > type(sigma_rad)(1e-12) and b <= min_parallax_cos
        X = wp.vector(zero, zero, zero)
        s = zero
        if ok:
            lam1 = (b * e - dd) / den
            lam2 = (e - b * dd) / den
            X = type(sigma_rad)(0.5) * ((o1 + lam1 * d1) + (o2 + lam2 * d2))
            u1 = X - o1
            u2 = X - o2
            ok = lam1 > zero and lam2 > zero
            ok = ok and _angle_between(d1, u1) <= max_error and _angle_between(d2, u2) <= max_error
            l1 = wp.dot(u1, u1)
            l2 = wp.dot(u2, u2)
            # Information sum_k (I - d d^T) / lambda_k^2, its smallest eigenvalue.
            i1 = one / l1
            i2 = one / l2
            a00 = (one - d1[0] * d1[0]) * i1 + (one - d2[0] * d2[0]) * i2
            a11 = (one - d1[1] * d1[1]) * i1 + (one - d2[1] * d2[1]) * i2
            a22 = (one - d1[2] * d1[2]) * i1 + (one - d2[2] * d2[2]) * i2
            a01 = -(d1[0] * d1[1]) * i1 - (d2[0] * d2[1]) * i2
            a02 = -(d1[0] * d1[2]) * i1 - (d2[0] * d2[2]) * i2
            a12 = -(d1[1] * d1[2]) * i1 - (d2[1] * d2[2]) * i2
            ev = _sym_min_eig(a00, a01, a02, a11, a12, a22)
            if ev > zero:
                s = sigma_rad / wp.sqrt(ev)
            else:
                ok = False
        points[row, col] = X
        sigma[row, col] = s
        valid[row, col] = wp.uint8(1) if ok else wp.uint8(0)

    return dense_triangulate


DENSE_KERNELS = {(ln, sh): _make_dense_kernel(ln, sh) for ln in lens_mod.MODELS
                 for sh in (housing_mod.NONE, *housing_mod.SHAPES)}


def dense_triangulate(cam: KernelCamera, flow: wp.array, R, t, sigma_rad: float, max_error: float,
                      min_parallax: float = 0.0, dtype: str = "float32", out=None, row_bands: int = 1):
    """Triangulate every pixel of view 1 with its flow target in view 2.

    flow: (H, W) vec2 device array (pixels, view 1 -> view 2; the precision of ``dtype``). R (3,3), t (3,):
    X1 = R X2 + t (metres). sigma_rad: angular noise of one ray; max_error: largest angular error (radians)
    in either view; min_parallax: smallest angle between the two rays (radians). out: optional
    preallocated (points (H,W) vec3, sigma (H,W) scalar, valid (H,W) uint8) to fill. row_bands: on the
    CPU, launch this many row bands from as many threads (Warp's CPU backend runs one launch on one
    thread and releases the GIL); ignored on CUDA.
    Returns (points, sigma, valid) on the flow's device, points in frame 1.
    """
    ft = float_types(dtype)
    shape = (cam.height, cam.width)
    if tuple(flow.shape) != shape or flow.dtype != ft["vec2"]:
        raise ValueError(f"flow must be a {ft['vec2'].__name__} array of shape {shape}, got {flow.dtype} {tuple(flow.shape)}")
    device = flow.device
    if out is None:
        out = (wp.empty(shape, dtype=ft["vec3"], device=device), wp.empty(shape, dtype=ft["scalar"], device=device),
               wp.empty(shape, dtype=wp.uint8, device=device))
    k, h = _params(cam, ft)
    mat = wp.types.matrix(shape=(3, 3), dtype=ft["scalar"])
    Rw = mat(*np.asarray(R, dtype=ft["np"]).ravel())
    tw = ft["vec3"](*np.asarray(t, dtype=ft["np"]).ravel())
    S = ft["scalar"]
    kernel = DENSE_KERNELS[(cam.lens, cam.housing)]
    args = [k, h, S(cam.cos_half_fov), cam.width, cam.height, flow, Rw, tw, S(sigma_rad), S(max_error),
            S(float(np.cos(min_parallax)))]

    launch_rows(kernel, (cam.height, cam.width), args, list(out), device, row_bands)
    return out
