"""Plücker lines, ray-geometry classes, the generalized epipolar constraint and the linear 17-point solver."""

import numpy as np
import pytest
import rsfm_ref as ref

from pipeline.rsfm import gec, plucker, synthetic
from pipeline.rsfm.errors import DegenerateConfigurationError, InsufficientMatchesError


def _pair(shape, rng, **kw):
    cam = synthetic.protocol_camera(shape, rng, on_axis=kw.pop("on_axis", False))
    return cam, synthetic.two_view_rays(cam, rng, **kw)


def test_transform_lines_matches_transformed_rays(rng):
    o = rng.normal(size=(20, 3))
    d = rng.normal(size=(20, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    R = synthetic.rotation_matrix(rng.normal(size=3))
    t = rng.normal(size=3)
    dw, mw = plucker.transform_lines(d, np.cross(o, d), R, t)
    ow, dw2 = ref.rays_to_frame1(o, d, ref.pose(R, t))
    np.testing.assert_allclose(dw, dw2, atol=1e-14)
    np.testing.assert_allclose(mw, np.cross(ow, dw2), atol=1e-13)


@pytest.mark.parametrize("shape", ["flat", "dome", "cylinder"])
def test_gec_residual_vanishes_exactly_at_the_true_pose(shape, rng):
    _, tv = _pair(shape, rng, n_points=60)
    d1, m1 = plucker.plucker(tv.origins1, tv.dirs1)
    d2, m2 = plucker.plucker(tv.origins2, tv.dirs2)
    r_true = plucker.gec_residual(d1, m1, d2, m2, tv.R, tv.t)
    # The reference: the distance between the two lines is zero.
    dist = ref.line_distance(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, ref.pose(tv.R, tv.t))
    assert np.abs(dist).max() < 1e-9
    assert np.abs(r_true).max() < 1e-12
    R_bad = synthetic.rotation_matrix([0.0, 0.01, 0.0]) @ tv.R
    assert np.median(np.abs(plucker.gec_residual(d1, m1, d2, m2, R_bad, tv.t))) > 1e-3


def test_gec_residual_is_the_line_distance_times_the_sine(rng):
    # Reciprocal product of two lines = distance x sin(angle) (signed): an independent identity.
    _, tv = _pair("cylinder", rng, n_points=40)
    R = synthetic.rotation_matrix([0.02, -0.01, 0.03]) @ tv.R
    t = tv.t + np.array([0.05, -0.02, 0.01])
    d1, m1 = plucker.plucker(tv.origins1, tv.dirs1)
    d2, m2 = plucker.plucker(tv.origins2, tv.dirs2)
    r = plucker.gec_residual(d1, m1, d2, m2, R, t)
    dist = ref.line_distance(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, ref.pose(R, t))
    sin = np.sin(np.radians(ref.angle_deg(tv.dirs1, tv.dirs2 @ R.T)))
    np.testing.assert_allclose(np.abs(r), dist * sin, rtol=1e-8, atol=1e-14)


@pytest.mark.parametrize("shape,on_axis,kind", [("flat", False, "axial"), ("dome", False, "axial"),
                                                ("cylinder", True, "axial"), ("cylinder", False, "non-central")])
def test_classify_rays(shape, on_axis, kind, rng):
    cam = synthetic.protocol_camera(shape, rng, on_axis=on_axis)
    px = rng.uniform([0, 0], [cam.width - 1, cam.height - 1], (200, 2))
    o, d, ok = cam.unproject(px)
    geo = plucker.classify_rays(o[ok], d[ok])
    assert geo.kind == kind
    if kind == "axial":
        # The axis passes through the camera centre (the origin of the camera frame) for these housings.
        a = geo.axis_dir
        p = geo.axis_point
        assert np.linalg.norm(p - (p @ a) * a) < 1e-9


def test_classify_central_rays(rng):
    cam = synthetic._pinhole()
    o, d, ok = cam.unproject(rng.uniform([0, 0], [cam.width - 1, cam.height - 1], (100, 2)))
    assert plucker.classify_rays(o, d).kind == "central"


def test_linear17_is_exact_on_noise_free_off_axis_cylinder(rng):
    for _ in range(3):
        _, tv = _pair("cylinder", rng, n_points=80)
        sol = gec.linear17(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2)
        assert sol.null_dim == 1
        assert ref.rotation_angle_deg(sol.R, tv.R) < 1e-5
        # Metric scale included.
        assert np.linalg.norm(sol.t - tv.t) / np.linalg.norm(tv.t) < 1e-5


@pytest.mark.parametrize("shape,on_axis", [("flat", False), ("dome", False), ("cylinder", True)])
def test_linear17_detects_the_axial_degeneracy(shape, on_axis, rng):
    # With pixel noise too: the spurious null vector (0, a a^T) is exact for any exact rays of the camera.
    _, tv = _pair(shape, rng, on_axis=on_axis, n_points=60, noise_px=0.5)
    with pytest.raises(DegenerateConfigurationError, match="null space") as info:
        gec.linear17(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2)
    assert info.value.reason == "axial"
    assert "axial" in str(info.value)


def test_linear17_detects_central_rays(rng):
    cam = synthetic._pinhole()
    tv = synthetic.two_view_rays(cam, rng, n_points=40)
    with pytest.raises(DegenerateConfigurationError) as info:
        gec.linear17(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2)
    assert info.value.reason == "central"


def test_linear17_needs_17(rng):
    _, tv = _pair("cylinder", rng, n_points=30)
    with pytest.raises(InsufficientMatchesError, match="at least 17"):
        gec.linear17(tv.origins1[:16], tv.dirs1[:16], tv.origins2[:16], tv.dirs2[:16])
