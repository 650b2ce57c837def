"""Vector Snell's law and the surface intersections housings are built from (RSfM paper, section 2.1)."""

from typing import Any

import warp as wp


@wp.func
def refract(r: Any, normal: Any, e: Any):
    """Refract the unit direction r at a surface with unit normal (either orientation), e = n1/n2.

    r' = e*r - (e*c - sqrt(1 - e^2*(1 - c^2)))*N with N oriented along the propagation (c = N.r >= 0).
    Returns (r', valid); valid is False on total internal reflection.
    """
    c = wp.dot(normal, r)
    n = normal
    if c < type(e)(0.0):
        n = -normal
        c = -c
    # (1 - e^2) + e^2 c^2 rather than 1 - e^2 (1 - c^2): exact for e = 1, and c^2 is not lost in
    # float32 near grazing incidence.
    rad = (type(e)(1.0) - e * e) + e * e * c * c
    if rad < type(e)(0.0):
        return r, False
    return wp.normalize(e * r - (e * c - wp.sqrt(rad)) * n), True


@wp.func
def hit_plane_z(o: Any, d: Any, z0: Any):
    """Forward hit of the ray o + t*d (t >= 0) with the plane z = z0; returns (point, normal, hit)."""
    nrm = wp.vector(type(z0)(0.0), type(z0)(0.0), type(z0)(1.0))
    if d[2] == type(z0)(0.0):
        return o, nrm, False
    t = (z0 - o[2]) / d[2]
    return o + t * d, nrm, t >= type(z0)(0.0)


@wp.func
def hit_sphere_inside(o: Any, d: Any, radius: Any):
    """Exit point of the ray o + t*d (unit d, o inside the sphere |X| = radius about the origin)."""
    b = wp.dot(o, d)
    c = wp.dot(o, o) - radius * radius
    disc = b * b - c
    if disc < type(radius)(0.0):
        return o, d, False
    t = -b + wp.sqrt(disc)
    x = o + t * d
    return x, x / radius, t >= type(radius)(0.0)


@wp.func
def hit_cylinder_x_inside(o: Any, d: Any, radius: Any):
    """Exit point of the ray o + t*d from inside the infinite cylinder y^2 + z^2 = radius^2 (axis x)."""
    a = d[1] * d[1] + d[2] * d[2]
    if a == type(radius)(0.0):
        return o, d, False
    b = o[1] * d[1] + o[2] * d[2]
    c = o[1] * o[1] + o[2] * o[2] - radius * radius
    disc = b * b - a * c
    if disc < type(radius)(0.0):
        return o, d, False
    t = (-b + wp.sqrt(disc)) / a
    x = o + t * d
    return x, wp.vector(type(radius)(0.0), x[1] / radius, x[2] / radius), t >= type(radius)(0.0)
