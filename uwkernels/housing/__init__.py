"""Refractive housings: a stage after the lens that turns the air ray of a pixel into its water ray.

The table SHAPES maps a shape name to a module with ``hit_inner(h, o, d)`` and ``hit_outer(h, o, d)``
(point, surface normal, hit) in the housing frame. ``make_to_water`` and ``make_from_water`` compose them
with Snell's law into the two device functions every camera kernel uses:

    to_water(h, d_cam)   unit air direction from the camera centre (camera frame)
                         -> (water-ray origin, unit water direction, valid), camera frame
    from_water(h, X_cam) water point (camera frame) -> (unit air direction, valid): the iterative inverse

"none" is the identity (a camera in air, or a lens calibrated through its housing).

How to add a shape: write ``uwkernels/housing/<name>.py`` with NAME, hit_inner and hit_outer, add it to
SHAPES and to ``pipeline.rig.HOUSING_SHAPES``, and add its trace to tests/reference/housing_ref.py.
"""

from typing import Any

import numpy as np
import warp as wp

from ..mathutil import is_float64, orthonormal_basis
from ..types import H_HALF_LENGTH, H_N_AIR, H_N_HOUSING, H_N_WATER, H_R, H_SIZE, H_T, H_THICKNESS, HOUSING_SLOTS
from . import cylinder, dome, flat
from .snell import refract

SHAPES = {m.NAME: m for m in (flat, dome, cylinder)}
NONE = "none"
NEWTON_ITERATIONS = 40


def pack(R_housing_cam, t_housing_cam, n_air, n_housing, n_water, size, thickness, half_length=0.0) -> np.ndarray:
    """The 20-slot float64 housing vector (layout in uwkernels.types); half_length only for closed tubes."""
    h = np.zeros(HOUSING_SLOTS)
    h[H_R:H_R + 9] = np.asarray(R_housing_cam, dtype=np.float64).reshape(9)
    h[H_T:H_T + 3] = np.asarray(t_housing_cam, dtype=np.float64).reshape(3)
    h[H_N_AIR], h[H_N_HOUSING], h[H_N_WATER] = n_air, n_housing, n_water
    h[H_SIZE], h[H_THICKNESS], h[H_HALF_LENGTH] = size, thickness, half_length
    return h


@wp.func
def _rotation(h: Any):
    return wp.matrix(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8], shape=(3, 3))


def make_to_water(shape: str):
    """Device function tracing an air ray from the camera centre through the housing ``shape``."""
    if shape == NONE:

        @wp.func
        def to_water_none(h: Any, d: Any):
            return wp.vector(type(d[0])(0.0), type(d[0])(0.0), type(d[0])(0.0)), d, True

        return to_water_none

    surfaces = SHAPES[shape]

    @wp.func
    def to_water(h: Any, d: Any):
        R = _rotation(h)
        o_h = wp.vector(h[H_T], h[H_T + 1], h[H_T + 2])
        d_h = R * d
        x1, n1, hit1 = surfaces.hit_inner(h, o_h, d_h)
        if not hit1:
            return o_h, d, False
        d1, ok1 = refract(d_h, n1, h[H_N_AIR] / h[H_N_HOUSING])
        x2 = x1
        n2 = n1
        hit2 = True
        if h[H_THICKNESS] > type(d[0])(0.0):
            x2, n2, hit2 = surfaces.hit_outer(h, x1, d1)
        d2, ok2 = refract(d1, n2, h[H_N_HOUSING] / h[H_N_WATER])
        Rt = wp.transpose(R)
        return Rt * (x2 - o_h), Rt * d2, ok1 and hit2 and ok2

    return to_water


def make_from_water(shape: str, to_water):
    """Device function finding the air direction whose water ray passes through a water point.

    Newton on two tangent-plane coordinates of the air direction, started from a thin-wall guess (the
    line camera -> X bent back into air where it leaves the outer surface). The residual is the angular
    miss of the water ray (two components), its Jacobian a forward difference; steps that leave the
    traced domain or do not reduce the miss are halved. Close to grazing incidence on the port the problem
    is ill conditioned and the solve may not converge: it is then flagged, never returned silently.
    valid is False when the trace is invalid, the iteration does not converge, or the point is behind
    the water ray.
    """
    if shape == NONE:

        @wp.func
        def from_water_none(h: Any, X: Any):
            n = wp.length(X)
            return X / wp.max(n, type(X[0])(1.0e-30)), n > type(X[0])(0.0)

        return from_water_none

    surfaces = SHAPES[shape]

    @wp.func
    def _residual(h: Any, X: Any, d: Any, f1: Any, f2: Any):
        o, w, ok = to_water(h, d)
        u = wp.normalize(X - o)
        r = u - w
        return wp.vector(wp.dot(r, f1), wp.dot(r, f2)), ok

    @wp.func
    def _initial_direction(h: Any, X: Any):
        # Thin-wall guess: where the straight line camera -> X leaves the outer surface, bend the
        # direction towards X back into air with the water/air index ratio (a slab's net refraction).
        R = _rotation(h)
        o_h = wp.vector(h[H_T], h[H_T + 1], h[H_T + 2])
        x_h = R * X + o_h
        line = wp.normalize(x_h - o_h)
        p_out, n_out, hit = surfaces.hit_outer(h, o_h, line)
        if hit:
            u = x_h - p_out
            if wp.dot(u, line) > type(X[0])(0.0):
                d_h, ok = refract(wp.normalize(u), n_out, h[H_N_WATER] / h[H_N_AIR])
                if ok:
                    return wp.transpose(R) * d_h
        return wp.normalize(X)

    @wp.func
    def _accepted(h: Any, X: Any, d: Any):
        # The solved air direction d is returned valid only if its water ray passes through X (within the
        # angular tolerance of the precision) and X lies ahead on it.
        tol_accept = type(X[0])(3.0e-5)
        if is_float64(X[0]):
            tol_accept = type(X[0])(1.0e-12)
        o, w, ok = to_water(h, d)
        ahead = wp.dot(X - o, w)
        err = wp.length(wp.normalize(X - o) - w)
        return ok and ahead > type(X[0])(0.0) and err < tol_accept

    @wp.func
    def from_water(h: Any, X: Any):
        step_fd = type(X[0])(1.0e-3)
        tol_step = type(X[0])(1.0e-6)
        if is_float64(X[0]):
            step_fd = type(X[0])(1.0e-7)
            tol_step = type(X[0])(1.0e-14)
        zero = type(X[0])(0.0)
        if not (wp.length(X) > zero):
            return wp.vector(zero, zero, type(X[0])(1.0)), False
        d = _initial_direction(h, X)
        for _ in range(NEWTON_ITERATIONS):
            o, w, ok = to_water(h, d)
            if not ok:
                break
            f1, f2 = orthonormal_basis(w)
            e1, e2 = orthonormal_basis(d)
            u = wp.normalize(X - o)
            r = wp.vector(wp.dot(u - w, f1), wp.dot(u - w, f2))
            ha = step_fd
            ra, oka = _residual(h, X, wp.normalize(d + ha * e1), f1, f2)
            if not oka:
                ha = -step_fd
                ra, oka = _residual(h, X, wp.normalize(d + ha * e1), f1, f2)
            hb = step_fd
            rb, okb = _residual(h, X, wp.normalize(d + hb * e2), f1, f2)
            if not okb:
                hb = -step_fd
                rb, okb = _residual(h, X, wp.normalize(d + hb * e2), f1, f2)
            if not (oka and okb):
                break
            J = wp.matrix((ra[0] - r[0]) / ha, (rb[0] - r[0]) / hb, (ra[1] - r[1]) / ha, (rb[1] - r[1]) / hb, shape=(2, 2))
            det = J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]
            if det == zero:
                break
            sa = -(J[1, 1] * r[0] - J[0, 1] * r[1]) / det
            sb = -(-J[1, 0] * r[0] + J[0, 0] * r[1]) / det
            # Halve the step while it leaves the traced domain (no hit, total internal reflection) or does
            # not reduce the angular miss: near grazing incidence full Newton steps overshoot and cycle.
            err0 = wp.length(u - w)
            nxt = wp.normalize(d + sa * e1 + sb * e2)
            for _ in range(30):
                o2, w2, ok2 = to_water(h, nxt)
                if ok2:
                    if wp.length(wp.normalize(X - o2) - w2) < err0 or wp.sqrt(sa * sa + sb * sb) < tol_step:
                        break
                sa = sa * type(X[0])(0.5)
                sb = sb * type(X[0])(0.5)
                nxt = wp.normalize(d + sa * e1 + sb * e2)
            d = nxt
            if wp.sqrt(sa * sa + sb * sb) < tol_step:
                break
        return d, _accepted(h, X, d)

    if shape != flat.NAME:
        return from_water

    @wp.func
    def _slab_tan(k: Any, u: Any):
        # tan of the angle in a layer whose sine is k times the air ray's, u = tan of the air angle:
        # k u / sqrt(1 + (1 - k^2) u^2), and its derivative in u.
        q = type(u)(1.0) + (type(u)(1.0) - k * k) * u * u
        s = wp.sqrt(q)
        return k * u / s, k / (q * s)

    @wp.func
    def from_water_flat(h: Any, X: Any):
        """Flat port: the ray stays in the plane of the port normal and X, so the air direction is one
        unknown, u = tan of its angle to the normal, with a lateral reach a u + T tan_g(u) + b tan_w(u)
        that is increasing and concave in u: Newton from the straight line's u (a lower bound) climbs to
        the root without overshooting, and stays well conditioned up to grazing incidence, where the
        generic two-dimensional solve above does not converge. Ports whose outer media are less dense
        than air (no such housing is built today) keep the generic solve."""
        zero = type(X[0])(0.0)
        one = type(X[0])(1.0)
        kg = h[H_N_AIR] / h[H_N_HOUSING]
        kw = h[H_N_AIR] / h[H_N_WATER]
        if kg > one or kw > one:
            return from_water(h, X)
        tol = type(X[0])(1.0e-7)
        if is_float64(X[0]):
            tol = type(X[0])(1.0e-15)
        R = _rotation(h)
        o_h = wp.vector(h[H_T], h[H_T + 1], h[H_T + 2])
        rel = R * X  # x_h - o_h
        a = h[H_SIZE] - o_h[2]  # camera to the inner surface along the normal
        t = h[H_THICKNESS]
        b = rel[2] - a - t  # outer surface to X
        if not (a > zero and b > zero and wp.length(X) > zero):
            return wp.vector(zero, zero, one), False
        rho = wp.sqrt(rel[0] * rel[0] + rel[1] * rel[1])
        u = rho / rel[2]
        for _ in range(NEWTON_ITERATIONS):
            tg, dtg = _slab_tan(kg, u)
            tw, dtw = _slab_tan(kw, u)
            du = -(a * u + t * tg + b * tw - rho) / (a + t * dtg + b * dtw)
            u = u + du
            if wp.abs(du) <= tol * u:
                break
        d_h = wp.vector(zero, zero, one)
        if rho > zero:
            d_h = wp.normalize(wp.vector(u * rel[0] / rho, u * rel[1] / rho, one))
        d = wp.transpose(R) * d_h
        return d, _accepted(h, X, d)

    return from_water_flat


TO_WATER = {name: make_to_water(name) for name in (NONE, *SHAPES)}
FROM_WATER = {name: make_from_water(name, TO_WATER[name]) for name in (NONE, *SHAPES)}

__all__ = ["SHAPES", "NONE", "TO_WATER", "FROM_WATER", "pack", "refract"]
