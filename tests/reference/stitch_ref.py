"""Independent float64 NumPy references for the stitching kernels (UWA360CAM IV.C as uw360 reads it)."""

import numpy as np

SPATIAL = {0: 1.0, 1: 0.5, 2: 0.25}


def bilinear(img, u, v):
    """img (H, W, C); (u, v) pixel coordinates with centres at integers; NaN outside [0, W-1] x [0, H-1]."""
    h, w = img.shape[:2]
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    inside = (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
    uc = np.clip(np.nan_to_num(u), 0, w - 1)
    vc = np.clip(np.nan_to_num(v), 0, h - 1)
    x0 = np.clip(np.floor(uc).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(vc).astype(int), 0, h - 2)
    fx = (uc - x0)[..., None]
    fy = (vc - y0)[..., None]
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bot = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    out = top * (1 - fy) + bot * fy
    out[~inside] = np.nan
    return out


def downsample(values, guide, sigma_i):
    """eq. 19 with eq. 18 weights: values (..., h, w) with guide (h, w, 3) -> (..., ceil(h/2), ceil(w/2))."""
    h, w = guide.shape[:2]
    hc, wc = (h + 1) // 2, (w + 1) // 2
    out = np.zeros(values.shape[:-2] + (hc, wc))
    for y in range(hc):
        for x in range(wc):
            cy, cx = min(2 * y, h - 1), min(2 * x, w - 1)
            acc = 0.0
            tau = 0.0
            for n in (-1, 0, 1):
                for m in (-1, 0, 1):
                    yy, xx = cy + n, cx + m
                    if 0 <= yy < h and 0 <= xx < w:
                        d = guide[cy, cx] - guide[yy, xx]
                        wgt = SPATIAL[abs(m) + abs(n)] * np.exp(-(d @ d) / (2 * sigma_i**2))
                        acc = acc + wgt * values[..., yy, xx]
                        tau += wgt
            out[..., y, x] = acc / tau
    return out


def parabola_offset(cm, c0, cp):
    den = cm - 2 * c0 + cp
    return 0.0 if den <= 0 else float(np.clip(0.5 * (cm - cp) / den, -0.5, 0.5))


def upsample_mix(fine, fine_guide, coarse, coarse_guide, sigma_i, sigma_s):
    """Guided 2x2 upsampling of coarse (..., hc, wc) to fine (..., h, w) and the scale-weighted mix."""
    h, w = fine_guide.shape[:2]
    hc, wc = coarse_guide.shape[:2]
    out = np.zeros_like(fine)
    for y in range(h):
        for x in range(w):
            fy, fx = y / 2.0, x / 2.0
            y0, x0 = min(int(fy), hc - 1), min(int(fx), wc - 1)
            y1, x1 = min(y0 + 1, hc - 1), min(x0 + 1, wc - 1)
            ay, ax = fy - y0, fx - x0
            g = fine_guide[y, x]
            acc = 0.0
            tau = 0.0
            gup = np.zeros(3)
            for yy, by in ((y0, 1 - ay), (y1, ay)):
                for xx, bx in ((x0, 1 - ax), (x1, ax)):
                    d = g - coarse_guide[yy, xx]
                    wgt = by * bx * np.exp(-(d @ d) / (2 * sigma_i**2))
                    acc = acc + wgt * coarse[..., yy, xx]
                    tau += wgt
                    gup = gup + by * bx * coarse_guide[yy, xx]
            up = acc / tau if tau > 1e-12 else fine[..., y, x]
            d = g - gup
            lam = np.exp(-(d @ d) / (2 * sigma_s**2))
            out[..., y, x] = (1 - lam) * fine[..., y, x] + lam * up
    return out


def pano_directions(col, row, width, height):
    """(N, 3) unit directions of panorama pixels (col, row) (centres at integers)."""
    phi = 2.0 * np.pi * (np.asarray(col, float) + 0.5) / width - np.pi
    theta = 0.5 * np.pi - np.pi * (np.asarray(row, float) + 0.5) / height
    return np.stack([np.cos(theta) * np.sin(phi), -np.sin(theta), np.cos(theta) * np.cos(phi)], -1)


def pano_pixels(d, width, height):
    """(N, 2) panorama (col, row) of directions d (N, 3), not wrapped."""
    phi = np.arctan2(d[..., 0], d[..., 2])
    theta = np.arctan2(-d[..., 1], np.hypot(d[..., 0], d[..., 2]))
    return np.stack([(phi + np.pi) / (2.0 * np.pi) * width - 0.5, (0.5 * np.pi - theta) / np.pi * height - 0.5], -1)


def parallax_tangents(g, baselines, axes):
    """(N, 3) unit tangents at g of the parallax great circle of the reference facing g (zero if none)."""
    best = np.argmax(g @ np.asarray(axes, float).T, axis=1)
    b = np.asarray(baselines, float)[best]
    t = b - np.sum(b * g, axis=1, keepdims=True) * g
    n = np.linalg.norm(t, axis=1, keepdims=True)
    return np.where(n < 1e-9, 0.0, t / np.where(n == 0, 1.0, n))


def march_pixels(g, t, k, width, height):
    """(N, 2) the parallax path's panorama pixel k steps (one pixel of arc, pi / height) from g."""
    return pano_pixels(g + (np.asarray(k, float) * np.pi / height)[..., None] * t, width, height)


def march_parallax(depth, baselines, axes, max_steps, far=3.0e38):
    """For every hole of depth (entries >= far, or NaN): (rows, cols, found, steps), found (2, N) the first
    distance along the parallax path on the + and - side within max_steps and steps (2, N) the step it
    was found at; 0 where a side found none."""
    height, width = depth.shape
    rows, cols = np.nonzero(~(depth < far))
    g = pano_directions(cols, rows, width, height)
    t = parallax_tangents(g, baselines, axes)
    has = np.linalg.norm(t, axis=1) > 0
    found = np.zeros((2, len(rows)))
    steps = np.zeros((2, len(rows)), int)
    for k in range(1, max_steps + 1):
        for side, sgn in enumerate((1.0, -1.0)):
            todo = np.nonzero(has & (found[side] == 0.0))[0]
            if not len(todo):
                continue
            p = march_pixels(g[todo], t[todo], np.full(len(todo), sgn * k), width, height)
            c = np.mod(round_half_away(p[:, 0]), width)
            r = np.clip(round_half_away(p[:, 1]), 0, height - 1)
            v = depth[r, c].astype(np.float64)
            hit = v < far
            found[side, todo[hit]] = v[hit]
            steps[side, todo[hit]] = k
    return rows, cols, found, steps


def side_ratio(found):
    """(N,) the farther of march_parallax's two found distances (2, N) over the nearer where both sides
    found one, else 1."""
    found = np.asarray(found, np.float64)
    farther, nearer = found.max(axis=0), found.min(axis=0)
    return np.where(nearer > 0, farther / np.where(nearer > 0, nearer, 1.0), 1.0)


def fill_holes(found, steps, blend_ratio):
    """The holes' distances from march_parallax's found and steps (2, N): where both sides found one and the
    farther is less than blend_ratio times the nearer, the inverse distance interpolated by the steps (the
    side found in fewer steps weighs more); else the farther (0 where neither found one)."""
    found = np.asarray(found, np.float64)
    farther, nearer = found.max(axis=0), found.min(axis=0)
    blend = (nearer > 0) & (side_ratio(found) < blend_ratio)
    s = np.where(blend, steps, 1).astype(np.float64)
    w_pos = s[1] / (s[0] + s[1])
    inv = w_pos / np.where(blend, found[0], 1.0) + (1.0 - w_pos) / np.where(blend, found[1], 1.0)
    return np.where(blend, 1.0 / inv, farther)


def inpaint_parallax(depth, baselines, axes, max_steps, far=3.0e38, *, blend_ratio):
    """Holes of depth (entries >= far, or NaN) filled from the first distances found along the parallax path
    on either side within max_steps (fill_holes); 0 where none is found."""
    out = np.where(depth < far, depth, 0.0).astype(np.float64)
    rows, cols, found, steps = march_parallax(depth, baselines, axes, max_steps, far)
    out[rows, cols] = fill_holes(found, steps, blend_ratio)
    return out


def round_half_away(x):
    """Nearest integer, halves away from zero (C's round, as wp.round)."""
    return (np.sign(x) * np.floor(np.abs(x) + 0.5)).astype(int)


def rasterise_quads(vertex, max_ratio, max_span, width, height, margin=1e-4):
    """The reference grid's quads drawn into a (height, width) depth buffer, in float64: vertex (M, N, 3) of
    (col, row, distance) per cell (distance <= 0 or NaN: none). A quad is drawn where all four corners are
    finite and have a distance, the largest at most max_ratio times the smallest, and after moving its corners to the first's
    side of the longitude seam it spans at most max_span pixels (and half the width); as the triangles
    (00, 01, 11) and (00, 11, 10), each pixel centre inside one (barycentric weights >= -1e-6) taking the
    inverse distance interpolated, the nearest where several cover it. Rows are clamped to the panorama,
    columns wrap. Returns (depth with inf where none, ambiguous: pixels some triangle's smallest weight puts
    within ``margin`` of the inside test, where float32 may decide either way, boxes: each drawn quad's
    pixel box size by its first corner (0 where not drawn))."""
    v = np.asarray(vertex, np.float64)
    m, n = v.shape[:2]
    depth = np.full((height, width), np.inf)
    ambiguous = np.zeros((height, width), bool)
    boxes = np.zeros((m - 1, n - 1), np.int64)
    for y in range(m - 1):
        for x in range(n - 1):
            q = [v[y, x], v[y, x + 1], v[y + 1, x], v[y + 1, x + 1]]
            r = np.array([c[2] for c in q])
            if not (np.all(np.isfinite(q)) and np.all(r > 0) and r.max() <= max_ratio * r.min()):
                continue
            a = q[0][:2].copy()
            corners = [a] + [np.array([c[0] + width * round_half_away((a[0] - c[0]) / width), c[1]]) for c in q[1:]]
            span = np.max(np.abs(np.array(corners[1:]) - a))
            if not (span <= max_span and span <= 0.5 * width):
                continue
            a, b, c, d = corners
            tris = [((a, b, d), (r[0], r[1], r[3])), ((a, d, c), (r[0], r[3], r[2]))]
            box = [np.inf, -np.inf, np.inf, -np.inf]
            for (p0, p1, p2), dist in tris:
                pts = np.array([p0, p1, p2])
                x0, x1 = int(np.ceil(pts[:, 0].min())), int(np.floor(pts[:, 0].max()))
                y0 = max(int(np.ceil(pts[:, 1].min())), 0)
                y1 = min(int(np.floor(pts[:, 1].max())), height - 1)
                box = [min(box[0], x0), max(box[1], x1), min(box[2], y0), max(box[3], y1)]
                area = _edge(p0, p1, p2)
                if abs(area) < 1e-12 or x1 < x0 or y1 < y0:
                    continue
                px, py = np.meshgrid(np.arange(x0, x1 + 1, dtype=float), np.arange(y0, y1 + 1, dtype=float))
                p = np.stack([px, py], -1)
                w = np.stack([_edge(p1, p2, p), _edge(p2, p0, p), _edge(p0, p1, p)], -1) / area
                low = w.min(-1)
                inside = low >= -1e-6
                inv = (w / np.asarray(dist)).sum(-1)
                cols = px.astype(int) % width
                rows = py.astype(int)
                np.minimum.at(depth, (rows[inside], cols[inside]), 1.0 / inv[inside])
                near = np.abs(low + 1e-6) < margin
                ambiguous[rows[near], cols[near]] = True
            boxes[y, x] = max(box[1] - box[0] + 1, 0) * max(box[3] - box[2] + 1, 0)
    return depth, ambiguous, boxes


def _edge(a, b, p):
    """(b - a) x (p - a), p (..., 2)."""
    p = np.asarray(p, np.float64)
    return (b[0] - a[0]) * (p[..., 1] - a[1]) - (b[1] - a[1]) * (p[..., 0] - a[0])


def sweep_table_pixels(nodes, n):
    """Candidates 0..n-1 of a sweep table: nodes (K, ..., 2) float64 pixels, NaN where a node holds none,
    uniform in inverse distance over the candidates' range. Candidate i at s = i (K - 1) / (N - 1) lies between
    nodes floor(s) and floor(s) + 1 (the last candidate at the end of the last interval); its pixel is the
    uniform Catmull-Rom curve through them, an outer node past the ends or without a pixel replaced by the
    reflection 2 p1 - p2 (2 p2 - p1). Where one bracketing node has no pixel, the straight line through the
    other and its outer neighbour. Returns ((n, ..., 2) pixels, (n, ...) formed: False where neither rule
    gives a pixel)."""
    nodes = np.asarray(nodes, dtype=np.float64)
    k = nodes.shape[0]
    pixels = np.full((n,) + nodes.shape[1:], np.nan)
    nan = np.full(nodes.shape[1:], np.nan)
    for i in range(n):
        i1 = min(i * (k - 1) // (n - 1), k - 2)
        f = i * (k - 1) / (n - 1) - i1
        p1, p2 = nodes[i1], nodes[i1 + 1]
        p0 = nodes[i1 - 1] if i1 >= 1 else nan
        p3 = nodes[i1 + 2] if i1 + 2 <= k - 1 else nan
        q0 = np.where(np.isnan(p0), 2 * p1 - p2, p0)
        q3 = np.where(np.isnan(p3), 2 * p2 - p1, p3)
        # the cubic's Hermite form: tangents (p2 - p0) / 2 at p1 and (p3 - p1) / 2 at p2
        m1, m2 = (p2 - q0) / 2, (q3 - p1) / 2
        h00, h10, h01, h11 = 2 * f**3 - 3 * f**2 + 1, f**3 - 2 * f**2 + f, -2 * f**3 + 3 * f**2, f**3 - f**2
        curve = h00 * p1 + h10 * m1 + h01 * p2 + h11 * m2
        forward = p1 + f * (p1 - p0)  # p2 missing: the line of p0 and p1
        backward = p2 + (1 - f) * (p2 - p3)  # p1 missing: the line of p3 and p2
        has = lambda p: ~np.isnan(p[..., :1])
        pixels[i] = np.where(has(p1) & has(p2), curve,
                             np.where(has(p1) & has(p0), forward, np.where(has(p2) & has(p3), backward, np.nan)))
    return pixels, ~np.isnan(pixels[..., 0])
