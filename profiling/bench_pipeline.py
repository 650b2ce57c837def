"""The live pipeline end to end: sustained sets per second and capture-to-panorama latency percentiles.

Four camera streams through ``pipeline.runtime`` (reader threads, synchroniser, bounded queues, the
stitcher on the device, a sink thread), measured in two ways, each with decoding excluded and included:

- throughput: the source delivers on demand, every set is stitched; sets per second over the run;
- live: the source delivers at ``--fps`` (a camera's pace) and the oldest sets are dropped when the
  stitcher falls behind; latency p50 / p90 / p99 from the frames' capture (excluded: when the set is
  handed over; included: when the decoder returned the frame) to the panorama on the host, and the
  share of sets dropped.

Decoding excluded: pre-decoded frames replayed from memory (``ArrayStream``). Decoding included: one MPEG-4
(mp4v) video file per camera, written first from the same frames, decoded by OpenCV's FFmpeg backend in
one reader thread per camera and synchronised by frame number. The frames are the renderer's tank scene.
The bare per-set stage (upload, stitch, download) is also timed with ``StageTimer``.

Settings:
- full: the uwa360 preset (four 2028x1520 cameras), published stitching (1024x1024 matching, 32
  candidates, 2048x1024 panorama); for the GPU.
- cpu: the same rig at scale 0.125 (254x190), 96x96 matching, 16 candidates, 384x192 panorama; a smoke
  run of the benchmark on a CPU (Warp's CPU backend is single-threaded: the numbers are not the GPU's).
Run: python -m profiling.bench_pipeline --device cuda:0 --setting full
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import warp as wp

from profiling.harness import StageTimer, device_name

RESULTS_DIR = Path(__file__).resolve().parent / "results"
SETTINGS = {
    "full": dict(scale=1.0, matching=1024, candidates=32, pano=(2048, 1024), blend_nodes=16, frames=300, fps=30.0),
    "cpu": dict(scale=0.125, matching=96, candidates=16, pano=(384, 192), blend_nodes=8, frames=24, fps=2.0),
}
POSES = 6  # distinct rendered rig poses, cycled


def render_sets(rig, device: str, n: int):
    """n sets of four (H, W, 3) uint8 BGR tank-scene frames along the scene's path."""
    from pipeline.sources import SyntheticStream

    s = SyntheticStream(rig, device, count=n, period=2 * n)
    s.open()
    return [s.read().images for _ in range(n)]


def write_videos(sets, frames: int, folder: Path, fps: float) -> list:
    import cv2

    paths = []
    h, w = sets[0][0].shape[:2]
    for c in range(len(sets[0])):
        path = folder / f"cam{c}.mp4"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise RuntimeError(f"{path}: OpenCV cannot write mp4v here")
        for k in range(frames):
            writer.write(sets[k % len(sets)][c])
        writer.release()
        paths.append(path)
    return paths


class _Health:
    """A sink that keeps the last health sample of the runtime's status reports (NVML on a GPU)."""

    def __init__(self):
        self.samples = []

    def status(self, snap):
        if snap.get("health"):
            self.samples.append(snap["health"])


def _run(streams, stitcher, max_frames=None):
    from pipeline.live import build_runtime
    from pipeline.runtime import RuntimeConfig

    health = _Health()
    rt = build_runtime(stitcher.rig, streams, stitcher, [health],
                       RuntimeConfig(status_interval_s=1e9, max_frames=max_frames))
    t0 = time.perf_counter()
    snap = rt.run()
    wall = time.perf_counter() - t0
    c = snap["counters"]
    out = {
        "wall_s": round(wall, 3),
        "sets_received": c["sets_received"],
        "stitched": c["stitched"],
        "dropped": c["dropped_queue"] + c["dropped_incomplete"] + c["dropped_at_stop"],
        "failed": c["failed"],
        "sets_per_s": c["stitched"] / snap["elapsed_s"] if snap["elapsed_s"] > 0 else 0.0,
        "stages_ms": {k: {q: round(v, 3) for q, v in s.items()} for k, s in snap["stages"].items()},
        "queue_high_water": snap["queue"]["sets_high_water"],
        "upload_method": getattr(rt.stage, "upload_method", None),
        "prefetched_sets": getattr(rt.stage, "prefetched_sets", 0),
    }
    if health.samples:
        last = health.samples[-1]
        out["health_end"] = last
        temps = [s["gpu_temperature_c"] for s in health.samples if "gpu_temperature_c" in s]
        if temps:
            out["gpu_temperature_c_max"] = max(temps)
    lat = snap["stages"].get("latency")
    if lat:
        out.update(latency_p50_ms=lat["p50_ms"], latency_p90_ms=lat["p90_ms"], latency_p99_ms=lat["p99_ms"])
    return out


def run(device: str, setting_name: str, frames: int | None = None, fps: float | None = None,
        repeats: int = 20, decode: bool = True):
    from pipeline.rig import load_rig
    from pipeline.runtime import StitchStage
    from pipeline.sources import ArrayStream, VideoStream
    from pipeline.stitching import Stitcher
    from pipeline.stitching.options import stitch_config
    from pipeline.synth import resize_rig

    setting = SETTINGS[setting_name]
    frames = frames or setting["frames"]
    fps = fps or setting["fps"]
    rig = load_rig("uwa360")
    if setting["scale"] != 1.0:
        rig, _ = resize_rig(rig, round(rig.cameras[0].width * setting["scale"]),
                            round(rig.cameras[0].height * setting["scale"]))
    cfg = stitch_config(dict(matching_size=setting["matching"], candidates=setting["candidates"],
                             pano=setting["pano"], blend_nodes=setting["blend_nodes"]))
    t0 = time.perf_counter()
    stitcher = Stitcher(rig, cfg, device).build()
    wp.synchronize_device(device)
    plan_s = time.perf_counter() - t0
    sets = render_sets(rig, device, POSES)

    stage = StitchStage(stitcher)
    timer = StageTimer(device, warmup=3, repeats=repeats)
    timer.time("set_upload_stitch_download", lambda: stage.process(sets[0], want_points=False))

    results = {}
    # Decoding excluded: frames from memory.
    results["throughput_in_memory"] = _run([ArrayStream(sets, count=frames)], stitcher)
    results["live_in_memory"] = _run([ArrayStream(sets, count=frames, fps=fps)], stitcher)
    if decode:
        with tempfile.TemporaryDirectory(prefix="uw360-bench-") as tmp:
            try:
                paths = write_videos(sets, frames, Path(tmp), fps)
            except (ImportError, RuntimeError) as exc:
                results["decode"] = f"skipped: {exc}"
            else:
                streams = [VideoStream(str(p), (c,)) for c, p in enumerate(paths)]
                results["throughput_decoded"] = _run(streams, stitcher)
                results["live_decoded"] = _run([_Paced(VideoStream(str(p), (c,)), fps) for c, p in enumerate(paths)],
                                               stitcher)
    cam = rig.cameras[0]
    info = dict(setting=setting_name, inputs=f"{len(rig.cameras)}x{cam.width}x{cam.height}",
                matching=cfg.matching_size, candidates=cfg.candidates, pano=f"{cfg.pano_width}x{cfg.pano_height}",
                frames=frames, live_fps=fps, plan_build_s=round(plan_s, 3), device=device_name(device),
                stage_median_ms=timer.results()[0]["median_ms"], upload_method=stage.upload_method,
                upload_trials_ms={k: round(v * 1e3, 3) for k, v in stage.upload_trials_s.items()}, **results)
    return timer, info


class _Paced:
    """A file stream delivered at a camera's pace: a live stream (drops when late), keyed by frame number."""

    def __init__(self, inner, fps):
        self.inner, self.fps = inner, fps
        self.cameras, self.name = inner.cameras, inner.name
        self.live, self.timed_keys = True, False
        self._t0 = None
        self._i = 0

    def open(self):
        self.inner.open()
        self._t0 = time.monotonic()

    def read(self):
        delay = self._t0 + self._i / self.fps - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self._i += 1
        return self.inner.read()

    def close(self):
        self.inner.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None, help="cuda:0 or cpu (default: cuda:0 when present)")
    ap.add_argument("--setting", choices=sorted(SETTINGS), default=None,
                    help="full (default on CUDA) or cpu (default on the CPU)")
    ap.add_argument("--frames", type=int, default=None, help="sets per run (default: the setting's)")
    ap.add_argument("--fps", type=float, default=None,
                    help="camera frame rate of the live runs (default: the setting's)")
    ap.add_argument("--no-decode", action="store_true", help="skip the runs with video decoding")
    ap.add_argument("--json", default=None,
                    help="results file (default: profiling/results/pipeline-SETTING-DEVICE.json)")
    args = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    setting = args.setting or ("full" if wp.get_device(device).is_cuda else "cpu")
    timer, info = run(device, setting, args.frames, args.fps, decode=not args.no_decode)
    print(timer.table())
    for key in ("throughput_in_memory", "live_in_memory", "throughput_decoded", "live_decoded"):
        r = info.get(key)
        if isinstance(r, dict):
            nan = float("nan")
            print(f"{key:22s} {r['sets_per_s']:7.2f} sets/s  latency p50 {r.get('latency_p50_ms', nan):8.1f} ms  "
                  f"p99 {r.get('latency_p99_ms', nan):8.1f} ms  dropped {r['dropped']}/{r['sets_received']}")
    print(f"upload: {info['upload_method']} (trials, median ms: {info['upload_trials_ms'] or 'none on the CPU'})")
    r = info.get("throughput_in_memory") or {}
    parts = [f"{k} {r['stages_ms'][k]['p50_ms']:.2f}" for k in ("upload", "stitch", "download", "queue")
             if k in r.get("stages_ms", {}) and "p50_ms" in r["stages_ms"][k]]
    if parts:
        print("throughput_in_memory per set, p50 ms: " + ", ".join(parts))
    kind = "cpu" if device == "cpu" else wp.get_device(device).name.replace(" ", "-").lower()
    path = Path(args.json) if args.json else RESULTS_DIR / f"pipeline-{setting}-{kind}.json"
    timer.to_json(path, json.loads(json.dumps(info, default=str)))
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
