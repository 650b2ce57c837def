"""Every lens model, both precisions, every device: kernels against the independent float64 reference.

One generic body per property runs over the model table (DESIGN.md style item 5); the parameter sets are
each model's TYPICAL sets (published where possible, 220-degree lenses included).
"""

import numpy as np
import pytest
import warp as wp

from tests.reference import lens_ref
from uwkernels import camera as kc
from uwkernels import lens
from uwkernels.camera import KernelCamera
from uwkernels.types import float_types

CASES = [(name, i) for name, m in lens.MODELS.items() for i in range(len(m.TYPICAL))]
CASE_IDS = [f"{n}-{i}" for n, i in CASES]


def _cam(name, i):
    typ = lens.MODELS[name].TYPICAL[i]
    params = np.asarray(typ["params"], dtype=np.float64)
    return KernelCamera(name, lens.MODELS[name].pack(params), typ["width"], typ["height"]), params


def _grid(cam, nu=97, nv=73):
    u, v = np.meshgrid(np.linspace(0.0, cam.width - 1.0, nu), np.linspace(0.0, cam.height - 1.0, nv))
    return np.stack([u.ravel(), v.ravel()], 1)


def _unproject(cam, uv, dtype, device):
    ft = float_types(dtype)
    o, d, ok = kc.unproject(cam, wp.array(uv.astype(ft["np"]), dtype=ft["vec2"], device=device))
    return d.numpy().astype(np.float64), ok.numpy().astype(bool)


def _project(cam, P, dtype, device):
    ft = float_types(dtype)
    uv, ok = kc.project(cam, wp.array(P.astype(ft["np"]), dtype=ft["vec3"], device=device))
    return uv.numpy().astype(np.float64), ok.numpy().astype(bool)


def _sphere(rng, n):
    """Random directions over the whole sphere (beyond 180 degrees of field of view)."""
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("dtype,tol", [("float64", 1e-9), ("float32", 1e-3)])
@pytest.mark.parametrize("name,i", CASES, ids=CASE_IDS)
def test_round_trip_whole_image(name, i, dtype, tol, device, rng):
    cam, _ = _cam(name, i)
    uv = np.vstack([_grid(cam), rng.uniform([0, 0], [cam.width - 1, cam.height - 1], size=(2000, 2))])
    rays, ok = _unproject(cam, uv, dtype, device)
    assert ok.mean() > 0.4, "most of the image must be valid"
    dist = rng.uniform(0.1, 50.0, size=(len(rays), 1))
    uv2, ok2 = _project(cam, rays * dist, dtype, device)
    # Every validly unprojected pixel projects back, to the precision's tolerance.
    assert ok2[ok].all(), f"{(~ok2[ok]).sum()} valid pixels failed to project back"
    err = np.abs(uv2[ok] - uv[ok]).max()
    assert err <= tol, f"round trip error {err:.3g} px"


@pytest.mark.parametrize("name,i", CASES, ids=CASE_IDS)
def test_matches_reference_full_sphere(name, i, device, rng):
    cam, params = _cam(name, i)
    P = _sphere(rng, 20000) * rng.uniform(0.2, 30.0, size=(20000, 1))
    uv, ok = _project(cam, P, "float64", device)
    uv_ref, ok_ref = lens_ref.project(name, params, P)
    in_image = (uv_ref[:, 0] >= -0.5) & (uv_ref[:, 0] <= cam.width - 0.5) & (uv_ref[:, 1] >= -0.5) & (uv_ref[:, 1] <= cam.height - 0.5)
    ok_ref = ok_ref & in_image
    # Validity agrees except for points numerically on a boundary (none expected from random input).
    assert (ok != ok_ref).sum() <= 2, f"validity differs for {(ok != ok_ref).sum()} points"
    both = ok & ok_ref
    assert both.sum() > 1000
    np.testing.assert_allclose(uv[both], uv_ref[both], rtol=0, atol=1e-9)

    pix = rng.uniform([-0.5, -0.5], [cam.width - 0.5, cam.height - 0.5], size=(5000, 2))
    rays, ok = _unproject(cam, pix, "float64", device)
    rays_ref, ok_ref = lens_ref.unproject(name, params, pix)
    assert (ok != ok_ref).sum() <= 2
    both = ok & ok_ref
    np.testing.assert_allclose(rays[both], rays_ref[both], rtol=0, atol=1e-11)


@pytest.mark.parametrize("name,i", CASES, ids=CASE_IDS)
def test_float32_matches_float64(name, i, device, rng):
    cam, _ = _cam(name, i)
    P = _sphere(rng, 5000) * 3.0
    uv64, ok64 = _project(cam, P, "float64", device)
    uv32, ok32 = _project(cam, P, "float32", device)
    both = ok64 & ok32
    assert (ok64 != ok32).mean() < 0.002
    assert np.abs(uv64[both] - uv32[both]).max() < 2e-3


@pytest.mark.parametrize("name,i", CASES, ids=CASE_IDS)
def test_jacobians_against_finite_differences(name, i, device, rng):
    cam, params = _cam(name, i)
    P = _sphere(rng, 3000)
    P[:, 2] = np.abs(P[:, 2]) + 0.3  # favour the forward hemisphere, where narrow lenses see
    P *= rng.uniform(0.5, 10.0, size=(3000, 1))
    uv, jp, jk, ok = kc.lens_project_jacobians(cam, wp.array(P, dtype=wp.vec3d, device=device))
    ok = ok.numpy().astype(bool)
    _, ok_ref = lens_ref.project(name, params, P)
    # Stay away from the validity boundary, where the central differences straddle it.
    margin = np.degrees(lens_ref.validity_angle(name, params)) - np.degrees(np.arccos(P[:, 2] / np.linalg.norm(P, axis=1)))
    uvn = uv.numpy()
    in_image = (uvn[:, 0] >= 0) & (uvn[:, 0] <= cam.width) & (uvn[:, 1] >= 0) & (uvn[:, 1] <= cam.height)
    sel = ok & ok_ref & (margin > 0.5) & in_image
    assert sel.sum() > 300
    jp = jp.numpy()[sel]
    jk = jk.numpy()[sel][:, :, : len(params)]
    jp_ref = lens_ref.d_uv_d_point(name, params, P[sel])
    jk_ref = lens_ref.d_uv_d_params(name, params, P[sel])
    scale_p = np.abs(jp_ref).max(axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(jp / scale_p, jp_ref / scale_p, rtol=0, atol=1e-7)
    scale_k = np.abs(jk_ref).max(axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(jk / scale_k, jk_ref / scale_k, rtol=0, atol=1e-7)


@pytest.mark.parametrize("name,i", CASES, ids=CASE_IDS)
def test_unproject_jacobian_against_finite_differences(name, i, device, rng):
    cam, params = _cam(name, i)
    uv = rng.uniform([0, 0], [cam.width - 1, cam.height - 1], size=(2000, 2))
    ray, ju, ok = kc.lens_unproject_jacobian(cam, wp.array(uv, dtype=wp.vec2d, device=device))
    ok = ok.numpy().astype(bool)
    h = 1e-4
    fd = np.zeros((len(uv), 3, 2))
    okfd = ok.copy()
    for c in range(2):
        e = np.zeros(2)
        e[c] = h
        rp, okp = lens_ref.unproject(name, params, uv + e)
        rm, okm = lens_ref.unproject(name, params, uv - e)
        fd[:, :, c] = (rp - rm) / (2 * h)
        # Keep a margin from the domain's edge, where the derivatives blow up.
        _, okp = lens_ref.unproject(name, params, uv + (2.0 / h) * e)
        _, okm = lens_ref.unproject(name, params, uv - (2.0 / h) * e)
        okfd &= okp & okm
    sel = okfd
    assert sel.sum() > 500
    np.testing.assert_allclose(ju.numpy()[sel], fd[sel], rtol=0, atol=1e-8 + 1e-5 * np.abs(fd[sel]).max())


@pytest.mark.parametrize("name,i", CASES, ids=CASE_IDS)
def test_validity_bound_against_bruteforce_scan(name, i, device):
    """The kernel's projection validity along the x axis ends where the radial map stops increasing."""
    cam, params = _cam(name, i)
    if name == "pinhole":
        # The fold bound is defined on the radial part; tangential terms would shift it slightly.
        params = params.copy()
        params[6:8] = 0.0
        cam = KernelCamera(name, lens.MODELS[name].pack(params), cam.width, cam.height)
    limit = np.pi / 2 if name == "pinhole" else np.pi
    theta = np.linspace(0.0, limit, 200001)[:-1]
    P = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], 1)
    # The model alone (no image bound): the lens-level kernel reports the model's validity.
    uv, _, _, ok = kc.lens_project_jacobians(cam, wp.array(P, dtype=wp.vec3d, device=device))
    uv = uv.numpy()
    ok = ok.numpy().astype(bool)
    scan = lens_ref.validity_angle_bruteforce(name, params)
    first_invalid = len(ok) if ok.all() else int(np.argmin(ok))
    kernel_bound = limit if ok.all() else theta[first_invalid]
    assert ok[:first_invalid].all() and not ok[first_invalid:].any(), "validity must be one interval from the axis"
    assert abs(kernel_bound - scan) < 1e-3, f"kernel bound {np.degrees(kernel_bound):.3f} deg, scan {np.degrees(scan):.3f} deg"
    # And the radial map really increases over the whole valid interval.
    r = np.hypot(uv[ok, 0] - params[2], uv[ok, 1] - params[3])
    assert np.all(np.diff(r) > 0)


@pytest.mark.parametrize("name,i", [("ts", 1), ("kb4", 1)])
def test_wide_lenses_see_beyond_180_degrees(name, i, device):
    cam, _ = _cam(name, i)
    rays, ok = _unproject(cam, _grid(cam), "float64", device)
    angles = np.degrees(np.arccos(np.clip(rays[ok, 2], -1, 1)))
    assert angles.max() > 110.0


def test_ds_exact_bound_is_wider_than_the_paper():
    # REFERENCE.md: xi = -0.18, alpha = 0.59 gives 125.6 deg (paper) and 126.6 deg (exact).
    exact = np.degrees(np.arccos(lens.ds.fold_cos(-0.18, 0.59)))
    assert abs(exact - 126.6) < 0.05


def test_ts_with_zero_lambda_is_double_sphere(device, rng):
    fx, xi, alpha = 700.0, -0.2, 0.6
    ts_cam = KernelCamera("ts", lens.ts.pack([fx, fx, 500.0, 400.0, xi, 0.0, alpha]), 1000, 800)
    f_ds = (1 - alpha) * fx
    ds_cam = KernelCamera("ds", lens.ds.pack([f_ds, f_ds, 500.0, 400.0, xi, alpha]), 1000, 800)
    P = _sphere(rng, 5000)
    uv_ts, ok_ts = _project(ts_cam, P, "float64", device)
    uv_ds, ok_ds = _project(ds_cam, P, "float64", device)
    assert (ok_ts == ok_ds).all()
    np.testing.assert_allclose(uv_ts[ok_ts], uv_ds[ok_ds], atol=1e-9)


@pytest.mark.parametrize("name", list(lens.MODELS))
def test_nan_and_degenerate_input_is_invalid(name, device):
    cam, _ = _cam(name, 0)
    uv = np.array([[np.nan, 10.0], [10.0, np.nan], [np.nan, np.nan], [-5.0, 10.0], [cam.width + 3.0, 10.0]])
    for dtype in ("float64", "float32"):
        _, ok = _unproject(cam, uv, dtype, device)
        assert not ok.any()
        P = np.array([[np.nan, 0.0, 1.0], [0.0, 0.0, np.nan], [0.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
        _, okp = _project(cam, P, dtype, device)
        assert not okp.any()


@pytest.mark.parametrize("name", list(lens.MODELS))
def test_optical_axis(name, device):
    """r = 0 maps to the principal point and back, with finite Jacobians."""
    cam, params = _cam(name, 0)
    uv, ok = _project(cam, np.array([[0.0, 0.0, 2.0]]), "float64", device)
    assert ok[0]
    np.testing.assert_allclose(uv[0], params[2:4], atol=1e-12)
    rays, ok = _unproject(cam, params[None, 2:4], "float64", device)
    assert ok[0]
    np.testing.assert_allclose(rays[0], [0, 0, 1], atol=1e-12)
    _, jp, jk, okj = kc.lens_project_jacobians(cam, wp.array(np.array([[0.0, 0.0, 2.0]]), dtype=wp.vec3d, device=device))
    assert okj.numpy()[0] and np.all(np.isfinite(jp.numpy())) and np.all(np.isfinite(jk.numpy()))


@pytest.mark.parametrize("name", list(lens.MODELS))
def test_check_params_rejects_bad_values(name):
    m = lens.MODELS[name]
    good = np.asarray(m.TYPICAL[0]["params"], dtype=float)
    assert m.check_params(good) == []
    bad = good.copy()
    bad[0] = -1.0
    assert any("focal" in p for p in m.check_params(bad))
    bad = good.copy()
    bad[-1] = np.nan
    assert m.check_params(bad)
