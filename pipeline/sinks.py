"""Outputs of the live pipeline: Rerun (recording file and/or live viewer) and files (MP4, PNG, EXR, PLY).

Every sink is called from one thread, the runtime's sink thread (Rerun's time is thread-local), with:
``open(info)`` once, ``write(result)`` per stitched set (``pipeline.runtime.StitchResult``: RGB panorama,
distance in metres, optional points), ``status(snapshot)`` about once a second (counters, rates, stage
percentiles, host and GPU health), ``event(level, text)`` for problems and reconnections, and
``close()`` once at the end, which completes the files. ``wants_points(index)`` and
``wants_measured(index)`` tell the stitch loop whether to copy the panorama's 3-D points and its
measured-distance mask (stereo against inpainted) back for that set.

Rerun layout (entity paths; "frame" timeline = set index, "time" = wall clock):
    panorama/rgb, panorama/distance     equirectangular colour (JPEG above RERUN_JPEG_ABOVE_PX) and distance
                                        (uint16 centimetres), at most PANORAMA_MAX_WIDTH wide
    panorama/measured                   where stereo measured the distance (class 1) and where it was
                                        inpainted or is unknown (class 0), every N sets
    stereo/measured_percent             the share of the panorama that stereo measured, with the mask
    world/points                        the panorama's points in the rig frame, subsampled, every N sets
    world/rig/<camera>                  camera poses (static)
    cameras/<camera>                    each input image (downscaled to CAMERA_MAX_WIDTH, JPEG)
    timings/<stage>_ms, latency/*_ms    per-set stage times and capture-to-panorama latency
    rate/fps, counters/*                frame rate and the pipeline's counters
    health/*                            host RSS, device memory, GPU temperature, utilisation, power (NVML),
                                        free space of the disks written to (GB)
    log                                 problems, drops and reconnections as text
"""

from __future__ import annotations

import logging
import math
import shutil
import struct
import subprocess
import time
from pathlib import Path

import numpy as np

from .errors import FormatError, Uw360Error
from .spherical import add_spherical_metadata
from .storage import Segments

# Rerun: images larger than this many pixels are JPEG-compressed; panoramas are shown at most
# PANORAMA_MAX_WIDTH wide, cameras at most CAMERA_MAX_WIDTH (a 2048x1024 colour + depth pair at 30 fps
# would otherwise be about 300 MB/s). Distances are logged as uint16 centimetres (to 655 m; 0 = unknown).
RERUN_JPEG_ABOVE_PX = 250_000
RERUN_JPEG_QUALITY = 85
PANORAMA_MAX_WIDTH = 1024
CAMERA_MAX_WIDTH = 640
DEPTH_UNITS_PER_M = 100.0
# Point clouds: every POINTS_EVERY sets, at most MAX_POINTS points (a regular subsample of the valid pixels).
POINTS_EVERY = 10
MAX_POINTS = 60_000
POINT_RADIUS_M = 0.01
# The gRPC server keeps this much for viewers that connect late; older data is dropped (static data kept).
SERVER_MEMORY_LIMIT = "256MB"
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
DEFAULT_BIND = "127.0.0.1"
# MP4: MPEG-4 Part 2 ("mp4v") is what OpenCV's bundled FFmpeg writes everywhere.
MP4_FOURCC = "mp4v"


def _rgb_to_bgr(rgb: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(rgb[..., ::-1])


def distance_preview_bgr(distance: np.ndarray) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 BGR, log-distance turbo colours, black where unknown (0)."""
    from .synth.render import distance_preview

    return distance_preview(distance, distance > 0)


MEASURED_CLASSES = ((0, "inpainted or unknown", (70, 70, 70)), (1, "measured by stereo", (40, 200, 90)))


def measured_annotation(rr):
    """The Rerun annotation context of a measured-distance mask (a SegmentationImage of 0 and 1)."""
    return rr.AnnotationContext([rr.AnnotationInfo(id=i, label=label, color=color) for i, label, color in MEASURED_CLASSES])


def measured_png(measured: np.ndarray) -> np.ndarray:
    """(H, W) bool -> uint8 image: 255 where stereo measured the distance, 0 where inpainted or unknown."""
    return measured.astype(np.uint8) * 255


def subsample_points(points: np.ndarray, rgb: np.ndarray, distance: np.ndarray, max_points: int = MAX_POINTS):
    """Valid (distance > 0) points and their RGB colours, a regular subsample of at most max_points.
    points (H, W, 3) float32, rgb (H, W, 3) uint8 -> (N, 3) float32, (N, 3) uint8."""
    valid = distance > 0
    pts = points[valid]
    cols = rgb[valid]
    if len(pts) > max_points:
        step = int(math.ceil(len(pts) / max_points))
        pts, cols = pts[::step], cols[::step]
    return pts, cols


# -------------------------------------------------------------------------------------------- EXR


def write_exr(path, image: np.ndarray, channels: tuple | None = None) -> Path:
    """Write float32 (H, W) or (H, W, C) as an uncompressed scanline OpenEXR file.

    channels: names per channel (default "Y" for one channel, which every EXR viewer shows as grey;
    "R", "G", "B"[, "A"] for three or four). Follows the OpenEXR file layout: magic, version 2, the required header
    attributes, the line offset table, then one block per scanline with channels in name order.
    """
    path = Path(path)
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3:
        raise Uw360Error(f"{path}: EXR image must be (H, W) or (H, W, C), got shape {img.shape}")
    h, w, c = img.shape
    if channels is None:
        channels = {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}.get(c)
        if channels is None:
            channels = tuple(f"C{i}" for i in range(c))
    if len(channels) != c:
        raise Uw360Error(f"{path}: {c} channels but {len(channels)} names")
    order = sorted(range(c), key=lambda i: channels[i])

    def attr(name, kind, data: bytes) -> bytes:
        return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(data)) + data

    FLOAT = 2  # pixel type FLOAT
    chlist = b"".join(channels[i].encode() + b"\0" + struct.pack("<iB3xii", FLOAT, 0, 1, 1) for i in order) + b"\0"
    box = struct.pack("<iiii", 0, 0, w - 1, h - 1)
    header = b"".join([
        attr("channels", "chlist", chlist),
        attr("compression", "compression", b"\0"),  # NO_COMPRESSION
        attr("dataWindow", "box2i", box),
        attr("displayWindow", "box2i", box),
        attr("lineOrder", "lineOrder", b"\0"),  # INCREASING_Y
        attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
        attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
        attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
    ]) + b"\0"
    start = 8 + len(header) + 8 * h
    line_bytes = 4 * w * c
    block = 8 + line_bytes
    offsets = np.arange(h, dtype="<u8") * block + start
    planar = np.ascontiguousarray(img[..., order].transpose(0, 2, 1)).astype("<f4")  # (H, C, W)
    blocks = np.empty((h, block), dtype=np.uint8)
    blocks[:, 0:4] = np.arange(h, dtype="<i4").view(np.uint8).reshape(h, 4)
    blocks[:, 4:8] = np.frombuffer(struct.pack("<i", line_bytes), dtype=np.uint8)
    blocks[:, 8:] = planar.view(np.uint8).reshape(h, line_bytes)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(path, "wb") as f:
            f.write(struct.pack("<ii", 20000630, 2))
            f.write(header)
            f.write(offsets.tobytes())
            f.write(blocks.tobytes())
    except OSError as exc:
        raise FormatError(path, f"cannot write: {exc.strerror or exc}") from None
    return path


def _imwrite(path: Path, bgr: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), bgr):
        raise FormatError(path, "could not write the image")


def _held_back(sink, count: bool = True) -> bool:
    """True while the sink's disk budget pauses file writing (``pipeline.storage.DiskBudget.may_write``);
    with ``count`` the skip is counted on the sink and its budget."""
    if sink.budget is None or sink.budget.may_write():
        return False
    if count:
        sink.budget.skipped()
        sink.skipped += 1
    return True


# ------------------------------------------------------------------------------------------ files


class VideoSink:
    """The colour panorama as an MP4 video (mp4v), opened at the first panorama with its size; each
    completed file is marked as an equirectangular 360-degree video (``pipeline.spherical``; spherical=False
    leaves it plain), so that 360 players show it as a sphere.

    segment_s: start a new file every segment_s seconds (panorama-0000.mp4, panorama-0001.mp4, ...; None:
    one file, ``path``); budget: a ``pipeline.storage.DiskBudget`` that gets every completed segment and
    pauses writing while the disk is short (frames skipped then are counted in ``skipped``). ``paths`` lists
    the files written, oldest first (the budget may have deleted the oldest since)."""

    def __init__(self, path, fps: float = 10.0, segment_s: float | None = None, budget=None, clock=time.monotonic,
                 spherical: bool = True):
        self.base = Path(path)
        self.fps = float(fps)
        self.spherical = spherical
        self.segments = Segments(segment_s, clock)
        self.budget = budget
        self._writer = None
        self.paths: list = []
        self.frames = 0
        self.skipped = 0

    @property
    def path(self) -> Path:
        """The file being written (or the last one)."""
        return self.paths[-1] if self.paths else self.segments.path(self.base)

    def write(self, result) -> None:
        import cv2

        if _held_back(self):
            return
        if self._writer is not None and self.segments.due():
            self._close_segment()
        if self._writer is None:
            h, w = result.rgb.shape[:2]
            self.segments.start()
            path = self.segments.path(self.base)
            path.parent.mkdir(parents=True, exist_ok=True)
            writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*MP4_FOURCC), self.fps, (w, h))
            if not writer.isOpened():
                raise FormatError(path, "cannot open an MP4 writer (is the folder writable?)")
            self._writer = writer
            self.paths.append(path)
            if self.budget is not None:
                self.budget.opened(path)
        self._writer.write(_rgb_to_bgr(result.rgb))
        self.frames += 1

    def _close_segment(self, enforce: bool = True) -> None:
        self._writer.release()
        self._writer = None
        if self.spherical:
            try:
                add_spherical_metadata(self.paths[-1])
            except FormatError as exc:  # the video stays as written, without the 360-degree marking
                logging.getLogger("uw360.live").warning("%s", exc)
        if self.budget is not None:
            self.budget.completed(self.paths[-1], enforce=enforce)

    def close(self) -> None:
        if self._writer is not None:
            self._close_segment(enforce=False)


class StillsSink:
    """Per-set files every ``every`` sets: pano/NNNNNN.png (colour), distance/NNNNNN.exr (metres, channel Y,
    0 = unknown) with measured/NNNNNN.png beside it (255 where stereo measured the distance, 0 where it was
    inpainted or is unknown), and ply/NNNNNN.ply (coloured rig-frame points), each on request. budget: a
    ``pipeline.storage.DiskBudget`` that gets every file written (the oldest go first when it must free
    space) and pauses writing while the disk is short (sets skipped then are counted in ``skipped``)."""

    def __init__(self, folder, png: bool = True, exr: bool = False, ply: bool = False, every: int = 1, budget=None):
        self.folder = Path(folder)
        self.png, self.exr, self.ply = png, exr, ply
        self.every = max(1, int(every))
        self.budget = budget
        self.written = 0
        self.skipped = 0

    def wants_points(self, index: int) -> bool:
        return self.ply and index % self.every == 0

    def wants_measured(self, index: int) -> bool:
        return self.exr and index % self.every == 0

    def write(self, result) -> None:
        if result.index % self.every:
            return
        if _held_back(self):
            return
        stem = f"{result.index:06d}"
        paths = []
        if self.png:
            paths.append(self.folder / "pano" / f"{stem}.png")
            _imwrite(paths[-1], _rgb_to_bgr(result.rgb))
        if self.exr:
            paths.append(write_exr(self.folder / "distance" / f"{stem}.exr", result.distance))
            if result.measured is not None:
                paths.append(self.folder / "measured" / f"{stem}.png")
                _imwrite(paths[-1], measured_png(result.measured))
        if self.ply and result.points is not None:
            from .ply import write_ply

            valid = result.distance > 0
            paths.append(self.folder / "ply" / f"{stem}.ply")
            write_ply(paths[-1], result.points[valid], result.rgb[valid])
        self.written += 1
        if self.budget is not None:
            for path in paths:
                self.budget.completed(path)


class LatestSink:
    """Keeps the newest panorama and writes it at close: panorama.png, distance.png (preview) and, when
    ``exr``, distance.exr and measured.png (255 where stereo measured the distance) in ``folder``
    (``paths`` lists what was written)."""

    def __init__(self, folder, exr: bool = True):
        self.folder = Path(folder)
        self.exr = exr
        self.latest = None
        self.paths: dict = {}

    def wants_measured(self, index: int) -> bool:
        return self.exr

    def write(self, result) -> None:
        self.latest = result

    def close(self) -> None:
        if self.latest is None:
            return
        r = self.latest
        self.paths["panorama"] = self.folder / "panorama.png"
        _imwrite(self.paths["panorama"], _rgb_to_bgr(r.rgb))
        self.paths["distance_preview"] = self.folder / "distance.png"
        _imwrite(self.paths["distance_preview"], distance_preview_bgr(r.distance))
        if self.exr:
            self.paths["distance"] = write_exr(self.folder / "distance.exr", r.distance)
            if r.measured is not None:
                self.paths["measured"] = self.folder / "measured.png"
                _imwrite(self.paths["measured"], measured_png(r.measured))


# ------------------------------------------------------------------------------------------ Rerun


def _rerun_binary() -> list | None:
    """The command of the viewer bundled with rerun-sdk, or None."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.exists():
            return [str(exe)]
    except ImportError:
        pass
    found = shutil.which("rerun")
    return [found] if found else None


class RerunSink:
    """Logs the pipeline to Rerun: a recording file (``path``) and/or a live server (``serve``).

    serve: a gRPC server on ``bind``:``grpc_port`` (loopback unless asked otherwise) that native viewers
    connect to (``rerun rerun+http://127.0.0.1:9876/proxy``) and, with ``web_port``, the bundled web
    viewer served on the same address (a child process; the data stays in this process). recording: an
    existing ``rr.RecordingStream`` (tests), used as given. points_every / max_points: the point cloud's
    rate and size; cameras_every: the input images' rate; measured_every: the measured-distance mask's
    rate (0: never for each).

    segment_s: the file is split into segments of segment_s seconds (run-0000.rrd, run-0001.rrd, ... for
    path run.rrd), each complete in itself (rig and static data logged again; the layout is in the first
    segment and in run.rbl) and all of one recording id, so that a viewer given several of them shows one
    recording (``rerun run.rbl run-*.rrd``). budget: a
    ``pipeline.storage.DiskBudget`` that gets every completed segment and pauses the file (not the server)
    while the disk is short. ``paths`` lists the files written, oldest first.
    """

    def __init__(self, path=None, *, serve: bool = False, bind: str = DEFAULT_BIND, grpc_port: int = DEFAULT_GRPC_PORT,
                 web_port: int | None = DEFAULT_WEB_PORT, points_every: int = POINTS_EVERY,
                 max_points: int = MAX_POINTS, cameras_every: int = 1, measured_every: int = 1,
                 server_memory_limit: str = SERVER_MEMORY_LIMIT, recording=None, application_id: str = "uw360",
                 segment_s: float | None = None, budget=None, clock=time.monotonic):
        if path is None and not serve and recording is None:
            raise Uw360Error("RerunSink needs a recording file, a server (serve=True) or a recording")
        self.path = None if path is None else Path(path)
        self.serve = serve
        self.bind = bind
        self.grpc_port = int(grpc_port)
        self.web_port = web_port
        self.points_every = int(points_every)
        self.max_points = int(max_points)
        self.cameras_every = int(cameras_every)
        self.measured_every = int(measured_every)
        self.server_memory_limit = server_memory_limit
        self.application_id = application_id
        self.segments = Segments(segment_s if path is not None else None, clock)
        self.budget = budget
        self.rec = recording          # the live stream (server, or the caller's recording)
        self._own_recording = recording is None
        self._file = None             # the stream of the file segment being written
        self._file_frames = 0         # panoramas in it
        self.paths: list = []
        self.skipped = 0
        self.recording_id = None
        self.uri = None
        self.web_url = None
        self._web = None
        self._rr = None
        self._info: dict = {}
        self._blueprint_obj = None
        self.camera_names: list = []

    # ---------------------------------------------------------------------------------------------
    @property
    def blueprint_path(self) -> Path | None:
        """The layout saved beside segmented recordings (run.rbl for run.rrd), or None."""
        return self.path.with_suffix(".rbl") if self.path is not None and self.segments.enabled else None

    def wants_points(self, index: int) -> bool:
        return self.points_every > 0 and index % self.points_every == 0

    def wants_measured(self, index: int) -> bool:
        return self.measured_every > 0 and index % self.measured_every == 0

    def open(self, info: dict) -> None:
        import uuid

        import rerun as rr
        import rerun.blueprint as rrb

        self._rr = rr
        self._info = info
        rig = info.get("rig")
        self.camera_names = [c.name for c in rig.cameras] if rig is not None else \
            [f"cam{i}" for i in range(info.get("ncam", 0))]
        self._blueprint_obj = self._blueprint(rrb)
        self.recording_id = self.rec.get_recording_id() if self.rec is not None else str(uuid.uuid4())
        if self.serve:
            if self.rec is None:
                self.rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
            server = rr.GrpcServerSink(bind_ip=self.bind, port=self.grpc_port,
                                       server_memory_limit=self.server_memory_limit)
            self.uri = server.uri
            self.rec.set_sinks(server, default_blueprint=self._blueprint_obj)
        elif self.rec is not None:
            self.rec.send_blueprint(self._blueprint_obj)
        if self.rec is not None:
            self._log_static(self.rec)
        if self.path is not None:
            self._open_file()
        if self.serve and self.web_port:
            self._start_web_viewer()

    def _open_file(self) -> None:
        """Start the first file, or switch the file stream to the next segment. One stream serves every
        segment (a new stream per segment would keep about 0.7 MB each in the Rerun SDK); setting its sink
        completes the previous file."""
        rr = self._rr
        self.segments.start()
        path = self.segments.path(self.path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if self._file is None:
            self._file = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
            self._file.set_sinks(rr.FileSink(str(path)), default_blueprint=self._blueprint_obj)
            if self.segments.enabled:
                # Later segments carry no blueprint (every send keeps about 0.7 MB in the Rerun SDK): the
                # layout is also saved once beside them, for viewers given a later segment alone.
                self._blueprint_obj.save(self.application_id, self.blueprint_path)
        else:
            self._file.flush()
            self._file.set_sinks(rr.FileSink(str(path)))
        self._file_frames = 0
        if self.paths and self.budget is not None:
            self.budget.completed(self.paths[-1])
        self.paths.append(path)
        if self.budget is not None:
            self.budget.opened(path)
        self._log_static(self._file)

    def _close_file(self) -> None:
        rec, self._file = self._file, None
        rec.flush()
        rec.disconnect()  # completes the file (footer)
        if self.budget is not None:
            self.budget.completed(self.paths[-1], enforce=False)

    def _targets(self, count_skip: bool = False) -> list:
        """The streams to log to now: the live one, and the file unless the disk budget pauses it."""
        out = [] if self.rec is None else [self.rec]
        if self._file is not None and not _held_back(self, count=count_skip):
            out.append(self._file)
        return out

    def _blueprint(self, rrb):
        cams = [rrb.Spatial2DView(origin=f"cameras/{self._part(n)}", name=n) for n in self.camera_names]
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial2DView(origin="panorama/rgb", name="panorama"),
                    rrb.Tabs(rrb.Spatial2DView(origin="panorama/distance", name="distance (m)"),
                             rrb.Spatial2DView(origin="panorama/measured", name="measured by stereo")),
                    rrb.Grid(*cams) if cams else rrb.Spatial2DView(origin="cameras"),
                    row_shares=[2, 2, 2],
                ),
                rrb.Vertical(
                    rrb.Spatial3DView(origin="world", name="point cloud"),
                    rrb.Tabs(
                        rrb.TimeSeriesView(origin="latency", name="latency (ms)"),
                        rrb.TimeSeriesView(origin="timings", name="stage times (ms)"),
                        rrb.TimeSeriesView(origin="rate", name="frame rate"),
                        rrb.TimeSeriesView(origin="stereo", name="measured by stereo (%)"),
                        rrb.TimeSeriesView(origin="counters", name="counters"),
                        rrb.TimeSeriesView(origin="health", name="health"),
                    ),
                    rrb.TextLogView(origin="log", name="log"),
                    row_shares=[3, 3, 1],
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )

    def _part(self, name: str) -> str:
        return self._rr.escape_entity_path_part(name)

    def _start_web_viewer(self) -> None:
        cmd = _rerun_binary()
        if cmd is None:
            logging.getLogger("uw360.live").warning("the Rerun viewer binary was not found: no web viewer "
                                                    "(native viewers can still connect to %s)", self.uri)
            return
        cmd = cmd + ["--serve-web", "--bind", self.bind, "--web-viewer-port", str(self.web_port), self.uri]
        self._web = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        host = "127.0.0.1" if self.bind in ("0.0.0.0", "::") else self.bind
        from urllib.parse import quote

        self.web_url = f"http://{host}:{self.web_port}/?url={quote(self.uri, safe='')}"

    def _log_static(self, rec) -> None:
        rr, info = self._rr, self._info
        rec.log("world", rr.ViewCoordinates.RDF, static=True)  # rig frame: x right, y down, z forward
        rec.log("panorama/measured", measured_annotation(rr), static=True)
        rig = info.get("rig")
        if rig is not None:
            centres = np.array([c.T_rig_cam[:3, 3] for c in rig.cameras])
            rec.log("world/rig", rr.Points3D(centres, radii=0.01, labels=[c.name for c in rig.cameras]), static=True)
            for cam in rig.cameras:
                rec.log(f"world/rig/{self._part(cam.name)}",
                        rr.Transform3D(translation=cam.T_rig_cam[:3, 3], mat3x3=cam.T_rig_cam[:3, :3]), static=True)
        text = "\n".join(f"{k}: {v}" for k, v in info.items() if k not in ("rig",) and isinstance(v, (str, int, float)))
        if text:
            rec.log("log", rr.TextLog(text, level=rr.TextLogLevel.INFO))

    def _image(self, rgb):
        rr = self._rr
        img = rr.Image(rgb)
        if rgb.shape[0] * rgb.shape[1] > RERUN_JPEG_ABOVE_PX:
            img = img.compress(jpeg_quality=RERUN_JPEG_QUALITY)
        return img

    def write(self, result) -> None:
        import cv2

        if self._file is not None and self._file_frames and self.segments.due() and not _held_back(self, count=False):
            self._open_file()
        targets = self._targets(count_skip=True)
        if not targets:
            return
        if self._file is not None and targets[-1] is self._file:
            self._file_frames += 1
        rr = self._rr
        entries = []  # (entity, archetype), built once and logged to every target
        rgb, distance = result.rgb, result.distance
        # The mask may have been copied back for another sink; this one logs it every measured_every sets.
        wanted = result.measured is not None and self.wants_measured(result.index)
        measured = result.measured.view(np.uint8) if wanted else None
        if rgb.shape[1] > PANORAMA_MAX_WIDTH:
            size = (PANORAMA_MAX_WIDTH, max(1, round(rgb.shape[0] * PANORAMA_MAX_WIDTH / rgb.shape[1])))
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            # Nearest neighbour: averaging would mix unknown (0) and known distances.
            distance = cv2.resize(distance, size, interpolation=cv2.INTER_NEAREST)
            if measured is not None:
                measured = cv2.resize(measured, size, interpolation=cv2.INTER_NEAREST)
        entries.append(("panorama/rgb", self._image(rgb)))
        depth = np.clip(np.round(distance * DEPTH_UNITS_PER_M), 0, 65535).astype(np.uint16)
        entries.append(("panorama/distance", rr.DepthImage(depth, meter=DEPTH_UNITS_PER_M)))
        if measured is not None:
            entries.append(("panorama/measured", rr.SegmentationImage(measured)))
            entries.append(("stereo/measured_percent", rr.Scalars(100.0 * float(result.measured.mean()))))
        if result.points is not None:
            pts, cols = subsample_points(result.points, result.rgb, result.distance, self.max_points)
            entries.append(("world/points", rr.Points3D(pts, colors=cols, radii=POINT_RADIUS_M)))
        if self.cameras_every > 0 and result.index % self.cameras_every == 0:
            for name, img in zip(self.camera_names, result.frameset.images):
                if img is None:
                    continue
                if img.shape[1] > CAMERA_MAX_WIDTH:
                    s = CAMERA_MAX_WIDTH / img.shape[1]
                    img = cv2.resize(img, (CAMERA_MAX_WIDTH, max(1, round(img.shape[0] * s))),
                                     interpolation=cv2.INTER_AREA)
                rgb = np.ascontiguousarray(img[..., ::-1])
                entries.append((f"cameras/{self._part(name)}", rr.Image(rgb).compress(jpeg_quality=RERUN_JPEG_QUALITY)
                                if rgb.shape[0] * rgb.shape[1] > 20_000 else rr.Image(rgb)))
        for stage, seconds in result.timings.items():
            entries.append((f"timings/{stage}_ms", rr.Scalars(1e3 * float(seconds))))
        entries.append(("latency/capture_to_panorama_ms", rr.Scalars(1e3 * result.latency_s)))
        entries.append(("counters/degraded", rr.Scalars(1.0 if result.degraded else 0.0)))
        self._send(targets, entries, frame=int(result.index))

    def status(self, snap: dict) -> None:
        targets = self._targets()
        if not targets:
            return
        rr = self._rr
        values = [("rate/fps", float(snap.get("fps", 0.0)))]
        c = snap["counters"]
        for key in ("stitched", "failed", "dropped_incomplete", "dropped_queue", "results_dropped", "reconnects",
                    "stream_errors"):
            values.append((f"counters/{key}", float(c[key])))
        values.append(("counters/bad_frames", float(sum(c["frames_bad"]))))
        lat = snap.get("stages", {}).get("latency")
        if lat:
            values.append(("latency/p50_ms", lat["p50_ms"]))
            values.append(("latency/p99_ms", lat["p99_ms"]))
        q = snap.get("queue", {})
        if q:
            values.append(("counters/queue_sets", float(q.get("sets", 0))))
        for key, value in snap.get("health", {}).items():
            values.append((f"health/{key}", float(value)))
        self._send(targets, [(entity, rr.Scalars(value)) for entity, value in values])

    def event(self, level: int, text: str) -> None:
        rr = self._rr
        lvl = rr.TextLogLevel.ERROR if level >= logging.ERROR else (
            rr.TextLogLevel.WARN if level >= logging.WARNING else rr.TextLogLevel.INFO)
        self._send(self._targets(), [("log", rr.TextLog(text, level=lvl))])

    @staticmethod
    def _send(targets, entries, frame: int | None = None) -> None:
        """Log (entity, archetype) entries to every stream of targets at the wall-clock time now (and at
        ``frame`` on the frame timeline when given)."""
        now = time.time()
        for rec in targets:
            if frame is not None:
                rec.set_time("frame", sequence=frame)
            rec.set_time("time", timestamp=now)
            for entity, archetype in entries:
                rec.log(entity, archetype)

    def close(self) -> None:
        if self._file is not None:
            self._close_file()
        if self.rec is not None:
            self.rec.flush()
            if self._own_recording:
                self.rec.disconnect()  # stops the server
        if self._web is not None:
            self._web.terminate()
            try:
                self._web.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._web.kill()
            self._web = None


__all__ = ["LatestSink", "RerunSink", "StillsSink", "VideoSink", "distance_preview_bgr", "measured_annotation",
           "measured_png", "subsample_points", "write_exr"]
