"""Image front end (enhancement, matching, flow), the dense triangulation kernel and the pinhole baseline."""

import numpy as np
import pytest
import rsfm_ref as ref
import warp as wp

from pipeline import presets
from pipeline.rsfm import conventional, dense, features, synthetic


def _texture(rng, h=240, w=320):
    import cv2

    n = rng.random((h // 4, w // 4)).astype(np.float32)
    img = cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    img = (img - img.min()) / (img.max() - img.min())
    return np.clip(np.stack([img * 120 + 20, img * 200 + 30, img * 180 + 40], axis=-1), 0, 255).astype(np.uint8)


def test_enhance_balances_colour_and_raises_contrast(rng):
    img = _texture(rng)
    lab = features.enhance(img)
    assert lab.shape == img.shape and lab.dtype == np.uint8
    m_in = img.reshape(-1, 3).mean(axis=0)
    m_out = lab.reshape(-1, 3).mean(axis=0)
    # Grey world: the channel means come together.
    assert np.ptp(m_out) < 0.35 * np.ptp(m_in)
    g_in = features.to_gray(img).astype(float)
    g_out = features.to_gray(lab).astype(float)
    assert g_out.std() > g_in.std()


def test_matches_of_a_shifted_image(rng):
    img = _texture(rng, 300, 400)
    shift = np.array([13.0, -7.0])
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    import cv2

    img2 = cv2.warpAffine(img, M, (400, 300), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    m = features.match_images(img, img2)
    assert len(m) > 50
    d = m.pixels2 - m.pixels1
    inside = (m.pixels1[:, 0] > 30) & (m.pixels1[:, 0] < 360) & (m.pixels1[:, 1] > 20) & (m.pixels1[:, 1] < 270)
    np.testing.assert_allclose(np.median(d[inside], axis=0), shift, atol=0.1)
    assert np.mean(np.linalg.norm(d[inside] - shift, axis=1) < 1.0) > 0.95


def test_dense_flow_with_and_without_prewarp(rng):
    import cv2

    img = _texture(rng, 240, 320)
    H = np.array([[1.02, 0.01, 40.0], [-0.01, 1.0, 12.0], [0.0, 0.0, 1.0]])  # image 1 -> image 2 pixels
    img2 = cv2.warpPerspective(img, H, (320, 240), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT)
    rows, cols = np.mgrid[0:240, 0:320]
    p = np.stack([cols, rows, np.ones_like(cols)], axis=-1) @ H.T
    gt = p[..., :2] / p[..., 2:] - np.stack([cols, rows], axis=-1)
    core = (slice(40, 200), slice(40, 240))
    fl = features.dense_flow(img, img2, prewarp=H)
    err = np.linalg.norm(fl - gt, axis=-1)[core]
    assert np.median(err) < 0.2
    # A pre-warp from sparse matches gets the same.
    m = features.match_images(img, img2)
    Hm = features.homography_from_matches(m.pixels1, m.pixels2)
    fl2 = features.dense_flow(img, img2, prewarp=Hm)
    assert np.median(np.linalg.norm(fl2 - gt, axis=-1)[core]) < 0.2
    back = features.dense_flow(img2, img, prewarp=np.linalg.inv(Hm))
    ok = features.flow_consistency(fl2, back, 1.0)
    assert ok[core].mean() > 0.9


def test_sample_flow_is_bilinear_and_nan_outside(rng):
    flow = rng.normal(size=(20, 30, 2)).astype(np.float32)
    px = np.array([[3.25, 4.5], [0.0, 0.0], [29.0, 19.0], [-1.0, 2.0], [30.5, 2.0]])
    out = features.sample_flow(flow, px)
    x, y = 3.25, 4.5
    expect = (flow[4, 3] * 0.75 * 0.5 + flow[4, 4] * 0.25 * 0.5 + flow[5, 3] * 0.75 * 0.5 + flow[5, 4] * 0.25 * 0.5)
    np.testing.assert_allclose(out[0], expect, atol=1e-5)
    np.testing.assert_allclose(out[1], flow[0, 0], atol=1e-6)
    assert np.isnan(out[3]).all() and np.isnan(out[4]).all()


def _plane_flow(cam, R, t, depth=2.0):
    H, W = cam.height, cam.width
    rows, cols = np.mgrid[0:H, 0:W]
    px = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(float)
    o, d, ok = cam.unproject(px)
    X = o + ((depth - o[:, 2]) / d[:, 2])[:, None] * d
    uv2, ok2 = cam.project((X - t) @ R)
    flow = (uv2 - px).reshape(H, W, 2)
    ok = (ok & ok2).reshape(H, W)
    flow[~ok] = 0.0
    return flow, X.reshape(H, W, 3), ok


def test_dense_kernel_against_reference(device, rng):
    from uwkernels.triangulate import dense_triangulate

    from pipeline.geometry import kernel_camera

    cam = presets.make("fukushima").cameras[0].scaled(0.08)  # 102 x 77
    R = synthetic.rotation_matrix([0.0, 0.04, 0.01])
    t = np.array([0.25, 0.02, 0.03])
    flow, X, ok = _plane_flow(cam, R, t)
    sigma = 1e-3
    for dtype, atol in (("float32", 2e-4), ("float64", 1e-9)):
        vec2 = wp.vec2f if dtype == "float32" else wp.vec2d
        fl = wp.array(flow.astype(np.float32 if dtype == "float32" else np.float64), dtype=vec2, device=device)
        pts, sig, val = dense_triangulate(kernel_camera(cam), fl, R, t, sigma, 1e-2, 0.0, dtype=dtype)
        P = pts.numpy().reshape(-1, 3)
        S = sig.numpy().ravel()
        V = val.numpy().ravel().astype(bool)
        okr = ok.ravel()
        assert V[okr].mean() > 0.99 and not V[~okr].any()
        np.testing.assert_allclose(P[V], X.reshape(-1, 3)[V], atol=atol)
        # Independent reference: midpoint via least squares, sigma from sigma^2 (sum P_k / lambda_k^2)^-1.
        px = np.stack(np.nonzero(V.reshape(ok.shape))[::-1], axis=1).astype(float)[:50]
        o1, d1, _ = cam.unproject(px)
        o2, d2, _ = cam.unproject(px + flow[px[:, 1].astype(int), px[:, 0].astype(int)])
        Xr, s1, s2 = ref.midpoints(o1, d1, o2, d2, ref.pose(R, t))
        o2w, d2w = ref.rays_to_frame1(o2, d2, ref.pose(R, t))
        sig_ref = []
        for i in range(50):
            info = sum((np.eye(3) - np.outer(d, d)) / np.sum((Xr[i] - o) ** 2)
                       for o, d in ((o1[i], d1[i]), (o2w[i], d2w[i])))
            sig_ref.append(sigma / np.sqrt(np.linalg.eigvalsh(info)[0]))
        idx = px[:, 1].astype(int) * cam.width + px[:, 0].astype(int)
        np.testing.assert_allclose(S[idx], sig_ref, rtol=2e-3 if dtype == "float32" else 1e-7)


def test_dense_kernel_row_bands_are_identical():
    from uwkernels.triangulate import dense_triangulate

    from pipeline.geometry import kernel_camera

    cam = presets.make("fukushima").cameras[0].scaled(0.06)
    R = synthetic.rotation_matrix([0.0, 0.04, 0.0])
    t = np.array([0.2, 0.0, 0.0])
    flow, _, _ = _plane_flow(cam, R, t)
    fl = wp.array(flow.astype(np.float32), dtype=wp.vec2f, device="cpu")
    one = [a.numpy().copy() for a in dense_triangulate(kernel_camera(cam), fl, R, t, 1e-3, 1e-2, row_bands=1)]
    three = [a.numpy().copy() for a in dense_triangulate(kernel_camera(cam), fl, R, t, 1e-3, 1e-2, row_bands=3)]
    for a, b in zip(one, three):
        np.testing.assert_array_equal(a, b)


def test_dense_reconstruction_of_a_plane(rng):
    cam = presets.make("fukushima").cameras[0].scaled(0.125)  # 160 x 120
    R = synthetic.rotation_matrix([0.0, 0.03, 0.0])
    t = np.array([0.2, 0.0, 0.02])
    flow, X, ok = _plane_flow(cam, R, t)
    img = _texture(rng, cam.height, cam.width)
    dc = dense.dense_reconstruction(cam, img, img, R, t, flow=flow, fb_max_px=None)
    assert dc.points.shape[0] > 0.9 * ok.sum()
    truth = X[dc.pixels[:, 1].astype(int), dc.pixels[:, 0].astype(int)]
    assert np.abs(dc.points - truth).max() < 1e-3
    np.testing.assert_array_equal(dc.colors, img[dc.pixels[:, 1].astype(int), dc.pixels[:, 0].astype(int)])
    assert np.all(dc.sigma > 0)


def test_pinhole_models(rng):
    cam = presets.make("fukushima").cameras[0]
    air = conventional.pinhole_model(cam, "air")
    np.testing.assert_allclose(air.K[[0, 1, 0, 1], [0, 1, 2, 2]], cam.params[:4])
    water = conventional.pinhole_model(cam.scaled(0.25), "water")
    # Through water the apparent focal length grows by about the refractive index (REFERENCE.md section 2).
    assert 1.15 < water.K[0, 0] / (0.25 * cam.params[0]) < 1.5
    assert water.rms_px < 2.0


def test_conventional_two_view_is_exact_for_a_camera_in_air(rng):
    cam = synthetic._pinhole()
    tv = synthetic.two_view_rays(cam, rng, n_points=120, outlier_ratio=0.2)
    model = conventional.pinhole_model(cam, "air")
    res = conventional.conventional_two_view(tv.pixels1, tv.pixels2, model)
    assert ref.rotation_angle_deg(res.R, tv.R) < 1e-3
    assert float(ref.angle_deg(res.t, tv.t)) < 1e-2
    good = ~tv.outlier & res.valid
    assert good.sum() > 0.9 * (~tv.outlier).sum()
    # Up to scale, the points are right.
    s = np.linalg.norm(tv.t)
    np.testing.assert_allclose(res.points[good] * s, tv.points1[good], rtol=1e-3)


def test_conventional_is_biased_through_a_housing(rng):
    cam = synthetic.protocol_camera("flat", rng)
    tv = synthetic.two_view_rays(cam, rng, n_points=150, depth=(1.0, 3.0))
    res = conventional.conventional_two_view(tv.pixels1, tv.pixels2, conventional.pinhole_model(cam, "air"))
    assert ref.rotation_angle_deg(res.R, tv.R) > 0.05


@pytest.mark.parametrize("step", [1, 3])
def test_conventional_dense_shapes(step):
    model = conventional.PinholeModel(np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]]), np.zeros(5), "air", 0.0)
    flow = np.zeros((48, 64, 2), np.float32)
    flow[..., 0] = -5.0
    X, px, ok = conventional.conventional_dense(flow, model, np.eye(3), np.array([0.1, 0.0, 0.0]), step=step)
    assert X.shape[0] == px.shape[0] == ok.shape[0] == len(range(0, 48, step)) * len(range(0, 64, step))
    # Disparity 5 px at f = 100, baseline 0.1 m: depth 2 m.
    np.testing.assert_allclose(X[ok][:, 2], 2.0, rtol=1e-9)
