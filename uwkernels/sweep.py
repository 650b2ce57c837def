"""Sphere-sweep matching (UWA360CAM section IV.C, after Meuleman et al., CVPR 2021), refraction-aware.

Plan (once per calibration):
- reference grid: an M x M equidistant fisheye grid about the reference camera's optical axis covering
  its field of view; cell (x, y) -> water direction g; the reference pixel is the exact projection of the
  point at the farthest candidate distance along g (through lens and housing), and the cell's ray is that
  pixel's water ray (origin o on the housing, direction w);
- candidates: N distances uniform in inverse distance, d_i along the water ray, X_i = o + d_i * w
  (i = 0 nearest);
- camera selection (the paper's eq. 16): for every other camera, the angle at its centre between the
  nearest and the farthest candidate it sees (projection valid, in the image and in the mask); cameras
  must see the farthest candidate and at least half of them; the camera with the largest angle wins;
- sweep grid: the selected camera's pixel of every X_i, through its exact model, stored packed: both
  coordinates in 16-bit fixed point (1/scale px, scale the largest power of two that fits the image, 1/32 px
  up to 2048 px: at most 1/64 px from the exact pixel) in one 32-bit word, half the bytes of two floats;
  PACKED_INVALID where the camera does not see the candidate;
- or, in its place, a sweep table: the pixels at K < N nodes per cell and the grid's visibility in bits,
  the candidates' pixels interpolated between the nodes each frame (below, "the sweep table").
Per frame: the matching cost (eq. 17): mean absolute RGB difference between the reference colour and the
selected camera's colour sampled bilinearly at the sweep grid.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import warp as wp

from . import camera as camera_mod
from .bands import as_planes, launch_rows
from . import coststore
from .coststore import PACK, element_address, element_slices, plane_bytes, store_element, store_element_at
from .mathutil import catmull_rom
from .sample import bilinear, bilinear4, image_size, in_bounds, inside_image

# Cost of a candidate the selected camera cannot see: a poor but bounded match on the 0-255 scale, so that
# the aggregation treats it as evidence against the candidate without letting it swamp its neighbours.
INVALID_COST = wp.constant(100.0)


PACKED_INVALID = wp.constant(wp.uint32(0xFFFFFFFF))
_PACKED_MAX = 65534  # largest fixed-point coordinate (65535 marks an invalid pixel)


def pack_scale(width: int, height: int) -> float:
    """Fixed-point steps per pixel of the packed sweep grid: the largest power of two (at most 256) for
    which the image's last pixel still fits 16 bits."""
    extent = max(width, height) - 1
    if extent * 1.0 > _PACKED_MAX:
        raise ValueError(f"images of {width}x{height} px are too large for the packed sweep grid")
    s = 1
    while s < 256 and extent * 2 * s <= _PACKED_MAX:
        s *= 2
    return float(s)


@wp.func
def pack_pixel(uv: wp.vec2, scale: float):
    """A pixel in [0, 65534 / scale]^2 as two 16-bit fixed-point coordinates; PACKED_INVALID outside."""
    qu = wp.round(uv[0] * scale)
    qv = wp.round(uv[1] * scale)
    if not (qu >= 0.0 and qv >= 0.0 and qu <= 65534.0 and qv <= 65534.0):
        return PACKED_INVALID
    return wp.uint32(int(qu)) | (wp.uint32(int(qv)) << wp.uint32(16))


@wp.func
def unpack_pixel(q: wp.uint32, inv_scale: float):
    if q == PACKED_INVALID:
        return wp.vec2(-1.0e9, -1.0e9), False
    return wp.vec2(float(q & wp.uint32(0xFFFF)) * inv_scale, float(q >> wp.uint32(16)) * inv_scale), True


def pack_pixels(uv: np.ndarray, scale: float) -> np.ndarray:
    """NumPy twin of pack_pixel for (..., 2) pixels (NaN or out of range -> PACKED_INVALID)."""
    q = np.floor(np.asarray(uv, dtype=np.float64) * scale + 0.5)  # round half up, as the kernel (uv >= 0)
    ok = np.all((q >= 0) & (q <= _PACKED_MAX), axis=-1)
    q = np.where(ok[..., None], q, 0).astype(np.uint32)
    return np.where(ok, q[..., 0] | (q[..., 1] << 16), np.uint32(0xFFFFFFFF)).astype(np.uint32)


def unpack_pixels(packed: np.ndarray, scale: float) -> np.ndarray:
    """(...) packed words -> (..., 2) float64 pixels, NaN where invalid."""
    packed = np.asarray(packed, dtype=np.uint32)
    uv = np.stack([(packed & 0xFFFF).astype(np.float64), (packed >> 16).astype(np.float64)], axis=-1) / scale
    uv[packed == 0xFFFFFFFF] = np.nan
    return uv


@wp.func
def grid_direction(x: int, y: int, size: int, half_fov: float):
    """Water direction of reference grid cell (x, y): equidistant fisheye, radius in [0, 1] -> angle."""
    gx = (float(x) + 0.5) / float(size) * 2.0 - 1.0
    gy = (float(y) + 0.5) / float(size) * 2.0 - 1.0
    r = wp.sqrt(gx * gx + gy * gy)
    if r > 1.0:
        return wp.vec3(0.0, 0.0, 1.0), False
    theta = r * half_fov
    s = wp.sin(theta)
    if r > 0.0:
        return wp.vec3(s * gx / r, s * gy / r, wp.cos(theta)), True
    return wp.vec3(0.0, 0.0, 1.0), True


@wp.func
def candidate_distance(i: int, n: int, inv_near: float, inv_far: float):
    t = float(i) / float(wp.max(n - 1, 1))
    return 1.0 / (inv_near + t * (inv_far - inv_near))


@wp.func
def in_image_mask(uv: wp.vec2, mask: wp.array3d(dtype=wp.uint8), cam: int):
    if not in_bounds(uv, mask.shape[2], mask.shape[1]):
        return False
    return mask[cam, int(uv[1] + 0.5), int(uv[0] + 0.5)] != wp.uint8(0)


def _make_plan_kernels(lens: str, shape: str) -> dict:
    fns = camera_mod.KERNELS[(lens, shape)]
    unproject_pixel = fns["unproject_pixel"]
    project_point = fns["project_point"]

    @wp.kernel(enable_backward=False, module="unique")
    def reference_grid(k: Any, h: Any, cos_half_fov: float, half_fov: float, d_far: float, cam: int,
                       mask: wp.array3d(dtype=wp.uint8), grid_uv: wp.array2d(dtype=wp.vec2),
                       origin: wp.array2d(dtype=wp.vec3), direction: wp.array2d(dtype=wp.vec3),
                       valid: wp.array2d(dtype=wp.uint8)):
        y, x = wp.tid()
        size = grid_uv.shape[0]
        g, ok = grid_direction(x, y, size, half_fov)
        uv, ok2 = wp.static(project_point)(k, h, g * d_far, cos_half_fov)
        ok = ok and ok2 and in_image_mask(uv, mask, cam)
        o, w, ok3 = wp.static(unproject_pixel)(k, h, uv, cos_half_fov)
        ok = ok and ok3
        grid_uv[y, x] = uv
        origin[y, x] = o
        direction[y, x] = w
        valid[y, x] = wp.uint8(1) if ok else wp.uint8(0)

    @wp.kernel(enable_backward=False, module="unique")
    def selection_score(k: Any, h: Any, cos_half_fov: float, cam: int, R_c_ref: wp.mat33, t_c_ref: wp.vec3,
                        inv_near: float, inv_far: float, n: int, min_visible: int, mask: wp.array3d(dtype=wp.uint8),
                        origin: wp.array2d(dtype=wp.vec3), direction: wp.array2d(dtype=wp.vec3),
                        valid: wp.array2d(dtype=wp.uint8), best_score: wp.array2d(dtype=wp.float32),
                        best_cam: wp.array2d(dtype=wp.int32)):
        # eq. 16: the angular change at camera c between the nearest and the farthest candidate it sees.
        # The paper requires the first and the last candidate; behind a housing the nearest candidates
        # often fall outside every other camera's view, so a camera qualifies when it sees the farthest
        # candidate and at least min_visible candidates in all, and the change is measured between the
        # nearest and farthest of those.
        y, x = wp.tid()
        if valid[y, x] == wp.uint8(0):
            return
        o = origin[y, x]
        w = direction[y, x]
        count = int(0)
        first = wp.vec3(0.0)
        last = wp.vec3(0.0)
        far_seen = bool(False)
        for i in range(n):
            d = candidate_distance(i, n, inv_near, inv_far)
            p = R_c_ref * (o + d * w) + t_c_ref
            uv, ok = wp.static(project_point)(k, h, p, cos_half_fov)
            if ok and in_image_mask(uv, mask, cam):
                if count == 0:
                    first = p
                last = p
                count = count + 1
                if i == n - 1:
                    far_seen = True
        if not far_seen or count < min_visible:
            return
        q = wp.acos(wp.clamp(wp.dot(wp.normalize(first), wp.normalize(last)), -1.0, 1.0))
        if q > best_score[y, x]:
            best_score[y, x] = q
            best_cam[y, x] = cam

    @wp.kernel(enable_backward=False, module="unique")
    def sweep_grid(k: Any, h: Any, cos_half_fov: float, cam: int, R_c_ref: wp.mat33, t_c_ref: wp.vec3,
                   inv_near: float, inv_far: float, scale: float, mask: wp.array3d(dtype=wp.uint8), masked: int,
                   origin: wp.array2d(dtype=wp.vec3), direction: wp.array2d(dtype=wp.vec3),
                   selected: wp.array2d(dtype=wp.int32), uv_out: wp.array3d(dtype=wp.uint32)):
        """The selected camera's packed pixel of each cell's uv_out.shape[0] candidates; PACKED_INVALID where
        its projection fails, or (masked 1: the sweep grid) falls outside its image or mask; masked 0 (a sweep
        table's nodes) keeps the pixels outside them that the packing holds."""
        i, y, x = wp.tid()
        if selected[y, x] != cam:
            return
        n = uv_out.shape[0]
        d = candidate_distance(i, n, inv_near, inv_far)
        p = R_c_ref * (origin[y, x] + d * direction[y, x]) + t_c_ref
        uv, ok = wp.static(project_point)(k, h, p, cos_half_fov)
        packed = PACKED_INVALID  # outside every image: the cost kernel marks it invalid
        if ok and (masked == 0 or in_image_mask(uv, mask, cam)):
            packed = pack_pixel(uv, scale)
        uv_out[i, y, x] = packed

    return dict(reference_grid=reference_grid, selection_score=selection_score, sweep_grid=sweep_grid)


PLAN_KERNELS = {key: _make_plan_kernels(*key) for key in camera_mod.KERNELS}


@wp.func
def reference_colour(images: Any, cams: wp.array(dtype=wp.int32), grid_uv: wp.array3d(dtype=wp.vec2),
                     valid: wp.array3d(dtype=wp.uint8), r: int, y: int, x: int):
    """Reference r's camera's colour at cell (y, x) of its grid (black where the cell is not valid)."""
    c = wp.vec3(0.0)
    if valid[r, y, x] != wp.uint8(0):
        c, ok = bilinear(images, cams[r], grid_uv[r, y, x])
    return c


@wp.kernel(enable_backward=False)
def reference_colours(images: Any, cams: wp.array(dtype=wp.int32), grid_uv: wp.array3d(dtype=wp.vec2),
                      valid: wp.array3d(dtype=wp.uint8), guide: wp.array3d(dtype=wp.vec3)):
    """Each reference camera's colour at every cell of its grid (the guidance images of the aggregation):
    R references at once, launched (R, M, M), reference r camera cams[r] with plane r of ``grid_uv``,
    ``valid`` and ``guide``. images: the prepared images (``sample.IMAGE_PRECISIONS``) or
    ``sample.CameraTextures``, as the matching samples."""
    r, y, x = wp.tid()
    guide[r, y, x] = reference_colour(images, cams, grid_uv, valid, r, y, x)


@wp.func
def _absolute_mean(c: wp.vec3, g: wp.vec3):
    """eq. 17's mean absolute RGB difference."""
    diff = c - g
    return (wp.abs(diff[0]) + wp.abs(diff[1]) + wp.abs(diff[2])) / 3.0


@wp.func
def pixel_cost(images: Any, cam: int, uv: wp.vec2, seen: bool, g: wp.vec3):
    """eq. 17 at one pixel: the mean absolute RGB difference between reference colour g and camera cam's
    bilinear sample at uv; INVALID_COST where it is not seen or falls outside the image."""
    if seen:
        c, ok = bilinear(images, cam, uv)
        if ok:
            return _absolute_mean(c, g)
    return float(INVALID_COST)


@wp.func
def colour_cost(images: Any, cam: int, uv_packed: wp.uint32, inv_scale: float, g: wp.vec3):
    """eq. 17 for one candidate at its packed pixel (``pixel_cost``); INVALID_COST where the camera does not
    see it."""
    uv, seen = unpack_pixel(uv_packed, inv_scale)
    return pixel_cost(images, cam, uv, seen, g)


@wp.func
def four_pixel_costs(images: Any, cam: int, p0: wp.vec2, p1: wp.vec2, p2: wp.vec2, p3: wp.vec2, seen0: bool,
                     seen1: bool, seen2: bool, seen3: bool, g: wp.vec3):
    """eq. 17 at four pixels of camera cam, INVALID_COST where a pixel is not seen or falls outside the image: an
    invalid pixel replaced by one inside the image (``sample.inside_image``), and the four samples issued together
    (``sample.bilinear4``) with no branch between them, so that a thread waits once for four samples instead of
    once for each."""
    width, height = image_size(images)
    in0, p0 = inside_image(p0, width, height)
    in1, p1 = inside_image(p1, width, height)
    in2, p2 = inside_image(p2, width, height)
    in3, p3 = inside_image(p3, width, height)
    c0, c1, c2, c3 = bilinear4(images, cam, p0, p1, p2, p3)
    bad = float(INVALID_COST)
    return wp.vec4(wp.where(seen0 and in0, _absolute_mean(c0, g), bad),
                   wp.where(seen1 and in1, _absolute_mean(c1, g), bad),
                   wp.where(seen2 and in2, _absolute_mean(c2, g), bad),
                   wp.where(seen3 and in3, _absolute_mean(c3, g), bad))


@wp.func
def four_costs(images: Any, cam: int, q0: wp.uint32, q1: wp.uint32, q2: wp.uint32, q3: wp.uint32, inv_scale: float,
               g: wp.vec3):
    """``colour_cost`` of four packed pixels, the same values: each pixel's validity is worked out apart and the
    four samples issued together (``four_pixel_costs``)."""
    p0, seen0 = unpack_pixel(q0, inv_scale)
    p1, seen1 = unpack_pixel(q1, inv_scale)
    p2, seen2 = unpack_pixel(q2, inv_scale)
    p3, seen3 = unpack_pixel(q3, inv_scale)
    return four_pixel_costs(images, cam, p0, p1, p2, p3, seen0, seen1, seen2, seen3, g)


@wp.func
def element_costs(images: Any, cam: int, sweep_uv: wp.array3d(dtype=wp.uint32), inv_scale: float, g: wp.vec3,
                  first: int, count: int, y: int, x: int):
    """eq. 17 for candidates first .. first + count - 1 (count 1, or PACK: a packed word's) of cell (y, x) seen
    from camera cam (>= 0), in a vec4's first entries (``four_costs`` for a word)."""
    if count == PACK:
        return four_costs(images, cam, sweep_uv[first, y, x], sweep_uv[first + 1, y, x], sweep_uv[first + 2, y, x],
                          sweep_uv[first + 3, y, x], inv_scale, g)
    return wp.vec4(colour_cost(images, cam, sweep_uv[first, y, x], inv_scale, g), 0.0, 0.0, 0.0)


@wp.func
def _packed_at(address: wp.uint64):
    """The packed sweep-grid entry (uint32) at byte ``address``."""
    return wp.array(ptr=address, shape=(1,), dtype=wp.uint32)[0]


@wp.func
def element_costs_at(images: Any, cam: int, uv_address: wp.uint64, uv_plane: wp.uint64, inv_scale: float,
                     g: wp.vec3, count: int):
    """``element_costs`` with the element's first packed entry at byte ``uv_address`` of a contiguous sweep
    grid, its next ones a plane (``uv_plane`` bytes) apart: the same values."""
    if count == PACK:
        return four_costs(images, cam, _packed_at(uv_address), _packed_at(uv_address + uv_plane),
                          _packed_at(uv_address + wp.uint64(2) * uv_plane),
                          _packed_at(uv_address + wp.uint64(3) * uv_plane), inv_scale, g)
    return wp.vec4(colour_cost(images, cam, _packed_at(uv_address), inv_scale, g), 0.0, 0.0, 0.0)


# ---------------------------------------------------------------------------------------- the sweep table
# In place of the sweep grid's pixel per candidate, a table of K < N nodes per cell and the grid's visibility:
# - the nodes: the selected camera's packed pixel at K distances uniform in inverse distance over the
#   candidates' range (the plan's ``sweep_grid`` kernel at K "candidates", unmasked: pixels outside the image
#   and its mask are kept where the packing holds them, PACKED_INVALID only where the projection fails or the
#   pixel lies past the packing's range);
# - the visibility: one bit per candidate, set where the grid holds a pixel (``visibility_bits``), so that the
#   table's candidates are the grid's, to the bit.
# Candidate i lies at position s = i (K - 1) / (N - 1) along the nodes, in interval i1 = floor(s) (at most
# K - 2) at fraction f = s - i1, both exact in integers; its pixel is the Catmull-Rom curve through nodes i1 and
# i1 + 1, whose outer nodes, where they lie past the ends or hold no pixel, are extrapolated from the inner two
# (``stitch``'s blend table has the same rule); where one bracketing node holds no pixel, the chord of the other
# and its outer neighbour is continued over the interval; where that fails too, the candidate is not seen.
# K nodes and N / 32 words of bits are (K + N / 32) / N of the grid's bytes; the pixels stay within a few of
# the grid's 1/32 px rounding steps of it (profiling/sweep_table.py).
MIN_TABLE_NODES = 4
VISIBILITY_BITS = 32  # candidates to a word of the visibility


def visibility_words(candidates: int) -> int:
    """Words of visibility bits per cell for ``candidates`` candidates."""
    return (candidates + VISIBILITY_BITS - 1) // VISIBILITY_BITS


@wp.kernel(enable_backward=False)
def visibility_bits(grid: wp.array3d(dtype=wp.uint32), bits: wp.array3d(dtype=wp.uint32)):
    """The sweep grid's visibility (N, M, M) as bits (ceil(N / 32), M, M): bit j of word b set where candidate
    32 b + j holds a pixel. Launched like ``bits``."""
    b, y, x = wp.tid()
    word = wp.uint32(0)
    for j in range(VISIBILITY_BITS):
        i = b * VISIBILITY_BITS + j
        if i < grid.shape[0]:
            if grid[i, y, x] != PACKED_INVALID:
                word = word | (wp.uint32(1) << wp.uint32(j))
    bits[b, y, x] = word


@wp.func
def table_interval(i: int, n: int, nodes: int):
    """Candidate i of n between ``nodes`` table nodes: its interval's first node (0 .. nodes - 2) and the
    fraction along it, in [0, 1]."""
    num = i * (nodes - 1)
    i1 = num / (n - 1)
    if i1 > nodes - 2:
        return nodes - 2, 1.0
    return i1, float(num - i1 * (n - 1)) / float(n - 1)


@wp.func
def table_node(table: wp.array3d(dtype=wp.uint32), base: int, j: int, nodes: int, y: int, x: int):
    """Node j of cell (y, x) of the table whose nodes are planes base .. base + nodes - 1; PACKED_INVALID past
    its ends."""
    if j < 0 or j >= nodes:
        return PACKED_INVALID
    return table[base + j, y, x]


@wp.func
def table_pixel(q0: wp.uint32, q1: wp.uint32, q2: wp.uint32, q3: wp.uint32, f: float, inv_scale: float):
    """The pixel at fraction f between packed nodes q1 and q2 (q0 and q3 their outer neighbours; PACKED_INVALID
    where a node holds no pixel or lies past the ends), and whether it could be formed."""
    p0, held0 = unpack_pixel(q0, inv_scale)
    p1, held1 = unpack_pixel(q1, inv_scale)
    p2, held2 = unpack_pixel(q2, inv_scale)
    p3, held3 = unpack_pixel(q3, inv_scale)
    ok = held1 and held2
    if held1 and held0 and not held2:  # the chord of nodes 0 and 1 continued over the interval
        p2 = 2.0 * p1 - p0
        held3 = False
        ok = True
    if held2 and held3 and not held1:  # the chord of nodes 3 and 2
        p1 = 2.0 * p2 - p3
        held0 = False
        ok = True
    p0 = wp.where(held0, p0, 2.0 * p1 - p2)
    p3 = wp.where(held3, p3, 2.0 * p2 - p1)
    return catmull_rom(p0, p1, p2, p3, f), ok


@wp.func
def table_candidate(table: wp.array3d(dtype=wp.uint32), base: int, nodes: int, n: int, i: int, y: int, x: int,
                    inv_scale: float):
    """Candidate i of n of cell (y, x) from its table nodes (planes base .. base + nodes - 1): ``table_pixel``
    of its interval."""
    i1, f = table_interval(i, n, nodes)
    return table_pixel(table_node(table, base, i1 - 1, nodes, y, x), table[base + i1, y, x],
                       table[base + i1 + 1, y, x], table_node(table, base, i1 + 2, nodes, y, x), f, inv_scale)


@wp.func
def table_window(table: wp.array3d(dtype=wp.uint32), base: int, nodes: int, y: int, x: int, c: int, target: int,
                 q0: wp.uint32, q1: wp.uint32, q2: wp.uint32, q3: wp.uint32):
    """The four nodes c - 1 .. c + 2 of interval c moved on to interval ``target`` (>= c): each node loaded
    once as the candidates advance. Returns the new interval and its four nodes."""
    while c < target:
        c = c + 1
        q0 = q1
        q1 = q2
        q2 = q3
        q3 = table_node(table, base, c + 2, nodes, y, x)
    return c, q0, q1, q2, q3


@wp.func
def window_candidate(table: wp.array3d(dtype=wp.uint32), base: int, nodes: int, n: int, i: int, y: int, x: int,
                     inv_scale: float, c: int, q0: wp.uint32, q1: wp.uint32, q2: wp.uint32, q3: wp.uint32):
    """``table_candidate`` of candidate i from the window of interval c (``table_window``), the window moved on
    to the candidate's interval: (pixel, formed, the new interval, its four nodes)."""
    i1, f = table_interval(i, n, nodes)
    c, q0, q1, q2, q3 = table_window(table, base, nodes, y, x, c, i1, q0, q1, q2, q3)
    p, ok = table_pixel(q0, q1, q2, q3, f, inv_scale)
    return p, ok, c, q0, q1, q2, q3


@wp.kernel(enable_backward=False)
def table_pixels(table: wp.array3d(dtype=wp.uint32), inv_scale: float, uv: wp.array3d(dtype=wp.vec2),
                 formed: wp.array3d(dtype=wp.uint8)):
    """One reference's sweep-table candidates as the matching forms them (``table_candidate``): its (K, M, M)
    nodes -> the pixels of N = uv.shape[0] candidates (N, M, M), and 1 where a pixel was formed. For analyses
    and tests; launched like ``uv``."""
    i, y, x = wp.tid()
    p, ok = table_candidate(table, 0, table.shape[0], uv.shape[0], i, y, x, inv_scale)
    uv[i, y, x] = p
    formed[i, y, x] = wp.where(ok, wp.uint8(1), wp.uint8(0))


@wp.func
def bit_set(word: wp.uint32, j: int):
    return (word >> wp.uint32(j)) & wp.uint32(1) != wp.uint32(0)


@wp.func
def store_unseen_cell(cost: wp.array3d(dtype=Any), first: int, count: int, y: int, x: int):
    """INVALID_COST in elements first .. first + count - 1 of cell (y, x), a cell no camera sees."""
    for k in range(first, first + count):
        store_element(cost, k, y, x, wp.vec4(float(INVALID_COST)))


def _table_kernels(direct: int):
    """The matching kernels reading a sweep table, in both thread layouts; the volume's elements addressed by
    offsets (direct 1) or indexed (0), as ``_matching_kernels``."""

    @wp.kernel(enable_backward=False, name="matching_cost_table", module="unique")
    def matching_cost_table(images: Any, guide: wp.array3d(dtype=wp.vec3), selected: wp.array3d(dtype=wp.int32),
                            table: wp.array3d(dtype=wp.uint32), inv_scale: float, seen: wp.array3d(dtype=wp.uint32),
                            row0: int, cost: wp.array3d(dtype=Any)):
        """``matching_cost`` with each candidate's pixel interpolated from the references' stacked sweep tables
        (R * K, M, M; reference r's nodes [r * K, (r + 1) * K)) and its visibility read from their stacked
        visibility bits (R * ceil(N / 32), M, M): one thread per element of the volume and cell."""
        k, y, x = wp.tid()
        y = y + row0
        e = cost.shape[0] / selected.shape[0]
        r = k / e
        cam = selected[r, y, x]
        if cam < 0:  # no camera sees the cell
            store_element(cost, k, y, x, wp.vec4(float(INVALID_COST)))
            return
        per = element_slices(cost)
        nodes = table.shape[0] / selected.shape[0]
        base = r * nodes
        n = e * per
        i = (k - r * e) * per
        word = seen[r * (seen.shape[0] / selected.shape[0]) + i / VISIBILITY_BITS, y, x]
        j = i % VISIBILITY_BITS  # an element's candidates share a word (PACK divides VISIBILITY_BITS)
        g = guide[r, y, x]
        costs = wp.vec4(0.0)
        if per == PACK:
            p0, s0 = table_candidate(table, base, nodes, n, i, y, x, inv_scale)
            p1, s1 = table_candidate(table, base, nodes, n, i + 1, y, x, inv_scale)
            p2, s2 = table_candidate(table, base, nodes, n, i + 2, y, x, inv_scale)
            p3, s3 = table_candidate(table, base, nodes, n, i + 3, y, x, inv_scale)
            costs = four_pixel_costs(images, cam, p0, p1, p2, p3, s0 and bit_set(word, j),
                                     s1 and bit_set(word, j + 1), s2 and bit_set(word, j + 2),
                                     s3 and bit_set(word, j + 3), g)
        else:
            p, s = table_candidate(table, base, nodes, n, i, y, x, inv_scale)
            costs = wp.vec4(pixel_cost(images, cam, p, s and bit_set(word, j), g), 0.0, 0.0, 0.0)
        if wp.static(direct != 0):
            store_element_at(cost, element_address(cost, k, y, x), costs)
        else:
            store_element(cost, k, y, x, costs)

    @wp.kernel(enable_backward=False, name="matching_cost_table_cells", module="unique")
    def matching_cost_table_cells(images: Any, guide: wp.array3d(dtype=wp.vec3), selected: wp.array3d(dtype=wp.int32),
                                  table: wp.array3d(dtype=wp.uint32), inv_scale: float,
                                  seen: wp.array3d(dtype=wp.uint32), row0: int, cost: wp.array3d(dtype=Any)):
        """``matching_cost_table`` with one thread per cell for all its candidates (launched (R, M, M)), the
        cell's nodes each loaded once (``table_window``) as its candidates advance along them. The same
        values."""
        r, y, x = wp.tid()
        y = y + row0
        e = cost.shape[0] / selected.shape[0]
        cam = selected[r, y, x]
        if cam < 0:  # no camera sees the cell
            store_unseen_cell(cost, r * e, e, y, x)
            return
        per = element_slices(cost)
        nodes = table.shape[0] / selected.shape[0]
        base = r * nodes
        words = r * (seen.shape[0] / selected.shape[0])
        n = e * per
        g = guide[r, y, x]
        c = int(0)  # the window: nodes c - 1 .. c + 2 of interval c
        q0 = PACKED_INVALID
        q1 = table[base, y, x]
        q2 = table[base + 1, y, x]
        q3 = table_node(table, base, 2, nodes, y, x)
        out = element_address(cost, r * e, y, x)
        out_plane = plane_bytes(cost)
        for k in range(e):
            i = k * per
            word = seen[words + i / VISIBILITY_BITS, y, x]
            j = i % VISIBILITY_BITS
            costs = wp.vec4(0.0)
            if per == PACK:
                p0, s0, c, q0, q1, q2, q3 = window_candidate(table, base, nodes, n, i, y, x, inv_scale, c, q0, q1,
                                                             q2, q3)
                p1, s1, c, q0, q1, q2, q3 = window_candidate(table, base, nodes, n, i + 1, y, x, inv_scale, c, q0, q1,
                                                             q2, q3)
                p2, s2, c, q0, q1, q2, q3 = window_candidate(table, base, nodes, n, i + 2, y, x, inv_scale, c, q0, q1,
                                                             q2, q3)
                p3, s3, c, q0, q1, q2, q3 = window_candidate(table, base, nodes, n, i + 3, y, x, inv_scale, c, q0, q1,
                                                             q2, q3)
                costs = four_pixel_costs(images, cam, p0, p1, p2, p3, s0 and bit_set(word, j),
                                         s1 and bit_set(word, j + 1), s2 and bit_set(word, j + 2),
                                         s3 and bit_set(word, j + 3), g)
            else:
                p, s, c, q0, q1, q2, q3 = window_candidate(table, base, nodes, n, i, y, x, inv_scale, c, q0, q1, q2, q3)
                costs = wp.vec4(pixel_cost(images, cam, p, s and bit_set(word, j), g), 0.0, 0.0, 0.0)
            if wp.static(direct != 0):
                store_element_at(cost, out + wp.uint64(k) * out_plane, costs)
            else:
                store_element(cost, r * e + k, y, x, costs)

    return matching_cost_table, matching_cost_table_cells


@wp.func
def cell_costs(images: Any, g: wp.vec3, selected: wp.array3d(dtype=wp.int32), sweep_uv: wp.array3d(dtype=wp.uint32),
               inv_scale: float, r: int, y: int, x: int, direct: int, cost: wp.array3d(dtype=Any)):
    """eq. 17 for every candidate of reference r's cell (y, x) against its reference colour g, an element at a
    time, into ``cost`` (``matching_cost_cells``); direct: the grid's and the volume's elements addressed by
    offsets from the cell's (a compile-time constant of the calling kernel)."""
    e = cost.shape[0] / selected.shape[0]
    cam = selected[r, y, x]
    if cam < 0:  # no camera sees the cell
        store_unseen_cell(cost, r * e, e, y, x)
        return
    per = element_slices(cost)
    if direct != 0:
        uv_plane = plane_bytes(sweep_uv)
        uv = element_address(sweep_uv, r * e * per, y, x)
        out = element_address(cost, r * e, y, x)
        out_plane = plane_bytes(cost)
        for k in range(e):
            store_element_at(cost, out + wp.uint64(k) * out_plane,
                             element_costs_at(images, cam, uv + wp.uint64(k * per) * uv_plane, uv_plane, inv_scale,
                                              g, per))
    else:
        for k in range(r * e, (r + 1) * e):
            store_element(cost, k, y, x, element_costs(images, cam, sweep_uv, inv_scale, g, k * per, per, y, x))


def _matching_kernels(direct: int):
    """The matching kernels with the sweep grid's and the volume's elements addressed by offsets from each
    cell's (direct 1: ``coststore.DIRECT_LOADS``, contiguous arrays only) or indexed (0), the choice
    compiled in."""

    @wp.kernel(enable_backward=False, name="matching_cost", module="unique")
    def matching_cost(images: Any, guide: wp.array3d(dtype=wp.vec3), selected: wp.array3d(dtype=wp.int32),
                      sweep_uv: wp.array3d(dtype=wp.uint32), inv_scale: float, row0: int,
                      cost: wp.array3d(dtype=Any)):
        """eq. 17 of UWA360CAM: C(p, i) = |V_{c_s -> c_0}(p, i) - I(p)|_1, averaged over RGB (0-255 scale), one
        thread per element of the volume and cell (launched like the volume: a candidate, or four of a packed
        word). R references at once: reference r's candidates are [r * N, (r + 1) * N) of the stacked sweep
        grid (R * N, M, M) and volume (``coststore``), its cells plane r of ``guide`` and ``selected`` (R, M, M).
        images: the prepared images (``sample.IMAGE_PRECISIONS``) or ``sample.CameraTextures``; sweep_uv: the
        packed sweep grids (pack_pixel with 1 / inv_scale); cost in any ``coststore`` storage; row0: the first
        row of the launch (``bands.launch_rows``, rows on axis 1)."""
        k, y, x = wp.tid()
        y = y + row0
        r = k / (cost.shape[0] / selected.shape[0])
        cam = selected[r, y, x]
        if cam < 0:  # no camera sees the cell
            store_element(cost, k, y, x, wp.vec4(float(INVALID_COST)))
            return
        per = element_slices(cost)
        if wp.static(direct != 0):
            uv = element_address(sweep_uv, k * per, y, x)
            store_element_at(cost, element_address(cost, k, y, x),
                             element_costs_at(images, cam, uv, plane_bytes(sweep_uv), inv_scale, guide[r, y, x], per))
        else:
            store_element(cost, k, y, x,
                          element_costs(images, cam, sweep_uv, inv_scale, guide[r, y, x], k * per, per, y, x))

    @wp.kernel(enable_backward=False, name="matching_cost_cells", module="unique")
    def matching_cost_cells(images: Any, guide: wp.array3d(dtype=wp.vec3), selected: wp.array3d(dtype=wp.int32),
                            sweep_uv: wp.array3d(dtype=wp.uint32), inv_scale: float, row0: int,
                            cost: wp.array3d(dtype=Any)):
        """``matching_cost`` with one thread per cell for all its candidates (launched (R, M, M), rows on axis 1):
        the cell's camera and reference colour are read once, and its candidates, in turn, sample neighbouring
        texels along the epipolar curve (cache hits), where ``matching_cost``, whose candidate index varies
        slowest, sweeps the whole image once per element. The same values. The candidates are taken an element
        at a time (``coststore``)."""
        r, y, x = wp.tid()
        y = y + row0
        cell_costs(images, guide[r, y, x], selected, sweep_uv, inv_scale, r, y, x, wp.static(direct), cost)

    @wp.kernel(enable_backward=False, name="matching_cost_cells_guided", module="unique")
    def matching_cost_cells_guided(images: Any, cams: wp.array(dtype=wp.int32), grid_uv: wp.array3d(dtype=wp.vec2),
                                   valid: wp.array3d(dtype=wp.uint8), selected: wp.array3d(dtype=wp.int32),
                                   sweep_uv: wp.array3d(dtype=wp.uint32), inv_scale: float, row0: int,
                                   cost: wp.array3d(dtype=Any), guide: wp.array3d(dtype=wp.vec3)):
        """``reference_colours`` and ``matching_cost_cells`` in one pass: each cell's reference colour is sampled,
        stored in ``guide`` (the aggregation's guidance) and matched against its candidates. The same guides and
        costs as the two kernels in turn, with one launch and one pass over the cells fewer."""
        r, y, x = wp.tid()
        y = y + row0
        g = reference_colour(images, cams, grid_uv, valid, r, y, x)
        guide[r, y, x] = g
        cell_costs(images, g, selected, sweep_uv, inv_scale, r, y, x, wp.static(direct), cost)

    return matching_cost, matching_cost_cells, matching_cost_cells_guided


# Each compiled for one addressing, indexed [0] or by offsets [1], as ``aggregate.downsample_cost``.
matching_cost, matching_cost_cells, matching_cost_cells_guided = zip(*(_matching_kernels(direct) for direct in (0, 1)))
matching_cost_table, matching_cost_table_cells = zip(*(_table_kernels(direct) for direct in (0, 1)))


MATCHING_ORDERS = ("candidates", "cells")  # matching_cost, matching_cost_cells
DEFAULT_MATCHING_ORDER = "candidates"
# 1: where ``launch_matching`` is also to make the guides (``colours``), the matching by cell from a sweep grid
# samples each cell's reference colour itself (``matching_cost_cells_guided``); 0: ``reference_colours`` first,
# as in every other case. The same guides and costs either way.
GUIDES_IN_MATCHING = 1


def launch_matching(images, guide: wp.array, selected: wp.array, sweep_uv: wp.array, inv_scale: float,
                    cost: wp.array, device, row_bands: int = 1, order: str = DEFAULT_MATCHING_ORDER,
                    direct: int | None = None, seen: wp.array | None = None, colours: tuple | None = None) -> None:
    """The matching cost of R references into ``cost`` (a ``coststore`` volume of R * N candidates over M x M
    cells, references stacked) from their stacked sweep grids (R * N, M, M), guides and selections (R, M, M),
    or of one reference from its (N, M, M) grid and (M, M) guide and selection; by ``order``
    (``MATCHING_ORDERS``): one thread per element (a candidate, or a packed word) and cell, or per cell for
    all candidates; in ``row_bands`` CPU threads; ``direct`` (default ``coststore.DIRECT_LOADS``): the grid's
    and the volume's elements addressed by offsets from each cell's (where both are contiguous).

    ``sweep_uv`` may instead hold sweep tables of K nodes per cell (R * K, M, M) with MIN_TABLE_NODES <= K < N:
    the candidates' pixels are then interpolated between the nodes, and ``seen`` (R * visibility_words(N), M, M),
    the grid's ``visibility_bits``, which the table needs, tells which candidates are seen.

    ``colours`` (cams, grid_uv, valid), as ``reference_colours`` takes them: the guides are made first, into
    ``guide``, from the same ``images``; by the matching's own pass where it runs by cell from a sweep grid
    (GUIDES_IN_MATCHING), else by ``reference_colours``. Only launches (capturable)."""
    if order not in MATCHING_ORDERS:
        raise ValueError(f"matching order must be one of {', '.join(MATCHING_ORDERS)}, got {order!r}")
    guide, selected = as_planes(guide), as_planes(selected)
    inputs = [images, guide, selected, sweep_uv, inv_scale]
    elements, m_rows, m_cols = cost.shape
    references = selected.shape[0]
    planes = (references, m_rows, m_cols)
    if elements % references or tuple(guide.shape) != planes or tuple(selected.shape) != planes:
        raise ValueError(f"the cost volume's {elements} elements over {m_rows}x{m_cols} cells do not stack "
                         f"{references} reference(s) of guides {tuple(guide.shape)} and selections "
                         f"{tuple(selected.shape)}")
    candidates = coststore.slice_count(cost) // references
    table = sweep_uv.shape[0] != coststore.slice_count(cost)
    if table:
        nodes, rest = divmod(sweep_uv.shape[0], references)
        if rest or not MIN_TABLE_NODES <= nodes < candidates or tuple(sweep_uv.shape[1:]) != (m_rows, m_cols):
            raise ValueError(f"the sweep grid has {sweep_uv.shape[0]} candidates, the cost volume "
                             f"{coststore.slice_count(cost)}, and it is no table of {MIN_TABLE_NODES} to "
                             f"{candidates - 1} nodes for each of {references} reference(s) of {m_rows}x{m_cols} cells")
        words = (references * visibility_words(candidates), m_rows, m_cols)
        if seen is None or tuple(seen.shape) != words:
            raise ValueError(f"a sweep table needs its candidates' visibility bits {words}, got "
                             f"{None if seen is None else tuple(seen.shape)}")
        inputs.append(seen)
    direct = coststore.addressing(direct, sweep_uv, cost)
    if colours is not None:
        cams, grid_uv, valid = colours
        grid_uv, valid = as_planes(grid_uv), as_planes(valid)
        if tuple(grid_uv.shape) != planes or tuple(valid.shape) != planes or cams.shape[0] != references:
            raise ValueError(f"the guides' colours need {references} camera(s) and grid pixels and validity "
                             f"{planes}, got {cams.shape[0]}, {tuple(grid_uv.shape)} and {tuple(valid.shape)}")
        if order == "cells" and not table and GUIDES_IN_MATCHING:
            launch_rows(matching_cost_cells_guided[direct], planes,
                        [images, cams, grid_uv, valid, selected, sweep_uv, inv_scale], [cost, guide], device,
                        row_bands, row_axis=1)
            return
        wp.launch(reference_colours, dim=planes, device=device, inputs=[images, cams, grid_uv, valid],
                  outputs=[guide])
    kernels = (matching_cost_table, matching_cost_table_cells) if table else (matching_cost, matching_cost_cells)
    if order == "candidates":
        launch_rows(kernels[0][direct], (elements, m_rows, m_cols), inputs, [cost], device, row_bands, row_axis=1)
    else:
        launch_rows(kernels[1][direct], (references, m_rows, m_cols), inputs, [cost], device, row_bands, row_axis=1)


def half_fov_radians(fov_deg: float | None) -> float:
    return math.radians((220.0 if fov_deg is None else min(fov_deg, 359.0)) / 2.0)
