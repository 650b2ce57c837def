"""profiling.kernel_sizes reads a cubin's registers, stack frame and instruction count (NVRTC, no GPU)."""

import struct

import numpy as np
import pytest
import warp as wp

from profiling import kernel_sizes

ARCH = 90


@wp.kernel(enable_backward=False, module="unique", cuda_max_registers=32)
def _capped(a: wp.array(dtype=wp.float32), out: wp.array(dtype=wp.float32)):
    i = wp.tid()
    acc = float(0.0)
    for k in range(12):  # unrolled (under wp.config.max_unroll): many live values, held to the cap
        acc = acc + wp.sin(a[(i + k) % a.shape[0]] * float(k + 1))
    out[i] = acc


@wp.kernel(enable_backward=False, module="unique")
def _copy(a: wp.array(dtype=wp.float32), out: wp.array(dtype=wp.float32)):
    i = wp.tid()
    out[i] = a[i]


def _nvrtc_archs():
    runtime = getattr(getattr(wp, "_src", None), "context", None)
    return set(getattr(getattr(runtime, "runtime", None), "nvrtc_supported_archs", None) or ())


def test_figures_of_compiled_kernels(tmp_path):
    if ARCH not in _nvrtc_archs():
        pytest.skip(f"this Warp build has no NVRTC for sm_{ARCH}")
    a = wp.array(np.arange(64, dtype=np.float32), device="cpu")
    out = wp.zeros(64, dtype=wp.float32, device="cpu")
    for k in (_capped, _copy):
        wp.launch(k, dim=64, inputs=[a, out], device="cpu")  # loads the modules
    figures = {}
    for k in (_capped, _copy):
        wp.compile_aot_module(k.module, arch=ARCH, module_dir=str(tmp_path / k.key))
        for cubin in (tmp_path / k.key).glob("*.cubin"):
            figures.update(kernel_sizes.cubin_kernels(cubin.read_bytes()))
    capped = [f for name, f in figures.items() if name.startswith("_capped")]
    copy = [f for name, f in figures.items() if name.startswith("_copy")]
    assert len(capped) == 1 and len(copy) == 1, figures
    capped, copy = capped[0], copy[0]
    assert 0 < capped["registers"] <= 32
    assert 0 < copy["registers"] <= capped["registers"]
    # 12 unrolled sines and loads against one load and store.
    assert capped["instructions"] > copy["instructions"] + 12 * 10 > 120
    assert copy["frame_bytes"] == 0


def test_not_an_elf_file_is_refused():
    with pytest.raises(ValueError, match="ELF"):
        kernel_sizes.cubin_kernels(b"not a cubin" + bytes(64))
    with pytest.raises(ValueError, match="ELF"):
        kernel_sizes.cubin_kernels(b"\x7fELF" + struct.pack("<BB", 1, 1) + bytes(64))  # 32-bit
