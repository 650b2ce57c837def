"""Generalized absolute pose: a housed camera's pose from water rays to known points.

A ray (o, d) in the camera frame sees the world point X when the point, moved into the camera frame by
(R_cw, t_cw), lies on the ray: [d]x (R_cw X + t_cw) + m = 0 with m = o x d (the ray's Plücker moment).

Method (the choice and why):

- Hypotheses: RANSAC over minimal samples of 3, solved by OpenCV's central P3P on the water-ray directions
  (the sample rotated so that its rays look along +z), scored by the generalized angular error with a loose
  threshold (``central_factor`` times the final one) that absorbs the centimetre offsets of the ray
  origins. The generalized linear solve below is non-minimal (6 points) and fails on planar scenes, so it
  is not used for hypotheses.
- Linear generalized solve (``linear_absolute``): the constraint is linear in (R, t, w) with w = 1; with
  |R|_F^2 = 3 imposed instead of |v| = 1 (eliminating t and w through the Schur complement) it is exact on
  noise-free data for central and non-central rays alike, and non-degenerate for non-coplanar points.
  It seeds the final refinement next to the RANSAC pose, and the better of the two is kept.
- Refinement: SciPy least squares on the tangent-plane angular errors of all inliers, robust first,
  then inliers re-chosen with the final threshold and cheirality, then plain least squares.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.optimize import least_squares

from .errors import DegenerateConfigurationError, InsufficientMatchesError
from .gec import project_to_rotation
from .plucker import as_rays, finite_rows, rotation_to_z, tangent_basis
from .refine import cross, rodrigues, skew
from .robust import CONFIDENCE, DEFAULT_THRESHOLD_RAD, MAX_ITERATIONS, MIN_ITERATIONS, _needed_iterations

MIN_POINTS = 6
CENTRAL_FACTOR = 6.0  # absolute pose hypotheses ignore the whole origin offset, not only its spread
MIN_SAMPLE_COS = 0.2
REFINE_ROUNDS = 4


@dataclasses.dataclass
class AbsolutePose:
    """The camera's pose in the world: X_world = R @ X_cam + t. inliers: (N,) bool over the input rows.
    rms_rad: RMS angular error of the inliers; iterations: RANSAC samples drawn."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    rms_rad: float
    iterations: int

    @property
    def T_world_cam(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T


def angular_residuals(o, d, e1, e2, X, R_cw, t_cw) -> np.ndarray:
    """(N,2) tangent-plane components of the unit direction from each ray origin to its point (camera
    frame): the sine of the angular error, split along e1, e2 (tangent basis of d)."""
    u = X @ R_cw.T + t_cw - o
    nu = np.sqrt(np.sum(u * u, axis=1))
    nu = np.maximum(nu, 1e-300)
    return np.stack([np.sum(e1 * u, axis=1) / nu, np.sum(e2 * u, axis=1) / nu], axis=1)


def angular_errors(o, d, X, R_cw, t_cw) -> tuple[np.ndarray, np.ndarray]:
    """(N,) angle (radians) between each ray and the direction to its point, and (N,) in front (bool)."""
    u = X @ R_cw.T + t_cw - o
    c = np.linalg.norm(cross(d, u), axis=1)
    s = np.sum(d * u, axis=1)
    return np.arctan2(c, s), s > 0.0


def linear_absolute(origins, dirs, points):
    """(R_cw, t_cw) with X_cam = R_cw X_world + t_cw from >= 6 correspondences (see module docstring)."""
    o, d = as_rays(origins, dirs)
    X = np.asarray(points, dtype=np.float64)
    n = o.shape[0]
    if n < MIN_POINTS:
        raise InsufficientMatchesError(f"the linear generalized absolute pose needs {MIN_POINTS} points, got {n}")
    # Centre and scale the points: R is unchanged, t absorbs the shift.
    c = X.mean(axis=0)
    sc = float(np.sqrt(np.mean(np.sum((X - c) ** 2, axis=1)))) or 1.0
    Xn = (X - c) / sc
    m = cross(o, d) / sc
    A = np.zeros((3 * n, 13))
    for i in range(3):  # row i of [d]x
        Di = np.stack([np.zeros(n), -d[:, 2], d[:, 1]], axis=1) if i == 0 else (
            np.stack([d[:, 2], np.zeros(n), -d[:, 0]], axis=1) if i == 1 else
            np.stack([-d[:, 1], d[:, 0], np.zeros(n)], axis=1))
        rows = slice(i, 3 * n, 3)
        A[rows, :9] = (Di[:, :, None] * Xn[:, None, :]).reshape(n, 9)
        A[rows, 9:12] = Di
        A[rows, 12] = m[:, i]
    M = A.T @ A
    Mrr, Mrs, Mss = M[:9, :9], M[:9, 9:], M[9:, 9:]
    Mr = Mrr - Mrs @ np.linalg.pinv(Mss) @ Mrs.T
    _, vecs = np.linalg.eigh(Mr)
    Rv = vecs[:, 0].reshape(3, 3)
    if np.linalg.det(Rv) < 0:
        Rv = -Rv
    R = project_to_rotation(Rv)
    # t from [d]x t = -([d]x R Xn + m) in the scaled frame, then undo the scaling and the shift.
    rhs = -(cross(d, Xn @ R.T) + m)
    Dx = np.stack([skew(v) for v in d])
    tn = np.linalg.lstsq(Dx.reshape(3 * n, 3), rhs.reshape(3 * n), rcond=None)[0]
    t = sc * tn - R @ c
    return R, t


def _p3p(o, d, X):
    """Central P3P hypotheses (list of (R_cw, t_cw)) from 3 rays and points."""
    import cv2

    Q = rotation_to_z(d.mean(axis=0))
    b = d @ Q.T
    if b[:, 2].min() < MIN_SAMPLE_COS:
        return []
    x = np.ascontiguousarray(b[:, :2] / b[:, 2:]).reshape(3, 1, 2)
    try:
        n, rvecs, tvecs = cv2.solveP3P(np.ascontiguousarray(X).reshape(3, 1, 3), x, np.eye(3), None,
                                       flags=cv2.SOLVEPNP_P3P)
    except cv2.error:
        return []
    out = []
    for rv, tv in zip(rvecs or (), tvecs or ()):
        Rq = cv2.Rodrigues(np.asarray(rv, dtype=np.float64))[0]
        out.append((Q.T @ Rq, Q.T @ np.asarray(tv, dtype=np.float64).reshape(3)))
    return out


def _refine(o, d, X, R, t, loss="linear", f_scale=1e-3):
    e1, e2 = tangent_basis(d)

    def fun(x):
        Rx = rodrigues(x[:3]) @ R
        return angular_residuals(o, d, e1, e2, X, Rx, t + x[3:]).ravel()

    res = least_squares(fun, np.zeros(6), method="trf", loss=loss, f_scale=f_scale, xtol=1e-15, ftol=1e-15,
                        gtol=1e-15, max_nfev=200)
    Rn = rodrigues(res.x[:3]) @ R
    tn = t + res.x[3:]
    return Rn, tn, float(np.sqrt(np.mean(res.fun ** 2) * 2.0))


def absolute_pose(origins, dirs, points, threshold: float = DEFAULT_THRESHOLD_RAD, *, rng=None,
                  central_factor: float = CENTRAL_FACTOR, min_points: int = MIN_POINTS,
                  max_iterations: int = MAX_ITERATIONS) -> AbsolutePose:
    """Pose of a housed camera from water rays (N,3 origins and directions, camera frame) that see known
    points (N,3, world frame). threshold: inlier bound on the angular error (radians).

    Returns an AbsolutePose with X_world = R @ X_cam + t. Raises InsufficientMatchesError when fewer than
    ``min_points`` valid correspondences or inliers remain, DegenerateConfigurationError when no sample
    gives a pose.
    """
    rng = np.random.default_rng(0 if rng is None else rng)
    o, d = as_rays(origins, dirs, "rays")
    X = np.asarray(points, dtype=np.float64)
    if X.shape != o.shape:
        raise ValueError(f"points must have shape {o.shape}, got {X.shape}")
    N = o.shape[0]
    ok = finite_rows(o, d, X)
    idx_all = np.flatnonzero(ok)
    o, d, X = o[ok], d[ok], X[ok]
    n = o.shape[0]
    if n < min_points:
        raise InsufficientMatchesError(
            f"too few ray-to-point correspondences for an absolute pose: {n} valid (of {N}), at least {min_points} needed")

    loose = central_factor * threshold
    best_score, best, best_mask = np.inf, None, None
    needed, k = max_iterations, 0
    while k < max_iterations and (k < min_iterations_for(n) or k < needed):
        k += 1
        s = rng.choice(n, 3, replace=False)
        for R_cw, t_cw in _p3p(o[s], d[s], X[s]):
            err, front = angular_errors(o, d, X, R_cw, t_cw)
            e2 = np.where(front, np.minimum(err, loose), loose) ** 2
            score = float(e2.sum())
            if score < best_score:
                best_score, best, best_mask = score, (R_cw, t_cw), (err < loose) & front
                needed = _needed_iterations(best_mask.mean(), 3, CONFIDENCE)
    if best is None or best_mask.sum() < min_points:
        raise InsufficientMatchesError(
            f"too few inliers for an absolute pose: {0 if best_mask is None else int(best_mask.sum())} of {n} "
            f"rays agree with any pose (at least {min_points} needed)")

    R, t = best
    mask = best_mask
    R, t, _ = _refine(o[mask], d[mask], X[mask], R, t, loss="soft_l1", f_scale=threshold)
    rms = math.inf
    for _ in range(REFINE_ROUNDS):
        err, front = angular_errors(o, d, X, R, t)
        new = (err < threshold) & front
        if new.sum() < min_points:
            break
        changed = not np.array_equal(new, mask)
        mask = new
        R, t, rms = _refine(o[mask], d[mask], X[mask], R, t)
        if not changed:
            break
    # The linear generalized solve on the inliers as a second seed (exact on noise-free data).
    if mask.sum() >= MIN_POINTS:
        try:
            Rl, tl = linear_absolute(o[mask], d[mask], X[mask])
            Rl, tl, rms_l = _refine(o[mask], d[mask], X[mask], Rl, tl)
            if rms_l < rms:
                R, t, rms = Rl, tl, rms_l
        except (np.linalg.LinAlgError, InsufficientMatchesError):
            pass
    err, front = angular_errors(o, d, X, R, t)
    mask = (err < threshold) & front
    if mask.sum() < min_points:
        raise InsufficientMatchesError(
            f"too few inliers for an absolute pose after refinement: {int(mask.sum())} of {n} (at least {min_points})")
    if not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
        raise DegenerateConfigurationError("the absolute pose refinement diverged", reason="diverged")
    inliers = np.zeros(N, dtype=bool)
    inliers[idx_all[mask]] = True
    # Camera -> world.
    return AbsolutePose(R=R.T, t=-R.T @ t, inliers=inliers, rms_rad=float(np.sqrt(np.mean(err[mask] ** 2))),
                        iterations=k)


def min_iterations_for(n: int) -> int:
    return min(MIN_ITERATIONS, max(1, n))
