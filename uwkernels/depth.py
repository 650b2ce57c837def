"""Winner-takes-all over the candidates with parabolic sub-candidate refinement (UWA360CAM IV.C).

``winner_takes_all`` reads an aggregated cost volume; ``upsample_winner_takes_all`` is the same selection
fused with the pyramid's last (full-resolution) guided upsampling, so that the aggregated full-resolution
volume is never written and read back (``aggregate_and_select`` launches the pair).

A cell whose raw (unaggregated) cost is INVALID_COST at every candidate was seen by no camera: its distance
is 0 (unknown, for the inpainting), whatever the aggregation mixed into it from seen neighbours. The
aggregated cost alone cannot tell: near seen cells it falls below INVALID_COST by an amount that depends on
the guide and on rounding, so that the same cell came out unknown on one device and measured on another.
"""

from typing import Any

import warp as wp

from .aggregate import Pyramid, mix_with_coarse, mix_with_coarse_at, stencil_offsets, upsample_stencil
from .bands import as_planes, launch_rows
from .coststore import PACK, element_address, element_slices, load_cost, load_element, load_element_at, plane_bytes
from .equirect import reference_vertex, reference_vertices
from .sweep import INVALID_COST


# Register cap of ``upsample_winner_takes_all`` on CUDA (``__maxnreg__``; 0: the compiler's choice; Nsight
# Compute, published frame, H200: 56 registers, 50 % occupancy). Capped at 48 (62.5 %) the frame took the
# same 1.365 ms (profiling/results/2026-12-22-h200-planes).
SELECT_REGISTERS = 0


@wp.func
def parabola_offset(c_minus: float, c0: float, c_plus: float):
    """Vertex of the parabola through (-1, c_minus), (0, c0), (1, c_plus), clamped to [-0.5, 0.5]."""
    den = c_minus - 2.0 * c0 + c_plus
    if den <= 0.0:
        return 0.0
    return wp.clamp(0.5 * (c_minus - c_plus) / den, -0.5, 0.5)


@wp.func
def seen_cost(raw_cost: float):
    """Whether a camera saw the candidate of this raw (unaggregated) cost: it is not INVALID_COST (which every
    storage holds exactly)."""
    return raw_cost != INVALID_COST


@wp.func
def seen_at(raw: wp.array3d(dtype=Any), i: int, y: int, x: int):
    """``seen_cost`` of candidate i of cell (y, x)."""
    return seen_cost(load_cost(raw, i, y, x))


@wp.func
def winner_distance(seen: bool, best: int, cbest: float, c_minus: float, c_plus: float, n: int, inv_near: float,
                    inv_far: float):
    """Distance of the winning candidate refined by the parabola through its neighbours; 0 when no camera
    saw the cell (``seen`` false) or even the winner costs INVALID_COST or more. Candidates are uniform in
    inverse distance, so the sub-candidate offset is linear there:
    1/d = inv_near + (i* + delta) / (N - 1) * (inv_far - inv_near)."""
    if not seen or cbest >= INVALID_COST * 0.999:
        return 0.0
    delta = float(0.0)
    if best > 0 and best < n - 1:
        delta = parabola_offset(c_minus, cbest, c_plus)
    t = (float(best) + delta) / float(wp.max(n - 1, 1))
    return 1.0 / (inv_near + t * (inv_far - inv_near))


@wp.kernel(enable_backward=False)
def winner_takes_all(cost: wp.array3d(dtype=Any), raw: wp.array3d(dtype=Any), selected: wp.array3d(dtype=wp.int32),
                     valid: wp.array3d(dtype=wp.uint8), inv_near: float, inv_far: float,
                     distance: wp.array3d(dtype=wp.float32)):
    """Distance along the cell's water ray (metres) from the aggregated ``cost``, 0 where no camera could
    match the cell (``raw``: the cost before aggregation, which tells; ``cost`` itself without a pyramid).
    R references at once, launched (R, M, M): reference r's candidates are [r * N, (r + 1) * N) of the
    stacked volumes (``coststore``), its cells plane r of ``selected``, ``valid`` and ``distance`` (R, M, M)."""
    r, y, x = wp.tid()
    n = cost.shape[0] * element_slices(cost) / distance.shape[0]
    base = r * n
    if selected[r, y, x] < 0 or valid[r, y, x] == wp.uint8(0):
        distance[r, y, x] = 0.0
        return
    best = int(0)
    cbest = load_cost(cost, base, y, x)
    seen = seen_at(raw, base, y, x)
    for i in range(1, n):
        c = load_cost(cost, base + i, y, x)
        if c < cbest:
            cbest = c
            best = i
        if not seen:
            seen = seen_at(raw, base + i, y, x)
    c_minus = float(0.0)
    c_plus = float(0.0)
    if best > 0 and best < n - 1:
        c_minus = load_cost(cost, base + best - 1, y, x)
        c_plus = load_cost(cost, base + best + 1, y, x)
    distance[r, y, x] = winner_distance(seen, best, cbest, c_minus, c_plus, n, inv_near, inv_far)


@wp.func
def _select_cell(fine: wp.array3d(dtype=Any), fine_guide: wp.array3d(dtype=wp.vec3), coarse: wp.array3d(dtype=Any),
                 coarse_guide: wp.array3d(dtype=wp.vec3), inv_two_sigma_i2: float, inv_two_sigma_s2: float,
                 selected: wp.array3d(dtype=wp.int32), valid: wp.array3d(dtype=wp.uint8), inv_near: float,
                 inv_far: float, r: int, y: int, x: int, direct: int):
    """The distance of reference r's cell (y, x) by the fused selection (``upsample_winner_takes_all``): 0 where
    the cell is not selected or not valid. direct: the elements addressed by offsets (a compile-time constant
    of the calling kernel)."""
    e = fine.shape[0] / fine_guide.shape[0]
    per = element_slices(fine)
    n = e * per
    if selected[r, y, x] < 0 or valid[r, y, x] == wp.uint8(0):
        return 0.0
    cells, w, lam, use_up = upsample_stencil(fine_guide, coarse_guide, r, y, x, inv_two_sigma_i2, inv_two_sigma_s2)
    best = int(-1)
    cbest = float(0.0)
    c_minus = float(0.0)
    c_plus = float(0.0)
    prev = float(0.0)
    want_plus = bool(False)
    seen = bool(False)
    src = element_address(fine, r * e, y, x)  # unused, and compiled out, where indexed
    first = element_address(coarse, r * e, cells[0], cells[1])
    dx, dy = stencil_offsets(coarse, cells)
    for k in range(e):
        # An element's costs (one candidate, or a packed word's four) are read once: the mix and whether a
        # camera saw the candidate; then its candidates in turn.
        f = wp.vec4(0.0)
        values = wp.vec4(0.0)
        if direct != 0:
            f = load_element_at(fine, src + wp.uint64(k) * plane_bytes(fine))
            values = mix_with_coarse_at(f, coarse, first + wp.uint64(k) * plane_bytes(coarse), dx, dy, w, lam, use_up)
        else:
            f = load_element(fine, r * e + k, y, x)
            values = mix_with_coarse(f, coarse, r * e + k, cells, w, lam, use_up)
        for j in range(PACK):
            if j < per:
                if seen_cost(f[j]):
                    seen = True
                v = values[j]
                if want_plus:
                    c_plus = v
                    want_plus = False
                if best < 0 or v < cbest:
                    best = k * per + j
                    cbest = v
                    c_minus = prev
                    want_plus = True
                prev = v
    return winner_distance(seen, best, cbest, c_minus, c_plus, n, inv_near, inv_far)


def _select_kernels(direct: int):
    """The fused selection with each cell's elements addressed by offsets from one address (direct 1:
    ``coststore.DIRECT_LOADS``, contiguous volumes only) or indexed (0), the choice compiled in; and the same
    selection that also makes each cell's panorama vertex."""

    @wp.kernel(enable_backward=False, name="upsample_winner_takes_all", module="unique",
               cuda_max_registers=SELECT_REGISTERS or None)
    def upsample_winner_takes_all(fine: wp.array3d(dtype=Any), fine_guide: wp.array3d(dtype=wp.vec3),
                                  coarse: wp.array3d(dtype=Any), coarse_guide: wp.array3d(dtype=wp.vec3),
                                  inv_two_sigma_i2: float, inv_two_sigma_s2: float,
                                  selected: wp.array3d(dtype=wp.int32), valid: wp.array3d(dtype=wp.uint8),
                                  inv_near: float, inv_far: float, row0: int, distance: wp.array3d(dtype=wp.float32)):
        """The last guided upsampling (``aggregate.upsample_mix``) and the winner-takes-all in one pass:
        each candidate's aggregated cost is formed in registers and only the winner and its two neighbours
        are kept, with the same result as the two kernels in sequence (``fine`` is the raw cost, which tells
        whether a camera saw the cell). R references at once, stacked as for ``winner_takes_all``. row0: the
        first row of the launch (rows on axis 1)."""
        r, y, x = wp.tid()
        y = y + row0
        distance[r, y, x] = _select_cell(fine, fine_guide, coarse, coarse_guide, inv_two_sigma_i2, inv_two_sigma_s2,
                                         selected, valid, inv_near, inv_far, r, y, x, wp.static(direct))

    @wp.kernel(enable_backward=False, name="upsample_winner_takes_all_vertices", module="unique",
               cuda_max_registers=SELECT_REGISTERS or None)
    def upsample_winner_takes_all_vertices(fine: wp.array3d(dtype=Any), fine_guide: wp.array3d(dtype=wp.vec3),
                                           coarse: wp.array3d(dtype=Any), coarse_guide: wp.array3d(dtype=wp.vec3),
                                           inv_two_sigma_i2: float, inv_two_sigma_s2: float,
                                           selected: wp.array3d(dtype=wp.int32), valid: wp.array3d(dtype=wp.uint8),
                                           inv_near: float, inv_far: float, origin: wp.array3d(dtype=wp.vec3),
                                           direction: wp.array3d(dtype=wp.vec3), R_rig_ref: wp.array(dtype=wp.mat33),
                                           t_rig_ref: wp.array(dtype=wp.vec3), centre: wp.vec3, width: int,
                                           height: int, row0: int, distance: wp.array3d(dtype=wp.float32),
                                           vertex: wp.array3d(dtype=wp.vec3)):
        """``upsample_winner_takes_all`` and ``equirect.reference_vertices`` in one pass: each cell's distance,
        and its vertex in a width x height panorama from its ray (``origin``, ``direction``) and its
        reference's pose in the rig, as the two kernels in turn give them."""
        r, y, x = wp.tid()
        y = y + row0
        d = _select_cell(fine, fine_guide, coarse, coarse_guide, inv_two_sigma_i2, inv_two_sigma_s2, selected, valid,
                         inv_near, inv_far, r, y, x, wp.static(direct))
        distance[r, y, x] = d
        vertex[r, y, x] = reference_vertex(d, origin[r, y, x], direction[r, y, x], R_rig_ref[r], t_rig_ref[r], centre,
                                           width, height)

    return upsample_winner_takes_all, upsample_winner_takes_all_vertices


# Compiled for one addressing each, indexed [0] or by offsets [1], as ``aggregate.downsample_cost``.
upsample_winner_takes_all, upsample_winner_takes_all_vertices = zip(*(_select_kernels(direct) for direct in (0, 1)))
# 1: where ``aggregate_and_select`` is also to make the panorama vertices, the fused selection makes them in its
# own pass (``upsample_winner_takes_all_vertices``); 0: ``equirect.reference_vertices`` after it, as where the
# pyramid has one level. The same vertices either way.
VERTICES_IN_SELECTION = 1


def aggregate_and_select(pyramid: Pyramid, cost: wp.array, guide: wp.array, selected: wp.array, valid: wp.array,
                         inv_near: float, inv_far: float, distance: wp.array, row_bands: int = 1,
                         vertices: tuple | None = None) -> None:
    """Pyramid aggregation of the references' costs guided by their guides and the winner-takes-all into
    their ``distance``, the last upsampling fused with the selection (in ``row_bands`` CPU threads), for
    all of the pyramid's references at once. Stacked as ``Pyramid`` takes them: costs (R * N, M, M), guides,
    ``selected``, ``valid`` and ``distance`` (R, M, M); one reference's (M, M) arrays as they are.

    ``vertices`` (origin, direction, R_rig_ref, t_rig_ref, centre, width, height, vertex), as
    ``equirect.reference_vertices`` takes them: each cell's panorama vertex is made from its distance too, by
    the fused selection's own pass where there is one (VERTICES_IN_SELECTION), else by that kernel after it."""
    dev = pyramid.device
    selected, valid, distance = as_planes(selected), as_planes(valid), as_planes(distance)
    planes = (pyramid.references, *pyramid.shapes[0])
    for name, a in (("selected", selected), ("valid", valid), ("distance", distance)):
        if tuple(a.shape) != planes:
            raise ValueError(f"{name} must be {planes} for this pyramid, got {tuple(a.shape)}")
    if vertices is not None:
        origin, direction, R_rig_ref, t_rig_ref, centre, width, height, vertex = vertices
        origin, direction, vertex = as_planes(origin), as_planes(direction), as_planes(vertex)
        shapes = [tuple(a.shape) for a in (origin, direction, vertex)]
        if any(s != planes for s in shapes) or R_rig_ref.shape[0] != planes[0] or t_rig_ref.shape[0] != planes[0]:
            raise ValueError(f"the vertices need rays and vertices {planes} and {planes[0]} pose(s), got "
                             f"{shapes} and {R_rig_ref.shape[0]}, {t_rig_ref.shape[0]}")
        vertices = (origin, direction, R_rig_ref, t_rig_ref, centre, width, height, vertex)
    if pyramid.levels == 1:
        pyramid.check_inputs(cost, guide)
        wp.launch(winner_takes_all, dim=planes, device=dev,
                  inputs=[cost, cost, selected, valid, inv_near, inv_far], outputs=[distance])
    else:
        upper = pyramid.run_to_level1(cost, guide)
        inputs = [cost, pyramid.guides[0], upper, pyramid.guides[1], pyramid.inv_i, pyramid.inv_s, selected, valid,
                  inv_near, inv_far]
        if vertices is not None and VERTICES_IN_SELECTION:
            launch_rows(upsample_winner_takes_all_vertices[pyramid.direct_for(0)], planes,
                        inputs + list(vertices[:7]), [distance, vertices[7]], dev, row_bands, row_axis=1)
            return
        launch_rows(upsample_winner_takes_all[pyramid.direct_for(0)], planes, inputs, [distance], dev, row_bands,
                    row_axis=1)
    if vertices is not None:
        wp.launch(reference_vertices, dim=planes, device=dev, inputs=[distance, *vertices[:7]],
                  outputs=[vertices[7]])
