"""argparse value types shared by every uw360 command (one message per kind of mistake)."""

from __future__ import annotations

import argparse
import math
import re

DEVICE_PATTERN = re.compile(r"^(cpu|cuda(:\d+)?)$")
# uwkernels.coststore.PRECISIONS and DEFAULT_PRECISION, named here so that parsing needs no Warp (a test
# checks that they agree).
COST_PRECISIONS = ("single", "half", "fixed16", "sqrt8", "fixed16x4", "sqrt8x4")
DEFAULT_COST_PRECISION = "fixed16x4"  # where the candidates are a multiple of 4; fixed16 otherwise
CUDA_COST_PRECISION = "sqrt8x4"  # the same on CUDA
COST_PRECISION_DEFAULT_TEXT = ("where the candidates are a multiple of 4, fixed16x4 on the CPU and sqrt8x4 on CUDA; "
                               "fixed16 otherwise")
# uwkernels.sample.IMAGE_PRECISIONS, sample.SAMPLERS and sweep.MATCHING_ORDERS (checked by the same test;
# their defaults depend on the device: pipeline.stitching.stitcher.DEVICE_KERNEL_DEFAULTS).
IMAGE_PRECISIONS = ("single", "half")
SAMPLERS = ("kernel", "texture")
MATCHING_ORDERS = ("candidates", "cells")
SIZE_PATTERN = re.compile(r"^(\d+)[xX](\d+)$")


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text!r}")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be 0 or a positive number, got {text!r}")
    return value


def device(text: str) -> str:
    if not DEVICE_PATTERN.match(text):
        raise argparse.ArgumentTypeError(f"expected cpu, cuda or cuda:N, got {text!r}")
    return text


def size(text: str) -> tuple[int, int]:
    """WIDTHxHEIGHT, at least 8x4."""
    m = SIZE_PATTERN.match(text)
    if not m or int(m.group(1)) < 8 or int(m.group(2)) < 4:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT (at least 8x4), e.g. 512x256, got {text!r}")
    return int(m.group(1)), int(m.group(2))


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends '(default: X)' to an option's help, except where the help names its default itself, the
    default is None (an option filled in later, whose help says how) or the option is a flag (False)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.default is None or action.default is False or "default:" in text:
            return text
        return super()._get_help_string(action)
