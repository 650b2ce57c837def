"""Registers, stack frame and static instruction count of the frame's CUDA kernels, without a GPU.

Warp's CUDA codegen and NVRTC run without a driver: this exercises the stitcher's CUDA configuration (float16
images, the texture sampler, one thread per cell, CUDA's default cost storage) and the pyramid's fused small
levels at tiny sizes on the CPU, so that their modules load and their generic overloads are instantiated,
compiles every loaded module for one architecture, and reads each kernel's figures from the cubin:
- registers per thread (EIATTR_REGCOUNT), which set the occupancy: on sm_90, 65536 registers an SM, so
  64 or fewer allow 32 warps, 72 allow 28 (Nsight Compute's theoretical occupancy, in steps of the
  allocation granularity);
- stack frame bytes (EIATTR_FRAME_SIZE): local memory a thread uses, spilled registers among it;
- static instructions: the kernel's SASS text size over 16 bytes an instruction (sm_70 and later).
Static counts say nothing of how often a loop runs; they compare two versions of one kernel (an unrolled
body, address arithmetic, a decode), and the registers are those the card will allocate. Times come from
the GPU (``bench_stitch``, ``profile_kernels``).
Run: python -m profiling.kernel_sizes [--arch 90] [--sweep-nodes K] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import tempfile
from pathlib import Path

_REGCOUNT = 0x2F  # EIATTR_REGCOUNT: symbol index, registers
_FRAME_SIZE = 0x11  # EIATTR_FRAME_SIZE: symbol index, bytes
_INSTRUCTION_BYTES = 16
_KERNEL_SUFFIX = "_cuda_kernel_forward"


def _sections(data: bytes):
    """(name, type, offset, size, info) of every section of a 64-bit little-endian ELF file."""
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        raise ValueError("not a 64-bit little-endian ELF file")
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    raw = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]
    names_off = raw[shstrndx][4]

    def name(at: int) -> str:
        end = data.index(b"\0", names_off + at)
        return data[names_off + at:end].decode()

    return [(name(s[0]), s[1], s[4], s[5], s[7]) for s in raw]


def cubin_kernels(data: bytes) -> dict:
    """{kernel name: {"registers", "frame_bytes", "instructions"}} of a cubin's kernels (Warp's hash and
    suffix stripped from the names)."""
    sections = _sections(data)
    by_symbol = {}  # symbol index -> kernel name, from each .text.<kernel> section's info field
    for name, _type, _off, size, info in sections:
        if name.startswith(".text."):
            kernel = name[len(".text."):]
            by_symbol[info] = kernel
    out = {k: {"registers": None, "frame_bytes": 0, "instructions": 0} for k in by_symbol.values()}
    for name, _type, off, size, info in sections:
        if name.startswith(".text."):
            out[name[len(".text."):]]["instructions"] = size // _INSTRUCTION_BYTES
        if name != ".nv.info":
            continue
        at = off
        while at + 4 <= off + size:
            fmt, attr, length = struct.unpack_from("<BBH", data, at)
            if fmt != 0x04:  # EIFMT_SVAL carries a length and a value; the other formats are one 4-byte word
                at += 4
                continue
            if attr in (_REGCOUNT, _FRAME_SIZE) and length == 8:
                sym, value = struct.unpack_from("<II", data, at + 4)
                if sym in by_symbol:
                    out[by_symbol[sym]]["registers" if attr == _REGCOUNT else "frame_bytes"] = value
            at += 4 + length
    return {_short(k): v for k, v in out.items()}


def _short(kernel: str) -> str:
    """downsample_cost_2f2decc1_cuda_kernel_forward -> downsample_cost_2f2decc1 (the hash tells overloads
    apart)."""
    return kernel[:-len(_KERNEL_SUFFIX)] if kernel.endswith(_KERNEL_SUFFIX) else kernel


def exercise(sweep_nodes: int = 0) -> None:
    """Load, on the CPU at tiny sizes, the modules and overloads of the CUDA frame (and, with ``sweep_nodes``,
    of its matching from a sweep table of that many nodes)."""
    import warp as wp

    from pipeline.stitching import stitcher
    from profiling import bench_stitch
    from uwkernels import aggregate, coststore

    cuda_frame = dict(repeats=1, warmup=1, image_precision="half", sampler="texture", matching_order="cells",
                      cost_precision=coststore.CUDA_PRECISION)
    bench_stitch.run("cpu", "tiny", **cuda_frame)
    saved = stitcher.INPAINT_WITH_BLEND
    try:  # and the other of the inpainting's two layouts (in the blend's pass, or a pass of its own)
        stitcher.INPAINT_WITH_BLEND = 0 if saved else 1
        bench_stitch.run("cpu", "tiny", **cuda_frame)
    finally:
        stitcher.INPAINT_WITH_BLEND = saved
    if sweep_nodes:
        bench_stitch.run("cpu", "tiny", sweep_nodes=sweep_nodes, **cuda_frame)
    dtype = coststore.dtype_of(coststore.level_precision(coststore.CUDA_PRECISION))
    volume = coststore.dtype_of(coststore.CUDA_PRECISION)
    pyr = aggregate.Pyramid(8, 12, 12, "cpu", dtype=dtype, slice_cells=1 << 30, small_threads=1)
    cost = coststore.empty(8, 12, 12, volume, "cpu")
    cost.zero_()
    pyr.run(cost, wp.zeros((12, 12), dtype=wp.vec3, device="cpu"))


def compile_loaded(arch: int, folder: Path) -> dict:
    """{module name: {kernel: figures}} of every loaded module compiled for sm_<arch> into ``folder``."""
    import warp as wp
    from warp._src import context

    out = {}
    for module in list(context.user_modules.values()):
        if not getattr(module, "execs", None):
            continue
        mdir = folder / module.name
        mdir.mkdir(parents=True, exist_ok=True)
        wp.compile_aot_module(module, arch=arch, module_dir=str(mdir))
        kernels = {}
        for cubin in sorted(mdir.glob("*.cubin")):
            kernels.update(cubin_kernels(cubin.read_bytes()))
        if kernels:
            out[module.name] = kernels
    return out


def table(result: dict) -> str:
    rows = ["| module | kernel | registers | frame bytes | static instructions |", "| --- | --- | --- | --- | --- |"]
    for module in sorted(result):
        for kernel, f in sorted(result[module].items()):
            rows.append(f"| {module} | {kernel} | {f['registers']} | {f['frame_bytes']} | {f['instructions']} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", type=int, default=90, help="CUDA architecture (default 90: H100 and H200)")
    ap.add_argument("--sweep-nodes", type=int, default=0, metavar="K",
                    help="also the matching kernel that reads a sweep table of K nodes (default 0: none)")
    ap.add_argument("--json", type=Path, help="write the figures here as well")
    args = ap.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    wp.init()
    runtime = getattr(getattr(wp, "_src", None), "context", None)
    archs = set(getattr(getattr(runtime, "runtime", None), "nvrtc_supported_archs", None) or ())
    if args.arch not in archs:
        print(f"this Warp build has no NVRTC for sm_{args.arch} (supported: {sorted(archs) or 'none'})",
              file=sys.stderr)
        return 2
    exercise(args.sweep_nodes)
    with tempfile.TemporaryDirectory() as folder:
        result = compile_loaded(args.arch, Path(folder))
    print(table(result))
    if args.json:
        args.json.write_text(json.dumps({"arch": args.arch, "modules": result}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
