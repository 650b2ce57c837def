"""Distance-aware stitching of reference distance maps into an equirectangular RGB-D panorama.

1. Rasterise each reference's distance map into the panorama as a mesh of grid quads (two triangles each),
   distances measured from the panorama centre, with a depth test (atomic min). Quads that straddle a
   depth discontinuity (corner distances differing by more than ``max_ratio``) are not drawn: those
   are the disocclusions.
2. Inpaint the holes along the parallax direction: the great circle through the pixel's direction and the
   baseline from the panorama centre to the reference, marching to the first valid distance on either
   side (``fill_hole``): where both sides found one and the farther is less than ``blend_ratio`` times the
   nearer (one surface), the inverse distances interpolated by the steps marched; else the farther
   (background into an occlusion hole). The march's path per pixel is planned once (``inpaint_path_plan``: a
   cubic in the step where it follows the exact path within 0.1 px, and the largest step between its
   probes), so that a frame's probe costs a few multiply-adds; each frame maps how far every tile of the
   panorama lies from one that holds a distance (``march_map``), and after a probe that finds nothing
   the march skips the steps that stay inside the empty square around it (``_march_probe``).
3. Colours from every camera: the panorama point at its distance is projected through each camera's exact
   model; the colours are blended with plan weights that prefer cameras whose pixels move least with
   distance (the smallest parallax) and feather towards the edge of each lens's field of view.
Panorama pixels no distance reaches keep distance 0 (invalid) and take colours at the farthest candidate.
"""

from typing import Any

import warp as wp

from . import camera as camera_mod
from .bands import as_planes, cuda_block
from .equirect import dir_to_pixel, pixel_to_dir
from .mathutil import catmull_rom
from .sample import bilinear
from .sweep import in_image_mask

FAR_SENTINEL = wp.constant(3.0e38)  # "no distance yet" in the depth buffer (atomic min)
# Register caps of the rasteriser's, the inpainting's and the blend's kernels on CUDA (``__maxnreg__``; 0: the
# compiler's choice). Registers limit how many warps an SM holds, and these kernels wait on memory. Nsight
# Compute, published frame, H200 (profiling/results/2026-12-22-h200-planes): the rasteriser 64 registers (50 %
# occupancy), the inpainting 68 (37.5 %), the blend 48 (62.5 %). The frame (graph replay, same card): the
# inpainting capped at 56 1.316 ms, at 64 1.328, uncapped 1.365; the rasteriser at 48 1.365, at 40 1.387.
# Written as one step function for both sides (``_march_step``), the uncapped inpainting alone made the frame
# 1.323 ms; capped at 56 that kernel made it 1.319 ms against 1.338 uncapped (another H200, the same run:
# profiling/results/2026-12-23-h200).
RASTER_REGISTERS = 0
INPAINT_REGISTERS = 56
BLEND_REGISTERS = 0


def clear_depth(depth: wp.array, occupied: wp.array) -> None:
    """The depth buffer to FAR_SENTINEL and every occupancy tile (see ``mark_occupancy``) to 0, by Warp's fill
    and a memset (capturable). Needed once, before the first frame: each frame's ``march_map`` reads the two
    and leaves them so for the next (8 and 3 µs a frame at the published setting on an H200 as two launches
    of their own, where one kernel writing both took 15 µs: PERFORMANCE.md, 2026-12-23)."""
    depth.fill_(float(FAR_SENTINEL))
    occupied.zero_()


@wp.kernel(enable_backward=False)
def measured_mask(march: wp.array2d(dtype=wp.float32), mask: wp.array2d(dtype=wp.uint8)):
    """mask[y, x] = 1 where the frame's march map (``march_map``) holds a distance that a reference measured
    (positive), else 0 (inpainted or unknown; NaN too): a quarter of the march map's bytes."""
    y, x = wp.tid()
    if march[y, x] > 0.0:
        mask[y, x] = wp.uint8(1)
    else:
        mask[y, x] = wp.uint8(0)


@wp.func
def _edge(a: wp.vec2, b: wp.vec2, p: wp.vec2):
    return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])


@wp.func
def depth_min(depth_bits: wp.array2d(dtype=wp.int32), y: int, x: int, d: float):
    """The depth test: depth[y, x] = min(depth[y, x], d) for a distance d > 0, on the depth buffer's bits
    (the float32 buffer viewed as int32). Positive floats order as their bit patterns do, so this is one
    native integer atomic min, where a float atomic min is a load and compare-and-swap loop. d <= 0 or
    NaN is not written."""
    if d > 0.0:
        wp.atomic_min(depth_bits, y, x, wp.cast(d, wp.int32))


@wp.func
def _triangle_box(a: wp.vec2, b: wp.vec2, c: wp.vec2, height: int):
    """The pixel box (x0, x1, y0, y1) of the triangle abc, rows clamped to the panorama (columns wrap)."""
    x0 = int(wp.ceil(wp.min(a[0], wp.min(b[0], c[0]))))
    x1 = int(wp.floor(wp.max(a[0], wp.max(b[0], c[0]))))
    y0 = wp.max(int(wp.ceil(wp.min(a[1], wp.min(b[1], c[1])))), 0)
    y1 = wp.min(int(wp.floor(wp.max(a[1], wp.max(b[1], c[1])))), height - 1)
    return x0, x1, y0, y1


@wp.func
def _triangle_plane(a: wp.vec2, b: wp.vec2, c: wp.vec2, x0: int, y0: int):
    """The barycentric weights (of a, b, c) of the triangle abc as an affine function of the pixel, set up
    once per triangle so that a pixel costs three multiply-adds: (valid, w, wx, wy), the weights at pixel
    (x0, y0) and their steps per column and per row, each a vec3; valid is False for a degenerate triangle
    (|signed area| < 1e-12), which is not drawn. The weights at (x0 + i, y0 + j) are
    ``_triangle_weights(w + j wy, wx, i)``."""
    area = _edge(a, b, c)
    if wp.abs(area) < 1.0e-12:
        return False, wp.vec3(0.0), wp.vec3(0.0), wp.vec3(0.0)
    s = 1.0 / area
    p = wp.vec2(float(x0), float(y0))
    w = wp.vec3(_edge(b, c, p), _edge(c, a, p), _edge(a, b, p)) * s
    wx = wp.vec3(b[1] - c[1], c[1] - a[1], a[1] - b[1]) * s
    wy = wp.vec3(c[0] - b[0], a[0] - c[0], b[0] - a[0]) * s
    return True, w, wx, wy


@wp.func
def _triangle_weights(row: wp.vec3, wx: wp.vec3, i: float):
    """The barycentric weights i columns along a row whose first pixel's weights are ``row``."""
    return row + i * wx


@wp.func
def _raster_weights_at(depth: wp.array2d(dtype=wp.int32), w: wp.vec3, inv_dist: wp.vec3, yy: int, col: int):
    """The depth test at panorama pixel (col, yy) of a triangle whose barycentric weights there are w
    (corner inverse distances inv_dist): written where the pixel is inside (or on an edge, weights >= -1e-6),
    the inverse distance interpolated (perspective-correct along the surface)."""
    if w[0] >= -1.0e-6 and w[1] >= -1.0e-6 and w[2] >= -1.0e-6:
        depth_min(depth, yy, col, 1.0 / wp.dot(w, inv_dist))


@wp.func
def _wrap_col(xx: int, width: int):
    """Column xx of a quad moved to one side of the longitude seam (within a width of the panorama) wrapped
    into [0, width)."""
    if xx >= width:
        return xx - width
    if xx < 0:
        return xx + width
    return xx


@wp.func
def _raster_triangle(depth: wp.array2d(dtype=wp.int32), a: wp.vec2, b: wp.vec2, c: wp.vec2, inv_dist: wp.vec3,
                     width: int, height: int):
    """The triangle abc (corner inverse distances inv_dist) drawn by one thread over its pixel box
    (``_triangle_box``), row by row."""
    x0, x1, y0, y1 = _triangle_box(a, b, c, height)
    if x1 < x0 or y1 < y0:
        return
    valid, w, wx, wy = _triangle_plane(a, b, c, x0, y0)
    if not valid:
        return
    col0 = _wrap_col(x0, width)
    j = float(0.0)
    for yy in range(y0, y1 + 1):
        row = w + j * wy
        col = col0
        i = float(0.0)
        for xx in range(x0, x1 + 1):
            _raster_weights_at(depth, _triangle_weights(row, wx, i), inv_dist, yy, col)
            i = i + 1.0
            col = col + 1
            if col == width:
                col = 0
        j = j + 1.0


@wp.func
def _quad_inverse_distances(r00: float, r01: float, r10: float, r11: float):
    """The corner inverse distances of a quad's triangles (a, b, d) and (a, d, c): four reciprocals."""
    q00 = 1.0 / r00
    q11 = 1.0 / r11
    return wp.vec3(q00, 1.0 / r01, q11), wp.vec3(q00, q11, 1.0 / r10)


@wp.func
def _raster_quad(depth: wp.array2d(dtype=wp.int32), a: wp.vec2, b: wp.vec2, c: wp.vec2, d: wp.vec2, r00: float,
                 r01: float, r10: float, r11: float, width: int, height: int):
    """A grid quad (corners a = 00, b = 01, c = 10, d = 11 and their distances) drawn by one thread as the
    triangles (a, b, d) and (a, d, c)."""
    inv1, inv2 = _quad_inverse_distances(r00, r01, r10, r11)
    _raster_triangle(depth, a, b, d, inv1, width, height)
    _raster_triangle(depth, a, d, c, inv2, width, height)


@wp.func
def _quad_corners(vertex: wp.array3d(dtype=wp.vec3), r: int, y: int, x: int, max_ratio: float, max_span: float,
                  width: int):
    """The grid quad of reference r whose first corner is cell (y, x): (drawn, a, b, c, d, r00, r01, r10,
    r11), the corners (col, row) with b, c, d moved to a's side of the longitude seam, and their distances.
    drawn is False for a quad with a corner without distance, across a depth discontinuity (corner distances
    differing by more than max_ratio: left as a hole for the parallax inpainting), or spanning more than
    max_span pixels (degenerate near the poles, or stretched)."""
    v00 = vertex[r, y, x]
    v01 = vertex[r, y, x + 1]
    v10 = vertex[r, y + 1, x]
    v11 = vertex[r, y + 1, x + 1]
    r00 = v00[2]
    r01 = v01[2]
    r10 = v10[2]
    r11 = v11[2]
    a = wp.vec2(v00[0], v00[1])
    b = wp.vec2(v01[0], v01[1])
    c = wp.vec2(v10[0], v10[1])
    d = wp.vec2(v11[0], v11[1])
    # NaN or infinite corners (wp.min and wp.max below would drop a NaN): one test of their sum
    if not wp.isfinite(a[0] + a[1] + b[0] + b[1] + c[0] + c[1] + d[0] + d[1]):
        return False, a, b, c, d, r00, r01, r10, r11
    if not (r00 > 0.0 and r01 > 0.0 and r10 > 0.0 and r11 > 0.0):
        return False, a, b, c, d, r00, r01, r10, r11
    rmax = wp.max(wp.max(r00, r01), wp.max(r10, r11))
    rmin = wp.min(wp.min(r00, r01), wp.min(r10, r11))
    if not (rmax <= max_ratio * rmin):
        return False, a, b, c, d, r00, r01, r10, r11
    # Keep the quad on one side of the longitude seam.
    half = 0.5 * float(width)
    b = wp.vec2(b[0] + float(width) * wp.round((a[0] - b[0]) / float(width)), b[1])
    c = wp.vec2(c[0] + float(width) * wp.round((a[0] - c[0]) / float(width)), c[1])
    d = wp.vec2(d[0] + float(width) * wp.round((a[0] - d[0]) / float(width)), d[1])
    span = wp.max(wp.max(wp.abs(a[0] - b[0]), wp.abs(a[0] - c[0])), wp.abs(a[0] - d[0]))
    span = wp.max(span, wp.max(wp.max(wp.abs(a[1] - b[1]), wp.abs(a[1] - c[1])), wp.abs(a[1] - d[1])))
    return span <= max_span and span <= half, a, b, c, d, r00, r01, r10, r11


@wp.kernel(enable_backward=False, cuda_max_registers=RASTER_REGISTERS or None)
def rasterise_reference(vertex: wp.array3d(dtype=wp.vec3), max_ratio: float, max_span: float,
                        depth: wp.array2d(dtype=wp.int32)):
    """Draw the references' grid quads (corners from ``equirect.reference_vertices``, (R, M, M), see
    ``_quad_corners``) into the depth buffer (viewed as int32, see ``depth_min``), one thread per quad
    (launched like the vertices), as two triangles (a, b, d) and (a, d, c): the rasteriser in one pass
    (``launch_rasterise`` with large_px 0)."""
    r, y, x = wp.tid()
    if x + 1 >= vertex.shape[2] or y + 1 >= vertex.shape[1]:
        return
    width = depth.shape[1]
    drawn, a, b, c, d, r00, r01, r10, r11 = _quad_corners(vertex, r, y, x, max_ratio, max_span, width)
    if drawn:
        _raster_quad(depth, a, b, c, d, r00, r01, r10, r11, width, depth.shape[0])


@wp.func
def _quad_boxes(a: wp.vec2, b: wp.vec2, c: wp.vec2, d: wp.vec2, height: int):
    """The pixel boxes of the quad's triangles (a, b, d) and (a, d, c) (``_triangle_box``), each a vec4i
    (x0, x1, y0, y1), and the number of pixels of their union's box (0 where it is empty)."""
    x0, x1, y0, y1 = _triangle_box(a, b, d, height)
    u0, u1, v0, v1 = _triangle_box(a, d, c, height)
    w = wp.max(x1, u1) - wp.min(x0, u0) + 1
    h = wp.max(y1, v1) - wp.min(y0, v0) + 1
    return wp.vec4i(x0, x1, y0, y1), wp.vec4i(u0, u1, v0, v1), wp.max(w, 0) * wp.max(h, 0)


@wp.kernel(enable_backward=False)
def rasterise_classify(vertex: wp.array3d(dtype=wp.vec3), max_ratio: float, max_span: float, large_px: int,
                       width: int, height: int, listed: wp.array2d(dtype=wp.int32), counts: wp.array(dtype=wp.int32)):
    """The first pass of the rasteriser (``launch_rasterise``), one thread per quad of the reference grid
    (corners from ``equirect.reference_vertices``, see ``_quad_corners``): each quad that is drawn is appended (its
    index (r * rows + y) * columns + x) to list 0 if its pixel box holds at most ``large_px`` pixels, else
    to list 1, not at all if the box is empty; ``counts`` (zero before the launch) counts them. Most quads of a frame
    are not drawn (no distance, a discontinuity) and box sizes vary: one thread per grid quad drawing its
    box would leave most lanes of a warp idle while one draws."""
    r, y, x = wp.tid()
    if x + 1 >= vertex.shape[2] or y + 1 >= vertex.shape[1]:
        return
    drawn, a, b, c, d, r00, r01, r10, r11 = _quad_corners(vertex, r, y, x, max_ratio, max_span, width)
    if not drawn:
        return
    which = int(0)
    box1, box2, n = _quad_boxes(a, b, c, d, height)
    if n == 0:
        return  # beyond a pole, or between pixel centres
    if n > large_px:
        which = 1
    slot = wp.atomic_add(counts, which, 1)
    listed[which, slot] = (r * vertex.shape[1] + y) * vertex.shape[2] + x


@wp.func
def _listed_corners(vertex: wp.array3d(dtype=wp.vec3), q: int, max_ratio: float, max_span: float, width: int):
    """``_quad_corners`` of the quad of index q of ``rasterise_classify``'s lists."""
    columns = vertex.shape[2]
    ry = q / columns
    r = ry / vertex.shape[1]
    return _quad_corners(vertex, r, ry - r * vertex.shape[1], q - ry * columns, max_ratio, max_span, width)


@wp.func
def _raster_box_pixel(depth: wp.array2d(dtype=wp.int32), box: wp.vec4i, valid: bool, w: wp.vec3, wx: wp.vec3,
                      wy: wp.vec3, inv_dist: wp.vec3, xx: int, yy: int, width: int):
    """The depth test of a triangle (``_triangle_plane`` set up at its box's first pixel) at pixel (xx, yy),
    xx not wrapped, where the pixel is in its box: the same weights, to the bit, and the same write as
    ``_raster_triangle`` gives there."""
    if valid and xx >= box[0] and xx <= box[1] and yy >= box[2] and yy <= box[3]:
        row = w + float(yy - box[2]) * wy
        _raster_weights_at(depth, _triangle_weights(row, wx, float(xx - box[0])), inv_dist, yy, _wrap_col(xx, width))


@wp.kernel(enable_backward=False)
def rasterise_listed(vertex: wp.array3d(dtype=wp.vec3), max_ratio: float, max_span: float,
                     listed: wp.array2d(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
                     depth: wp.array2d(dtype=wp.int32)):
    """Draw the quads of list 0 of ``rasterise_classify``, one thread each (launched over the list's
    capacity; threads past ``counts[0]`` return), as two triangles (a, b, d) and (a, d, c) into the depth
    buffer (viewed as int32, see ``depth_min``)."""
    i = wp.tid()
    if i >= counts[0]:
        return
    width = depth.shape[1]
    drawn, a, b, c, d, r00, r01, r10, r11 = _listed_corners(vertex, listed[0, i], max_ratio, max_span, width)
    _raster_quad(depth, a, b, c, d, r00, r01, r10, r11, width, depth.shape[0])


RASTER_LANES = wp.constant(32)  # threads that share a large quad's pixels (one warp on CUDA)


@wp.kernel(enable_backward=False)
def rasterise_deferred(vertex: wp.array3d(dtype=wp.vec3), max_ratio: float, max_span: float,
                       listed: wp.array2d(dtype=wp.int32), counts: wp.array(dtype=wp.int32), groups: int,
                       depth: wp.array2d(dtype=wp.int32)):
    """Draw the quads of list 1 of ``rasterise_classify`` (the large boxes): ``groups`` groups of
    RASTER_LANES threads (the launch's size), group g taking listed quads g, g + groups, ..., its lanes the
    box's pixels in turn. Each pixel is tested and written as ``_raster_quad`` would."""
    tid = wp.tid()
    lane = tid % RASTER_LANES
    width = depth.shape[1]
    height = depth.shape[0]
    for i in range(tid / RASTER_LANES, counts[1], groups):
        drawn, a, b, c, d, r00, r01, r10, r11 = _listed_corners(vertex, listed[1, i], max_ratio, max_span, width)
        box1, box2, n = _quad_boxes(a, b, c, d, height)
        valid1, w1, wx1, wy1 = _triangle_plane(a, b, d, box1[0], box1[2])
        valid2, w2, wx2, wy2 = _triangle_plane(a, d, c, box2[0], box2[2])
        inv1, inv2 = _quad_inverse_distances(r00, r01, r10, r11)
        bx = wp.min(box1[0], box2[0])
        by = wp.min(box1[2], box2[2])
        bw = wp.max(box1[1], box2[1]) - bx + 1
        for p in range(lane, n, RASTER_LANES):
            xx = bx + p % bw
            yy = by + p / bw
            _raster_box_pixel(depth, box1, valid1, w1, wx1, wy1, inv1, xx, yy, width)
            _raster_box_pixel(depth, box2, valid2, w2, wx2, wy2, inv2, xx, yy, width)


# The rasteriser's passes (``launch_rasterise``): 0 draws every quad by its own thread in one pass
# (``rasterise_reference``); N > 0 lists the drawn quads first, then draws those of at most N pixels a thread
# each and the larger ones over RASTER_LANES lanes, so that a warp holds only quads that draw and none waits
# for one large box. Counted on a published tank frame, that cuts the warps' pixel steps by 14 % (N = 16),
# on bench_stitch's noise frames by 63 %; on the CPU (one thread) the two extra passes over the quads make
# it 2.7x slower. On an H100 (published frame, captured graph, profiling/results/2026-12-21-h100) N = 16
# made the frame slower, 3.15 against 3.01 ms (rasterise + inpaint 1.19 against 1.06 ms); on an H200 with the
# triangles set up once (profiling/results/2026-12-22-h200-planes) still, 1.571 against 1.365 ms: one pass.
LARGE_QUAD_PX = 0
# The number of rasterise_deferred's groups of RASTER_LANES threads by device kind (on the CPU the launch is
# one serial loop: a few suffice).
DEFERRED_GROUPS = {"cuda": 2048, "cpu": 4}
# Threads per block of ``rasterise_reference`` on CUDA (0: Warp's 256). Its quads draw from none to many pixels
# each, so its warps end at very different times (Nsight Compute, H200, published frame: 32 % of the warps'
# places occupied where its registers allow 50 %). H200, with the row-band launches in blocks of 128
# (profiling/results/2026-12-24-h200-final): published frame 0.9767 and 0.9757 ms against 0.9827 and 0.9798 at
# 256, full setting 1.3105 against 1.3139.
RASTER_BLOCK_DIM = 128


def launch_rasterise(vertex: wp.array, max_ratio: float, max_span: float, depth_bits: wp.array,
                     listed: wp.array, counts: wp.array, device, large_px: int = LARGE_QUAD_PX):
    """Draw the references' grid quads (vertices (R, M, M), or one reference's (M, M)) into the depth
    buffer's bits: large_px 0 in one pass
    (``rasterise_reference``), else in three: ``rasterise_classify`` lists the quads that are drawn,
    ``rasterise_listed`` draws those of at most ``large_px`` pixels one a thread, ``rasterise_deferred``
    the larger ones with their pixels spread over lanes. The same pixels are drawn either way, with the same
    distances to the bit on the CPU and within a few ulp on CUDA (whose compiler contracts the interpolation's
    multiply-adds differently in each kernel).
    ``listed`` (2, >= vertex.size) and ``counts`` (2,) int32 are the three passes' scratch. Only launches
    and a memset (capturable)."""
    device = wp.get_device(device)
    vertex = as_planes(vertex)
    if large_px <= 0:
        wp.launch(rasterise_reference, dim=vertex.shape, device=device, inputs=[vertex, max_ratio, max_span],
                  outputs=[depth_bits], **cuda_block(device, RASTER_BLOCK_DIM))
        return
    counts.zero_()
    height, width = depth_bits.shape
    wp.launch(rasterise_classify, dim=vertex.shape, device=device,
              inputs=[vertex, max_ratio, max_span, large_px, width, height], outputs=[listed, counts])
    wp.launch(rasterise_listed, dim=vertex.size, device=device, inputs=[vertex, max_ratio, max_span, listed, counts],
              outputs=[depth_bits])
    groups = DEFERRED_GROUPS["cuda" if device.is_cuda else "cpu"]
    wp.launch(rasterise_deferred, dim=groups * RASTER_LANES, device=device,
              inputs=[vertex, max_ratio, max_span, listed, counts, groups], outputs=[depth_bits])


@wp.func
def _parallax_tangent(g: wp.vec3, baselines: wp.array(dtype=wp.vec3), axes: wp.array(dtype=wp.vec3)):
    """Unit tangent at g of the parallax great circle of the reference facing g (zero vector if none)."""
    best = int(0)
    best_dot = float(-2.0)
    for r in range(baselines.shape[0]):
        a = wp.dot(axes[r], g)
        if a > best_dot:
            best_dot = a
            best = r
    b = baselines[best]
    t = b - wp.dot(b, g) * g
    if wp.length(t) < 1.0e-9:
        return wp.vec3(0.0, 0.0, 0.0)
    return wp.normalize(t)


@wp.func
def _path_pixel(g: wp.vec3, t: wp.vec3, k: float, width: int, height: int):
    """Exact panorama pixel (col, row, not wrapped) of the parallax path k steps (one pixel of arc each) from g."""
    step = 3.14159265 / float(height)
    return dir_to_pixel(g + k * step * t, width, height)  # dir_to_pixel needs no unit vector


@wp.func
def _wrap(i: int, n: int):
    """i modulo n in [0, n), for any i (a column or tile index around the longitude seam)."""
    r = i % n
    if r < 0:
        r = r + n
    return r


@wp.func
def _probe_cell(p: wp.vec2, width: int, height: int):
    """The (col, row) panorama pixel nearest p: col wrapped, row clamped."""
    return wp.vec2i(_wrap(int(wp.round(p[0])), width), wp.clamp(int(wp.round(p[1])), 0, height - 1))


@wp.func
def _depth_at_pixel(depth: wp.array2d(dtype=wp.float32), p: wp.vec2):
    """The depth buffer's distance at the panorama pixel nearest p (``_probe_cell``), 0 if none."""
    c = _probe_cell(p, depth.shape[1], depth.shape[0])
    v = depth[c[1], c[0]]
    if v < FAR_SENTINEL:
        return v
    return 0.0


@wp.func
def fill_hole(found_pos: float, k_pos: int, found_neg: float, k_neg: int, blend_ratio: float):
    """A hole's distance from the first distances found on the + and - side (0: none) at steps k_pos, k_neg:
    where both found one and the farther is less than blend_ratio times the nearer, the inverse distance
    interpolated by the steps (the side found in fewer steps weighs more); else the farther. blend_ratio <= 1:
    the farther."""
    far = wp.max(found_pos, found_neg)
    near = wp.min(found_pos, found_neg)
    if near > 0.0 and far < blend_ratio * near:
        w_pos = float(k_neg) / float(k_pos + k_neg)
        return 1.0 / (w_pos / found_pos + (1.0 - w_pos) / found_neg)
    return far


@wp.func
def _march_exact(depth: wp.array2d(dtype=wp.float32), g: wp.vec3, t: wp.vec3, max_steps: int, blend_ratio: float):
    found_pos = float(0.0)
    found_neg = float(0.0)
    k_pos = int(0)
    k_neg = int(0)
    width = depth.shape[1]
    height = depth.shape[0]
    for k in range(1, max_steps + 1):
        if found_pos > 0.0 and found_neg > 0.0:
            break
        if found_pos == 0.0:
            found_pos = _depth_at_pixel(depth, _path_pixel(g, t, float(k), width, height))
            k_pos = k
        if found_neg == 0.0:
            found_neg = _depth_at_pixel(depth, _path_pixel(g, t, -float(k), width, height))
            k_neg = k
    return fill_hole(found_pos, k_pos, found_neg, k_neg, blend_ratio)


@wp.kernel(enable_backward=False)
def inpaint_parallax(depth: wp.array2d(dtype=wp.float32), baselines: wp.array(dtype=wp.vec3),
                     axes: wp.array(dtype=wp.vec3), max_steps: int, blend_ratio: float,
                     out: wp.array2d(dtype=wp.float32)):
    """Fill holes along the parallax direction of the reference facing the pixel (``fill_hole``); 0 where
    none found. The exact path, every probe through dir_to_pixel (the reference of
    ``inpaint_parallax_planned``)."""
    y, x = wp.tid()
    height = depth.shape[0]
    width = depth.shape[1]
    d0 = depth[y, x]
    if d0 < FAR_SENTINEL:
        out[y, x] = d0
        return
    g = pixel_to_dir(float(x), float(y), width, height)
    t = _parallax_tangent(g, baselines, axes)
    if wp.length(t) == 0.0:
        out[y, x] = 0.0
        return
    out[y, x] = _march_exact(depth, g, t, max_steps, blend_ratio)


# Path plan of the inpainting: per pixel and side, the march's pixel offsets as a cubic in the step k
# (interpolating the exact path at k = s/3, 2s/3, s for s = max_steps), checked against the exact path
# at every PATH_CHECK_STRIDE-th step; a side whose cubic strays by more than PATH_MAX_ERROR_PX (a path
# towards a pole, or across the seam within a few steps) marches the exact path. Each side decides for
# itself: near the poles one side often keeps its cubic while the other bends too far.
# The mode per pixel: bit PATH_EXACT_POS (+ side exact), bit PATH_EXACT_NEG (- side exact), or PATH_NONE.
PATH_MAX_ERROR_PX = wp.constant(0.1)
PATH_CHECK_STRIDE = wp.constant(2)
PATH_EXACT_POS = wp.constant(wp.uint8(1))
PATH_EXACT_NEG = wp.constant(wp.uint8(2))
PATH_NONE = wp.constant(wp.uint8(4))
# Added to a side's largest step (``inpaint_path_plan``'s speeds) so that the bound also holds for the
# frame's own evaluation of the same path (another kernel, whose float32 results may differ in the last
# bits): a skip of i steps keeps 0.01 i px to spare (``_march_probe``).
SPEED_MARGIN_PX = wp.constant(0.01)


@wp.func
def _cubic_through(p1: wp.vec2, p2: wp.vec2, p3: wp.vec2, h: float, coord: int):
    """Coefficients (c1, c2, c3) of coordinate ``coord`` of q(k) = c1 k + c2 k^2 + c3 k^3 with q(0) = 0 and
    q(h) = p1, q(2h) = p2, q(3h) = p3 (offsets from the pixel itself)."""
    # Divided differences on nodes 0, h, 2h, 3h (Newton form), expanded to the monomial basis.
    d1 = p1 / h
    d2 = (p2 - 2.0 * p1) / (2.0 * h * h)
    d3 = (p3 - 3.0 * p2 + 3.0 * p1) / (6.0 * h * h * h)
    # q(k) = d1 k + d2 k (k - h) + d3 k (k - h)(k - 2h)
    return wp.vec3(d1[coord] - d2[coord] * h + d3[coord] * (2.0 * h * h), d2[coord] - d3[coord] * (3.0 * h), d3[coord])


@wp.func
def _cubic_at(cx: wp.vec3, cy: wp.vec3, k: float):
    return wp.vec2(k * (cx[0] + k * (cx[1] + k * cx[2])), k * (cy[0] + k * (cy[1] + k * cy[2])))


@wp.func
def _unwrap(p: wp.vec2, ref: wp.vec2, width: int):
    w = float(width)
    return wp.vec2(p[0] - w * wp.round((p[0] - ref[0]) / w), p[1])


@wp.func
def _side_pixel(exact: bool, g: wp.vec3, t: wp.vec3, cx: wp.vec3, cy: wp.vec3, p0: wp.vec2, sgn: float, k: int,
                width: int, height: int):
    """The pixel (not wrapped) of step k of one side (sgn +-1) of the march: the exact path, or the side's
    cubic (which runs in k > 0 on either side)."""
    if exact:
        return _path_pixel(g, t, sgn * float(k), width, height)
    return p0 + _cubic_at(cx, cy, float(k))


@wp.func
def _side_speed(g: wp.vec3, t: wp.vec3, cx: wp.vec3, cy: wp.vec3, exact: bool, sgn: float, x: int, y: int,
                max_steps: int, width: int, height: int):
    """The largest step of one side's march, in pixels (Chebyshev: the larger of the row and the column
    move, columns taken across the seam the short way), over its probes 1 .. max_steps and the pixel itself
    before them, plus SPEED_MARGIN_PX; 3e38 (never skip) where the path is not finite."""
    p0 = wp.vec2(float(x), float(y))
    prev = p0
    fastest = float(0.0)
    w = float(width)
    for k in range(1, max_steps + 1):
        p = _side_pixel(exact, g, t, cx, cy, p0, sgn, k, width, height)
        dx = wp.abs(p[0] - prev[0])
        dx = dx - w * wp.floor(dx / w)  # the exact path's columns jump by the width at the seam
        fastest = wp.max(fastest, wp.max(wp.min(dx, w - dx), wp.abs(p[1] - prev[1])))
        prev = p
    if not wp.isfinite(fastest):
        return 3.0e38
    return fastest + SPEED_MARGIN_PX


@wp.kernel(enable_backward=False)
def inpaint_path_plan(baselines: wp.array(dtype=wp.vec3), axes: wp.array(dtype=wp.vec3), max_steps: int,
                      row0: int, coeffs: wp.array3d(dtype=wp.vec3), speed: wp.array2d(dtype=wp.vec2),
                      mode: wp.array2d(dtype=wp.uint8)):
    """Per panorama pixel: the cubic path of each side (coeffs[2 side + coordinate], side 0 the + side,
    coordinate 0 the column), the mode (0: both sides cubic; bit PATH_EXACT_POS / PATH_EXACT_NEG: that
    side marches the exact path; PATH_NONE: no parallax direction), and each side's largest step between
    its probes (speed[y, x][side], ``_side_speed``), with which the march skips the steps that stay in
    pixels the frame's march map shows empty. row0: the first row of the launch (``bands.launch_rows``)."""
    y, x = wp.tid()
    y = y + row0
    height = mode.shape[0]
    width = mode.shape[1]
    g = pixel_to_dir(float(x), float(y), width, height)
    t = _parallax_tangent(g, baselines, axes)
    if wp.length(t) == 0.0:
        mode[y, x] = PATH_NONE
        speed[y, x] = wp.vec2(3.0e38, 3.0e38)
        return
    p0 = wp.vec2(float(x), float(y))
    h = float(max_steps) / 3.0
    m = wp.uint8(0)
    fastest = wp.vec2(0.0)
    for side in range(2):
        sgn = 1.0 - 2.0 * float(side)
        p1 = _unwrap(_path_pixel(g, t, sgn * h, width, height), p0, width) - p0
        p2 = _unwrap(_path_pixel(g, t, sgn * 2.0 * h, width, height), p0, width) - p0
        p3 = _unwrap(_path_pixel(g, t, sgn * 3.0 * h, width, height), p0, width) - p0
        cx = _cubic_through(p1, p2, p3, h, 0)
        cy = _cubic_through(p1, p2, p3, h, 1)
        coeffs[2 * side, y, x] = cx
        coeffs[2 * side + 1, y, x] = cy
        worst = float(0.0)
        prev = wp.vec2(p0[0], p0[1])
        for k in range(1, max_steps + 1):
            exact = _unwrap(_path_pixel(g, t, sgn * float(k), width, height), prev, width)
            prev = exact
            if k % PATH_CHECK_STRIDE == 0 or k == 1:
                worst = wp.max(worst, wp.length(exact - p0 - _cubic_at(cx, cy, float(k))))
        use_exact = worst > PATH_MAX_ERROR_PX or wp.isnan(worst)
        if use_exact:
            if side == 0:
                m = m | PATH_EXACT_POS
            else:
                m = m | PATH_EXACT_NEG
        fastest[side] = _side_speed(g, t, cx, cy, use_exact, sgn, x, y, max_steps, width, height)
    speed[y, x] = fastest
    mode[y, x] = m


# The march map of a frame (``mark_occupancy``, ``empty_rows``, ``march_map``): the panorama in tiles of at
# most OCCUPANCY_TILE pixels a side (``occupancy_tile``), per tile the Chebyshev distance in tiles (columns
# wrapping) to the nearest tile that holds a distance, up to a cap (``skip_cap``), and per pixel its
# distance where it holds one, else minus one minus its empty reach (``tile_reach``): the radius of the
# empty square around it. One load per probe gives the march both: after a probe that finds nothing, the
# steps that stay inside the square are skipped (``_march_probe``), which gives the march's result exactly.
# Counted on the CPU setting's noise frames (1024x512; 64 steps): 507 K warp iterations of the march without
# skipping, 237 K with 4-pixel tiles, 287 K with 8-pixel ones, 185 K with a per-pixel distance map.
OCCUPANCY_TILE = 4


def occupancy_tile(width: int) -> int:
    """The march map's tile size for a panorama width: the largest power of two up to OCCUPANCY_TILE that
    divides it."""
    t = OCCUPANCY_TILE
    while width % t:
        t //= 2
    return t


def skip_cap(max_steps: int, tile: int) -> int:
    """The largest distance (in tiles) the march map records: far enough that a march of ``max_steps``
    one-pixel steps inside the empty square needs no second skip; at most 255."""
    return int(min(255, max_steps // tile + 2))


@wp.kernel(enable_backward=False)
def mark_occupancy(depth: wp.array2d(dtype=wp.float32), tile: int, occupied: wp.array2d(dtype=wp.uint8)):
    """occupied[ty, tx] = 1 where a tile of the depth buffer holds a distance (``clear_depth`` set every tile
    to 0 before the rasterisation). One thread per row of a tile, launched (rows, columns / tile) (the
    columns a multiple of the tile: ``occupancy_tile``): its ``tile`` pixels loaded together, neighbouring
    threads on neighbouring pixels; the threads that write a tile all write 1. A thread per pixel, as before,
    took twice as long (15 against 8 µs at the published setting on an H200)."""
    y, tx = wp.tid()
    x0 = tx * tile
    hit = int(0)
    for j in range(tile):
        hit = hit | wp.where(depth[y, x0 + j] < FAR_SENTINEL, 1, 0)
    if hit != 0:
        occupied[y / tile, tx] = wp.uint8(1)


@wp.kernel(enable_backward=False)
def empty_rows(occupied: wp.array2d(dtype=wp.uint8), cap: int, run: wp.array2d(dtype=wp.uint8)):
    """run[ty, tx]: the distance in tiles along the row, wrapping, to the nearest occupied tile (0 for an
    occupied one), ``cap`` where there is none nearer (the first pass of ``march_map``)."""
    ty, tx = wp.tid()
    tiles_x = occupied.shape[1]
    d = cap
    if occupied[ty, tx] != wp.uint8(0):
        d = 0
    else:
        for dx in range(1, cap):
            if occupied[ty, (tx + dx) % tiles_x] != wp.uint8(0) or occupied[ty, _wrap(tx - dx, tiles_x)] != wp.uint8(0):
                d = dx
                break
    run[ty, tx] = wp.uint8(d)


@wp.func
def tile_reach(d: int, tile: int, col: int, row: int, height: int):
    """The empty reach of pixel (col, row) whose tile lies d >= 1 tiles (Chebyshev) from the nearest tile
    that holds a distance: every tile nearer than d to it is empty, so no pixel q with max(|q_col - col|
    (wrapping), |q_row - row|) below the reach holds one, nor does a row beyond the panorama that clamps
    into that square."""
    tx = col / tile
    ty = row / tile
    m = wp.min(col - (tx - d + 1) * tile, (tx + d) * tile - 1 - col)
    y_lo = (ty - d + 1) * tile
    y_hi = (ty + d) * tile - 1
    if y_lo > 0:
        m = wp.min(m, row - y_lo)
    if y_hi < height - 1:
        m = wp.min(m, y_hi - row)
    return m + 1


# 1: for tiles of 4 pixels the march map runs ``march_map_rows`` (a tile's rows as 16-byte vectors), 0: the scalar
# ``march_map``. The same values. On an H200, published frame: 20.8 µs by rows against 35.4 for the scalar kernel,
# the frame 1.036 ms against 1.048 and 1.052 (profiling/results/2026-12-24-h200-landed).
MARCH_MAP_ROWS = 1


@wp.func
def _tile_distance(run: wp.array2d(dtype=wp.uint8), cap: int, ty: int, tx: int):
    """Tile (ty, tx)'s Chebyshev distance in tiles (columns wrapping) to the nearest occupied tile, at most
    ``cap``: the minimum over the rows within it of max(run, the row distance) (``empty_rows``)."""
    tiles_y = run.shape[0]
    d = int(run[ty, tx])
    for dy in range(1, cap):
        if dy >= d:
            break
        if ty - dy >= 0:
            d = wp.min(d, wp.max(int(run[ty - dy, tx]), dy))
        if ty + dy < tiles_y:
            d = wp.min(d, wp.max(int(run[ty + dy, tx]), dy))
    return d


@wp.func
def _march_value(v: float, d: int, tile: int, col: int, row: int, height: int):
    """The march map's value of pixel (col, row) whose depth is v, in a tile d tiles from the nearest occupied
    one: v where it is a distance the march takes (positive, below FAR_SENTINEL), else -1 - its
    ``tile_reach`` (0 on an occupied tile)."""
    if v > 0.0 and v < FAR_SENTINEL:
        return v
    reach = int(0)
    if d > 0:
        reach = tile_reach(d, tile, col, row, height)
    return -1.0 - float(reach)


@wp.kernel(enable_backward=False)
def march_map(run: wp.array2d(dtype=wp.uint8), cap: int, tile: int, depth: wp.array2d(dtype=wp.float32),
              occupied: wp.array2d(dtype=wp.uint8), march: wp.array2d(dtype=wp.float32)):
    """One thread per tile: its distance to the nearest occupied tile (``_tile_distance``), then each of its
    pixels' march value (``_march_value``). The march map is all the inpainting reads of the depth buffer, so
    the kernel consumes it: each pixel it reads goes back to FAR_SENTINEL and its tile's occupancy to 0, as
    ``clear_depth`` leaves them, for the next frame's rasterisation (no clear of their own a frame)."""
    ty, tx = wp.tid()
    d = _tile_distance(run, cap, ty, tx)
    height = depth.shape[0]
    for i in range(tile):
        row = ty * tile + i
        if row < height:
            for j in range(tile):
                col = tx * tile + j
                v = depth[row, col]
                depth[row, col] = FAR_SENTINEL
                march[row, col] = _march_value(v, d, tile, col, row, height)
    occupied[ty, tx] = wp.uint8(0)


@wp.kernel(enable_backward=False)
def march_map_rows(run: wp.array2d(dtype=wp.uint8), cap: int, depth: wp.array2d(dtype=wp.vec4),
                   occupied: wp.array2d(dtype=wp.uint8), march: wp.array2d(dtype=wp.vec4)):
    """``march_map`` for tiles of 4 pixels, the depth buffer and the march map seen as (H, W / 4) vec4
    (``quad_rows``): each row of a tile one 16-byte load and two stores, where ``march_map``'s scalar
    accesses left neighbouring threads 16 bytes apart (an H200 took 35 µs for it at the published setting,
    the clear included). The same values."""
    ty, tx = wp.tid()
    d = _tile_distance(run, cap, ty, tx)
    height = depth.shape[0]
    far = wp.vec4(FAR_SENTINEL, FAR_SENTINEL, FAR_SENTINEL, FAR_SENTINEL)
    for i in range(4):
        row = ty * 4 + i
        if row < height:
            v = depth[row, tx]
            depth[row, tx] = far
            col = tx * 4
            march[row, tx] = wp.vec4(_march_value(v[0], d, 4, col, row, height),
                                     _march_value(v[1], d, 4, col + 1, row, height),
                                     _march_value(v[2], d, 4, col + 2, row, height),
                                     _march_value(v[3], d, 4, col + 3, row, height))
    occupied[ty, tx] = wp.uint8(0)


def quad_rows(a: wp.array) -> wp.array:
    """An (H, W) float32 array (W a multiple of 4, contiguous, 16-byte aligned) seen as (H, W / 4) vec4: the same
    memory."""
    h, w = a.shape
    if w % 4 or not a.is_contiguous or a.ptr % 16:
        raise ValueError(f"a quad-row view needs a contiguous, 16-byte aligned array of a width divisible by 4, "
                         f"got {a.shape} at {a.ptr:#x}")
    return wp.array(ptr=a.ptr, shape=(h, w // 4), dtype=wp.vec4, device=a.device)


def launch_march_map(run: wp.array, cap: int, tile: int, depth: wp.array, occupied: wp.array, march: wp.array,
                     device) -> None:
    """The frame's march map (``march_map_rows`` for tiles of 4 pixels where MARCH_MAP_ROWS, else
    ``march_map``), consuming the depth buffer and the occupancy."""
    if tile == 4 and MARCH_MAP_ROWS:
        wp.launch(march_map_rows, dim=occupied.shape, device=device, inputs=[run, cap],
                  outputs=[quad_rows(depth), occupied, quad_rows(march)])
    else:
        wp.launch(march_map, dim=occupied.shape, device=device, inputs=[run, cap, tile],
                  outputs=[depth, occupied, march])


@wp.func
def _march_probe(march: wp.array2d(dtype=wp.float32), c: wp.vec2i, inv_speed: float):
    """The probe of cell c = (col, row) of the march map (``march_map``): (the distance found, 0: none; the
    steps after it that need no probe). A side's i next steps move its probe by less than i * speed px
    (``inpaint_path_plan``), and a rounded probe then lies within floor(that) + 1 cells of c, which must
    stay below the reach."""
    v = march[c[1], c[0]]
    if v > 0.0:
        return v, 0
    reach = -1.0 - v
    if reach < 2.0:
        return 0.0, 0
    return 0.0, int(wp.min((reach - 1.001) * inv_speed, 1.0e6))


@wp.func
def _march_step(march: wp.array2d(dtype=wp.float32), exact: bool, g: wp.vec3, t: wp.vec3, cx: wp.vec3, cy: wp.vec3,
                p0: wp.vec2, sgn: float, inv_speed: float, k: int, found: float, k_found: int, max_steps: int,
                width: int, height: int):
    """One side's probe at its step k (``_side_pixel``, ``_march_probe``): (its next step to probe, the
    distance found and its step); a side that finds one is done (next step past max_steps)."""
    c = _probe_cell(_side_pixel(exact, g, t, cx, cy, p0, sgn, k, width, height), width, height)
    v, skip = _march_probe(march, c, inv_speed)
    if v > 0.0:
        return max_steps + 1, v, k
    return k + 1 + skip, found, k_found


@wp.func
def planned_distance(baselines: wp.array(dtype=wp.vec3),
                     axes: wp.array(dtype=wp.vec3), max_steps: int, blend_ratio: float,
                     coeffs: wp.array3d(dtype=wp.vec3), speed: wp.array2d(dtype=wp.vec2),
                     mode: wp.array2d(dtype=wp.uint8), march: wp.array2d(dtype=wp.float32), y: int, x: int):
    """Panorama pixel (x, y)'s distance: the one a reference measured where the march map holds one, else the
    planned march's fill (``inpaint_parallax_planned``), 0 where the plan has no path."""
    d0 = march[y, x]
    if d0 > 0.0:
        return d0
    m = mode[y, x]
    if m == PATH_NONE:
        return 0.0
    height = march.shape[0]
    width = march.shape[1]
    exact_pos = (m & PATH_EXACT_POS) != wp.uint8(0)
    exact_neg = (m & PATH_EXACT_NEG) != wp.uint8(0)
    g = wp.vec3(0.0, 0.0, 0.0)
    t = wp.vec3(0.0, 0.0, 0.0)
    if exact_pos or exact_neg:
        g = pixel_to_dir(float(x), float(y), width, height)
        t = _parallax_tangent(g, baselines, axes)
    p0 = wp.vec2(float(x), float(y))
    cpx = coeffs[0, y, x]
    cpy = coeffs[1, y, x]
    cnx = coeffs[2, y, x]
    cny = coeffs[3, y, x]
    v = speed[y, x]
    inv_pos = 1.0 / v[0]
    inv_neg = 1.0 / v[1]
    found_pos = float(0.0)
    found_neg = float(0.0)
    k_pos = int(0)
    k_neg = int(0)
    next_pos = int(1)
    next_neg = int(1)
    while next_pos <= max_steps or next_neg <= max_steps:
        if next_pos <= max_steps:
            next_pos, found_pos, k_pos = _march_step(march, exact_pos, g, t, cpx, cpy, p0, 1.0, inv_pos, next_pos,
                                                     found_pos, k_pos, max_steps, width, height)
        if next_neg <= max_steps:
            next_neg, found_neg, k_neg = _march_step(march, exact_neg, g, t, cnx, cny, p0, -1.0, inv_neg, next_neg,
                                                     found_neg, k_neg, max_steps, width, height)
    return fill_hole(found_pos, k_pos, found_neg, k_neg, blend_ratio)


@wp.kernel(enable_backward=False, cuda_max_registers=INPAINT_REGISTERS or None)
def inpaint_parallax_planned(baselines: wp.array(dtype=wp.vec3), axes: wp.array(dtype=wp.vec3), max_steps: int,
                             blend_ratio: float, coeffs: wp.array3d(dtype=wp.vec3), speed: wp.array2d(dtype=wp.vec2),
                             mode: wp.array2d(dtype=wp.uint8), march: wp.array2d(dtype=wp.float32), row0: int,
                             out: wp.array2d(dtype=wp.float32)):
    """``inpaint_parallax`` with the path plan (``inpaint_path_plan``) and the frame's march map
    (``march_map``): the probes of a cubic path cost a few multiply-adds, and after a probe that finds
    nothing the steps that stay in its empty square are not probed (``_march_probe``), so that each side
    finds the distance the march step by step finds (``planned_distance``). row0: the first row of the launch
    (``bands.launch_rows``)."""
    y, x = wp.tid()
    y = y + row0
    out[y, x] = planned_distance(baselines, axes, max_steps, blend_ratio, coeffs, speed, mode, march, y, x)


def _make_blend_kernels(lens: str, shape: str) -> dict:
    project_point = camera_mod.KERNELS[(lens, shape)]["project_point"]

    @wp.kernel(enable_backward=False, module="unique")
    def blend_weights(k: Any, h: Any, cos_half_fov: float, cam: int, R_c_rig: wp.mat33, t_c_rig: wp.vec3,
                      centre: wp.vec3, d_near: float, d_far: float, motion_px: float, feather: float,
                      mask: wp.array3d(dtype=wp.uint8), weights: wp.array3d(dtype=wp.float32)):
        """Plan weight of camera ``cam`` at each panorama pixel: feather / (1 + motion / motion_px)^2, with
        motion the pixel displacement between the nearest and farthest candidate (small = little parallax)."""
        y, x = wp.tid()
        height = weights.shape[1]
        width = weights.shape[2]
        g = pixel_to_dir(float(x), float(y), width, height)
        p0 = R_c_rig * (centre + d_near * g) + t_c_rig
        p1 = R_c_rig * (centre + d_far * g) + t_c_rig
        uv0, ok0 = wp.static(project_point)(k, h, p0, cos_half_fov)
        uv1, ok1 = wp.static(project_point)(k, h, p1, cos_half_fov)
        wgt = float(0.0)
        if ok1 and in_image_mask(uv1, mask, cam):
            motion = float(1.0e3)
            if ok0 and in_image_mask(uv0, mask, cam):
                motion = wp.length(uv1 - uv0)
            # Feather over the outer ``feather`` radians of the field of view (cos_half_fov = -1: none).
            ang = wp.acos(wp.clamp(wp.normalize(p1)[2], -1.0, 1.0))
            edge = wp.acos(wp.clamp(cos_half_fov, -1.0, 1.0))
            f = wp.clamp((edge - ang) / feather, 0.0, 1.0)
            q = 1.0 + motion / motion_px
            wgt = f / (q * q)
        weights[cam, y, x] = wgt

    @wp.kernel(enable_backward=False, module="unique")
    def accumulate_colour(k: Any, h: Any, cos_half_fov: float, cam: int, R_c_rig: wp.mat33, t_c_rig: wp.vec3,
                          centre: wp.vec3, d_far: float, distance: wp.array2d(dtype=wp.float32),
                          images: Any, mask: wp.array3d(dtype=wp.uint8),
                          weights: wp.array3d(dtype=wp.float32), acc: wp.array2d(dtype=wp.vec4)):
        y, x = wp.tid()
        wgt = weights[cam, y, x]
        if wgt <= 0.0:
            return
        height = distance.shape[0]
        width = distance.shape[1]
        d = distance[y, x]
        if d <= 0.0:
            d = d_far
        g = pixel_to_dir(float(x), float(y), width, height)
        p = R_c_rig * (centre + d * g) + t_c_rig
        uv, ok = wp.static(project_point)(k, h, p, cos_half_fov)
        if not (ok and in_image_mask(uv, mask, cam)):
            return
        c, ok2 = bilinear(images, cam, uv)
        if ok2:
            acc[y, x] = acc[y, x] + wp.vec4(wgt * c[0], wgt * c[1], wgt * c[2], wgt)

    @wp.kernel(enable_backward=False, module="unique")
    def blend_table(k: Any, h: Any, cos_half_fov: float, cam: int, R_c_rig: wp.mat33, t_c_rig: wp.vec3,
                    centre: wp.vec3, inv_near: float, inv_far: float, weights: wp.array3d(dtype=wp.float32),
                    table: wp.array4d(dtype=wp.vec2)):
        """Pixels of the panorama point at each of K distances uniform in inverse distance (plan time), so
        that the per-frame colour lookup interpolates instead of solving through the housing."""
        kk, y, x = wp.tid()
        if weights[cam, y, x] <= 0.0:
            return
        nodes = table.shape[1]
        height = weights.shape[1]
        width = weights.shape[2]
        g = pixel_to_dir(float(x), float(y), width, height)
        t = float(kk) / float(nodes - 1)
        d = 1.0 / (inv_near + t * (inv_far - inv_near))
        p = R_c_rig * (centre + d * g) + t_c_rig
        uv, ok = wp.static(project_point)(k, h, p, cos_half_fov)
        if not ok:
            uv = wp.vec2(-1.0e9, -1.0e9)
        table[cam, kk, y, x] = uv

    return dict(blend_weights=blend_weights, accumulate_colour=accumulate_colour, blend_table=blend_table)


BLEND_KERNELS = {key: _make_blend_kernels(*key) for key in camera_mod.KERNELS}


@wp.func
def _table_pixel(table: wp.array4d(dtype=wp.vec2), cam: int, y: int, x: int, t: float):
    """Camera ``cam``'s pixel of panorama pixel (x, y) at position t in [0, 1] along the inverse-distance
    nodes (Catmull-Rom). The outer node of the first and the last interval, and outer nodes the camera cannot
    see, are extrapolated from the inner two (the curve's tangent there is the chord's; repeating the end
    node would halve it); the bracketing nodes themselves must be seen, else valid is False."""
    nodes = table.shape[1]
    s = t * float(nodes - 1)
    i1 = wp.min(int(s), nodes - 2)
    f = s - float(i1)
    p0 = table[cam, wp.max(i1 - 1, 0), y, x]
    p1 = table[cam, i1, y, x]
    p2 = table[cam, i1 + 1, y, x]
    p3 = table[cam, wp.min(i1 + 2, nodes - 1), y, x]
    if p1[0] <= -1.0e8 or p2[0] <= -1.0e8:
        return p1, False
    if p0[0] <= -1.0e8 or i1 == 0:
        p0 = 2.0 * p1 - p2
    if p3[0] <= -1.0e8 or i1 + 2 >= nodes:
        p3 = 2.0 * p2 - p1
    return catmull_rom(p0, p1, p2, p3, f), True


@wp.func
def table_colours(table: wp.array4d(dtype=wp.vec2), inv_near: float, inv_far: float, d: float,
                  images: Any, mask: wp.array3d(dtype=wp.uint8),
                  weights: wp.array3d(dtype=wp.float32), y: int, x: int):
    """All cameras' weighted colours at panorama pixel (x, y) of distance d (0: unknown, taken at the far
    end), pixels interpolated (Catmull-Rom in inverse distance) from the plan's blend table: (sum of
    weight x RGB, sum of weight), as the accumulator holds them. images: the prepared images or
    ``sample.CameraTextures``."""
    t = float(1.0)
    if d > 0.0:
        t = wp.clamp((1.0 / d - inv_near) / (inv_far - inv_near), 0.0, 1.0)
    total = wp.vec4(0.0)
    for cam in range(weights.shape[0]):
        wgt = weights[cam, y, x]
        if wgt > 0.0:
            uv, seen = _table_pixel(table, cam, y, x, t)
            if seen and in_image_mask(uv, mask, cam):
                c, ok = bilinear(images, cam, uv)
                if ok:
                    total = total + wp.vec4(wgt * c[0], wgt * c[1], wgt * c[2], wgt)
    return total


@wp.kernel(enable_backward=False, cuda_max_registers=BLEND_REGISTERS or None)
def blend_colour_table(table: wp.array4d(dtype=wp.vec2), inv_near: float, inv_far: float,
                       distance: wp.array2d(dtype=wp.float32), images: Any,
                       mask: wp.array3d(dtype=wp.uint8), weights: wp.array3d(dtype=wp.float32), centre: wp.vec3,
                       write_points: int, row0: int, rgb: wp.array3d(dtype=wp.uint8),
                       points: wp.array2d(dtype=wp.vec3)):
    """The panorama's colours (and points, where write_points) from the blend table in one pass:
    ``table_colours`` of every pixel, finished as ``finish_panorama`` finishes the accumulator (which this
    path never writes); one thread per panorama pixel, no housing solve per frame. row0: the first row of the
    launch."""
    y, x = wp.tid()
    y = y + row0
    d = distance[y, x]
    finish_pixel(table_colours(table, inv_near, inv_far, d, images, mask, weights, y, x), d, centre, y, x, rgb,
                 points, write_points)


@wp.kernel(enable_backward=False, cuda_max_registers=INPAINT_REGISTERS or None)
def inpaint_and_blend(baselines: wp.array(dtype=wp.vec3), axes: wp.array(dtype=wp.vec3), max_steps: int,
                      blend_ratio: float, coeffs: wp.array3d(dtype=wp.vec3), speed: wp.array2d(dtype=wp.vec2),
                      mode: wp.array2d(dtype=wp.uint8), march: wp.array2d(dtype=wp.float32),
                      table: wp.array4d(dtype=wp.vec2), inv_near: float, inv_far: float, images: Any,
                      mask: wp.array3d(dtype=wp.uint8), weights: wp.array3d(dtype=wp.float32), centre: wp.vec3,
                      write_points: int, row0: int, distance: wp.array2d(dtype=wp.float32),
                      rgb: wp.array3d(dtype=wp.uint8), points: wp.array2d(dtype=wp.vec3)):
    """``inpaint_parallax_planned`` and ``blend_colour_table`` in one pass: each pixel's distance (stored in
    ``distance``) and, from it, its colour and point (where write_points), as the two kernels in turn give
    them."""
    y, x = wp.tid()
    y = y + row0
    d = planned_distance(baselines, axes, max_steps, blend_ratio, coeffs, speed, mode, march, y, x)
    distance[y, x] = d
    finish_pixel(table_colours(table, inv_near, inv_far, d, images, mask, weights, y, x), d, centre, y, x, rgb,
                 points, write_points)


@wp.kernel(enable_backward=False)
def camera_samples(table: wp.array4d(dtype=wp.vec2), inv_near: float, inv_far: float,
                   distance: wp.array2d(dtype=wp.float32), images: Any,
                   mask: wp.array3d(dtype=wp.uint8), weights: wp.array3d(dtype=wp.float32),
                   colour: wp.array3d(dtype=wp.vec3), pixel: wp.array3d(dtype=wp.vec2)):
    """Each camera's own colour and pixel at every panorama point it sees (pixel -1e9 where it does not):
    the overlaps from which per-camera gains and vignetting are estimated."""
    cam, y, x = wp.tid()
    pixel[cam, y, x] = wp.vec2(-1.0e9, -1.0e9)
    if weights[cam, y, x] <= 0.0 or distance[y, x] <= 0.0:
        return
    t = wp.clamp((1.0 / distance[y, x] - inv_near) / (inv_far - inv_near), 0.0, 1.0)
    uv, seen = _table_pixel(table, cam, y, x, t)
    if not seen:
        return
    if not in_image_mask(uv, mask, cam):
        return
    c, ok = bilinear(images, cam, uv)
    if ok:
        colour[cam, y, x] = c
        pixel[cam, y, x] = uv


@wp.kernel(enable_backward=False)
def clear_accumulator(acc: wp.array2d(dtype=wp.vec4)):
    y, x = wp.tid()
    acc[y, x] = wp.vec4(0.0)


@wp.func
def finish_pixel(a: wp.vec4, d: float, centre: wp.vec3, y: int, x: int, rgb: wp.array3d(dtype=wp.uint8),
                 points: wp.array2d(dtype=wp.vec3), write_points: int):
    """Pixel (x, y) of the 8-bit RGB panorama from its accumulated (weight x RGB, weight), and, where
    write_points, its 3-D point at distance d along the panorama ray (``panorama_point``)."""
    c = wp.vec3(0.0)
    if a[3] > 0.0:
        c = wp.vec3(a[0], a[1], a[2]) / a[3]
    for j in range(3):
        rgb[y, x, j] = wp.uint8(int(wp.clamp(c[j] + 0.5, 0.0, 255.0)))
    if write_points != 0:
        points[y, x] = panorama_point(d, centre, y, x, points.shape[1], points.shape[0])


@wp.func
def panorama_point(d: float, centre: wp.vec3, y: int, x: int, width: int, height: int):
    """The rig-frame point of panorama pixel (x, y) at distance d from the centre (the centre where d is 0)."""
    return centre + d * pixel_to_dir(float(x), float(y), width, height)


@wp.kernel(enable_backward=False)
def panorama_points(distance: wp.array2d(dtype=wp.float32), centre: wp.vec3, row0: int,
                    points: wp.array2d(dtype=wp.vec3)):
    """The panorama's 3-D points from its distances (``panorama_point``), for a frame whose blend did not write
    them: the points ``finish_pixel`` writes, to the bit. row0: the first row of the launch."""
    y, x = wp.tid()
    y = y + row0
    points[y, x] = panorama_point(distance[y, x], centre, y, x, points.shape[1], points.shape[0])


@wp.kernel(enable_backward=False)
def finish_panorama(acc: wp.array2d(dtype=wp.vec4), distance: wp.array2d(dtype=wp.float32), centre: wp.vec3,
                    write_points: int, row0: int, rgb: wp.array3d(dtype=wp.uint8),
                    points: wp.array2d(dtype=wp.vec3)):
    """Normalise the blended colours into an 8-bit RGB panorama; where write_points, 3-D points in the rig
    frame (NaN-free: invalid pixels get the centre and distance 0). row0: the first row of the launch."""
    y, x = wp.tid()
    y = y + row0
    finish_pixel(acc[y, x], distance[y, x], centre, y, x, rgb, points, write_points)
