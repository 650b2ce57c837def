"""Independent estimators to compare against: pycolmap's generalized relative and absolute pose.

pycolmap is an optional, test-only dependency (imported here lazily). Each water ray is encoded as its
own virtual camera of a generalized rig (REFERENCE.md section 3): identity rotation, centre at the ray's
origin, a pinhole of focal length 1 observing the normalised point (d_x / d_z, d_y / d_z), so rays must
look forward (d_z > 0). Thresholds are then in normalised image units (about radians).
"""

from __future__ import annotations

import numpy as np

# Rays must have at least this forward component to be encoded as a pinhole observation.
MIN_DZ = 0.05


def pycolmap_available() -> bool:
    try:
        import pycolmap  # noqa: F401
    except ImportError:
        return False
    return True


def _virtual_cameras(pycolmap, origins):
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=2, height=2, params=[1.0, 0.0, 0.0])
    rigs = [pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), -np.asarray(o, dtype=np.float64)) for o in origins]
    return rigs, cam


def pycolmap_relative_pose(origins1, dirs1, origins2, dirs2, max_error: float = 1.5e-3, seed: int = 0,
                           min_trials: int | None = None):
    """pycolmap.estimate_generalized_relative_pose on ray correspondences.

    Returns (R, t, inliers) with X1 = R X2 + t, or None when pycolmap finds no pose. Rays with
    d_z <= MIN_DZ are left out (never inliers). max_error: RANSAC threshold in normalised units.
    min_trials: RANSAC's minimum number of samples (pycolmap's default, 1000, when None).
    """
    import pycolmap

    o1, d1, o2, d2 = (np.asarray(a, dtype=np.float64) for a in (origins1, dirs1, origins2, dirs2))
    use = (d1[:, 2] > MIN_DZ) & (d2[:, 2] > MIN_DZ) & np.all(np.isfinite(d1), axis=1) & np.all(np.isfinite(d2), axis=1)
    idx = np.flatnonzero(use)
    n = idx.size
    rigs1, cam = _virtual_cameras(pycolmap, o1[idx])
    rigs2, _ = _virtual_cameras(pycolmap, o2[idx])
    p1 = d1[idx, :2] / d1[idx, 2:]
    p2 = d2[idx, :2] / d2[idx, 2:]
    opts = pycolmap.RANSACOptions(max_error=float(max_error), random_seed=int(seed))
    if min_trials is not None:
        opts.min_num_trials = int(min_trials)
    res = pycolmap.estimate_generalized_relative_pose(p1, p2, list(range(n)), list(range(n, 2 * n)), rigs1 + rigs2,
                                                      [cam] * (2 * n), opts)
    if res is None:
        return None
    M = res["rig2_from_rig1"].matrix()  # X2 = Rc X1 + tc
    Rc, tc = M[:, :3], M[:, 3]
    inliers = np.zeros(o1.shape[0], dtype=bool)
    inliers[idx] = np.asarray(res["inlier_mask"], dtype=bool)
    return Rc.T, -Rc.T @ tc, inliers


def pycolmap_absolute_pose(origins, dirs, points, max_error: float = 1.5e-3, seed: int = 0):
    """pycolmap.estimate_generalized_absolute_pose: rays (camera frame) to known points (world frame).

    Returns (R, t, inliers) with X_world = R X_cam + t, or None.
    """
    import pycolmap

    o, d, X = (np.asarray(a, dtype=np.float64) for a in (origins, dirs, points))
    use = (d[:, 2] > MIN_DZ) & np.all(np.isfinite(d), axis=1) & np.all(np.isfinite(X), axis=1)
    idx = np.flatnonzero(use)
    rigs, cam = _virtual_cameras(pycolmap, o[idx])
    p = d[idx, :2] / d[idx, 2:]
    opts = pycolmap.RANSACOptions(max_error=float(max_error), random_seed=int(seed))
    res = pycolmap.estimate_generalized_absolute_pose(p, X[idx], list(range(idx.size)), rigs, [cam] * idx.size, opts)
    if res is None:
        return None
    M = res["rig_from_world"].matrix()  # X_cam = Rc X_world + tc
    Rc, tc = M[:, :3], M[:, 3]
    inliers = np.zeros(o.shape[0], dtype=bool)
    inliers[idx] = np.asarray(res["inlier_mask"], dtype=bool)
    return Rc.T, -Rc.T @ tc, inliers
