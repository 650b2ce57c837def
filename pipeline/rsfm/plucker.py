"""Water rays as Plücker lines, their rigid motion, and the geometry class of a ray set.

A ray is (origin o, unit direction d) in a camera frame; its Plücker line is L = (d, m) with the moment
m = o x d (the RSfM paper's eq. 4, REFERENCE.md section 2). A pose (R, t) maps frame-2 coordinates into
frame 1 as X1 = R @ X2 + t; a line of frame 2 is then (R d, R m + t x R d) in frame 1.

``classify_rays`` decides whether a ray set is central (all rays through one point: a camera in air),
axial (all rays meet one line: flat and dome ports, a camera on a cylinder's axis) or non-central. The
test is on the rays themselves, so it does not depend on pixel noise: every ray of a camera model is an
exact ray of that model, wherever the pixel lies.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# A ray set is central (axial) when the RMS distance of its rays from the best point (line) is below
# this fraction of the spread of the ray origins, or below RAY_GEOMETRY_ABS_TOL_M. Float64 ray tracing
# through a housing meets its exact axis to about 1e-16 of the housing size; float32 to about 1e-7.
RAY_GEOMETRY_REL_TOL = 1e-6
RAY_GEOMETRY_ABS_TOL_M = 1e-9


def as_rays(origins, dirs, what: str = "rays") -> tuple[np.ndarray, np.ndarray]:
    """Validate and normalise a ray set: (N,3) float64 origins and unit directions (copies).

    Raises ValueError for shape mismatches; NaN rows are kept (callers mask them with ``finite_rows``).
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3 or d.shape != o.shape:
        raise ValueError(f"{what}: origins and directions must both have shape (N, 3), got {o.shape} and {d.shape}")
    with np.errstate(invalid="ignore", divide="ignore"):
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return o.copy(), d


def finite_rows(*arrays) -> np.ndarray:
    """(N,) bool: rows finite in every array."""
    ok = None
    for a in arrays:
        a = np.asarray(a)
        f = np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1)
        ok = f if ok is None else ok & f
    return ok


def moments(origins, dirs) -> np.ndarray:
    """Plücker moments m = o x d, (N,3)."""
    return np.cross(origins, dirs)


def plucker(origins, dirs) -> tuple[np.ndarray, np.ndarray]:
    """Plücker lines (d, m) of rays: unit directions (N,3) and moments (N,3) = o x d (eq. 4)."""
    o, d = as_rays(origins, dirs)
    return d, np.cross(o, d)


def transform_rays(origins, dirs, R, t) -> tuple[np.ndarray, np.ndarray]:
    """Rays of frame 2 expressed in frame 1 (X1 = R X2 + t): origins R o + t, directions R d."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    return origins @ R.T + t, dirs @ R.T


def transform_lines(d, m, R, t) -> tuple[np.ndarray, np.ndarray]:
    """Plücker lines of frame 2 in frame 1: (R d, R m + t x R d)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    Rd = d @ R.T
    return Rd, m @ R.T + np.cross(t, Rd)


def gec_residual(d1, m1, d2, m2, R, t) -> np.ndarray:
    """The generalized epipolar constraint (eq. 7; Pless 2003), one value per correspondence:
    d1^T [t]x R d2 + d1^T R m2 + m1^T R d2, zero where the two lines intersect."""
    Rd2 = d2 @ np.asarray(R).T
    Rm2 = m2 @ np.asarray(R).T
    return (np.sum(d1 * np.cross(np.asarray(t).reshape(3), Rd2), axis=1) + np.sum(d1 * Rm2, axis=1)
            + np.sum(m1 * Rd2, axis=1))


def tangent_basis(dirs) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (N,3) each, orthogonal to each unit direction and to each other (e1 x e2 = d)."""
    d = np.asarray(dirs, dtype=np.float64)
    # Cross with the coordinate axis least aligned with d: never near-parallel.
    helper = np.zeros_like(d)
    idx = np.argmin(np.abs(d), axis=1)
    helper[np.arange(d.shape[0]), idx] = 1.0
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(d, e1)
    return e1, e2


def rotation_to_z(v) -> np.ndarray:
    """A rotation Q with Q @ v = |v| e_z (3x3)."""
    v = np.asarray(v, dtype=np.float64)
    v = v / np.linalg.norm(v)
    z = np.array([0.0, 0.0, 1.0])
    c = float(v @ z)
    axis = np.cross(v, z)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


@dataclasses.dataclass
class RayGeometry:
    """The geometry class of a ray set.

    kind: "central", "axial" or "non-central". point: (3,) the point closest to all rays. axis_point,
    axis_dir: (3,) a point of the best common line and its unit direction (None for "central").
    central_rms_m / axial_rms_m: RMS distance (m) of the rays from that point / line. scale_m: the
    spread of the origins the tolerances are relative to.
    """

    kind: str
    point: np.ndarray
    axis_point: np.ndarray | None
    axis_dir: np.ndarray | None
    central_rms_m: float
    axial_rms_m: float
    scale_m: float

    def describe(self) -> str:
        if self.kind == "central":
            return (f"central (all rays pass within {self.central_rms_m:.2g} m RMS of one point, "
                    f"as for a camera in air)")
        if self.kind == "axial":
            return (f"axial (all rays meet one line within {self.axial_rms_m:.2g} m RMS, as for a flat or "
                    f"dome port or a camera on a cylinder's axis; axis direction "
                    f"{np.array2string(self.axis_dir, precision=3)})")
        return (f"non-central (rays miss the best common line by {self.axial_rms_m:.3g} m RMS)")


def _line_distances(o, d, p, a) -> np.ndarray:
    """Distances between the rays (o, d) and the line through p along unit a."""
    n = np.cross(d, a)
    nn = np.linalg.norm(n, axis=1)
    w = o - p
    par = nn < 1e-12
    dist = np.empty(o.shape[0])
    dist[~par] = np.abs(np.sum(w[~par] * n[~par], axis=1)) / nn[~par]
    # Parallel lines: the distance from a point of the ray to the line.
    wp = w[par]
    dist[par] = np.linalg.norm(wp - (wp @ a)[:, None] * a, axis=1)
    return dist


def classify_rays(origins, dirs, rel_tol: float = RAY_GEOMETRY_REL_TOL,
                  abs_tol_m: float = RAY_GEOMETRY_ABS_TOL_M) -> RayGeometry:
    """Decide whether rays (N,3 origins, N,3 directions, one frame) are central, axial or non-central.

    Central: the least-squares point p = (sum P_i)^-1 sum P_i o_i, P_i = I - d_i d_i^T. Axial: the line
    (a, m_a) that every ray meets solves d_i . m_a + m_i . a = 0 (reciprocal product of Plücker lines),
    the smallest right singular vector of the stacked rows [m_i, d_i]. Both are then judged by the true
    geometric distances of the rays from the point and from the line.
    """
    o, d = as_rays(origins, dirs)
    ok = finite_rows(o, d)
    o, d = o[ok], d[ok]
    n = o.shape[0]
    if n < 3:
        raise ValueError(f"classify_rays needs at least 3 finite rays, got {n}")
    scale = float(np.sqrt(np.mean(np.sum((o - o.mean(axis=0)) ** 2, axis=1))))
    tol = max(abs_tol_m, rel_tol * scale)

    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = P.sum(axis=0)
    b = np.einsum("nij,nj->i", P, o)
    p = np.linalg.lstsq(A, b, rcond=None)[0]
    w = o - p
    central_rms = float(np.sqrt(np.mean(np.sum((w - np.sum(w * d, axis=1, keepdims=True) * d) ** 2, axis=1))))

    if central_rms <= tol:
        return RayGeometry("central", p, None, None, central_rms, central_rms, scale)
    m = np.cross(o - p, d)  # moments about p keep the system well scaled
    sm = max(float(np.sqrt(np.mean(np.sum(m * m, axis=1)))), 1e-300)
    rows = np.hstack([m / sm, d])  # unknowns (a * sm, m_a)
    _, _, vt = np.linalg.svd(rows, full_matrices=False)
    best_rms, best = np.inf, (None, None)
    # The smallest singular vectors: one of them is the axis when the set is axial (for a central set,
    # any line through p works and the test is skipped below).
    for v in vt[-2:]:
        a = v[:3] / sm
        ma = v[3:]
        na = np.linalg.norm(a)
        if na < 1e-12:
            continue
        a_unit = a / na
        point = p + np.cross(a, ma) / (na * na)
        rms = float(np.sqrt(np.mean(_line_distances(o, d, point, a_unit) ** 2)))
        if rms < best_rms:
            best_rms, best = rms, (point, a_unit)

    kind = "axial" if best_rms <= tol else "non-central"
    return RayGeometry(kind, p, best[0], best[1], central_rms, best_rms, scale)
