"""The cost pyramid with the winner-takes-all alone (``uwkernels.depth.aggregate_and_select``) for the
stitcher's two references at once (``--references``), at each threshold below which a level runs one
thread per cell and slice (``aggregate.Pyramid(slice_cells=...)``).

Random costs and guides at the published matching size; on CUDA the sequence is captured once as a graph
and the replays are timed (as the stitcher runs it), so that launch overhead does not hide what the small
levels cost; on CUDA also the default threshold with the small levels a launch at a time and in one launch
of several block sizes (``small_threads``). Every variant must give the distances of the per-cell kernels
(checked, reported). On CUDA, the launches of the default threshold are also timed one by one (Warp's CUDA
activity timing, outside a graph), each with the bytes its level must move and the bandwidth that gives.
Run: python -m profiling.bench_pyramid --device cuda:0 [--json out.json]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import warp as wp

THRESHOLDS = (0, 1 << 12, 1 << 14, 1 << 16, 1 << 18, 1 << 20)
SMALL_THREADS = (0, 256, 512, 1024)  # block sizes of the small levels' one launch (0: a launch per level)


def synthetic_guides(m: int, references: int, rng) -> np.ndarray:
    """(references, m, m, 3) float32 guides: smooth colours with an edge, each reference its own, plus
    noise from ``rng``."""
    yy, xx = np.mgrid[0:m, 0:m] / m
    guide = np.stack([255 * (xx > 0.5), 128 + 100 * np.sin(9 * yy), 60 + 50 * np.cos(7 * xx)], -1)
    guides = np.stack([np.roll(guide, 37 * r, axis=1) for r in range(references)])
    return (guides + rng.normal(0, 4, guides.shape)).astype(np.float32)


def run(device: str, matching: int, candidates: int, precision: str, repeats: int, thresholds=THRESHOLDS,
        references: int = 2):
    """Time ``aggregate_and_select`` for ``references`` references at once (the stitcher's two by default)
    at each threshold; returns the StageTimer and, on CUDA, the launches one by one (``profile_launches``)."""
    from profiling.harness import StageTimer
    from uwkernels import aggregate, coststore, depth

    rng = np.random.default_rng(0)
    dtype = coststore.dtype_of(precision)  # the matching volume (level 0)
    level_dtype = coststore.dtype_of(coststore.level_precision(precision))
    m, n, R = matching, candidates, references
    # costs with a minimum per cell: the selection has work to do
    guides = synthetic_guides(m, R, rng)
    vertex = rng.uniform(0, n - 1, size=(R, 1, m, m))
    cost = np.minimum(2.0 * (np.arange(n)[None, :, None, None] - vertex) ** 2 + rng.uniform(0, 8, (R, n, m, m)), 99.0)
    c = wp.array(coststore.encode(cost.reshape(R * n, m, m), precision), dtype=dtype, device=device)
    g = wp.array(guides, dtype=wp.vec3, device=device)
    sel = wp.zeros((R, m, m), dtype=wp.int32, device=device)
    val = wp.ones((R, m, m), dtype=wp.uint8, device=device)
    timer = StageTimer(device, warmup=3, repeats=repeats)
    is_cuda = wp.get_device(device).is_cuda
    ref = None
    # each threshold with the device's small-level launch, then on CUDA the default threshold with the small
    # levels a launch at a time (0) or in one launch of blocks of other sizes
    configs = [(cells, None) for cells in thresholds]
    if is_cuda:
        configs += [(None, threads) for threads in SMALL_THREADS]
    for cells, threads in configs:
        pyr = aggregate.Pyramid(n, m, m, device, dtype=level_dtype, slice_cells=cells, references=R,
                                small_threads=threads)
        out = wp.zeros((R, m, m), dtype=wp.float32, device=device)

        def step(pyr=pyr, out=out):
            depth.aggregate_and_select(pyr, c, g, sel, val, 1 / 0.55, 1 / 100.0, out)

        step()  # compiles
        fn = step
        if is_cuda:
            with wp.ScopedCapture(device=device) as capture:
                step()
            graph = capture.graph
            fn = lambda graph=graph: wp.capture_launch(graph)  # noqa: E731
        per_slice = sum(pyr._per_slice(l) for l in range(1, pyr.levels))
        label = f"slice_cells={pyr.slice_cells} ({per_slice} of {pyr.levels - 1} levels)"
        if threads is not None:
            label += f", small levels {f'in blocks of {threads}' if threads else 'a launch at a time'}"
        record = timer.time(label, fn)
        d = out.numpy()
        if ref is None:
            ref = d
        record["max_distance_difference_m"] = float(np.abs(d - ref).max())
    if is_cuda:
        pyr = aggregate.Pyramid(n, m, m, device, dtype=level_dtype, references=R)
        out = wp.zeros((R, m, m), dtype=wp.float32, device=device)
        launches = profile_launches(pyr, lambda: depth.aggregate_and_select(pyr, c, g, sel, val, 1 / 0.55,
                                                                            1 / 100.0, out), repeats, dtype)
    else:
        launches = []
    return timer, launches


def launch_plan(pyr, volume_dtype=None) -> list[tuple[str, int]]:
    """What ``depth.aggregate_and_select`` launches, in order: (label, bytes the launch must move: the
    volumes it reads once and writes once, guides and distances included). volume_dtype: the storage of
    the matching volume, level 0 (default: the coarse levels')."""
    from uwkernels import coststore

    def per_candidate(dtype):  # bytes a candidate (a fixed16x4 word holds four)
        return wp.types.type_size_in_bytes(dtype) / coststore.element_slices_of(dtype)

    size0 = per_candidate(volume_dtype or pyr.dtype)
    size = per_candidate(pyr.dtype)
    texel = wp.types.type_size_in_bytes(wp.vec3)
    n, R = pyr.n, pyr.references

    def volume(level):
        h, w = pyr.shapes[level]
        return int(R * n * h * w * (size0 if level == 0 else size))

    def guide(level):
        h, w = pyr.shapes[level]
        return R * h * w * texel

    def name(level):
        h, w = pyr.shapes[level]
        kind = "slices" if pyr._per_slice(level) else "cells"
        return f"{h}x{w} ({kind})"

    def down(l):
        return volume(l - 1) + guide(l - 1) + volume(l) + guide(l)

    def up(l):
        return volume(l + 1) + guide(l + 1) + 2 * volume(l) + guide(l)

    # The small levels in one launch (``Pyramid.small_threads``): the bytes of the launches it replaces.
    f = pyr.first_small if pyr.small_threads > 0 else pyr.levels
    plan = [(f"down to {name(l)}", down(l)) for l in range(1, f)]
    if f < pyr.levels:
        plan.append((f"small levels {name(f)} to {name(pyr.levels - 1)}, down and up (one launch)",
                     sum(down(l) for l in range(f, pyr.levels)) + sum(up(l) for l in range(f, pyr.levels - 1))))
    plan += [(f"up to {name(l)}", up(l)) for l in range(min(f, pyr.levels - 1) - 1, 0, -1)]
    h, w = pyr.shapes[0]
    # the raw volume, level 1's, both guides; the selection, validity and distance of every cell
    plan.append((f"up and select {h}x{w}", volume(0) + volume(1) + guide(0) + guide(1) + R * h * w * 9))
    return plan


def profile_launches(pyr, step, repeats: int, volume_dtype=None) -> list[dict]:
    """Median device time of each launch of ``step`` (CUDA activity timing over ``repeats`` runs), by
    ``launch_plan``."""
    from profiling.harness import launch_timings

    plan = launch_plan(pyr, volume_dtype)
    step()
    per_run = launch_timings(step, repeats)
    if any(len(r) != len(plan) for r in per_run):
        raise RuntimeError(f"expected {len(plan)} launches a run, timed {[len(r) for r in per_run]}")
    rows = []
    for k, (label, nbytes) in enumerate(plan):
        ms = float(np.median([r[k].elapsed for r in per_run]))
        rows.append({"launch": label, "kernel": per_run[0][k].name, "median_ms": ms, "bytes": nbytes,
                     "gb_per_s": nbytes / (ms * 1e-3) / 1e9 if ms > 0 else None})
    return rows


def launch_table(rows: list[dict]) -> str:
    lines = [f"{'launch':<34} {'ms':>8} {'MB':>8} {'GB/s':>7}"]
    for r in rows:
        lines.append(f"{r['launch']:<34} {r['median_ms']:8.4f} {r['bytes'] / 1e6:8.2f} {r['gb_per_s']:7.0f}")
    lines.append(f"{'total':<34} {sum(r['median_ms'] for r in rows):8.4f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    from uwkernels import coststore

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda:0" if wp.get_cuda_device_count() else "cpu")
    p.add_argument("--matching", type=int, default=None, help="grid size (default 1024 CUDA, 128 CPU)")
    p.add_argument("--candidates", type=int, default=32)
    p.add_argument("--precision", default=coststore.DEFAULT_PRECISION, choices=tuple(coststore.PRECISIONS),
                   help=f"storage of the costs (StitchConfig.cost_precision; default {coststore.DEFAULT_PRECISION})")
    p.add_argument("--references", type=int, default=2, help="references aggregated at once (the stitcher's 2)")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    wp.init()
    matching = a.matching or (1024 if wp.get_device(a.device).is_cuda else 128)
    timer, launches = run(a.device, matching, a.candidates, a.precision, a.repeats, references=a.references)
    print(timer.table())
    for s in timer.results():
        print(f"{s['stage']}: max distance difference {s['max_distance_difference_m']:.3g} m")
    if launches:
        from uwkernels import aggregate

        print(f"launches at the default threshold ({aggregate.SLICE_PARALLEL_CELLS} cells), one by one:")
        print(launch_table(launches))
    if a.json:
        timer.to_json(a.json, setting={"matching": matching, "candidates": a.candidates, "precision": a.precision,
                                       "references": a.references},
                      extra={"launches": launches})
    return 0


if __name__ == "__main__":
    sys.exit(main())
