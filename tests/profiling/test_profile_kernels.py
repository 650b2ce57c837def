"""profile_kernels' table from timed runs, on records made up here (the timing itself needs CUDA)."""

from types import SimpleNamespace

import numpy as np
import warp as wp

from profiling.profile_kernels import kernel_rows


def _record(name, ms, kind=wp.TIMING_KERNEL):
    return SimpleNamespace(name=name, elapsed=ms, filter=kind)


def test_kernel_rows_sum_each_kernel_and_keep_each_launch(rng):
    """Per kernel: its launches, the median over runs of their sum, and each launch's median in launch order
    (a run that launched a kernel another number of times is left out of that, not of the sums); the
    frame's total and its copies' median; largest first."""
    runs = []
    for _ in range(7):
        down = rng.uniform(0.01, 0.02, 3) + np.array([0.1, 0.03, 0.0])
        runs.append([_record("down", down[0]), _record("match", rng.uniform(0.2, 0.3)), _record("down", down[1]),
                     _record("copy", 0.004, wp.TIMING_MEMCPY), _record("down", down[2])])
    runs.append([_record("down", 0.5), _record("match", 0.25), _record("copy", 0.004, wp.TIMING_MEMCPY)])
    rows, total, copies = kernel_rows(runs)
    assert [r["kernel"] for r in rows] == ["match", "down", "copy"]
    by = {r["kernel"]: r for r in rows}
    assert by["down"]["launches"] == 3 and by["match"]["launches"] == 1
    per_launch = np.array([[r.elapsed for r in run if r.name == "down"] for run in runs[:7]])
    np.testing.assert_allclose(by["down"]["launch_ms"], np.median(per_launch, axis=0))
    sums = [sum(r.elapsed for r in run if r.name == "down") for run in runs]
    np.testing.assert_allclose(by["down"]["median_ms"], np.median(sums))
    np.testing.assert_allclose(total, np.median([sum(r.elapsed for r in run) for run in runs]))
    assert copies == 0.004
