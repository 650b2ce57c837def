"""profiling.ncu_frame's summary of an Nsight Compute details page (the profiling itself needs CUDA and ncu)."""

from profiling import ncu_frame

_DETAILS = """[832] python3.12@127.0.0.1
  rasterise_reference_1223318c_cuda_kernel_forward (4096, 1, 1)x(256, 1, 1), Context 2, Stream 20, Device 0, CC 9.0
    Section: GPU Speed Of Light Throughput
    ----------------------- ----------- ------------
    Metric Name             Metric Unit Metric Value
    ----------------------- ----------- ------------
    Memory Throughput                 %         6.82
    DRAM Throughput                   %         3.00
    Duration                         us       110.94
    Compute (SM) Throughput           %        26.33
    ----------------------- ----------- ------------

    Section: Memory Workload Analysis
    Memory Throughput                          Tbyte/s         0.21

    Section: Launch Statistics
    Grid Size                                                  4,096
    Registers Per Thread             register/thread              56

  downsample_cost_b0a048f4_cuda_kernel_forward (2048, 1, 1)x(256, 1, 1), Context 2, Stream 20, Device 0, CC 9.0
    Section: GPU Speed Of Light Throughput
    Duration                         us       124.96
    Memory Throughput                 %        32.23

    Section: Occupancy
    Achieved Occupancy                        %        34.44
"""


def test_summary_reads_each_launch_in_order():
    rows = ncu_frame.summarise(_DETAILS)
    assert [r["kernel"] for r in rows] == ["rasterise_reference", "downsample_cost"]
    first, second = rows
    assert first["us"] == 110.94 and first["SM %"] == 26.33 and first["regs"] == 56 and first["blocks"] == 4096
    assert first["mem %"] == 6.82  # the Speed of Light percentage, not the bandwidth of the later section
    assert first["occ %"] is None  # the section was not collected for this launch
    assert second["us"] == 124.96 and second["occ %"] == 34.44 and second["regs"] is None
    table = ncu_frame.summary_table(rows).splitlines()
    assert len(table) == 4 and table[2].startswith("| rasterise_reference | 110.94 | 26.33 | 6.82 | 3 |")


def test_summarise_names_a_file_that_is_not_a_report(tmp_path, capsys):
    empty = tmp_path / "empty.txt"
    empty.write_text("no kernels here\n")
    assert ncu_frame.main(["--summarise", str(empty)]) == 2
    assert "empty.txt holds no kernel launch" in capsys.readouterr().err
    assert ncu_frame.main(["--summarise", str(tmp_path / "missing.txt")]) == 2
    assert "cannot read the Nsight Compute details" in capsys.readouterr().err
