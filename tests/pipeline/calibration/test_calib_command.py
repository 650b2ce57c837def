"""``uw360 calibrate``: the command end to end on real images, and its error messages."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from pipeline.calibration import command
from pipeline.rig import load_rig

GOPRO = Path(__file__).resolve().parents[4] / "shared" / "data" / "fisheye-chessboard-gopro"


def parse(argv):
    parser = argparse.ArgumentParser(prog="uw360")
    command.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


@pytest.fixture
def images(tmp_path):
    if not GOPRO.is_dir():
        pytest.skip(f"real data not found: {GOPRO}")
    folder = tmp_path / "views"
    folder.mkdir()
    for name in ("gopro01.jpg", "gopro03.jpg", "gopro05.jpg", "gopro07.jpg", "gopro09.jpg"):
        (folder / name).symlink_to(GOPRO / name)
    return folder


@pytest.mark.data
def test_intrinsics_end_to_end(images, tmp_path, capsys):
    out = tmp_path / "cal.json"
    basalt = tmp_path / "cal_basalt.json"
    rc = command.run(parse(["calibrate", "intrinsics", "--images", str(images), "--board", "chessboard:9x6:0.02",
                            "--model", "kb4", "--out", str(out), "--basalt", str(basalt), "--quiet"]))
    assert rc == 0, capsys.readouterr().err
    rig = load_rig(out)
    assert rig.cameras[0].model == "kb4" and (rig.cameras[0].width, rig.cameras[0].height) == (2000, 1500)
    assert load_rig(basalt).cameras[0].model == "kb4"
    report = tmp_path / "cal-report"
    doc = json.loads((report / "report.json").read_text())
    cam = doc["cameras"][0]
    assert cam["error_px"]["rms"] < 0.7 and len(cam["views"]) == 5
    assert (report / "residuals_cam0.png").stat().st_size > 1000
    assert (report / "views_cam0.png").stat().st_size > 1000
    # Nothing is overwritten without --overwrite.
    rc = command.run(parse(["calibrate", "intrinsics", "--images", str(images), "--board", "chessboard:9x6:0.02",
                            "--model", "kb4", "--out", str(out), "--quiet"]))
    assert rc == 2 and "pass --overwrite" in capsys.readouterr().err


@pytest.mark.data
def test_too_few_views_and_wrong_board_are_reported(images, tmp_path, capsys):
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted(images.iterdir())[:2]:
        (few / p.name).symlink_to(p.resolve())
    rc = command.run(parse(["calibrate", "intrinsics", "--images", str(few), "--board", "chessboard:9x6:0.02",
                            "--model", "ds", "--out", str(tmp_path / "a.json"), "--quiet"]))
    assert rc == 2 and "only 2 usable board views" in capsys.readouterr().err
    rc = command.run(parse(["calibrate", "intrinsics", "--images", str(few), "--board", "chessboard:8x6:0.02",
                            "--model", "ds", "--out", str(tmp_path / "b.json"), "--quiet"]))
    err = capsys.readouterr().err
    assert rc == 2 and "no 8x6 chessboard found" in err


def test_missing_arguments_are_explained(tmp_path, capsys):
    rc = command.run(parse(["calibrate", "intrinsics", "--images", str(tmp_path), "--board", "chessboard:9x6:0.02",
                            "--out", str(tmp_path / "x.json")]))
    assert rc == 2 and "needs --model" in capsys.readouterr().err
    rc = command.run(parse(["calibrate", "intrinsics", "--images", str(tmp_path), "--board", "chessboard:9x6:0.02",
                            "--model", "ds", "--out", str(tmp_path / "x.json"), "--quiet"]))
    assert rc == 2 and "no images found" in capsys.readouterr().err
    rc = command.run(parse(["calibrate", "housing", "--images", str(tmp_path), "--board", "chessboard:9x6:0.02",
                            "--out", str(tmp_path / "x.json"), "--quiet"]))
    assert rc == 2 and "needs --camera" in capsys.readouterr().err
