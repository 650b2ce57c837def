"""Named rigs: the two camera systems of the source papers, built from published or stated values.

``PRESETS`` maps each name to a one-line description; ``make(name)`` builds a fresh Rig (``source`` =
"preset:NAME"). ``pipeline.rig.load_rig`` accepts these names in place of a file.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import CalibrationError
from .rig import N_ACRYLIC, N_AIR, N_FRESH_WATER, Camera, Housing, Rig

PRESETS = {
    "fukushima": "one 1280x960 pinhole camera in the acrylic cylinder housing of the Fukushima robot (RSfM paper)",
    "uwa360": "four 220-degree Triple Sphere fisheye cameras, 2028x1520, in one cast-acrylic tube (UWA360CAM)",
}

MM = 1e-3  # metres per millimetre

# --- fukushima: the in-air camera and cylinder housing of the RSfM paper (REFERENCE.md section 2).
FUKUSHIMA_WIDTH_PX, FUKUSHIMA_HEIGHT_PX = 1280, 960
FUKUSHIMA_FOCAL_PX = 1057.0  # the paper's in-air calibration
FUKUSHIMA_CX_PX, FUKUSHIMA_CY_PX = 639.5, 479.5  # the image centre (pixel centres at integers)
# The paper calibrated k1 and k2 only. These distortion values are representative of that camera class,
# not published ones.
FUKUSHIMA_K1, FUKUSHIMA_K2 = -0.05, 0.01
FUKUSHIMA_INNER_RADIUS_M = 46.0 * MM  # acrylic cylinder, inner radius 46 mm, outer 50 mm
FUKUSHIMA_THICKNESS_M = 4.0 * MM
# The paper's Table 1 housing calibration: camera relative to the housing, Euler angles about X, Y, Z
# composed as R = Rz @ Ry @ Rx, and the camera centre in the housing frame.
FUKUSHIMA_EULER_XYZ_DEG = (0.78, -0.66, -1.20)
FUKUSHIMA_CENTRE_MM = (0.61, 1.39, 35.08)

# --- uwa360: four fisheye cameras in a cast-acrylic tube (UWA360CAM).
UWA360_WIDTH_PX, UWA360_HEIGHT_PX = 2028, 1520
UWA360_CX_PX, UWA360_CY_PX = 1013.5, 759.5  # the image centre
# Triple Sphere shape parameters of the published 4-camera TSCM calibration (REFERENCE.md section 1:
# xi -0.27126, lambda -0.08786, alpha 0.56023), rounded.
UWA360_XI, UWA360_LAMBDA, UWA360_ALPHA = -0.27, -0.088, 0.56
UWA360_FOV_DEG = 220.0  # full field of view of each lens
# The edge ray (110 deg off axis) lands this far from the image centre: the image circle then fits inside
# the 1520 px sensor height with about 20 px to spare.
UWA360_EDGE_RADIUS_PX = 740.0
# Layout (chosen to match the enclosure's description): two top cameras 30 mm above the rig origin, two
# bottom ones 30 mm below, each 40 mm from the tube axis along its viewing direction.
UWA360_LEVEL_OFFSET_M = 0.03
UWA360_AXIS_OFFSET_M = 0.04
UWA360_TUBE_INNER_RADIUS_M = 0.075  # cast-acrylic tube, inner radius 75 mm
UWA360_TUBE_THICKNESS_M = 0.008  # 8 mm wall and end caps
# The tube is closed by flat acrylic end-cap plugs whose inner faces are 65 mm above and below the rig
# origin (35 mm beyond the cameras). Through the wall alone no water ray rises more than asin(1/1.333) =
# 48.6 deg above the horizon, so the caps are what the cameras see the zenith and nadir through. A flat cap
# and a wall can never together cover every elevation from one camera (each compresses its view to 48.6
# deg about its normal). With the caps this far from the cameras, each camera sees through the wall up to
# the wall's limit, so at a 2 m working distance every direction within 20 deg of the horizon is seen by at
# least two cameras (stereo, hence distance), bands at about 36-60 deg latitude (16 % of the sphere) by
# none, and the caps' views beyond about 65 deg by all four. Caps 5 mm beyond the cameras would shrink the
# unseen bands to 9 % of the sphere but leave stereo on only 29 % of the band within 30 deg of the horizon
# (91 % here): the top cameras would then see upward, and the bottom ones downward, only within 11 deg
# of the horizon through the wall and beyond 41 deg through the caps.
# A rig that must see every direction in stereo needs domes, not flat caps.
UWA360_TUBE_HALF_LENGTH_M = 0.065


def make(name: str) -> Rig:
    """Build the preset rig ``name`` (one of PRESETS). Metres and radians; see each builder for frames."""
    builders = {"fukushima": _fukushima, "uwa360": _uwa360}
    if name not in builders:
        raise CalibrationError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    rig = builders[name]()
    rig.source = f"preset:{name}"
    return rig


def _rotation_xyz(angles_rad) -> np.ndarray:
    """R = Rz @ Ry @ Rx for rotations (ax, ay, az) about the X, Y, Z axes."""
    ax, ay, az = angles_rad
    cx, sx, cy, sy, cz, sz = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay), math.cos(az), math.sin(az)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    Ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    Rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ Ry @ Rx


def _pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _fukushima() -> Rig:
    """One camera; the rig frame is the camera frame. The housing's axis is H's x axis; the camera sits
    35.1 mm from it and looks along +z of H, out through the wall."""
    T_housing_cam = _pose(
        _rotation_xyz(np.radians(FUKUSHIMA_EULER_XYZ_DEG)), np.array(FUKUSHIMA_CENTRE_MM) * MM
    )
    housing = Housing(
        shape="cylinder", thickness=FUKUSHIMA_THICKNESS_M, inner_radius=FUKUSHIMA_INNER_RADIUS_M,
        T_housing_cam=T_housing_cam, n_air=N_AIR, n_housing=N_ACRYLIC, n_water=N_FRESH_WATER,
    )
    params = [FUKUSHIMA_FOCAL_PX, FUKUSHIMA_FOCAL_PX, FUKUSHIMA_CX_PX, FUKUSHIMA_CY_PX,
              FUKUSHIMA_K1, FUKUSHIMA_K2, 0.0, 0.0, 0.0]  # fx, fy, cx, cy, k1, k2, p1, p2, k3
    camera = Camera(model="pinhole", params=np.array(params), width=FUKUSHIMA_WIDTH_PX,
                    height=FUKUSHIMA_HEIGHT_PX, housing=housing, name="cam0")
    return Rig([camera], name="fukushima")


def ts_radius_per_focal(theta: float, xi: float, lam: float, alpha: float) -> float:
    """Image radius / focal length of a ray theta off the optical axis under Triple Sphere (REFERENCE.md
    section 1): for the unit point (sin theta, 0, cos theta), r/f = x/phi with d0 = 1,
    d1 = |(x, y, xi + z)|, d2 = |(x, y, xi + lambda*d1 + z)|, phi = z + xi + lambda*d1 + g*d2, g = alpha/(1-alpha)."""
    x, z = math.sin(theta), math.cos(theta)
    g = alpha / (1.0 - alpha)
    d1 = math.hypot(x, xi + z)
    d2 = math.hypot(x, xi + lam * d1 + z)
    phi = z + xi + lam * d1 + g * d2
    return x / phi


def _uwa360_focal_px() -> float:
    """The TS focal length that puts the 110-degree ray UWA360_EDGE_RADIUS_PX from the centre."""
    from uwkernels.lens import ts

    half_fov = math.radians(UWA360_FOV_DEG / 2.0)
    # The edge ray must lie inside the model's projection domain (below its fold, 128.4 deg for these
    # parameters), or the radius computed for it would be meaningless.
    fold_deg = math.degrees(math.acos(ts.fold_cos(UWA360_XI, UWA360_LAMBDA, UWA360_ALPHA)))
    if half_fov >= math.radians(fold_deg):
        raise CalibrationError(
            f"uwa360 preset: the {UWA360_FOV_DEG / 2} deg edge ray lies beyond the Triple Sphere fold "
            f"({fold_deg:.1f} deg)"
        )
    return UWA360_EDGE_RADIUS_PX / ts_radius_per_focal(half_fov, UWA360_XI, UWA360_LAMBDA, UWA360_ALPHA)


def _uwa360() -> Rig:
    """Rig frame: origin on the tube axis, y down along the axis, x right, z front.

    cam0 top-front and cam1 top-back at y = -0.03 m, 0.04 m from the axis towards +z and -z; cam2
    bottom-left and cam3 bottom-right at y = +0.03 m, 0.04 m from the axis towards -x and +x. Each camera
    frame has x right, y down (= rig y), z forward (its viewing direction), x = y cross z (proper
    rotation). Every top camera is equally far from every bottom camera. One tube housing is shared:
    its frame H has its x axis (the cylinder axis) on the rig y axis.
    """
    focal = _uwa360_focal_px()
    params = np.array([focal, focal, UWA360_CX_PX, UWA360_CY_PX, UWA360_XI, UWA360_LAMBDA, UWA360_ALPHA])
    down = np.array([0.0, 1.0, 0.0])
    layout = (  # name, level (rig y), viewing direction (rig frame)
        ("cam0", -UWA360_LEVEL_OFFSET_M, np.array([0.0, 0.0, 1.0])),
        ("cam1", -UWA360_LEVEL_OFFSET_M, np.array([0.0, 0.0, -1.0])),
        ("cam2", UWA360_LEVEL_OFFSET_M, np.array([-1.0, 0.0, 0.0])),
        ("cam3", UWA360_LEVEL_OFFSET_M, np.array([1.0, 0.0, 0.0])),
    )
    # Housing frame -> rig: H's x (the cylinder axis) onto rig y, H's y onto rig z, H's z onto rig x
    # (a cyclic permutation, det +1); H's origin is the rig origin, on the axis.
    T_rig_housing = _pose(np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]), np.zeros(3))
    T_housing_rig = np.linalg.inv(T_rig_housing)
    cameras = []
    for name, level, forward in layout:
        right = np.cross(down, forward)  # x = y cross z keeps the frame right-handed
        centre = forward * UWA360_AXIS_OFFSET_M + down * level
        T_rig_cam = _pose(np.column_stack([right, down, forward]), centre)
        housing = Housing(
            shape="cylinder", thickness=UWA360_TUBE_THICKNESS_M, inner_radius=UWA360_TUBE_INNER_RADIUS_M,
            half_length=UWA360_TUBE_HALF_LENGTH_M, T_housing_cam=T_housing_rig @ T_rig_cam, n_air=N_AIR, n_housing=N_ACRYLIC, n_water=N_FRESH_WATER,
        )
        cameras.append(Camera(model="ts", params=params.copy(), width=UWA360_WIDTH_PX, height=UWA360_HEIGHT_PX,
                              T_rig_cam=T_rig_cam, housing=housing, name=name, fov_deg=UWA360_FOV_DEG))
    return Rig(cameras, name="uwa360")
