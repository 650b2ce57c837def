"""Double Sphere lens model (Usenko, Demmel, Cremers, 3DV 2018); parameters [fx, fy, cx, cy, xi, alpha].

Projection (REFERENCE.md section 1): d1 = |P|, k = xi*d1 + z, d2 = |(x, y, k)|, n = alpha*d2 + (1-alpha)*k,
u = fx*x/n + cx, v = fy*y/n + cy.

Validity: the exact fold of the radial map, z/d1 > w1^2*xi - w1*sqrt(w1^2*xi^2 - xi^2 + 1) - xi with
w1 = alpha/(1-alpha) for alpha <= 0.5 else (1-alpha)/alpha. The paper's bound z > -w2*d1 is slightly
conservative (125.6 deg against 126.6 deg for xi=-0.18, alpha=0.59); uw360 uses the exact one so that the
whole image the lens really sees is usable. Unprojection is closed form, valid for all r2 when alpha <= 0.5
and for r2 < 1/(2*alpha - 1) otherwise.
"""

from typing import Any

import numpy as np
import warp as wp

NAME = "ds"
PARAM_NAMES = ("fx", "fy", "cx", "cy", "xi", "alpha")
# Published parameter sets (REFERENCE.md section 1), with image sizes.
TYPICAL = (
    dict(params=(402.5, 400.0, 505.0, 509.0, -0.075347, 0.743925), width=1024, height=1024),
    dict(params=(313.0, 313.0, 640.0, 512.0, -0.18, 0.59), width=1280, height=1024),
    dict(params=(878.0, 878.0, 999.5, 749.5, 0.0, 0.57), width=2000, height=1500),
)


def check_params(params) -> list:
    fx, fy, cx, cy, xi, alpha = (float(p) for p in params)
    problems = []
    if not all(np.isfinite([fx, fy, cx, cy, xi, alpha])):
        problems.append("parameters must be finite")
    if not (fx > 0 and fy > 0):
        problems.append(f"focal lengths must be > 0, got fx={fx}, fy={fy}")
    if not -1.0 < xi < 1.0:
        problems.append(f"xi must be in (-1, 1), got {xi}")
    if not 0.0 <= alpha < 1.0:
        problems.append(f"alpha must be in [0, 1), got {alpha}")
    return problems


def pack(params) -> np.ndarray:
    """Parameters in the kernels' 12-slot layout; slot 6 holds the exact fold bound on z/|P|."""
    out = np.zeros(12)
    out[:6] = params
    out[6] = fold_cos(params[4], params[5])
    return out


def fold_cos(xi, alpha) -> float:
    """cos of the largest valid angle off the optical axis (exact fold of the radial map)."""
    w1 = alpha / (1.0 - alpha) if alpha <= 0.5 else (1.0 - alpha) / alpha
    return float(w1 * w1 * xi - w1 * np.sqrt(w1 * w1 * xi * xi - xi * xi + 1.0) - xi)


@wp.func
def project(k: Any, p: Any):
    x = p[0]
    y = p[1]
    z = p[2]
    xi = k[4]
    alpha = k[5]
    d1 = wp.length(p)
    kk = xi * d1 + z
    d2 = wp.sqrt(x * x + y * y + kk * kk)
    n = alpha * d2 + (type(p[0])(1.0) - alpha) * kk
    valid = (z > k[6] * d1) and (n > type(p[0])(0.0))
    if not valid:
        return wp.vector(type(p[0])(0.0), type(p[0])(0.0)), False
    return wp.vector(k[0] * x / n + k[2], k[1] * y / n + k[3]), True


@wp.func
def unproject(k: Any, uv: Any):
    xi = k[4]
    alpha = k[5]
    mx = (uv[0] - k[2]) / k[0]
    my = (uv[1] - k[3]) / k[1]
    r2 = mx * mx + my * my
    rad = type(uv[0])(1.0) - (type(uv[0])(2.0) * alpha - type(uv[0])(1.0)) * r2
    if rad < type(uv[0])(0.0) or wp.isnan(r2):
        return wp.vector(type(uv[0])(0.0), type(uv[0])(0.0), type(uv[0])(1.0)), False
    mz = (type(uv[0])(1.0) - alpha * alpha * r2) / (alpha * wp.sqrt(rad) + type(uv[0])(1.0) - alpha)
    rad2 = mz * mz + (type(uv[0])(1.0) - xi * xi) * r2
    s = (mz * xi + wp.sqrt(rad2)) / (mz * mz + r2)
    ray = wp.vector(s * mx, s * my, s * mz - xi)
    return wp.normalize(ray), True


@wp.func
def project_jacobians(k: Any, p: Any):
    """Pixel, d_uv_d_point (2x3) and d_uv_d_params (2x12, columns in PARAM_NAMES order) and validity."""
    x = p[0]
    y = p[1]
    z = p[2]
    fx = k[0]
    fy = k[1]
    xi = k[4]
    alpha = k[5]
    d1 = wp.length(p)
    kk = xi * d1 + z
    d2 = wp.sqrt(x * x + y * y + kk * kk)
    n = alpha * d2 + (type(p[0])(1.0) - alpha) * kk
    Jp = wp.matrix(shape=(2, 3), dtype=type(p[0]))
    Jk = wp.matrix(shape=(2, 12), dtype=type(p[0]))
    valid = (z > k[6] * d1) and (n > type(p[0])(0.0))
    if not valid:
        return wp.vector(type(p[0])(0.0), type(p[0])(0.0)), Jp, Jk, False
    # n as a function of the point: dk/dP = xi*P/d1 + e_z, dd2/dP = ((x, y, 0) + k*dk/dP)/d2.
    dk = wp.vector(xi * x / d1, xi * y / d1, xi * z / d1 + type(p[0])(1.0))
    dd2 = (wp.vector(x, y, type(p[0])(0.0)) + kk * dk) / d2
    dn = alpha * dd2 + (type(p[0])(1.0) - alpha) * dk
    n2 = n * n
    for j in range(3):
        Jp[0, j] = -fx * x * dn[j] / n2
        Jp[1, j] = -fy * y * dn[j] / n2
    Jp[0, 0] = Jp[0, 0] + fx / n
    Jp[1, 1] = Jp[1, 1] + fy / n
    dn_dxi = d1 * (alpha * kk / d2 + type(p[0])(1.0) - alpha)
    dn_dalpha = d2 - kk
    Jk[0, 0] = x / n
    Jk[1, 1] = y / n
    Jk[0, 2] = type(p[0])(1.0)
    Jk[1, 3] = type(p[0])(1.0)
    Jk[0, 4] = -fx * x * dn_dxi / n2
    Jk[1, 4] = -fy * y * dn_dxi / n2
    Jk[0, 5] = -fx * x * dn_dalpha / n2
    Jk[1, 5] = -fy * y * dn_dalpha / n2
    return wp.vector(fx * x / n + k[2], fy * y / n + k[3]), Jp, Jk, True
