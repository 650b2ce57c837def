"""profiling.compare_devices: how two panoramas agree, and a run of the same kernels on one device twice."""

import json

import numpy as np
import pytest

from profiling import compare_devices


def _panorama(distance, rng):
    return {"distance": distance, "measured": distance > 0, "rgb": rng.integers(0, 256, (*distance.shape, 3))}


def test_agreement_counts_what_it_says(rng):
    h, w = 16, 32
    a = _panorama(rng.uniform(1.0, 5.0, (h, w)), rng)
    b = {k: v.copy() for k, v in a.items()}
    b["distance"][2, :8] *= 1.02  # 8 cells 2 % off, in row band 1 (rows 2-3) and column bands 0-1
    b["distance"][10, 20] *= 1.0005  # one 0.05 % off
    b["distance"][15, 31] *= 1.2  # one 20 % off, in the last bands
    b["distance"][0, :4] = 0.0  # four cells known to one panorama only
    b["measured"] = b["distance"] > 0
    b["rgb"][3, 3] += 2  # one pixel's colours two levels off, another's 9
    b["rgb"][4, 4, 0] += 9
    got = compare_devices.agreement(a, b)
    n = h * w - 4
    assert got["both"] == pytest.approx(n / (h * w)) and got["only_one"] == pytest.approx(4 / (h * w))
    assert got["measured_differ"] == pytest.approx(4 / (h * w))
    assert got["within_0.001"] == pytest.approx((n - 9) / n)
    assert got["within_0.01"] == pytest.approx((n - 9) / n) and got["within_0.05"] == pytest.approx((n - 1) / n)
    assert got["rel_max"] == pytest.approx(0.2, rel=1e-6) and got["rel_median"] == 0.0
    assert got["far_rows"] == [0, 8, 0, 0, 0, 0, 0, 1] and got["far_cols"] == [4, 4, 0, 0, 0, 0, 0, 1]
    assert got["rgb_within_1"] == pytest.approx(1 - 4 / (h * w * 3)) and got["rgb_max"] == 9
    assert got["rgb_within_3"] == pytest.approx(1 - 1 / (h * w * 3))


def test_the_same_kernels_on_one_device_agree_exactly(tmp_path):
    out = tmp_path / "compare.json"
    assert compare_devices.main(["--devices", "cpu", "cpu", "--choice", "single,kernel,cells", "--scale", "0.05",
                                 "--matching", "32", "--candidates", "8", "--pano", "64x32",
                                 "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["choice"] for r in rows] == [dict(image_precision="single", sampler="kernel", matching_order="cells")]
    a = rows[0]["agreement"]
    assert a["both"] > 0.3 and a["only_one"] == 0 and a["within_0.001"] == 1.0 and a["rgb_max"] == 0
    first, second = rows[0]["metrics"]
    assert first["device"] == second["device"] == "cpu" and first["inv_mae"] == second["inv_mae"]
    assert 0 < first["coverage"] <= 1 and np.isfinite(first["inv_mae"])


def test_bad_arguments_are_refused(capsys):
    assert compare_devices.main(["--pano", "64"]) == 2
    assert "--pano must be WxH" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        compare_devices.main(["--choice", "single,kernel"])
