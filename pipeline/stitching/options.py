"""The stitching options of ``uw360 run`` and ``uw360 stitch``: one definition and one help text for each,
and the StitchConfig they give. Parsing needs no Warp."""

from __future__ import annotations

import os
from pathlib import Path

from ..argtypes import (COST_PRECISION_DEFAULT_TEXT, COST_PRECISIONS, IMAGE_PRECISIONS, MATCHING_ORDERS, SAMPLERS,
                        positive_float, positive_int, size)

# What the options fall back to; the sizes (matching grid, candidates, panorama, colour nodes) come from the
# command, which may choose them by device (pipeline.live.CUDA_STITCH and CPU_STITCH).
DEFAULT_MIN_DIST_M = 0.55
DEFAULT_MAX_DIST_M = 100.0
DEFAULT_REFERENCES = (0, 1)
DEFAULT_INPAINT_BLEND_RATIO = 2.0  # StitchConfig's (a test checks that they agree)
# The published sizes (StitchConfig's defaults): `uw360 stitch` on any device, `uw360 run` on CUDA.
PUBLISHED_SIZES = dict(matching_size=1024, candidates=32, pano=(2048, 1024))


def default_plan_cache() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "uw360" / "plans"


def _default_text(defaults: dict, key: str, show=str) -> str:
    """'(default: X)', or '(default: X on CUDA, Y on the CPU)' where the command chooses by device."""
    return "(default: " + ", ".join(f"{show(d[key])} {label}".rstrip() for label, d in defaults.items()) + ")"


def add_stitch_options(group, defaults: dict) -> None:
    """Add the stitching options to ``group`` (a parser or an argument group). ``defaults`` maps a label to
    the sizes a command uses, e.g. ``{"on CUDA": CUDA_STITCH, "on the CPU": CPU_STITCH}`` or ``{"": sizes}``,
    for the help text; every option's value stays None when not given, and ``stitch_config`` fills it in."""
    group.add_argument("--matching-size", type=positive_int, default=None, metavar="N",
                       help="reference grid N x N " + _default_text(defaults, "matching_size"))
    group.add_argument("--candidates", type=positive_int, default=None, metavar="N",
                       help="distance candidates, uniform in inverse distance " + _default_text(defaults, "candidates"))
    group.add_argument("--pano-size", type=size, default=None, metavar="WxH",
                       help="panorama size " + _default_text(defaults, "pano", lambda p: f"{p[0]}x{p[1]}"))
    group.add_argument("--min-dist", type=positive_float, default=None, metavar="M",
                       help=f"nearest candidate in metres (default: {DEFAULT_MIN_DIST_M:g})")
    group.add_argument("--max-dist", type=positive_float, default=None, metavar="M",
                       help=f"farthest candidate in metres (default: {DEFAULT_MAX_DIST_M:g})")
    group.add_argument("--cost-precision", choices=COST_PRECISIONS, default=None,
                       help="storage of the cost volume and its pyramid: float32, float16, 16-bit fixed point, the "
                            "volume in an 8-bit square-root code and the pyramid in fixed point, or either packed "
                            f"four candidates to a word (default: {COST_PRECISION_DEFAULT_TEXT})")
    group.add_argument("--inpaint-blend-ratio", type=float, default=None, metavar="R",
                       help=f"a hole whose parallax march finds distances on both sides, the farther less than R "
                            "times the nearer, takes their interpolation; else the farther (1: the farther "
                            f"everywhere; default: {DEFAULT_INPAINT_BLEND_RATIO:g})")
    group.add_argument("--references", type=int, nargs="+", default=None, metavar="I",
                       help="reference camera indices (default: 0 1, the uwa360 rig's two top cameras)")
    group.add_argument("--plan-cache", default=None, metavar="DIR",
                       help="folder of cached stitching plans, one per rig, masks and setting (default: "
                            "~/.cache/uw360/plans, or $XDG_CACHE_HOME/uw360/plans); the plan takes seconds on a GPU, "
                            "minutes on a CPU at full size")
    group.add_argument("--no-plan-cache", action="store_true", help="always compute the plan, cache nothing")
    add_sweep_nodes_option(group)


def add_sweep_nodes_option(group) -> None:
    """--sweep-nodes (None when not given: StitchConfig's default, the device's choice)."""
    group.add_argument("--sweep-nodes", type=int, default=None, metavar="K",
                       help="the matching's pixels: 0, the sweep grid (a pixel per candidate), or a sweep table of K "
                            "nodes per cell between which they are interpolated, about K / candidates of the grid's "
                            "bytes, but slower and less accurate than the grid on an H200 "
                            "(StitchConfig.sweep_nodes, part of the plan; default: the device's choice, the grid)")


# StitchConfig's fields that change only how the per-frame kernels run, not what they compute beyond
# rounding; None leaves each to the device (StitchConfig.for_device). The benchmarks take them as options;
# ``uw360 run`` and ``uw360 stitch`` keep the device's choices.
KERNEL_FIELDS = ("image_precision", "sampler", "matching_order")


def add_kernel_options(group) -> None:
    """--image-precision, --sampler and --matching-order (each None when not given: the device's choice,
    ``StitchConfig.for_device``), and --sweep-nodes."""
    group.add_argument("--image-precision", choices=IMAGE_PRECISIONS, default=None,
                       help="storage of the prepared images: float32 RGB, or float16 RGBA in one 8-byte load "
                            "(StitchConfig.image_precision; default: the device's choice)")
    group.add_argument("--sampler", choices=SAMPLERS, default=None,
                       help="how the per-frame kernels sample the camera images: bilinear in the kernel, or the "
                            "texture units' filter (needs half images; StitchConfig.sampler; default: the device's "
                            "choice)")
    group.add_argument("--matching-order", choices=MATCHING_ORDERS, default=None,
                       help="thread layout of the matching kernel: one thread per candidate and cell, or per cell "
                            "for all candidates (StitchConfig.matching_order; default: the device's choice)")


    add_sweep_nodes_option(group)


# What the benchmarks may set besides the kernel fields: the plan's matching pixels.
TUNING_FIELDS = KERNEL_FIELDS + ("sweep_nodes",)


def kernel_overrides(args) -> dict:
    """The kernel fields (and sweep_nodes) given in ``args``, for ``dataclasses.replace(config, **overrides)``."""
    return {f: getattr(args, f) for f in TUNING_FIELDS if getattr(args, f, None) is not None}


def stitch_config(base: dict, args=None):
    """The StitchConfig of the sizes ``base`` (a command's defaults: matching_size, candidates, pano and
    optionally blend_nodes) and the options given in ``args`` (None: none)."""
    from .stitcher import StitchConfig

    def get(name, default):
        value = getattr(args, name, None) if args is not None else None
        return default if value is None else value

    pano = get("pano_size", base["pano"])
    return StitchConfig(
        references=tuple(get("references", DEFAULT_REFERENCES)), candidates=get("candidates", base["candidates"]),
        min_dist=get("min_dist", DEFAULT_MIN_DIST_M), max_dist=get("max_dist", DEFAULT_MAX_DIST_M),
        matching_size=get("matching_size", base["matching_size"]), pano_width=pano[0], pano_height=pano[1],
        blend_nodes=base.get("blend_nodes", StitchConfig.blend_nodes),
        cost_precision=get("cost_precision", None), sweep_nodes=get("sweep_nodes", None),
        inpaint_blend_ratio=get("inpaint_blend_ratio", DEFAULT_INPAINT_BLEND_RATIO))


def plan_cache(args) -> Path | None:
    """The plan cache folder of the options (None: --no-plan-cache)."""
    if getattr(args, "no_plan_cache", False):
        return None
    folder = getattr(args, "plan_cache", None)
    return default_plan_cache() if folder is None else Path(folder).expanduser()
