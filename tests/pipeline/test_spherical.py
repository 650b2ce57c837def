"""360-degree video metadata (pipeline.spherical): the marked file decodes to the same frames, FFmpeg reads
the marking, and bad files are refused without being changed."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from pipeline.errors import FormatError
from pipeline.sinks import VideoSink
from pipeline.spherical import add_spherical_metadata, read_spherical_metadata

FFMPEG = shutil.which("ffmpeg")
FFPROBE = shutil.which("ffprobe")


def _write(path: Path, frames) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (w, h))
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def _read(path: Path) -> list:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            return out
        out.append(f)


@pytest.fixture
def frames(rng):
    return [rng.integers(0, 256, (48, 96, 3), dtype=np.uint8) for _ in range(5)]


def _check_marked(path: Path, before: list) -> None:
    xml = read_spherical_metadata(path)
    assert xml is not None and b"<GSpherical:ProjectionType>equirectangular</GSpherical:ProjectionType>" in xml
    assert b"<GSpherical:Spherical>true</GSpherical:Spherical>" in xml
    after = _read(path)
    assert len(after) == len(before) and all(np.array_equal(a, b) for a, b in zip(before, after))


def test_marking_keeps_every_frame_and_is_idempotent(tmp_path, frames):
    path = _write(tmp_path / "pano.mp4", frames)
    before = _read(path)
    assert len(before) == 5 and read_spherical_metadata(path) is None
    add_spherical_metadata(path)
    _check_marked(path, before)
    data = path.read_bytes()
    add_spherical_metadata(path)
    assert path.read_bytes() == data  # already marked: unchanged
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.skipif(FFMPEG is None, reason="needs ffmpeg to write a fast-start MP4 (movie box before the media)")
def test_fast_start_files_have_their_chunk_offsets_moved(tmp_path, frames):
    plain = _write(tmp_path / "plain.mp4", frames)
    fast = tmp_path / "fast.mp4"
    subprocess.run([FFMPEG, "-y", "-v", "error", "-i", str(plain), "-c", "copy", "-movflags", "+faststart", str(fast)],
                   check=True)
    data = fast.read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")
    before = _read(fast)
    add_spherical_metadata(fast)
    _check_marked(fast, before)


@pytest.mark.skipif(FFPROBE is None, reason="needs ffprobe to read the marking independently")
def test_ffmpeg_reads_the_equirectangular_marking(tmp_path, frames):
    path = add_spherical_metadata(_write(tmp_path / "pano.mp4", frames))
    out = subprocess.run([FFPROBE, "-v", "error", "-show_entries", "stream_side_data", "-of", "compact", str(path)],
                         capture_output=True, text=True, check=True).stdout
    assert "Spherical Mapping" in out and "projection=equirectangular" in out


def test_bad_files_are_refused_and_left_unchanged(tmp_path, frames):
    text = tmp_path / "notes.mp4"
    text.write_bytes(b"this is not a video at all")
    with pytest.raises(FormatError, match="notes.mp4"):
        add_spherical_metadata(text)
    assert text.read_bytes() == b"this is not a video at all"
    good = _write(tmp_path / "pano.mp4", frames).read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(good[: len(good) - 40])  # the movie box is cut short
    with pytest.raises(FormatError, match="cut.mp4"):
        add_spherical_metadata(cut)
    assert cut.read_bytes() == good[: len(good) - 40]
    for call in (add_spherical_metadata, read_spherical_metadata):
        with pytest.raises(FormatError, match="missing.mp4.*cannot read"):
            call(tmp_path / "missing.mp4")
    with pytest.raises(FormatError, match="notes.mp4"):
        read_spherical_metadata(text)


def test_video_sink_marks_every_segment(tmp_path, rng):
    t = [0.0]
    sink = VideoSink(tmp_path / "panorama.mp4", fps=10, segment_s=1.0, clock=lambda: t[0])
    for i in range(4):
        sink.write(SimpleNamespace(index=i, rgb=rng.integers(0, 256, (16, 32, 3), dtype=np.uint8)))
        t[0] += 0.6
    sink.close()
    assert len(sink.paths) == 2
    assert all(read_spherical_metadata(p) is not None and len(_read(p)) == 2 for p in sink.paths)
    plain = VideoSink(tmp_path / "plain.mp4", spherical=False)
    plain.write(SimpleNamespace(index=0, rgb=rng.integers(0, 256, (16, 32, 3), dtype=np.uint8)))
    plain.close()
    assert read_spherical_metadata(plain.path) is None
