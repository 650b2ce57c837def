"""Sanity checks of the NumPy references themselves (they are the oracles of the kernel tests)."""

import numpy as np
import pytest

from . import housing_ref as H
from . import lens_ref as L

# Published sets (REFERENCE.md section 1) plus chosen kb4 / pinhole / 220-degree TS sets, with image sizes.
LENSES = {
    "ds_basalt": ("ds", [402.5, 400.0, 505.0, 509.0, -0.075347, 0.743925], (1024, 1024)),
    "ds_195": ("ds", [313.0, 313.0, 640.0, 512.0, -0.18, 0.59], (1280, 1024)),
    "ds_low_alpha": ("ds", [300.0, 300.0, 640.0, 512.0, 0.3, 0.3], (1280, 1024)),
    "ts_rig": ("ts", [431.296, 430.775, 646.530, 521.205, -0.27126, -0.08786, 0.56023], (1280, 1080)),
    "ts_220": ("ts", [700.0, 700.0, 1013.5, 759.5, -0.27, -0.088, 0.56], (2028, 1520)),
    "kb4_fold": ("kb4", [880.0, 880.0, 1000.0, 750.0, -0.05, 0.002, -0.0005, 0.00002], (2000, 1500)),
    "kb4_wide": ("kb4", [880.0, 880.0, 1000.0, 750.0, 0.05, -0.01, 0.002, -0.0002], (2000, 1500)),
    "pinhole_fold": ("pinhole", [1100.0, 1100.0, 960.0, 540.0, -0.35, 0.02, 1e-3, -5e-4, 0.0], (1920, 1080)),
    "pinhole_mono": ("pinhole", [1100.0, 1100.0, 960.0, 540.0, -0.28, 0.07, 0.0, 0.0, 0.0], (1920, 1080)),
}

FUKUSHIMA_DIMS = {"inner_radius": 0.046, "thickness": 0.004}


def _euler_xyz_deg(ax, ay, az):
    a, b, c = np.radians([ax, ay, az])
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    Rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _fukushima_T():
    T = np.eye(4)
    T[:3, :3] = _euler_xyz_deg(0.78, -0.66, -1.20)
    T[:3, 3] = np.array([0.61, 1.39, 35.08]) * 1e-3
    return T


def _random_pixels(rng, size, n):
    W, Hh = size
    return np.stack([rng.uniform(-0.5, W - 0.5, n), rng.uniform(-0.5, Hh - 0.5, n)], axis=1)


def _rays_within(rng, max_angle, n):
    t = np.arccos(rng.uniform(np.cos(max_angle), 1.0, n))
    ph = rng.uniform(0, 2 * np.pi, n)
    return np.stack([np.sin(t) * np.cos(ph), np.sin(t) * np.sin(ph), np.cos(t)], axis=1)


# ---------------------------------------------------------------------------------------------- lenses


def test_ds_xi0_is_unified_model():
    # Mei unified model u = f_m x/(z + xi_m |P|) + c equals DS with xi = 0, alpha = xi_m/(1+xi_m),
    # f_DS = f_m/(1+xi_m).
    rng = np.random.default_rng(0)
    f_m, xi_m, cx, cy = 900.0, 1.7, 640.0, 480.0
    ds = [f_m / (1 + xi_m), f_m / (1 + xi_m), cx, cy, 0.0, xi_m / (1 + xi_m)]
    P = _rays_within(rng, np.radians(100), 500) * rng.uniform(0.5, 5, (500, 1))
    d = np.linalg.norm(P, axis=1)
    den = P[:, 2] + xi_m * d
    uv_mei = np.stack([f_m * P[:, 0] / den + cx, f_m * P[:, 1] / den + cy], axis=1)
    uv, ok = L.project("ds", ds, P)
    assert ok.all()
    np.testing.assert_allclose(uv, uv_mei, rtol=0, atol=1e-9)
    # Mei inverse: factor = (xi + sqrt(1 + (1 - xi^2) r2)) / (1 + r2), ray = (f mx, f my, f - xi)
    m = (uv_mei - [cx, cy]) / f_m
    r2 = np.sum(m * m, axis=1)
    fac = (xi_m + np.sqrt(1 + (1 - xi_m**2) * r2)) / (1 + r2)
    ray_mei = np.stack([fac * m[:, 0], fac * m[:, 1], fac - xi_m], axis=1)
    rays, ok = L.unproject("ds", ds, uv_mei)
    assert ok.all()
    np.testing.assert_allclose(rays, ray_mei / np.linalg.norm(ray_mei, axis=1, keepdims=True), atol=1e-12)


def test_ts_lambda0_is_ds():
    rng = np.random.default_rng(1)
    for xi, alpha in [(-0.18, 0.59), (0.3, 0.3), (-0.07, 0.74), (0.0, 0.5)]:
        fts = 800.0
        ts = [fts, 0.9 * fts, 640.0, 512.0, xi, 0.0, alpha]
        ds = [(1 - alpha) * fts, (1 - alpha) * 0.9 * fts, 640.0, 512.0, xi, alpha]
        P = _rays_within(rng, np.pi, 2000) * rng.uniform(0.1, 10, (2000, 1))
        uv_t, ok_t = L.project("ts", ts, P)
        uv_d, ok_d = L.project("ds", ds, P)
        assert np.array_equal(ok_t, ok_d) and ok_t.any()
        np.testing.assert_allclose(uv_t[ok_t], uv_d[ok_d], rtol=1e-12, atol=1e-8)
        # TS cascade inverse against the closed-form DS inverse
        pix = _random_pixels(rng, (1280, 1024), 2000)
        r_t, v_t = L.unproject("ts", ts, pix)
        r_d, v_d = L.unproject("ds", ds, pix)
        assert np.array_equal(v_t, v_d)
        np.testing.assert_allclose(r_t[v_t], r_d[v_d], atol=1e-12)


@pytest.mark.parametrize("name", sorted(LENSES))
def test_roundtrip_pixels(name):
    model, p, size = LENSES[name]
    rng = np.random.default_rng(2)
    pix = _random_pixels(rng, size, 5000)
    rays, ok = L.unproject(model, p, pix)
    assert ok.sum() > 1000
    assert np.all(np.isnan(rays[~ok]))
    np.testing.assert_allclose(np.linalg.norm(rays[ok], axis=1), 1.0, atol=1e-14)
    uv, ok2 = L.project(model, p, rays[ok])
    assert ok2.all()
    np.testing.assert_allclose(uv, pix[ok], rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", sorted(LENSES))
def test_roundtrip_rays(name):
    model, p, _ = LENSES[name]
    rng = np.random.default_rng(3)
    P = _rays_within(rng, 0.95 * L.validity_angle(model, p), 5000)
    uv, ok = L.project(model, p, P * rng.uniform(0.2, 20, (5000, 1)))
    assert ok.all()
    rays, ok2 = L.unproject(model, p, uv)
    assert ok2.all()
    np.testing.assert_allclose(rays, P, atol=1e-9)


@pytest.mark.parametrize("name", sorted(LENSES))
def test_validity_bound_matches_scan(name):
    model, p, _ = LENSES[name]
    assert abs(L.validity_angle(model, p) - L.validity_angle_bruteforce(model, p)) < 1e-3
    # just inside / outside the bound, along an oblique azimuth
    a = L.validity_angle(model, p)
    ph = 0.7
    t = np.array([a - 1e-4, a + 1e-4])
    P = np.stack([np.sin(t) * np.cos(ph), np.sin(t) * np.sin(ph), np.cos(t)], axis=1)
    uv, ok = L.project(model, p, P)
    if a < (np.pi / 2 if model == "pinhole" else np.pi):
        assert ok.tolist() == [True, False]
        assert np.all(np.isnan(uv[1]))
    else:
        assert ok[0]


def test_ds_exact_bound_formula_and_paper_bound():
    # the composed un-shift bound equals REFERENCE.md's closed form; 126.6 deg exact vs 125.6 deg paper
    xi, alpha = -0.18, 0.59
    w1 = (1 - alpha) / alpha
    exact = w1**2 * xi - w1 * np.sqrt(w1**2 * xi**2 - xi**2 + 1) - xi
    a = L.validity_angle("ds", [313, 313, 640, 512, xi, alpha])
    assert abs(np.cos(a) - exact) < 1e-14
    assert abs(np.degrees(a) - 126.6) < 0.05
    w2 = (w1 + xi) / np.sqrt(2 * w1 * xi + xi**2 + 1)
    assert abs(np.degrees(np.arccos(-w2)) - 125.6) < 0.05


def test_ts_220_reaches_beyond_110_deg():
    model, p, size = LENSES["ts_220"]
    W, Hh = size
    u, v = np.meshgrid(np.arange(0, W, 4.0), np.arange(0, Hh, 4.0))
    rays, ok = L.unproject(model, p, np.stack([u.ravel(), v.ravel()], axis=1))
    ang = np.degrees(np.arccos(rays[ok, 2]))
    assert ang.max() > 110.0
    assert np.degrees(L.validity_angle(model, p)) > 110.0


def test_invalid_inputs():
    for name, (model, p, _) in LENSES.items():
        rays, ok = L.unproject(model, p, [[np.nan, 10.0], [1e9, 1e9]])
        assert not ok[0] and np.all(np.isnan(rays[0]))
        # these two map the whole image plane (alpha <= 0.5; monotone distortion)
        assert ok[1] == (name in ("ds_low_alpha", "pinhole_mono"))
        uv, ok = L.project(model, p, [[0.0, 0.0, 0.0], [np.nan, 0, 1], [0.0, 0.0, -1.0]])
        assert not ok.any() and np.all(np.isnan(uv))


def test_finite_difference_jacobians_on_pinhole():
    rng = np.random.default_rng(4)
    fx, fy, cx, cy = 500.0, 450.0, 320.0, 240.0
    p = [fx, fy, cx, cy, 0, 0, 0, 0, 0]
    P = _rays_within(rng, 0.6, 200) * rng.uniform(0.5, 10, (200, 1))
    x, y, z = P.T
    J = L.d_uv_d_point("pinhole", p, P)
    Ja = np.zeros_like(J)
    Ja[:, 0, 0] = fx / z
    Ja[:, 0, 2] = -fx * x / z**2
    Ja[:, 1, 1] = fy / z
    Ja[:, 1, 2] = -fy * y / z**2
    np.testing.assert_allclose(J, Ja, rtol=1e-9, atol=1e-9 * fx / np.linalg.norm(P, axis=1).min())
    Jp = L.d_uv_d_params("pinhole", p, P)
    np.testing.assert_allclose(Jp[:, 0, 0], x / z, atol=1e-10)
    np.testing.assert_allclose(Jp[:, 0, 2], 1.0, atol=1e-10)
    r2 = (x / z) ** 2 + (y / z) ** 2
    np.testing.assert_allclose(Jp[:, 0, 4], fx * x / z * r2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(Jp[:, 1, 6], fy * (r2 + 2 * (y / z) ** 2), rtol=1e-9, atol=1e-9)


def test_finite_difference_jacobian_consistent_with_unprojection():
    # J_point maps a small step along the ray's tangent to the pixel change
    rng = np.random.default_rng(5)
    for model, p, _ in LENSES.values():
        P = _rays_within(rng, 0.9 * L.validity_angle(model, p), 100)
        J = L.d_uv_d_point(model, p, P)
        dP = 1e-6 * rng.normal(size=P.shape)
        uv0, _ = L.project(model, p, P - dP)
        uv1, _ = L.project(model, p, P + dP)
        lin = np.einsum("nij,nj->ni", J, 2 * dP)
        np.testing.assert_allclose(uv1 - uv0, lin, atol=1e-7 * np.abs(lin).max())


# ---------------------------------------------------------------------------------------------- housing


def test_vector_snell_matches_2d():
    rng = np.random.default_rng(6)
    for n1, n2 in [(1.0, 1.49), (1.49, 1.333), (1.333, 1.0)]:
        th = rng.uniform(0, np.pi / 2 * 0.999, 1000)
        N = _rays_within(rng, np.pi, 1000)
        a = np.cross(N, rng.normal(size=(1000, 3)))
        a /= np.linalg.norm(a, axis=1, keepdims=True)  # tangent direction
        r = np.cos(th)[:, None] * N + np.sin(th)[:, None] * a
        out, ok = H.refract(r, N, n1, n2)
        expect = H.snell_2d(th, n1, n2)
        assert np.array_equal(ok, np.isfinite(expect))
        np.testing.assert_allclose(np.linalg.norm(out[ok], axis=1), 1.0, atol=1e-14)
        ang = np.arctan2(np.sum(out[ok] * a[ok], axis=1), np.sum(out[ok] * N[ok], axis=1))
        np.testing.assert_allclose(ang, expect[ok], atol=1e-12)
        # the normal may be given either way round
        out2, ok2 = H.refract(r, -N, n1, n2)
        assert np.array_equal(ok, ok2)
        np.testing.assert_allclose(out2[ok], out[ok], atol=1e-15)


def test_flat_port_rays_meet_port_axis():
    rng = np.random.default_rng(7)
    d = _rays_within(rng, np.radians(80), 2000)
    dims = {"distance": 0.01, "thickness": 0.005}
    o, w, ok = H.trace("flat", dims, np.eye(4), 1.0, 1.49, 1.333, d)
    assert ok.all()
    np.testing.assert_allclose(o[:, 2], 0.015, atol=1e-15)
    # coplanar with the z axis through the origin: o . (w x e_z) = 0
    np.testing.assert_allclose(np.sum(o * np.cross(w, [0, 0, 1]), axis=1), 0, atol=1e-15)
    sin_w = np.hypot(w[:, 0], w[:, 1])
    np.testing.assert_allclose(sin_w, np.hypot(d[:, 0], d[:, 1]) / 1.333, atol=1e-14)
    # tilted, offset port: rays meet the line through the camera centre along the port normal
    T = np.eye(4)
    T[:3, :3] = _euler_xyz_deg(8.0, -5.0, 20.0)
    T[:3, 3] = [0.003, -0.002, 0.001]
    dn = _rays_within(rng, np.radians(60), 2000)
    o, w, ok = H.trace("flat", dims, T, 1.0, 1.49, 1.333, dn @ T[:3, :3])  # directions about the normal
    assert ok.all()
    axis = T[:3, :3].T @ [0, 0, 1]
    np.testing.assert_allclose(np.sum(o * np.cross(w, axis), axis=1), 0, atol=1e-15)
    # rays parallel to or leaving the port are invalid
    _, _, ok = H.trace("flat", dims, np.eye(4), 1.0, 1.49, 1.333, [[1.0, 0, 0], [0, 0.6, -0.8]])
    assert not ok.any()


def test_centred_dome_does_not_bend_and_axial_cylinder():
    rng = np.random.default_rng(8)
    d = _rays_within(rng, np.pi * 0.99, 2000)
    o, w, ok = H.trace("dome", {"inner_radius": 0.05, "thickness": 0.01}, np.eye(4), 1.0, 1.49, 1.333, d)
    assert ok.all()
    np.testing.assert_allclose(w, d, atol=1e-14)
    np.testing.assert_allclose(o, 0.06 * d, atol=1e-15)
    # camera on the cylinder axis: rays meet the axis (H's x axis)
    o, w, ok = H.trace("cylinder", FUKUSHIMA_DIMS, np.eye(4), 1.0, 1.49, 1.333, d[np.abs(d[:, 0]) < 0.95])
    assert ok.all()
    np.testing.assert_allclose(np.sum(o * np.cross(w, [1, 0, 0]), axis=1), 0, atol=1e-15)
    np.testing.assert_allclose(np.hypot(o[:, 1], o[:, 2]), 0.05, atol=1e-15)


def test_fukushima_cylinder_trace_and_inverse():
    rng = np.random.default_rng(9)
    T = _fukushima_T()
    d = _rays_within(rng, np.radians(50), 2000)
    o, w, ok = H.trace("cylinder", FUKUSHIMA_DIMS, T, 1.0, 1.49, 1.333, d)
    assert ok.all()
    oh = o @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(np.hypot(oh[:, 1], oh[:, 2]), 0.05, atol=1e-15)
    # off-axis camera: rays are not all coplanar with the cylinder axis
    axis = T[:3, :3].T @ [1, 0, 0]
    c_axis = -T[:3, :3].T @ T[:3, 3]  # H origin in the camera frame
    assert np.abs(np.sum((o - c_axis) * np.cross(w, axis), axis=1)).max() > 1e-4
    # inverse: water points along a few rays
    k = 15
    X = o[:k] + rng.uniform(0.5, 3.0, (k, 1)) * w[:k]
    dir_air, ok = H.project_through("cylinder", FUKUSHIMA_DIMS, T, 1.0, 1.49, 1.333, X)
    assert ok.all()
    np.testing.assert_allclose(dir_air, d[:k], atol=1e-10)
    # same for a decentred dome and a tilted flat port
    Td = np.eye(4)
    Td[:3, 3] = [0.004, -0.003, 0.01]
    for shape, dims, TT in [("dome", {"inner_radius": 0.06, "thickness": 0.008}, Td),
                            ("flat", {"distance": 0.05, "thickness": 0.01}, T)]:
        o, w, ok = H.trace(shape, dims, TT, 1.0, 1.52, 1.34, d[:k])
        assert ok.all()
        X = o + rng.uniform(0.5, 3.0, (k, 1)) * w
        dir_air, ok = H.project_through(shape, dims, TT, 1.0, 1.52, 1.34, X)
        assert ok.all()
        np.testing.assert_allclose(dir_air, d[:k], atol=1e-10)


def test_total_internal_reflection_is_invalid():
    # denser medium inside than outside: a flat slab is totally reflecting beyond asin(1/1.333) ~ 48.6 deg
    t = np.radians([48.0, 49.5])
    d = np.stack([np.sin(t), 0 * t, np.cos(t)], axis=1)
    o, w, ok = H.trace("flat", {"distance": 0.01, "thickness": 0.003}, np.eye(4), 1.333, 1.49, 1.0, d)
    assert ok.tolist() == [True, False]
    assert np.all(np.isnan(o[1])) and np.all(np.isnan(w[1]))
