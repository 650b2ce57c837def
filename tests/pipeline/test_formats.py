"""Calibration file formats and rig presets: fixtures, round trips, error messages, preset geometry."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from pipeline import formats, presets
from pipeline.errors import CalibrationError, FormatError
from pipeline.rig import Camera, Housing, Rig, load_rig

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
BASALT = FIXTURES / "basalt_ds_stereo.json"
KALIBR = FIXTURES / "kalibr_camchain.yaml"
TSCM = FIXTURES / "opencv_tscm.yaml"

TOL = 1e-12


def assert_rigs_equal(a: Rig, b: Rig, housings: bool = True, names: bool = True) -> None:
    assert len(a) == len(b)
    for ca, cb in zip(a.cameras, b.cameras):
        assert ca.model == cb.model
        np.testing.assert_allclose(cb.params, ca.params, rtol=TOL, atol=TOL)
        assert (ca.width, ca.height) == (cb.width, cb.height)
        np.testing.assert_allclose(cb.T_rig_cam, ca.T_rig_cam, rtol=0, atol=TOL)
        if names:
            assert ca.name == cb.name
        if housings:
            assert (ca.housing is None) == (cb.housing is None)
            if ca.housing is not None:
                ha, hb = ca.housing, cb.housing
                assert ha.shape == hb.shape
                for key in ("thickness", "distance", "inner_radius", "n_air", "n_housing", "n_water"):
                    va, vb = getattr(ha, key), getattr(hb, key)
                    assert (va is None and vb is None) or abs(va - vb) <= TOL, key
                np.testing.assert_allclose(hb.T_housing_cam, ha.T_housing_cam, rtol=0, atol=TOL)


def expect_error(path: Path, *fragments: str, exc=FormatError):
    """Load path; the error must name the file and contain every fragment."""
    with pytest.raises(exc) as info:
        formats.load(path)
    message = str(info.value)
    assert path.name in message, message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    return info.value


def pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


# ----------------------------------------------------------------------------------------- fixtures


def test_read_basalt_fixture():
    rig = formats.load(BASALT)
    assert [c.name for c in rig] == ["cam0", "cam1"] and rig.source == str(BASALT)
    cam0, cam1 = rig.cameras
    assert cam0.model == cam1.model == "ds"
    np.testing.assert_array_equal(cam0.params, [402.5, 400.0, 505.0, 509.0, -0.075347, 0.743925])
    np.testing.assert_array_equal(cam1.params, [313.0, 313.0, 640.0, 512.0, -0.18, 0.59])
    assert (cam0.width, cam0.height, cam1.width, cam1.height) == (1024, 1024, 1280, 1024)
    # T_imu_cam maps camera into IMU (= rig) coordinates, metres; quaternion (qx, qy, qz, qw), Hamilton.
    p0 = [0.04548094812071685, -0.07145370002838907, -0.04631542844491925]
    np.testing.assert_array_equal(cam0.T_rig_cam[:3, 3], p0)
    R0 = Rotation.from_quat([0.0036578751974080635, -0.00720291024407129, 0.011108165675858324, 0.9999056688950082])
    np.testing.assert_allclose(cam0.T_rig_cam[:3, :3], R0.as_matrix(), atol=1e-15)
    # cam1: 90 deg about z, so the camera's x axis is the rig's +y and its y axis the rig's -x.
    np.testing.assert_allclose(cam1.T_rig_cam[:3, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(cam1.T_rig_cam[:3, 1], [-1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(cam1.T_rig_cam[:3, 3], [-0.05, 0.06, 0.001], atol=0)
    assert cam0.housing is None and cam0.fov_deg is None


def test_read_kalibr_fixture():
    rig = formats.load(KALIBR)
    cam0, cam1 = rig.cameras
    # ds intrinsics are [xi, alpha, fu, fv, pu, pv] in Kalibr, [fx, fy, cx, cy, xi, alpha] in uw360.
    assert cam0.model == "ds"
    np.testing.assert_array_equal(cam0.params, [313.0, 313.0, 640.0, 512.0, -0.18, 0.59])
    # pinhole + radtan [k1, k2, r1, r2] -> uw360 pinhole with k3 = 0.
    assert cam1.model == "pinhole"
    np.testing.assert_array_equal(cam1.params, [1057.0, 1057.0, 639.5, 479.5, -0.05, 0.01, 0.00021, -0.000135, 0.0])
    assert (cam1.width, cam1.height) == (1280, 960)
    # The rig frame is cam0's; T_cn_cnm1 maps cam0 into cam1, so T_rig_cam1 is its inverse.
    np.testing.assert_array_equal(cam0.T_rig_cam, np.eye(4))
    T_c1_c0 = np.array(yaml.safe_load(KALIBR.read_text())["cam1"]["T_cn_cnm1"])
    np.testing.assert_allclose(T_c1_c0 @ cam1.T_rig_cam, np.eye(4), atol=1e-15)
    # cam1's centre in cam0's frame is -R^T t: about 11 cm along cam0's +x.
    np.testing.assert_allclose(cam1.T_rig_cam[:3, 3], -T_c1_c0[:3, :3].T @ T_c1_c0[:3, 3], atol=1e-15)
    assert 0.10 < cam1.T_rig_cam[0, 3] < 0.12


def test_read_opencv_tscm_fixture():
    rig = formats.load(TSCM)
    assert len(rig) == 4 and all(c.model == "ts" for c in rig)
    np.testing.assert_array_equal(rig[0].params, [431.296, 430.775, 646.530, 521.205, -0.27126, -0.08786, 0.56023])
    np.testing.assert_array_equal(rig[3].params, [429.843, 429.301, 650.112, 517.893, -0.26038, -0.08412, 0.55976])
    assert all((c.width, c.height) == (1280, 1080) for c in rig)  # the file's width/height nodes
    np.testing.assert_array_equal(rig[0].T_rig_cam, np.eye(4))
    # Millimetres in the file, metres in the rig.
    np.testing.assert_allclose(rig[1].T_rig_cam[:3, 3], np.array([1.2134, -0.4127, -80.2981]) * 1e-3, rtol=1e-15)
    np.testing.assert_allclose(rig[2].T_rig_cam[:3, 3], np.array([-40.1172, 60.2245, -40.0513]) * 1e-3, rtol=1e-15)
    # TwcN is camera-to-world: cam2 looks along world -x, cam3 along +x, cam1 along -z.
    assert rig[2].T_rig_cam[0, 2] < -0.9999 and rig[3].T_rig_cam[0, 2] > 0.9999 and rig[1].T_rig_cam[2, 2] < -0.9999


def test_tscm_resolution_argument(tmp_path):
    text = TSCM.read_text().replace("width: 1280\nheight: 1080\n", "")
    path = tmp_path / "no_size.yaml"
    path.write_text(text)
    rig = formats.load(path, resolution=(1280, 1080))
    assert all((c.width, c.height) == (1280, 1080) for c in rig)
    expect_error(path, "image size unknown", "resolution=")
    with pytest.raises(FormatError, match="disagrees"):
        formats.load(TSCM, resolution=(2560, 2160))  # the mosaic's size, not one camera's
    with pytest.raises(FormatError, match="TSCM files only"):
        formats.load(BASALT, resolution=(1024, 1024))


def test_detects_format_from_content(tmp_path):
    for source in (BASALT, KALIBR, TSCM):
        path = tmp_path / (source.stem + ".calib")
        path.write_text(source.read_text())
        assert_rigs_equal(formats.load(source), formats.load(path))
    native = tmp_path / "rig.yaml"  # native JSON under a misleading extension
    formats.save_native(presets.make("fukushima"), native)
    assert formats.load(native)[0].housing is not None


# -------------------------------------------------------------------------------------- round trips


def test_basalt_round_trip(tmp_path):
    rig = formats.load(BASALT)
    out = tmp_path / "basalt.json"
    formats.save_basalt(rig, out)
    doc = json.loads(out.read_text())["value0"]
    assert doc["intrinsics"][0]["camera_type"] == "ds" and "calib_accel_bias" in doc
    assert_rigs_equal(rig, formats.load(out))


def test_basalt_round_trip_kb4_pinhole_ts(tmp_path):
    cameras = [
        Camera("kb4", np.array([860.0, 861.0, 999.5, 749.5, 0.02, -0.01, 0.003, -0.0005]), 2000, 1500,
               pose([0.1, -0.2, 0.3], [0.01, 0.02, 0.03]), name="cam0"),
        Camera("pinhole", np.array([1297.37, 1297.37, 959.5, 539.5, 0, 0, 0, 0, 0]), 1920, 1080,
               pose([3.0, 0.1, 0.0], [-0.2, 0.0, 0.1]), name="cam1"),  # rotation near pi
        Camera("ts", np.array([621.2, 621.0, 1013.5, 759.5, -0.27, -0.088, 0.56]), 2028, 1520,
               pose([0.0, -1.5, 0.2], [0.0, 0.03, -0.04]), name="cam2"),
    ]
    rig = Rig(cameras)
    out = tmp_path / "basalt.json"
    with pytest.warns(UserWarning, match="'ts'.*extension"):
        formats.save_basalt(rig, out)
    types = [i["camera_type"] for i in json.loads(out.read_text())["value0"]["intrinsics"]]
    assert types == ["kb4", "pinhole", "ts"]
    assert_rigs_equal(rig, formats.load(out))


def test_kalibr_round_trip(tmp_path):
    rig = formats.load(KALIBR)
    out = tmp_path / "camchain.yaml"
    formats.save_kalibr(rig, out)
    assert "T_cam_imu" not in out.read_text()  # cam0 is the rig origin: a plain camchain
    assert_rigs_equal(rig, formats.load(out))


def test_kalibr_chaining_three_cameras(tmp_path):
    rng = np.random.default_rng(7)
    cameras = [Camera("ds", np.array([313.0, 313.0, 640.0, 512.0, -0.18, 0.59]), 1280, 1024, np.eye(4), name="cam0")]
    for i in (1, 2):
        cameras.append(Camera("kb4", np.array([480.0, 480.0, 1013.5, 759.5, 0.01, -0.002, 0.0, 0.0]), 2028, 1520,
                              pose(rng.normal(size=3), rng.normal(scale=0.1, size=3)), name=f"cam{i}"))
    rig = Rig(cameras)
    out = tmp_path / "camchain.yaml"
    formats.save_kalibr(rig, out)
    doc = yaml.safe_load(out.read_text())
    for n in (1, 2):
        # T_cn_cnm1 maps a point of camera n-1 into camera n.
        point_prev = np.array([0.3, -0.2, 1.5, 1.0])
        point_rig = cameras[n - 1].T_rig_cam @ point_prev
        point_n = np.linalg.solve(cameras[n].T_rig_cam, point_rig)
        np.testing.assert_allclose(np.array(doc[f"cam{n}"]["T_cn_cnm1"]) @ point_prev, point_n, atol=1e-14)
    assert doc["cam2"]["distortion_model"] == "equidistant"
    assert_rigs_equal(rig, formats.load(out), names=False)


def test_kalibr_round_trip_rig_frame_off_cam0(tmp_path):
    rig = Rig([Camera("ds", np.array([313.0, 313.0, 640.0, 512.0, -0.18, 0.59]), 1280, 1024,
                      pose([0.0, 0.0, 0.5], [0.05, 0.0, 0.0]), name=f"cam{i}") for i in range(1)]
              + [Camera("pinhole", np.array([1057.0, 1057.0, 639.5, 479.5, -0.05, 0.01, 0.0, 0.0, 0.0]), 1280, 960,
                        pose([0.0, 2.0, 0.0], [-0.05, 0.0, 0.01]), name="cam1")])
    out = tmp_path / "camchain-imucam.yaml"
    formats.save_kalibr(rig, out)
    assert "T_cam_imu" in out.read_text()  # the rig frame is kept as Kalibr's IMU frame
    assert_rigs_equal(rig, formats.load(out))
    # An inconsistent chain is reported.
    doc = yaml.safe_load(out.read_text())
    doc["cam1"]["T_cn_cnm1"][0][3] += 0.01
    bad = tmp_path / "inconsistent.yaml"
    bad.write_text(yaml.safe_dump(doc, default_flow_style=None))
    expect_error(bad, "cam1", "T_cam_imu and T_cn_cnm1", "disagree")


def test_opencv_tscm_round_trip(tmp_path):
    rig = formats.load(TSCM)
    out = tmp_path / "tscm.yaml"
    formats.save_opencv_tscm(rig, out)
    assert out.read_text().startswith("%YAML:1.0")
    assert_rigs_equal(rig, formats.load(out))


def test_opencv_tscm_round_trip_uwa360_drops_housing(tmp_path):
    rig = presets.make("uwa360")
    out = tmp_path / "uwa360.yaml"
    with pytest.warns(UserWarning, match="housing"):
        formats.save_opencv_tscm(rig, out)
    back = formats.load(out)
    assert_rigs_equal(rig, back, housings=False)
    assert all(c.housing is None for c in back)


def test_native_round_trip_with_housings(tmp_path):
    for name in presets.PRESETS:
        rig = presets.make(name)
        out = tmp_path / f"{name}.json"
        rig.save(out)
        doc = json.loads(out.read_text())
        assert doc["uw360_rig"] == 1 and doc["name"] == name
        back = load_rig(out)
        assert_rigs_equal(rig, back)
        assert [c.fov_deg for c in back] == [c.fov_deg for c in rig]
        assert back.source == str(out)


def test_native_mask_paths_relative_to_file(tmp_path):
    rig = presets.make("fukushima")
    rig.cameras[0].mask = str(tmp_path / "masks" / "cam0.png")
    out = tmp_path / "rig.json"
    formats.save_native(rig, out)
    assert json.loads(out.read_text())["cameras"][0]["mask"] == str(Path("masks") / "cam0.png")
    assert formats.load(out)[0].mask == str(tmp_path / "masks" / "cam0.png")


def test_housed_rig_to_basalt_and_kalibr_warns(tmp_path):
    housing = Housing("flat", 0.01, distance=0.02)
    rig = Rig([Camera("ds", np.array([313.0, 313.0, 640.0, 512.0, -0.18, 0.59]), 1280, 1024, housing=housing,
                      name="cam0")])
    with pytest.warns(UserWarning, match="no housing model.*cam0"):
        formats.save_basalt(rig, tmp_path / "b.json")
    with pytest.warns(UserWarning, match="no housing model.*cam0"):
        formats.save_kalibr(rig, tmp_path / "k.yaml")
    assert formats.load(tmp_path / "b.json")[0].housing is None


def test_save_rejects_what_a_format_cannot_hold(tmp_path):
    distorted = Rig([Camera("pinhole", np.array([1057.0, 1057.0, 639.5, 479.5, -0.05, 0.01, 0, 0, 0]), 1280, 960)])
    with pytest.raises(FormatError, match="Basalt's pinhole has no distortion.*k1=-0.05"):
        formats.save_basalt(distorted, tmp_path / "b.json")
    with_k3 = Rig([Camera("pinhole", np.array([1057.0, 1057.0, 639.5, 479.5, 0, 0, 0, 0, 0.001]), 1280, 960)])
    with pytest.raises(FormatError, match="no k3"):
        formats.save_kalibr(with_k3, tmp_path / "k.yaml")
    with pytest.raises(FormatError, match="'ts' has no Kalibr"):
        formats.save_kalibr(formats.load(TSCM), tmp_path / "k.yaml")
    with pytest.raises(FormatError, match="Triple Sphere.*not ts: cam$"):
        formats.save_opencv_tscm(distorted, tmp_path / "t.yaml")


# ---------------------------------------------------------------------------------------- bad input


def native_doc() -> dict:
    return json.loads(json.dumps({"uw360_rig": 1, "name": "r", "cameras": [presets.make("fukushima")[0].to_dict()]}))


def write_json(tmp_path, doc, name="bad.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(doc, indent=2))
    return path


def test_malformed_files(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{\n  "uw360_rig": 1,\n  "cameras": [\n    {"model": "ds",,}\n  ]\n}\n')
    expect_error(path, "malformed JSON at line 4, column")
    path = tmp_path / "broken_camchain.yaml"
    path.write_text("cam0:\n  camera_model: ds\n  intrinsics: [-0.18, 0.59, 313.0\n  resolution: [1280, 1024]\n")
    expect_error(path, "malformed YAML at line")
    path = tmp_path / "broken_tscm.yaml"
    path.write_text("%YAML:1.0\n---\ncam0: !!opencv-matrix\n   rows: 1\n  cols: 9\n")
    expect_error(path, "malformed OpenCV YAML", "line 5")
    path = tmp_path / "empty.json"
    path.write_text("")
    expect_error(path, "empty")
    expect_error(tmp_path / "missing.json", "no such file")
    path = tmp_path / "other.json"
    path.write_text('{"cameras": []}')
    expect_error(path, "unrecognised JSON calibration", "uw360_rig", "value0")


def test_missing_keys_are_named_by_path(tmp_path):
    doc = json.loads(BASALT.read_text())
    del doc["value0"]["intrinsics"][1]["intrinsics"]["xi"]
    expect_error(write_json(tmp_path, doc), "missing key value0.intrinsics[1].intrinsics.xi")
    doc = json.loads(BASALT.read_text())
    del doc["value0"]["T_imu_cam"][0]["qw"]
    expect_error(write_json(tmp_path, doc), "missing key value0.T_imu_cam[0].qw")
    doc = json.loads(BASALT.read_text())
    doc["value0"]["resolution"].pop()
    expect_error(write_json(tmp_path, doc), "resolution 1", "must match")

    kalibr = yaml.safe_load(KALIBR.read_text())
    del kalibr["cam1"]["T_cn_cnm1"]
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump(kalibr))
    expect_error(path, "missing key cam1.T_cn_cnm1")

    doc = native_doc()
    del doc["cameras"][0]["resolution"]
    expect_error(write_json(tmp_path, doc), "missing key cameras[0].resolution")
    doc = native_doc()
    del doc["cameras"][0]["housing"]["thickness"]
    expect_error(write_json(tmp_path, doc), "missing key cameras[0].housing.thickness")
    doc = native_doc()
    del doc["cameras"][0]["params"]["k2"]
    expect_error(write_json(tmp_path, doc), "missing key cameras[0].params.k2")

    text = TSCM.read_text()
    path = tmp_path / "tscm.yaml"
    path.write_text(text[: text.index("Twc3:")])
    expect_error(path, "missing key Twc3", "millimetres")


def test_unknown_models(tmp_path):
    doc = native_doc()
    doc["cameras"][0]["model"] = "fisheye624"
    expect_error(write_json(tmp_path, doc), "cameras[0].model", "unknown lens model 'fisheye624'", "known models")
    doc = json.loads(BASALT.read_text())
    doc["value0"]["intrinsics"][0] = {"camera_type": "eucm", "intrinsics": {"fx": 1, "fy": 1, "cx": 1, "cy": 1,
                                                                             "alpha": 0.5, "beta": 1.0}}
    expect_error(write_json(tmp_path, doc), "value0.intrinsics[0].camera_type", "'eucm' is not supported")
    for model, intrinsics in (
        ("omni", [0.9, 300.0, 300.0, 640.0, 512.0]),
        ("eucm", [0.6, 1.1, 300.0, 300.0, 640.0, 512.0]),
        ("fisheye", [1.0, 2.0, 3.0, 4.0]),
    ):
        kalibr = yaml.safe_load(KALIBR.read_text())
        kalibr["cam0"].update(camera_model=model, intrinsics=intrinsics)
        path = tmp_path / f"{model}.yaml"
        path.write_text(yaml.safe_dump(kalibr))
        expect_error(path, "cam0.camera_model", f"'{model}'")
    kalibr = yaml.safe_load(KALIBR.read_text())
    kalibr["cam1"]["distortion_model"] = "fov"
    path = tmp_path / "fov.yaml"
    path.write_text(yaml.safe_dump(kalibr))
    expect_error(path, "cam1.distortion_model", "'fov' is not supported")


def test_wrong_parameter_counts(tmp_path):
    doc = native_doc()
    doc["cameras"][0]["model"] = "ds"
    doc["cameras"][0]["params"] = [313.0, 313.0, 640.0, 512.0, -0.18]
    expect_error(write_json(tmp_path, doc), "cameras[0]", "expected 6 numbers", "xi, alpha")
    doc = native_doc()
    doc["cameras"][0]["params"]["xi"] = 0.1
    expect_error(write_json(tmp_path, doc), "cameras[0].params", "unknown parameters ['xi']")
    kalibr = yaml.safe_load(KALIBR.read_text())
    kalibr["cam0"]["intrinsics"] = kalibr["cam0"]["intrinsics"][:5]
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump(kalibr))
    expect_error(path, "cam0.intrinsics", "expected 6 numbers [xi, alpha, fu, fv, pu, pv], got 5")
    kalibr = yaml.safe_load(KALIBR.read_text())
    kalibr["cam1"]["distortion_coeffs"].append(0.001)
    path.write_text(yaml.safe_dump(kalibr))
    expect_error(path, "cam1.distortion_coeffs", "expected 4 numbers")
    path = tmp_path / "tscm.yaml"
    cam3_head = "   cols: 9\n   dt: d\n   data: [ 4.2984300000000002e+02, 4.2930099999999999e+02,\n"
    assert cam3_head in TSCM.read_text()
    path.write_text(TSCM.read_text().replace(cam3_head, "   cols: 7\n   dt: d\n   data: [\n", 1))
    expect_error(path, "cam3", "1x9", "got 1x7")


def test_parameter_ranges_from_the_lens_model(tmp_path):
    doc = json.loads(BASALT.read_text())
    doc["value0"]["intrinsics"][1]["intrinsics"]["alpha"] = 1.5
    err = expect_error(write_json(tmp_path, doc), "value0.intrinsics[1]: camera 'cam1' (ds): alpha must be in")
    assert isinstance(err.__cause__, CalibrationError)
    doc = json.loads(BASALT.read_text())
    doc["value0"]["intrinsics"][0]["intrinsics"]["fx"] = "402.5"
    expect_error(write_json(tmp_path, doc), "value0.intrinsics[0].intrinsics.fx", "expected a number")


@pytest.mark.parametrize(
    "key, value, fragment",
    [
        ("inner_radius", -0.046, "inner_radius must be > 0"),
        ("thickness", -0.004, "thickness must be >= 0"),
        ("n_water", 0.0, "refractive index n_water must be > 0"),
        ("n_housing", -1.49, "refractive index n_housing must be > 0"),
        ("inner_radius", 46.0, "millimetres"),
        ("shape", "sphere", "unknown housing shape 'sphere'"),
    ],
)
def test_bad_housings(tmp_path, key, value, fragment):
    doc = native_doc()
    doc["cameras"][0]["housing"][key] = value
    err = expect_error(write_json(tmp_path, doc), "cameras[0]", fragment)
    assert err.path == str(tmp_path / "bad.json")


def test_data_class_errors_name_the_problem():
    with pytest.raises(CalibrationError, match="inner_radius must be > 0"):
        Housing("cylinder", 0.004, inner_radius=-0.046)
    with pytest.raises(CalibrationError, match="n_water must be > 0"):
        Housing("dome", 0.004, inner_radius=0.05, n_water=-1.0)
    with pytest.raises(CalibrationError, match="not a proper rotation"):
        Camera("ds", np.array([313.0, 313.0, 640.0, 512.0, -0.18, 0.59]), 1280, 1024, np.diag([1.0, 1.0, -1.0, 1.0]))


def test_non_rotation_poses(tmp_path):
    doc = native_doc()
    doc["cameras"][0]["T_rig_cam"] = (2.0 * np.eye(4)).tolist()
    expect_error(write_json(tmp_path, doc), "cameras[0]", "T_rig_cam", "not a proper rotation")
    doc = native_doc()
    doc["cameras"][0]["housing"]["T_housing_cam"][0][0] = -1.0  # a reflection
    expect_error(write_json(tmp_path, doc), "cameras[0]", "T_housing_cam", "not a proper rotation")
    kalibr = yaml.safe_load(KALIBR.read_text())
    kalibr["cam1"]["T_cn_cnm1"][0][:3] = [-v for v in kalibr["cam1"]["T_cn_cnm1"][0][:3]]
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump(kalibr))
    expect_error(path, "cam1.T_cn_cnm1", "not a proper rotation")
    doc = json.loads(BASALT.read_text())
    doc["value0"]["T_imu_cam"][1]["qw"] = 2.0
    expect_error(write_json(tmp_path, doc), "value0.T_imu_cam[1]", "norm")
    path = tmp_path / "tscm.yaml"
    path.write_text(TSCM.read_text().replace("data: [ 1., 0., 0., 0., 0., 1.", "data: [ 1., 0., 0., 0., 0., 3."))
    expect_error(path, "cam0", "not a proper rotation")


def test_rotations_rounded_in_print_are_accepted(tmp_path):
    kalibr = yaml.safe_load(KALIBR.read_text())
    kalibr["cam1"]["T_cn_cnm1"] = [[round(v, 6) for v in row] for row in kalibr["cam1"]["T_cn_cnm1"]]
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump(kalibr))
    R = formats.load(path)[1].T_rig_cam[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)


def test_units(tmp_path):
    # A TSCM file written in metres instead of millimetres.
    text = TSCM.read_text()
    for mm in ("1.2134000000000000e+00", "-4.1270000000000001e-01", "-8.0298100000000005e+01",
               "-4.0117199999999997e+01", "6.0224499999999999e+01", "-4.0051299999999998e+01",
               "3.9984600000000000e+01", "6.0103200000000001e+01", "-3.9912700000000001e+01"):
        text = text.replace(mm, repr(float(mm) * 1e-3))
    path = tmp_path / "tscm_in_metres.yaml"
    path.write_text(text)
    expect_error(path, "millimetres")
    doc = json.loads(BASALT.read_text())
    doc["value0"]["T_imu_cam"][0]["px"] = 45.48  # millimetres written as metres
    expect_error(write_json(tmp_path, doc), "value0.T_imu_cam[0]", "metres", "millimetres")


# -------------------------------------------------------------------------------------------- presets


def test_presets_listed_and_loadable():
    assert set(presets.PRESETS) == {"fukushima", "uwa360"}
    for name in presets.PRESETS:
        rig = load_rig(name)
        assert rig.source == f"preset:{name}"
    with pytest.raises(CalibrationError, match="unknown preset"):
        presets.make("nope")


def test_uwa360_layout():
    rig = presets.make("uwa360")
    assert [c.name for c in rig] == ["cam0", "cam1", "cam2", "cam3"]
    centres = {c.name: c.T_rig_cam[:3, 3] for c in rig}
    np.testing.assert_allclose(centres["cam0"], [0, -0.03, 0.04], atol=1e-15)
    np.testing.assert_allclose(centres["cam3"], [0.04, 0.03, 0], atol=1e-15)
    facing = {"cam0": [0, 0, 1], "cam1": [0, 0, -1], "cam2": [-1, 0, 0], "cam3": [1, 0, 0]}
    for c in rig:
        R = c.T_rig_cam[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_array_equal(R[:, 1], [0, 1, 0])  # camera y = rig y (down, the tube axis)
        np.testing.assert_array_equal(R[:, 2], facing[c.name])
        assert c.fov_deg == 220.0 and (c.width, c.height) == (2028, 1520)
        np.testing.assert_array_equal(c.params[2:], [1013.5, 759.5, -0.27, -0.088, 0.56])


def test_uwa360_equal_baselines():
    rig = presets.make("uwa360")
    c = [cam.T_rig_cam[:3, 3] for cam in rig]
    top_bottom = [np.linalg.norm(c[t] - c[b]) for t in (0, 1) for b in (2, 3)]
    np.testing.assert_allclose(top_bottom, top_bottom[0], rtol=1e-14)
    assert top_bottom[0] == pytest.approx(math.sqrt(0.04**2 + 0.06**2 + 0.04**2))
    assert np.linalg.norm(c[0] - c[1]) == pytest.approx(0.08)
    assert np.linalg.norm(c[2] - c[3]) == pytest.approx(0.08)


def test_uwa360_cameras_outside_each_other():
    rig = presets.make("uwa360")
    for a in rig:
        for b in rig:
            if a is b:
                continue
            # Distinct bodies, and b lies outside a's 220-degree field of view (beyond 110 deg off axis).
            b_in_a = np.linalg.solve(a.T_rig_cam, b.T_rig_cam[:, 3])[:3]
            assert np.linalg.norm(b_in_a) > 0.05
            off_axis = math.degrees(math.atan2(math.hypot(b_in_a[0], b_in_a[1]), b_in_a[2]))
            assert off_axis > a.fov_deg / 2, (a.name, b.name, off_axis)


def test_uwa360_tube_housing():
    rig = presets.make("uwa360")
    T_rig_housing = [c.T_rig_cam @ np.linalg.inv(c.housing.T_housing_cam) for c in rig]
    for T in T_rig_housing:
        np.testing.assert_allclose(T, T_rig_housing[0], atol=1e-15)  # one tube for all cameras
    R = T_rig_housing[0][:3, :3]
    np.testing.assert_allclose(R[:, 0], [0, 1, 0], atol=1e-15)  # cylinder axis (H's x) = rig y
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(T_rig_housing[0][:3, 3], 0, atol=1e-15)  # rig origin on the axis
    for c in rig:
        h = c.housing
        assert (h.shape, h.inner_radius, h.thickness, h.n_housing, h.n_water) == ("cylinder", 0.075, 0.008, 1.49, 1.333)
        x, _, z = c.T_rig_cam[:3, 3]
        assert math.hypot(x, z) < h.inner_radius  # centre inside the tube
        assert math.hypot(*h.T_housing_cam[1:3, 3]) == pytest.approx(0.04)


def test_uwa360_focal_puts_edge_ray_at_740_px():
    from uwkernels.lens import ts

    rig = presets.make("uwa360")
    f = rig[0].params[0]
    theta = math.radians(110.0)
    # Independent evaluation of the TS projection (REFERENCE.md section 1) of the unit ray at 110 deg.
    P = np.array([math.sin(theta), 0.0, math.cos(theta)])
    xi, lam, alpha = -0.27, -0.088, 0.56
    d0 = np.linalg.norm(P)
    d1 = np.linalg.norm([P[0], P[1], xi * d0 + P[2]])
    d2 = np.linalg.norm([P[0], P[1], xi * d0 + lam * d1 + P[2]])
    phi = P[2] + xi * d0 + lam * d1 + alpha / (1 - alpha) * d2
    assert f * P[0] / phi == pytest.approx(740.0, abs=1e-9)
    assert 600.0 < f < 650.0
    assert math.cos(theta) > ts.fold_cos(xi, lam, alpha)  # 110 deg is inside the projection's domain


def test_fukushima_preset():
    rig = presets.make("fukushima")
    (cam,) = rig.cameras
    assert cam.model == "pinhole" and (cam.width, cam.height) == (1280, 960)
    np.testing.assert_array_equal(cam.params, [1057.0, 1057.0, 639.5, 479.5, -0.05, 0.01, 0.0, 0.0, 0.0])
    h = cam.housing
    assert (h.shape, h.inner_radius, h.thickness, h.n_housing, h.n_water) == ("cylinder", 0.046, 0.004, 1.49, 1.333)
    centre_mm = h.T_housing_cam[:3, 3] * 1e3
    np.testing.assert_allclose(centre_mm, [0.61, 1.39, 35.08], rtol=1e-14)
    assert round(math.hypot(centre_mm[1], centre_mm[2]), 1) == 35.1  # distance from the cylinder axis (H's x)
    # Extrinsic X, Y, Z rotations: R = Rz @ Ry @ Rx.
    expected = Rotation.from_euler("xyz", [0.78, -0.66, -1.20], degrees=True).as_matrix()
    np.testing.assert_allclose(h.T_housing_cam[:3, :3], expected, atol=1e-15)
