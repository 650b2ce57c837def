"""The conventional baseline: the same images treated as a pinhole camera (refraction ignored).

Two pinhole models stand in for what a practitioner without a refractive model would use:

- ``"air"``: the camera's own in-air calibration (its pinhole lens parameters), the housing ignored;
- ``"water"``: a pinhole with OpenCV distortion calibrated through the housing (cv2.calibrateCamera on
  views of a virtual planar target at ``WATER_FIT_DISTANCES_M``, projected by the exact camera model), as
  an in-water checkerboard calibration would give. REFERENCE.md section 2: such a fit is right only near
  the distances it was fitted at, and for a cylinder not even there.

``conventional_two_view`` then runs the textbook pipeline: undistortion, the essential matrix (OpenCV's
5-point RANSAC), ``cv2.recoverPose`` and ``cv2.triangulatePoints``. Its translation has unit length
(a central camera has no scale).
"""

from __future__ import annotations

import dataclasses

import numpy as np

# The virtual target of the "water" fit: 17 x 13 points spanning 90 % of the image at these distances
# (m), each seen square-on and tilted by +-25 degrees about x and y.
WATER_FIT_DISTANCES_M = (1.0, 2.0, 4.0)
WATER_FIT_TILTS_DEG = (0.0, 25.0, -25.0)
WATER_FIT_GRID = (17, 13)
MODES = ("air", "water")


@dataclasses.dataclass
class PinholeModel:
    """K (3,3) and OpenCV distortion (5,) = (k1, k2, p1, p2, k3); rms_px: the fit's RMS reprojection error
    (0 for "air")."""

    K: np.ndarray
    dist: np.ndarray
    mode: str
    rms_px: float

    @property
    def focal_px(self) -> float:
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    def normalised(self, pixels) -> np.ndarray:
        """(N,2) pixels -> (N,2) undistorted normalised coordinates x/z, y/z."""
        import cv2

        p = np.ascontiguousarray(np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2))
        return cv2.undistortPoints(p, self.K, self.dist).reshape(-1, 2)

    def rays(self, pixels) -> tuple[np.ndarray, np.ndarray]:
        """Central rays of the pinhole: origins (N,3) zero, unit directions (N,3)."""
        x = self.normalised(pixels)
        d = np.hstack([x, np.ones((x.shape[0], 1))])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.zeros_like(d), d


def pinhole_model(camera, mode: str = "water") -> PinholeModel:
    """The pinhole that the conventional pipeline uses for ``camera`` (see the module docstring)."""
    import cv2

    from .synthetic import rotation_matrix

    if mode not in MODES:
        raise ValueError(f"unknown pinhole mode {mode!r}; known: {', '.join(MODES)}")
    if mode == "air":
        if camera.model != "pinhole":
            raise ValueError(f"the 'air' pinhole needs a pinhole lens model, camera {camera.name!r} is {camera.model!r}")
        fx, fy, cx, cy, k1, k2, p1, p2, k3 = camera.params
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return PinholeModel(K, np.array([k1, k2, p1, p2, k3]), "air", 0.0)

    W, H = camera.width, camera.height
    gu, gv = np.meshgrid(np.linspace(0.05 * W, 0.95 * W, WATER_FIT_GRID[0]),
                         np.linspace(0.05 * H, 0.95 * H, WATER_FIT_GRID[1]))
    grid_px = np.stack([gu.ravel(), gv.ravel()], axis=1)
    o, d, ok = camera.unproject(grid_px)
    obj_pts, img_pts = [], []
    for dist in WATER_FIT_DISTANCES_M:
        # A plane through the points at this distance along the rays, tilted about its centre.
        P = o[ok] + dist * d[ok]
        c = P.mean(axis=0)
        for tx in WATER_FIT_TILTS_DEG:
            for ty in WATER_FIT_TILTS_DEG:
                if tx and ty:
                    continue
                Rt = rotation_matrix(np.radians([tx, ty, 0.0]))
                # The planar target: the points of the plane z = c_z, then tilted.
                flat = P.copy()
                flat[:, 2] = c[2]
                Pt = (flat - c) @ Rt.T + c
                uv, okp = camera.project(Pt)
                if okp.sum() < 20:
                    continue
                # Board coordinates in the target's own plane (z = 0).
                local = (flat[okp] - c)[:, :2]
                obj_pts.append(np.hstack([local, np.zeros((local.shape[0], 1))]).astype(np.float32))
                img_pts.append(uv[okp].astype(np.float32).reshape(-1, 1, 2))
    f0 = float(camera.params[0]) if camera.model == "pinhole" else 0.5 * W
    K0 = np.array([[f0, 0.0, (W - 1) / 2.0], [0.0, f0, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
    rms, K, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, (W, H), K0, np.zeros(5),
                                             flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    return PinholeModel(np.asarray(K), np.asarray(dist).reshape(-1)[:5], "water", float(rms))


@dataclasses.dataclass
class ConventionalPose:
    """R, t: X1 = R X2 + t with |t| = 1; inliers (N,) bool; points (N,3) frame 1 (units of |t|), valid (N,)."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    points: np.ndarray
    valid: np.ndarray
    model: PinholeModel


def conventional_two_view(pixels1, pixels2, model: PinholeModel, threshold_px: float = 1.5,
                          prob: float = 0.999) -> ConventionalPose:
    """Essential matrix, recoverPose and triangulation of matched pixels (N,2) under a pinhole model."""
    import cv2

    from .errors import InsufficientMatchesError

    p1 = np.asarray(pixels1, dtype=np.float64)
    p2 = np.asarray(pixels2, dtype=np.float64)
    n = p1.shape[0]
    if n < 5:
        raise InsufficientMatchesError(f"the essential matrix needs at least 5 matches, got {n}")
    x1 = model.normalised(p1)
    x2 = model.normalised(p2)
    thr = threshold_px / model.focal_px
    # OpenCV: points2^T E points1 = 0 and recoverPose gives X_2nd = R X_1st + t; view 2 goes first so that
    # the result maps view 2 into view 1.
    E, mask = cv2.findEssentialMat(x2, x1, np.eye(3), method=cv2.RANSAC, prob=prob, threshold=thr)
    if E is None:
        raise InsufficientMatchesError("the conventional pipeline found no essential matrix")
    E = E[:3]
    _, R, t, mask = cv2.recoverPose(E, x2, x1, np.eye(3), mask=mask.copy())
    R = np.asarray(R)
    t = np.asarray(t).reshape(3)
    inl = mask.reshape(-1).astype(bool)
    # Triangulate in frame 1: P1 = [I | 0], P2 = [R^T | -R^T t] (X2 = R^T (X1 - t)).
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([R.T, (-R.T @ t)[:, None]])
    Xh = cv2.triangulatePoints(P1, P2, x1.T.astype(np.float64), x2.T.astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (Xh[:3] / Xh[3]).T
    X2c = (X - t) @ R
    valid = np.all(np.isfinite(X), axis=1) & (X[:, 2] > 0) & (X2c[:, 2] > 0)
    # Reprojection check in normalised units.
    with np.errstate(divide="ignore", invalid="ignore"):
        e1 = np.linalg.norm(X[:, :2] / X[:, 2:] - x1, axis=1)
        e2 = np.linalg.norm(X2c[:, :2] / X2c[:, 2:] - x2, axis=1)
    valid &= (e1 < 2 * thr) & (e2 < 2 * thr)
    return ConventionalPose(R, t / np.linalg.norm(t), inl, X, valid, model)


def conventional_dense(flow, model: PinholeModel, R, t, step: int = 1, valid_mask=None):
    """Triangulate every (step-th) pixel of view 1 with its flow target under the pinhole model.

    Returns (points (M,3) frame 1, pixels (M,2) of view 1, valid (M,)).
    """
    from .triangulation import triangulate

    H, W = flow.shape[:2]
    rows, cols = np.mgrid[0:H:step, 0:W:step]
    keep = np.ones(rows.shape, bool) if valid_mask is None else np.asarray(valid_mask)[::step, ::step]
    rows, cols = rows[keep], cols[keep]
    px1 = np.stack([cols, rows], axis=1).astype(np.float64)
    px2 = px1 + flow[rows, cols].astype(np.float64)
    o1, d1 = model.rays(px1)
    o2, d2 = model.rays(px2)
    X, valid = triangulate(o1, d1, o2, d2, R, t)
    return X, px1, valid
