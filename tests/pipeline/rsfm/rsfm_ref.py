"""Independent float64 NumPy references for the refractive SfM tests (never imported by the packages).

Written from the geometry directly, not from pipeline.rsfm: lines as point + direction, closest points by
a 2x2 least-squares solve, poses applied as 4x4 matrices.
"""

import numpy as np


def pose(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def line_closest_points(p1, u1, p2, u2):
    """Closest points of the lines p1 + s u1 and p2 + r u2 (N,3 each): (q1, q2, s, r), by solving the
    2x2 normal equations of min |p1 + s u1 - p2 - r u2|^2 with numpy.linalg.lstsq per row."""
    n = p1.shape[0]
    q1 = np.empty((n, 3))
    q2 = np.empty((n, 3))
    s = np.empty(n)
    r = np.empty(n)
    for i in range(n):
        A = np.stack([u1[i], -u2[i]], axis=1)
        sol = np.linalg.lstsq(A, p2[i] - p1[i], rcond=None)[0]
        s[i], r[i] = sol
        q1[i] = p1[i] + sol[0] * u1[i]
        q2[i] = p2[i] + sol[1] * u2[i]
    return q1, q2, s, r


def rays_to_frame1(o2, d2, T_1_2):
    """Rays of frame 2 (origins, directions) in frame 1 through the 4x4 pose."""
    oh = np.hstack([o2, np.ones((o2.shape[0], 1))]) @ T_1_2.T
    return oh[:, :3], d2 @ T_1_2[:3, :3].T


def midpoints(o1, d1, o2, d2, T_1_2):
    """Midpoints (N,3, frame 1) and distances along each ray of the common perpendicular."""
    o2w, d2w = rays_to_frame1(o2, d2, T_1_2)
    q1, q2, s, r = line_closest_points(o1, d1, o2w, d2w)
    return 0.5 * (q1 + q2), s, r


def line_distance(o1, d1, o2, d2, T_1_2):
    """(N,) distance between ray lines (frame 2 moved into frame 1)."""
    o2w, d2w = rays_to_frame1(o2, d2, T_1_2)
    q1, q2, _, _ = line_closest_points(o1, d1, o2w, d2w)
    return np.linalg.norm(q1 - q2, axis=1)


def angle_deg(a, b):
    """Angle (degrees) between vectors along the last axis."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    c = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def rotation_angle_deg(Ra, Rb):
    c = (np.trace(Ra @ Rb.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
