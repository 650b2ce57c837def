"""Closed tubes (cylinder housings with end-cap plugs): the uwa360 preset's housing against the reference."""

import numpy as np
import pytest
import warp as wp

from pipeline.errors import CalibrationError
from pipeline.geometry import kernel_camera
from pipeline.presets import make
from pipeline.rig import Housing
from tests.reference import housing_ref
from uwkernels import camera as kc
from uwkernels.types import float_types

TOL = {"float64": 1e-10, "float32": 2e-4}


def _tube(cam):
    h = cam.housing
    return dict(inner_radius=h.inner_radius, thickness=h.thickness, half_length=h.half_length), h


def _trace(cam, dirs, device, dtype):
    """Water rays of air directions through the housing (a pinhole in place of the lens is not needed:
    a test kernel calls the composed housing function directly)."""
    ft = float_types(dtype)
    kcam = kernel_camera(cam)
    _, hp = kc.device_params(kcam, dtype)
    o = wp.zeros(len(dirs), dtype=ft["vec3"], device=device)
    w = wp.zeros(len(dirs), dtype=ft["vec3"], device=device)
    ok = wp.zeros(len(dirs), dtype=wp.int32, device=device)
    wp.launch(_trace_kernel, dim=len(dirs), device=device,
              inputs=[hp, wp.array(dirs.astype(ft["np"]), dtype=ft["vec3"], device=device), o, w, ok])
    return o.numpy().astype(float), w.numpy().astype(float), ok.numpy().astype(bool)


from typing import Any  # noqa: E402

from uwkernels import housing  # noqa: E402


@wp.kernel
def _trace_kernel(h: Any, d: wp.array(dtype=Any), o: wp.array(dtype=Any), w: wp.array(dtype=Any),
                  ok: wp.array(dtype=wp.int32)):
    i = wp.tid()
    oo, ww, v = wp.static(housing.TO_WATER["cylinder"])(h, d[i])
    o[i] = oo
    w[i] = ww
    ok[i] = wp.where(v, 1, 0)


def _seam_band(cam, dirs, width):
    """Rays whose inner hit is within ``width`` (m) of the cap's edge, where wall and cap meet."""
    dims, h = _tube(cam)
    T = h.T_housing_cam
    d = dirs @ T[:3, :3].T
    o = T[:3, 3]
    dd, oo = d[:, 1:], o[1:]
    a = np.sum(dd * dd, 1)
    b = dd @ oo
    with np.errstate(all="ignore"):
        s = (-b + np.sqrt(b * b - a * (oo @ oo - dims["inner_radius"] ** 2))) / a
        x_wall = o[0] + s * d[:, 0]
    return np.abs(np.abs(x_wall) - dims["half_length"]) < width


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("index", [0, 2])
def test_closed_tube_matches_reference(device, dtype, index, rng):
    cam = make("uwa360").cameras[index]
    dims, h = _tube(cam)
    dirs = rng.normal(size=(4000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    o, w, ok = _trace(cam, dirs, device, dtype)
    o_ref, w_ref, ok_ref = housing_ref.trace("cylinder", dims, h.T_housing_cam, h.n_air, h.n_housing, h.n_water, dirs)
    band = _seam_band(cam, dirs, 1e-6 if dtype == "float64" else 1e-4)
    assert band.mean() < 0.01
    assert not np.any((ok != ok_ref) & ~band)
    through_caps = ok_ref & (np.abs(o_ref @ h.T_housing_cam[:3, :3].T + h.T_housing_cam[:3, 3])[:, 0] > dims["half_length"])
    assert through_caps.sum() > 200, "some rays must leave through the end caps"
    both = ok & ok_ref & ~band
    assert np.abs(o[both] - o_ref[both]).max() < TOL[dtype]
    assert np.abs(w[both] - w_ref[both]).max() < TOL[dtype]


def test_ray_along_the_axis_leaves_through_the_cap_unbent(device):
    cam = make("uwa360").cameras[0]
    T = cam.housing.T_housing_cam
    up = -T[:3, :3].T @ np.array([1.0, 0.0, 0.0])  # housing -x (the rig's up) in the camera frame
    for d in (up, -up):
        o, w, ok = _trace(cam, d[None], device, "float64")
        assert ok[0]
        np.testing.assert_allclose(w[0], d, atol=1e-12)  # normal incidence on both cap faces
        x_h = T[:3, :3] @ o[0] + T[:3, 3]
        assert abs(abs(x_h[0]) - (cam.housing.half_length + cam.housing.thickness)) < 1e-12


def test_preset_sees_zenith_and_nadir():
    cam = make("uwa360").cameras[0]
    u, v = np.meshgrid(np.arange(0, cam.width, 16.0), np.arange(0, cam.height, 16.0))
    _, dirs, ok = cam.unproject(np.stack([u.ravel(), v.ravel()], 1))
    up_rig = -(dirs[ok] @ cam.T_rig_cam[:3, :3].T)[:, 1]
    assert up_rig.max() > np.cos(np.radians(2.0)) and up_rig.min() < -np.cos(np.radians(45.0))


@pytest.mark.parametrize("dtype,tol", [("float64", 1e-9), ("float32", 1e-3)])
def test_closed_tube_round_trip(device, dtype, tol, rng):
    cam = make("uwa360").cameras[1].scaled(0.25)
    kcam = kernel_camera(cam)
    ft = float_types(dtype)
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, 90), np.linspace(0, cam.height - 1, 70))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    o, w, ok = kc.unproject(kcam, wp.array(uv.astype(ft["np"]), dtype=ft["vec2"], device=device))
    o, w, ok = o.numpy().astype(float), w.numpy().astype(float), ok.numpy().astype(bool)
    X = o + w * np.exp(rng.uniform(np.log(0.3), np.log(50.0), size=(len(w), 1)))
    X[~ok] = 1.0
    uv2, ok2 = kc.project(kcam, wp.array(X.astype(ft["np"]), dtype=ft["vec3"], device=device))
    uv2, ok2 = uv2.numpy().astype(float), ok2.numpy().astype(bool)
    back = ok & ok2
    assert back.sum() >= 0.99 * ok.sum()
    same = np.abs(uv2 - uv).max(axis=1) <= tol
    # Near the seam a point can be seen twice, through the wall and through a cap (two images, as at a
    # prism's edge); the solve may return the other image. Every pixel returned must see the point.
    assert (same & back).sum() >= 0.98 * back.sum()
    other = back & ~same
    if other.any():
        o3, w3, ok3 = kc.unproject(kcam, wp.array(uv2[other].astype(ft["np"]), dtype=ft["vec2"], device=device))
        o3, w3 = o3.numpy().astype(float), w3.numpy().astype(float)
        assert ok3.numpy().all()
        v = X[other] - o3
        miss = np.linalg.norm(v - np.sum(v * w3, axis=1, keepdims=True) * w3, axis=1) / np.linalg.norm(v, axis=1)
        assert miss.max() < (1e-9 if dtype == "float64" else 1e-4)


def test_closed_tube_validation():
    T = np.eye(4)
    T[0, 3] = 0.05
    with pytest.raises(CalibrationError, match="outside the end caps"):
        Housing("cylinder", thickness=0.008, inner_radius=0.075, half_length=0.04, T_housing_cam=T)
    with pytest.raises(CalibrationError, match="cylinders only"):
        Housing("dome", thickness=0.008, inner_radius=0.075, half_length=0.04)
    with pytest.raises(CalibrationError, match="half_length"):
        Housing("cylinder", thickness=0.008, inner_radius=0.075, half_length=-1.0)
    h = Housing("cylinder", thickness=0.008, inner_radius=0.075, half_length=0.04)
    assert Housing.from_dict(h.to_dict()).to_dict() == h.to_dict()
