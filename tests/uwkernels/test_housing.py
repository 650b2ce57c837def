"""Refraction through housings: Snell's law, the air -> water trace, and projection back through the housing.

Every trace is checked against the independent float64 NumPy reference tests/reference/housing_ref.py,
the lens side of the round trips against tests/reference/lens_ref.py. Geometric facts (axial cameras,
normal incidence, index-matched walls) are checked on their own, since they do not need a reference.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from tests.reference import housing_ref, lens_ref
from uwkernels import camera, housing
from uwkernels.housing import refract
from uwkernels.lens import MODELS
from uwkernels.types import float_types

PRECISIONS = ("float64", "float32")
MM = 1e-3  # metres per millimetre
N_AIR, N_ACRYLIC, N_GLASS, N_FRESH_WATER, N_SEA_WATER = 1.0, 1.49, 1.52, 1.333, 1.34  # REFERENCE.md section 2

# Trace agreement with the reference: positions in metres (relative beyond a metre), unit directions.
TRACE_TOL = {"float64": 1e-10, "float32": 1e-4}
# Half-width (radians) of the band around a validity decision (total internal reflection, a ray
# grazing a port) inside which the kernel's flag may differ from the reference, and its ray is too ill
# conditioned to compare. Snell's radicand 1 - e^2 (1 - c^2) holds c^2 with an absolute rounding of eps,
# so a ray within sqrt(eps) of grazing (c below it) is within rounding of the decision: 2 sqrt(eps) is
# 3e-8 rad in float64 and 7e-4 rad (0.04 degrees) in float32.
FLAG_BAND_RAD = {"float64": 2 * np.sqrt(np.finfo(np.float64).eps), "float32": 2 * np.sqrt(np.finfo(np.float32).eps)}
# Round trip water point -> pixel -> water ray: pixel error, and the share of pixels that must come back.
ROUNDTRIP_PX = {"float64": 1e-9, "float32": 1e-3}
ROUNDTRIP_MIN_VALID = 0.99
# Distances along the water ray of the round-trip points (metres): a housing's near field to far scenes.
NEAR_M, FAR_M = 0.3, 20.0


# ------------------------------------------------------------------------------------------ test kernels


@wp.kernel(enable_backward=False)
def refract_kernel(r: wp.array(dtype=Any), normal: wp.array(dtype=Any), e: wp.array(dtype=Any),
                   out: wp.array(dtype=Any), valid: wp.array(dtype=wp.uint8)):
    i = wp.tid()
    ro, ok = refract(r[i], normal[i], e[i])
    out[i] = ro
    valid[i] = wp.uint8(1) if ok else wp.uint8(0)


def _make_trace_kernel(shape: str):
    to_water = housing.TO_WATER[shape]

    @wp.kernel(enable_backward=False, module="unique")
    def trace_kernel(h: Any, d_air: wp.array(dtype=Any), origin: wp.array(dtype=Any),
                     direction: wp.array(dtype=Any), valid: wp.array(dtype=wp.uint8)):
        i = wp.tid()
        o, w, ok = wp.static(to_water)(h, d_air[i])
        origin[i] = o
        direction[i] = w
        valid[i] = wp.uint8(1) if ok else wp.uint8(0)

    return trace_kernel


TRACE_KERNELS = {shape: _make_trace_kernel(shape) for shape in (housing.NONE, *housing.SHAPES)}


# ------------------------------------------------------------------------------------------------ helpers


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_directions(rng, n):
    return unit(rng.normal(size=(n, 3)))


def tangent_basis(d):
    """Two unit vectors orthogonal to each row of d (N,3) and to each other."""
    a = np.where((np.abs(d[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    e1 = unit(np.cross(d, a))
    return e1, np.cross(d, e1)


def rotation_xyz_deg(ax, ay, az):
    """R = Rz @ Ry @ Rx for rotations about X, Y, Z in degrees (the Fukushima housing convention)."""
    return Rotation.from_euler("ZYX", [az, ay, ax], degrees=True).as_matrix()


def random_rotation(rng, min_deg=0.0, max_deg=180.0):
    axis = unit(rng.normal(size=3))
    return Rotation.from_rotvec(axis * np.radians(rng.uniform(min_deg, max_deg))).as_matrix()


class Housing:
    """One housing: shape, pose of the camera in the housing frame, indices and dimensions."""

    def __init__(self, shape, R, t, n_air, n_housing, n_water, size, thickness):
        self.shape, self.R, self.t = shape, np.asarray(R, float), np.asarray(t, float)
        self.n = (n_air, n_housing, n_water)
        self.size, self.thickness = size, thickness

    @property
    def T(self):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    @property
    def dims(self):
        key = "distance" if self.shape == "flat" else "inner_radius"
        return {key: self.size, "thickness": self.thickness}

    def pack(self):
        return housing.pack(self.R, self.t, *self.n, self.size, self.thickness)

    def ref_trace(self, dirs):
        return housing_ref.trace(self.shape, self.dims, self.T, *self.n, dirs)

    def ref_project(self, X):
        return housing_ref.project_through(self.shape, self.dims, self.T, *self.n, X)

    def inner_distance(self, dirs):
        """Distance from the camera centre to the inner surface along unit camera-frame directions."""
        d = dirs @ self.R.T
        o = self.t
        if self.shape == "flat":
            with np.errstate(all="ignore"):
                return (self.size - o[2]) / d[:, 2]
        if self.shape == "cylinder":
            d, o = d[:, 1:], o[1:]
        a = np.sum(d * d, axis=1)
        b = d @ o
        return (-b + np.sqrt(b * b - a * (o @ o - self.size ** 2))) / a


def flat_tilted(rng, n=(N_AIR, N_GLASS, N_SEA_WATER)):
    """Flat port 20 mm ahead, 3-12 mm thick, tilted 5-20 degrees, camera decentred by a few millimetres."""
    t = np.array([rng.uniform(-8, 8), rng.uniform(-8, 8), rng.uniform(-4, 4)]) * MM
    return Housing("flat", random_rotation(rng, 5.0, 20.0), t, *n, 20 * MM, rng.uniform(3, 12) * MM)


def dome_decentred(rng, n=(N_AIR, N_ACRYLIC, N_FRESH_WATER)):
    """Dome of inner radius 50 mm, 7 mm wall, camera up to 6 mm off the sphere centre."""
    t = unit(rng.normal(size=3)) * rng.uniform(2, 6) * MM
    return Housing("dome", random_rotation(rng), t, *n, 50 * MM, 7 * MM)


def cylinder_fukushima():
    """The Fukushima robot's acrylic tube (SPEC / REFERENCE.md section 2, the RSfM paper's Table 1)."""
    return Housing("cylinder", rotation_xyz_deg(0.78, -0.66, -1.20), np.array([0.61, 1.39, 35.08]) * MM,
                   N_AIR, N_ACRYLIC, N_FRESH_WATER, 46 * MM, 4 * MM)


def cylinder_on_axis(rng):
    """The Fukushima tube with the camera centre on its axis (an axial camera), rolled about the axis.

    The rotation keeps the camera's x axis exactly on the tube axis, so a ray along it is exactly parallel.
    """
    t = np.array([rng.uniform(-30, 30), 0.0, 0.0]) * MM
    a = rng.uniform(-np.pi, np.pi)
    R = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    return Housing("cylinder", R, t, N_AIR, N_ACRYLIC, N_FRESH_WATER, 46 * MM, 4 * MM)


def housing_case(name, rng):
    if name == "flat":
        return flat_tilted(rng)
    if name == "flat_thin":  # a zero-thickness port: the kernel skips the outer hit
        h = flat_tilted(rng)
        h.thickness = 0.0
        return h
    if name == "flat_tir":
        # Dense medium inside, air outside: n_air sin(theta_a) = n_water sin(theta_w) across parallel
        # planes, so rays beyond asin(1/1.5) = 41.8 degrees off the port normal are totally reflected.
        return flat_tilted(rng, n=(1.5, 1.5, 1.0))
    if name == "dome":
        return dome_decentred(rng)
    if name == "dome_tir":
        # Same dense-inside medium; with the camera 40 mm off a 50 mm dome's centre, rays whose line
        # passes more than r_out/1.5 from the centre are totally reflected at the outer surface.
        h = dome_decentred(rng, n=(1.5, 1.5, 1.0))
        h.t = unit(rng.normal(size=3)) * 40 * MM
        h.thickness = 2 * MM
        return h
    if name == "cylinder_fukushima":
        return cylinder_fukushima()
    if name == "cylinder_on_axis":
        return cylinder_on_axis(rng)
    raise KeyError(name)


TRACE_CASES = ("flat", "flat_thin", "flat_tir", "dome", "dome_tir", "cylinder_fukushima", "cylinder_on_axis")


def wp_array(a, ft, kind, device):
    return wp.array(np.ascontiguousarray(a, dtype=ft["np"]), dtype=ft[kind], device=device)


def run_trace(h: Housing, dirs, device, dtype):
    """The kernel's to_water on unit camera-frame air directions: origins, directions (float64), valid."""
    ft = float_types(dtype)
    n = dirs.shape[0]
    d = wp_array(dirs, ft, "vec3", device)
    o = wp.empty(n, dtype=ft["vec3"], device=device)
    w = wp.empty(n, dtype=ft["vec3"], device=device)
    v = wp.empty(n, dtype=wp.uint8, device=device)
    hv = ft["housing"](*h.pack().astype(ft["np"]))
    wp.launch(TRACE_KERNELS[h.shape], dim=n, inputs=[hv, d, o, w, v], device=device)
    return o.numpy().astype(np.float64), w.numpy().astype(np.float64), v.numpy().astype(bool)


def run_refract(r, normal, e, device, dtype):
    ft = float_types(dtype)
    n = r.shape[0]
    out = wp.empty(n, dtype=ft["vec3"], device=device)
    valid = wp.empty(n, dtype=wp.uint8, device=device)
    wp.launch(refract_kernel, dim=n, device=device,
              inputs=[wp_array(r, ft, "vec3", device), wp_array(normal, ft, "vec3", device),
                      wp.array(np.asarray(e, dtype=ft["np"]), dtype=ft["scalar"], device=device), out, valid])
    return out.numpy().astype(np.float64), valid.numpy().astype(bool)


def flag_band(h: Housing, dirs, delta):
    """Rows whose reference validity changes when the direction moves by delta (radians) in the tangent
    plane: the decision there is within rounding of the bound, and either flag is correct."""
    base = h.ref_trace(dirs)[2]
    e1, e2 = tangent_basis(dirs)
    band = np.zeros(dirs.shape[0], dtype=bool)
    for e in (e1, -e1, e2, -e2):
        band |= h.ref_trace(unit(dirs + delta * e))[2] != base
    return band


def lens_camera(model, index, h: Housing | None):
    typ = MODELS[model].TYPICAL[index]
    kw = {} if h is None else dict(housing=h.shape, housing_params=h.pack())
    return camera.KernelCamera(model, MODELS[model].pack(typ["params"]), typ["width"], typ["height"], **kw), typ


def pixel_grid(width, height, nx, ny, inset=0.0):
    u = np.linspace(-0.5 + inset, width - 0.5 - inset, nx)
    v = np.linspace(-0.5 + inset, height - 0.5 - inset, ny)
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


def run_unproject(cam, uv, device, dtype):
    ft = float_types(dtype)
    o, w, v = camera.unproject(cam, wp_array(uv, ft, "vec2", device))
    return o.numpy().astype(np.float64), w.numpy().astype(np.float64), v.numpy().astype(bool)


def run_project(cam, X, device, dtype):
    ft = float_types(dtype)
    uv, v = camera.project(cam, wp_array(X, ft, "vec3", device))
    return uv.numpy().astype(np.float64), v.numpy().astype(bool)


# ------------------------------------------------------------------------------------------------ refract


def snell_setup(rng, n):
    """Random unit normals N and tangents T with incidence angles theta: r = cos(theta) N + sin(theta) T."""
    normal = random_directions(rng, n)
    e1, e2 = tangent_basis(normal)
    phi = rng.uniform(0, 2 * np.pi, n)[:, None]
    tangent = np.cos(phi) * e1 + np.sin(phi) * e2
    return normal, tangent


@pytest.mark.parametrize("dtype", PRECISIONS)
def test_refract_matches_2d_snell(device, dtype, rng):
    n = 4000
    normal, tangent = snell_setup(rng, n)
    theta = rng.uniform(0.0, np.pi / 2, n)
    n1, n2 = rng.uniform(1.0, 1.9, n), rng.uniform(1.0, 1.9, n)
    r = np.cos(theta)[:, None] * normal + np.sin(theta)[:, None] * tangent
    theta_out = housing_ref.snell_2d(theta, n1, n2)
    expected_valid = np.isfinite(theta_out)
    expected = np.cos(theta_out)[:, None] * normal + np.sin(theta_out)[:, None] * tangent
    s = n1 / n2 * np.sin(theta)
    # Rows within rounding of the critical angle may go either way; the flag is pinned elsewhere.
    eps = np.finfo(float_types(dtype)["np"]).eps
    decided = np.abs(s - 1.0) > 100 * eps
    # Near the critical angle the outgoing angle is ill conditioned: d(theta_out) ~ d(s) / cos(theta_out).
    tol = (1e-13 if dtype == "float64" else 3e-6) / np.sqrt(np.maximum(1.0 - np.minimum(s, 1.0) ** 2, 1e-8))
    assert (~expected_valid).sum() > n // 10 and expected_valid.sum() > n // 2  # both regimes are sampled

    for sign in (1.0, -1.0):  # the normal may point either way
        out, valid = run_refract(r, sign * normal, n1 / n2, device, dtype)
        np.testing.assert_array_equal(valid[decided], expected_valid[decided])
        ok = valid & expected_valid
        err = np.linalg.norm(out - expected, axis=1)
        assert np.all(err[ok] <= tol[ok]), f"max error {np.max(err[ok] / tol[ok]):.3g} x tolerance"
        np.testing.assert_allclose(np.linalg.norm(out[valid], axis=1), 1.0, atol=10 * eps)


@pytest.mark.parametrize("dtype", PRECISIONS)
def test_refract_normal_incidence_is_unchanged(device, dtype, rng):
    n = 500
    normal = random_directions(rng, n)
    e = rng.uniform(0.5, 2.0, n)
    eps = np.finfo(float_types(dtype)["np"]).eps
    for r_sign in (1.0, -1.0):
        for n_sign in (1.0, -1.0):
            out, valid = run_refract(r_sign * normal, n_sign * normal, e, device, dtype)
            assert valid.all()
            np.testing.assert_allclose(out, r_sign * normal, rtol=0, atol=20 * eps)


@pytest.mark.parametrize("dtype", PRECISIONS)
def test_refract_total_internal_reflection_and_grazing(device, dtype, rng):
    n1, n2 = N_ACRYLIC, 1.0
    critical = np.arcsin(n2 / n1)  # 42.16 degrees
    margin = 1e-6 if dtype == "float64" else 1e-3
    n = 400
    normal, tangent = snell_setup(rng, n)

    def rays(theta):
        return np.cos(theta)[:, None] * normal + np.sin(theta)[:, None] * tangent

    beyond = rng.uniform(critical + margin, np.pi / 2, n)
    beyond[:2] = critical + margin, np.pi / 2  # the edges of the range, including grazing incidence
    _, valid = run_refract(rays(beyond), normal, np.full(n, n1 / n2), device, dtype)
    assert not valid.any(), f"{valid.sum()} rays beyond the critical angle refracted"

    # Just below the critical angle the ray leaves almost along the surface (about 89.9 degrees f64).
    below = np.full(n, critical - margin)
    out, valid = run_refract(rays(below), -normal, np.full(n, n1 / n2), device, dtype)
    assert valid.all()
    expected_out = housing_ref.snell_2d(below, n1, n2)
    expected = np.cos(expected_out)[:, None] * normal + np.sin(expected_out)[:, None] * tangent
    tol = 1e-8 if dtype == "float64" else 1e-2  # the angle out is ill conditioned by 1/cos(theta_out)
    np.testing.assert_allclose(out, expected, atol=tol)
    assert np.all(np.degrees(np.arccos(np.clip(np.sum(out * normal, axis=1), -1, 1))) > 85.0)

    # Grazing incidence into the denser medium leaves at the critical angle.
    grazing = np.full(n, np.pi / 2 - margin)
    out, valid = run_refract(rays(grazing), normal, np.full(n, n2 / n1), device, dtype)
    assert valid.all()
    angle = np.arccos(np.clip(np.sum(out * normal, axis=1), -1, 1))
    np.testing.assert_allclose(angle, housing_ref.snell_2d(grazing, n2, n1), atol=1e-9 if dtype == "float64" else 1e-5)


# ---------------------------------------------------------------------------------------------- to_water


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("case", TRACE_CASES)
def test_to_water_matches_reference(device, dtype, case, rng):
    h = housing_case(case, rng)
    n = 3000
    dirs = random_directions(rng, n)
    if case == "cylinder_on_axis":
        dirs[:2] = [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]  # along the axis: never leaves an infinite tube
    o, w, valid = run_trace(h, dirs, device, dtype)
    o_ref, w_ref, valid_ref = h.ref_trace(dirs)

    band = flag_band(h, dirs, FLAG_BAND_RAD[dtype])
    assert band.mean() < 0.01, "the tolerance band must stay a sliver of the sphere"
    differ = valid != valid_ref
    assert not np.any(differ & ~band), f"{np.sum(differ & ~band)} flags differ outside the band"
    assert valid_ref.sum() > n // 10
    if case == "cylinder_on_axis":
        assert not valid[:2].any()
    if case in ("flat_tir", "dome_tir"):
        assert (~valid_ref & np.isfinite(h.inner_distance(dirs)) & (h.inner_distance(dirs) > 0)).sum() > n // 20

    both = valid & valid_ref & ~band
    tol = TRACE_TOL[dtype]
    # Rays near grazing on a flat port reach the plane far away: positions compare relative to their size.
    scale = np.maximum(1.0, np.linalg.norm(o_ref[both], axis=1))
    pos_err = np.linalg.norm(o[both] - o_ref[both], axis=1) / scale
    dir_err = np.linalg.norm(w[both] - w_ref[both], axis=1)
    assert pos_err.max() <= tol, f"origin error {pos_err.max():.3g}"
    assert dir_err.max() <= tol, f"direction error {dir_err.max():.3g}"
    np.testing.assert_allclose(np.linalg.norm(w[valid], axis=1), 1.0, atol=tol)


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("index", (1.0, 1.33))
@pytest.mark.parametrize("case", ("flat", "dome", "cylinder_fukushima"))
def test_index_matched_housing_is_the_bare_lens(device, dtype, index, case, rng):
    h = housing_case(case, rng)
    h.n = (index, index, index)
    dirs = random_directions(rng, 2000)
    o, w, valid = run_trace(h, dirs, device, dtype)
    tol = TRACE_TOL[dtype]
    # Valid exactly where the ray hits the port (no refraction can fail), up to rays within rounding of
    # the port's plane.
    t_in = h.inner_distance(dirs)
    hits = np.isfinite(t_in) & (t_in > 0)
    band = flag_band(h, dirs, FLAG_BAND_RAD[dtype])
    assert not np.any((valid != hits) & ~band)
    check = valid & ~band
    np.testing.assert_allclose(w[check], dirs[check], atol=tol)
    # The origin lies on the air ray from the camera centre, ahead of it.
    along = np.sum(o[check] * dirs[check], axis=1)
    off_line = np.linalg.norm(np.cross(o[check], dirs[check]), axis=1) / np.maximum(1.0, along)
    assert np.all(along > 0)
    assert off_line.max() <= tol


@pytest.mark.parametrize("dtype", PRECISIONS)
def test_flat_port_rays_meet_its_axis(device, dtype, rng):
    tol = {"float64": 1e-12, "float32": 1e-6}[dtype]
    for _ in range(3):
        h = flat_tilted(rng)
        axis = h.R.T @ [0.0, 0.0, 1.0]  # the port normal in the camera frame, through the camera centre
        dirs = random_directions(rng, 2000)
        o, w, valid = run_trace(h, dirs, device, dtype)
        assert valid.sum() > 800
        o, w = o[valid], w[valid]
        cross = np.linalg.norm(np.cross(w, axis), axis=1)
        keep = cross > 1e-3  # rays along the axis meet it everywhere; the distance formula divides by this
        # Distance between the lines (0, axis) and (o, w): |axis . (o x w)| / |axis x w|, relative to the
        # origin's distance beyond a metre (rays near grazing reach the port far out).
        scale = np.maximum(1.0, np.linalg.norm(o, axis=1))
        dist = (np.abs(np.cross(o, w) @ axis) / cross / scale)[keep]
        assert dist.max() <= tol, f"water ray misses the port axis by {dist.max():.3g} m"


@pytest.mark.parametrize("dtype", PRECISIONS)
def test_on_axis_dome_does_not_bend_rays(device, dtype, rng):
    h = dome_decentred(rng)
    h.t = np.zeros(3)
    dirs = random_directions(rng, 2000)
    o, w, valid = run_trace(h, dirs, device, dtype)
    assert valid.all()
    tol = TRACE_TOL[dtype]
    np.testing.assert_allclose(w, dirs, atol=tol)
    np.testing.assert_allclose(o, dirs * (h.size + h.thickness), atol=tol)


# ------------------------------------------------------------------------------------- project round trips

LENS_SETS = [(model, i) for model in MODELS for i in range(len(MODELS[model].TYPICAL))]

def roundtrip_housing(shape, rng):
    return {"flat": flat_tilted, "dome": dome_decentred, "cylinder": lambda r: cylinder_fukushima()}[shape](rng)


def roundtrip(device, dtype, shape, model, index, rng):
    """Unproject a pixel grid covering the image, put a point on each water ray, project it back.

    Returns (housing, lens TYPICAL set, pixels, unprojection valid, points, pixels back, projection valid).
    """
    h = roundtrip_housing(shape, rng)
    cam, typ = lens_camera(model, index, h)
    # The grid is inset by 0.01 px from the image border: a pixel exactly on it may come back outside
    # by rounding and is then correctly flagged.
    uv = pixel_grid(cam.width, cam.height, 64, 48, inset=0.01)
    o, w, valid = run_unproject(cam, uv, device, dtype)
    assert valid.sum() > 0.2 * len(uv)
    s = np.exp(rng.uniform(np.log(NEAR_M), np.log(FAR_M), len(uv)))
    X = o + s[:, None] * w
    X[~valid] = 1.0  # any finite point; these rows are not checked
    uv_back, valid_back = run_project(cam, X, device, dtype)
    return h, typ, uv, valid, X, uv_back, valid_back


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("shape", tuple(housing.SHAPES))
@pytest.mark.parametrize("model,index", LENS_SETS)
def test_project_roundtrips_unproject(device, dtype, shape, model, index, rng):
    h, typ, uv, valid, X, uv_back, valid_back = roundtrip(device, dtype, shape, model, index, rng)
    returned = valid & valid_back
    err = np.linalg.norm(uv_back - uv, axis=1)
    # Every pixel marked valid is right; the others are flagged, never returned wrong.
    wrong = returned & ~(err <= ROUNDTRIP_PX[dtype])
    assert not wrong.any(), (
        f"{wrong.sum()} pixels back valid but wrong, worst {err[wrong].max():.3g} px at {uv[wrong][np.argmax(err[wrong])]}")
    if dtype == "float64":
        # The solved air direction against the reference's own solver, on a few points.
        pick = rng.choice(np.flatnonzero(returned), size=min(8, returned.sum()), replace=False)
        d_ref, ok_ref = h.ref_project(X[pick])
        assert ok_ref.all()
        d_kernel, ok = lens_ref.unproject(model, typ["params"], uv_back[pick])
        assert ok.all()
        np.testing.assert_allclose(d_kernel, d_ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("shape", tuple(housing.SHAPES))
@pytest.mark.parametrize("model,index", LENS_SETS)
def test_project_returns_almost_every_pixel(device, dtype, shape, model, index, rng):
    # Wide lenses see through a flat port or along a tube close to grazing incidence, where the inverse
    # is worst conditioned: those pixels are the ones this share is about.
    h, typ, uv, valid, X, uv_back, valid_back = roundtrip(device, dtype, shape, model, index, rng)
    returned = valid & valid_back
    assert returned.sum() >= ROUNDTRIP_MIN_VALID * valid.sum(), (
        f"only {returned.sum()} of {valid.sum()} pixels project back valid")


# --------------------------------------------------------------------------------------------- bad input

BAD_INPUT_LENSES = [("pinhole", 0), ("kb4", 1), ("ds", 1), ("ts", 1)]


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("shape", (housing.NONE, *housing.SHAPES))
@pytest.mark.parametrize("model,index", BAD_INPUT_LENSES)
def test_nan_input_is_invalid(device, dtype, shape, model, index, rng):
    h = None if shape == housing.NONE else roundtrip_housing(shape, rng)
    cam, _ = lens_camera(model, index, h)
    nan = np.nan
    c = np.array([cam.width / 2, cam.height / 2])
    uv = np.array([[nan, c[1]], [c[0], nan], [nan, nan], [np.inf, c[1]], [-np.inf, -np.inf]])
    _, _, valid = run_unproject(cam, uv, device, dtype)
    assert not valid.any()
    X = rng.normal(size=(3, 3)) + [0.0, 0.0, 3.0]
    X = np.array([[nan, X[0, 1], X[0, 2]], [X[1, 0], nan, X[1, 2]], [X[2, 0], X[2, 1], nan], [nan, nan, nan],
                  [0.0, 0.0, np.inf], [np.inf, 0.0, 1.0], [0.0, 0.0, 0.0]])
    _, valid = run_project(cam, X, device, dtype)
    assert not valid.any(), f"rows {np.flatnonzero(valid)} marked valid"


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("shape", tuple(housing.SHAPES))
@pytest.mark.parametrize("model,index", [("kb4", 1), ("ts", 1), ("pinhole", 0)])
def test_points_inside_the_housing_are_invalid(device, dtype, shape, model, index, rng):
    h = roundtrip_housing(shape, rng)
    cam, _ = lens_camera(model, index, h)
    uv = pixel_grid(cam.width, cam.height, 40, 30, inset=0.5)
    o, w, valid = run_unproject(cam, uv, device, "float64")
    # Air directions of those pixels from the reference lens, then points between the camera and the
    # inner wall, and inside the wall itself (between the inner hit and the water-ray origin).
    d_air, ok = lens_ref.unproject(model, MODELS[model].TYPICAL[index]["params"], uv)
    keep = valid & ok
    d_air, o = d_air[keep], o[keep]
    t_in = h.inner_distance(d_air)
    frac = rng.uniform(0.02, 0.98, len(t_in))
    inside_air = d_air * (frac * t_in)[:, None]
    x_inner = d_air * t_in[:, None]
    inside_wall = x_inner + frac[:, None] * (o - x_inner)  # on the straight path through the wall
    for X in (inside_air, inside_wall):
        _, valid_back = run_project(cam, X, device, dtype)
        assert not valid_back.any(), f"{valid_back.sum()} of {len(X)} points inside the housing marked valid"


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("model,index", [("kb4", 1), ("ts", 1)])
def test_points_behind_a_flat_port_are_invalid(device, dtype, model, index, rng):
    # A 220-degree lens sees these points in air; behind the port's outer plane they are not in water.
    h = flat_tilted(rng)
    cam, _ = lens_camera(model, index, h)
    n = 2000
    z_outer = h.size + h.thickness
    X_h = np.stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-3.0, z_outer - 1e-4, n)], axis=1)
    X_cam = (X_h - h.t) @ h.R  # R^T (X_h - t), row-wise
    _, valid = run_project(cam, X_cam, device, dtype)
    assert not valid.any(), f"{valid.sum()} of {n} points behind the port marked valid"
    # Control: the same lens sees the mirrored points in front of the port.
    X_h[:, 2] = 2 * z_outer - X_h[:, 2] + 0.5
    _, valid = run_project(cam, (X_h - h.t) @ h.R, device, dtype)
    assert valid.mean() > 0.3
