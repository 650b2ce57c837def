"""profiling.bench_pyramid's launch plan: one entry per launch of ``depth.aggregate_and_select``, in order,
with the kernel each level runs and the bytes it must move (the per-launch timing itself needs CUDA)."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from profiling import bench_pyramid
from uwkernels import aggregate, coststore, depth


def _launched(pyr, n, m):
    """The kernels ``aggregate_and_select`` launches, in order, each with its launch's first dimension
    (its only one for a 1-D launch; ``wp.launch`` watched)."""
    dev = pyr.device
    R = pyr.references
    c = wp.zeros((R * n, m, m), dtype=pyr.costs[1].dtype, device=dev)
    g = wp.zeros((R, m, m), dtype=wp.vec3, device=dev)
    sel = wp.zeros((R, m, m), dtype=wp.int32, device=dev)
    val = wp.ones((R, m, m), dtype=wp.uint8, device=dev)
    out = wp.zeros((R, m, m), dtype=wp.float32, device=dev)
    names = []
    launch = wp.launch

    def watch(kernel, *args, **kwargs):
        dim = kwargs.get("dim", args[0] if args else None)
        names.append((kernel.key, dim if isinstance(dim, int) else dim[0]))
        return launch(kernel, *args, **kwargs)

    mp = pytest.MonkeyPatch()
    mp.setattr(wp, "launch", watch)
    try:
        depth.aggregate_and_select(pyr, c, g, sel, val, 1 / 0.55, 0.01, out)
    finally:
        mp.undo()
    return names


@pytest.mark.parametrize("slice_cells,references", [(0, 1), (65, 1), (65, 2)])
def test_launch_plan_follows_the_launches(slice_cells, references):
    n, m = 4, 16
    pyr = aggregate.Pyramid(n, m, m, "cpu", dtype=wp.uint16, slice_cells=slice_cells,
                            references=references)  # levels 16, 8, 4
    plan = bench_pyramid.launch_plan(pyr)
    launched = _launched(pyr, n, m)
    assert len(plan) == len(launched) == 2 * (pyr.levels - 1)
    expected = {"down": "downsample_cost", "up to": "upsample_mix", "up and": "upsample_winner_takes_all"}
    for (label, _), (kernel, first) in zip(plan, launched):
        assert kernel == next(v for k, v in expected.items() if label.startswith(k)), (label, kernel)
        # a level run by slice: a thread per cell and element; else per cell (the CPU's one group)
        assert first == (references * n if "(slices)" in label else references), (label, first)
    # 8x8 has 64 cells: below 65 it runs by slice, and 4x4 too
    assert ("(slices)" in plan[0][0]) == (slice_cells == 65)
    # bytes, counted by hand for fixed16 (2 bytes a cost, 12 a guide texel, 9 per cell for the selection)
    R = references
    assert plan[0][1] == R * (n * 16 * 16 * 2 + 16 * 16 * 12 + n * 8 * 8 * 2 + 8 * 8 * 12)
    assert plan[2][1] == R * (n * 4 * 4 * 2 + 4 * 4 * 12 + 2 * n * 8 * 8 * 2 + 8 * 8 * 12)
    assert plan[-1][1] == R * (n * 16 * 16 * 2 + n * 8 * 8 * 2 + 16 * 16 * 12 + 8 * 8 * 12 + 16 * 16 * 9)
    # a sqrt8 matching volume (1 byte a cost) changes the launches that read level 0, the first and the last
    sqrt8 = bench_pyramid.launch_plan(pyr, coststore.dtype_of("sqrt8"))
    assert [b for _, b in sqrt8[1:-1]] == [b for _, b in plan[1:-1]]
    assert plan[0][1] - sqrt8[0][1] == plan[-1][1] - sqrt8[-1][1] == R * n * 16 * 16
    # fixed16x4 moves fixed16's bytes (four 2-byte codes a word)
    packed = aggregate.Pyramid(n, m, m, "cpu", dtype=wp.uint64, slice_cells=slice_cells, references=references)
    assert bench_pyramid.launch_plan(packed) == plan
    # the small levels in one launch (one thread per element on the CPU): the bytes of the launches it replaces
    fused = aggregate.Pyramid(n, m, m, "cpu", dtype=wp.uint16, slice_cells=slice_cells, references=references,
                              small_threads=1)
    fused_plan = bench_pyramid.launch_plan(fused)
    launched = _launched(fused, n, m)
    assert len(fused_plan) == len(launched)
    if slice_cells == 0:
        assert fused_plan == plan and fused.small_threads == 0
    else:  # 8x8 and 4x4, down and up, in one launch of a thread per element, then the selection at 16x16
        assert [k for k, _ in launched] == ["small_levels", "upsample_winner_takes_all"]
        assert launched[0][1] == references * n
        assert fused_plan[0][0].startswith("small levels 8x8 (slices) to 4x4 (slices)")
        assert fused_plan[0][1] == plan[0][1] + plan[1][1] + plan[2][1] and fused_plan[-1] == plan[-1]


def test_main_runs_on_the_cpu(tmp_path, capsys):
    out = tmp_path / "pyr.json"
    assert bench_pyramid.main(["--device", "cpu", "--matching", "16", "--candidates", "4", "--repeats", "1",
                               "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "max distance difference 0 m" in text
    import json

    doc = json.loads(out.read_text())
    assert doc["launches"] == []  # timed one by one on CUDA only
    assert len(doc["stages"]) == len(bench_pyramid.THRESHOLDS)
    assert np.isfinite([s["median_ms"] for s in doc["stages"]]).all()
    assert doc["setting"]["precision"] == coststore.DEFAULT_PRECISION == "fixed16x4"
    assert doc["setting"]["references"] == 2
