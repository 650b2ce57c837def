"""Camera kernels: lens + housing composed at compile time; ray tables, point projection and unprojection.

A ``KernelCamera`` is the plain description the kernels need (no file knowledge): the lens model's name
and packed parameters (uwkernels.lens), the housing shape ("none" for a camera in air) and packed housing
parameters (uwkernels.housing), the image size and the cosine of half the lens's field of view.

Kernels are generated per (lens, housing) pair by factories at import time; each lives in its own Warp
module (``module="unique"``) so that only the pairs in use are compiled.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import warp as wp

from . import housing as housing_mod
from . import lens as lens_mod
from .types import HOUSING_SLOTS, LENS_SLOTS, float_types


@dataclasses.dataclass(frozen=True)
class KernelCamera:
    """What the camera kernels need. lens_params: (12,) float64 from ``MODELS[lens].pack``; housing_params:
    (20,) float64 from ``housing.pack`` (ignored for "none"); cos_half_fov = -1 for no field-of-view limit."""

    lens: str
    lens_params: np.ndarray
    width: int
    height: int
    housing: str = housing_mod.NONE
    housing_params: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(HOUSING_SLOTS))
    cos_half_fov: float = -1.0

    def __post_init__(self):
        if self.lens not in lens_mod.MODELS:
            raise ValueError(f"unknown lens model {self.lens!r}; known: {', '.join(lens_mod.MODELS)}")
        if self.housing != housing_mod.NONE and self.housing not in housing_mod.SHAPES:
            raise ValueError(f"unknown housing shape {self.housing!r}; known: none, {', '.join(housing_mod.SHAPES)}")
        if np.shape(self.lens_params) != (LENS_SLOTS,) or np.shape(self.housing_params) != (HOUSING_SLOTS,):
            raise ValueError("lens_params must have 12 slots and housing_params 20 (use the pack functions)")


@wp.func
def in_image(uv: Any, width: int, height: int):
    half = type(uv[0])(0.5)
    return uv[0] >= -half and uv[1] >= -half and uv[0] <= type(uv[0])(width) - half and uv[1] <= type(uv[0])(height) - half


@wp.func
def mask_ok(mask: wp.array2d(dtype=wp.uint8), uv: Any, use_mask: int):
    if use_mask == 0:
        return True
    col = int(wp.floor(uv[0] + type(uv[0])(0.5)))
    row = int(wp.floor(uv[1] + type(uv[0])(0.5)))
    col = wp.clamp(col, 0, mask.shape[1] - 1)
    row = wp.clamp(row, 0, mask.shape[0] - 1)
    return mask[row, col] != wp.uint8(0)


def _make_kernels(lens_name: str, shape: str) -> dict:
    lens = lens_mod.MODELS[lens_name]
    to_water = housing_mod.TO_WATER[shape]
    from_water = housing_mod.FROM_WATER[shape]

    @wp.func
    def unproject_pixel(k: Any, h: Any, uv: Any, cos_half_fov: Any):
        d_air, ok = wp.static(lens.unproject)(k, uv)
        ok = ok and d_air[2] >= cos_half_fov
        o, w, ok2 = wp.static(to_water)(h, d_air)
        return o, w, ok and ok2

    @wp.func
    def project_point(k: Any, h: Any, X: Any, cos_half_fov: Any):
        d_air, ok = wp.static(from_water)(h, X)
        ok = ok and d_air[2] >= cos_half_fov
        p, ok2 = wp.static(lens.project)(k, d_air)
        return p, ok and ok2

    @wp.kernel(enable_backward=False, module="unique")
    def ray_table(k: Any, h: Any, cos_half_fov: Any, mask: wp.array2d(dtype=wp.uint8), use_mask: int,
                  origin: wp.array2d(dtype=Any), direction: wp.array2d(dtype=Any),
                  moment: wp.array2d(dtype=Any), valid: wp.array2d(dtype=wp.uint8)):
        row, col = wp.tid()
        uv = wp.vector(type(cos_half_fov)(col), type(cos_half_fov)(row))
        o, w, ok = unproject_pixel(k, h, uv, cos_half_fov)
        ok = ok and mask_ok(mask, uv, use_mask)
        origin[row, col] = o
        direction[row, col] = w
        moment[row, col] = wp.cross(o, w)
        valid[row, col] = wp.uint8(1) if ok else wp.uint8(0)

    @wp.kernel(enable_backward=False, module="unique")
    def unproject_points(k: Any, h: Any, cos_half_fov: Any, width: int, height: int,
                         mask: wp.array2d(dtype=wp.uint8), use_mask: int, uv: wp.array(dtype=Any),
                         origin: wp.array(dtype=Any), direction: wp.array(dtype=Any), valid: wp.array(dtype=wp.uint8)):
        i = wp.tid()
        p = uv[i]
        o, w, ok = unproject_pixel(k, h, p, cos_half_fov)
        ok = ok and in_image(p, width, height) and mask_ok(mask, p, use_mask)
        origin[i] = o
        direction[i] = w
        valid[i] = wp.uint8(1) if ok else wp.uint8(0)

    @wp.kernel(enable_backward=False, module="unique")
    def project_points(k: Any, h: Any, cos_half_fov: Any, width: int, height: int,
                       mask: wp.array2d(dtype=wp.uint8), use_mask: int, points: wp.array(dtype=Any),
                       uv: wp.array(dtype=Any), valid: wp.array(dtype=wp.uint8)):
        i = wp.tid()
        p, ok = project_point(k, h, points[i], cos_half_fov)
        ok = ok and in_image(p, width, height) and mask_ok(mask, p, use_mask)
        uv[i] = p
        valid[i] = wp.uint8(1) if ok else wp.uint8(0)

    return dict(ray_table=ray_table, unproject_points=unproject_points, project_points=project_points,
                unproject_pixel=unproject_pixel, project_point=project_point)


def _make_lens_kernels(lens_name: str) -> dict:
    lens = lens_mod.MODELS[lens_name]

    @wp.kernel(enable_backward=False, module="unique")
    def project_jacobians(k: Any, points: wp.array(dtype=Any), uv: wp.array(dtype=Any),
                          d_uv_d_point: wp.array(dtype=Any), d_uv_d_params: wp.array(dtype=Any),
                          valid: wp.array(dtype=wp.uint8)):
        i = wp.tid()
        p, Jp, Jk, ok = wp.static(lens.project_jacobians)(k, points[i])
        uv[i] = p
        d_uv_d_point[i] = Jp
        d_uv_d_params[i] = Jk
        valid[i] = wp.uint8(1) if ok else wp.uint8(0)

    @wp.kernel(enable_backward=False, module="unique")
    def unproject_jacobian(k: Any, uv: wp.array(dtype=Any), ray: wp.array(dtype=Any),
                           d_ray_d_uv: wp.array(dtype=Any), valid: wp.array(dtype=wp.uint8)):
        # The unprojection of a scale-invariant projection satisfies J_p * J_u = I and r^T J_u = 0
        # (the ray stays unit), so J_u is the first two columns of inv([J_p; r^T]).
        i = wp.tid()
        r, ok = wp.static(lens.unproject)(k, uv[i])
        p, Jp, Jk, ok2 = wp.static(lens.project_jacobians)(k, r)
        A = wp.matrix(Jp[0, 0], Jp[0, 1], Jp[0, 2], Jp[1, 0], Jp[1, 1], Jp[1, 2], r[0], r[1], r[2], shape=(3, 3))
        Ai = wp.inverse(A)
        Ju = wp.matrix(Ai[0, 0], Ai[0, 1], Ai[1, 0], Ai[1, 1], Ai[2, 0], Ai[2, 1], shape=(3, 2))
        ray[i] = r
        d_ray_d_uv[i] = Ju
        valid[i] = wp.uint8(1) if (ok and ok2) else wp.uint8(0)

    return dict(project_jacobians=project_jacobians, unproject_jacobian=unproject_jacobian)


# KERNELS[(lens, housing)] holds the kernels above and, for other device modules (renderer, sweep), the
# composed device functions unproject_pixel(k, h, uv, cos_half_fov) -> (origin, direction, valid) and
# project_point(k, h, X, cos_half_fov) -> (pixel, valid) (no image-bound or mask test).
KERNELS = {(ln, sh): _make_kernels(ln, sh) for ln in lens_mod.MODELS for sh in (housing_mod.NONE, *housing_mod.SHAPES)}
LENS_KERNELS = {ln: _make_lens_kernels(ln) for ln in lens_mod.MODELS}


# ----------------------------------------------------------------------------------------- launch functions


def device_params(cam: KernelCamera, dtype="float32"):
    """The camera's packed lens and housing vectors as Warp values of the given precision."""
    return _params(cam, float_types(dtype))


def _params(cam: KernelCamera, ft: dict):
    return ft["lens"](*cam.lens_params.astype(ft["np"])), ft["housing"](*cam.housing_params.astype(ft["np"]))


def _mask_arg(mask, cam: KernelCamera, device):
    if mask is None:
        return wp.zeros((1, 1), dtype=wp.uint8, device=device), 0
    if tuple(mask.shape) != (cam.height, cam.width) or mask.dtype != wp.uint8:
        raise ValueError(f"mask must be a uint8 array of shape ({cam.height}, {cam.width}), got {mask.dtype} {tuple(mask.shape)}")
    return mask, 1


@dataclasses.dataclass
class RayTable:
    """Per-pixel water rays of one camera, (H, W) device arrays in the camera frame; valid is 0/1."""

    origin: wp.array
    direction: wp.array
    moment: wp.array
    valid: wp.array
    no_mask: wp.array | None = None  # a 1x1 placeholder for mask=None, allocated once with the table


def ray_table(cam: KernelCamera, device="cpu", dtype="float32", mask=None, out: RayTable | None = None) -> RayTable:
    """Water ray (origin on the outer housing surface, unit direction, Plucker moment) of every pixel.

    mask: optional (H, W) uint8 device array, non-zero where pixels are usable. out: preallocated RayTable
    to fill (per-frame reuse). Pixel (row, col) is the ray through pixel centre u = col, v = row.
    """
    ft = float_types(dtype)
    shape = (cam.height, cam.width)
    if out is None:
        out = RayTable(wp.empty(shape, dtype=ft["vec3"], device=device), wp.empty(shape, dtype=ft["vec3"], device=device),
                       wp.empty(shape, dtype=ft["vec3"], device=device), wp.empty(shape, dtype=wp.uint8, device=device))
    k, h = _params(cam, ft)
    if mask is None:
        if out.no_mask is None:
            out.no_mask = wp.zeros((1, 1), dtype=wp.uint8, device=device)
        m, use = out.no_mask, 0
    else:
        m, use = _mask_arg(mask, cam, device)
    wp.launch(KERNELS[(cam.lens, cam.housing)]["ray_table"], dim=shape, device=device,
              inputs=[k, h, ft["scalar"](cam.cos_half_fov), m, use, out.origin, out.direction, out.moment, out.valid])
    return out


def unproject(cam: KernelCamera, uv: wp.array, mask=None):
    """(N,) vec2 pixels -> water-ray origins (N,) vec3, unit directions (N,) vec3, valid (N,) uint8."""
    ft = float_types(uv.dtype._wp_scalar_type_)
    n = uv.shape[0]
    device = uv.device
    origin = wp.empty(n, dtype=ft["vec3"], device=device)
    direction = wp.empty(n, dtype=ft["vec3"], device=device)
    valid = wp.empty(n, dtype=wp.uint8, device=device)
    k, h = _params(cam, ft)
    m, use = _mask_arg(mask, cam, device)
    wp.launch(KERNELS[(cam.lens, cam.housing)]["unproject_points"], dim=n, device=device,
              inputs=[k, h, ft["scalar"](cam.cos_half_fov), cam.width, cam.height, m, use, uv, origin, direction, valid])
    return origin, direction, valid


def project(cam: KernelCamera, points: wp.array, mask=None):
    """(N,) vec3 points in the camera frame (in water when housed) -> pixels (N,) vec2, valid (N,) uint8."""
    ft = float_types(points.dtype._wp_scalar_type_)
    n = points.shape[0]
    device = points.device
    uv = wp.empty(n, dtype=ft["vec2"], device=device)
    valid = wp.empty(n, dtype=wp.uint8, device=device)
    k, h = _params(cam, ft)
    m, use = _mask_arg(mask, cam, device)
    wp.launch(KERNELS[(cam.lens, cam.housing)]["project_points"], dim=n, device=device,
              inputs=[k, h, ft["scalar"](cam.cos_half_fov), cam.width, cam.height, m, use, points, uv, valid])
    return uv, valid


def lens_project_jacobians(cam: KernelCamera, points: wp.array):
    """Lens only (no housing): pixels, d_uv_d_point (N,2,3), d_uv_d_params (N,2,12), valid (N,) uint8."""
    ft = float_types(points.dtype._wp_scalar_type_)
    n = points.shape[0]
    device = points.device
    uv = wp.empty(n, dtype=ft["vec2"], device=device)
    jp = wp.empty(n, dtype=ft["mat23"], device=device)
    jk = wp.empty(n, dtype=ft["mat2x12"], device=device)
    valid = wp.empty(n, dtype=wp.uint8, device=device)
    k, _ = _params(cam, ft)
    wp.launch(LENS_KERNELS[cam.lens]["project_jacobians"], dim=n, device=device, inputs=[k, points, uv, jp, jk, valid])
    return uv, jp, jk, valid


def lens_unproject_jacobian(cam: KernelCamera, uv: wp.array):
    """Lens only: unit rays (N,) vec3, d_ray_d_uv (N,3,2), valid (N,) uint8."""
    ft = float_types(uv.dtype._wp_scalar_type_)
    n = uv.shape[0]
    device = uv.device
    ray = wp.empty(n, dtype=ft["vec3"], device=device)
    ju = wp.empty(n, dtype=ft["mat32"], device=device)
    valid = wp.empty(n, dtype=wp.uint8, device=device)
    k, _ = _params(cam, ft)
    wp.launch(LENS_KERNELS[cam.lens]["unproject_jacobian"], dim=n, device=device, inputs=[k, uv, ray, ju, valid])
    return ray, ju, valid
