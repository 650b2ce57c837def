"""Intrinsic calibration on board observations with known truth.

Board observations are the exact-truth analogue of rendered board views: each board corner projected
through the exact camera model (Camera.project, float64) plus seeded Gaussian corner noise
(pipeline.calibration.simulate). Residuals and Jacobians are checked against the independent NumPy
reference lens models in tests/reference.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from pipeline.calibration import calibrate_camera, parse_board, se3, simulate
from pipeline.calibration import init as init_mod
from pipeline.calibration.intrinsics import Observations
from pipeline.calibration.problem import AirProblem, Lens, LensParameterisation
from pipeline.errors import CalibrationError
from pipeline.presets import _rotation_xyz
from pipeline.rig import Camera
from tests.reference import lens_ref

BOARD = parse_board("chessboard:9x6:0.04")
TRUTH = {
    "ds": Camera("ds", [313.0, 313.0, 640.0, 512.0, -0.18, 0.59], 1280, 1024, fov_deg=190),
    "kb4": Camera("kb4", [860.0, 860.0, 999.5, 749.5, 0.02, -0.01, 0.003, -0.0005], 2000, 1500, fov_deg=180),
    "pinhole": Camera("pinhole", [1057.0, 1057.0, 639.5, 479.5, -0.05, 0.01, 0.0005, -0.0003, 0.001], 1280, 960),
    "ts": Camera("ts", [700.0, 700.0, 1013.5, 759.5, -0.27, -0.088, 0.56], 2028, 1520, fov_deg=220),
}
# Relative parameter error allowed on noise-free data; parameters near zero are compared on the scale
# FLOOR (1e-6 of 0.01 for xi, k1..k4, p1, p2).
REL_TOL = 1e-6
FLOOR = 1e-2


def views(cam, n, rng, noise=0.0, distance=None, board=BOARD):
    distance = distance or ((0.6, 1.5) if cam.model == "pinhole" else (0.4, 1.0))
    poses = simulate.camera_views(cam, board, n, rng, distance=distance)
    return poses, simulate.observe_views(cam, board, poses, noise, rng)


def rel_error(p, truth):
    return np.abs(p - truth) / np.maximum(np.abs(truth), FLOOR)


@pytest.mark.parametrize("model", ["ds", "kb4", "pinhole"])
def test_noise_free_recovery(model, rng):
    cam = TRUTH[model]
    _, dets = views(cam, 8, rng)
    cal = calibrate_camera(dets, BOARD, model)
    assert rel_error(cal.camera.params, cam.params).max() < REL_TOL
    assert cal.stats["rms"] < 1e-6


def test_noise_free_recovery_triple_sphere(rng):
    # The TS cost has local minima along a nearly flat valley (exact data tell them apart by 1e-5 px):
    # the profile search over lambda finds the true one.
    cam = TRUTH["ts"]
    board = parse_board("chessboard:9x6:0.06")
    _, dets = views(cam, 12, rng, distance=(0.3, 0.7), board=board)
    cal = calibrate_camera(dets, board, "ts", ts_search="profile")
    assert rel_error(cal.camera.params, cam.params).max() < REL_TOL


def test_residuals_and_jacobian_against_reference(rng):
    cam = TRUTH["ts"]
    poses, dets = views(cam, 3, rng, noise=0.3)
    obs = Observations.from_detections(dets, BOARD)
    # A perturbed state, so that the pose increments and lens parameters are away from the start.
    lens = Lens("ts", cam.params * [1.01, 0.99, 1, 1, 1.1, 0.9, 1.02], cam.width, cam.height, np.ones(7, bool))
    prob = AirProblem([lens], [np.eye(4)], [False], np.stack(poses), np.zeros(obs.view.size, int), obs.view, obs.X, obs.uv)
    x = prob.x0 + rng.normal(0, 1e-3, prob.n)
    params, _, T = prob.unpack(x)
    P = np.einsum("mij,mj->mi", T[obs.view, :3, :3], obs.X) + T[obs.view, :3, 3]
    uv_ref, ok = lens_ref.project("ts", params[0], P)
    assert ok.all()
    np.testing.assert_allclose(prob.residuals(x).reshape(-1, 2), uv_ref - obs.uv, atol=1e-8)
    J = prob.jacobian(x).toarray()
    num = np.zeros_like(J)
    for j in range(prob.n):
        h = 1e-6
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        num[:, j] = (prob.residuals(xp) - prob.residuals(xm)) / (2 * h)
    scale = np.abs(num).max(axis=0) + 1e-9
    assert (np.abs(J - num).max(axis=0) / scale).max() < 1e-5


def test_lens_parameterisation_round_trip():
    lp = LensParameterisation("ts", 7, np.ones(7, bool))
    p = np.array([700.0, 700.0, 1013.5, 759.5, -0.27, -0.088, 0.56])
    u = lp.to_internal(p)
    back, dp = lp.from_internal(u)
    np.testing.assert_allclose(back, p, rtol=1e-14)
    h = 1e-6
    num = (lp.from_internal(u + h)[0] - lp.from_internal(u - h)[0]) / (2 * h)
    np.testing.assert_allclose(dp, num, rtol=1e-6)


def test_euler_convention_matches_presets(rng):
    angles = rng.uniform(-20, 20, 3)
    np.testing.assert_allclose(se3.rotation_from_euler_xyz_deg(angles), _rotation_xyz(np.radians(angles)), atol=1e-14)
    np.testing.assert_allclose(se3.euler_xyz_deg(_rotation_xyz(np.radians(angles))), angles, atol=1e-12)


def test_focal_initialisation_from_board_rows(rng):
    # For a DS lens with xi = 0, alpha = 0.5 the seed is exact: every straight row's circle gives gamma = 2 f.
    cam = Camera("ds", [400.0, 400.0, 639.5, 479.5, 0.0, 0.5], 1280, 960, fov_deg=180)
    _, dets = views(cam, 4, rng)
    g = init_mod.gamma_candidates(dets, BOARD, cam.width, cam.height)
    assert g.size > 10
    np.testing.assert_allclose(g, 800.0, rtol=1e-6)


def _mapping_difference(cam_a, cam_b, uv):
    """Median distance (px) between pixels uv and their rays under cam_a projected by cam_b."""
    _, d, ok = cam_a.unproject(uv)
    out, ok2 = cam_b.project(d[ok])
    return float(np.median(np.linalg.norm(out[ok2] - uv[ok][ok2], axis=1)))


def test_bad_corners_are_flagged_and_have_no_influence(rng):
    cam = TRUTH["ds"]
    _, dets = views(cam, 10, rng, noise=0.3, distance=(0.25, 0.6))
    clean = calibrate_camera(copy.deepcopy(dets), BOARD, "ds")
    # Ruin 6 corners of three views by 15-40 px (bad detections).
    bad = []
    for det in dets[:3]:
        k = rng.choice(det.n, 2, replace=False)
        det.corners[k] += rng.uniform(15, 40, (2, 2)) * rng.choice([-1, 1], (2, 2))
        bad.append((det.name, set(det.ids[k])))
    cal = calibrate_camera(copy.deepcopy(dets), BOARD, "ds")
    flagged = {(cal.obs.names[v], i) for v, i, o in zip(cal.obs.view, cal.obs.ids, cal.outlier) if o}
    assert all((name, i) in flagged for name, ids in bad for i in ids)
    assert len(flagged) <= 6 + 5  # few good corners are flagged with them
    assert cal.stats["rms"] < 0.6  # about 0.42 expected for 0.3 px noise per axis
    # The robust calibration maps the observed image as the one from clean data does; plain least squares
    # on the same corners does not.
    assert _mapping_difference(clean.camera, cal.camera, clean.obs.uv) < 0.1
    plain = calibrate_camera(copy.deepcopy(dets), BOARD, "ds", huber_px=1e9, remove_outliers=False)
    assert _mapping_difference(clean.camera, plain.camera, clean.obs.uv) > 1.0
    views_table = cal.views
    assert len(views_table) == 10 and all("rms" in v and "outlier_view" in v for v in views_table)


def test_too_few_views_and_wrong_board_give_clear_errors(rng):
    cam = TRUTH["ds"]
    _, dets = views(cam, 2, rng, noise=0.2)
    with pytest.raises(CalibrationError, match="only 2 usable board views"):
        calibrate_camera(dets, BOARD, "ds")
    _, dets = views(cam, 6, rng, noise=0.2)
    with pytest.raises(CalibrationError, match="unknown lens model"):
        calibrate_camera(dets, BOARD, "eucm")
    # Scrambled corners: no single board pose explains them, so no calibration comes back.
    for det in dets:
        det.corners = det.corners[rng.permutation(det.n)]
    with pytest.raises(CalibrationError):
        calibrate_camera(dets, BOARD, "ds")
