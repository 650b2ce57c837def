"""The stitcher: a stage object (configuration -> build the plan -> per-frame kernel launches)."""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path

import numpy as np
import warp as wp

from ..errors import CalibrationError, Uw360Error
from ..geometry import kernel_camera, load_mask
from .options import KERNEL_FIELDS
from uwkernels import aggregate, bands, coststore, depth, sample, stitch, sweep
from uwkernels.camera import device_params


@dataclasses.dataclass
class StitchConfig:
    """Stitching settings; defaults are the published ones (REFERENCE.md section 4)."""

    references: tuple = (0, 1)         # the two top cameras of the uwa360 rig, facing opposite ways
    candidates: int = 32               # distance candidates, uniform in inverse distance
    min_dist: float = 0.55             # metres
    max_dist: float = 100.0            # metres
    matching_size: int = 1024          # reference grid is matching_size x matching_size
    pano_width: int = 2048
    pano_height: int = 1024
    sigma_i: float = aggregate.SIGMA_I
    sigma_s: float = aggregate.SIGMA_S
    pyramid_min_size: int = 4
    # Storage of the cost volume and its pyramid (uwkernels.coststore): "fixed16" (uint16, 1/256 of a colour
    # level), "half" (float16), "single" (float32), "sqrt8" (the matching volume in an 8-bit square-root
    # code, the coarse levels in fixed16), "fixed16x4" (fixed16's costs, four candidates to a 64-bit
    # word: one load or store for four; candidates a multiple of 4) or "sqrt8x4" (sqrt8's, four to a 32-bit
    # word, the coarse levels in fixed16x4); the 16-bit ones halve the bytes of the matching and aggregation
    # passes, sqrt8 halves the matching volume's again. fixed16 and sqrt8 keep every stitching metric within
    # about 1 % of float32, float16 moves some by up to 1.8 % (profiling/PERFORMANCE.md).
    # None (default): where the candidates are a multiple of 4, fixed16x4 on the CPU and sqrt8x4 on CUDA, else
    # fixed16 (coststore.default_precision), set by ``for_device``.
    cost_precision: str | None = None
    # The three fields below change only how the matching runs, not what it computes beyond rounding; each
    # None (default) takes the device's choice, DEVICE_KERNEL_DEFAULTS (``for_device``).
    # Storage of the prepared camera images that matching and blending sample (uwkernels.sample): "single"
    # (float32 RGB, 12 bytes a texel) or "half" (float16 RGB and a pad, 8 bytes in one load; a step of 1/8
    # of a colour level at 128-255). Not a plan field.
    image_precision: str | None = None
    # How the per-frame kernels sample the camera images (uwkernels.sample; the guides' reference colours, the
    # matching and the blend): "kernel" (bilinear in the kernel, float32 weights) or "texture" (the texture
    # units' filter on CUDA, weights in steps of 1/256 px, the textures prepared directly with no image array;
    # needs image_precision "half" and at most four cameras). Not a plan field.
    sampler: str | None = None
    # Thread layout of the matching kernel (uwkernels.sweep.MATCHING_ORDERS): "candidates" (one thread per
    # candidate and cell) or "cells" (one thread per cell for all candidates); the same costs. Not a plan field.
    matching_order: str | None = None
    max_depth_ratio: float = 1.25      # quads whose corner distances differ more are disocclusions
    max_quad_span_px: float = 32.0
    inpaint_steps: int = 64            # how far (panorama pixels) the parallax inpainting searches
    # A hole whose march found distances on both sides, the farther less than this many times the nearer,
    # takes their inverse distances interpolated by the steps marched; otherwise (an occlusion: background
    # into the hole) the farther. 1: the farther everywhere. 2 lowers the inverse-distance error of the
    # inpainted pixels on every rendered case (profiling/results/2026-12-19-cpu/inpaint-fill-*.md).
    inpaint_blend_ratio: float = 2.0
    motion_px: float = 4.0             # blend weight 1 / (1 + motion / motion_px)^2
    feather_deg: float = 10.0          # blend feather at the edge of each lens's field of view
    blend_nodes: int = 16              # per-pixel projection table for the colours (0: exact solve per frame)
    # The matching's pixels (uwkernels.sweep): 0, the sweep grid (each candidate's exact pixel, rounded to
    # 1/32 px); K (sweep.MIN_TABLE_NODES <= K < candidates), a sweep table of K nodes per cell between which
    # the candidates' pixels are interpolated, and the grid's visibility bits: (K + candidates / 32) /
    # candidates of the grid's bytes for each frame's matching. None (default): the device's choice,
    # DEVICE_SWEEP_NODES, where the candidates are at least twice as many, the grid otherwise (``for_device``).
    sweep_nodes: int | None = None
    gains: tuple | None = None         # per-camera RGB gains (divided out), or None
    vignetting: tuple | None = None    # per-camera (v1, v2, v3) radial vignetting, or None

    def for_device(self, device, ncam: int) -> "StitchConfig":
        """This configuration with every kernel field left None (image_precision, sampler, matching_order)
        set to the choice of ``device`` ("cpu", "cuda:0", a Warp device): DEVICE_KERNEL_DEFAULTS of its
        kind, except that the texture sampler is taken only where it applies (float16 images, at most
        four cameras), the kernel sampler otherwise; and cost_precision left None to the device's default storage
        of its candidates (``coststore.default_precision``). Fields already set are kept as they are."""
        table = DEVICE_KERNEL_DEFAULTS["cuda" if wp.get_device(device).is_cuda else "cpu"]
        fields = {}
        if self.cost_precision is None:
            fields["cost_precision"] = coststore.default_precision(self.candidates, wp.get_device(device).is_cuda)
        image_precision = self.image_precision or table["image_precision"]
        if self.image_precision is None:
            fields["image_precision"] = image_precision
        if self.sampler is None:
            texture = image_precision == "half" and ncam <= sample.MAX_TEXTURE_CAMERAS
            fields["sampler"] = table["sampler"] if texture else "kernel"
        if self.matching_order is None:
            fields["matching_order"] = table["matching_order"]
        if self.sweep_nodes is None:
            nodes = DEVICE_SWEEP_NODES["cuda" if wp.get_device(device).is_cuda else "cpu"]
            fields["sweep_nodes"] = nodes if nodes and self.candidates >= 2 * nodes else 0
        return dataclasses.replace(self, **fields) if fields else self

    def validate(self, ncam: int):
        problems = []
        if len(self.references) < 1 or any(not 0 <= r < ncam for r in self.references):
            problems.append(f"references {self.references} must index the rig's {ncam} cameras")
        if len(set(self.references)) != len(self.references):
            problems.append("references must be distinct cameras")
        if self.candidates < 3:
            problems.append(f"candidates must be >= 3, got {self.candidates}")
        if not 0 < self.min_dist < self.max_dist:
            problems.append(f"need 0 < min_dist < max_dist, got {self.min_dist}, {self.max_dist}")
        if self.matching_size < 8:
            problems.append(f"matching_size must be >= 8, got {self.matching_size}")
        if not self.inpaint_blend_ratio >= 1.0:  # NaN fails too
            problems.append(f"inpaint_blend_ratio must be >= 1 (1: the farther side everywhere), "
                            f"got {self.inpaint_blend_ratio}")
        if self.gains is not None:
            gains = np.asarray(self.gains, dtype=np.float64)
            if gains.shape != (ncam, 3) or not (np.isfinite(gains) & (gains > 0)).all():
                shown = np.array2string(gains, precision=3, threshold=12, separator=", ").replace("\n", "")
                problems.append(f"gains must be positive finite RGB gains, one row per camera ({ncam}, 3), got "
                                f"{shown} of shape {gains.shape}")
        if self.blend_nodes != 0 and self.blend_nodes < 4:
            problems.append(f"blend_nodes must be 0 (exact per-frame solve) or >= 4, got {self.blend_nodes}")
        if self.sweep_nodes and not sweep.MIN_TABLE_NODES <= self.sweep_nodes < self.candidates:
            problems.append(f"sweep_nodes must be 0 (the sweep grid, a pixel per candidate) or a table of "
                            f"{sweep.MIN_TABLE_NODES} to {self.candidates - 1} nodes (fewer than the candidates), "
                            f"got {self.sweep_nodes}")

        def one_of(name: str, options) -> bool:
            value = getattr(self, name)
            if value in options or (value is None and name in KERNEL_FIELDS + ("cost_precision",)):  # None: the default
                return True
            problems.append(f"{name} must be one of {', '.join(map(repr, options))}, got {value!r}")
            return False

        if one_of("cost_precision", coststore.PRECISIONS) and self.cost_precision and self.candidates >= 3:
            try:  # the storage's own rule (a packed one holds whole words of candidates)
                coststore.elements(self.candidates, coststore.dtype_of(self.cost_precision))
            except ValueError as exc:
                problems.append(f"cost_precision {self.cost_precision!r} with candidates {self.candidates}: {exc}")
        one_of("image_precision", sample.IMAGE_PRECISIONS)
        if one_of("sampler", sample.SAMPLERS) and self.sampler == "texture":
            if self.image_precision != "half":
                problems.append("the texture sampler filters float16 images: it needs image_precision 'half', "
                                f"got {self.image_precision!r}")
            if ncam > sample.MAX_TEXTURE_CAMERAS:
                problems.append(f"the texture sampler takes at most {sample.MAX_TEXTURE_CAMERAS} cameras, "
                                f"the rig has {ncam}")
        one_of("matching_order", sweep.MATCHING_ORDERS)
        if self.pano_width < 8 or self.pano_height < 4:
            problems.append(f"panorama size {self.pano_width}x{self.pano_height} is too small")
        if ncam < 2:
            problems.append("stitching needs at least two cameras")
        if problems:
            raise Uw360Error("stitch configuration: " + "; ".join(problems))


# StitchConfig's kernel fields that None leaves to the device, by the kind of device: the CPU keeps float32
# images and bilinear sampling in the kernel (the texture path is Warp's software filter there);
# on CUDA the choices come from profiling/PERFORMANCE.md.
DEVICE_KERNEL_DEFAULTS = {
    "cpu": dict(image_precision="single", sampler="kernel", matching_order="candidates"),
    # H200, published setting (results/2026-12-20-h200): matching 0.65 -> 0.22 ms, frame 2.54 -> 2.23 ms,
    # inverse-distance MAE within 0.15 % of the float32 kernel sampler.
    "cuda": dict(image_precision="half", sampler="texture", matching_order="cells"),
}

# StitchConfig.sweep_nodes left None, by the kind of device (0: the sweep grid). Both keep the grid: the
# table's interpolation costs more than the bytes it saves, on the CPU and on an H200 (matching 0.137 ->
# 0.299 ms, frame 1.117 -> 1.278 ms at the published setting with 8 nodes, where the underwater
# inverse-distance error grew by 7.8 %; profiling/results/2026-12-24-h200-sweep-table).
DEVICE_SWEEP_NODES = {"cpu": 0, "cuda": 0}

# 1: where the blend reads the blend table, the inpainting and the blend are one pass (``stitch.inpaint_and_blend``,
# in the blend stage: one launch and one read of the panorama's distances fewer); 0: the inpainting's kernel in
# the rasterisation stage, then the blend's. The same panorama (to the bit on the CPU). On an H200 (published
# frame, graph replay, two runs each; profiling/results/2026-12-24-h200-consume): 1.1066 and 1.1095 ms against
# 1.1261 and 1.1260 with the two passes.
INPAINT_WITH_BLEND = 1

# 1: the blend writes every pixel's 3-D point each frame (``StitchOutput.points``); 0: the frame makes none, and
# ``Stitcher.points_device`` makes the last frame's from its distances when asked (``stitch.panorama_points``,
# outside the frame's graph: the same points, to the bit): most frames of a live run are shown or saved
# without their point cloud, whose 24 MB at the published setting the blend would write and the trigonometry
# of whose directions it would evaluate every frame. On an H200 (published frame, two runs each; same results):
# 1.1261 and 1.1260 ms against 1.1395 and 1.1382 with the points in the frame.
POINTS_IN_FRAME = 0

# The configuration fields the plan depends on (the others only change the per-frame kernels).
_PLAN_FIELDS = ("references", "candidates", "min_dist", "max_dist", "matching_size", "pano_width", "pano_height",
                "motion_px", "feather_deg", "blend_nodes", "inpaint_steps", "sweep_nodes")


@dataclasses.dataclass
class StitchOutput:
    """Per-frame results on the device (views into the stitcher's buffers: copy before the next call).

    rgb (H, W, 3) uint8 equirectangular panorama; distance (H, W) float32 metres from the panorama centre
    (0 = unknown); points (H, W) vec3 rig-frame points where the frame's blend wrote them (``POINTS_IN_FRAME``),
    else None (``Stitcher.points_device`` makes them); reference_distance[r] (M, M) float32 distance along each
    reference grid cell's water ray (0 = unknown); measured (H, W) float32 the distances the references
    measured, before the inpainting filled the holes, where positive (zero or negative where none: ``distance``
    there is inpainted or unknown; the inpainting's march map, ``stitch.march_map``)."""

    rgb: wp.array
    distance: wp.array
    points: wp.array
    reference_distance: list
    measured: wp.array


def _mat33(R):
    return wp.mat33(*np.asarray(R, dtype=np.float32).reshape(9))


def _vec3(t):
    return wp.vec3(*np.asarray(t, dtype=np.float32).reshape(3))


class Stitcher:
    """Build once per rig (``build``), then call once per frame with (ncam, H, W, 3) uint8 BGR frames."""

    def __init__(self, rig, config: StitchConfig | None = None, device: str = "cpu", row_bands: int | None = None):
        """row_bands: CPU threads for the per-frame kernels that run in row bands (default: the CPU count;
        ignored on CUDA)."""
        self.rig = rig
        self.config = (config or StitchConfig()).for_device(device, len(rig.cameras))
        self.device = device
        self.row_bands = bands.default_bands(device) if row_bands is None else max(1, int(row_bands))
        self.config.validate(len(rig.cameras))
        sizes = {(c.width, c.height) for c in rig.cameras}
        if len(sizes) != 1:
            raise CalibrationError(f"stitching needs cameras of one image size, the rig has {sorted(sizes)}")
        self.width, self.height = sizes.pop()
        self.built = False

    # ------------------------------------------------------------------------------------------- plan
    def build(self, cache_dir=None) -> "Stitcher":
        """Compute the plan on the device (allocates everything the frames need). With ``cache_dir``, a
        plan computed before for the same rig, masks and configuration is read from there instead (the
        plan's housing solves take minutes on a CPU), and a new one is written there."""
        cfg = self.config
        dev = self.device
        rig = self.rig
        ncam = len(rig.cameras)
        self.kcams = [kernel_camera(c) for c in rig.cameras]
        self.params = [device_params(k, "float32") for k in self.kcams]
        masks = np.ones((ncam, self.height, self.width), dtype=np.uint8)
        for i, cam in enumerate(rig.cameras):
            m = load_mask(cam)
            if m is not None:
                masks[i] = m
        if not masks.reshape(ncam, -1).any(axis=1).all():
            empty = [rig.cameras[i].name for i in range(ncam) if not masks[i].any()]
            raise CalibrationError(f"the mask of camera(s) {', '.join(empty)} excludes every pixel")
        self.masks = wp.array(masks, dtype=wp.uint8, device=dev)
        T = [c.T_rig_cam for c in rig.cameras]
        self.inv_near = 1.0 / cfg.min_dist
        self.inv_far = 1.0 / cfg.max_dist
        self.centre = rig.panorama_centre(cfg.references)
        self.pack_scale = sweep.pack_scale(self.width, self.height)
        baselines = np.array([T[r][:3, 3] - self.centre for r in cfg.references])
        axes = np.array([T[r][:3, 2] for r in cfg.references])
        self.baselines = wp.array(baselines.astype(np.float32), dtype=wp.vec3, device=dev)
        self.axes = wp.array(axes.astype(np.float32), dtype=wp.vec3, device=dev)
        self.tile = stitch.occupancy_tile(cfg.pano_width)
        self.skip_cap = stitch.skip_cap(cfg.inpaint_steps, self.tile)
        path = None
        if cache_dir is not None:
            path = Path(cache_dir) / f"plan-{self._plan_key(masks)}.npz"
        if path is None or not self._load_plan(path):
            self._compute_plan(T)
            if path is not None:
                self._save_plan(path)
        M = cfg.matching_size
        n = cfg.candidates
        H, W = cfg.pano_height, cfg.pano_width
        cost_dtype = coststore.dtype_of(cfg.cost_precision)
        # The references' per-frame arrays, stacked for the pyramid and the selection, which run for all of
        # them in one launch per level (aggregate.Pyramid): each reference's entries are views of its part.
        R = len(self.refs)
        self.guides = wp.empty((R, M, M), dtype=wp.vec3, device=dev)
        self.costs = coststore.empty(R * n, M, M, cost_dtype, dev)
        self.distances = wp.empty((R, M, M), dtype=wp.float32, device=dev)
        self.selected = wp.empty((R, M, M), dtype=wp.int32, device=dev)
        self.valid = wp.empty((R, M, M), dtype=wp.uint8, device=dev)
        # the plan's grids too, so that the guides' colours and the matching run once for all references
        self.grid_uv = wp.empty((R, M, M), dtype=wp.vec2, device=dev)
        # the sweep grids (a pixel per candidate) or tables (sweep_nodes nodes per cell)
        sweep_planes = cfg.sweep_nodes or n
        self.sweep_uv = wp.empty((R * sweep_planes, M, M), dtype=wp.uint32, device=dev)
        words = sweep.visibility_words(n)  # and the grid's visibility, which a table reads
        self.sweep_seen = wp.empty((R * words, M, M), dtype=wp.uint32, device=dev)
        self.reference_cams = wp.array(np.asarray(cfg.references, dtype=np.int32), dtype=wp.int32, device=dev)
        # and their water rays and poses, so that their cells are drawn into the panorama in one launch
        self.origins = wp.empty((R, M, M), dtype=wp.vec3, device=dev)
        self.directions = wp.empty((R, M, M), dtype=wp.vec3, device=dev)
        poses = np.stack([T[r] for r in cfg.references]).astype(np.float32)
        self.R_rig_ref = wp.array(poses[:, :3, :3], dtype=wp.mat33, device=dev)
        self.t_rig_ref = wp.array(poses[:, :3, 3], dtype=wp.vec3, device=dev)
        for i, (r, ref) in enumerate(zip(cfg.references, self.refs)):
            ref["index"] = r
            ref["T_rig_ref"] = T[r]
            ref["guide"] = self.guides[i]
            ref["cost"] = coststore.candidate_view(self.costs, i * n, n)
            ref["distance"] = self.distances[i]
            for key, stacked in (("selected", self.selected[i]), ("valid", self.valid[i]),
                                 ("grid_uv", self.grid_uv[i]),
                                 ("sweep_uv", self.sweep_uv[i * sweep_planes:(i + 1) * sweep_planes]),
                                 ("sweep_seen", self.sweep_seen[i * words:(i + 1) * words]),
                                 ("origin", self.origins[i]), ("direction", self.directions[i])):
                wp.copy(stacked, ref[key])
                ref[key] = stacked
        self.pyramid = aggregate.Pyramid(n, M, M, dev, cfg.sigma_i, cfg.sigma_s, cfg.pyramid_min_size,
                                         coststore.dtype_of(coststore.level_precision(cfg.cost_precision)),
                                         self.row_bands, references=R)
        # Each frame's march map for the inpainting: the panorama tiles that hold a distance, how far along
        # its row the nearest such tile lies, and per pixel its distance or its empty reach (stitch.march_map).
        tiles = ((H + self.tile - 1) // self.tile, W // self.tile)
        self.occupied = wp.empty(tiles, dtype=wp.uint8, device=dev)
        self.empty_run = wp.empty(tiles, dtype=wp.uint8, device=dev)
        self.march = wp.empty((H, W), dtype=wp.float32, device=dev)
        self.depth_buffer = wp.empty((H, W), dtype=wp.float32, device=dev)
        # Cleared once here; each frame's march map consumes both and leaves them cleared for the next.
        stitch.clear_depth(self.depth_buffer, self.occupied)
        self._drawn = False  # a frame stopped between its rasterisation and its march map left them drawn on
        self.vertices = wp.empty((R, M, M), dtype=wp.vec3, device=dev)  # the references' cells in the panorama
        self.depth_bits = self.depth_buffer.view(wp.int32)  # the rasteriser's depth test (stitch.depth_min)
        # the rasteriser's lists of drawn quads, used where it runs in three passes (stitch.LARGE_QUAD_PX)
        self.quad_lists = wp.empty((2, R * M * M if stitch.LARGE_QUAD_PX > 0 else 1), dtype=wp.int32, device=dev)
        self.quad_counts = wp.zeros(2, dtype=wp.int32, device=dev)
        self.pano_distance = wp.empty((H, W), dtype=wp.float32, device=dev)
        # The colour accumulator of the exact blend (blend_nodes 0); the table's blend finishes each pixel in
        # its one pass.
        self.acc = wp.empty((H, W), dtype=wp.vec4, device=dev) if self.blend_table is None else None
        self.rgb = wp.empty((H, W, 3), dtype=wp.uint8, device=dev)
        self.points = wp.empty((H, W), dtype=wp.vec3, device=dev)
        image_dtype = sample.IMAGE_PRECISIONS[cfg.image_precision]
        # What the per-frame kernels sample (the guides' reference colours, the matching, the blend): the
        # prepared images, or textures prepared every frame. On CUDA the preparation writes the textures
        # through their surfaces and no image array is kept (``images`` is None); on the CPU
        # (``self.surfaces`` empty) the images are prepared and copied in.
        self.textures = []
        self.surfaces = None
        self.images = None
        if cfg.sampler == "texture":
            self.sampled, self.textures = sample.camera_textures(ncam, self.width, self.height, dev)
            self.surfaces = sample.texture_surfaces(self.textures)
        if self.surfaces is None or self.surfaces.shape[0] == 0:
            self.images = wp.empty((ncam, self.height, self.width), dtype=image_dtype, device=dev)
        if cfg.sampler != "texture":
            self.sampled = self.images
        # The frames of a captured graph are read from this fixed buffer (see ``run_graph``).
        self.frame_buffer = wp.zeros((ncam, self.height, self.width, 3), dtype=wp.uint8, device=dev)
        self._graph = None
        self._points_in_frame = False  # whether the last frame's blend wrote its points (POINTS_IN_FRAME)
        self._measured_mask = None  # allocated by the first measured_mask()
        gains = np.ones((ncam, 3)) if self.config.gains is None else np.asarray(self.config.gains, np.float32)
        self.inv_gains = wp.array(sample.inverse_gains(gains), dtype=wp.vec3, device=dev)
        vig = np.zeros((ncam, 5), dtype=np.float32)
        vig[:, 3] = (self.width - 1) / 2.0
        vig[:, 4] = (self.height - 1) / 2.0
        if self.config.vignetting is not None:
            vig[:, :3] = np.asarray(self.config.vignetting, dtype=np.float32)
        self.vignetting = wp.array(vig, dtype=wp.float32, device=dev)
        self.built = True
        return self

    def _compute_plan(self, T) -> None:
        """Reference grids, camera selection, sweep grids, blend weights and tables (device kernels)."""
        cfg = self.config
        dev = self.device
        rig = self.rig
        ncam = len(rig.cameras)
        M = cfg.matching_size
        n = cfg.candidates
        self.refs = []
        for r in cfg.references:
            ref = dict(index=r)
            kc = self.kcams[r]
            k, h = self.params[r]
            ref["grid_uv"] = wp.empty((M, M), dtype=wp.vec2, device=dev)
            ref["origin"] = wp.empty((M, M), dtype=wp.vec3, device=dev)
            ref["direction"] = wp.empty((M, M), dtype=wp.vec3, device=dev)
            ref["valid"] = wp.empty((M, M), dtype=wp.uint8, device=dev)
            half_fov = sweep.half_fov_radians(rig.cameras[r].fov_deg)
            wp.launch(sweep.PLAN_KERNELS[(kc.lens, kc.housing)]["reference_grid"], dim=(M, M), device=dev,
                      inputs=[k, h, float(kc.cos_half_fov), half_fov, cfg.max_dist, r, self.masks],
                      outputs=[ref["grid_uv"], ref["origin"], ref["direction"], ref["valid"]])
            score = wp.full((M, M), -1.0, dtype=wp.float32, device=dev)
            selected = wp.full((M, M), -1, dtype=wp.int32, device=dev)
            others = [(c, np.linalg.inv(T[c]) @ T[r], *self.params[c], self.kcams[c]) for c in range(ncam) if c != r]
            for c, T_c_ref, kk, hh, kcc in others:
                wp.launch(sweep.PLAN_KERNELS[(kcc.lens, kcc.housing)]["selection_score"], dim=(M, M), device=dev,
                          inputs=[kk, hh, float(kcc.cos_half_fov), c, _mat33(T_c_ref[:3, :3]), _vec3(T_c_ref[:3, 3]),
                                  self.inv_near, self.inv_far, n, max(2, (n + 1) // 2), self.masks, ref["origin"],
                                  ref["direction"], ref["valid"]],
                          outputs=[score, selected])
            ref["selected"] = selected
            sel = selected.numpy()
            if not (sel >= 0).any():
                raise CalibrationError(
                    f"no other camera sees the view of reference camera {rig.cameras[r].name!r} between "
                    f"{cfg.min_dist} m and {cfg.max_dist} m: the cameras do not overlap, so no distance can be "
                    "estimated (check the rig's poses, masks and fields of view)")
            ref["sweep_uv"] = wp.full((n, M, M), sweep.PACKED_INVALID, dtype=wp.uint32, device=dev)
            self.sweep_grid_into(ref, ref["sweep_uv"])
            ref["sweep_seen"] = wp.empty((sweep.visibility_words(n), M, M), dtype=wp.uint32, device=dev)
            wp.launch(sweep.visibility_bits, dim=ref["sweep_seen"].shape, device=dev, inputs=[ref["sweep_uv"]],
                      outputs=[ref["sweep_seen"]])
            if cfg.sweep_nodes:  # the table's nodes replace the grid, its visibility bits stay the grid's
                ref["sweep_uv"] = wp.full((cfg.sweep_nodes, M, M), sweep.PACKED_INVALID, dtype=wp.uint32,
                                          device=dev)
                self.sweep_grid_into(ref, ref["sweep_uv"], masked=False)
            self.refs.append(ref)
        H, W = cfg.pano_height, cfg.pano_width
        self.weights = wp.zeros((ncam, H, W), dtype=wp.float32, device=dev)
        for c in range(ncam):
            T_c_rig = np.linalg.inv(T[c])
            kk, hh = self.params[c]
            kcc = self.kcams[c]
            wp.launch(stitch.BLEND_KERNELS[(kcc.lens, kcc.housing)]["blend_weights"], dim=(H, W), device=dev,
                      inputs=[kk, hh, float(kcc.cos_half_fov), c, _mat33(T_c_rig[:3, :3]), _vec3(T_c_rig[:3, 3]),
                              _vec3(self.centre), cfg.min_dist, cfg.max_dist, cfg.motion_px, math.radians(cfg.feather_deg),
                              self.masks], outputs=[self.weights])
        # The inpainting's march, per panorama pixel: its path as cubics in the step (or the exact path
        # where they stray) and each side's largest step, with which a frame's march skips the steps that
        # stay in tiles its march map shows empty.
        self.inpaint_coeffs = wp.zeros((4, H, W), dtype=wp.vec3, device=dev)  # zeros where no path: files repeat
        self.inpaint_speed = wp.empty((H, W), dtype=wp.vec2, device=dev)
        self.inpaint_mode = wp.empty((H, W), dtype=wp.uint8, device=dev)
        bands.launch_rows(stitch.inpaint_path_plan, (H, W), [self.baselines, self.axes, cfg.inpaint_steps],
                          [self.inpaint_coeffs, self.inpaint_speed, self.inpaint_mode], dev, self.row_bands)
        self.blend_table = None
        if cfg.blend_nodes:
            self.blend_table = wp.full((ncam, cfg.blend_nodes, H, W), wp.vec2(-1.0e9, -1.0e9), dtype=wp.vec2, device=dev)
            self.blend_table_into(self.blend_table)

    def sweep_grid_into(self, ref: dict, out: wp.array, masked: bool = True) -> None:
        """The sweep grid of a reference (``ref``: its entry of ``refs``, or one being planned, with its index,
        origin, direction and selection) at out.shape[0] candidates uniform in inverse distance between the
        configuration's distances: each cell's packed pixel in its selected camera, written into ``out`` (K, M, M),
        which holds PACKED_INVALID where no camera gives one; masked False keeps the pixels outside the camera's
        image and mask that the packing holds (a table's nodes). The plan's grid is K = candidates, its table
        K = sweep_nodes (unmasked); other K sample the same curves (``profiling.sweep_table``)."""
        r = ref["index"]
        T_ref = self.rig.cameras[r].T_rig_cam
        for c, cam in enumerate(self.rig.cameras):
            if c == r:
                continue
            T_c_ref = np.linalg.inv(cam.T_rig_cam) @ T_ref
            kk, hh = self.params[c]
            kcc = self.kcams[c]
            wp.launch(sweep.PLAN_KERNELS[(kcc.lens, kcc.housing)]["sweep_grid"], dim=out.shape, device=self.device,
                      inputs=[kk, hh, float(kcc.cos_half_fov), c, _mat33(T_c_ref[:3, :3]), _vec3(T_c_ref[:3, 3]),
                              self.inv_near, self.inv_far, self.pack_scale, self.masks, 1 if masked else 0,
                              ref["origin"], ref["direction"], ref["selected"]],
                      outputs=[out])

    def blend_table_into(self, out: wp.array) -> None:
        """The blend table at out.shape[1] nodes uniform in inverse distance: each camera's pixel of each
        panorama pixel it weighs, written into ``out`` (ncam, K, H, W), which holds (-1e9, -1e9) where the camera
        does not see it. The plan's table is K = blend_nodes; more nodes give the projection between them
        (tests)."""
        for c, cam in enumerate(self.rig.cameras):
            T_c_rig = np.linalg.inv(cam.T_rig_cam)
            kk, hh = self.params[c]
            kcc = self.kcams[c]
            wp.launch(stitch.BLEND_KERNELS[(kcc.lens, kcc.housing)]["blend_table"], dim=out.shape[1:],
                      device=self.device, inputs=[kk, hh, float(kcc.cos_half_fov), c, _mat33(T_c_rig[:3, :3]),
                                                  _vec3(T_c_rig[:3, 3]), _vec3(self.centre), self.inv_near,
                                                  self.inv_far, self.weights], outputs=[out])

    _PLAN_REF = {"grid_uv": wp.vec2, "origin": wp.vec3, "direction": wp.vec3, "valid": wp.uint8, "selected": wp.int32,
                 "sweep_uv": wp.uint32, "sweep_seen": wp.uint32}
    # 2: packed sweep grid; 3: with the inpainting plan; 4: its exact march per side; 5: its speeds, not boxes;
    # 6: the grid's visibility bits, and a sweep table in place of the grid where sweep_nodes asks for it
    _PLAN_VERSION = 6
    _PLAN_INPAINT = {"inpaint_coeffs": wp.vec3, "inpaint_speed": wp.vec2, "inpaint_mode": wp.uint8}

    def _plan_key(self, masks) -> str:
        import hashlib
        import json

        doc = {"version": self._PLAN_VERSION, "cameras": [c.to_dict() for c in self.rig.cameras],
               "config": {k: v for k, v in dataclasses.asdict(self.config).items() if k in _PLAN_FIELDS}}
        h = hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode())
        h.update(np.ascontiguousarray(masks).tobytes())
        return h.hexdigest()[:24]

    def _save_plan(self, path) -> None:
        arrays = {"weights": self.weights.numpy()}
        arrays.update({k: getattr(self, k).numpy() for k in self._PLAN_INPAINT})
        if self.blend_table is not None:
            arrays["blend_table"] = self.blend_table.numpy()
        for i, ref in enumerate(self.refs):
            for key in self._PLAN_REF:
                arrays[f"ref{i}_{key}"] = ref[key].numpy()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)  # never leave a half-written plan behind

    def _load_plan(self, path) -> bool:
        if not path.exists():
            return False
        try:
            data = np.load(path)
            refs = []
            for i, _ in enumerate(self.config.references):
                refs.append({k: wp.array(data[f"ref{i}_{k}"], dtype=t, device=self.device)
                             for k, t in self._PLAN_REF.items()})
            weights = wp.array(data["weights"], dtype=wp.float32, device=self.device)
            inpaint = {k: wp.array(data[k], dtype=t, device=self.device) for k, t in self._PLAN_INPAINT.items()}
            table = None
            if self.config.blend_nodes:
                table = wp.array(data["blend_table"], dtype=wp.vec2, device=self.device)
        except (OSError, KeyError, ValueError) as exc:
            warnings.warn(f"{path}: cached stitching plan unreadable ({exc}); computing it again")
            return False
        self.refs, self.weights, self.blend_table = refs, weights, table
        for k, v in inpaint.items():
            setattr(self, k, v)
        return True

    # -------------------------------------------------------------------------------------- per frame
    def check_frames(self, frames) -> None:
        shape = (len(self.rig.cameras), self.height, self.width, 3)
        if tuple(frames.shape) != shape or frames.dtype not in (wp.uint8, np.uint8):
            raise Uw360Error(f"frames must be uint8 of shape {shape} (cameras, rows, columns, BGR), got "
                             f"{getattr(frames, 'dtype', '?')} {tuple(frames.shape)}")

    def stages(self, frames: wp.array) -> list:
        """The per-frame kernel sequence as named stages [(name, fn)], in order (for profiling)."""
        cfg = self.config
        dev = self.device
        M = cfg.matching_size
        H, W = cfg.pano_height, cfg.pano_width
        centre = _vec3(self.centre)
        nb = self.row_bands

        inpainting = [self.baselines, self.axes, cfg.inpaint_steps, float(cfg.inpaint_blend_ratio), self.inpaint_coeffs,
                      self.inpaint_speed, self.inpaint_mode, self.march]
        sources = [self.sampled, self.masks, self.weights, centre]  # what the table's blend samples and weighs
        table_blend = [self.blend_table, self.inv_near, self.inv_far, *sources]
        fused_blend = self.blend_table is not None and INPAINT_WITH_BLEND
        points = int(POINTS_IN_FRAME != 0)
        self._points_in_frame = bool(points)

        def prepare():  # on the CPU a thread per four pixels where the frames' rows allow it (sample.frame_words)
            inputs = [frames, self.inv_gains, self.vignetting, 1 if cfg.vignetting is not None else 0]
            if self.images is None:  # CUDA textures: prepared straight into them
                sample.launch_prepare(*inputs, dev, surfaces=self.surfaces)
                return
            sample.launch_prepare(*inputs, dev, images=self.images)
            if self.textures:  # the CPU: no surfaces, the textures are copied
                sample.fill_textures(self.textures, self.images)

        def match():  # all references at once, the guides' colours with the costs
            self.matching_into(self.sampled, self.costs, colours=True)

        def aggregate_and_select():  # the distances, and from them the panorama vertices of the rasteriser
            depth.aggregate_and_select(self.pyramid, self.costs, self.guides, self.selected, self.valid,
                                       self.inv_near, self.inv_far, self.distances, nb,
                                       vertices=(self.origins, self.directions, self.R_rig_ref, self.t_rig_ref, centre,
                                                 W, H, self.vertices))

        def rasterise():
            if self._drawn:
                stitch.clear_depth(self.depth_buffer, self.occupied)
            self._drawn = True
            stitch.launch_rasterise(self.vertices, cfg.max_depth_ratio, cfg.max_quad_span_px, self.depth_bits,
                                    self.quad_lists, self.quad_counts, dev)
            wp.launch(stitch.mark_occupancy, dim=(H, W // self.tile), device=dev,
                      inputs=[self.depth_buffer, self.tile], outputs=[self.occupied])
            wp.launch(stitch.empty_rows, dim=self.occupied.shape, device=dev, inputs=[self.occupied, self.skip_cap],
                      outputs=[self.empty_run])
            stitch.launch_march_map(self.empty_run, self.skip_cap, self.tile, self.depth_buffer, self.occupied,
                                    self.march, dev)  # the depth buffer and the occupancy consumed
            self._drawn = False
            if not fused_blend:
                bands.launch_rows(stitch.inpaint_parallax_planned, (H, W), inpainting, [self.pano_distance], dev, nb)

        def blend():
            if fused_blend:  # the inpainting's distances, the colours and the finish in one pass
                bands.launch_rows(stitch.inpaint_and_blend, (H, W), inpainting + table_blend + [points],
                                  [self.pano_distance, self.rgb, self.points], dev, nb)
                return
            if self.blend_table is not None:  # colours and finish in one pass, no accumulator
                bands.launch_rows(stitch.blend_colour_table, (H, W),
                                  [self.blend_table, self.inv_near, self.inv_far, self.pano_distance, *sources,
                                   points], [self.rgb, self.points], dev, nb)
                return
            wp.launch(stitch.clear_accumulator, dim=(H, W), device=dev, outputs=[self.acc])
            for c, cam in enumerate(self.rig.cameras):
                T_c_rig = np.linalg.inv(cam.T_rig_cam)
                kk, hh = self.params[c]
                kcc = self.kcams[c]
                wp.launch(stitch.BLEND_KERNELS[(kcc.lens, kcc.housing)]["accumulate_colour"], dim=(H, W), device=dev,
                          inputs=[kk, hh, float(kcc.cos_half_fov), c, _mat33(T_c_rig[:3, :3]), _vec3(T_c_rig[:3, 3]),
                                  centre, cfg.max_dist, self.pano_distance, self.sampled, self.masks, self.weights],
                          outputs=[self.acc])
            bands.launch_rows(stitch.finish_panorama, (H, W), [self.acc, self.pano_distance, centre, points],
                              [self.rgb, self.points], dev, nb)

        return [("prepare", prepare), ("match", match), ("aggregate_wta", aggregate_and_select),
                ("rasterise_inpaint", rasterise), ("blend", blend)]

    def matching_into(self, images, out: wp.array, order: str | None = None, colours: bool = False) -> None:
        """The matching cost of every reference (one launch, ``sweep.launch_matching``) from the plan's sweep
        grids or tables and the guides' colours into ``out`` (a volume like ``costs``, in any storage), sampling
        ``images`` (``sampled``, or an image array); order: the configuration's matching order (None) or another;
        colours: the guides' colours sampled from ``images`` first (into ``guides``; by the same launch where the
        matching runs by cell), else those already there."""
        sweep.launch_matching(images, self.guides, self.selected, self.sweep_uv, 1.0 / self.pack_scale, out,
                              self.device, self.row_bands, order or self.config.matching_order,
                              seen=self.sweep_seen if self.config.sweep_nodes else None,
                              colours=(self.reference_cams, self.grid_uv, self.valid) if colours else None)

    def __call__(self, frames: wp.array) -> StitchOutput:
        """frames: (ncam, H, W, 3) uint8 BGR on the stitcher's device. Only kernel launches (capturable)."""
        if not self.built:
            raise Uw360Error("Stitcher.build() must run before the first frame")
        for _, fn in self.stages(frames):
            fn()
        return self._output()

    def run_graph(self, frames: wp.array | None = None) -> StitchOutput:
        """The per-frame sequence captured once as a graph (CUDA graph on a GPU) and replayed, so launch
        overhead vanishes. frames, if given, are copied into ``frame_buffer`` first (or write into
        ``frame_buffer`` directly and pass None)."""
        if not self.built:
            raise Uw360Error("Stitcher.build() must run before the first frame")
        if frames is not None:
            self.check_frames(frames)
            wp.copy(self.frame_buffer, frames)
        if self._graph is None:
            for _, fn in self.stages(self.frame_buffer):  # compile every kernel before capturing
                fn()
            with wp.ScopedCapture(device=self.device) as capture:
                for _, fn in self.stages(self.frame_buffer):
                    fn()
            self._graph = capture.graph
            self._graph_points = self._points_in_frame
        wp.capture_launch(self._graph)
        self._points_in_frame = self._graph_points
        return self._output()

    def measured_mask(self) -> np.ndarray:
        """(H, W) bool on the host, a new array: True where the references measured the last frame's
        distance, False where it was inpainted or is unknown. On a GPU the mask is made there as uint8
        (kernel ``stitch.measured_mask``, after the frame, not part of the graph): a quarter of the bytes of
        ``StitchOutput.measured`` to copy back. On the CPU the march map is compared in place."""
        if not self.built:
            raise Uw360Error("Stitcher.build() must run before the first frame")
        if not self.march.device.is_cuda:
            return self.march.numpy() > 0.0
        return self.measured_mask_device().numpy().view(np.bool_)

    def measured_mask_device(self):
        """CUDA: the last frame's measured mask as a (H, W) uint8 device array (1: measured), made by
        ``stitch.measured_mask`` into a buffer of the stitcher's that the next call overwrites; for callers
        that copy it back themselves (``measured_mask`` does, through pageable memory)."""
        if not self.built:
            raise Uw360Error("Stitcher.build() must run before the first frame")
        if self._measured_mask is None:
            self._measured_mask = wp.empty(self.march.shape, dtype=wp.uint8, device=self.device)
        wp.launch(stitch.measured_mask, dim=self.march.shape, inputs=[self.march], outputs=[self._measured_mask],
                  device=self.device)
        return self._measured_mask

    def points_device(self):
        """The last frame's (H, W) vec3 rig-frame points as a device array (a buffer of the stitcher's that the
        next frame overwrites; the centre where the distance is unknown): those its blend wrote
        (``POINTS_IN_FRAME``), else made now from its distances by ``stitch.panorama_points``, after the frame
        and not part of its graph."""
        if not self.built:
            raise Uw360Error("Stitcher.build() must run before the first frame")
        if not self._points_in_frame:
            H, W = self.points.shape
            bands.launch_rows(stitch.panorama_points, (H, W), [self.pano_distance, _vec3(self.centre)], [self.points],
                              self.device, self.row_bands)
        return self.points

    def _output(self) -> StitchOutput:
        return StitchOutput(self.rgb, self.pano_distance, self.points if self._points_in_frame else None,
                            [r["distance"] for r in self.refs], self.march)

    def stitch_numpy(self, frames: list) -> dict:
        """Convenience for files and tests: a list of (H, W, 3) uint8 BGR images -> NumPy outputs."""
        if not self.built:
            self.build()
        stack = np.stack([np.asarray(f) for f in frames])
        self.check_frames(stack)
        out = self(wp.array(stack, dtype=wp.uint8, device=self.device))
        return dict(rgb=out.rgb.numpy()[..., ::-1].copy(), distance=out.distance.numpy().copy(),
                    points=self.points_device().numpy().copy(),
                    reference_distance=[d.numpy().copy() for d in out.reference_distance], measured=self.measured_mask())
