"""Housing calibration (the Fukushima back-projection method) and the UWA360CAM Table II comparison, on
board observations with known truth: every corner projected through the exact camera model, lens and
housing (Camera.project, float64) plus seeded Gaussian corner noise -- the exact-truth analogue of board
views rendered through the housing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline import presets
from pipeline.calibration import calibrate_camera, parse_board, se3, simulate
from pipeline.calibration.housing import (calibrate_housing, calibrate_lens_through_housing, parse_housing, regauge,
                                          with_pose)
from pipeline.errors import CalibrationError
from pipeline.rig import Camera, Housing

TABLE1_EULER_DEG = np.array([0.78, -0.66, -1.20])
TABLE1_CENTRE_MM = np.array([0.61, 1.39, 35.08])
WRONG_START = se3.pose(se3.rotation_from_euler_xyz_deg([2.0, 1.5, -3.0]), np.array([2.0, -2.0, 30.0]) * 1e-3)


def fukushima():
    cam = presets.make("fukushima").cameras[0]
    return cam, dataclasses.replace(cam, housing=None)


def test_fukushima_preset_is_table1():
    cam, _ = fukushima()
    T = cam.housing.T_housing_cam
    np.testing.assert_allclose(se3.euler_xyz_deg(T[:3, :3]), TABLE1_EULER_DEG, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3] * 1e3, TABLE1_CENTRE_MM, atol=1e-12)


def test_gauge_moves_change_no_ray(rng):
    """What the calibration cannot observe: moving the camera along the tube or about its axis."""
    cam, _ = fukushima()
    uv = rng.uniform([0, 0], [1279, 959], (50, 2))
    o, d, ok = cam.unproject(uv)
    T = cam.housing.T_housing_cam
    S = se3.pose(se3.exp_so3([0.3, 0.0, 0.0]), [0.01, 0.0, 0.0])  # about and along the axis (H's x)
    moved = dataclasses.replace(cam, housing=with_pose(cam.housing, S @ T))
    o2, d2, ok2 = moved.unproject(uv)
    assert ok.all() and ok2.all()
    np.testing.assert_allclose(o2, o, atol=1e-12)
    np.testing.assert_allclose(d2, d, atol=1e-12)
    np.testing.assert_allclose(regauge(cam.housing, S @ T, T), T, atol=1e-12)


@pytest.mark.parametrize("shape", ["flat", "dome", "cylinder"])
def test_noise_free_housing_pose_recovery(shape, rng):
    board = parse_board("chessboard:9x6:0.05")
    if shape == "cylinder":
        cam, air = fukushima()
        start = with_pose(cam.housing, WRONG_START)
    else:
        air = Camera("pinhole", [800.0, 800.0, 639.5, 479.5, -0.05, 0.01, 0.0, 0.0, 0.0], 1280, 960)
        if shape == "flat":
            h = Housing("flat", thickness=0.006, distance=0.01,
                        T_housing_cam=se3.pose(se3.rotation_from_euler_xyz_deg([2, -1.5, 10]), [0.003, -0.002, 0.0]))
            start = with_pose(h, se3.pose(np.eye(3), [0.0, 0.0, 0.002]))
        else:
            h = Housing("dome", thickness=0.006, inner_radius=0.05,
                        T_housing_cam=se3.pose(se3.rotation_from_euler_xyz_deg([5, 3, 20]), [0.004, -0.003, 0.006]))
            start = with_pose(h, np.eye(4))
        cam = dataclasses.replace(air, housing=h)
    poses = simulate.camera_views(cam, board, 6, rng, distance=(0.4, 1.0), max_angle_deg=22)
    dets = simulate.observe_views(cam, board, poses, 0.0, rng)
    res = calibrate_housing(air, dets, board, start, gauge_reference=cam.housing.T_housing_cam)
    np.testing.assert_allclose(res.camera.housing.T_housing_cam, cam.housing.T_housing_cam, atol=1e-9)
    assert res.summary()["backprojection_error_mm"]["rms"] < 1e-6


def test_table1_recovered_from_a_wrong_start(rng):
    """Table 1 of the Fukushima paper: rotation (0.78, -0.66, -1.20) deg, centre (0.61, 1.39, 35.08) mm,
    recovered from 0.3 px corner noise within the issue's tolerance, 0.05 deg per angle and 0.2 mm per
    translation, starting 2-3 deg and 2-5 mm off. The camera's position along the tube and its angle about
    the axis are not observable through an infinite cylinder; they come from the design (here the truth),
    the other four components from the images.

    The views: boards square to the camera that fill the image (simulate.housing_views), the design that
    determines the angles best; 120 of them leave a standard deviation of about 0.011 deg on the worst
    angle, so the tolerance is more than 3.5 standard deviations (profiling/results/calibration-table1.md
    has the spread over seeds against the reported deviations)."""
    cam, air = fukushima()
    board = parse_board("chessboard:12x9:0.03")
    poses = simulate.housing_views(cam, board, 120, rng)
    dets = simulate.observe_views(cam, board, poses, 0.3, rng)
    res = calibrate_housing(air, dets, board, with_pose(cam.housing, WRONG_START),
                            gauge_reference=cam.housing.T_housing_cam)
    assert res.gauge == ["rot_x", "trans_x"]
    assert sum(d.ok for d in dets) == 120 and res.outlier.sum() == 0
    angle_err = np.abs(res.euler_deg - TABLE1_EULER_DEG)
    centre_err = np.abs(res.centre_mm - TABLE1_CENTRE_MM)
    assert np.all(angle_err < 0.05), (angle_err, res.std_euler_deg)
    assert np.all(centre_err < 0.2), (centre_err, res.std_centre_mm)
    # Met with margin, not by luck: each tolerance is at least 3.5 reported standard deviations.
    assert np.all(3.5 * res.std_euler_deg < 0.05), res.std_euler_deg
    assert np.all(3.5 * res.std_centre_mm < 0.2), res.std_centre_mm
    s = res.summary()
    assert 0.35 < s["reprojection_error_px"]["rms"] < 0.5  # 0.42 for 0.3 px per axis


def test_block_solver_matches_least_squares(rng):
    """The reduced-camera-system Levenberg-Marquardt of RefractiveProblem reaches scipy's optimum."""
    from scipy.optimize import least_squares

    from pipeline.calibration.intrinsics import Observations
    from pipeline.calibration.problem import RefractiveProblem, robust_cost, solve

    cam, air = fukushima()
    board = parse_board("chessboard:9x6:0.04")
    poses = simulate.housing_views(cam, board, 6, rng)
    dets = simulate.observe_views(cam, board, poses, 0.5, rng)
    obs = Observations.from_detections(dets, board)
    T0 = np.stack([se3.pose(se3.exp_so3(rng.normal(0, 0.01, 3)) @ T[:3, :3], T[:3, 3] + rng.normal(0, 0.003, 3))
                   for T in poses])
    start = dataclasses.replace(air, housing=with_pose(cam.housing, WRONG_START))
    for residual, huber in (("backprojection", 2e-4), ("reprojection", 1.0)):
        problem = RefractiveProblem(start, np.zeros(len(air.params), bool), (1, 2, 4, 5), T0, obs.view, obs.X,
                                    obs.uv, residual)
        sol = solve(problem, huber=huber)
        ref = least_squares(problem.residuals, problem.x0, jac=lambda x: problem.jacobian(x).toarray(),
                            loss="huber", f_scale=huber, x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12)
        assert sol.converged
        assert sol.cost <= ref.cost * (1 + 1e-7), (residual, sol.cost, ref.cost)
        assert abs(robust_cost(sol.residuals, huber) - sol.cost) <= 1e-12 * sol.cost
        np.testing.assert_allclose(sol.x[:4], ref.x[:4], atol=1e-6)


def test_housing_spec_parsing():
    h = parse_housing("cylinder:inner_radius=0.046,thickness=0.004,n_housing=1.49,n_water=1.333,rx=0.78,tz=35.08")
    assert h.shape == "cylinder" and h.inner_radius == 0.046 and h.n_water == 1.333
    np.testing.assert_allclose(h.T_housing_cam[2, 3], 0.03508)
    with pytest.raises(CalibrationError, match="unknown keys"):
        parse_housing("flat:distance=0.01,thickness=0.005,radius=3")
    with pytest.raises(CalibrationError, match="must be a number"):
        parse_housing("flat:distance=abc")


def test_table2_ds_against_ts_through_the_tube(rng):
    """UWA360CAM Table II: plain DS and TS models fitted to board views seen through the acrylic tube in
    water (0.2 px corner noise). TS must not be worse than DS on any camera; the exact physical model (the
    TS lens behind the tube, lens refitted) sits at the noise level, far below both."""
    rig = presets.make("uwa360")
    board = parse_board("chessboard:9x6:0.06")
    for cam in rig.cameras:
        poses = simulate.camera_views(cam, board, 6, rng, distance=(0.4, 1.0), max_elevation_deg=35)
        dets = simulate.observe_views(cam, board, poses, 0.2, rng)
        ds = calibrate_camera(dets, board, "ds", name=cam.name)
        ts = calibrate_camera(dets, board, "ts", name=cam.name)
        assert ts.stats["mean"] <= ds.stats["mean"] * (1 + 1e-6), (cam.name, ds.stats, ts.stats)
        assert ts.stats["rms"] <= ds.stats["rms"] * (1 + 1e-6), (cam.name, ds.stats, ts.stats)
        used = [T for T, d in zip(poses, dets) if d.ok]
        exact = calibrate_lens_through_housing(cam, dets, board, np.stack(used))
        assert exact.stats["mean"] < 0.3  # 0.25 for 0.2 px per axis
        assert exact.stats["mean"] < 0.5 * ds.stats["mean"]
