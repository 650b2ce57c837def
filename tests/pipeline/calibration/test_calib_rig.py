"""Rig calibration (intrinsics and T_rig_cam jointly) on board observations with known truth (exact
projection through Camera.project plus seeded corner noise: the analogue of rendered board views)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline import presets
from pipeline.calibration import parse_board, se3, simulate
from pipeline.calibration.extrinsics import calibrate_rig
from pipeline.errors import CalibrationError
from pipeline.rig import Rig

BOARD = parse_board("chessboard:9x6:0.06")


def air_rig(model="ds"):
    """The uwa360 layout in air, each camera with a 200-degree Double Sphere lens (exactly recoverable)."""
    cams = []
    for k, c in enumerate(presets.make("uwa360").cameras):
        params = np.array([420.0 + 5 * k, 421.0 + 5 * k, 1013.5 + k, 759.5 - k, -0.15, 0.6])
        cams.append(dataclasses.replace(c, model=model, params=params, housing=None, fov_deg=200.0))
    return Rig(cams, name="air")


def test_noise_free_rig_recovery(rng):
    rig = air_rig()
    frames = simulate.rig_views(rig, BOARD, 12, rng, distance=(0.4, 0.9))
    dets = simulate.observe_rig(rig, BOARD, frames, 0.0, rng)
    res = calibrate_rig(dets, BOARD, "ds", rig_init=rig)
    for c0, c in zip(rig.cameras, res.rig.cameras):
        rel = np.abs(c.params - c0.params) / np.maximum(np.abs(c0.params), 1e-2)
        assert rel.max() < 1e-6, (c.name, c.params, c0.params)
        err = se3.inv(c0.T_rig_cam) @ c.T_rig_cam
        assert se3.rotation_angle_deg(np.eye(3), err[:3, :3]) < 1e-6
        assert np.linalg.norm(err[:3, 3]) < 1e-8
    assert res.summary()["error_px"]["rms"] < 1e-6


def test_rig_with_noise_and_flipped_chessboard_labels(rng):
    rig = air_rig()
    frames = simulate.rig_views(rig, BOARD, 12, rng, distance=(0.4, 0.9))
    dets = simulate.observe_rig(rig, BOARD, frames, 0.2, rng)
    # A chessboard detector may number a view's corners from the opposite end: flip some views' ids.
    flipped = 0
    for cam in ("cam1", "cam3"):
        for det in list(dets[cam].values())[::2]:
            if det.ok:
                det.ids = BOARD.symmetries[1][det.ids]
                flipped += 1
    assert flipped >= 2
    res = calibrate_rig(dets, BOARD, "ds", rig_init=rig)
    s = res.summary()
    for c, (c0, cam) in enumerate(zip(rig.cameras, res.rig.cameras)):
        err = se3.inv(c0.T_rig_cam) @ cam.T_rig_cam
        assert se3.rotation_angle_deg(np.eye(3), err[:3, :3]) < 0.1
        assert np.linalg.norm(err[:3, 3]) < 1e-3
        assert s["cameras"][c]["error_px"]["rms"] < 0.4  # 0.28 expected for 0.2 px noise per axis


def test_cameras_without_shared_views_are_named(rng):
    rig = air_rig()
    frames = simulate.rig_views(rig, BOARD, 16, rng, distance=(0.4, 0.9))
    dets = simulate.observe_rig(rig, BOARD, frames, 0.2, rng)
    # Give cam2 views of its own only: rename its frames so that no other camera shares them.
    dets["cam2"] = {f"solo{k}": d for k, d in enumerate(dets["cam2"].values())}
    if sum(d.ok for d in dets["cam2"].values()) < 3:
        pytest.skip("cam2 saw too few boards in this draw")
    with pytest.raises(CalibrationError, match="cam2 share no board view"):
        calibrate_rig(dets, BOARD, "ds")
