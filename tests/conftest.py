"""Shared test set-up: Warp on every available device, strict launch checks, the kernel cache kept warm, the
parallel workers."""

import os
import zlib

import numpy as np
import pytest
import warp as wp

wp.config.log_level = 30  # warnings and errors only
wp.config.launch_array_access_mode = wp.config.LaunchArrayAccessMode.CHECKED
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
SHARED_DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")


# Parallel workers (pytest-xdist, `-n auto` in pyproject.toml): one per core the process may use, at most
# four. Warp's CPU backend runs a kernel on one thread, so the files spread over the cores; beyond four, the
# workers mostly compile the same kernel modules each for itself. PYTEST_XDIST_AUTO_NUM_WORKERS sets another
# number; `-n 0` runs the tests in this process (e.g. under --pdb).
MAX_WORKERS = 4


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config):
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return None  # xdist's own reading of it
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(MAX_WORKERS, cores))


def pytest_collection_modifyitems(config, items):
    # Tests parametrised on a CUDA device carry the "cuda" marker, so `pytest -m cuda` selects them.
    for item in items:
        callspec = getattr(item, "callspec", None)
        if callspec and str(callspec.params.get("device", "")).startswith("cuda"):
            item.add_marker(pytest.mark.cuda)


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


@pytest.fixture
def rng(request):
    """A generator seeded from the test's name: fresh inputs per test, reproducible per test."""
    seed = zlib.crc32(request.node.nodeid.encode())
    return np.random.default_rng(seed)
