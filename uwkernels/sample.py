"""Image sampling on the device: bilinear lookups of float RGB images and image preparation.

The prepared images are stored as ``vec3`` (float32 RGB, 12 bytes a texel, three loads) or ``vec4h`` (RGB
and a pad in float16, 8 bytes, one aligned load: a step of 1/8 of a colour level at 128-255);
``texel`` and ``store_texel`` are overloaded on the array's dtype, so that one generic kernel serves both.

``CameraTextures`` holds up to four cameras' float16 images as textures; its ``bilinear`` overload samples them
with the texture units' filter (on CUDA: bilinear weights in steps of 1/256 px, one instruction for the four
texels; on the CPU Warp filters in software, in float32). Kernels that take ``images: Any`` accept either.
On CUDA ``prepare_textures`` writes the textures through their surfaces as it prepares the texels (a
native snippet: Warp has no surface store), and no image array is needed; on the CPU ``fill_textures``
copies prepared images in.
"""

from typing import Any

import numpy as np

import warp as wp

IMAGE_PRECISIONS = {"single": wp.vec3, "half": wp.vec4h}
SAMPLERS = ("kernel", "texture")  # bilinear on an image array, or CameraTextures


@wp.func
def texel(img: wp.array3d(dtype=wp.vec3), cam: int, y: int, x: int):
    return img[cam, y, x]


@wp.func
def texel(img: wp.array3d(dtype=wp.vec4h), cam: int, y: int, x: int):
    t = img[cam, y, x]
    return wp.vec3(float(t[0]), float(t[1]), float(t[2]))


@wp.func
def store_texel(img: wp.array3d(dtype=wp.vec3), cam: int, y: int, x: int, v: wp.vec3):
    img[cam, y, x] = v


@wp.func
def half_texel(v: wp.vec3):
    """RGB as a float16 texel and its pad (0)."""
    return wp.vec4h(wp.float16(v[0]), wp.float16(v[1]), wp.float16(v[2]), wp.float16(0.0))


@wp.func
def store_texel(img: wp.array3d(dtype=wp.vec4h), cam: int, y: int, x: int, v: wp.vec3):
    img[cam, y, x] = half_texel(v)


MAX_TEXTURE_CAMERAS = 4


@wp.struct
class CameraTextures:
    """Cameras 0-3 as float16 RGBA textures of width x height (linear filter, unnormalised coordinates,
    clamped; the slots past the rig's cameras repeat camera 0)."""

    t0: wp.Texture2D
    t1: wp.Texture2D
    t2: wp.Texture2D
    t3: wp.Texture2D
    width: int
    height: int


def camera_textures(ncam: int, width: int, height: int, device) -> tuple:
    """(CameraTextures, [texture per camera]) for ``ncam`` <= MAX_TEXTURE_CAMERAS cameras of width x height,
    to be filled by ``fill_textures``, or on CUDA written by ``prepare_textures`` through their surfaces
    (``texture_surfaces``)."""
    if not 1 <= ncam <= MAX_TEXTURE_CAMERAS:
        raise ValueError(f"texture sampling takes 1 to {MAX_TEXTURE_CAMERAS} cameras, not {ncam}")
    textures = [wp.Texture2D(width=width, height=height, num_channels=4, dtype=wp.float16,
                             filter_mode=wp.TextureFilterMode.LINEAR, address_mode=wp.TextureAddressMode.CLAMP,
                             normalized_coords=False, device=device, surface_access=True) for _ in range(ncam)]
    s = CameraTextures()
    slots = textures + [textures[0]] * (MAX_TEXTURE_CAMERAS - ncam)
    s.t0, s.t1, s.t2, s.t3 = slots
    s.width = width
    s.height = height
    return s, textures


def texture_surfaces(textures: list) -> wp.array:
    """The CUDA surface object of each texture of ``camera_textures`` as a uint64 array, for
    ``prepare_textures``; on the CPU (whose software textures have no surfaces) an empty array:
    there ``fill_textures`` copies the images in."""
    device = textures[0].device
    handles = [t.cuda_surface for t in textures] if device.is_cuda else []
    return wp.array(np.array(handles, dtype=np.uint64), dtype=wp.uint64, device=device)


def fill_textures(textures: list, images: wp.array) -> None:
    """Copy each camera of (ncam, H, W) vec4h ``images`` into its texture (on CUDA: device-to-array copies
    queued on the device's current stream, so that a captured frame holds them)."""
    for c, tex in enumerate(textures):
        view = images[c]
        # Textures take (H, W, 4) scalars: the same memory seen as float16 channels.
        tex.copy_from(wp.array(ptr=view.ptr, shape=(*view.shape, 4), dtype=wp.float16, device=images.device))


@wp.func
def image_size(img: CameraTextures):
    """(width, height) of the cameras' images."""
    return img.width, img.height


@wp.func
def image_size(img: wp.array3d(dtype=Any)):
    return img.shape[2], img.shape[1]


@wp.func
def in_bounds(uv: wp.vec2, width: int, height: int):
    """Whether uv lies within [0, W-1] x [0, H-1]: ``bilinear``'s validity (False for NaN)."""
    return uv[0] >= 0.0 and uv[1] >= 0.0 and uv[0] <= float(width - 1) and uv[1] <= float(height - 1)


@wp.func
def inside_image(uv: wp.vec2, width: int, height: int):
    """``in_bounds``, and a pixel inside the image: uv itself, else pixel (0, 0), which every sampler may read
    without a test."""
    inside = in_bounds(uv, width, height)
    return inside, wp.where(inside, uv, wp.vec2(0.0, 0.0))


@wp.func
def _texture_rgb(t: wp.Texture2D, q: wp.vec2):
    """The filtered RGB of one texture at texture coordinate q (a pixel plus half a texel: the texel centres
    at integers)."""
    s = wp.texture_sample(t, q, dtype=wp.vec4)
    return wp.vec3(s[0], s[1], s[2])


@wp.func
def bilinear(img: CameraTextures, cam: int, uv: wp.vec2):
    """``bilinear`` through the texture units: the same footprint and validity (texel centres at integers,
    invalid outside [0, W-1] x [0, H-1])."""
    if not in_bounds(uv, img.width, img.height):
        return wp.vec3(0.0), False
    q = wp.vec2(uv[0] + 0.5, uv[1] + 0.5)
    c = wp.vec3(0.0)
    if cam == 0:
        c = _texture_rgb(img.t0, q)
    elif cam == 1:
        c = _texture_rgb(img.t1, q)
    elif cam == 2:
        c = _texture_rgb(img.t2, q)
    else:
        c = _texture_rgb(img.t3, q)
    return c, True


@wp.func
def _bilinear_inside(img: wp.array3d(dtype=Any), cam: int, uv: wp.vec2):
    """``bilinear``'s colour at a pixel inside the image, without the test."""
    x = uv[0]
    y = uv[1]
    x0 = wp.max(wp.min(int(x), img.shape[2] - 2), 0)
    y0 = wp.max(wp.min(int(y), img.shape[1] - 2), 0)
    fx = x - float(x0)
    fy = y - float(y0)
    c00 = texel(img, cam, y0, x0)
    c01 = texel(img, cam, y0, x0 + 1)
    c10 = texel(img, cam, y0 + 1, x0)
    c11 = texel(img, cam, y0 + 1, x0 + 1)
    top = c00 + fx * (c01 - c00)
    bot = c10 + fx * (c11 - c10)
    return top + fy * (bot - top)


@wp.func
def bilinear(img: wp.array3d(dtype=Any), cam: int, uv: wp.vec2):
    """Bilinear sample of camera ``cam`` of a stacked (ncam, H, W) image (``IMAGE_PRECISIONS``) at pixel uv
    (centres at integers). Returns (colour, valid); valid is False outside [0, W-1] x [0, H-1]."""
    if not in_bounds(uv, img.shape[2], img.shape[1]):
        return wp.vec3(0.0), False
    return _bilinear_inside(img, cam, uv), True


@wp.func
def _texture4(t: wp.Texture2D, a: wp.vec2, b: wp.vec2, c: wp.vec2, d: wp.vec2):
    """Four filtered samples of one texture at pixels a..d (texel centres at integers)."""
    half = wp.vec2(0.5, 0.5)
    return _texture_rgb(t, a + half), _texture_rgb(t, b + half), _texture_rgb(t, c + half), _texture_rgb(t, d + half)


@wp.func
def bilinear4(img: CameraTextures, cam: int, a: wp.vec2, b: wp.vec2, c: wp.vec2, d: wp.vec2):
    """``bilinear`` of camera cam at four pixels inside the image (``inside_image``'s pixels; no
    validity test): the camera chosen once, the four samples issued together."""
    if cam == 0:
        return _texture4(img.t0, a, b, c, d)
    if cam == 1:
        return _texture4(img.t1, a, b, c, d)
    if cam == 2:
        return _texture4(img.t2, a, b, c, d)
    return _texture4(img.t3, a, b, c, d)


@wp.func
def bilinear4(img: wp.array3d(dtype=Any), cam: int, a: wp.vec2, b: wp.vec2, c: wp.vec2, d: wp.vec2):
    """The image array's ``bilinear4``: the sixteen texel loads issued together."""
    return (_bilinear_inside(img, cam, a), _bilinear_inside(img, cam, b), _bilinear_inside(img, cam, c),
            _bilinear_inside(img, cam, d))


def inverse_gains(gains) -> np.ndarray:
    """The per-camera RGB gains (ncam, 3) as the float32 reciprocals the preparation multiplies by (each
    rounded once from float64)."""
    return (1.0 / np.asarray(gains, dtype=np.float64)).astype(np.float32)


# 1: on the CPU, where a frame's rows hold a whole number of 4-byte words (width a multiple of 4, contiguous,
# aligned), the preparation runs one thread per four pixels, their twelve bytes in three word loads
# (``frame_words``, ``prepare_images_quads``): 0.46 to 0.54 of the per-pixel kernel's time there (2-core EPYC,
# four 608x608 frames). 0: a thread per pixel, three byte loads, as on CUDA always: on an H200 the same layout
# into the textures took 0.101 against 0.047 ms at the published setting (each thread's four surface stores
# left the warp's stores four texels apart; profiling/results/2026-12-24-h200-consume). The same texels.
PREPARE_QUADS = 1


@wp.func
def _corrections(inv_gain: wp.array(dtype=wp.vec3), vignetting: wp.array2d(dtype=wp.float32), use_vignetting: int,
                 c: int):
    """Camera c's inverse gains, vignetting coefficients and vignetting centre (zeros where use_vignetting is 0)."""
    k = wp.vec3(0.0)
    centre = wp.vec2(0.0)
    if use_vignetting != 0:
        k = wp.vec3(vignetting[c, 0], vignetting[c, 1], vignetting[c, 2])
        centre = wp.vec2(vignetting[c, 3], vignetting[c, 4])
    return inv_gain[c], k, centre


@wp.func
def prepared_colour(b: float, g: float, r: float, inv_gain: wp.vec3, use_vignetting: int, k: wp.vec3,
                    centre: wp.vec2, y: int, x: int, h: float, w: float):
    """The prepared RGB (``prepare_images``) of a camera's pixel (x, y) of BGR levels (b, g, r) in an h x w
    frame, with the camera's ``_corrections``: gain and vignetting divided out (times the inverse gains and one
    reciprocal of the vignetting: no division per channel)."""
    rgb = wp.cw_mul(wp.vec3(r, g, b), inv_gain)
    if use_vignetting != 0:
        dx = float(x) - centre[0]
        dy = float(y) - centre[1]
        r2 = (dx * dx + dy * dy) / (0.25 * (w * w + h * h))
        v = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[2]))
        rgb = rgb * (1.0 / wp.max(v, 1.0e-3))
    return rgb


@wp.func
def _prepared(raw: wp.array4d(dtype=wp.uint8), inv_gain: wp.array(dtype=wp.vec3),
              vignetting: wp.array2d(dtype=wp.float32), use_vignetting: int, c: int, y: int, x: int):
    """Texel (x, y) of camera c prepared (``prepared_colour``), its three bytes loaded one by one."""
    gain, k, centre = _corrections(inv_gain, vignetting, use_vignetting, c)
    return prepared_colour(float(raw[c, y, x, 0]), float(raw[c, y, x, 1]), float(raw[c, y, x, 2]), gain,
                           use_vignetting, k, centre, y, x, float(raw.shape[1]), float(raw.shape[2]))


@wp.func
def _byte(word: wp.uint32, i: int):
    """Byte i (0: the lowest, the first in memory on a little-endian device) of a word, as a float."""
    return float((word >> wp.uint32(8 * i)) & wp.uint32(255))


@wp.func
def _quad_colours(words: wp.array3d(dtype=wp.uint32), inv_gain: wp.array(dtype=wp.vec3),
                  vignetting: wp.array2d(dtype=wp.float32), use_vignetting: int, c: int, y: int, q: int):
    """The prepared RGB of pixels 4q .. 4q + 3 of camera c's row y from the three words that hold their
    twelve BGR bytes (``frame_words``)."""
    w0 = words[c, y, 3 * q]
    w1 = words[c, y, 3 * q + 1]
    w2 = words[c, y, 3 * q + 2]
    h = float(words.shape[1])
    w = float(words.shape[2] / 3 * 4)
    x = 4 * q
    gain, k, centre = _corrections(inv_gain, vignetting, use_vignetting, c)
    return (prepared_colour(_byte(w0, 0), _byte(w0, 1), _byte(w0, 2), gain, use_vignetting, k, centre, y, x, h, w),
            prepared_colour(_byte(w0, 3), _byte(w1, 0), _byte(w1, 1), gain, use_vignetting, k, centre, y, x + 1, h, w),
            prepared_colour(_byte(w1, 2), _byte(w1, 3), _byte(w2, 0), gain, use_vignetting, k, centre, y, x + 2, h, w),
            prepared_colour(_byte(w2, 1), _byte(w2, 2), _byte(w2, 3), gain, use_vignetting, k, centre, y, x + 3, h, w))


def frame_words(frames: wp.array):
    """The (ncam, H, W, 3) uint8 frames as (ncam, H, 3 W / 4) uint32 words, four pixels to three words, a view
    of the same memory (valid while ``frames`` lives), or None where the layout does not allow it: the width
    not a multiple of 4, the array not contiguous or not 4-byte aligned, on CUDA, or PREPARE_QUADS off."""
    n, h, w, _ = frames.shape
    if not PREPARE_QUADS or frames.device.is_cuda or w % 4 or not frames.is_contiguous or frames.ptr % 4:
        return None
    return wp.array(ptr=frames.ptr, shape=(n, h, 3 * w // 4), dtype=wp.uint32, device=frames.device)


@wp.kernel(enable_backward=False)
def prepare_images(raw: wp.array4d(dtype=wp.uint8), inv_gain: wp.array(dtype=wp.vec3),
                   vignetting: wp.array2d(dtype=wp.float32), use_vignetting: int,
                   out: wp.array3d(dtype=Any)):
    """uint8 (ncam, H, W, 3) BGR frames -> RGB on 0-255 (stored as ``out``'s dtype), divided by the
    per-camera colour gain (given as ``inverse_gains``) and, when use_vignetting, by the per-camera radial
    vignetting polynomial 1 + v1 r^2 + v2 r^4 + v3 r^6 (r normalised by the half-diagonal; coefficients in
    vignetting[cam, 0:3], centre in [3:5])."""
    c, y, x = wp.tid()
    store_texel(out, c, y, x, _prepared(raw, inv_gain, vignetting, use_vignetting, c, y, x))


@wp.func_native("""
#if defined(__CUDA_ARCH__)
surf2Dwrite(make_ushort4(v.c[0].u, v.c[1].u, v.c[2].u, v.c[3].u), (unsigned long long)surface, x * 8, y);
#endif
""")
def _surface_store(surface: wp.uint64, x: int, y: int, v: wp.vec4h): ...


@wp.kernel(enable_backward=False)
def prepare_textures(raw: wp.array4d(dtype=wp.uint8), inv_gain: wp.array(dtype=wp.vec3),
                     vignetting: wp.array2d(dtype=wp.float32), use_vignetting: int,
                     surfaces: wp.array(dtype=wp.uint64)):
    """``prepare_images`` into float16 texels written straight into each camera's texture through its CUDA
    surface (``texture_surfaces``): the texels of ``prepare_images``' float16 images to the bit, with no
    image array written or copied. CUDA surfaces have no software counterpart in Warp, so on the CPU (whose
    ``texture_surfaces`` are empty) the kernel writes nothing: there ``prepare_images`` and
    ``fill_textures`` fill the textures."""
    c, y, x = wp.tid()
    if c < surfaces.shape[0]:
        _surface_store(surfaces[c], x, y, half_texel(_prepared(raw, inv_gain, vignetting, use_vignetting, c, y, x)))


# 4: on CUDA, the preparation into the textures runs a thread per four pixels of a column (``prepare_textures_rows``);
# 1: a thread per pixel (``prepare_textures``). A thread per pixel spends most of its instructions on its own launch
# index (three 64-bit divisions by the launch's extents) and on loading the camera's corrections; a warp stores
# 32 neighbouring texels of one row either way. H200 (profiling/results/2026-12-24-h200-rows): published frame
# 1.0282 and 1.0279 ms against 1.0415 and 1.0423 a thread per pixel, full 1.3741 against 1.4006; the kernel
# 42.6 against 51.3 µs.
PREPARE_ROWS = 4


@wp.func
def _column_bgr(raw: wp.array4d(dtype=wp.uint8), c: int, y: int, x: int):
    """Camera c's BGR levels at (x, y), row y clamped into the frame (its store is the caller's to skip)."""
    row = wp.min(y, raw.shape[1] - 1)
    return wp.vec3(float(raw[c, row, x, 0]), float(raw[c, row, x, 1]), float(raw[c, row, x, 2]))


@wp.func
def _column_texel(bgr: wp.vec3, inv_gain: wp.vec3, use_vignetting: int, k: wp.vec3, centre: wp.vec2, y: int, x: int,
                  h: float, w: float):
    return half_texel(prepared_colour(bgr[0], bgr[1], bgr[2], inv_gain, use_vignetting, k, centre, y, x, h, w))


@wp.kernel(enable_backward=False)
def prepare_textures_rows(raw: wp.array4d(dtype=wp.uint8), inv_gain: wp.array(dtype=wp.vec3),
                          vignetting: wp.array2d(dtype=wp.float32), use_vignetting: int,
                          surfaces: wp.array(dtype=wp.uint64)):
    """``prepare_textures`` a thread per four pixels of a column, launched (ncam, ceil(H / 4), W): pixels
    (x, 4 b + i), i < 4, of camera c, the camera's corrections loaded once and the four pixels' twelve bytes
    loaded together, before the first branch or store (a surface store is an ordering point the loads after it
    cannot pass). The same texels; on the CPU, as ``prepare_textures``, nothing."""
    c, b, x = wp.tid()
    if c < surfaces.shape[0]:
        gain, k, centre = _corrections(inv_gain, vignetting, use_vignetting, c)
        y = 4 * b
        p0 = _column_bgr(raw, c, y, x)  # the twelve bytes loaded together, before any branch or store
        p1 = _column_bgr(raw, c, y + 1, x)
        p2 = _column_bgr(raw, c, y + 2, x)
        p3 = _column_bgr(raw, c, y + 3, x)
        surface = surfaces[c]
        h = raw.shape[1]
        fh = float(h)
        fw = float(raw.shape[2])
        _surface_store(surface, x, y, _column_texel(p0, gain, use_vignetting, k, centre, y, x, fh, fw))
        if y + 1 < h:
            _surface_store(surface, x, y + 1, _column_texel(p1, gain, use_vignetting, k, centre, y + 1, x, fh, fw))
        if y + 2 < h:
            _surface_store(surface, x, y + 2, _column_texel(p2, gain, use_vignetting, k, centre, y + 2, x, fh, fw))
        if y + 3 < h:
            _surface_store(surface, x, y + 3, _column_texel(p3, gain, use_vignetting, k, centre, y + 3, x, fh, fw))


@wp.kernel(enable_backward=False)
def prepare_images_quads(words: wp.array3d(dtype=wp.uint32), inv_gain: wp.array(dtype=wp.vec3),
                         vignetting: wp.array2d(dtype=wp.float32), use_vignetting: int, out: wp.array3d(dtype=Any)):
    """``prepare_images`` one thread per four pixels of a row, from the frames' words (``frame_words``),
    launched (ncam, H, W / 4): the same texels."""
    c, y, q = wp.tid()
    a, b, d, e = _quad_colours(words, inv_gain, vignetting, use_vignetting, c, y, q)
    x = 4 * q
    store_texel(out, c, y, x, a)
    store_texel(out, c, y, x + 1, b)
    store_texel(out, c, y, x + 2, d)
    store_texel(out, c, y, x + 3, e)


def launch_prepare(frames: wp.array, inv_gain: wp.array, vignetting: wp.array, use_vignetting: int, device,
                   images: wp.array | None = None, surfaces: wp.array | None = None, rows: int | None = None) -> None:
    """The frames prepared into ``images`` (``prepare_images``; a thread per four pixels where ``frame_words``
    allows it) or, given ``surfaces``, into the textures behind them (``prepare_textures``, or
    ``prepare_textures_rows`` where ``rows`` (default PREPARE_ROWS) is 4)."""
    inputs = [inv_gain, vignetting, use_vignetting]
    n, h, w, _ = frames.shape
    if surfaces is not None:
        rows = PREPARE_ROWS if rows is None else int(rows)
        if rows not in (1, 4):
            raise ValueError(f"the preparation into the textures takes 1 or 4 rows a thread, got {rows}")
        if rows == 4:
            wp.launch(prepare_textures_rows, dim=(n, -(-h // 4), w), device=device, inputs=[frames, *inputs, surfaces])
        else:
            wp.launch(prepare_textures, dim=(n, h, w), device=device, inputs=[frames, *inputs, surfaces])
        return
    words = frame_words(frames)
    if words is not None:
        wp.launch(prepare_images_quads, dim=(n, h, w // 4), device=device, inputs=[words, *inputs], outputs=[images])
    else:
        wp.launch(prepare_images, dim=images.shape, device=device, inputs=[frames, *inputs], outputs=[images])
