"""Intrinsic calibration of one camera: models "ds", "ts", "kb4" and "pinhole" (radial-tangential).

Steps: initialisation without a user guess and RANSAC PnP poses (``init``), then Huber-robust nonlinear
least squares over the intrinsics and all board poses (``problem.AirProblem``, ``problem.solve``), then
one pass that leaves out corners whose error is far beyond the rest (bad detections) and solves again.

Triple Sphere contains Double Sphere (lambda = 0, f_TS = f_DS / (1 - alpha)), so a TS fit starts from the
DS optimum: TS can then never end worse than DS because of a poor start. Its cost has several local minima
along a nearly flat valley in (f, xi, lambda, alpha) -- with 0.2 px corner noise the TS parameters are
not identifiable beyond the DS ones at all, while on exact data the minima differ by 1e-5 px -- so further
starts on both sides of lambda = 0 are tried, or a profile over lambda (``ts_search``). (From the generic
seed TS often crawls: where xi is near 0, as on the GoPro set, the TS columns of xi and lambda coincide.)

Views whose corners do not agree with the seed model (far off axis on a 220-degree lens the seed can be
degrees off) are not rejected at once: they are posed again with the refined model and added.

Errors reach the user as CalibrationError: too few usable views (with each rejected view's reason), an
optimisation that diverges (RMS above DIVERGED_RMS_PX or non-finite), or parameters stuck on a bound.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from ..errors import CalibrationError
from ..rig import Camera
from . import init as init_mod
from .boards import Board
from .problem import AirProblem, Lens, lens_bounds, solve
from ..progress import message
from .report import error_stats, view_table

MODELS = ("ds", "ts", "kb4", "pinhole")
MIN_VIEWS = 3
# Huber threshold of the reprojection residuals (px): corners within it count quadratically. Detected
# corners of a good board are accurate to well under a pixel, so only bad detections reach the linear part.
HUBER_PX = 2.0
# Corners with an error beyond max(OUTLIER_CORNER_MIN_PX, OUTLIER_SIGMAS * sigma) are left out and the
# problem solved again; sigma from the median error (for 2-D Gaussian noise the median of |e| is 1.1774
# sigma).
OUTLIER_CORNER_MIN_PX = 3.0
OUTLIER_SIGMAS = 5.0
RAYLEIGH_MEDIAN = 1.1774
# A calibration whose RMS error is above this is reported as diverged, not returned.
DIVERGED_RMS_PX = 10.0
# Triple Sphere starts besides the DS optimum: lambda on either side (xi moved to keep xi + lambda), or a
# profile over lambda in steps of TS_PROFILE_STEP out to +-TS_PROFILE_MAX, polishing the lowest minima.
TS_SEARCHES = ("ds", "sides", "profile")
TS_SIDE_START = 0.1
TS_RACE_EVALUATIONS = 40
TS_RACE_MARGIN = 1e-3
TS_PROFILE_STEP = 0.05
TS_PROFILE_MAX = 0.5
TS_PROFILE_POLISH = 3


@dataclasses.dataclass
class Observations:
    """Corners of the used views, stacked: view (M,) index into names, ids (M,), X (M, 3), uv (M, 2)."""

    names: list
    view: np.ndarray
    ids: np.ndarray
    X: np.ndarray
    uv: np.ndarray

    @classmethod
    def from_detections(cls, detections, board: Board) -> "Observations":
        names, view, ids, uv = [], [], [], []
        for k, det in enumerate(detections):
            names.append(det.name)
            view.append(np.full(det.n, k))
            ids.append(det.ids)
            uv.append(det.corners)
        ids = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        return cls(names, np.concatenate(view) if view else np.zeros(0, np.int64), ids,
                   board.object_points[ids], np.concatenate(uv) if uv else np.zeros((0, 2)))

    def subset(self, keep) -> "Observations":
        return Observations(self.names, self.view[keep], self.ids[keep], self.X[keep], self.uv[keep])


@dataclasses.dataclass
class CameraCalibration:
    """Result of calibrate_camera. T_cam_board: (V, 4, 4) for the used views (names in obs.names);
    residuals: (M, 2) px for every corner of obs (outlier corners included, flagged in ``outlier``)."""

    camera: Camera
    board: Board
    detections: list
    obs: Observations
    T_cam_board: np.ndarray
    residuals: np.ndarray
    outlier: np.ndarray
    info: dict

    @property
    def errors(self) -> np.ndarray:
        return np.linalg.norm(self.residuals, axis=1)

    @property
    def stats(self) -> dict:
        return error_stats(self.errors[~self.outlier])

    @property
    def views(self) -> list:
        return view_table(self.obs.names, self.obs.view, self.errors, self.outlier)

    def summary(self) -> dict:
        return {
            "camera": self.camera.name,
            "model": self.camera.model,
            "params": self.camera.param_dict,
            "resolution": [self.camera.width, self.camera.height],
            "error_px": self.stats,
            "views": self.views,
            "rejected_views": [{"view": d.name, "reason": d.rejected} for d in self.detections if not d.ok],
            "outlier_corners": int(self.outlier.sum()),
            "corners_used": int((~self.outlier).sum()),
            "T_cam_board": {n: T for n, T in zip(self.obs.names, self.T_cam_board)},
            **self.info,
        }


def free_mask(model: str, fixed=()) -> np.ndarray:
    """(n,) bool: the model's parameters to estimate (all but the names in ``fixed``)."""
    from uwkernels import lens as lens_mod

    names = lens_mod.MODELS[model].PARAM_NAMES
    unknown = set(fixed) - set(names)
    if unknown:
        raise CalibrationError(f"model {model!r} has no parameters {sorted(unknown)} (it has {', '.join(names)})")
    return np.array([n not in fixed for n in names])


def image_size(detections) -> tuple[int, int]:
    sizes = {d.image_size for d in detections if d.image_size != (0, 0)}
    if not sizes:
        raise CalibrationError("no readable images: the image size is unknown")
    if len(sizes) > 1:
        raise CalibrationError(f"the views have different image sizes {sorted(sizes)}")
    return sizes.pop()


def rejection_summary(detections) -> str:
    bad = [d for d in detections if not d.ok]
    if not bad:
        return ""
    lines = [f"  {d.name}: {d.rejected}" for d in bad[:20]]
    if len(bad) > 20:
        lines.append(f"  ... and {len(bad) - 20} more")
    return "\nrejected views:\n" + "\n".join(lines)


def _check_model(model: str) -> None:
    if model not in MODELS:
        raise CalibrationError(f"unknown lens model {model!r} for calibration; choose one of {', '.join(MODELS)}")


def robust_outliers(errors: np.ndarray) -> np.ndarray:
    """(M,) bool: corners whose error is far beyond the others (see OUTLIER_SIGMAS)."""
    if errors.size == 0:
        return np.zeros(0, bool)
    sigma = float(np.median(errors)) / RAYLEIGH_MEDIAN
    return errors > max(OUTLIER_CORNER_MIN_PX, OUTLIER_SIGMAS * sigma)


def _solve_single(model, params, free, width, height, obs: Observations, T_cam_board, huber, label, progress,
                  max_evaluations=None):
    lens = Lens(model, np.asarray(params, dtype=np.float64), width, height, free)
    problem = AirProblem([lens], [np.eye(4)], [False], T_cam_board, np.zeros(obs.view.size, np.int64), obs.view,
                         obs.X, obs.uv)
    kwargs = {} if max_evaluations is None else {"max_evaluations": max_evaluations}
    sol = solve(problem, huber=huber, label=label, progress=progress, **kwargs)
    p, _, T_rig_board = problem.unpack(sol.x)
    r, valid = problem.pixel_residuals(sol.x)
    return p[0], T_rig_board, r, valid, sol


def bound_warnings(model: str, params) -> list:
    """Parameters within a hair of their bounds: the model probably does not suit the lens."""
    from uwkernels import lens as lens_mod

    lo, hi = lens_bounds(model, len(params))
    names = lens_mod.MODELS[model].PARAM_NAMES
    out = []
    for n, v, a, b in zip(names, params, lo, hi):
        if (np.isfinite(a) and v - a < 1e-4 * max(1.0, abs(a))) or (np.isfinite(b) and b - v < 1e-4 * max(1.0, abs(b))):
            out.append(f"{model} parameter {n} = {v:.6g} is at its bound: the model may not suit this lens")
    return out


def calibrate_camera(detections, board: Board, model: str, *, name: str = "cam0", fixed=(), huber_px: float = HUBER_PX,
                     remove_outliers: bool = True, ts_search: str = "sides", progress: bool = False,
                     min_views: int = MIN_VIEWS) -> CameraCalibration:
    """Calibrate one camera's intrinsics from board detections (list of Detection, rejected ones kept).

    model: "ds", "ts", "kb4" or "pinhole"; fixed: parameter names held at their initial values.
    ts_search (Triple Sphere only): "ds" starts TS at the DS optimum only; "sides" (default) also from
    lambda = +-TS_SIDE_START on either side of it; "profile" scans lambda (see ``_ts_profile``) -- slower,
    for exact data where the TS parameters themselves are wanted.
    Returns a CameraCalibration; rejected views keep their reasons in ``detections``.
    """
    _check_model(model)
    if ts_search not in TS_SEARCHES:
        raise CalibrationError(f"unknown ts_search {ts_search!r}; choose one of {', '.join(TS_SEARCHES)}")
    width, height = image_size(detections)
    free = free_mask(model, fixed)
    usable = [d for d in detections if d.ok]
    if len(usable) < min_views:
        raise CalibrationError(f"camera {name!r}: only {len(usable)} usable board views, at least {min_views} "
                               f"needed{rejection_summary(detections)}")
    label = f"calibrating {name} ({model})"
    if model == "ts":
        ds = calibrate_camera(detections, board, "ds", name=name, huber_px=huber_px, remove_outliers=False,
                              progress=progress, min_views=min_views)
        obs = ds.obs
        params0 = init_mod.ts_from_ds(ds.camera.params)
        init_info = {"source": "the double sphere optimum (lambda = 0, f_TS = f_DS / (1 - alpha))",
                     "double_sphere": ds.info["initialisation"], "double_sphere_cost": ds.info["solver"]["cost"]}
        p, T, r, valid, sol, starts = _ts_fit(ds, params0, free, width, height, huber_px, label, progress, ts_search)
        init_info["starts"] = starts
    else:
        params0, init_info = init_mod.initial_intrinsics(model, usable, board, width, height)
        poses = init_mod.initial_poses(model, params0, width, height, detections, board, defer=True)
        first = [(d, vp) for d, vp in zip(detections, poses) if d.ok and vp is not None and not vp.deferred]
        deferred = [(d, vp) for d, vp in zip(detections, poses) if d.ok and vp is not None and vp.deferred]
        if len(first) < min_views:
            # Too few views agree with the seed alone: start from all posed views.
            first, deferred = first + deferred, []
        if len(first) < min_views:
            raise CalibrationError(f"camera {name!r}: only {len(first)} views could be posed, at least {min_views} "
                                   f"needed{rejection_summary(detections)}")
        obs = Observations.from_detections([d for d, _ in first], board)
        T0 = np.stack([vp.T_cam_board for _, vp in first])
        p, T, r, valid, sol = _solve_single(model, params0, free, width, height, obs, T0, huber_px, label, progress)
        if deferred:
            # Views whose corners disagreed with the seed model (typically far off axis on a wide lens) are
            # posed again with the refined model; only those that still disagree are rejected.
            again = []
            for d, _ in deferred:
                vp = init_mod.view_pose(model, p, width, height, d, board, ransac=True)
                if vp is None or vp.inliers.mean() < init_mod.MIN_INLIER_SHARE:
                    n_in = 0 if vp is None else int(vp.inliers.sum())
                    d.rejected = (f"only {n_in} of {d.n} corners agree with one board pose "
                                  "(bad detection or wrong board spec)")
                else:
                    again.append((d, vp))
            if again:
                used = [d for d, _ in first] + [d for d, _ in again]
                obs = Observations.from_detections(used, board)
                T0 = np.concatenate([T, np.stack([vp.T_cam_board for _, vp in again])])
                p, T, r, valid, sol = _solve_single(model, p, free, width, height, obs, T0, huber_px, label, progress)
    outlier = ~valid
    errors = np.linalg.norm(r, axis=1)
    if remove_outliers:
        flagged = robust_outliers(np.where(valid, errors, np.inf)) | ~valid
        if flagged.any() and (~flagged).sum() >= 4 * min_views:
            keep = ~flagged
            p, T, _, _, sol = _solve_single(model, p, free, width, height, obs.subset(keep), T, huber_px, label,
                                            progress)
            # Residuals of every corner (left-out ones too) at the final parameters.
            r, valid = _residuals_at(model, p, width, height, obs, T)
            outlier = flagged
    rms = float(np.sqrt(np.mean(np.sum(r[~outlier] ** 2, axis=1)))) if (~outlier).any() else np.inf
    if not np.isfinite(rms) or rms > DIVERGED_RMS_PX:
        raise CalibrationError(
            f"camera {name!r} ({model}): the optimisation diverged (RMS reprojection error {rms:.3g} px after "
            f"{sol.nfev} evaluations, limit {DIVERGED_RMS_PX} px). Check the board spec (inner-corner counts and "
            f"square size), that the model suits the lens, and the rejected views.{rejection_summary(detections)}"
        )
    warns = bound_warnings(model, p)
    if not sol.converged:
        warns.append(f"the optimisation stopped after {sol.nfev} evaluations before meeting its tolerances")
    for w in warns:
        warnings.warn(f"camera {name!r}: {w}", stacklevel=2)
        if progress:
            message(f"warning: camera {name!r}: {w}")
    camera = Camera(model=model, params=p, width=width, height=height, name=name)
    info = {"initialisation": {**init_info, "params": dict(zip(camera.param_dict, params0.tolist()))},
            "solver": {"status": sol.status, "message": sol.message, "evaluations": sol.nfev, "cost": sol.cost,
                       "huber_px": huber_px},
            "warnings": warns}
    return CameraCalibration(camera, board, detections, obs, T, r, outlier, info)


def _shift_lambda(params, lam) -> np.ndarray:
    """TS parameters with lambda set to lam and xi moved so that xi + lambda, the first-order total shift
    of the two spheres, stays the same."""
    p = np.array(params, dtype=np.float64)
    p[4] = float(np.clip(p[4] + p[5] - lam, -0.95, 0.95))
    p[5] = lam
    return p


def _ts_fit(ds: CameraCalibration, params0, free, width, height, huber_px, label, progress, search):
    """Fit TS to the DS calibration's corners, from the DS optimum and (see calibrate_camera) further starts.

    The TS cost has several local minima along a nearly flat valley (xi, lambda and alpha trade off against
    f); the DS optimum lies on a ridge between the lambda < 0 and lambda > 0 sides. Returns the best
    solution and the list of starts tried with their costs.
    """
    obs = ds.obs
    runs = []

    def run(start, T_start, free_mask, tag, max_evaluations=None):
        out = _solve_single("ts", start, free_mask, width, height, obs, T_start, huber_px, label, progress,
                            max_evaluations)
        runs.append({"start": tag, "lambda_start": float(start[5]), "cost": out[4].cost, "evaluations": out[4].nfev})
        return out

    best = run(params0, ds.T_cam_board, free, "double sphere optimum")
    candidates = [best]
    if free[5] and search == "sides":
        for lam in (-TS_SIDE_START, TS_SIDE_START):
            # A race: a side start runs on to convergence only if it has beaten the DS-start solution by
            # TS_RACE_MARGIN within TS_RACE_EVALUATIONS evaluations (on noisy data they tie and stop early).
            out = run(_shift_lambda(params0, lam), ds.T_cam_board, free, f"lambda {lam:+g}", TS_RACE_EVALUATIONS)
            if out[4].cost < best[4].cost * (1.0 - TS_RACE_MARGIN) and not out[4].converged:
                out = run(out[0], out[1], free, f"lambda {lam:+g}, continued")
            candidates.append(out)
    elif free[5] and search == "profile":
        candidates += _ts_profile(params0, ds.T_cam_board, free, run)
    best = min(candidates, key=lambda c: c[4].cost)
    return (*best, runs)


def _ts_profile(params0, T0, free, run):
    """Profile search over lambda: fixed-lambda fits on a grid from 0 outwards (each started from its
    neighbour's optimum), then free fits from the TS_PROFILE_POLISH lowest local minima of the profile."""
    fixed = free.copy()
    fixed[5] = False
    profile = {}
    for direction in (1.0, -1.0):
        p, T = params0.copy(), T0
        for k in range(0 if direction > 0 else 1, int(round(TS_PROFILE_MAX / TS_PROFILE_STEP)) + 1):
            lam = direction * k * TS_PROFILE_STEP
            start = _shift_lambda(p, lam)
            out = run(start, T, fixed, f"profile lambda {lam:+.3g}")
            p, T = out[0], out[1]
            profile[lam] = (out[4].cost, p, T)
    keys = sorted(profile)
    costs = np.array([profile[k][0] for k in keys])
    minima = [i for i in range(len(keys)) if (i == 0 or costs[i] <= costs[i - 1])
              and (i == len(keys) - 1 or costs[i] <= costs[i + 1])]
    minima = sorted(minima, key=lambda i: costs[i])[:TS_PROFILE_POLISH]
    return [run(profile[keys[i]][1], profile[keys[i]][2], free, f"from profile minimum lambda {keys[i]:+.3g}")
            for i in minima]


def _residuals_at(model, params, width, height, obs: Observations, T_cam_board):
    lens = Lens(model, np.asarray(params, dtype=np.float64), width, height, np.zeros(len(params), bool))
    problem = AirProblem([lens], [np.eye(4)], [False], T_cam_board, np.zeros(obs.view.size, np.int64), obs.view,
                         obs.X, obs.uv)
    return problem.pixel_residuals(problem.x0)


def reprojection_errors(camera: Camera, T_cam_board, obs: Observations):
    """(M, 2) residuals (px) and (M,) validity of observations under a camera (its housing included)."""
    P = np.einsum("mij,mj->mi", T_cam_board[obs.view, :3, :3], obs.X) + T_cam_board[obs.view, :3, 3]
    uv, ok = camera.project(P)
    return uv - obs.uv, ok


__all__ = ["CameraCalibration", "Observations", "calibrate_camera", "MODELS"]
