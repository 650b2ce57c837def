"""Measurements on reconstructions against ground truth: beam axes and angles, point errors, alignment.

- ``beam_axis`` / ``beam_angle_deg``: a beam's direction as the principal axis of its points, and the
  angle between two beams (the RSfM paper's comparison: the conventional reconstruction distorts "the
  angle between two beams").
- ``similarity_align``: the least-squares similarity (Umeyama 1991) taking points onto the truth, for
  reconstructions without metric scale.
- ``relative_errors``: per-point error as a fraction of the true distance from the first camera.
"""

from __future__ import annotations

import math

import numpy as np

MIN_BEAM_POINTS = 10
# Share of a beam's length cut off at each end before its principal axis is taken.
BEAM_TRIM = 0.2


def _principal(P):
    C = np.cov((P - P.mean(axis=0)).T)
    _, v = np.linalg.eigh(C)
    return v[:, -1]


def beam_axis(points, trim: float = BEAM_TRIM, iterations: int = 3) -> np.ndarray:
    """Unit direction (3,) of a beam from its surface points (N,3): the principal axis (the largest
    eigenvector of the covariance) of the points whose coordinate along it lies between the ``trim`` and
    1 - trim quantiles, iterated (the trim removes ends cut obliquely by a joint or the image border).

    On the visible part of a real beam this estimator has a bias of its own (occluders that hide part
    of the width, perspective density): compare a reconstruction with the same estimator applied to the
    true points of the same pixels (``pcv_beam_experiment`` reports both). Estimators built on the
    beam's edges were tried and are worse on reconstructions: dense flow is least accurate exactly
    there.
    """
    P = np.asarray(points, dtype=np.float64)
    P = P[np.all(np.isfinite(P), axis=1)]
    if P.shape[0] < MIN_BEAM_POINTS:
        raise ValueError(f"a beam needs at least {MIN_BEAM_POINTS} points for its axis, got {P.shape[0]}")
    a = _principal(P)
    for _ in range(iterations if trim > 0 else 0):
        s = (P - P.mean(axis=0)) @ a
        lo, hi = np.quantile(s, [trim, 1.0 - trim])
        sel = P[(s >= lo) & (s <= hi)]
        if sel.shape[0] < MIN_BEAM_POINTS:
            break
        a = _principal(sel)
    return a


def line_angle_deg(a, b) -> float:
    """Angle (degrees, 0-90) between two undirected lines with directions a, b."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


def beam_angle_deg(points_a, points_b) -> float:
    """The angle (degrees, 0-90) between the principal axes of two beams' points. For beams meeting at
    an obtuse angle give the supplement (180 minus this) where the directions are known to diverge."""
    return line_angle_deg(beam_axis(points_a), beam_axis(points_b))


def similarity_align(points, truth):
    """(s, R, t) minimising sum |s R p + t - q|^2 over corresponding rows (Umeyama), and the aligned points."""
    P = np.asarray(points, dtype=np.float64)
    Q = np.asarray(truth, dtype=np.float64)
    mp, mq = P.mean(axis=0), Q.mean(axis=0)
    Pc, Qc = P - mp, Q - mq
    U, S, Vt = np.linalg.svd(Qc.T @ Pc / P.shape[0])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    var = float(np.mean(np.sum(Pc * Pc, axis=1)))
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    t = mq - s * R @ mp
    return s, R, t, s * P @ R.T + t


def relative_errors(points, truth, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(N,) |p - q| / |q - origin|: each point's error as a fraction of its true distance."""
    P = np.asarray(points, dtype=np.float64)
    Q = np.asarray(truth, dtype=np.float64)
    return np.linalg.norm(P - Q, axis=1) / np.linalg.norm(Q - np.asarray(origin, float), axis=1)


# ------------------------------------------------------------------ rendered pcv frames (pipeline.synth)

PCV_TARGET_M = (0.0, 0.05, 2.0)  # between the two beams of the pcv scene
PCV_ERODE_PX = 8  # beam masks shrink by this much: flow near occlusion edges is smoothed across them


def look_at(centre, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """T_world_cam (4x4) of a camera at ``centre`` looking at ``target`` (world y down: up is -y)."""
    c = np.asarray(centre, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, dtype=np.float64), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = c
    return T


def pcv_pair_poses(yaw_deg: float = 35.0, distance_m: float = 1.9, baseline_m: float = 0.3):
    """Two camera poses (T_world_cam) looking at the beams of the pcv scene from ``yaw_deg`` off the
    wall's normal, ``distance_m`` away, the second moved ``baseline_m`` sideways (an oblique pass, so the
    beams recede in depth; yaw 0 is the scene's own frontal path)."""
    target = np.array(PCV_TARGET_M)
    yr = math.radians(yaw_deg)
    c1 = target - distance_m * np.array([math.sin(yr), 0.0, math.cos(yr)])
    side = np.array([math.cos(yr), 0.0, -math.sin(yr)])
    return look_at(c1, target), look_at(c1 + baseline_m * side, target + 0.05 * side)


def render_pcv_pair(camera, T_world_cams, *, beam_angle_deg: float = 60.0, water: str = "coastal",
                    supersample: int = 2, device: str = "cpu"):
    """Render two frames of the pcv scene through ``camera`` (pipeline.synth). Returns dict(images (2,
    uint8 RGB), points (2, (H,W,3) camera frame), material (2), valid (2), T_world_cam (2), beam_ids
    (material ids of beam_a, beam_b), facts)."""
    from ..rig import Rig
    from ..synth import SceneRenderer, SynthSettings, make_scene

    scene = make_scene("pcv", beam_angle_deg=beam_angle_deg)
    rig = Rig([camera], name="rsfm-eval")
    r = SceneRenderer(scene, rig, SynthSettings(supersample=supersample, water=water), device=device).build()
    out = dict(images=[], points=[], material=[], valid=[], T_world_cam=[], facts=scene.facts)
    for i, T in enumerate(T_world_cams):
        f = r.render_cameras(T @ np.linalg.inv(camera.T_rig_cam), i)[0]
        out["images"].append(np.clip(np.rint(f.image * 255.0), 0, 255).astype(np.uint8))
        out["points"].append(f.points.astype(np.float64))
        out["material"].append(f.material)
        out["valid"].append(f.valid)
        out["T_world_cam"].append(np.asarray(T, dtype=np.float64))
    names = {v: k for k, v in scene.object_names().items()}
    out["beam_ids"] = (names["beam_a"], names["beam_b"])
    return out


def _good_matches(camera, pts1_cam, valid1, px1, px2, R, t, tol_px=2.0):
    """How many matches agree with the truth: the true point of pixel 1 projects within tol_px of pixel 2."""
    p = np.rint(px1).astype(int)
    X = pts1_cam[p[:, 1], p[:, 0]]
    ok = valid1[p[:, 1], p[:, 0]]
    uv, okp = camera.project((X - t) @ R)
    err = np.linalg.norm(uv - px2, axis=1)
    return int(np.sum(ok & okp & (err < tol_px)))


def pcv_beam_experiment(camera, renders, *, threshold_px: float = 2.0, modes=("air", "water"), device: str = "cpu",
                        erode_px: int = PCV_ERODE_PX) -> dict:
    """The RSfM paper's comparison on rendered frames: refractive against conventional reconstruction of
    the two beams. Returns a JSON-ready dict:

    - matches: SIFT matches raw and after enhancement, and how many agree with the truth (2 px);
    - refractive: sparse and dense-refined pose errors, metric-scale flag, dense point error as a
      fraction of distance (RMS and median; the unit baseline scaled by the true one when the scale is
      not observed; also after a similarity alignment), beam angle;
    - conventional[mode]: pose errors, point errors after similarity alignment, beam angle;
    - beam angle truth (the scene's), and the same estimator on the true points of the same pixels
      (the estimator's own bias on the visible surfaces).
    """
    import cv2

    from . import conventional as conv
    from . import features
    from .dense import angular_pixel_size, dense_reconstruction
    from .reconstruct import refine_on_flow
    from .robust import relative_pose
    from .synthetic import direction_error_deg, rotation_error_deg

    img1, img2 = renders["images"]
    T12 = np.linalg.inv(renders["T_world_cam"][0]) @ renders["T_world_cam"][1]
    R_true, t_true = T12[:3, :3], T12[:3, 3]
    P1, V1 = renders["points"][0], renders["valid"][0]
    out: dict = {"beam_angle_truth_deg": float(renders["facts"]["beam_angle_deg"]),
                 "baseline_m": float(np.linalg.norm(t_true))}
    raw = features.match_images(img1, img2)
    e1, e2 = features.enhance(img1), features.enhance(img2)
    m = features.match_images(e1, e2)
    out["matches"] = {"raw": len(raw), "raw_good": _good_matches(camera, P1, V1, raw.pixels1, raw.pixels2, R_true, t_true),
                      "enhanced": len(m), "enhanced_good": _good_matches(camera, P1, V1, m.pixels1, m.pixels2, R_true, t_true)}
    pitch = angular_pixel_size(camera)
    thr = threshold_px * pitch
    o1, d1, _ = camera.unproject(m.pixels1)
    o2, d2, _ = camera.unproject(m.pixels2)
    import warnings

    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        rp = relative_pose(o1, d1, o2, d2, thr)
    t_use = rp.t if rp.metric_scale else rp.t * np.linalg.norm(t_true)
    Hm = features.homography_from_matches(m.pixels1[rp.inliers], m.pixels2[rp.inliers])
    flow = features.dense_flow(e1, e2, prewarp=Hm)
    back = features.dense_flow(e2, e1, prewarp=None if Hm is None else np.linalg.inv(Hm))
    fb = features.flow_consistency(flow, back)
    R_d, t_d, n_ref = refine_on_flow(camera, flow, fb, rp.R, t_use, thr)
    dc = dense_reconstruction(camera, img1, img2, R_d, t_d, device=device, flow=flow, flow_back=back)
    px = dc.pixels.astype(int)
    truth = P1[px[:, 1], px[:, 0]]
    k = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
    beams = [cv2.erode((renders["material"][0] == b).astype(np.uint8), k).astype(bool)[px[:, 1], px[:, 0]]
             for b in renders["beam_ids"]]

    def cloud_stats(X, sel=None):
        sel = np.ones(X.shape[0], bool) if sel is None else sel
        rel = relative_errors(X[sel], truth[sel])
        s, _, _, Xa = similarity_align(X[sel], truth[sel])
        rel_a = relative_errors(Xa, truth[sel])
        return {"rms_rel": float(np.sqrt(np.mean(rel ** 2))), "median_rel": float(np.median(rel)),
                "aligned_rms_rel": float(np.sqrt(np.mean(rel_a ** 2))), "aligned_median_rel": float(np.median(rel_a)),
                "alignment_scale": s, "points": int(sel.sum())}

    out["beam_angle_on_true_points_deg"] = beam_angle_deg(truth[beams[0]], truth[beams[1]])
    out["beam_points"] = [int(beams[0].sum()), int(beams[1].sum())]

    def beam_stats(X, ok):
        a, b = beams[0] & ok, beams[1] & ok
        angle = beam_angle_deg(X[a], X[b])
        on_truth = beam_angle_deg(truth[a], truth[b])
        return {"beam_angle_deg": angle, "beam_angle_on_same_true_points_deg": on_truth,
                "beam_angle_error_deg": angle - out["beam_angle_truth_deg"],
                "beam_angle_error_vs_true_points_deg": angle - on_truth}

    out["refractive"] = {
        "sparse_rotation_error_deg": rotation_error_deg(rp.R, R_true),
        "sparse_direction_error_deg": direction_error_deg(rp.t, t_true),
        "inliers": rp.num_inliers, "metric_scale": rp.metric_scale, "scale_log_std": rp.scale_log_std,
        "dense_refined_on": n_ref,
        "rotation_error_deg": rotation_error_deg(R_d, R_true), "direction_error_deg": direction_error_deg(t_d, t_true),
        **beam_stats(dc.points, np.ones(dc.points.shape[0], bool)),
        "cloud": cloud_stats(dc.points), "median_sigma_rel": float(np.median(dc.sigma / np.linalg.norm(truth, axis=1))),
    }
    out["conventional"] = {}
    for mode in modes:
        model = conv.pinhole_model(camera, mode)
        cp = conv.conventional_two_view(m.pixels1, m.pixels2, model, threshold_px=threshold_px)
        Xc, pxc, okc = conv.conventional_dense(flow, model, cp.R, cp.t * np.linalg.norm(t_true))
        Xc = Xc.reshape(camera.height, camera.width, 3)[px[:, 1], px[:, 0]]
        okc = okc.reshape(camera.height, camera.width)[px[:, 1], px[:, 0]]
        out["conventional"][mode] = {
            "fit_rms_px": model.rms_px, "focal_px": [float(model.K[0, 0]), float(model.K[1, 1])],
            "rotation_error_deg": rotation_error_deg(cp.R, R_true), "direction_error_deg": direction_error_deg(cp.t, t_true),
            **beam_stats(Xc, okc),
            "cloud": cloud_stats(Xc, okc),
        }
    return out
