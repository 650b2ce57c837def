"""Row-band launches for the CPU backend.

Warp runs each CPU launch on one core (and releases the GIL while it runs), so a kernel over an image is
split into bands of rows launched from threads, one per core. The kernel takes the band's first row as
its last input (``row0``) and adds it to its row index; on CUDA it is one launch with row0 = 0, in blocks of
``CUDA_BLOCK_DIM`` threads. Only for kernels whose threads write their own cells (no scatter, no atomics across
rows).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp


# Kernels (with the argument types of generic ones) already launched on a device: the first launch of one
# adds its overload to the module and loads it, which must not run in several threads at once.
_launched: set = set()
_first_launch = threading.Lock()


def _signature(kernel, args, dev) -> tuple:
    return (id(kernel), dev.alias, tuple(getattr(a, "dtype", type(a)) for a in args))


# Threads per block of the row-band launches on CUDA (Warp's default: 256): the matching, the pyramid's levels, the
# selection, the inpainting and the blend. A block's resources are freed when its last warp ends, so where the
# threads' work varies (the marches of the inpainting, the matching's unseen cells) smaller blocks leave fewer
# warps' places idle. H200, published frame (profiling/results/2026-12-24-h200-blocks): 0.979 ms in blocks of
# 128, 0.988 of 64, 1.025 of 256; full setting 1.312 against 1.366 ms. By kernel (128 against 256): the inpainting
# and blend 218 against 240 µs, the selection 118 against 123, the matching 148 against 151.
CUDA_BLOCK_DIM = 128


def cuda_block(device, threads: int) -> dict:
    """``wp.launch``'s block size option: ``threads`` a block on a CUDA device where positive, else none (Warp's
    default of 256 on CUDA; the CPU has no blocks)."""
    return {"block_dim": int(threads)} if wp.get_device(device).is_cuda and threads > 0 else {}


def default_bands(device) -> int:
    """The CPU count on the CPU, 1 on CUDA."""
    return 1 if wp.get_device(device).is_cuda else (os.cpu_count() or 1)


def as_planes(a: wp.array) -> wp.array:
    """A 2-D array as the one plane of a 3-D view (1, h, w); 3-D arrays as they are (the kernels that take R
    references' planes at once take one reference's array this way)."""
    return a.reshape((1,) + tuple(a.shape)) if a.ndim == 2 else a


def launch_rows(kernel, dim, inputs, outputs, device, bands: int, row_axis: int = 0) -> None:
    """wp.launch(kernel, dim, inputs + [row0], outputs) over ``bands`` bands of dim[row_axis]."""
    dev = wp.get_device(device)
    dim = tuple(int(d) for d in dim)
    rows = dim[row_axis]
    # One launch on CUDA, and while a graph is captured (a CPU capture records the calling thread's launches).
    n = 1 if dev.is_cuda or dev.is_capturing else max(1, min(int(bands), rows))
    if n == 1:
        wp.launch(kernel, dim=dim, inputs=[*inputs, 0], outputs=outputs, device=dev, **cuda_block(dev, CUDA_BLOCK_DIM))
        return
    edges = np.linspace(0, rows, n + 1).round().astype(int)

    def band(b):
        r0, r1 = int(edges[b]), int(edges[b + 1])
        if r1 > r0:
            d = list(dim)
            d[row_axis] = r1 - r0
            wp.launch(kernel, dim=tuple(d), inputs=[*inputs, r0], outputs=outputs, device=dev)

    first = 0
    key = _signature(kernel, [*inputs, *outputs], dev)
    if key not in _launched:
        with _first_launch:
            if key not in _launched:
                band(0)
                _launched.add(key)
                first = 1
    with ThreadPoolExecutor(max_workers=n) as pool:
        list(pool.map(band, range(first, n)))
