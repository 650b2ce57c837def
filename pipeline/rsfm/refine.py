"""Ray-to-ray errors and the nonlinear refinement of a two-view pose (SciPy least squares).

The error of a correspondence is the first-order angular distance of the two rays from intersecting (a
Sampson error of the generalized epipolar constraint): with ray 2 moved into frame 1 by (R, t)
(X1 = R X2 + t), the constraint (eq. 7) reads r = d1 . ((o2' - o1) x d2'), whose gradients with respect
to the two unit directions are g1 = (o2' - o1) x d2' and g2 = d1 x (o2' - o1). Perturbing the directions by
small rotations (the way pixel noise acts), the smallest perturbation that makes the rays meet has the
angular size

    e = r / sqrt(|g1_perp|^2 + |g2_perp|^2)      (radians),

g_perp the part orthogonal to its direction. e is zero exactly where the rays intersect, keeps the
origins on the housing (so metric scale is in the model) and stays finite for distant points. It reduces
to the angular Sampson error of the essential matrix for central rays.

The pose is refined as (rotation increment w, translation direction on its tangent plane, log of the
baseline length): the baseline can neither flip nor collapse, and the log-scale column of the Jacobian
measures how well the housing's offsets determine metric scale (``scale_log_std``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.optimize import least_squares

from .plucker import tangent_basis

# Denominators below this (rad x m) come from rays through (nearly) the same point of both origins:
# no parallax, no information.
_TINY = 1e-15


def skew(v) -> np.ndarray:
    """[v]x, the 3x3 matrix with [v]x u = v x u."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def cross(a, b) -> np.ndarray:
    """Row-wise cross product of (N,3) arrays (np.cross is several times slower on small arrays)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def rodrigues(w) -> np.ndarray:
    """The rotation exp([w]x) (3,3) for a rotation vector w (3,)."""
    th = math.sqrt(float(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]))
    K = skew(w)
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * (K @ K)
    return np.eye(3) + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / (th * th)) * (K @ K)


def sampson_angular(o1, d1, o2, d2, R, t) -> np.ndarray:
    """(N,) signed angular ray-to-ray error (radians) of correspondences under X1 = R X2 + t.

    o1, d1: (N,3) view-1 rays (frame 1); o2, d2: (N,3) view-2 rays (frame 2); unit directions.
    """
    R = np.asarray(R, dtype=np.float64)
    o2w = o2 @ R.T + np.asarray(t, dtype=np.float64).reshape(3)
    d2w = d2 @ R.T
    b = o2w - o1
    g1 = cross(b, d2w)
    r = np.sum(d1 * g1, axis=1)
    g2 = cross(d1, b)
    # The parts along each direction are both r (d1.g1 = d2'.g2 = r).
    n1 = np.sum(g1 * g1, axis=1) - r * r
    n2 = np.sum(g2 * g2, axis=1) - r * r
    den = np.sqrt(np.maximum(n1 + n2, 0.0))
    return r / np.maximum(den, _TINY)


def central_sampson(d1, d2, E) -> np.ndarray:
    """(N,) angular Sampson error of an essential matrix on unit bearings: d1^T E d2 over the norm of
    its tangent gradients (the central special case of ``sampson_angular``)."""
    Ed2 = d2 @ E.T
    Etd1 = d1 @ E
    r = np.sum(d1 * Ed2, axis=1)
    n1 = np.sum(Ed2 * Ed2, axis=1) - np.sum(d1 * Ed2, axis=1) ** 2
    n2 = np.sum(Etd1 * Etd1, axis=1) - np.sum(d2 * Etd1, axis=1) ** 2
    return r / np.maximum(np.sqrt(np.maximum(n1 + n2, 0.0)), _TINY)


@dataclasses.dataclass
class RefineResult:
    """R, t: the refined pose (X1 = R X2 + t). cost: 0.5 * sum of squared (robustified) residuals.
    rms_rad: RMS angular error over the correspondences used. scale_log_std: standard deviation of log|t|
    from the Gauss-Newton covariance (inf where the Jacobian has no scale information).
    cov_rot_deg, cov_dir_deg: standard deviations (degrees) of the rotation and of the translation
    direction (largest axis). nfev: residual evaluations."""

    R: np.ndarray
    t: np.ndarray
    cost: float
    rms_rad: float
    scale_log_std: float
    rot_std_deg: float
    dir_std_deg: float
    nfev: int
    success: bool


class _PoseParam:
    """x = [w (3), a (2), log s]: R = exp([w]x) R0, t = s * normalise(t0_hat + B a)."""

    def __init__(self, R0, t0):
        self.R0 = np.asarray(R0, dtype=np.float64)
        t0 = np.asarray(t0, dtype=np.float64)
        s0 = float(np.linalg.norm(t0))
        if not s0 > 0.0:
            raise ValueError("the initial translation must be non-zero")
        self.t0_hat = t0 / s0
        e1, e2 = tangent_basis(self.t0_hat[None])
        self.B = np.column_stack([e1[0], e2[0]])
        self.x0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, math.log(s0)])

    def unpack(self, x):
        R = rodrigues(x[:3]) @ self.R0
        u = self.t0_hat + self.B @ x[3:5]
        t = math.exp(x[5]) * u / np.linalg.norm(u)
        return R, t


def refine_pose(o1, d1, o2, d2, R0, t0, loss: str = "linear", f_scale: float = 1e-3,
                fix_scale: bool = False, max_nfev: int = 200, tight: bool = True) -> RefineResult:
    """Minimise the angular ray-to-ray errors (``sampson_angular``) of the given correspondences over the
    pose, starting from (R0, t0). loss / f_scale: SciPy's robust loss and its scale (radians).
    fix_scale: keep |t| = |t0| (for a known baseline, or when the scale is not observable).
    """
    param = _PoseParam(R0, t0)

    def fun(x):
        if fix_scale:
            x = np.append(x, param.x0[5])
        R, t = param.unpack(x)
        return sampson_angular(o1, d1, o2, d2, R, t)

    x0 = param.x0[:5] if fix_scale else param.x0
    tol = 1e-15 if tight else 1e-10
    # x_scale stays 1: the parameters are all of order one, and scaling by the Jacobian stalls in the
    # nearly flat scale direction of a nearly central housing.
    res = least_squares(fun, x0, method="trf", loss=loss, f_scale=f_scale, xtol=tol, ftol=tol,
                        gtol=tol, max_nfev=max_nfev)
    x = res.x if not fix_scale else np.append(res.x, param.x0[5])
    R, t = param.unpack(x)
    r = sampson_angular(o1, d1, o2, d2, R, t)
    n = r.size
    rms = float(np.sqrt(np.mean(r * r))) if n else float("nan")

    # Gauss-Newton covariance sigma^2 (J^T J)^-1, sigma^2 from the residuals. Rotation and direction
    # from the block with the scale held (their spread does not depend on an unobservable scale); the
    # scale from the Schur complement of that block (its information left after the other parameters).
    J = res.jac
    p = J.shape[1]
    sigma2 = float(np.sum(r * r) / max(n - p, 1))
    Jr = J[:, :5]
    rot_std = dir_std = math.inf
    try:
        cov5 = sigma2 * np.linalg.inv(Jr.T @ Jr)
        d5 = np.diag(cov5)
        if np.all(np.isfinite(d5)) and np.all(d5 >= 0):
            rot_std = math.degrees(math.sqrt(d5[:3].max()))
            dir_std = math.degrees(math.sqrt(d5[3:5].max()))
    except np.linalg.LinAlgError:
        pass
    scale_std = math.inf
    if not fix_scale:
        js = J[:, 5]
        try:
            proj = Jr @ np.linalg.lstsq(Jr, js, rcond=None)[0]
            info = float(np.sum((js - proj) ** 2))
        except np.linalg.LinAlgError:
            info = 0.0
        # Relative to the column's own size: below 1e-12 the information is rounding.
        if info > 1e-12 * max(float(js @ js), 1e-300) and info > 0.0:
            scale_std = math.sqrt(sigma2 / info)
    return RefineResult(R, t, float(res.cost), rms, scale_std, rot_std, dir_std, int(res.nfev), bool(res.success))
