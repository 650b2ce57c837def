"""Remap views and panorama blend weights against float64 NumPy computations through Camera.project."""

import math

import numpy as np
import pytest
import warp as wp

from pipeline.geometry import kernel_camera
from pipeline.presets import make
from tests.reference import stitch_ref
from uwkernels import equirect, remap, stitch
from uwkernels.camera import device_params


@pytest.fixture(scope="module")
def cam():
    return make("uwa360").cameras[0].scaled(0.08)


def _images(cam, rng):
    img = rng.uniform(0, 255, size=(cam.height, cam.width, 3)).astype(np.float32)
    return img, wp.array(img[None], dtype=wp.vec3)


@pytest.mark.parametrize("view,size", [("equirect", (96, 48)), ("perspective", (64, 48)), ("cubemap", (6 * 24, 24))])
def test_remap_samples_the_exact_projection(cam, view, size, device, rng):
    img, images = _images(cam, rng)
    w, h = size
    focal = 0.5 * (w - 1)
    dist = 5.0
    kc = kernel_camera(cam)
    k, hh = device_params(kc, "float32")
    out = wp.zeros((h, w), dtype=wp.vec3, device=device)
    valid = wp.zeros((h, w), dtype=wp.uint8, device=device)
    masks = wp.array(np.ones((1, cam.height, cam.width), np.uint8), device=device)
    wp.launch(remap.REMAP_KERNELS[(kc.lens, kc.housing)], dim=(h, w), device=device,
              inputs=[k, hh, float(kc.cos_half_fov), remap.VIEWS[view], float(focal), dist, 0, images.to(device), masks],
              outputs=[out, valid])
    # Reference directions of the view (float64), projected through the exact model in float64.
    if view == "equirect":
        g = equirect.directions(w, h).reshape(-1, 3)
    elif view == "perspective":
        yy, xx = np.mgrid[0:h, 0:w]
        g = np.stack([(xx - 0.5 * (w - 1)) / focal, (yy - 0.5 * (h - 1)) / focal, np.ones_like(xx, float)], -1).reshape(-1, 3)
        g /= np.linalg.norm(g, axis=1, keepdims=True)
    else:
        yy, xx = np.mgrid[0:h, 0:w]
        face = xx // h
        a = ((xx - face * h) + 0.5) / h * 2 - 1
        b = (yy + 0.5) / h * 2 - 1
        one = np.ones_like(a)
        table = [np.stack([one, b, -a], -1), np.stack([-one, b, a], -1), np.stack([a, -one, b], -1),
                 np.stack([a, one, -b], -1), np.stack([a, b, one], -1), np.stack([-a, b, -one], -1)]
        g = np.choose(face[..., None], table).reshape(-1, 3)
        g /= np.linalg.norm(g, axis=1, keepdims=True)
    uv, ok = cam.project(g * dist)
    ref = stitch_ref.bilinear(img.astype(np.float64), uv[:, 0], uv[:, 1])
    ok &= ~np.isnan(ref[:, 0])
    got = out.numpy().reshape(-1, 3)
    v = valid.numpy().reshape(-1).astype(bool)
    assert ok.mean() > 0.2
    assert np.mean(v == ok) > 0.995  # flags may differ at the edge of the image circle only
    both = v & ok
    assert np.percentile(np.abs(got[both] - ref[both]), 99) < 0.5  # float32 pixel positions on a random image


def test_blend_weights_match_a_float64_computation(cam, device):
    W, H = 64, 32
    kc = kernel_camera(cam)
    k, hh = device_params(kc, "float32")
    centre = np.array([0.0, -0.03, 0.0])
    T_c_rig = np.linalg.inv(cam.T_rig_cam)
    d_near, d_far, motion_px, feather = 0.55, 100.0, 4.0, math.radians(10.0)
    weights = wp.zeros((1, H, W), dtype=wp.float32, device=device)
    masks = wp.array(np.ones((1, cam.height, cam.width), np.uint8), device=device)
    wp.launch(stitch.BLEND_KERNELS[(kc.lens, kc.housing)]["blend_weights"], dim=(H, W), device=device,
              inputs=[k, hh, float(kc.cos_half_fov), 0, wp.mat33(*T_c_rig[:3, :3].astype(np.float32).ravel()),
                      wp.vec3(*T_c_rig[:3, 3].astype(np.float32)), wp.vec3(*centre.astype(np.float32)),
                      d_near, d_far, motion_px, feather, masks], outputs=[weights])
    g = equirect.directions(W, H).reshape(-1, 3)
    p0 = (centre + d_near * g) @ T_c_rig[:3, :3].T + T_c_rig[:3, 3]
    p1 = (centre + d_far * g) @ T_c_rig[:3, :3].T + T_c_rig[:3, 3]
    uv0, ok0 = cam.project(p0)
    uv1, ok1 = cam.project(p1)
    inside = lambda uv: (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= cam.width - 1) & (uv[:, 1] <= cam.height - 1)
    ok0 &= inside(uv0)
    ok1 &= inside(uv1)
    motion = np.where(ok0, np.linalg.norm(uv1 - uv0, axis=1), 1e3)
    ang = np.arccos(np.clip(p1[:, 2] / np.linalg.norm(p1, axis=1), -1, 1))
    f = np.clip((math.radians(110.0) - ang) / feather, 0, 1)
    ref = np.where(ok1, f / (1 + motion / motion_px) ** 2, 0.0)
    got = weights.numpy()[0].reshape(-1)
    agree = np.isclose(got, ref, rtol=2e-3, atol=1e-6)
    assert (ref > 0).sum() > 100
    assert agree.mean() > 0.995, f"{(~agree).sum()} weights differ"


@wp.kernel
def _depth_writes(cells: wp.array(dtype=wp.vec2i), d: wp.array(dtype=wp.float32), depth_bits: wp.array2d(dtype=wp.int32)):
    i = wp.tid()
    stitch.depth_min(depth_bits, cells[i][1], cells[i][0], d[i])


def test_depth_test_on_the_bits_is_a_float_min(device, rng):
    """stitch.depth_min (integer atomic min on the float buffer's bits) leaves every cell at the smallest
    positive distance written to it, over the whole float range, the sentinel where none was; zero,
    negative and NaN distances are not written. Many threads write the same cells (contention)."""
    h, w, n = 7, 9, 20000
    cells = np.column_stack([rng.integers(0, w - 1, n), rng.integers(0, h, n)]).astype(np.int32)  # last column never
    d = np.exp(rng.uniform(np.log(1e-30), np.log(1e30), n)).astype(np.float32)
    d[:50] = rng.uniform(0.5, 2.0, 50)
    d[50:60] = 0.0
    d[60:70] = -rng.uniform(0.1, 10, 10)
    d[70:80] = np.nan
    depth = wp.full((h, w), float(stitch.FAR_SENTINEL), dtype=wp.float32, device=device)
    wp.launch(_depth_writes, dim=n, device=device,
              inputs=[wp.array(cells, dtype=wp.vec2i, device=device), wp.array(d, device=device)],
              outputs=[depth.view(wp.int32)])
    ref = np.full((h, w), np.float32(stitch.FAR_SENTINEL), dtype=np.float32)
    ok = d > 0
    np.minimum.at(ref, (cells[ok, 1], cells[ok, 0]), d[ok])
    np.testing.assert_array_equal(depth.numpy(), ref)
    assert (depth.numpy()[:, -1] == np.float32(stitch.FAR_SENTINEL)).all() and (ref[:, :-1] < 1e29).all()
