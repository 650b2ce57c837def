"""End to end over RTSP on loopback: a real RTSP server, rendered frames streamed as a 2x2 mosaic, the
pipeline stitching them; then the server is killed mid-stream and restarted, and the pipeline must
reconnect by itself and account for every frame.

The server is ``rtsp-server-perl`` (Debian package rtsp-server-perl: a relay that publishers ANNOUNCE to
and players read from) fed by ``ffmpeg`` (Debian package ffmpeg) encoding raw frames written to its stdin.
Every frame carries its sequence number as a 10-bit code of black and white blocks in both top corners of
cam0's image, outside the fisheye circle (the renderer leaves them black), so the test knows exactly which
frames reached the pipeline; a frame whose two codes disagree was damaged on the way (a player that joins
a stream mid-frame decodes a partial first frame).
Install: apt-get install -y --no-install-recommends rtsp-server-perl ffmpeg
"""

import shutil
import socket
import subprocess
import threading
import time

import numpy as np
import pytest

from pipeline.rig import load_rig
from pipeline.runtime import Runtime, RuntimeConfig, StitchStage
from pipeline.sources import SETTLE_FRAMES, SyntheticStream, VideoStream, make_mosaic
from pipeline.stitching import StitchConfig, Stitcher
from pipeline.synth import resize_rig

SERVER = shutil.which("rtsp-server-perl")
FFMPEG = shutil.which("ffmpeg")
pytestmark = pytest.mark.skipif(
    SERVER is None or FFMPEG is None,
    reason="needs an RTSP server and a publisher on this machine: apt-get install -y --no-install-recommends "
           "rtsp-server-perl ffmpeg (.ci/run installs them)")

CAM_W, CAM_H = 96, 72
POSES = 6           # distinct rendered rig poses, cycled (the tag makes every frame unique)
FPS = 20.0
TAG_BITS = 10
TAG_BLOCK = 4       # px; bits 0-5 in row 0 (x < 24), bits 6-9 in row 1 (x < 16): outside the image circle
PHASE_FRAMES = 25   # stitched frames wanted before the outage and after the reconnection
WAIT_S = 20.0       # bound on every wait


def _tag_blocks():
    return [(0, 4 * i) for i in range(6)] + [(4, 4 * i) for i in range(4)]


def put_tag(img, tag):
    """The code in both top corners of an image (mirrored)."""
    img = img.copy()
    w = img.shape[1]
    for bit, (y, x) in enumerate(_tag_blocks()):
        value = 255 if (tag >> bit) & 1 else 0
        img[y:y + TAG_BLOCK, x:x + TAG_BLOCK] = value
        img[y:y + TAG_BLOCK, w - x - TAG_BLOCK:w - x] = value
    return img


def read_tag(img):
    """The code of an image, or None when its two copies disagree (a damaged frame)."""
    w = img.shape[1]
    left = right = 0
    for bit, (y, x) in enumerate(_tag_blocks()):
        if img[y + 1:y + 3, x + 1:x + 3].mean() > 127:
            left |= 1 << bit
        if img[y + 1:y + 3, w - x - 3:w - x - 1].mean() > 127:
            right |= 1 << bit
    return left if left == right else None


def frame_tag(images):
    """The frame's sequence number (carried by cam0), or None for a damaged frame."""
    return read_tag(images[0])


def tagged(sets, tag):
    images = list(sets[tag % POSES])
    images[0] = put_tag(images[0], tag)
    return images


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


class Server:
    """rtsp-server-perl on loopback: publishers on source_port, players on client_port."""

    def __init__(self, client_port, source_port, rtp_port):
        self.proc = subprocess.Popen(
            [SERVER, "-c", str(client_port), "-s", str(source_port), "--client_listen_address", "127.0.0.1",
             "--source_listen_address", "127.0.0.1", "--rtp_start_port", str(rtp_port)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if not _wait_port(source_port, 10.0) or not _wait_port(client_port, 10.0):
            self.stop()
            raise RuntimeError("the RTSP server did not start listening")

    def stop(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)


class Publisher:
    """ffmpeg encoding mosaics written to its stdin (MPEG-4, every frame a key frame) and publishing them
    to the server; a thread writes one frame per 1/FPS s, numbering them from ``first_tag``."""

    def __init__(self, url, sets, first_tag):
        h, w = 2 * CAM_H, 2 * CAM_W
        self.proc = subprocess.Popen(
            [FFMPEG, "-hide_banner", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24", "-s", f"{w}x{h}",
             "-r", str(FPS), "-i", "-", "-c:v", "mpeg4", "-g", "1", "-q:v", "2", "-f", "rtsp", url],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.sets = sets
        self.next_tag = first_tag
        self.sent = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            tag = self.next_tag
            images = tagged(self.sets, tag)
            try:
                self.proc.stdin.write(make_mosaic(images).tobytes())
                self.proc.stdin.flush()
            except (BrokenPipeError, OSError, ValueError):
                return
            self.sent.append(tag)
            self.next_tag += 1
            k += 1
            self._stop.wait(max(0.0, t0 + k / FPS - time.monotonic()))

    def stop(self):
        self._stop.set()
        self.thread.join(timeout=5)
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)


class Collector:
    def __init__(self):
        self.results = []
        self.lock = threading.Lock()

    def write(self, result):
        with self.lock:
            self.results.append(result)

    def tags(self):
        with self.lock:
            return [frame_tag(r.frameset.images) for r in self.results]


def _wait(cond, what):
    end = time.monotonic() + WAIT_S
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def scene():
    """The rig at 96x72, six rendered tank poses, the stitcher, and its offline panoramas of the tagged sets."""
    rig, masks = resize_rig(load_rig("uwa360"), CAM_W, CAM_H)
    synth = SyntheticStream(rig, "cpu", masks=masks, count=POSES, period=2 * POSES)
    synth.open()
    sets = [synth.read().images for _ in range(POSES)]
    cfg = StitchConfig(candidates=8, matching_size=32, pano_width=64, pano_height=32, blend_nodes=8)
    stitcher = Stitcher(rig, cfg, "cpu").build()
    return rig, sets, stitcher


def _reference(stitcher, sets, tag):
    return stitcher.stitch_numpy(tagged(sets, tag))["rgb"][..., ::-1]  # stitch_numpy gives BGR


def test_rtsp_stream_server_restart_reconnects_and_accounts_every_frame(scene):
    rig, sets, stitcher = scene
    client_port, source_port = _free_port(), _free_port()
    rtp_port = 30000 + (client_port % 20000)
    url_in = f"rtsp://127.0.0.1:{source_port}/uw360"
    url_out = f"rtsp://127.0.0.1:{client_port}/uw360"

    collected = Collector()
    formed = []  # (tag, set index) of every set the synchroniser produced, in order

    def on_set(fs):
        formed.append((frame_tag(fs.images), fs.index))

    stream = VideoStream(url_out, (0, 1, 2, 3), mosaic=True, transport="udp", open_timeout_s=3.0,
                         read_timeout_s=1.0)
    config = RuntimeConfig(reconnect_initial_s=0.2, reconnect_max_s=1.0, status_interval_s=1e9)
    stage = StitchStage(stitcher)
    runtime = Runtime([stream], stage, [collected], config, ncam=4, on_set=on_set)
    assert runtime.live

    server = Server(client_port, source_port, rtp_port)
    publisher = Publisher(url_in, sets, first_tag=0)
    procs = [server, publisher]
    snap = None
    thread = threading.Thread(target=lambda: None)
    try:
        _wait(lambda: publisher.sent, "the publisher")
        holder = {}
        thread = threading.Thread(target=lambda: holder.setdefault("snap", runtime.run()), daemon=True)
        thread.start()
        _wait(lambda: len(collected.tags()) >= PHASE_FRAMES, f"{PHASE_FRAMES} stitched frames")

        # Kill the server mid-stream (the publisher dies with it), then bring both back.
        server.stop()
        publisher.stop()
        last_before = publisher.next_tag - 1
        _wait(lambda: runtime.counters.stream_errors >= 1, "the pipeline to notice the outage")
        time.sleep(0.5)
        server = Server(client_port, source_port, rtp_port)
        publisher = Publisher(url_in, sets, first_tag=last_before + 1)
        procs = [server, publisher]
        first_after = last_before + 1
        _wait(lambda: sum(t is not None and t >= first_after for t in collected.tags()) >= PHASE_FRAMES,
              f"{PHASE_FRAMES} stitched frames after the restart")
        runtime.stop("test done")
        thread.join(timeout=WAIT_S)
        assert not thread.is_alive(), "the pipeline did not stop"
        snap = holder["snap"]
    finally:
        runtime.stop("test cleanup")
        for p in procs:
            p.stop()
        thread.join(timeout=WAIT_S) if thread.is_alive() else None

    c = snap["counters"]
    # Reconnected by itself, without errors elsewhere.
    assert c["stream_errors"] >= 1 and c["reconnects"] >= 1, c
    assert c["failed"] == 0 and c["sink_errors"] == 0 and sum(c["frames_bad"]) == 0, c
    # The burst of old frames after each connection is counted, not stitched (four images per mosaic).
    assert c["frames_stale"] >= 4 * SETTLE_FRAMES * (1 + c["reconnects"]), c
    # Every set is accounted for, and every frame in it.
    assert c["sets_received"] == len(formed)
    assert c["sets_received"] == c["stitched"] + c["failed"] + c["dropped_incomplete"] + c["dropped_queue"] \
        + c["dropped_at_stop"], c
    assert c["stitched"] == len(collected.results) + c["results_dropped"]
    assert all(g == c["sets_received"] + c["frames_late"] + c["frames_duplicate"] for g in c["frames_good"]), c
    # Each frame that reached the pipeline did so once, in order, and was one the publishers sent; a
    # damaged frame (its codes disagree) can only be the first after a connection.
    tags = [t for t, _ in formed if t is not None]
    damaged = [i for i, (t, _) in enumerate(formed) if t is None]
    assert len(damaged) <= 1 + c["reconnects"], damaged
    assert tags == sorted(set(tags)), f"frames repeated or out of order: {tags}"
    assert set(tags) <= set(range(0, publisher.next_tag))
    # While connected nothing was lost: the tags of each phase are contiguous (up to damaged frames).
    before = [t for t in tags if t <= last_before]
    after = [t for t in tags if t > last_before]
    assert len(before) >= PHASE_FRAMES and len(after) >= PHASE_FRAMES
    gaps = (before[-1] - before[0] + 1 - len(before)) + (after[-1] - after[0] + 1 - len(after))
    assert gaps <= len(damaged), f"frames lost while connected: {before} {after}"
    # Stitched output: each panorama matches the offline stitch of the very frame it came from (the codec
    # changes a few grey levels) and not the neighbouring poses.
    stitched_tags = collected.tags()
    assert set(stitched_tags) - {None} <= set(tags)
    refs = {}
    for result, tag in zip(collected.results[::4], stitched_tags[::4]):
        if tag is None:
            continue
        errs = []
        for pose in range(POSES):
            key = tag - (tag % POSES) + pose
            if key not in refs:
                refs[key] = _reference(stitcher, sets, key).astype(np.float32)
            errs.append(np.abs(result.rgb.astype(np.float32) - refs[key]).mean())
        assert int(np.argmin(errs)) == tag % POSES, errs
        assert errs[tag % POSES] < 6.0, errs
    # Every stitched frame has its capture-to-panorama latency and stage times.
    lat = np.array([r.latency_s for r in collected.results])
    assert np.all(lat > 0) and np.all(lat < 5.0), lat.max()
    assert all(r.timings["stitch"] > 0 for r in collected.results)
    assert snap["stages"]["latency"]["n"] == c["stitched"]


class CameraPublishers:
    """One ffmpeg publisher per camera (mounts cam0..cam3); a thread writes frame ``tag`` to all four at
    once, each camera's image carrying the tag in its own corner, at ``fps``."""

    def __init__(self, source_port, sets, fps):
        self.procs = []
        for c in range(4):
            self.procs.append(subprocess.Popen(
                [FFMPEG, "-hide_banner", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24", "-s",
                 f"{CAM_W}x{CAM_H}", "-r", str(fps), "-i", "-", "-c:v", "mpeg4", "-g", "1", "-q:v", "2", "-f", "rtsp",
                 f"rtsp://127.0.0.1:{source_port}/cam{c}"],
                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        self.sets, self.fps = sets, fps
        self.next_tag = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        t0 = time.monotonic()
        while not self._stop.is_set():
            tag = self.next_tag
            for c, proc in enumerate(self.procs):
                try:
                    proc.stdin.write(put_tag(self.sets[tag % POSES][c], tag).tobytes())
                    proc.stdin.flush()
                except (BrokenPipeError, OSError, ValueError):
                    return
            self.next_tag += 1
            self._stop.wait(max(0.0, t0 + self.next_tag / self.fps - time.monotonic()))

    def stop(self):
        self._stop.set()
        self.thread.join(timeout=5)
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)


def test_four_camera_streams_are_synchronised_by_arrival_time(scene):
    """Four RTSP streams, one per camera: complete sets hold the same frame of every camera."""
    rig, sets, stitcher = scene
    fps, wanted = 10.0, 15
    client_port, source_port = _free_port(), _free_port()
    server = Server(client_port, source_port, 30000 + (client_port % 20000))
    publishers = CameraPublishers(source_port, sets, fps)
    formed = []

    def on_set(fs):
        formed.append((fs.missing, [None if img is None else read_tag(img) for img in fs.images]))

    streams = [VideoStream(f"rtsp://127.0.0.1:{client_port}/cam{c}", (c,), transport="udp", open_timeout_s=3.0,
                           read_timeout_s=1.0) for c in range(4)]
    collected = Collector()
    runtime = Runtime(streams, StitchStage(stitcher), [collected],
                      RuntimeConfig(sync_tolerance=0.4 / fps, reconnect_initial_s=0.2, reconnect_max_s=1.0,
                                    status_interval_s=1e9), ncam=4, on_set=on_set)
    holder = {}
    thread = threading.Thread(target=lambda: holder.setdefault("snap", runtime.run()), daemon=True)
    try:
        _wait(lambda: publishers.next_tag > 0, "the publishers")
        thread.start()
        _wait(lambda: len(collected.results) >= wanted, f"{wanted} stitched sets")
    finally:
        runtime.stop("test done")
        thread.join(timeout=WAIT_S)
        publishers.stop()
        server.stop()
    snap = holder["snap"]
    c = snap["counters"]
    complete = [tags for missing, tags in formed if not missing]
    assert len(complete) >= wanted
    # Same frame from every camera in each complete set, and sets in frame order. A damaged frame (the
    # first after a connection may be partial) can only be one per stream.
    intact = [tags for tags in complete if None not in tags]
    assert len(complete) - len(intact) <= 4
    assert all(len(set(tags)) == 1 for tags in intact), complete
    firsts = [tags[0] for tags in intact]
    assert firsts == sorted(firsts) and len(set(firsts)) == len(firsts)
    assert c["sets_received"] == len(formed)
    assert c["sets_received"] == c["stitched"] + c["failed"] + c["dropped_incomplete"] + c["dropped_queue"] \
        + c["dropped_at_stop"], c
    for r in collected.results:
        tags = [read_tag(img) for img in r.frameset.images]
        assert None in tags or len(set(tags)) == 1
