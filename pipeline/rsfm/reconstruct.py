"""Orchestration: two-view and incremental multi-view refractive reconstruction, from rays or from images.

From rays (no images; tests and synthetic studies):

- ``incremental(frames, tracks, threshold)``: frames are ``FrameRays`` (the water rays of each frame's
  keypoints), tracks a (T, F) table of keypoint indices (-1 where a track is not seen). Frames 0 and 1
  start the map (``relative_pose``, ``triangulate``); every later frame is registered by generalized
  absolute pose (its rays to the known points, ``absolute.absolute_pose``), new tracks are triangulated
  against the earliest registered frame that sees them, and a refractive bundle adjustment
  (``bundle.bundle_adjust``) refines all poses and points, after each frame and once more at the end with
  the worst observations removed.

From images (the command line):

- ``reconstruct_images(camera, images, options)``: enhancement, SIFT matches between consecutive frames
  (each pair verified by ``relative_pose``), tracks, the incremental reconstruction (two frames: the
  two-view pipeline), optionally a dense cloud per consecutive pair (``dense``; the pair's pose is first
  refined on a grid of flow correspondences) and the conventional pinhole baseline on the same matches
  and flow.

Frames: the world is the first camera's frame; poses are T_world_cam (camera -> world), metres when the
metric scale was observed (``metric_scale``), else units of the first baseline (or the given baseline).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings

import numpy as np

from . import absolute as absolute_mod
from . import bundle as bundle_mod
from . import features
from .errors import InsufficientMatchesError, ReconstructionError, ReconstructionWarning
from ..progress import Progress
from .refine import refine_pose, sampson_angular
from .robust import relative_pose
from .triangulation import point_sigma, reprojection_errors_px, triangulate

# Defaults (pixels are converted to angles by the camera's angular pixel size).
THRESHOLD_PX = 2.0
TRIANGULATION_FACTOR = 2.0  # largest angular error of a new point, in units of the threshold
FINAL_OUTLIER_FACTOR = 3.0  # observations above this many thresholds are dropped before the last BA
MIN_TRIANGULATION_DEG = 1.0  # smallest ray angle of a new multi-view point
DENSE_REFINE_STEP_PX = 6  # the grid of flow correspondences the dense pose refinement uses
# Without observed metric scale the first baseline is held by a prior of this relative standard deviation.
SCALE_PRIOR_REL = 1e-3


@dataclasses.dataclass
class FrameRays:
    """The keypoints of one frame: origins, dirs (K,3) water rays (camera frame; NaN where invalid),
    pixels (K,2) or None, colors (K,3) uint8 or None."""

    origins: np.ndarray
    dirs: np.ndarray
    pixels: np.ndarray | None = None
    colors: np.ndarray | None = None


@dataclasses.dataclass
class Reconstruction:
    """T_world_cam: list of 4x4 (None for frames that could not be registered). points (M,3), colors (M,3)
    uint8, sigma (M,) metres, track (M,) the track index of each point, n_obs (M,) observations per
    point. metric_scale: whether lengths are metres. errors_rad: final angular error of every
    observation. report: what was done and how well (JSON-serialisable)."""

    T_world_cam: list
    points: np.ndarray
    colors: np.ndarray
    sigma: np.ndarray
    track: np.ndarray
    n_obs: np.ndarray
    metric_scale: bool
    errors_rad: np.ndarray
    report: dict
    dense: list = dataclasses.field(default_factory=list)  # DenseCloud per consecutive pair, world frame
    conventional: dict | None = None


def build_tracks(n_frames: int, pair_matches: dict) -> np.ndarray:
    """(T, F) int table of keypoint indices (-1 where absent) from matches between frame pairs.

    pair_matches: {(i, j): (M,2) int array of keypoint indices in frames i and j}. Matches are joined
    transitively (union-find); a track that would hold two keypoints of one frame is dropped, as are
    tracks seen in fewer than two frames.
    """
    parent: dict = {}

    def find(a):
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for (i, j), m in pair_matches.items():
        for a, b in np.asarray(m, dtype=np.int64).reshape(-1, 2):
            ra, rb = find((i, int(a))), find((j, int(b)))
            if ra != rb:
                parent[ra] = rb
    groups: dict = {}
    for node in list(parent):
        groups.setdefault(find(node), []).append(node)
    rows = []
    for nodes in groups.values():
        frames = [f for f, _ in nodes]
        if len(set(frames)) != len(frames) or len(frames) < 2:
            continue
        row = np.full(n_frames, -1, dtype=np.int64)
        for f, k in nodes:
            row[f] = k
        rows.append(row)
    if not rows:
        return np.zeros((0, n_frames), dtype=np.int64)
    out = np.array(rows)
    return out[np.lexsort(out.T[::-1])]


def _rel(T_a, T_b):
    """(R, t) of frame b in frame a: X_a = R X_b + t."""
    T = np.linalg.inv(T_a) @ T_b
    return T[:3, :3], T[:3, 3]


def _to_world(T, X):
    return X @ T[:3, :3].T + T[:3, 3]


def incremental(frames, tracks, threshold: float, *, baseline: float | None = None, rng=0,
                bundle: bool = True, progress: Progress | None = None, camera=None, threshold_px=None) -> Reconstruction:
    """Incremental multi-view reconstruction from per-frame keypoint rays and a track table (module
    docstring). threshold: inlier bound on angular errors (radians). baseline: the known distance (m)
    between the first two camera centres, if any. camera (optional, with threshold_px): checks new
    points by their pixel reprojection error through the full camera model as well.
    """
    tracks = np.asarray(tracks, dtype=np.int64)
    F = len(frames)
    if tracks.ndim != 2 or tracks.shape[1] != F:
        raise ValueError(f"tracks must have shape (T, {F}), got {tracks.shape}")
    if F < 2:
        raise ReconstructionError("a reconstruction needs at least two frames")
    T = tracks.shape[0]
    report: dict = {"frames": F, "tracks": int(T), "registration": []}

    def rays(f, kp):
        return frames[f].origins[kp], frames[f].dirs[kp]

    # --- initial pair
    both = np.flatnonzero((tracks[:, 0] >= 0) & (tracks[:, 1] >= 0))
    o1, d1 = rays(0, tracks[both, 0])
    o2, d2 = rays(1, tracks[both, 1])
    rp = relative_pose(o1, d1, o2, d2, threshold, rng=rng, baseline=baseline)
    poses: list = [None] * F
    poses[0] = np.eye(4)
    poses[1] = rp.T_1_2
    metric = bool(rp.metric_scale)
    t01 = poses[1][:3, 3]
    points = np.full((T, 3), np.nan)
    has_point = np.zeros(T, dtype=bool)
    # Observations rejected as outliers (track, frame).
    rejected = np.zeros((T, F), dtype=bool)
    inl = both[rp.inliers]
    X, ok = triangulate(*rays(0, tracks[inl, 0]), *rays(1, tracks[inl, 1]), rp.R, t01,
                        max_error=TRIANGULATION_FACTOR * threshold)
    if camera is not None and threshold_px is not None:
        ok &= _reprojection_ok(camera, frames, tracks[inl], X, poses, (0, 1), TRIANGULATION_FACTOR * threshold_px)
    points[inl[ok]] = X[ok]
    has_point[inl[ok]] = True
    rejected[both[~rp.inliers], 1] = True
    report["initial_pair"] = {"matches": int(both.size), "inliers": int(rp.num_inliers), "points": int(ok.sum()),
                              "metric_scale": metric, "scale_log_std": rp.scale_log_std,
                              "rms_deg": math.degrees(rp.rms_rad), "median_parallax_deg": rp.median_parallax_deg,
                              "warnings": list(rp.warnings)}
    if ok.sum() < 6:
        raise InsufficientMatchesError(f"only {int(ok.sum())} points could be triangulated from the first two frames")
    scale_prior = None
    if not metric or baseline is not None:
        d01 = float(np.linalg.norm(poses[1][:3, 3]))
        scale_prior = (0, 1, d01, SCALE_PRIOR_REL * d01)
    if progress:
        progress.step("frames 0-1")

    def run_bundle(registered):
        """Bundle adjustment of the registered frames; observations left above FINAL_OUTLIER_FACTOR
        thresholds are rejected (and points seen fewer than twice dropped) and the adjustment rerun."""
        nonlocal points
        removed = 0
        res = obs = pidx = None
        for _ in range(2):
            obs, pidx = _observations(frames, tracks, has_point, rejected, registered)
            if len(obs) == 0:
                return None
            sub_poses = [poses[f] for f in registered]
            res = bundle_mod.bundle_adjust(obs, sub_poses, points[pidx], fixed=(0,),
                                           scale_prior=_map_prior(scale_prior, registered), f_scale=threshold)
            for k, f in enumerate(registered):
                poses[f] = res.T_world_cam[k]
            points[pidx] = res.points
            bad = res.errors_rad > FINAL_OUTLIER_FACTOR * threshold
            if not np.any(bad):
                break
            rejected[pidx[obs.point[bad]], np.asarray(registered)[obs.camera[bad]]] = True
            removed += int(bad.sum())
            seen = np.zeros(tracks.shape[0], dtype=np.int64)
            for f in registered:
                seen += (tracks[:, f] >= 0) & ~rejected[:, f]
            has_point[seen < 2] = False
        return res, obs, pidx, removed

    if bundle:
        run_bundle([0, 1])

    # --- later frames
    for f in range(2, F):
        seen = np.flatnonzero((tracks[:, f] >= 0) & has_point)
        entry = {"frame": f, "known_points": int(seen.size)}
        try:
            ab = absolute_mod.absolute_pose(*rays(f, tracks[seen, f]), points[seen], threshold, rng=rng)
        except ReconstructionError as exc:
            entry["error"] = str(exc)
            report["registration"].append(entry)
            warnings.warn(f"frame {f} not registered: {exc}", ReconstructionWarning, stacklevel=2)
            if progress:
                progress.step(f"frame {f} (not registered)")
            continue
        poses[f] = ab.T_world_cam
        rejected[seen[~ab.inliers], f] = True
        entry.update(inliers=int(ab.inliers.sum()), rms_deg=math.degrees(ab.rms_rad))
        # New points: tracks seen here and in an earlier registered frame, not yet triangulated.
        new = 0
        cand = np.flatnonzero((tracks[:, f] >= 0) & ~has_point)
        for g in range(f):
            if poses[g] is None or cand.size == 0:
                continue
            sel = cand[tracks[cand, g] >= 0]
            if sel.size == 0:
                continue
            R, t = _rel(poses[g], poses[f])
            Xg, ok = triangulate(*rays(g, tracks[sel, g]), *rays(f, tracks[sel, f]), R, t,
                                 max_error=TRIANGULATION_FACTOR * threshold,
                                 min_parallax=math.radians(MIN_TRIANGULATION_DEG))
            if camera is not None and threshold_px is not None:
                ok &= _reprojection_ok(camera, frames, tracks[sel], _to_world(poses[g], Xg), poses, (g, f),
                                       TRIANGULATION_FACTOR * threshold_px)
            points[sel[ok]] = _to_world(poses[g], Xg[ok])
            has_point[sel[ok]] = True
            new += int(ok.sum())
            cand = cand[~np.isin(cand, sel[ok])]
        entry["new_points"] = new
        report["registration"].append(entry)
        if bundle:
            run_bundle([k for k in range(f + 1) if poses[k] is not None])
        if progress:
            progress.step(f"frame {f}")

    registered = [k for k in range(F) if poses[k] is not None]
    errors = np.zeros(0)
    if bundle:
        out = run_bundle(registered)
        if out is not None:
            res, obs, pidx, removed = out
            errors = res.errors_rad
            report["bundle"] = {"observations": int(len(obs)), "points": int(pidx.size),
                                "rms_before_deg": math.degrees(res.rms_before_rad),
                                "rms_after_deg": math.degrees(res.rms_after_rad),
                                "removed_observations": removed, "evaluations": res.nfev}
    # Points kept: triangulated and still seen by two registered frames.
    n_obs = np.zeros(T, dtype=np.int64)
    for f in registered:
        n_obs += (tracks[:, f] >= 0) & ~rejected[:, f]
    keep = has_point & (n_obs >= 2)
    idx = np.flatnonzero(keep)
    colors = np.full((idx.size, 3), 200, dtype=np.uint8)
    for f in range(F):
        if frames[f].colors is None:
            continue
        first = (colors[:, 0] == 200) & (tracks[idx, f] >= 0)
        colors[first] = frames[f].colors[tracks[idx[first], f]]
    # Matching noise of about half the inlier threshold (1 px for the default 2 px) for the point sigma.
    sig = _track_sigma(frames, tracks[idx], points[idx], poses, registered, threshold / 2.0)
    report["points"] = int(idx.size)
    report["registered_frames"] = registered
    report["metric_scale"] = metric
    return Reconstruction(poses, points[idx], colors, sig, idx, n_obs[idx], metric, errors, report)


def _map_prior(prior, registered):
    if prior is None:
        return None
    a, b, dist, sigma = prior
    if a not in registered or b not in registered:
        return None
    return (registered.index(a), registered.index(b), dist, sigma)


def _observations(frames, tracks, has_point, rejected, registered):
    """Bundle observations of the registered frames (camera index = position in ``registered``) and the
    track index of each compact point."""
    pidx = np.flatnonzero(has_point)
    compact = np.full(tracks.shape[0], -1, dtype=np.int64)
    compact[pidx] = np.arange(pidx.size)
    cams, pts, os_, ds = [], [], [], []
    for k, f in enumerate(registered):
        sel = pidx[(tracks[pidx, f] >= 0) & ~rejected[pidx, f]]
        kp = tracks[sel, f]
        o = frames[f].origins[kp]
        d = frames[f].dirs[kp]
        fin = np.all(np.isfinite(o), axis=1) & np.all(np.isfinite(d), axis=1)
        cams.append(np.full(int(fin.sum()), k))
        pts.append(compact[sel[fin]])
        os_.append(o[fin])
        ds.append(d[fin])
    obs = bundle_mod.Observations(np.concatenate(cams), np.concatenate(pts), np.concatenate(os_), np.concatenate(ds))
    return obs, pidx


def _reprojection_ok(camera, frames, track_rows, X_world, poses, frame_ids, max_px):
    ok = np.ones(X_world.shape[0], dtype=bool)
    for f in frame_ids:
        px = frames[f].pixels
        if px is None:
            continue
        err = reprojection_errors_px(camera, X_world, px[track_rows[:, f]], poses[f])
        ok &= err <= max_px
    return ok


def _track_sigma(frames, track_rows, X, poses, registered, sigma_rad):
    """Per-point standard deviation (m) from the two registered observations furthest apart in time."""
    out = np.full(X.shape[0], np.inf)
    for i in range(X.shape[0]):
        fs = [f for f in registered if track_rows[i, f] >= 0]
        if len(fs) < 2:
            continue
        a, b = fs[0], fs[-1]
        R, t = _rel(poses[a], poses[b])
        Xa = (X[i] - poses[a][:3, 3]) @ poses[a][:3, :3]
        oa, da = frames[a].origins[track_rows[i, a]][None], frames[a].dirs[track_rows[i, a]][None]
        ob, db = frames[b].origins[track_rows[i, b]][None], frames[b].dirs[track_rows[i, b]][None]
        out[i] = point_sigma(Xa[None], oa, da, ob, db, R, t, sigma_rad)[0]
    return out


# ------------------------------------------------------------------------------------------------ images


@dataclasses.dataclass
class Options:
    """Settings of ``reconstruct_images`` (see ``uw360 reconstruct --help`` for each)."""

    threshold_px: float = THRESHOLD_PX
    enhance: bool = True
    method: str = "sift"
    max_features: int = features.MAX_FEATURES
    ratio: float = features.RATIO
    dense: bool = False
    dense_step: int = 1
    dense_refine: bool = True
    flow_preset: str = "medium"
    conventional: str | None = None  # "air" or "water"
    baseline: float | None = None
    device: str = "cpu"
    seed: int = 0
    progress: bool = True


def _to_uint8_rgb(image):
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img * (255.0 if img.max() <= 1.0 else 1.0)), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return img


def reconstruct_images(camera, images, options: Options | None = None) -> Reconstruction:
    """Reconstruct from two or more frames of one housed camera (module docstring).

    images: list of (H,W,3) uint8 RGB arrays (or (H,W) grey) of the camera's size. Returns a
    Reconstruction with the sparse points, the poses, and the dense clouds and conventional baseline when
    asked for; ``report`` holds counts, errors, flags and timings.
    """
    from .dense import angular_pixel_size

    opts = options or Options()
    n = len(images)
    if n < 2:
        raise ReconstructionError(f"a reconstruction needs at least two images, got {n}")
    imgs = [_to_uint8_rgb(im) for im in images]
    for i, im in enumerate(imgs):
        if im.shape[:2] != (camera.height, camera.width):
            raise ReconstructionError(
                f"image {i} is {im.shape[1]}x{im.shape[0]}, camera {camera.name!r} is {camera.width}x{camera.height}")
    timings: dict = {}
    steps = n + (n - 1) + (n - 1) + ((n - 1) if opts.dense else 0)
    bar = Progress(steps, "reconstruct", enabled=opts.progress)

    t0 = time.perf_counter()
    pitch = angular_pixel_size(camera)
    threshold = opts.threshold_px * pitch
    work = [features.enhance(im) if opts.enhance else im for im in imgs]
    feats = []
    for i, im in enumerate(work):
        feats.append(features.detect(im, opts.method, opts.max_features))
        bar.step(f"features {i}")
    timings["features_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    frames = []
    for i, f in enumerate(feats):
        o, d, ok = camera.unproject(f.keypoints) if len(f) else (np.zeros((0, 3)),) * 2 + (np.zeros(0, bool),)
        frames.append(FrameRays(o, d, f.keypoints, features.colors_at(imgs[i], f.keypoints)))
    pair_matches, pair_report = {}, []
    for i in range(n - 1):
        m = features.match(feats[i], feats[i + 1], opts.ratio)
        entry = {"pair": [i, i + 1], "matches": int(len(m))}
        try:
            rp = relative_pose(frames[i].origins[m[:, 0]], frames[i].dirs[m[:, 0]], frames[i + 1].origins[m[:, 1]],
                               frames[i + 1].dirs[m[:, 1]], threshold, rng=opts.seed, warn=False)
        except ReconstructionError as exc:
            raise type(exc)(f"frames {i} and {i + 1}: {exc}") from None
        entry["verified"] = int(rp.num_inliers)
        pair_matches[(i, i + 1)] = m[rp.inliers]
        pair_report.append(entry)
        bar.step(f"match {i}-{i + 1}")
    timings["matching_s"] = time.perf_counter() - t0
    tracks = build_tracks(n, pair_matches)

    t0 = time.perf_counter()
    rec = incremental(frames, tracks, threshold, baseline=opts.baseline, rng=opts.seed, camera=camera,
                      threshold_px=opts.threshold_px)
    for _ in range(n - 1):
        bar.step("poses")
    timings["poses_s"] = time.perf_counter() - t0
    rec.report["pairs"] = pair_report
    rec.report["threshold_px"] = opts.threshold_px
    rec.report["pixel_angle_deg"] = math.degrees(pitch)
    rec.report["enhance"] = opts.enhance
    if opts.enhance:
        raw = [features.match(features.detect(imgs[0], opts.method, opts.max_features),
                              features.detect(imgs[1], opts.method, opts.max_features), opts.ratio)]
        rec.report["enhancement"] = {"matches_raw_pair_0_1": int(len(raw[0])),
                                     "matches_enhanced_pair_0_1": pair_report[0]["matches"]}

    if opts.dense:
        t0 = time.perf_counter()
        rec.dense, dense_report = _dense_pairs(camera, work, imgs, frames, pair_matches, rec, threshold, opts, bar)
        rec.report["dense"] = dense_report
        timings["dense_s"] = time.perf_counter() - t0
    if opts.conventional:
        t0 = time.perf_counter()
        rec.conventional = conventional_two_view_images(camera, frames, pair_matches, rec, opts)
        rec.report["conventional"] = rec.conventional["report"]
        timings["conventional_s"] = time.perf_counter() - t0
    rec.report["timings"] = timings
    return rec


def refine_on_flow(camera, flow, valid, R, t, threshold, step: int = DENSE_REFINE_STEP_PX, fix_scale: bool = True):
    """Refine a pair's pose on a grid of flow correspondences (every ``step`` px where ``valid``): the
    dense matches are far more numerous than the sparse ones and fix the pose much better."""
    H, W = flow.shape[:2]
    rows, cols = np.mgrid[step // 2:H:step, step // 2:W:step]
    sel = valid[rows, cols]
    rows, cols = rows[sel], cols[sel]
    p1 = np.stack([cols, rows], axis=1).astype(np.float64)
    p2 = p1 + flow[rows, cols].astype(np.float64)
    o1, d1, ok1 = camera.unproject(p1)
    o2, d2, ok2 = camera.unproject(p2)
    ok = ok1 & ok2
    if ok.sum() < 50:
        return R, t, 0
    e = np.abs(sampson_angular(o1[ok], d1[ok], o2[ok], d2[ok], R, t))
    good = e < 2.0 * threshold
    if good.sum() < 50:
        return R, t, 0
    idx = np.flatnonzero(ok)[good]
    res = refine_pose(o1[idx], d1[idx], o2[idx], d2[idx], R, t, loss="soft_l1", f_scale=threshold / 2.0,
                      fix_scale=fix_scale, tight=False)
    return res.R, res.t, int(idx.size)


def _dense_pairs(camera, work, imgs, frames, pair_matches, rec, threshold, opts, bar):
    from .dense import dense_reconstruction

    clouds, report = [], []
    for i in range(len(work) - 1):
        if rec.T_world_cam[i] is None or rec.T_world_cam[i + 1] is None:
            continue
        R, t = _rel(rec.T_world_cam[i], rec.T_world_cam[i + 1])
        m = pair_matches[(i, i + 1)]
        Hm = features.homography_from_matches(frames[i].pixels[m[:, 0]], frames[i + 1].pixels[m[:, 1]])
        t0 = time.perf_counter()
        flow = features.dense_flow(work[i], work[i + 1], opts.flow_preset, prewarp=Hm)
        back = features.dense_flow(work[i + 1], work[i], opts.flow_preset,
                                   prewarp=None if Hm is None else np.linalg.inv(Hm))
        flow_s = time.perf_counter() - t0
        n_refine = 0
        if opts.dense_refine:
            valid = features.flow_consistency(flow, back)
            R, t, n_refine = refine_on_flow(camera, flow, valid, R, t, threshold)
        dc = dense_reconstruction(camera, imgs[i], imgs[i + 1], R, t, device=opts.device, flow=flow, flow_back=back,
                                  step=opts.dense_step)
        T = rec.T_world_cam[i]
        dc.points = _to_world(T, dc.points)
        dc.timings["flow"] = flow_s
        clouds.append(dc)
        report.append({"pair": [i, i + 1], "points": int(dc.points.shape[0]), "pose_refined_on": n_refine,
                       "median_sigma_m": float(np.median(dc.sigma)) if dc.sigma.size else None,
                       "timings_s": dc.timings})
        bar.step(f"dense {i}-{i + 1}")
    return clouds, report


def conventional_two_view_images(camera, frames, pair_matches, rec, opts) -> dict:
    """The conventional pinhole pipeline on the first pair's verified matches (and, when the refractive
    dense cloud exists, on the same flow). Its cloud is scaled so that its baseline matches the refractive
    one (a pinhole pair has no scale of its own)."""
    from . import conventional as conv

    model = conv.pinhole_model(camera, opts.conventional)
    m = pair_matches[(0, 1)]
    p1, p2 = frames[0].pixels[m[:, 0]], frames[1].pixels[m[:, 1]]
    res = conv.conventional_two_view(p1, p2, model, threshold_px=opts.threshold_px)
    scale = float(np.linalg.norm(rec.T_world_cam[1][:3, 3]))
    out = {"model": model, "pose": res, "points": res.points[res.valid] * scale, "scale": scale, "dense": None}
    if rec.dense:
        flow = rec.dense[0].flow
        X, px, ok = conv.conventional_dense(flow, model, res.R, res.t * scale, step=opts.dense_step,
                                            valid_mask=rec.dense[0].valid)
        out["dense"] = (X[ok], px[ok])
    R_ref = rec.T_world_cam[1][:3, :3]
    t_ref = rec.T_world_cam[1][:3, 3]
    from .synthetic import direction_error_deg, rotation_error_deg

    out["report"] = {"pinhole": opts.conventional, "K": model.K, "distortion": model.dist, "fit_rms_px": model.rms_px,
                     "inliers": int(res.inliers.sum()), "points": int(res.valid.sum()),
                     "rotation_vs_refractive_deg": rotation_error_deg(res.R, R_ref),
                     "direction_vs_refractive_deg": direction_error_deg(res.t, t_ref)}
    return out
