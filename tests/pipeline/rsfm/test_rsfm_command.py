"""``uw360 reconstruct`` (pipeline.rsfm.command): help, outputs, and errors that name the problem."""

import argparse
import contextlib
import importlib.util
import io
import json

import cv2
import numpy as np
import pytest

from pipeline.errors import Uw360Error
from pipeline.rsfm import command
from pipeline.rsfm import io as rio


def _parser():
    p = argparse.ArgumentParser(prog="uw360")
    sub = p.add_subparsers(dest="command")
    command.add_parser(sub)
    return p


def test_help_lists_every_option():
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        _parser().parse_args(["reconstruct", "--help"])
    text = out.getvalue()
    for opt in ("--rig", "--images", "--out", "--dense", "--conventional", "--rerun", "--baseline", "--camera",
                "--threshold-px", "--no-enhance", "--device", "--overwrite"):
        assert opt in text


def test_ply_and_poses_round_trip(tmp_path, rng):
    pts = rng.normal(size=(50, 3))
    cols = rng.integers(0, 255, (50, 3)).astype(np.uint8)
    sig = rng.random(50)
    rio.write_cloud(tmp_path / "a.ply", pts, cols, sig)
    back = rio.read_cloud(tmp_path / "a.ply")
    np.testing.assert_allclose(back["points"], pts, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(back["colors"], cols)
    np.testing.assert_allclose(back["sigma"], sig, rtol=1e-6)
    T = [np.eye(4), np.eye(4)]
    T[1][:3, 3] = [0.1, 0.2, 0.3]
    rio.write_poses(tmp_path / "p.json", T + [None], images=["a", "b", "c"], metric_scale=False)
    got = rio.read_poses(tmp_path / "p.json")
    np.testing.assert_allclose(got[1], T[1])
    assert got[2] is None
    assert json.loads((tmp_path / "p.json").read_text())["metric_scale"] is False


def test_errors_name_the_problem(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "x").write_text("x")
    args = _parser().parse_args(["reconstruct", "--rig", "fukushima", "--images", "a.png", "b.png", "--out", str(out)])
    with pytest.raises(Uw360Error, match="not empty"):
        command.run(args)
    args = _parser().parse_args(["reconstruct", "--rig", "fukushima", "--images", str(tmp_path / "missing.png"),
                                 str(tmp_path / "missing.png"), "--out", str(tmp_path / "o2")])
    with pytest.raises(Uw360Error, match="missing.png: no such image file"):
        command.run(args)
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 10, 3), np.uint8))
    args = _parser().parse_args(["reconstruct", "--rig", "fukushima", "--images", str(small), str(small),
                                 "--out", str(tmp_path / "o3")])
    with pytest.raises(Uw360Error, match="image is 10x10"):
        command.run(args)


@pytest.mark.skipif(importlib.util.find_spec("pipeline.synth") is None, reason="pipeline.synth is not available")
def test_reconstruct_rendered_frames(tmp_path):
    from pipeline import presets
    from pipeline.rig import Rig
    from pipeline.rsfm import evaluate

    cam = presets.make("fukushima").cameras[0].scaled(0.3)
    Rig([cam], name="small").save(tmp_path / "rig.json")
    renders = evaluate.render_pcv_pair(cam, evaluate.pcv_pair_poses(yaw_deg=20.0), supersample=1)
    paths = []
    for i, img in enumerate(renders["images"]):
        paths.append(str(tmp_path / f"f{i}.png"))
        cv2.imwrite(paths[-1], img[..., ::-1])
    out = tmp_path / "out"
    extra = ["--rerun", str(tmp_path / "rec.rrd")] if importlib.util.find_spec("rerun") is not None else []
    args = _parser().parse_args(["reconstruct", "--rig", str(tmp_path / "rig.json"), "--images", *paths, "--out",
                                 str(out), "--dense", "--dense-step", "2", "--conventional", "--device", "cpu",
                                 "--quiet", *extra])
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert command.run(args) == 0
    for name in ("points.ply", "dense.ply", "poses.json", "report.json", "report.md", "conventional.ply",
                 "conventional_dense.ply"):
        assert (out / name).is_file(), name
    if extra:
        assert (tmp_path / "rec.rrd").stat().st_size > 1000
    rep = json.loads((out / "report.json").read_text())
    assert rep["registered_frames"] == [0, 1]
    dense = rio.read_cloud(out / "dense.ply")
    assert dense["points"].shape[0] > 1000 and "sigma" in dense
    T = rio.read_poses(out / "poses.json")
    T_true = np.linalg.inv(renders["T_world_cam"][0]) @ renders["T_world_cam"][1]
    c = T[1][:3, 3] / np.linalg.norm(T[1][:3, 3])
    assert np.degrees(np.arccos(np.clip(c @ T_true[:3, 3] / np.linalg.norm(T_true[:3, 3]), -1, 1))) < 2.0
