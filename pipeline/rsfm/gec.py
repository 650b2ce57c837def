"""The linear 17-point solver of the generalized epipolar constraint (the RSfM paper's eq. 7; Pless 2003).

Each correspondence of Plücker lines (d1, m1) in frame 1 and (d2, m2) in frame 2 gives one linear
equation in the 18 entries of E = [t]x R and R (X1 = R X2 + t):

    d1^T E d2 + d1^T R m2 + m1^T R d2 = 0.

With 17 or more correspondences of a non-axial camera the system has a one-dimensional null space; its
vector is split into E and R, R is projected onto SO(3) (that fixes the scale and sign of the vector),
and t is solved from the constraint with R fixed (least squares in 3 unknowns).

Degeneracies (REFERENCE.md section 2): for an axial camera (flat or dome port, a camera on a cylinder's
axis) with the axis through the camera centre along a, (E, R) = (0, a a^T) satisfies every equation
exactly, whatever the pixels (the rays are exact rays of the camera). The null space is then at least
two-dimensional; for a central camera (m = 0) the R block drops out altogether (ten dimensions). The
solver counts the singular values below ``null_tol`` times the largest and raises
``DegenerateConfigurationError`` with the ray geometry (``plucker.classify_rays``) as the reason. An
off-axis cylinder is not degenerate but is badly conditioned: the result carries the singular-value
ratio, and the solution is exact only on noise-free data (it is a seed for ``refine``, nothing more).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .errors import DegenerateConfigurationError, InsufficientMatchesError
from .plucker import as_rays, classify_rays, finite_rows

MIN_CORRESPONDENCES = 17
# A singular value below this fraction of the largest counts as zero. The structural null vector of an
# axial ray set is zero to rounding (about 1e-15 relative); the weakest direction of a well-posed
# off-axis cylinder sits near 1e-6 to 1e-4.
NULL_TOL = 1e-10


def project_to_rotation(M) -> np.ndarray:
    """The nearest rotation (Frobenius) to a 3x3 matrix: U diag(1, 1, det(U V^T)) V^T."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def translation_given_rotation(d1, m1, d2, m2, R, weights=None) -> np.ndarray:
    """t minimising the squared generalized epipolar residuals for a fixed R (3 unknowns).

    The constraint is linear in t: d1^T [t]x R d2 = t . (R d2 x d1), so each row is
    (R d2 x d1) . t = -(d1^T R m2 + m1^T R d2).
    """
    Rd2 = d2 @ R.T
    A = np.cross(Rd2, d1)
    b = -(np.sum(d1 * (m2 @ R.T), axis=1) + np.sum(m1 * Rd2, axis=1))
    if weights is not None:
        A = A * weights[:, None]
        b = b * weights
    return np.linalg.lstsq(A, b, rcond=None)[0]


@dataclasses.dataclass
class Linear17Result:
    """R (3,3), t (3,) with X1 = R X2 + t; singular_values (18,) of the normalised system (descending);
    null_dim: how many are below the tolerance; condition: s[-2] / s[0] (the gap that makes the
    solution unique; small means badly conditioned)."""

    R: np.ndarray
    t: np.ndarray
    singular_values: np.ndarray
    null_dim: int
    condition: float


def gec_rows(d1, m1, d2, m2) -> np.ndarray:
    """The (N, 18) rows of eq. 7 in the unknowns [vec(E) (row-major), vec(R) (row-major)]."""
    n = d1.shape[0]
    e_part = (d1[:, :, None] * d2[:, None, :]).reshape(n, 9)
    r_part = (d1[:, :, None] * m2[:, None, :] + m1[:, :, None] * d2[:, None, :]).reshape(n, 9)
    return np.hstack([e_part, r_part])


def linear17(origins1, dirs1, origins2, dirs2, null_tol: float = NULL_TOL) -> Linear17Result:
    """Relative pose from 17 or more ray correspondences by the linear generalized epipolar solver.

    origins*/dirs*: (N,3) water rays of the two views, each in its own camera frame. Returns the pose
    with X1 = R X2 + t (metres). Raises InsufficientMatchesError below 17 finite correspondences and
    DegenerateConfigurationError (reason "axial" or "central") when the null space is not 1-dimensional.
    """
    o1, d1 = as_rays(origins1, dirs1, "view 1 rays")
    o2, d2 = as_rays(origins2, dirs2, "view 2 rays")
    if o1.shape != o2.shape:
        raise ValueError(f"the two views must have the same number of rays, got {o1.shape[0]} and {o2.shape[0]}")
    ok = finite_rows(o1, d1, o2, d2)
    o1, d1, o2, d2 = o1[ok], d1[ok], o2[ok], d2[ok]
    n = o1.shape[0]
    if n < MIN_CORRESPONDENCES:
        raise InsufficientMatchesError(
            f"the linear 17-point solver needs at least {MIN_CORRESPONDENCES} correspondences, got {n}")

    m1 = np.cross(o1, d1)
    m2 = np.cross(o2, d2)
    # Column scaling: the R block multiplies moments (about the housing size, centimetres), the E block
    # unit directions; solving for (E, s R) with s the RMS moment balances the two.
    s = float(np.sqrt(0.5 * (np.mean(np.sum(m1 * m1, axis=1)) + np.mean(np.sum(m2 * m2, axis=1)))))
    s = s if s > 0.0 else 1.0
    A = gec_rows(d1, m1 / s, d2, m2 / s)
    A /= np.maximum(np.linalg.norm(A, axis=1, keepdims=True), 1e-300)
    _, sv, vt = np.linalg.svd(A, full_matrices=True)
    sv_full = np.zeros(18)
    sv_full[: sv.size] = sv
    null_dim = int(np.sum(sv_full < null_tol * sv_full[0]))
    condition = float(sv_full[-2] / sv_full[0])
    # The ray geometry decides, not only the singular values: with noisy correspondences the true pose
    # leaves the null space while the spurious vector of an axial camera stays in it exactly, so the
    # count alone would show one null vector, the wrong one.
    geo1 = classify_rays(o1, d1)
    geo2 = classify_rays(o2, d2)
    kinds = {geo1.kind, geo2.kind}
    if null_dim != 1 or kinds != {"non-central"}:
        reason = "central" if "central" in kinds else ("axial" if "axial" in kinds else "degenerate")
        raise DegenerateConfigurationError(
            f"the linear 17-point system is degenerate ({max(null_dim, 2)}-dimensional null space; smallest "
            f"singular values {sv_full[-3] / sv_full[0]:.2e}, {sv_full[-2] / sv_full[0]:.2e}, "
            f"{sv_full[-1] / sv_full[0]:.2e} of the largest): view 1 rays are {geo1.describe()}; view 2 rays "
            f"are {geo2.describe()}. For such cameras E = 0, R = a a^T (a the axis) satisfies every equation, "
            "so the linear solver cannot separate the pose from it; use relative_pose (central hypotheses "
            "and the generalized refinement) instead.",
            reason=reason)

    v = vt[-1]
    E = v[:9].reshape(3, 3)
    Rs = v[9:].reshape(3, 3) / s  # the unscaled R block, lambda * R
    if np.linalg.det(Rs) < 0:
        E, Rs = -E, -Rs
    R = project_to_rotation(Rs)
    t = translation_given_rotation(d1, m1, d2, m2, R)
    return Linear17Result(R, t, sv_full, null_dim, condition)
