"""Storage of the matching cost volume and its pyramid: float32, float16, 16-bit fixed point, or an 8-bit
square-root code for the matching volume.

Costs are mean absolute colour differences on the 0-255 scale (``sweep.INVALID_COST`` = 100 for a
candidate no camera sees), always computed and aggregated in float32; only their storage changes:

- ``single``: float32 (4 bytes);
- ``half``: float16 (2 bytes), a relative step of 2^-11: 1/64 of a colour level at 16-32 and 1/16 at
  64-128, where the costs of poorly matched cells (raw, unbalanced cameras) lie;
- ``fixed16``: uint16 counting 1/256 of a colour level over [0, 256) (2 bytes), rounded to nearest: an
  absolute step of 1/256 everywhere, as fine as float16 at a cost of 4 and finer above it;
- ``sqrt8``: the matching volume (the pyramid's level 0) as uint8 s = round(16 sqrt(c)) over [0, 254]
  (1 byte; c = (s / 16)^2, exact in float32; the invalid cost is code 160), the coarse levels in
  ``fixed16``. The step grows with the cost, about sqrt(c) / 8: 1/8 of a colour level at a cost of 1,
  1/2 at 16, 1 at 64, where a raw cell's cost is noise of that order; the coarse levels average many cells
  and keep fixed16's finer absolute step. The matching volume is the largest array of the frame (written
  by the matching, read by the first downsampling and by the selection): 1 byte a cost instead of 2.

``load_cost(array, i, y, x)`` and ``store_cost(array, i, y, x, value)`` are overloaded on the array's
dtype, so one generic kernel serves every storage. ``dtype_of`` gives the matching volume's storage,
``level_precision`` names the coarse levels'.
"""

from typing import Any

import numpy as np
import warp as wp

FIXED_STEPS = wp.constant(256.0)  # fixed16 steps per colour level
_FIXED_MAX = wp.constant(65535.0)
SQRT_STEPS = wp.constant(16.0)  # sqrt8 steps per unit of sqrt(cost): a power of two, so decoding is exact
_SQRT_MAX = wp.constant(255.0)

PRECISIONS = {"single": wp.float32, "half": wp.float16, "fixed16": wp.uint16, "sqrt8": wp.uint8}
# The coarse levels' storage where it differs from the matching volume's.
_LEVEL_PRECISION = {"sqrt8": "fixed16"}
DEFAULT_PRECISION = "fixed16"  # every stitching metric within 0.6 % of float32 (profiling/PERFORMANCE.md)
# Kernels with one thread per cell that loop over the cell's N slices (the matching by cell, the pyramid's
# per-cell levels, the selection) take them this many at a time: a group's loads are all issued before the
# first of its values is used, so that a thread keeps a group's loads in flight instead of waiting on each
# slice's in turn (memory-level parallelism). Each slice's value is computed as it would be alone: the
# volumes do not change. A module-level int, so that the group's loops are unrolled. Measured on an H100
# (published frame, captured graph; profiling/results/2026-12-21-h100): 1 (one slice at a time) 2.13 ms,
# 2 2.16, 8 2.73; the level-1 downsampling alone 0.22 ms at 1 against 0.57 at 8 (the registers a group
# holds probably cost more than the loads in flight gain), so the default is 1.
SLICE_GROUP = 1


def dtype_of(precision: str):
    """The Warp dtype storing the matching volume of ``precision`` (a name of ``PRECISIONS``)."""
    try:
        return PRECISIONS[precision]
    except KeyError:
        raise ValueError(f"cost precision must be one of {', '.join(PRECISIONS)}, got {precision!r}") from None


def level_precision(precision: str) -> str:
    """The storage of the pyramid's coarse levels (``aggregate.Pyramid``'s dtype) under ``precision``."""
    dtype_of(precision)  # raises with the valid names
    return _LEVEL_PRECISION.get(precision, precision)


@wp.func
def load_cost(a: wp.array3d(dtype=wp.float32), i: int, y: int, x: int):
    return a[i, y, x]


@wp.func
def load_cost(a: wp.array3d(dtype=wp.float16), i: int, y: int, x: int):
    return float(a[i, y, x])


@wp.func
def fixed16_value(code: wp.uint16):
    """The cost a fixed16 code stands for."""
    return float(code) * (1.0 / FIXED_STEPS)


@wp.func
def fixed16_code(v: float):
    """The fixed16 code of cost v (rounded to nearest, clamped to the code's range)."""
    return wp.uint16(wp.clamp(v * FIXED_STEPS + 0.5, 0.0, _FIXED_MAX))


@wp.func
def load_cost(a: wp.array3d(dtype=wp.uint16), i: int, y: int, x: int):
    return fixed16_value(a[i, y, x])


@wp.func
def load_cost(a: wp.array3d(dtype=wp.uint8), i: int, y: int, x: int):
    q = float(a[i, y, x]) * (1.0 / SQRT_STEPS)
    return q * q


@wp.func
def store_cost(a: wp.array3d(dtype=wp.float32), i: int, y: int, x: int, v: float):
    a[i, y, x] = v


@wp.func
def store_cost(a: wp.array3d(dtype=wp.float16), i: int, y: int, x: int, v: float):
    a[i, y, x] = wp.float16(v)


@wp.func
def store_cost(a: wp.array3d(dtype=wp.uint16), i: int, y: int, x: int, v: float):
    a[i, y, x] = fixed16_code(v)


@wp.func
def store_cost(a: wp.array3d(dtype=wp.uint8), i: int, y: int, x: int, v: float):
    a[i, y, x] = wp.uint8(wp.clamp(wp.sqrt(wp.max(v, 0.0)) * SQRT_STEPS + 0.5, 0.0, _SQRT_MAX))


@wp.func
def store_group(a: wp.array3d(dtype=Any), first: int, count: int, y: int, x: int,
                values: wp.types.vector(length=SLICE_GROUP, dtype=wp.float32)):
    """Slices first .. first + count - 1 of cell (y, x) from a group's values (those of a last group beyond
    the volume's ``count`` slices are dropped): the stores of a SLICE_GROUP loop."""
    for j in range(SLICE_GROUP):
        if j < count:
            store_cost(a, first + j, y, x, values[j])


def encode(values: np.ndarray, precision: str) -> np.ndarray:
    """NumPy twin of ``store_cost``: float costs as stored in ``precision``."""
    dtype_of(precision)  # raises with the valid names
    v = np.asarray(values, dtype=np.float32)
    if precision == "fixed16":
        return np.clip(np.floor(v * np.float32(FIXED_STEPS) + np.float32(0.5)), 0, _FIXED_MAX).astype(np.uint16)
    if precision == "sqrt8":
        code = np.sqrt(np.maximum(v, np.float32(0))) * np.float32(SQRT_STEPS) + np.float32(0.5)
        return np.clip(np.floor(code), 0, _SQRT_MAX).astype(np.uint8)
    return v.astype(np.float16 if precision == "half" else np.float32)  # astype copies


def decode(stored: np.ndarray) -> np.ndarray:
    """NumPy twin of ``load_cost``: stored costs (float32, float16, fixed16 uint16 or sqrt8 uint8) as
    float32."""
    s = np.asarray(stored)
    if s.dtype == np.uint8:
        q = s.astype(np.float32) * np.float32(1.0 / SQRT_STEPS)
        return q * q
    if s.dtype == np.uint16:
        return s.astype(np.float32) * np.float32(1.0 / FIXED_STEPS)
    return s.astype(np.float32)
