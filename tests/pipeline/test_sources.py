"""Frame sources and the synchroniser: set grouping, missing and late frames, folders, videos, mosaics."""

import math

import cv2
import numpy as np
import pytest

from pipeline.errors import Uw360Error
from pipeline.rig import load_rig
from pipeline.sources import (ArrayStream, ImageFolderStream, MosaicFolderStream, SyntheticStream, Synchroniser,
                              VideoStream, make_mosaic, open_source, split_mosaic)
from pipeline.synth import resize_rig

W, H = 32, 24


def _img(value, w=W, h=H):
    return np.full((h, w, 3), value, np.uint8)


def _tiny_rig():
    rig, _ = resize_rig(load_rig("uwa360"), W, H)
    return rig


# -------------------------------------------------------------------------------------- synchroniser


def test_complete_sets_in_key_order_whatever_the_arrival_order():
    s = Synchroniser(3)
    out = []
    # Camera 2 runs one frame ahead of the others.
    out += s.add(2, 0, _img(20), 1.0)
    out += s.add(2, 1, _img(21), 1.1)
    out += s.add(0, 0, _img(0), 1.2)
    out += s.add(1, 0, _img(10), 1.3)
    assert [fs.key for fs in out] == [0]
    out += s.add(0, 1, _img(1), 1.4)
    out += s.add(1, 1, _img(11), 1.5)
    assert [(fs.index, fs.key, fs.complete) for fs in out] == [(0, 0, True), (1, 1, True)]
    assert [int(i[0, 0, 0]) for i in out[1].images] == [1, 11, 21]
    assert out[0].t_capture == 1.0  # the earliest frame of the set
    assert s.pending == []


def test_a_set_missing_a_camera_resolves_once_that_camera_moves_past_it():
    s = Synchroniser(2, timeout_s=100.0)
    assert s.add(0, 5, _img(1), 0.0, now=0.0) == []
    # Camera 1 never sends frame 5: its frame 6 shows that it has moved on.
    out = s.add(1, 6, _img(2), 0.0, now=0.1)
    assert [(fs.key, fs.missing) for fs in out] == [(5, (1,))]
    assert out[0].images[1] is None and out[0].images[0] is not None
    out = s.add(0, 6, _img(3), 0.0, now=0.2)
    assert [(fs.key, fs.complete) for fs in out] == [(6, True)]


def test_a_set_missing_a_camera_resolves_after_the_timeout():
    s = Synchroniser(2, timeout_s=0.5)
    s.add(0, 0, _img(1), 0.0, now=10.0)
    assert s.expire(now=10.4) == []
    out = s.expire(now=10.6)
    assert [(fs.key, fs.missing) for fs in out] == [(0, (1,))]


def test_an_undecodable_frame_does_not_make_the_set_wait():
    s = Synchroniser(2, timeout_s=100.0)
    s.add(0, 3, _img(1), 0.0, now=0.0)
    out = s.add(1, 3, None, 0.0, now=0.0)  # camera 1 delivered frame 3, but it could not be decoded
    assert [(fs.key, fs.missing) for fs in out] == [(3, (1,))]


def test_late_and_duplicate_frames_are_counted_and_dropped():
    s = Synchroniser(2, timeout_s=0.5)
    s.add(0, 0, _img(1), 0.0, now=0.0)
    s.expire(now=1.0)  # set 0 given up without camera 1
    assert s.add(1, 0, _img(2), 0.0, now=1.1) == []
    assert s.frames_late == 1
    s.add(0, 1, _img(3), 0.0, now=1.2)
    assert s.add(0, 1, _img(4), 0.0, now=1.3) == []
    assert s.frames_duplicate == 1
    out = s.add(1, 1, _img(5), 0.0, now=1.4)
    assert [(fs.key, fs.complete) for fs in out] == [(1, True)]
    assert int(out[0].images[0][0, 0, 0]) == 3  # the first frame of camera 0 was kept


def test_timed_keys_match_within_the_tolerance():
    s = Synchroniser(2, tolerance=0.02, timeout_s=1.0)
    out = []
    out += s.add(0, 100.000, _img(1), 100.000, now=100.0)
    out += s.add(1, 100.015, _img(2), 100.015, now=100.0)
    assert [fs.complete for fs in out] == [True]
    out = s.add(0, 100.100, _img(3), 100.1, now=100.1)
    out += s.add(1, 100.135, _img(4), 100.135, now=100.14)  # 35 ms apart: another set
    assert [(round(fs.key, 3), fs.missing) for fs in out] == [(100.1, (1,))]
    assert len(s.pending) == 1 and s.pending[0].seen == [False, True]


def test_too_many_pending_sets_resolve_the_oldest():
    s = Synchroniser(2, timeout_s=100.0, max_pending=3)
    out = []
    for k in range(5):
        out += s.add(0, k, _img(k), 0.0, now=0.0)
    # Camera 1 is silent (not ended): only the bound resolves sets, oldest first.
    assert [fs.key for fs in out] == [0, 1]
    assert all(fs.missing == (1,) for fs in out)
    assert [fs.key for fs in s.flush()] == [2, 3, 4]


def test_every_frame_ends_in_exactly_one_set_or_a_late_count(rng):
    """Random arrival order and drops: every delivered frame is in exactly one set or counted late."""
    ncam, nkeys = 4, 300
    s = Synchroniser(ncam, timeout_s=0.05, max_pending=6)
    events = []
    for k in range(nkeys):
        for c in range(ncam):
            if rng.random() < 0.1:
                continue  # never sent
            events.append((k + rng.integers(0, 3), c, k))
    events.sort()
    sets = []
    t = 0.0
    for _, c, k in events:
        t += 0.001
        sets += s.add(c, k, _img(c), t, now=t)
    sets += s.flush()
    keys = [fs.key for fs in sets]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    assert [fs.index for fs in sets] == list(range(len(sets)))
    in_sets = sum(1 for fs in sets for c in range(ncam) if fs.images[c] is not None)
    assert s.frames_late > 0  # the test does exercise late frames
    assert in_sets + s.frames_late + s.frames_duplicate == len(events)
    assert s.frames_duplicate == 0
    for fs in sets:
        assert fs.missing == tuple(c for c in range(ncam) if fs.images[c] is None)


# ------------------------------------------------------------------------------------------- mosaics


def test_mosaic_round_trip(rng):
    images = [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(4)]
    m = make_mosaic(images)
    assert m.shape == (2 * H, 2 * W, 3)
    np.testing.assert_array_equal(m[:H, W:], images[1])  # cam1 top-right
    np.testing.assert_array_equal(m[H:, :W], images[2])  # cam2 bottom-left
    for a, b in zip(split_mosaic(m), images):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(Uw360Error):
        split_mosaic(m, 3)


# -------------------------------------------------------------------------------------------- folders


def _write_folder(root, frames, ncam=4, skip=(), corrupt=(), sizes=None):
    for c in range(ncam):
        d = root / f"cam{c}"
        d.mkdir(parents=True, exist_ok=True)
        for f in frames:
            if (c, f) in skip:
                continue
            path = d / f"{f:06d}.png"
            if (c, f) in corrupt:
                path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
                continue
            w, h = (sizes or {}).get((c, f), (W, H))
            cv2.imwrite(str(path), _img(10 * c + f, w, h))


def test_image_folder_stream_orders_by_frame_number_and_reports_corrupt_files(tmp_path):
    _write_folder(tmp_path, [0, 1, 2, 10], ncam=1, skip={(0, 2)}, corrupt={(0, 1)})
    (tmp_path / "cam0" / "mask.png").write_bytes(b"not a frame")
    s = ImageFolderStream(tmp_path / "cam0", 0)
    s.open()
    packets = []
    while (p := s.read()) is not None:
        packets.append(p)
    assert [p.key for p in packets] == [0, 1, 10]
    assert packets[1].images == [None] and "corrupt" in packets[1].problems[0]
    assert str(tmp_path / "cam0" / "000001.png") in packets[1].problems[0]
    assert int(packets[2].images[0][0, 0, 0]) == 10


def test_mosaic_folder_stream(tmp_path):
    for f in range(3):
        cv2.imwrite(str(tmp_path / f"{f:04d}.png"), make_mosaic([_img(f * 10 + c) for c in range(4)]))
    s = MosaicFolderStream(tmp_path)
    s.open()
    p = s.read()
    assert p.key == 0 and [int(i[0, 0, 0]) for i in p.images] == [0, 1, 2, 3]


def test_mosaic_folder_stream_refuses_odd_and_corrupt_frames(tmp_path):
    cv2.imwrite(str(tmp_path / "0000.png"), np.zeros((9, 12, 3), np.uint8))  # odd height: no 2x2 split
    (tmp_path / "0001.png").write_bytes(b"not a png")
    cv2.imwrite(str(tmp_path / "0002.png"), make_mosaic([_img(c) for c in range(4)]))
    s = MosaicFolderStream(tmp_path)
    s.open()
    odd, bad, good = s.read(), s.read(), s.read()
    assert s.read() is None
    assert odd.images == [None] * 4 and odd.problems == [f"{tmp_path / '0000.png'}: a 2x2 mosaic needs an even "
                                                         "size, got 12x9"] * 4
    assert bad.images == [None] * 4 and all("corrupt" in p for p in bad.problems) and bad.key == 1
    assert [int(i[0, 0, 0]) for i in good.images] == [0, 1, 2, 3] and good.problems is None


@pytest.mark.parametrize("make", [lambda d: ImageFolderStream(d, 0), MosaicFolderStream])
def test_folder_streams_name_a_missing_folder(tmp_path, make):
    s = make(tmp_path / "gone")
    with pytest.raises(Uw360Error, match=r"gone: image folder does not exist"):
        s.open()


def test_open_source_picks_the_stream_kind(tmp_path):
    rig = _tiny_rig()
    _write_folder(tmp_path / "folders", [0])
    streams = open_source([str(tmp_path / "folders")], rig)
    assert [type(s).__name__ for s in streams] == ["ImageFolderStream"] * 4
    assert [s.cameras for s in streams] == [(0,), (1,), (2,), (3,)]
    (tmp_path / "mosaics").mkdir()
    cv2.imwrite(str(tmp_path / "mosaics" / "0.png"), make_mosaic([_img(1)] * 4))
    streams = open_source([str(tmp_path / "mosaics")], rig)
    assert type(streams[0]).__name__ == "MosaicFolderStream" and streams[0].cameras == (0, 1, 2, 3)
    video = tmp_path / "v.mp4"
    video.write_bytes(b"")
    (s,) = open_source([str(video)], rig)
    assert isinstance(s, VideoStream) and s.mosaic and not s.live and s.cameras == (0, 1, 2, 3)
    streams = open_source([f"rtsp://127.0.0.1:9/cam{i}" for i in range(4)], rig)
    assert all(s.live and s.timed_keys and not s.mosaic for s in streams)
    assert type(open_source(["synthetic"], rig)[0]).__name__ == "SyntheticStream"


@pytest.mark.parametrize("specs, words", [
    (["nowhere"], "no such file"),
    (["a.mp4", "b.mp4"], "2 sources for a 4-camera rig"),
    (["synthetic", "x"], "on its own"),
    ([], "no source"),
])
def test_open_source_errors_name_the_problem(tmp_path, specs, words):
    with pytest.raises(Uw360Error, match=words):
        open_source(specs, _tiny_rig())


def test_open_source_missing_camera_folder(tmp_path):
    _write_folder(tmp_path, [0], ncam=3)
    with pytest.raises(Uw360Error, match="cam3"):
        open_source([str(tmp_path)], _tiny_rig())


def test_mixed_live_and_file_sources_are_refused(tmp_path):
    files = []
    for i in range(3):
        files.append(tmp_path / f"{i}.mp4")
        files[-1].write_bytes(b"")
    with pytest.raises(Uw360Error, match="mix"):
        open_source([str(f) for f in files] + ["rtsp://127.0.0.1:9/x"], _tiny_rig())


# --------------------------------------------------------------------------------------------- videos


def _write_video(path, frames, fourcc="mp4v"):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10, (frames[0].shape[1], frames[0].shape[0]))
    assert w.isOpened()
    for f in frames:
        w.write(f)
    w.release()


def test_video_stream_mosaic_file(tmp_path):
    path = tmp_path / "m.mp4"
    sets = [[_img(40 * c + 20 + 5 * k, 64, 48) for c in range(4)] for k in range(5)]
    _write_video(path, [make_mosaic(s) for s in sets])
    s = VideoStream(str(path), (0, 1, 2, 3), mosaic=True)
    s.open()
    packets = []
    while (p := s.read()) is not None:
        packets.append(p)
    s.close()
    assert [p.key for p in packets] == [0, 1, 2, 3, 4]
    for p, truth in zip(packets, sets):
        assert [i.shape for i in p.images] == [(48, 64, 3)] * 4
        for img, t in zip(p.images, truth):
            assert abs(float(img.mean()) - float(t.mean())) < 4.0


def test_video_stream_survives_a_corrupt_and_truncated_file(tmp_path, rng):
    """Damaged bytes inside frames and a cut-off end: whatever decodes is delivered, the rest is reported
    or ends the file; nothing raises."""
    path = tmp_path / "bad.avi"
    frames = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(20)]
    _write_video(path, frames, fourcc="MJPG")
    data = bytearray(path.read_bytes())
    n = len(data)
    for start in (n // 3, n // 2):
        data[start:start + 400] = rng.integers(0, 255, 400, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data[: int(n * 0.8)]))
    s = VideoStream(str(path), (0,))
    s.open()
    good = bad = 0
    for _ in range(100):
        p = s.read()
        if p is None:
            break
        if p.images[0] is None:
            bad += 1
            assert "could not be decoded" in p.problems[0]
        else:
            good += 1
            assert p.images[0].shape == (48, 64, 3)
    else:
        pytest.fail("the stream did not end")
    s.close()
    assert 0 < good < 20


def test_video_stream_unopenable_file(tmp_path):
    path = tmp_path / "x.mp4"
    path.write_bytes(b"this is not a video" * 50)
    s = VideoStream(str(path), (0,))
    with pytest.raises(Uw360Error, match="cannot open"):
        s.open()


def test_stream_clock_removes_jitter_and_marks_the_connection_burst_stale(rng):
    """Frames captured every 0.1 s, the first five handed over at once after connecting, then arriving
    with 20 ms least delay plus random jitter: settled keys are capture time + least delay."""
    from pipeline.sources import SETTLE_FRAMES, StreamClock

    clock = StreamClock(window=64)
    t0, base = 1000.0, 0.020
    pts = 0.1 * np.arange(40)
    arrival = t0 + pts + base + rng.exponential(0.015, 40)
    arrival[:5] = t0 + 0.4 + base + 0.001 * np.arange(5)  # the burst: frames 0-4 all arrive at 0.4 s
    arrival[7] = t0 + pts[7] + base  # at least one frame comes with the least delay
    out = [clock.key(p, a) for p, a in zip(pts, arrival)]
    keys, settled = np.array([k for k, _ in out]), [s for _, s in out]
    assert not any(settled[:5])
    first = settled.index(True)
    assert first <= 5 + SETTLE_FRAMES and all(settled[first:])
    np.testing.assert_allclose(keys[8:], t0 + pts[8:] + base, atol=1e-9)
    assert np.all(np.diff(keys[first:]) > 0.09)  # jitter removed: keys follow the capture pace


def test_rtsp_stream_without_a_server_raises_stream_error():
    from pipeline.sources import StreamError

    s = VideoStream("rtsp://127.0.0.1:9/none", (0,), open_timeout_s=1.0, read_timeout_s=1.0)
    with pytest.raises(StreamError, match="cannot connect"):
        s.open()


# ------------------------------------------------------------------------------------------ synthetic


def test_array_stream_counts_and_cycles():
    sets = [[_img(k)] * 2 for k in range(3)]
    s = ArrayStream(sets, count=7)
    s.open()
    keys, values = [], []
    while (p := s.read()) is not None:
        keys.append(p.key)
        values.append(int(p.images[0][0, 0, 0]))
    assert keys == list(range(7)) and values == [0, 1, 2, 0, 1, 2, 0]
    assert not s.live and ArrayStream(sets, fps=5.0).live


def test_synthetic_stream_renders_a_moving_rig():
    rig = _tiny_rig()
    s = SyntheticStream(rig, "cpu", count=3, period=4)
    # The path goes there and back: pose(0) = start, pose(2) = end, pose(4) = start again.
    s._path = s._path_function("tank")
    np.testing.assert_allclose(s.pose(4), s.pose(0))
    np.testing.assert_allclose(s.pose(1), s.pose(3))
    assert not np.allclose(s.pose(0), s.pose(2))
    s.open()
    packets = [s.read() for _ in range(3)]
    assert s.read() is None
    for p in packets:
        assert len(p.images) == 4 and all(i.shape == (H, W, 3) and i.dtype == np.uint8 for i in p.images)
    assert [p.key for p in packets] == [0, 1, 2]
    assert packets[0].images[0].mean() > 5  # the tank is lit
    diff = np.abs(packets[0].images[0].astype(int) - packets[2].images[0].astype(int)).mean()
    assert diff > 0.5 and math.isfinite(diff)
