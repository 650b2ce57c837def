"""Pinhole lens with OpenCV radial-tangential distortion; parameters [fx, fy, cx, cy, k1, k2, p1, p2, k3].

x' = x/z, y' = y/z, r2 = x'^2 + y'^2, radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3,
x'' = x' radial + 2 p1 x'y' + p2 (r2 + 2x'^2), y'' = y' radial + p1 (r2 + 2y'^2) + 2 p2 x'y',
u = fx x'' + cx, v = fy y'' + cy (OpenCV's convention, so calibrations from cv2.calibrateCamera load as they are).

Validity: z > 0 and r2 up to the first stationary point of r*(1 + k1 r^2 + k2 r^4 + k3 r^6) (beyond it the
radial distortion folds and the image is not invertible; tangential terms are small and ignored for this
bound). ``pack`` stores that bound on r2 in slot 9. Unprojection undistorts by 2-D Newton.
"""

from typing import Any

import numpy as np
import warp as wp

from ..mathutil import is_float64

NAME = "pinhole"
PARAM_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
NEWTON_ITERATIONS = 20
NO_FOLD_R2 = 1.0e12  # stands for "the radial map never folds" (finite, so float32 kernels can hold it)
TYPICAL = (
    # The Fukushima robot camera class: 1280x960, f about 1057 px (RSfM paper), k1, k2 only.
    dict(params=(1057.0, 1057.0, 639.5, 479.5, -0.05, 0.01, 0.0, 0.0, 0.0), width=1280, height=960),
    # Tangential terms and k3, a wider lens.
    dict(params=(600.0, 610.0, 640.0, 360.0, -0.28, 0.09, 0.0012, -0.0008, -0.012), width=1280, height=720),
    # No distortion at all.
    dict(params=(1297.37, 1297.37, 959.5, 539.5, 0.0, 0.0, 0.0, 0.0, 0.0), width=1920, height=1080),
)


def check_params(params) -> list:
    values = np.asarray(params, dtype=float)
    problems = []
    if not np.all(np.isfinite(values)):
        problems.append("parameters must be finite")
    if not (values[0] > 0 and values[1] > 0):
        problems.append(f"focal lengths must be > 0, got fx={values[0]}, fy={values[1]}")
    return problems


def fold_r2(k1, k2, k3) -> float:
    """First stationary point (in r^2) of r*(1 + k1 r^2 + k2 r^4 + k3 r^6), or NO_FOLD_R2."""
    coeffs = np.array([7 * k3, 5 * k2, 3 * k1, 1.0])
    nz = np.flatnonzero(coeffs)
    roots = np.roots(coeffs[nz[0]:]) if nz[0] < 3 else np.array([])
    s = [r.real for r in roots if abs(r.imag) < 1e-12 and r.real > 0]
    return float(min([NO_FOLD_R2] + s))


def pack(params) -> np.ndarray:
    out = np.zeros(12)
    out[:9] = params
    out[9] = fold_r2(params[4], params[5], params[8])
    return out


@wp.func
def _distort(k: Any, xn: Any, yn: Any):
    r2 = xn * xn + yn * yn
    radial = type(xn)(1.0) + r2 * (k[4] + r2 * (k[5] + r2 * k[8]))
    xy = xn * yn
    xd = xn * radial + type(xn)(2.0) * k[6] * xy + k[7] * (r2 + type(xn)(2.0) * xn * xn)
    yd = yn * radial + k[6] * (r2 + type(xn)(2.0) * yn * yn) + type(xn)(2.0) * k[7] * xy
    return xd, yd


@wp.func
def _distort_jacobian(k: Any, xn: Any, yn: Any):
    """d(x'', y'')/d(x', y') as a 2x2 matrix."""
    r2 = xn * xn + yn * yn
    radial = type(xn)(1.0) + r2 * (k[4] + r2 * (k[5] + r2 * k[8]))
    dradial = k[4] + r2 * (type(xn)(2.0) * k[5] + type(xn)(3.0) * k[8] * r2)  # d(radial)/d(r2)
    p1 = k[6]
    p2 = k[7]
    a = radial + type(xn)(2.0) * xn * xn * dradial + type(xn)(2.0) * p1 * yn + type(xn)(6.0) * p2 * xn
    b = type(xn)(2.0) * xn * yn * dradial + type(xn)(2.0) * p1 * xn + type(xn)(2.0) * p2 * yn
    c = type(xn)(2.0) * xn * yn * dradial + type(xn)(2.0) * p1 * xn + type(xn)(2.0) * p2 * yn
    d = radial + type(xn)(2.0) * yn * yn * dradial + type(xn)(6.0) * p1 * yn + type(xn)(2.0) * p2 * xn
    return wp.matrix(a, b, c, d, shape=(2, 2))


@wp.func
def project(k: Any, p: Any):
    if not (p[2] > type(p[0])(0.0)):
        return wp.vector(type(p[0])(0.0), type(p[0])(0.0)), False
    xn = p[0] / p[2]
    yn = p[1] / p[2]
    if xn * xn + yn * yn > k[9]:
        return wp.vector(type(p[0])(0.0), type(p[0])(0.0)), False
    xd, yd = _distort(k, xn, yn)
    return wp.vector(k[0] * xd + k[2], k[1] * yd + k[3]), True


@wp.func
def unproject(k: Any, uv: Any):
    mx = (uv[0] - k[2]) / k[0]
    my = (uv[1] - k[3]) / k[1]
    if wp.isnan(mx) or wp.isnan(my):
        return wp.vector(type(uv[0])(0.0), type(uv[0])(0.0), type(uv[0])(1.0)), False
    xn = mx
    yn = my
    for _ in range(NEWTON_ITERATIONS):
        xd, yd = _distort(k, xn, yn)
        J = _distort_jacobian(k, xn, yn)
        det = J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]
        if det == type(uv[0])(0.0):
            break
        ex = xd - mx
        ey = yd - my
        xn = xn - (J[1, 1] * ex - J[0, 1] * ey) / det
        yn = yn - (-J[1, 0] * ex + J[0, 0] * ey) / det
    xd, yd = _distort(k, xn, yn)
    # Converged (to a small fraction of a pixel for the precision) and inside the unfolded region.
    err = wp.abs(xd - mx) * k[0] + wp.abs(yd - my) * k[1]
    tol = type(uv[0])(1.0e-2)
    if is_float64(mx):
        tol = type(uv[0])(1.0e-7)
    valid = err < tol and xn * xn + yn * yn <= k[9]
    return wp.normalize(wp.vector(xn, yn, type(uv[0])(1.0))), valid


@wp.func
def project_jacobians(k: Any, p: Any):
    """Pixel, d_uv_d_point (2x3), d_uv_d_params (2x12, PARAM_NAMES order) and validity."""
    Jp = wp.matrix(shape=(2, 3), dtype=type(p[0]))
    Jk = wp.matrix(shape=(2, 12), dtype=type(p[0]))
    if not (p[2] > type(p[0])(0.0)):
        return wp.vector(type(p[0])(0.0), type(p[0])(0.0)), Jp, Jk, False
    iz = type(p[0])(1.0) / p[2]
    xn = p[0] * iz
    yn = p[1] * iz
    r2 = xn * xn + yn * yn
    if r2 > k[9]:
        return wp.vector(type(p[0])(0.0), type(p[0])(0.0)), Jp, Jk, False
    fx = k[0]
    fy = k[1]
    xd, yd = _distort(k, xn, yn)
    D = _distort_jacobian(k, xn, yn)
    # d(x', y')/dP = [[1/z, 0, -x'/z], [0, 1/z, -y'/z]].
    for i in range(2):
        f = fx
        if i == 1:
            f = fy
        Jp[i, 0] = f * D[i, 0] * iz
        Jp[i, 1] = f * D[i, 1] * iz
        Jp[i, 2] = -f * (D[i, 0] * xn + D[i, 1] * yn) * iz
    r4 = r2 * r2
    Jk[0, 0] = xd
    Jk[1, 1] = yd
    Jk[0, 2] = type(p[0])(1.0)
    Jk[1, 3] = type(p[0])(1.0)
    Jk[0, 4] = fx * xn * r2
    Jk[1, 4] = fy * yn * r2
    Jk[0, 5] = fx * xn * r4
    Jk[1, 5] = fy * yn * r4
    Jk[0, 6] = fx * type(p[0])(2.0) * xn * yn
    Jk[1, 6] = fy * (r2 + type(p[0])(2.0) * yn * yn)
    Jk[0, 7] = fx * (r2 + type(p[0])(2.0) * xn * xn)
    Jk[1, 7] = fy * type(p[0])(2.0) * xn * yn
    Jk[0, 8] = fx * xn * r4 * r2
    Jk[1, 8] = fy * yn * r4 * r2
    return wp.vector(fx * xd + k[2], fy * yd + k[3]), Jp, Jk, True
