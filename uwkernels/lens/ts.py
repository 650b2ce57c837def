"""Triple Sphere lens model (TSCM; Xie, Wang, Liu, "OmniVidar", CVPR 2023); [fx, fy, cx, cy, xi, lambda, alpha].

Projection (REFERENCE.md section 1): d0 = |P|, d1 = |(x, y, xi*d0 + z)|, d2 = |(x, y, xi*d0 + lambda*d1 + z)|,
phi = z + xi*d0 + lambda*d1 + g*d2 with g = alpha/(1-alpha); u = fx*x/phi + cx, v = fy*y/phi + cy.
Reading: unit sphere -> shift by xi -> renormalise -> shift by lambda -> renormalise -> pinhole at distance g.

Unprojection: the exact cascade of REFERENCE.md (the UWA360CAM paper's eqs. 9-14 are garbled): one
unified-model inverse with g followed by two un-shifts (lambda, then xi). A unit vector m on a sphere
shifted by c maps back to t*m - c*e_z with t = c*m_z + sqrt(c^2*m_z^2 - c^2 + 1).

Validity: the unified model on sphere 3 is valid for cos(theta3) > -w, w = min(g, 1/g) (the fold for
g > 1, the pole of the projection for g <= 1). Each shift with |c| < 1 maps angles monotonically, so the
bound carries back to the first sphere exactly by applying the two un-shifts to the boundary point; the
result is stored by ``pack`` as the bound on z/|P|. Unprojection is valid where 1 + (1 - g^2)*r2 >= 0.
"""

from typing import Any

import numpy as np
import warp as wp

NAME = "ts"
PARAM_NAMES = ("fx", "fy", "cx", "cy", "xi", "lambda", "alpha")
TYPICAL = (
    # A real 4-camera TSCM calibration (REFERENCE.md section 1), 1280x1080 images.
    dict(params=(431.296, 430.775, 646.530, 521.205, -0.27126, -0.08786, 0.56023), width=1280, height=1080),
    # The uwa360 preset's 220-degree lens on a 2028x1520 sensor.
    dict(params=(700.0, 700.0, 1013.5, 759.5, -0.27, -0.088, 0.56), width=2028, height=1520),
    # alpha below 0.5 (g < 1) exercises the other branch of the validity bound.
    dict(params=(300.0, 310.0, 320.0, 240.0, 0.1, 0.2, 0.4), width=640, height=480),
)


def check_params(params) -> list:
    fx, fy, cx, cy, xi, lam, alpha = (float(p) for p in params)
    problems = []
    if not all(np.isfinite([fx, fy, cx, cy, xi, lam, alpha])):
        problems.append("parameters must be finite")
    if not (fx > 0 and fy > 0):
        problems.append(f"focal lengths must be > 0, got fx={fx}, fy={fy}")
    if not -1.0 < xi < 1.0:
        problems.append(f"xi must be in (-1, 1), got {xi}")
    if not -1.0 < lam < 1.0:
        problems.append(f"lambda must be in (-1, 1), got {lam}")
    if not 0.0 <= alpha < 1.0:
        problems.append(f"alpha must be in [0, 1), got {alpha}")
    return problems


def _unshift_cos(c, shift):
    """z of the un-shifted unit vector whose shifted image has z = c (REFERENCE.md un-shift rule)."""
    t = shift * c + np.sqrt(shift * shift * c * c - shift * shift + 1.0)
    return t * c - shift


def fold_cos(xi, lam, alpha) -> float:
    """cos of the largest valid angle off the optical axis on the first sphere."""
    g = alpha / (1.0 - alpha)
    w = min(g, 1.0 / g) if g > 0 else 0.0
    return float(_unshift_cos(_unshift_cos(-w, lam), xi))


def pack(params) -> np.ndarray:
    out = np.zeros(12)
    out[:7] = params
    out[7] = fold_cos(params[4], params[5], params[6])
    return out


@wp.func
def project(k: Any, p: Any):
    x = p[0]
    y = p[1]
    z = p[2]
    xi = k[4]
    lam = k[5]
    g = k[6] / (type(p[0])(1.0) - k[6])
    d0 = wp.length(p)
    k1 = xi * d0 + z
    d1 = wp.sqrt(x * x + y * y + k1 * k1)
    k2 = k1 + lam * d1
    d2 = wp.sqrt(x * x + y * y + k2 * k2)
    phi = k2 + g * d2
    valid = (z > k[7] * d0) and (phi > type(p[0])(0.0))
    if not valid:
        return wp.vector(type(p[0])(0.0), type(p[0])(0.0)), False
    return wp.vector(k[0] * x / phi + k[2], k[1] * y / phi + k[3]), True


@wp.func
def unproject(k: Any, uv: Any):
    xi = k[4]
    lam = k[5]
    g = k[6] / (type(uv[0])(1.0) - k[6])
    mx = (uv[0] - k[2]) / k[0]
    my = (uv[1] - k[3]) / k[1]
    r2 = mx * mx + my * my
    rad = type(uv[0])(1.0) + (type(uv[0])(1.0) - g * g) * r2
    if rad < type(uv[0])(0.0) or wp.isnan(r2):
        return wp.vector(type(uv[0])(0.0), type(uv[0])(0.0), type(uv[0])(1.0)), False
    # Unified-model inverse: the point on sphere 3 is (gamma*mx, gamma*my, gamma - g).
    gamma = (g + wp.sqrt(rad)) / (type(uv[0])(1.0) + r2)
    z3 = gamma - g
    # Un-shift by lambda: sphere 3 -> sphere 2.
    eta = lam * z3 + wp.sqrt(lam * lam * (z3 * z3 - type(uv[0])(1.0)) + type(uv[0])(1.0))
    mz = eta * z3
    # Un-shift by xi: sphere 2 -> sphere 1 (z of the sphere-2 point is mz - lambda).
    z2 = mz - lam
    mu = xi * z2 + wp.sqrt(xi * xi * (z2 * z2 - type(uv[0])(1.0)) + type(uv[0])(1.0))
    ray = wp.vector(mu * eta * gamma * mx, mu * eta * gamma * my, mu * z2 - xi)
    return wp.normalize(ray), True


@wp.func
def project_jacobians(k: Any, p: Any):
    """Pixel, d_uv_d_point (2x3), d_uv_d_params (2x12, PARAM_NAMES order) and validity."""
    x = p[0]
    y = p[1]
    z = p[2]
    fx = k[0]
    fy = k[1]
    xi = k[4]
    lam = k[5]
    alpha = k[6]
    g = alpha / (type(p[0])(1.0) - alpha)
    d0 = wp.length(p)
    k1 = xi * d0 + z
    d1 = wp.sqrt(x * x + y * y + k1 * k1)
    k2 = k1 + lam * d1
    d2 = wp.sqrt(x * x + y * y + k2 * k2)
    phi = k2 + g * d2
    Jp = wp.matrix(shape=(2, 3), dtype=type(p[0]))
    Jk = wp.matrix(shape=(2, 12), dtype=type(p[0]))
    valid = (z > k[7] * d0) and (phi > type(p[0])(0.0))
    if not valid:
        return wp.vector(type(p[0])(0.0), type(p[0])(0.0)), Jp, Jk, False
    xy0 = wp.vector(x, y, type(p[0])(0.0))
    dk1 = xi * p / d0 + wp.vector(type(p[0])(0.0), type(p[0])(0.0), type(p[0])(1.0))
    dd1 = (xy0 + k1 * dk1) / d1
    dk2 = dk1 + lam * dd1
    dd2 = (xy0 + k2 * dk2) / d2
    dphi = dk2 + g * dd2
    phi2 = phi * phi
    for j in range(3):
        Jp[0, j] = -fx * x * dphi[j] / phi2
        Jp[1, j] = -fy * y * dphi[j] / phi2
    Jp[0, 0] = Jp[0, 0] + fx / phi
    Jp[1, 1] = Jp[1, 1] + fy / phi
    # Parameters: d(k1)/d(xi) = d0, d(d1)/d(xi) = k1*d0/d1, d(k2)/d(xi) = d0 + lambda*d(d1)/d(xi).
    dk2_dxi = d0 + lam * k1 * d0 / d1
    dphi_dxi = dk2_dxi + g * k2 * dk2_dxi / d2
    dphi_dlam = d1 + g * k2 * d1 / d2
    one_m = type(p[0])(1.0) - alpha
    dphi_dalpha = d2 / (one_m * one_m)
    Jk[0, 0] = x / phi
    Jk[1, 1] = y / phi
    Jk[0, 2] = type(p[0])(1.0)
    Jk[1, 3] = type(p[0])(1.0)
    Jk[0, 4] = -fx * x * dphi_dxi / phi2
    Jk[1, 4] = -fy * y * dphi_dxi / phi2
    Jk[0, 5] = -fx * x * dphi_dlam / phi2
    Jk[1, 5] = -fy * y * dphi_dlam / phi2
    Jk[0, 6] = -fx * x * dphi_dalpha / phi2
    Jk[1, 6] = -fy * y * dphi_dalpha / phi2
    return wp.vector(fx * x / phi + k[2], fy * y / phi + k[3]), Jp, Jk, True
