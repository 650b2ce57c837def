"""The runtime: queues, accounting, bad input, reconnection, a soak through the real stitcher, the sinks
and the ``uw360 run`` / demo commands."""

import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import warp as wp

from pipeline import live
from pipeline.cli import main as cli_main
from pipeline.errors import Uw360Error
from pipeline.rig import load_rig
from pipeline.runtime import (BoundedQueue, FunctionStage, HostDownload, HostStaging, Runtime, RuntimeConfig, StitchStage,
                              host_rss_bytes)
from pipeline.sinks import LatestSink, RerunSink, StillsSink, VideoSink, write_exr
from pipeline.sources import ArrayStream, Packet, Stream, StreamError, open_source
from pipeline.stitching import StitchConfig, Stitcher
from pipeline.synth import resize_rig

W, H = 32, 24
REPO = Path(__file__).resolve().parents[2]


def _rig():
    rig, _ = resize_rig(load_rig("uwa360"), W, H)
    return rig


def _tiny_config():
    return StitchConfig(candidates=4, matching_size=16, pano_width=32, pano_height=16, blend_nodes=4)


@pytest.fixture(scope="module")
def tiny_stitcher():
    return Stitcher(_rig(), _tiny_config(), "cpu").build()


def _textured_sets(rng, n, w=W, h=H):
    return [[rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for _ in range(4)] for _ in range(n)]


def _mean_stage(frame_shape=(H, W, 3), pano=(16, 32), delay_s=0.0):
    """A stand-in stage: the panorama is the mean colour of the four inputs (so results can be checked)."""

    def fn(images):
        if delay_s:
            time.sleep(delay_s)
        m = np.mean([i.mean(axis=(0, 1)) for i in images], axis=0)
        return np.full((*pano, 3), m, np.uint8), np.ones(pano, np.float32)

    return FunctionStage(fn, frame_shape, pano)


class ListSink:
    def __init__(self):
        self.results, self.events, self.statuses = [], [], []
        self.opened = self.closed = 0

    def open(self, info):
        self.opened += 1

    def write(self, r):
        self.results.append(r)

    def status(self, s):
        self.statuses.append(s)

    def event(self, level, text):
        self.events.append((level, text))

    def close(self):
        self.closed += 1


def _check_accounting(c):
    assert c["sets_received"] == (c["stitched"] + c["failed"] + c["dropped_incomplete"] + c["dropped_queue"]
                                  + c["dropped_at_stop"]), c


# --------------------------------------------------------------------------------------------- queue


def test_bounded_queue_drops_the_oldest_or_waits():
    q = BoundedQueue(2, drop_oldest=True)
    dropped = []
    assert q.put(1) == 0 and q.put(2) == 0
    assert q.put("status", keep=True) == 0  # kept items do not count and are never dropped
    assert q.put(3, on_drop=dropped.append) == 1
    assert dropped == [1] and len(q) == 2 and q.high_water == 2
    assert [q.get(0), q.get(0), q.get(0), q.get(0.01)] == [2, "status", 3, None]

    b = BoundedQueue(1, drop_oldest=False)
    b.put("a")
    done = threading.Event()
    threading.Thread(target=lambda: (b.put("b"), done.set()), daemon=True).start()
    assert not done.wait(0.2)  # full: the producer waits
    assert b.get(1) == "a"
    assert done.wait(2) and b.get(1) == "b"
    b.put("c")
    threading.Timer(0.1, b.close).start()
    assert b.put("d") == -1  # a waiting put is released (refused) by close


def test_bounded_queue_peek_shows_the_next_item_and_skips_markers():
    q = BoundedQueue(3, drop_oldest=True)
    assert q.peek() is None
    q.put("status", keep=True)
    assert q.peek() is None  # markers are not sets
    q.put("a")
    q.put("b")
    assert q.peek() == "a" and len(q) == 2  # nothing taken
    assert q.get(0) == "status" and q.get(0) == "a" and q.peek() == "b"


def test_host_staging_prefetches_into_the_other_buffer(rng):
    """A set's copies go to the buffer the last set did not use; the next set's prefetch into the other,
    leaving this set's buffer as it was (its transfer may still be running); a prefetched set is taken
    without a second copy, one that never comes is waited for and discarded, and a copy's error is the
    error of the set it belongs to."""
    shape = (4, 6, 5, 3)
    buffers = [np.zeros(shape, np.uint8), np.zeros(shape, np.uint8)]
    staging = HostStaging(buffers)
    sets = [[rng.integers(0, 255, shape[1:], dtype=np.uint8) for _ in range(4)] for _ in range(4)]
    index, copies = staging.take(sets[0])
    [f.result() for f in copies]
    assert index == 0 and np.array_equal(buffers[0], np.stack(sets[0]))
    staging.prefetch(sets[1])
    staging.prefetch(sets[1])  # the same set again: nothing new
    index, copies = staging.take(sets[1])
    [f.result() for f in copies]
    assert index == 1 and staging.prefetched == 1 and np.array_equal(buffers[1], np.stack(sets[1]))
    assert np.array_equal(buffers[0], np.stack(sets[0]))
    staging.prefetch(sets[2])
    index, copies = staging.take(list(sets[2]))  # a new list of the very same arrays: the prefetched copies
    assert index == 0 and staging.prefetched == 2
    [f.result() for f in copies]
    replaced = list(sets[1])
    staging.prefetch(replaced)
    replaced[0] = sets[3][0]  # an array swapped after the prefetch: copied again, not taken stale
    index, copies = staging.take(replaced)
    [f.result() for f in copies]
    assert index == 1 and staging.prefetched == 2 and np.array_equal(buffers[1], np.stack(replaced))
    staging.prefetch(sets[2])  # never taken: the queue dropped it
    index, copies = staging.take(sets[3])
    [f.result() for f in copies]
    assert index == 0 and staging.prefetched == 2 and np.array_equal(buffers[0], np.stack(sets[3]))
    assert np.array_equal(buffers[1], np.stack(replaced))  # the set being transferred is untouched
    bad = [img.copy() for img in sets[0]]
    bad[2] = bad[2][:-1]
    staging.prefetch(bad)
    index, copies = staging.take(bad)
    with pytest.raises(ValueError):
        [f.result() for f in copies]
    staging.prefetch(sets[0])
    staging.close()
    assert np.array_equal(buffers[1 - index], np.stack(sets[0]))
    with pytest.raises(ValueError, match="two buffers"):
        HostStaging(buffers[:1])


def test_host_download_returns_new_arrays_of_the_device_arrays(rng, device):
    """Each device array comes back whole (row chunks of every height, also fewer rows than chunks), as a
    new host array that the next download does not overwrite; None stays None; the host buffers are kept
    for the next call of the same arrays (page-locked on CUDA)."""
    download = HostDownload(device, pinned=wp.get_device(device).is_cuda)
    hosts = [rng.integers(0, 256, (7, 5, 3), dtype=np.uint8), rng.uniform(-1, 1, (3, 4)).astype(np.float32),
             rng.uniform(-1, 1, (9, 2, 3)).astype(np.float32), rng.integers(0, 2, (1, 6), dtype=np.uint8)]
    dtypes = [wp.uint8, wp.float32, wp.vec3, wp.uint8]
    arrays = [wp.array(h, dtype=d, device=device) for h, d in zip(hosts, dtypes)]
    first = download([arrays[0], None, arrays[1], arrays[2], arrays[3]])
    assert first[1] is None
    for got, want in zip([first[0]] + first[2:], hosts):
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)
    arrays[1].fill_(2.5)
    second = download(arrays)
    assert len(download.buffers) == 4  # the same buffers again
    np.testing.assert_array_equal(first[2], hosts[1])  # the earlier result is the caller's
    assert (second[1] == 2.5).all()
    second[0][:] = 0  # and so is this one: the next download is whole again
    np.testing.assert_array_equal(download(arrays[:1])[0], hosts[0])


# -------------------------------------------------------------------------------------------- runtime


def test_the_runtime_hands_the_stage_the_next_queued_set(rng):
    """While a set is stitched, the stage is told the images of the set queued after it (for their upload
    to start early): every hint names a set that was received, and where the stage is slower than the source,
    nearly every processed set was hinted by the one before."""
    seen, hints = [], []

    class Recording(FunctionStage):
        def process(self, images, want_points=False, want_measured=False, upcoming=None):
            seen.append(images)
            hints.append(upcoming)
            return super().process(images, want_points, want_measured)

    inner = _mean_stage(delay_s=0.005)
    stage = Recording(inner.fn, inner.frame_shape, inner.pano_shape)
    sets = _textured_sets(rng, 3)
    rt = Runtime([ArrayStream(sets, count=30)], stage, [ListSink()], RuntimeConfig(status_interval_s=1e9))
    c = rt.run()["counters"]
    assert c["stitched"] == len(seen) == 30
    hinted = sum(h is not None and h is nxt for h, nxt in zip(hints, seen[1:]))
    assert hinted >= 25, hinted




def test_on_demand_source_stitches_every_set_and_counts_exactly(rng):
    sets = _textured_sets(rng, 3)
    sink = ListSink()
    rt = Runtime([ArrayStream(sets, count=40)], _mean_stage(), [sink], RuntimeConfig(status_interval_s=1e9))
    snap = rt.run()
    c = snap["counters"]
    assert not rt.live
    assert c["sets_received"] == c["stitched"] == 40 and c["frames_good"] == [40] * 4
    _check_accounting(c)
    assert [r.index for r in sink.results] == list(range(40))
    for r in sink.results:  # each result is its own set's
        expected = np.mean([i.mean(axis=(0, 1)) for i in sets[r.index % 3]], axis=0)
        np.testing.assert_allclose(r.rgb[0, 0], expected.astype(np.uint8), atol=1)
        assert r.latency_s > 0 and set(r.timings) >= {"decode", "sync", "queue", "upload", "stitch", "download"}
    assert sink.opened == sink.closed == 1 and sink.statuses
    assert snap["stop_reason"] == "end of input"
    assert snap["stages"]["latency"]["n"] == 40


def test_live_source_drops_the_oldest_and_latency_stays_bounded(rng):
    """A source four times faster than the stage: sets are dropped, the queue never exceeds its bound."""
    sets = _textured_sets(rng, 2)
    sink = ListSink()
    rt = Runtime([ArrayStream(sets, count=300, fps=400.0)], _mean_stage(delay_s=0.01), [sink],
                 RuntimeConfig(queue_size=2, status_interval_s=1e9))
    snap = rt.run()
    c = snap["counters"]
    assert rt.live and c["sets_received"] == 300
    assert c["dropped_queue"] > 100 and c["stitched"] > 10
    _check_accounting(c)
    assert snap["queue"]["sets_high_water"] <= 2
    # Nothing waits behind more than the queue: the latency is a few stage times, not the run's length.
    assert snap["stages"]["latency"]["max_ms"] < 0.5 * 1e3 * snap["elapsed_s"]


def test_max_frames_stops_and_flushes(rng):
    sink = ListSink()
    rt = Runtime([ArrayStream(_textured_sets(rng, 2))], _mean_stage(), [sink],
                 RuntimeConfig(max_frames=25, status_interval_s=1e9))
    snap = rt.run()
    c = snap["counters"]
    assert c["stitched"] == 25 and len(sink.results) == 25 and sink.closed == 1
    assert snap["stop_reason"] == "max frames"
    _check_accounting(c)


def test_stop_from_another_thread_is_clean(rng):
    sink = ListSink()
    rt = Runtime([ArrayStream(_textured_sets(rng, 2), fps=200.0)], _mean_stage(), [sink],
                 RuntimeConfig(status_interval_s=1e9))
    threading.Timer(0.5, rt.stop, args=("test",)).start()
    snap = rt.run()
    assert snap["stop_reason"] == "test" and sink.closed == 1
    c = snap["counters"]
    assert c["stitched"] == len(sink.results) + c["results_dropped"] and sink.results
    _check_accounting(c)


def test_a_failing_stage_is_counted_and_the_pipeline_goes_on(rng):
    calls = []

    def fn(images):
        calls.append(1)
        if len(calls) % 3 == 0:
            raise RuntimeError("device hiccup")
        return np.zeros((16, 32, 3), np.uint8), np.zeros((16, 32), np.float32)

    sink = ListSink()
    rt = Runtime([ArrayStream(_textured_sets(rng, 1), count=30)], FunctionStage(fn, (H, W, 3), (16, 32)), [sink],
                 RuntimeConfig(status_interval_s=1e9))
    c = rt.run()["counters"]
    assert c["failed"] == 10 and c["stitched"] == 20
    _check_accounting(c)
    assert any("device hiccup" in t for _, t in sink.events)


def test_a_failing_sink_does_not_stop_the_others(rng):
    class Broken:
        def write(self, r):
            raise OSError("disk full")

    good = ListSink()
    rt = Runtime([ArrayStream(_textured_sets(rng, 1), count=40)], _mean_stage(), [Broken(), good],
                 RuntimeConfig(status_interval_s=1e9))
    c = rt.run()["counters"]
    assert len(good.results) == 40 and c["stitched"] == 40
    assert c["sink_errors"] == 20  # switched off after MAX_CONSECUTIVE_SINK_ERRORS
    assert any("switched off" in t for _, t in good.events)


class FlakyStream(Stream):
    """A live stream of all four cameras that refuses some connections and breaks every few frames."""

    live = True
    timed_keys = False
    name = "flaky"
    cameras = (0, 1, 2, 3)

    def __init__(self, sets, total, break_every, refuse_opens):
        self.sets, self.total, self.break_every = sets, total, break_every
        self.refuse_opens = set(refuse_opens)
        self.opens = 0
        self.sent = 0
        self.in_connection = 0

    def open(self):
        self.opens += 1
        if self.opens in self.refuse_opens:
            raise StreamError(f"{self.name}: connection refused")
        self.in_connection = 0

    def read(self):
        if self.sent >= self.total:
            return None
        if self.in_connection == self.break_every:
            raise StreamError(f"{self.name}: the stream stopped")
        self.in_connection += 1
        k = self.sent
        self.sent += 1
        return Packet(list(self.sets[k % len(self.sets)]), float(k), time.monotonic())


def test_a_live_stream_that_breaks_reconnects_with_back_off(rng):
    stream = FlakyStream(_textured_sets(rng, 2), total=60, break_every=15, refuse_opens={2, 3, 6})
    sink = ListSink()
    rt = Runtime([stream], _mean_stage(), [sink],
                 RuntimeConfig(reconnect_initial_s=0.01, reconnect_max_s=0.04, status_interval_s=1e9))
    snap = rt.run()
    c = snap["counters"]
    assert c["stream_errors"] == 3  # broke after frames 15, 30 and 45
    assert c["connect_failures"] == 3 and c["reconnects"] == 3
    assert c["sets_received"] == 60
    _check_accounting(c)
    texts = [t for _, t in sink.events]
    assert sum("reconnected" in t for t in texts) == 3 and any("stopped" in t for t in texts)


# ----------------------------------------------------------------------------------------- bad input


def _folder(root, frames, *, corrupt=(), truncate=(), wrong=(), missing=(), rng=None):
    """cam0..cam3/<frame>.png of 32x24 random images, with damage where asked."""
    truth = {}
    for c in range(4):
        d = root / f"cam{c}"
        d.mkdir(parents=True, exist_ok=True)
        for f in range(frames):
            path = d / f"{f:06d}.png"
            img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
            truth[c, f] = img
            if (c, f) in missing:
                continue
            if (c, f) in wrong:
                img = rng.integers(0, 255, (H + 6, W + 8, 3), dtype=np.uint8)
            cv2.imwrite(str(path), img)
            if (c, f) in corrupt:
                data = bytearray(path.read_bytes())
                data[:16] = b"\x00" * 16
                path.write_bytes(bytes(data))
            if (c, f) in truncate:
                data = path.read_bytes()
                path.write_bytes(data[: len(data) // 2])
    return truth


def test_bad_images_are_counted_reported_and_the_rest_is_stitched(tmp_path, rng, tiny_stitcher, caplog):
    truth = _folder(tmp_path, 12, corrupt={(1, 3)}, truncate={(2, 5)}, wrong={(3, 7)}, missing={(0, 9)}, rng=rng)
    rig = tiny_stitcher.rig
    sink = ListSink()
    rt = Runtime(open_source([str(tmp_path)], rig), StitchStage(tiny_stitcher), [sink],
                 RuntimeConfig(status_interval_s=1e9), ncam=4)
    with caplog.at_level("WARNING", logger="uw360.live"):
        snap = rt.run()
    c = snap["counters"]
    assert c["sets_received"] == 12 and c["sets_incomplete"] == 4 and c["dropped_incomplete"] == 4
    assert c["stitched"] == 8 and c["failed"] == 0
    assert c["frames_bad"] == [0, 1, 1, 1] and c["frames_good"] == [11, 11, 11, 11]
    _check_accounting(c)
    assert sorted(r.frameset.key for r in sink.results) == [0, 1, 2, 4, 6, 8, 10, 11]
    # Each stitched set carries its own frames.
    for r in sink.results:
        for cam in range(4):
            np.testing.assert_array_equal(r.frameset.images[cam], truth[cam, int(r.frameset.key)])
    text = caplog.text
    assert str(tmp_path / "cam1" / "000003.png") in text and "corrupt" in text
    assert str(tmp_path / "cam2" / "000005.png") in text
    assert "40x30" in text and "32x24" in text  # the wrong resolution is named
    assert "set 3 (key 3) lacks camera(s) 1: dropped" in text  # the first; repeats are summarised


def test_degraded_mode_stitches_incomplete_sets_with_the_last_good_image(tmp_path, rng, tiny_stitcher):
    truth = _folder(tmp_path, 6, missing={(2, 3)}, corrupt={(0, 4)}, rng=rng)
    sink = ListSink()
    rt = Runtime(open_source([str(tmp_path)], tiny_stitcher.rig), StitchStage(tiny_stitcher), [sink],
                 RuntimeConfig(degraded=True, status_interval_s=1e9), ncam=4)
    c = rt.run()["counters"]
    assert c["stitched"] == 6 and c["sets_degraded"] == 2 and c["dropped_incomplete"] == 0
    _check_accounting(c)
    by_key = {int(r.frameset.key): r for r in sink.results}
    assert by_key[3].degraded and by_key[3].frameset.missing == (2,)
    np.testing.assert_array_equal(by_key[3].frameset.images[2], truth[2, 2])  # camera 2's last good image
    np.testing.assert_array_equal(by_key[4].frameset.images[0], truth[0, 3])
    assert not by_key[5].degraded


class SlowStream(Stream):
    """Wraps a stream and sleeps before each read."""

    def __init__(self, inner, delay_s):
        self.inner, self.delay_s = inner, delay_s
        self.cameras, self.name, self.live, self.timed_keys = inner.cameras, inner.name, inner.live, inner.timed_keys

    def open(self):
        self.inner.open()

    def read(self):
        time.sleep(self.delay_s)
        return self.inner.read()


def test_a_slow_camera_of_a_folder_source_is_waited_for(tmp_path, rng):
    """On demand, readers that run ahead wait for the slowest camera: every set is complete."""
    _folder(tmp_path, 60, rng=rng)
    streams = open_source([str(tmp_path)], _rig())
    streams[2] = SlowStream(streams[2], 0.004)
    sink = ListSink()
    rt = Runtime(streams, _mean_stage(), [sink], RuntimeConfig(status_interval_s=1e9), ncam=4)
    c = rt.run()["counters"]
    assert c["stitched"] == 60 and c["sets_incomplete"] == 0
    assert [int(r.frameset.key) for r in sink.results] == list(range(60))


def test_a_camera_of_the_wrong_resolution_throughout(tmp_path, rng, tiny_stitcher):
    _folder(tmp_path, 8, wrong={(2, f) for f in range(8)}, rng=rng)
    sink = ListSink()
    rt = Runtime(open_source([str(tmp_path)], tiny_stitcher.rig), StitchStage(tiny_stitcher), [sink],
                 RuntimeConfig(status_interval_s=1e9), ncam=4)
    c = rt.run()["counters"]
    assert c["frames_bad"] == [0, 0, 8, 0] and c["dropped_incomplete"] == 8 and c["stitched"] == 0
    _check_accounting(c)
    # Reported once, then summarised (not once per frame).
    assert sum("40x30" in t for _, t in sink.events) == 1


def test_unreadable_rig_file_is_reported_with_its_name(tmp_path, capsys):
    bad = tmp_path / "rig.json"
    bad.write_text('{"uw360_rig": 1, "cameras": [ {"name": ')
    assert cli_main(["run", "--rig", str(bad), "--source", "synthetic"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "error" in err
    assert cli_main(["run", "--rig", str(tmp_path / "none.json"), "--source", "synthetic"]) == 2
    assert "none.json" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- soak


def _soak_sets(rng, n):
    """Smooth textures, so that the stitcher has something to match."""
    out = []
    for _ in range(n):
        cams = []
        for _ in range(4):
            noise = rng.uniform(0, 255, (H // 4 + 1, W // 4 + 1, 3)).astype(np.float32)
            cams.append(np.clip(cv2.resize(noise, (W, H), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8))
        out.append(cams)
    return out


class SoakSink:
    """Samples host memory (and device memory on CUDA) every ``every`` results."""

    def __init__(self, every, device):
        self.every, self.device = every, device
        self.n = 0
        self.rss = []
        self.dev = []
        self.last = None

    def write(self, r):
        self.n += 1
        self.last = r
        if self.n % self.every == 0:
            self.rss.append(host_rss_bytes())
            if self.device != "cpu":
                import warp as wp

                d = wp.get_device(self.device)
                self.dev.append(d.total_memory - d.free_memory)


def test_soak_thousands_of_sets_through_the_stitcher(rng, device):
    """3000 sets of four 32x24 frames through the real stitcher: counts exact, queue bounded, memory flat."""
    n = 3000
    stitcher = Stitcher(_rig(), _tiny_config(), device).build()
    sink = SoakSink(250, device)
    rt = Runtime([ArrayStream(_soak_sets(rng, 5), count=n)], StitchStage(stitcher), [sink],
                 RuntimeConfig(status_interval_s=1e9), ncam=4)
    snap = rt.run()
    c = snap["counters"]
    assert c["sets_received"] == c["stitched"] == n == sink.n
    assert c["frames_good"] == [n] * 4 and c["failed"] == 0 and c["results_dropped"] == 0
    _check_accounting(c)
    assert snap["queue"]["sets_high_water"] <= rt.config.queue_size
    assert snap["queue"]["results_high_water"] <= rt.config.result_queue_size
    assert snap["stages"]["latency"]["n"] == n
    # The panorama of the last set is the stitcher's answer for that set.
    ref = stitcher.stitch_numpy(sink.last.frameset.images)["rgb"][..., ::-1]
    np.testing.assert_array_equal(sink.last.rgb, ref)
    # Memory: after the first samples (allocator warm-up) host memory grows by less than 8 MB over the
    # remaining ~2500 sets (a leak of one panorama per set would be 2500 x 1.5 KB + Python objects).
    rss = np.array(sink.rss) / 1e6
    assert len(rss) == n // 250
    assert rss[-1] - rss[1] < 8.0, rss
    if sink.dev:
        dev = np.array(sink.dev) / 1e6
        assert dev[-1] - dev[1] < 1.0, dev


def test_soak_live_with_drops_counts_exactly(rng):
    """A live source faster than the stage for 6000 sets: every set is stitched or counted as dropped."""
    sink = ListSink()
    rt = Runtime([ArrayStream(_textured_sets(rng, 3), count=6000, fps=3000.0)], _mean_stage(delay_s=0.0007), [sink],
                 RuntimeConfig(status_interval_s=1e9, monitor_interval_s=0.2))
    rss0 = host_rss_bytes()
    snap = rt.run()
    c = snap["counters"]
    assert c["sets_received"] == 6000 and c["stitched"] == len(sink.results) + c["results_dropped"]
    _check_accounting(c)
    assert snap["queue"]["sets_high_water"] <= rt.config.queue_size
    assert (host_rss_bytes() - rss0) / 1e6 < 60.0  # the sink keeps 6000 tiny results; nothing else grows


# --------------------------------------------------------------------------------------------- sinks


def _read_exr(path):
    """An independent reader for uncompressed scanline EXR of FLOAT channels: {name: (H, W) float32}."""
    data = Path(path).read_bytes()
    magic, version = struct.unpack_from("<ii", data, 0)
    assert magic == 20000630 and version & 0xFF == 2
    pos = 8
    attrs = {}
    while data[pos] != 0:
        name_end = data.index(b"\0", pos)
        name = data[pos:name_end].decode()
        type_end = data.index(b"\0", name_end + 1)
        (size,) = struct.unpack_from("<i", data, type_end + 1)
        attrs[name] = data[type_end + 5:type_end + 5 + size]
        pos = type_end + 5 + size
    pos += 1
    assert attrs["compression"] == b"\0"
    x0, y0, x1, y1 = struct.unpack("<iiii", attrs["dataWindow"])
    w, h = x1 - x0 + 1, y1 - y0 + 1
    names, p, raw = [], 0, attrs["channels"]
    while raw[p] != 0:
        e = raw.index(b"\0", p)
        names.append(raw[p:e].decode())
        (ptype,) = struct.unpack_from("<i", raw, e + 1)
        assert ptype == 2
        p = e + 17
    offsets = struct.unpack_from(f"<{h}Q", data, pos)
    out = {n: np.zeros((h, w), np.float32) for n in names}
    for off in offsets:
        y, size = struct.unpack_from("<ii", data, off)
        line = np.frombuffer(data, "<f4", count=size // 4, offset=off + 8).reshape(len(names), w)
        for i, n in enumerate(names):
            out[n][y - y0] = line[i]
    return out


def test_exr_round_trip(tmp_path, rng):
    d = rng.uniform(0, 30, (7, 11)).astype(np.float32)
    write_exr(tmp_path / "d.exr", d)
    np.testing.assert_array_equal(_read_exr(tmp_path / "d.exr")["Y"], d)
    rgb = rng.uniform(0, 1, (5, 4, 3)).astype(np.float32)
    write_exr(tmp_path / "c.exr", rgb)
    back = _read_exr(tmp_path / "c.exr")
    np.testing.assert_array_equal(np.stack([back["R"], back["G"], back["B"]], -1), rgb)


def test_stitch_stage_matches_the_stitcher_with_and_without_a_captured_graph(rng, device):
    stitcher = Stitcher(_rig(), _tiny_config(), device).build()
    sets = _soak_sets(rng, 3)
    plain, graph = StitchStage(stitcher, graph=False), StitchStage(stitcher, graph=True)
    cold = StitchStage(stitcher, graph=False, warm_up=False)
    assert plain.warm_up_s > 0 and graph.warm_up_s > 0 and cold.warm_up_s == 0
    stages = [plain, graph, cold]
    if device == "cpu":
        assert plain.upload_method == "host" and plain.upload_trials_s == {}
    else:  # both upload paths, and the one the stage chose after timing both
        assert plain.upload_method in ("pinned", "direct") and set(plain.upload_trials_s) == {"pinned", "direct"}
        stages += [StitchStage(stitcher, upload="pinned"), StitchStage(stitcher, upload="direct")]
        assert [s.upload_method for s in stages[-2:]] == ["pinned", "direct"]
    with pytest.raises(ValueError, match="direct"):
        StitchStage(stitcher, upload="dma")
    # a camera image that is a view into a larger buffer (a mosaic's quarter): copied, not handed over
    wide = np.concatenate([sets[0][0], sets[0][0]], axis=1)
    sets[0][0] = wide[:, : sets[0][0].shape[1]]
    assert not sets[0][0].flags.c_contiguous
    for images in sets:
        ref = stitcher.stitch_numpy(images)
        for stage in stages:
            rgb, distance, points, measured, timings = stage.process(images, want_points=True, want_measured=True)
            np.testing.assert_array_equal(rgb, ref["rgb"][..., ::-1])
            np.testing.assert_array_equal(distance, ref["distance"])
            np.testing.assert_array_equal(points, ref["points"].reshape(points.shape))
            assert measured.dtype == bool
            np.testing.assert_array_equal(measured, ref["measured"])
            assert set(timings) == {"upload", "stitch", "download"}
        assert stages[0].process(images)[2:4] == (None, None)  # neither asked for
    assert graph.graph  # the captured path ran (it falls back to plain launches only on failure)
    # the next set's images announced (its host copies start early with pinned upload): the same panoramas,
    # also where the announced set is not the one that comes next
    for stage in stages:
        order = [0, 1, 2, 2, 0]
        for k, i in enumerate(order):
            upcoming = sets[(i + 1) % 3] if k < len(order) - 1 else None
            distance = stage.process(sets[i], upcoming=upcoming)[1]
            np.testing.assert_array_equal(distance, stitcher.stitch_numpy(sets[i])["distance"])
        stage.finish()
    if device != "cpu":
        assert stages[-2].prefetched_sets >= 2  # the pinned stage took announced sets without a second copy
    # a camera of the wrong size: the caller hears of it, and the next set stitches as if it never came
    for stage in stages:
        bad = [img.copy() for img in sets[1]]
        bad[0] = bad[0][:-1]
        with pytest.raises(ValueError):
            stage.process(bad)
        rgb, distance = stage.process(sets[2])[:2]
        np.testing.assert_array_equal(distance, stitcher.stitch_numpy(sets[2])["distance"])
        # announced before it comes: the error is that set's, not the one stitched meanwhile
        distance = stage.process(sets[0], upcoming=bad)[1]
        np.testing.assert_array_equal(distance, stitcher.stitch_numpy(sets[0])["distance"])
        with pytest.raises(ValueError):
            stage.process(bad)
        np.testing.assert_array_equal(stage.process(sets[2])[1], stitcher.stitch_numpy(sets[2])["distance"])


def test_file_sinks_write_video_stills_and_point_clouds(tmp_path, rng, tiny_stitcher):
    from pipeline.ply import read_ply

    collected = ListSink()
    sinks = [VideoSink(tmp_path / "pano.mp4", fps=10), StillsSink(tmp_path, png=True, exr=True, ply=True, every=2),
             LatestSink(tmp_path), collected]
    rt = Runtime([ArrayStream(_soak_sets(rng, 3), count=6)], StitchStage(tiny_stitcher), sinks,
                 RuntimeConfig(status_interval_s=1e9), ncam=4)
    rt.run()
    results = collected.results
    cap = cv2.VideoCapture(str(tmp_path / "pano.mp4"))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    assert len(frames) == 6 and frames[0].shape == (16, 32, 3)
    assert sorted(p.name for p in (tmp_path / "pano").iterdir()) == ["000000.png", "000002.png", "000004.png"]
    png = cv2.imread(str(tmp_path / "pano" / "000002.png"))[..., ::-1]
    np.testing.assert_array_equal(png, results[2].rgb)
    np.testing.assert_array_equal(_read_exr(tmp_path / "distance" / "000004.exr")["Y"], results[4].distance)
    # the measured-distance mask beside each distance file, copied back only for the sets written
    assert sorted(p.name for p in (tmp_path / "measured").iterdir()) == ["000000.png", "000002.png", "000004.png"]
    mask = cv2.imread(str(tmp_path / "measured" / "000004.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(mask, np.where(results[4].measured, 255, 0))
    assert results[4].measured.shape == results[4].distance.shape
    assert not (results[4].measured & ~(results[4].distance > 0)).any()  # measured only where a distance is known
    ply = read_ply(tmp_path / "ply" / "000002.ply")
    valid = results[2].distance > 0
    assert results[2].points is not None and results[3].points is None  # points only where asked
    np.testing.assert_allclose(ply["points"], results[2].points[valid], atol=1e-6)
    np.testing.assert_array_equal(ply["colors"], results[2].rgb[valid])
    assert (tmp_path / "panorama.png").exists() and (tmp_path / "distance.exr").exists()
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "measured.png"), cv2.IMREAD_UNCHANGED),
                                  np.where(results[-1].measured, 255, 0))
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "panorama.png"))[..., ::-1], results[-1].rgb)


def _entities(path):
    import rerun.chunk as ch

    rows = {}
    for chunk in ch.RrdReader(str(path)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_rerun_recording_has_panoramas_clouds_cameras_and_charts(tmp_path, rng, tiny_stitcher):
    path = tmp_path / "run.rrd"
    sink = RerunSink(path, points_every=3, measured_every=2)
    collected = ListSink()
    rt = Runtime([ArrayStream(_soak_sets(rng, 2), count=7)], StitchStage(tiny_stitcher), [sink, collected],
                 RuntimeConfig(status_interval_s=1e9, monitor_interval_s=0.01), ncam=4,
                 info={"rig": tiny_stitcher.rig, "device": "cpu"})
    rt.run()
    rows = _entities(path)
    assert rows["/panorama/rgb"] == 7 and rows["/panorama/distance"] == 7
    assert rows["/panorama/measured"] == 1 + 4  # the classes (static), then sets 0, 2, 4 and 6
    assert [r.measured is not None for r in collected.results] == [i % 2 == 0 for i in range(7)]
    assert rows["/stereo/measured_percent"] == 4
    assert rows["/world/points"] == 3  # sets 0, 3 and 6
    assert all(rows[f"/cameras/cam{i}"] == 7 for i in range(4))
    assert rows["/latency/capture_to_panorama_ms"] == 7 and rows["/timings/stitch_ms"] == 7
    assert rows["/health/host_rss_mb"] >= 1 and rows["/rate/fps"] >= 1 and "/counters/stitched" in rows
    assert all(f"/world/rig/cam{i}" in rows for i in range(4))


def _listening(port):
    """Local addresses listening on TCP ``port`` (IPv4 and IPv6), from /proc/net/tcp*."""
    found = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:
                found.append(addr)
    return found


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_binds_loopback_only():
    grpc, web = _free_port(), _free_port()
    sink = RerunSink(serve=True, grpc_port=grpc, web_port=web)
    sink.open({"ncam": 4})
    try:
        end = time.monotonic() + 15
        while time.monotonic() < end and not _listening(web):
            time.sleep(0.1)
        loopback = "0100007F"  # 127.0.0.1 in /proc's byte order
        assert _listening(grpc) == [loopback]
        assert _listening(web) == [loopback]
        assert sink.web_url.startswith(f"http://127.0.0.1:{web}/") and "127.0.0.1" in sink.uri
    finally:
        sink.close()
    end = time.monotonic() + 10
    while time.monotonic() < end and (_listening(grpc) or _listening(web)):
        time.sleep(0.1)
    assert not _listening(grpc) and not _listening(web)


# ------------------------------------------------------------------------------------------- commands


@pytest.fixture
def small_rig_file(tmp_path):
    path = tmp_path / "rig.json"
    _rig().save(path)
    return path


def test_run_command_on_a_folder_records_files(tmp_path, rng, small_rig_file, capsys):
    _folder(tmp_path / "in", 4, rng=rng)
    out = tmp_path / "rec"
    code = cli_main(["run", "--rig", str(small_rig_file), "--source", str(tmp_path / "in"), "--device", "cpu",
                     "--record", str(out), "--save", "png,exr,ply", "--matching-size", "16", "--candidates", "4",
                     "--pano-size", "32x16", "--rerun", str(tmp_path / "r.rrd"), "--max-frames", "3",
                     "--plan-cache", str(tmp_path / "plans"), "--measured-every", "2"])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counters"]["stitched"] == 3 and summary["stop_reason"] == "max frames"
    assert sorted(p.name for p in (out / "pano").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    assert len(list((out / "distance").iterdir())) == 3 and len(list((out / "ply").iterdir())) == 3
    assert len(list((out / "measured").iterdir())) == 3 and (out / "measured.png").exists()
    assert (out / "panorama.mp4").stat().st_size > 0 and (out / "panorama.png").exists()
    assert "3 stitched" in printed.out and str(tmp_path / "r.rrd") in printed.out
    rows = _entities(tmp_path / "r.rrd")
    assert rows["/panorama/rgb"] == 3 and rows["/panorama/measured"] == 1 + 2  # classes, then sets 0 and 2
    assert len(list((tmp_path / "plans").glob("plan-*.npz"))) == 1  # the plan is cached for the next start
    # A non-empty record folder is not overwritten without asking.
    assert cli_main(["run", "--rig", str(small_rig_file), "--source", str(tmp_path / "in"), "--record", str(out),
                     "--no-plan-cache"]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_sigterm_stops_cleanly_and_completes_the_outputs(tmp_path, small_rig_file):
    rrd, rec = tmp_path / "live.rrd", tmp_path / "rec"
    cmd = [sys.executable, "-m", "pipeline.cli", "run", "--rig", str(small_rig_file), "--source", "synthetic",
           "--size", f"{W}x{H}", "--fps", "20", "--device", "cpu", "--matching-size", "16", "--candidates", "4",
           "--pano-size", "32x16", "--rerun", str(rrd), "--record", str(rec), "--status-every", "0.5",
           "--no-plan-cache", "--cost-precision", "fixed16"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = []
    try:
        end = time.monotonic() + 60
        for line in proc.stderr:
            lines.append(line)
            m = re.search(r"(\d+) stitched \(", line)
            if (m and int(m.group(1)) > 0) or time.monotonic() > end:
                break
        assert any(re.search(r"[1-9]\d* stitched \(", ln) for ln in lines), "".join(lines)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, "".join(lines) + err
    assert "SIGTERM" in err
    summary = json.loads((rec / "summary.json").read_text())
    c = summary["counters"]
    assert summary["stop_reason"] == "terminated" and c["stitched"] > 0
    _check_accounting(c)
    written = c["stitched"] - c["results_dropped"]  # live: the sinks may skip results when behind
    assert _entities(rrd)["/panorama/rgb"] == written  # the recording is complete and readable
    cap = cv2.VideoCapture(str(rec / "panorama.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == written


def test_demo_main_writes_a_recording_and_a_panorama(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(live.DEMO_STITCH, "cpu", dict(matching_size=16, candidates=4, pano=(32, 16), blend_nodes=4))
    args = type("Args", (), dict(out=str(tmp_path / "demo"), device="cpu", scale=0.02, frames=3, rig=None,
                                 overwrite=False, verbose=False))()
    assert live.demo_main(args) == 0
    out = capsys.readouterr().out
    demo = tmp_path / "demo"
    for name in ("demo.rrd", "panorama.png", "distance.png", "distance.exr", "measured.png", "panorama.mp4",
                 "summary.json"):
        assert (demo / name).exists(), name
        assert str((demo / name).resolve()) in out
    assert "3 of 3 frames stitched" in out
    rows = _entities(demo / "demo.rrd")
    assert rows["/panorama/rgb"] == 3 and rows["/panorama/measured"] == 1 + 3
    with pytest.raises(Uw360Error, match="not empty"):
        live.demo_main(args)
