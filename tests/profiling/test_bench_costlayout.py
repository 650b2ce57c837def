"""profiling.bench_costlayout: the first downsampling gives the same volume and guide on fixed16x4 as on
fixed16 to the bit, and the read kernel the same sums, on fresh random volumes (odd grid sizes included, so
the clamped last row and column are exercised)."""

import pytest

from profiling import bench_costlayout


@pytest.mark.parametrize("m, n, refs", [(17, 8, 2), (24, 12, 1)])
def test_packed_downsample_equals_the_slice_major_kernel(m, n, refs):
    result = bench_costlayout.run("cpu", m, n, refs, repeats=1)
    assert result["checks"]["downsample_equal"]
    assert result["checks"]["read_max_relative_difference"] < 1e-6
    assert result["launches"] == []  # timed on CUDA only


def test_candidates_not_a_multiple_of_the_pack_are_refused():
    with pytest.raises(ValueError, match="multiple of 4"):
        bench_costlayout.run("cpu", 8, 6, 1, repeats=1)
