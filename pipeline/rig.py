"""Cameras and rigs: a lens model, an optional refractive housing, an image size, a pose in the rig.

Public API (README, later issues and outside checks rely on it):

- ``load_rig(path_or_preset) -> Rig`` reads native JSON, Basalt JSON, Kalibr camchain YAML or the OpenCV
  FileStorage TSCM YAML (detected from the content), or returns a named preset ("uwa360", "fukushima").
- ``Rig.save(path)`` writes native JSON.
- ``Camera.project(points)``: (N,3) float64 points in the camera frame (in water for a housed camera) ->
  pixels (N,2) float64 and valid (N,) bool.
- ``Camera.unproject(pixels)``: (N,2) -> water-ray origins (N,3), unit directions (N,3), valid (N,).
- ``Camera.T_rig_cam``: 4x4 pose of the camera in the rig frame (metres).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from .errors import CalibrationError

HOUSING_SHAPES = ("flat", "dome", "cylinder")

# Refractive indices (REFERENCE.md section 2).
N_AIR = 1.0
N_ACRYLIC = 1.49
N_GLASS = 1.52
N_FRESH_WATER = 1.333
N_SEA_WATER = 1.34


def _as_pose(T, what: str) -> np.ndarray:
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{what}: not a numeric 4x4 matrix ({exc})") from None
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4):
        raise CalibrationError(f"{what}: expected a 4x4 (or 3x4) pose, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise CalibrationError(f"{what}: pose contains NaN or infinity")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise CalibrationError(f"{what}: rotation part is not a proper rotation (R R^T != I or det < 0)")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-12:
        raise CalibrationError(f"{what}: last row must be [0, 0, 0, 1]")
    return T


@dataclasses.dataclass
class Housing:
    """A refractive housing around one camera (surfaces in the housing frame H; see README).

    shape: "flat" (inner plane z = distance), "dome" (inner sphere of radius inner_radius about H's
    origin) or "cylinder" (axis = H's x axis, inner radius inner_radius; open, or closed by flat end caps
    with inner faces at x = +-half_length). thickness: wall thickness (m).
    T_housing_cam: 4x4 mapping camera coordinates into H.
    """

    shape: str
    thickness: float | None = None
    T_housing_cam: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    distance: float | None = None
    inner_radius: float | None = None
    n_air: float = N_AIR
    n_housing: float = N_ACRYLIC
    n_water: float = N_FRESH_WATER
    half_length: float | None = None  # cylinder only: inner half length of a closed tube (None = open)

    def __post_init__(self):
        if self.shape not in HOUSING_SHAPES:
            raise CalibrationError(
                f"unknown housing shape {self.shape!r}; known shapes: {', '.join(HOUSING_SHAPES)} (or no housing)"
            )
        self.T_housing_cam = _as_pose(self.T_housing_cam, f"{self.shape} housing T_housing_cam")
        for name in ("n_air", "n_housing", "n_water"):
            try:
                value = float(getattr(self, name))
            except (TypeError, ValueError):
                raise CalibrationError(f"{self.shape} housing: refractive index {name} must be a number, got {getattr(self, name)!r}") from None
            if not math.isfinite(value) or value <= 0.0:
                raise CalibrationError(f"{self.shape} housing: refractive index {name} must be > 0, got {value}")
            setattr(self, name, value)
        self.thickness = self._positive("thickness", self.thickness, allow_zero=True)
        if self.shape == "flat":
            self.distance = self._positive("distance", self.distance)
        else:
            self.inner_radius = self._positive("inner_radius", self.inner_radius)
            centre = self.T_housing_cam[:3, 3]
            if self.shape == "dome":
                off = float(np.linalg.norm(centre))
            else:
                off = float(np.hypot(centre[1], centre[2]))
            if self.half_length is not None:
                if self.shape != "cylinder":
                    raise CalibrationError(f"{self.shape} housing: half_length applies to cylinders only")
                self.half_length = self._positive("half_length", self.half_length)
                if abs(centre[0]) >= self.half_length:
                    raise CalibrationError(
                        f"cylinder housing: camera centre lies {abs(centre[0]):.4f} m along the axis, outside the "
                        f"end caps at +-{self.half_length:.4f} m"
                    )
            if off >= self.inner_radius:
                raise CalibrationError(
                    f"{self.shape} housing: camera centre lies {off:.4f} m from the "
                    f"{'centre' if self.shape == 'dome' else 'axis'}, outside the inner radius {self.inner_radius:.4f} m"
                )

    def _positive(self, name, value, allow_zero=False):
        if value is None:
            raise CalibrationError(f"{self.shape} housing: {name} is required")
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise CalibrationError(f"{self.shape} housing: {name} must be a number, got {value!r}") from None
        if not math.isfinite(value) or value < 0.0 or (value == 0.0 and not allow_zero):
            raise CalibrationError(f"{self.shape} housing: {name} must be {'>= 0' if allow_zero else '> 0'}, got {value}")
        return value

    @property
    def size(self) -> float:
        """The shape's defining length: the port distance (flat) or the inner radius (dome, cylinder)."""
        return float(self.distance if self.shape == "flat" else self.inner_radius)

    def to_dict(self) -> dict:
        d = {"shape": self.shape, "thickness": self.thickness}
        if self.shape == "flat":
            d["distance"] = self.distance
        else:
            d["inner_radius"] = self.inner_radius
        if self.half_length is not None:
            d["half_length"] = self.half_length
        d.update(n_air=self.n_air, n_housing=self.n_housing, n_water=self.n_water,
                 T_housing_cam=self.T_housing_cam.tolist())
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Housing":
        known = {"shape", "thickness", "distance", "inner_radius", "half_length", "n_air", "n_housing", "n_water",
                 "T_housing_cam"}
        unknown = set(d) - known
        if unknown:
            raise CalibrationError(f"housing: unknown keys {sorted(unknown)}; known keys: {sorted(known)}")
        if "shape" not in d:
            raise CalibrationError("housing: 'shape' is required")
        return cls(**d)


@dataclasses.dataclass
class Camera:
    """One camera: lens model and parameters (see uwkernels.lens), image size, optional housing and mask.

    params are the model's parameters in the order of ``uwkernels.lens.MODELS[model].PARAM_NAMES``
    (pixels for focal lengths and centres). T_rig_cam maps camera coordinates into the rig frame (metres).
    mask: optional path of an 8-bit image, non-zero where pixels are usable.
    """

    model: str
    params: np.ndarray
    width: int
    height: int
    T_rig_cam: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    housing: Housing | None = None
    name: str = "cam"
    mask: str | None = None
    fov_deg: float | None = None  # the lens's field of view (full angle); rays beyond fov_deg/2 are invalid

    def __post_init__(self):
        from uwkernels import lens

        if self.model not in lens.MODELS:
            raise CalibrationError(
                f"camera {self.name!r}: unknown lens model {self.model!r}; known models: {', '.join(lens.MODELS)}"
            )
        spec = lens.MODELS[self.model]
        try:
            params = np.asarray(self.params, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise CalibrationError(f"camera {self.name!r}: parameters must be numbers, got {self.params!r}") from None
        if params.size != len(spec.PARAM_NAMES):
            raise CalibrationError(
                f"camera {self.name!r}: model {self.model!r} takes {len(spec.PARAM_NAMES)} parameters "
                f"({', '.join(spec.PARAM_NAMES)}), got {params.size}"
            )
        problems = spec.check_params(params)
        if problems:
            raise CalibrationError(f"camera {self.name!r} ({self.model}): " + "; ".join(problems))
        self.params = params
        for dim in ("width", "height"):
            value = getattr(self, dim)
            if not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(value) or int(value) != value or int(value) <= 0:
                raise CalibrationError(f"camera {self.name!r}: {dim} must be a positive integer, got {value!r}")
            setattr(self, dim, int(value))
        self.T_rig_cam = _as_pose(self.T_rig_cam, f"camera {self.name!r} T_rig_cam")
        if self.fov_deg is not None:
            fov = float(self.fov_deg)
            if not math.isfinite(fov) or not 0.0 < fov <= 360.0:
                raise CalibrationError(f"camera {self.name!r}: fov_deg must be in (0, 360], got {self.fov_deg!r}")
            self.fov_deg = fov
        if self.housing is not None and not isinstance(self.housing, Housing):
            raise CalibrationError(f"camera {self.name!r}: housing must be a Housing, got {type(self.housing).__name__}")

    @property
    def param_dict(self) -> dict:
        from uwkernels import lens

        return dict(zip(lens.MODELS[self.model].PARAM_NAMES, self.params.tolist()))

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) float64 points in the camera frame (in water when housed) -> pixels (N,2), valid (N,).

        valid is False where the model cannot project the point, where the housing's iterative solve does
        not converge or meets total internal reflection, or where the pixel falls outside the image.
        Invalid rows hold NaN pixels.
        """
        from . import geometry

        return geometry.project(self, points)

    def unproject(self, pixels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N,2) float64 pixels -> water-ray origins (N,3), unit directions (N,3), valid (N,).

        For a camera without housing the origin is the camera centre (0, 0, 0). Invalid rows (outside the
        model's domain or the image, NaN input, total internal reflection) hold NaN.
        """
        from . import geometry

        return geometry.unproject(self, pixels)

    def scaled(self, scale: float) -> "Camera":
        """A copy for images resized by ``scale`` (fx, fy, cx, cy and the resolution; housing, pose and field
        of view unchanged).

        The new size is the nearest whole number of pixels, at least 1; the focal lengths and centres use the
        ratios actually achieved per axis, so the image edges stay where they were. With pixel centres at
        integers, a centre maps as c' = (c + 0.5) * s - 0.5. The mask path is dropped (the file has the old
        size); resize the mask with nearest-neighbour sampling if one is needed.
        """
        from uwkernels import lens as lens_mod

        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0.0):
            raise CalibrationError(f"scale must be a positive number, got {scale!r}")
        if scale == 1.0:
            return self
        width = max(1, int(math.floor(self.width * scale + 0.5)))
        height = max(1, int(math.floor(self.height * scale + 0.5)))
        sx, sy = width / self.width, height / self.height
        names = lens_mod.MODELS[self.model].PARAM_NAMES
        params = np.array(self.params, dtype=np.float64)
        i_fx, i_fy, i_cx, i_cy = (names.index(n) for n in ("fx", "fy", "cx", "cy"))
        params[i_fx] *= sx
        params[i_fy] *= sy
        params[i_cx] = (params[i_cx] + 0.5) * sx - 0.5
        params[i_cy] = (params[i_cy] + 0.5) * sy - 0.5
        return dataclasses.replace(self, params=params, width=width, height=height, mask=None)

    def to_dict(self) -> dict:
        d = {
            "name": self.name,
            "model": self.model,
            "params": self.param_dict,
            "resolution": [self.width, self.height],
            "T_rig_cam": self.T_rig_cam.tolist(),
            "housing": None if self.housing is None else self.housing.to_dict(),
        }
        if self.mask is not None:
            d["mask"] = self.mask
        if self.fov_deg is not None:
            d["fov_deg"] = self.fov_deg
        return d


@dataclasses.dataclass
class Rig:
    """A set of cameras with poses in one rig frame."""

    cameras: list[Camera]
    name: str = "rig"
    source: str | None = None  # where the rig came from (a file path or "preset:NAME")

    def __post_init__(self):
        if not self.cameras:
            raise CalibrationError(f"rig {self.name!r} has no cameras")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise CalibrationError(f"rig {self.name!r}: camera names must be unique, got {names}")

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, i) -> Camera:
        return self.cameras[i]

    def panorama_centre(self, references=(0, 1)) -> np.ndarray:
        """The 360-degree panorama's centre in the rig frame: the mean of the reference cameras' centres
        (UWA360CAM: the two top cameras; REFERENCE.md section 4). The stitcher and the renderer's ground
        truth both use it, so a stitched panorama and its truth are seen from the same point."""
        refs = [r for r in references if 0 <= r < len(self.cameras)] or [0]
        return np.mean([self.cameras[r].T_rig_cam[:3, 3] for r in refs], axis=0)

    def save(self, path) -> None:
        """Write the rig as native uw360 JSON (metres, radians; see README)."""
        from . import formats

        formats.save_native(self, path)


def load_rig(path) -> Rig:
    """Read a rig from a file (native JSON, Basalt JSON, Kalibr YAML, OpenCV TSCM YAML) or a preset name."""
    from . import formats, presets

    if isinstance(path, str) and path in presets.PRESETS:
        return presets.make(path)
    return formats.load(Path(path))
