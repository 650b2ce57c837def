"""The stitcher end to end on a scene with a known answer, plus its error handling.

The scene: a textured sphere of radius R about the panorama centre, imaged by the uwa360 rig (closed acrylic
tube, in water) through the cameras' exact ray tables (float64), so every pixel's true distance is known.
"""

import dataclasses

import numpy as np
import pytest
import warp as wp

from pipeline.errors import CalibrationError, Uw360Error
from pipeline.geometry import kernel_camera
from pipeline.presets import make
from pipeline.rig import Rig
from pipeline.stitching import StitchConfig, Stitcher
from pipeline.stitching import metrics
from uwkernels import camera as kc
from uwkernels import equirect
from uwkernels import stitch, sweep

RADIUS_M = 3.0
SCALE = 0.1


def _texture(u):
    def t(d):
        return 127 + 60 * np.sin(9 * d[..., 0]) * np.cos(7 * d[..., 1]) + 60 * np.sin(13 * d[..., 2] + 3 * d[..., 0])

    return np.stack([t(u), t(u[..., [1, 2, 0]]), t(u[..., [2, 0, 1]])], -1)


@pytest.fixture(scope="module")
def scene():
    rig = make("uwa360")
    rig = Rig([c.scaled(SCALE) for c in rig.cameras], name="uwa360-small")
    centre = np.mean([c.T_rig_cam[:3, 3] for c in rig.cameras[:2]], axis=0)
    frames = []
    for cam in rig.cameras:
        t = kc.ray_table(kernel_camera(cam), "cpu", "float64")
        o, d, v = t.origin.numpy(), t.direction.numpy(), t.valid.numpy().astype(bool)
        R, T = cam.T_rig_cam[:3, :3], cam.T_rig_cam[:3, 3]
        orig = o @ R.T + T - centre
        dr = d @ R.T
        b = np.sum(orig * dr, -1)
        c = np.sum(orig * orig, -1) - RADIUS_M**2
        with np.errstate(invalid="ignore"):
            X = orig + (-b + np.sqrt(b * b - c))[..., None] * dr
        u = X / np.linalg.norm(X, axis=-1, keepdims=True)
        img = np.nan_to_num(_texture(u))
        img[~v] = 0
        frames.append(np.clip(img, 0, 255).astype(np.uint8)[..., ::-1].copy())
    return rig, frames, centre


def _config(**kw):
    base = dict(candidates=24, matching_size=96, pano_width=256, pano_height=128)
    base.update(kw)
    return StitchConfig(**base)


@pytest.fixture(scope="module")
def stitched(scene):
    """The stitcher built once (the plan is the slow part on a CPU) and its output for the scene."""
    rig, frames, _ = scene
    st = Stitcher(rig, _config(), "cpu").build()
    return st, st.stitch_numpy(frames)


def test_sphere_distances_recovered(scene, stitched):
    rig, frames, centre = scene
    st, out = stitched
    np.testing.assert_allclose(st.centre, centre)
    truth = np.full(out["distance"].shape, RADIUS_M)
    m = metrics.distance_metrics(out["distance"], truth)
    assert m["coverage"] > 0.6, m
    assert m["inv_mae"] < 0.02, m
    assert m["bad_0.1"] < 0.02, m
    # The panorama's points lie on the sphere where the distance is known.
    pts = out["points"][out["distance"] > 0] - centre
    assert np.median(np.abs(np.linalg.norm(pts, axis=1) - RADIUS_M)) < 0.1


def test_measured_distances_are_those_before_the_inpainting(scene, stitched):
    """``measured`` marks the pixels whose distance the references measured (the rasterised depth buffer, as
    the march map holds it); the inpainting fills others and changes none of these. The march map leaves the
    depth buffer and the occupancy cleared for the next frame."""
    _, frames, _ = scene
    st, ref = stitched
    out = st.stitch_numpy(frames)  # this frame's depth buffer (other tests stitch other frames)
    assert np.array_equal(out["measured"], ref["measured"])
    measured, dist = out["measured"], out["distance"]
    march = st.march.numpy()
    assert measured.dtype == bool and np.array_equal(measured, march > 0)
    assert np.array_equal(dist[measured], march[measured])
    assert np.all(st.depth_buffer.numpy() == np.float32(stitch.FAR_SENTINEL)) and not st.occupied.numpy().any()
    filled = (dist > 0) & ~measured
    assert 0.3 < measured.mean() and filled.any()
    truth = np.full(dist.shape, RADIUS_M)
    assert metrics.distance_metrics(np.where(measured, dist, 0), truth)["inv_mae"] < 0.02


def _visible(rig, centre, dirs):
    """Whether some camera of the rig images the sphere point in each panorama direction (float64 projection)."""
    P = centre + RADIUS_M * dirs.reshape(-1, 3)
    seen = np.zeros(len(P), bool)
    for cam in rig.cameras:
        T = np.linalg.inv(cam.T_rig_cam)
        seen |= cam.project(P @ T[:3, :3].T + T[:3, 3])[1]
    return seen.reshape(dirs.shape[:-1])


def test_colours_match_the_scene(scene, stitched):
    rig, _, centre = scene
    st, out = stitched
    dirs = equirect.directions(256, 128)
    truth = np.clip(_texture(dirs), 0, 255)[..., ::-1]
    seen = out["rgb"].sum(-1) > 0
    # Colour wherever a camera sees the sphere, and only there (the tube's unseen bands stay black).
    visible = _visible(rig, centre, dirs)
    assert 0.7 < visible.mean() < 0.95
    assert np.mean(seen == visible) > 0.98, (seen.mean(), visible.mean())
    err = np.abs(out["rgb"].astype(float) - truth)[seen].mean()
    assert err < 12.0, f"mean colour error {err:.1f}"


def test_blend_table_matches_exact_projection(scene, stitched):
    rig, frames, _ = scene
    _, a = stitched
    b = Stitcher(rig, _config(blend_nodes=0), "cpu").build().stitch_numpy(frames)
    assert np.array_equal(a["distance"], b["distance"])
    diff = np.abs(a["rgb"].astype(int) - b["rgb"].astype(int)).max(-1)
    assert np.mean(diff <= 2) > 0.99


@wp.kernel
def _table_pixels(table: wp.array4d(dtype=wp.vec2), per_node: int, out: wp.array4d(dtype=wp.vec2)):
    """``stitch._table_pixel`` of every camera and panorama pixel at per_node steps between nodes (out: (ncam,
    (K - 1) per_node + 1, H, W); -1e9 where it gives none)."""
    cam, j, y, x = wp.tid()
    uv, seen = stitch._table_pixel(table, cam, y, x, float(j) / float(out.shape[1] - 1))
    out[cam, j, y, x] = wp.where(seen, uv, wp.vec2(-1.0e9, -1.0e9))


def test_blend_table_pixels_match_the_projection(stitched):
    """The blend table's interpolated pixels (Catmull-Rom in inverse distance between its nodes, the outer
    node extrapolated from the inner two past the ends and where the camera cannot see it) against the
    projection itself, at three points between every two nodes: the plan's own table computed with four
    times the intervals gives those pixels exactly. On these 203 px wide images: within 0.002 px on 99.9 % of the
    points and 0.01 px everywhere (the end node repeated instead, as the table did before, put the end
    intervals up to 0.061 px off: p99.9 0.043)."""
    st, _ = stitched
    table = st.blend_table
    ncam, nodes, H, W = table.shape
    per_node = 4
    dense = wp.full((ncam, (nodes - 1) * per_node + 1, H, W), wp.vec2(-1.0e9, -1.0e9), dtype=wp.vec2, device="cpu")
    st.blend_table_into(dense)
    got = wp.empty(dense.shape, dtype=wp.vec2, device="cpu")
    wp.launch(_table_pixels, dim=dense.shape, device="cpu", inputs=[table, per_node], outputs=[got])
    exact, interp = dense.numpy(), got.numpy()
    nodes_again = exact[:, ::per_node]
    assert np.array_equal(nodes_again, table.numpy())  # the dense table's every fourth node is the table's
    both = (exact[..., 0] > -1e8) & (interp[..., 0] > -1e8)
    assert both.sum() > 0.5 * (exact[..., 0] > -1e8).sum()
    err = np.linalg.norm(interp - exact, axis=-1)[both]
    assert np.quantile(err, 0.999) < 0.002 and err.max() < 0.01, (np.quantile(err, 0.999), err.max())


@wp.kernel
def _table_accumulate(table: wp.array4d(dtype=wp.vec2), inv_near: float, inv_far: float,
                      distance: wp.array2d(dtype=wp.float32), images: wp.array3d(dtype=wp.vec3),
                      mask: wp.array3d(dtype=wp.uint8), weights: wp.array3d(dtype=wp.float32),
                      acc: wp.array2d(dtype=wp.vec4)):
    y, x = wp.tid()
    acc[y, x] = stitch.table_colours(table, inv_near, inv_far, distance[y, x], images, mask, weights, y, x)


def test_one_pass_table_blend_equals_accumulating_then_finishing(stitched):
    """The table's blend colours and finishes each pixel in one pass (no accumulator): the panorama that
    accumulating the same colours and then ``finish_panorama`` give, to the bit; and the points that
    ``finish_panorama`` writes are those ``points_device`` makes after a frame that wrote none."""
    st, _ = stitched
    assert st.acc is None  # the table path allocates no accumulator
    H, W = st.pano_distance.shape
    acc = wp.zeros((H, W), dtype=wp.vec4, device="cpu")
    wp.launch(_table_accumulate, dim=(H, W), device="cpu",
              inputs=[st.blend_table, st.inv_near, st.inv_far, st.pano_distance, st.sampled, st.masks, st.weights],
              outputs=[acc])
    rgb = wp.zeros((H, W, 3), dtype=wp.uint8, device="cpu")
    points = wp.zeros((H, W), dtype=wp.vec3, device="cpu")
    wp.launch(stitch.finish_panorama, dim=(H, W), device="cpu",
              inputs=[acc, st.pano_distance, wp.vec3(*st.centre.astype(np.float32)), 1, 0], outputs=[rgb, points])
    assert (acc.numpy()[..., 3] > 0).mean() > 0.7  # most of the panorama is seen
    np.testing.assert_array_equal(st.rgb.numpy(), rgb.numpy())
    assert not st._points_in_frame
    np.testing.assert_array_equal(st.points_device().numpy(), points.numpy())
    assert np.abs(points.numpy()).max() > 0.5


@pytest.fixture(scope="module")
def stitched_single(scene):
    """The stitcher with float32 cost storage and its output for the scene."""
    rig, frames, _ = scene
    st = Stitcher(rig, _config(cost_precision="single"), "cpu").build()
    return st, st.stitch_numpy(frames)


def _assert_distances_close(a, b, cfg, coverage_share):
    """Stitched distances b those of a: known on nearly the same pixels, equal within a small share of the
    candidate spacing (in inverse distance) almost everywhere."""
    both = (a["distance"] > 0) & (b["distance"] > 0)
    assert both.mean() > coverage_share * (a["distance"] > 0).mean()
    spacing = (1.0 / cfg.min_dist - 1.0 / cfg.max_dist) / (cfg.candidates - 1)
    d_inv = np.abs(1.0 / a["distance"][both] - 1.0 / b["distance"][both])
    assert np.median(d_inv) < 0.002 * spacing, np.median(d_inv) / spacing
    assert np.mean(d_inv < 0.25 * spacing) > 0.99


@pytest.mark.parametrize("precision,dtype", [("half", wp.float16), ("fixed16", wp.uint16)])
def test_16_bit_cost_storage_keeps_the_distances(scene, stitched, stitched_single, precision, dtype):
    """cost_precision "half" (float16) or "fixed16" (1/256 fixed point, the default) stores the cost volume
    and pyramid in 16 bits (arithmetic stays float32): the distances stay those of the float32 path within
    a small share of the candidate spacing."""
    rig, frames, _ = scene
    assert stitched[0].config.cost_precision == "fixed16x4"  # the default for 24 candidates
    st, a = stitched_single
    half = Stitcher(rig, _config(cost_precision=precision), "cpu").build()
    assert half.refs[0]["cost"].dtype == dtype and st.refs[0]["cost"].dtype == wp.float32
    b = half.stitch_numpy(frames)
    _assert_distances_close(a, b, st.config, 0.95)
    m_a = metrics.distance_metrics(a["distance"], np.full(a["distance"].shape, RADIUS_M))
    m_b = metrics.distance_metrics(b["distance"], np.full(b["distance"].shape, RADIUS_M))
    assert abs(m_b["inv_mae"] - m_a["inv_mae"]) < 0.05 * m_a["inv_mae"] + 1e-4, (m_a, m_b)


def test_packed_cost_storage_gives_the_fixed16_panorama(scene, stitched):
    """cost_precision "fixed16x4" (the default where the candidates are a multiple of 4) packs fixed16's
    codes four candidates to a word: the stitched frame (distances, colours, points) is the fixed16 one to
    the bit on the CPU, in row bands too; 22 candidates take fixed16 by default."""
    rig, frames, _ = scene
    packed, b = stitched
    assert packed.config.cost_precision == "fixed16x4"
    assert packed.costs.dtype == wp.uint64 and packed.costs.shape[0] == len(packed.refs) * 24 // 4
    assert packed.refs[0]["cost"].shape == (6, 96, 96)
    st = Stitcher(rig, _config(cost_precision="fixed16"), "cpu", row_bands=2).build()
    assert st.costs.dtype == wp.uint16
    a = st.stitch_numpy(frames)
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_array_equal(b[key], a[key], err_msg=key)


def test_half_precision_images_keep_the_panorama(scene, stitched):
    """image_precision "half" stores the prepared images in float16 (1/8 of a colour level at 128-255): the
    distances stay those of float32 images within a small share of the candidate spacing, the colours
    within a level."""
    rig, frames, _ = scene
    st, a = stitched
    half = Stitcher(rig, _config(image_precision="half"), "cpu").build()
    assert half.images.dtype == wp.vec4h and st.images.dtype == wp.vec3
    b = half.stitch_numpy(frames)
    _assert_distances_close(a, b, st.config, 0.99)
    diff = np.abs(a["rgb"].astype(int) - b["rgb"].astype(int))
    assert diff.max() <= 2 and np.mean(diff <= 1) > 0.999, (diff.max(), np.mean(diff <= 1))


def test_texture_sampler_and_cell_layout_keep_the_panorama(scene, stitched):
    """Sampling through textures (float16 images, the texture units' filter on CUDA, software on the CPU:
    the guides' colours, the matching and the blend) with one thread per cell: the distances of the float32
    kernel sampler, the colours within a level."""
    rig, frames, _ = scene
    st, a = stitched
    tex = Stitcher(rig, _config(image_precision="half", sampler="texture", matching_order="cells"), "cpu").build()
    assert len(tex.textures) == len(rig.cameras) and tex.sampled is not tex.images
    b = tex.stitch_numpy(frames)
    _assert_distances_close(a, b, st.config, 0.99)
    diff = np.abs(a["rgb"].astype(int) - b["rgb"].astype(int))
    assert diff.max() <= 2 and np.mean(diff <= 1) > 0.999, (diff.max(), np.mean(diff <= 1))


def test_sweep_table_keeps_the_distances(scene, stitched):
    """sweep_nodes 8 of 24 candidates: the plan keeps a table of 8 nodes per cell and the grid's visibility
    bits instead of the sweep grid (3/8 of its bytes); the table's end nodes are the grid's first and last
    candidates to the bit where the grid holds them, and the matching interpolates the others. The distances
    stay those of the grid within a small share of the candidate spacing, the inverse-distance error and the
    coverage within 1 % of the grid's, the colours within a level; in both thread layouts. The table is
    another plan (its own cache key); 24 nodes or 3 are refused."""
    rig, frames, _ = scene
    st, a = stitched
    cfg = _config(sweep_nodes=8)
    results = []
    for order in sweep.MATCHING_ORDERS:
        tab = Stitcher(rig, dataclasses.replace(cfg, matching_order=order), "cpu").build()
        assert tab.sweep_uv.shape == (2 * 8, 96, 96) and tab.refs[0]["sweep_uv"].shape == (8, 96, 96)
        results.append(tab.stitch_numpy(frames))
    for r, ref in enumerate(tab.refs):
        grid = st.refs[r]["sweep_uv"].numpy()
        nodes = ref["sweep_uv"].numpy()
        for node, candidate in ((0, 0), (-1, -1)):
            held = grid[candidate] != sweep.PACKED_INVALID
            assert held.mean() > 0.3 and np.array_equal(nodes[node][held], grid[candidate][held])
        bits = ref["sweep_seen"].numpy()
        assert np.array_equal(bits, st.refs[r]["sweep_seen"].numpy())
        for i in range(24):
            assert np.array_equal((bits[0] >> i) & 1, (grid[i] != sweep.PACKED_INVALID).astype(np.uint32)), i
    b = results[0]
    for key in b:  # the two layouts: the same costs, so the same frame
        np.testing.assert_array_equal(results[1][key], b[key], err_msg=key)
    _assert_distances_close(a, b, st.config, 0.99)
    truth = np.full(a["distance"].shape, RADIUS_M)
    m_a, m_b = metrics.distance_metrics(a["distance"], truth), metrics.distance_metrics(b["distance"], truth)
    assert abs(m_b["inv_mae"] - m_a["inv_mae"]) < 0.01 * m_a["inv_mae"], (m_a, m_b)
    assert abs(m_b["coverage"] - m_a["coverage"]) < 0.01 * m_a["coverage"], (m_a, m_b)
    diff = np.abs(a["rgb"].astype(int) - b["rgb"].astype(int))
    assert diff.max() <= 2 and np.mean(diff <= 1) > 0.999, (diff.max(), np.mean(diff <= 1))
    masks = st.masks.numpy()
    assert tab._plan_key(masks) != st._plan_key(masks)
    for nodes in (3, 24):
        with pytest.raises(Uw360Error, match=f"sweep_nodes must be 0 .* or a table of 4 to 23 nodes .*got {nodes}"):
            Stitcher(rig, _config(sweep_nodes=nodes), "cpu")


def test_repeatable(scene, stitched):
    _, frames, _ = scene
    st, a = stitched
    b = st.stitch_numpy(frames)
    assert np.array_equal(a["rgb"], b["rgb"]) and np.array_equal(a["distance"], b["distance"])


def test_bad_input(scene, stitched, tmp_path):
    rig, frames, _ = scene
    st, _ = stitched
    with pytest.raises(Uw360Error, match="frames must be uint8 of shape"):
        st.stitch_numpy(frames[:3])
    with pytest.raises(Uw360Error, match="frames must be uint8 of shape"):
        st.stitch_numpy([f[:-1] for f in frames])
    import cv2

    empty = tmp_path / "mask.png"
    cv2.imwrite(str(empty), np.zeros((rig.cameras[0].height, rig.cameras[0].width), np.uint8))
    masked = Rig([dataclasses.replace(rig.cameras[0], mask=str(empty))] + rig.cameras[1:])
    with pytest.raises(CalibrationError, match="excludes every pixel"):
        Stitcher(masked, _config(), "cpu").build()
    with pytest.raises(Uw360Error, match="references"):
        Stitcher(rig, _config(references=(0, 7)), "cpu")
    for ratio in (0.5, float("nan")):
        with pytest.raises(Uw360Error, match=r"inpaint_blend_ratio must be >= 1 .*got"):
            Stitcher(rig, _config(inpaint_blend_ratio=ratio), "cpu")
    ncam = len(rig.cameras)
    for gains in ([[1.0, 1.0, 1.0]] * (ncam - 1), [[1.0, 0.0, 1.0]] * ncam, [[1.0, float("nan"), 1.0]] * ncam):
        with pytest.raises(Uw360Error, match=rf"gains must be positive finite RGB gains, one row per camera "
                                             rf"\({ncam}, 3\), got .* of shape"):
            Stitcher(rig, _config(gains=tuple(map(tuple, gains))), "cpu")
    with pytest.raises(Uw360Error, match=r"cost_precision 'fixed16x4' with candidates 22: fixed16x4 packs 4 "
                                         r"candidates to a word: .* multiple of 4, got 22 \(fixed16 stores"):
        Stitcher(rig, _config(cost_precision="fixed16x4", candidates=22), "cpu")
    assert StitchConfig(candidates=22).for_device("cpu", 4).cost_precision == "fixed16"
    with pytest.raises(Uw360Error, match=r"image_precision must be one of 'single', 'half', got 'fp8'"):
        Stitcher(rig, _config(image_precision="fp8"), "cpu")
    with pytest.raises(Uw360Error, match=r"texture sampler filters float16 images: it needs image_precision 'half'"):
        Stitcher(rig, _config(sampler="texture"), "cpu")
    with pytest.raises(Uw360Error, match=r"sampler must be one of 'kernel', 'texture', got 'gpu'"):
        Stitcher(rig, _config(sampler="gpu"), "cpu")
    with pytest.raises(Uw360Error, match=r"matching_order must be one of 'candidates', 'cells', got 'rows'"):
        Stitcher(rig, _config(matching_order="rows"), "cpu")
    five = Rig(rig.cameras + [dataclasses.replace(rig.cameras[0], name="extra")])
    with pytest.raises(Uw360Error, match=r"texture sampler takes at most 4 cameras, the rig has 5"):
        Stitcher(five, _config(image_precision="half", sampler="texture"), "cpu")


def test_kernel_fields_left_to_the_device(scene, monkeypatch):
    """image_precision, sampler and matching_order left None take the device's choices
    (DEVICE_KERNEL_DEFAULTS), the texture sampler only where it applies, and cost_precision the default
    storage of the candidates; fields the caller set stay, and the caller's configuration is not changed."""
    from pipeline.stitching import stitcher as stitcher_module

    rig, _, _ = scene
    cfg = _config()
    assert (cfg.image_precision, cfg.sampler, cfg.matching_order) == (None, None, None)
    cpu = stitcher_module.DEVICE_KERNEL_DEFAULTS["cpu"]
    st = Stitcher(rig, cfg, "cpu")
    assert {f: getattr(st.config, f) for f in cpu} == cpu
    assert cfg.sampler is None  # the caller's object is left as it was
    texture = dict(image_precision="half", sampler="texture", matching_order="cells")
    monkeypatch.setitem(stitcher_module.DEVICE_KERNEL_DEFAULTS, "cpu", texture)
    got = cfg.for_device("cpu", 4)
    assert (got.image_precision, got.sampler, got.matching_order) == ("half", "texture", "cells")
    got = dataclasses.replace(cfg, image_precision="single").for_device("cpu", 4)
    assert (got.image_precision, got.sampler, got.matching_order) == ("single", "kernel", "cells")
    got = cfg.for_device("cpu", 5)  # textures hold at most four cameras
    assert (got.image_precision, got.sampler) == ("half", "kernel")
    assert cfg.cost_precision is None and got.cost_precision == "fixed16x4"
    assert cfg.sweep_nodes is None and got.sweep_nodes == 0  # the CPU keeps the sweep grid
    monkeypatch.setitem(stitcher_module.DEVICE_SWEEP_NODES, "cpu", 8)
    assert cfg.for_device("cpu", 4).sweep_nodes == 8  # 24 candidates: a table of 8 nodes
    assert dataclasses.replace(cfg, candidates=15).for_device("cpu", 4).sweep_nodes == 0  # too few for one
    mine = dataclasses.replace(cfg, image_precision="single", sampler="kernel", matching_order="candidates",
                               cost_precision="half", sweep_nodes=0)
    assert mine.for_device("cpu", 4) is mine
    five = Rig(rig.cameras + [dataclasses.replace(rig.cameras[0], name="extra")])
    assert Stitcher(five, cfg, "cpu").config.sampler == "kernel"  # and it validates


def test_cameras_that_do_not_overlap(scene):
    rig, _, _ = scene
    # Two cameras 50 m apart facing away from each other see nothing in common.
    far = rig.cameras[1].T_rig_cam.copy()
    far[:3, 3] += [0.0, 0.0, -50.0]
    apart = Rig([rig.cameras[0], dataclasses.replace(rig.cameras[1], T_rig_cam=far)])
    with pytest.raises(CalibrationError, match="do not overlap"):
        Stitcher(apart, _config(references=(0,)), "cpu").build()


def test_captured_graph_replays_the_same_frame(scene, stitched):
    import warp as wp

    _, frames, _ = scene
    st, ref = stitched
    stack = np.stack(frames)
    out = st.run_graph(wp.array(stack, dtype=wp.uint8, device=st.device))
    assert np.array_equal(out.distance.numpy(), ref["distance"])
    assert np.array_equal(out.rgb.numpy()[..., ::-1], ref["rgb"])
    # A second frame through the same graph: a changed input changes the output.
    out2 = st.run_graph(wp.array(np.ascontiguousarray(stack[:, ::-1]), dtype=wp.uint8, device=st.device))
    assert not np.array_equal(out2.rgb.numpy()[..., ::-1], ref["rgb"])


def _radius2(cam, yy, xx):
    """Squared radius of pixels (rows yy, columns xx) from the image centre over the half diagonal."""
    return ((xx - (cam.width - 1) / 2) ** 2 + (yy - (cam.height - 1) / 2) ** 2) / (0.25 * (cam.width**2 + cam.height**2))


def test_gains_and_vignetting_estimated_from_overlaps(scene):
    from pipeline.stitching import photometric

    rig, frames, _ = scene
    true_gain = np.array([[1.25, 1.0, 0.85], [0.8, 0.9, 1.1], [1.0, 1.15, 0.95], [0.95, 0.9, 1.05]])
    true_gain /= np.exp(np.log(true_gain).mean(axis=0))  # geometric mean 1 per channel (the gauge)
    v1 = -0.3
    altered = []
    for cam, f, g in zip(rig.cameras, frames, true_gain):
        yy, xx = np.mgrid[0:cam.height, 0:cam.width]
        r2 = _radius2(cam, yy, xx)
        V = 1 + v1 * r2
        img = f.astype(np.float64) * (g[::-1] * V[..., None])  # BGR frames, RGB gains
        altered.append(np.clip(img, 0, 255).astype(np.uint8))
    st = Stitcher(rig, _config(), "cpu").build()
    gains, vig = photometric.estimate(st, altered)
    ratio = gains / true_gain
    assert np.abs(ratio / ratio.mean(axis=0) - 1).max() < 0.05, gains
    # The vignetting curve (v1 and v2 trade off against each other; the curve is what is observed) within
    # 3 % of the truth out to the edge of the image circle.
    r = np.linspace(0.0, np.sqrt(np.max(_radius2(rig.cameras[0], *np.nonzero(frames[0].sum(-1) > 0)))), 16)
    curve = 1 + vig[0, 0] * r**2 + vig[0, 1] * r**4
    assert np.abs(curve / (1 + v1 * r**2) - 1).max() < 0.03, vig
    # Compensation makes the cameras agree: the colour error of the stitched panorama drops.
    dirs = equirect.directions(256, 128)
    truth = np.clip(_texture(dirs), 0, 255)[..., ::-1]

    def colour_error(out):
        seen = out["rgb"].sum(-1) > 0
        return np.abs(out["rgb"].astype(float) - truth)[seen].mean()

    raw = colour_error(st.stitch_numpy(altered))
    comp = Stitcher(rig, _config(gains=tuple(map(tuple, gains)), vignetting=tuple(map(tuple, vig))), "cpu").build()
    fixed = colour_error(comp.stitch_numpy(altered))
    assert fixed < 0.7 * raw, (raw, fixed)


def test_plan_cache_round_trip(scene, stitched, tmp_path, monkeypatch):
    rig, frames, _ = scene
    _, ref = stitched
    a = Stitcher(rig, _config(), "cpu").build(cache_dir=tmp_path)
    files = list(tmp_path.glob("plan-*.npz"))
    assert len(files) == 1
    with monkeypatch.context() as m:  # read back, not recomputed (the inpainting plan included)
        m.setattr(Stitcher, "_compute_plan", lambda self, T: pytest.fail("plan recomputed"))
        b = Stitcher(rig, _config(), "cpu").build(cache_dir=tmp_path)
    for k in ("inpaint_coeffs", "inpaint_speed", "inpaint_mode"):
        assert np.array_equal(getattr(b, k).numpy(), getattr(a, k).numpy(), equal_nan=k == "inpaint_coeffs")
    out = b.stitch_numpy(frames)
    assert np.array_equal(out["distance"], ref["distance"]) and np.array_equal(out["rgb"], ref["rgb"])
    # Another configuration gets its own plan; a damaged file is recomputed with a warning.
    Stitcher(rig, _config(candidates=12), "cpu").build(cache_dir=tmp_path)
    Stitcher(rig, _config(inpaint_steps=32), "cpu").build(cache_dir=tmp_path)
    assert len(list(tmp_path.glob("plan-*.npz"))) == 3
    files[0].write_bytes(b"not a plan")
    with pytest.warns(UserWarning, match="cached stitching plan unreadable"):
        c = Stitcher(rig, _config(), "cpu").build(cache_dir=tmp_path)
    assert np.array_equal(c.stitch_numpy(frames)["distance"], ref["distance"])


def test_fused_passes_give_the_same_frame(scene, stitched):
    """The frame's fused passes (the guides' colours in the matching by cell, the panorama vertices in the
    selection, the inpainting with the blend, the points in the blend), each turned off in turn and all
    together: the same distances,
    colours, points, reference distances and measured mask, to the bit; and the matching by cell gives the
    frame of the matching by candidate."""
    from pipeline.stitching import stitcher as stitcher_mod
    from uwkernels import depth

    rig, frames, _ = scene
    _, want = stitched
    st = Stitcher(rig, _config(matching_order="cells"), "cpu").build()
    switches = [(sweep, "GUIDES_IN_MATCHING"), (depth, "VERTICES_IN_SELECTION"), (stitcher_mod, "INPAINT_WITH_BLEND"),
                (stitcher_mod, "POINTS_IN_FRAME")]
    saved = [getattr(m, n) for m, n in switches]
    try:
        for off in [(0,), (1,), (2,), (3,), (0, 1, 2, 3), ()]:
            for i, (m, n) in enumerate(switches):
                setattr(m, n, 0 if i in off else 1)
            got = st.stitch_numpy(frames)
            assert set(got) == set(want)
            for key in want:
                if key == "reference_distance":
                    for a, b in zip(got[key], want[key]):
                        np.testing.assert_array_equal(a, b, err_msg=f"{key}, off {off}")
                else:
                    np.testing.assert_array_equal(got[key], want[key], err_msg=f"{key}, off {off}")
    finally:
        for (m, n), v in zip(switches, saved):
            setattr(m, n, v)


def test_a_frame_stopped_after_drawing_leaves_the_next_frame_whole(scene, stitched, monkeypatch):
    """The march map consumes the depth buffer and the occupancy (each frame leaves them cleared for the
    next); a frame that stops between its rasterisation and its march map (here an error raised after
    drawing other frames) leaves them drawn on, and the next frame clears them first: its panorama is the
    one a fresh stitcher gives."""
    rig, frames, _ = scene
    st, want = stitched
    other = [np.ascontiguousarray(np.roll(f, 7, axis=1)) for f in frames]
    draw = stitch.launch_rasterise

    def draw_then_fail(*args, **kwargs):
        draw(*args, **kwargs)
        raise RuntimeError("stopped after drawing")

    monkeypatch.setattr(stitch, "launch_rasterise", draw_then_fail)
    with pytest.raises(RuntimeError, match="stopped after drawing"):
        st.stitch_numpy(other)
    assert (st.depth_buffer.numpy() < np.float32(stitch.FAR_SENTINEL)).mean() > 0.2  # left drawn on
    monkeypatch.setattr(stitch, "launch_rasterise", draw)
    got = st.stitch_numpy(frames)
    for key in ("distance", "rgb", "points", "measured"):
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
