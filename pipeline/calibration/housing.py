"""Housing calibration (the Fukushima method, its section 2.2): the camera-to-housing pose T_housing_cam of
a camera calibrated in air, and the board poses, from board images taken through the housing, by
minimising the back-projection error (the paper's eq. 3): each detected corner's ray is traced through
the housing (``Camera.unproject``), intersected with the board plane, and compared with the known board
point. Flat, dome and cylinder housings; optionally refined with the reprojection error through the
housing (``Camera.project``).

Gauge. A housing is symmetric under some motions of its own frame H, and those motions of T_housing_cam
change no ray, so no image can measure them:
- flat port (the plane z = distance): rotation about z and translation in x and y;
- dome (the sphere about H's origin): every rotation about the origin;
- open cylinder (the axis = H's x axis): rotation about the axis and translation along it (a closed tube's
  end caps fix the translation).
Only the other components are estimated (a flat port's 2 tilts and distance, a dome's centre, a
cylinder's 2 tilts and 2 offsets from the axis). The unobservable ones are taken from a reference pose --
by default the start (the design) -- and reported as such: the camera's position along a tube and its
angle about the tube's axis come from the mechanical design, not from the images.

Board pose starts: PnP on the corners' water rays through the housing at its start pose (``_board_pose_start``;
in air as a fallback). Solver: Levenberg-Marquardt on the reduced camera system (``problem.solve_blocks``),
a few camera unknowns and six per view, so hundreds of views take seconds.

Uncertainty: the covariance sigma^2 S^-1 of the estimated components at the solution (S = J^T J with the
board poses eliminated, sigma^2 from the residuals), carried to the reported Euler angles (about X, Y, Z
with R = Rz Ry Rx, degrees) and camera centre (mm) by a numerical Jacobian.

Which views determine the pose: see ``simulate.housing_views``. For a camera in a cylinder the angles are
the weak part (the pose shows only through the refraction pattern over the image); the back-projection
error is then nearly as efficient as the reprojection error (the maximum-likelihood cost for pixel noise),
whose refinement (``refine_reprojection``) changes the angles' spread by a few per cent.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import CalibrationError
from ..rig import Camera, Housing
from . import init as init_mod
from . import se3
from .boards import Board
from .intrinsics import HUBER_PX, MIN_VIEWS, Observations, rejection_summary, robust_outliers
from .problem import HOUSING_DOF, RefractiveProblem, housing_perturbation, solve
from ..progress import message
from .report import error_stats, view_table

# Estimated components of T_housing_cam per shape (indices into problem.HOUSING_DOF).
FREE_DOF = {"flat": (0, 1, 5), "dome": (3, 4, 5), "cylinder": (1, 2, 4, 5)}
CLOSED_CYLINDER_EXTRA_DOF = (3,)
# Below this distance from a cylinder's axis (as a fraction of the radius) the camera's angle about the
# axis is undefined and the gauge is fixed by the rotation instead.
ON_AXIS_FRACTION = 1e-3
# A housing calibration whose RMS back-projection error exceeds this (m) is reported as diverged.
DIVERGED_BACKPROJECTION_M = 0.05
DIVERGED_REPROJECTION_PX = 20.0
MM = 1e-3


@dataclasses.dataclass
class HousingCalibration:
    """Result of calibrate_housing. backprojection: (M, 2) metres in the board plane; reprojection:
    (M, 2) pixels (NaN where the projection through the housing fails)."""

    camera: Camera
    board: Board
    detections: list
    obs: Observations
    T_cam_board: np.ndarray
    backprojection: np.ndarray
    reprojection: np.ndarray
    outlier: np.ndarray
    euler_deg: np.ndarray
    centre_mm: np.ndarray
    std_euler_deg: np.ndarray
    std_centre_mm: np.ndarray
    gauge: list
    info: dict

    def summary(self) -> dict:
        bp = np.linalg.norm(self.backprojection, axis=1) / MM
        rp = np.linalg.norm(self.reprojection, axis=1)
        ok = ~self.outlier
        rp_ok = ok & np.isfinite(rp)
        return {
            "camera": self.camera.name,
            "housing": self.camera.housing.to_dict(),
            "rotation_xyz_deg": self.euler_deg, "rotation_std_deg": self.std_euler_deg,
            "centre_mm": self.centre_mm, "centre_std_mm": self.std_centre_mm,
            "gauge_fixed": self.gauge,
            "backprojection_error_mm": error_stats(bp[ok]),
            "reprojection_error_px": error_stats(rp[rp_ok]),
            "views": view_table(self.obs.names, self.obs.view, np.where(np.isfinite(rp), rp, 0.0), self.outlier),
            "views_backprojection_mm": view_table(self.obs.names, self.obs.view, bp, self.outlier),
            "rejected_views": [{"view": d.name, "reason": d.rejected} for d in self.detections if not d.ok],
            "outlier_corners": int(self.outlier.sum()),
            "T_cam_board": {n: T for n, T in zip(self.obs.names, self.T_cam_board)},
            **self.info,
        }


def free_dof(housing: Housing) -> tuple:
    dof = FREE_DOF[housing.shape]
    if housing.shape == "cylinder" and housing.half_length is not None:
        dof = tuple(sorted(dof + CLOSED_CYLINDER_EXTRA_DOF))
    return dof


def gauge_names(housing: Housing) -> list:
    return [HOUSING_DOF[k] for k in range(6) if k not in free_dof(housing)]


def _axis_rotation(axis: np.ndarray, phi: float) -> np.ndarray:
    return se3.exp_so3(axis * phi)


def _procrustes_angle(axis, R_est, R_ref) -> float:
    """phi maximising trace(R_ref^T Rot(axis, phi) R_est)."""
    M = R_est @ R_ref.T
    a = axis
    return math.atan2(float(np.trace(se3.skew(a) @ M)), float(np.trace(M) - a @ M @ a))


def regauge(housing: Housing, T_est: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """The pose equivalent to T_est (the same rays) whose unobservable components equal T_ref's."""
    ex, ez = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    T = T_est.copy()
    if housing.shape == "dome":
        S = T_ref[:3, :3] @ T_est[:3, :3].T
        return se3.pose(S, np.zeros(3)) @ T
    if housing.shape == "flat":
        phi = _procrustes_angle(ez, T_est[:3, :3], T_ref[:3, :3])
        T = se3.pose(_axis_rotation(ez, phi), np.zeros(3)) @ T
        T[0, 3], T[1, 3] = T_ref[0, 3], T_ref[1, 3]
        return T
    c_est, c_ref = T_est[:3, 3], T_ref[:3, 3]
    tiny = ON_AXIS_FRACTION * housing.inner_radius
    if math.hypot(c_est[1], c_est[2]) > tiny and math.hypot(c_ref[1], c_ref[2]) > tiny:
        # Rot_x(phi) turns the centre's angle atan2(z, y) about the axis by phi.
        phi = math.atan2(c_ref[2], c_ref[1]) - math.atan2(c_est[2], c_est[1])
    else:
        phi = _procrustes_angle(ex, T_est[:3, :3], T_ref[:3, :3])
    T = se3.pose(_axis_rotation(ex, phi), np.zeros(3)) @ T
    if housing.half_length is None:
        T[0, 3] = T_ref[0, 3]
    return T


def with_pose(housing: Housing, T_housing_cam: np.ndarray) -> Housing:
    return dataclasses.replace(housing, T_housing_cam=np.asarray(T_housing_cam, dtype=np.float64))


def parse_housing(text: str) -> Housing:
    """A housing from ``SHAPE:key=value,...``: keys inner_radius or distance, thickness, half_length (m),
    n_air, n_housing, n_water, rx, ry, rz (degrees, R = Rz Ry Rx), tx, ty, tz (camera centre in H, mm).
    Example: ``cylinder:inner_radius=0.046,thickness=0.004,n_housing=1.49,n_water=1.333,tz=35``."""
    shape, _, rest = text.partition(":")
    shape = shape.strip().lower()
    values = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, val = item.partition("=")
        if not eq:
            raise CalibrationError(f"housing spec {text!r}: {item!r} is not key=value")
        try:
            values[key.strip()] = float(val)
        except ValueError:
            raise CalibrationError(f"housing spec {text!r}: {key.strip()} must be a number, got {val!r}") from None
    pose_keys = ("rx", "ry", "rz", "tx", "ty", "tz")
    geometry = {k: v for k, v in values.items() if k not in pose_keys}
    known = {"inner_radius", "distance", "thickness", "half_length", "n_air", "n_housing", "n_water"}
    unknown = set(geometry) - known
    if unknown:
        raise CalibrationError(f"housing spec {text!r}: unknown keys {sorted(unknown)} (known: "
                               f"{', '.join(sorted(known | set(pose_keys)))})")
    R = se3.rotation_from_euler_xyz_deg([values.get(k, 0.0) for k in ("rx", "ry", "rz")])
    t = np.array([values.get(k, 0.0) for k in ("tx", "ty", "tz")]) * MM
    return Housing(shape=shape, T_housing_cam=se3.pose(R, t), **geometry)


def _pose_report(T: np.ndarray):
    return se3.euler_xyz_deg(T[:3, :3]), T[:3, 3] / MM


def calibrate_housing(camera: Camera, detections, board: Board, housing: Housing, *, gauge_reference=None,
                      refine_reprojection: bool = False, huber_px: float = HUBER_PX, remove_outliers: bool = True,
                      progress: bool = False, min_views: int = MIN_VIEWS) -> HousingCalibration:
    """Estimate T_housing_cam of ``camera`` (calibrated in air; its housing, if any, is ignored) from board
    detections through the housing. ``housing`` gives the shape, size, indices and the start pose;
    gauge_reference (4x4, default the start pose) supplies the unobservable components (see the module
    docstring)."""
    if camera.housing is not None:
        camera = dataclasses.replace(camera, housing=None)
    T_ref = housing.T_housing_cam.copy() if gauge_reference is None else np.asarray(gauge_reference, dtype=np.float64)
    usable = [d for d in detections if d.ok]
    if len(usable) < min_views:
        raise CalibrationError(f"housing calibration: only {len(usable)} usable board views, at least {min_views} "
                               f"needed{rejection_summary(detections)}")
    housed = dataclasses.replace(camera, housing=housing)
    starts = []
    for det in usable:
        T = _board_pose_start(housed, det, board)
        if T is None:
            det.rejected = "no board pose found through the housing at its start pose nor in air (PnP failed)"
        else:
            starts.append((det, T))
    if len(starts) < min_views:
        raise CalibrationError(f"housing calibration: only {len(starts)} views could be posed, at least {min_views} "
                               f"needed{rejection_summary(detections)}")
    used = [d for d, _ in starts]
    obs = Observations.from_detections(used, board)
    T_views = np.stack([T for _, T in starts])
    depth = float(np.median(np.linalg.norm(T_views[:, :3, 3], axis=1)))
    huber_m = huber_px * depth / float(camera.params[0])
    lens_fixed = np.zeros(len(camera.params), bool)
    dof = free_dof(housing)

    def run(cam, free, views, keep, residual, huber):
        problem = RefractiveProblem(cam, lens_fixed, free, views, obs.view[keep], obs.X[keep], obs.uv[keep], residual)
        sol = solve(problem, huber=huber, label=f"housing calibration ({residual})", progress=progress)
        cam2, views2 = problem.unpack(sol.x)
        if cam2 is None:
            raise CalibrationError("housing calibration diverged: the camera centre left the housing")
        return cam2, views2, sol, problem

    keep = np.ones(obs.view.size, bool)
    if progress:
        message(f"housing calibration: {len(used)} views, {obs.view.size} corners, estimating {', '.join(HOUSING_DOF[k] for k in dof)}")
    # Board poses with the housing at its start, then everything together.
    cam1, T_views, _, _ = run(housed, (), T_views, keep, "backprojection", huber_m)
    cam1, T_views, sol, problem = run(cam1, dof, T_views, keep, "backprojection", huber_m)
    bp = _backprojection(cam1, T_views, obs)
    outlier = ~np.all(np.isfinite(bp), axis=1)
    if remove_outliers:
        e = np.linalg.norm(np.where(np.isfinite(bp), bp, np.inf), axis=1)
        # The corner-error threshold in pixels, carried to metres at the views' depth.
        flagged = robust_outliers(e * float(camera.params[0]) / depth) | outlier
        if flagged.any() and (~flagged).sum() >= 8 * min_views:
            cam1, T_views, sol, problem = run(cam1, dof, T_views, ~flagged, "backprojection", huber_m)
            outlier = flagged
    residual_kind = "backprojection"
    if refine_reprojection:
        cam1, T_views, sol, problem = run(cam1, dof, T_views, ~outlier, "reprojection", huber_px)
        residual_kind = "reprojection"
    bp = _backprojection(cam1, T_views, obs)
    rp = _reprojection(cam1, T_views, obs)
    rms_bp = float(np.sqrt(np.nanmean(np.sum(bp[~outlier] ** 2, axis=1))))
    if not np.isfinite(rms_bp) or rms_bp > DIVERGED_BACKPROJECTION_M:
        raise CalibrationError(f"housing calibration diverged: RMS back-projection error {rms_bp / MM:.3g} mm "
                               f"(limit {DIVERGED_BACKPROJECTION_M / MM:g} mm); check the housing shape and size, "
                               "the start pose and the in-air calibration")
    T_est = cam1.housing.T_housing_cam
    T_final = regauge(housing, T_est, T_ref)
    final_housing = with_pose(housing, T_final)
    final = dataclasses.replace(camera, housing=final_housing)
    euler, centre = _pose_report(T_final)
    std_e, std_c = _uncertainty(problem, sol, housing, T_ref)
    info = {"residual": residual_kind, "estimated": [HOUSING_DOF[k] for k in dof],
            "gauge_reference": {"rotation_xyz_deg": se3.euler_xyz_deg(T_ref[:3, :3]), "centre_mm": T_ref[:3, 3] / MM},
            "start": {"rotation_xyz_deg": se3.euler_xyz_deg(housing.T_housing_cam[:3, :3]),
                      "centre_mm": housing.T_housing_cam[:3, 3] / MM},
            "solver": {"status": sol.status, "message": sol.message, "evaluations": sol.nfev, "cost": sol.cost}}
    return HousingCalibration(final, board, detections, obs, T_views, bp, rp, outlier, euler, centre, std_e, std_c,
                              gauge_names(housing), info)


def _board_pose_start(housed: Camera, det, board: Board):
    """A start for T_cam_board: PnP on the corners' water rays through the housing at its start pose, their
    directions taken as bearings from the camera centre (the rays leave the housing millimetres from it,
    the board is decimetres away); else PnP with the lens in air. None when both fail.

    Through the housing first: a cylinder's wall is a strong cylindrical lens, and a board that fills the
    image is tens of pixels from where the in-air model puts it at the image edges, past PnP's outlier
    threshold."""
    threshold = init_mod.RANSAC_THRESHOLD_PX / max(float(housed.params[0]), 1.0)
    _, d, ok = housed.unproject(det.corners)
    if ok.sum() >= 6:
        res = init_mod.pnp_bearings(d[ok], board.object_points[det.ids][ok], threshold, ransac=True)
        if res is not None and res[1].mean() * ok.mean() >= init_mod.MIN_INLIER_SHARE:
            return res[0]
    vp = init_mod.view_pose(housed.model, housed.params, housed.width, housed.height, det, board, ransac=True)
    if vp is None or vp.inliers.mean() < init_mod.MIN_INLIER_SHARE:
        return None
    return vp.T_cam_board


def _backprojection(cam: Camera, T_cam_board, obs: Observations) -> np.ndarray:
    """(M, 2) back-projection residuals (m; NaN where the ray fails or misses the board plane)."""
    o, d, ok = cam.unproject(obs.uv)
    R = T_cam_board[obs.view, :3, :3]
    t = T_cam_board[obs.view, :3, 3]
    ob = np.einsum("mji,mj->mi", R, o - t)
    db = np.einsum("mji,mj->mi", R, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -ob[:, 2] / db[:, 2]
    out = ob[:, :2] + s[:, None] * db[:, :2] - obs.X[:, :2]
    out[~(ok & (s > 0))] = np.nan
    return out


def _reprojection(cam: Camera, T_cam_board, obs: Observations) -> np.ndarray:
    P = np.einsum("mij,mj->mi", T_cam_board[obs.view, :3, :3], obs.X) + T_cam_board[obs.view, :3, 3]
    uv, ok = cam.project(P)
    out = uv - obs.uv
    out[~ok] = np.nan
    return out


def _uncertainty(problem: RefractiveProblem, sol, housing: Housing, T_ref):
    """Standard deviations of the reported Euler angles (deg) and centre (mm); zero for gauge components.

    The covariance of the camera unknowns is sigma^2 S^-1, S = J^T W J with the board poses eliminated
    (the Schur complement, ``BlockNormalEquations.shared_information``), sigma^2 = |r|^2 / (m - n)."""
    r = sol.residuals
    m, n = r.size, problem.n
    if m <= n:
        return np.full(3, np.nan), np.full(3, np.nan)
    sigma2 = float(r @ r) / (m - n)
    try:
        cov = sigma2 * np.linalg.pinv(sol.normal.shared_information())
    except np.linalg.LinAlgError:
        return np.full(3, np.nan), np.full(3, np.nan)
    a, b = problem.n_lens, problem.view_offset
    C = cov[a:b, a:b]
    x = sol.x[a:b]
    free = problem.housing_free

    def report(xh):
        delta = np.zeros(6)
        delta[free] = xh
        T = regauge(housing, housing_perturbation(delta) @ problem.T_housing_cam0, T_ref)
        e, c = _pose_report(T)
        return np.concatenate([e, c])

    h = 1e-7
    G = np.zeros((6, x.size))
    for j in range(x.size):
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        G[:, j] = (report(xp) - report(xm)) / (2 * h)
    std = np.sqrt(np.maximum(np.diag(G @ C @ G.T), 0.0))
    return std[:3], std[3:]


@dataclasses.dataclass
class LensThroughHousing:
    """Result of calibrate_lens_through_housing: the camera (lens refitted, housing as given), board poses,
    reprojection residuals (M, 2) px of obs."""

    camera: Camera
    obs: Observations
    T_cam_board: np.ndarray
    residuals: np.ndarray
    info: dict

    @property
    def stats(self) -> dict:
        e = np.linalg.norm(self.residuals, axis=1)
        return error_stats(e[np.isfinite(e)])


def calibrate_lens_through_housing(camera: Camera, detections, board: Board, T_cam_board, *, fixed=(),
                                   huber_px: float = HUBER_PX, progress: bool = False) -> LensThroughHousing:
    """Refit the lens parameters (and board poses) of a housed camera whose housing is known, by the
    reprojection error through the housing: the exact physical model of a lens behind a port. The camera's
    lens parameters and T_cam_board ((V, 4, 4), one per usable detection) are the start."""
    from .intrinsics import free_mask

    if camera.housing is None:
        raise CalibrationError(f"camera {camera.name!r} has no housing")
    used = [d for d in detections if d.ok]
    T_cam_board = np.asarray(T_cam_board, dtype=np.float64)
    if len(used) != T_cam_board.shape[0]:
        raise CalibrationError(f"{len(used)} usable views but {T_cam_board.shape[0]} board poses")
    obs = Observations.from_detections(used, board)
    problem = RefractiveProblem(camera, free_mask(camera.model, fixed), (), T_cam_board, obs.view, obs.X, obs.uv,
                                "reprojection")
    sol = solve(problem, huber=huber_px, label=f"calibrating {camera.name} through its housing", progress=progress)
    cam, T = problem.unpack(sol.x)
    if cam is None:
        raise CalibrationError("lens calibration through the housing diverged")
    return LensThroughHousing(cam, obs, T, _reprojection(cam, T, obs),
                              {"solver": {"status": sol.status, "evaluations": sol.nfev, "cost": sol.cost}})
