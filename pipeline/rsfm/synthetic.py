"""Synthetic ray sets from the exact camera models, for tests and benchmarks of the pose solvers.

``protocol_camera(shape, rng)`` draws a housed camera following the published refractive two-view
protocol (REFERENCE.md section 3): a 1920x1080 pinhole with f = 1297.37 px behind a flat port (normal
tilt up to 0.2, interface 1 mm - 5 cm, wall 2 mm - 2 cm), a dome port (radius 5 - 7 cm, decentred up to
1 / 1 / 3 cm) or, beyond the protocol, an acrylic cylinder with the camera off its axis.

``two_view_rays(camera, rng, ...)`` places points in front of the first view, moves the camera, projects
through the housing (``Camera.project``), adds pixel noise and outliers, and unprojects the pixels to
water rays (``Camera.unproject``): every ray is an exact ray of the camera, as with real matches.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..rig import N_ACRYLIC, N_AIR, N_FRESH_WATER, N_GLASS, Camera, Housing

# The protocol's camera (REFERENCE.md section 3).
PROTOCOL_WIDTH_PX, PROTOCOL_HEIGHT_PX = 1920, 1080
PROTOCOL_FOCAL_PX = 1297.37
PROTOCOL_FLAT_TILT_MAX = 0.2  # largest x and y component of the port normal (its z component is 1)
PROTOCOL_FLAT_DISTANCE_M = (0.001, 0.05)
PROTOCOL_FLAT_THICKNESS_M = (0.002, 0.02)
PROTOCOL_DOME_RADIUS_M = (0.05, 0.07)
PROTOCOL_DOME_DECENTRE_M = (0.01, 0.01, 0.03)  # largest |x|, |y|, |z| of the camera centre from the dome centre
PROTOCOL_DOME_THICKNESS_M = (0.005, 0.01)  # not given by the protocol: a typical acrylic dome wall
PROTOCOL_DEPTH_M = (6.0, 8.0)
PROTOCOL_POINTS = 200
PROTOCOL_OUTLIER_RATIO = 0.3
# The off-axis cylinder (not in the published protocol): Fukushima-like tubes, the camera 20 - 40 mm
# off the axis, looking out through the wall (REFERENCE.md section 2).
CYLINDER_RADIUS_M = (0.04, 0.06)
CYLINDER_THICKNESS_M = (0.003, 0.008)
CYLINDER_OFFSET_FRACTION = (0.45, 0.8)  # camera-axis distance as a fraction of the inner radius
# The second view: a baseline of 0.5 - 1.5 m and a rotation of up to 10 degrees, both random in direction,
# the second camera turned towards the middle of the scene. (The protocol does not state its motion.)
BASELINE_M = (0.5, 1.5)
ROTATION_MAX_DEG = 10.0

SHAPES = ("flat", "dome", "cylinder")


def rotation_matrix(rotvec) -> np.ndarray:
    """Rodrigues: the rotation by |rotvec| radians about rotvec (3,)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64)).as_matrix()


def _pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _pinhole(width=PROTOCOL_WIDTH_PX, height=PROTOCOL_HEIGHT_PX, focal=PROTOCOL_FOCAL_PX, housing=None, name="cam"):
    params = [focal, focal, (width - 1) / 2.0, (height - 1) / 2.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    return Camera(model="pinhole", params=np.array(params), width=width, height=height, housing=housing, name=name)


def flat_housing(normal_xy=(0.0, 0.0), distance=0.01, thickness=0.005, n_housing=N_GLASS) -> Housing:
    """A flat port whose normal in the camera frame is normalise((nx, ny, 1)), ``distance`` metres from the
    camera centre along that normal; the camera centre is H's origin."""
    n = np.array([normal_xy[0], normal_xy[1], 1.0])
    n /= np.linalg.norm(n)
    # T_housing_cam maps camera vectors into H, where the port normal is +z: its third row is n.
    from .plucker import rotation_to_z

    return Housing(shape="flat", distance=distance, thickness=thickness, T_housing_cam=_pose(rotation_to_z(n), np.zeros(3)),
                   n_air=N_AIR, n_housing=n_housing, n_water=N_FRESH_WATER)


def dome_housing(radius=0.06, thickness=0.007, decentre=(0.0, 0.0, 0.0), n_housing=N_ACRYLIC) -> Housing:
    """A dome port of inner radius ``radius``; the camera centre sits at ``decentre`` (m) from the dome
    centre, axes parallel."""
    return Housing(shape="dome", inner_radius=radius, thickness=thickness,
                   T_housing_cam=_pose(np.eye(3), np.asarray(decentre, dtype=np.float64)),
                   n_air=N_AIR, n_housing=n_housing, n_water=N_FRESH_WATER)


def cylinder_housing(radius=0.046, thickness=0.004, offset=0.035, lateral=0.0, rotvec=(0.0, 0.0, 0.0),
                     n_housing=N_ACRYLIC) -> Housing:
    """An acrylic tube along the camera's x axis: the camera centre sits at (0, lateral, offset) in the
    housing frame, ``offset`` metres from the axis on the side it looks towards (it looks outwards through
    the wall, like the Fukushima camera), its axes turned by ``rotvec`` from the housing's."""
    R = rotation_matrix(rotvec)
    return Housing(shape="cylinder", inner_radius=radius, thickness=thickness,
                   T_housing_cam=_pose(R, np.array([0.0, lateral, offset])),
                   n_air=N_AIR, n_housing=n_housing, n_water=N_FRESH_WATER)


def protocol_camera(shape: str, rng: np.random.Generator, on_axis: bool = False) -> Camera:
    """A 1920x1080 pinhole (f = 1297.37 px) in a random housing of ``shape`` drawn from the protocol
    ranges. on_axis (cylinder only): the camera centre on the tube's axis (an axial camera)."""
    if shape == "flat":
        h = flat_housing(rng.uniform(-PROTOCOL_FLAT_TILT_MAX, PROTOCOL_FLAT_TILT_MAX, 2),
                         rng.uniform(*PROTOCOL_FLAT_DISTANCE_M), rng.uniform(*PROTOCOL_FLAT_THICKNESS_M))
    elif shape == "dome":
        h = dome_housing(rng.uniform(*PROTOCOL_DOME_RADIUS_M), rng.uniform(*PROTOCOL_DOME_THICKNESS_M),
                         rng.uniform(-1.0, 1.0, 3) * np.array(PROTOCOL_DOME_DECENTRE_M))
    elif shape == "cylinder":
        radius = rng.uniform(*CYLINDER_RADIUS_M)
        offset = 0.0 if on_axis else radius * rng.uniform(*CYLINDER_OFFSET_FRACTION)
        lateral = 0.0 if on_axis else radius * rng.uniform(-0.15, 0.15)
        h = cylinder_housing(radius, rng.uniform(*CYLINDER_THICKNESS_M), offset, lateral,
                             np.radians(rng.uniform(-2.0, 2.0, 3)))
    else:
        raise ValueError(f"unknown housing shape {shape!r}; known: {', '.join(SHAPES)}")
    return _pinhole(housing=h, name=f"protocol-{shape}")


@dataclasses.dataclass
class TwoViewRays:
    """Correspondences of two views of one camera, with the truth.

    origins1, dirs1, origins2, dirs2: (N,3) water rays, each view in its own camera frame. pixels1,
    pixels2: (N,2) the (noisy) pixels they came from. R, t: the true pose, X1 = R X2 + t. points1: (N,3)
    the true points in frame 1 (NaN for outliers). outlier: (N,) bool, the rows whose second pixel was
    replaced by a random one.
    """

    origins1: np.ndarray
    dirs1: np.ndarray
    origins2: np.ndarray
    dirs2: np.ndarray
    pixels1: np.ndarray
    pixels2: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points1: np.ndarray
    outlier: np.ndarray


def random_motion(rng: np.random.Generator, look_at, baseline=BASELINE_M, rotation_max_deg=ROTATION_MAX_DEG):
    """A second camera pose (R, t) with X1 = R X2 + t: its centre ``baseline`` metres from the first in a
    random direction, its optical axis turned towards ``look_at`` (frame 1) and rotated by up to
    ``rotation_max_deg`` about a random axis beyond that."""
    b = rng.uniform(*baseline) if np.ndim(baseline) else float(baseline)
    direction = rng.normal(size=3)
    direction[2] *= 0.3  # mostly sideways, as a camera moving along a scene
    direction /= np.linalg.norm(direction)
    c2 = b * direction
    z = np.asarray(look_at, dtype=np.float64) - c2
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_look = np.column_stack([x, y, z])  # camera-2 axes in frame 1
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R_extra = rotation_matrix(axis * math.radians(rng.uniform(0.0, rotation_max_deg)))
    return R_look @ R_extra, c2


def two_view_rays(camera: Camera, rng: np.random.Generator, n_points: int = PROTOCOL_POINTS,
                  depth=PROTOCOL_DEPTH_M, noise_px: float = 0.0, outlier_ratio: float = 0.0,
                  motion=None, max_tries: int = 20) -> TwoViewRays:
    """Correspondences of ``n_points`` scene points seen by ``camera`` from two poses.

    Points are drawn uniformly over the first image with distances in ``depth`` (m, along the water ray).
    motion: (R, t) with X1 = R X2 + t, or None for ``random_motion`` towards the scene centre. Points not
    valid in both views are redrawn. noise_px: standard deviation of Gaussian pixel noise added in both
    views before unprojection. outlier_ratio: share of rows whose second pixel is replaced by a uniform
    random pixel (at least 20 px from the true one).
    """
    W, H = camera.width, camera.height
    mid = 0.5 * (depth[0] + depth[1])
    o_c, d_c, ok_c = camera.unproject(np.array([[(W - 1) / 2.0, (H - 1) / 2.0]]))
    if not ok_c[0]:
        raise ValueError("the image centre has no water ray")
    look_at = o_c[0] + mid * d_c[0]
    R, t = random_motion(rng, look_at) if motion is None else (np.asarray(motion[0], float), np.asarray(motion[1], float))

    pts, px1 = [], []
    need = n_points
    for _ in range(max_tries):
        m = max(2 * need, 64)
        u = rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5], (m, 2))
        o, d, ok = camera.unproject(u)
        X1 = o + rng.uniform(*depth, m)[:, None] * d
        X2 = (X1 - t) @ R  # R^T (X1 - t)
        p2, ok2 = camera.project(X2)
        keep = ok & ok2
        # Both noisy pixels must still be inside the image.
        pts.append(X1[keep])
        px1.append(u[keep])
        need -= int(keep.sum())
        if need <= 0:
            break
    X1 = np.concatenate(pts)[:n_points]
    u1 = np.concatenate(px1)[:n_points]
    if X1.shape[0] < n_points:
        raise ValueError(f"only {X1.shape[0]} of {n_points} points are visible in both views")
    u2, _ = camera.project((X1 - t) @ R)
    lo, hi = np.array([-0.5, -0.5]), np.array([W - 0.5, H - 0.5])
    if noise_px > 0.0:
        u1 = np.clip(u1 + rng.normal(0.0, noise_px, u1.shape), lo, hi)
        u2 = np.clip(u2 + rng.normal(0.0, noise_px, u2.shape), lo, hi)
    outlier = np.zeros(n_points, dtype=bool)
    n_out = int(round(outlier_ratio * n_points))
    if n_out:
        idx = rng.choice(n_points, n_out, replace=False)
        for i in idx:
            while True:
                cand = rng.uniform(lo, hi)
                if np.linalg.norm(cand - u2[i]) > 20.0:
                    break
            u2[i] = cand
        outlier[idx] = True
    o1, d1, v1 = camera.unproject(u1)
    o2, d2, v2 = camera.unproject(u2)
    if not (v1.all() and v2.all()):
        # A pixel pushed by noise onto an invalid ray (rare: at the very edge of a dome's or cylinder's view).
        good = v1 & v2
        o1, d1, o2, d2, u1, u2, X1, outlier = (a[good] for a in (o1, d1, o2, d2, u1, u2, X1, outlier))
    X1 = X1.copy()
    X1[outlier] = np.nan
    return TwoViewRays(o1, d1, o2, d2, u1, u2, R, t, X1, outlier)


def rotation_error_deg(R_est, R_true) -> float:
    """Angle (degrees) of R_est R_true^T."""
    c = (np.trace(np.asarray(R_est) @ np.asarray(R_true).T) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def direction_error_deg(t_est, t_true) -> float:
    """Angle (degrees) between two translation vectors."""
    a = np.asarray(t_est, dtype=np.float64)
    b = np.asarray(t_true, dtype=np.float64)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


@dataclasses.dataclass
class MultiViewRays:
    """A synthetic sequence: per frame the rays of its observations (origins, dirs, pixels (K_f, ...)),
    the (T, F) track table of keypoint indices (-1 where unseen), the true poses T_world_cam (camera ->
    world; world = frame 0) and the true points (T,3)."""

    origins: list
    dirs: list
    pixels: list
    tracks: np.ndarray
    T_world_cam: list
    points: np.ndarray


def multi_view_rays(camera: Camera, rng: np.random.Generator, n_frames: int = 5, n_points: int = 300,
                    depth=(2.0, 5.0), step_m: float = 0.25, yaw_deg: float = 2.0, noise_px: float = 0.0,
                    outlier_ratio: float = 0.0) -> MultiViewRays:
    """A camera moving sideways by ``step_m`` per frame (with a little forward motion and ``yaw_deg`` of
    turn), seeing points spread over the first image at ``depth`` metres. Each point is observed in every
    frame that sees it; a share ``outlier_ratio`` of observations (beyond the first two frames' ones are
    not spared) get a random pixel instead."""
    W, H = camera.width, camera.height
    u = rng.uniform([0.05 * W, 0.05 * H], [0.95 * W, 0.95 * H], (n_points, 2))
    o, d, ok = camera.unproject(u)
    X = o[ok] + rng.uniform(*depth, int(ok.sum()))[:, None] * d[ok]
    poses = []
    for f in range(n_frames):
        R = rotation_matrix([0.0, math.radians(yaw_deg) * f, 0.0]) @ rotation_matrix(rng.normal(0, 0.003, 3))
        c = np.array([step_m * f, 0.02 * rng.normal(), 0.05 * step_m * f])
        poses.append(_pose(R, c))
    # The world is the first camera's frame (the points were drawn in it).
    T0_inv = np.linalg.inv(poses[0])
    poses = [np.eye(4)] + [T0_inv @ T for T in poses[1:]]
    T_pts = X.shape[0]
    tracks = np.full((T_pts, n_frames), -1, dtype=np.int64)
    origins, dirs, pixels = [], [], []
    lo, hi = np.array([-0.5, -0.5]), np.array([W - 0.5, H - 0.5])
    for f, T in enumerate(poses):
        Xc = (X - T[:3, 3]) @ T[:3, :3]
        uv, vis = camera.project(Xc)
        idx = np.flatnonzero(vis)
        uv = uv[idx]
        if noise_px > 0:
            uv = np.clip(uv + rng.normal(0.0, noise_px, uv.shape), lo, hi)
        if outlier_ratio > 0:
            bad = rng.random(idx.size) < outlier_ratio
            uv[bad] = rng.uniform(lo, hi, (int(bad.sum()), 2))
        oo, dd, vv = camera.unproject(uv)
        keep = np.flatnonzero(vv)
        tracks[idx[keep], f] = np.arange(keep.size)
        origins.append(oo[keep])
        dirs.append(dd[keep])
        pixels.append(uv[keep])
    return MultiViewRays(origins, dirs, pixels, tracks, poses, X)
