"""Kannala-Brandt lens model with four coefficients (KB4, the model of OpenCV's cv2.fisheye).

Parameters [fx, fy, cx, cy, k1, k2, k3, k4]. theta = atan2(|xy|, z) (so rays beyond 90 degrees, z < 0, are
representable, unlike cv2.fisheye), theta_d = theta*(1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
(u, v) = (fx*theta_d*x/|xy| + cx, fy*theta_d*y/|xy| + cy).

Validity: theta up to the first stationary point of theta_d(theta) (where the image folds) or pi, found by
``pack`` on the host (slots 8 and 9 hold theta_max and theta_d(theta_max)). Unprojection solves
theta_d(theta) = r_d by safeguarded Newton on [0, theta_max].
"""

from typing import Any

import numpy as np
import warp as wp

NAME = "kb4"
PARAM_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")
NEWTON_ITERATIONS = 30
TYPICAL = (
    # A GoPro-like fisheye (about 0.61 px RMS class, REFERENCE.md section 5 data set), 2000x1500.
    dict(params=(860.0, 860.0, 999.5, 749.5, 0.02, -0.01, 0.003, -0.0005), width=2000, height=1500),
    # A 220-degree lens: theta_d stays monotone beyond 110 degrees.
    dict(params=(480.0, 480.0, 1013.5, 759.5, 0.01, -0.002, 0.0, 0.0), width=2028, height=1520),
    # Strong coefficients that fold before pi (tests the validity bound).
    dict(params=(400.0, 410.0, 640.0, 480.0, -0.05, 0.0, 0.0, 0.0), width=1280, height=960),
)


def check_params(params) -> list:
    values = np.asarray(params, dtype=float)
    problems = []
    if not np.all(np.isfinite(values)):
        problems.append("parameters must be finite")
    if not (values[0] > 0 and values[1] > 0):
        problems.append(f"focal lengths must be > 0, got fx={values[0]}, fy={values[1]}")
    return problems


def theta_max(k1, k2, k3, k4) -> float:
    """First stationary point of theta_d(theta) in (0, pi], or pi."""
    # d(theta_d)/d(theta) = 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3 + 9 k4 s^4 with s = theta^2.
    coeffs = np.array([9 * k4, 7 * k3, 5 * k2, 3 * k1, 1.0])
    nz = np.flatnonzero(coeffs)
    roots = np.roots(coeffs[nz[0]:]) if nz[0] < 4 else np.array([])
    s = [r.real for r in roots if abs(r.imag) < 1e-12 and r.real > 0]
    return float(min([np.pi] + [np.sqrt(v) for v in s]))


def theta_d(theta, k1, k2, k3, k4):
    t2 = theta * theta
    return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def pack(params) -> np.ndarray:
    out = np.zeros(12)
    out[:8] = params
    tmax = theta_max(*params[4:8])
    out[8] = tmax
    out[9] = theta_d(tmax, *params[4:8])
    return out


@wp.func
def _theta_d(k: Any, theta: Any):
    t2 = theta * theta
    return theta * (type(theta)(1.0) + t2 * (k[4] + t2 * (k[5] + t2 * (k[6] + t2 * k[7]))))


@wp.func
def _dtheta_d(k: Any, theta: Any):
    t2 = theta * theta
    return type(theta)(1.0) + t2 * (type(theta)(3.0) * k[4] + t2 * (type(theta)(5.0) * k[5] + t2 * (type(theta)(7.0) * k[6] + t2 * type(theta)(9.0) * k[7])))


@wp.func
def project(k: Any, p: Any):
    r = wp.sqrt(p[0] * p[0] + p[1] * p[1])
    theta = wp.atan2(r, p[2])
    valid = theta <= k[8] and (r > type(p[0])(0.0) or p[2] > type(p[0])(0.0))
    if not valid:
        return wp.vector(type(p[0])(0.0), type(p[0])(0.0)), False
    s = type(p[0])(0.0)
    if r > type(p[0])(0.0):
        s = _theta_d(k, theta) / r
    else:
        s = type(p[0])(1.0) / p[2]
    return wp.vector(k[0] * s * p[0] + k[2], k[1] * s * p[1] + k[3]), True


@wp.func
def unproject(k: Any, uv: Any):
    mx = (uv[0] - k[2]) / k[0]
    my = (uv[1] - k[3]) / k[1]
    rd = wp.sqrt(mx * mx + my * my)
    if wp.isnan(rd) or rd > k[9]:
        return wp.vector(type(uv[0])(0.0), type(uv[0])(0.0), type(uv[0])(1.0)), False
    if rd == type(uv[0])(0.0):
        return wp.vector(type(uv[0])(0.0), type(uv[0])(0.0), type(uv[0])(1.0)), True
    # theta_d is increasing on [0, theta_max]: Newton kept inside a shrinking bracket.
    lo = type(uv[0])(0.0)
    hi = k[8]
    theta = wp.min(rd, hi)
    for _ in range(NEWTON_ITERATIONS):
        f = _theta_d(k, theta) - rd
        if f == type(rd)(0.0):
            break
        if f > type(rd)(0.0):
            hi = theta
        else:
            lo = theta
        nxt = theta - f / _dtheta_d(k, theta)
        if nxt < lo or nxt > hi:
            nxt = type(rd)(0.5) * (lo + hi)
        if nxt == theta:
            break
        theta = nxt
    st = wp.sin(theta)
    return wp.vector(st * mx / rd, st * my / rd, wp.cos(theta)), True


@wp.func
def project_jacobians(k: Any, p: Any):
    """Pixel, d_uv_d_point (2x3), d_uv_d_params (2x12, PARAM_NAMES order) and validity."""
    x = p[0]
    y = p[1]
    z = p[2]
    fx = k[0]
    fy = k[1]
    r2 = x * x + y * y
    r = wp.sqrt(r2)
    theta = wp.atan2(r, z)
    Jp = wp.matrix(shape=(2, 3), dtype=type(p[0]))
    Jk = wp.matrix(shape=(2, 12), dtype=type(p[0]))
    valid = theta <= k[8] and (r > type(p[0])(0.0) or z > type(p[0])(0.0))
    if not valid:
        return wp.vector(type(p[0])(0.0), type(p[0])(0.0)), Jp, Jk, False
    rho2 = r2 + z * z
    dtd = _dtheta_d(k, theta)
    # u = fx*s*x with s = theta_d/r; ds/dr = (theta_d'*z/rho2 - s)/r, ds/dz = -theta_d'/rho2.
    s = type(p[0])(0.0)
    ds_dx = type(p[0])(0.0)
    ds_dy = type(p[0])(0.0)
    t = theta
    if r > type(p[0])(0.0):
        s = _theta_d(k, theta) / r
        ds_dr = (dtd * z / rho2 - s) / r
        ds_dx = ds_dr * x / r
        ds_dy = ds_dr * y / r
        t = theta / r
    else:
        s = type(p[0])(1.0) / z
        t = type(p[0])(1.0) / z
    ds_dz = -dtd / rho2
    Jp[0, 0] = fx * (s + x * ds_dx)
    Jp[0, 1] = fx * x * ds_dy
    Jp[0, 2] = fx * x * ds_dz
    Jp[1, 0] = fy * y * ds_dx
    Jp[1, 1] = fy * (s + y * ds_dy)
    Jp[1, 2] = fy * y * ds_dz
    Jk[0, 0] = s * x
    Jk[1, 1] = s * y
    Jk[0, 2] = type(p[0])(1.0)
    Jk[1, 3] = type(p[0])(1.0)
    # d(theta_d)/d(k_i) = theta^(2i+1); t = theta/r carries the 1/r of s.
    t2 = theta * theta
    tp = t * t2
    for i in range(4):
        Jk[0, 4 + i] = fx * tp * x
        Jk[1, 4 + i] = fy * tp * y
        tp = tp * t2
    return wp.vector(fx * s * x + k[2], fy * s * y + k[3]), Jp, Jk, True
