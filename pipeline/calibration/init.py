"""Initialisation without a user guess (REFERENCE.md section 5): intrinsics from the image of straight
board rows, board poses by PnP on unprojected bearing vectors with RANSAC.

Focal length. Under the unified model with xi = 1 (equivalently Double Sphere with xi = 0, alpha = 0.5)
a pixel is m = gamma * (x, y) / (|P| + z) about the centre: the stereographic projection of the unit
sphere from its south pole, scaled by gamma. A straight line in space spans a great circle of the
sphere, and stereographic projection maps great circles to circles that cut the circle |m| = gamma at
antipodal points, so a line's image is a circle with centre C and radius R satisfying
R^2 = |C|^2 + gamma^2. Fitting a circle (algebraically: a*u + b*v + c + d*(u^2 + v^2) = 0) to the corners
of one board row gives gamma^2 = -c/d. Every row of every view gives a candidate; each candidate is
scored by the median reprojection error of PnP poses over all views, and the best one is kept.

The seed is converted to each model (centre at the image centre):
- ds: f = gamma/2, xi = 0, alpha = 0.5 (exactly the seed);
- ts: lambda = 0 makes TS the DS model with f_TS = f_DS/(1 - alpha) (REFERENCE.md): f = gamma;
- kb4: the stereographic radius gamma*tan(theta/2) = (gamma/2)*(theta + theta^3/12 + theta^5/120 +
  17 theta^7/20160 + 31 theta^9/362880 + ...): f = gamma/2 and those Taylor coefficients;
- pinhole: lines stay straight and the circle fit degenerates: Zhang's homography initialisation
  (cv2.initCameraMatrix2D), no distortion.

Poses: the corners' bearing vectors (the current model's unprojection) are rotated so that their mean is
the optical axis of a virtual pinhole camera, which holds boards seen beyond 90 degrees off axis on a
220-degree lens; cv2.solvePnPRansac (SQPnP on the inliers, then Levenberg-Marquardt) on the virtual
normalised coordinates gives the pose, rotated back.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import CalibrationError
from . import se3
from .boards import Board
from .detect import Detection
from .problem import Lens, project_with_jacobians

# A board row needs this many corners for a circle fit.
MIN_LINE_POINTS = 5
# Circles much larger than the image come from rows through the centre, where gamma is ill-determined.
MAX_CIRCLE_RADIUS_IMAGES = 10.0
# The corners must lie on the fitted circle to this fraction of its radius (RMS), else the row is skipped.
MAX_CIRCLE_FIT_REL = 0.01
# At most this many focal-length candidates are scored (spread over the sorted candidates).
MAX_CANDIDATES = 24
# KB4 coefficients of the stereographic seed (Taylor series of 2 tan(theta/2) / theta - 1).
KB4_STEREOGRAPHIC = (1.0 / 12.0, 1.0 / 120.0, 17.0 / 20160.0, 31.0 / 362880.0)
# PnP: RANSAC threshold as an angle (rad) per pixel of the seed focal length's scale, generous because
# the seed model is approximate; bearings further than this from the virtual axis are left out.
RANSAC_THRESHOLD_PX = 10.0
RANSAC_ITERATIONS = 200
RANSAC_CONFIDENCE = 0.999
MAX_VIRTUAL_ANGLE_DEG = 80.0
MIN_INLIER_SHARE = 0.5


@dataclasses.dataclass
class ViewPose:
    """A board pose from PnP: T_cam_board (4x4), inlier mask (K,), median reprojection error (px)."""

    T_cam_board: np.ndarray
    inliers: np.ndarray
    median_error_px: float
    deferred: bool = False  # too few inliers under the current model: pose again with a better one


def centre(width: int, height: int) -> tuple[float, float]:
    """The image centre in pixel coordinates (pixel centres at integers)."""
    return (width - 1) / 2.0, (height - 1) / 2.0


def circle_gamma(points: np.ndarray, cx: float, cy: float, scale: float) -> float | None:
    """gamma of the stereographic seed from one straight board row's image (N, 2), or None."""
    u = (points[:, 0] - cx) / scale
    v = (points[:, 1] - cy) / scale
    A = np.column_stack([u, v, np.ones_like(u), u * u + v * v])
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    a, b, c, d = Vt[-1]
    if abs(d) < 1e-12:
        return None
    C = np.array([-a / (2 * d), -b / (2 * d)])
    R2 = C @ C - c / d
    if R2 <= 0 or np.sqrt(R2) > MAX_CIRCLE_RADIUS_IMAGES:
        return None
    R = np.sqrt(R2)
    fit = np.sqrt(np.mean((np.hypot(u - C[0], v - C[1]) - R) ** 2))
    if fit > MAX_CIRCLE_FIT_REL * R:
        return None
    g2 = -c / d
    if g2 <= 0:
        return None
    return float(np.sqrt(g2) * scale)


def gamma_candidates(detections, board: Board, width: int, height: int) -> np.ndarray:
    """All focal candidates gamma (px) from the straight rows of the board in all views."""
    cx, cy = centre(width, height)
    scale = float(np.hypot(width, height))
    out = []
    for det in detections:
        if not det.ok:
            continue
        pos = {int(i): k for k, i in enumerate(det.ids)}
        for line in board.lines:
            k = [pos[int(i)] for i in line if int(i) in pos]
            if len(k) < MIN_LINE_POINTS:
                continue
            g = circle_gamma(det.corners[k], cx, cy, scale)
            if g is not None:
                out.append(g)
    return np.asarray(out)


def seed_params(model: str, gamma: float, width: int, height: int) -> np.ndarray:
    """Model parameters equivalent (or close) to the stereographic seed of focal gamma."""
    cx, cy = centre(width, height)
    if model == "ds":
        return np.array([gamma / 2, gamma / 2, cx, cy, 0.0, 0.5])
    if model == "ts":
        return np.array([gamma, gamma, cx, cy, 0.0, 0.0, 0.5])
    if model == "kb4":
        return np.array([gamma / 2, gamma / 2, cx, cy, *KB4_STEREOGRAPHIC])
    if model == "pinhole":
        return np.array([gamma / 2, gamma / 2, cx, cy, 0.0, 0.0, 0.0, 0.0, 0.0])
    raise CalibrationError(f"no initialisation for lens model {model!r}")


def ts_from_ds(ds_params) -> np.ndarray:
    """The TS parameters equal to a DS model (lambda = 0, f_TS = f_DS / (1 - alpha))."""
    fx, fy, cx, cy, xi, alpha = ds_params
    return np.array([fx / (1 - alpha), fy / (1 - alpha), cx, cy, xi, 0.0, alpha])


def unproject_lens(model: str, params, width: int, height: int, uv: np.ndarray):
    """Lens-only unprojection (float64 kernels): (N, 2) pixels -> unit bearings (N, 3), valid (N,)."""
    import warp as wp

    from uwkernels import camera as kc

    lens = Lens(model, np.asarray(params, dtype=np.float64), width, height, np.ones(len(params), bool))
    ray, _, valid = kc.lens_unproject_jacobian(lens.kernel_camera(),
                                              wp.array(np.ascontiguousarray(uv, dtype=np.float64), dtype=wp.vec2d, device="cpu"))
    return ray.numpy().astype(np.float64), valid.numpy().astype(bool)


def project_lens(model: str, params, width: int, height: int, P: np.ndarray):
    lens = Lens(model, np.asarray(params, dtype=np.float64), width, height, np.ones(len(params), bool))
    uv, _, _, ok = project_with_jacobians(lens, lens.params, P)
    return uv, ok


def pnp_bearings(bearings: np.ndarray, object_points: np.ndarray, threshold_rad: float, ransac: bool = True):
    """Board pose from unit bearing vectors (K, 3) and board points (K, 3).

    Returns (T_cam_board 4x4, inlier mask (K,)) or None when PnP fails.
    """
    import cv2

    m = bearings.mean(axis=0)
    if np.linalg.norm(m) < 1e-9:
        return None
    R_v = se3.rotation_between(m / np.linalg.norm(m), np.array([0.0, 0.0, 1.0]))
    b = bearings @ R_v.T
    use = b[:, 2] > np.cos(np.radians(MAX_VIRTUAL_ANGLE_DEG))
    if use.sum() < 4:
        return None
    n = (b[use, :2] / b[use, 2:]).astype(np.float64)
    obj = object_points[use].astype(np.float64)
    K = np.eye(3)
    try:
        if ransac and use.sum() >= 6:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, n, K, None, reprojectionError=float(threshold_rad),
                                                     iterationsCount=RANSAC_ITERATIONS, confidence=RANSAC_CONFIDENCE,
                                                     flags=cv2.SOLVEPNP_SQPNP)
            if not ok or inl is None or len(inl) < 4:
                return None
            inl = inl.reshape(-1)
        else:
            ok, rvec, tvec = cv2.solvePnP(obj, n, K, None, flags=cv2.SOLVEPNP_SQPNP)
            if not ok:
                return None
            inl = np.arange(obj.shape[0])
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], n[inl], K, None, rvec, tvec)
    except cv2.error:
        return None
    R, _ = cv2.Rodrigues(rvec)
    T_v = se3.pose(R, tvec.reshape(3))
    T = se3.pose(R_v.T, np.zeros(3)) @ T_v
    mask = np.zeros(bearings.shape[0], bool)
    mask[np.flatnonzero(use)[inl]] = True
    return T, mask


def view_pose(model: str, params, width: int, height: int, det: Detection, board: Board, ransac: bool = True):
    """PnP pose of one view under a lens model; None when it fails. The median error is in pixels."""
    rays, ok = unproject_lens(model, params, width, height, det.corners)
    if ok.sum() < 4:
        return None
    threshold = RANSAC_THRESHOLD_PX / max(params[0], 1.0)
    X = board.object_points[det.ids]
    res = pnp_bearings(rays[ok], X[ok], threshold, ransac)
    if res is None:
        return None
    T, inl_ok = res
    inliers = np.zeros(det.n, bool)
    inliers[np.flatnonzero(ok)] = inl_ok
    P = se3.transform(T, X)
    if np.median(np.sum(P[ok] * rays[ok], axis=1)) <= 0:
        return None
    uv, valid = project_lens(model, params, width, height, P)
    err = np.linalg.norm(uv - det.corners, axis=1)
    err[~valid] = np.inf
    return ViewPose(T, inliers, float(np.median(err)))


def initial_intrinsics(model: str, detections, board: Board, width: int, height: int) -> tuple[np.ndarray, dict]:
    """Initial parameters of ``model`` from the usable detections, without a user guess.

    Returns (params, info) where info records the candidates tried and the winner's score (median PnP
    reprojection error over views, px). Raises CalibrationError when no candidate gives poses.
    """
    usable = [d for d in detections if d.ok]
    if not usable:
        raise CalibrationError("no usable board views to initialise from")
    cx, cy = centre(width, height)
    if model == "pinhole":
        gammas = np.array([2.0 * _zhang_focal(usable, board, width, height)])
        source = "Zhang homographies (cv2.initCameraMatrix2D)"
    else:
        gammas = gamma_candidates(usable, board, width, height)
        source = "circle fits of straight board rows"
        if gammas.size == 0:
            # No usable row: fall back to a 180-degree equidistant guess across the shorter image side.
            gammas = np.array([min(width, height) / 2.0])
            source = "no usable board row; a 180-degree field of view across the shorter image side"
        gammas = np.sort(gammas)
        if gammas.size > MAX_CANDIDATES:
            gammas = gammas[np.linspace(0, gammas.size - 1, MAX_CANDIDATES).round().astype(int)]
    best = None
    tried = []
    for g in gammas:
        params = seed_params(model, float(g), width, height)
        errors = []
        for det in usable:
            vp = view_pose(model, params, width, height, det, board, ransac=False)
            errors.append(np.inf if vp is None else vp.median_error_px)
        errors = np.asarray(errors)
        finite = np.isfinite(errors)
        # Score: median over views of each view's median error; views that fail count as very bad.
        score = float(np.median(np.where(finite, errors, 1e6)))
        tried.append({"gamma_px": float(g), "score_px": score, "views_posed": int(finite.sum())})
        if best is None or score < best[0]:
            best = (score, params)
    if best is None or best[0] >= 1e6:
        raise CalibrationError(
            "initialisation failed: no focal-length candidate gives board poses in the views "
            f"(tried {len(gammas)}); check the board spec (corner counts and square size)"
        )
    info = {"source": source, "centre_px": [cx, cy], "candidates": tried, "score_px": best[0]}
    return best[1], info


def _zhang_focal(detections, board: Board, width: int, height: int) -> float:
    import cv2

    obj = [board.object_points[d.ids].astype(np.float32) for d in detections]
    img = [d.corners.astype(np.float32) for d in detections]
    try:
        K = cv2.initCameraMatrix2D(obj, img, (width, height), 1.0)
    except cv2.error as exc:
        raise CalibrationError(f"pinhole initialisation failed (cv2.initCameraMatrix2D: {exc.err})") from None
    f = float(K[0, 0])
    if not np.isfinite(f) or f <= 0:
        raise CalibrationError("pinhole initialisation failed: the homographies give no positive focal length")
    return f


def initial_poses(model: str, params, width: int, height: int, detections, board: Board, defer: bool = False):
    """RANSAC PnP pose of every usable view. Returns a list aligned with detections of ViewPose or None;
    views whose pose fails are marked rejected with the reason, and so are views that keep too few inliers,
    unless ``defer``: those come back with ``deferred`` set, to be posed again with a refined model."""
    out = []
    for det in detections:
        if not det.ok:
            out.append(None)
            continue
        vp = view_pose(model, params, width, height, det, board, ransac=True)
        if vp is None:
            det.rejected = "no board pose found (PnP on the corners' bearing vectors failed)"
            out.append(None)
        elif vp.inliers.mean() < MIN_INLIER_SHARE and defer:
            vp.deferred = True
            out.append(vp)
        elif vp.inliers.mean() < MIN_INLIER_SHARE:
            det.rejected = (f"only {int(vp.inliers.sum())} of {det.n} corners agree with one board pose "
                            "(bad detection or wrong board spec)")
            out.append(None)
        else:
            out.append(vp)
    return out
