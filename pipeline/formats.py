"""Calibration file formats: read and write rigs as native uw360 JSON, Basalt JSON, Kalibr camchain YAML and
the OpenCV FileStorage YAML of a Triple Sphere (TSCM) calibration tool.

``load(path)`` detects the format from the content, not the extension:

- native uw360 JSON: a top-level ``"uw360_rig"`` version key (metres, radians; see ``save_native``);
- Basalt calibration JSON: a top-level ``"value0"`` with ``T_imu_cam``, ``intrinsics``, ``resolution``;
- Kalibr camchain YAML: top-level ``cam0``, ``cam1``, ... with ``camera_model`` and ``intrinsics``;
- OpenCV TSCM YAML: starts with ``%YAML:1.0``; ``camN`` 1x9 matrices and ``TwcN`` 3x4 poses in millimetres.

What each format can hold:

=============  ======================  =======  ===========  ==================================
format         lens models             housing  rig frame    file units
=============  ======================  =======  ===========  ==================================
native         all                     yes      any          metres, radians
Basalt         ds, kb4, pinhole*, ts+  no       IMU frame    metres (quaternion qx, qy, qz, qw)
Kalibr         ds, pinhole, kb4        no       cam0 or IMU  metres
OpenCV TSCM    ts                      no       world frame  millimetres
=============  ======================  =======  ===========  ==================================

\\* Basalt's pinhole has no distortion. + "ts" is a uw360 extension of Basalt's camera types (Basalt itself
does not read it). Writing a housed rig to a format without housings drops the housings with a warning.
Camera names, masks and fields of view are kept by the native format only.

Rotations that are orthonormal only to the precision they were printed with (within
``ROTATION_REPAIR_TOLERANCE``) are re-orthonormalised on reading; anything further off is an error.
Every problem is reported as ``FormatError(path, problem)``; errors of the data classes (bad parameter
ranges, housings, poses) are re-raised as ``FormatError`` naming the file and the camera.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import CalibrationError, FormatError
from .rig import Camera, Housing, Rig

NATIVE_VERSION = 1

# Rotation matrices printed with 6 or more significant digits are orthonormal to about 1e-6; re-orthonormalise
# those (nearest rotation by SVD) rather than reject a hand-copied file. Anything further off is a mistake.
ROTATION_REPAIR_TOLERANCE = 1e-5
# Basalt quaternions are normalised on reading when their norm is within this of 1 (printing precision).
QUATERNION_NORM_TOLERANCE = 1e-3
# Kalibr files that give both T_cam_imu and T_cn_cnm1 must agree to this (rotation entries, and metres);
# Kalibr prints full double precision, so any real disagreement is an inconsistent file.
KALIBR_CONSISTENCY_TOLERANCE = 1e-6
# Camera offsets in metric files (Basalt, Kalibr) beyond this are almost certainly millimetres written as
# metres: an underwater camera rig is well under a metre across.
MAX_PLAUSIBLE_OFFSET_M = 10.0
# Housing lengths (port distance, radius, wall) in native files beyond this are millimetres, not metres.
MAX_PLAUSIBLE_HOUSING_M = 1.0
MM_PER_M = 1000.0

# Parameter order of each uw360 lens model (uwkernels.lens PARAM_NAMES; REFERENCE.md section 1).
_PINHOLE_DISTORTION = ("k1", "k2", "p1", "p2", "k3")

# Basalt camera types uw360 reads and writes: Basalt's intrinsics keys, in uw360 parameter order. Basalt's
# "pinhole" has no distortion: it reads as a uw360 pinhole with zero distortion.
_BASALT_KEYS = {
    "ds": ("fx", "fy", "cx", "cy", "xi", "alpha"),
    "kb4": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
    "pinhole": ("fx", "fy", "cx", "cy"),
    "ts": ("fx", "fy", "cx", "cy", "xi", "lambda", "alpha"),  # uw360 extension
}
# Placeholders for the IMU fields Basalt's loader requires (the rig has no IMU): zero biases and noise,
# Basalt's default IMU rate, no vignetting model.
_BASALT_IMU_PLACEHOLDERS = {
    "calib_accel_bias": [0.0] * 9,
    "calib_gyro_bias": [0.0] * 12,
    "imu_update_rate": 200.0,
    "accel_noise_std": [0.0, 0.0, 0.0],
    "gyro_noise_std": [0.0, 0.0, 0.0],
    "accel_bias_std": [0.0, 0.0, 0.0],
    "gyro_bias_std": [0.0, 0.0, 0.0],
    "cam_time_offset_ns": 0,
    "vignette": [],
}

# --------------------------------------------------------------------------------------------- reading


def load(path: Path, *, resolution: tuple[int, int] | None = None) -> Rig:
    """Read a rig from a calibration file, detecting the format from its content (see the module docstring).

    path: the file. resolution: (width, height) of each camera's image, used only for OpenCV TSCM files
    (their images come as one 2x2 mosaic and the file need not say the size; see ``_load_opencv_tscm``).
    Returns a Rig with ``source`` = the path. Raises FormatError naming the file and the problem.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FormatError(path, "no such file") from None
    except IsADirectoryError:
        raise FormatError(path, "is a directory, not a calibration file") from None
    except OSError as exc:
        raise FormatError(path, f"cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise FormatError(path, f"not a text file (invalid UTF-8 at byte {exc.start})") from None
    head = text.lstrip()
    if not head:
        raise FormatError(path, "the file is empty")

    # OpenCV FileStorage YAML: OpenCV 3/4 write "%YAML:1.0", OpenCV 5 "%YAML 1.2"; matrices are !!opencv-matrix.
    if head.startswith("%YAML:") or "!!opencv-matrix" in text:
        kind, rig = "opencv-tscm", _load_opencv_tscm(path, resolution)
    elif head.startswith(("{", "[")) or path.suffix.lower() == ".json":
        doc = _parse_json(path, text)
        if not isinstance(doc, dict):
            raise FormatError(path, f"expected a JSON object at the top level, got a {type(doc).__name__}")
        if "uw360_rig" in doc:
            kind, rig = "native", _load_native(path, doc)
        elif "value0" in doc:
            kind, rig = "basalt", _load_basalt(path, doc)
        else:
            raise FormatError(
                path,
                "unrecognised JSON calibration: expected a top-level 'uw360_rig' key (uw360) or 'value0' "
                f"(Basalt); found keys {sorted(doc)}",
            )
    else:
        doc = _parse_yaml(path, text)
        if isinstance(doc, dict) and "cam0" in doc:
            kind, rig = "kalibr", _load_kalibr(path, doc)
        else:
            found = sorted(map(str, doc)) if isinstance(doc, dict) else type(doc).__name__
            raise FormatError(
                path,
                "unrecognised calibration file: expected native uw360 JSON ('uw360_rig'), Basalt JSON "
                "('value0'), Kalibr camchain YAML ('cam0', 'cam1', ...) or OpenCV TSCM YAML (first line "
                f"'%YAML:1.0'); found {found}",
            )
    if resolution is not None and kind != "opencv-tscm":
        raise FormatError(path, f"resolution= applies to OpenCV TSCM files only; this {kind} file stores image sizes")
    return rig


def _parse_json(path, text):
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(path, f"malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None


def _parse_yaml(path, text):
    import yaml  # PyYAML

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        context = getattr(exc, "context", None)
        raise FormatError(path, f"malformed YAML{where}: {problem}" + (f" ({context})" if context else "")) from None


@contextlib.contextmanager
def _naming(path, where: str):
    """Re-raise errors of the data classes as FormatError naming the file and the entry."""
    try:
        yield
    except FormatError:
        raise
    except CalibrationError as exc:
        raise FormatError(path, f"{where}: {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise FormatError(path, f"{where}: {exc}") from exc


def _join(where: str, key) -> str:
    if isinstance(key, int):
        return f"{where}[{key}]"
    return f"{where}.{key}" if where else str(key)


def _key(path, mapping, key, where: str):
    """mapping[key], or a FormatError naming the missing key by its full path."""
    if not isinstance(mapping, dict):
        raise FormatError(path, f"{where or 'top level'}: expected a mapping, got {type(mapping).__name__}")
    if key not in mapping:
        raise FormatError(path, f"missing key {_join(where, key)}")
    return mapping[key]


def _number(path, value, where: str, allow_str: bool = False) -> float:
    # PyYAML reads exponents without a decimal point ("1e-5") as strings: Kalibr readers accept those.
    if allow_str and isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FormatError(path, f"{where}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise FormatError(path, f"{where}: expected a finite number, got {value}")
    return value


def _numbers(path, value, where: str, count: int | None = None, what: str = "", allow_str=False) -> list[float]:
    if not isinstance(value, (list, tuple)):
        raise FormatError(path, f"{where}: expected a list of numbers{what}, got {value!r}")
    if count is not None and len(value) != count:
        raise FormatError(path, f"{where}: expected {count} numbers{what}, got {len(value)}")
    return [_number(path, v, _join(where, i), allow_str) for i, v in enumerate(value)]


def _resolution(path, value, where: str) -> tuple[int, int]:
    wh = _numbers(path, value, where, 2, " [width, height]")
    for name, v in zip(("width", "height"), wh):
        if v != int(v) or v <= 0:
            raise FormatError(path, f"{where}: {name} must be a positive integer, got {v}")
    return int(wh[0]), int(wh[1])


def _matrix(path, value, where: str, rows: int, cols: int, allow_str=False) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != rows:
        n = len(value) if isinstance(value, (list, tuple)) else type(value).__name__
        raise FormatError(path, f"{where}: expected a {rows}x{cols} matrix (list of {rows} rows), got {n} rows")
    return np.array(
        [_numbers(path, row, _join(where, i), cols, " in the row", allow_str) for i, row in enumerate(value)]
    )


def _clean_pose(T):
    """Re-orthonormalise a rotation that is off only by printing precision; leave others to the checks."""
    try:
        T = np.array(T, dtype=np.float64)
    except (TypeError, ValueError):
        return T  # not numeric: the data classes report it
    if T.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(T)):
        return T
    R = T[:3, :3]
    err = np.abs(R @ R.T - np.eye(3)).max()
    if 1e-12 < err <= ROTATION_REPAIR_TOLERANCE and np.linalg.det(R) > 0:
        U, _, Vt = np.linalg.svd(R)
        T[:3, :3] = U @ Vt
    return T


def _inv_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 pose (R^T, -R^T t)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _check_offset(path, T, where: str) -> None:
    offset = float(np.linalg.norm(T[:3, 3]))
    if offset > MAX_PLAUSIBLE_OFFSET_M:
        raise FormatError(
            path,
            f"{where}: translation of {offset:.3f} m is implausible for a camera rig; this format is in metres "
            "(was it written in millimetres?)",
        )


def _lens():
    from uwkernels import lens

    return lens


# --- native


_NATIVE_TOP_KEYS = {"uw360_rig", "name", "cameras"}
_NATIVE_CAMERA_KEYS = {"name", "model", "params", "resolution", "T_rig_cam", "housing", "mask", "fov_deg"}
_HOUSING_NUMBERS = ("thickness", "distance", "inner_radius", "half_length", "n_air", "n_housing", "n_water")


def _load_native(path, doc) -> Rig:
    version = doc["uw360_rig"]
    if version != NATIVE_VERSION:
        raise FormatError(
            path, f"uw360_rig: unsupported version {version!r} (this uw360 reads version {NATIVE_VERSION})"
        )
    unknown = set(doc) - _NATIVE_TOP_KEYS
    if unknown:
        raise FormatError(path, f"unknown top-level keys {sorted(unknown)}; known keys: {sorted(_NATIVE_TOP_KEYS)}")
    name = doc.get("name", path.stem)
    if not isinstance(name, str):
        raise FormatError(path, f"name: expected a string, got {name!r}")
    entries = _key(path, doc, "cameras", "")
    if not isinstance(entries, list) or not entries:
        raise FormatError(path, "cameras: expected a non-empty list of cameras")
    cameras = [_native_camera(path, entry, f"cameras[{i}]", i) for i, entry in enumerate(entries)]
    with _naming(path, "rig"):
        return Rig(cameras, name=name, source=str(path))


def _native_camera(path, d, where: str, index: int) -> Camera:
    if not isinstance(d, dict):
        raise FormatError(path, f"{where}: expected a mapping, got {type(d).__name__}")
    unknown = set(d) - _NATIVE_CAMERA_KEYS
    if unknown:
        raise FormatError(path, f"{where}: unknown keys {sorted(unknown)}; known keys: {sorted(_NATIVE_CAMERA_KEYS)}")
    name = d.get("name", f"cam{index}")
    if not isinstance(name, str):
        raise FormatError(path, f"{_join(where, 'name')}: expected a string, got {name!r}")
    model = _key(path, d, "model", where)
    models = _lens().MODELS
    if model not in models:
        raise FormatError(
            path, f"{_join(where, 'model')}: unknown lens model {model!r}; known models: {', '.join(models)}"
        )
    names = models[model].PARAM_NAMES
    raw = _key(path, d, "params", where)
    pwhere = _join(where, "params")
    if isinstance(raw, dict):
        extra = [k for k in raw if k not in names]
        if extra:
            raise FormatError(
                path, f"{pwhere}: unknown parameters {extra} for model {model!r} (parameters: {', '.join(names)})"
            )
        params = [_number(path, _key(path, raw, k, pwhere), _join(pwhere, k)) for k in names]
    else:
        params = _numbers(path, raw, pwhere, len(names), f" ({', '.join(names)})")
    width, height = _resolution(path, _key(path, d, "resolution", where), _join(where, "resolution"))
    T_rig_cam = _clean_pose(d.get("T_rig_cam", np.eye(4)))
    housing = None
    if d.get("housing") is not None:
        housing = _native_housing(path, d["housing"], _join(where, "housing"))
    mask = d.get("mask")
    if mask is not None:
        if not isinstance(mask, str):
            raise FormatError(path, f"{_join(where, 'mask')}: expected a path string, got {mask!r}")
        # Relative mask paths are relative to the rig file's folder, never to the working directory.
        mask = str((path.parent / mask).absolute()) if not os.path.isabs(mask) else mask
    fov = d.get("fov_deg")
    if fov is not None:
        fov = _number(path, fov, _join(where, "fov_deg"))
    with _naming(path, where):
        camera = Camera(model=model, params=np.array(params), width=width, height=height, T_rig_cam=T_rig_cam,
                        housing=housing, name=name, mask=mask, fov_deg=fov)
    return camera


def _native_housing(path, d, where: str) -> Housing:
    if not isinstance(d, dict):
        raise FormatError(path, f"{where}: expected a mapping or null, got {type(d).__name__}")
    _key(path, d, "shape", where)
    _key(path, d, "thickness", where)
    d = dict(d)
    for k in _HOUSING_NUMBERS:
        if d.get(k) is not None:
            d[k] = _number(path, d[k], _join(where, k))
    for k in ("thickness", "distance", "inner_radius"):
        if d.get(k) is not None and d[k] > MAX_PLAUSIBLE_HOUSING_M:
            raise FormatError(
                path, f"{_join(where, k)}: {d[k]} m is implausible for a camera housing; native files are in metres "
                "(was it written in millimetres?)"
            )
    if "T_housing_cam" in d:
        d["T_housing_cam"] = _clean_pose(d["T_housing_cam"])
    with _naming(path, where):
        return Housing.from_dict(d)


# --- Basalt


def _load_basalt(path, doc) -> Rig:
    value0 = doc["value0"]
    if not isinstance(value0, dict):
        raise FormatError(path, f"value0: expected a mapping, got {type(value0).__name__}")
    poses = _key(path, value0, "T_imu_cam", "value0")
    intrinsics = _key(path, value0, "intrinsics", "value0")
    sizes = _key(path, value0, "resolution", "value0")
    for key, value in (("T_imu_cam", poses), ("intrinsics", intrinsics), ("resolution", sizes)):
        if not isinstance(value, list):
            raise FormatError(path, f"value0.{key}: expected a list (one entry per camera), got {type(value).__name__}")
    if not (len(poses) == len(intrinsics) == len(sizes)):
        raise FormatError(
            path,
            f"value0: T_imu_cam has {len(poses)} entries, intrinsics {len(intrinsics)}, resolution {len(sizes)}; "
            "they must match (one per camera)",
        )
    if not intrinsics:
        raise FormatError(path, "value0.intrinsics: no cameras")
    cameras = []
    for i, (pose, intr, size) in enumerate(zip(poses, intrinsics, sizes)):
        iwhere = f"value0.intrinsics[{i}]"
        camera_type = _key(path, intr, "camera_type", iwhere)
        if camera_type not in _BASALT_KEYS:
            raise FormatError(
                path,
                f"{iwhere}.camera_type: camera type {camera_type!r} is not supported by uw360 "
                f"(supported: {', '.join(_BASALT_KEYS)})",
            )
        values = _key(path, intr, "intrinsics", iwhere)
        vwhere = f"{iwhere}.intrinsics"
        keys = _BASALT_KEYS[camera_type]
        params = [_number(path, _key(path, values, k, vwhere), f"{vwhere}.{k}") for k in keys]
        extra = [k for k in values if k not in keys]
        if extra:
            raise FormatError(
                path, f"{vwhere}: unexpected keys {extra} for camera type {camera_type!r} (expected {', '.join(keys)})"
            )
        model = camera_type
        if camera_type == "pinhole":
            params += [0.0] * len(_PINHOLE_DISTORTION)
        T_rig_cam = _basalt_pose(path, pose, f"value0.T_imu_cam[{i}]")
        width, height = _resolution(path, size, f"value0.resolution[{i}]")
        with _naming(path, iwhere):
            cameras.append(Camera(model=model, params=np.array(params), width=width, height=height,
                                  T_rig_cam=T_rig_cam, name=f"cam{i}"))
    with _naming(path, "rig"):
        return Rig(cameras, name=path.stem, source=str(path))


def _basalt_pose(path, pose, where: str) -> np.ndarray:
    """Basalt's {px, py, pz, qx, qy, qz, qw}: Hamilton quaternion (scalar last), camera -> IMU (= rig)."""
    p = [_number(path, _key(path, pose, k, where), f"{where}.{k}") for k in ("px", "py", "pz")]
    q = np.array([_number(path, _key(path, pose, k, where), f"{where}.{k}") for k in ("qx", "qy", "qz", "qw")])
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise FormatError(path, f"{where}: quaternion (qx, qy, qz, qw) has norm {norm:.6g}, expected 1")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q / norm).as_matrix()
    T[:3, 3] = p
    _check_offset(path, T, where)
    return T


# --- Kalibr


def _load_kalibr(path, doc) -> Rig:
    cam_keys = [k for k in doc if isinstance(k, str) and re.fullmatch(r"cam\d+", k)]
    count = len(cam_keys)
    for i in range(count):
        if f"cam{i}" not in doc:
            raise FormatError(path, f"cameras must be numbered cam0..cam{count - 1} without gaps; cam{i} is missing")
    cameras = []
    T_cam_rig_prev = None  # pose of the previous camera: maps rig points into it
    anchor_imu = isinstance(doc["cam0"], dict) and "T_cam_imu" in doc["cam0"]
    for i in range(count):
        where = f"cam{i}"
        entry = doc[where]
        if not isinstance(entry, dict):
            raise FormatError(path, f"{where}: expected a mapping, got {type(entry).__name__}")
        model, params = _kalibr_intrinsics(path, entry, where)
        width, height = _resolution(path, _key(path, entry, "resolution", where), f"{where}.resolution")
        T_chain = None
        if i > 0 and "T_cn_cnm1" in entry:
            # T_cn_cnm1 maps camera n-1 into camera n: T_cn_rig = T_cn_cnm1 @ T_cnm1_rig.
            T_cn_cnm1 = _kalibr_pose(path, entry["T_cn_cnm1"], f"{where}.T_cn_cnm1")
            T_chain = T_cn_cnm1 @ T_cam_rig_prev
        if anchor_imu and "T_cam_imu" in entry:
            T_cam_rig = _kalibr_pose(path, entry["T_cam_imu"], f"{where}.T_cam_imu")
            if T_chain is not None:
                diff = np.abs(T_chain - T_cam_rig).max()
                if diff > KALIBR_CONSISTENCY_TOLERANCE:
                    raise FormatError(
                        path,
                        f"{where}: T_cam_imu and T_cn_cnm1 (chained from cam{i - 1}) disagree by {diff:.3g} "
                        "(rotation entries or metres)",
                    )
        elif i == 0:
            T_cam_rig = np.eye(4)  # without an IMU, the rig frame is cam0's frame
        elif T_chain is None:
            raise FormatError(path, f"missing key {where}.T_cn_cnm1 (pose of {where} relative to cam{i - 1})")
        else:
            T_cam_rig = T_chain
        T_cam_rig_prev = T_cam_rig
        T_rig_cam = _inv_pose(T_cam_rig)
        _check_offset(path, T_rig_cam, where)
        with _naming(path, where):
            cameras.append(Camera(model=model, params=np.array(params), width=width, height=height,
                                  T_rig_cam=T_rig_cam, name=where))
    with _naming(path, "rig"):
        return Rig(cameras, name=path.stem, source=str(path))


def _kalibr_pose(path, value, where: str) -> np.ndarray:
    T = _matrix(path, value, where, 4, 4, allow_str=True)
    T = _clean_pose(T)
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-12:
        raise FormatError(path, f"{where}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise FormatError(path, f"{where}: rotation part is not a proper rotation (R R^T != I or det < 0)")
    return T


def _kalibr_intrinsics(path, entry, where: str) -> tuple[str, list[float]]:
    """Kalibr (camera_model, distortion_model) -> uw360 model and parameters in uw360 order."""
    camera_model = _key(path, entry, "camera_model", where)
    intr_where = f"{where}.intrinsics"
    intr = _key(path, entry, "intrinsics", where)
    distortion = entry.get("distortion_model", "none")
    coeffs = entry.get("distortion_coeffs", [])
    if coeffs is None:
        coeffs = []
    dwhere = f"{where}.distortion_coeffs"
    if camera_model == "ds":
        xi, alpha, fu, fv, pu, pv = _numbers(path, intr, intr_where, 6, " [xi, alpha, fu, fv, pu, pv]", True)
        if distortion not in ("none", None) or coeffs:
            raise FormatError(path, f"{where}: the ds model takes no distortion, got distortion_model {distortion!r}")
        return "ds", [fu, fv, pu, pv, xi, alpha]
    if camera_model == "pinhole":
        fu, fv, pu, pv = _numbers(path, intr, intr_where, 4, " [fu, fv, pu, pv]", True)
        if distortion == "radtan":
            k1, k2, p1, p2 = _numbers(path, coeffs, dwhere, 4, " [k1, k2, r1, r2] for radtan", True)
            return "pinhole", [fu, fv, pu, pv, k1, k2, p1, p2, 0.0]
        if distortion == "equidistant":
            k1, k2, k3, k4 = _numbers(path, coeffs, dwhere, 4, " [k1, k2, k3, k4] for equidistant", True)
            return "kb4", [fu, fv, pu, pv, k1, k2, k3, k4]
        if distortion in ("none", None):
            _numbers(path, coeffs, dwhere, 0, " for distortion_model none", True)
            return "pinhole", [fu, fv, pu, pv, 0.0, 0.0, 0.0, 0.0, 0.0]
        raise FormatError(
            path,
            f"{where}.distortion_model: {distortion!r} is not supported with the pinhole model "
            "(supported: radtan, equidistant, none)",
        )
    if camera_model == "omni":
        raise FormatError(
            path,
            f"{where}.camera_model: Kalibr's 'omni' (unified) model is not supported by uw360; recalibrate with "
            "'ds' (double sphere) or 'pinhole' + 'equidistant'",
        )
    if camera_model == "eucm":
        raise FormatError(
            path,
            f"{where}.camera_model: Kalibr's 'eucm' (extended unified) model is not supported by uw360; "
            "recalibrate with 'ds' (double sphere) or 'pinhole' + 'equidistant'",
        )
    raise FormatError(
        path, f"{where}.camera_model: unknown Kalibr camera model {camera_model!r} (supported: ds, pinhole)"
    )


# --- OpenCV TSCM


def _load_opencv_tscm(path, resolution) -> Rig:
    """OpenCV FileStorage YAML of a TSCM calibration: ``camN`` 1x9 [fx, fy, cx, cy, xi, lambda, alpha, 0, 0],
    ``TwcN`` 3x4 camera-to-world poses in millimetres. The rig frame is that world frame.

    Image size: the tool's images are one 2x2 mosaic and its file does not have to say the size. It comes
    from ``resolution=(width, height)`` when given, else from optional top-level ``width`` and ``height``
    nodes (the size of one camera's image, i.e. one quadrant of the mosaic: half the mosaic's width and
    height), else it is an error. ``save_opencv_tscm`` writes those nodes. All cameras share the size.
    """
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # the binding wraps parse errors in SystemError
        raise FormatError(path, f"malformed OpenCV YAML: {_cv_message(exc)}") from None
    try:
        if not fs.isOpened():
            raise FormatError(path, "OpenCV cannot open it as a FileStorage file")
        size = _tscm_size(path, fs, resolution)
        cameras = []
        i = 0
        while not fs.getNode(f"cam{i}").empty():
            intr = _fs_matrix(path, fs, f"cam{i}", (1, 9), "[fx, fy, cx, cy, xi, lambda, alpha, 0, 0]").reshape(-1)
            if np.any(intr[7:] != 0.0):
                raise FormatError(
                    path,
                    f"cam{i}: entries 8 and 9 must be 0 (unused by the Triple Sphere model), got {intr[7:].tolist()}",
                )
            if fs.getNode(f"Twc{i}").empty():
                raise FormatError(path, f"missing key Twc{i} (3x4 camera-to-world pose of cam{i}, millimetres)")
            Twc = _fs_matrix(path, fs, f"Twc{i}", (3, 4), "camera-to-world [R | t], t in millimetres")
            T_rig_cam = np.eye(4)
            T_rig_cam[:3, :4] = Twc
            T_rig_cam[:3, 3] /= MM_PER_M
            T_rig_cam = _clean_pose(T_rig_cam)
            with _naming(path, f"cam{i}"):
                cameras.append(Camera(model="ts", params=intr[:7], width=size[0], height=size[1],
                                      T_rig_cam=T_rig_cam, name=f"cam{i}"))
            i += 1
    finally:
        fs.release()
    if not cameras:
        raise FormatError(path, "missing key cam0 (1x9 matrix [fx, fy, cx, cy, xi, lambda, alpha, 0, 0])")
    centres = np.array([c.T_rig_cam[:3, 3] for c in cameras])
    spread_mm = float(np.ptp(centres, axis=0).max()) * MM_PER_M
    if 0.0 < spread_mm < 1.0:
        raise FormatError(
            path,
            f"TwcN: camera centres lie within {spread_mm:.3g} mm of each other; TSCM files give translations in "
            "millimetres (were they written in metres?)",
        )
    with _naming(path, "rig"):
        return Rig(cameras, name=path.stem, source=str(path))


def _cv_message(exc) -> str:
    """The useful part of a cv2.error, e.g. "line 3: Missing ':'" from "OpenCV(5.1.0) .../persistence_yml.cpp:432:
    error: (-212:Parsing error) parseKey in function 'f.yaml(3): Missing ':''"."""
    if exc.__cause__ is not None:
        exc = exc.__cause__
    text = " ".join(str(exc).split())
    match = re.search(r"\((\d+)\): (.*)'$", text)
    if match:
        return f"line {match.group(1)}: {match.group(2)}"
    match = re.search(r"error: \(-?\d+:[^)]*\) (.*)", text)
    return match.group(1) if match else text


def _fs_matrix(path, fs, key, shape, what) -> np.ndarray:
    import cv2

    node = fs.getNode(key)
    try:
        mat = node.mat() if node.isMap() else None
    except cv2.error as exc:
        raise FormatError(
            path, f"{key}: not a valid !!opencv-matrix (it needs rows, cols, dt and rows*cols data entries; "
            f"OpenCV: {_cv_message(exc)})"
        ) from None
    if mat is None:
        raise FormatError(path, f"{key}: expected a {shape[0]}x{shape[1]} !!opencv-matrix {what}")
    mat = np.asarray(mat, dtype=np.float64)
    if mat.size == shape[0] * shape[1] and 1 in shape and 1 in mat.shape:
        mat = mat.reshape(shape)
    if mat.shape != shape:
        got = "x".join(str(n) for n in mat.shape)
        raise FormatError(path, f"{key}: expected a {shape[0]}x{shape[1]} matrix {what}, got {got}")
    if not np.all(np.isfinite(mat)):
        raise FormatError(path, f"{key}: contains NaN or infinity")
    return mat


def _tscm_size(path, fs, resolution) -> tuple[int, int]:
    from_file = None
    w_node, h_node = fs.getNode("width"), fs.getNode("height")
    if not w_node.empty() or not h_node.empty():
        if w_node.empty() or h_node.empty():
            raise FormatError(path, "give both 'width' and 'height' (one camera's image size in pixels), or neither")
        values = []
        for name, node in (("width", w_node), ("height", h_node)):
            if not node.isReal() and not node.isInt():
                raise FormatError(path, f"{name}: expected a positive integer (pixels)")
            v = node.real()
            if v != int(v) or v <= 0:
                raise FormatError(path, f"{name}: expected a positive integer (pixels), got {v}")
            values.append(int(v))
        from_file = (values[0], values[1])
    if resolution is not None:
        try:
            w, h = (int(v) for v in resolution)
        except (TypeError, ValueError):
            raise FormatError(path, f"resolution=: expected (width, height), got {resolution!r}") from None
        if w <= 0 or h <= 0 or (w, h) != tuple(resolution):
            raise FormatError(path, f"resolution=: expected positive integers (width, height), got {resolution!r}")
        if from_file is not None and from_file != (w, h):
            raise FormatError(
                path, f"resolution={w, h} disagrees with the file's width/height {from_file} (one camera's image)"
            )
        return w, h
    if from_file is None:
        raise FormatError(
            path,
            "image size unknown: TSCM files need top-level 'width' and 'height' nodes (one camera's image, a "
            "quadrant of the 2x2 mosaic) or load(path, resolution=(width, height))",
        )
    return from_file


# --------------------------------------------------------------------------------------------- writing


def _write_text(path, text: str) -> None:
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise FormatError(path, f"cannot write: {exc.strerror or exc}") from None


def _drop_housings(rig: Rig, path, fmt: str) -> None:
    housed = [c.name for c in rig.cameras if c.housing is not None]
    if housed:
        warnings.warn(
            f"{path}: {fmt} has no housing model; the housings of {', '.join(housed)} are not written",
            stacklevel=3,
        )


def save_native(rig: Rig, path: Path) -> None:
    """Write ``{"uw360_rig": 1, "name": ..., "cameras": [Camera.to_dict(), ...]}`` as JSON.

    Everything is kept: models and parameters (by name), sizes, poses (metres), housings, masks, fields of
    view, names. A mask inside the output file's folder is written relative to it; ``load`` resolves
    relative mask paths against the file's folder.
    """
    path = Path(path)
    cameras = []
    for camera in rig.cameras:
        d = camera.to_dict()
        if camera.mask is not None and os.path.isabs(camera.mask):
            rel = os.path.relpath(camera.mask, path.parent.absolute())
            if not rel.startswith(".."):
                d["mask"] = rel
        cameras.append(d)
    doc = {"uw360_rig": NATIVE_VERSION, "name": rig.name, "cameras": cameras}
    _write_text(path, json.dumps(doc, indent=2) + "\n")


def save_basalt(rig: Rig, path: Path) -> None:
    """Write a Basalt calibration JSON (``value0`` with ``T_imu_cam``, ``intrinsics``, ``resolution``).

    The rig frame becomes Basalt's IMU frame: T_imu_cam = T_rig_cam as {px, py, pz, qx, qy, qz, qw}
    (metres; Hamilton quaternion, scalar last, qw >= 0). Camera types: ds, kb4, pinhole (only without
    distortion: Basalt's pinhole has none, so a distorted pinhole is an error) and, as a uw360 extension
    that Basalt itself does not read, ``"ts"`` with intrinsics {fx, fy, cx, cy, xi, lambda, alpha} (warned).
    The IMU fields Basalt's loader requires are written as placeholders (zero biases and noise).
    Basalt has no housings: a housed rig is written without them, with a warning. Names, masks and
    fields of view are not written (cameras read back as cam0, cam1, ...).
    """
    path = Path(path)
    poses, intrinsics, sizes, ts_names = [], [], [], []
    for camera in rig.cameras:
        model = camera.model
        if model not in _BASALT_KEYS:
            raise FormatError(path, f"camera {camera.name!r}: lens model {model!r} has no Basalt camera type "
                                    f"(writable: {', '.join(_BASALT_KEYS)})")
        values = list(camera.params)
        if model == "pinhole":
            distortion = values[4:]
            if any(v != 0.0 for v in distortion):
                raise FormatError(
                    path,
                    f"camera {camera.name!r}: Basalt's pinhole has no distortion, but "
                    + ", ".join(f"{k}={v}" for k, v in zip(_PINHOLE_DISTORTION, distortion) if v != 0.0)
                    + "; save it as native uw360 or Kalibr instead",
                )
        if model == "ts":
            ts_names.append(camera.name)
        keys = _BASALT_KEYS[model]
        intrinsics.append({"camera_type": model, "intrinsics": {k: float(v) for k, v in zip(keys, values)}})
        q = Rotation.from_matrix(camera.T_rig_cam[:3, :3]).as_quat()
        if q[3] < 0:
            q = -q
        t = camera.T_rig_cam[:3, 3]
        poses.append({"px": float(t[0]), "py": float(t[1]), "pz": float(t[2]),
                      "qx": float(q[0]), "qy": float(q[1]), "qz": float(q[2]), "qw": float(q[3])})
        sizes.append([camera.width, camera.height])
    _drop_housings(rig, path, "Basalt")
    if ts_names:
        warnings.warn(
            f"{path}: camera type 'ts' (Triple Sphere) of {', '.join(ts_names)} is a uw360 extension that Basalt "
            "itself does not read",
            stacklevel=2,
        )
    doc = {"value0": {"T_imu_cam": poses, "intrinsics": intrinsics, "resolution": sizes, **_BASALT_IMU_PLACEHOLDERS}}
    _write_text(path, json.dumps(doc, indent=4) + "\n")


def save_kalibr(rig: Rig, path: Path) -> None:
    """Write a Kalibr camchain YAML (``cam0``, ``cam1``, ...; metres).

    Models: ds (``camera_model: ds``, intrinsics [xi, alpha, fu, fv, pu, pv]), pinhole (``pinhole`` +
    ``radtan`` [k1, k2, p1, p2]; k3 must be 0, Kalibr's radtan has no k3) and kb4 (``pinhole`` +
    ``equidistant`` [k1, k2, k3, k4]); ts is an error. ``T_cn_cnm1`` maps camera n-1 into camera n
    (= inv(T_rig_cn) @ T_rig_cnm1). Kalibr camchains have no rig frame (reading gives cam0's frame): when
    cam0 is not at the rig origin, every camera also gets ``T_cam_imu`` = inv(T_rig_cam), treating the
    rig frame as Kalibr's IMU frame, so the rig frame survives a round trip. Kalibr has no housings: a
    housed rig is written without them, with a warning. Names, masks and fields of view are not written.
    """
    import yaml  # PyYAML

    path = Path(path)
    doc = {}
    with_imu = not np.array_equal(rig.cameras[0].T_rig_cam, np.eye(4))
    for i, camera in enumerate(rig.cameras):
        v = [float(x) for x in camera.params]
        if camera.model == "ds":
            fx, fy, cx, cy, xi, alpha = v
            entry = {"camera_model": "ds", "intrinsics": [xi, alpha, fx, fy, cx, cy],
                     "distortion_model": "none", "distortion_coeffs": []}
        elif camera.model == "pinhole":
            if v[8] != 0.0:
                raise FormatError(path, f"camera {camera.name!r}: Kalibr's radtan has no k3, but k3={v[8]}")
            entry = {"camera_model": "pinhole", "intrinsics": v[:4],
                     "distortion_model": "radtan", "distortion_coeffs": v[4:8]}
        elif camera.model == "kb4":
            entry = {"camera_model": "pinhole", "intrinsics": v[:4],
                     "distortion_model": "equidistant", "distortion_coeffs": v[4:8]}
        else:
            raise FormatError(path, f"camera {camera.name!r}: lens model {camera.model!r} has no Kalibr equivalent "
                                    "(writable: ds, pinhole, kb4)")
        entry["resolution"] = [camera.width, camera.height]
        entry["rostopic"] = f"/cam{i}/image_raw"
        if i > 0:
            T_cn_cnm1 = _inv_pose(camera.T_rig_cam) @ rig.cameras[i - 1].T_rig_cam
            entry["T_cn_cnm1"] = T_cn_cnm1.tolist()
        if with_imu:
            entry["T_cam_imu"] = _inv_pose(camera.T_rig_cam).tolist()
        doc[f"cam{i}"] = entry
    _drop_housings(rig, path, "Kalibr")
    _write_text(path, yaml.safe_dump(doc, default_flow_style=None, sort_keys=False))


def save_opencv_tscm(rig: Rig, path: Path) -> None:
    """Write the OpenCV FileStorage YAML of a TSCM calibration (every camera must be "ts").

    ``camN``: 1x9 [fx, fy, cx, cy, xi, lambda, alpha, 0, 0]; ``TwcN``: 3x4 [R | t] = T_rig_cam with t in
    millimetres (the rig frame is the file's world frame); top-level ``width`` and ``height``: one camera's
    image size (all cameras must share it; the tool's mosaic is 2x2 of them). The format has no housings:
    a housed rig is written without them, with a warning. Names, masks and fields of view are not written.
    """
    import cv2

    path = Path(path)
    not_ts = [c.name for c in rig.cameras if c.model != "ts"]
    if not_ts:
        raise FormatError(path, f"the TSCM format holds Triple Sphere ('ts') cameras only; not ts: {', '.join(not_ts)}")
    sizes = {(c.width, c.height) for c in rig.cameras}
    if len(sizes) != 1:
        raise FormatError(path, f"all cameras of a TSCM file share one image size, got {sorted(sizes)}")
    (width, height), = sizes
    _drop_housings(rig, path, "the OpenCV TSCM format")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    try:
        fs.writeComment("Triple Sphere calibration: camN = [fx, fy, cx, cy, xi, lambda, alpha, 0, 0] (pixels); "
                        "TwcN = camera-to-world [R | t], t in millimetres; width, height = one camera's image")
        fs.write("width", int(width))
        fs.write("height", int(height))
        for i, camera in enumerate(rig.cameras):
            fs.write(f"cam{i}", np.concatenate([camera.params, [0.0, 0.0]]).reshape(1, 9))
        for i, camera in enumerate(rig.cameras):
            Twc = camera.T_rig_cam[:3, :4].copy()
            Twc[:, 3] *= MM_PER_M
            fs.write(f"Twc{i}", Twc)
    finally:
        text = fs.releaseAndGetString()
    # The calibration tool's files (OpenCV 3/4) start "%YAML:1.0"; OpenCV 5 writes "%YAML 1.2" for the same
    # syntax. Keep the tool's header so older OpenCV versions read the file too.
    text = re.sub(r"\A%YAML[: ]1\.\d", "%YAML:1.0", text)
    _write_text(path, text)
