#!/usr/bin/env bash
# The GPU session in one command: CUDA kernel tests, then the benchmarks, results into DIR.
# Usage (from the repository root, Warp importable): bash profiling/gpu_suite.sh DIR
set -uo pipefail
OUT_DIR="${1:-profiling/results}"
mkdir -p "$OUT_DIR"
export PYTHONUNBUFFERED=1 PYTHONHASHSEED=0
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT_DIR/gpu.txt"
python -c "import warp as wp; wp.init(); print('warp', wp.__version__)" 2>&1 | tail -1 | tee -a "$OUT_DIR/gpu.txt"
# Kernel and stitcher tests on cuda:0 (test files that need Rerun or PyYAML are not collected here).
python -m pytest -q -m cuda tests/uwkernels tests/pipeline/test_runtime.py -p no:cacheprovider 2>&1 | tail -8 | tee "$OUT_DIR/cuda-tests.txt"
python -m pytest -q tests/pipeline/test_stitch_accuracy.py -p no:cacheprovider 2>&1 | tail -4 | tee -a "$OUT_DIR/cuda-tests.txt"
python -m profiling.bench_raytables --device cuda:0 --repeats 50 --json "$OUT_DIR/raytables-cuda.json" 2>&1 | tail -9
for s in published full; do
  python -m profiling.profile_kernels --setting $s --frames tank --json "$OUT_DIR/kernels-$s-cuda.json" 2>&1 | tail -30
  for p in single half fixed16; do
    python -m profiling.bench_stitch --device cuda:0 --setting $s --cost-precision $p --repeats 30 \
      --json "$OUT_DIR/stitch-$s-$p-cuda.json" 2>&1 | tail -10
  done
done
python -m profiling.bench_render --device cuda:0 --repeats 10 --json "$OUT_DIR/render-cuda.json" 2>&1 | tail -10
for p in single half fixed16; do
  python -m profiling.eval_stitch --device cuda:0 --cost-precision $p --out "$OUT_DIR/stitch-accuracy-$p-cuda.json" 2>&1 | tail -9
done
python -m profiling.bench_pipeline --device cuda:0 --setting full --json "$OUT_DIR/pipeline-full-cuda.json" 2>&1 | tail -10
