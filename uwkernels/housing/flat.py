"""Flat port: inner surface the plane z = distance of the housing frame, outer z = distance + thickness."""

from typing import Any

import warp as wp

from ..types import H_SIZE, H_THICKNESS
from .snell import hit_plane_z

NAME = "flat"


@wp.func
def hit_inner(h: Any, o: Any, d: Any):
    return hit_plane_z(o, d, h[H_SIZE])


@wp.func
def hit_outer(h: Any, o: Any, d: Any):
    return hit_plane_z(o, d, h[H_SIZE] + h[H_THICKNESS])
