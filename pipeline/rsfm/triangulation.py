"""Triangulation of water-ray pairs: midpoint, angular refinement, cheirality, reprojection and uncertainty.

Ray 2 is moved into frame 1 by (R, t) (X1 = R X2 + t). The midpoint of the common perpendicular is the
closed-form least-squares point; ``method="angular"`` then refines each point by Gauss-Newton on the
tangent-plane angular errors in both views (the optimal estimate for isotropic angular noise, to first
order). A point is valid when both rays are finite and not parallel, it lies in front of both ray origins
(cheirality: positive distance along each water ray), and, if ``max_error`` is given, its angular error in
each view is below it. ``reprojection_errors_px`` checks points against pixels through the full camera
model (``Camera.project``).

Uncertainty: with angular noise sigma_k on the rays, the covariance of the point is
sigma^2 (sum_k P_k / lambda_k^2)^-1 (P_k = I - d_k d_k^T, lambda_k the distance along ray k), the
Gauss-Newton covariance of the angular errors. ``point_sigma`` returns the square root of its largest
eigenvalue (metres): the standard deviation along the worst direction, nearly always the depth.
"""

from __future__ import annotations

import numpy as np

from .plucker import as_rays, tangent_basis, transform_rays

# Rays closer to parallel than this (1 - (d1.d2)^2) give no depth.
PARALLEL_EPS = 1e-12
ANGULAR_ITERATIONS = 3


def _midpoint(o1, d1, o2w, d2w):
    w = o1 - o2w
    b = np.sum(d1 * d2w, axis=1)
    dd = np.sum(d1 * w, axis=1)
    e = np.sum(d2w * w, axis=1)
    den = 1.0 - b * b
    ok = den > PARALLEL_EPS
    den = np.where(ok, den, 1.0)
    lam1 = (b * e - dd) / den
    lam2 = (e - b * dd) / den
    X = 0.5 * ((o1 + lam1[:, None] * d1) + (o2w + lam2[:, None] * d2w))
    return X, lam1, lam2, ok


def angular_errors(X, o1, d1, o2w, d2w):
    """Angles (radians) between each ray and the direction from its origin to X: (N,), (N,)."""
    def ang(o, d):
        u = X - o
        c = np.linalg.norm(np.cross(d, u), axis=1)
        s = np.sum(d * u, axis=1)
        return np.arctan2(c, s)
    return ang(o1, d1), ang(o2w, d2w)


def _refine_angular(X, o1, d1, o2w, d2w, iterations=ANGULAR_ITERATIONS):
    """Gauss-Newton on the tangent-plane errors E_k (X - o_k) / (d_k . (X - o_k)), vectorised over points."""
    bases = [tangent_basis(d1), tangent_basis(d2w)]
    rays = [(o1, d1), (o2w, d2w)]
    for _ in range(iterations):
        JtJ = np.zeros((X.shape[0], 3, 3))
        Jtr = np.zeros((X.shape[0], 3))
        for (o, d), (e1, e2) in zip(rays, bases):
            u = X - o
            z = np.sum(d * u, axis=1)
            z = np.where(np.abs(z) < 1e-12, 1e-12, z)
            for e in (e1, e2):
                r = np.sum(e * u, axis=1) / z
                g = (e - r[:, None] * d) / z[:, None]  # d r / d X
                JtJ += g[:, :, None] * g[:, None, :]
                Jtr += g * r[:, None]
        det = np.linalg.det(JtJ)
        good = np.abs(det) > 1e-300
        step = np.zeros_like(X)
        if np.any(good):
            step[good] = np.linalg.solve(JtJ[good], Jtr[good][:, :, None])[:, :, 0]
        X = X - step
    return X


def triangulate(origins1, dirs1, origins2, dirs2, R, t, method: str = "midpoint", max_error: float | None = None,
                min_parallax: float = 0.0):
    """Points (N,3) in frame 1 and a valid mask (N,) from ray pairs of two views.

    origins*/dirs*: (N,3) float64 water rays, each view in its own camera frame; (R, t): X1 = R X2 + t.
    method: "midpoint" (closed form) or "angular" (midpoint refined on the angular errors).
    max_error: largest angular error (radians) in either view for a valid point; None skips the test.
    min_parallax: smallest angle (radians) between the two rays for a valid point.
    Invalid rows keep their (possibly meaningless) coordinates: use the mask.
    """
    if method not in ("midpoint", "angular"):
        raise ValueError(f"unknown triangulation method {method!r}; known: midpoint, angular")
    o1, d1 = as_rays(origins1, dirs1, "view 1 rays")
    o2, d2 = as_rays(origins2, dirs2, "view 2 rays")
    if o1.shape != o2.shape:
        raise ValueError(f"the two views must have the same number of rays, got {o1.shape[0]} and {o2.shape[0]}")
    o2w, d2w = transform_rays(o2, d2, np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64))
    finite = np.all(np.isfinite(o1), axis=1) & np.all(np.isfinite(d1), axis=1) & np.all(np.isfinite(o2w), axis=1) \
        & np.all(np.isfinite(d2w), axis=1)
    o1f, d1f, o2f, d2f = (np.where(finite[:, None], a, [0.0, 0.0, 1.0]) for a in (o1, d1, o2w, d2w))
    X, lam1, lam2, ok = _midpoint(o1f, d1f, o2f, d2f)
    if method == "angular":
        X = np.where(ok[:, None], _refine_angular(X, o1f, d1f, o2f, d2f), X)
        lam1 = np.sum((X - o1f) * d1f, axis=1)
        lam2 = np.sum((X - o2f) * d2f, axis=1)
    valid = finite & ok & (lam1 > 0.0) & (lam2 > 0.0) & np.all(np.isfinite(X), axis=1)
    if min_parallax > 0.0:
        parallax = np.arccos(np.clip(np.sum(d1f * d2f, axis=1), -1.0, 1.0))
        valid &= parallax >= min_parallax
    if max_error is not None:
        a1, a2 = angular_errors(X, o1f, d1f, o2f, d2f)
        valid &= (a1 <= max_error) & (a2 <= max_error)
    return X, valid


def point_sigma(points, origins1, dirs1, origins2, dirs2, R, t, sigma_rad) -> np.ndarray:
    """(N,) standard deviation (m) of each point along its worst direction for angular noise sigma_rad
    (radians, scalar or (N,)) on both rays: sqrt(lambda_max(sigma^2 (sum_k P_k / lambda_k^2)^-1))."""
    o1, d1 = as_rays(origins1, dirs1)
    o2, d2 = as_rays(origins2, dirs2)
    o2w, d2w = transform_rays(o2, d2, np.asarray(R, float), np.asarray(t, float))
    info = np.zeros((o1.shape[0], 3, 3))
    for o, d in ((o1, d1), (o2w, d2w)):
        lam2 = np.sum((points - o) ** 2, axis=1)
        P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
        info += P / np.maximum(lam2, 1e-300)[:, None, None]
    # The smallest eigenvalue of the information is the largest of the covariance.
    ev = np.linalg.eigvalsh(info)[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        sig = np.asarray(sigma_rad, dtype=np.float64) / np.sqrt(np.maximum(ev, 0.0))
    return np.where(ev > 0.0, sig, np.inf)


def reprojection_errors_px(camera, points_world, pixels, T_world_cam) -> np.ndarray:
    """(N,) pixel distance between ``camera.project`` of world points seen from pose T_world_cam (4x4,
    camera -> world) and the observed pixels (N,2); inf where the point does not project."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    Xc = (np.asarray(points_world, float) - T[:3, 3]) @ T[:3, :3]
    uv, ok = camera.project(Xc)
    err = np.linalg.norm(uv - np.asarray(pixels, float), axis=1)
    return np.where(ok, err, np.inf)
