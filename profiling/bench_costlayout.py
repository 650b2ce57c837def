"""Whether the cost volume's per-cell kernels wait on the number of their loads: the first downsampling of
the pyramid (``aggregate.downsample_cost``, the matching volume to level 1) and a plain read of every cost
of every cell, with the volume stored as fixed16 (one uint16 a load, (R * N, M, M)) and as fixed16x4 (four
candidates packed in a uint64 word, (R * N / 4, M, M): one load brings a cell's four candidates).

The same kernels serve both storages (``coststore.load_element`` and ``store_element``); their downsampled
costs must be the same to the bit (checked, reported). On CUDA each launch is timed alone (Warp's CUDA
activity timing, median of ``--repeats``), with the bytes it must move and the bandwidth that gives;
``wp.copy`` of the volume is the copy bandwidth beside them.
Run: python -m profiling.bench_costlayout --device cuda:0 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np
import warp as wp

from profiling.bench_pyramid import synthetic_guides
from profiling.harness import launch_timings
from uwkernels import aggregate, coststore

STORAGES = ("fixed16", "fixed16x4")


@wp.kernel(enable_backward=False)
def read_elements(costs: wp.array3d(dtype=Any), cells: int, out: wp.array2d(dtype=wp.float32)):
    """Every cost of every cell, an element (a candidate, or a packed word's four) a load, summed: the
    per-cell kernels' reads alone. One thread per reference and cell (launched (R, M, M) flattened)."""
    t = wp.tid()
    m = costs.shape[2]
    r = t / cells
    y = (t % cells) / m
    x = t % m
    e = costs.shape[0] / out.shape[0]
    acc = wp.vec4(0.0)
    for k in range(r * e, (r + 1) * e):
        acc = acc + coststore.load_element(costs, k, y, x)
    out[r, y * m + x] = acc[0] + acc[1] + acc[2] + acc[3]


def activity_ms(fn, repeats: int) -> float:
    """Median device time of the one launch of ``fn`` (CUDA activity timing, kernels and copies)."""
    fn()
    runs = launch_timings(fn, repeats, wp.TIMING_KERNEL | wp.TIMING_MEMCPY)
    return float(np.median([sum(r.elapsed for r in run) for run in runs]))


def run(device: str, matching: int, candidates: int, references: int, repeats: int) -> dict:
    coststore.elements(candidates, coststore.dtype_of("fixed16x4"))  # raises where N is not a multiple of 4
    rng = np.random.default_rng(0)
    m, n, R = matching, candidates, references
    g = wp.array(synthetic_guides(m, R, rng), dtype=wp.vec3, device=device)
    cost = rng.uniform(0, 99, (R * n, m, m)).astype(np.float32)
    mc = (m + 1) // 2
    inv_i = 1.0 / (2.0 * aggregate.SIGMA_I ** 2)
    volume = R * n * m * m * 2
    down_bytes = volume + R * n * mc * mc * 2 + R * (m * m + mc * mc) * 12  # costs and guides, in and out
    read_bytes = volume + R * m * m * 4
    launches = {}  # name: (the launch, the bytes it must move)
    outputs = {}
    for name in STORAGES:
        dtype = coststore.dtype_of(name)
        c = wp.array(coststore.encode(cost, name), dtype=dtype, device=device)
        coarse = coststore.empty(R * n, mc, mc, dtype, device)
        cg = wp.empty((R, mc, mc), dtype=wp.vec3, device=device)
        sums = wp.empty((R, m * m), dtype=wp.float32, device=device)
        outputs[name] = (coarse, cg, sums)
        group = coststore.elements(n, dtype)  # one thread per reference and cell
        launches[f"downsample, {name}"] = (
            lambda c=c, coarse=coarse, cg=cg, group=group: wp.launch(
                aggregate.downsample_cost[coststore.DIRECT_LOADS], dim=(R, mc, mc), device=device,
                inputs=[c, g, inv_i, group, 0], outputs=[coarse, cg]), down_bytes)
        launches[f"read, {name}"] = (lambda c=c, sums=sums: wp.launch(read_elements, dim=R * m * m, device=device,
                                                                      inputs=[c, m * m], outputs=[sums]), read_bytes)
        if name == "fixed16":
            copy = wp.empty_like(c)
            launches["copy of the volume"] = (lambda c=c, copy=copy: wp.copy(copy, c), 2 * volume)
    for fn, _ in launches.values():  # compile
        fn()
    wp.synchronize_device(device)
    (a, ag, asum), (b, bg, bsum) = outputs["fixed16"], outputs["fixed16x4"]
    checks = {
        "downsample_equal": bool(np.array_equal(coststore.unpack(b.numpy()), a.numpy())
                                 and np.array_equal(bg.numpy(), ag.numpy())),
        "read_max_relative_difference": float(np.max(np.abs(bsum.numpy() - asum.numpy())
                                                     / np.maximum(asum.numpy(), 1.0))),
    }
    rows = []
    if wp.get_device(device).is_cuda:
        for name, (fn, nbytes) in launches.items():
            ms = activity_ms(fn, repeats)
            rows.append({"launch": name, "median_ms": ms, "bytes": nbytes,
                         "gb_per_s": nbytes / (ms * 1e-3) / 1e9 if ms > 0 else None})
    return {"setting": {"matching": m, "candidates": n, "references": R,
                        "device": str(wp.get_device(device)), "name": wp.get_device(device).name},
            "checks": checks, "launches": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda:0" if wp.get_cuda_device_count() else "cpu")
    p.add_argument("--matching", type=int, default=None, help="grid size (default 1024 CUDA, 64 CPU)")
    p.add_argument("--candidates", type=int, default=32)
    p.add_argument("--references", type=int, default=2)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    wp.init()
    matching = a.matching or (1024 if wp.get_device(a.device).is_cuda else 64)
    result = run(a.device, matching, a.candidates, a.references, a.repeats)
    print(f"{result['setting']}")
    print(f"fixed16x4 downsample equal to fixed16's: {result['checks']['downsample_equal']}; "
          f"read sums max relative difference {result['checks']['read_max_relative_difference']:.2g}")
    if result["launches"]:
        print(f"{'launch':<34} {'ms':>8} {'MB':>8} {'GB/s':>7}")
        for r in result["launches"]:
            print(f"{r['launch']:<34} {r['median_ms']:8.4f} {r['bytes'] / 1e6:8.2f} {r['gb_per_s']:7.0f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0 if result["checks"]["downsample_equal"] else 1


if __name__ == "__main__":
    sys.exit(main())
