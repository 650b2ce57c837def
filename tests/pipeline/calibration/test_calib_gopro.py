"""Real data: the 11 GoPro fisheye views of a 9x6 chessboard with 20 mm squares (REFERENCE.md section 5).

Good calibrations of this set reach about 0.61 px RMS with KB4, DS or TS; each must reach 0.62 px.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.calibration import calibrate_camera, detect_folder, parse_board

GOPRO = Path(__file__).resolve().parents[4] / "shared" / "data" / "fisheye-chessboard-gopro"
BOARD_SPEC = "chessboard:9x6:0.02"
MAX_RMS_PX = 0.62

pytestmark = pytest.mark.data


@pytest.fixture(scope="module")
def gopro():
    if not GOPRO.is_dir():
        pytest.skip(f"real data not found: {GOPRO} (the GoPro fisheye chessboard set)")
    board = parse_board(BOARD_SPEC)
    return board, detect_folder(GOPRO, board, progress=False)


def test_all_views_detected(gopro):
    board, dets = gopro
    assert len(dets) == 11
    assert all(d.ok and d.n == 54 for d in dets), [d.rejected for d in dets]


@pytest.mark.parametrize("model", ["ds", "ts", "kb4"])
def test_rms_reprojection_error(gopro, model):
    board, dets = gopro
    cal = calibrate_camera(dets, board, model)
    assert cal.stats["rms"] <= MAX_RMS_PX, cal.stats
    assert cal.stats["n"] >= 0.98 * 11 * 54  # hardly any corner left out
    # Every figure the report needs is there, per view too.
    assert len(cal.views) == 11 and all(v["rms"] is not None for v in cal.views)


def test_double_sphere_parameters_are_plausible(gopro):
    board, dets = gopro
    p = calibrate_camera(dets, board, "ds").camera.params
    # REFERENCE.md: f about 878, alpha about 0.57, xi about 0.
    assert abs(p[0] - 878) < 10 and abs(p[1] - 878) < 10
    assert abs(p[5] - 0.57) < 0.02 and abs(p[4]) < 0.05
    assert abs(p[2] - 999.5) < 30 and abs(p[3] - 749.5) < 30
