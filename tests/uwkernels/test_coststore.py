"""Cost storage (uwkernels.coststore): the kernels' stores and loads against the NumPy twins."""

from typing import Any

import numpy as np
import pytest
import warp as wp

from uwkernels import coststore, sweep


@wp.kernel
def _round_trip(src: wp.array3d(dtype=wp.float32), stored: wp.array3d(dtype=Any), back: wp.array3d(dtype=wp.float32)):
    """One thread per element of the stored volume: its candidates stored as one element, loaded back."""
    k, y, x = wp.tid()
    per = coststore.element_slices(stored)
    v = wp.vec4(0.0)
    for j in range(coststore.PACK):
        if j < per:
            v[j] = src[k * per + j, y, x]
    coststore.store_element(stored, k, y, x, v)
    e = coststore.load_element(stored, k, y, x)
    for j in range(coststore.PACK):
        if j < per:
            back[k * per + j, y, x] = e[j]


@wp.kernel
def _load_each(stored: wp.array3d(dtype=Any), back: wp.array3d(dtype=wp.float32)):
    """One thread per candidate: ``load_cost``."""
    i, y, x = wp.tid()
    back[i, y, x] = coststore.load_cost(stored, i, y, x)


@pytest.mark.parametrize("precision", sorted(coststore.PRECISIONS))
def test_store_and_load_match_numpy(device, rng, precision):
    """Random costs over the whole 0-255 range, the invalid cost, the ends of the range and values beyond
    it: the kernel stores what ``encode`` gives and loads what ``decode`` gives; a 16-bit fixed-point
    cost is within half a step (1/512) of the float32 one on [0, 256), clamped outside it; an 8-bit
    square-root cost within half a step of its square root (1/32) on [0, 254], clamped outside it."""
    v = rng.uniform(0, 255, size=(8, 17, 29)).astype(np.float32)
    edges = [0.0, 1e-6, 1 / 512, 3 / 512, float(sweep.INVALID_COST), 255.0, 255.998, 256.5, 400.0, -3.0]
    v[0, 0, :len(edges)] = edges
    src = wp.array(v, device=device)
    dtype = coststore.dtype_of(precision)
    stored = coststore.empty(v.shape[0], *v.shape[1:], dtype, device)
    assert coststore.slice_count(stored) == v.shape[0]
    back = wp.zeros(v.shape, dtype=wp.float32, device=device)
    each = wp.zeros(v.shape, dtype=wp.float32, device=device)
    wp.launch(_round_trip, dim=stored.shape, inputs=[src], outputs=[stored, back], device=device)
    wp.launch(_load_each, dim=v.shape, inputs=[stored], outputs=[each], device=device)
    enc = coststore.encode(v, precision)
    assert enc.dtype == stored.numpy().dtype
    np.testing.assert_array_equal(stored.numpy(), enc)
    np.testing.assert_array_equal(back.numpy(), coststore.decode(enc))
    np.testing.assert_array_equal(each.numpy(), back.numpy())
    if precision in ("fixed16x4", "sqrt8x4"):  # fixed16's or sqrt8's codes, packed
        np.testing.assert_array_equal(coststore.unpack(stored.numpy()), coststore.encode(v, precision[:-2]))
        np.testing.assert_array_equal(back.numpy(), coststore.decode(coststore.encode(v, precision[:-2])))
    b = back.numpy()
    assert b[0, 0, 4] == float(sweep.INVALID_COST)  # the invalid cost is exact in every storage
    inside = (v >= 0) & (v < 256 - 1 / 512)
    err = np.abs(b - v)[inside]
    if precision == "single":
        assert err.max() == 0
    elif precision == "half":
        assert (err <= np.abs(v[inside]) * 2.0**-11 + 1e-7).all()
    elif precision in ("sqrt8", "sqrt8x4"):
        top = (255 / coststore.SQRT_STEPS) ** 2  # code 255: 254.00390625
        inside = (v >= 0) & (v <= top)
        root_err = np.abs(np.sqrt(b[inside]) - np.sqrt(v[inside]))
        assert root_err.max() <= 0.5 / coststore.SQRT_STEPS + 1e-6
        # so the cost's error grows as its square root: at most sqrt(c) / 16 + 1 / 1024
        assert (np.abs(b - v)[inside] <= np.sqrt(v[inside]) / coststore.SQRT_STEPS + 1 / 1024 + 1e-5).all()
        assert b[0, 0, 9] == 0.0 and b[0, 0, 8] == b[0, 0, 5] == top  # clamped below and above
    else:
        assert err.max() <= 0.5 / coststore.FIXED_STEPS + 1e-5
        assert b[0, 0, 9] == 0.0 and b[0, 0, 8] == pytest.approx(65535 / 256)  # clamped below and above
        # above a cost of 4 the fixed-point step is finer than float16's
        big = v[inside] > 8
        half_err = np.abs(v[inside][big].astype(np.float16).astype(np.float32) - v[inside][big])
        assert err[big].mean() < 0.5 * half_err.mean()


@pytest.mark.parametrize("precision", ["fixed16", "sqrt8", "fixed16x4", "sqrt8x4"])
def test_every_code_boundary_stores_as_numpy(device, rng, precision):
    """Every code's rounding boundary, exactly and one float either side (a cost whose code is rounded half up:
    (k - 1/2) / 256, or ((k - 1/2) / 16)^2 in the root), NaN, both infinities, zeros of either sign and the
    smallest subnormal store as ``encode`` gives them (the clamped y = root * steps + 1/2 truncated; NaN clamps
    to 0 on every device): k at a boundary and above it; below it k - 1, or k where
    y rounds up to k in float32 (float64 reference); NaN and below zero 0, above the range the top code."""
    codes = np.arange(1, 65536 if precision.startswith("fixed16") else 256, dtype=np.float64)
    if precision.startswith("fixed16"):
        ties = ((codes - 0.5) / coststore.FIXED_STEPS).astype(np.float32)
    else:
        ties = (((codes - 0.5) / coststore.SQRT_STEPS) ** 2).astype(np.float32)
    exact = (codes - 0.5) / coststore.FIXED_STEPS if precision.startswith("fixed16") else \
        ((codes - 0.5) / coststore.SQRT_STEPS) ** 2
    assert np.array_equal(ties.astype(np.float64), exact)  # the boundaries are exact in float32
    below = np.nextafter(ties, np.float32(-np.inf))
    above = np.nextafter(ties, np.float32(np.inf))
    edges = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-45, -1e-45, 1e30, -1e30], dtype=np.float32)
    v = np.concatenate([ties, below, above, edges])
    v = np.concatenate([v, np.zeros((-len(v)) % 64, np.float32)])
    v = rng.permutation(v).reshape(4, 16, -1)
    dtype = coststore.dtype_of(precision)
    stored = coststore.empty(v.shape[0], *v.shape[1:], dtype, device)
    back = wp.zeros(v.shape, dtype=wp.float32, device=device)
    wp.launch(_round_trip, dim=stored.shape, inputs=[wp.array(v, device=device)], outputs=[stored, back],
              device=device)
    enc = coststore.encode(v, precision)
    np.testing.assert_array_equal(stored.numpy(), enc)
    flat = coststore.unpack(enc) if precision.endswith("x4") else enc
    top = 65535 if precision.startswith("fixed16") else 255
    by_value = {float(c): int(k) for c, k in zip(v.reshape(-1), flat.reshape(-1)) if not np.isnan(c)}
    steps = coststore.FIXED_STEPS if precision.startswith("fixed16") else coststore.SQRT_STEPS
    root = below if precision.startswith("fixed16") else np.sqrt(below)  # float32's correctly rounded root
    rounds_up = (root.astype(np.float64) * steps + 0.5).astype(np.float32) >= codes
    # the float32 sum reaches the code only for the smallest fixed16 codes, and for about 2 in 5 sqrt8 codes, whose
    # root halves the one float's step below the boundary
    assert rounds_up.mean() < (0.01 if precision.startswith("fixed16") else 0.5)
    assert all(by_value[float(t)] == int(k) and by_value[float(a)] == int(k) and by_value[float(b)] == int(k) - 1 + u
               for t, a, b, k, u in zip(ties, above, below, codes, rounds_up))
    nan_codes = flat.reshape(-1)[np.isnan(v.reshape(-1))]
    assert nan_codes.size == 1 and nan_codes[0] == 0
    big = float(np.float32(1e30))
    assert by_value[np.inf] == top and by_value[big] == top and by_value[-np.inf] == 0 and by_value[-big] == 0
    assert by_value[0.0] == 0 and by_value[float(np.float32(1e-45))] == 0


def test_every_fixed16_code_decodes_exactly(device, rng):
    """All 65536 fixed16 codes, alone (uint16) and in each of a fixed16x4 word's four places (shuffled, so
    that every place holds every code once), load as code / 256 exactly (float64 reference), over the whole
    range of the codes."""
    codes = np.arange(1 << 16, dtype=np.uint16)
    exact = codes.astype(np.float64) / 256.0
    single = wp.array(codes.reshape(1, 256, 256), dtype=wp.uint16, device=device)
    each = wp.zeros((1, 256, 256), dtype=wp.float32, device=device)
    wp.launch(_load_each, dim=each.shape, inputs=[single], outputs=[each], device=device)
    np.testing.assert_array_equal(each.numpy().reshape(-1).astype(np.float64), exact)
    places = np.stack([rng.permutation(codes) for _ in range(coststore.PACK)])  # (4, 65536)
    words = wp.array(coststore.pack(places.reshape(4, 256, 256)), dtype=wp.uint64, device=device)
    back = wp.zeros((4, 256, 256), dtype=wp.float32, device=device)
    wp.launch(_load_each, dim=back.shape, inputs=[words], outputs=[back], device=device)
    np.testing.assert_array_equal(back.numpy().reshape(4, -1).astype(np.float64), places.astype(np.float64) / 256.0)


def test_every_sqrt8_code_decodes_exactly(device, rng):
    """All 256 sqrt8 codes, alone (uint8) and in each of a sqrt8x4 word's four places (shuffled), load as
    (code / 16)^2 exactly (float64 reference); each code's cost stores back as the same code, alone and
    packed; candidate 4k + j of a sqrt8x4 volume sits in bits 8j of word k."""
    codes = np.arange(256, dtype=np.uint8)
    exact = (codes.astype(np.float64) / 16.0) ** 2
    places = np.stack([rng.permutation(codes) for _ in range(coststore.PACK)]).reshape(4, 16, 16)
    words = coststore.pack(places)
    assert words.dtype == np.uint32 and words.shape == (1, 16, 16)
    assert int(words[0, 3, 5]) >> 16 & 0xFF == int(places[2, 3, 5])
    assert np.array_equal(coststore.unpack(words), places)
    for stored, want in ((codes.reshape(1, 16, 16), exact.reshape(1, 16, 16)),
                         (words, (places.astype(np.float64) / 16.0) ** 2)):
        arr = wp.array(stored, dtype=wp.uint8 if stored.dtype == np.uint8 else wp.uint32, device=device)
        each = wp.zeros(want.shape, dtype=wp.float32, device=device)
        wp.launch(_load_each, dim=each.shape, inputs=[arr], outputs=[each], device=device)
        np.testing.assert_array_equal(each.numpy().astype(np.float64), want)
        again = wp.empty_like(arr)
        back = wp.zeros(want.shape, dtype=wp.float32, device=device)
        wp.launch(_round_trip, dim=arr.shape, inputs=[each], outputs=[again, back], device=device)
        np.testing.assert_array_equal(again.numpy(), stored)


def test_pack_round_trip_and_bit_order(rng):
    """Candidate 4k + j of a fixed16x4 volume sits in bits 16j of word k; ``unpack`` inverts ``pack``; a
    volume, a view of a reference's candidates and a stacked volume count their candidates; a number of
    candidates that fills no whole word is refused, naming the multiple."""
    codes = rng.integers(0, 65536, size=(8, 5, 3), dtype=np.uint16)
    words = coststore.pack(codes)
    assert words.shape == (2, 5, 3) and words.dtype == np.uint64
    assert np.array_equal(coststore.unpack(words), codes)
    assert int(words[1, 2, 1]) >> 32 & 0xFFFF == int(codes[6, 2, 1])
    volume = coststore.empty(12, 5, 3, wp.uint64, "cpu")
    assert volume.shape == (3, 5, 3) and coststore.slice_count(volume) == 12
    assert coststore.candidate_view(volume, 4, 8).shape == (2, 5, 3)
    assert coststore.empty(3, 5, 3, wp.uint16, "cpu").shape == (3, 5, 3)
    for bad in (lambda: coststore.pack(codes[:6]), lambda: coststore.empty(6, 5, 3, wp.uint64, "cpu"),
                lambda: coststore.candidate_view(volume, 2, 4)):
        with pytest.raises(ValueError, match="multiple of 4"):
            bad()


def test_unknown_precision_is_named():
    with pytest.raises(ValueError, match="fixed16"):
        coststore.dtype_of("double")


def test_command_line_names_agree_with_the_storages():
    """The command line names the storages, samplers and matching layouts without importing Warp: the same
    names and default storage, and every device's kernel choices among those names."""
    from pipeline import argtypes
    from pipeline.stitching.stitcher import DEVICE_KERNEL_DEFAULTS

    assert argtypes.COST_PRECISIONS == tuple(coststore.PRECISIONS)
    assert argtypes.DEFAULT_COST_PRECISION == coststore.DEFAULT_PRECISION
    assert argtypes.CUDA_COST_PRECISION == coststore.CUDA_PRECISION
    assert coststore.default_precision(32) == coststore.default_precision(64) == "fixed16x4"
    assert coststore.default_precision(32, cuda=True) == coststore.default_precision(64, cuda=True) == "sqrt8x4"
    assert coststore.default_precision(30) == coststore.default_precision(30, cuda=True) == "fixed16"
    assert coststore.UNPACKED_DEFAULT == "fixed16"
    text = argtypes.COST_PRECISION_DEFAULT_TEXT
    assert "fixed16x4 on the CPU" in text and "sqrt8x4 on CUDA" in text and "fixed16 otherwise" in text
    from uwkernels import sample, sweep

    assert argtypes.IMAGE_PRECISIONS == tuple(sample.IMAGE_PRECISIONS)
    assert argtypes.SAMPLERS == sample.SAMPLERS
    assert argtypes.MATCHING_ORDERS == sweep.MATCHING_ORDERS
    assert set(DEVICE_KERNEL_DEFAULTS) == {"cpu", "cuda"}
    for choice in DEVICE_KERNEL_DEFAULTS.values():
        assert choice["image_precision"] in argtypes.IMAGE_PRECISIONS
        assert choice["sampler"] in argtypes.SAMPLERS and choice["matching_order"] in argtypes.MATCHING_ORDERS


def test_addressing_by_offsets_only_where_asked_and_contiguous(monkeypatch):
    whole = coststore.empty(8, 6, 5, wp.uint16, "cpu")
    part = coststore.candidate_view(whole, 2, 4)  # a candidate range: contiguous planes
    strided = whole[:, ::2]  # every other row: not contiguous
    assert part.is_contiguous and not strided.is_contiguous
    assert coststore.addressing(1, whole, part) == 1 and coststore.addressing(1) == 1
    assert coststore.addressing(1, whole, strided) == 0 and coststore.addressing(0, whole) == 0
    for default in (0, 1):
        monkeypatch.setattr(coststore, "DIRECT_LOADS", default)
        assert coststore.addressing(None, whole) == default
