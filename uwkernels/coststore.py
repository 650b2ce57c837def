"""Storage of the matching cost volume and its pyramid: float32, float16, 16-bit fixed point (one candidate
to an element, or four packed in a 64-bit word), or an 8-bit square-root code for the matching volume (one
candidate to an element, or four packed in a 32-bit word).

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
- ``fixed16x4``: fixed16's codes, four candidates of a cell packed in one uint64 word (candidate 4k + j in
  bits 16j of word k), so that a cell's kernel loads and stores four costs at a time; the same values as
  fixed16, bit for bit. Needs a multiple of four candidates; the coarse levels are packed too.
- ``sqrt8x4``: sqrt8's codes, four candidates of a cell packed in one uint32 word (candidate 4k + j in bits
  8j of word k), the coarse levels in ``fixed16x4``: the same values as sqrt8, bit for bit, with fixed16x4's
  one load or store for four costs, and half its bytes in the matching volume. Needs a multiple of four
  candidates.

A volume of N candidates over an h x w grid is an (N / S, h, w) array of elements, S = the candidates an
element holds (4 for fixed16x4, 1 otherwise; ``element_slices``); R references' volumes are stacked on
the first axis, reference r's elements [r * N / S, (r + 1) * N / S). In kernels, ``load_element`` and
``store_element`` move one element (its S costs, in the first S entries of a ``wp.vec4``), and
``load_cost(array, i, y, x)`` reads candidate i; ``store_cost`` writes one candidate of a one-candidate
storage. All are overloaded on the array's dtype, so one generic kernel serves every storage. On the host,
``empty`` allocates a volume, ``slice_count`` and ``candidate_view`` read its candidates, ``dtype_of`` gives
the matching volume's storage, ``level_precision`` names the coarse levels'.
"""

from typing import Any

import numpy as np
import warp as wp

FIXED_STEPS = wp.constant(256.0)  # fixed16 steps per colour level
_FIXED_MAX = wp.constant(65535.0)
SQRT_STEPS = wp.constant(16.0)  # sqrt8 steps per unit of sqrt(cost): a power of two, so decoding is exact
_SQRT_MAX = wp.constant(255.0)

# 1: the kernels that read or write many elements around one cell (the matching, the pyramid, the fused
# selection) address them by offsets from one address (a row, a plane, an element: ``element_address``),
# in place of the index arithmetic of each ``a[k, y, x]`` (Warp's indexing wraps negative indices and
# multiplies in 64 bits per axis: about eight integer instructions a load); contiguous arrays only (the
# others indexed whatever this says). The same values to the bit on the CPU (test_sweep). 0: every access
# indexed. The default of ``Pyramid(direct_loads=...)`` and ``sweep.launch_matching(direct=...)`` on every
# device. Each kernel is compiled for one addressing (``aggregate.downsample_cost[direct]``). H200, the
# choice then a kernel argument: published frame 1.306 ms against 1.338, full 1.825 against 1.886
# (profiling/results/2026-12-23-h200).
DIRECT_LOADS = 1
PRECISIONS = {"single": wp.float32, "half": wp.float16, "fixed16": wp.uint16, "sqrt8": wp.uint8,
              "fixed16x4": wp.uint64, "sqrt8x4": wp.uint32}
PACK = 4  # candidates per packed word (fixed16x4's uint64, sqrt8x4's uint32); every element's costs fit a wp.vec4
# The packed storages and the one-candidate storage whose codes each packs.
PACKED = {"fixed16x4": "fixed16", "sqrt8x4": "sqrt8"}
PACKED_DTYPES = tuple(PRECISIONS[p] for p in PACKED)
# The coarse levels' storage where it differs from the matching volume's: a packed volume's levels are packed
# too (a level's elements must hold the candidates of the volume's).
_LEVEL_PRECISION = {"sqrt8": "fixed16", "sqrt8x4": "fixed16x4"}
# The default storage: fixed16's codes (every stitching metric within 0.6 % of float32,
# profiling/PERFORMANCE.md), packed four candidates to a word where the candidates fill whole words
# (published frame on an H100 1.78 ms packed against 2.16 ms unpacked, profiling/results/2026-12-21-h100-packed).
DEFAULT_PRECISION = "fixed16x4"
UNPACKED_DEFAULT = "fixed16"  # the default where the candidates do not fill whole words
# The default on CUDA where the candidates fill whole words: sqrt8's codes, packed. On an H200 the published frame
# 1.104 -> 1.090 ms and the full 1.485 -> 1.446 ms against fixed16x4, every stitching metric as close to float32's
# as fixed16x4's (profiling/results/2026-12-24-h200-fusions). The CPU keeps fixed16x4: its square roots cost
# more there than the bytes they save, and sqrt8's rarest error shares at the CPU's small scales move more.
CUDA_PRECISION = "sqrt8x4"


def dtype_of(precision: str):
    """The Warp dtype storing the matching volume of ``precision`` (a name of ``PRECISIONS``)."""
    try:
        return PRECISIONS[precision]
    except KeyError:
        raise ValueError(f"cost precision must be one of {', '.join(PRECISIONS)}, got {precision!r}") from None


def addressing(direct, *arrays) -> int:
    """The addressing a cost kernel takes for ``arrays`` (the index into its pair, ``aggregate.downsample_cost``
    and the others): by offsets (1) where ``direct`` (default DIRECT_LOADS) asks for it and every array is
    contiguous, else indexed (0)."""
    direct = DIRECT_LOADS if direct is None else direct
    return int(bool(direct) and all(a.is_contiguous for a in arrays))


def default_precision(candidates: int, cuda: bool = False) -> str:
    """The default storage of a volume of ``candidates`` candidates: where they fill whole words,
    DEFAULT_PRECISION, or CUDA_PRECISION on a CUDA device; UNPACKED_DEFAULT (fixed16's costs) otherwise."""
    packed = CUDA_PRECISION if cuda else DEFAULT_PRECISION
    return packed if candidates % element_slices_of(dtype_of(packed)) == 0 else UNPACKED_DEFAULT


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
def store_cost(a: wp.array3d(dtype=wp.float32), i: int, y: int, x: int, v: float):
    a[i, y, x] = v


@wp.func
def store_cost(a: wp.array3d(dtype=wp.float16), i: int, y: int, x: int, v: float):
    a[i, y, x] = wp.float16(v)


@wp.func
def store_cost(a: wp.array3d(dtype=wp.uint16), i: int, y: int, x: int, v: float):
    a[i, y, x] = fixed16_code(v)


@wp.func
def _fixed16_at(word: wp.uint64, j: int):
    """Candidate j (0..3) of a fixed16x4 word, decoded."""
    return fixed16_value(wp.uint16((word >> wp.uint64(16 * j)) & wp.uint64(0xFFFF)))


@wp.func
def load_cost(a: wp.array3d(dtype=wp.uint64), i: int, y: int, x: int):
    return _fixed16_at(a[i / PACK, y, x], i % PACK)


@wp.func
def sqrt8_value(code: wp.uint32):
    """The cost an 8-bit square-root code (0..255, in a uint32) stands for: (code / 16)^2, exact."""
    q = float(code) * (1.0 / SQRT_STEPS)
    return q * q


@wp.func
def sqrt8_code(v: float):
    """The 8-bit square-root code of cost v (rounded to nearest in the root, clamped), as sqrt8 stores it."""
    return wp.uint32(wp.clamp(wp.sqrt(wp.max(v, 0.0)) * SQRT_STEPS + 0.5, 0.0, _SQRT_MAX))


@wp.func
def load_cost(a: wp.array3d(dtype=wp.uint8), i: int, y: int, x: int):
    return sqrt8_value(wp.uint32(a[i, y, x]))


@wp.func
def store_cost(a: wp.array3d(dtype=wp.uint8), i: int, y: int, x: int, v: float):
    a[i, y, x] = wp.uint8(sqrt8_code(v))


@wp.func
def _sqrt8_at(word: wp.uint32, j: int):
    """Candidate j (0..3) of a sqrt8x4 word, decoded."""
    return sqrt8_value((word >> wp.uint32(8 * j)) & wp.uint32(0xFF))


@wp.func
def load_cost(a: wp.array3d(dtype=wp.uint32), i: int, y: int, x: int):
    return _sqrt8_at(a[i / PACK, y, x], i % PACK)


@wp.func
def element_slices(a: wp.array3d(dtype=Any)):
    """The candidates an element holds: one (element k is candidate k), as load_element's generic overload."""
    return 1


@wp.func
def element_slices(a: wp.array3d(dtype=wp.uint64)):
    return PACK


@wp.func
def element_slices(a: wp.array3d(dtype=wp.uint32)):
    return PACK


@wp.func
def load_element(a: wp.array3d(dtype=Any), k: int, y: int, x: int):
    """Element k of cell (y, x): its one cost in entry 0 (one-candidate storages)."""
    return wp.vec4(load_cost(a, k, y, x), 0.0, 0.0, 0.0)


@wp.func
def load_element(a: wp.array3d(dtype=wp.uint64), k: int, y: int, x: int):
    """Word k of cell (y, x): candidates 4k .. 4k + 3, decoded, in one load."""
    word = a[k, y, x]
    return wp.vec4(_fixed16_at(word, 0), _fixed16_at(word, 1), _fixed16_at(word, 2), _fixed16_at(word, 3))


@wp.func
def load_element(a: wp.array3d(dtype=wp.uint32), k: int, y: int, x: int):
    """Word k of cell (y, x) of a sqrt8x4 volume: candidates 4k .. 4k + 3, decoded, in one load."""
    word = a[k, y, x]
    return wp.vec4(_sqrt8_at(word, 0), _sqrt8_at(word, 1), _sqrt8_at(word, 2), _sqrt8_at(word, 3))


@wp.func
def store_element(a: wp.array3d(dtype=Any), k: int, y: int, x: int, v: wp.vec4):
    """Element k of cell (y, x) from v's entry 0 (one-candidate storages)."""
    store_cost(a, k, y, x, v[0])


@wp.func
def store_element(a: wp.array3d(dtype=wp.uint64), k: int, y: int, x: int, v: wp.vec4):
    """Word k of cell (y, x) from v's four costs, coded as fixed16, in one store."""
    word = wp.uint64(0)
    for j in range(PACK):
        word = word | (wp.uint64(fixed16_code(v[j])) << wp.uint64(16 * j))
    a[k, y, x] = word


@wp.func
def store_element(a: wp.array3d(dtype=wp.uint32), k: int, y: int, x: int, v: wp.vec4):
    """Word k of cell (y, x) of a sqrt8x4 volume from v's four costs, coded as sqrt8, in one store."""
    word = wp.uint32(0)
    for j in range(PACK):
        word = word | (sqrt8_code(v[j]) << wp.uint32(8 * j))
    a[k, y, x] = word


@wp.func
def element_bytes(a: wp.array3d(dtype=wp.float32)):
    """The bytes of one element of a's storage (a compile-time constant of each overload)."""
    return 4


@wp.func
def element_bytes(a: wp.array3d(dtype=wp.float16)):
    return 2


@wp.func
def element_bytes(a: wp.array3d(dtype=wp.uint16)):
    return 2


@wp.func
def element_bytes(a: wp.array3d(dtype=wp.uint8)):
    return 1


@wp.func
def element_bytes(a: wp.array3d(dtype=wp.uint64)):
    return 8


@wp.func
def element_bytes(a: wp.array3d(dtype=wp.uint32)):
    return 4  # sqrt8x4's words, and the sweep grid's packed pixels (``sweep.pack_pixel``), addressed alike


@wp.func
def plane_bytes(a: wp.array3d(dtype=Any)):
    """The bytes of one element plane (h x w elements) of a contiguous volume."""
    return wp.uint64(a.shape[1] * a.shape[2] * element_bytes(a))


@wp.func
def element_address(a: wp.array3d(dtype=Any), k: int, y: int, x: int):
    """The byte address of element k of cell (y, x) of a contiguous volume (every volume ``empty`` allocates
    and its ``candidate_view``s): with ``load_element_at``, a kernel that reads many elements around one
    cell computes their addresses by adding offsets (a row, a plane, an element) in place of the index
    arithmetic of each ``a[k, y, x]``."""
    cell = (wp.uint64(k) * wp.uint64(a.shape[1]) + wp.uint64(y)) * wp.uint64(a.shape[2]) + wp.uint64(x)
    return a.ptr + cell * wp.uint64(element_bytes(a))


@wp.func
def offset_address(address: wp.uint64, offset: wp.int64):
    """address + offset (bytes, either sign)."""
    return wp.uint64(wp.int64(address) + offset)


@wp.func
def load_element_at(a: wp.array3d(dtype=Any), address: wp.uint64):
    """``load_element`` of the element at byte ``address`` of a's storage (``element_address``)."""
    return load_element(wp.array(ptr=address, shape=(1, 1, 1), dtype=a.dtype), 0, 0, 0)


@wp.func
def store_element_at(a: wp.array3d(dtype=Any), address: wp.uint64, v: wp.vec4):
    """``store_element`` of v at byte ``address`` of a's storage."""
    store_element(wp.array(ptr=address, shape=(1, 1, 1), dtype=a.dtype), 0, 0, 0, v)


def element_slices_of(dtype) -> int:
    """The candidates an element of a ``dtype`` volume holds (host twin of ``element_slices``)."""
    return PACK if dtype in PACKED_DTYPES else 1


def elements(slices: int, dtype) -> int:
    """The elements that hold ``slices`` candidates in a ``dtype`` volume; ValueError where they do not fill
    whole elements."""
    s = element_slices_of(dtype)
    if slices % s:
        packed = next(p for p in PACKED if PRECISIONS[p] == dtype)
        raise ValueError(f"{packed} packs {s} candidates to a word: the candidates of a volume must be a multiple "
                         f"of {s}, got {slices} ({PACKED[packed]} stores any number)")
    return slices // s


def empty(slices: int, height: int, width: int, dtype, device) -> wp.array:
    """An uninitialised volume of ``slices`` candidates (all references' together) over height x width."""
    return wp.empty((elements(slices, dtype), height, width), dtype=dtype, device=device)


def slice_count(volume: wp.array) -> int:
    """The candidates a volume holds (all references' together)."""
    return volume.shape[0] * element_slices_of(volume.dtype)


def candidate_view(volume: wp.array, first: int, count: int) -> wp.array:
    """Candidates first .. first + count - 1 of a volume, as a view (whole elements: one reference's part of
    a stacked volume)."""
    return volume[elements(first, volume.dtype):elements(first + count, volume.dtype)]


def encode(values: np.ndarray, precision: str) -> np.ndarray:
    """NumPy twin of ``store_element``: (N, ...) float costs as stored in ``precision`` ((N / 4, ...) words
    for fixed16x4)."""
    dtype_of(precision)  # raises with the valid names
    v = np.asarray(values, dtype=np.float32)
    if precision in PACKED:
        return pack(encode(v, PACKED[precision]))
    if precision == "fixed16":
        code = np.floor(v * np.float32(FIXED_STEPS) + np.float32(0.5))
        return np.clip(np.where(np.isnan(code), 0, code), 0, _FIXED_MAX).astype(np.uint16)  # NaN: 0, as the kernels
    if precision == "sqrt8":
        code = np.floor(np.sqrt(np.maximum(v, np.float32(0))) * np.float32(SQRT_STEPS) + np.float32(0.5))
        return np.clip(np.where(np.isnan(code), 0, code), 0, _SQRT_MAX).astype(np.uint8)
    return v.astype(np.float16 if precision == "half" else np.float32)  # astype copies


def decode(stored: np.ndarray) -> np.ndarray:
    """NumPy twin of ``load_cost``: stored costs (float32, float16, fixed16 uint16, sqrt8 uint8, or fixed16x4
    uint64 and sqrt8x4 uint32 words, unpacked to (N, ...)) as float32."""
    s = np.asarray(stored)
    if s.dtype in (np.uint64, np.uint32):
        return decode(unpack(s))
    if s.dtype == np.uint8:
        q = s.astype(np.float32) * np.float32(1.0 / SQRT_STEPS)
        return q * q
    if s.dtype == np.uint16:
        return s.astype(np.float32) * np.float32(1.0 / FIXED_STEPS)
    return s.astype(np.float32)


def pack(codes: np.ndarray) -> np.ndarray:
    """(N, ...) codes -> (N / 4, ...) words, candidate 4k + j in bits b j of word k: fixed16's uint16 codes
    into fixed16x4's uint64 words (b = 16), sqrt8's uint8 codes into sqrt8x4's uint32 words (b = 8)."""
    c = np.asarray(codes)
    if c.dtype not in (np.uint16, np.uint8):
        raise ValueError(f"pack takes fixed16 (uint16) or sqrt8 (uint8) codes, got {c.dtype}")
    word, bits = (np.uint64, 16) if c.dtype == np.uint16 else (np.uint32, 8)
    elements(c.shape[0], wp.uint64)  # raises where N is not a multiple of 4
    words = c.reshape((c.shape[0] // PACK, PACK) + c.shape[1:]).astype(word)
    out = np.zeros((words.shape[0],) + c.shape[1:], dtype=word)
    for j in range(PACK):
        out |= words[:, j] << word(bits * j)
    return out


def unpack(words: np.ndarray) -> np.ndarray:
    """``pack``'s inverse: (K, ...) words (uint64 or uint32) -> (4K, ...) codes (uint16 or uint8)."""
    w = np.asarray(words)
    if w.dtype not in (np.uint64, np.uint32):
        raise ValueError(f"unpack takes fixed16x4 (uint64) or sqrt8x4 (uint32) words, got {w.dtype}")
    word, bits, code = (np.uint64, 16, np.uint16) if w.dtype == np.uint64 else (np.uint32, 8, np.uint8)
    mask = word((1 << bits) - 1)
    codes = np.stack([((w >> word(bits * j)) & mask).astype(code) for j in range(PACK)], axis=1)
    return codes.reshape((w.shape[0] * PACK,) + w.shape[1:])
