"""Cylinder (a tube): axis = the housing frame's x axis, inner radius inner_radius, outer radius + thickness.

An open tube (half_length 0) is infinitely long: a ray parallel to the axis never leaves it. A closed tube
(half_length L > 0) is sealed by flat end-cap plugs of the same thickness fitted inside the tube (inner
faces at x = +-L, outer faces at x = +-(L + thickness), radius inner_radius), with the wall running on
past them. A ray entering a cap leaves through its outer face, or, if it reaches the wall first, through
the tube's outer surface (cap and wall are the same acrylic, so nothing refracts between them). Through
the wall alone, the axial component of the direction is preserved by every refraction, so water rays stay
within asin(n_air/n_water) (48.6 degrees in fresh water) of the plane normal to the axis; the caps are
what lets a tube camera see along the axis.
"""

from typing import Any

import warp as wp

from ..types import H_HALF_LENGTH, H_SIZE, H_THICKNESS
from .snell import hit_cylinder_x_inside

NAME = "cylinder"


@wp.func
def _cap_hit(o: Any, d: Any, x_plane: Any):
    """Forward hit with the cap plane |x| = x_plane on the side d points to."""
    zero = type(x_plane)(0.0)
    nrm = wp.vector(type(x_plane)(1.0), zero, zero)
    if d[0] == zero:
        return o, nrm, type(x_plane)(-1.0)
    side = x_plane
    if d[0] < zero:
        side = -x_plane
    t = (side - o[0]) / d[0]
    return o + t * d, nrm, t


@wp.func
def hit_inner(h: Any, o: Any, d: Any):
    x, nrm, hit = hit_cylinder_x_inside(o, d, h[H_SIZE])
    half = h[H_HALF_LENGTH]
    if half > type(half)(0.0):
        xc, nc, tc = _cap_hit(o, d, half)
        if tc >= type(half)(0.0) and ((not hit) or wp.abs(x[0]) > half):
            return xc, nc, True
        if hit and wp.abs(x[0]) > half:
            return x, nrm, False
    return x, nrm, hit


@wp.func
def hit_outer(h: Any, o: Any, d: Any):
    half = h[H_HALF_LENGTH]
    thick = h[H_THICKNESS]
    inner_r = h[H_SIZE]
    # Generous enough for float32 at tube scales: a wall point taken for a cap point still leaves through
    # the wall below (going outwards from the wall it cannot meet the cap face inside the inner radius).
    eps = type(half)(1.0e-5) * (type(half)(1.0) + half)
    if half > type(half)(0.0) and wp.abs(o[0]) >= half - eps:
        # Entered through an end cap: out through its outer face unless the ray reaches the wall first.
        xc, nc, tc = _cap_hit(o, d, half + thick)
        if tc >= type(half)(0.0) and xc[1] * xc[1] + xc[2] * xc[2] <= inner_r * inner_r:
            return xc, nc, True
    return hit_cylinder_x_inside(o, d, inner_r + thick)
