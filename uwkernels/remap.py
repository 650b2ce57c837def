"""Remaps of one camera to rectified views through its exact model (lens + housing).

Views: "equirect" (the equirectangular convention of uwkernels.equirect, about the camera's own axes),
"perspective" (a pinhole of given focal length, looking along the camera's z axis) and "cubemap" (six
90-degree perspective faces, +x, -x, +y, -y, +z, -z, side by side). A view direction g is taken to the water
point at ``distance`` along g from the camera centre, projected through the camera's exact model (for a
housed camera, the iterative solve of uwkernels.housing) and sampled bilinearly, as the sweep samples.
"""

from typing import Any

import warp as wp

from . import camera as camera_mod
from .equirect import pixel_to_dir
from .sample import bilinear
from .sweep import in_image_mask

VIEW_EQUIRECT, VIEW_PERSPECTIVE, VIEW_CUBEMAP = 0, 1, 2
VIEWS = {"equirect": VIEW_EQUIRECT, "perspective": VIEW_PERSPECTIVE, "cubemap": VIEW_CUBEMAP}


@wp.func
def cube_face_dir(face: int, a: float, b: float):
    """Direction of face coordinates (a, b) in [-1, 1] (a right, b down) on cube face ``face``."""
    if face == 0:
        return wp.vec3(1.0, b, -a)
    if face == 1:
        return wp.vec3(-1.0, b, a)
    if face == 2:
        return wp.vec3(a, -1.0, b)
    if face == 3:
        return wp.vec3(a, 1.0, -b)
    if face == 4:
        return wp.vec3(a, b, 1.0)
    return wp.vec3(-a, b, -1.0)


@wp.func
def view_dir(view: int, x: int, y: int, width: int, height: int, focal: float):
    if view == 0:
        return pixel_to_dir(float(x), float(y), width, height)
    if view == 1:
        return wp.normalize(wp.vec3((float(x) - 0.5 * float(width - 1)) / focal, (float(y) - 0.5 * float(height - 1)) / focal, 1.0))
    face_size = height
    face = x / face_size
    a = (float(x - face * face_size) + 0.5) / float(face_size) * 2.0 - 1.0
    b = (float(y) + 0.5) / float(face_size) * 2.0 - 1.0
    return wp.normalize(cube_face_dir(face, a, b))


def _make_remap_kernel(lens: str, shape: str):
    project_point = camera_mod.KERNELS[(lens, shape)]["project_point"]

    @wp.kernel(enable_backward=False, module="unique")
    def remap(k: Any, h: Any, cos_half_fov: float, view: int, focal: float, distance: float, cam: int,
              images: wp.array3d(dtype=wp.vec3), mask: wp.array3d(dtype=wp.uint8), out: wp.array2d(dtype=wp.vec3),
              valid: wp.array2d(dtype=wp.uint8)):
        y, x = wp.tid()
        g = view_dir(view, x, y, out.shape[1], out.shape[0], focal)
        uv, ok = wp.static(project_point)(k, h, g * distance, cos_half_fov)
        c = wp.vec3(0.0)
        if ok and in_image_mask(uv, mask, cam):
            c, ok = bilinear(images, cam, uv)
        else:
            ok = False
        out[y, x] = c
        valid[y, x] = wp.uint8(1) if ok else wp.uint8(0)

    return remap


REMAP_KERNELS = {key: _make_remap_kernel(*key) for key in camera_mod.KERNELS}
