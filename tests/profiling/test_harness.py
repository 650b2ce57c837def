"""Tests of profiling.harness: statistics, warm-up handling, reports, JSON and Rerun output.

Run times are controlled with time.sleep, which never returns early, so lower bounds are exact; upper
bounds are loose because a loaded 2-core CI machine can delay any run. Nothing here asserts how fast
anything is.
"""

from __future__ import annotations

import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from profiling.harness import StageTimer, device_name, launch_timings, summarize

REPO_ROOT = Path(__file__).resolve().parents[2]

SLEEP_S = 0.005  # a run length well above perf_counter's resolution and the cost of a CPU synchronise
SLEEP_MS = SLEEP_S * 1.0e3
# Slack on top of a sleep before a result counts as wrong: a loaded machine can delay a wake-up by tens
# of milliseconds, a wrong unit (seconds or microseconds read as milliseconds) is off by a factor 1000.
SCHEDULER_SLACK_MS = 250.0

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


def _sleeper(seconds: float):
    def run():
        time.sleep(seconds)

    return run


# --- statistics -------------------------------------------------------------------------------------


def test_summarize_known_values():
    # 1..11 in shuffled order; linear interpolation gives p10 = 2, median = 6, p90 = 10.
    stats = summarize([7.0, 1.0, 11.0, 3.0, 9.0, 5.0, 2.0, 10.0, 4.0, 8.0, 6.0])
    assert stats == {
        "median_ms": 6.0,
        "p10_ms": 2.0,
        "p90_ms": 10.0,
        "min_ms": 1.0,
        "max_ms": 11.0,
        "mean_ms": 6.0,
    }


def test_summarize_rejects_empty():
    with pytest.raises(ValueError, match="non-empty"):
        summarize([])


def test_sleep_statistics_bracket_the_sleep():
    timer = StageTimer("cpu", warmup=1, repeats=7)
    rec = timer.time("sleep", _sleeper(SLEEP_S))
    assert rec["repeats"] == 7 and len(rec["samples_ms"]) == 7
    assert rec["min_ms"] <= rec["p10_ms"] <= rec["median_ms"] <= rec["p90_ms"] <= rec["max_ms"]
    assert rec["min_ms"] <= rec["mean_ms"] <= rec["max_ms"]
    assert rec["min_ms"] >= SLEEP_MS
    assert rec["median_ms"] >= SLEEP_MS
    assert rec["median_ms"] < SLEEP_MS + SCHEDULER_SLACK_MS


def test_percentiles_follow_a_controlled_mix_of_run_times():
    # 8 short runs and 2 long ones: the median is a short run, p90 lies among the long ones.
    short_s, long_s = 0.002, 0.040
    lengths = iter([short_s] * 4 + [long_s] + [short_s] * 4 + [long_s])

    def run():
        time.sleep(next(lengths))

    rec = StageTimer("cpu", warmup=0, repeats=10).time("mix", run)
    assert rec["p90_ms"] >= long_s * 1e3
    assert short_s * 1e3 <= rec["p10_ms"] <= rec["median_ms"] < long_s * 1e3
    assert rec["max_ms"] >= long_s * 1e3
    assert rec["median_ms"] < rec["p90_ms"]


# --- warm-up ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("warmup,repeats", [(0, 3), (3, 5)])
def test_warmup_runs_are_not_counted(warmup, repeats):
    calls = []

    def run():
        calls.append(None)

    rec = StageTimer("cpu", warmup=warmup, repeats=repeats).time("count", run)
    assert len(calls) == warmup + repeats
    assert len(rec["samples_ms"]) == repeats
    assert rec["warmup"] == warmup


def test_slow_warmup_runs_do_not_reach_the_statistics():
    # The first runs sleep long (like a first launch that compiles); they must all fall in the warm-up.
    long_s = 0.060
    calls = []

    def run():
        calls.append(None)
        time.sleep(long_s if len(calls) <= 2 else 0.0)

    rec = StageTimer("cpu", warmup=2, repeats=5).time("compile-then-run", run)
    assert rec["max_ms"] < long_s * 1e3


def test_invalid_arguments_are_refused():
    with pytest.raises(ValueError, match="repeats"):
        StageTimer("cpu", repeats=0)
    with pytest.raises(ValueError, match="warmup"):
        StageTimer("cpu", warmup=-1)
    timer = StageTimer("cpu", warmup=0, repeats=1)
    timer.time("a", lambda: None)
    with pytest.raises(ValueError, match="already timed"):
        timer.time("a", lambda: None)
    with pytest.raises(ValueError, match="bytes_moved"):
        timer.time("b", lambda: None, bytes_moved=-1)


# --- bandwidth --------------------------------------------------------------------------------------


def test_bytes_moved_gives_gb_per_s_from_the_median():
    n_bytes = 4_000_000
    timer = StageTimer("cpu", warmup=0, repeats=5)
    rec = timer.time("sleep", _sleeper(SLEEP_S), bytes_moved=n_bytes, flops=2_000_000)
    assert rec["gb_per_s"] == pytest.approx(n_bytes / (rec["median_ms"] * 1e-3) / 1e9, rel=1e-12)
    assert rec["gflop_per_s"] == pytest.approx(2_000_000 / (rec["median_ms"] * 1e-3) / 1e9, rel=1e-12)
    # The median is at least the sleep, so the rate is at most bytes over the sleep.
    assert rec["gb_per_s"] <= n_bytes / SLEEP_S / 1e9
    plain = timer.time("no-bytes", lambda: None)
    assert plain["gb_per_s"] is None and plain["gflop_per_s"] is None


@pytest.mark.parametrize("device", DEVICES)
def test_times_a_warp_copy_on_each_device(device):
    n = 1 << 16
    src = wp.array(np.arange(n, dtype=np.float32), dtype=wp.float32, device=device)
    dst = wp.full(n, -1.0, dtype=wp.float32, device=device)
    timer = StageTimer(device, warmup=1, repeats=4)
    rec = timer.time("copy", lambda: wp.copy(dst, src), bytes_moved=2 * n * 4)
    assert len(rec["samples_ms"]) == 4
    assert all(t >= 0.0 for t in rec["samples_ms"])
    assert rec["p10_ms"] <= rec["median_ms"] <= rec["p90_ms"]
    np.testing.assert_array_equal(dst.numpy(), src.numpy())
    assert timer.table().splitlines()[0].startswith(device_name(device))


# --- reports ----------------------------------------------------------------------------------------


def _three_stage_timer() -> StageTimer:
    timer = StageTimer("cpu", warmup=0, repeats=3)
    timer.time("alpha", _sleeper(0.001), bytes_moved=1_000_000)
    timer.time("beta stage", _sleeper(0.002))
    timer.time("gamma/sub", _sleeper(0.003), bytes_moved=3_000_000)
    return timer


def test_table_lists_every_stage_with_shares_summing_to_100():
    timer = _three_stage_timer()
    lines = timer.table().splitlines()
    header = lines[1]
    for column in ("stage", "median ms", "p10 ms", "p90 ms", "share %", "GB/s"):
        assert column in header
    rows = {}
    for line in lines:
        for name in ("alpha", "beta stage", "gamma/sub"):
            if line.startswith(name + " "):
                rows[name] = line[len(name) :].split()
    assert set(rows) == {"alpha", "beta stage", "gamma/sub"}
    medians = {r["stage"]: r["median_ms"] for r in timer.results()}
    for name, cells in rows.items():
        assert float(cells[0]) == pytest.approx(medians[name], abs=1e-4)
    assert rows["beta stage"][4] == "-"  # no bytes_moved, no GB/s
    assert float(rows["alpha"][4]) > 0.0
    assert sum(float(cells[3]) for cells in rows.values()) == pytest.approx(100.0, abs=0.2)
    assert lines[-1].startswith("total")
    # Aligned: numbers are right-aligned, so each stage row's median ends where its header does.
    median_end = header.index("median ms") + len("median ms")
    for line in lines[2:]:
        if line.startswith(("alpha", "beta stage", "gamma/sub", "total")):
            assert line[median_end - 1] != " " and line[median_end] == " "


def test_results_are_copies_in_timing_order():
    timer = _three_stage_timer()
    results = timer.results()
    assert [r["stage"] for r in results] == ["alpha", "beta stage", "gamma/sub"]
    results[0]["samples_ms"].clear()
    assert len(timer.results()[0]["samples_ms"]) == 3


def test_to_json_has_the_fields(tmp_path):
    timer = _three_stage_timer()
    setting = {"width": 64, "height": 32, "model": "double_sphere"}
    path = timer.to_json(tmp_path / "sub" / "bench.json", setting=setting)
    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    assert set(doc) >= {"device", "warp", "host", "setting", "stages", "timestamp"}
    assert doc["device"] == "cpu"
    assert doc["warp"] == wp.__version__
    assert doc["host"]["cpu_count"] == os.cpu_count()
    assert doc["host"]["platform"]
    assert doc["setting"] == setting
    assert [s["stage"] for s in doc["stages"]] == ["alpha", "beta stage", "gamma/sub"]
    for stage, rec in zip(doc["stages"], timer.results()):
        for key in ("median_ms", "p10_ms", "p90_ms", "min_ms", "mean_ms", "gb_per_s", "samples_ms"):
            assert stage[key] == rec[key]
    stamp = datetime.datetime.fromisoformat(doc["timestamp"])
    assert stamp.tzinfo is not None
    assert abs((datetime.datetime.now(datetime.timezone.utc) - stamp).total_seconds()) < 600


def test_to_json_adds_extra_results_and_keeps_its_own_keys(tmp_path):
    timer = _three_stage_timer()
    path = timer.to_json(tmp_path / "bench.json", setting={}, extra={"launches": [{"launch": "a", "ms": 1.5}]})
    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    assert doc["launches"] == [{"launch": "a", "ms": 1.5}]
    assert [s["stage"] for s in doc["stages"]] == ["alpha", "beta stage", "gamma/sub"]
    with pytest.raises(ValueError, match="stages"):
        timer.to_json(tmp_path / "other.json", setting={}, extra={"stages": []})
    assert not (tmp_path / "other.json").exists()


def test_device_name_of_cpu():
    assert device_name("cpu") == "cpu"


# --- Rerun ------------------------------------------------------------------------------------------


def test_log_to_rerun_writes_a_recording():
    rr = pytest.importorskip("rerun")
    timer = _three_stage_timer()
    rec = rr.RecordingStream("uw360-test")
    memory = rec.memory_recording()
    timer.log_to_rerun(rec)
    assert len(memory.drain_as_bytes()) > 0


def test_log_to_rerun_logs_each_median_under_timings(tmp_path):
    rr = pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    timer = _three_stage_timer()
    path = tmp_path / "timings.rrd"
    rec = rr.RecordingStream("uw360-test")
    rec.save(path)
    timer.log_to_rerun(rec, sequence=0)
    rec.disconnect()
    assert path.stat().st_size > 0

    logged = {}
    for chunk in RrdReader(path).stream():
        if chunk.entity_path.startswith("/timings/"):
            values = chunk.to_record_batch().column("Scalars:scalars").to_pylist()
            logged[chunk.entity_path] = [v for row in values for v in row]
    expected = {
        "/timings/" + rr.escape_entity_path_part(r["stage"]): [r["median_ms"]] for r in timer.results()
    }
    assert logged == expected


def test_harness_imports_without_rerun():
    # The GPU machines have no Rerun: importing the harness must not need it.
    code = (
        "import sys; sys.modules['rerun'] = None\n"
        "import profiling.harness as h\n"
        "t = h.StageTimer('cpu', warmup=0, repeats=1); t.time('x', lambda: None); print(t.table())\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "x" in done.stdout


@wp.kernel
def _add_one(a: wp.array(dtype=wp.float32)):
    i = wp.tid()
    a[i] = a[i] + 1.0


def test_launch_timings_run_fn_once_per_repeat_and_list_its_launches(device):
    """Every repeat runs fn once; on CUDA each run's list holds its launches in order (two here), on the CPU
    (no activity timing) it is empty."""
    a = wp.zeros(64, dtype=wp.float32, device=device)

    def step():
        wp.launch(_add_one, dim=64, inputs=[a], device=device)
        wp.launch(_add_one, dim=32, inputs=[a], device=device)

    step()  # compiles
    runs = launch_timings(step, 3)
    assert len(runs) == 3
    assert np.array_equal(a.numpy(), np.r_[np.full(32, 8.0), np.full(32, 4.0)])
    expected = 2 if wp.get_device(device).is_cuda else 0
    assert all(len(run) == expected for run in runs)
    assert all("_add_one" in r.name and r.elapsed > 0 for run in runs for r in run)


def test_constants_are_set_and_bad_ones_named():
    """``--set MODULE.NAME=VALUE`` sets an existing module constant to a Python literal and returns what it set;
    a malformed item, a value that is no literal, a module that does not import or a constant it lacks is
    refused with the item named (a typo must not time the default under another name)."""
    import argparse

    from profiling import harness
    from uwkernels import sweep

    ap = argparse.ArgumentParser()
    harness.add_constant_option(ap)
    args = ap.parse_args(["--set", "uwkernels.sweep.GUIDES_IN_MATCHING=0",
                          "--set", "uwkernels.sweep.GUIDES_IN_MATCHING = 1"])
    saved = sweep.GUIDES_IN_MATCHING
    try:
        assert harness.apply_constants(args.set[:1]) == {"uwkernels.sweep.GUIDES_IN_MATCHING": 0}
        assert sweep.GUIDES_IN_MATCHING == 0
        assert harness.apply_constants(args.set[1:]) == {"uwkernels.sweep.GUIDES_IN_MATCHING": 1}
        assert sweep.GUIDES_IN_MATCHING == 1
        for item, message in (("GUIDES_IN_MATCHING=0", "expected MODULE.NAME=VALUE"),
                              ("uwkernels.sweep.GUIDES_IN_MATCHING", "expected MODULE.NAME=VALUE"),
                              ("uwkernels.sweep.GUIDES_IN_MATCHING=on", "no Python literal"),
                              ("uwkernels.nowhere.X=1", "cannot import uwkernels.nowhere"),
                              ("uwkernels.sweep.GUIDES_IN_MATCHIN=0", "has no constant GUIDES_IN_MATCHIN")):
            with pytest.raises(ValueError, match=message):
                harness.apply_constants([item])
        assert sweep.GUIDES_IN_MATCHING == 1
        with pytest.raises(SystemExit):  # a command line's bad item is its usage error
            harness.set_constants(ap, ap.parse_args(["--set", "uwkernels.sweep.NO_SUCH=1"]))
        assert harness.set_constants(ap, args) == {"uwkernels.sweep.GUIDES_IN_MATCHING": 1}
    finally:
        sweep.GUIDES_IN_MATCHING = saved
