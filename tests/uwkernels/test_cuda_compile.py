"""The CUDA code of the kernels a GPU session runs compiles, on a machine without a GPU.

Warp's codegen for CUDA and NVRTC run without a driver, so this catches a kernel that runs on the CPU but
does not build for CUDA (a builtin or type the CUDA path lacks, a generic overload that does not resolve)
before the GPU machine does. A subprocess exercises, at tiny sizes on the CPU, what the GPU benchmarks run
(the stitcher with every cost storage, both image storages and the texture sampler; the matching
kernels by layout and sampler, from the sweep grid and a sweep table; launched stage by stage and as the
captured-graph entry; the pyramid's per-slice kernels and its fused small levels; the renderer; the ray tables of the uwa360 rig, of
every lens in air and of the fisheye in every housing shape, and its projection through each), which
loads their modules and instantiates the generic kernels' overloads, then compiles for CUDA every Warp
module it loaded (each with all its kernels, launched or not). In a fresh process, so that the
set of modules does not depend on which tests ran before.
"""
import itertools
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import warp as wp

from uwkernels import housing
from uwkernels.lens import MODELS

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# sm_86: the RTX 3090 class of the published topside PC; the codegen is the same for newer cards.
ARCH = 86


def _nvrtc_archs():
    runtime = getattr(getattr(wp, "_src", None), "context", None)
    runtime = getattr(runtime, "runtime", None)
    return set(getattr(runtime, "nvrtc_supported_archs", None) or ())


def _exercise():
    """Run the GPU session's paths on the CPU at tiny sizes (their modules load and overloads resolve)."""
    from profiling import bench_matching, bench_raytables, bench_render, bench_stitch
    from uwkernels import camera, coststore
    from uwkernels.types import HOUSING_SLOTS

    for precision in coststore.PRECISIONS:  # each also replays the frame as the captured-graph entry
        bench_stitch.run("cpu", "tiny", repeats=1, warmup=1, cost_precision=precision)
    bench_stitch.run("cpu", "tiny", repeats=1, warmup=1, image_precision="half")  # the float16 images' overloads
    bench_stitch.run("cpu", "tiny", repeats=1, warmup=1, image_precision="half", sampler="texture",
                     matching_order="cells")  # the textures' overloads
    bench_matching.run("cpu", "tiny", 1, "fixed16")  # every image storage and sampler, both thread layouts
    bench_matching.run("cpu", "tiny", 1, "fixed16x4", sweep_nodes=4)  # and reading a sweep table
    bench_render.run("cpu", (32, 24), supersample=1, repeats=1)
    bench_raytables.run("cpu", repeats=1, scale=0.02)
    # Every lens in air and every housing shape (with the fisheye lens): their camera kernels.
    for lens, shape in [(m, housing.NONE) for m in MODELS] + [("ts", shape) for shape in housing.SHAPES]:
        typ = MODELS[lens].TYPICAL[0]
        params = np.zeros(HOUSING_SLOTS) if shape == housing.NONE else housing.pack(
            np.eye(3), np.zeros(3), 1.0, 1.49, 1.333, 0.05, 0.005, 0.1)
        cam = camera.KernelCamera(lens, MODELS[lens].pack(np.array(typ["params"])), 16, 12, housing=shape,
                                  housing_params=params)
        camera.ray_table(cam, "cpu", "float32")
        if shape != housing.NONE:  # the projection through the housing (each shape's from_water)
            camera.project(cam, wp.array(np.array([[0.1, 0.05, 2.0]]), dtype=wp.vec3, device="cpu"))
    # The cost kernels compiled for the other addressing (coststore.DIRECT_LOADS: the default's in the runs above),
    # and in both, the matching and the selection without the passes they take over (the guides' colours, the
    # panorama vertices).
    from pipeline.stitching import stitcher
    from uwkernels import depth, sweep

    default = coststore.DIRECT_LOADS
    fused = sweep.GUIDES_IN_MATCHING, depth.VERTICES_IN_SELECTION, stitcher.INPAINT_WITH_BLEND
    try:
        for direct, passes in ((1 - default, 1), (1 - default, 0), (default, 0), (default, 1)):
            coststore.DIRECT_LOADS = direct
            sweep.GUIDES_IN_MATCHING = depth.VERTICES_IN_SELECTION = stitcher.INPAINT_WITH_BLEND = passes
            bench_stitch.run("cpu", "tiny", repeats=1, warmup=1, image_precision="half", sampler="texture",
                             matching_order="cells")
            bench_stitch.run("cpu", "tiny", repeats=1, warmup=1)
    finally:
        coststore.DIRECT_LOADS = default
        sweep.GUIDES_IN_MATCHING, depth.VERTICES_IN_SELECTION, stitcher.INPAINT_WITH_BLEND = fused
    # The pyramid's per-slice kernels and its small levels in one launch, which only CUDA runs by default, in
    # every cost storage and both addressings.
    from uwkernels import aggregate

    for precision in coststore.PRECISIONS:
        dtype = coststore.dtype_of(precision)
        for small_threads, direct in itertools.product((0, 1), (0, 1)):
            pyr = aggregate.Pyramid(4, 12, 12, "cpu", dtype=dtype, slice_cells=1 << 30, small_threads=small_threads,
                                    direct_loads=direct)
            cost = coststore.empty(4, 12, 12, dtype, "cpu")
            cost.zero_()
            pyr.run(cost, wp.zeros((12, 12), dtype=wp.vec3, device="cpu"))


def _compile_loaded(arch: int) -> dict:
    """Compile for CUDA every module that has been loaded on the CPU; {module name: error or None}. The
    modules compile in as many threads as the machine has cores: Warp generates their code one at a time
    and leaves NVRTC, most of the time, to run in parallel."""
    import tempfile
    from concurrent.futures import ThreadPoolExecutor

    from warp._src import context

    modules = [m for m in list(context.user_modules.values()) if getattr(m, "execs", None)]
    with tempfile.TemporaryDirectory() as folder:
        def compile_one(module):
            try:
                wp.compile_aot_module(module, arch=arch, module_dir=folder)
                return module.name, None
            except Exception as e:  # reported per module by the test
                return module.name, f"{type(e).__name__}: {e}"

        with ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1)) as pool:
            return dict(pool.map(compile_one, modules))


def test_kernels_compile_for_cuda(tmp_path):
    archs = _nvrtc_archs()
    if ARCH not in archs:
        pytest.skip(f"this Warp build has no NVRTC for sm_{ARCH} (supported: {sorted(archs) or 'none'})")
    report = tmp_path / "compile.json"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), str(report)], capture_output=True, text=True,
                          env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(report.read_text())
    names = set(result)
    # The exercise reached what it is meant to cover (else the check would pass on nothing).
    for expected in ("uwkernels.stitch", "uwkernels.sweep", "uwkernels.render", "render_camera", "blend_table"):
        assert any(expected in n for n in names), f"{expected} was not loaded by the exercise: {sorted(names)}"
    # The cost kernels, one module for each addressing (indexed, by offsets): a kernel's own module is named
    # after it and its hash.
    for expected in ("matching_cost_cells", "matching_cost_cells_guided", "downsample_cost", "upsample_mix",
                     "small_levels", "upsample_winner_takes_all", "upsample_winner_takes_all_vertices"):
        own = [n for n in names if re.fullmatch(re.escape(expected) + "_[0-9a-f]{8}", n)]
        assert len(own) == 2, (expected, sorted(names))
    pairs = len(MODELS) + len(housing.SHAPES)  # every lens in air, the fisheye in every housing shape
    assert sum("ray_table" in n for n in names) == pairs, sorted(names)
    assert sum("project_points" in n for n in names) >= len(housing.SHAPES), sorted(names)
    failed = {n: e for n, e in result.items() if e is not None}
    assert not failed, "\n".join(f"{n}: {e}" for n, e in failed.items())


if __name__ == "__main__":
    wp.config.quiet = True
    wp.init()
    _exercise()
    with open(sys.argv[1], "w") as f:
        json.dump(_compile_loaded(ARCH), f)
