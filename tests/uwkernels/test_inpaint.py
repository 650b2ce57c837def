"""The parallax inpainting of the stitcher against a float64 NumPy reference: the exact march, the path
plan (cubics in the step where they follow the exact path within PATH_MAX_ERROR_PX) and the planned
march, over the whole sphere (poles and the longitude seam included), with NaN and empty buffers."""

import numpy as np
import pytest
import warp as wp

from tests.reference import stitch_ref
from uwkernels import bands, stitch

H, W, STEPS = 160, 320, 12  # 13.5 deg of arc, as the 11 deg of 64 steps at 2048x1024


def _rig(rng):
    """Two references back to back with random baselines (a few centimetres), as the uwa360 rig's."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    baselines = np.stack([rng.normal(0, 0.05, 3), rng.normal(0, 0.05, 3)])
    return baselines.astype(np.float32), np.stack([axis, -axis]).astype(np.float32)


def _depth(rng, fill=0.3, block=8):
    """A depth buffer of random blocks of distances in a sea of holes (FAR_SENTINEL)."""
    d = np.full((H, W), 3.0e38, np.float32)
    m = np.kron(rng.random((H // block, W // block)) < fill, np.ones((block, block), bool))
    d[m] = rng.uniform(0.6, 8.0, m.sum())
    return d


TILE = stitch.occupancy_tile(W)
CAP = stitch.skip_cap(STEPS, TILE)
TILES = ((H + TILE - 1) // TILE, W // TILE)
SIDES = ((1.0, stitch.PATH_EXACT_POS), (-1.0, stitch.PATH_EXACT_NEG))  # (sign of the step, mode bit) per side


def _plan(baselines, axes, device):
    """(coeffs, speed, mode) of inpaint_path_plan."""
    coeffs = wp.empty((4, H, W), dtype=wp.vec3, device=device)
    speed = wp.empty((H, W), dtype=wp.vec2, device=device)
    mode = wp.empty((H, W), dtype=wp.uint8, device=device)
    # in three row bands (threads on the CPU, one launch on CUDA), as the stitcher plans it
    bands.launch_rows(stitch.inpaint_path_plan, (H, W),
                      [wp.array(baselines, dtype=wp.vec3, device=device), wp.array(axes, dtype=wp.vec3, device=device),
                       STEPS], [coeffs, speed, mode], device, 3)
    return coeffs, speed, mode


def _march_map(dep, device):
    """(occupied, march) of the depth buffer ``dep`` (a device array) as the stitcher makes them: the
    occupancy cleared with the depth buffer (here a scratch one, over stale marks) and marked after the
    rasterisation (a NumPy copy), then the rows' distances and the march map (over stale values), which
    consumes ``dep`` and the occupancy: both left as the clear leaves them, for the next frame."""
    occ = wp.full(TILES, 1, dtype=wp.uint8, device=device)
    scratch = wp.empty((H, W), dtype=wp.float32, device=device)
    stitch.clear_depth(scratch, occ)
    far = np.float32(stitch.FAR_SENTINEL)
    assert (occ.numpy() == 0).all() and (scratch.numpy() == far).all()
    wp.launch(stitch.mark_occupancy, dim=(H, W // TILE), device=device, inputs=[dep, TILE], outputs=[occ])
    marked = occ.numpy().copy()
    run = wp.full(TILES, 77, dtype=wp.uint8, device=device)
    march = wp.full((H, W), 77.0, dtype=wp.float32, device=device)
    wp.launch(stitch.empty_rows, dim=TILES, device=device, inputs=[occ, CAP], outputs=[run])
    stitch.launch_march_map(run, CAP, TILE, dep, occ, march, device)  # by rows of 4 pixels (TILE 4)
    assert (occ.numpy() == 0).all() and (dep.numpy() == far).all()
    return marked, march


BLENDS = (1.0, 2.0)  # the farther side everywhere; the default blend of one surface's two sides


def _inpaint(kernel, depth_np, baselines, axes, device, plan=None, blend=1.0, skip=True):
    """The inpainting of ``depth_np``; the planned march with the buffer's march map, or (skip False) with
    one that gives every hole a reach of 0, so that it probes every step."""
    dep = wp.array(depth_np, dtype=wp.float32, device=device)
    out = wp.empty((H, W), dtype=wp.float32, device=device)
    inputs = [wp.array(baselines, dtype=wp.vec3, device=device), wp.array(axes, dtype=wp.vec3, device=device), STEPS,
              blend]
    if plan is None:  # the exact march reads the depth buffer itself
        wp.launch(kernel, dim=(H, W), device=device, inputs=[dep, *inputs], outputs=[out])
    else:  # in three row bands, as the stitcher launches it on the CPU
        if skip:
            march = _march_map(dep, device)[1]
        else:
            with np.errstate(invalid="ignore"):
                march = wp.array(np.where((depth_np > 0) & (depth_np < 3.0e38), depth_np, -1.0).astype(np.float32),
                                 device=device)
        bands.launch_rows(kernel, (H, W), [*inputs, *plan, march], [out], device, 3)
    return out.numpy()


def _sample_pixels(rng, where, n, baselines, axes):
    """n random panorama pixels where ``where``: rows, cols, float64 directions g, parallax tangents t,
    and the pixels p0 as (col, row)."""
    rows, cols = np.nonzero(where)
    pick = rng.choice(len(rows), n, replace=False)
    rows, cols = rows[pick], cols[pick]
    g = stitch_ref.pano_directions(cols, rows, W, H)
    return rows, cols, g, stitch_ref.parallax_tangents(g, baselines, axes), np.stack([cols, rows], -1).astype(float)


def _cubic_pixels(c, side, rows, cols, p0, k):
    """The plan's cubic pixel of step k of one side at the sampled pixels (coefficients c (4, H, W, 3))."""
    cx, cy = c[2 * side, rows, cols], c[2 * side + 1, rows, cols]
    return p0 + np.stack([k * (cx[:, 0] + k * (cx[:, 1] + k * cx[:, 2])),
                          k * (cy[:, 0] + k * (cy[:, 1] + k * cy[:, 2]))], -1)


def _same(got, ref):
    """Share of pixels where the float32 fill is the float64 one (the same distances found; rounding)."""
    return np.mean(np.isclose(got, ref, rtol=2e-6, atol=0.0))


def _blended_share(got, dep):
    """Share of the filled holes whose distance is none of the buffer's own (an interpolation)."""
    holes = (dep >= 3.0e38) & (got > 0)
    return np.mean(~np.isin(got[holes], dep[dep < 3.0e38]))


@pytest.mark.parametrize("blend", BLENDS)
def test_exact_march_matches_reference(device, rng, blend):
    baselines, axes = _rig(rng)
    dep = _depth(rng)
    got = _inpaint(stitch.inpaint_parallax, dep, baselines, axes, device, blend=blend)
    ref = stitch_ref.inpaint_parallax(dep, baselines, axes, STEPS, blend_ratio=blend)
    filled = (dep >= 3.0e38) & (ref > 0)
    assert filled.mean() > 0.2  # the test has holes to fill
    assert np.array_equal(got[dep < 3.0e38], dep[dep < 3.0e38])
    # float32 against float64 probes: the same pixel except where a probe lies within rounding of a pixel edge
    assert _same(got, ref) > 0.995, _same(got, ref)
    blended = _blended_share(got, dep)
    assert blended == 0.0 if blend == 1.0 else blended > 0.1, blended


def test_path_plan_follows_the_exact_path(device, rng):
    """Where the plan gives a side a cubic (its PATH_EXACT bit clear) the cubic stays within
    PATH_MAX_ERROR_PX of the float64 path at every step; cubics serve most of the sphere, each side
    decides for itself, and the exact march is left where the path bends (towards the poles)."""
    baselines, axes = _rig(rng)
    coeffs, _, mode = _plan(baselines, axes, device)
    c, m = coeffs.numpy().astype(np.float64), mode.numpy()
    assert set(np.unique(m)) <= {0, 1, 2, 3, int(stitch.PATH_NONE)}
    lat = np.degrees(np.pi / 2 - np.pi * (np.arange(H) + 0.5) / H)
    assert np.all(m[np.abs(lat) < 30] == 0)
    assert 0.6 < np.mean(m == 0) < 1.0
    # near the poles one side keeps its cubic on many pixels where the other marches exactly
    assert np.mean((m == 1) | (m == 2)) > 0.02, np.mean((m == 1) | (m == 2))
    worst = 0.0
    for side, (sgn, bit) in enumerate(SIDES):
        cubic_side = (m & int(bit) == 0) & (m != int(stitch.PATH_NONE))
        assert np.mean(cubic_side) > np.mean(m == 0)  # the side alone takes its cubic on more pixels
        # as many pixels where only this side is cubic as where both are
        parts = [_sample_pixels(rng, where, 200, baselines, axes) for where in (cubic_side & (m != 0), m == 0)]
        rows, cols, g, t, p0 = (np.concatenate(a) for a in zip(*parts))
        prev = p0
        for k in range(1, STEPS + 1):
            exact = stitch_ref.march_pixels(g, t, np.full(len(rows), sgn * k), W, H)
            exact[:, 0] -= W * np.round((exact[:, 0] - prev[:, 0]) / W)  # continuous across the seam
            prev = exact
            cubic = _cubic_pixels(c, side, rows, cols, p0, k)
            worst = max(worst, float(np.abs(cubic - exact).max()))
    assert worst < float(stitch.PATH_MAX_ERROR_PX) + 0.02, worst


@pytest.mark.parametrize("blend", BLENDS)
def test_planned_march_matches_reference(device, rng, blend):
    baselines, axes = _rig(rng)
    plan = _plan(baselines, axes, device)
    for fill in (0.3, 0.05):
        dep = _depth(rng, fill)
        got = _inpaint(stitch.inpaint_parallax_planned, dep, baselines, axes, device, plan, blend)
        exact = _inpaint(stitch.inpaint_parallax, dep, baselines, axes, device, blend=blend)
        ref = stitch_ref.inpaint_parallax(dep, baselines, axes, STEPS, blend_ratio=blend)
        assert np.array_equal(got[dep < 3.0e38], dep[dep < 3.0e38])
        assert _same(got, ref) > 0.99, _same(got, ref)
        assert _same(got, exact) > 0.99
        if blend == 1.0:  # where a probe lands on a neighbouring pixel the fill is still a distance found nearby
            assert np.all((got == 0) | np.isin(got, dep[dep < 3.0e38]))
        else:
            assert _blended_share(got, dep) > 0.02  # the sparse buffer has few two-sided holes
        assert abs(np.mean(got > 0) - np.mean(ref > 0)) < 0.005


def test_inpainting_without_distances_and_with_nan(device, rng):
    baselines, axes = _rig(rng)
    plan = _plan(baselines, axes, device)
    empty = np.full((H, W), 3.0e38, np.float32)
    for kernel, extra in ((stitch.inpaint_parallax, None), (stitch.inpaint_parallax_planned, plan)):
        assert np.all(_inpaint(kernel, empty, baselines, axes, device, extra, 2.0) == 0.0)
        dep = _depth(rng)
        dep[rng.random((H, W)) < 0.05] = np.nan  # NaN distances count as holes, never spread
        got = _inpaint(kernel, dep, baselines, axes, device, extra, 2.0)
        assert np.all(np.isfinite(got))
        ref = stitch_ref.inpaint_parallax(np.where(np.isnan(dep), 3.0e38, dep), baselines, axes, STEPS, blend_ratio=2.0)
        assert _same(got, ref) > 0.99


@wp.kernel
def _fill_hole_kernel(found: wp.array2d(dtype=wp.float32), steps: wp.array2d(dtype=wp.int32), ratio: float,
                      out: wp.array(dtype=wp.float32)):
    i = wp.tid()
    out[i] = stitch.fill_hole(found[0, i], steps[0, i], found[1, i], steps[1, i], ratio)


@pytest.mark.parametrize("ratio", (1.0, 1.5, 2.0, 1.0e30))
def test_fill_hole_against_reference(device, rng, ratio):
    """The kernel's rule against fill_holes: one side, both sides near and far apart, none, and sides at
    ratio exactly (the farther then: the blend needs a ratio below it)."""
    n = 4000
    found = rng.uniform(0.3, 9.0, (2, n))
    found[:, rng.random(n) < 0.1] = 0.0
    found[rng.integers(0, 2, n), np.arange(n)] *= rng.random(n) < 0.8  # one side only on about 10 %
    found = found.astype(np.float32)
    at = rng.random(n) < 0.05  # sides at the ratio exactly (few mantissa bits: exact products in float32)
    found[0, at] = rng.integers(20, 500, at.sum()) / 64.0
    found[1, at] = found[0, at] * np.float32(ratio if ratio < 1e29 else 1.0)
    steps = np.where(found > 0, rng.integers(1, STEPS + 1, (2, n)), 0).astype(np.int32)
    out = wp.empty(n, dtype=wp.float32, device=device)
    wp.launch(_fill_hole_kernel, dim=n, device=device, inputs=[wp.array(found, device=device),
                                                             wp.array(steps, device=device), ratio], outputs=[out])
    got, ref = out.numpy(), stitch_ref.fill_holes(found, steps, ratio)
    np.testing.assert_allclose(got, ref, rtol=2e-6, atol=0)
    both = np.all(found > 0, axis=0)
    blended = both & ~np.isin(got, found)
    assert blended.any() == (ratio > 1.0) and np.all(got[~both] == found.max(axis=0)[~both])
    lo, hi = found.min(axis=0), found.max(axis=0)
    assert np.all((got >= lo * (1 - 1e-6)) & (got <= hi * (1 + 1e-6)))


def test_measured_mask_marks_the_distances_the_references_measured(device, rng):
    """1 exactly where the march map holds a distance the depth buffer had: positive and below
    FAR_SENTINEL; not at the sentinel, +-inf, NaN or 0; the largest float32 below the sentinel and the
    smallest positive ones count as measured."""
    dep = _depth(rng, 0.4, block=4)
    far = np.float32(3.0e38)
    edges = np.array([np.nan, np.inf, -np.inf, far, np.nextafter(far, np.float32(0)), 0.0, 1e-30, -2.0], np.float32)
    idx = rng.choice(H * W, size=(len(edges), 50), replace=False)
    for value, where in zip(edges, idx):
        dep.flat[where] = value
    march = _march_map(wp.array(dep, dtype=wp.float32, device=device), device)[1]
    mask = wp.empty((H, W), dtype=wp.uint8, device=device)
    wp.launch(stitch.measured_mask, dim=(H, W), device=device, inputs=[march], outputs=[mask])
    got = mask.numpy()
    with np.errstate(invalid="ignore"):
        want = (dep > 0) & (dep < far)
    assert set(np.unique(got)) <= {0, 1} and 0.2 < want.mean() < 0.6
    np.testing.assert_array_equal(got.astype(bool), want)


def _chebyshev_tiles(occ):
    """Reference of march_map's tile distances: per tile the Chebyshev distance in tiles (columns wrapping)
    to the nearest occupied tile, capped at CAP."""
    ty, tx = np.nonzero(occ)
    gy, gx = np.mgrid[0:occ.shape[0], 0:occ.shape[1]]
    if len(ty) == 0:
        return np.full(occ.shape, CAP)
    dx = np.abs(gx[..., None] - tx)
    dx = np.minimum(dx, occ.shape[1] - dx)
    return np.minimum(np.maximum(dx, np.abs(gy[..., None] - ty)).min(-1), CAP)


def _check_march_map(dep, occ, march, rng):
    """The march map of ``dep`` against its definition: occupancy exactly the tiles that hold a distance
    (NaN is none); the distance itself where the march takes one; elsewhere -1 - the reach, which is 0 on
    an occupied tile, leaves no distance nearer (Chebyshev, columns wrapping, rows clamped into the panorama
    as the probes are) and is as large as the reference tile distances allow."""
    with np.errstate(invalid="ignore"):
        filled = dep < 3.0e38
        found = (dep > 0) & filled
    want = filled.reshape(H // TILE, TILE, W // TILE, TILE).any(axis=(1, 3))
    assert np.array_equal(occ.astype(bool), want)
    assert np.array_equal(march[found], dep[found])
    reach = -1.0 - march[~found]
    assert np.all(reach >= 0) and np.all(reach == np.round(reach))
    reach_px = np.full((H, W), -1)
    reach_px[~found] = reach.astype(int)
    dist = np.kron(_chebyshev_tiles(want), np.ones((TILE, TILE), int))
    holes = ~found
    assert np.all(reach_px[holes & (dist == 0)] == 0)
    empty = holes & (dist > 0)
    assert np.all(reach_px[empty] >= (dist[empty] - 1) * TILE + 1)
    assert np.all(reach_px[empty] <= dist[empty] * TILE)
    rows, cols = np.nonzero(empty)
    polar = np.isin(rows, (0, 1, H - 2, H - 1))  # the rows where the clamp applies
    pick = np.concatenate([rng.choice(len(rows), min(len(rows), 1500), replace=False),
                           rng.permutation(np.nonzero(polar)[0])[:300]])
    for r, c in zip(rows[pick], cols[pick]):
        m = reach_px[r, c]
        ys = np.clip(np.arange(r - m + 1, r + m), 0, H - 1)
        xs = np.mod(np.arange(c - m + 1, c + m), W)
        assert not found[np.ix_(ys, xs)].any(), (r, c, m)


@pytest.mark.parametrize("fill", (0.0, 0.02, 0.2, 1.0))
def test_march_map_against_reference(device, rng, fill):
    """The march map (``_check_march_map``) of random blocks with NaN; an empty buffer (every reach from
    the cap) and a full one."""
    dep = _depth(rng, fill, block=4)
    dep[rng.random((H, W)) < 0.05] = np.nan
    dep[rng.random((H, W)) < 0.01] = 0.0  # below the sentinel, but no distance the march takes
    occ, march = _march_map(wp.array(dep, dtype=wp.float32, device=device), device)
    march = march.numpy()
    _check_march_map(dep, occ, march, rng)
    if 0 < fill < 1:
        assert len(np.unique(march[march < 0])) > 4


@pytest.mark.parametrize("rows", (H, H - 2))
def test_march_map_by_rows_equals_the_scalar_march_map(device, rng, rows):
    """``march_map_rows`` (a tile's rows as 16-byte vectors) gives ``march_map``'s values to the bit, and both
    leave the depth buffer at FAR_SENTINEL and the occupancy at 0: random blocks with NaN, zeros and +inf, a
    height that is not a multiple of the tile (its last tiles cut short)."""
    assert TILE == 4
    tiles = ((rows + TILE - 1) // TILE, W // TILE)
    dep = _depth(rng, 0.1, block=4)[:rows].copy()
    for value, share in ((np.nan, 0.03), (0.0, 0.01), (np.inf, 0.01)):
        dep[rng.random(dep.shape) < share] = value
    occ = wp.zeros(tiles, dtype=wp.uint8, device=device)
    wp.launch(stitch.mark_occupancy, dim=(rows, W // TILE), device=device,
              inputs=[wp.array(dep, dtype=wp.float32, device=device), TILE], outputs=[occ])
    run = wp.empty(tiles, dtype=wp.uint8, device=device)
    wp.launch(stitch.empty_rows, dim=tiles, device=device, inputs=[occ, CAP], outputs=[run])
    marked = occ.numpy()
    got = []
    for rows_kernel in (False, True):
        d = wp.array(dep, dtype=wp.float32, device=device)
        o = wp.array(marked, dtype=wp.uint8, device=device)
        march = wp.full(dep.shape, 77.0, dtype=wp.float32, device=device)
        if rows_kernel:
            wp.launch(stitch.march_map_rows, dim=tiles, device=device, inputs=[run, CAP],
                      outputs=[stitch.quad_rows(d), o, stitch.quad_rows(march)])
        else:
            wp.launch(stitch.march_map, dim=tiles, device=device, inputs=[run, CAP, TILE], outputs=[d, o, march])
        assert (d.numpy() == np.float32(stitch.FAR_SENTINEL)).all() and not o.numpy().any()
        got.append(march.numpy())
    assert (got[0] < -1.0).any() and (got[0] > 0).any()
    np.testing.assert_array_equal(got[0].view(np.uint32), got[1].view(np.uint32))
    with pytest.raises(ValueError, match="width divisible by 4"):
        stitch.quad_rows(wp.zeros((4, 6), dtype=wp.float32, device=device))
    with pytest.raises(ValueError, match="16-byte aligned"):  # a view one float in
        stitch.quad_rows(wp.zeros((4, 9), dtype=wp.float32, device=device)[:, 1:])
    with pytest.raises(ValueError, match="16-byte aligned"):
        flat = wp.zeros(33, dtype=wp.float32, device=device)
        stitch.quad_rows(wp.array(ptr=flat.ptr + 4, shape=(4, 8), dtype=wp.float32, device=device))


def test_march_map_across_the_seam_and_at_the_poles(device, rng):
    """Distances only at the first and the last columns, and near the poles: reaches are measured across
    the seam and clamp at the polar rows."""
    dep = np.full((H, W), 3.0e38, np.float32)
    rows = rng.integers(0, H, 6)
    dep[rows[:3], 0] = 2.0
    dep[rows[3:], W - 1] = 3.0
    dep[0, rng.integers(0, W, 2)] = 4.0
    dep[H - 1, rng.integers(0, W, 2)] = 5.0
    occ, march = _march_map(wp.array(dep, dtype=wp.float32, device=device), device)
    march = march.numpy()
    _check_march_map(dep, occ, march, rng)
    near_seam = -1.0 - march[rows[0], [1, 2, W - 2, W - 3]]
    assert np.all(near_seam <= 2 * TILE)


def test_path_speeds_bound_the_probes(device, rng):
    """Each side's planned speed bounds every step of its probes (the cubic, or the float64 exact path
    where the side marches it), with SPEED_MARGIN_PX to spare and no more than a rounding beyond it."""
    baselines, axes = _rig(rng)
    coeffs, speed, mode = (a.numpy() for a in _plan(baselines, axes, device))
    c = coeffs.astype(np.float64)
    assert np.all(speed[mode == int(stitch.PATH_NONE)] >= 1e38)
    rows, cols, g, t, p0 = _sample_pixels(rng, mode != int(stitch.PATH_NONE), 800, baselines, axes)
    for side, (sgn, bit) in enumerate(SIDES):
        exact_side = (mode[rows, cols] & int(bit)) != 0
        assert 0 < exact_side.mean() < 1
        fastest = np.zeros(len(rows))
        prev = p0
        for k in range(1, STEPS + 1):
            exact = stitch_ref.march_pixels(g, t, np.full(len(rows), sgn * k), W, H)
            p = np.where(exact_side[:, None], exact, _cubic_pixels(c, side, rows, cols, p0, k))
            dx = np.abs(p[:, 0] - prev[:, 0]) % W
            fastest = np.maximum(fastest, np.maximum(np.minimum(dx, W - dx), np.abs(p[:, 1] - prev[:, 1])))
            prev = p
        got = speed[rows, cols, side].astype(np.float64)
        margin = float(stitch.SPEED_MARGIN_PX)
        assert np.all(got >= fastest + margin - 2e-3), (got - fastest).min()
        assert np.all(got <= fastest + margin + 2e-3), (got - fastest).max()
        assert 0.5 < np.median(fastest) < 2.0


@pytest.mark.parametrize("blend", BLENDS)
def test_skipping_gives_the_march_step_by_step(device, rng, blend):
    """The planned march with the frame's march map finds, on every pixel, the distance it finds probing
    every step (to the bit): dense and sparse buffers, small blocks, NaN, and an empty buffer."""
    baselines, axes = _rig(rng)
    plan = _plan(baselines, axes, device)
    for fill, block in ((0.3, 8), (0.05, 8), (0.01, 4), (0.1, 2), (0.0, 4)):
        dep = _depth(rng, fill, block)
        dep[rng.random((H, W)) < 0.02] = np.nan
        got = _inpaint(stitch.inpaint_parallax_planned, dep, baselines, axes, device, plan, blend)
        every = _inpaint(stitch.inpaint_parallax_planned, dep, baselines, axes, device, plan, blend, skip=False)
        np.testing.assert_array_equal(got, every)
        if fill > 0:
            assert (got[dep >= 3.0e38] > 0).mean() > 0.05
