"""Calibration benchmark and the reproductions of the papers' calibration tables.

    python profiling/bench_calibration.py bench    # seconds to calibrate 4 cameras x 30 views on the CPU
    python profiling/bench_calibration.py table2   # UWA360CAM Table II: DS against TS through the tube
    python profiling/bench_calibration.py table1 --refine   # Fukushima Table 1: housing pose from a wrong start

Board observations are the exact-truth analogue of rendered board views: each corner projected through
the exact camera model (lens and housing, Camera.project in float64) plus seeded Gaussian corner noise.
Results go to profiling/results/calibration-<name>.json and .md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import presets  # noqa: E402
from pipeline.calibration import calibrate_camera, parse_board, se3, simulate  # noqa: E402
from pipeline.calibration.extrinsics import calibrate_rig  # noqa: E402
from pipeline.calibration.housing import calibrate_housing, calibrate_lens_through_housing, with_pose  # noqa: E402
from pipeline.rig import Rig  # noqa: E402
from profiling.harness import StageTimer, _host_info  # noqa: E402

RESULTS = ROOT / "profiling" / "results"
# Published figures (UWA360CAM Table II, mean reprojection error in px; Fukushima Table 1).
PAPER_TABLE2 = {"ds": [2.12, 1.89, 3.45, 1.65], "ts": [2.11, 1.81, 3.26, 1.58]}
TABLE1_EULER_DEG = np.array([0.78, -0.66, -1.20])
TABLE1_CENTRE_MM = np.array([0.61, 1.39, 35.08])


def _write(name: str, doc: dict, md: str) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    from pipeline.calibration.report import write_json

    write_json(RESULTS / f"calibration-{name}.json", doc)
    (RESULTS / f"calibration-{name}.md").write_text(md)
    print(md)


def bench(args) -> None:
    """The uwa360 layout in air with 200-degree Double Sphere lenses, about 30 views per camera: the whole rig
    calibration, timed with StageTimer. (With Triple Sphere lenses the joint problem crawls along the TS
    parameters' flat valley: about 2 s per evaluation for a 0.5 % lower cost, see the module docs.)"""
    rig0 = presets.make("uwa360")
    rig = Rig([dataclasses.replace(c, model="ds", params=np.array([420.0 + 5 * k, 421.0 + 5 * k, 1013.5 + k, 759.5 - k,
                                                                    -0.15, 0.6]), housing=None, fov_deg=200.0)
               for k, c in enumerate(rig0.cameras)], name="uwa360-air-ds")
    board = parse_board("aprilgrid:6x6:0.04:0.3")
    rng = np.random.default_rng(0)
    frames = simulate.rig_views(rig, board, args.frames, rng, distance=(0.4, 1.0))
    dets = simulate.observe_rig(rig, board, frames, 0.2, rng)
    views = {c: sum(d.ok for d in v.values()) for c, v in dets.items()}
    timer = StageTimer("cpu", warmup=0, repeats=args.repeats)
    result = {}

    def run():
        result["rig"] = calibrate_rig(dets, board, "ds", rig_init=rig, progress=True)

    rec = timer.time(f"calibrate rig (4 cameras, {args.frames} frames)", run)
    res = result["rig"]
    errs = []
    for k, (c0, c) in enumerate(zip(rig.cameras, res.rig.cameras)):
        E = se3.inv(c0.T_rig_cam) @ c.T_rig_cam
        errs.append({"camera": c.name, "rms_px": res.camera_stats(k)["rms"],
                     "rotation_error_deg": se3.rotation_angle_deg(np.eye(3), E[:3, :3]),
                     "translation_error_mm": float(np.linalg.norm(E[:3, 3]) * 1e3)})
    setting = {"cameras": 4, "frames": args.frames, "views_per_camera": views, "board": board.spec,
               "noise_px": 0.2, "model": "ds", "corners": int(res.obs_uv.shape[0])}
    timer.to_json(RESULTS / "calibration-bench.json", setting={**setting, "accuracy": errs})
    md = (f"# Calibration benchmark (CPU)\n\n{timer.table()}\n\nSetting: {json.dumps(setting)}\n\n"
          f"Median {rec['median_ms'] / 1e3:.1f} s for the whole rig calibration (4 single-camera calibrations, "
          "pair poses, joint refinement, one outlier pass).\n\n"
          "| camera | RMS px | rotation error deg | translation error mm |\n|---|---|---|---|\n"
          + "".join(f"| {e['camera']} | {e['rms_px']:.3f} | {e['rotation_error_deg']:.4f} | "
                    f"{e['translation_error_mm']:.3f} |\n" for e in errs))
    (RESULTS / "calibration-bench.md").write_text(md)
    print(md)


def table2(args) -> None:
    rig = presets.make("uwa360")
    board = parse_board("chessboard:9x6:0.06")
    rows = []
    for k, cam in enumerate(rig.cameras):
        rng = np.random.default_rng(100 + k)
        poses = simulate.camera_views(cam, board, args.views, rng, distance=(0.4, 1.0), max_elevation_deg=35)
        dets = simulate.observe_views(cam, board, poses, 0.2, rng)
        t = time.perf_counter()
        ds = calibrate_camera(dets, board, "ds", name=cam.name)
        ts = calibrate_camera(dets, board, "ts", name=cam.name, ts_search="sides")
        used = [T for T, d in zip(poses, dets) if d.ok]
        exact = calibrate_lens_through_housing(cam, dets, board, np.stack(used))
        obs = exact.obs
        Tt = np.stack(used)
        P = np.einsum("mij,mj->mi", Tt[obs.view, :3, :3], obs.X) + Tt[obs.view, :3, 3]
        uv, ok = cam.project(P)
        truth = np.linalg.norm(uv[ok] - obs.uv[ok], axis=1)
        rows.append({"camera": cam.name, "views": int(sum(d.ok for d in dets)), "corners": int(obs.uv.shape[0]),
                     "ds": ds.stats, "ts": ts.stats, "exact_refit": exact.stats,
                     "exact_at_truth": {"mean": float(truth.mean()), "rms": float(np.sqrt(np.mean(truth ** 2)))},
                     "ds_params": ds.camera.param_dict, "ts_params": ts.camera.param_dict,
                     "ts_starts": ts.info["initialisation"]["starts"],
                     "outlier_corners": {"ds": int(ds.outlier.sum()), "ts": int(ts.outlier.sum())},
                     "seconds": time.perf_counter() - t})
    mean = {m: float(np.mean([r[m]["mean"] for r in rows])) for m in ("ds", "ts", "exact_refit")}
    doc = {"setting": {"rig": "uwa360 preset (TS lenses in a closed cast-acrylic tube, fresh water)",
                       "board": board.spec, "views_per_camera": args.views, "noise_px": 0.2,
                       "board_distance_m": [0.4, 1.0], "max_elevation_deg": 35},
           "cameras": rows, "average_mean_px": mean, "paper_table2": PAPER_TABLE2, "host": _host_info()}
    md = ["# UWA360CAM Table II reproduced: DS against TS through the acrylic tube\n",
          f"Board views of each uwa360 camera seen through the tube in water ({args.views} views of {board.spec}, "
          "0.4-1.0 m, within 35 deg of the horizontal, 0.2 px corner noise); plain DS and TS models fitted to the "
          "refracted corners, and the exact physical model (the TS lens behind the tube) with its lens refitted. "
          "Mean (RMS) reprojection error in px over the corners each fit keeps.\n",
          "| camera | DS | TS | exact model (refit) | exact model at truth | paper DS | paper TS |",
          "|---|---|---|---|---|---|---|"]
    for k, r in enumerate(rows):
        md.append(f"| {r['camera']} | {r['ds']['mean']:.3f} ({r['ds']['rms']:.3f}) | {r['ts']['mean']:.3f} "
                  f"({r['ts']['rms']:.3f}) | {r['exact_refit']['mean']:.3f} | {r['exact_at_truth']['mean']:.3f} | "
                  f"{PAPER_TABLE2['ds'][k]} | {PAPER_TABLE2['ts'][k]} |")
    md.append(f"| average | {mean['ds']:.3f} | {mean['ts']:.3f} | {mean['exact_refit']:.3f} | | 2.28 | 2.19 |\n")
    md.append("TS starts at the DS optimum (it contains DS), so it is never worse; the plain models' error is the "
              "refraction they cannot represent (a non-central camera), the exact model's is the corner noise.\n")
    _write("table2", doc, "\n".join(md) + "\n")


# Table 1 view designs: "spread" (boards over distances, directions and tilts, as for a lens calibration)
# and "filling" (boards square to the camera, filling the image: simulate.housing_views).
SPREAD = {"distance": (0.25, 0.8), "max_angle_deg": 22.0, "tilt_deg": 45.0}
TABLE1_TOL_DEG, TABLE1_TOL_MM = 0.05, 0.2


def _table1_views(design, cam, board, n, rng):
    if design == "spread":
        return simulate.camera_views(cam, board, n, rng, **SPREAD)
    return simulate.housing_views(cam, board, n, rng)


def table1(args) -> None:
    cam = presets.make("fukushima").cameras[0]
    air = dataclasses.replace(cam, housing=None)
    board = parse_board("chessboard:12x9:0.03")
    start = with_pose(cam.housing, se3.pose(se3.rotation_from_euler_xyz_deg([2.0, 1.5, -3.0]),
                                            np.array([2.0, -2.0, 30.0]) * 1e-3))
    residuals = ("backprojection", "reprojection") if args.refine else ("backprojection",)
    runs = []
    plan = [("spread", n) for n in args.spread_views] + [("filling", n) for n in args.views]
    for design, n in plan:
        for seed in range(args.seeds):
            rng = np.random.default_rng(1000 * n + seed + (0 if design == "spread" else 500))
            poses = _table1_views(design, cam, board, n, rng)
            dets = simulate.observe_views(cam, board, poses, 0.3, rng)
            for residual in residuals:
                t = time.perf_counter()
                res = calibrate_housing(air, dets, board, start, gauge_reference=cam.housing.T_housing_cam,
                                        refine_reprojection=residual == "reprojection")
                e, c = res.euler_deg - TABLE1_EULER_DEG, res.centre_mm - TABLE1_CENTRE_MM
                runs.append({"design": design, "views": n, "seed": seed, "residual": residual,
                             "seconds": time.perf_counter() - t,
                             "euler_deg": res.euler_deg, "centre_mm": res.centre_mm,
                             "euler_error_deg": e, "centre_error_mm": c,
                             "euler_std_deg": res.std_euler_deg, "centre_std_mm": res.std_centre_mm,
                             "within_tolerance": bool(np.all(np.abs(e) < TABLE1_TOL_DEG)
                                                      and np.all(np.abs(c) < TABLE1_TOL_MM)),
                             "backprojection_rms_mm": res.summary()["backprojection_error_mm"]["rms"],
                             "reprojection_rms_px": res.summary()["reprojection_error_px"]["rms"]})
                print(design, n, seed, residual, np.round(e, 4), np.round(res.std_euler_deg, 4), np.round(c, 4),
                      f"{runs[-1]['seconds']:.1f} s", flush=True)
    groups = {}
    for r in runs:
        groups.setdefault((r["design"], r["views"], r["residual"]), []).append(r)
    summary = []
    for (design, n, residual), rs in groups.items():
        e = np.array([r["euler_error_deg"] for r in rs])
        summary.append({"design": design, "views": n, "residual": residual, "runs": len(rs),
                        "rms_error_deg": np.sqrt(np.mean(e ** 2, axis=0)),
                        "mean_std_deg": np.mean([r["euler_std_deg"] for r in rs], axis=0),
                        "within_tolerance": int(sum(r["within_tolerance"] for r in rs)),
                        "mean_seconds": float(np.mean([r["seconds"] for r in rs]))})
    fill_d = simulate.filling_distance(cam, board)
    doc = {"setting": {"camera": "fukushima preset (pinhole 1280x960, f 1057 px, acrylic cylinder r 46/50 mm)",
                       "board": board.spec, "noise_px": 0.3, "tolerance": {"deg": TABLE1_TOL_DEG, "mm": TABLE1_TOL_MM},
                       "designs": {"spread": {k: list(v) if isinstance(v, tuple) else v for k, v in SPREAD.items()},
                                   "filling": {"function": "simulate.housing_views", "filling_distance_m": fill_d,
                                               "distance_m": [fill_d, 1.2 * fill_d], "max_angle_deg": 8.0,
                                               "tilt_deg": 3.0}},
                       "start": {"euler_deg": [2.0, 1.5, -3.0], "centre_mm": [2.0, -2.0, 30.0]},
                       "gauge": "position along the tube axis and angle about it taken from the truth (unobservable)"},
           "truth": {"euler_deg": TABLE1_EULER_DEG, "centre_mm": TABLE1_CENTRE_MM}, "summary": summary, "runs": runs,
           "host": _host_info()}
    md = ["# Fukushima Table 1 recovered: the camera-to-housing pose by back-projection error\n",
          f"Board views ({board.spec}) through the housing at the paper's pose (0.78, -0.66, -1.20 deg; 0.61, 1.39, "
          "35.08 mm), 0.3 px corner noise, calibrated from a start 2-3 deg and 2-5 mm off; tolerance 0.05 deg per "
          "angle and 0.2 mm per translation. The camera's position along the tube (tx) and its angle about the axis "
          "are not observable through an infinite cylinder and come from the design; the reported rx is the "
          "camera's rotation about the axis relative to the direction from the axis to its centre, which is.\n",
          "Two view designs:\n",
          f"- spread: boards at {SPREAD['distance'][0]}-{SPREAD['distance'][1]} m, within {SPREAD['max_angle_deg']:g} "
          f"deg of the axis, tilted up to {SPREAD['tilt_deg']:g} deg (as for a lens calibration);",
          f"- filling (`simulate.housing_views`): boards square to the camera (tilt up to 3 deg), within 8 deg of "
          f"the axis, {fill_d:.3f}-{1.2 * fill_d:.3f} m (1-1.2 times the nearest distance at which the board is seen "
          "whole), so that the corners cover the image.\n",
          "Residual: backprojection (the paper's eq. 3, metres in the board plane) or reprojection (the same, then "
          "refined by the reprojection error through the housing, the maximum-likelihood cost for pixel noise). "
          "`tol/std`: the tolerance in reported standard deviations of the worst angle. Seconds: "
          "`calibrate_housing` alone, on this CPU.\n",
          "| design | views | residual | runs | RMS error (rx, ry, rz) deg | mean reported std (rx, ry, rz) deg | "
          "within tolerance | mean s |", "|---|---|---|---|---|---|---|---|"]
    for g in summary:
        e, s_ = g["rms_error_deg"], g["mean_std_deg"]
        md.append(f"| {g['design']} | {g['views']} | {g['residual']} | {g['runs']} | {e[0]:.4f}, {e[1]:.4f}, "
                  f"{e[2]:.4f} | {s_[0]:.4f}, {s_[1]:.4f}, {s_[2]:.4f} | {g['within_tolerance']} of {g['runs']} | "
                  f"{g['mean_seconds']:.1f} |")
    md += ["\nEach run:\n",
           "| design | views | seed | residual | rx err | ry err | rz err | std (rx, ry, rz) deg | tol/std | "
           "tx, ty, tz err mm | within 0.05 deg / 0.2 mm | s |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        e, s_, c = r["euler_error_deg"], r["euler_std_deg"], r["centre_error_mm"]
        md.append(f"| {r['design']} | {r['views']} | {r['seed']} | {r['residual']} | {e[0]:+.4f} | {e[1]:+.4f} | "
                  f"{e[2]:+.4f} | {s_[0]:.4f}, {s_[1]:.4f}, {s_[2]:.4f} | {TABLE1_TOL_DEG / s_.max():.1f} | "
                  f"{c[0]:+.4f}, {c[1]:+.4f}, {c[2]:+.4f} | {'yes' if r['within_tolerance'] else 'no'} | "
                  f"{r['seconds']:.1f} |")
    _write("table1", doc, "\n".join(md) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    b = sub.add_parser("bench")
    b.add_argument("--frames", type=int, default=30)
    b.add_argument("--repeats", type=int, default=1)
    t2 = sub.add_parser("table2")
    t2.add_argument("--views", type=int, default=15)
    t1 = sub.add_parser("table1")
    t1.add_argument("--views", type=int, nargs="+", default=[60, 90, 120], help="views of the filling design")
    t1.add_argument("--spread-views", type=int, nargs="*", default=[30, 60], help="views of the spread design")
    t1.add_argument("--seeds", type=int, default=5)
    t1.add_argument("--refine", action="store_true", help="also refine each run by the reprojection error")
    args = ap.parse_args()
    import warp as wp

    wp.config.log_level = 30
    {"bench": bench, "table2": table2, "table1": table1}[args.what](args)


if __name__ == "__main__":
    main()
