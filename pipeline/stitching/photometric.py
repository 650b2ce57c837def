"""Per-camera colour gain and radial vignetting, estimated from the overlaps of a stitched frame.

Vignetting and uneven lighting under water make the same scene point look different in two cameras, which
corrupts a raw colour matching cost. Model (per camera c, channel k): I_c = g_ck * V_c(r) * L, with the
radial vignetting V(r) = 1 + v1 r^2 + v2 r^4, shared by the rig's lenses (r = pixel radius from the image centre over the half
diagonal). In the log domain, log I_c - log I_d = log g_c - log g_d + log V_c(r_c) - log V_d(r_d) for a
scene point seen by cameras c and d, and log V(r) ~ a1 r^2 + a2 r^4 is linear in (a1, a2): one linear
least-squares problem over every overlapping panorama pixel, with the gains fixed to a geometric mean of 1
(only ratios are observable). Returns values in the form StitchConfig takes (divided out before matching).
"""

from __future__ import annotations

import numpy as np

MIN_LEVEL = 8.0  # ignore nearly black samples (0-255): their logarithm is noise
MAX_LEVEL = 250.0  # ignore saturated samples


def overlap_samples(stitcher):
    """Per-camera colours (ncam, H, W, 3) and pixels (ncam, H, W, 2) at the last stitched frame's points."""
    import warp as wp

    from uwkernels import stitch

    if stitcher.blend_table is None:
        raise ValueError("photometric estimation needs the stitcher's blend table (blend_nodes > 0)")
    ncam = len(stitcher.rig.cameras)
    H, W = stitcher.config.pano_height, stitcher.config.pano_width
    colour = wp.zeros((ncam, H, W), dtype=wp.vec3, device=stitcher.device)
    pixel = wp.zeros((ncam, H, W), dtype=wp.vec2, device=stitcher.device)
    wp.launch(stitch.camera_samples, dim=(ncam, H, W), device=stitcher.device,
              inputs=[stitcher.blend_table, stitcher.inv_near, stitcher.inv_far, stitcher.pano_distance,
                      stitcher.sampled, stitcher.masks, stitcher.weights], outputs=[colour, pixel])
    return colour.numpy(), pixel.numpy()


def estimate(stitcher, frames, vignetting: bool = True, max_pairs: int = 200_000, seed: int = 0):
    """Stitch ``frames`` (list of BGR images) once with the stitcher's current compensation and estimate
    gains (ncam, 3) RGB and vignetting (ncam, 3) = (v1, v2, 0) relative to it. One vignetting polynomial is
    shared by the cameras (the rig's lenses are of one type): per-camera polynomials trade off against
    the gains where overlaps are thin. Raises ValueError when the cameras share too few well-exposed points."""
    stitcher.stitch_numpy(frames)
    colour, pixel = overlap_samples(stitcher)
    ncam = colour.shape[0]
    cams = stitcher.rig.cameras
    half_diag = np.array([0.5 * np.hypot(c.width, c.height) for c in cams])
    centres = np.array([[(c.width - 1) / 2.0, (c.height - 1) / 2.0] for c in cams])
    seen = pixel[..., 0] > -1e8
    rng = np.random.default_rng(seed)
    n_gain = 3 * ncam
    n_unknowns = n_gain + (2 if vignetting else 0)
    blocks, rhs = [], []
    for c in range(ncam):
        for d in range(c + 1, ncam):
            idx = np.flatnonzero((seen[c] & seen[d]).ravel())
            if len(idx) > max_pairs:
                idx = rng.choice(idx, max_pairs, replace=False)
            if len(idx) == 0:
                continue
            Ic = colour[c].reshape(-1, 3)[idx]
            Id = colour[d].reshape(-1, 3)[idx]
            good = np.all((Ic > MIN_LEVEL) & (Ic < MAX_LEVEL) & (Id > MIN_LEVEL) & (Id < MAX_LEVEL), axis=1)
            Ic, Id, idx = Ic[good], Id[good], idx[good]
            if len(idx) == 0:
                continue
            rc = np.linalg.norm(pixel[c].reshape(-1, 2)[idx] - centres[c], axis=1) / half_diag[c]
            rd = np.linalg.norm(pixel[d].reshape(-1, 2)[idx] - centres[d], axis=1) / half_diag[d]
            for k in range(3):
                A = np.zeros((len(idx), n_unknowns))
                A[:, 3 * c + k] = 1.0
                A[:, 3 * d + k] = -1.0
                if vignetting:
                    A[:, n_gain] = rc**2 - rd**2
                    A[:, n_gain + 1] = rc**4 - rd**4
                blocks.append(A)
                rhs.append(np.log(Ic[:, k]) - np.log(Id[:, k]))
    if not blocks or sum(len(r) for r in rhs) < 50 * ncam:
        raise ValueError("too few well-exposed points seen by two cameras to estimate gains")
    A = np.vstack(blocks)
    b = np.concatenate(rhs)
    # Gauge: per channel the log gains sum to zero over the cameras (only ratios are observable).
    gauge = np.zeros((3, n_unknowns))
    for k in range(3):
        gauge[k, [3 * c + k for c in range(ncam)]] = 1e3
    A = np.vstack([A, gauge])
    b = np.concatenate([b, np.zeros(3)])
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    gains = np.exp(x[:n_gain].reshape(ncam, 3))
    vig = np.zeros((ncam, 3))
    if vignetting:
        # log V ~ a1 r^2 + a2 r^4  ->  V = 1 + a1 r^2 + (a2 + a1^2 / 2) r^4 to second order.
        a1, a2 = x[n_gain], x[n_gain + 1]
        vig[:, 0] = a1
        vig[:, 1] = a2 + 0.5 * a1 * a1
    return gains, vig
