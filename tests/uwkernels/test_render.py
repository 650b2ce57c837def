"""The ray-traced renderer (uwkernels.render) against analytic geometry and its own documented formulas.

Rays of the references come from the independent float64 NumPy models in tests/reference (lens_ref,
housing_ref); intersections with planes and spheres, the water model, vignetting, the noise statistics
and the equirectangular convention are evaluated here in float64 NumPy.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

from pipeline import presets
from pipeline.geometry import kernel_camera
from pipeline.rig import Camera, Housing
from tests.conftest import DEVICES
from tests.reference import housing_ref, lens_ref
from uwkernels import render as R

DIST_TOL_M = 1e-4  # float32 distances and points against float64 references (the brief's bound)
COLOUR_TOL = 1e-3  # colours on [0, 1]
# Reference distances beyond this are left out: at grazing incidence a float32 direction (about 1e-7 rad)
# moves a far hit by more than DIST_TOL_M.
MAX_COMPARE_M = 15.0
W, H = 160, 120


def _scaled(cam: Camera, width: int, height: int) -> Camera:
    """cam resampled to width x height (pixel centres at integers: c' = (c + 0.5) s - 0.5)."""
    sx, sy = width / cam.width, height / cam.height
    p = cam.params.copy()
    p[0] *= sx
    p[1] *= sy
    p[2] = (p[2] + 0.5) * sx - 0.5
    p[3] = (p[3] + 0.5) * sy - 0.5
    return Camera(cam.model, p, width, height, cam.T_rig_cam, cam.housing, cam.name, None, cam.fov_deg)


def _dome() -> Housing:
    T = np.eye(4)
    T[:3, 3] = (0.002, -0.001, 0.003)  # a slightly decentred dome
    return Housing("dome", thickness=0.006, inner_radius=0.05, T_housing_cam=T)


def camera(name: str, housing_indices=None) -> Camera:
    """Test cameras: a distorted pinhole in air, the fukushima camera (pinhole in an acrylic cylinder) and
    a Double Sphere fisheye in a dome; housing_indices = n overrides all three refractive indices."""
    if name == "pinhole-air":
        cam = Camera("pinhole", [130.0, 130.0, 79.5, 59.5, -0.05, 0.01, 0.0, 0.0, 0.0], W, H)
    elif name == "pinhole-cylinder":
        cam = _scaled(presets.make("fukushima").cameras[0], W, H)
    elif name == "ds-dome":
        cam = Camera("ds", [313.0, 313.0, 640.0, 512.0, -0.18, 0.59], 1280, 1024, housing=_dome(), fov_deg=180.0)
        cam = _scaled(cam, W, 128)
    elif name == "ds-air":
        cam = _scaled(Camera("ds", [313.0, 313.0, 640.0, 512.0, -0.18, 0.59], 1280, 1024, fov_deg=180.0), W, 128)
    else:
        raise KeyError(name)
    if housing_indices is not None and cam.housing is not None:
        h = cam.housing
        cam.housing = Housing(h.shape, thickness=h.thickness, T_housing_cam=h.T_housing_cam, distance=h.distance,
                              inner_radius=h.inner_radius, n_air=housing_indices, n_housing=housing_indices,
                              n_water=housing_indices, half_length=h.half_length)
    return cam


def reference_rays(cam: Camera, uv: np.ndarray):
    """Float64 water rays (camera frame) of pixels uv (N, 2): lens_ref, the field of view, housing_ref."""
    d_air, ok = lens_ref.unproject(cam.model, cam.params, uv)
    if cam.fov_deg is not None:
        ok &= d_air[:, 2] >= math.cos(math.radians(cam.fov_deg) / 2.0)
    if cam.housing is None:
        return np.zeros_like(d_air), d_air, ok
    h = cam.housing
    dims = {"thickness": h.thickness, ("distance" if h.shape == "flat" else "inner_radius"): h.size}
    o, d, ok2 = housing_ref.trace(h.shape, dims, h.T_housing_cam, h.n_air, h.n_housing, h.n_water,
                                  np.where(ok[:, None], d_air, [0.0, 0.0, 1.0]))
    return o, d, ok & ok2


def pixel_grid(cam):
    rows, cols = np.mgrid[0:cam.height, 0:cam.width]
    return np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64)


def pose(Rm, t):
    T = np.eye(4)
    T[:3, :3] = Rm
    T[:3, 3] = t
    return T


def rot(ax, ay, az):
    """Rz @ Ry @ Rx from degrees."""
    ax, ay, az = np.radians([ax, ay, az])
    Rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    Ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    Rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def material(kind, base=(0.5, 0.5, 0.5), second=(0.05, 0.05, 0.05), scale=6.0, contrast=0.8, seed=3, octaves=5):
    m = np.zeros(R.MAT_SLOTS, dtype=np.float32)
    m[R.M_KIND] = kind
    m[R.M_BASE:R.M_BASE + 3] = base
    m[R.M_SECOND:R.M_SECOND + 3] = second
    m[R.M_SCALE], m[R.M_CONTRAST], m[R.M_OCTAVES], m[R.M_SEED] = scale, contrast, octaves, seed
    return m


def quad(P0, u, v, half):
    """Corners of the square P0 +- half*u +- half*v (counter-clockwise about u x v)."""
    P0, u, v = (np.asarray(a, dtype=np.float64) for a in (P0, u, v))
    return np.array([P0 - half * u - half * v, P0 + half * u - half * v, P0 + half * u + half * v, P0 - half * u + half * v])


def upload(device, quads=(), spheres=(), materials=None):
    """quads: [(corners (4,3), material id)], spheres: [((cx, cy, cz, r), material id)]."""
    V, F, FM = [], [], []
    for corners, m in quads:
        base = len(V) * 4
        V.append(corners)
        F += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
        FM += [m, m]
    V = np.concatenate(V) if V else np.zeros((0, 3))
    S = np.array([s for s, _ in spheres], dtype=np.float64).reshape(-1, 4)
    SM = np.array([m for _, m in spheres], dtype=np.int32)
    mats = np.stack(materials if materials is not None else [material(R.MAT_NOISE)])
    return R.upload_scene(V, np.array(F, dtype=np.int32).reshape(-1, 3), np.array(FM, dtype=np.int32), S, SM, mats,
                          device=device)


def render(cam, T_world_cam, scene, device, **options):
    opts = R.RenderOptions(**{"supersample": 1, **options})
    out = R.render_camera(kernel_camera(cam), T_world_cam, scene, opts, device=device)
    return {k: getattr(out, k).numpy().copy() for k in ("image", "distance", "point", "material", "valid", "domain")}


T_WORLD_CAM = pose(rot(4.0, -7.0, 3.0), (0.2, -0.1, 0.3))
HOUSED = ("pinhole-air", "pinhole-cylinder", "ds-dome")


# ------------------------------------------------------------------------------------- analytic distances


@pytest.mark.parametrize("name", HOUSED)
def test_plane_distances_equal_analytic(device, name):
    """Distances and points of a tilted plane equal the float64 ray-plane intersection of the reference rays."""
    cam = camera(name)
    n = rot(20.0, 15.0, 0.0) @ np.array([0.0, 0.0, -1.0])  # plane normal, towards the camera
    P0 = np.array([0.3, 0.1, 2.5])
    u = np.cross(n, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    half = 40.0
    scene = upload(device, quads=[(quad(P0, u, v, half), 0)])
    out = render(cam, T_WORLD_CAM, scene, device)

    uv = pixel_grid(cam)
    o, d, ok = reference_rays(cam, uv)
    Rw, tw = T_WORLD_CAM[:3, :3], T_WORLD_CAM[:3, 3]
    ow, dw = o @ Rw.T + tw, d @ Rw.T
    with np.errstate(all="ignore"):
        s = ((P0 - ow) @ n) / (dw @ n)
    X = ow + s[:, None] * dw
    on_quad = (np.abs((X - P0) @ u) < half) & (np.abs((X - P0) @ v) < half)
    hit = ok & (s > 0) & on_quad
    near_edge = ok & (s > 0) & (np.abs(np.abs((X - P0) @ u) - half) < 1.0) | (np.abs(np.abs((X - P0) @ v) - half) < 1.0)

    valid = out["valid"].ravel().astype(bool)
    assert hit.sum() > 0.5 * hit.size
    assert np.array_equal(valid[~near_edge], hit[~near_edge])
    cmp = hit & valid & (s < MAX_COMPARE_M)
    assert cmp.sum() > 0.5 * cmp.size
    np.testing.assert_allclose(out["distance"].ravel()[cmp], s[cmp], rtol=0, atol=DIST_TOL_M)
    points_ref = o + s[:, None] * d
    np.testing.assert_allclose(out["point"].reshape(-1, 3)[cmp], points_ref[cmp], rtol=0, atol=DIST_TOL_M)
    assert np.all(out["distance"].ravel()[~valid] == 0.0) and np.all(out["material"].ravel()[~valid] == -1)


@pytest.mark.parametrize("name", HOUSED)
def test_sphere_distances_equal_analytic(device, name):
    """An analytic sphere: distances equal the float64 ray-sphere intersection (near root)."""
    cam = camera(name)
    c_world = T_WORLD_CAM[:3, :3] @ np.array([0.15, -0.1, 2.0]) + T_WORLD_CAM[:3, 3]
    r = 0.8
    scene = upload(device, spheres=[((*c_world, r), 0)])
    out = render(cam, T_WORLD_CAM, scene, device)

    o, d, ok = reference_rays(cam, pixel_grid(cam))
    c = np.linalg.inv(T_WORLD_CAM)[:3, :3] @ c_world + np.linalg.inv(T_WORLD_CAM)[:3, 3]
    oc = o - c
    b = np.sum(oc * d, axis=1)
    disc = b * b - (np.sum(oc * oc, axis=1) - r * r)
    with np.errstate(invalid="ignore"):
        s = -b - np.sqrt(disc)
    hit = ok & (disc > 0) & (s > 0)
    grazing = ok & (np.abs(disc) < 1e-3)  # rays within a hair of the silhouette
    valid = out["valid"].ravel().astype(bool)
    assert 0.05 < hit.mean() < 0.9
    assert np.array_equal(valid[~grazing], hit[~grazing])
    cmp = hit & valid & ~grazing
    np.testing.assert_allclose(out["distance"].ravel()[cmp], s[cmp], rtol=0, atol=DIST_TOL_M)
    np.testing.assert_allclose(out["point"].reshape(-1, 3)[cmp], (o + s[:, None] * d)[cmp], rtol=0, atol=DIST_TOL_M)


def test_triangulated_sphere_lies_within_its_sagitta(device):
    """The mesh path: a UV-sphere mesh (vertices on the sphere) is hit no earlier than the exact sphere and
    at a radius between r cos(delta) and r, delta the largest angular half-diagonal of a facet."""
    from pipeline.synth.scenes import Material, SceneBuilder

    cam = camera("pinhole-air")
    c, r, n_lon, n_lat = np.array([0.1, 0.05, 1.8]), 0.7, 48, 24
    b = SceneBuilder("t")
    b.sphere_mesh("s", c, r, Material("solid"), n_lon=n_lon, n_lat=n_lat)
    sc = b.build({})
    scene = R.upload_scene(sc.vertices, sc.faces, sc.face_material, sc.spheres, sc.sphere_material,
                           sc.material_table(), device=device)
    out = render(cam, np.eye(4), scene, device)
    o, d, ok = reference_rays(cam, pixel_grid(cam))
    oc = o - c
    bb = np.sum(oc * d, axis=1)
    disc = bb * bb - (np.sum(oc * oc, axis=1) - r * r)
    with np.errstate(invalid="ignore"):
        s = -bb - np.sqrt(disc)
    valid = out["valid"].ravel().astype(bool)
    assert valid.mean() > 0.2
    assert np.all(disc[valid] > 0), "the mesh lies inside its sphere: every mesh hit is a sphere hit"
    delta = 0.5 * math.hypot(math.pi / n_lat, 2 * math.pi / n_lon)
    radius = np.linalg.norm(out["point"].reshape(-1, 3)[valid] - c, axis=1)
    assert radius.max() <= r + DIST_TOL_M and radius.min() >= r * math.cos(delta) - DIST_TOL_M
    assert np.all(out["distance"].ravel()[valid] >= s[valid] - DIST_TOL_M)


# ----------------------------------------------------------------------------------------- housings


@pytest.mark.parametrize("name", ("pinhole-cylinder", "ds-dome"))
def test_equal_indices_housed_render_equals_in_air_render(device, name):
    """With n_air = n_housing = n_water the housing bends nothing: colours and hit points equal those of the
    bare lens, and the housed distance (from the outer surface) plus the origin's offset equals the in-air
    distance (from the camera centre)."""
    housed = camera(name, housing_indices=1.333)
    bare = Camera(housed.model, housed.params, housed.width, housed.height, fov_deg=housed.fov_deg)
    mats = [material(R.MAT_NOISE, (0.6, 0.4, 0.3), scale=5.0, seed=4), material(R.MAT_NOISE, (0.3, 0.5, 0.7), scale=9.0, seed=9)]
    scene = upload(device, quads=[(quad([0.0, 0.0, 3.0], [1, 0, 0], [0, 1, 0], 30.0), 0)],
                   spheres=[((0.4, 0.2, 1.5, 0.4), 1)], materials=mats)
    opts = dict(supersample=2, ambient=0.5)
    a = render(housed, np.eye(4), scene, device, **opts)
    b = render(bare, np.eye(4), scene, device, **opts)
    both = a["domain"].astype(bool) & b["domain"].astype(bool)
    # Colours are compared where every sub-pixel sample is in both domains (3 x 3 neighbourhood).
    from scipy.ndimage import binary_erosion

    inner = binary_erosion(both, np.ones((3, 3), bool))
    assert inner.mean() > 0.5
    np.testing.assert_allclose(a["image"][inner], b["image"][inner], rtol=0, atol=COLOUR_TOL)
    hit = a["valid"].astype(bool) & b["valid"].astype(bool)
    np.testing.assert_allclose(a["point"][hit], b["point"][hit], rtol=0, atol=DIST_TOL_M)
    o, _, ok = reference_rays(housed, pixel_grid(housed))
    offset = np.linalg.norm(o, axis=1).reshape(housed.height, housed.width)
    assert np.all(offset[hit] > 0.01), "the water rays must start on the housing, not at the camera centre"
    np.testing.assert_allclose(a["distance"][hit] + offset[hit], b["distance"][hit], rtol=0, atol=DIST_TOL_M)


# ------------------------------------------------------------------------------------- shading models


def _textured_scene(device):
    mats = [material(R.MAT_NOISE, (0.6, 0.5, 0.4), (0.06, 0.05, 0.02), 7.0, 0.9, 11),
            material(R.MAT_NOISE, (0.3, 0.6, 0.7), (0.03, 0.06, 0.07), 12.0, 0.9, 12),
            material(R.MAT_SOLID, (0.9, 0.2, 0.1))]
    return upload(device, quads=[(quad([0.0, 0.2, 4.0], [1, 0, 0], [0, 1, 0], 1.6), 0)],
                  spheres=[((0.35, 0.0, 2.0, 0.3), 1), ((-0.4, -0.1, 2.5, 0.25), 2)], materials=mats)


def test_water_off_gives_the_clean_texture(device):
    """One sample per pixel, bare albedo, no water or sensor effects: each pixel is the material's texture
    at its ground-truth point, and the procedural texture varies (is usable for matching)."""
    cam = camera("pinhole-air")
    scene = _textured_scene(device)
    out = render(cam, T_WORLD_CAM, scene, device, supersample=1, ambient=1.0)
    valid = out["valid"].astype(bool)
    assert valid.mean() > 0.5 and (~valid & out["domain"].astype(bool)).any()
    Pw = out["point"].reshape(-1, 3).astype(np.float64) @ T_WORLD_CAM[:3, :3].T + T_WORLD_CAM[:3, 3]
    m = out["material"].ravel()
    sel = valid.ravel()
    albedo = R.evaluate_albedo(
        scene, wp.array(m[sel], dtype=wp.int32, device=device), wp.array(Pw[sel], dtype=wp.vec3f, device=device),
        wp.array(np.ones(sel.sum(), np.int32), dtype=wp.int32, device=device)).numpy()
    np.testing.assert_allclose(out["image"].reshape(-1, 3)[sel], albedo, rtol=0, atol=2e-4)
    solid = out["material"] == 2
    np.testing.assert_array_equal(out["image"][solid], np.tile(np.float32([0.9, 0.2, 0.1]), (solid.sum(), 1)))
    assert np.all(out["image"][~valid & out["domain"].astype(bool)] == 0.0), "misses show the background (black)"
    plane = out["image"][out["material"] == 0]
    assert plane.std(axis=0).min() > 0.04
    # Non-repeating: no two 8 x 8 patches of the plane look alike (normalised cross-correlation).
    grey = out["image"].mean(axis=2)
    on_plane = out["material"] == 0
    patches = [grey[r:r + 8, c:c + 8].ravel() for r in range(0, H - 8, 8) for c in range(0, W - 8, 8)
               if on_plane[r:r + 8, c:c + 8].all()]
    P = np.array(patches) - np.mean(patches, axis=1, keepdims=True)
    P /= np.linalg.norm(P, axis=1, keepdims=True)
    ncc = P @ P.T
    assert len(P) > 40 and np.abs(ncc[~np.eye(len(P), dtype=bool)]).max() < 0.9


def test_attenuation_follows_the_image_formation_model(device):
    """I = J exp(-beta d) + B (1 - exp(-beta d)) per channel on the rendered distances; misses see B."""
    cam = camera("pinhole-cylinder")
    scene = _textured_scene(device)
    beta, B = (0.45, 0.15, 0.06), (0.08, 0.25, 0.3)
    clean = render(cam, T_WORLD_CAM, scene, device, ambient=0.7)
    wet = render(cam, T_WORLD_CAM, scene, device, ambient=0.7, water=True, beta=beta, backscatter=B)
    valid = clean["valid"].astype(bool)
    d = clean["distance"][valid].astype(np.float64)[:, None]
    e = np.exp(-np.asarray(beta) * d)
    expected = clean["image"][valid] * e + np.asarray(B) * (1.0 - e)
    np.testing.assert_allclose(wet["image"][valid], expected, rtol=0, atol=2e-6)
    np.testing.assert_array_equal(wet["distance"], clean["distance"])
    miss = clean["domain"].astype(bool) & ~valid
    assert miss.any()
    np.testing.assert_allclose(wet["image"][miss], np.broadcast_to(B, (miss.sum(), 3)), rtol=0, atol=1e-6)
    assert np.all(wet["image"][~clean["domain"].astype(bool)] == 0.0)
    # Per channel, the transmitted share falls with distance, red fastest.
    far, near = valid & (clean["distance"] > 3.5), valid & (clean["distance"] < 2.0)
    assert far.any() and near.any()
    veil = np.asarray(B) * (1 - np.exp(-np.asarray(beta) * clean["distance"][..., None]))
    ratio = (wet["image"] - veil) / np.maximum(clean["image"], 1e-6)
    assert np.all(ratio[far].mean(0) < ratio[near].mean(0))
    assert ratio[far].mean(0)[0] < ratio[far].mean(0)[2]


def test_vignetting_follows_its_polynomial(device):
    cam = camera("pinhole-air")
    scene = upload(device, quads=[(quad([0.0, 0.0, 2.0], [1, 0, 0], [0, 1, 0], 10.0), 0)],
                   materials=[material(R.MAT_SOLID, (0.8, 0.6, 0.4))])
    coeffs = (-0.3, 0.05, 0.01)
    clean = render(cam, np.eye(4), scene, device)
    vig = render(cam, np.eye(4), scene, device, vignetting=coeffs)
    rows, cols = np.mgrid[0:H, 0:W]
    rho2 = ((cols - cam.params[2]) ** 2 + (rows - cam.params[3]) ** 2) / (0.25 * (W * W + H * H))
    V = np.maximum(1 + coeffs[0] * rho2 + coeffs[1] * rho2 ** 2 + coeffs[2] * rho2 ** 3, 0.0)
    np.testing.assert_allclose(vig["image"], clean["image"] * V[..., None], rtol=0, atol=1e-6)
    assert V.min() < 0.8


def test_noise_is_reproducible_and_has_the_stated_variance(device):
    cam = camera("pinhole-air")
    grey = 0.5
    scene = upload(device, quads=[(quad([0.0, 0.0, 2.0], [1, 0, 0], [0, 1, 0], 10.0), 0)],
                   materials=[material(R.MAT_SOLID, (grey, grey, grey))])
    sigma, gain = 0.02, 0.002
    clean = render(cam, np.eye(4), scene, device)
    off = render(cam, np.eye(4), scene, device, noise_sigma=None, seed=5)
    a = render(cam, np.eye(4), scene, device, noise_sigma=sigma, noise_gain=gain, seed=5)
    b = render(cam, np.eye(4), scene, device, noise_sigma=sigma, noise_gain=gain, seed=5)
    c = render(cam, np.eye(4), scene, device, noise_sigma=sigma, noise_gain=gain, seed=6)
    np.testing.assert_array_equal(off["image"], clean["image"])
    np.testing.assert_array_equal(a["image"], b["image"])
    assert np.abs(a["image"] - c["image"]).mean() > sigma / 2
    valid = clean["valid"].astype(bool)
    res = (a["image"] - clean["image"])[valid].astype(np.float64)
    expected = math.sqrt(sigma ** 2 + gain * grey)
    n = res.size
    assert abs(res.std() / expected - 1.0) < 0.05
    assert abs(res.mean()) < 4 * expected / math.sqrt(n)
    # Channels and neighbouring pixels are independent.
    assert abs(np.corrcoef(res[:, 0], res[:, 1])[0, 1]) < 0.05
    assert len({R.frame_seed(0, f, k) for f in range(20) for k in range(4)}) == 80


# ------------------------------------------------------------------------------------------ panorama


def equirect_dirs(width, height):
    """The documented convention (uwkernels.equirect), written here with the latitude counted downwards:
    phi = -pi + 2 pi (u + 0.5)/W, lat = -pi/2 + pi (v + 0.5)/H, d = (cos lat sin phi, sin lat, cos lat cos phi)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    phi = -np.pi + 2 * np.pi * (u + 0.5) / width
    theta = -np.pi / 2 + np.pi * (v + 0.5) / height
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta), np.cos(theta) * np.cos(phi)], axis=-1)


def test_panorama_distances_of_a_sphere_shell(device):
    """Seen from its centre, a sphere shell is at its radius in every direction; seen from elsewhere, at the
    analytic distance along the documented direction of each panorama pixel; markers on the panorama's
    +z, +x and -y axes land where the convention says."""
    pw, ph = 96, 48
    C = np.array([0.3, -0.2, 0.5])
    Rwp = rot(10.0, 35.0, -5.0)
    radius = 3.0
    marker = 0.25
    spheres = [((*C, radius), 0), ((*(C + Rwp @ [0, 0, 1.5]), marker), 1), ((*(C + Rwp @ [1.5, 0, 0]), marker), 2),
               ((*(C + Rwp @ [0, -1.5, 0]), marker), 3)]
    mats = [material(R.MAT_NOISE)] + [material(R.MAT_SOLID, (1, 0, 0))] * 3
    scene = upload(device, spheres=spheres[:1], materials=mats[:1])
    opts = R.RenderOptions(supersample=2)
    out = R.render_panorama(C, Rwp, pw, ph, scene, opts, device=device)
    dist = out.distance.numpy()
    assert out.valid.numpy().all()
    np.testing.assert_allclose(dist, radius, rtol=0, atol=DIST_TOL_M)
    dirs = equirect_dirs(pw, ph)
    np.testing.assert_allclose(out.point.numpy(), dirs * radius, rtol=0, atol=DIST_TOL_M)

    eye = C + np.array([0.5, 0.2, -0.4])
    out = R.render_panorama(eye, Rwp, pw, ph, scene, opts, device=device)
    dw = dirs.reshape(-1, 3) @ Rwp.T
    oc = eye - C
    b = dw @ oc
    s = -b + np.sqrt(b * b - (oc @ oc - radius ** 2))  # inside the shell: the far root
    np.testing.assert_allclose(out.distance.numpy().ravel(), s, rtol=0, atol=DIST_TOL_M)

    scene = upload(device, spheres=spheres, materials=mats)
    mat = R.render_panorama(C, Rwp, pw, ph, scene, opts, device=device).material.numpy()
    # +z (front): phi = 0 at u = W/2 - 0.5; +x: phi = pi/2 at u = 3W/4 - 0.5; the equator at v = H/2 - 0.5.
    assert np.all(mat[ph // 2 - 1:ph // 2 + 1, pw // 2 - 1:pw // 2 + 1] == 1)
    assert np.all(mat[ph // 2 - 1:ph // 2 + 1, 3 * pw // 4 - 1:3 * pw // 4 + 1] == 2)
    assert np.all(mat[0, :] == 3), "row 0 looks up (-y)"
    assert np.all(mat[-1, :] == 0)


# ------------------------------------------------------------------------------------ inputs, devices


def test_inputs_are_checked():
    with pytest.raises(ValueError, match="face_material"):
        R.upload_scene(np.zeros((3, 3)), [[0, 1, 2]], [0, 0], np.zeros((0, 4)), [], [material(R.MAT_SOLID)])
    with pytest.raises(ValueError, match="materials outside"):
        R.upload_scene(np.zeros((3, 3)), [[0, 1, 2]], [3], np.zeros((0, 4)), [], [material(R.MAT_SOLID)])
    with pytest.raises(ValueError, match="neither"):
        R.upload_scene(np.zeros((0, 3)), np.zeros((0, 3)), [], np.zeros((0, 4)), [], [material(R.MAT_SOLID)])
    scene = upload("cpu", spheres=[((0, 0, 2, 1), 0)])
    cam = camera("pinhole-air")
    with pytest.raises(ValueError, match="mask"):
        R.render_camera(kernel_camera(cam), np.eye(4), scene, R.RenderOptions(),
                        mask=wp.zeros((10, 10), dtype=wp.uint8, device="cpu"))
    with pytest.raises(ValueError, match="supersample"):
        R.render_camera(kernel_camera(cam), np.eye(4), scene, R.RenderOptions(supersample=0))


def test_row_bands_give_identical_images():
    cam = camera("pinhole-air")
    scene = _textured_scene("cpu")
    opts = R.RenderOptions(supersample=2, noise_sigma=0.01, seed=3)
    a = R.render_camera(kernel_camera(cam), T_WORLD_CAM, scene, opts, row_bands=1).image.numpy().copy()
    b = R.render_camera(kernel_camera(cam), T_WORLD_CAM, scene, opts, row_bands=3).image.numpy().copy()
    np.testing.assert_array_equal(a, b)


@pytest.mark.cuda
def test_cpu_and_cuda_agree():
    if "cuda:0" not in DEVICES:
        pytest.skip("needs a CUDA device")
    cam = camera("pinhole-cylinder")
    outs = [render(cam, T_WORLD_CAM, _textured_scene(dev), dev, supersample=2, ambient=0.6, water=True,
                   beta=(0.3, 0.1, 0.05), backscatter=(0.05, 0.2, 0.3)) for dev in ("cpu", "cuda:0")]
    np.testing.assert_array_equal(outs[0]["valid"], outs[1]["valid"])
    v = outs[0]["valid"].astype(bool)
    np.testing.assert_allclose(outs[0]["distance"][v], outs[1]["distance"][v], rtol=0, atol=DIST_TOL_M)
    np.testing.assert_allclose(outs[0]["image"], outs[1]["image"], rtol=0, atol=COLOUR_TOL)
