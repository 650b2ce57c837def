"""Host orchestration of synthetic renders: scene + rig + poses -> images, masks and ground truth on disk.

``SceneRenderer`` is the stage object: the constructor stores the configuration, ``build`` uploads the
scene (BVH on the device), the cameras and their masks and allocates the buffers, and ``render_cameras`` /
``render_panorama`` only launch kernels (``uwkernels.render``) and copy the results back as NumPy arrays.
``synthesize`` renders a whole sequence and writes the output layout (``write_layout`` documents it).

Frames and poses: T_world_rig is the rig's pose in the world of the scene (``pipeline.synth.scenes``) for
each frame; each camera's pose is T_world_cam = T_world_rig @ cam.T_rig_cam. The panorama centre is the
stitcher's (``Rig.panorama_centre``: the mean of the two reference cameras' centres), c_world = T_world_rig @ c_rig, and the panorama frame has the
rig's axes (x right, y down, z front); the equirectangular convention is in ``uwkernels.render``.
Colours are linear RGB in [0, 1], written as 8-bit PNG with value round(255 I).
"""

from __future__ import annotations

import copy
import dataclasses
import datetime
import json
import math
import os
import shutil
import time
import warnings
from pathlib import Path

import numpy as np

from ..errors import FormatError, Uw360Error
from ..progress import Progress

# Water types (per-channel attenuation beta in 1/m, R G B, and the veiling light B). Representative values
# in the shape of the Jerlov water types (red attenuated most; clear water blue-green, turbid water
# green-brown and strongly scattering), not a measurement of a particular water body.
WATER_TYPES = {
    "none": None,
    "clear": {"beta": (0.25, 0.06, 0.05), "backscatter": (0.03, 0.20, 0.28)},
    "coastal": {"beta": (0.45, 0.20, 0.25), "backscatter": (0.08, 0.28, 0.27)},
    "turbid": {"beta": (0.90, 0.60, 0.70), "backscatter": (0.22, 0.32, 0.28)},
}
# Vignetting V = 1 + v1 rho^2 + v2 rho^4 + v3 rho^6 (rho = radius / half diagonal): 0.70 in the corners.
DEFAULT_VIGNETTING = (-0.35, 0.05, 0.0)
# Sensor noise: read noise sigma 0.008 (2 of 255 levels) and a shot-noise variance 0.0005 * I, i.e. a
# full-scale signal of 2000 electrons (std 4.5 levels at mid grey).
DEFAULT_NOISE_SIGMA = 0.008
DEFAULT_NOISE_GAIN = 0.0005
# A fixed light from above (world y is down): ambient share 0.6, the rest Lambertian.
DEFAULT_AMBIENT = 0.6
DEFAULT_LIGHT_DIR = (0.3, -1.0, 0.2)
DEFAULT_FPS = 10.0
# The panorama's default height: the tallest camera's, at most this (the published 2048 x 1024 output).
MAX_DEFAULT_PANORAMA_HEIGHT = 1024
# Preview colour scale of distance maps: log distance from NEAR to FAR metres.
PREVIEW_NEAR_M, PREVIEW_FAR_M = 0.3, 20.0
FORMAT_VERSION = 1


@dataclasses.dataclass
class SynthSettings:
    """Image formation of a synthetic sequence (each effect switchable; all off gives clean images)."""

    supersample: int = 2
    psf_sigma: float = 0.0
    water: str = "clear"  # a key of WATER_TYPES
    noise: bool = False
    noise_sigma: float = DEFAULT_NOISE_SIGMA
    noise_gain: float = DEFAULT_NOISE_GAIN
    vignetting: bool = False
    vignetting_coeffs: tuple = DEFAULT_VIGNETTING
    seed: int = 0
    ambient: float = DEFAULT_AMBIENT
    light_dir: tuple = DEFAULT_LIGHT_DIR

    def options(self):
        """The kernels' RenderOptions."""
        from uwkernels.render import RenderOptions

        if self.water not in WATER_TYPES:
            raise Uw360Error(f"unknown water type {self.water!r}; known: {', '.join(WATER_TYPES)}")
        if int(self.supersample) < 1:
            raise Uw360Error(f"supersample must be >= 1, got {self.supersample}")
        w = WATER_TYPES[self.water]
        return RenderOptions(
            supersample=int(self.supersample), psf_sigma=float(self.psf_sigma), ambient=float(self.ambient),
            light_dir=tuple(self.light_dir),
            water=w is not None, beta=w["beta"] if w else (0.0, 0.0, 0.0),
            backscatter=w["backscatter"] if w else (0.0, 0.0, 0.0),
            vignetting=tuple(self.vignetting_coeffs) if self.vignetting else None,
            noise_sigma=float(self.noise_sigma) if self.noise else None, noise_gain=float(self.noise_gain),
            seed=int(self.seed))

    def to_dict(self) -> dict:
        w = WATER_TYPES.get(self.water)
        return {
            "supersample": int(self.supersample), "psf_sigma_px": float(self.psf_sigma),
            "water": None if w is None else {"type": self.water, **{k: list(v) for k, v in w.items()},
                                             "model": "I = J exp(-beta d) + B (1 - exp(-beta d)) per channel"},
            "noise": None if not self.noise else {"sigma": self.noise_sigma, "gain": self.noise_gain,
                                                  "model": "I + sqrt(sigma^2 + gain I) N(0,1), clamped to [0, 1]"},
            "vignetting": None if not self.vignetting else {
                "coefficients": list(self.vignetting_coeffs),
                "model": "V = 1 + v1 rho^2 + v2 rho^4 + v3 rho^6, rho = radius / half diagonal"},
            "seed": int(self.seed), "ambient": self.ambient, "light_dir": list(self.light_dir),
        }


def resize_rig(rig, width: int, height: int):
    """A copy of ``rig`` with every camera resampled to width x height pixels, and the cameras' masks.

    Focal lengths scale by the size ratio per axis; with pixel centres at integers the principal point
    maps as c' = (c + 0.5) s - 0.5. The distortion parameters of every model act on normalised
    coordinates and stay. Masks are resized by nearest neighbour. Returns (rig, masks), masks a list of
    (H, W) uint8 arrays or None; the copy's cameras carry no mask path.
    """
    from ..geometry import load_mask

    width, height = int(width), int(height)
    if width < 8 or height < 8:
        raise Uw360Error(f"image size must be at least 8 x 8, got {width} x {height}")
    new = copy.deepcopy(rig)
    masks = []
    for cam, orig in zip(new.cameras, rig.cameras):
        sx, sy = width / cam.width, height / cam.height
        p = cam.params.copy()
        p[0] *= sx
        p[1] *= sy
        p[2] = (p[2] + 0.5) * sx - 0.5
        p[3] = (p[3] + 0.5) * sy - 0.5
        cam.params = p
        cam.width, cam.height = width, height
        m = load_mask(orig)
        if m is not None and m.shape != (height, width):
            import cv2

            m = cv2.resize(m, (width, height), interpolation=cv2.INTER_NEAREST)
        masks.append(m)
        cam.mask = None
    return new, masks


def panorama_centre(rig) -> np.ndarray:
    """The panorama centre in the rig frame (metres): ``Rig.panorama_centre``, the stitcher's centre."""
    return rig.panorama_centre()


@dataclasses.dataclass
class CameraFrame:
    """One camera's render: image (H, W, 3) float32 linear RGB; distance (H, W) float32 metres along the
    water ray from its origin on the outer housing surface (0 where invalid); points (H, W, 3) float32 hit
    points in the camera frame; material (H, W) int32 (-1 where invalid); valid and domain (H, W) bool."""

    image: np.ndarray
    distance: np.ndarray
    points: np.ndarray
    material: np.ndarray
    valid: np.ndarray
    domain: np.ndarray
    T_world_cam: np.ndarray


@dataclasses.dataclass
class PanoramaFrame:
    """The ground-truth panorama: image (H, W, 3), distance (H, W) from the centre, points (H, W, 3) in the
    panorama frame, material (H, W), valid (H, W); centre_world (3,), R_world_pano (3, 3)."""

    image: np.ndarray
    distance: np.ndarray
    points: np.ndarray
    material: np.ndarray
    valid: np.ndarray
    centre_world: np.ndarray
    R_world_pano: np.ndarray


def _host(a) -> np.ndarray:
    """A NumPy array of a Warp array that outlives the next frame: from CUDA ``numpy()`` already copies; on
    the CPU it is a view of the reused buffer, so it is copied."""
    h = a.numpy()
    return h.copy() if a.device.is_cpu else h


class SceneRenderer:
    """Renders a rig's cameras and the ground-truth panorama in one scene (see the module docstring).

    masks: per camera an optional (H, W) uint8 array (non-zero = usable); None loads each camera's mask
    file. row_bands: CPU threads per launch (default: the CPU count).
    """

    def __init__(self, scene, rig, settings: SynthSettings | None = None, device: str = "cpu", masks=None,
                 row_bands: int | None = None):
        self.scene = scene
        self.rig = rig
        self.settings = settings or SynthSettings()
        self.device = device
        self.masks = masks
        self.row_bands = row_bands if row_bands is not None else (os.cpu_count() or 1)
        self._built = False

    def build(self) -> "SceneRenderer":
        import warp as wp

        from uwkernels import render as kr

        from ..geometry import kernel_camera, load_mask

        wp.init()
        self.options = self.settings.options()
        s = self.scene
        self.scene_arrays = kr.upload_scene(s.vertices, s.faces, s.face_material, s.spheres, s.sphere_material,
                                            s.material_table(), device=self.device)
        self.kernel_cameras = [kernel_camera(c) for c in self.rig.cameras]
        masks = self.masks if self.masks is not None else [load_mask(c) for c in self.rig.cameras]
        if len(masks) != len(self.rig.cameras):
            raise Uw360Error(f"{len(masks)} masks given for {len(self.rig.cameras)} cameras")
        self.mask_arrays = []
        for cam, m in zip(self.rig.cameras, masks):
            if m is None:
                self.mask_arrays.append(None)
                continue
            m = np.asarray(m)
            if m.shape != (cam.height, cam.width):
                raise Uw360Error(f"mask of camera {cam.name!r} is {m.shape[1]}x{m.shape[0]}, the camera is {cam.width}x{cam.height}")
            self.mask_arrays.append(wp.array((m > 0).astype(np.uint8), dtype=wp.uint8, device=self.device))
        self.buffers = [kr.allocate(c.height, c.width, self.device) for c in self.rig.cameras]
        self._pano_buffers = {}
        self._built = True
        return self

    def _need_build(self):
        if not self._built:
            self.build()

    def camera_poses(self, T_world_rig) -> list[np.ndarray]:
        T = np.asarray(T_world_rig, dtype=np.float64)
        return [T @ c.T_rig_cam for c in self.rig.cameras]

    def launch_cameras(self, T_world_rig, frame: int = 0):
        """Queue the renders of every camera for one rig pose (no copy back; for benchmarks)."""
        from uwkernels import render as kr

        self._need_build()
        for i, (kc, T) in enumerate(zip(self.kernel_cameras, self.camera_poses(T_world_rig))):
            opts = dataclasses.replace(self.options, seed=kr.frame_seed(self.settings.seed, frame, i))
            kr.render_camera(kc, T, self.scene_arrays, opts, mask=self.mask_arrays[i], out=self.buffers[i],
                             device=self.device, row_bands=self.row_bands)

    def render_cameras(self, T_world_rig, frame: int = 0) -> list[CameraFrame]:
        """Render every camera at rig pose T_world_rig (4x4); ``frame`` selects the noise seed."""
        self.launch_cameras(T_world_rig, frame)
        out = []
        for b, T in zip(self.buffers, self.camera_poses(T_world_rig)):
            out.append(CameraFrame(_host(b.image), _host(b.distance), _host(b.point), _host(b.material),
                                   b.valid.numpy().astype(bool), b.domain.numpy().astype(bool), T))
        return out

    def panorama_pose(self, T_world_rig):
        T = np.asarray(T_world_rig, dtype=np.float64)
        c = T[:3, :3] @ panorama_centre(self.rig) + T[:3, 3]
        return c, T[:3, :3].copy()

    def launch_panorama(self, T_world_rig, width: int, height: int):
        from uwkernels import render as kr

        self._need_build()
        key = (int(height), int(width))
        if key not in self._pano_buffers:
            self._pano_buffers[key] = kr.allocate(height, width, self.device, with_domain=False)
        c, R = self.panorama_pose(T_world_rig)
        kr.render_panorama(c, R, width, height, self.scene_arrays, self.options, out=self._pano_buffers[key],
                           device=self.device, row_bands=self.row_bands)
        return self._pano_buffers[key], c, R

    def render_panorama(self, T_world_rig, width: int, height: int) -> PanoramaFrame:
        """The equirectangular ground truth seen from the panorama centre (module docstring)."""
        b, c, R = self.launch_panorama(T_world_rig, width, height)
        return PanoramaFrame(_host(b.image), _host(b.distance), _host(b.point), _host(b.material),
                             b.valid.numpy().astype(bool), c, R)


# ------------------------------------------------------------------------------------------------ output


def to_png8(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) linear RGB in [0, 1] -> (H, W, 3) uint8 BGR for cv2.imwrite (value round(255 I))."""
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)[..., ::-1]


def distance_preview(distance: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR preview: turbo colours of log distance (PREVIEW_NEAR_M red .. PREVIEW_FAR_M
    blue), black where invalid."""
    import cv2

    with np.errstate(divide="ignore", invalid="ignore"):
        x = (np.log(np.maximum(distance, 1e-6)) - math.log(PREVIEW_NEAR_M)) / (math.log(PREVIEW_FAR_M) - math.log(PREVIEW_NEAR_M))
    x = np.clip(1.0 - x, 0.0, 1.0)
    img = cv2.applyColorMap(np.round(x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~valid] = 0
    return img


def _imwrite(path: Path, img: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise FormatError(path, "could not write the image")


def _npy(path: Path, a: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        np.save(path, a)
    except OSError as exc:
        raise FormatError(path, f"cannot write: {exc.strerror or exc}") from None


def _json(path: Path, doc) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise FormatError(path, f"cannot write: {exc.strerror or exc}") from None


def prepare_output(out_dir: Path, overwrite: bool) -> None:
    """Refuse a non-empty output folder unless ``overwrite``; with it, remove the outputs of an earlier
    synth run there (camN/, gt/, rig files, manifest) and leave anything else."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise FormatError(out_dir, "exists and is not a folder")
    if out_dir.exists() and any(out_dir.iterdir()):
        if not overwrite:
            raise FormatError(out_dir, "the output folder is not empty; pass --overwrite to replace a previous render")
        for p in out_dir.iterdir():
            if p.is_dir() and (p.name == "gt" or (p.name.startswith("cam") and p.name[3:].isdigit())):
                shutil.rmtree(p)
            elif p.name in ("manifest.json", "rig.json", "rig_basalt.json"):
                p.unlink()
    out_dir.mkdir(parents=True, exist_ok=True)


def _save_rigs(rig, out_dir: Path) -> dict:
    from .. import formats

    rig_out = copy.deepcopy(rig)
    for i, cam in enumerate(rig_out.cameras):
        cam.mask = str((out_dir / f"cam{i}" / "mask.png").absolute())
    formats.save_native(rig_out, out_dir / "rig.json")
    info = {"native": "rig.json", "basalt": None, "basalt_notes": []}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            formats.save_basalt(rig_out, out_dir / "rig_basalt.json")
            info["basalt"] = "rig_basalt.json"
        except FormatError as exc:
            info["basalt_notes"].append(f"not written: {exc.problem}")
    info["basalt_notes"] += [str(w.message).replace(str(out_dir / "rig_basalt.json") + ": ", "") for w in caught]
    return info


def _board_truth(scene, rig, poses, domains) -> dict:
    """Inner-corner ground truth: world corners and, per frame and camera, T_cam_board, the projected
    pixels (Camera.project, float64) and visibility (projects inside the image and the camera's domain,
    printed face towards the camera)."""
    spec = scene.board
    X = spec.corners_world()
    normal_world = -spec.T_world_board[:3, 2]  # the printed face looks along -z of the board frame
    frames = []
    for fi, T_world_rig in enumerate(poses):
        cams = {}
        for ci, cam in enumerate(rig.cameras):
            T_world_cam = T_world_rig @ cam.T_rig_cam
            T_cam_world = np.linalg.inv(T_world_cam)
            P = X @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
            uv, ok = cam.project(P)
            centre_world = T_world_cam[:3, 3]
            facing = (centre_world - X) @ normal_world > 0
            dom = domains[ci]
            col = np.clip(np.round(np.nan_to_num(uv[:, 0])).astype(int), 0, cam.width - 1)
            row = np.clip(np.round(np.nan_to_num(uv[:, 1])).astype(int), 0, cam.height - 1)
            visible = ok & facing & dom[row, col]
            cams[f"cam{ci}"] = {
                "T_cam_board": (T_cam_world @ spec.T_world_board).tolist(),
                "pixels": [[float(u), float(v)] if vis else None for (u, v), vis in zip(uv, visible)],
                "visible": int(visible.sum()),
            }
        frames.append({"frame": fi, "cameras": cams})
    return {"board": spec.to_dict(), "corners_world": X.tolist(), "frames": frames,
            "pixel_convention": "pixel centres at integers; (u, v) = (column, row)"}


def default_panorama_size(rig) -> tuple[int, int]:
    h = min(MAX_DEFAULT_PANORAMA_HEIGHT, max(c.height for c in rig.cameras))
    h -= h % 2
    return 2 * h, h


def synthesize(scene, rig, poses, out_dir, settings: SynthSettings | None = None, *, device: str = "cpu",
               masks=None, panorama_size: tuple[int, int] | None | str = "auto", write_points: bool = True,
               overwrite: bool = False, progress: bool = True, fps: float = DEFAULT_FPS,
               command: dict | None = None) -> dict:
    """Render ``poses`` (a list of 4x4 T_world_rig) of ``rig`` in ``scene`` and write the output layout.

    Layout under out_dir (frame numbers %06d, camera folders cam0, cam1, ... in rig order):
        manifest.json                    what was rendered, how, and where every file is
        rig.json, rig_basalt.json        the rig (native; Basalt when the rig can be written as Basalt)
        camN/000000.png                  8-bit RGB image of camera N, frame 0
        camN/mask.png                    the camera's valid mask (255 = the pixel-centre ray is valid)
        gt/poses.json                    T_world_rig, T_world_cam, the panorama centre, times per frame
        gt/scene.json                    the scene's objects and ground-truth facts
        gt/camN/000000_distance.npy      float32 (H, W) metres along the water ray, 0 where invalid
        gt/camN/000000_distance.png      preview of the distance map
        gt/camN/000000_points.npy        float32 (H, W, 3) hit points, camera frame (with write_points)
        gt/camN/000000_valid.png         255 where the distance and point are valid
        gt/camN/000000_object.png        16-bit object index + 1 (0 = none); names in gt/scene.json
        gt/panorama/000000.png, _distance.npy, _distance.png, _valid.png, _object.png (and _points.npy)
        gt/corners.json                  board scenes: inner corners, world and per frame and camera
    panorama_size: (width, height), "auto" (``default_panorama_size``) or None for no panorama.
    command: the options the render was asked with, recorded in the manifest.
    Returns the manifest (also written).
    """
    out_dir = Path(out_dir)
    settings = settings or SynthSettings()
    poses = [np.asarray(T, dtype=np.float64) for T in poses]
    if not poses:
        raise Uw360Error("no poses to render")
    for i, T in enumerate(poses):
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise Uw360Error(f"pose {i} is not a finite 4x4 matrix")
    if panorama_size == "auto":
        panorama_size = default_panorama_size(rig)
    prepare_output(out_dir, overwrite)
    t_start = time.perf_counter()
    renderer = SceneRenderer(scene, rig, settings, device=device, masks=masks).build()
    n_cams = len(rig.cameras)
    steps = len(poses) * (n_cams + (1 if panorama_size else 0))
    bar = Progress(steps, f"synth {scene.name}", enabled=progress)
    names = scene.object_names()
    frames_doc = []
    domains = None
    render_s = 0.0
    c_rig = panorama_centre(rig)
    for fi, T_world_rig in enumerate(poses):
        t0 = time.perf_counter()
        views = renderer.render_cameras(T_world_rig, fi)
        render_s += time.perf_counter() - t0
        if domains is None:
            domains = [v.domain for v in views]
            for ci, v in enumerate(views):
                _imwrite(out_dir / f"cam{ci}" / "mask.png", v.domain.astype(np.uint8) * 255)
        for ci, v in enumerate(views):
            stem = f"{fi:06d}"
            _imwrite(out_dir / f"cam{ci}" / f"{stem}.png", to_png8(v.image))
            g = out_dir / "gt" / f"cam{ci}"
            _npy(g / f"{stem}_distance.npy", v.distance.astype(np.float32))
            _imwrite(g / f"{stem}_distance.png", distance_preview(v.distance, v.valid))
            _imwrite(g / f"{stem}_valid.png", v.valid.astype(np.uint8) * 255)
            _imwrite(g / f"{stem}_object.png", (v.material + 1).astype(np.uint16))
            if write_points:
                _npy(g / f"{stem}_points.npy", v.points.astype(np.float32))
            bar.step(f"frame {fi} cam{ci}")
        entry = {"frame": fi, "time_s": fi / fps, "T_world_rig": T_world_rig.tolist(),
                 "T_world_cam": {f"cam{ci}": v.T_world_cam.tolist() for ci, v in enumerate(views)}}
        if panorama_size:
            t0 = time.perf_counter()
            pano = renderer.render_panorama(T_world_rig, *panorama_size)
            render_s += time.perf_counter() - t0
            g = out_dir / "gt" / "panorama"
            stem = f"{fi:06d}"
            _imwrite(g / f"{stem}.png", to_png8(pano.image))
            _npy(g / f"{stem}_distance.npy", pano.distance.astype(np.float32))
            _imwrite(g / f"{stem}_distance.png", distance_preview(pano.distance, pano.valid))
            _imwrite(g / f"{stem}_valid.png", pano.valid.astype(np.uint8) * 255)
            _imwrite(g / f"{stem}_object.png", (pano.material + 1).astype(np.uint16))
            if write_points:
                _npy(g / f"{stem}_points.npy", pano.points.astype(np.float32))
            entry["panorama_centre_world"] = pano.centre_world.tolist()
            entry["R_world_panorama"] = pano.R_world_pano.tolist()
            bar.step(f"frame {fi} panorama")
        frames_doc.append(entry)

    _json(out_dir / "gt" / "poses.json", {
        "frames": frames_doc, "fps": fps, "panorama_centre_rig": c_rig.tolist(),
        "convention": "T_a_b maps frame-b coordinates into frame a (metres); T_world_cam = T_world_rig @ T_rig_cam",
    })
    _json(out_dir / "gt" / "scene.json", {
        "scene": scene.name, "facts": scene.facts, "objects": scene.objects,
        "object_png": "object index + 1 (0 = no hit); the object of index k is objects[k] by material id",
        "material_to_object": {str(k): v for k, v in names.items()},
    })
    gt = {
        "poses": "gt/poses.json", "scene": "gt/scene.json",
        "distance": "gt/cam{N}/{frame:06d}_distance.npy", "distance_preview": "gt/cam{N}/{frame:06d}_distance.png",
        "valid": "gt/cam{N}/{frame:06d}_valid.png", "object": "gt/cam{N}/{frame:06d}_object.png",
        "points": "gt/cam{N}/{frame:06d}_points.npy" if write_points else None,
    }
    if scene.board is not None:
        _json(out_dir / "gt" / "corners.json", _board_truth(scene, rig, poses, domains))
        gt["corners"] = "gt/corners.json"
    if panorama_size:
        gt["panorama"] = {
            "image": "gt/panorama/{frame:06d}.png", "distance": "gt/panorama/{frame:06d}_distance.npy",
            "valid": "gt/panorama/{frame:06d}_valid.png", "object": "gt/panorama/{frame:06d}_object.png",
            "points": "gt/panorama/{frame:06d}_points.npy" if write_points else None,
            "size": list(panorama_size),
        }
    rig_info = _save_rigs(rig, out_dir)
    import warp as wp

    manifest = {
        "uw360_synth": FORMAT_VERSION,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "options": command,
        "scene": {"name": scene.name, "facts": scene.facts},
        "rig": {"name": rig.name, "source": rig.source, **rig_info},
        "cameras": [{"folder": f"cam{i}", "name": c.name, "model": c.model, "width": c.width, "height": c.height,
                     "housing": None if c.housing is None else c.housing.shape,
                     "images": f"cam{i}/{{frame:06d}}.png", "mask": f"cam{i}/mask.png"}
                    for i, c in enumerate(rig.cameras)],
        "frames": len(poses), "fps": fps,
        "settings": settings.to_dict(),
        "ground_truth": gt,
        "conventions": {
            "units": "metres, radians; colours linear RGB written as round(255 I)",
            "world": "scene frame, y down (gravity), x and z horizontal",
            "camera": "x right, y down, z forward; pixel centres at integers",
            "distance": "along the water ray of the pixel centre, from its origin on the outer housing surface "
                        "(the camera centre without a housing) to the first hit; 0 where invalid",
            "image": "mean of supersample^2 regular sub-pixel samples; samples outside the camera domain are black",
            "panorama": "centre = Rig.panorama_centre() (the mean of the two reference cameras' centres); axes of the rig; longitude phi = atan2(x, z) in "
                        "[-pi, pi) across the width, phi = 2 pi (u + 0.5) / W - pi; latitude theta = asin(-y) in "
                        "[-pi/2, pi/2] down the height (row 0 up, -y), theta = pi/2 - pi (v + 0.5) / H; "
                        "direction (cos theta sin phi, -sin theta, cos theta cos phi) (uwkernels.equirect); in water, "
                        "no housing, no vignetting or noise",
        },
        "device": device, "warp": wp.__version__,
        "timing": {"render_s": round(render_s, 3), "total_s": round(time.perf_counter() - t_start, 3)},
    }
    _json(out_dir / "manifest.json", manifest)
    return manifest
