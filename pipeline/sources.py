"""Frame sources of the live pipeline and the synchroniser that groups their frames into rig sets.

A source is one or more :class:`Stream` objects. A stream carries the images of one camera (a folder
``camN/``, a video file, an RTSP URL) or of all four cameras at once (the synthetic renderer, a 2x2 mosaic
video, image or RTSP stream: top-left cam0, top-right cam1, bottom-left cam2, bottom-right cam3, as in
``pipeline.stitching.frames``). Each ``read`` returns a :class:`Packet`: the decoded (H, W, 3) uint8 BGR
images it carries (None for an image that could not be decoded, with the reason), a synchronisation key
and the capture time.

Keys: streams with frame numbers (folders, video files, the synthetic source) key by frame number and
are matched exactly; live network streams key by time in seconds on the host clock (time.monotonic()) and
are matched within a tolerance: each frame's presentation time from the stream, shifted onto the host
clock by the least delay seen recently (``StreamClock``), so network and decoder jitter do not split or
mix sets. (The cameras' encoders share no clock that OpenCV exposes; the UWA360CAM's cameras are
triggered together, so their frames' least-delay arrival times agree within a few milliseconds.)

Capture time (``t_capture``, time.monotonic() seconds): for the synthetic source the moment its frame is
rendered; for decoded files and streams the moment the decoder returned the frame (the latency measured
from it is the topside's: decoding, synchronisation, queueing, stitching; network and encoder delays come
before it and are not visible to the host).

:class:`Synchroniser` groups camera frames by key into :class:`FrameSet` objects; a set that lacks a
camera is resolved as incomplete once every other camera has moved past its key, after a timeout, or
when too many sets are pending.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import threading
import time
from pathlib import Path

import numpy as np

from .errors import Uw360Error

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
VIDEO_EXTENSIONS = (".mp4", ".mkv", ".avi", ".mov", ".m4v", ".ts", ".webm", ".mjpeg", ".mjpg", ".h264", ".h265")
URL_SCHEMES = ("rtsp://", "rtsps://", "rtmp://", "http://", "https://", "udp://", "srt://")

# Network streams: how long opening and each read may block before the stream counts as stopped.
DEFAULT_OPEN_TIMEOUT_S = 5.0
DEFAULT_READ_TIMEOUT_S = 3.0
# RTSP transport. TCP (interleaved) is what most cameras serve reliably; some servers only offer UDP.
DEFAULT_RTSP_TRANSPORT = "tcp"
# A video file may hold a few undecodable frames: reading goes on past this many consecutive failures
# only while the container says there are frames left.
MAX_CONSECUTIVE_FILE_ERRORS = 8
# Live streams: presentation times are mapped onto the host clock with the least delay of this many frames.
STREAM_CLOCK_WINDOW = 64
# ... and a connection's first frames are stale until this many in a row arrived at the capture pace.
SETTLE_FRAMES = 3
# Synthetic source: the rig moves along the scene's path and back over this many frames.
SYNTHETIC_PATH_PERIOD = 60

# OpenCV reads its FFmpeg capture options from one environment variable at each open: opens that set
# different options are serialised.
_OPEN_LOCK = threading.Lock()


class StreamError(Uw360Error):
    """A stream failed (could not be opened, stopped delivering, or broke): a live stream reconnects."""


@dataclasses.dataclass
class Packet:
    """One read of a stream.

    images: per camera the stream carries (``Stream.cameras`` order), an (H, W, 3) uint8 BGR image, or
    None where it could not be decoded; problems: the reason per None image (else None); key: the
    synchronisation key (frame number, or seconds for live streams); t_capture: time.monotonic() seconds;
    decode_s: seconds spent reading and decoding; label: the frame's name for messages; stale: a frame a
    live stream handed over in the burst right after connecting (old; counted, not stitched).
    """

    images: list
    key: float
    t_capture: float
    decode_s: float = 0.0
    problems: list | None = None
    label: str = ""
    stale: bool = False


class Stream:
    """One decoding unit: ``open``, then ``read`` until it returns None (end) or raises StreamError.

    ``cameras``: the rig camera indices of the images it carries; ``live``: frames arrive at the camera's
    pace (late frames are dropped, failures reconnect) rather than on demand; ``timed_keys``: keys are
    seconds (matched within a tolerance) rather than frame numbers. ``read`` may be called from a worker
    thread; ``close`` may be called after a failure and must be safe to call twice.
    """

    name = "stream"
    cameras: tuple = (0,)
    live = False
    timed_keys = False

    def open(self) -> None:
        pass

    def read(self) -> Packet | None:
        raise NotImplementedError

    def close(self) -> None:
        pass


def split_mosaic(image: np.ndarray, ncam: int = 4) -> list:
    """A 2x2 mosaic (2H, 2W, 3) -> four (H, W, 3) views in reading order (cam0 top-left ... cam3 bottom-right)."""
    if ncam != 4:
        raise Uw360Error(f"a 2x2 mosaic carries four cameras, the rig has {ncam}")
    h, w = image.shape[0] // 2, image.shape[1] // 2
    return [np.ascontiguousarray(image[r * h:(r + 1) * h, c * w:(c + 1) * w]) for r in range(2) for c in range(2)]


def make_mosaic(images) -> np.ndarray:
    """Four (H, W, 3) images -> one (2H, 2W, 3) 2x2 mosaic (the inverse of :func:`split_mosaic`)."""
    if len(images) != 4:
        raise Uw360Error(f"a 2x2 mosaic needs four images, got {len(images)}")
    return np.concatenate([np.concatenate(images[:2], axis=1), np.concatenate(images[2:], axis=1)], axis=0)


def _frame_number(stem: str, fallback: int) -> int:
    m = re.search(r"(\d+)$", stem)
    return int(m.group(1)) if m else fallback


# ------------------------------------------------------------------------------------------ arrays


class ArrayStream(Stream):
    """Replays given rig frame sets (each a list of (H, W, 3) uint8 BGR images, one per camera) in a cycle.

    count: how many sets to deliver (None: endless); fps: pace (None: as fast as they are taken; a live
    stream when set). For tests, soak runs and benchmarks with decoding excluded.
    """

    def __init__(self, sets, count: int | None = None, fps: float | None = None, name: str = "arrays"):
        self.sets = [[np.ascontiguousarray(i) for i in s] for s in sets]
        if not self.sets:
            raise Uw360Error("ArrayStream needs at least one frame set")
        self.cameras = tuple(range(len(self.sets[0])))
        self.count = count
        self.fps = fps
        self.live = fps is not None
        self.name = name
        self._i = 0
        self._t0 = None

    def open(self) -> None:
        self._t0 = time.monotonic()

    def read(self) -> Packet | None:
        if self.count is not None and self._i >= self.count:
            return None
        if self.fps:
            due = self._t0 + self._i / self.fps
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        images = self.sets[self._i % len(self.sets)]
        pkt = Packet(list(images), float(self._i), time.monotonic(), 0.0, label=f"set {self._i}")
        self._i += 1
        return pkt


# --------------------------------------------------------------------------------------- synthetic


class SyntheticStream(Stream):
    """The renderer's tank scene seen by a moving rig (``pipeline.synth``): one stream of all cameras.

    rig: the rig at the size to render (see ``pipeline.synth.resize_rig``); masks: per camera an (H, W)
    uint8 array or None; count: frames to deliver (None: endless); fps: pace (None: on demand, every
    frame stitched; set: live, late frames dropped); period: frames for the path there and back.
    Frames are rendered on ``device`` with one sample per pixel and converted to 8-bit BGR.
    """

    name = "synthetic"
    timed_keys = False

    def __init__(self, rig, device: str = "cpu", *, masks=None, count: int | None = None, fps: float | None = None,
                 period: int = SYNTHETIC_PATH_PERIOD, scene: str = "tank", settings=None, noise: bool = False):
        self.rig = rig
        self.device = device
        self.masks = masks
        self.count = count
        self.fps = fps
        self.live = fps is not None
        self.period = max(2, int(period))
        self.scene_name = scene
        self.settings = settings
        self.noise = noise
        self.cameras = tuple(range(len(rig.cameras)))
        self._renderer = None
        self._i = 0
        self._t0 = None

    def open(self) -> None:
        if self._renderer is None:
            from .synth import SceneRenderer, SynthSettings, make_scene

            scene = make_scene(self.scene_name)
            settings = self.settings or SynthSettings(supersample=1, water=scene.default_water, noise=self.noise)
            self._renderer = SceneRenderer(scene, self.rig, settings, device=self.device, masks=self.masks).build()
            self._path = self._path_function(scene.name)
        self._t0 = time.monotonic() - (self._i / self.fps if self.fps else 0.0)

    @staticmethod
    def _path_function(name):
        from .synth import scenes

        return {"tank": scenes.tank_path, "pcv": scenes.pcv_path}.get(name, lambda s: np.eye(4))

    def pose(self, i: int) -> np.ndarray:
        """T_world_rig of frame i: along the scene's path and back (a triangle wave of period ``period``)."""
        phase = (i % self.period) / self.period
        s = 2.0 * phase if phase <= 0.5 else 2.0 * (1.0 - phase)
        return self._path(s)

    def read(self) -> Packet | None:
        if self.count is not None and self._i >= self.count:
            return None
        if self.fps:
            delay = self._t0 + self._i / self.fps - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        t0 = time.perf_counter()
        self._renderer.launch_cameras(self.pose(self._i), self._i)
        images = []
        for b in self._renderer.buffers:
            img = b.image.numpy()
            images.append(np.ascontiguousarray((np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)[..., ::-1]))
        pkt = Packet(images, float(self._i), time.monotonic(), time.perf_counter() - t0, label=f"synthetic {self._i}")
        self._i += 1
        return pkt


# ----------------------------------------------------------------------------------------- folders


def _imread(path: Path):
    """(image or None, problem or None, seconds)."""
    import cv2

    t0 = time.perf_counter()
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        return None, f"{path}: cannot read: {exc.strerror or exc}", time.perf_counter() - t0
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        return None, f"{path}: unreadable, truncated or corrupt image", time.perf_counter() - t0
    return img, None, time.perf_counter() - t0


class _NumberedFolderStream(Stream):
    """The numbered images of one folder (``_numbered_images``) in frame order, one per read; a subclass
    turns each decoded image into its packet (``_packet``)."""

    def __init__(self, folder, cameras: tuple):
        self.folder = Path(folder)
        self.cameras = cameras
        self.name = str(self.folder)
        self._files = None
        self._i = 0

    def open(self) -> None:
        if self._files is None:
            if not self.folder.is_dir():
                raise Uw360Error(f"{self.folder}: image folder does not exist")
            self._files = _numbered_images(self.folder)

    def read(self) -> Packet | None:
        if self._i >= len(self._files):
            return None
        number, path = self._files[self._i]
        self._i += 1
        return self._packet(number, path, *_imread(path))

    def _packet(self, number: int, path: Path, img, problem, dt: float) -> Packet:
        """The packet of frame ``number`` read from ``path``: the image (None when unreadable, with the
        problem) and its decode time in seconds."""
        raise NotImplementedError


class ImageFolderStream(_NumberedFolderStream):
    """The images of one camera folder (``camN/<frame>.<ext>``) in frame order, keyed by frame number.

    A frame missing from this folder is simply not delivered (the synchroniser notices the gap); an
    unreadable file is delivered as a None image with the reason.
    """

    def __init__(self, folder, camera: int):
        super().__init__(folder, (camera,))
        self.camera = camera

    def _packet(self, number, path, img, problem, dt) -> Packet:
        return Packet([img], float(number), time.monotonic(), dt, [problem], label=path.name)


def _numbered_images(folder: Path) -> list:
    """The images of a folder (masks left out) as (frame number, path), in frame-number order; a file
    whose name holds no number takes its position in that order."""
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.stem != "mask"]
    files.sort(key=lambda p: (_frame_number(p.stem, -1), p.stem))
    return [(_frame_number(p.stem, k), p) for k, p in enumerate(files)]


class MosaicFolderStream(_NumberedFolderStream):
    """A folder of 2x2 mosaic images (one per frame, four cameras), keyed by frame number."""

    def __init__(self, folder, ncam: int = 4):
        super().__init__(folder, tuple(range(ncam)))

    def _packet(self, number, path, img, problem, dt) -> Packet:
        if img is not None and (img.shape[0] % 2 or img.shape[1] % 2):
            img, problem = None, f"{path}: a 2x2 mosaic needs an even size, got {img.shape[1]}x{img.shape[0]}"
        if img is None:
            return Packet([None] * len(self.cameras), float(number), time.monotonic(), dt,
                          [problem] * len(self.cameras), label=path.stem)
        return Packet(split_mosaic(img, len(self.cameras)), float(number), time.monotonic(), dt, label=path.stem)


# ---------------------------------------------------------------------------------- video and RTSP


class VideoStream(Stream):
    """Frames decoded by OpenCV's FFmpeg backend from a video file or a network URL.

    cameras: the camera indices carried (one camera, or four as a 2x2 mosaic when ``mosaic``). Files are
    keyed by frame number and end at the end of the file (a few undecodable frames inside are reported
    and skipped); URLs (``live``) are keyed by arrival time and raise StreamError when they stop, so the
    runtime reconnects. transport: "tcp" or "udp" for RTSP; timeouts in seconds.
    """

    def __init__(self, uri: str, cameras=(0,), mosaic: bool = False, *, live: bool | None = None,
                 transport: str = DEFAULT_RTSP_TRANSPORT, open_timeout_s: float = DEFAULT_OPEN_TIMEOUT_S,
                 read_timeout_s: float = DEFAULT_READ_TIMEOUT_S):
        self.uri = str(uri)
        self.cameras = tuple(cameras)
        self.mosaic = mosaic
        self.live = is_url(self.uri) if live is None else live
        self.timed_keys = self.live
        self.transport = transport
        self.open_timeout_s = open_timeout_s
        self.read_timeout_s = read_timeout_s
        self.name = self.uri
        self._cap = None
        self._frame = 0
        self._count = None
        self._errors = 0

    def _options(self) -> str | None:
        """OpenCV's FFmpeg capture options ("key;value|key;value"), or None for its defaults (files)."""
        if not self.live:
            return None  # (nobuffer would lose a file's last frame)
        opts = []
        if self.uri.startswith(("rtsp://", "rtsps://")):
            opts.append(f"rtsp_transport;{self.transport}")
        # Hand frames on as they are decoded, without FFmpeg's input buffering.
        opts.append("fflags;nobuffer")
        return "|".join(opts)

    def open(self) -> None:
        import cv2

        if not self.live and not Path(self.uri).is_file():
            raise Uw360Error(f"{self.uri}: video file does not exist")
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(self.open_timeout_s * 1000),
                  cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(self.read_timeout_s * 1000)]
        with _OPEN_LOCK:
            saved = os.environ.get("OPENCV_FFMPEG_CAPTURE_OPTIONS")
            options = self._options()
            if options is None:
                os.environ.pop("OPENCV_FFMPEG_CAPTURE_OPTIONS", None)
            else:
                os.environ["OPENCV_FFMPEG_CAPTURE_OPTIONS"] = options
            try:
                cap = cv2.VideoCapture(self.uri, cv2.CAP_FFMPEG, params)
            finally:
                if saved is None:
                    os.environ.pop("OPENCV_FFMPEG_CAPTURE_OPTIONS", None)
                else:
                    os.environ["OPENCV_FFMPEG_CAPTURE_OPTIONS"] = saved
        if not cap.isOpened():
            cap.release()
            what = "cannot connect to the stream" if self.live else "cannot open the video (unknown format or corrupt)"
            raise StreamError(f"{self.uri}: {what}")
        self._cap = cap
        self._errors = 0
        self._clock = StreamClock()  # a new connection starts a new timeline
        if not self.live:
            n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
            self._count = int(n) if n and n > 0 else None

    def read(self) -> Packet | None:
        if self._cap is None:
            raise StreamError(f"{self.uri}: not open")
        while True:
            t0 = time.perf_counter()
            ok, img = self._cap.read()
            dt = time.perf_counter() - t0
            if ok and img is not None:
                break
            if self.live:
                raise StreamError(f"{self.uri}: the stream stopped (no frame within {self.read_timeout_s:g} s, or "
                                  "the server closed it)")
            self._errors += 1
            more = self._count is not None and self._frame < self._count - 1
            if not more or self._errors > MAX_CONSECUTIVE_FILE_ERRORS:
                return None  # end of file (or nothing more that decodes)
            # A damaged frame inside the file: report it as undecodable and go on with the next one.
            key = self._frame
            self._frame += 1
            problem = f"{self.uri}: frame {key} could not be decoded"
            return Packet([None] * len(self.cameras), float(key), time.monotonic(), dt,
                          [problem] * len(self.cameras), label=f"frame {key}")
        self._errors = 0
        now = time.monotonic()
        stale = False
        if self.live:
            key, settled = self._clock.key(self._cap.get(cv2_prop_pos_msec()) / 1e3, now)
            stale = not settled
        else:
            key = float(self._frame)
        label = f"frame {self._frame}"
        self._frame += 1
        if img.ndim == 2:
            import cv2

            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if self.mosaic:
            if img.shape[0] % 2 or img.shape[1] % 2:
                p = f"{self.uri}: a 2x2 mosaic needs an even size, got {img.shape[1]}x{img.shape[0]}"
                return Packet([None] * len(self.cameras), key, now, dt, [p] * len(self.cameras), label=label,
                              stale=stale)
            return Packet(split_mosaic(img, len(self.cameras)), key, now, dt, label=label, stale=stale)
        return Packet([img], key, now, dt, label=label, stale=stale)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def cv2_prop_pos_msec() -> int:
    import cv2

    return cv2.CAP_PROP_POS_MSEC


class StreamClock:
    """Maps a live stream's presentation times onto the host clock, removing network and decoding jitter.

    A frame's arrival time is its presentation time (the camera's clock, from the stream) plus a delay
    that is never below some minimum and is often above it (jitter, bursts after a stall). The key of a
    frame is pts + the smallest (arrival - pts) over the last ``window`` frames: the arrival time it
    would have had with the least delay. The window follows a slow drift between the camera's and the
    host's clocks. Frames without a usable pts (not increasing) are keyed by their arrival time.

    Right after a connection the decoder hands over frames buffered during the handshake in a burst,
    faster than they were captured: their delays say nothing yet about the least delay, and they are
    old. ``settled`` turns True once SETTLE_FRAMES frames in a row arrived at their capture pace (arrival
    gap at least half the pts gap); frames before that are stale.
    """

    def __init__(self, window: int = STREAM_CLOCK_WINDOW):
        import collections

        self._delays = collections.deque(maxlen=window)
        self._last = None  # (pts, arrival) of the previous frame
        self._in_pace = 0
        self.settled = False

    def key(self, pts: float, arrival: float) -> tuple:
        """(key in host seconds, whether the stream has settled) for a frame."""
        if not (math.isfinite(pts) and (self._last is None or pts > self._last[0])):
            self.settled = True  # no usable presentation times: arrival order is all there is
            return arrival, True
        if self._last is not None:
            in_pace = arrival - self._last[1] >= 0.5 * (pts - self._last[0])
            self._in_pace = self._in_pace + 1 if in_pace else 0
            if self._in_pace >= SETTLE_FRAMES:
                self.settled = True
        self._last = (pts, arrival)
        self._delays.append(arrival - pts)
        return pts + min(self._delays), self.settled


def is_url(text: str) -> bool:
    return str(text).lower().startswith(URL_SCHEMES)


# ---------------------------------------------------------------------------------------- factory


@dataclasses.dataclass
class SourceOptions:
    """How ``open_source`` builds streams: RTSP transport and timeouts, synthetic pace and length."""

    transport: str = DEFAULT_RTSP_TRANSPORT
    open_timeout_s: float = DEFAULT_OPEN_TIMEOUT_S
    read_timeout_s: float = DEFAULT_READ_TIMEOUT_S
    fps: float | None = None
    count: int | None = None
    device: str = "cpu"
    masks: list | None = None


def open_source(specs, rig, options: SourceOptions | None = None) -> list:
    """Streams for ``--source`` values: ["synthetic"], [DIR], [VIDEO or URL] (a 2x2 mosaic of a
    four-camera rig, or the one camera of a one-camera rig) or one VIDEO/URL per camera in rig order.

    DIR holds ``cam0/ .. camN/`` folders of ``<frame>.<ext>`` images, or 2x2 mosaic images directly.
    Raises Uw360Error naming the input for anything that cannot be a source.
    """
    options = options or SourceOptions()
    specs = [str(s) for s in specs]
    ncam = len(rig.cameras)
    if not specs:
        raise Uw360Error("no source given")
    if specs == ["synthetic"]:
        return [SyntheticStream(rig, options.device, masks=options.masks, count=options.count, fps=options.fps)]
    if "synthetic" in specs:
        raise Uw360Error("'synthetic' is a source on its own; do not mix it with files or streams")

    def video(uri, cameras, mosaic):
        return VideoStream(uri, cameras, mosaic, transport=options.transport, open_timeout_s=options.open_timeout_s,
                           read_timeout_s=options.read_timeout_s)

    if len(specs) == 1:
        spec = specs[0]
        path = Path(spec).expanduser()
        if not is_url(spec) and path.is_dir():
            cam_dirs = [path / f"cam{i}" for i in range(ncam)]
            present = [d for d in cam_dirs if d.is_dir()]
            if present:
                missing = [str(d) for d in cam_dirs if not d.is_dir()]
                if missing:
                    raise Uw360Error(f"{path}: expected camera folders cam0..cam{ncam - 1}; "
                                     f"missing {', '.join(missing)}")
                return [ImageFolderStream(d, i) for i, d in enumerate(cam_dirs)]
            images = [p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.stem != "mask"]
            if not images:
                raise Uw360Error(f"{path}: neither camera folders cam0..cam{ncam - 1} nor mosaic images "
                                 f"({', '.join(IMAGE_EXTENSIONS)}) in it")
            if ncam != 4:
                raise Uw360Error(f"{path}: mosaic images need a four-camera rig, this one has {ncam}")
            return [MosaicFolderStream(path, ncam)]
        if not is_url(spec) and not path.is_file():
            raise Uw360Error(f"{spec}: no such file or folder, and not a stream URL ({', '.join(URL_SCHEMES)})")
        if ncam == 1:
            return [video(str(path) if not is_url(spec) else spec, (0,), False)]
        if ncam != 4:
            raise Uw360Error(f"{spec}: one stream for a {ncam}-camera rig; give one stream per camera "
                             "(a single stream must be a 2x2 mosaic of four cameras)")
        return [video(str(path) if not is_url(spec) else spec, tuple(range(4)), True)]
    if len(specs) != ncam:
        raise Uw360Error(f"{len(specs)} sources for a {ncam}-camera rig: give one per camera, in rig order, or a "
                         "single 2x2 mosaic")
    streams = []
    for i, spec in enumerate(specs):
        if not is_url(spec) and not Path(spec).expanduser().is_file():
            raise Uw360Error(f"{spec}: no such video file, and not a stream URL")
        streams.append(video(spec if is_url(spec) else str(Path(spec).expanduser()), (i,), False))
    if len({s.live for s in streams}) != 1:
        raise Uw360Error("mix of live streams and files: give all cameras the same kind of source")
    return streams


# ------------------------------------------------------------------------------------ synchroniser


@dataclasses.dataclass
class FrameSet:
    """A synchronised rig frame set.

    index: running set number (0, 1, ...); key: the synchronisation key of its first frame; images: per
    camera an (H, W, 3) uint8 BGR image or None (missing or undecodable); missing: camera indices without
    an image; t_capture: earliest capture time of its frames (time.monotonic() s); t_ready: when it was
    resolved; decode_s: longest decode time among its frames; labels: frame names per camera.
    """

    index: int
    key: float
    images: list
    missing: tuple
    t_capture: float
    t_ready: float
    decode_s: float
    labels: list
    degraded: bool = False

    @property
    def complete(self) -> bool:
        return not self.missing


class _Group:
    __slots__ = ("key", "images", "seen", "t_capture", "t_first", "decode_s", "labels")

    def __init__(self, key, ncam, now):
        self.key = key
        self.images = [None] * ncam
        self.seen = [False] * ncam
        self.t_capture = math.inf
        self.t_first = now
        self.decode_s = 0.0
        self.labels = [""] * ncam


class Synchroniser:
    """Groups camera frames into rig sets by key (not thread-safe: the runtime holds a lock around it).

    tolerance: largest key difference inside one set (0 for frame numbers; seconds for timed keys);
    timeout_s: a set still lacking a camera this long after its first frame is resolved incomplete;
    max_pending: more unresolved sets than this resolve the oldest. ``add`` and ``expire`` return the sets
    they resolve, oldest first; every set is resolved exactly once, so the counts add up.
    """

    def __init__(self, ncam: int, tolerance: float = 0.0, timeout_s: float = 1.0, max_pending: int = 8):
        self.ncam = ncam
        self.tolerance = float(tolerance)
        self.timeout_s = float(timeout_s)
        self.max_pending = max(1, int(max_pending))
        self.pending: list[_Group] = []
        self.last_key = [-math.inf] * ncam
        self.resolved_up_to = -math.inf  # keys at or below this belong to resolved sets
        self.next_index = 0
        self.frames_late = 0
        self.frames_duplicate = 0

    def add(self, camera: int, key: float, image, t_capture: float, decode_s: float = 0.0, label: str = "",
            now: float | None = None) -> list:
        """One camera frame (image None for an undecodable one: the camera counts as having delivered
        that key, so the set does not wait for it). Returns the sets resolved by it."""
        now = time.monotonic() if now is None else now
        group = self._find(camera, key)
        if group is None:
            if key <= self.resolved_up_to:
                self.frames_late += 1  # its set has already left (complete without it, or given up)
                return []
            if self._find(camera, key, include_seen=True) is not None:
                self.frames_duplicate += 1  # the camera already gave a frame for this set
                return []
            group = _Group(key, self.ncam, now)
            self.pending.append(group)
            self.pending.sort(key=lambda g: g.key)
        group.seen[camera] = True
        group.images[camera] = image
        group.t_capture = min(group.t_capture, t_capture)
        group.decode_s = max(group.decode_s, decode_s)
        group.labels[camera] = label
        self.last_key[camera] = max(self.last_key[camera], key)
        return self._resolve(now)

    def finish_camera(self, camera: int) -> list:
        """The camera's stream ended: sets waiting for it need not wait."""
        self.last_key[camera] = math.inf
        return self._resolve(time.monotonic())

    def expire(self, now: float | None = None) -> list:
        return self._resolve(time.monotonic() if now is None else now)

    def flush(self) -> list:
        """Resolve everything pending (end of input or shutdown)."""
        out = [self._emit(g, g.t_first) for g in sorted(self.pending, key=lambda g: g.key)]
        self.pending = []
        return out

    # ---------------------------------------------------------------------------------------------
    def _find(self, camera, key, include_seen=False):
        best = None
        for g in self.pending:
            if abs(g.key - key) <= self.tolerance and (include_seen or not g.seen[camera]):
                if best is None or abs(g.key - key) < abs(best.key - key):
                    best = g
        return best

    def _final(self, g, now) -> bool:
        if all(g.seen):
            return True
        if now - g.t_first > self.timeout_s:
            return True
        return all(g.seen[c] or self.last_key[c] > g.key + self.tolerance for c in range(self.ncam))

    def _resolve(self, now) -> list:
        out = []
        while len(self.pending) > self.max_pending:
            out.append(self._emit(self.pending.pop(0), now))
        # The newest set that is final resolves every older one with it (sets leave in key order).
        last_final = -1
        for i, g in enumerate(self.pending):
            if self._final(g, now):
                last_final = i
        for g in self.pending[:last_final + 1]:
            out.append(self._emit(g, now))
        self.pending = self.pending[last_final + 1:]
        return out

    def _emit(self, g, now) -> FrameSet:
        self.resolved_up_to = max(self.resolved_up_to, g.key)
        missing = tuple(c for c in range(self.ncam) if g.images[c] is None)
        fs = FrameSet(self.next_index, g.key, g.images, missing, g.t_capture if math.isfinite(g.t_capture) else now,
                      now, g.decode_s, g.labels)
        self.next_index += 1
        return fs
