"""Dome port: inner surface the sphere of radius inner_radius about the housing origin, outer radius + thickness."""

from typing import Any

import warp as wp

from ..types import H_SIZE, H_THICKNESS
from .snell import hit_sphere_inside

NAME = "dome"


@wp.func
def hit_inner(h: Any, o: Any, d: Any):
    return hit_sphere_inside(o, d, h[H_SIZE])


@wp.func
def hit_outer(h: Any, o: Any, d: Any):
    return hit_sphere_inside(o, d, h[H_SIZE] + h[H_THICKNESS])
