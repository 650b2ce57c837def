"""The equirectangular convention shared by the stitcher, the renderer's ground truth and the remaps.

A W x H panorama in a frame P (the rig frame translated to the panorama centre): pixel (col, row) with
centre at integer coordinates samples longitude phi = 2*pi*(col + 0.5)/W - pi (0 = +z, front; +pi/2 = +x,
right) and latitude theta = pi/2 - pi*(row + 0.5)/H (row 0 looks up, -y). Direction:
    d = (cos(theta) sin(phi), -sin(theta), cos(theta) cos(phi)).
"""

import math
from typing import Any

import numpy as np
import warp as wp


@wp.func
def pixel_to_dir(col: Any, row: Any, width: int, height: int):
    """Unit direction of panorama pixel (col, row) (float, pixel centres at integers)."""
    half = type(col)(0.5)
    pi = type(col)(math.pi)
    phi = type(col)(2.0) * pi * (col + half) / type(col)(width) - pi
    theta = pi * half - pi * (row + half) / type(col)(height)
    ct = wp.cos(theta)
    return wp.vector(ct * wp.sin(phi), -wp.sin(theta), ct * wp.cos(phi))


@wp.func
def dir_to_pixel(d: Any, width: int, height: int):
    """Panorama pixel (col, row) of a direction (need not be unit)."""
    half = type(d[0])(0.5)
    pi = type(d[0])(math.pi)
    phi = wp.atan2(d[0], d[2])
    theta = wp.atan2(-d[1], wp.sqrt(d[0] * d[0] + d[2] * d[2]))
    col = (phi + pi) / (type(d[0])(2.0) * pi) * type(d[0])(width) - half
    row = (pi * half - theta) / pi * type(d[0])(height) - half
    return wp.vector(col, row)


@wp.func
def reference_vertex(d: float, o: wp.vec3, w: wp.vec3, R_rig_ref: wp.mat33, t_rig_ref: wp.vec3, centre: wp.vec3,
                     width: int, height: int):
    """The panorama vertex of a reference ray (origin o, direction w in the reference's frame, its pose in the
    rig R_rig_ref, t_rig_ref) at distance d: (col, row, distance from the panorama centre) of its point, or
    (0, 0, 0) where d is no distance (not > 0, NaN)."""
    if not (d > 0.0):
        return wp.vec3(0.0)
    p = R_rig_ref * (o + d * w) + t_rig_ref - centre
    uv = dir_to_pixel(p, width, height)
    return wp.vec3(uv[0], uv[1], wp.length(p))


@wp.kernel(enable_backward=False)
def reference_vertices(distance: wp.array3d(dtype=wp.float32), origin: wp.array3d(dtype=wp.vec3),
                       direction: wp.array3d(dtype=wp.vec3), R_rig_ref: wp.array(dtype=wp.mat33),
                       t_rig_ref: wp.array(dtype=wp.vec3), centre: wp.vec3, width: int, height: int,
                       vertex: wp.array3d(dtype=wp.vec3)):
    """Each reference grid cell's point in the panorama: (col, row, distance from the panorama centre), or
    (0, 0, 0) where the cell has no distance. Computed once per cell for the four quads that share it
    (``stitch.rasterise_reference``). R references at once, launched (R, M, M): reference r's cells are plane r of
    the (R, M, M) arrays, its pose in the rig R_rig_ref[r], t_rig_ref[r] (``reference_vertex``). The
    fused selection can make them in its own pass (``depth.aggregate_and_select``'s ``vertices``)."""
    r, y, x = wp.tid()
    vertex[r, y, x] = reference_vertex(distance[r, y, x], origin[r, y, x], direction[r, y, x], R_rig_ref[r],
                                       t_rig_ref[r], centre, width, height)


def directions(width: int, height: int) -> np.ndarray:
    """(H, W, 3) float64 unit directions of every panorama pixel (host-side reference of pixel_to_dir)."""
    col, row = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    phi = 2.0 * np.pi * (col + 0.5) / width - np.pi
    theta = np.pi / 2 - np.pi * (row + 0.5) / height
    return np.stack([np.cos(theta) * np.sin(phi), -np.sin(theta), np.cos(theta) * np.cos(phi)], axis=-1)
