"""``uw360 run`` (the live pipeline as a service) and the pipeline demo (``demo_main``).

``uw360 run --rig FILE|PRESET --source synthetic|DIR|VIDEO...|URL...`` reads synchronised rig frames
(``pipeline.sources``), stitches them on the GPU or the CPU (``pipeline.stitching``) in the runtime of
``pipeline.runtime`` and writes them to Rerun and files (``pipeline.sinks``) until the input ends,
``--max-frames`` sets were processed, or Ctrl-C / SIGTERM (a clean stop: the current frame is finished and
every output is completed).

``demo_main(args)`` runs the synthetic tank scene through the whole pipeline at a size that finishes in
about a minute on a two-core CPU, writes a Rerun recording, a panorama image and video, and prints where
they are.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from .errors import Uw360Error
from .argtypes import positive_int as _positive_int, non_negative_int as _non_negative_int, positive_float as _positive_float, non_negative_float as _non_negative_float, device as _device, size as _size_arg
from .stitching.options import PUBLISHED_SIZES, add_stitch_options, plan_cache, stitch_config

log = logging.getLogger("uw360.live")

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_INTERRUPTED = 130

# Stitching settings when none are given: the published ones on CUDA; on the CPU (Warp's CPU backend is
# single-threaded) a reduced set that keeps a frame under a second at the preset's full resolution.
CUDA_STITCH = dict(PUBLISHED_SIZES, blend_nodes=16)
CPU_STITCH = dict(matching_size=128, candidates=16, pano=(512, 256), blend_nodes=8)
# The synthetic source renders the rig at this scale of its calibrated size unless --size says otherwise.
SYNTHETIC_SCALE = {"cpu": 0.125, "cuda": 1.0}
SYNTHETIC_FPS = 10.0

# The demo: small enough for about a minute on two CPU cores from a cold kernel cache.
DEMO_OUT = "uw360-demo"
DEMO_FRAMES = {"cpu": 36, "cuda": 120}
DEMO_SCALE = {"cpu": 0.125, "cuda": 0.5}
DEMO_STITCH = {"cpu": dict(matching_size=96, candidates=16, pano=(384, 192), blend_nodes=8),
               "cuda": dict(matching_size=512, candidates=32, pano=(2048, 1024), blend_nodes=16)}
DEMO_POINTS_EVERY = 4
DEMO_FPS = 10.0

_SAVED_FILES = {"png": "pano/*.png", "exr": "distance/*.exr with measured/*.png", "ply": "ply/*.ply"}
SAVE_KINDS = tuple(_SAVED_FILES)


# ----------------------------------------------------------------------------------------- parsing


def _save_kinds(text: str) -> tuple:
    kinds = tuple(k.strip().lower() for k in text.split(",") if k.strip())
    bad = [k for k in kinds if k not in SAVE_KINDS]
    if bad or not kinds:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of {', '.join(SAVE_KINDS)}, got {text!r}")
    return kinds


def _port(text: str) -> int:
    v = _non_negative_int(text)
    if v > 65535:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}")
    return v


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``run`` to the ``uw360`` subcommands."""
    from .runtime import (DEFAULT_QUEUE_SIZE, DEFAULT_RECONNECT_MAX_S, DEFAULT_STATUS_INTERVAL_S,
                          DEFAULT_SYNC_TIMEOUT_S, DEFAULT_SYNC_TOLERANCE_S)
    from .sinks import DEFAULT_BIND, DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT, POINTS_EVERY
    from .sources import DEFAULT_OPEN_TIMEOUT_S, DEFAULT_READ_TIMEOUT_S
    from .storage import DEFAULT_MIN_FREE_BYTES

    p = subparsers.add_parser(
        "run", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="the live pipeline: synchronised camera streams -> 360-degree RGB-D panoramas -> Rerun and files",
        description=(
            "Stitch a rig's synchronised frames into equirectangular colour and distance panoramas, continuously,\n"
            "and show or record them. Sources (--source):\n"
            "  synthetic             the renderer's tank scene seen by a moving rig (--size, --fps)\n"
            "  DIR                   cam0/ .. camN/ folders of <frame>.<ext> images (frames matched by number),\n"
            "                        or 2x2 mosaic images directly in DIR (cam0 top-left .. cam3 bottom-right)\n"
            "  VIDEO [VIDEO ...]     one video file per camera in rig order, or one 2x2 mosaic video\n"
            "  URL [URL ...]         rtsp://... streams, one per camera or one 2x2 mosaic; frames are matched\n"
            "                        by arrival time (--sync-tolerance); a stream that stops is reopened with\n"
            "                        back-off (up to --reconnect-max seconds apart) without a restart\n"
            "A set lacking a camera (missing, corrupt or wrong-sized image, a stream down) is counted and dropped,\n"
            "or stitched with that camera's last good image with --degraded. Live sources keep the queues short\n"
            "and drop the oldest sets when the stitcher falls behind; files and an unpaced synthetic source\n"
            "stitch every frame.\n"
            "Outputs: --rerun FILE.rrd (a recording) and/or --serve (a live viewer on this machine: panorama,\n"
            "distance and where stereo measured it, point cloud, cameras, stage times, latency, frame rate, GPU\n"
            "temperature and memory); --record DIR writes DIR/panorama.mp4, DIR/panorama.png (last),\n"
            "DIR/summary.json and, with --save, DIR/pano/NNNNNN.png, DIR/distance/NNNNNN.exr with\n"
            "DIR/measured/NNNNNN.png (255 where stereo measured the distance, 0 where it was inpainted),\n"
            "DIR/ply/NNNNNN.ply. For runs of days, --segment-minutes\n"
            "splits the video and the recording into files, --keep-gb bounds what is kept and --min-free-gb keeps\n"
            "space free on the disk (oldest files deleted first; file outputs pause when nothing is left to delete).\n"
            "Stops at the end of the input, after --max-frames sets, or on Ctrl-C / SIGTERM (the current frame is\n"
            "finished and every file completed; a second Ctrl-C aborts). A status line goes to stderr every\n"
            "--status-every seconds; the final counters and latency percentiles go to stdout.\n"
            "Exit codes: 0 done, 1 the pipeline failed (no source could be opened, stitching kept failing),\n"
            "2 usage or input error, 130 interrupted."),
    )
    p.add_argument("--rig", required=True, metavar="FILE|PRESET",
                   help="the rig calibration (native uw360 JSON, Basalt JSON, Kalibr YAML, OpenCV TSCM YAML) or a "
                        "preset (uwa360, fukushima); the frames must have its image size")
    p.add_argument("--source", required=True, nargs="+", metavar="SRC",
                   help="synthetic, a folder, video file(s) or stream URL(s) (see above)")
    p.add_argument("--device", type=_device, default=None, metavar="cpu|cuda[:N]",
                   help='Warp device (default: "cuda:0" when Warp sees a CUDA device, else "cpu", said once)')
    p.add_argument("--rerun", default=None, metavar="FILE.rrd", help="write a Rerun recording to FILE.rrd")
    p.add_argument("--serve", action="store_true",
                   help="serve the recording live: a gRPC server for Rerun viewers and the web viewer "
                        f"(at http://{DEFAULT_BIND}:{DEFAULT_WEB_PORT} by default; the address is printed)")
    p.add_argument("--bind", default=DEFAULT_BIND, metavar="ADDRESS",
                   help=f"address the servers of --serve listen on (default: {DEFAULT_BIND}, this machine only; "
                        "0.0.0.0 opens them to the network)")
    p.add_argument("--grpc-port", type=_port, default=DEFAULT_GRPC_PORT, metavar="PORT",
                   help=f"gRPC port of --serve (default: {DEFAULT_GRPC_PORT})")
    p.add_argument("--web-port", type=_port, default=DEFAULT_WEB_PORT, metavar="PORT",
                   help=f"web viewer port of --serve, 0 for no web viewer (default: {DEFAULT_WEB_PORT})")
    p.add_argument("--record", default=None, metavar="DIR",
                   help="write panorama.mp4, panorama.png (the last one), summary.json and the --save files into DIR "
                        "(created; a non-empty DIR is refused unless --overwrite)")
    p.add_argument("--video-fps", type=_positive_float, default=None, metavar="F",
                   help=f"frame rate written into panorama.mp4 (default: the synthetic source's --fps, else "
                        f"{SYNTHETIC_FPS:g})")
    p.add_argument("--save", type=_save_kinds, default=(), metavar="png,exr,ply",
                   help="with --record, also write per-set files: png (colour panorama), exr (distance, metres, "
                        "channel Y, with measured/NNNNNN.png: 255 where stereo measured it), ply (coloured point "
                        "cloud)")
    p.add_argument("--save-every", type=_positive_int, default=1, metavar="N",
                   help="write the --save files of every N-th set (default: 1)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty --record folder")
    g = p.add_argument_group("long recordings")
    g.add_argument("--segment-minutes", type=_positive_float, default=None, metavar="M",
                   help="split panorama.mp4 and the --rerun recording into files of M minutes each "
                        "(panorama-0000.mp4, ..., FILE-0000.rrd, ...; each complete in itself; default: one file each)")
    g.add_argument("--keep-gb", type=_positive_float, default=None, metavar="GB",
                   help="keep at most GB gigabytes of this run's recorded files (completed segments and --save "
                        "files, oldest deleted first; default: no limit)")
    g.add_argument("--min-free-gb", type=_non_negative_float, default=DEFAULT_MIN_FREE_BYTES / 1e9, metavar="GB",
                   help="keep GB gigabytes free on each disk written to: the oldest completed files of this run are "
                        "deleted first, and when none is left the file outputs pause until space is back (the "
                        f"stitching and the viewer go on; 0: off; default: {DEFAULT_MIN_FREE_BYTES / 1e9:g})")
    p.add_argument("--max-frames", type=_positive_int, default=None, metavar="N",
                   help="stop after N sets were processed (default: run until the input ends or Ctrl-C)")
    g = p.add_argument_group("synthetic source")
    g.add_argument("--size", type=_size_arg, default=None, metavar="WxH",
                   help=f"render the cameras at W x H (default: {SYNTHETIC_SCALE['cpu']:g} of the rig's size on the "
                        f"CPU, the rig's size on CUDA)")
    g.add_argument("--fps", type=_non_negative_float, default=SYNTHETIC_FPS, metavar="F",
                   help=f"frame rate of the synthetic cameras; 0 renders on demand so that every frame is "
                        f"stitched (default: {SYNTHETIC_FPS:g})")
    g = p.add_argument_group("stitching")
    add_stitch_options(g, {"on CUDA": CUDA_STITCH, "on the CPU": CPU_STITCH})
    g.add_argument("--cuda-graph", choices=("auto", "on", "off"), default="auto",
                   help="replay the per-frame kernels as a captured graph (default auto: on CUDA)")
    g = p.add_argument_group("synchronisation and streams")
    g.add_argument("--degraded", action="store_true",
                   help="stitch sets that lack cameras with the last good image of each missing camera "
                        "(default: drop them)")
    g.add_argument("--sync-tolerance", type=_non_negative_float, default=None, metavar="S",
                   help=f"largest arrival-time difference of one set's frames for streams, in seconds (default: "
                        f"{DEFAULT_SYNC_TOLERANCE_S:g}); files and the synthetic source match frame numbers exactly")
    g.add_argument("--sync-timeout", type=_positive_float, default=DEFAULT_SYNC_TIMEOUT_S, metavar="S",
                   help=f"give up waiting for a set's missing cameras after S seconds "
                        f"(default: {DEFAULT_SYNC_TIMEOUT_S:g})")
    g.add_argument("--queue", type=_positive_int, default=DEFAULT_QUEUE_SIZE, metavar="N",
                   help=f"sets waiting for the stitcher; live sources drop the oldest beyond N "
                        f"(default: {DEFAULT_QUEUE_SIZE})")
    g.add_argument("--rtsp-transport", choices=("tcp", "udp"), default="tcp",
                   help="RTSP transport (default: tcp; some servers offer only udp)")
    g.add_argument("--timeout", type=_positive_float, default=DEFAULT_READ_TIMEOUT_S, metavar="S",
                   help=f"a stream delivering no frame for S seconds counts as stopped "
                        f"(default: {DEFAULT_READ_TIMEOUT_S:g}; opening may take {DEFAULT_OPEN_TIMEOUT_S:g} s)")
    g.add_argument("--reconnect-max", type=_positive_float, default=DEFAULT_RECONNECT_MAX_S, metavar="S",
                   help=f"longest wait between reconnection attempts, in seconds "
                        f"(default: {DEFAULT_RECONNECT_MAX_S:g})")
    g = p.add_argument_group("viewer and reports")
    g.add_argument("--points-every", type=_non_negative_int, default=POINTS_EVERY, metavar="N",
                   help=f"log the point cloud to Rerun every N sets, 0 never (default: {POINTS_EVERY})")
    g.add_argument("--measured-every", type=_non_negative_int, default=1, metavar="N",
                   help="log where stereo measured the distance (mask and share) to Rerun every N sets, 0 never "
                        "(default: 1)")
    g.add_argument("--status-every", type=_positive_float, default=DEFAULT_STATUS_INTERVAL_S, metavar="S",
                   help=f"status line on stderr every S seconds (default: {DEFAULT_STATUS_INTERVAL_S:g})")
    p.add_argument("-v", "--verbose", action="store_true", help="show Warp's own messages (kernel compilation)")
    p.set_defaults(func=run)
    return p


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the pipeline demo beyond those ``uw360 demo`` already has (--rig, --device, --out,
    --scale, --overwrite, -v)."""
    parser.add_argument("--frames", type=_positive_int, default=None, metavar="N",
                        help=f"frames to stitch (default: {DEMO_FRAMES['cpu']} on the CPU, "
                             f"{DEMO_FRAMES['cuda']} on CUDA)")


# ------------------------------------------------------------------------------------------ helpers


class _StderrFormatter(logging.Formatter):
    def __init__(self, prefix):
        super().__init__()
        self.prefix = prefix

    def format(self, record):
        level = "" if record.levelno < logging.WARNING else f"{record.levelname.lower()}: "
        return f"{self.prefix}: {level}{record.getMessage()}"


@contextlib.contextmanager
def _logging_to_stderr(prefix: str):
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_StderrFormatter(prefix))
    old_level, old_propagate = log.level, log.propagate
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False
    try:
        yield
    finally:
        log.removeHandler(handler)
        log.setLevel(old_level)
        log.propagate = old_propagate


@contextlib.contextmanager
def _signals_stop(runtime):
    """SIGINT and SIGTERM stop the runtime cleanly; a second signal aborts (KeyboardInterrupt)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = []

    def handler(signum, frame):
        if received:
            raise KeyboardInterrupt
        received.append(signum)
        name = "Ctrl-C" if signum == signal.SIGINT else "SIGTERM"
        runtime.stop("interrupted" if signum == signal.SIGINT else "terminated")
        log.warning(f"{name}: stopping - finishing the current frame and closing the outputs "
                    "(again to abort)")

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield received
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


def _quiet_decoders(verbose: bool) -> None:
    """FFmpeg (inside OpenCV) prints every failed connection and damaged packet; the runtime reports them
    itself, counted and rate-limited. Both variables are read when OpenCV first uses them."""
    if not verbose:
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
        os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")


def _prepare_folder(path: Path, overwrite: bool, option: str) -> None:
    if path.exists() and not path.is_dir():
        raise Uw360Error(f"{path}: exists and is not a folder; choose another {option}")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise Uw360Error(f"{path}: the folder is not empty; pass --overwrite to write into it, "
                         f"or choose another {option}")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise Uw360Error(f"{path}: cannot create the folder: {exc.strerror or exc}") from None


def _rig_for_synthetic(rig, size, scale, workdir: Path):
    """The rig resampled to ``size`` (or by ``scale``), and its masks (written into workdir for the
    stitcher, which reads masks from files)."""
    import dataclasses

    from .synth import resize_rig

    if size is None:
        if scale == 1.0:
            return rig, None
        w = max(8, int(round(rig.cameras[0].width * scale)))
        h = max(8, int(round(rig.cameras[0].height * scale)))
        size = (w, h)
    small, masks = resize_rig(rig, *size)
    if any(m is not None for m in masks):
        import cv2

        cams = []
        for i, (cam, m) in enumerate(zip(small.cameras, masks)):
            if m is not None:
                path = workdir / f"mask{i}.png"
                cv2.imwrite(str(path), (m > 0).astype(np.uint8) * 255)
                cam = dataclasses.replace(cam, mask=str(path))
            cams.append(cam)
        small = dataclasses.replace(small, cameras=cams)
    return small, masks


def _check_stitchable(rig) -> None:
    sizes = {(c.width, c.height) for c in rig.cameras}
    if len(sizes) != 1:
        raise Uw360Error(f"rig {rig.name!r}: stitching needs cameras of one image size, the rig has {sorted(sizes)}")
    if len(rig.cameras) < 2:
        raise Uw360Error(f"rig {rig.name!r} has {len(rig.cameras)} camera: stitching needs at least two")


def _summary_text(snap: dict) -> list:
    c = snap["counters"]
    lines = [
        f"sets: {c['sets_received']} received, {c['stitched']} stitched, {c['failed']} failed, "
        f"{c['dropped_incomplete']} dropped incomplete, {c['dropped_queue']} dropped behind, "
        f"{c['dropped_at_stop']} dropped at stop ({c['sets_degraded']} stitched degraded)",
        f"frames: {sum(c['frames_good'])} good, {sum(c['frames_bad'])} bad "
        f"(per camera: {', '.join(str(b) for b in c['frames_bad'])}), {c['frames_late']} late, "
        f"{c['frames_stale']} stale after connecting; {c['reconnects']} reconnects, {c['stream_errors']} stream "
        f"errors, {c['sink_errors']} output errors",
        f"{snap['fps_mean']:.2f} sets per second over {snap['elapsed_s']:.1f} s",
    ]
    for name in ("latency", "decode", "stitch", "sink"):
        s = snap["stages"].get(name)
        if s:
            lines.append(f"{name}: p50 {s['p50_ms']:.1f} ms, p99 {s['p99_ms']:.1f} ms, max {s['max_ms']:.1f} ms")
    return lines


def _files_text(paths: list, default) -> str:
    """panorama.mp4, or panorama-0000.mp4 .. panorama-0012.mp4 (13 files) for segments."""
    if not paths:
        return Path(default).name
    if len(paths) == 1:
        return Path(paths[0]).name
    return f"{Path(paths[0]).name} .. {Path(paths[-1]).name} ({len(paths)} files)"


def _disk_text(budget) -> list:
    d = budget.summary()
    if not (d["deleted_files"] or d["skipped_writes"] or d["pauses"]):
        return []
    return [f"disk: {d['deleted_files']} old files deleted ({d['deleted_bytes'] / 1e9:.3g} GB), "
            f"{d['skipped_writes']} writes skipped in {d['pauses']} pause(s) for lack of space"]


def _jsonable(snap: dict) -> dict:
    return json.loads(json.dumps(snap, default=lambda o: str(o)))


# --------------------------------------------------------------------------------------------- run


def build_runtime(rig, streams, stitcher, sinks, config, on_set=None, graph=None):
    """The runtime around a built stitcher (for the command, the demo, tests and benchmarks)."""
    from .runtime import Runtime, StitchStage

    stage = StitchStage(stitcher, graph=graph)  # compiles every per-frame kernel before any reader starts
    log.info(f"per-frame kernels ready in {stage.warm_up_s:.1f} s")
    info = {"rig": rig, "ncam": len(rig.cameras), "device": stitcher.device,
            "panorama": f"{stitcher.config.pano_width}x{stitcher.config.pano_height}",
            "cameras": f"{len(rig.cameras)} x {stitcher.width}x{stitcher.height}"}
    return Runtime(streams, stage, sinks, config, ncam=len(rig.cameras), info=info, on_set=on_set)


def run(args) -> int:
    """``uw360 run``: returns the exit code (input errors raise Uw360Error, reported by the CLI)."""
    from .cli import init_warp, load_rig_arg, resolve_device
    from .runtime import RuntimeConfig
    from .sinks import LatestSink, RerunSink, StillsSink, VideoSink
    from .sources import SourceOptions, open_source
    from .stitching import Stitcher
    from .storage import DiskBudget, segment_pattern

    with _logging_to_stderr("uw360 run"):
        _quiet_decoders(getattr(args, "verbose", False))
        if args.save and args.record is None:
            raise Uw360Error("--save needs --record DIR (the folder the files go into)")
        for name, value in (("--segment-minutes", args.segment_minutes), ("--keep-gb", args.keep_gb)):
            if value is not None and args.record is None and args.rerun is None:
                raise Uw360Error(f"{name} applies to the files of --record DIR and --rerun FILE.rrd; neither is given")
        wp = init_warp(getattr(args, "verbose", False))
        device = resolve_device(args.device, wp)
        kind = "cpu" if device == "cpu" else "cuda"
        rig = load_rig_arg(args.rig)
        synthetic = args.source == ["synthetic"]
        if args.size is not None and not synthetic:
            raise Uw360Error("--size applies to the synthetic source only: other frames must have the rig's size")
        workdir = tempfile.TemporaryDirectory(prefix="uw360-run-")
        masks = None
        if synthetic:
            rig, masks = _rig_for_synthetic(rig, args.size, SYNTHETIC_SCALE[kind], Path(workdir.name))
        _check_stitchable(rig)
        options = SourceOptions(transport=args.rtsp_transport, read_timeout_s=args.timeout, fps=args.fps or None,
                                device=device, masks=masks)
        streams = open_source(args.source, rig, options)
        record = Path(args.record).expanduser() if args.record else None
        if record is not None:
            _prepare_folder(record, args.overwrite, "--record")
        cfg = stitch_config(CUDA_STITCH if kind == "cuda" else CPU_STITCH, args)
        log.info(f"rig {rig.name!r}: {len(rig.cameras)} cameras of {rig.cameras[0].width}x{rig.cameras[0].height}; "
                 f"building the stitching plan on {device} ({cfg.matching_size}x{cfg.matching_size} matching, "
                 f"{cfg.candidates} candidates, {cfg.pano_width}x{cfg.pano_height} panorama) ...")
        t0 = time.perf_counter()
        stitcher = Stitcher(rig, cfg, device).build(cache_dir=plan_cache(args))
        wp.synchronize_device(device)
        log.info(f"plan ready in {time.perf_counter() - t0:.1f} s")

        sinks = []
        rerun_sink = video = None
        segment_s = None if args.segment_minutes is None else 60.0 * args.segment_minutes
        budget = None
        if record is not None or args.rerun:
            budget = DiskBudget(max_bytes=None if args.keep_gb is None else round(args.keep_gb * 1e9),
                                min_free_bytes=round(args.min_free_gb * 1e9))
        if args.rerun or args.serve:
            rerun_sink = RerunSink(Path(args.rerun).expanduser() if args.rerun else None, serve=args.serve,
                                   bind=args.bind, grpc_port=args.grpc_port, web_port=args.web_port or None,
                                   points_every=args.points_every, measured_every=args.measured_every,
                                   segment_s=segment_s, budget=budget)
            sinks.append(rerun_sink)
        latest = None
        if record is not None:
            fps = args.video_fps or (args.fps if synthetic and args.fps else SYNTHETIC_FPS)
            video = VideoSink(record / "panorama.mp4", fps=fps, segment_s=segment_s, budget=budget)
            sinks.append(video)
            latest = LatestSink(record, exr="exr" in args.save)
            sinks.append(latest)
            if args.save:
                sinks.append(StillsSink(record, png="png" in args.save, exr="exr" in args.save, ply="ply" in args.save,
                                        every=args.save_every, budget=budget))
        disks = [record] if record is not None else []
        if args.rerun:
            disks.append(Path(args.rerun).expanduser().resolve().parent)
            disks[-1].mkdir(parents=True, exist_ok=True)
        config = RuntimeConfig(queue_size=args.queue, sync_tolerance=args.sync_tolerance,
                               sync_timeout_s=args.sync_timeout, degraded=args.degraded, max_frames=args.max_frames,
                               reconnect_max_s=args.reconnect_max, status_interval_s=args.status_every,
                               disks=tuple(disks))
        graph = {"auto": None, "on": True, "off": False}[args.cuda_graph]
        runtime = build_runtime(rig, streams, stitcher, sinks, config, graph=graph)
        if budget is not None:
            budget.report = runtime.report  # deletions and pauses go to the log and the viewer
        source_text = " ".join(args.source)
        log.info(f"running {source_text} on {device}" + ("" if runtime.live else " (every frame; not live)")
                 + ("; Ctrl-C stops" if sys.stdin is not None and sys.stdin.isatty() else ""))
        with _signals_stop(runtime) as received:
            def announce():
                # The server address is known once the sink thread has opened the sinks.
                for _ in range(100):
                    if rerun_sink.uri is not None:
                        break
                    time.sleep(0.05)
                if rerun_sink.uri:
                    log.info(f"Rerun viewer: {rerun_sink.web_url or '(no web viewer)'}; native viewer: "
                             f"rerun {rerun_sink.uri}")

            if args.serve:
                threading.Thread(target=announce, daemon=True).start()
            snap = runtime.run()
        workdir.cleanup()
        for line in _summary_text(snap):
            print(line)
        if budget is not None:
            snap["disk"] = budget.summary()
            snap["files"] = {"video": [p.name for p in video.paths] if video else [],
                             "rerun": [str(p) for p in rerun_sink.paths] if rerun_sink else []}
            for line in _disk_text(budget):
                print(line)
        if record is not None:
            (record / "summary.json").write_text(json.dumps(_jsonable(snap), indent=2) + "\n", encoding="utf-8")
            print(f"recorded in {record}: {_files_text(video.paths, 'panorama.mp4')}"
                  + "".join(f", {p.name}" for p in latest.paths.values())
                  + "".join(f", {_SAVED_FILES[k]}" for k in args.save) + ", summary.json")
        if args.rerun:
            if rerun_sink.segments.enabled and rerun_sink.paths:
                print(f"Rerun recording: {_files_text(rerun_sink.paths, args.rerun)} (open them together with: "
                      f"rerun {rerun_sink.blueprint_path} {segment_pattern(rerun_sink.path)})")
            else:
                print(f"Rerun recording: {args.rerun} (open with: rerun {args.rerun})")
        if snap["error"] and snap["counters"]["stitched"] == 0:
            print(f"uw360 run: error: {snap['error']}", file=sys.stderr)
            return EXIT_FAILED
        if snap["stop_reason"] == "error":
            print(f"uw360 run: error: {snap['error']}", file=sys.stderr)
            return EXIT_FAILED
        if received and received[0] == signal.SIGINT:
            return EXIT_INTERRUPTED
        return EXIT_OK


# -------------------------------------------------------------------------------------------- demo


class _Progress:
    """A sink that prints one line per stitched set: [k/N] latency and stage times."""

    def __init__(self, total: int, stream=None):
        self.total = total
        self.stream = stream or sys.stderr
        self.n = 0

    def write(self, result) -> None:
        self.n += 1
        t = result.timings
        self.stream.write(f"[{self.n}/{self.total}] set {result.index}: stitch {t['stitch'] * 1e3:.0f} ms, "
                          f"latency {result.latency_s * 1e3:.0f} ms\n")
        self.stream.flush()


def demo_main(args) -> int:
    """The pipeline demo: the synthetic tank scene (a moving uwa360 rig) -> stitcher -> Rerun + files.

    Reads from ``args`` (any missing attribute takes its default): rig ("uwa360"), device, out
    ("uw360-demo"), overwrite, scale (camera scale; default DEMO_SCALE), frames (DEMO_FRAMES), verbose.
    Writes OUT/demo.rrd, OUT/panorama.png, OUT/distance.png, OUT/distance.exr, OUT/measured.png,
    OUT/panorama.mp4 and OUT/summary.json, and prints where they are. Returns the exit code.
    """
    from .cli import init_warp, load_rig_arg, resolve_device
    from .runtime import RuntimeConfig
    from .sinks import LatestSink, RerunSink, VideoSink
    from .sources import SyntheticStream
    from .stitching import Stitcher

    t_start = time.perf_counter()
    with _logging_to_stderr("uw360 demo"):
        out = Path(getattr(args, "out", None) or DEMO_OUT).expanduser()
        _prepare_folder(out, bool(getattr(args, "overwrite", False)), "--out")
        wp = init_warp(bool(getattr(args, "verbose", False)))
        device = resolve_device(getattr(args, "device", None), wp)
        kind = "cpu" if device == "cpu" else "cuda"
        rig = load_rig_arg(getattr(args, "rig", None) or "uwa360")
        scale = getattr(args, "scale", None) or DEMO_SCALE[kind]
        frames = getattr(args, "frames", None) or DEMO_FRAMES[kind]
        workdir = tempfile.TemporaryDirectory(prefix="uw360-demo-")
        rig, masks = _rig_for_synthetic(rig, None, scale, Path(workdir.name))
        _check_stitchable(rig)
        cfg = stitch_config(DEMO_STITCH[kind])
        cam = rig.cameras[0]
        print(f"[1/3] building the stitching plan on {device}: {len(rig.cameras)} cameras of {cam.width}x{cam.height}, "
              f"{cfg.matching_size}x{cfg.matching_size} matching, {cfg.candidates} candidates, "
              f"{cfg.pano_width}x{cfg.pano_height} panorama (the first run compiles the kernels) ...",
              file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        stitcher = Stitcher(rig, cfg, device).build()
        wp.synchronize_device(device)
        plan_s = time.perf_counter() - t0
        print(f"[2/3] rendering the tank scene and stitching {frames} frames ...", file=sys.stderr, flush=True)
        stream = SyntheticStream(rig, device, masks=masks, count=frames, fps=None)
        rrd = out / "demo.rrd"
        latest = LatestSink(out)
        sinks = [RerunSink(rrd, points_every=DEMO_POINTS_EVERY), VideoSink(out / "panorama.mp4", fps=DEMO_FPS), latest,
                 _Progress(frames)]
        runtime = build_runtime(rig, [stream], stitcher, sinks, RuntimeConfig(status_interval_s=1e9))
        t1 = time.perf_counter()
        with _signals_stop(runtime) as received:
            snap = runtime.run()
        run_s = time.perf_counter() - t1
        print("[3/3] writing the outputs ...", file=sys.stderr, flush=True)
        (out / "summary.json").write_text(json.dumps(_jsonable(snap), indent=2) + "\n", encoding="utf-8")
        workdir.cleanup()
        c = snap["counters"]
        print(f"uw360 demo: the synthetic tank scene through the live pipeline on {device}: {c['stitched']} of "
              f"{frames} frames stitched ({len(rig.cameras)} cameras of {cam.width}x{cam.height} -> "
              f"{cfg.pano_width}x{cfg.pano_height} panorama)")
        for line in _summary_text(snap):
            print("  " + line)
        print(f"  plan {plan_s:.1f} s, frames {run_s:.1f} s, total {time.perf_counter() - t_start:.1f} s")
        print(f"  Rerun recording: {rrd.resolve()}  (open with: rerun {rrd})")
        if latest.paths:
            print(f"  panorama image:  {latest.paths['panorama'].resolve()}")
            print(f"  distance:        {latest.paths['distance'].resolve()} (metres, EXR)")
            print(f"                   {latest.paths['distance_preview'].resolve()} (preview)")
            if "measured" in latest.paths:
                print(f"                   {latest.paths['measured'].resolve()} (255 where stereo measured it, "
                      f"{100 * latest.latest.measured.mean():.1f} % of the panorama)")
        print(f"  panorama video:  {(out / 'panorama.mp4').resolve()}")
        print(f"  counters:        {(out / 'summary.json').resolve()}")
        if c["stitched"] == 0:
            print(f"uw360 demo: error: nothing was stitched ({snap['error'] or snap['stop_reason']})", file=sys.stderr)
            return EXIT_FAILED
        if received and received[0] == signal.SIGINT:
            return EXIT_INTERRUPTED
        return EXIT_OK


def main(argv=None) -> int:
    """Stand-alone entry point: ``python -m pipeline.live run ...`` or ``python -m pipeline.live demo``."""
    from .cli import DEFAULT_DEMO_OUT

    parser = argparse.ArgumentParser(prog="uw360")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    d = sub.add_parser("demo", help="the pipeline demo")
    d.add_argument("--rig", default="uwa360")
    d.add_argument("--device", type=_device, default=None)
    d.add_argument("--out", default=DEFAULT_DEMO_OUT)
    d.add_argument("--scale", type=_positive_float, default=None)
    d.add_argument("--overwrite", action="store_true")
    d.add_argument("-v", "--verbose", action="store_true")
    add_demo_arguments(d)
    d.set_defaults(func=demo_main)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except Uw360Error as exc:
        print(f"uw360: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("uw360: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
