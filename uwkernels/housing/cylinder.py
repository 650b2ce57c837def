"""Cylinder (a tube): axis = the housing frame's x axis, inner radius inner_radius, outer radius + thickness.

The tube is treated as infinitely long: a ray parallel to the axis never leaves it and is invalid.
"""

from typing import Any

import warp as wp

from ..types import H_SIZE, H_THICKNESS
from .snell import hit_cylinder_x_inside

NAME = "cylinder"


@wp.func
def hit_inner(h: Any, o: Any, d: Any):
    return hit_cylinder_x_inside(o, d, h[H_SIZE])


@wp.func
def hit_outer(h: Any, o: Any, d: Any):
    return hit_cylinder_x_inside(o, d, h[H_SIZE] + h[H_THICKNESS])
