"""Small generic helpers shared by the device modules."""

from typing import Any

import warp as wp


@wp.func
def is_float64(x: Any):
    """True when x is a float64 (1 + 1e-10 rounds to 1 in float32 only)."""
    return type(x)(1.0) + type(x)(1.0e-10) != type(x)(1.0)


@wp.func
def orthonormal_basis(n: Any):
    """Two unit vectors completing the unit vector n to a right-handed orthonormal frame (Duff et al. 2017)."""
    sign = type(n[0])(1.0)
    if n[2] < type(n[0])(0.0):
        sign = type(n[0])(-1.0)
    a = type(n[0])(-1.0) / (sign + n[2])
    b = n[0] * n[1] * a
    e1 = wp.vector(type(n[0])(1.0) + sign * n[0] * n[0] * a, sign * b, -sign * n[0])
    e2 = wp.vector(b, sign + n[1] * n[1] * a, -n[1])
    return e1, e2


@wp.func
def catmull_rom(p0: wp.vec2, p1: wp.vec2, p2: wp.vec2, p3: wp.vec2, t: float):
    """The uniform Catmull-Rom curve through p1 (t = 0) and p2 (t = 1), p0 and p3 its outer nodes."""
    t2 = t * t
    t3 = t2 * t
    return 0.5 * ((2.0 * p1) + (p2 - p0) * t + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t2
                  + (3.0 * p1 - p0 - 3.0 * p2 + p3) * t3)
