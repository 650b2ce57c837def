#!/usr/bin/env bash
# The GPU session in one command: benchmarks and CUDA tests in priority order, results into DIR.
# Usage (from the repository root, Warp importable):
#   bash profiling/gpu_suite.sh DIR [DEADLINE_S] [OLD_TREE]
# DEADLINE_S (default 3600): a step runs only if it can finish before this many seconds from the start
# (each step has its own limit, cut to the time left), so that a device call of limited length always
# returns its results. OLD_TREE: a tree of an earlier version (e.g. `git archive 1b47efb uwkernels pipeline
# profiling | tar -x -C OLD_TREE`) timed on the same card as the baseline; its uwa360 preset must build the
# same rig as this tree's (trees before the end caps moved to 65 mm: set UWA360_TUBE_HALF_LENGTH_M = 0.065
# in OLD_TREE/pipeline/presets.py), or the log says that the two stitch different rigs. PART=1, 2 or 3 runs one part
# (see part1 to part3 below) for a call of a few minutes, PART=quick the figures that decide the newest changes
# (about five minutes), PART=ncu the frame's kernels under Nsight Compute; without it parts 1 to 3 run in turn. A part writes
# up to ten files: where a device call brings back only a few, write DIR outside its output folder and
# bring back one archive (e.g. `... gpu_suite.sh /tmp/r ...; tar -czf $OUT/r.tgz -C /tmp r`).
set -u
case "${PART:-}" in
  ""|1|2|3|quick|ncu) ;;
  *) echo "PART must be 1, 2, 3, quick or ncu, not ${PART}" >&2; exit 2 ;;
esac
OUT_DIR="${1:-profiling/results}"
DEADLINE="${2:-3600}"
OLD="${3:-}"
ROOT=$PWD
mkdir -p "$OUT_DIR"
OUT_DIR=$(cd "$OUT_DIR" && pwd)
[ -n "$OLD" ] && OLD=$(cd "$OLD" && pwd)
LOG="$OUT_DIR/log.txt"
export PYTHONUNBUFFERED=1 PYTHONHASHSEED=0
T0=$(date +%s)
step() { echo "=== [$(( $(date +%s) - T0 ))s] $*" | tee -a "$LOG"; }
# limited LIMIT CMD...: CMD under a timeout of min(LIMIT, time left - 15 s), skipped under 10 s.
limited() {
  local lim=$1; shift
  local left=$(( DEADLINE - ($(date +%s) - T0) - 15 ))
  [ "$left" -lt "$lim" ] && lim=$left
  if [ "$lim" -lt 10 ]; then echo "skipped (deadline): $*" | tee -a "$LOG"; return 0; fi
  timeout "$lim" "$@" >> "$LOG" 2>&1 || echo "exit $?: $*" | tee -a "$LOG"
}
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv,noheader | tee "$OUT_DIR/gpu.txt"
python -c "import warp as wp; wp.init(); print('warp', wp.__version__)" 2>&1 | tail -1 | tee -a "$OUT_DIR/gpu.txt"

# The tests run in parallel workers where pytest-xdist is installed (pyproject.toml's addopts), else in this
# process, with addopts less its -n.
if python -c "import xdist" 2>/dev/null; then PYTEST=(python -m pytest); else
  PYTEST=(python -m pytest -o "addopts=-ra --strict-markers"); fi

# Every variant names all three kernel fields: one left out is the device's choice (on CUDA float16 images,
# textures, one thread per cell: the default frames already time that). KERNEL_SINGLE is the path before it:
# float32 images, bilinear in the kernel, one thread per candidate.
KERNEL_SINGLE="--image-precision single --sampler kernel --matching-order candidates"
# precision_option PRECISION: the option selecting a cost storage (a name without spaces), none for default
# (the configuration's own storage)
precision_option() { [ "$1" = default ] || echo "--cost-precision $1"; }
# stitch_bench SETTING PRECISION LIMIT_S [LABEL ARGS...]: LABEL names the json, ARGS go to bench_stitch (e.g.
# images-half --image-precision half --sampler kernel --matching-order candidates); pipeline_bench FRAMES LIMIT_S; cuda_tests LIMIT_S
stitch_bench() {
  local setting=$1 precision=$2 lim=$3 label=${4:-}
  shift 3; [ $# -gt 0 ] && shift
  step "stitch $setting $precision${label:+ $label}"
  limited "$lim" python -m profiling.bench_stitch --device cuda:0 --setting "$setting" $(precision_option "$precision") \
    --repeats 30 "$@" --json "$OUT_DIR/stitch-$setting-$precision${label:+-$label}-cuda.json"
}
pipeline_bench() {
  step "live pipeline, four 2028x1520 streams, $1 frames"
  limited "$2" python -m profiling.bench_pipeline --device cuda:0 --setting full --frames "$1" \
    --json "$OUT_DIR/pipeline-full-cuda.json"
}
cuda_tests() {
  step "CUDA tests (kernels, stitch stage, CPU against CUDA stitching)"
  # Test files that need Rerun or PyYAML are not collected here.
  limited "$1" "${PYTEST[@]}" -q -m cuda tests/uwkernels tests/pipeline/test_runtime.py -p no:cacheprovider
  limited 200 "${PYTEST[@]}" -q tests/pipeline/test_stitch_accuracy.py -p no:cacheprovider
}
# new_path_tests LIMIT_S: the CUDA tests of the paths new since the last GPU run
new_path_tests() {
  step "CUDA tests of the paths new since the last GPU run (the preparation into the textures, the texture sampler's guides and blend, the small levels in one launch, the costs and the sweep grid addressed by offsets, the sweep table)"
  limited "$1" "${PYTEST[@]}" -q -m cuda -p no:cacheprovider tests/uwkernels/test_sweep.py \
    tests/uwkernels/test_coststore.py tests/uwkernels/test_remap_blend.py tests/pipeline/test_runtime.py \
    -k "prepare or texture or pyramid or small or packed or store or blend or stitch_stage or fused_upsample \
        or stacked or known_shift or downsample or upsample or sweep_table or visibility"
  # about 30 s with the CPU modules compiled, over 60 s without
  limited 150 "${PYTEST[@]}" -q -p no:cacheprovider tests/pipeline/test_stitch_accuracy.py -k "texture_path or agree"
}
# old_profile SETTING [FRAMES]: the per-kernel profile of the baseline tree, on the same card (FRAMES tank or
# textured, default tank)
old_profile() {
  [ -z "$OLD" ] && return 0
  local frames=${2:-tank}
  step "baseline per-kernel profile: $OLD, $1, $frames frames"
  (cd "$OLD" && PYTHONPATH="$OLD:${PYTHONPATH:-}" limited 45 python -m profiling.profile_kernels --setting "$1" \
    --frames "$frames" --json "$OUT_DIR/old-kernels-$1${2:+-$frames}-cuda.json")
}
# accuracy PRECISION [LABEL ARGS...]: as stitch_bench, ARGS to eval_stitch
accuracy() {
  local precision=$1 label=${2:-}
  shift; [ $# -gt 0 ] && shift
  step "stitching accuracy on the GPU, $precision${label:+ $label}"
  limited 150 python -m profiling.eval_stitch --device cuda:0 $(precision_option "$precision") "$@" \
    --out "$OUT_DIR/stitch-accuracy-$precision${label:+-$label}-cuda.json"
}
# group_variants [SETTING] VARIANT...: the frame of SETTING (published or full, default published) with
# compile-time sizes replaced (stitch.LARGE_QUAD_PX for the rasteriser in three passes (0: one);
# stitch.OCCUPANCY_TILE for the inpainting's march map; aggregate.SMALL_LEVEL_THREADS;
# coststore.DIRECT_LOADS; the register caps *_REGISTERS), from copies of this tree (files
# stitch-SETTING-CONST-G[+CONST-G...]-cuda.json). A VARIANT is CONST:FILE:G, or several joined by "+" to
# replace them together (default: the rasteriser's and the march map's sizes).
group_variants() {
  local setting=published name part file const g copy tag ok
  case "${1:-}" in published|full) setting=$1; shift ;; esac
  [ $# -eq 0 ] && set -- LARGE_QUAD_PX:uwkernels/stitch.py:16 LARGE_QUAD_PX:uwkernels/stitch.py:8 \
    LARGE_QUAD_PX:uwkernels/stitch.py:32 OCCUPANCY_TILE:uwkernels/stitch.py:2 OCCUPANCY_TILE:uwkernels/stitch.py:8
  for name in "$@"; do
    tag=$(echo "$name" | sed -E 's/:[^:+]*:/-/g')
    copy=/tmp/uw360-$tag
    rm -rf "$copy" && mkdir -p "$copy" && cp -r "$ROOT/uwkernels" "$ROOT/pipeline" "$ROOT/profiling" "$copy/"
    ok=1
    for part in $(echo "$name" | tr + ' '); do
      IFS=: read -r const file g <<< "$part"
      sed -i "s/^$const = [0-9]*$/$const = $g/" "$copy/$file"
      grep -q "^$const = $g$" "$copy/$file" || { echo "could not set $const in $file" | tee -a "$LOG"; ok=0; }
    done
    step "variant, $setting: ${tag//-/ = }"
    [ "$ok" = 1 ] || continue
    (cd "$copy" && PYTHONPATH="$copy:${PYTHONPATH:-}" limited 60 python -m profiling.bench_stitch --device cuda:0 \
      --setting "$setting" --repeats 30 --json "$OUT_DIR/stitch-$setting-$tag-cuda.json")
  done
}
costlayout() {
  step "the first downsampling and a read of the volume, fixed16 against fixed16x4"
  limited 40 python -m profiling.bench_costlayout --device cuda:0 --json "$OUT_DIR/costlayout-cuda.json"
}
old_bench() {
  [ -z "$OLD" ] && return 0
  step "baseline: $OLD, $1"
  cmp -s <(grep '^UWA360_' "$OLD/pipeline/presets.py") <(grep '^UWA360_' "$ROOT/pipeline/presets.py") ||
    echo "warning: the baseline tree's uwa360 preset differs from this tree's (different rigs)" | tee -a "$LOG"
  (cd "$OLD" && PYTHONPATH="$OLD:${PYTHONPATH:-}" limited 90 python -m profiling.bench_stitch --device cuda:0 \
    --setting "$1" --repeats 30 --json "$OUT_DIR/old-stitch-$1-cuda.json")
}
# The three parts, in priority order. PART=N runs only part N, so that a device machine that may be taken
# back mid-call loses at most one part: 1 the headline figures (the default fixed16x4 at the published setting, the
# matching variants and the CUDA tests of the newest paths first, so that a short call still decides the
# matching and checks the new CUDA code; then the float32 kernel frame, the same-card baseline, the pyramid by
# threshold, the live pipeline, the per-kernel profile, the full setting and the other variants), 2 the
# accuracy on the GPU and the CUDA tests, 3 the rest.
part1() {
  stitch_bench published fixed16x4 90
  step "matching alone, by thread layout and sampler (graph replays)"
  limited 60 python -m profiling.bench_matching --device cuda:0 --json "$OUT_DIR/matching-cuda.json"
  new_path_tests 120
  stitch_bench published fixed16x4 60 kernel $KERNEL_SINGLE
  old_bench published
  stitch_bench published sqrt8 40
  step "cost pyramid and selection, by slice-parallel threshold (graph replays)"
  limited 60 python -m profiling.bench_pyramid --device cuda:0 --json "$OUT_DIR/pyramid-cuda.json"
  limited 40 python -m profiling.bench_pyramid --device cuda:0 --precision sqrt8 --json "$OUT_DIR/pyramid-sqrt8-cuda.json"
  pipeline_bench 100 120
  step "per-kernel profile, published"
  limited 60 python -m profiling.profile_kernels --setting published --frames tank --json "$OUT_DIR/kernels-published-cuda.json"
  stitch_bench full fixed16x4 90
  stitch_bench full fixed16x4 60 kernel $KERNEL_SINGLE
  stitch_bench published fixed16x4 60 cells --image-precision single --sampler kernel --matching-order cells
  stitch_bench published fixed16x4 60 images-half --image-precision half --sampler kernel --matching-order candidates
  limited 60 python -m profiling.profile_kernels --setting published --frames tank $KERNEL_SINGLE \
    --json "$OUT_DIR/kernels-published-kernel-cuda.json"
}
part2() {
  # The accuracy of the default (fixed16x4, the costs of fixed16; on CUDA float16 images through the texture units) and of the
  # float32 kernel path beside it: "metrics within 1 %" is judged against float32 storage (part 3, and the
  # earlier runs).
  accuracy fixed16x4
  accuracy sqrt8
  accuracy fixed16x4 kernel $KERNEL_SINGLE
  cuda_tests 240
}
part3() {
  group_variants
  costlayout
  stitch_bench published single 60
  stitch_bench full single 60
  stitch_bench full sqrt8 60
  step "per-kernel profile, full"
  limited 60 python -m profiling.profile_kernels --setting full --frames tank --json "$OUT_DIR/kernels-full-cuda.json"
  accuracy half
  accuracy single
  accuracy fixed16x4 images-half --image-precision half --sampler kernel --matching-order candidates
  stitch_bench published half 60
  stitch_bench full half 60
  old_bench full
  step "ray tables, renderer"
  limited 60 python -m profiling.bench_raytables --device cuda:0 --repeats 50 --json "$OUT_DIR/raytables-cuda.json"
  limited 120 python -m profiling.bench_render --device cuda:0 --repeats 10 --json "$OUT_DIR/render-cuda.json"
}
# quick: the figures that decide the newest changes: the published and the full frame against the same-card
# baseline, each with the compile-time switches around their defaults; the CUDA tests of the newest paths;
# the accuracy; the per-kernel profiles of both trees; the pyramid alone; then the remaining CUDA tests, the
# live pipeline and Nsight Compute's view of the frame.
partquick() {
  stitch_bench published default 60
  old_bench published
  group_variants published DIRECT_LOADS:uwkernels/coststore.py:0 INPAINT_REGISTERS:uwkernels/stitch.py:0 \
    DIRECT_LOADS:uwkernels/coststore.py:0+INPAINT_REGISTERS:uwkernels/stitch.py:0 \
    SMALL_LEVEL_THREADS:uwkernels/aggregate.py:1024
  stitch_bench full default 40
  old_bench full
  group_variants full DIRECT_LOADS:uwkernels/coststore.py:0 INPAINT_REGISTERS:uwkernels/stitch.py:0
  new_path_tests 150
  accuracy default
  step "per-kernel profile, published, tank frames"
  limited 45 python -m profiling.profile_kernels --setting published --frames tank \
    --json "$OUT_DIR/kernels-published-cuda.json"
  old_profile published
  step "cost pyramid and selection, by threshold and small-level launch (graph replays)"
  limited 60 python -m profiling.bench_pyramid --device cuda:0 --json "$OUT_DIR/pyramid-cuda.json"
  # The whole CUDA run took 117 to 359 s on H200s (the longer ones compiling changed modules first).
  cuda_tests 300
  pipeline_bench 100 60
  ncu_profile published tank
}
# ncu_profile SETTING FRAMES: one frame's kernels under Nsight Compute (profiling/ncu_frame.py): the report
# (ncu-SETTING-FRAMES.ncu-rep), its details page as text and one line per launch (.md)
ncu_profile() {
  local ncu name=ncu-$1-$2
  ncu=$(command -v ncu || ls /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | tail -1)
  [ -z "$ncu" ] && { echo "no Nsight Compute (ncu) on this machine" | tee -a "$LOG"; return 0; }
  step "Nsight Compute: one $1 frame, $2 frames ($ncu)"
  limited 240 "$ncu" --profile-from-start off --clock-control none --section SpeedOfLight --section LaunchStats \
    --section Occupancy --section WarpStateStats --section SchedulerStats --section MemoryWorkloadAnalysis \
    --section ComputeWorkloadAnalysis -f -o "$OUT_DIR/$name" python -m profiling.ncu_frame --setting "$1" --frames "$2"
  [ -f "$OUT_DIR/$name.ncu-rep" ] && "$ncu" --import "$OUT_DIR/$name.ncu-rep" --page details > "$OUT_DIR/$name.txt" 2>&1
  [ -f "$OUT_DIR/$name.txt" ] && python -m profiling.ncu_frame --summarise "$OUT_DIR/$name.txt" > "$OUT_DIR/$name.md"
}
partncu() {
  ncu_profile published tank
  ncu_profile full tank
}
if [ -n "${PART:-}" ]; then "part$PART"; else part1; part2; part3; fi
step done
grep -h "passed\|failed" "$LOG" | tail -4 > "$OUT_DIR/cuda-tests.txt"
