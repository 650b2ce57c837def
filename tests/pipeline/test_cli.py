"""The uw360 command line: demo outputs, overwrite refusal, rig show / convert, bench, errors, help."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline import cli
from pipeline.rig import load_rig

DEMO_SCALE = 0.05  # 101x76 pixel cameras and a 102x51 panorama: seconds, not minutes, on one CPU thread
CAMERAS = ("cam0", "cam1", "cam2", "cam3")
FULL_W, FULL_H = 2028, 1520


def _size(n: int, s: float) -> int:
    return int(np.floor(n * s + 0.5))


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One demo run shared by the tests that read its outputs: (exit code, stdout, stderr, out folder)."""
    out = tmp_path_factory.mktemp("demo") / "out"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = cli.main(["demo", "--geometry", "--out", str(out), "--scale", str(DEMO_SCALE)])
    return rc, stdout.getvalue(), stderr.getvalue(), out


def test_demo_writes_valid_images(demo):
    rc, stdout, stderr, out = demo
    assert rc == 0, stderr
    w, h = _size(FULL_W, DEMO_SCALE), _size(FULL_H, DEMO_SCALE)
    for name in CAMERAS:
        valid = cv2.imread(str(out / f"{name}-valid.png"), cv2.IMREAD_UNCHANGED)
        assert valid is not None and valid.shape == (h, w) and valid.dtype == np.uint8
        assert set(np.unique(valid)) <= {0, 255}
        # The Triple Sphere image circle (radius 740 of 760 px half-height) covers about 56 % of the image.
        assert 0.45 < (valid > 0).mean() < 0.65
        for suffix in ("water-direction", "refraction"):
            img = cv2.imread(str(out / f"{name}-{suffix}.png"), cv2.IMREAD_UNCHANGED)
            assert img is not None and img.shape == (h, w, 3), suffix
            assert np.all(img[valid == 0] == 0), f"{suffix}: invalid pixels must be black"
    coverage = cv2.imread(str(out / "coverage.png"), cv2.IMREAD_UNCHANGED)
    assert coverage is not None
    assert coverage.shape == (_size(cli.COVERAGE_HEIGHT_PX, DEMO_SCALE), _size(cli.COVERAGE_WIDTH_PX, DEMO_SCALE), 3)
    # Every pixel carries one of the count colours (BGR on disk).
    palette = {tuple(c[::-1]) for c in cli.COVERAGE_COLOURS_RGB.tolist()}
    assert {tuple(p) for p in coverage.reshape(-1, 3).tolist()} <= palette


def test_demo_rig_json_and_summary(demo):
    rc, stdout, stderr, out = demo
    assert rc == 0
    rig = load_rig(out / "rig.json")
    assert [c.name for c in rig.cameras] == list(CAMERAS)
    assert (rig[0].width, rig[0].height) == (FULL_W, FULL_H)  # the rig as loaded, not the scaled cameras
    for name in CAMERAS:
        assert f"{name}: " in stdout
    assert "valid pixels" in stdout and "max refraction angle" in stdout and "timings:" in stdout
    assert str(out.resolve()) in stdout
    if "cpu" in stdout.splitlines()[0]:
        assert stderr.count(cli.NO_CUDA_MESSAGE) <= 1


def test_demo_recording(demo):
    import rerun as rr

    rc, _, _, out = demo
    assert rc == 0
    path = out / "demo.rrd"
    assert path.stat().st_size > 0
    reader = rr.chunk.RrdReader(path)
    assert [s.application_id for s in reader.recordings()] == ["uw360"]
    chunks = list(reader.stream())
    paths = {c.entity_path for c in chunks}
    for name in CAMERAS:
        for leaf in ("valid", "water_direction", "refraction"):
            assert f"/cameras/{name}/{leaf}" in paths
        assert f"/rig/{name}/water_rays" in paths
    assert {"/rig/centres", "/panorama/coverage"} <= paths
    assert all(c.is_static for c in chunks if c.entity_path.startswith(("/cameras", "/rig", "/panorama")))


def test_demo_refuses_to_overwrite(demo, capsys):
    _, _, _, out = demo
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    rc = cli.main(["demo", "--geometry", "--out", str(out), "--scale", str(DEMO_SCALE)])
    err = capsys.readouterr().err
    assert rc == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("uw360: error: ")
    assert str(out) in lines[0] and "--overwrite" in lines[0]
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before


def test_scale_camera_keeps_rays():
    """A scaled pixel sees the ray of the corresponding full-size position (pixel centres at integers)."""
    cam = load_rig("uwa360")[0]
    small = cam.scaled(0.25)
    assert (small.width, small.height) == (507, 380)
    uv_small = np.array([[253.0, 189.5], [100.0, 200.0], [300.0, 50.0]])
    uv_full = (uv_small + 0.5) / 0.25 - 0.5
    o1, d1, ok1 = small.unproject(uv_small)
    o2, d2, ok2 = cam.unproject(uv_full)
    assert ok1.all() and ok2.all()
    np.testing.assert_allclose(d1, d2, atol=1e-12)
    np.testing.assert_allclose(o1, o2, atol=1e-12)
    assert cam.scaled(1.0) is cam


def test_rig_show_names_cameras(capsys):
    assert cli.main(["rig", "show", "uwa360"]) == 0
    text = capsys.readouterr().out
    for name in CAMERAS:
        assert f"{name}: lens ts" in text
    assert "cylinder" in text and "inner radius 75.00 mm" in text
    assert "position (0.00, -30.00, 40.00) mm, z axis (0.000, 0.000, 1.000), no rotation" in text  # cam0: up, forward
    assert "z axis (-1.000, 0.000, 0.000), rotation 90.00 deg about (0.000, -1.000, 0.000)" in text  # cam2: left


def test_rig_convert_native_round_trip(tmp_path, capsys):
    out = tmp_path / "uwa360.json"
    assert cli.main(["rig", "convert", "uwa360", str(out), "--format", "native"]) == 0
    assert str(out) in capsys.readouterr().out
    a, b = load_rig("uwa360"), load_rig(out)
    assert [c.name for c in b.cameras] == [c.name for c in a.cameras]
    for ca, cb in zip(a.cameras, b.cameras):
        assert ca.model == cb.model and (ca.width, ca.height) == (cb.width, cb.height)
        np.testing.assert_allclose(cb.params, ca.params, rtol=1e-12)
        np.testing.assert_allclose(cb.T_rig_cam, ca.T_rig_cam, atol=1e-12)
        np.testing.assert_allclose(cb.housing.T_housing_cam, ca.housing.T_housing_cam, atol=1e-12)
        assert cb.housing.inner_radius == ca.housing.inner_radius and cb.fov_deg == ca.fov_deg
    # A second conversion onto the same file is refused without --overwrite.
    assert cli.main(["rig", "convert", "uwa360", str(out), "--format", "native"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert cli.main(["rig", "convert", str(out), str(out), "--format", "native", "--overwrite"]) == 0


def test_rig_convert_warns_about_dropped_housings(tmp_path, capsys):
    out = tmp_path / "tscm.yaml"
    assert cli.main(["rig", "convert", "uwa360", str(out), "--format", "opencv"]) == 0
    err = capsys.readouterr().err
    assert "uw360: warning:" in err and "housing" in err
    assert len(load_rig(out)) == 4


def _run_bench(tmp_path, capsys, argv):
    """``uw360 bench ... --json --rerun`` on the CPU: (captured output, JSON document, stages by name);
    checks the exit code, the CPU note and that the Rerun recording was written."""
    js, rrd = tmp_path / "bench.json", tmp_path / "bench.rrd"
    rc = cli.main(["bench", *argv, "--device", "cpu", "--repeats", "2", "--json", str(js), "--rerun", str(rrd)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "ratios only" in captured.err
    assert rrd.stat().st_size > 0
    doc = json.loads(js.read_text())
    return captured, doc, {s["stage"]: s for s in doc["stages"]}


def _subparser(parser, *names):
    for name in names:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return parser


def test_bench_raytables_prints_stages(tmp_path, capsys):
    captured, doc, stages = _run_bench(tmp_path, capsys, ["raytables", "--scale", "0.05"])
    assert "raytables_uwa360" in captured.out and "raytable_cam3" in captured.out
    w, h = _size(FULL_W, 0.05), _size(FULL_H, 0.05)
    assert stages["raytables_uwa360"]["bytes_moved"] == 4 * w * h * 37
    assert stages["raytable_cam0"]["bytes_moved"] == w * h * 37
    assert doc["setting"]["width"] == w and doc["setting"]["scale"] == 0.05


def test_bench_stitch_prints_the_stage_table(tmp_path, capsys):
    captured, doc, stages = _run_bench(tmp_path, capsys, ["stitch", "--setting", "tiny"])
    for stage in ("prepare", "match", "aggregate_wta", "rasterise_inpaint", "blend"):
        assert stage in captured.out
    assert "replayed as one graph" in captured.out
    assert set(stages) == {"prepare", "match", "aggregate_wta", "rasterise_inpaint", "blend"}
    assert all(s["median_ms"] > 0 for s in stages.values())
    assert doc["setting"]["setting"] == "tiny" and doc["setting"]["frame_graph_ms"] > 0
    assert (doc["setting"]["sampler"], doc["setting"]["matching_order"]) == ("kernel", "candidates")


def test_bench_stitch_takes_the_kernel_variants(tmp_path, capsys):
    """The benchmark runs the texture sampler on float16 images with the cell layout when asked, says so,
    and refuses the texture sampler on float32 images with the configuration's message."""
    captured, doc, _ = _run_bench(tmp_path, capsys, ["stitch", "--setting", "tiny", "--image-precision", "half",
                                                     "--sampler", "texture", "--matching-order", "cells"])
    assert "half images, texture sampler, matching by cells" in captured.out
    assert (doc["setting"]["image_precision"], doc["setting"]["sampler"]) == ("half", "texture")
    assert cli.main(["bench", "stitch", "--device", "cpu", "--setting", "tiny", "--sampler", "texture"]) != 0
    assert "needs image_precision 'half'" in capsys.readouterr().err


def test_bench_stitch_settings_are_the_benchmarks_own():
    from profiling import bench_stitch

    assert sorted(cli.BENCH_STITCH_SETTINGS) == sorted(bench_stitch.SETTINGS)
    action = next(a for a in _subparser(cli.build_parser(), "bench", "stitch")._actions if a.dest == "setting")
    assert tuple(action.choices) == cli.BENCH_STITCH_SETTINGS


def test_unknown_rig_file_is_one_line_error(tmp_path, capsys):
    missing = tmp_path / "no-such-rig.json"
    for argv in (["rig", "show", str(missing)], ["demo", "--geometry", "--rig", str(missing), "--out", str(tmp_path / "d")]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip() and cli.NO_CUDA_MESSAGE not in line]
        assert len(lines) == 1, err
        assert lines[0].startswith("uw360: error: ") and str(missing) in lines[0]
        assert "Traceback" not in err


def test_bad_file_content_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "broken.json"
    bad.write_text("{not json")
    assert cli.main(["rig", "show", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("uw360: error: ") and str(bad) in err and "\n" not in err


def test_usage_errors_and_help(capsys):
    assert cli.main([]) == 2
    assert cli.main(["demo", "--geometry", "--scale", "-1"]) == 2
    assert cli.main(["demo", "--geometry", "--device", "gpu"]) == 2
    capsys.readouterr()
    for argv, options in ((["demo", "--geometry"], ("--rig", "--device", "--out", "--scale", "--overwrite")),
                          (["bench", "raytables"], ("--device", "--repeats", "--scale", "--json", "--rerun")),
                          (["bench", "stitch"], ("--device", "--setting", "--cost-precision", "--image-precision", "--sampler",
                                                 "--matching-order", "--repeats", "--json", "--rerun")),
                          (["rig", "convert"], ("--format", "--overwrite", "IN", "OUT")),
                          (["rig", "show"], ("FILE|PRESET",))):
        assert cli.main([*argv, "--help"]) == 0
        text = capsys.readouterr().out
        for option in options:
            assert option in text, (argv, option)


@pytest.mark.parametrize("command", ["run", "stitch"])
def test_stitch_options_reach_the_config(command):
    """uw360 run's and uw360 stitch's stitching options build the StitchConfig: given values win, absent
    ones take the command's defaults (run: by device; stitch: the published setting)."""
    from pipeline.live import CPU_STITCH
    from pipeline.stitching import StitchConfig
    from pipeline.stitching.command import STITCH_DEFAULTS
    from pipeline.stitching.options import plan_cache, stitch_config

    base, argv = ((CPU_STITCH, ["run", "--rig", "uwa360", "--source", "synthetic"]) if command == "run" else
                  (STITCH_DEFAULTS, ["stitch", "--rig", "uwa360", "--input", "in", "--out", "out"]))
    parse = cli.build_parser().parse_args
    given = ["--inpaint-blend-ratio", "1", "--candidates", "12", "--min-dist", "0.8", "--max-dist", "40",
             "--matching-size", "64", "--pano-size", "96x48", "--cost-precision", "half", "--references", "1", "2",
             "--plan-cache", "~/plans", "--sweep-nodes", "4"]
    args = parse(argv + given)
    cfg = stitch_config(base, args)
    assert (cfg.inpaint_blend_ratio, cfg.candidates, cfg.min_dist, cfg.max_dist, cfg.matching_size) == (1.0, 12, 0.8, 40.0, 64)
    assert (cfg.pano_width, cfg.pano_height, cfg.cost_precision, cfg.references) == (96, 48, "half", (1, 2))
    assert cfg.sweep_nodes == 4
    assert plan_cache(args) == Path("~/plans").expanduser()
    assert plan_cache(parse(argv + ["--no-plan-cache"])) is None

    cfg = stitch_config(base, parse(argv))
    default = StitchConfig()
    for name in ("inpaint_blend_ratio", "min_dist", "max_dist", "references", "cost_precision", "sweep_nodes"):
        assert getattr(cfg, name) == getattr(default, name), name
    assert (cfg.candidates, cfg.matching_size, (cfg.pano_width, cfg.pano_height)) == (
        base["candidates"], base["matching_size"], base["pano"])
    assert cfg.blend_nodes == base.get("blend_nodes", default.blend_nodes)


@pytest.mark.parametrize("bad", [["--candidates", "0"], ["--min-dist", "-1"], ["--max-dist", "nan"],
                                 ["--pano-size", "2048"], ["--matching-size", "x"]])
def test_stitch_options_refuse_bad_values(bad, capsys):
    """Both commands refuse a bad stitching option while parsing, naming the option."""
    for argv in (["run", "--rig", "uwa360", "--source", "synthetic"], ["stitch", "--rig", "uwa360", "--input", "i",
                                                                       "--out", "o"]):
        with pytest.raises(SystemExit):
            cli.build_parser().parse_args(argv + bad)
        assert bad[0] in capsys.readouterr().err


def test_stitch_option_defaults_match_the_config():
    """The defaults the options module names without importing Warp are StitchConfig's."""
    from pipeline.stitching import StitchConfig
    from pipeline.stitching import options

    cfg = StitchConfig()
    assert (options.DEFAULT_MIN_DIST_M, options.DEFAULT_MAX_DIST_M, options.DEFAULT_REFERENCES,
            options.DEFAULT_INPAINT_BLEND_RATIO) == (cfg.min_dist, cfg.max_dist, cfg.references, cfg.inpaint_blend_ratio)
    assert options.PUBLISHED_SIZES == dict(matching_size=cfg.matching_size, candidates=cfg.candidates,
                                           pano=(cfg.pano_width, cfg.pano_height))


def test_command_line_builds_without_warp_or_scipy():
    """`uw360 --help` and option errors answer at once: building the parser imports neither Warp nor SciPy
    (the packages export their heavy parts on first use)."""
    import subprocess
    import sys

    code = ("import sys; from pipeline import cli; cli.build_parser(); "
            "print(sorted(m for m in ('warp', 'scipy', 'uwkernels') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
