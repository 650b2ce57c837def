"""uw360 stitch on a folder written by uw360 synth: outputs, frame accounting, bad input, mosaics."""

import json
import shutil

import cv2
import numpy as np
import pytest

from pipeline.cli import main

SMALL = ["--matching-size", "48", "--candidates", "8", "--pano-size", "128x64"]


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "tank"
    assert main(["synth", "--scene", "tank", "--rig", "uwa360", "--size", "160x120", "--frames", "2",
                 "--supersample", "1", "--panorama", "none", "--no-points", "--quiet", "--out", str(out)]) == 0
    return out


def test_stitch_writes_panoramas_distances_and_clouds(synth_dir, tmp_path):
    out = tmp_path / "pano"
    rc = main(["stitch", "--rig", str(synth_dir / "rig.json"), "--input", str(synth_dir), "--out", str(out),
               "--plan-cache", str(tmp_path / "plans"), "--ply", *SMALL])
    assert rc == 0
    frames = sorted(p.stem for p in (synth_dir / "cam0").glob("0*.png"))
    assert len(frames) == 2
    for f in frames:
        img = cv2.imread(str(out / "pano" / f"{f}.png"))
        assert img is not None and img.shape == (64, 128, 3) and img.any()
        d = np.load(out / "distance" / f"{f}.npy")
        assert d.shape == (64, 128) and (d > 0).mean() > 0.2 and np.all(d[d > 0] < 120)
        measured = cv2.imread(str(out / "measured" / f"{f}.png"), cv2.IMREAD_UNCHANGED)
        assert measured.shape == d.shape and set(np.unique(measured)) <= {0, 255}
        assert np.all(d[measured == 255] > 0) and 0 < (measured == 255).mean() <= (d > 0).mean()
        assert (out / "ply" / f"{f}.ply").stat().st_size > 100
    assert list((tmp_path / "plans").glob("plan-*.npz"))


def test_missing_and_wrong_images_are_reported_and_skipped(synth_dir, tmp_path, capsys):
    data = tmp_path / "broken"
    shutil.copytree(synth_dir, data)
    frames = sorted(p.stem for p in (data / "cam0").glob("0*.png"))
    (data / "cam2" / f"{frames[0]}.png").unlink()              # a dropped camera
    bad = data / "cam1" / f"{frames[1]}.png"
    cv2.imwrite(str(bad), np.zeros((10, 10, 3), np.uint8))    # a wrong size
    rc = main(["stitch", "--rig", str(data / "rig.json"), "--input", str(data), "--out", str(tmp_path / "o"),
               "--no-plan-cache", *SMALL])
    err = capsys.readouterr().err
    assert rc == 1
    assert f"cam2/{frames[0]}.png" in err and "missing image" in err
    assert "is 10x10" in err and "2 of 2 frames could not be stitched" in err


def test_corrupt_image_is_reported(synth_dir, tmp_path, capsys):
    data = tmp_path / "corrupt"
    shutil.copytree(synth_dir, data)
    frames = sorted(p.stem for p in (data / "cam0").glob("0*.png"))
    (data / "cam3" / f"{frames[0]}.png").write_bytes(b"\x89PNG truncated")
    rc = main(["stitch", "--rig", str(data / "rig.json"), "--input", str(data), "--out", str(tmp_path / "o"),
               "--no-plan-cache", *SMALL])
    err = capsys.readouterr().err
    assert rc == 1 and "unreadable or corrupt image" in err and "1 of 2 frames" in err
    assert (tmp_path / "o" / "pano" / f"{frames[1]}.png").exists()  # the good frame is still stitched


def test_exr_distances(synth_dir, tmp_path):
    out = tmp_path / "o"
    assert main(["stitch", "--rig", str(synth_dir / "rig.json"), "--input", str(synth_dir), "--out", str(out),
                 "--exr", "--no-plan-cache", *SMALL]) == 0
    files = sorted((out / "distance").glob("*.exr"))
    assert len(files) == 2 and files[0].read_bytes()[:4] == b"\x76\x2f\x31\x01"  # the OpenEXR magic number


def test_mosaic_input(synth_dir, tmp_path):
    frames = sorted(p.stem for p in (synth_dir / "cam0").glob("0*.png"))
    mosaic = tmp_path / "mosaic"
    mosaic.mkdir()
    imgs = [cv2.imread(str(synth_dir / f"cam{i}" / f"{frames[0]}.png")) for i in range(4)]
    cv2.imwrite(str(mosaic / f"{frames[0]}.png"), np.vstack([np.hstack(imgs[:2]), np.hstack(imgs[2:])]))
    out = tmp_path / "o"
    assert main(["stitch", "--rig", str(synth_dir / "rig.json"), "--input", str(mosaic), "--out", str(out),
                 "--mosaic", "--no-plan-cache", *SMALL]) == 0
    assert (out / "pano" / f"{frames[0]}.png").exists()


def test_refuses_to_overwrite_and_unknown_rig(synth_dir, tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert main(["stitch", "--rig", "uwa360", "--input", str(synth_dir), "--out", str(out), *SMALL]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["stitch", "--rig", str(tmp_path / "nope.json"), "--input", str(synth_dir), "--out",
                 str(tmp_path / "o2"), *SMALL]) == 2
    assert "nope.json" in capsys.readouterr().err


def test_inpaint_blend_ratio_option(synth_dir, tmp_path, capsys):
    """--inpaint-blend-ratio reaches the stitcher: 1 (the farther side everywhere) stitches, below 1 is
    refused with the reason before anything is written."""
    out = tmp_path / "o"
    assert main(["stitch", "--rig", str(synth_dir / "rig.json"), "--input", str(synth_dir), "--out", str(out),
                 *SMALL, "--inpaint-blend-ratio", "1", "--no-plan-cache"]) == 0
    assert len(list((out / "pano").glob("*.png"))) == 2
    bad = tmp_path / "bad"
    assert main(["stitch", "--rig", str(synth_dir / "rig.json"), "--input", str(synth_dir), "--out", str(bad),
                 *SMALL, "--inpaint-blend-ratio", "0.5", "--no-plan-cache"]) == 2
    assert "inpaint_blend_ratio must be >= 1" in capsys.readouterr().err
    assert not bad.exists() or not any(bad.iterdir())
