"""Long recordings: segments, the size limit and the free-space reserve (pipeline.storage and the sinks)."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from pipeline.sinks import RerunSink, StillsSink, VideoSink
from pipeline.storage import DiskBudget, Segments, segment_path, segment_pattern


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class Disk:
    """A simulated disk of ``capacity`` bytes holding the files under ``root`` (and ``other`` bytes)."""

    def __init__(self, root: Path, capacity: int, other: int = 0):
        self.root, self.capacity, self.other = root, capacity, other
        self.queries = 0

    def used(self) -> int:
        return self.other + sum(p.stat().st_size for p in self.root.rglob("*") if p.is_file())

    def __call__(self, folder) -> int:
        self.queries += 1
        return self.capacity - self.used()


class Reports(list):
    def __call__(self, level, kind, text):
        self.append((level, kind, text))


def _file(path: Path, size: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x" * size)
    return path


def _result(rng, index, shape=(16, 32)):
    rgb = rng.integers(0, 256, shape + (3,), dtype=np.uint8)
    distance = rng.uniform(0.5, 5.0, shape).astype(np.float32)
    frameset = SimpleNamespace(images=[rng.integers(0, 256, (8, 8, 3), dtype=np.uint8) for _ in range(2)])
    return SimpleNamespace(index=index, rgb=rgb, distance=distance, points=None, timings={"stitch": 0.01},
                           latency_s=0.02, degraded=False, frameset=frameset, measured=rng.random(shape) < 0.5)


def test_segment_names_and_timing():
    assert segment_path("/a/panorama.mp4", 3) == Path("/a/panorama-0003.mp4")
    assert segment_path("run.rrd", 12) == Path("run-0012.rrd")
    assert segment_path("/a/panorama.mp4", 3).match(str(segment_pattern("/a/panorama.mp4")))
    clock = Clock()
    one = Segments(None, clock)
    assert one.due() and one.start() == 0 and one.path("p.mp4") == Path("p.mp4")
    clock.t = 1e9
    assert not one.due()  # one file for ever
    seg = Segments(10.0, clock)
    assert seg.due() and seg.start() == 0 and seg.path("p.mp4") == Path("p-0000.mp4")
    clock.t += 9.99
    assert not seg.due()
    clock.t += 0.01
    assert seg.due() and seg.start() == 1 and seg.path("p.mp4") == Path("p-0001.mp4")
    with pytest.raises(ValueError):
        Segments(0.0)


def test_size_limit_deletes_the_oldest_completed_files_only(tmp_path):
    reports = Reports()
    budget = DiskBudget(max_bytes=2500, min_free_bytes=0, report=reports)
    kept = []
    for i in range(5):
        p = _file(tmp_path / f"seg-{i}.bin", 1000)
        budget.completed(p)
        kept.append(p)
    # 5000 bytes completed, limit 2500: the three oldest go, two remain (2000 <= 2500).
    assert [p.exists() for p in kept] == [False, False, False, True, True]
    assert budget.deleted_files == 3 and budget.deleted_bytes == 3000 and budget.summary()["kept_bytes"] == 2000
    assert all(level == logging.WARNING and "seg-" in text for level, _, text in reports)
    # A file being written counts towards the limit but is never deleted.
    live = _file(tmp_path / "open.bin", 3000)
    budget.opened(live)
    budget.check(force=True)
    assert live.exists() and not kept[3].exists() and not kept[4].exists()
    assert budget.total_bytes() == 3000 and budget.may_write()


def test_free_space_reserve_deletes_then_pauses_and_resumes(tmp_path):
    disk = Disk(tmp_path, capacity=10_000, other=4000)
    reports = Reports()
    budget = DiskBudget(min_free_bytes=3000, report=reports, free_bytes=disk, check_every_s=0.0)
    files = [_file(tmp_path / f"f{i}.bin", 1000) for i in range(3)]
    for p in files:
        budget.completed(p)
    assert all(p.exists() for p in files) and budget.may_write()  # 3000 free
    # Something else fills the disk: the oldest completed files of the run are given up first.
    disk.other = 5500
    budget.check(force=True)
    assert [p.exists() for p in files] == [False, False, True] and budget.may_write()  # 10000-5500-1000 = 3500
    disk.other = 8500  # 500 free with the last file, 1500 without it: still short -> pause
    assert not budget.may_write()
    assert not files[2].exists() and budget.paused and budget.pauses == 1
    assert reports[-1][0] == logging.ERROR and "paused" in reports[-1][2]
    budget.skipped(4)
    assert not budget.may_write()  # still short; one pause, reported once
    assert budget.pauses == 1 and sum("paused" in r[2] for r in reports) == 1
    disk.other = 1000
    assert budget.may_write() and not budget.paused
    assert reports[-1][0] == logging.WARNING and "resumed" in reports[-1][2] and "4 writes skipped" in reports[-1][2]
    assert budget.summary()["deleted_files"] == 3 and budget.summary()["skipped_writes"] == 4


def test_reserve_is_kept_per_disk(tmp_path):
    """Files on a disk with space are not deleted for another disk that is short."""
    a, b = tmp_path / "a", tmp_path / "b"
    free = {a: 10_000, b: 10_000}

    class TwoDisks(DiskBudget):
        def _disk(self, path):
            folder = path.parent
            self._disks.setdefault(folder.name, folder)
            return folder.name

    budget = TwoDisks(min_free_bytes=3000, free_bytes=lambda folder: free[folder], check_every_s=0.0,
                      report=Reports())
    fa = _file(a / "x.bin", 100)
    fb = _file(b / "y.bin", 100)
    budget.completed(fb)
    budget.completed(fa)
    free[a] = 1000
    assert not budget.may_write()
    assert fb.exists() and not fa.exists()  # a's own file went; b's stays


def test_checks_are_rate_limited(tmp_path):
    clock = Clock()
    disk = Disk(tmp_path, capacity=10_000)
    budget = DiskBudget(min_free_bytes=10, free_bytes=disk, clock=clock, check_every_s=1.0)
    budget.completed(_file(tmp_path / "a.bin", 10))
    n = disk.queries
    for _ in range(100):
        budget.may_write()
    assert disk.queries == n  # no time has passed
    clock.t = 1.0
    budget.may_write()
    assert disk.queries == n + 1


def test_video_segments_rotate_and_respect_the_limit(tmp_path, rng):
    clock = Clock()
    budget = DiskBudget(min_free_bytes=0, report=Reports())
    sink = VideoSink(tmp_path / "panorama.mp4", fps=10, segment_s=1.0, budget=budget, clock=clock)
    frames, results = [], []
    for i in range(9):
        r = _result(rng, i)
        frames.append(r.rgb)
        results.append(r)
        sink.write(r)
        clock.t += 0.34  # three frames per segment
    sink.close()
    assert [p.name for p in sink.paths] == ["panorama-0000.mp4", "panorama-0001.mp4", "panorama-0002.mp4"]
    counts = []
    for p in sink.paths:
        cap = cv2.VideoCapture(str(p))
        n = 0
        while cap.read()[0]:
            n += 1
        counts.append(n)
    assert counts == [3, 3, 3] and sink.frames == 9
    assert budget.summary()["kept_files"] == 3
    # With a limit of about two segments the oldest is deleted as soon as the third one completes (the
    # same frames again, so that the segments have the sizes measured here).
    sizes = [p.stat().st_size for p in sink.paths]
    budget2 = DiskBudget(max_bytes=sizes[1] + sizes[2] + 1, min_free_bytes=0, report=Reports())
    clock2 = Clock()
    sink2 = VideoSink(tmp_path / "b" / "panorama.mp4", fps=10, segment_s=1.0, budget=budget2, clock=clock2)
    for r in results:
        sink2.write(r)
        clock2.t += 0.34
    sink2.close()
    exists = [p.exists() for p in sink2.paths]
    assert len(exists) == 3 and exists[-1] and budget2.deleted_files >= 1 and not exists[0]


def test_paused_outputs_skip_and_count(tmp_path, rng):
    disk = Disk(tmp_path, capacity=0)  # never enough space
    budget = DiskBudget(min_free_bytes=1, free_bytes=disk, check_every_s=0.0, report=Reports())
    budget.check(force=True)
    assert not budget.paused  # no disk known yet
    video = VideoSink(tmp_path / "v" / "panorama.mp4", budget=budget)
    (tmp_path / "v").mkdir()
    budget.opened(tmp_path / "v" / "placeholder")  # the disk becomes known
    stills = StillsSink(tmp_path / "s", png=True, budget=budget)
    for i in range(3):
        video.write(_result(rng, i))
        stills.write(_result(rng, i))
    assert video.skipped == 3 and stills.skipped == 3 and video.paths == []
    assert not (tmp_path / "s" / "pano").exists()
    assert budget.summary()["skipped_writes"] == 6


def test_stills_are_handed_to_the_budget(tmp_path, rng):
    budget = DiskBudget(max_bytes=1, min_free_bytes=0, report=Reports())
    stills = StillsSink(tmp_path, png=True, exr=True, budget=budget)
    for i in range(2):
        stills.write(_result(rng, i))
    # Every completed file (colour, distance and measured mask per set) is over the 1-byte limit: all were
    # deleted, oldest first.
    assert budget.deleted_files == 6 and not list((tmp_path / "pano").iterdir())
    assert not list((tmp_path / "measured").iterdir())


def _entities(path):
    import rerun.chunk as ch

    rows = {}
    for chunk in ch.RrdReader(str(path)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_rerun_segments_are_complete_files_of_one_recording(tmp_path, rng):
    import rerun.chunk as ch

    clock = Clock()
    budget = DiskBudget(min_free_bytes=0, report=Reports())
    sink = RerunSink(tmp_path / "run.rrd", points_every=0, segment_s=1.0, budget=budget, clock=clock)
    rig = SimpleNamespace(cameras=[SimpleNamespace(name=f"c{i}", T_rig_cam=np.eye(4)) for i in range(2)])
    sink.open({"rig": rig, "device": "cpu"})
    for i in range(5):
        sink.write(_result(rng, i))
        clock.t += 0.45  # frames 0-2, 3-4
    sink.close()
    assert [p.name for p in sink.paths] == ["run-0000.rrd", "run-0001.rrd"]
    ids = set()
    for p, n in zip(sink.paths, (3, 2)):
        rows = _entities(p)
        assert rows["/panorama/rgb"] == n and rows["/cameras/c0"] == n
        assert "/world/rig/c0" in rows and "/world/rig/c1" in rows  # static data in every segment
        ids |= {r.recording_id for r in ch.RrdReader(str(p)).recordings()}
    assert len(ids) == 1 and ids == {sink.recording_id}
    assert budget.summary()["kept_files"] == 2
    assert sink.blueprint_path == tmp_path / "run.rbl" and sink.blueprint_path.stat().st_size > 0


def _rss_mb() -> float:
    return int(Path("/proc/self/statm").read_text().split()[1]) * 4096 / 2**20


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="needs /proc to read the process's memory")
def test_many_rerun_segments_keep_memory_and_disk_bounded(tmp_path, rng):
    """Hundreds of rotations under a size limit: host memory and the files on disk stay bounded."""
    clock = Clock()
    budget = DiskBudget(max_bytes=100_000, min_free_bytes=0, report=Reports())
    sink = RerunSink(tmp_path / "run.rrd", points_every=0, cameras_every=0, segment_s=1.0, budget=budget,
                     clock=clock)
    sink.open({"ncam": 2})
    results = [_result(rng, i) for i in range(4)]
    for i in range(50):
        sink.write(results[i % 4])
        clock.t += 1.0
    before = _rss_mb()
    for i in range(50, 450):
        sink.write(results[i % 4])
        clock.t += 1.0  # a segment per panorama
    grown = _rss_mb() - before
    sink.close()
    assert len(sink.paths) == 450 and budget.deleted_files >= 440
    assert len(list(tmp_path.glob("run-*.rrd"))) <= 10
    assert grown < 40, f"host memory grew by {grown:.0f} MB over 400 segments"


def _run_on_a_folder(tmp_path, rng, *options) -> tuple[int, Path]:
    """``uw360 run`` on 4 sets of a small rig, recording into tmp_path/rec; returns the exit code and the folder."""
    from pipeline.cli import main as cli_main
    from tests.pipeline.test_runtime import _folder, _rig

    rig_file = tmp_path / "rig.json"
    _rig().save(rig_file)
    _folder(tmp_path / "in", 4, rng=rng)
    out = tmp_path / "rec"
    code = cli_main(["run", "--rig", str(rig_file), "--source", str(tmp_path / "in"), "--device", "cpu",
                     "--record", str(out), *options,
                     "--matching-size", "16", "--candidates", "4", "--pano-size", "32x16", "--no-plan-cache"])
    return code, out


def test_run_command_writes_segments_and_reports_them(tmp_path, rng, capsys):
    code, out = _run_on_a_folder(tmp_path, rng, "--rerun", str(tmp_path / "run.rrd"), "--segment-minutes", "1e-9")
    assert code == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["files"]["video"] == [f"panorama-{i:04d}.mp4" for i in range(4)]  # one set per segment
    assert all((out / name).exists() for name in summary["files"]["video"])
    assert len(summary["files"]["rerun"]) == 4 and all(Path(p).exists() for p in summary["files"]["rerun"])
    assert summary["disk"]["deleted_files"] == 0 and summary["disk"]["kept_files"] == 8
    assert "panorama-0000.mp4 .. panorama-0003.mp4 (4 files)" in printed and "run-*.rrd" in printed
    assert f"rerun {tmp_path / 'run.rbl'}" in printed and (tmp_path / "run.rbl").exists()
    # The record folder and the recording share one disk: one free-space figure, that disk's.
    free = shutil.disk_usage(tmp_path).free / 1e9
    assert abs(summary["health"]["disk_free_gb"] - free) < 0.01 * free + 0.1
    assert not any(k.startswith("disk1") for k in summary["health"])


def test_health_charts_each_disk_once(tmp_path):
    from pipeline.runtime import HealthMonitor

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    health = HealthMonitor("cpu", [tmp_path / "a", tmp_path / "b", tmp_path / "missing"]).sample()
    assert health["disk_free_gb"] > 0 and "disk1_free_gb" not in health
    assert "disk_free_gb" not in HealthMonitor("cpu").sample()


def test_run_command_on_a_full_disk_pauses_files_and_keeps_stitching(tmp_path, rng, capsys):
    code, out = _run_on_a_folder(tmp_path, rng, "--save", "png", "--min-free-gb", "1e12")  # no disk has that much
    captured = capsys.readouterr()
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counters"]["stitched"] == 4  # the stitching went on
    # The first panorama opened the video (and so made the disk known); from then on every write was skipped.
    d = summary["disk"]
    assert d["pauses"] == 1 and d["paused"] and d["skipped_writes"] == 3 + 4 and d["deleted_files"] == 0
    cap = cv2.VideoCapture(str(out / "panorama.mp4"))
    assert cap.read()[0] and not cap.read()[0]  # one frame, and the file is complete
    assert not (out / "pano").exists()
    assert "file outputs paused" in captured.err and "7 writes skipped in 1 pause(s)" in captured.out


def test_run_command_refuses_limits_without_files(tmp_path, capsys):
    from pipeline.cli import main as cli_main

    code = cli_main(["run", "--rig", "uwa360", "--source", "synthetic", "--device", "cpu", "--keep-gb", "10"])
    assert code == 2 and "--keep-gb applies to the files of --record" in capsys.readouterr().err
