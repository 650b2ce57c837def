"""Stitching kernels against small float64 NumPy references: cost, pyramid, winner-takes-all, blending."""

import itertools
from typing import Any

import numpy as np
import pytest
import warp as wp

from tests.reference import stitch_ref
from uwkernels import aggregate, bands, coststore, depth, equirect, sample, sweep


def _stack(images):
    return wp.array(np.ascontiguousarray(np.stack(images)).astype(np.float32), dtype=wp.vec3)


@wp.kernel
def _sample_kernel(images: Any, cams: wp.array(dtype=wp.int32), uv: wp.array(dtype=wp.vec2),
                   out: wp.array(dtype=wp.vec3), ok: wp.array(dtype=wp.int32)):
    i = wp.tid()
    c, v = sample.bilinear(images, cams[i], uv[i])
    out[i] = c
    ok[i] = wp.where(v, 1, 0)


# The image storages the generic test kernels take, registered up front so that the test module compiles
# once with all of them, not once more for each new one a test launches.
_IMAGES = (wp.array3d(dtype=wp.vec3), wp.array3d(dtype=wp.vec4h), sample.CameraTextures)
for _images in _IMAGES:
    wp.overload(_sample_kernel, {"images": _images})


def _sample(images, uv, device, cams=None):
    """``sample.bilinear`` of ``images`` (an image array or ``CameraTextures``) at pixels uv, of camera
    cams[i] (default 0): (colours, valid)."""
    cams = np.zeros(len(uv), np.int32) if cams is None else cams
    out = wp.zeros(len(uv), dtype=wp.vec3, device=device)
    ok = wp.zeros(len(uv), dtype=wp.int32, device=device)
    wp.launch(_sample_kernel, dim=len(uv), device=device,
              inputs=[images, wp.array(cams, dtype=wp.int32, device=device),
                      wp.array(np.asarray(uv, np.float32), dtype=wp.vec2, device=device), out, ok])
    return out.numpy(), ok.numpy().astype(bool)


def test_bilinear_matches_reference(device, rng):
    img = rng.uniform(0, 255, size=(37, 53, 3))
    uv = np.column_stack([rng.uniform(-2, 55, 3000), rng.uniform(-2, 39, 3000)])
    out, ok = _sample(_stack([img]).to(device), uv, device)
    ref = stitch_ref.bilinear(img, uv[:, 0], uv[:, 1])
    inside = ~np.isnan(ref[:, 0])
    assert (ok == inside).all()
    np.testing.assert_allclose(out[inside], ref[inside], atol=2e-3)


def test_half_images_sample_the_float16_texels(device, rng):
    """Images prepared into float16 (vec4h) give the bilinear sample of their float16-rounded texels, within
    float32 rounding of the weights: the colours of the float32 path to 1/8 of a level on 0-255."""
    img = rng.uniform(0, 255, size=(1, 37, 53, 3))
    img[0, :2, :2] = [[0.0, 255.0, 127.96], [255.0, 0.5, 128.06]]  # the ends and the steps of the range
    raw = np.clip(np.round(img), 0, 255).astype(np.uint8)
    inv_gain = wp.array(sample.inverse_gains([[1.1, 0.9, 1.0]]), dtype=wp.vec3, device=device)
    vig = wp.zeros((1, 5), dtype=wp.float32, device=device)
    prepared = {}
    for precision, dtype in sample.IMAGE_PRECISIONS.items():
        out = wp.zeros((1, 37, 53), dtype=dtype, device=device)
        wp.launch(sample.prepare_images, dim=out.shape, inputs=[wp.array(raw, dtype=wp.uint8, device=device),
                                                                inv_gain, vig, 0], outputs=[out], device=device)
        prepared[precision] = out
    single = prepared["single"].numpy()
    half = prepared["half"].numpy()
    assert half.dtype == np.float16 and half.shape == (1, 37, 53, 4) and (half[..., 3] == 0).all()
    np.testing.assert_array_equal(half[..., :3], single.astype(np.float16))
    uv = np.column_stack([rng.uniform(-2, 55, 3000), rng.uniform(-2, 39, 3000)]).astype(np.float32)
    uv[:3] = [[0.0, 0.0], [52.0, 36.0], [np.nan, 3.0]]
    results = {precision: _sample(images, uv, device) for precision, images in prepared.items()}
    ref = stitch_ref.bilinear(half[0, ..., :3].astype(np.float64), uv[:, 0].astype(np.float64), uv[:, 1].astype(np.float64))
    inside = ~np.isnan(ref[:, 0])
    for precision, (out, ok) in results.items():
        assert (ok == inside).all(), precision
    np.testing.assert_allclose(results["half"][0][inside], ref[inside], atol=2e-3)
    assert np.abs(results["half"][0][inside] - results["single"][0][inside]).max() <= 0.125


def _random_textures(rng, ncam, h, w, device):
    """Random float16 texels (pad 0) of ncam cameras, as a (ncam, h, w) vec4h image array and as
    ``CameraTextures`` filled from it: (texels, images, textures)."""
    texels = rng.uniform(0, 255, size=(ncam, h, w, 4)).astype(np.float16)
    texels[..., 3] = 0
    images = wp.array(texels, dtype=wp.vec4h, device=device)
    textures, per_camera = sample.camera_textures(ncam, w, h, device)
    sample.fill_textures(per_camera, images)
    return texels, images, textures


def test_texture_sampler_matches_the_float16_bilinear(device, rng):
    """``CameraTextures`` through ``bilinear``: the same validity as the array sampler, over the whole image and
    past its edges, for each of four cameras (each slot its own texture); the values are the bilinear sample
    of the float16 texels, to float32 rounding on the CPU (software filter) and within the 1/256 px steps of
    the texture units' weights on CUDA (at most 255/256 of a level per axis at a full-range texel step)."""
    ncam, h, w = 4, 29, 41
    texels, images, textures = _random_textures(rng, ncam, h, w, device)
    uv = np.column_stack([rng.uniform(-2, w + 1, 4000), rng.uniform(-2, h + 1, 4000)]).astype(np.float32)
    uv[:4] = [[0.0, 0.0], [w - 1, h - 1], [np.nan, 3.0], [w - 1 + 1e-3, 2.0]]
    cams = rng.integers(0, ncam, len(uv)).astype(np.int32)
    results = {name: _sample(src, uv, device, cams) for name, src in (("array", images), ("texture", textures))}
    ref = np.full((len(uv), 3), np.nan)
    for c in range(ncam):
        sel = cams == c
        ref[sel] = stitch_ref.bilinear(texels[c, ..., :3].astype(np.float64), uv[sel, 0].astype(np.float64),
                                       uv[sel, 1].astype(np.float64))
    inside = ~np.isnan(ref[:, 0])
    assert inside[:2].all() and not inside[2:4].any() and 0.7 < inside.mean() < 0.95
    for name, (out, ok) in results.items():
        assert (ok == inside).all(), name
    # On CUDA each axis's weight is off by at most 1/256, on texel steps of up to 255 levels.
    tol = 2e-3 if device == "cpu" else 2 * 255.0 / 256.0 + 2e-3
    np.testing.assert_allclose(results["texture"][0][inside], ref[inside], atol=tol)
    np.testing.assert_allclose(results["array"][0][inside], ref[inside], atol=2e-3)
    # Each camera samples its own texture: a wrong slot would miss by tens of levels.
    assert np.abs(results["texture"][0][inside] - ref[inside]).mean() < (1e-4 if device == "cpu" else 1.0)
    with pytest.raises(ValueError, match="1 to 4 cameras, not 5"):
        sample.camera_textures(5, w, h, device)


def _vignetting(rng, ncam, h, w):
    vig = np.zeros((ncam, 5), np.float32)
    vig[:, :3] = rng.uniform(-0.3, 0.1, (ncam, 3))
    vig[:, 3:] = rng.uniform(0.3, 0.7, (ncam, 2)) * [w - 1, h - 1]
    return vig


def test_prepare_matches_the_float64_preparation(device, rng):
    """``prepare_images`` into float32: BGR -> RGB divided by the gain and by the vignetting polynomial of the
    normalised radius about each camera's centre, against float64 from the same uint8 frames and float32
    parameters, to a few float32 ulps (it multiplies by reciprocals); at every pixel, with and without
    vignetting, for gains far from 1."""
    ncam, h, w = 3, 21, 34
    raw = rng.integers(0, 256, (ncam, h, w, 3)).astype(np.uint8)
    raw[0, 0, 0] = [0, 128, 255]
    gains = rng.uniform(0.4, 2.5, (ncam, 3)).astype(np.float32)
    vig = _vignetting(rng, ncam, h, w)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    for use in (0, 1):
        out = wp.zeros((ncam, h, w), dtype=wp.vec3, device=device)
        wp.launch(sample.prepare_images, dim=out.shape, device=device,
                  inputs=[wp.array(raw, dtype=wp.uint8, device=device),
                          wp.array(sample.inverse_gains(gains), dtype=wp.vec3, device=device),
                          wp.array(vig, dtype=wp.float32, device=device), use], outputs=[out])
        want = raw[..., ::-1].astype(np.float64) / gains[:, None, None, :].astype(np.float64)
        if use:
            v64 = vig.astype(np.float64)
            r2 = ((xx - v64[:, 3, None, None]) ** 2 + (yy - v64[:, 4, None, None]) ** 2) / (0.25 * (w * w + h * h))
            poly = 1 + r2 * (v64[:, 0, None, None] + r2 * (v64[:, 1, None, None] + r2 * v64[:, 2, None, None]))
            assert poly.min() < 0.5 and (poly < 1e-3).any()  # strong vignetting, and its floor
            want = want / np.maximum(poly, 1e-3)[..., None]
            # float32 evaluates the polynomial with cancellation where it is small: its condition number
            # (1 past the floor, a constant there)
            terms = 1 + r2 * (np.abs(v64[:, 0, None, None]) + r2 * (np.abs(v64[:, 1, None, None])
                                                                    + r2 * np.abs(v64[:, 2, None, None])))
            cond = np.where(poly > 1e-3, terms / poly, 1.0)[..., None]
        else:
            cond = np.ones((ncam, h, w, 1))
        got = out.numpy()
        err = np.abs(got - want) / np.maximum(want, 1e-30)
        assert (err <= 8 * 2.0 ** -24 * (2 + 2 * cond))[want > 0].all(), (use, err.max())
        assert (got[want == 0] == 0).all()


@pytest.mark.parametrize("dtype", (wp.vec3, wp.vec4h))
def test_prepare_by_quads_gives_the_texels_of_a_thread_per_pixel(device, rng, dtype):
    """``prepare_images_quads`` (a thread per four pixels, their bytes in three words) writes the texels of
    ``prepare_images`` to the bit, with and without vignetting, at every pixel of a frame whose width is a
    multiple of 4; ``frame_words`` declines the others (a width of 37, a non-contiguous view, the switch
    off), for which ``launch_prepare`` takes the thread per pixel."""
    ncam, h, w = 3, 19, 36
    raw_np = rng.integers(0, 256, (ncam, h, w, 3)).astype(np.uint8)
    raw_np[1, 4, 8:12] = [[0, 0, 0], [255, 255, 255], [1, 128, 254], [255, 0, 7]]  # every byte place
    raw = wp.array(raw_np, dtype=wp.uint8, device=device)
    inv_gain = wp.array(sample.inverse_gains(rng.uniform(0.5, 2.0, (ncam, 3))), dtype=wp.vec3, device=device)
    vig = wp.array(_vignetting(rng, ncam, h, w), dtype=wp.float32, device=device)
    words = sample.frame_words(raw)
    if device != "cpu":  # a thread per pixel on CUDA
        assert words is None
        words = wp.array(ptr=raw.ptr, shape=(ncam, h, 27), dtype=wp.uint32, device=device)
    assert words.shape == (ncam, h, 27) and words.ptr == raw.ptr
    for use in (0, 1):
        want = wp.zeros((ncam, h, w), dtype=dtype, device=device)
        got = wp.zeros((ncam, h, w), dtype=dtype, device=device)
        wp.launch(sample.prepare_images, dim=want.shape, inputs=[raw, inv_gain, vig, use], outputs=[want],
                  device=device)
        wp.launch(sample.prepare_images_quads, dim=(ncam, h, w // 4), inputs=[words, inv_gain, vig, use],
                  outputs=[got], device=device)
        a, b = want.numpy(), got.numpy()
        assert np.abs(a).max() > 100
        assert np.array_equal(a.view(np.uint8), b.view(np.uint8)), use
    odd = wp.array(raw_np[:, :, :35].copy(), dtype=wp.uint8, device=device)
    assert sample.frame_words(odd) is None and sample.frame_words(raw[:, :, 1:]) is None
    saved = sample.PREPARE_QUADS
    try:
        sample.PREPARE_QUADS = 0
        assert sample.frame_words(raw) is None
    finally:
        sample.PREPARE_QUADS = saved
    got = wp.zeros((ncam, h, 35), dtype=dtype, device=device)
    want = wp.zeros((ncam, h, 35), dtype=dtype, device=device)
    sample.launch_prepare(odd, inv_gain, vig, 1, device, images=got)
    wp.launch(sample.prepare_images, dim=want.shape, inputs=[odd, inv_gain, vig, 1], outputs=[want], device=device)
    assert np.array_equal(want.numpy().view(np.uint8), got.numpy().view(np.uint8))


@pytest.mark.parametrize("w,rows", ((37, 1), (36, 1), (37, 4), (36, 4)))
def test_prepare_writes_the_textures_through_their_surfaces(device, rng, w, rows):
    """``prepare_textures`` writes the float16 texels of ``prepare_images`` (gains and vignetting applied)
    into each camera's texture through its surface on CUDA, to the bit, with no image array; on the CPU there
    are no surfaces and the kernel leaves the textures alone: ``fill_textures`` copies prepared images in.
    ``launch_prepare`` runs it a thread per pixel at either width (37, 36), or a thread per four pixels of a
    column (``prepare_textures_rows``, rows 4; 23 rows, not a multiple of 4)."""
    ncam, h = 3, 23
    raw = wp.array(rng.integers(0, 256, (ncam, h, w, 3)).astype(np.uint8), dtype=wp.uint8, device=device)
    inv_gain = wp.array(sample.inverse_gains(rng.uniform(0.7, 1.3, (ncam, 3))), dtype=wp.vec3, device=device)
    vig = wp.array(_vignetting(rng, ncam, h, w), dtype=wp.float32, device=device)
    want = wp.zeros((ncam, h, w), dtype=wp.vec4h, device=device)
    wp.launch(sample.prepare_images, dim=want.shape, inputs=[raw, inv_gain, vig, 1], outputs=[want], device=device)
    _, textures = sample.camera_textures(ncam, w, h, device)
    sample.fill_textures(textures, wp.zeros((ncam, h, w), dtype=wp.vec4h, device=device))
    surfaces = sample.texture_surfaces(textures)
    assert surfaces.shape == ((ncam,) if device != "cpu" else (0,))
    sample.launch_prepare(raw, inv_gain, vig, 1, device, surfaces=surfaces, rows=rows)
    texels = want.numpy()
    assert np.abs(texels).max() > 100
    back = wp.zeros((h, w, 4), dtype=wp.float16, device=device)
    for c, tex in enumerate(textures):
        tex.copy_to(back)
        if device == "cpu":
            assert not back.numpy().any()  # still the zeros: the CPU's textures are copied
        else:
            assert np.array_equal(back.numpy().view(np.uint16), texels[c].view(np.uint16)), c
    if device == "cpu":
        sample.fill_textures(textures, want)
        for c, tex in enumerate(textures):
            tex.copy_to(back)
            assert np.array_equal(back.numpy().view(np.uint16), texels[c].view(np.uint16)), c


@wp.kernel
def _four_costs_kernel(images: Any, cams: wp.array(dtype=wp.int32), packed: wp.array2d(dtype=wp.uint32),
                       inv_scale: float, g: wp.array(dtype=wp.vec3), four: wp.array(dtype=wp.vec4),
                       one: wp.array(dtype=wp.vec4)):
    i = wp.tid()
    four[i] = sweep.four_costs(images, cams[i], packed[i, 0], packed[i, 1], packed[i, 2], packed[i, 3], inv_scale, g[i])
    one[i] = wp.vec4(sweep.colour_cost(images, cams[i], packed[i, 0], inv_scale, g[i]),
                     sweep.colour_cost(images, cams[i], packed[i, 1], inv_scale, g[i]),
                     sweep.colour_cost(images, cams[i], packed[i, 2], inv_scale, g[i]),
                     sweep.colour_cost(images, cams[i], packed[i, 3], inv_scale, g[i]))


for _images in _IMAGES:
    wp.overload(_four_costs_kernel, {"images": _images})


def test_four_costs_are_each_candidates_colour_cost(device, rng):
    """``four_costs`` (a packed word's four samples issued together, an invalid pixel replaced by one inside the
    image) gives each candidate's ``colour_cost`` (to the bit on the CPU), for every sampler (float32 and
    float16 image arrays, the texture units) and camera: over the whole image, past every edge (INVALID_COST
    there), on the last pixel, and for the invalid packed word; and the costs agree with a float64
    reference."""
    ncam, h, w = 4, 23, 37
    texels, half, textures = _random_textures(rng, ncam, h, w, device)
    single = wp.array(texels[..., :3].astype(np.float32), dtype=wp.vec3, device=device)
    m = 3000
    uv = np.stack([rng.uniform(-3, w + 2, (m, 4)), rng.uniform(-3, h + 2, (m, 4))], -1)
    uv[0] = [[0, 0], [w - 1, h - 1], [w - 1, 0], [0, h - 1]]
    scale = sweep.pack_scale(w, h)
    packed = sweep.pack_pixels(uv, scale)
    packed[1, 2] = packed[5, :] = 0xFFFFFFFF
    cams = rng.integers(0, ncam, m).astype(np.int32)
    g = rng.uniform(0, 255, (m, 3)).astype(np.float32)
    seen_px = sweep.unpack_pixels(packed, scale)
    inside = (seen_px[..., 0] >= 0) & (seen_px[..., 0] <= w - 1) & (seen_px[..., 1] >= 0) & (seen_px[..., 1] <= h - 1)
    assert inside[0].all() and not inside[5].any() and 0.6 < inside.mean() < 0.95
    for name, images in (("single", single), ("half", half), ("texture", textures)):
        four = wp.zeros(m, dtype=wp.vec4, device=device)
        one = wp.zeros(m, dtype=wp.vec4, device=device)
        wp.launch(_four_costs_kernel, dim=m, device=device,
                  inputs=[images, wp.array(cams, device=device), wp.array(packed, dtype=wp.uint32, device=device),
                          1.0 / scale, wp.array(g, dtype=wp.vec3, device=device), four, one])
        got, want = four.numpy(), one.numpy()
        if device == "cpu":
            np.testing.assert_array_equal(got, want, err_msg=name)
        else:  # the same arithmetic, which the compiler may contract differently in each place
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-4, err_msg=name)
        assert (got[~inside] == float(sweep.INVALID_COST)).all(), name
        ref = np.full((m, 4), float(sweep.INVALID_COST))
        for c in range(ncam):
            for j in range(4):
                sel = (cams == c) & inside[:, j]
                col = stitch_ref.bilinear(texels[c, ..., :3].astype(np.float64), seen_px[sel, j, 0], seen_px[sel, j, 1])
                ref[sel, j] = np.abs(col - g[sel]).mean(axis=-1)
        tol = 2e-3 if name != "texture" or device == "cpu" else 2 * 255.0 / 256.0 + 2e-3
        np.testing.assert_allclose(got[inside], ref[inside], atol=tol, err_msg=name)


@pytest.mark.parametrize("order", ["candidates", "cells"])
def test_stacked_references_match_as_each_alone(device, rng, order):
    """Two references' matching in one launch (their sweep grids, guides, selections and volumes stacked, as
    the stitcher runs it) gives each the volume of its own launch, to the bit: the same kernel on the same
    values; and the guides' colours of both references at once are each reference's own, including the
    invalid cells (black). Stacks that do not fit are refused."""
    h, w, n, R = 19, 27, 8, 2
    images = _stack([rng.uniform(0, 255, size=(h, w, 3)) for _ in range(3)]).to(device)
    guides = rng.uniform(0, 255, size=(R, h, w, 3)).astype(np.float32)
    selected = rng.integers(-1, 3, size=(R, h, w)).astype(np.int32)
    uv = np.stack([rng.uniform(-1, w, (R * n, h, w)), rng.uniform(-1, h, (R * n, h, w))], -1).astype(np.float32)
    scale = sweep.pack_scale(w, h)
    packed = sweep.pack_pixels(uv, scale)
    for precision, direct in itertools.product(("fixed16", "fixed16x4"), (0, 1)):
        dtype = coststore.dtype_of(precision)
        both = coststore.empty(R * n, h, w, dtype, device)
        # stacked, with the elements addressed by offsets from each cell's or indexed: as each alone, indexed
        sweep.launch_matching(images, wp.array(guides, dtype=wp.vec3, device=device),
                              wp.array(selected, device=device), wp.array(packed, dtype=wp.uint32, device=device),
                              1.0 / scale, both, device, 2, order, direct=direct)
        for r in range(R):
            alone = coststore.empty(n, h, w, dtype, device)
            sweep.launch_matching(images, wp.array(guides[r], dtype=wp.vec3, device=device),
                                  wp.array(selected[r], device=device),
                                  wp.array(packed[r * n:(r + 1) * n], dtype=wp.uint32, device=device), 1.0 / scale,
                                  alone, device, 1, order, direct=0)
            part = coststore.candidate_view(both, r * n, n)
            if direct == 0 or device == "cpu":
                assert np.array_equal(part.numpy(), alone.numpy()), (precision, r, direct)
            else:  # the same arithmetic in another branch: the compiler may contract it differently
                np.testing.assert_allclose(coststore.decode(part.numpy()), coststore.decode(alone.numpy()),
                                           rtol=1e-5, atol=1.5 / 256)
            decoded = coststore.decode(alone.numpy())
            seen = decoded[:, selected[r] >= 0]
            assert (decoded[:, selected[r] < 0] == float(sweep.INVALID_COST)).all()
            assert np.mean(seen != float(sweep.INVALID_COST)) > 0.6  # most candidates fall inside the image
    with pytest.raises(ValueError, match="do not stack 2 reference"):
        sweep.launch_matching(images, wp.array(guides[0], dtype=wp.vec3, device=device),
                              wp.array(selected, device=device), wp.array(packed, dtype=wp.uint32, device=device),
                              1.0 / scale, coststore.empty(R * n, h, w, wp.uint16, device), device, 1, order)
    # the guides' colours: reference r's camera at its grid pixels
    grid = np.stack([rng.uniform(-1, w, (R, h, w)), rng.uniform(-1, h, (R, h, w))], -1).astype(np.float32)
    valid = (rng.uniform(size=(R, h, w)) > 0.2).astype(np.uint8)
    cams = np.array([2, 0], np.int32)
    out = wp.zeros((R, h, w), dtype=wp.vec3, device=device)
    wp.launch(sweep.reference_colours, dim=(R, h, w), device=device,
              inputs=[images, wp.array(cams, device=device), wp.array(grid, dtype=wp.vec2, device=device),
                      wp.array(valid, device=device)], outputs=[out])
    got = out.numpy()
    img = images.numpy()
    for r in range(R):
        ref = stitch_ref.bilinear(img[cams[r]].astype(np.float64), grid[r, ..., 0].astype(np.float64),
                                  grid[r, ..., 1].astype(np.float64))
        ok = (valid[r] > 0) & ~np.isnan(ref[..., 0])
        np.testing.assert_allclose(got[r][ok], ref[ok], atol=2e-3)
        assert (got[r][valid[r] == 0] == 0).all() and ok.mean() > 0.6
    # the matching that also makes the guides (``colours``: by its own pass where it runs by cell, else by
    # reference_colours first) gives those guides and the volume matched against them, to the bit
    colours = (wp.array(cams, device=device), wp.array(grid, dtype=wp.vec2, device=device),
               wp.array(valid, device=device))
    sel, grid_px = wp.array(selected, device=device), wp.array(packed, dtype=wp.uint32, device=device)
    want = coststore.empty(R * n, h, w, wp.uint64, device)
    sweep.launch_matching(images, out, sel, grid_px, 1.0 / scale, want, device, 1, order)
    for fused, direct, bands_ in ((1, 1, 1), (1, 0, 2), (0, 1, 1)):
        made = wp.array(np.full((R, h, w, 3), np.nan, np.float32), dtype=wp.vec3, device=device)
        cost = coststore.empty(R * n, h, w, wp.uint64, device)
        saved = sweep.GUIDES_IN_MATCHING
        sweep.GUIDES_IN_MATCHING = fused
        try:
            sweep.launch_matching(images, made, sel, grid_px, 1.0 / scale, cost, device, bands_, order, direct=direct,
                                  colours=colours)
        finally:
            sweep.GUIDES_IN_MATCHING = saved
        np.testing.assert_array_equal(made.numpy(), got, err_msg=f"guides, fused {fused}, direct {direct}")
        if direct == 1 or device == "cpu":
            np.testing.assert_array_equal(cost.numpy(), want.numpy(), err_msg=f"costs, fused {fused}")
        else:  # the indexed branch: the compiler may contract its arithmetic differently
            np.testing.assert_allclose(coststore.decode(cost.numpy()), coststore.decode(want.numpy()), rtol=1e-5,
                                       atol=1.5 / 256)
    with pytest.raises(ValueError, match="the guides' colours need 2 camera"):
        sweep.launch_matching(images, out, sel, grid_px, 1.0 / scale, want, device, 1, order,
                              colours=(colours[0], colours[1][0], colours[2]))


def _smooth_images(rng, ncam, h, w):
    """Random images that change by a few colour levels a pixel, so that a pixel's float32 rounding moves its
    colour by far less than the costs' tolerance."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.empty((ncam, h, w, 3))
    for c in range(ncam):
        for ch in range(3):
            a, b, p, q = rng.uniform(0.1, 0.4, 4)
            out[c, ..., ch] = 127.5 + 60 * np.sin(a * xx + p * 7) + 60 * np.cos(b * yy + q * 7)
    return out


def test_sweep_table_matches_the_float64_interpolation(device, rng):
    """A sweep table's candidates (K nodes per cell, the pixels of N > K candidates interpolated between them):
    the pixels of ``table_candidate`` against the float64 Catmull-Rom with extrapolated outer nodes, over nodes
    inside and outside the image, nodes without a pixel among them (the intervals beside them continued from
    the other side, or not formed); and the matching's costs in both thread layouts against the float64 eq. 17
    at those pixels, for the candidates that the visibility bits mark seen and whose pixel lies in the image,
    INVALID_COST elsewhere. The layouts agree to the bit on the CPU."""
    ncam, h, w = 3, 21, 33
    R, n, nodes, rows, cols = 2, 40, 6, 7, 9
    img = _smooth_images(rng, ncam, h, w)
    images = _stack(list(img)).to(device)
    scale = sweep.pack_scale(w, h)
    # nodes along smooth random curves (as a camera's epipolar curve) across the image and beyond its edges
    t = np.linspace(0, 1, nodes)[:, None, None, None, None]
    start = np.stack([rng.uniform(-2, w + 1, (R, rows, cols)), rng.uniform(-2, h + 1, (R, rows, cols))], -1)
    end = np.stack([rng.uniform(-2, w + 1, (R, rows, cols)), rng.uniform(-2, h + 1, (R, rows, cols))], -1)
    bend = rng.uniform(-4, 4, (R, rows, cols, 2))
    px = start + (end - start) * t + bend * t * (1 - t)
    packed = sweep.pack_pixels(px, scale)  # (K, R, rows, cols); negative pixels hold none
    packed[rng.uniform(size=packed.shape) < 0.12] = 0xFFFFFFFF
    table = np.ascontiguousarray(packed.transpose(1, 0, 2, 3).reshape(R * nodes, rows, cols))
    node_px = sweep.unpack_pixels(table, scale).reshape(R, nodes, rows, cols, 2)
    ref_px = np.empty((R, n, rows, cols, 2))
    formed = np.empty((R, n, rows, cols), dtype=bool)
    for r in range(R):
        ref_px[r], formed[r] = stitch_ref.sweep_table_pixels(node_px[r], n)
    # the grid's visibility, in bits: 40 candidates take two words
    visible = rng.uniform(size=(R, n, rows, cols)) < 0.85
    words = sweep.visibility_words(n)
    bits = np.zeros((R, words, rows, cols), np.uint64)
    for i in range(n):
        bits[:, i // 32] |= visible[:, i].astype(np.uint64) << np.uint64(i % 32)
    bits = bits.astype(np.uint32).reshape(R * words, rows, cols)
    # the pixels
    uv = wp.zeros((n, rows, cols), dtype=wp.vec2, device=device)
    ok = wp.zeros((n, rows, cols), dtype=wp.uint8, device=device)
    wp.launch(sweep.table_pixels, dim=(n, rows, cols), device=device,
              inputs=[wp.array(table[:nodes], dtype=wp.uint32, device=device), 1.0 / scale], outputs=[uv, ok])
    got_ok = ok.numpy().astype(bool)
    assert (got_ok == formed[0]).all()
    assert 0.02 < np.mean(np.isnan(node_px[0, ..., 0])) and 0.8 < formed.mean() < 0.99
    np.testing.assert_allclose(uv.numpy()[got_ok], ref_px[0][got_ok], rtol=0, atol=2e-4)
    # the costs
    guides = rng.uniform(0, 255, size=(R, rows, cols, 3)).astype(np.float32)
    selected = rng.integers(-1, ncam, size=(R, rows, cols)).astype(np.int32)
    u, v = ref_px[..., 0], ref_px[..., 1]
    cams = np.broadcast_to(selected[:, None], formed.shape)
    shown = formed & visible & (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1) & (cams >= 0)
    ref = np.full(formed.shape, float(sweep.INVALID_COST))
    for c in range(ncam):
        sel = shown & (cams == c)
        ref[sel] = np.abs(stitch_ref.bilinear(img[c], u[sel], v[sel])
                          - np.broadcast_to(guides[:, None], formed.shape + (3,))[sel]).mean(-1)
    # a pixel within 1e-3 px of the image's edge may fall either way in float32
    edge = lambda a, top: (np.abs(a) < 1e-3) | (np.abs(a - top) < 1e-3)
    sure = ~(formed & (edge(np.nan_to_num(u), w - 1) | edge(np.nan_to_num(v), h - 1)))
    assert 0.3 < shown.mean() < 0.8 and sure.mean() > 0.99
    ref = ref.reshape(R * n, rows, cols)
    sure = sure.reshape(R * n, rows, cols)
    results = {}
    for precision, order, direct in itertools.product(("single", "fixed16x4"), sweep.MATCHING_ORDERS, (0, 1)):
        cost = coststore.empty(R * n, rows, cols, coststore.dtype_of(precision), device)
        sweep.launch_matching(images, wp.array(guides, dtype=wp.vec3, device=device),
                              wp.array(selected, device=device), wp.array(table, dtype=wp.uint32, device=device),
                              1.0 / scale, cost, device, 2, order,
                              direct=direct, seen=wp.array(bits, dtype=wp.uint32, device=device))
        got = coststore.decode(cost.numpy())
        results[precision, order, direct] = got
        tol = 2e-3 if precision == "single" else 2e-3 + 0.5 / coststore.FIXED_STEPS
        np.testing.assert_allclose(got[sure], ref[sure], rtol=0, atol=tol, err_msg=f"{precision} {order} {direct}")
    for key, got in results.items():
        first = results[key[0], "candidates", 0]
        if device == "cpu":
            np.testing.assert_array_equal(got, first, err_msg=str(key))
        else:  # the same arithmetic in other kernels: the compiler may contract it differently
            np.testing.assert_allclose(got, first, rtol=1e-5, atol=2.0 / coststore.FIXED_STEPS, err_msg=str(key))


def test_visibility_bits_are_the_grids(device, rng):
    """``visibility_bits``: bit i % 32 of word i // 32 set where the grid holds candidate i's pixel."""
    n, rows, cols = 70, 5, 6
    grid = rng.integers(0, 2**31, size=(n, rows, cols)).astype(np.uint32)
    grid[rng.uniform(size=grid.shape) < 0.3] = 0xFFFFFFFF
    bits = wp.zeros((sweep.visibility_words(n), rows, cols), dtype=wp.uint32, device=device)
    wp.launch(sweep.visibility_bits, dim=bits.shape, device=device, inputs=[wp.array(grid, device=device)],
              outputs=[bits])
    got = bits.numpy()
    assert got.shape == (3, rows, cols)
    for i in range(n):
        assert np.array_equal((got[i // 32] >> (i % 32)) & 1, (grid[i] != 0xFFFFFFFF).astype(np.uint32)), i
    assert (got[2] >> 6 == 0).all()  # no bits past the last candidate


def test_sweep_table_is_refused_without_its_visibility_or_of_a_wrong_size(device, rng):
    h, w, n = 6, 8, 12
    images = _stack([rng.uniform(0, 255, size=(h, w, 3)) for _ in range(2)]).to(device)
    guide = wp.zeros((h, w), dtype=wp.vec3, device=device)
    selected = wp.zeros((h, w), dtype=wp.int32, device=device)
    cost = wp.zeros((n, h, w), dtype=wp.float32, device=device)
    seen = wp.zeros((1, h, w), dtype=wp.uint32, device=device)
    for nodes in (3, 13):
        table = wp.zeros((nodes, h, w), dtype=wp.uint32, device=device)
        with pytest.raises(ValueError, match=f"sweep grid has {nodes} candidates, the cost volume 12, and it is no "
                                             "table of 4 to 11 nodes"):
            sweep.launch_matching(images, guide, selected, table, 1.0, cost, device, seen=seen)
    for bits in (None, wp.zeros((2, h, w), dtype=wp.uint32, device=device)):
        with pytest.raises(ValueError, match=r"needs its candidates' visibility bits \(1, 6, 8\)"):
            sweep.launch_matching(images, guide, selected, wp.zeros((5, h, w), dtype=wp.uint32, device=device), 1.0,
                                  cost, device, seen=bits)


def test_matching_cost_of_a_known_shift(device, rng):
    """A second camera that sees the reference shifted by 3 px: the candidate whose sweep pixel carries that
    shift has zero cost, the others the reference's mean absolute difference (eq. 17)."""
    h, w, n = 24, 40, 5
    ref_img = rng.uniform(0, 255, size=(h, w + 8, 3))
    shifted = np.roll(ref_img, 3, axis=1)
    images = _stack([ref_img[:, :w], shifted[:, :w]])
    guide = ref_img[:, :w].astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    shifts = np.array([0, 1, 3, 5, -2], dtype=np.float64)
    uv = np.zeros((n, h, w, 2), dtype=np.float32)
    for i, s in enumerate(shifts):
        uv[i, ..., 0] = xx + s
        uv[i, ..., 1] = yy
    uv[4, 5, 7] = np.nan  # a candidate the camera does not see
    selected = np.ones((h, w), dtype=np.int32)
    selected[0, 0] = -1
    scale = sweep.pack_scale(w, h)
    packed = wp.array(sweep.pack_pixels(uv, scale), dtype=wp.uint32, device=device)
    cost = wp.zeros((n, h, w), dtype=wp.float32, device=device)
    # in three row bands (threads on the CPU, one launch on CUDA): the same cells as one launch
    planes = (1, h, w)  # the kernels take R references' planes
    bands.launch_rows(sweep.matching_cost[0], (n, h, w),
                      [images.to(device), wp.array(guide.reshape(*planes, 3), dtype=wp.vec3, device=device),
                       wp.array(selected.reshape(planes), dtype=wp.int32, device=device), packed, 1.0 / scale],
                      [cost], device, 3, row_axis=1)
    c = cost.numpy()
    # One thread per cell for all candidates, in row bands: the same costs.
    cells = wp.zeros((n, h, w), dtype=wp.float32, device=device)
    sweep.launch_matching(images.to(device), wp.array(guide, dtype=wp.vec3, device=device),
                          wp.array(selected, dtype=wp.int32, device=device), packed, 1.0 / scale, cells, device, 3,
                          order="cells")
    # and both orders with the grid and the volume addressed by offsets from each cell's
    for order in ("cells", "candidates"):
        direct = wp.zeros((n, h, w), dtype=wp.float32, device=device)
        sweep.launch_matching(images.to(device), wp.array(guide, dtype=wp.vec3, device=device),
                              wp.array(selected, dtype=wp.int32, device=device), packed, 1.0 / scale, direct, device,
                              2, order=order, direct=1)
        for got in (cells, direct):
            if device == "cpu":
                np.testing.assert_array_equal(got.numpy(), c)
            else:
                np.testing.assert_allclose(got.numpy(), c, rtol=1e-6, atol=1e-4)
    with pytest.raises(ValueError, match="matching order must be one of candidates, cells"):
        sweep.launch_matching(images.to(device), None, None, packed, 1.0, cells, device, order="rows")
    for precision in ("half", "fixed16"):  # the 16-bit storages hold the float32 cost as coststore encodes it
        stored = wp.zeros((n, h, w), dtype=coststore.dtype_of(precision), device=device)
        wp.launch(sweep.matching_cost[0], dim=(n, h, w), device=device,
                  inputs=[images.to(device), wp.array(guide.reshape(*planes, 3), dtype=wp.vec3, device=device),
                          wp.array(selected.reshape(planes), dtype=wp.int32, device=device), packed, 1.0 / scale, 0],
                  outputs=[stored])
        np.testing.assert_allclose(coststore.decode(stored.numpy()), c, rtol=1e-3, atol=2.0 / coststore.FIXED_STEPS)
    sqrt8 = wp.zeros((n, h, w), dtype=coststore.dtype_of("sqrt8"), device=device)  # and the 8-bit code, by cell
    sweep.launch_matching(images.to(device), wp.array(guide, dtype=wp.vec3, device=device),
                          wp.array(selected, dtype=wp.int32, device=device), packed, 1.0 / scale, sqrt8, device, 2,
                          order="cells")
    if device == "cpu":
        np.testing.assert_array_equal(sqrt8.numpy(), coststore.encode(c, "sqrt8"))
    np.testing.assert_allclose(np.sqrt(coststore.decode(sqrt8.numpy())), np.sqrt(c), rtol=0,
                               atol=0.5 / coststore.SQRT_STEPS + 1e-4)
    samp = np.stack([stitch_ref.bilinear(shifted[:, :w], uv[i, ..., 0], uv[i, ..., 1]) for i in range(n)])
    ref = np.abs(samp - ref_img[None, :, :w]).mean(axis=-1)
    ref[np.isnan(ref)] = float(sweep.INVALID_COST)
    ref[:, 0, 0] = float(sweep.INVALID_COST)
    np.testing.assert_allclose(c, ref, rtol=1e-5, atol=1e-3)
    assert c[4, 5, 7] == float(sweep.INVALID_COST)
    interior = (slice(1, None), slice(4, w - 6))
    assert np.abs(c[2][interior]).max() < 1e-3  # the true shift matches exactly


def test_packed_sweep_pixels_round_trip(device, rng):
    """The packed sweep grid keeps every pixel of the image to within half a fixed-point step (1/64 px at
    2028x1520), marks out-of-range and NaN pixels invalid, and the kernel and NumPy packings agree."""
    for w, h in ((2028, 1520), (1216, 1216), (64, 48), (5000, 3000)):
        scale = sweep.pack_scale(w, h)
        assert (max(w, h) - 1) * scale <= 65534 and (max(w, h) - 1) * scale * 2 > 65534 or scale == 256
    w, h = 2028, 1520
    scale = sweep.pack_scale(w, h)
    assert scale == 32.0
    uv = np.column_stack([rng.uniform(0, w - 1, 5000), rng.uniform(0, h - 1, 5000)])
    uv[:4] = [[0, 0], [w - 1, h - 1], [-0.2, 3], [np.nan, 1]]

    @wp.kernel
    def k(uv: wp.array(dtype=wp.vec2), scale: float, packed: wp.array(dtype=wp.uint32), back: wp.array(dtype=wp.vec2),
          ok: wp.array(dtype=wp.int32)):
        i = wp.tid()
        q = sweep.pack_pixel(uv[i], scale)
        packed[i] = q
        p, seen = sweep.unpack_pixel(q, 1.0 / scale)
        back[i] = p
        ok[i] = wp.where(seen, 1, 0)

    packed = wp.zeros(len(uv), dtype=wp.uint32, device=device)
    back = wp.zeros(len(uv), dtype=wp.vec2, device=device)
    ok = wp.zeros(len(uv), dtype=wp.int32, device=device)
    wp.launch(k, dim=len(uv), inputs=[wp.array(uv.astype(np.float32), dtype=wp.vec2, device=device), scale, packed, back, ok],
              device=device)
    host = sweep.pack_pixels(uv.astype(np.float32), scale)
    np.testing.assert_array_equal(packed.numpy(), host)
    seen = ok.numpy().astype(bool)
    assert not seen[2] and not seen[3] and seen[[0, 1]].all() and seen[4:].all()
    err = np.abs(back.numpy()[seen] - uv[seen])
    assert err.max() <= 0.5 / scale + 1e-4
    np.testing.assert_allclose(sweep.unpack_pixels(host, scale)[seen], back.numpy()[seen], atol=1e-6)
    assert np.isnan(sweep.unpack_pixels(host, scale)[~seen]).all()


# Tolerance of a pyramid kernel's stored output against the float64 reference, per storage: float32
# arithmetic, then the storage's rounding (float16: 2^-11 relative; fixed16: 1/512 absolute). A sqrt8
# volume's coarse levels are fixed16 (coststore.level_precision).
_STORE_TOL = {"single": dict(rtol=1e-4, atol=1e-3), "half": dict(rtol=1e-3, atol=1e-3),
              "fixed16": dict(rtol=1e-4, atol=1e-3 + 0.5 / coststore.FIXED_STEPS)}
# The storages of one candidate an element, against the float64 reference; fixed16x4 and sqrt8x4 (fixed16's
# and sqrt8's codes, packed) are held to their unpacked storages' volumes bit for bit
# (test_packed_storage_equals_unpacked).
_STORAGES = [p for p in coststore.PRECISIONS if coststore.element_slices_of(coststore.dtype_of(p)) == 1]


def _level(precision):
    """The storage of the coarse levels under ``precision``: its name and Warp dtype."""
    name = coststore.level_precision(precision)
    return name, coststore.dtype_of(name)


def _assert_same_volume(a, b, device):
    """The same stored volume (or guides): to the bit on the CPU; on CUDA, where the compiler may contract
    the two paths' sums differently, within a code of 16-bit storage."""
    if device == "cpu":
        np.testing.assert_array_equal(a, b)
    elif a.dtype in (np.float32, np.float16) and a.ndim == b.ndim:
        np.testing.assert_allclose(a.astype(np.float64), b.astype(np.float64), rtol=1e-5, atol=1e-3)
    else:
        np.testing.assert_allclose(coststore.decode(a), coststore.decode(b), rtol=1e-5, atol=1.5 / 256)


@pytest.mark.parametrize("precision", _STORAGES)
def test_pyramid_downsample_matches_reference(device, rng, precision):
    """Two references stacked ((R * N, h, w) costs, (R, h, w) guides), each against the reference alone;
    the first level reads the matching volume's storage and writes the coarse levels'."""
    h, w, n, R = 13, 18, 3, 2
    guides = rng.uniform(0, 255, size=(R, h, w, 3))
    stored = coststore.encode(rng.uniform(0, 120, size=(R * n, h, w)), precision)
    cost = coststore.decode(stored).astype(np.float64)  # what the kernel reads
    dtype = coststore.dtype_of(precision)
    level, level_dtype = _level(precision)
    inv = 1.0 / (2 * 10.0**2)
    inputs = [wp.array(stored, dtype=dtype, device=device),
              wp.array(guides.astype(np.float32), dtype=wp.vec3, device=device), inv]
    hc, wc = (h + 1) // 2, (w + 1) // 2
    results = {}
    # A thread per cell and all its elements, or one element; the elements indexed or addressed by offsets.
    for group, direct in itertools.product((n, 1), (0, 1)):
        out = wp.zeros((R * n, hc, wc), dtype=level_dtype, device=device)
        g = wp.zeros((R, hc, wc), dtype=wp.vec3, device=device)
        bands.launch_rows(aggregate.downsample_cost[direct], (R * n // group, hc, wc), inputs + [group], [out, g],
                          device, 2, row_axis=1)
        results[group, direct] = out.numpy(), g.numpy()
        for r in range(R):
            part = slice(r * n, (r + 1) * n)
            np.testing.assert_allclose(coststore.decode(out.numpy()[part]),
                                       stitch_ref.downsample(cost[part], guides[r], 10.0), **_STORE_TOL[level])
            # The next level's guide, written by the same launch with the same weights.
            ref = np.moveaxis(stitch_ref.downsample(np.moveaxis(guides[r], -1, 0), guides[r], 10.0), 0, -1)
            np.testing.assert_allclose(g.numpy()[r], ref, rtol=1e-4, atol=1e-3)
    for group in (n, 1):  # the offsets address the same elements: the same volume
        _assert_same_volume(*(results[group, d][0] for d in (0, 1)), device)
        _assert_same_volume(*(results[group, d][1] for d in (0, 1)), device)


def test_pyramid_preserves_a_step_edge_and_smooths_flat_regions(device, rng):
    """Guide with a step edge (dark | bright); cost noisy around a different level on each side."""
    n, m = 2, 64
    guide = np.zeros((m, m, 3))
    guide[:, m // 2:] = 200.0
    level = np.where(np.arange(m)[None, :] < m // 2, 10.0, 40.0) * np.ones((m, 1))
    noisy = level + rng.normal(0, 5.0, size=(n, m, m))
    pyr = aggregate.Pyramid(n, m, m, device)
    out = pyr.run(wp.array(noisy.astype(np.float32), device=device), wp.array(guide.astype(np.float32), dtype=wp.vec3, device=device))
    agg = out.numpy()
    assert pyr.levels > 3
    # Flat regions: noise reduced well below the input's.
    for side in (slice(4, m // 2 - 4), slice(m // 2 + 4, m - 4)):
        assert agg[:, :, side].std(axis=(1, 2)).max() < 0.5 * noisy[:, :, side].std(axis=(1, 2)).min()
    # The edge: columns next to it keep their own side's level (no bleeding across the step).
    left = agg[:, :, m // 2 - 1].mean()
    right = agg[:, :, m // 2].mean()
    assert abs(left - 10.0) < 2.0 and abs(right - 40.0) < 2.0
    # Without edge-preserving weights the same filter would bleed: check the step survives sharply.
    assert right - left > 25.0


def test_parabola_fit_and_winner_takes_all(device, rng):
    """Costs sampled from a parabola in candidate index with a known vertex: the kernel recovers the vertex
    and converts it to distance through inverse distance (two references stacked, each its own vertices)."""
    n, h, w, R = 16, 6, 7, 2
    inv_near, inv_far = 1 / 0.5, 1 / 50.0
    vertex = rng.uniform(1.2, n - 2.2, size=(R, h, w))
    i = np.arange(n)[None, :, None, None]
    cost = 3.0 * (i - vertex[:, None]) ** 2 + 7.0  # (R, n, h, w)
    selected = np.zeros((R, h, w), dtype=np.int32)
    valid = np.ones((R, h, w), dtype=np.uint8)
    selected[0, 0, 0] = -1
    valid[1, 1, 1] = 0
    out = wp.zeros((R, h, w), dtype=wp.float32, device=device)
    raw = wp.array(cost.reshape(R * n, h, w).astype(np.float32), device=device)
    wp.launch(depth.winner_takes_all, dim=(R, h, w), device=device,
              inputs=[raw, raw, wp.array(selected, device=device), wp.array(valid, device=device), inv_near, inv_far],
              outputs=[out])
    d = out.numpy()
    best = np.argmin(cost, axis=1)
    ref = np.zeros((R, h, w))
    for r in range(R):
        for y in range(h):
            for x in range(w):
                b = best[r, y, x]
                delta = stitch_ref.parabola_offset(cost[r, b - 1, y, x], cost[r, b, y, x], cost[r, b + 1, y, x])
                ref[r, y, x] = 1.0 / (inv_near + (b + delta) / (n - 1) * (inv_far - inv_near))
    expected_exact = 1.0 / (inv_near + vertex / (n - 1) * (inv_far - inv_near))
    ref[0, 0, 0] = ref[1, 1, 1] = 0.0
    expected_exact[0, 0, 0] = expected_exact[1, 1, 1] = 0.0
    np.testing.assert_allclose(d, ref, rtol=1e-5)
    np.testing.assert_allclose(d, expected_exact, rtol=1e-4)


def test_candidates_uniform_in_inverse_distance(device):
    n = 32
    out = wp.zeros(n, dtype=wp.float32, device=device)

    @wp.kernel
    def k(out: wp.array(dtype=wp.float32), inv_near: float, inv_far: float):
        i = wp.tid()
        out[i] = sweep.candidate_distance(i, out.shape[0], inv_near, inv_far)

    wp.launch(k, dim=n, inputs=[out, 1 / 0.55, 1 / 100.0], device=device)
    d = out.numpy().astype(np.float64)
    assert abs(d[0] - 0.55) < 1e-6 and abs(d[-1] - 100.0) < 1e-3
    np.testing.assert_allclose(np.diff(1 / d), np.full(n - 1, (1 / 100 - 1 / 0.55) / (n - 1)), rtol=1e-4)


def test_equirect_round_trip(device, rng):
    w, h = 96, 48

    @wp.kernel
    def k(dirs: wp.array2d(dtype=wp.vec3), px: wp.array2d(dtype=wp.vec2), width: int, height: int):
        y, x = wp.tid()
        d = equirect.pixel_to_dir(float(x), float(y), width, height)
        dirs[y, x] = d
        px[y, x] = equirect.dir_to_pixel(d * 3.7, width, height)

    dirs = wp.zeros((h, w), dtype=wp.vec3, device=device)
    px = wp.zeros((h, w), dtype=wp.vec2, device=device)
    wp.launch(k, dim=(h, w), inputs=[dirs, px, w, h], device=device)
    np.testing.assert_allclose(dirs.numpy(), equirect.directions(w, h), atol=1e-6)
    col, row = np.meshgrid(np.arange(w), np.arange(h))
    np.testing.assert_allclose(px.numpy()[..., 0], col, atol=1e-3)
    np.testing.assert_allclose(px.numpy()[..., 1], row, atol=1e-3)
    # Row 0 looks up (-y), the centre column looks forward (+z).
    assert equirect.directions(w, h)[0, w // 2, 1] < -0.99
    np.testing.assert_allclose(equirect.directions(w, h)[h // 2, w // 2], [0, 0, 1], atol=0.07)


@pytest.mark.parametrize("precision", _STORAGES)
def test_pyramid_upsample_matches_reference(device, rng, precision):
    """The fine cost in the volume's storage (the last upsampling reads the matching volume), the coarse
    one and the output in the coarse levels'."""
    h, w, n, R = 11, 14, 3, 2
    hc, wc = (h + 1) // 2, (w + 1) // 2
    fine_guide = rng.uniform(0, 255, size=(R, h, w, 3))
    coarse_guide = rng.uniform(0, 255, size=(R, hc, wc, 3))
    coarse_guide[:, ::2] = fine_guide[:, ::2, ::2][:, : coarse_guide[:, ::2].shape[1]]  # some cells alike, some not
    dtype = coststore.dtype_of(precision)
    level, level_dtype = _level(precision)
    fine_s = coststore.encode(rng.uniform(0, 120, size=(R * n, h, w)), precision)
    coarse_s = coststore.encode(rng.uniform(0, 120, size=(R * n, hc, wc)), level)
    si, ss = 30.0, 25.0
    inputs = [wp.array(fine_s, dtype=dtype, device=device),
              wp.array(fine_guide.astype(np.float32), dtype=wp.vec3, device=device),
              wp.array(coarse_s, dtype=level_dtype, device=device),
              wp.array(coarse_guide.astype(np.float32), dtype=wp.vec3, device=device), 1 / (2 * si**2), 1 / (2 * ss**2)]
    results = {}
    for group, direct in itertools.product((n, 1), (0, 1)):  # as in test_pyramid_downsample_matches_reference
        out = wp.zeros((R * n, h, w), dtype=level_dtype, device=device)
        bands.launch_rows(aggregate.upsample_mix[direct], (R * n // group, h, w), inputs + [group], [out], device, 2,
                          row_axis=1)
        results[group, direct] = out.numpy()
        for r in range(R):
            part = slice(r * n, (r + 1) * n)
            ref = stitch_ref.upsample_mix(coststore.decode(fine_s[part]).astype(np.float64), fine_guide[r],
                                          coststore.decode(coarse_s[part]).astype(np.float64), coarse_guide[r], si, ss)
            np.testing.assert_allclose(coststore.decode(out.numpy()[part]), ref, **_STORE_TOL[level])
    for group in (n, 1):
        _assert_same_volume(results[group, 0], results[group, 1], device)


@pytest.mark.parametrize("precision", _STORAGES)
def test_fused_upsample_and_winner_takes_all_equal_the_two_passes(device, rng, precision):
    """aggregate_and_select (last upsampling fused with the selection) gives the distances of the
    pyramid's full volume followed by winner_takes_all, in every cost storage."""
    dtype = coststore.dtype_of(precision)
    level_dtype = _level(precision)[1]
    n, m = 12, 40
    inv_near, inv_far = 1 / 0.55, 1 / 100.0
    guide = rng.uniform(0, 255, size=(m, m, 3)).astype(np.float32)
    guide[:, m // 2:] = 180.0 + rng.normal(0, 3, size=(m, m - m // 2, 3))
    vertex = rng.uniform(0.5, n - 1.5, size=(m, m))
    cost = 2.0 * (np.arange(n)[:, None, None] - vertex[None]) ** 2 + rng.uniform(0, 6, size=(n, m, m))
    cost[:, :3, :3] = float(sweep.INVALID_COST)  # cells no camera matched
    # unseen cells among seen ones of the same colour, into which the aggregation mixes their costs
    unseen = (slice(10, 13), slice(m - 8, m - 5))
    cost[(slice(None),) + unseen] = float(sweep.INVALID_COST)
    cost[: n // 2, 20, m - 3] = float(sweep.INVALID_COST)  # seen at the far candidates only
    selected = np.zeros((m, m), dtype=np.int32)
    selected[5, 5] = -1
    valid = np.ones((m, m), dtype=np.uint8)
    valid[6, 7] = 0
    c = wp.array(coststore.encode(cost, precision), dtype=dtype, device=device)
    g = wp.array(guide, dtype=wp.vec3, device=device)
    sel = wp.array(selected, device=device)
    val = wp.array(valid, device=device)
    pyr = aggregate.Pyramid(n, m, m, device, dtype=level_dtype)
    fused = wp.zeros((m, m), dtype=wp.float32, device=device)
    depth.aggregate_and_select(pyr, c, g, sel, val, inv_near, inv_far, fused)
    # the costs addressed by offsets from each cell (DIRECT_LOADS) in every kernel: the same distances
    direct = wp.zeros((m, m), dtype=wp.float32, device=device)
    direct_pyr = aggregate.Pyramid(n, m, m, device, dtype=level_dtype, direct_loads=1 - pyr.direct)
    depth.aggregate_and_select(direct_pyr, c, g, sel, val, inv_near, inv_far, direct)
    if device == "cpu":
        np.testing.assert_array_equal(direct.numpy(), fused.numpy())
    else:
        np.testing.assert_allclose(direct.numpy(), fused.numpy(), rtol=1e-4)
    banded = wp.zeros((m, m), dtype=wp.float32, device=device)
    # every cost kernel in three row bands (threads on the CPU): the same distances
    banded_pyr = aggregate.Pyramid(n, m, m, device, dtype=level_dtype, row_bands=3)
    depth.aggregate_and_select(banded_pyr, c, g, sel, val, inv_near, inv_far, banded, row_bands=3)
    assert np.array_equal(banded.numpy(), fused.numpy())
    volume = pyr.run(c, g)
    assert volume.dtype == level_dtype
    two = wp.zeros((m, m), dtype=wp.float32, device=device)
    wp.launch(depth.winner_takes_all, dim=(1, m, m), device=device,
              inputs=[volume, c, aggregate.as_planes(sel), aggregate.as_planes(val), inv_near, inv_far],
              outputs=[aggregate.as_planes(two)])
    f, t = fused.numpy(), two.numpy()
    assert coststore.decode(volume.numpy())[(slice(None),) + unseen].min() < 0.99 * float(sweep.INVALID_COST)
    assert f[5, 5] == 0 and f[6, 7] == 0 and (f[:3, :3] == 0).all() and (f[unseen] == 0).all()
    assert f[20, m - 3] > 0
    assert (f > 0).mean() > 0.9
    if dtype == wp.float32:
        np.testing.assert_allclose(f, t, rtol=1e-5)
    else:
        # The two-pass path rounds the aggregated volume to 16 bits (the coarse levels' storage) before
        # selecting; the fused path selects in single precision: equal except where two candidates are
        # within rounding.
        assert np.mean(np.abs(f - t) <= 1e-3 * t + 1e-6) > 0.97


@pytest.mark.parametrize("precision", ["single", "fixed16", "sqrt8"])
def test_pyramid_slice_parallel_levels_equal_the_per_cell_kernels(device, rng, precision):
    """Levels run one thread per cell and slice (the small levels on CUDA) give the volumes of one thread
    per cell: the same weights, the same sums; launched a level at a time or all in one launch
    (``small_levels``: one thread per element on the CPU, on CUDA a block per element, small enough that each
    thread takes several cells of a level, or the default block)."""
    dtype = coststore.dtype_of(precision)
    level_dtype = _level(precision)[1]
    n, m = 5, 37  # odd sizes: the clamped last row and column
    guide = wp.array(rng.uniform(0, 255, size=(m, m, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    cost = wp.array(coststore.encode(rng.uniform(0, 120, size=(n, m, m)), precision), dtype=dtype, device=device)
    per_cell = aggregate.Pyramid(n, m, m, device, dtype=level_dtype, slice_cells=0)
    per_slice = aggregate.Pyramid(n, m, m, device, dtype=level_dtype, slice_cells=m * m)  # every level below 0
    mixed = aggregate.Pyramid(n, m, m, device, dtype=level_dtype, slice_cells=100)  # the small levels only
    # one element a thread at every level, through the per-cell kernels
    grouped = aggregate.Pyramid(n, m, m, device, dtype=level_dtype, slice_cells=0, element_group=1)
    assert per_slice._per_slice(1) and not mixed._per_slice(1) and mixed._per_slice(mixed.levels - 1)
    assert per_cell.group == n and grouped.group == 1
    # the small levels a launch at a time, and in one launch
    cuda = device != "cpu"
    assert mixed.small_threads == (aggregate.SMALL_LEVEL_THREADS if cuda else 0) and per_cell.small_threads == 0
    assert mixed.first_small == 3 and per_slice.first_small == 1 and per_cell.first_small == per_cell.levels
    fused = [aggregate.Pyramid(n, m, m, device, dtype=level_dtype, slice_cells=cells, small_threads=threads)
             for cells in (100, m * m) for threads in ((32, 1024, 0) if cuda else (1,))]
    # and only the smaller of the levels run by slice in one launch (small_cells), the others a launch each
    below = [aggregate.Pyramid(n, m, m, device, dtype=level_dtype, slice_cells=m * m, small_threads=threads,
                               small_cells=small) for small in (30, 101) for threads in ((256,) if cuda else (1,))]
    assert [p.first_small for p in below] == [3, 2] and below[0]._per_slice(1)
    assert aggregate.Pyramid(n, m, m, device, slice_cells=m * m, small_threads=0, small_cells=30).first_small == 1
    # the costs addressed by offsets from each cell (DIRECT_LOADS), a level at a time and in one launch
    direct = [aggregate.Pyramid(n, m, m, device, dtype=level_dtype, slice_cells=100, small_threads=threads,
                                direct_loads=1 - per_cell.direct) for threads in ((0, 1024) if cuda else (0, 1))]
    ref = per_cell.run(cost, guide).numpy()
    for pyr in (per_slice, mixed, grouped, *fused, *direct, *below):
        out = pyr.run(cost, guide).numpy()
        if device == "cpu":
            np.testing.assert_array_equal(out, ref)
        else:  # another kernel: the compiler may contract the sums differently
            np.testing.assert_allclose(coststore.decode(out), coststore.decode(ref), rtol=1e-5, atol=1.5 / 256)
        for l in range(1, pyr.levels):
            if device == "cpu":
                np.testing.assert_array_equal(pyr.guides[l].numpy(), per_cell.guides[l].numpy())
            else:
                np.testing.assert_allclose(pyr.guides[l].numpy(), per_cell.guides[l].numpy(), rtol=1e-5, atol=1e-3)


def test_small_levels_refuse_parallel_threads_on_the_cpu():
    """On the CPU the threads of a launch run one after another, so the small levels' kernel takes one thread
    per element; more would read levels before they are written."""
    with pytest.raises(ValueError, match="small_threads must be 0 or 1, got 32"):
        aggregate.Pyramid(4, 40, 40, "cpu", slice_cells=100, small_threads=32)
    assert aggregate.Pyramid(4, 40, 40, "cpu", slice_cells=0, small_threads=32).small_threads == 0  # none small


def test_pyramid_element_group_divides_the_elements():
    """A reference's elements split into groups of the largest divisor up to ``element_group`` (0: one
    group), counted in words for fixed16x4; the CPU's default is one group."""
    for dtype, n, asked, group in ((wp.uint64, 32, 0, 8), (wp.uint64, 32, 4, 4), (wp.uint64, 32, 3, 2),
                                   (wp.uint64, 32, 12, 8), (wp.uint16, 32, 6, 4), (wp.uint16, 30, 4, 3),
                                   (wp.uint16, 30, 100, 30), (wp.uint16, 7, 6, 1)):
        pyr = aggregate.Pyramid(n, 16, 16, "cpu", dtype=dtype, element_group=asked, references=2)
        assert pyr.group == group, (dtype, n, asked)
        assert pyr._grouped(1, pyr._group(1)) == (2 * coststore.elements(n, dtype) // group, 8, 8)
    assert aggregate.Pyramid(32, 16, 16, "cpu", dtype=wp.uint64).group == 8


@pytest.mark.parametrize("slice_cells", [0, 100, 1 << 30])
def test_pyramid_of_stacked_references_equals_each_alone(device, rng, slice_cells):
    """Two references aggregated and selected in one pass (the stitcher's stacked arrays) give, for each,
    the volumes and distances of its pyramid alone: per cell, per slice at the small levels, or at every
    level, and in CPU row bands. The same kernels on the same values: equal to the bit."""
    dtype = wp.uint16
    n, m, R = 12, 29, 2
    inv_near, inv_far = 1 / 0.55, 1 / 100.0
    guides = rng.uniform(0, 255, size=(R, m, m, 3)).astype(np.float32)
    vertex = rng.uniform(0.5, n - 1.5, size=(R, m, m))
    cost = 2.0 * (np.arange(n)[None, :, None, None] - vertex[:, None]) ** 2 + rng.uniform(0, 6, size=(R, n, m, m))
    cost[1, :, :4, :4] = float(sweep.INVALID_COST)
    selected = rng.integers(-1, 3, size=(R, m, m)).astype(np.int32)
    valid = (rng.uniform(size=(R, m, m)) > 0.05).astype(np.uint8)
    stored = coststore.encode(cost.reshape(R * n, m, m), "fixed16")

    def arr(a, dt=None):
        a = np.ascontiguousarray(a)
        return wp.array(a, dtype=dt, device=device) if dt is not None else wp.array(a, device=device)

    both = aggregate.Pyramid(n, m, m, device, dtype=dtype, slice_cells=slice_cells, references=R)
    distance = wp.zeros((R, m, m), dtype=wp.float32, device=device)
    depth.aggregate_and_select(both, arr(stored, dtype), arr(guides, wp.vec3), arr(selected), arr(valid),
                               inv_near, inv_far, distance, row_bands=3)
    volumes = both.run(arr(stored, dtype), arr(guides, wp.vec3)).numpy()
    for r in range(R):
        part = slice(r * n, (r + 1) * n)
        alone = aggregate.Pyramid(n, m, m, device, dtype=dtype, slice_cells=slice_cells)
        d = wp.zeros((m, m), dtype=wp.float32, device=device)
        depth.aggregate_and_select(alone, arr(stored[part], dtype), arr(guides[r], wp.vec3), arr(selected[r]),
                                   arr(valid[r]), inv_near, inv_far, d)
        np.testing.assert_array_equal(distance.numpy()[r], d.numpy())
        alone_volume = alone.run(arr(stored[part], dtype), arr(guides[r], wp.vec3)).numpy()
        np.testing.assert_array_equal(volumes[part], alone_volume)
        for level in range(1, alone.levels):
            np.testing.assert_array_equal(both.guides[level].numpy()[r], alone.guides[level].numpy()[0])
    assert (distance.numpy()[1, :4, :4] == 0).all() and (distance.numpy() > 0).mean() > 0.5


@pytest.mark.parametrize("unpacked, packed", [("fixed16", "fixed16x4"), ("sqrt8", "sqrt8x4")])
def test_packed_storage_equals_unpacked(device, rng, unpacked, packed):
    """fixed16x4 (four candidates a uint64 word) gives fixed16's matching volume, pyramid levels,
    aggregated volume and distances, and sqrt8x4 (four 8-bit codes a uint32 word, its levels fixed16x4)
    sqrt8's (its levels fixed16): the matching in both orders and CPU row bands, the pyramid per cell and
    per element, two references stacked, the fused selection and the plain winner-takes-all, on odd grid
    sizes and with unseen cells. The same float32 arithmetic per candidate: equal to the bit on the CPU; on
    CUDA the compiler may contract each kernel's sums differently."""
    h = w = 21
    n, R = 8, 2
    inv_near, inv_far = 1 / 0.55, 1 / 100.0
    ref_img = rng.uniform(0, 255, size=(h, w + 8, 3))
    images = _stack([ref_img[:, :w], np.roll(ref_img, 2, axis=1)[:, :w]]).to(device)
    guide = wp.array(ref_img[:, :w].astype(np.float32), dtype=wp.vec3, device=device)
    yy, xx = np.mgrid[0:h, 0:w]
    uv = np.stack([np.stack([xx + 0.7 * i - 1.0, yy + 0.1 * i], axis=-1) for i in range(n)]).astype(np.float32)
    uv[3, 4, 5] = np.nan
    selected = np.ones((h, w), dtype=np.int32)
    selected[0, :3] = -1
    scale = sweep.pack_scale(w, h)
    sweep_uv = wp.array(sweep.pack_pixels(uv, scale), dtype=wp.uint32, device=device)
    sel = wp.array(selected, device=device)
    exact = device == "cpu"

    def same(a, b, what):
        if exact:
            np.testing.assert_array_equal(a, b, err_msg=what)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1.5 / 256, err_msg=what)

    volumes = {}
    for name in (unpacked, packed):
        dt = coststore.dtype_of(name)
        for order, bands_, direct in (("candidates", 1, 0), ("cells", 1, 0), ("candidates", 3, 0), ("cells", 2, 0),
                                      ("cells", 2, 1), ("candidates", 1, 1)):
            c = coststore.empty(n, h, w, dt, device)
            sweep.launch_matching(images, guide, sel, sweep_uv, 1.0 / scale, c, device, bands_, order, direct=direct)
            volumes[name, order, bands_, direct] = coststore.decode(c.numpy())
    ref = volumes[unpacked, "candidates", 1, 0]
    assert (ref[:, 0, :3] == float(sweep.INVALID_COST)).all() and ref[3, 4, 5] == float(sweep.INVALID_COST)
    assert 0 < np.median(ref) < 80
    for key, v in volumes.items():
        same(v, ref, f"matching {key}")
    with pytest.raises(ValueError, match="sweep grid has 8 candidates, the cost volume 4"):
        sweep.launch_matching(images, guide, sel, sweep_uv, 1.0,
                              coststore.empty(4, h, w, coststore.dtype_of(packed), device), device)

    # Two references' volumes stacked, each with its parabola and some unseen cells, through the pyramid.
    vertex = rng.uniform(0.5, n - 1.5, size=(R, h, w))
    cost = 2.0 * (np.arange(n)[None, :, None, None] - vertex[:, None]) ** 2 + rng.uniform(0, 6, size=(R, n, h, w))
    cost[1, :, :4, :4] = float(sweep.INVALID_COST)
    cost = cost.reshape(R * n, h, w)
    guides = wp.array(rng.uniform(0, 255, size=(R, h, w, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    planes_sel = wp.array(rng.integers(-1, 2, size=(R, h, w)).astype(np.int32), device=device)
    planes_val = wp.array((rng.uniform(size=(R, h, w)) > 0.05).astype(np.uint8), device=device)
    for slice_cells in (0, 40, 1 << 30):
        out = {}
        # the packed words indexed, and addressed by offsets from each cell (DIRECT_LOADS)
        for name, direct in ((unpacked, 0), (packed, 0), (packed, 1)):
            c = wp.array(coststore.encode(cost, name), dtype=coststore.dtype_of(name), device=device)
            pyr = aggregate.Pyramid(n, h, w, device, dtype=coststore.dtype_of(coststore.level_precision(name)),
                                    slice_cells=slice_cells, references=R, row_bands=2, direct_loads=direct)
            d = wp.zeros((R, h, w), dtype=wp.float32, device=device)
            depth.aggregate_and_select(pyr, c, guides, planes_sel, planes_val, inv_near, inv_far, d, row_bands=2)
            volume = pyr.run(c, guides)
            one = wp.zeros((R, h, w), dtype=wp.float32, device=device)  # winner-takes-all of the volume
            wp.launch(depth.winner_takes_all, dim=(R, h, w), device=device,
                      inputs=[volume, c, planes_sel, planes_val, inv_near, inv_far], outputs=[one])
            out[name, direct] = ([coststore.decode(l.numpy()) for l in pyr.costs[1:]],
                                 coststore.decode(volume.numpy()), d.numpy(), one.numpy())
        a = out[unpacked, 0]
        for direct in (0, 1):
            b = out[packed, direct]
            for l, (x, y) in enumerate(zip(a[0], b[0])):
                same(y, x, f"level {l + 1}, slice_cells {slice_cells}, direct {direct}")
            same(b[1], a[1], f"aggregated volume, slice_cells {slice_cells}, direct {direct}")
            for x, y, what in ((a[2], b[2], "fused selection"), (a[3], b[3], "winner-takes-all")):
                if exact:
                    np.testing.assert_array_equal(y, x, err_msg=f"{what}, direct {direct}")
                else:
                    assert np.mean(np.abs(y - x) <= 1e-4 * x + 1e-6) > 0.99, f"{what}, direct {direct}"
        assert (a[2][1, :4, :4] == 0).all() and (a[2] > 0).mean() > 0.5
    with pytest.raises(ValueError, match=f"{packed} packs 4 candidates to a word.*multiple of 4"):
        coststore.empty(6, h, w, coststore.dtype_of(packed), device)
    with pytest.raises(ValueError, match="multiple of 4"):
        aggregate.Pyramid(6, h, w, device, dtype=wp.uint64)
    pyr = aggregate.Pyramid(n, h, w, device, dtype=wp.uint64)
    with pytest.raises(ValueError, match="both must be packed or neither"):
        pyr.run(wp.zeros((n, h, w), dtype=coststore.dtype_of(unpacked), device=device), guide)


def test_pyramid_refuses_inputs_of_another_shape(device):
    pyr = aggregate.Pyramid(4, 16, 16, device, references=2)
    good_cost = wp.zeros((8, 16, 16), dtype=wp.float32, device=device)
    good_guide = wp.zeros((2, 16, 16), dtype=wp.vec3, device=device)
    with pytest.raises(ValueError, match=r"2 reference\(s\) of 4 slices of 16x16"):
        pyr.run(wp.zeros((4, 16, 16), dtype=wp.float32, device=device), good_guide)
    with pytest.raises(ValueError, match="guides"):
        pyr.run(good_cost, wp.zeros((16, 16), dtype=wp.vec3, device=device))
    planes = wp.zeros((2, 16, 16), dtype=wp.int32, device=device)
    with pytest.raises(ValueError, match="distance must be"):
        depth.aggregate_and_select(pyr, good_cost, good_guide, planes,
                                   wp.zeros((2, 16, 16), dtype=wp.uint8, device=device), 1.0, 0.1,
                                   wp.zeros((16, 16), dtype=wp.float32, device=device))
    with pytest.raises(ValueError, match="at least one reference"):
        aggregate.Pyramid(4, 16, 16, device, references=0)


@pytest.mark.parametrize("min_size", [4, 64])
def test_selection_makes_the_panorama_vertices(device, rng, min_size):
    """``aggregate_and_select`` with ``vertices``: each cell's panorama vertex from its distance, by the fused
    selection's own pass (VERTICES_IN_SELECTION) or by ``equirect.reference_vertices`` after it (and where the
    pyramid has one level, min_size 64): the same distances as without, the same vertices as the kernel gives
    from them, to the bit on the CPU, and those against a float64 reference (every direction of the sphere,
    cells with no distance (0, 0, 0)); a mismatched target is refused."""
    h = w = 23
    n, R, W, H = 8, 2, 64, 32
    inv_near, inv_far = 1 / 0.55, 1 / 100.0
    vertex = rng.uniform(0.5, n - 1.5, size=(R, h, w))
    cost = 2.0 * (np.arange(n)[None, :, None, None] - vertex[:, None]) ** 2 + rng.uniform(0, 6, size=(R, n, h, w))
    cost[1, :, :4, :4] = float(sweep.INVALID_COST)
    c = wp.array(coststore.encode(cost.reshape(R * n, h, w), "fixed16x4"), dtype=wp.uint64, device=device)
    guides = wp.array(rng.uniform(0, 255, size=(R, h, w, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    sel = wp.array(rng.integers(-1, 2, size=(R, h, w)).astype(np.int32), device=device)
    val = wp.array((rng.uniform(size=(R, h, w)) > 0.05).astype(np.uint8), device=device)
    o = rng.normal(0, 0.05, size=(R, h, w, 3))
    d = rng.normal(size=(R, h, w, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    angles = rng.uniform(-np.pi, np.pi, size=(R, 3))
    Rs = np.stack([_rotation(a) for a in angles])
    ts = rng.normal(0, 0.1, size=(R, 3))
    centre = rng.normal(0, 0.02, size=3)
    rays = [wp.array(a.astype(np.float32), dtype=wp.vec3, device=device) for a in (o, d)]
    poses = [wp.array(Rs.astype(np.float32), dtype=wp.mat33, device=device),
             wp.array(ts.astype(np.float32), dtype=wp.vec3, device=device)]
    pyr = aggregate.Pyramid(n, h, w, device, dtype=wp.uint64, min_size=min_size, references=R)
    plain = wp.zeros((R, h, w), dtype=wp.float32, device=device)
    depth.aggregate_and_select(pyr, c, guides, sel, val, inv_near, inv_far, plain)
    want = wp.zeros((R, h, w), dtype=wp.vec3, device=device)
    wp.launch(equirect.reference_vertices, dim=(R, h, w), device=device,
              inputs=[plain, *rays, *poses, wp.vec3(*centre.astype(np.float32)), W, H], outputs=[want])
    dist = plain.numpy()
    assert (dist == 0).mean() > 0.05 and (dist > 0).mean() > 0.5
    # the float64 reference of the vertices
    p = np.einsum("rij,rhwj->rhwi", Rs, o + dist[..., None] * d) + ts[:, None, None] - centre
    lon = np.arctan2(p[..., 0], p[..., 2])
    lat = np.arctan2(-p[..., 1], np.hypot(p[..., 0], p[..., 2]))
    ref = np.stack([(lon + np.pi) / (2 * np.pi) * W - 0.5, (np.pi / 2 - lat) / np.pi * H - 0.5,
                    np.linalg.norm(p, axis=-1)], axis=-1)
    got = want.numpy()
    has = dist > 0
    assert (got[~has] == 0).all()
    seam = np.abs(np.abs(lon) - np.pi) < 1e-4  # a column either side of the longitude seam
    np.testing.assert_allclose(got[has & ~seam], ref[has & ~seam], rtol=1e-5, atol=2e-4)
    for fused in (1, 0):
        saved = depth.VERTICES_IN_SELECTION
        depth.VERTICES_IN_SELECTION = fused
        try:
            dd = wp.zeros((R, h, w), dtype=wp.float32, device=device)
            vv = wp.array(np.full((R, h, w, 3), np.nan, np.float32), dtype=wp.vec3, device=device)
            depth.aggregate_and_select(pyr, c, guides, sel, val, inv_near, inv_far, dd,
                                       vertices=(*rays, *poses, wp.vec3(*centre.astype(np.float32)), W, H, vv))
        finally:
            depth.VERTICES_IN_SELECTION = saved
        np.testing.assert_array_equal(dd.numpy(), dist, err_msg=f"distances, fused {fused}")
        if device == "cpu":
            np.testing.assert_array_equal(vv.numpy(), got, err_msg=f"vertices, fused {fused}")
        else:  # another kernel: the compiler may contract the point's arithmetic differently
            np.testing.assert_allclose(vv.numpy(), got, rtol=1e-5, atol=1e-4, err_msg=f"vertices, fused {fused}")
    with pytest.raises(ValueError, match="the vertices need rays and vertices"):
        depth.aggregate_and_select(pyr, c, guides, sel, val, inv_near, inv_far, plain,
                                   vertices=(*rays, *poses, wp.vec3(0.0), W, H, want[0]))


def _rotation(a):
    """The rotation of Euler angles a (x, then y, then z)."""
    cx, cy, cz = np.cos(a)
    sx, sy, sz = np.sin(a)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def test_small_levels_indexed_give_the_same_volumes(device, rng):
    """The downsamplings into the levels run by slice, indexed and clamped (SMALL_DOWN_BY_OFFSETS 0) or by
    offsets where the neighbours lie inside (1): the same levels, aggregated volume and distances."""
    h, w, n, R = 37, 29, 8, 2
    cost = rng.uniform(0, 60, size=(R * n, h, w)).astype(np.float32)
    c = wp.array(coststore.encode(cost, "fixed16x4"), dtype=wp.uint64, device=device)
    guides = wp.array(rng.uniform(0, 255, size=(R, h, w, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    out = {}
    for by_offsets in (1, 0):
        saved = aggregate.SMALL_DOWN_BY_OFFSETS
        aggregate.SMALL_DOWN_BY_OFFSETS = by_offsets
        try:
            pyr = aggregate.Pyramid(n, h, w, device, dtype=wp.uint64, slice_cells=200, references=R)
            assert 1 < pyr.first_small < pyr.levels - 1  # levels of both kinds
            volume = pyr.run(c, guides).numpy().copy()
            # copies: the small levels are views of the pyramid's buffers, freed with it
            out[by_offsets] = [l.numpy().copy() for l in pyr.costs[1:]] + [volume]
        finally:
            aggregate.SMALL_DOWN_BY_OFFSETS = saved
    for a, b in zip(out[1], out[0]):
        _assert_same_volume(a, b, device)
