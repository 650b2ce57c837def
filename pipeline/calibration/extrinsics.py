"""Rig calibration: all cameras' intrinsics and poses T_rig_cam, jointly, from board placements ("frames")
seen by several cameras at once (neighbouring uwa360 cameras overlap by a wide margin).

Steps:
1. each camera alone (``intrinsics.calibrate_camera``): intrinsics and a board pose per view;
2. for each pair of cameras, T_ci_cj from the frames both see (T_ci_board inv(T_cj_board)), a consensus
   over frames (a chessboard's corner order is ambiguous up to the board's symmetry -- half a turn -- so
   each frame's estimate is tried under each symmetry and the largest agreeing set is averaged);
3. a maximum spanning tree of the camera graph (weights: agreeing frames) from the reference camera chains
   the pair poses into T_ref_cam for every camera;
4. each frame's board pose in the rig frame from the cameras that see it (labels made consistent);
5. one joint Huber-robust least-squares problem over every camera's intrinsics, every non-reference
   T_cam_rig and every T_rig_board (``problem.AirProblem``), then one outlier pass and a final solve.

The rig frame is the reference camera's frame, or, given a design rig (``rig_init``), the design's rig
frame placed through the reference camera's design pose.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import CalibrationError
from ..rig import Camera, Rig
from . import se3
from .boards import Board
from .intrinsics import (DIVERGED_RMS_PX, HUBER_PX, MIN_VIEWS, bound_warnings, calibrate_camera, free_mask,
                         robust_outliers)
from .problem import AirProblem, Lens, solve
from ..progress import message
from .report import error_stats, view_table

# Two frame estimates of a camera pair's relative pose agree within this rotation and translation (the
# latter relative to the board's size plus an absolute floor).
AGREE_DEG = 5.0
AGREE_REL = 0.25
AGREE_FLOOR_M = 0.02


@dataclasses.dataclass
class RigCalibration:
    """Result of calibrate_rig. obs_*: (M,) stacked corners of all cameras; residuals (M, 2) px."""

    rig: Rig
    board: Board
    singles: list  # CameraCalibration per camera (each camera alone, the starting point)
    frames: list
    T_rig_board: np.ndarray
    obs_cam: np.ndarray
    obs_frame: np.ndarray
    obs_ids: np.ndarray
    obs_uv: np.ndarray
    residuals: np.ndarray
    outlier: np.ndarray
    info: dict

    @property
    def errors(self) -> np.ndarray:
        return np.linalg.norm(self.residuals, axis=1)

    def camera_stats(self, c: int) -> dict:
        sel = (self.obs_cam == c) & ~self.outlier
        return error_stats(self.errors[sel])

    def camera_views(self, c: int) -> list:
        sel = self.obs_cam == c
        return view_table(self.frames, self.obs_frame[sel], self.errors[sel], self.outlier[sel])

    def summary(self) -> dict:
        cams = []
        for c, cam in enumerate(self.rig.cameras):
            views = [v for v in self.camera_views(c) if v["n"] or v["outlier_corners"]]
            cams.append({"camera": cam.name, "model": cam.model, "params": cam.param_dict,
                         "resolution": [cam.width, cam.height], "T_rig_cam": cam.T_rig_cam,
                         "error_px": self.camera_stats(c), "views": views,
                         "single_camera_error_px": self.singles[c].stats,
                         "rejected_views": [{"view": d.name, "reason": d.rejected}
                                            for d in self.singles[c].detections if not d.ok]})
        return {"cameras": cams, "error_px": error_stats(self.errors[~self.outlier]),
                "frames": len(self.frames), "outlier_corners": int(self.outlier.sum()),
                "T_rig_board": {n: T for n, T in zip(self.frames, self.T_rig_board)}, **self.info}


def symmetry_motions(board: Board) -> list:
    """For each id permutation p of board.symmetries, the board-frame 4x4 motion M with M X_i = X_p[i]."""
    X = board.object_points
    out = []
    for p in board.symmetries:
        Y = X[p]
        mx, my = X.mean(axis=0), Y.mean(axis=0)
        U, _, Vt = np.linalg.svd((Y - my).T @ (X - mx))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
        R = U @ D @ Vt
        out.append(se3.pose(R, my - R @ mx))
    return out


def _agree(Ta, Tb, tol_m) -> bool:
    return (se3.rotation_angle_deg(Ta[:3, :3], Tb[:3, :3]) < AGREE_DEG
            and np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) < tol_m)


def _pair_pose(Ti: dict, Tj: dict, motions, tol_m):
    """Consensus T_ci_cj over shared frames; returns (T, support, {frame: k}) or None."""
    shared = sorted(set(Ti) & set(Tj))
    if not shared:
        return None
    cands = {(f, k): Ti[f] @ M @ se3.inv(Tj[f]) for f in shared for k, M in enumerate(motions)}
    best = None
    for key, T in cands.items():
        chosen = {}
        for f in shared:
            ks = [k for k in range(len(motions)) if _agree(cands[(f, k)], T, tol_m)]
            if ks:
                chosen[f] = min(ks, key=lambda k: se3.rotation_angle_deg(cands[(f, k)][:3, :3], T[:3, :3]))
        if best is None or len(chosen) > len(best[1]):
            best = (T, chosen)
    T, chosen = best
    mean = se3.mean_pose([cands[(f, k)] for f, k in chosen.items()])
    return mean, len(chosen), chosen


def calibrate_rig(detections: dict, board: Board, model, *, reference: int = 0, huber_px: float = HUBER_PX,
                  rig_init: Rig | None = None, ts_search: str = "sides", progress: bool = False,
                  min_views: int = MIN_VIEWS, name: str = "rig") -> RigCalibration:
    """Calibrate a rig. detections: {camera name: {frame name: Detection}} (same frame name = same instant);
    model: one model name for all cameras or a list (one per camera, in the dict's order)."""
    names = list(detections)
    if len(names) < 2:
        raise CalibrationError(f"a rig calibration needs at least two cameras, got {len(names)} ({', '.join(names)})")
    models = [model] * len(names) if isinstance(model, str) else list(model)
    if len(models) != len(names):
        raise CalibrationError(f"{len(models)} models given for {len(names)} cameras")
    if not 0 <= reference < len(names):
        raise CalibrationError(f"reference camera index {reference} out of range (0..{len(names) - 1})")
    # Frames are named by their keys (the same key in two cameras is one instant).
    detections = {c: {f: dataclasses.replace(d, name=f) for f, d in detections[c].items()} for c in names}
    # 1. Each camera alone.
    singles = []
    for c, cam_name in enumerate(names):
        if progress:
            message(f"calibrating {cam_name} ({models[c]}) alone ({c + 1}/{len(names)})")
        singles.append(calibrate_camera(list(detections[cam_name].values()), board, models[c], name=cam_name,
                                        huber_px=huber_px, ts_search=ts_search, min_views=min_views))
    poses = [{n: T for n, T in zip(s.obs.names, s.T_cam_board)} for s in singles]
    motions = symmetry_motions(board)
    tol_m = AGREE_REL * board.extent + AGREE_FLOOR_M
    # 2. Pairwise relative poses.
    pairs = {}
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            res = _pair_pose(poses[i], poses[j], motions, tol_m)
            if res is not None:
                pairs[(i, j)] = res
                pairs[(j, i)] = (se3.inv(res[0]), res[1], res[2])
    # 3. Maximum spanning tree from the reference (Prim).
    T_ref_cam = {reference: np.eye(4)}
    tree = []
    while len(T_ref_cam) < len(names):
        best = None
        for (i, j), (T_ij, support, _) in pairs.items():
            if i in T_ref_cam and j not in T_ref_cam and (best is None or support > best[2]):
                best = (i, j, support, T_ij)
        if best is None:
            missing = [names[c] for c in range(len(names)) if c not in T_ref_cam]
            raise CalibrationError(
                f"cameras {', '.join(missing)} share no board view with {names[reference]} or the cameras linked "
                "to it: record frames in which the board is seen by neighbouring cameras at the same time")
        i, j, support, T_ij = best
        T_ref_cam[j] = T_ref_cam[i] @ T_ij
        tree.append({"from": names[i], "to": names[j], "frames": int(support)})
    T_rig_ref = np.eye(4)
    if rig_init is not None:
        T_rig_ref = rig_init.cameras[reference].T_rig_cam.copy()
    T_rig_cam = [T_rig_ref @ T_ref_cam[c] for c in range(len(names))]
    # 4. Frames in the rig frame, with consistent corner labels.
    frames = sorted(set().union(*[set(p) for p in poses]))
    frame_index = {f: k for k, f in enumerate(frames)}
    T_rig_board = []
    obs_cam, obs_frame, obs_ids, obs_uv = [], [], [], []
    for f in frames:
        seen = [c for c in range(len(names)) if f in poses[c]]
        ref = seen[0]
        T_ref = T_rig_cam[ref] @ poses[ref][f]
        estimates = []
        for c in seen:
            T_c = T_rig_cam[c] @ poses[c][f]
            k = min(range(len(motions)), key=lambda k: se3.rotation_angle_deg(
                (T_c @ se3.inv(motions[k]))[:3, :3], T_ref[:3, :3]))
            estimates.append(T_c @ se3.inv(motions[k]))
            det = detections[names[c]][f]
            obs_cam.append(np.full(det.n, c))
            obs_frame.append(np.full(det.n, frame_index[f]))
            obs_ids.append(board.symmetries[k][det.ids])
            obs_uv.append(det.corners)
        T_rig_board.append(se3.mean_pose(estimates))
    obs_cam = np.concatenate(obs_cam)
    obs_frame = np.concatenate(obs_frame)
    obs_ids = np.concatenate(obs_ids)
    obs_uv = np.concatenate(obs_uv)
    T_rig_board = np.stack(T_rig_board)
    # 5. Joint refinement.
    lenses = [Lens(m, s.camera.params.copy(), s.camera.width, s.camera.height, free_mask(m))
              for m, s in zip(models, singles)]
    T_cam_rig0 = [se3.inv(T) for T in T_rig_cam]
    ext_free = [c != reference for c in range(len(names))]

    def joint(keep, lenses, T_cam_rig0, T_rig_board):
        problem = AirProblem(lenses, T_cam_rig0, ext_free, T_rig_board, obs_cam[keep], obs_frame[keep],
                             board.object_points[obs_ids[keep]], obs_uv[keep])
        sol = solve(problem, huber=huber_px, label="calibrating the rig", progress=progress)
        params, T_cam_rig, T_rb = problem.unpack(sol.x)
        return params, T_cam_rig, T_rb, sol

    if progress:
        message(f"joint optimisation: {len(names)} cameras, {len(frames)} frames, {obs_uv.shape[0]} corners")
    keep = np.ones(obs_uv.shape[0], bool)
    params, T_cam_rig, T_rb, sol = joint(keep, lenses, T_cam_rig0, T_rig_board)
    r, valid = _residuals(lenses, params, T_cam_rig, T_rb, obs_cam, obs_frame, board.object_points[obs_ids], obs_uv)
    outlier = ~valid
    flagged = robust_outliers(np.where(valid, np.linalg.norm(r, axis=1), np.inf)) | ~valid
    if flagged.any() and (~flagged).sum() > 0:
        lenses2 = [Lens(L.model, p, L.width, L.height, L.free) for L, p in zip(lenses, params)]
        params, T_cam_rig, T_rb, sol = joint(~flagged, lenses2, list(T_cam_rig), T_rb)
        r, valid = _residuals(lenses, params, T_cam_rig, T_rb, obs_cam, obs_frame, board.object_points[obs_ids], obs_uv)
        outlier = flagged | ~valid
    rms = float(np.sqrt(np.mean(np.sum(r[~outlier] ** 2, axis=1))))
    if not np.isfinite(rms) or rms > DIVERGED_RMS_PX:
        raise CalibrationError(f"rig: the joint optimisation diverged (RMS reprojection error {rms:.3g} px, limit "
                               f"{DIVERGED_RMS_PX} px); check that frames with the same name were taken at the same "
                               "instant by every camera")
    warns = [w for m, p in zip(models, params) for w in bound_warnings(m, p)]
    if not sol.converged:
        warns.append(f"the joint optimisation stopped after {sol.nfev} evaluations before meeting its tolerances")
    T_rig_cam_final = [se3.inv(T) for T in T_cam_rig]
    cameras = [Camera(model=m, params=p, width=s.camera.width, height=s.camera.height, T_rig_cam=T, name=n)
               for m, p, s, T, n in zip(models, params, singles, T_rig_cam_final, names)]
    rig = Rig(cameras, name=name)
    info = {"reference_camera": names[reference], "spanning_tree": tree,
            "solver": {"status": sol.status, "message": sol.message, "evaluations": sol.nfev, "cost": sol.cost,
                       "huber_px": huber_px},
            "warnings": warns}
    return RigCalibration(rig, board, singles, frames, T_rb, obs_cam, obs_frame, obs_ids, obs_uv, r, outlier, info)


def _residuals(lenses, params, T_cam_rig, T_rig_board, obs_cam, obs_frame, X, uv):
    fixed = [Lens(L.model, p, L.width, L.height, np.zeros(len(p), bool)) for L, p in zip(lenses, params)]
    problem = AirProblem(fixed, list(T_cam_rig), [False] * len(fixed), T_rig_board, obs_cam, obs_frame, X, uv)
    return problem.pixel_residuals(problem.x0)


__all__ = ["RigCalibration", "calibrate_rig", "symmetry_motions"]
