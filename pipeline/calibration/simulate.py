"""Board observations with known truth: board poses around a camera or a rig, and the detections they give.

Each corner is projected through the exact camera model (``Camera.project``, float64 kernels: lens,
housing and all) and perturbed by Gaussian corner noise from a seeded generator. This is the exact-truth
analogue of rendered board views: the detections a perfect corner detector would return from a rendered
image, with the detector's error replaced by noise of a chosen size. Used by the tests, the benchmark and
the reproductions of the papers' tables.

Board frames follow ``boards``: the board plane is z = 0 and a camera facing the printed side looks along
the board's +z axis.
"""

from __future__ import annotations

import numpy as np

from ..errors import CalibrationError
from . import se3
from .boards import Board
from .detect import Detection

# Give up placing a board after this many random tries per wanted view.
MAX_TRIES_PER_VIEW = 200


def _random_unit_perpendicular(d: np.ndarray, rng) -> np.ndarray:
    a = np.cross(d, rng.normal(size=3))
    return a / np.linalg.norm(a)


def board_pose_facing(board: Board, centre: np.ndarray, view_dir: np.ndarray, tilt_deg: float, rng) -> np.ndarray:
    """T_frame_board placing the board's centre at ``centre`` (frame coordinates), its +z axis within
    tilt_deg of ``view_dir`` (the direction from the viewer to the board), randomly turned in its plane."""
    d = view_dir / np.linalg.norm(view_dir)
    tilt = np.radians(tilt_deg) * np.sqrt(rng.uniform())
    z = se3.exp_so3(_random_unit_perpendicular(d, rng) * tilt) @ d
    x = _random_unit_perpendicular(z, rng)
    R = np.column_stack([x, np.cross(z, x), z])
    mid = 0.5 * (board.object_points.min(axis=0) + board.object_points.max(axis=0))
    return se3.pose(R, centre - R @ mid)


def direction_at(theta: float, azimuth: float) -> np.ndarray:
    """Unit vector theta off the +z axis, at azimuth measured from +x towards +y."""
    s = np.sin(theta)
    return np.array([s * np.cos(azimuth), s * np.sin(azimuth), np.cos(theta)])


def visible(camera, board: Board, T_cam_board: np.ndarray) -> np.ndarray:
    """(N,) bool: corners that project validly into the image."""
    _, ok = camera.project(se3.transform(T_cam_board, board.object_points))
    return ok


def camera_views(camera, board: Board, n: int, rng, *, distance=(0.4, 1.0), max_angle_deg: float | None = None,
                 tilt_deg: float = 35.0, min_visible: float | None = None, max_elevation_deg: float | None = None):
    """n board poses T_cam_board around one camera, spread over its field of view.

    Directions are uniform in angle off the axis up to max_angle_deg (default: half the camera's fov_deg,
    else 70 deg) and in azimuth; distances uniform in ``distance`` (m). A pose is kept when at least
    ``min_visible`` of the corners are seen (default: all for a chessboard, which must be seen whole, and
    half for boards with ids). max_elevation_deg limits the direction's angle above or below the camera's
    x-z plane.
    """
    if max_angle_deg is None:
        max_angle_deg = camera.fov_deg / 2.0 if camera.fov_deg else 70.0
    if min_visible is None:
        min_visible = 0.5 if board.has_ids else 1.0
    poses = []
    for _ in range(MAX_TRIES_PER_VIEW * n):
        if len(poses) == n:
            break
        d = direction_at(np.radians(max_angle_deg) * rng.uniform(), rng.uniform(0, 2 * np.pi))
        if max_elevation_deg is not None and abs(np.degrees(np.arcsin(d[1]))) > max_elevation_deg:
            continue
        T = board_pose_facing(board, d * rng.uniform(*distance), d, tilt_deg, rng)
        if visible(camera, board, T).mean() >= min_visible - 1e-12:
            poses.append(T)
    if len(poses) < n:
        raise CalibrationError(f"could place only {len(poses)} of {n} board views in view of camera {camera.name!r}")
    return poses


def filling_distance(camera, board: Board, *, near: float = 0.01, far: float = 100.0) -> float:
    """The nearest distance (m) at which the board, centred on the camera's axis, square to it and to the
    image's rows, is seen whole (bisection on ``visible``)."""
    mid = 0.5 * (board.object_points.min(axis=0) + board.object_points.max(axis=0))

    def seen(dist):
        return bool(visible(camera, board, se3.pose(np.eye(3), np.array([0.0, 0.0, dist]) - mid)).all())

    if not seen(far):
        raise CalibrationError(f"board {board.spec} is not seen whole by camera {camera.name!r} even at {far} m")
    for _ in range(60):
        if far - near < 1e-4 * far:
            break
        m = 0.5 * (near + far)
        near, far = (near, m) if seen(m) else (m, far)
    return far


def housing_views(camera, board: Board, n: int, rng, *, fill=(1.0, 1.2), max_angle_deg: float = 8.0,
                  tilt_deg: float = 3.0):
    """n board poses for a housing calibration: the board nearly square to the camera (within tilt_deg),
    near the axis (within max_angle_deg) and as near as it can be while seen whole (fill: the range of
    distances as multiples of ``filling_distance``), so that its corners cover the image.

    Why: a housing's pose changes the images through the refraction pattern across the field of view;
    the board pose absorbs what the pattern shares with a rigid motion, and a tilted board's perspective
    absorbs more of it. Boards that fill the image square to the camera determine the rotation of a camera
    in a cylinder several times better than boards spread over distances and tilts: for the fukushima
    preset, a 12x9 chessboard and 0.3 px of corner noise, 60 views leave 0.019 deg of RMS error about the
    tube's axis against 0.037 deg for 60 spread views (profiling/results/calibration-table1.md).
    """
    d = filling_distance(camera, board)
    return camera_views(camera, board, n, rng, distance=(fill[0] * d, fill[1] * d), max_angle_deg=max_angle_deg,
                        tilt_deg=tilt_deg)


def rig_views(rig, board: Board, n: int, rng, *, distance=(0.5, 1.0), tilt_deg: float = 30.0, min_cameras: int = 2,
              min_visible: float | None = None, max_elevation_deg: float | None = None, centre=None):
    """n board poses T_rig_board around a rig, each seen by at least ``min_cameras`` cameras.

    Directions from ``centre`` (default: the mean camera position) are uniform on the sphere (within
    max_elevation_deg of the plane normal to the rig's y axis, when given); the board faces the centre.
    """
    centre = np.mean([c.T_rig_cam[:3, 3] for c in rig.cameras], axis=0) if centre is None else np.asarray(centre)
    if min_visible is None:
        min_visible = 0.5 if board.has_ids else 1.0
    poses = []
    for _ in range(MAX_TRIES_PER_VIEW * n):
        if len(poses) == n:
            break
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        if max_elevation_deg is not None and abs(np.degrees(np.arcsin(d[1]))) > max_elevation_deg:
            continue
        T = board_pose_facing(board, centre + d * rng.uniform(*distance), d, tilt_deg, rng)
        seen = sum(visible(c, board, se3.inv(c.T_rig_cam) @ T).mean() >= min_visible - 1e-12 for c in rig.cameras)
        if seen >= min_cameras:
            poses.append(T)
    if len(poses) < n:
        raise CalibrationError(f"could place only {len(poses)} of {n} board views seen by {min_cameras} cameras")
    return poses


def observe(camera, board: Board, T_cam_board: np.ndarray, noise_px: float, rng, name: str = "view",
            min_visible: float | None = None) -> Detection:
    """The detection of one board view: visible corners with N(0, noise_px^2) noise per coordinate.

    A view with fewer than ``min_visible`` of the corners (default: all for a chessboard, 8 corners for a
    board with ids) comes back rejected, as a detector would return it.
    """
    uv, ok = camera.project(se3.transform(T_cam_board, board.object_points))
    ids = np.flatnonzero(ok).astype(np.int64)
    size = (camera.width, camera.height)
    need = (board.n_points if not board.has_ids else 8) if min_visible is None else int(np.ceil(min_visible * board.n_points))
    if ids.size < max(need, 1):
        return Detection(name, np.zeros(0, np.int64), np.zeros((0, 2)), size,
                         f"board not (fully) in view: {ids.size} of {board.n_points} corners")
    corners = uv[ids] + (rng.normal(0.0, noise_px, size=(ids.size, 2)) if noise_px > 0 else 0.0)
    return Detection(name, ids, corners, size)


def observe_views(camera, board: Board, poses, noise_px: float, rng, prefix: str = "view") -> list:
    """Detections of several views (named prefix000, prefix001, ...)."""
    return [observe(camera, board, T, noise_px, rng, f"{prefix}{k:03d}") for k, T in enumerate(poses)]


def observe_rig(rig, board: Board, T_rig_board_list, noise_px: float, rng, prefix: str = "frame") -> dict:
    """{camera name: {frame name: Detection}} for boards at T_rig_board (views a camera does not see fully
    enough come back rejected, as from a detector)."""
    out = {}
    for cam in rig.cameras:
        T_cam_rig = se3.inv(cam.T_rig_cam)
        out[cam.name] = {f"{prefix}{k:03d}": observe(cam, board, T_cam_rig @ T, noise_px, rng, f"{prefix}{k:03d}")
                         for k, T in enumerate(T_rig_board_list)}
    return out
