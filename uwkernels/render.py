"""Ray-traced synthetic underwater images through the exact camera models (lens + housing), with ground truth.

Every sub-pixel sample of a camera image is the water ray of the camera model (``uwkernels.camera``:
lens unprojection, then refraction through the housing), moved into the world by T_world_cam and cast
against the scene: one ``wp.Mesh`` of triangles (``wp.mesh_query_ray``) plus analytic spheres (exact
ground truth for tests). Kernels are generated per (lens, housing) at import time with
``wp.static(KERNELS[(lens, housing)]["unproject_pixel"])``, so there is no branch on the model per pixel.

Shading of a hit (all float32):

- albedo ``a`` from the hit's material (per triangle face, or per sphere; see ``MAT_*`` and the slot
  layout below): a procedural solid texture evaluated at the 3-D world point (multi-octave Perlin noise,
  ``wp.noise``: continuous, non-periodic, so it never repeats and suits image matching), an analytic
  chessboard in the board's own frame (exact corners), or a flat colour;
- a view-independent light: J = a * (ambient + (1 - ambient) * max(0, n.l)), n the surface normal turned
  towards the ray, l the unit direction towards a distant light fixed in the world (ambient = 1 gives the
  bare albedo). A light fixed in the world keeps colours the same in every view, as matching assumes;
- water (per channel c, d = water path length, metres): I_c = J_c exp(-beta_c d) + B_c (1 - exp(-beta_c d))
  (the attenuation-plus-backscatter image-formation model of underwater vision, with one coefficient per
  channel for both terms). d is measured from the water ray's origin on the outer housing surface: the
  path inside the housing (a few millimetres of air and acrylic) attenuates negligibly and is left out.
  A ray that hits nothing sees the veiling light B (d -> infinity), or ``background`` with water off.

Per pixel, after averaging its S x S sub-pixel samples (sample (i, j) at u = col + (i + (j + 0.5)/S)/S - 0.5,
v = row + (j + (i + 0.5)/S)/S - 0.5: the canonical multi-jittered pattern, one sample per cell of the
S x S grid and one per row and column of the S^2 x S^2 grid, so an edge's coverage, and with it the edge
position seen by a corner detector, is resolved to 1/S^2 of a pixel in every direction, where a regular
grid resolves edges near the pixel axes only to 1/S; optionally (psf_sigma > 0) the pattern is spread
into a Gaussian pixel filter of that standard deviation, an optical blur that spares sub-pixel detectors
the bias a hard pixel box gives them; samples outside the camera's domain count as black, which
antialiases the image-circle edge):

- vignetting V = max(0, 1 + v1 rho^2 + v2 rho^4 + v3 rho^6), rho = |(u, v) - (cx, cy)| / half image diagonal;
- sensor noise: I + sqrt(sigma^2 + gain * I) * N(0, 1) per channel (read noise plus a signal-dependent,
  Poisson-like shot term), from a counter-based generator ``wp.rand_init(seed, pixel index)``, so a seed
  reproduces the noise exactly; the result is clamped to [0, 1].

Ground truth comes from the pixel-centre ray (u = col, v = row): the distance along the water ray from its
origin to the hit, the hit point in the camera frame, the material id of the hit, the domain flag (the
centre ray is valid for the lens, its field of view, the housing and the mask) and the valid flag (domain
and a hit). Invalid pixels hold distance 0, point (0, 0, 0), material -1.

Equirectangular panorama (``render_panorama``), in the convention of ``uwkernels.equirect`` shared with the
stitcher: the panorama frame P has the rig frame's axes (x right, y down, z front) and its origin at the
panorama centre; for a W x H image with pixel centres at integers, longitude phi = atan2(x, z) in
[-pi, pi) runs across the width, phi = 2 pi (u + 0.5) / W - pi (phi = 0, the rig's +z front, at
u = W/2 - 0.5; +x at u = 3W/4 - 0.5), and latitude theta = asin(-y) in [-pi/2, pi/2] down the height,
theta = pi/2 - pi (v + 0.5) / H (row 0 looks up, -y); the unit direction is
(cos theta sin phi, -sin theta, cos theta cos phi). Panorama rays start at the centre in water without a
housing (no vignetting, no noise).

Material slots (float32, ``MAT_SLOTS`` per material):
    0 kind (MAT_NOISE, MAT_CHECKER, MAT_SOLID)
    1-3 base colour (noise: mean colour; checker: light squares and margin; solid: the colour)
    4-6 second colour (noise: hue variation; checker: dark squares)
    7 scale (noise: features per metre)  8 contrast (noise)  9 octaves (noise)  10 seed (noise)
    11 square size (checker, metres)  12 inner corners along x  13 inner corners along y
    14-16 board origin (first inner corner, world)  17-19 board x axis (unit, world)  20-22 board y axis
    23-25 back-side colour (checker: the face whose winding normal points away from the ray's origin)
The board's inner corner (i, j) lies at origin + s*(i*x_axis + j*y_axis); the squares cover
x in [-s, cols*s] and y in [-s, rows*s] with the square (-1, -1) dark; outside them the light colour.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from . import housing as housing_mod
from .bands import launch_rows
from . import lens as lens_mod
from .camera import KERNELS, KernelCamera, device_params, mask_ok
from .equirect import pixel_to_dir
from .types import housing_params32, lens_params32

MAT_SLOTS = 32
MAT_NOISE, MAT_CHECKER, MAT_SOLID = 0, 1, 2
M_KIND, M_BASE, M_SECOND, M_SCALE, M_CONTRAST, M_OCTAVES, M_SEED = 0, 1, 4, 7, 8, 9, 10
M_SQUARE, M_COLS, M_ROWS, M_ORIGIN, M_AXIS_X, M_AXIS_Y, M_BACK = 11, 12, 13, 14, 17, 20, 23

_MAT_NOISE = wp.constant(MAT_NOISE)
_MAT_CHECKER = wp.constant(MAT_CHECKER)
_MAX_OCTAVES = wp.constant(10)
# Rays are cast to this distance (metres); farther surfaces count as misses.
T_MAX_M = 1.0e4
_T_MAX = wp.constant(wp.float32(T_MAX_M))
# The octave step of the noise: 2.03 rather than 2 (and a shift per octave) keeps the lattices of
# successive octaves from lining up, which would show as a grid.
_LACUNARITY = wp.constant(wp.float32(2.03))
# Perlin fBm has a standard deviation of about 0.17 (measured over 1e6 samples); this gain brings a
# texture of contrast 1 to about +-50 % of its base colour.
_NOISE_GAIN = wp.constant(wp.float32(2.5))


@wp.struct
class SceneDevice:
    """The scene on the device: one triangle mesh with per-face material ids, analytic spheres, materials."""

    mesh: wp.uint64
    has_mesh: int
    face_material: wp.array(dtype=wp.int32)
    spheres: wp.array(dtype=wp.vec4f)  # centre (world, metres), radius
    sphere_material: wp.array(dtype=wp.int32)
    n_spheres: int
    materials: wp.array2d(dtype=wp.float32)  # (n_materials, MAT_SLOTS)


@wp.struct
class OptionsDevice:
    supersample: int
    psf_sigma: wp.float32
    ambient: wp.float32
    light_dir: wp.vec3f
    background: wp.vec3f
    water_on: int
    beta: wp.vec3f
    backscatter: wp.vec3f
    vignetting_on: int
    vignetting: wp.vec3f
    noise_on: int
    noise_sigma: wp.float32
    noise_gain: wp.float32
    seed: int


# ------------------------------------------------------------------------------------------ device functions


@wp.func
def _vec(m: wp.array2d(dtype=wp.float32), row: int, slot: int):
    return wp.vec3f(m[row, slot], m[row, slot + 1], m[row, slot + 2])


@wp.func
def fbm(seed: int, p: wp.vec3f, octaves: int):
    """Fractal sum of ``octaves`` Perlin octaves (amplitude halving, frequency x2.03), normalised by the
    summed amplitudes; zero mean, standard deviation about 0.17."""
    s = wp.float32(0.0)
    amp = wp.float32(1.0)
    norm = wp.float32(0.0)
    q = p
    for o in range(wp.min(octaves, _MAX_OCTAVES)):
        s += amp * wp.noise(wp.rand_init(seed, o), q)
        norm += amp
        amp *= wp.float32(0.5)
        q = q * _LACUNARITY + wp.vec3f(17.13, 3.71, 9.27)
    if norm == wp.float32(0.0):
        return wp.float32(0.0)
    return s / norm


@wp.func
def albedo(materials: wp.array2d(dtype=wp.float32), m: int, p: wp.vec3f, front: int):
    """Albedo (RGB in [0, 1]) of material m at the world point p; front = 0 on a face seen from its back."""
    kind = int(materials[m, M_KIND])
    base = _vec(materials, m, M_BASE)
    second = _vec(materials, m, M_SECOND)
    if kind == _MAT_CHECKER:
        if front == 0:
            return _vec(materials, m, M_BACK)
        s = materials[m, M_SQUARE]
        rel = p - _vec(materials, m, M_ORIGIN)
        bx = wp.dot(rel, _vec(materials, m, M_AXIS_X)) / s
        by = wp.dot(rel, _vec(materials, m, M_AXIS_Y)) / s
        if bx < wp.float32(-1.0) or by < wp.float32(-1.0) or bx >= materials[m, M_COLS] or by >= materials[m, M_ROWS]:
            return base
        parity = (int(wp.floor(bx)) + int(wp.floor(by))) & 1
        if parity == 0:
            return second
        return base
    if kind == _MAT_NOISE:
        seed = int(materials[m, M_SEED])
        q = p * materials[m, M_SCALE]
        contrast = materials[m, M_CONTRAST]
        detail = fbm(seed, q, int(materials[m, M_OCTAVES]))
        hue = fbm(seed + 7919, q * wp.float32(0.31) + wp.vec3f(5.2, 1.3, 7.7), 3)
        spots = fbm(seed + 104729, q * wp.float32(1.7) + wp.vec3f(2.9, 8.1, 0.6), 2)
        c = base * (wp.float32(1.0) + contrast * _NOISE_GAIN * detail) + second * (_NOISE_GAIN * hue)
        # Sparse dark blotches: distinct blobs give matchers features at a coarser scale than the fBm.
        blot = wp.smoothstep(wp.float32(0.18), wp.float32(0.3), spots)
        c = c * (wp.float32(1.0) - wp.float32(0.6) * contrast * blot)
        return wp.vec3f(wp.clamp(c[0], 0.0, 1.0), wp.clamp(c[1], 0.0, 1.0), wp.clamp(c[2], 0.0, 1.0))
    return base


@wp.func
def trace(scene: SceneDevice, o: wp.vec3f, d: wp.vec3f):
    """Nearest hit of the ray o + t d (world, unit d) with the mesh and the spheres.

    Returns (hit, t, unit normal (world, either orientation), material id, front): front = 1 when the
    ray meets the face's winding-normal side (spheres: the outside).
    """
    t_best = wp.float32(_T_MAX)
    hit = int(0)
    mat = int(-1)
    nrm = wp.vec3f(0.0, 0.0, 1.0)
    front = int(1)
    if scene.has_mesh != 0:
        q = wp.mesh_query_ray(scene.mesh, o, d, _T_MAX)
        if q.result:
            t_best = q.t
            hit = 1
            mat = scene.face_material[q.face]
            nrm = q.normal
            front = 1 if q.sign > wp.float32(0.0) else 0
    for i in range(scene.n_spheres):
        sph = scene.spheres[i]
        c = wp.vec3f(sph[0], sph[1], sph[2])
        r = sph[3]
        oc = o - c
        b = wp.dot(oc, d)
        # Discriminant from the perpendicular offset (no cancellation of b^2 - |oc|^2 + r^2), roots by
        # the product rule t0 * t1 = |oc|^2 - r^2 (no cancellation of -b +- sqrt).
        perp = oc - b * d
        disc = r * r - wp.dot(perp, perp)
        if disc >= wp.float32(0.0):
            sq = wp.sqrt(disc)
            qv = -(b + wp.sign(b) * sq)
            if b == wp.float32(0.0):
                qv = sq
            t0 = qv
            t1 = wp.float32(_T_MAX)
            if qv != wp.float32(0.0):
                t1 = (wp.dot(oc, oc) - r * r) / qv
            tn = wp.min(t0, t1)
            tf = wp.max(t0, t1)
            tt = tn
            if tt <= wp.float32(0.0):
                tt = tf
            if tt > wp.float32(0.0) and tt < t_best:
                t_best = tt
                hit = 1
                mat = scene.sphere_material[i]
                nrm = (o + tt * d - c) / r
                front = 1 if wp.dot(oc, oc) > r * r else 0
    return hit, t_best, nrm, mat, front


@wp.func
def water(opts: OptionsDevice, j: wp.vec3f, dist: wp.float32):
    """I = J exp(-beta d) + B (1 - exp(-beta d)) per channel (identity with the water model off)."""
    if opts.water_on == 0:
        return j
    e = wp.vec3f(wp.exp(-opts.beta[0] * dist), wp.exp(-opts.beta[1] * dist), wp.exp(-opts.beta[2] * dist))
    return wp.cw_mul(j, e) + wp.cw_mul(opts.backscatter, wp.vec3f(1.0, 1.0, 1.0) - e)


@wp.func
def radiance(scene: SceneDevice, opts: OptionsDevice, o: wp.vec3f, d: wp.vec3f):
    """Colour seen along the water ray (world frame): shading at the hit, then the water model."""
    hit, t, nrm, mat, front = trace(scene, o, d)
    if hit == 0:
        if opts.water_on != 0:
            return opts.backscatter
        return opts.background
    p = o + t * d
    a = albedo(scene.materials, mat, p, front)
    n = nrm
    if wp.dot(n, d) > wp.float32(0.0):
        n = -n
    lam = wp.max(wp.dot(n, opts.light_dir), wp.float32(0.0))
    j = a * (opts.ambient + (wp.float32(1.0) - opts.ambient) * lam)
    return water(opts, j, t)


@wp.func
def sensor(opts: OptionsDevice, c: wp.vec3f, uv: wp.vec2f, centre: wp.vec2f, inv_half_diag: wp.float32,
           pixel_index: int):
    """Vignetting, then read and shot noise, then clamping to [0, 1]."""
    out = c
    if opts.vignetting_on != 0:
        r = (uv - centre) * inv_half_diag
        r2 = wp.dot(r, r)
        v = wp.float32(1.0) + r2 * (opts.vignetting[0] + r2 * (opts.vignetting[1] + r2 * opts.vignetting[2]))
        out = out * wp.max(v, wp.float32(0.0))
    if opts.noise_on != 0:
        st = wp.rand_init(opts.seed, pixel_index)
        s2 = opts.noise_sigma * opts.noise_sigma
        n0 = wp.randn(st)
        n1 = wp.randn(st)
        n2 = wp.randn(st)
        out = wp.vec3f(out[0] + wp.sqrt(s2 + opts.noise_gain * wp.max(out[0], 0.0)) * n0,
                       out[1] + wp.sqrt(s2 + opts.noise_gain * wp.max(out[1], 0.0)) * n1,
                       out[2] + wp.sqrt(s2 + opts.noise_gain * wp.max(out[2], 0.0)) * n2)
    return wp.vec3f(wp.clamp(out[0], 0.0, 1.0), wp.clamp(out[1], 0.0, 1.0), wp.clamp(out[2], 0.0, 1.0))


@wp.func
def subpixel_offset(i: int, j: int, inv: wp.float32, psf_sigma: wp.float32):
    """Offset from the pixel centre of sub-pixel sample (i, j) of S x S (inv = 1/S).

    The canonical multi-jittered pattern (Chiu, Shirley, Wang 1994): one sample per cell of the S x S
    grid and, at the same time, one per row and per column of the S^2 x S^2 grid. With psf_sigma > 0 the
    pattern's coordinates go through the inverse normal CDF, sqrt(2) sigma erfinv(2 xi - 1), so that the
    equally weighted samples follow a Gaussian pixel filter of that standard deviation (pixels) instead
    of the pixel's box."""
    x = (wp.float32(i) + (wp.float32(j) + wp.float32(0.5)) * inv) * inv
    y = (wp.float32(j) + (wp.float32(i) + wp.float32(0.5)) * inv) * inv
    if psf_sigma > wp.float32(0.0):
        k = wp.float32(1.4142135623730951) * psf_sigma
        return wp.vec2f(k * wp.erfinv(wp.float32(2.0) * x - wp.float32(1.0)),
                        k * wp.erfinv(wp.float32(2.0) * y - wp.float32(1.0)))
    return wp.vec2f(x - wp.float32(0.5), y - wp.float32(0.5))


# ------------------------------------------------------------------------------------------------- kernels


@wp.func
def _write_hit(hit: bool, t: wp.float32, p: wp.vec3f, mat: int, row: int, col: int,
               distance: wp.array2d(dtype=wp.float32), point: wp.array2d(dtype=wp.vec3f),
               material: wp.array2d(dtype=wp.int32), valid: wp.array2d(dtype=wp.uint8)):
    """The ground truth of one pixel: distance t, point p and material of a hit, or zeros and material -1."""
    if hit:
        distance[row, col] = t
        point[row, col] = p
        material[row, col] = mat
        valid[row, col] = wp.uint8(1)
    else:
        distance[row, col] = wp.float32(0.0)
        point[row, col] = wp.vec3f(0.0, 0.0, 0.0)
        material[row, col] = -1
        valid[row, col] = wp.uint8(0)


def _make_camera_kernel(lens_name: str, shape: str):
    unproject_pixel = KERNELS[(lens_name, shape)]["unproject_pixel"]

    @wp.kernel(enable_backward=False, module="unique")
    def render_camera(k: lens_params32, h: housing_params32, cos_half_fov: wp.float32,
                      mask: wp.array2d(dtype=wp.uint8), use_mask: int,
                      R_world_cam: wp.mat33f, t_world_cam: wp.vec3f, scene: SceneDevice, opts: OptionsDevice,
                      row0: int, image: wp.array2d(dtype=wp.vec3f), distance: wp.array2d(dtype=wp.float32),
                      point: wp.array2d(dtype=wp.vec3f), material: wp.array2d(dtype=wp.int32),
                      valid: wp.array2d(dtype=wp.uint8), domain: wp.array2d(dtype=wp.uint8)):
        r, col = wp.tid()
        row = r + row0
        width = image.shape[1]
        height = image.shape[0]
        s = opts.supersample
        inv = wp.float32(1.0) / wp.float32(s)
        acc = wp.vec3f(0.0, 0.0, 0.0)
        for j in range(s):
            for i in range(s):
                off = subpixel_offset(i, j, inv, opts.psf_sigma)
                uv = wp.vec2f(wp.float32(col) + off[0], wp.float32(row) + off[1])
                o, d, ok = wp.static(unproject_pixel)(k, h, uv, cos_half_fov)
                if ok and mask_ok(mask, uv, use_mask):
                    acc += radiance(scene, opts, R_world_cam * o + t_world_cam, R_world_cam * d)
        acc = acc * (inv * inv)

        uvc = wp.vec2f(wp.float32(col), wp.float32(row))
        oc, dc, okc = wp.static(unproject_pixel)(k, h, uvc, cos_half_fov)
        okc = okc and mask_ok(mask, uvc, use_mask)
        hit = int(0)
        t = wp.float32(0.0)
        mat = int(-1)
        if okc:
            hit, t, nrm, mat, front = trace(scene, R_world_cam * oc + t_world_cam, R_world_cam * dc)
        half_diag = wp.float32(0.5) * wp.sqrt(wp.float32(width * width + height * height))
        image[row, col] = sensor(opts, acc, uvc, wp.vec2f(k[2], k[3]), wp.float32(1.0) / half_diag,
                                 row * width + col)
        domain[row, col] = wp.uint8(1) if okc else wp.uint8(0)
        _write_hit(okc and hit != 0, t, oc + t * dc, mat, row, col, distance, point, material, valid)

    return render_camera


@wp.kernel(enable_backward=False)
def render_panorama_kernel(centre_world: wp.vec3f, R_world_pano: wp.mat33f, scene: SceneDevice,
                           opts: OptionsDevice, row0: int, image: wp.array2d(dtype=wp.vec3f),
                           distance: wp.array2d(dtype=wp.float32), point: wp.array2d(dtype=wp.vec3f),
                           material: wp.array2d(dtype=wp.int32), valid: wp.array2d(dtype=wp.uint8)):
    r, col = wp.tid()
    row = r + row0
    width = image.shape[1]
    height = image.shape[0]
    s = opts.supersample
    inv = wp.float32(1.0) / wp.float32(s)
    acc = wp.vec3f(0.0, 0.0, 0.0)
    for j in range(s):
        for i in range(s):
            off = subpixel_offset(i, j, inv, opts.psf_sigma)
            d = pixel_to_dir(wp.float32(col) + off[0], wp.float32(row) + off[1], width, height)
            acc += radiance(scene, opts, centre_world, R_world_pano * d)
    image[row, col] = acc * (inv * inv)
    dc = pixel_to_dir(wp.float32(col), wp.float32(row), width, height)
    hit, t, nrm, mat, front = trace(scene, centre_world, R_world_pano * dc)
    _write_hit(hit != 0, t, t * dc, mat, row, col, distance, point, material, valid)


@wp.kernel(enable_backward=False)
def albedo_kernel(materials: wp.array2d(dtype=wp.float32), material: wp.array(dtype=wp.int32),
                  points: wp.array(dtype=wp.vec3f), front: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec3f)):
    i = wp.tid()
    out[i] = albedo(materials, material[i], points[i], front[i])


CAMERA_KERNELS = {(ln, sh): _make_camera_kernel(ln, sh)
                  for ln in lens_mod.MODELS for sh in (housing_mod.NONE, *housing_mod.SHAPES)}


# ----------------------------------------------------------------------------------------- launch functions


@dataclasses.dataclass
class SceneArrays:
    """A scene uploaded to one device. Keep this object alive while its ``device`` struct is in use (the
    struct refers to the mesh by id)."""

    mesh: wp.Mesh | None
    points: wp.array | None
    indices: wp.array | None
    face_material: wp.array
    spheres: wp.array
    sphere_material: wp.array
    materials: wp.array
    device: SceneDevice


def upload_scene(vertices, faces, face_material, spheres, sphere_material, materials, device="cpu") -> SceneArrays:
    """Build the device scene from host arrays.

    vertices (V, 3) world metres; faces (F, 3) int vertex indices; face_material (F,) int; spheres (S, 4)
    centre and radius (metres); sphere_material (S,) int; materials (M, MAT_SLOTS). F or S may be zero.
    The BVH is built on ``device`` (CPU or CUDA); Warp meshes take float32 points.
    """
    vertices = np.ascontiguousarray(np.asarray(vertices, dtype=np.float32).reshape(-1, 3))
    faces = np.ascontiguousarray(np.asarray(faces, dtype=np.int32).reshape(-1, 3))
    face_material = np.ascontiguousarray(np.asarray(face_material, dtype=np.int32).reshape(-1))
    spheres = np.ascontiguousarray(np.asarray(spheres, dtype=np.float32).reshape(-1, 4))
    sphere_material = np.ascontiguousarray(np.asarray(sphere_material, dtype=np.int32).reshape(-1))
    materials = np.ascontiguousarray(np.asarray(materials, dtype=np.float32).reshape(-1, MAT_SLOTS))
    if face_material.shape[0] != faces.shape[0]:
        raise ValueError(f"face_material has {face_material.shape[0]} entries for {faces.shape[0]} faces")
    if sphere_material.shape[0] != spheres.shape[0]:
        raise ValueError(f"sphere_material has {sphere_material.shape[0]} entries for {spheres.shape[0]} spheres")
    n_mat = materials.shape[0]
    for what, ids in (("face_material", face_material), ("sphere_material", sphere_material)):
        if ids.size and (ids.min() < 0 or ids.max() >= n_mat):
            raise ValueError(f"{what} refers to materials outside 0..{n_mat - 1}")
    if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[0]):
        raise ValueError(f"faces refer to vertices outside 0..{vertices.shape[0] - 1}")
    if faces.shape[0] == 0 and spheres.shape[0] == 0:
        raise ValueError("the scene has neither triangles nor spheres")

    def arr(a, dtype):
        # Warp arrays of length 0 are avoided: a one-element placeholder stands in (counts say how many are real).
        if a.shape[0] == 0:
            a = np.zeros((1,) + a.shape[1:], dtype=a.dtype)
        return wp.array(a, dtype=dtype, device=device)

    mesh = points = indices = None
    if faces.shape[0]:
        points = wp.array(vertices, dtype=wp.vec3f, device=device)
        indices = wp.array(faces.reshape(-1), dtype=wp.int32, device=device)
        mesh = wp.Mesh(points=points, indices=indices)
    sd = SceneDevice()
    sd.mesh = mesh.id if mesh is not None else wp.uint64(0)
    sd.has_mesh = 1 if mesh is not None else 0
    sd.face_material = arr(face_material, wp.int32)
    sd.spheres = arr(spheres, wp.vec4f)
    sd.sphere_material = arr(sphere_material, wp.int32)
    sd.n_spheres = int(spheres.shape[0])
    sd.materials = wp.array(materials, dtype=wp.float32, device=device)
    return SceneArrays(mesh, points, indices, sd.face_material, sd.spheres, sd.sphere_material, sd.materials, sd)


@dataclasses.dataclass
class RenderOptions:
    """How a frame is formed. Colours are linear RGB in [0, 1]; beta in 1/m; each effect switchable.

    supersample: S for S x S sub-pixel samples per pixel; psf_sigma: 0 for the pixel's box, else the
    standard deviation (pixels) of a Gaussian pixel filter the samples follow (use S >= 6 with it).
    ambient in [0, 1] (1 = bare albedo) and light_dir (world, towards the light). water: per-channel beta and backscatter B, or off.
    vignetting: (v1, v2, v3) of V = 1 + v1 rho^2 + v2 rho^4 + v3 rho^6, or off. noise: read-noise sigma and
    shot-noise gain (variance sigma^2 + gain * I), or off; seed selects the noise (see ``frame_seed``).
    """

    supersample: int = 2
    psf_sigma: float = 0.0
    ambient: float = 1.0
    light_dir: tuple = (0.3, -1.0, 0.2)
    background: tuple = (0.0, 0.0, 0.0)
    water: bool = False
    beta: tuple = (0.0, 0.0, 0.0)
    backscatter: tuple = (0.0, 0.0, 0.0)
    vignetting: tuple | None = None
    noise_sigma: float | None = None
    noise_gain: float = 0.0
    seed: int = 0

    def device_struct(self, panorama: bool = False) -> OptionsDevice:
        s = int(self.supersample)
        if s < 1:
            raise ValueError(f"supersample must be >= 1, got {self.supersample}")
        if not 0.0 <= self.ambient <= 1.0:
            raise ValueError(f"ambient must be in [0, 1], got {self.ambient}")
        light = np.asarray(self.light_dir, dtype=np.float64)
        if light.shape != (3,) or not np.linalg.norm(light) > 0:
            raise ValueError(f"light_dir must be a non-zero 3-vector, got {self.light_dir}")
        light = light / np.linalg.norm(light)
        o = OptionsDevice()
        o.supersample = s
        if not self.psf_sigma >= 0.0:
            raise ValueError(f"psf_sigma must be >= 0, got {self.psf_sigma}")
        o.psf_sigma = float(self.psf_sigma)
        o.ambient = float(self.ambient)
        o.light_dir = wp.vec3f(*light)
        o.background = wp.vec3f(*self.background)
        o.water_on = 1 if self.water else 0
        o.beta = wp.vec3f(*self.beta)
        o.backscatter = wp.vec3f(*self.backscatter)
        o.vignetting_on = 1 if (self.vignetting is not None and not panorama) else 0
        o.vignetting = wp.vec3f(*(self.vignetting if self.vignetting is not None else (0.0, 0.0, 0.0)))
        o.noise_on = 1 if (self.noise_sigma is not None and not panorama) else 0
        o.noise_sigma = float(self.noise_sigma or 0.0)
        o.noise_gain = float(self.noise_gain)
        o.seed = int(self.seed) & 0x7FFFFFFF
        return o


def frame_seed(seed: int, frame: int, camera: int) -> int:
    """The noise seed of one camera image: distinct per (seed, frame, camera), the same on every device."""
    x = (int(seed) * 1_000_003 + int(frame) * 7_919 + int(camera) * 104_729 + 12_345) & 0xFFFFFFFF
    x ^= x >> 16
    x = (x * 0x45D9F3B) & 0xFFFFFFFF
    x ^= x >> 16
    return x & 0x7FFFFFFF


@dataclasses.dataclass
class FrameBuffers:
    """Per-pixel outputs, (H, W) device arrays: image vec3f (linear RGB in [0, 1]); distance float32
    (metres along the water ray, 0 where invalid); point vec3f (hit in the camera frame, or the panorama
    frame); material int32 (-1 where invalid); valid uint8 (domain and hit); domain uint8 (cameras only:
    the centre ray is valid for lens, field of view, housing and mask)."""

    image: wp.array
    distance: wp.array
    point: wp.array
    material: wp.array
    valid: wp.array
    domain: wp.array | None = None


def allocate(height: int, width: int, device="cpu", with_domain: bool = True) -> FrameBuffers:
    shape = (int(height), int(width))
    return FrameBuffers(
        wp.empty(shape, dtype=wp.vec3f, device=device), wp.empty(shape, dtype=wp.float32, device=device),
        wp.empty(shape, dtype=wp.vec3f, device=device), wp.empty(shape, dtype=wp.int32, device=device),
        wp.empty(shape, dtype=wp.uint8, device=device),
        wp.empty(shape, dtype=wp.uint8, device=device) if with_domain else None)


def _check_pose(T, what):
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    return wp.mat33f(*T[:3, :3].reshape(-1)), wp.vec3f(*T[:3, 3])


def render_camera(cam: KernelCamera, T_world_cam, scene: SceneArrays, options: RenderOptions, *,
                  mask: wp.array | None = None, out: FrameBuffers | None = None, device="cpu",
                  row_bands: int = 1) -> FrameBuffers:
    """Render one camera image and its ground truth (see the module docstring).

    cam: the camera (lens, housing, size); T_world_cam: 4x4 float64 pose (camera -> world, metres);
    mask: optional (H, W) uint8 device array (non-zero = usable); out: preallocated buffers (reused per
    frame). row_bands > 1 splits the rows over that many CPU threads (ignored on CUDA).
    """
    R, t = _check_pose(T_world_cam, "T_world_cam")
    if out is None:
        out = allocate(cam.height, cam.width, device)
    if tuple(out.image.shape) != (cam.height, cam.width) or out.domain is None:
        raise ValueError(f"output buffers must be ({cam.height}, {cam.width}) camera buffers, got {tuple(out.image.shape)}")
    if mask is None:
        mask_arr, use_mask = wp.zeros((1, 1), dtype=wp.uint8, device=device), 0
    else:
        if tuple(mask.shape) != (cam.height, cam.width) or mask.dtype != wp.uint8:
            raise ValueError(f"mask must be uint8 ({cam.height}, {cam.width}), got {mask.dtype} {tuple(mask.shape)}")
        mask_arr, use_mask = mask, 1
    k, h = device_params(cam, "float32")
    kernel = CAMERA_KERNELS[(cam.lens, cam.housing)]
    inputs = [k, h, wp.float32(cam.cos_half_fov), mask_arr, use_mask, R, t, scene.device, options.device_struct()]
    launch_rows(kernel, (cam.height, cam.width), inputs,
                [out.image, out.distance, out.point, out.material, out.valid, out.domain], device, row_bands)
    return out


def render_panorama(centre_world, R_world_pano, width: int, height: int, scene: SceneArrays,
                    options: RenderOptions, *, out: FrameBuffers | None = None, device="cpu",
                    row_bands: int = 1) -> FrameBuffers:
    """Equirectangular colour, distance and points seen from centre_world (3,) with the panorama frame's
    axes R_world_pano (3, 3), in water without a housing; vignetting and noise are never applied."""
    c = np.asarray(centre_world, dtype=np.float64).reshape(-1)
    R = np.asarray(R_world_pano, dtype=np.float64)
    if c.shape != (3,) or R.shape != (3, 3):
        raise ValueError("centre_world must be (3,) and R_world_pano (3, 3)")
    if out is None:
        out = allocate(height, width, device, with_domain=False)
    if tuple(out.image.shape) != (height, width):
        raise ValueError(f"panorama buffers must be ({height}, {width}), got {tuple(out.image.shape)}")
    inputs = [wp.vec3f(*c), wp.mat33f(*R.reshape(-1)), scene.device, options.device_struct(panorama=True)]
    launch_rows(render_panorama_kernel, (height, width), inputs,
                [out.image, out.distance, out.point, out.material, out.valid], device, row_bands)
    return out


def evaluate_albedo(scene: SceneArrays, material: wp.array, points: wp.array, front: wp.array) -> wp.array:
    """Albedo (N,) vec3f of materials (N,) int32 at world points (N,) vec3f; front (N,) int32 (0 = back side)."""
    n = points.shape[0]
    out = wp.empty(n, dtype=wp.vec3f, device=points.device)
    wp.launch(albedo_kernel, dim=n, inputs=[scene.materials, material, points, front], outputs=[out],
              device=points.device)
    return out
