"""Generalized absolute pose, refractive bundle adjustment, tracks and the incremental reconstruction."""

import warnings

import numpy as np
import pytest
import rsfm_ref as ref

from pipeline.rsfm import InsufficientMatchesError, ReconstructionWarning, absolute, bundle, synthetic
from pipeline.rsfm import reconstruct as rc
from pipeline.rsfm.oracles import pycolmap_absolute_pose, pycolmap_available

SHAPES = ("flat", "dome", "cylinder")


def _abs_data(shape, rng, noise=0.0, outliers=0.0):
    cam = synthetic.protocol_camera(shape, rng)
    tv = synthetic.two_view_rays(cam, rng, n_points=150, noise_px=noise, outlier_ratio=outliers)
    X = tv.points1.copy()
    X[tv.outlier] = rng.uniform([-3, -3, 6], [3, 3, 8], (int(tv.outlier.sum()), 3))
    return tv, X


@pytest.mark.parametrize("shape", SHAPES)
def test_absolute_pose_noise_free_exact(shape, rng):
    tv, X = _abs_data(shape, rng, outliers=0.3)
    res = absolute.absolute_pose(tv.origins2, tv.dirs2, X)
    # X_world = R X_cam + t is the second camera's pose in frame 1: (R, t) of the two-view truth.
    assert ref.rotation_angle_deg(res.R, tv.R) < 1e-5
    assert np.linalg.norm(res.t - tv.t) < 1e-9
    np.testing.assert_array_equal(res.inliers, ~tv.outlier)


def test_linear_absolute_exact_for_central_and_non_central_rays(rng):
    for cam in (synthetic._pinhole(), synthetic.protocol_camera("cylinder", rng)):
        tv = synthetic.two_view_rays(cam, rng, n_points=30)
        R_cw, t_cw = absolute.linear_absolute(tv.origins2, tv.dirs2, tv.points1)
        assert ref.rotation_angle_deg(R_cw.T, tv.R) < 1e-5
        np.testing.assert_allclose(-R_cw.T @ t_cw, tv.t, atol=1e-8)


@pytest.mark.parametrize("shape", SHAPES)
def test_absolute_pose_with_noise_and_outliers(shape, rng):
    tv, X = _abs_data(shape, rng, noise=0.5, outliers=0.3)
    res = absolute.absolute_pose(tv.origins2, tv.dirs2, X)
    assert ref.rotation_angle_deg(res.R, tv.R) < 0.1
    assert np.linalg.norm(res.t - tv.t) < 0.02
    assert np.mean(res.inliers == ~tv.outlier) > 0.97


def test_absolute_pose_too_few(rng):
    tv, X = _abs_data("flat", rng)
    with pytest.raises(InsufficientMatchesError, match="at least 6"):
        absolute.absolute_pose(tv.origins2[:5], tv.dirs2[:5], X[:5])


@pytest.mark.skipif(not pycolmap_available(), reason="pycolmap (optional test dependency) is not installed")
def test_absolute_pose_against_pycolmap(rng):
    tv, X = _abs_data("cylinder", rng, outliers=0.2)
    pc = pycolmap_absolute_pose(tv.origins2, tv.dirs2, X, max_error=1e-4)
    ours = absolute.absolute_pose(tv.origins2, tv.dirs2, X)
    assert pc is not None
    for R, t in ((pc[0], pc[1]), (ours.R, ours.t)):
        assert ref.rotation_angle_deg(R, tv.R) < 1e-4
        assert np.linalg.norm(t - tv.t) < 1e-6


def _bundle_problem(rng, noise):
    cam = synthetic.protocol_camera("cylinder", rng)
    mv = synthetic.multi_view_rays(cam, rng, n_frames=4, n_points=80, noise_px=noise)
    cams, pts, os_, ds = [], [], [], []
    for f in range(4):
        sel = np.flatnonzero(mv.tracks[:, f] >= 0)
        kp = mv.tracks[sel, f]
        cams.append(np.full(sel.size, f))
        pts.append(sel)
        os_.append(mv.origins[f][kp])
        ds.append(mv.dirs[f][kp])
    obs = bundle.Observations(np.concatenate(cams), np.concatenate(pts), np.concatenate(os_), np.concatenate(ds))
    T0 = [T.copy() for T in mv.T_world_cam]
    for T in T0[1:]:
        T[:3, :3] = synthetic.rotation_matrix(rng.normal(0, 0.005, 3)) @ T[:3, :3]
        T[:3, 3] += rng.normal(0, 0.01, 3)
    X0 = mv.points + rng.normal(0, 0.01, mv.points.shape)
    return mv, obs, T0, X0


def test_bundle_adjustment_recovers_noise_free_structure_exactly(rng):
    mv, obs, T0, X0 = _bundle_problem(rng, 0.0)
    res = bundle.bundle_adjust(obs, T0, X0, loss="linear")
    assert res.success
    assert res.rms_after_rad < 1e-12
    for Te, Tt in zip(res.T_world_cam, mv.T_world_cam):
        np.testing.assert_allclose(Te, Tt, atol=1e-9)  # metric scale included: refraction fixes it
    seen = np.bincount(obs.point, minlength=mv.points.shape[0]) >= 2  # a point seen once is free along its ray
    np.testing.assert_allclose(res.points[seen], mv.points[seen], atol=1e-8)


def test_bundle_adjustment_matches_scipy_least_squares(rng):
    mv, obs, T0, X0 = _bundle_problem(rng, 0.5)
    d01 = float(np.linalg.norm(mv.T_world_cam[1][:3, 3]))
    ours = bundle.bundle_adjust(obs, T0, X0, loss="linear", scale_prior=(0, 1, d01, 1e-9), max_iterations=100)
    # The same optimum: SciPy with the baseline held by fixing camera 1 entirely is a different gauge,
    # so compare costs from our solution's neighbourhood instead: SciPy started at ours cannot improve.
    scipy_res = bundle.bundle_adjust_scipy(obs, ours.T_world_cam, ours.points, fixed=(0, 1), loss="linear", max_nfev=20)
    assert scipy_res.rms_after_rad >= ours.rms_after_rad * (1 - 1e-6)
    assert ours.rms_after_rad < ours.rms_before_rad


def test_bundle_scale_prior_holds_the_baseline(rng):
    mv, obs, T0, X0 = _bundle_problem(rng, 0.5)
    res = bundle.bundle_adjust(obs, T0, X0, scale_prior=(0, 1, 0.5, 1e-6))
    c0, c1 = res.T_world_cam[0][:3, 3], res.T_world_cam[1][:3, 3]
    assert abs(np.linalg.norm(c1 - c0) - 0.5) < 1e-4
    np.testing.assert_allclose(res.T_world_cam[0], np.eye(4), atol=1e-12)


def test_build_tracks():
    m01 = np.array([[0, 5], [1, 6], [2, 7]])
    m12 = np.array([[5, 0], [6, 1], [9, 2]])
    m02 = np.array([[2, 3]])  # joins track (2, 7, -) with keypoint 3 of frame 2
    tr = rc.build_tracks(3, {(0, 1): m01, (1, 2): m12, (0, 2): m02})
    rows = {tuple(r) for r in tr.tolist()}
    assert rows == {(0, 5, 0), (1, 6, 1), (2, 7, 3), (-1, 9, 2)}
    # A conflict (two keypoints of frame 1 in one track) drops the track.
    tr2 = rc.build_tracks(2, {(0, 1): np.array([[0, 1], [0, 2]])})
    assert tr2.shape == (0, 2)


@pytest.mark.parametrize("shape", SHAPES)
def test_incremental_noise_free_exact(shape, rng):
    cam = synthetic.protocol_camera(shape, rng)
    mv = synthetic.multi_view_rays(cam, rng, n_frames=5, n_points=200)
    frames = [rc.FrameRays(o, d, p) for o, d, p in zip(mv.origins, mv.dirs, mv.pixels)]
    rec = rc.incremental(frames, mv.tracks, 1.5e-3, camera=cam, threshold_px=2.0)
    assert rec.metric_scale
    for Te, Tt in zip(rec.T_world_cam, mv.T_world_cam):
        assert ref.rotation_angle_deg(Te[:3, :3], Tt[:3, :3]) < 1e-5
        assert np.linalg.norm(Te[:3, 3] - Tt[:3, 3]) < 1e-8
    np.testing.assert_allclose(rec.points, mv.points[rec.track], atol=1e-7)


def test_incremental_with_noise_outliers_and_known_baseline(rng):
    cam = synthetic.protocol_camera("flat", rng)
    mv = synthetic.multi_view_rays(cam, rng, n_frames=6, n_points=300, noise_px=0.5, outlier_ratio=0.1)
    frames = [rc.FrameRays(o, d, p) for o, d, p in zip(mv.origins, mv.dirs, mv.pixels)]
    b = float(np.linalg.norm(mv.T_world_cam[1][:3, 3]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ReconstructionWarning)
        rec = rc.incremental(frames, mv.tracks, 1.5e-3, baseline=b, camera=cam, threshold_px=2.0)
    rot = [ref.rotation_angle_deg(Te[:3, :3], Tt[:3, :3]) for Te, Tt in zip(rec.T_world_cam, mv.T_world_cam)]
    pos = [np.linalg.norm(Te[:3, 3] - Tt[:3, 3]) for Te, Tt in zip(rec.T_world_cam, mv.T_world_cam)]
    assert max(rot) < 0.25 and max(pos) < 0.01
    err = np.linalg.norm(rec.points - mv.points[rec.track], axis=1) / np.linalg.norm(mv.points[rec.track], axis=1)
    assert np.median(err) < 0.01
    assert rec.report["bundle"]["rms_after_deg"] < rec.report["bundle"]["rms_before_deg"] * 1.01
