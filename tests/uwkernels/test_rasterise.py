"""The stitcher's rasteriser (a reference's grid quads into the panorama's depth buffer) against a float64
NumPy reference, in one pass and in three (every drawn quad by one thread in ``rasterise_listed``, every
one spread over the lanes of ``rasterise_deferred``, and the two mixed), over the longitude seam and the
poles, with corners without distance, NaN corners, depth discontinuities and stretched quads."""

import numpy as np
import pytest
import warp as wp

from tests.reference import stitch_ref
from uwkernels import stitch

H, W, M = 48, 96, 20
MAX_RATIO, MAX_SPAN = 1.25, 12.0


def _vertices(rng):
    """(M, M, 3) cells (col, row, distance): a jittered grid whose spacing changes across it (boxes from under
    one pixel to the span limit), started near the seam so that quads cross it, rows running past both poles;
    some cells without distance (0 and NaN), some distance jumps, a few NaN columns."""
    step = rng.uniform(0.3, 7.0, size=(1, M)) * rng.uniform(0.9, 1.1, size=(M, 1))
    cols = np.cumsum(step, axis=1) + rng.uniform(W - 30, W - 10) + rng.normal(0, 0.4, (M, M))
    rows = np.linspace(-4.0, H + 3.0, M)[:, None] + rng.normal(0, 0.6, (M, M))
    dist = rng.uniform(1.0, 1.15, (M, M)) * np.exp(np.linspace(0.0, 1.0, M))[None, :]
    jump = rng.random((M, M)) < 0.03
    dist[jump] *= 1.6  # discontinuities: these cells' quads are holes
    dist[rng.random((M, M)) < 0.02] = 0.0
    dist[rng.random((M, M)) < 0.01] = np.nan
    cols = np.mod(cols, W)  # the vertices' longitude is wrapped, as reference_vertices gives it
    cols[rng.random((M, M)) < 0.005] = np.nan
    return np.stack([cols, rows, dist], -1).astype(np.float32)


def _rasterise(vertex_np, device, large_px):
    """The depth buffer (float32, FAR_SENTINEL where none) and the two lists of drawn quads (small, large),
    sorted."""
    vertex = wp.array(vertex_np, dtype=wp.vec3, device=device)
    depth = wp.full((H, W), float(stitch.FAR_SENTINEL), dtype=wp.float32, device=device)
    listed = wp.full((2, M * M), -1, dtype=wp.int32, device=device)
    counts = wp.full(2, 12345, dtype=wp.int32, device=device)  # stale: the launch clears them
    stitch.launch_rasterise(vertex, MAX_RATIO, MAX_SPAN, depth.view(wp.int32), listed, counts, device, large_px)
    if large_px == 0:  # one pass: no lists
        assert (counts.numpy() == 12345).all()
        return depth.numpy(), [[], []]
    n = counts.numpy()
    return depth.numpy(), [sorted(listed.numpy()[i, :n[i]]) for i in range(2)]


@pytest.mark.parametrize("large_px", [0, 1 << 30, 1, 6])
def test_rasteriser_against_reference(device, rng, large_px):
    """Every pixel away from a triangle's edge (where float32 may decide either way) holds the nearest
    interpolated distance of the triangles covering it, or none, in one pass (large_px 0) and in three;
    there the lists hold exactly the drawn quads with a pixel in their box, those whose box exceeds
    ``large_px`` pixels in the second."""
    v = _vertices(rng)
    got, (small, large) = _rasterise(v, device, large_px)
    ref, ambiguous, boxes = stitch_ref.rasterise_quads(v, MAX_RATIO, MAX_SPAN, W, H)
    # quads across the seam and at the poles are drawn
    assert np.isfinite(ref[:, :3]).any() and np.isfinite(ref[:, -3:]).any()
    assert np.isfinite(ref[0]).any() and np.isfinite(ref[-1]).any()
    clear = ~ambiguous
    none = ~np.isfinite(ref)
    assert none[clear].sum() > 50 and (~none[clear]).sum() > 500  # holes and drawn pixels both tested
    assert (got[clear & none] == np.float32(stitch.FAR_SENTINEL)).all()
    np.testing.assert_allclose(got[clear & ~none], ref[clear & ~none], rtol=2e-5)
    assert (got[ambiguous] > 0).all()  # drawn or not, never a wrong sign or NaN
    if large_px == 0:
        return
    index = np.pad(boxes, ((0, 1), (0, 1))).reshape(-1)  # a quad's index: y * M + x
    assert large == list(np.flatnonzero(index > large_px))
    assert small == list(np.flatnonzero((index > 0) & (index <= large_px)))
    assert len(large) > 0 or large_px > 100
    if large_px == 6:
        assert len(small) > 0


# How far (in units in the last place) the three passes' distances may lie from the one pass's. On the CPU
# none: the same functions give the same bits. On CUDA the compiler contracts the barycentric
# interpolation's multiply-adds differently in each kernel; an H100 gave up to 4 ulp on 14 % of the pixels
# (profiling/results/2026-12-21-h100).
ULP_ONE_AGAINST_THREE = {"cpu": 0, "cuda": 16}


def test_deferred_quads_leave_the_same_buffer(device, rng):
    """In one pass or three, whatever the threshold, the same pixels are drawn, with the same distances
    (to the bit on the CPU, within a few ulp on CUDA): a large quad's pixels are tested and written as the
    one-thread path does."""
    v = _vertices(rng)
    one_pass, _ = _rasterise(v, device, 0)
    drawn = one_pass != np.float32(stitch.FAR_SENTINEL)
    assert drawn.sum() > 500
    ulp = ULP_ONE_AGAINST_THREE["cuda" if wp.get_device(device).is_cuda else "cpu"]
    for large_px in (1, 3, 20):
        got, (_, large) = _rasterise(v, device, large_px)
        assert len(large) > 0
        np.testing.assert_array_equal(got != np.float32(stitch.FAR_SENTINEL), drawn)
        apart = np.abs(got.view(np.int32).astype(np.int64) - one_pass.view(np.int32))
        assert apart.max() <= ulp, f"large_px {large_px}: {apart.max()} ulp apart, at most {ulp} allowed"


def test_empty_and_nan_grids_draw_nothing(device):
    """No distance anywhere, or NaN everywhere: nothing drawn, nothing deferred."""
    for fill in (0.0, np.nan):
        v = np.full((M, M, 3), fill, np.float32)
        for large_px in (0, 1):
            got, lists = _rasterise(v, device, large_px)
            assert lists == [[], []] and (got == np.float32(stitch.FAR_SENTINEL)).all()


@pytest.mark.parametrize("large_px", [0, 6])
def test_stacked_references_draw_as_each_in_turn(device, rng, large_px):
    """Two references' vertices, stacked (R, M, M), drawn in one launch (one pass or three) give the depth
    buffer of each drawn in turn, to the bit (the depth test keeps the nearest whatever the order), and the
    lists index the quads of both (reference r's quad (y, x) at (r * M + y) * M + x)."""
    v = np.stack([_vertices(rng), _vertices(rng)])
    v[1, ..., 2] *= 0.9  # the second nearer in places
    stacked = wp.array(v, dtype=wp.vec3, device=device)
    depth = wp.full((H, W), float(stitch.FAR_SENTINEL), dtype=wp.float32, device=device)
    listed = wp.full((2, 2 * M * M), -1, dtype=wp.int32, device=device)
    counts = wp.zeros(2, dtype=wp.int32, device=device)
    stitch.launch_rasterise(stacked, MAX_RATIO, MAX_SPAN, depth.view(wp.int32), listed, counts, device, large_px)
    turn = wp.full((H, W), float(stitch.FAR_SENTINEL), dtype=wp.float32, device=device)
    alone = []
    for r in range(2):
        one = wp.full((H, W), float(stitch.FAR_SENTINEL), dtype=wp.float32, device=device)
        for target in (turn, one):
            stitch.launch_rasterise(wp.array(v[r], dtype=wp.vec3, device=device), MAX_RATIO, MAX_SPAN,
                                    target.view(wp.int32), wp.full((2, M * M), -1, dtype=wp.int32, device=device),
                                    wp.zeros(2, dtype=wp.int32, device=device), device, large_px)
        alone.append(one.numpy())
    got = depth.numpy()
    assert np.array_equal(got, turn.numpy())
    assert np.array_equal(got, np.minimum(alone[0], alone[1]))
    assert all((a < float(stitch.FAR_SENTINEL)).mean() > 0.3 for a in alone)
    assert ((alone[1] < alone[0]) & (alone[0] < float(stitch.FAR_SENTINEL))).any()  # the second wins in places
    if large_px:
        n = counts.numpy()
        quads = np.concatenate([listed.numpy()[i, :n[i]] for i in range(2)])
        assert (quads >= M * M).any() and (quads < M * M).any() and quads.max() < 2 * M * M
