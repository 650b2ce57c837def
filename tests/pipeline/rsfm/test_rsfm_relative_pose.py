"""relative_pose and triangulate: exactness, the published protocol, degeneracies, and pycolmap as an oracle."""

import warnings

import numpy as np
import pytest
import rsfm_ref as ref

from pipeline.rsfm import DegenerateConfigurationError, InsufficientMatchesError, ReconstructionWarning
from pipeline.rsfm import relative_pose, synthetic, triangulate
from pipeline.rsfm.oracles import pycolmap_available, pycolmap_relative_pose

SHAPES = ("flat", "dome", "cylinder")
# Protocol trials per housing in the unit test (profiling/bench_rsfm.py runs the published 200).
PROTOCOL_TRIALS = 30
PROTOCOL_ROT_MEDIAN_DEG = 0.2
PROTOCOL_DIR_MEDIAN_DEG = 0.5


def _quiet(fn, *a, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ReconstructionWarning)
        return fn(*a, **kw)


@pytest.mark.parametrize("shape", SHAPES)
def test_noise_free_is_exact_with_metric_scale(shape, rng):
    for trial in range(3):
        cam = synthetic.protocol_camera(shape, rng)
        tv = synthetic.two_view_rays(cam, rng, outlier_ratio=0.3 if trial == 2 else 0.0)
        res = relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, rng=trial)
        assert res.metric_scale
        assert ref.rotation_angle_deg(res.R, tv.R) < 1e-5
        assert np.linalg.norm(res.t - tv.t) / np.linalg.norm(tv.t) < 1e-7
        np.testing.assert_array_equal(res.inliers, ~tv.outlier)
        # The points, from the recovered pose, against the midpoints of an independent reference.
        X, valid = triangulate(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, res.R, res.t)
        good = ~tv.outlier
        assert valid[good].all()
        np.testing.assert_allclose(X[good], tv.points1[good], atol=1e-6)


@pytest.mark.parametrize("shape", SHAPES)
def test_protocol_medians(shape, rng):
    """REFERENCE.md section 3: 0.5 px noise, 30 % outliers, 200 points at 6-8 m."""
    rot, dirn, inlier_acc = [], [], []
    for trial in range(PROTOCOL_TRIALS):
        cam = synthetic.protocol_camera(shape, rng)
        tv = synthetic.two_view_rays(cam, rng, noise_px=0.5, outlier_ratio=0.3)
        res = _quiet(relative_pose, tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, rng=trial)
        rot.append(ref.rotation_angle_deg(res.R, tv.R))
        dirn.append(float(ref.angle_deg(res.t, tv.t)))
        inlier_acc.append(np.mean(res.inliers == ~tv.outlier))
    assert np.median(rot) <= PROTOCOL_ROT_MEDIAN_DEG, rot
    assert np.median(dirn) <= PROTOCOL_DIR_MEDIAN_DEG, dirn
    assert np.mean(inlier_acc) > 0.97


def test_scale_not_observable_is_flagged(rng):
    cam = synthetic.protocol_camera("dome", rng)
    tv = synthetic.two_view_rays(cam, rng, noise_px=1.0)
    with pytest.warns(ReconstructionWarning, match="metric scale is not observable"):
        res = relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2)
    assert not res.metric_scale
    assert abs(np.linalg.norm(res.t) - 1.0) < 1e-12


def test_known_baseline_gives_metric_translation(rng):
    cam = synthetic.protocol_camera("flat", rng)
    tv = synthetic.two_view_rays(cam, rng, noise_px=0.5)
    res = relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, baseline=float(np.linalg.norm(tv.t)))
    assert res.metric_scale
    assert abs(np.linalg.norm(res.t) - np.linalg.norm(tv.t)) < 1e-9
    assert float(ref.angle_deg(res.t, tv.t)) < 2.0


def test_camera_in_air_has_no_scale(rng):
    cam = synthetic._pinhole()
    tv = synthetic.two_view_rays(cam, rng, noise_px=0.3)
    with pytest.warns(ReconstructionWarning, match="central"):
        res = relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2)
    assert res.ray_geometry == "central" and not res.metric_scale
    assert ref.rotation_angle_deg(res.R, tv.R) < 0.2


def test_pure_rotation_is_an_error(rng):
    cam = synthetic.protocol_camera("cylinder", rng)
    R = synthetic.rotation_matrix([0.02, 0.15, -0.01])
    tv = synthetic.two_view_rays(cam, rng, noise_px=0.5, outlier_ratio=0.2, motion=(R, np.zeros(3)))
    with pytest.raises(DegenerateConfigurationError, match="pure rotation") as info:
        relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2)
    assert info.value.reason == "pure-rotation"


def test_too_few_matches_is_an_error(rng):
    cam = synthetic.protocol_camera("flat", rng)
    tv = synthetic.two_view_rays(cam, rng, n_points=40)
    with pytest.raises(InsufficientMatchesError, match="too few correspondences"):
        relative_pose(tv.origins1[:10], tv.dirs1[:10], tv.origins2[:10], tv.dirs2[:10])
    # NaN rays (pixels without a water ray) do not count.
    o2 = tv.origins2.copy()
    o2[5:] = np.nan
    with pytest.raises(InsufficientMatchesError, match="5 with valid rays"):
        relative_pose(tv.origins1, tv.dirs1, o2, tv.dirs2)


def test_random_matches_are_an_error(rng):
    cam = synthetic.protocol_camera("cylinder", rng)
    tv = synthetic.two_view_rays(cam, rng, n_points=150, noise_px=0.5, outlier_ratio=1.0)
    with pytest.raises((InsufficientMatchesError, DegenerateConfigurationError)):
        relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2)


def test_linear17_solver_option(rng):
    cam = synthetic.protocol_camera("cylinder", rng)
    tv = synthetic.two_view_rays(cam, rng, n_points=120, outlier_ratio=0.1)
    res = relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, solver="linear17")
    assert ref.rotation_angle_deg(res.R, tv.R) < 1e-5
    np.testing.assert_array_equal(res.inliers, ~tv.outlier)
    flat = synthetic.protocol_camera("flat", rng)
    tf = synthetic.two_view_rays(flat, rng, n_points=60)
    with pytest.raises(DegenerateConfigurationError, match="axial"):
        relative_pose(tf.origins1, tf.dirs1, tf.origins2, tf.dirs2, solver="linear17")


def test_triangulate_against_reference(rng):
    cam = synthetic.protocol_camera("cylinder", rng)
    tv = synthetic.two_view_rays(cam, rng, n_points=50, noise_px=1.0)
    X, valid = triangulate(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, tv.R, tv.t)
    Xr, s, r = ref.midpoints(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, ref.pose(tv.R, tv.t))
    np.testing.assert_allclose(X, Xr, atol=1e-9)
    assert valid.all() and (s > 0).all() and (r > 0).all()
    # The angular refinement lowers the worst angular error of each point.
    from pipeline.rsfm.triangulation import angular_errors

    Xa, va = triangulate(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, tv.R, tv.t, method="angular")
    o2w, d2w = ref.rays_to_frame1(tv.origins2, tv.dirs2, ref.pose(tv.R, tv.t))
    e_mid = np.hypot(*angular_errors(X, tv.origins1, tv.dirs1, o2w, d2w))
    e_ang = np.hypot(*angular_errors(Xa, tv.origins1, tv.dirs1, o2w, d2w))
    assert np.all(e_ang <= e_mid * (1 + 1e-9) + 1e-15)


def test_triangulate_validity(rng):
    o = np.zeros((4, 3))
    d1 = np.array([[0.0, 0.0, 1.0]] * 4)
    # Second camera 1 m to the right: a point 2 m ahead, one behind, a parallel pair, a NaN ray.
    t = np.array([1.0, 0.0, 0.0])
    d2 = np.array([[-1.0, 0.0, 2.0], [1.0, 0.0, 2.0], [0.0, 0.0, 1.0], [np.nan, 0.0, 1.0]])
    d2[:3] /= np.linalg.norm(d2[:3], axis=1, keepdims=True)
    X, valid = triangulate(o, d1, o, d2, np.eye(3), t)
    np.testing.assert_allclose(X[0], [0.0, 0.0, 2.0], atol=1e-12)
    assert valid.tolist() == [True, False, False, False]
    _, v2 = triangulate(o, d1, o, d2, np.eye(3), t, max_error=1e-6)
    assert v2[0]


def test_point_sigma_matches_monte_carlo(rng):
    from pipeline.rsfm.triangulation import point_sigma

    o1 = np.zeros((1, 3))
    X = np.array([[0.3, -0.2, 3.0]])
    t = np.array([0.5, 0.0, 0.05])
    d1 = X / np.linalg.norm(X)
    d2 = (X - t) / np.linalg.norm(X - t)
    sigma = 2e-3
    pred = point_sigma(X, o1, d1, o1, d2, np.eye(3), t, sigma)[0]
    n = 4000
    e = lambda d: d + sigma * (rng.normal(size=(n, 3)) - (rng.normal(size=(n, 3)) @ d.T) * 0)  # noqa: E731
    a1 = e(d1)
    a2 = e(d2)
    # Project the perturbations onto the tangent planes: isotropic angular noise of sigma per axis.
    a1 -= (a1 - d1) @ d1.T * d1
    a2 -= (a2 - d2) @ d2.T * d2
    Xs, ok = triangulate(np.zeros((n, 3)), a1, np.zeros((n, 3)), a2, np.eye(3), t)
    C = np.cov((Xs[ok] - Xs[ok].mean(axis=0)).T)
    mc = float(np.sqrt(np.linalg.eigvalsh(C)[-1]))
    assert abs(mc - pred) / pred < 0.1


@pytest.mark.skipif(not pycolmap_available(), reason="pycolmap (optional test dependency) is not installed")
@pytest.mark.parametrize("shape", SHAPES)
def test_against_pycolmap(shape, rng):
    """pycolmap's generalized relative pose, each water ray its own virtual camera (REFERENCE.md section 3):
    both exact on noise-free data; with protocol noise ours stays within the protocol medians."""
    cam = synthetic.protocol_camera(shape, rng)
    tv = synthetic.two_view_rays(cam, rng, n_points=100)
    pc = pycolmap_relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, max_error=1e-4, min_trials=100)
    assert pc is not None
    ours = relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2)
    for R, t in ((pc[0], pc[1]), (ours.R, ours.t)):
        assert ref.rotation_angle_deg(R, tv.R) < 1e-4
        assert np.linalg.norm(t - tv.t) / np.linalg.norm(tv.t) < 1e-4
    tn = synthetic.two_view_rays(cam, rng, noise_px=0.5, outlier_ratio=0.3)
    pc = pycolmap_relative_pose(tn.origins1, tn.dirs1, tn.origins2, tn.dirs2, min_trials=100)
    ours = _quiet(relative_pose, tn.origins1, tn.dirs1, tn.origins2, tn.dirs2)
    assert ref.rotation_angle_deg(ours.R, tn.R) < 1.0
    assert pc is not None
