"""Synthetic scenes and the ``uw360 synth`` output: board corners against OpenCV and a float64 reference
render, scene facts (beam angle, distances), poses, the output layout and the manifest."""

from __future__ import annotations

import argparse
import json
import math

import cv2
import numpy as np
import pytest
from scipy.special import erfinv

from pipeline.errors import FormatError, Uw360Error
from pipeline.rig import Camera, Rig, load_rig
from pipeline.synth import command, render, scenes
from tests.reference import housing_ref, lens_ref

CORNER_TOL_PX = 0.1  # the bound: detected corners against projected ground truth
BOARD_SIZE = (640, 480)


def _board_pose(scene, cam, tilt_x_deg, tilt_y_deg, roll_deg, offset, distance):
    """T_world_rig that puts the pattern's centre at (offset, distance) in the camera frame, tilted."""
    spec = scene.board
    R = scenes.rotation_x(math.radians(tilt_x_deg)) @ scenes.rotation_y(math.radians(tilt_y_deg)) @ \
        scenes.rotation_z(math.radians(roll_deg))
    t = np.array([offset[0], offset[1], distance]) - R @ spec.corners_board().mean(axis=0)
    T_world_cam = spec.T_world_board @ np.linalg.inv(scenes.pose(R, t))
    return T_world_cam @ np.linalg.inv(cam.T_rig_cam)


# Two board cameras: the fukushima camera (pinhole in its acrylic cylinder, in water) with the board's
# poses, and a Double Sphere fisheye in air (the GoPro-like published set, REFERENCE.md section 5).
BOARD_CASES = {
    "fukushima-housed": dict(rig="fukushima", water="clear", supersample=4, psf=0.0, distance=0.9,
                             poses=[(20.0, -15.0, 10.0, (0.0, 0.0)), (-10.0, 20.0, -15.0, (0.05, -0.03))]),
    "ds-fisheye-air": dict(rig="ds", water="none", supersample=8, psf=0.6, distance=0.45,
                           poses=[(8.0, -7.0, 10.0, (0.0, 0.0)), (-3.0, 12.0, -15.0, (0.03, 0.02))]),
}


def _board_rig(name):
    if name == "fukushima":
        return render.resize_rig(load_rig("fukushima"), *BOARD_SIZE)
    cam = Camera("ds", [878.0, 878.0, 999.5, 749.5, 0.0, 0.57], 2000, 1500, name="cam0", fov_deg=190.0)
    return render.resize_rig(Rig([cam], name="fisheye"), *BOARD_SIZE)


@pytest.fixture(scope="module", params=tuple(BOARD_CASES))
def board_views(request):
    """Rendered board views of one case: (case, scene, camera, settings, [(T_world_rig, CameraFrame)])."""
    case = BOARD_CASES[request.param]
    rig, masks = _board_rig(case["rig"])
    scene = scenes.board(backdrop="plain")
    settings = render.SynthSettings(supersample=case["supersample"], psf_sigma=case["psf"], water=case["water"],
                                    ambient=1.0)
    renderer = render.SceneRenderer(scene, rig, settings, device="cpu", masks=masks).build()
    cam = rig.cameras[0]
    views = []
    for tx, ty, roll, off in case["poses"]:
        T = _board_pose(scene, cam, tx, ty, roll, off, case["distance"])
        views.append((T, renderer.render_cameras(T, 0)[0]))
    return request.param, scene, cam, settings, views


def _projected_corners(scene, cam, T_world_rig):
    T_cam_world = np.linalg.inv(T_world_rig @ cam.T_rig_cam)
    X = scene.board.corners_world()
    uv, ok = cam.project(X @ T_cam_world[:3, :3].T + T_cam_world[:3, 3])
    return uv, ok


def _refine(gray, corners, cols, rows):
    """cv2.cornerSubPix at each SB corner with a window of 0.3 x the local corner spacing (2 to 7 px)."""
    g = corners.reshape(rows, cols, 2)
    spacing = np.full((rows, cols), np.inf)
    dx = np.linalg.norm(np.diff(g, axis=1), axis=2)
    dy = np.linalg.norm(np.diff(g, axis=0), axis=2)
    spacing[:, :-1] = np.minimum(spacing[:, :-1], dx)
    spacing[:, 1:] = np.minimum(spacing[:, 1:], dx)
    spacing[:-1] = np.minimum(spacing[:-1], dy)
    spacing[1:] = np.minimum(spacing[1:], dy)
    img = gray.astype(np.float32)
    out = np.empty_like(g)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    for r in range(rows):
        for c in range(cols):
            w = int(np.clip(np.floor(0.3 * spacing[r, c]), 2, 7))
            out[r, c] = cv2.cornerSubPix(img, g[r, c].reshape(1, 1, 2).astype(np.float32), (w, w), (-1, -1),
                                         criteria).reshape(2)
    return out.reshape(-1, 2)


def test_board_corners_detected_by_opencv_match_the_projected_corners(board_views):
    """The renderer and Camera.project agree: OpenCV finds every inner corner within 0.1 px of the
    projection of its ground-truth position.

    The housed pinhole images are detected with findChessboardCornersSB alone. On the fisheye, SB's own
    model is biased by the strong distortion (0.1 to 0.4 px measured on these renders, while the pixels
    equal a float64 reference render, see the next test), so its corners are refined with cv2.cornerSubPix;
    that fisheye is rendered with a Gaussian optical blur (sigma 0.6 px, 8 x 8 samples), without which
    sub-pixel detectors show their pixel-locking bias of about 0.05-0.15 px on hard pixel-box edges.
    """
    name, scene, cam, settings, views = board_views
    spec = scene.board
    for T, view in views:
        gray = cv2.cvtColor(render.to_png8(view.image), cv2.COLOR_BGR2GRAY)
        found, corners = cv2.findChessboardCornersSB(gray, (spec.cols, spec.rows),
                                                     flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        assert found, f"{name}: OpenCV did not find the board"
        corners = corners.reshape(-1, 2).astype(np.float64)
        if name.startswith("ds"):
            corners = _refine(gray, corners, spec.cols, spec.rows)
        uv, ok = _projected_corners(scene, cam, T)
        assert ok.all()
        err = np.linalg.norm(corners[:, None, :] - uv[None], axis=2)
        nearest = err.argmin(axis=1)
        assert len(set(nearest)) == len(uv), "each detection must match its own corner"
        assert err.min(axis=1).max() <= CORNER_TOL_PX, f"{name}: worst corner {err.min(axis=1).max():.3f} px"


def _reference_patch(scene, cam, settings, T_world_rig, rows, cols):
    """Float64 NumPy render of the board over pixel rows x cols: the same sub-pixel pattern, rays from
    lens_ref and housing_ref, the analytic checker, the water model per sample. Returns (image (h, w) of
    the first channel, mask of pixels whose samples all land on the pattern)."""
    S = settings.supersample
    i, j = np.meshgrid(np.arange(S), np.arange(S), indexing="xy")
    x = (i + (j + 0.5) / S) / S
    y = (j + (i + 0.5) / S) / S
    if settings.psf_sigma > 0:
        ox, oy = (math.sqrt(2) * settings.psf_sigma * erfinv(2 * a - 1) for a in (x, y))
    else:
        ox, oy = x - 0.5, y - 0.5
    R, C = np.meshgrid(rows, cols, indexing="ij")
    U = C[..., None] + ox.ravel()
    V = R[..., None] + oy.ravel()
    uv = np.stack([U.ravel(), V.ravel()], axis=1)
    d_air, ok = lens_ref.unproject(cam.model, cam.params, uv)
    if cam.housing is None:
        o, d = np.zeros_like(d_air), d_air
    else:
        h = cam.housing
        o, d, ok2 = housing_ref.trace(h.shape, {"thickness": h.thickness, "inner_radius": h.inner_radius},
                                      h.T_housing_cam, h.n_air, h.n_housing, h.n_water, d_air)
        ok &= ok2
    spec = scene.board
    T_board_cam = np.linalg.inv(spec.T_world_board) @ T_world_rig @ cam.T_rig_cam
    ob = o @ T_board_cam[:3, :3].T + T_board_cam[:3, 3]
    db = d @ T_board_cam[:3, :3].T
    s = -ob[:, 2] / db[:, 2]
    P = ob + s[:, None] * db
    bx, by = P[:, 0] / spec.square, P[:, 1] / spec.square
    on_pattern = ok & (s > 0) & (bx > -1) & (by > -1) & (bx < spec.cols) & (by < spec.rows)
    dark = ((np.floor(bx).astype(int) + np.floor(by).astype(int)) & 1) == 0
    J = np.where(dark, scenes.BOARD_DARK[0], scenes.BOARD_LIGHT[0])
    w = render.WATER_TYPES[settings.water]
    if w is not None:
        e = np.exp(-w["beta"][0] * s)
        J = J * e + w["backscatter"][0] * (1 - e)
    shape = R.shape + (S * S,)
    return J.reshape(shape).mean(axis=-1), on_pattern.reshape(shape).all(axis=-1)


def test_board_pixels_equal_a_float64_reference_render(board_views):
    """Around the board's central corner, every pixel equals an independent float64 render (up to a rare
    sample that lands within float32 rounding of a square's edge and flips colour)."""
    name, scene, cam, settings, views = board_views
    T, view = views[0]
    uv, _ = _projected_corners(scene, cam, T)
    centre = np.round(uv[len(uv) // 2 + scene.board.cols // 2]).astype(int)
    rows = np.arange(centre[1] - 30, centre[1] + 30)
    cols = np.arange(centre[0] - 30, centre[0] + 30)
    ref, on = _reference_patch(scene, cam, settings, T, rows, cols)
    got = view.image[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1, 0].astype(np.float64)
    assert on.mean() > 0.9
    diff = np.abs(ref - got)[on]
    one_sample = (scenes.BOARD_LIGHT[0] - scenes.BOARD_DARK[0]) / settings.supersample ** 2
    assert diff.max() <= one_sample + 1e-4
    assert (diff > 1e-4).mean() < 0.005


# -------------------------------------------------------------------------------------------- scenes


def test_pcv_beam_angle_measured_from_rendered_points():
    """The ground-truth points of the two beams, fitted with lines, meet at the configured angle."""
    angle = 75.0
    scene = scenes.pcv(beam_angle_deg=angle)
    assert scene.facts["beam_angle_deg"] == angle
    a, b = (np.array(scene.facts[k]) for k in ("beam_a_direction", "beam_b_direction"))
    assert math.degrees(math.acos(a @ b)) == pytest.approx(angle, abs=1e-9)
    rig, masks = render.resize_rig(load_rig("fukushima"), 320, 240)
    settings = render.SynthSettings(supersample=1, water="none", ambient=1.0)
    view = render.SceneRenderer(scene, rig, settings, masks=masks).build().render_cameras(np.eye(4))[0]
    ids = {o["name"]: o["material"] for o in scene.objects}
    Pw = view.points.reshape(-1, 3).astype(np.float64) @ view.T_world_cam[:3, :3].T + view.T_world_cam[:3, 3]
    # Lines through each beam's front face (the plane of the axes less half a section), away from the
    # vertex where the two boxes overlap.
    front_z = scene.facts["beam_plane_z_m"] - scene.facts["beam_section_m"][0] / 2
    vertex = np.array(scene.facts["beam_vertex_m"])
    dirs = []
    for beam in ("beam_a", "beam_b"):
        P = Pw[view.material.ravel() == ids[beam]]
        P = P[(np.abs(P[:, 2] - front_z) < 1e-3) & (np.linalg.norm(P - vertex, axis=1) > 0.15)]
        assert len(P) > 500, f"{beam} is not in view"
        _, _, Vt = np.linalg.svd(P - P.mean(axis=0), full_matrices=False)
        dirs.append(Vt[0])
    measured = math.degrees(math.acos(abs(dirs[0] @ dirs[1])))
    assert measured == pytest.approx(angle, abs=0.5)
    with pytest.raises(Uw360Error, match="beam angle"):
        scenes.pcv(beam_angle_deg=5.0)


def test_tank_objects_lie_between_half_a_metre_and_ten_metres():
    scene = scenes.tank()
    d = [o["distance_from_origin_m"] for o in scene.objects]
    assert min(d) >= 0.5 and max(d) <= 10.0
    assert len({o["material"] for o in scene.objects}) == len(scene.objects)
    assert {"near_sphere", "pillar", "floor_pipe"} <= {o["name"] for o in scene.objects}
    poses = scenes.default_poses(scene, None, 3)
    np.testing.assert_array_equal(poses[0], np.eye(4))
    np.testing.assert_allclose(poses[-1][:3, 3], [0.0, 0.0, scenes.TANK_PATH_LENGTH_M])
    yaw = math.degrees(math.atan2(poses[-1][0, 2], poses[-1][0, 0]))
    assert yaw == pytest.approx(scenes.TANK_PATH_YAW_DEG)


def test_mesh_builders_orient_solids_outwards():
    b = scenes.SceneBuilder("t")
    m = scenes.Material("solid")
    b.box("box", (1.0, 2.0, 3.0), (0.4, 0.6, 0.8), m, R=scenes.rotation_y(0.3))
    b.cylinder("pipe", (0.0, 0.0, 0.0), (1.0, 1.0, 0.0), 0.2, m, segments=16)
    b.sphere_mesh("ball", (0.0, -1.0, 0.0), 0.5, m, n_lon=12, n_lat=6)
    b.beam("beam", (0.0, 0.0, 2.0), (1.0, 0.0, 0.0), 1.0, 0.1, 0.2, (0.0, 0.0, -1.0), m)
    sc = b.build({})
    for o in sc.objects:
        f0, f1 = o["faces"]
        tri = sc.vertices[sc.faces[f0:f1]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        centroid = sc.vertices[np.unique(sc.faces[f0:f1])].mean(axis=0)
        outward = np.einsum("ij,ij->i", n, tri.mean(axis=1) - centroid)
        assert np.all(outward > 0), o["name"]
        # Closed: every edge is shared by exactly two faces, in opposite directions.
        edges = np.concatenate([sc.faces[f0:f1][:, [0, 1]], sc.faces[f0:f1][:, [1, 2]], sc.faces[f0:f1][:, [2, 0]]])
        assert len({tuple(e) for e in edges}) == len(edges)
        assert {tuple(e) for e in edges} == {tuple(e[::-1]) for e in edges}, o["name"]


def test_random_board_poses_show_the_whole_board_to_each_camera():
    rig, _ = render.resize_rig(load_rig("uwa360"), 320, 240)
    scene = scenes.board()
    poses = scenes.board_poses(scene, rig, 4, seed=3)
    again = scenes.board_poses(scene, rig, 4, seed=3)
    for i, (T, T2) in enumerate(zip(poses, again)):
        np.testing.assert_array_equal(T, T2)
        cam = rig.cameras[i % 4]
        uv, ok = _projected_corners(scene, cam, T)
        assert ok.all() and (uv >= 0).all() and (uv[:, 0] <= cam.width - 1).all() and (uv[:, 1] <= cam.height - 1).all()
    assert not np.allclose(poses[0], scenes.board_poses(scene, rig, 1, seed=4)[0])


@pytest.mark.parametrize("preset", ("uwa360", "fukushima"))
def test_resize_rig_maps_pixels_by_the_size_ratio(preset, rng):
    rig = load_rig(preset)
    small, masks = render.resize_rig(rig, 404, 300)
    for cam, cam2 in zip(rig.cameras, small.cameras):
        P = rng.uniform(-1, 1, (200, 3)) + [0.0, 0.0, 2.5]
        uv, ok = cam.project(P)
        uv2, ok2 = cam2.project(P)
        s = np.array([404 / cam.width, 300 / cam.height])
        both = ok & ok2 & np.all(uv * s < [400, 296], axis=1)
        assert both.sum() > 50
        np.testing.assert_allclose(uv2[both], (uv[both] + 0.5) * s - 0.5, rtol=0, atol=1e-6)
    assert masks == [None] * len(rig.cameras)


# ------------------------------------------------------------------------------------------- command


def _parse(argv):
    parser = argparse.ArgumentParser(prog="uw360")
    command.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["synth", *argv])


@pytest.fixture(scope="module")
def pcv_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "pcv"
    args = _parse(["--scene", "pcv", "--rig", "fukushima", "--frames", "2", "--size", "160x120", "--out", str(out),
                   "--supersample", "1", "--panorama", "64x32", "--device", "cpu", "--quiet", "--noise",
                   "--vignetting"])
    assert command.run(args) == 0
    return out, args


def test_synth_writes_the_documented_layout(pcv_run):
    out, _ = pcv_run
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["frames"] == 2 and manifest["scene"]["name"] == "pcv"
    assert manifest["scene"]["facts"]["beam_angle_deg"] == scenes.DEFAULT_BEAM_ANGLE_DEG
    assert manifest["settings"]["water"]["type"] == "coastal" and manifest["settings"]["noise"] is not None
    assert manifest["rig"]["basalt"] is None and manifest["rig"]["basalt_notes"], "a distorted pinhole has no Basalt form"
    for f in ("rig.json", "cam0/mask.png", "cam0/000000.png", "cam0/000001.png", "gt/poses.json", "gt/scene.json",
              "gt/cam0/000001_distance.npy", "gt/cam0/000001_distance.png", "gt/cam0/000001_points.npy",
              "gt/cam0/000001_valid.png", "gt/cam0/000001_object.png", "gt/panorama/000001.png",
              "gt/panorama/000001_distance.npy", "gt/panorama/000001_valid.png"):
        assert (out / f).is_file(), f
    img = cv2.imread(str(out / "cam0/000000.png"))
    assert img.shape == (120, 160, 3) and img.std() > 5
    mask = cv2.imread(str(out / "cam0/mask.png"), cv2.IMREAD_UNCHANGED)
    valid = cv2.imread(str(out / "gt/cam0/000000_valid.png"), cv2.IMREAD_UNCHANGED) > 0
    dist = np.load(out / "gt/cam0/000000_distance.npy")
    assert dist.dtype == np.float32 and dist.shape == (120, 160)
    assert set(np.unique(mask)) <= {0, 255} and np.all(mask[valid] == 255)
    assert np.all(dist[valid] > 0) and np.all(dist[~valid] == 0)
    assert np.all(img[mask == 0] == 0)
    pano = np.load(out / "gt/panorama/000000_distance.npy")
    assert pano.shape == (32, 64) and np.all(pano > 0)


def test_synth_ground_truth_is_consistent_with_the_written_rig(pcv_run):
    """Points = water-ray origin + distance * direction of the rig written to rig.json, and the poses
    compose as T_world_cam = T_world_rig @ T_rig_cam."""
    out, _ = pcv_run
    rig = load_rig(out / "rig.json")
    cam = rig.cameras[0]
    assert cam.mask is not None and cam.housing is not None and (cam.width, cam.height) == (160, 120)
    dist = np.load(out / "gt/cam0/000000_distance.npy")
    pts = np.load(out / "gt/cam0/000000_points.npy")
    valid = dist > 0
    rows, cols = np.nonzero(valid)
    o, d, ok = cam.unproject(np.stack([cols, rows], axis=1).astype(np.float64))
    assert ok.all()
    np.testing.assert_allclose(pts[valid], o + dist[valid][:, None] * d, rtol=0, atol=1e-4)
    poses = json.loads((out / "gt/poses.json").read_text())["frames"]
    for f in poses:
        np.testing.assert_allclose(np.array(f["T_world_cam"]["cam0"]), np.array(f["T_world_rig"]) @ cam.T_rig_cam,
                                   atol=1e-12)
    # Frame 0's surface points, moved into frame 1's camera, lie on frame 1's surfaces.
    T0, T1 = (np.array(f["T_world_cam"]["cam0"]) for f in poses)
    X = pts[valid].astype(np.float64) @ T0[:3, :3].T + T0[:3, 3]
    T1_inv = np.linalg.inv(T1)
    P1 = X @ T1_inv[:3, :3].T + T1_inv[:3, 3]
    uv1, ok1 = cam.project(P1)
    pts1 = np.load(out / "gt/cam0/000001_points.npy")
    c1, r1 = np.round(uv1[ok1]).astype(int).T
    sel = np.load(out / "gt/cam0/000001_distance.npy")[r1, c1] > 0
    gap = np.linalg.norm(pts1[r1, c1][sel] - P1[ok1][sel], axis=1)
    assert sel.sum() > 1000 and np.median(gap) < 0.01
    assert not np.allclose(T0, T1)


def test_synth_refuses_to_overwrite_without_the_flag(pcv_run, tmp_path):
    out, args = pcv_run
    with pytest.raises(FormatError, match="--overwrite"):
        command.run(args)
    small = tmp_path / "o"
    small.mkdir()
    (small / "keep.txt").write_text("mine")
    argv = ["--scene", "board", "--rig", "fukushima", "--size", "96x72", "--out", str(small), "--supersample", "1",
            "--panorama", "none", "--device", "cpu", "--quiet", "--no-points", "--board", "7x5"]
    with pytest.raises(FormatError):
        command.run(_parse(argv))
    assert command.run(_parse([*argv, "--overwrite"])) == 0
    assert (small / "keep.txt").read_text() == "mine"
    corners = json.loads((small / "gt/corners.json").read_text())
    cam = corners["frames"][0]["cameras"]["cam0"]
    assert cam["visible"] == 35 and len(corners["corners_world"]) == 35
    assert not (small / "gt/cam0/000000_points.npy").exists() and not (small / "gt/panorama").exists()


def test_synth_uwa360_tank_writes_basalt_and_a_panorama(tmp_path):
    out = tmp_path / "tank"
    manifest = render.synthesize(scenes.tank(), render.resize_rig(load_rig("uwa360"), 96, 72)[0], [np.eye(4)], out,
                                 render.SynthSettings(supersample=1), panorama_size=(96, 48), progress=False)
    assert manifest["rig"]["basalt"] == "rig_basalt.json"
    basalt = load_rig(out / "rig_basalt.json")
    assert len(basalt) == 4 and basalt.cameras[0].model == "ts"
    pano = np.load(out / "gt/panorama/000000_distance.npy")
    assert np.all(pano >= 0.5 - 0.02) and pano.max() <= 10.0
    for i in range(4):
        assert (cv2.imread(str(out / f"cam{i}/mask.png"), cv2.IMREAD_UNCHANGED) > 0).mean() > 0.3


def test_load_poses_accepts_the_documented_forms(tmp_path):
    T = np.eye(4)
    T[:3, 3] = (0.1, 0.2, 0.3)
    for i, doc in enumerate(([T.tolist()], {"T_world_rig": [T.tolist()]}, {"frames": [{"T_world_rig": T.tolist()}]})):
        p = tmp_path / f"p{i}.json"
        p.write_text(json.dumps(doc))
        np.testing.assert_array_equal(command.load_poses(p)[0], T)
    bad = tmp_path / "bad.json"
    for doc in ([], [[1, 2, 3]], [(2 * np.eye(4)).tolist()]):
        bad.write_text(json.dumps(doc))
        with pytest.raises(FormatError, match="bad.json"):
            command.load_poses(bad)
    with pytest.raises(FormatError, match="no such file"):
        command.load_poses(tmp_path / "missing.json")


def test_synth_help_lists_every_option():
    parser = argparse.ArgumentParser(prog="uw360")
    p = command.add_parser(parser.add_subparsers(dest="command"))
    text = p.format_help()
    for opt in ("--scene", "--rig", "--frames", "--size", "--out", "--supersample", "--water", "--noise",
                "--vignetting", "--seed", "--overwrite", "--poses", "--panorama", "--beam-angle", "--psf"):
        assert opt in text
