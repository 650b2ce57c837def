"""Per-pixel ray tables: agreement with point unprojection, Plucker moments, masks, field-of-view limits.

Lenses are the models' TYPICAL sets scaled down to about 120 px wide (focal lengths and centre scale with
the image; the distortion parameters act on normalised coordinates and stay), so a whole table stays a
few thousand rays on the single-threaded CPU backend while keeping each lens's field of view.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from tests.reference import lens_ref
from uwkernels import camera, housing
from uwkernels.lens import MODELS
from uwkernels.types import float_types

PRECISIONS = ("float64", "float32")
MM = 1e-3  # metres per millimetre
N_AIR, N_ACRYLIC, N_GLASS, N_FRESH_WATER, N_SEA_WATER = 1.0, 1.49, 1.52, 1.333, 1.34  # REFERENCE.md section 2
TABLE_WIDTH_PX = 120
# ray_table and unproject run the same per-pixel function; they may differ only by compiler rounding.
SAME_TOL = {"float64": 1e-12, "float32": 1e-6}
UNIT_TOL = {"float64": 1e-12, "float32": 1e-6}
# Half-width (radians) around the field-of-view bound within which the flag may go either way: the
# kernel compares the air ray's z with cos(110 deg) after its own rounding.
FOV_BAND_RAD = {"float64": 1e-9, "float32": 1e-5}
HALF_FOV_DEG = 110.0  # the 220-degree lenses of the uwa360 preset
# CPU against CUDA in float32 (directions unit, origins in metres, relative beyond a metre).
CROSS_DEVICE_TOL = 1e-5


# ------------------------------------------------------------------------------------------------ helpers


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_rotation(rng, min_deg=0.0, max_deg=180.0):
    axis = unit(rng.normal(size=3))
    return Rotation.from_rotvec(axis * np.radians(rng.uniform(min_deg, max_deg))).as_matrix()


def housing_params(shape, rng):
    """Packed parameters of one housing of each shape (the geometries of test_housing.py)."""
    if shape == "flat":  # tilted, decentred flat port
        t = np.array([rng.uniform(-8, 8), rng.uniform(-8, 8), rng.uniform(-4, 4)]) * MM
        return housing.pack(random_rotation(rng, 5.0, 20.0), t, N_AIR, N_GLASS, N_SEA_WATER, 20 * MM, 10 * MM)
    if shape == "dome":  # decentred dome
        t = unit(rng.normal(size=3)) * rng.uniform(2, 6) * MM
        return housing.pack(random_rotation(rng), t, N_AIR, N_ACRYLIC, N_FRESH_WATER, 50 * MM, 7 * MM)
    if shape == "cylinder":  # the Fukushima tube and pose (R = Rz @ Ry @ Rx of the published angles)
        R = Rotation.from_euler("ZYX", [-1.20, -0.66, 0.78], degrees=True).as_matrix()
        t = np.array([0.61, 1.39, 35.08]) * MM
        return housing.pack(R, t, N_AIR, N_ACRYLIC, N_FRESH_WATER, 46 * MM, 4 * MM)
    if shape == "cylinder_on_axis":
        t = np.array([rng.uniform(-30, 30), 0.0, 0.0]) * MM
        return housing.pack(random_rotation(rng), t, N_AIR, N_ACRYLIC, N_FRESH_WATER, 46 * MM, 4 * MM)
    return np.zeros(20)


def scaled_lens(model, index, width=TABLE_WIDTH_PX):
    """A TYPICAL set scaled to about ``width`` pixels: (params, width, height)."""
    typ = MODELS[model].TYPICAL[index]
    s = width / typ["width"]
    p = np.array(typ["params"], dtype=np.float64)
    p[:2] *= s
    p[2:4] = (p[2:4] + 0.5) * s - 0.5  # pixel centres at integers: the image edge -0.5 stays fixed
    return p, round(typ["width"] * s), round(typ["height"] * s)


def make_camera(model, index, shape, rng, cos_half_fov=-1.0):
    p, w, h = scaled_lens(model, index)
    kind = "cylinder" if shape == "cylinder_on_axis" else shape
    cam = camera.KernelCamera(model, MODELS[model].pack(p), w, h, housing=kind,
                              housing_params=housing_params(shape, rng), cos_half_fov=cos_half_fov)
    return cam, p


def table_numpy(table):
    return (table.origin.numpy().astype(np.float64), table.direction.numpy().astype(np.float64),
            table.moment.numpy().astype(np.float64), table.valid.numpy().astype(bool))


def pixel_centres(cam):
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    return np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)


def air_angles(model, params, cam):
    """Off-axis angle (radians) of every pixel's air ray by the reference lens, (H, W); NaN where invalid."""
    rays, ok = lens_ref.unproject(model, params, pixel_centres(cam))
    ang = np.arccos(np.clip(rays[:, 2], -1.0, 1.0))
    ang[~ok] = np.nan
    return ang.reshape(cam.height, cam.width)


TABLE_CASES = [("pinhole", 1, "flat"), ("kb4", 1, "dome"), ("ds", 1, "cylinder"), ("ts", 1, "cylinder_on_axis"),
               ("ts", 0, "none")]


# ------------------------------------------------------------------------------------------------- tests


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("model,index,shape", TABLE_CASES)
def test_ray_table_matches_unproject(device, dtype, model, index, shape, rng):
    cam, _ = make_camera(model, index, shape, rng)
    origin, direction, moment, valid = table_numpy(camera.ray_table(cam, device, dtype))
    assert origin.shape == (cam.height, cam.width, 3) and valid.shape == (cam.height, cam.width)
    assert 0.2 < valid.mean()

    ft = float_types(dtype)
    uv = wp.array(pixel_centres(cam).astype(ft["np"]), dtype=ft["vec2"], device=device)
    o, w, v = (a.numpy().astype(np.float64) for a in camera.unproject(cam, uv))
    shape2 = (cam.height, cam.width)
    np.testing.assert_array_equal(valid, v.reshape(shape2).astype(bool))
    tol = SAME_TOL[dtype]
    np.testing.assert_allclose(origin[valid], o.reshape(*shape2, 3)[valid], rtol=0, atol=tol)
    np.testing.assert_allclose(direction[valid], w.reshape(*shape2, 3)[valid], rtol=0, atol=tol)

    # Plucker moment m = origin x direction, and unit directions.
    scale = np.maximum(1.0, np.linalg.norm(origin[valid], axis=1, keepdims=True))
    np.testing.assert_allclose(moment[valid] / scale, np.cross(origin[valid], direction[valid]) / scale,
                               rtol=0, atol=UNIT_TOL[dtype])
    np.testing.assert_allclose(np.linalg.norm(direction[valid], axis=1), 1.0, rtol=0, atol=UNIT_TOL[dtype])


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("model,index,shape", [("kb4", 1, "dome"), ("pinhole", 0, "cylinder"), ("ds", 0, "none")])
def test_mask_zeroes_valid_exactly_where_zero(device, dtype, model, index, shape, rng):
    cam, _ = make_camera(model, index, shape, rng)
    origin, direction, _, valid = table_numpy(camera.ray_table(cam, device, dtype))
    # Non-zero mask values of any size count as usable.
    values = np.array([0, 1, 7, 255], dtype=np.uint8)
    mask_np = values[rng.choice(4, size=(cam.height, cam.width), p=[0.4, 0.2, 0.2, 0.2])]
    mask = wp.array(mask_np, dtype=wp.uint8, device=device)
    origin_m, direction_m, _, valid_m = table_numpy(camera.ray_table(cam, device, dtype, mask=mask))
    np.testing.assert_array_equal(valid_m, valid & (mask_np != 0))
    assert valid_m.sum() > 0.3 * valid.sum()
    np.testing.assert_array_equal(origin_m[valid_m], origin[valid_m])
    np.testing.assert_array_equal(direction_m[valid_m], direction[valid_m])
    with pytest.raises(ValueError, match="mask"):
        camera.ray_table(cam, device, dtype, mask=wp.zeros((cam.height + 1, cam.width), dtype=wp.uint8, device=device))


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("model,index,shape", [("ts", 1, "none"), ("kb4", 1, "none"), ("ts", 1, "dome")])
def test_cos_half_fov_limits_the_air_ray(device, dtype, model, index, shape, rng):
    seed = rng.integers(1 << 31)
    cam_all, params = make_camera(model, index, shape, np.random.default_rng(seed))
    cam_fov, _ = make_camera(model, index, shape, np.random.default_rng(seed), np.cos(np.radians(HALF_FOV_DEG)))
    _, _, _, valid_all = table_numpy(camera.ray_table(cam_all, device, dtype))
    _, _, _, valid_fov = table_numpy(camera.ray_table(cam_fov, device, dtype))

    angle = air_angles(model, params, cam_all)
    bound = np.radians(HALF_FOV_DEG)
    decided = ~(np.abs(angle - bound) < FOV_BAND_RAD[dtype])
    inside = np.nan_to_num(angle, nan=np.inf) < bound
    beyond = valid_all & ~inside
    assert beyond.sum() > 0.05 * valid_all.size, "the lens must see beyond the limit for the test to bite"
    np.testing.assert_array_equal(valid_fov[decided], (valid_all & inside)[decided])


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("model", ("ts", "kb4"))
def test_220_degree_lens_in_air_sees_beyond_a_hemisphere(device, dtype, model, rng):
    cam, params = make_camera(model, 1, "none", rng)
    origin, direction, _, valid = table_numpy(camera.ray_table(cam, device, dtype))
    rays, ok = lens_ref.unproject(model, params, pixel_centres(cam))
    ok = ok.reshape(valid.shape)
    np.testing.assert_array_equal(valid, ok)
    np.testing.assert_allclose(direction[valid], rays.reshape(*valid.shape, 3)[valid], rtol=0,
                               atol={"float64": 1e-9, "float32": 1e-5}[dtype])
    assert np.all(origin[valid] == 0.0)  # a camera in air: every ray leaves the camera centre
    angle = np.degrees(np.arccos(np.clip(direction[valid][:, 2], -1.0, 1.0)))
    assert angle.max() > 100.0
    # Every ray of the 220-degree image circle is valid, the half beyond 90 degrees included.
    circle = np.degrees(air_angles(model, params, cam)) < HALF_FOV_DEG
    assert valid[circle].all() and (np.degrees(air_angles(model, params, cam))[valid] > 100.0).sum() > 100


def _boundary(valid):
    """Pixels whose 3x3 neighbourhood holds both valid and invalid pixels (the edge of the valid region)."""
    p = np.pad(valid, 1, mode="edge")
    win = np.stack([p[i:i + valid.shape[0], j:j + valid.shape[1]] for i in range(3) for j in range(3)])
    return win.any(axis=0) & ~win.all(axis=0)


@pytest.mark.cuda
@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("model,index,shape", TABLE_CASES)
def test_cpu_and_cuda_tables_agree(model, index, shape, rng):
    cam, _ = make_camera(model, index, shape, rng)
    o_cpu, d_cpu, m_cpu, v_cpu = table_numpy(camera.ray_table(cam, "cpu", "float32"))
    o_gpu, d_gpu, m_gpu, v_gpu = table_numpy(camera.ray_table(cam, "cuda:0", "float32"))
    # A flag may flip only on the edge of the valid region, where the decision is within rounding.
    differ = v_cpu != v_gpu
    assert not np.any(differ & ~_boundary(v_cpu)) and differ.sum() <= max(2, 0.001 * differ.size)
    both = v_cpu & v_gpu
    scale = np.maximum(1.0, np.linalg.norm(o_cpu[both], axis=1, keepdims=True))
    np.testing.assert_allclose(o_gpu[both] / scale, o_cpu[both] / scale, rtol=0, atol=CROSS_DEVICE_TOL)
    np.testing.assert_allclose(d_gpu[both], d_cpu[both], rtol=0, atol=CROSS_DEVICE_TOL)
    np.testing.assert_allclose(m_gpu[both] / scale, m_cpu[both] / scale, rtol=0, atol=CROSS_DEVICE_TOL)
