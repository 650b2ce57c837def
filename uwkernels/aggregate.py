"""Edge-preserving pyramid cost aggregation (UWA360CAM eqs. 18-19, after Meuleman et al., CVPR 2021).

Down (eq. 19): every level halves the grid; a coarse cell is the normalised sum over the 3x3 fine cells
around (2x, 2y) with weight s(m, n) * w_mn, s = 1 (centre), 0.5 (edge), 0.25 (corner), and the bilateral
weight of eq. 18, w_mn = exp(-|I(2x, 2y) - I(2x+m, 2y+n)|^2 / (2 sigma_i^2)) (the paper prints the exponent
without its minus sign; the decaying form is the bilateral weight it names). The guidance image is
downsampled by the same filter, so every level has its own guidance.

Up: each fine cell gathers the 2x2 nearest coarse cells with bilinear weights times the guidance weight
exp(-|I_fine(p) - I_coarse(q)|^2 / (2 sigma_i^2)) ("minimal pixel support"), and mixes the result with its
own cost by the scale weight lambda = exp(-|I_fine(p) - I_up(p)|^2 / (2 sigma_s^2)):
C'(p) = (1 - lambda) * C(p) + lambda * U(p), so flat regions (where the pixel looks like its coarse
neighbourhood) take the coarse scales' aggregated cost and edges and fine texture keep their own evidence. The UWA360CAM text names the scale weight (sigma_s = 25) without its formula;
this is uw360's reading, documented here and in the README.

The kernels aggregate R references' volumes in one launch: the costs of reference r are elements
[r * E, (r + 1) * E) of an (R * E, h, w) volume (``coststore``: E = N candidates, or N / 4 packed words),
its guide is plane r of an (R, h, w) array (E = the elements / the guide planes), so that the small levels,
whose launches leave the device mostly idle, run once for all references. Each thread takes an element at a
time (four candidates of a packed volume in one load): every candidate's arithmetic is the same whatever
the element holds, so fixed16x4 gives fixed16's volumes bit for bit. The small levels, down and back up, can
run as one launch (``small_levels``: a block per element, a barrier between levels; SMALL_LEVEL_THREADS).
Each kernel is compiled once per addressing of a cell's elements, indexed or by offsets from one address
(``coststore.DIRECT_LOADS``): ``downsample_cost[direct]``, ``upsample_mix[direct]``, ``small_levels[direct]``.
"""

from typing import Any

import numpy as np
import warp as wp

from .bands import as_planes, cuda_block, launch_rows
from . import coststore
from .coststore import (element_address, element_bytes, load_element, load_element_at, offset_address, plane_bytes,
                        store_element, store_element_at)

SIGMA_I = 10.0  # edge preservation, 0-255 colours (REFERENCE.md section 4)
SIGMA_S = 25.0  # scale weight, 0-255 colours (REFERENCE.md section 4)
# On CUDA, levels of fewer cells than this run one thread per cell and element (group 1). On the
# H200 (profiling/bench_pyramid, 1024^2 x 32): pyramid and selection 0.56 ms with none, 0.46 ms from 64^2
# cells down (this), 0.47 ms from 128^2 down, 0.55 ms from 256^2 down, 0.90 ms at every level.
SLICE_PARALLEL_CELLS = 16384
# On CUDA, the larger levels' kernels take this many elements of a cell per thread (the largest divisor of a
# reference's elements up to it; 0: all of them, one thread per cell), so that a level has more threads,
# each with fewer loads in turn, at the price of the cell's weights computed once per group. On the H200
# (published frame, graph replay, profiling/results/2026-12-22-h200-planes): all (8 words) 1.365 ms, groups
# of 4 1.380, of 2 1.445, of 1 1.581: the weights cost more than the extra threads gain.
ELEMENT_GROUP = 0
# Register cap of ``downsample_cost`` and ``upsample_mix`` on CUDA (``__maxnreg__``; 0: the compiler's
# choice). Nsight Compute, published frame, H200: 69 to 72 and 48 registers, 37.5 % and 62.5 % occupancy; the
# frame capped at 64 (50 % for downsample_cost) 1.343 ms against 1.365 uncapped (same card).
PYRAMID_REGISTERS = 64
# Threads per element of ``small_levels`` on CUDA: the levels run one thread per cell and element (the small
# ones, below SLICE_PARALLEL_CELLS) in one launch, a block of this many threads per element taking them all
# in turn, down and up, with a block barrier between levels, in place of a launch per level and direction
# (each of those a few microseconds of one thread's dependent loads). 0: a launch per level, as on the
# CPU. Its volumes are the per-level kernels' (test_sweep, on the CPU and on an H200), but it is slower:
# one block per element is 16 blocks at the published setting (two references' eight packed words) for an
# H200's 132 SMs. Published frame, H200 (profiling/results/2026-12-23-h200): 1.338 ms with a launch per
# level, 1.357 at 1024 threads, 1.372 at 512, 1.413 at 256; full setting 1.886 against 1.900 at 1024.
SMALL_LEVEL_THREADS = 0
# Where ``small_levels`` runs (SMALL_LEVEL_THREADS > 0), the levels of fewer cells than this are its (0: those run
# by slice, below SLICE_PARALLEL_CELLS); the levels between run by slice in a launch each. A block of a thousand
# threads takes a 32 x 32 level in one step, where the 64 x 64 level took four.
SMALL_LEVEL_CELLS = 0
# 1: the downsamplings into the levels run by slice (below SLICE_PARALLEL_CELLS) address a cell's neighbours by
# offsets where they lie inside the grid, as the large levels do; 0: indexed and clamped, every cell alike. At a
# small level most warps hold both edge and inner cells, and a warp with both runs both paths in turn. The same
# volumes either way.
SMALL_DOWN_BY_OFFSETS = 0


@wp.func
def _colour_weight(a: wp.vec3, b: wp.vec3, inv_two_sigma2: float):
    d = a - b
    return wp.exp(-wp.dot(d, d) * inv_two_sigma2)


@wp.func
def _spatial(m: int, n: int):
    k = wp.abs(m) + wp.abs(n)
    if k == 0:
        return 1.0
    if k == 1:
        return 0.5
    return 0.25


@wp.func
def _neighbour(cy: int, cx: int, n9: int, h: int, w: int):
    """Neighbour n9 (row-major over the 3x3 stencil) of cell (cy, cx), clamped into an h x w grid, and
    whether it lies inside unclamped."""
    yy = cy + n9 / 3 - 1
    xx = cx + n9 % 3 - 1
    inside = yy >= 0 and yy < h and xx >= 0 and xx < w
    return wp.clamp(yy, 0, h - 1), wp.clamp(xx, 0, w - 1), inside


@wp.func
def _down_weights(guide: wp.array3d(dtype=wp.vec3), r: int, cy: int, cx: int, inv_two_sigma2: float):
    """eq. 19's nine weights around fine cell (cy, cx) of reference r (0 outside the grid) and 1 / their
    sum. Every neighbour's colour is loaded, clamped into the grid, and an outside weight zeroed after: no
    load waits behind a branch, so the nine are in flight at once (the sums are those of adding the inside
    weights alone)."""
    hf = guide.shape[1]
    wf = guide.shape[2]
    centre = guide[r, cy, cx]
    wgt = wp.vector(dtype=wp.float32, length=9)
    tau = float(0.0)
    for n9 in range(9):
        yy, xx, inside = _neighbour(cy, cx, n9, hf, wf)
        wv = _spatial(n9 % 3 - 1, n9 / 3 - 1) * _colour_weight(centre, guide[r, yy, xx], inv_two_sigma2)
        wv = wp.where(inside, wv, 0.0)
        wgt[n9] = wv
        tau = tau + wv
    return wgt, 1.0 / tau


@wp.func
def _down_element(fine: wp.array3d(dtype=Any), k: int, cy: int, cx: int,
                  wgt: wp.types.vector(length=9, dtype=wp.float32), inv_tau: float):
    """eq. 19 on element k's candidates around fine cell (cy, cx): the nine neighbours loaded clamped into
    the grid, an outside one's zero weight adding nothing (finite costs)."""
    acc = wp.vec4(0.0)
    for n9 in range(9):
        yy, xx, inside = _neighbour(cy, cx, n9, fine.shape[1], fine.shape[2])
        acc = acc + wgt[n9] * load_element(fine, k, yy, xx)
    return acc * inv_tau


@wp.func
def _down_element_at(fine: wp.array3d(dtype=Any), centre: wp.uint64, row: wp.int64,
                     wgt: wp.types.vector(length=9, dtype=wp.float32), inv_tau: float):
    """``_down_element`` around the element at byte address ``centre``, all nine neighbours inside the grid
    (``row``: the bytes of a row)."""
    step = wp.int64(element_bytes(fine))
    acc = wp.vec4(0.0)
    for n9 in range(9):
        offset = wp.int64(n9 / 3 - 1) * row + wp.int64(n9 % 3 - 1) * step
        acc = acc + wgt[n9] * load_element_at(fine, offset_address(centre, offset))
    return acc * inv_tau


@wp.func
def _down_guide(guide: wp.array3d(dtype=wp.vec3), r: int, cy: int, cx: int,
                wgt: wp.types.vector(length=9, dtype=wp.float32), inv_tau: float):
    """The guidance image downsampled by the filter of its own weights (eq. 19 applied to the colours;
    neighbours loaded clamped, as ``_down_element``)."""
    acc = wp.vec3(0.0)
    for n9 in range(9):
        yy, xx, inside = _neighbour(cy, cx, n9, guide.shape[1], guide.shape[2])
        acc = acc + wgt[n9] * guide[r, yy, xx]
    return acc * inv_tau


@wp.func
def _down_cell(fine: wp.array3d(dtype=Any), guide: wp.array3d(dtype=wp.vec3), plane: int, k0: int, group: int,
               y: int, x: int, inv_two_sigma2: float, direct: int, coarse: wp.array3d(dtype=Any),
               coarse_guide: wp.array3d(dtype=wp.vec3), guide_plane: int):
    """eq. 19 at coarse cell (y, x) on elements k0 .. k0 + group - 1, with the weights of guide plane
    ``plane``; the downsampled guide into plane ``guide_plane`` of ``coarse_guide`` (none where negative).
    direct: address the elements by offsets (``coststore.DIRECT_LOADS``) where the neighbourhood is inside
    the grid. Either way the nine neighbours are added without testing their weights (a weight is zero
    only outside the grid or where exp underflows, and 0 * c adds nothing to a sum of finite costs)."""
    cy = wp.min(2 * y, fine.shape[1] - 1)
    cx = wp.min(2 * x, fine.shape[2] - 1)
    wgt, inv_tau = _down_weights(guide, plane, cy, cx, inv_two_sigma2)
    if guide_plane >= 0:
        coarse_guide[guide_plane, y, x] = _down_guide(guide, plane, cy, cx, wgt, inv_tau)
    if direct != 0 and cy >= 1 and cx >= 1 and cy + 1 < fine.shape[1] and cx + 1 < fine.shape[2]:
        row = wp.int64(fine.shape[2] * element_bytes(fine))
        plane_in = wp.uint64(fine.shape[1]) * wp.uint64(row)
        plane_out = wp.uint64(coarse.shape[1] * coarse.shape[2] * element_bytes(coarse))
        src = element_address(fine, k0, cy, cx)
        dst = element_address(coarse, k0, y, x)
        # Two elements at a time: both elements' eighteen loads are issued before either store (a store may
        # alias the next loads, so the compiler would not move those above it).
        k = int(0)
        while k + 1 < group:
            a = _down_element_at(fine, src + wp.uint64(k) * plane_in, row, wgt, inv_tau)
            b = _down_element_at(fine, src + wp.uint64(k + 1) * plane_in, row, wgt, inv_tau)
            store_element_at(coarse, dst + wp.uint64(k) * plane_out, a)
            store_element_at(coarse, dst + wp.uint64(k + 1) * plane_out, b)
            k = k + 2
        if k < group:
            store_element_at(coarse, dst + wp.uint64(k) * plane_out,
                             _down_element_at(fine, src + wp.uint64(k) * plane_in, row, wgt, inv_tau))
    else:
        for k in range(k0, k0 + group):
            store_element(coarse, k, y, x, _down_element(fine, k, cy, cx, wgt, inv_tau))


@wp.func
def upsample_stencil(fine_guide: wp.array3d(dtype=wp.vec3), coarse_guide: wp.array3d(dtype=wp.vec3), r: int, y: int,
                     x: int, inv_two_sigma_i2: float, inv_two_sigma_s2: float):
    """The guided upsampling of fine cell (x, y) of reference r: the 2x2 coarse cells (y0, x0, y1, x1),
    their normalised weights (bilinear x guidance; all zero when no coarse cell resembles the pixel) and
    the scale weight."""
    hc = coarse_guide.shape[1]
    wc = coarse_guide.shape[2]
    # Fine cell centre in coarse coordinates (coarse cell j covers fine 2j).
    fy = float(y) * 0.5
    fx = float(x) * 0.5
    y0 = wp.min(int(fy), hc - 1)
    x0 = wp.min(int(fx), wc - 1)
    y1 = wp.min(y0 + 1, hc - 1)
    x1 = wp.min(x0 + 1, wc - 1)
    ay = fy - float(y0)
    ax = fx - float(x0)
    g = fine_guide[r, y, x]
    c00 = coarse_guide[r, y0, x0]
    c01 = coarse_guide[r, y0, x1]
    c10 = coarse_guide[r, y1, x0]
    c11 = coarse_guide[r, y1, x1]
    b00 = (1.0 - ay) * (1.0 - ax)
    b01 = (1.0 - ay) * ax
    b10 = ay * (1.0 - ax)
    b11 = ay * ax
    w = wp.vec4(b00 * _colour_weight(g, c00, inv_two_sigma_i2), b01 * _colour_weight(g, c01, inv_two_sigma_i2),
                b10 * _colour_weight(g, c10, inv_two_sigma_i2), b11 * _colour_weight(g, c11, inv_two_sigma_i2))
    tau = w[0] + w[1] + w[2] + w[3]
    gup = b00 * c00 + b01 * c01 + b10 * c10 + b11 * c11
    lam = _colour_weight(g, gup, inv_two_sigma_s2)
    if tau > 1.0e-12:
        w = w / tau
    else:
        w = wp.vec4(0.0)
    return wp.vec4i(y0, x0, y1, x1), w, lam, tau > 1.0e-12


@wp.func
def mix_with_coarse(f: wp.vec4, coarse: wp.array3d(dtype=Any), k: int, cells: wp.vec4i, w: wp.vec4, lam: float,
                    use_up: bool):
    """C'(p) = (1 - lambda) C(p) + lambda U(p) for the candidates of element k, C(p) = f (see the module
    docstring); U(p) = C(p) where no coarse cell resembles the pixel (``use_up`` false). The four coarse
    elements are loaded either way (the stencil's cells are inside the grid), so that no branch stands
    between their loads and the fine element's."""
    up = (w[0] * load_element(coarse, k, cells[0], cells[1]) + w[1] * load_element(coarse, k, cells[0], cells[3])
          + w[2] * load_element(coarse, k, cells[2], cells[1]) + w[3] * load_element(coarse, k, cells[2], cells[3]))
    return (1.0 - lam) * f + lam * wp.where(use_up, up, f)


@wp.func
def mixed_cost(fine: wp.array3d(dtype=Any), coarse: wp.array3d(dtype=Any), k: int, y: int, x: int, cells: wp.vec4i,
               w: wp.vec4, lam: float, use_up: bool):
    """``mix_with_coarse`` of the fine costs of element k at (y, x)."""
    return mix_with_coarse(load_element(fine, k, y, x), coarse, k, cells, w, lam, use_up)


@wp.func
def stencil_offsets(coarse: wp.array3d(dtype=Any), cells: wp.vec4i):
    """The byte offsets, in a contiguous volume, of the stencil's second column and second row (cells
    (y0, x1) and (y1, x0)) from its first cell (y0, x0): zero where the stencil is clamped at the edge."""
    b = element_bytes(coarse)
    return wp.int64((cells[3] - cells[1]) * b), wp.int64((cells[2] - cells[0]) * coarse.shape[2] * b)


@wp.func
def mix_with_coarse_at(f: wp.vec4, coarse: wp.array3d(dtype=Any), first: wp.uint64, dx: wp.int64, dy: wp.int64,
                       w: wp.vec4, lam: float, use_up: bool):
    """``mix_with_coarse`` with the stencil's four elements at byte addresses first, first + dx, first + dy,
    first + dy + dx (``stencil_offsets``): the same arithmetic."""
    up = (w[0] * load_element_at(coarse, first) + w[1] * load_element_at(coarse, offset_address(first, dx))
          + w[2] * load_element_at(coarse, offset_address(first, dy))
          + w[3] * load_element_at(coarse, offset_address(first, dy + dx)))
    return (1.0 - lam) * f + lam * wp.where(use_up, up, f)


@wp.func
def _up_cell(fine: wp.array3d(dtype=Any), fine_guide: wp.array3d(dtype=wp.vec3), coarse: wp.array3d(dtype=Any),
             coarse_guide: wp.array3d(dtype=wp.vec3), plane: int, k0: int, group: int, y: int, x: int,
             inv_two_sigma_i2: float, inv_two_sigma_s2: float, direct: int, out: wp.array3d(dtype=Any)):
    """The guided upsampling and mix at fine cell (y, x) on elements k0 .. k0 + group - 1, with the weights
    of guide plane ``plane``. direct: address the elements by offsets (``coststore.DIRECT_LOADS``)."""
    cells, w, lam, use_up = upsample_stencil(fine_guide, coarse_guide, plane, y, x, inv_two_sigma_i2, inv_two_sigma_s2)
    if direct != 0:
        src = element_address(fine, k0, y, x)
        first = element_address(coarse, k0, cells[0], cells[1])
        dst = element_address(out, k0, y, x)
        dx, dy = stencil_offsets(coarse, cells)
        pf = plane_bytes(fine)
        pc = plane_bytes(coarse)
        po = plane_bytes(out)
        k = int(0)
        while k + 1 < group:  # two elements' loads before either store, as ``_down_cell``
            a = mix_with_coarse_at(load_element_at(fine, src + wp.uint64(k) * pf), coarse, first + wp.uint64(k) * pc,
                                   dx, dy, w, lam, use_up)
            b = mix_with_coarse_at(load_element_at(fine, src + wp.uint64(k + 1) * pf), coarse,
                                   first + wp.uint64(k + 1) * pc, dx, dy, w, lam, use_up)
            store_element_at(out, dst + wp.uint64(k) * po, a)
            store_element_at(out, dst + wp.uint64(k + 1) * po, b)
            k = k + 2
        if k < group:
            store_element_at(out, dst + wp.uint64(k) * po,
                             mix_with_coarse_at(load_element_at(fine, src + wp.uint64(k) * pf), coarse,
                                                first + wp.uint64(k) * pc, dx, dy, w, lam, use_up))
    else:
        for k in range(k0, k0 + group):
            store_element(out, k, y, x, mixed_cost(fine, coarse, k, y, x, cells, w, lam, use_up))


@wp.func_native("""
#if defined(__CUDA_ARCH__)
__syncthreads();
#endif
""")
def _block_barrier(): ...


@wp.func
def _level(base: wp.uint64, geom: wp.vec4i, elements: int, like: wp.array3d(dtype=Any)):
    """A small level's (elements, h, w) volume in its buffer (``Pyramid``: geom = (h, w, byte offset of the
    volumes, byte offset of the guides)), of ``like``'s storage."""
    return wp.array(ptr=base + wp.uint64(geom[2]), shape=(elements, geom[0], geom[1]), dtype=like.dtype)


@wp.func
def _guide_level(base: wp.uint64, geom: wp.vec4i, elements: int):
    """A small level's guides, one plane per element, in their buffer."""
    return wp.array(ptr=base + wp.uint64(geom[3]), shape=(elements, geom[0], geom[1]), dtype=wp.vec3)


@wp.func
def _down_cells(fine: wp.array3d(dtype=Any), guide: wp.array3d(dtype=wp.vec3), plane: int, k: int, t: int,
                threads: int, inv_two_sigma2: float, direct: int, coarse: wp.array3d(dtype=Any),
                coarse_guide: wp.array3d(dtype=wp.vec3)):
    """Thread t of ``threads``' share of a level's downsampling for element k (cells t, t + threads, ...)."""
    w = coarse.shape[2]
    for c in range(t, coarse.shape[1] * w, threads):
        _down_cell(fine, guide, plane, k, 1, c / w, c % w, inv_two_sigma2, direct, coarse, coarse_guide, k)


@wp.func
def _up_cells(fine: wp.array3d(dtype=Any), fine_guide: wp.array3d(dtype=wp.vec3), coarse: wp.array3d(dtype=Any),
              coarse_guide: wp.array3d(dtype=wp.vec3), k: int, t: int, threads: int, inv_two_sigma_i2: float,
              inv_two_sigma_s2: float, direct: int, out: wp.array3d(dtype=Any)):
    """Thread t of ``threads``' share of a level's upsampling and mix for element k."""
    w = fine.shape[2]
    for c in range(t, fine.shape[1] * w, threads):
        _up_cell(fine, fine_guide, coarse, coarse_guide, k, k, 1, c / w, c % w, inv_two_sigma_i2, inv_two_sigma_s2,
                 direct, out)


def _kernels(direct: int):
    """The pyramid's kernels with each cell's elements addressed by offsets from one address (direct 1:
    ``coststore.DIRECT_LOADS``, contiguous volumes only) or indexed (0), the choice compiled in."""

    @wp.kernel(enable_backward=False, name="downsample_cost", module="unique",
               cuda_max_registers=PYRAMID_REGISTERS or None)
    def downsample_cost(fine: wp.array3d(dtype=Any), guide: wp.array3d(dtype=wp.vec3), inv_two_sigma2: float,
                        group: int, row0: int, coarse: wp.array3d(dtype=Any),
                        coarse_guide: wp.array3d(dtype=wp.vec3)):
        """eq. 19 on every cost slice: (R * E, h, w) -> (R * E, ceil(h/2), ceil(w/2)), and on the guidance
        images (R, h, w) (the next level's guides, with the same weights). One thread per coarse cell and
        ``group`` consecutive elements of a reference (``group`` divides E), launched (R * E / group,
        ceil(h/2), ceil(w/2)), computes the nine weights once and applies them to its elements in turn; the
        thread of a reference's first group also to the guide. group = E: one thread per reference and cell.
        Cost arrays in any ``coststore`` storage, the same number of candidates an element (accumulation in
        float32 either way). row0: the first row of the launch (``bands.launch_rows``, rows on axis
        1)."""
        g, y, x = wp.tid()
        y = y + row0
        e = fine.shape[0] / guide.shape[0]
        k0 = g * group
        r = k0 / e
        guide_plane = int(-1)
        if k0 == r * e:
            guide_plane = r
        _down_cell(fine, guide, r, k0, group, y, x, inv_two_sigma2, wp.static(direct), coarse, coarse_guide,
                   guide_plane)

    @wp.kernel(enable_backward=False, name="upsample_mix", module="unique",
               cuda_max_registers=PYRAMID_REGISTERS or None)
    def upsample_mix(fine: wp.array3d(dtype=Any), fine_guide: wp.array3d(dtype=wp.vec3),
                     coarse: wp.array3d(dtype=Any), coarse_guide: wp.array3d(dtype=wp.vec3),
                     inv_two_sigma_i2: float, inv_two_sigma_s2: float, group: int, row0: int,
                     out: wp.array3d(dtype=Any)):
        """Guided upsampling of the aggregated coarse cost and the scale-weighted mix with the fine cost.
        One thread per fine cell and ``group`` consecutive elements of a reference (launched
        (R * E / group, h, w), as ``downsample_cost``): the four guidance weights and the scale weight once,
        then its elements in turn. row0: the first row of the launch (rows on axis 1)."""
        g, y, x = wp.tid()
        y = y + row0
        e = fine.shape[0] / fine_guide.shape[0]
        k0 = g * group
        _up_cell(fine, fine_guide, coarse, coarse_guide, k0 / e, k0, group, y, x, inv_two_sigma_i2,
                 inv_two_sigma_s2, wp.static(direct), out)

    @wp.kernel(enable_backward=False, name="small_levels", module="unique",
               cuda_max_registers=PYRAMID_REGISTERS or None)
    def small_levels(top: wp.array3d(dtype=Any), top_guide: wp.array3d(dtype=wp.vec3), inv_two_sigma_i2: float,
                     inv_two_sigma_s2: float, geom: wp.array(dtype=wp.vec4i), threads: int,
                     first: wp.array3d(dtype=Any), costs: wp.uint64, guides: wp.uint64, mixed: wp.uint64):
        """The small levels of the pyramid in one launch: eq. 19 from ``top`` (the level above them, (R * E,
        h, w) volumes and (R, h, w) guides) down through every small level, then the guided upsampling and mix
        back up to the first small level, whose mixed volume the next upsampling reads. One block of
        ``threads`` threads per element (launched R * E * threads, block size ``threads``; on the CPU, 1), its
        threads taking a level's cells in turn, a block barrier between levels. Each element's block keeps
        its own copy of the guides (plane k of a level's (R * E, h, w) guides: the same values in every
        element of a reference), so that no block waits for another; ``Pyramid`` sees plane r * E as reference
        r's guide. The levels' volumes, mixed volumes and guides lie in three buffers at the byte offsets of
        ``geom`` (h, w, volume offset, guide offset), the mixed volumes laid out as the volumes, in the storage
        of ``first`` (the first small level's volume: the coarse levels' storage, which ``top``'s may differ
        from); the same per-cell arithmetic as ``downsample_cost`` and ``upsample_mix``."""
        i = wp.tid()
        k = i / threads
        t = i - k * threads
        n = top.shape[0]
        r = k / (n / top_guide.shape[0])
        levels = geom.shape[0]
        _down_cells(top, top_guide, r, k, t, threads, inv_two_sigma_i2, wp.static(direct),
                    _level(costs, geom[0], n, first), _guide_level(guides, geom[0], n))
        for j in range(1, levels):
            _block_barrier()
            _down_cells(_level(costs, geom[j - 1], n, first), _guide_level(guides, geom[j - 1], n), k, k, t,
                        threads, inv_two_sigma_i2, wp.static(direct), _level(costs, geom[j], n, first),
                        _guide_level(guides, geom[j], n))
        for j in range(levels - 2, -1, -1):
            _block_barrier()
            coarse = wp.where(j == levels - 2, costs, mixed)  # the last level's volume, else the mix above
            _up_cells(_level(costs, geom[j], n, first), _guide_level(guides, geom[j], n),
                      _level(coarse, geom[j + 1], n, first), _guide_level(guides, geom[j + 1], n), k, t, threads,
                      inv_two_sigma_i2, inv_two_sigma_s2, wp.static(direct), _level(mixed, geom[j], n, first))

    return downsample_cost, upsample_mix, small_levels


# Each kernel compiled for one addressing, indexed [0] or by offsets [1] (``coststore.DIRECT_LOADS``), each
# in its own module: with the choice a kernel argument, both paths were in one kernel and its registers
# were the larger path's (sm_90: the fused selection 72 against 56; H200: 0.155 against 0.115 ms).
downsample_cost, upsample_mix, small_levels = zip(*(_kernels(direct) for direct in (0, 1)))


class Pyramid:
    """Preallocated levels for the N-candidate cost volumes of ``references`` references over M x M cells;
    ``run`` launches the fixed kernel sequence for all of them at once.

    The volumes are stacked as one volume of references * N candidates (``coststore``: (references * N, M, M)
    elements, or a quarter of that in fixed16x4's words), their guides as (references, M, M) (one
    reference: its volume and (M, M) guide as they are). Levels halve down to ``min_size`` (a few
    pixels, as published). Constructor allocates only; no compute. ``run(cost, guide)`` returns the
    aggregated volumes, stacked (an internal buffer); ``run_to_level1`` stops before the last
    (full-resolution) upsampling, for callers that fuse it with what consumes the volume
    (``uwkernels.depth.aggregate_and_select``: no full-resolution aggregated volume is ever written).
    ``dtype`` is the storage of the coarse levels and of ``run``'s aggregated volume (a ``coststore`` dtype;
    the input volume may have another that holds as many candidates an element,
    ``coststore.level_precision``); ``row_bands`` CPU threads run the cost kernels (``bands.launch_rows``;
    one launch on CUDA). Levels of fewer than ``slice_cells`` cells launch one thread per cell and element
    (default: SLICE_PARALLEL_CELLS on CUDA, none on the CPU, whose one thread per band gains nothing from
    it), the others one thread per cell and ``element_group`` elements (default: ELEMENT_GROUP on CUDA, all
    of a reference's on the CPU; the largest divisor of a reference's elements up to it, 0 all). The levels
    run by slice, or of them those of fewer than ``small_cells`` cells (default SMALL_LEVEL_CELLS; 0: all), are
    one launch of ``small_levels`` with blocks of ``small_threads`` threads per element (default:
    SMALL_LEVEL_THREADS on CUDA; on the CPU 0, a launch per level, or 1); ``first_small`` is the first of them
    (``levels`` where none). ``direct_loads`` (default ``coststore.DIRECT_LOADS``) has the cost kernels
    address a cell's neighbourhood by offsets (the caller's volume only where it is contiguous). The
    volumes are the same whichever way.
    """

    def __init__(self, n: int, height: int, width: int, device, sigma_i: float = SIGMA_I, sigma_s: float = SIGMA_S,
                 min_size: int = 4, dtype=wp.float32, row_bands: int = 1, slice_cells: int | None = None,
                 references: int = 1, element_group: int | None = None, small_threads: int | None = None,
                 direct_loads: int | None = None, small_cells: int | None = None):
        if references < 1:
            raise ValueError(f"a pyramid aggregates at least one reference, got {references}")
        self.device = device
        self.row_bands = row_bands
        cuda = wp.get_device(device).is_cuda
        if slice_cells is None:
            slice_cells = SLICE_PARALLEL_CELLS if cuda else 0
        self.slice_cells = int(slice_cells)
        if element_group is None:
            element_group = ELEMENT_GROUP if cuda else 0
        self.inv_i = 1.0 / (2.0 * sigma_i * sigma_i)
        self.inv_s = 1.0 / (2.0 * sigma_s * sigma_s)
        self.shapes = [(height, width)]
        while min(self.shapes[-1]) > min_size:
            h, w = self.shapes[-1]
            self.shapes.append(((h + 1) // 2, (w + 1) // 2))
        self.n = n
        self.references = references
        self.dtype = dtype
        slices = references * n
        coststore.elements(slices, dtype)  # raises where a packed storage cannot hold n candidates
        per_reference = coststore.elements(n, dtype)
        cap = per_reference if element_group <= 0 else min(int(element_group), per_reference)
        self.group = max(d for d in range(1, cap + 1) if per_reference % d == 0)
        # The levels of ``small_levels`` (the levels run by slice, or those of fewer than ``small_cells`` cells
        # where fewer), from ``first_small`` on, lie in three buffers.
        if small_threads is None:
            small_threads = SMALL_LEVEL_THREADS if cuda else 0
        if small_cells is None:
            small_cells = SMALL_LEVEL_CELLS
        fused_cells = self.slice_cells
        if int(small_threads) > 0 and small_cells:
            fused_cells = min(fused_cells, int(small_cells))
        self.first_small = next((l for l in range(1, len(self.shapes)) if self.cells(l) < fused_cells),
                                len(self.shapes))
        self.small_threads = int(small_threads) if self.first_small < len(self.shapes) else 0
        self.direct = coststore.addressing(direct_loads)
        if not cuda and self.small_threads > 1:
            raise ValueError(f"on the CPU the small levels' kernel runs one thread per element (its threads do not "
                             f"wait for each other): small_threads must be 0 or 1, got {small_threads}")
        self.guides = [None] + [wp.empty((references,) + s, dtype=wp.vec3, device=device)
                                for s in self.shapes[1:self.first_small]]
        self.costs = [None] + [coststore.empty(slices, *s, dtype, device) for s in self.shapes[1:self.first_small]]
        # Level 0's mixed volume only exists for ``run`` (allocated on first use).
        # none of the last level (its volume is the coarsest the upsampling starts from)
        self.mixed = [None] + [coststore.empty(slices, *s, dtype, device)
                               for s in self.shapes[1:min(self.first_small, len(self.shapes) - 1)]]
        self._small_buffers(coststore.elements(slices, dtype), per_reference)

    def _small_buffers(self, elements: int, per_reference: int) -> None:
        """The small levels' volumes and mixed volumes (the last level has none), each level's (elements, h,
        w) at an offset of one buffer per kind, and their guides, each level's one plane per element
        (``small_levels``); ``guides[l]`` is the view of planes r * per_reference (reference r's, which the
        per-level kernels write)."""
        small = self.shapes[self.first_small:]
        if not small:
            self.small_geometry = None
            return
        item = wp.types.type_size_in_bytes(self.dtype)
        guide_item = wp.types.type_size_in_bytes(wp.vec3)
        cells = np.cumsum([0] + [h * w for h, w in small])
        if cells[-1] * elements * max(item, guide_item) >= 2 ** 31:
            raise ValueError(f"the pyramid's small levels ({int(cells[-1])} cells of {elements} elements) exceed "
                             f"2 GiB: lower slice_cells")
        dev = self.device
        self._small_costs = wp.empty(int(cells[-1]) * elements, dtype=self.dtype, device=dev)
        self._small_mixed = wp.empty(int(cells[-1]) * elements, dtype=self.dtype, device=dev)
        self._small_guides = wp.empty(int(cells[-1]) * elements, dtype=wp.vec3, device=dev)
        geometry = []
        for level, ((h, w), first) in enumerate(zip(small, cells[:-1]), self.first_small):
            offset, guide_offset = int(first) * elements * item, int(first) * elements * guide_item
            geometry.append((h, w, offset, guide_offset))
            volume = dict(shape=(elements, h, w), dtype=self.dtype, device=dev)
            self.costs.append(wp.array(ptr=self._small_costs.ptr + offset, **volume))
            if level < len(self.shapes) - 1:
                self.mixed.append(wp.array(ptr=self._small_mixed.ptr + offset, **volume))
            self.guides.append(wp.array(ptr=self._small_guides.ptr + guide_offset, shape=(self.references, h, w),
                                        strides=(per_reference * h * w * guide_item, w * guide_item, guide_item),
                                        dtype=wp.vec3, device=dev))
        self.small_geometry = wp.array(np.array(geometry, dtype=np.int32), dtype=wp.vec4i, device=dev)

    @property
    def levels(self) -> int:
        return len(self.shapes)

    def check_inputs(self, cost: wp.array, guide: wp.array) -> wp.array:
        """The guide as (references, M, M) planes; raises ValueError where the inputs do not fit the
        pyramid."""
        guide = as_planes(guide)
        h, w = self.shapes[0]
        per = coststore.element_slices_of(self.dtype)
        if coststore.element_slices_of(cost.dtype) != per:
            raise ValueError(f"the pyramid's levels hold {per} candidate(s) an element, the costs "
                             f"{coststore.element_slices_of(cost.dtype)} ({cost.dtype.__name__}): both must be "
                             f"packed or neither")
        want = (self.references * self.n // per, h, w)
        if tuple(cost.shape) != want or tuple(guide.shape) != (self.references, h, w):
            raise ValueError(f"the pyramid aggregates {self.references} reference(s) of {self.n} slices of {h}x{w}: "
                             f"costs {want} and guides {(self.references, h, w)}, "
                             f"got {tuple(cost.shape)} and {tuple(guide.shape)}")
        return guide

    def run_to_level1(self, cost: wp.array, guide: wp.array) -> wp.array:
        """All downsampling, and the upsampling down to level 1; returns level 1's aggregated volumes
        (the guides of every level are in ``guides``, level 0's as planes). Needs at least two levels."""
        self.guides[0] = self.check_inputs(cost, guide)
        self.costs[0] = cost
        fused = self.small_threads > 0
        last = len(self.shapes) - 1
        for l in range(1, self.first_small if fused else last + 1):
            inputs = [self.costs[l - 1], self.guides[l - 1], self.inv_i]
            outputs = [self.costs[l], self.guides[l]]
            group = self._group(l)
            direct = self.direct_for(l - 1) if SMALL_DOWN_BY_OFFSETS or not self._per_slice(l) else 0
            launch_rows(downsample_cost[direct], self._grouped(l, group), inputs + [group], outputs,
                        self.device, self.row_bands, row_axis=1)
        upper = self.costs[-1]
        top = last - 1
        if fused:
            top = self.first_small - 1
            f = self.first_small
            elements = self.costs[0].shape[0]
            wp.launch(small_levels[self.direct_for(f - 1)], dim=elements * self.small_threads, device=self.device,
                      **cuda_block(self.device, self.small_threads),
                      inputs=[self.costs[f - 1], self.guides[f - 1], self.inv_i, self.inv_s,
                              self.small_geometry, self.small_threads, self.costs[f],
                              wp.uint64(self._small_costs.ptr), wp.uint64(self._small_guides.ptr),
                              wp.uint64(self._small_mixed.ptr)])
            if f < last:
                upper = self.mixed[f]
        for l in range(top, 0, -1):
            inputs = [self.costs[l], self.guides[l], upper, self.guides[l + 1], self.inv_i, self.inv_s]
            group = self._group(l)
            launch_rows(upsample_mix[self.direct], self._grouped(l, group), inputs + [group], [self.mixed[l]],
                        self.device, self.row_bands, row_axis=1)
            upper = self.mixed[l]
        return upper

    def direct_for(self, level: int) -> int:
        """The addressing (the index into ``downsample_cost`` and the other kernels' pairs) of the kernels
        that read level ``level``'s volume: the pyramid's own levels are contiguous; level 0 is the caller's,
        addressed by offsets only where it is contiguous."""
        return self.direct if level > 0 else coststore.addressing(self.direct, self.costs[0])

    def _group(self, level: int) -> int:
        """The elements a thread of the level's kernels takes: one at the levels run by slice, else
        ``group``."""
        return 1 if self._per_slice(level) else self.group

    def _grouped(self, level: int, group: int) -> tuple:
        """The launch of a level's kernels at ``group`` elements a thread: (R * E / group, h, w)."""
        return (self.references * coststore.elements(self.n, self.dtype) // group, *self.shapes[level])

    def cells(self, level: int) -> int:
        h, w = self.shapes[level]
        return h * w

    def _per_slice(self, level: int) -> bool:
        return self.cells(level) < self.slice_cells

    def run(self, cost: wp.array, guide: wp.array) -> wp.array:
        if len(self.shapes) == 1:
            self.check_inputs(cost, guide)
            return cost
        upper = self.run_to_level1(cost, guide)
        if self.mixed[0] is None:
            self.mixed[0] = wp.empty(cost.shape, dtype=self.dtype, device=self.device)  # as many elements
        launch_rows(upsample_mix[self.direct_for(0)], self._grouped(0, self.group),
                    [cost, self.guides[0], upper, self.guides[1], self.inv_i, self.inv_s, self.group],
                    [self.mixed[0]], self.device, self.row_bands, row_axis=1)
        return self.mixed[0]
