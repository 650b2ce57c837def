"""Benchmarks and accuracy reports of the refractive structure from motion (pipeline.rsfm).

Three parts (``python -m profiling.bench_rsfm PART``):

- ``protocol``: the published synthetic two-view protocol (REFERENCE.md section 3): a 1920x1080 pinhole
  (f = 1297.37 px) behind random flat ports, dome ports and (beyond the protocol) off-axis cylinders,
  200 points at 6-8 m, 0.5 px noise, 30 % outliers, ``--trials`` trials per housing; plus noise-free
  trials (with the same outliers) for exactness, metric scale included; plus pycolmap's generalized
  relative pose on the same data where pycolmap is installed (each water ray its own virtual camera).
  Writes rsfm-protocol.json and rsfm-protocol.md.
- ``dense``: seconds for a dense two-view reconstruction of 1 megapixel (the fukushima camera scaled to
  1155 x 866, two rendered pcv frames): enhancement, DIS flow both ways and the forward-backward check
  (OpenCV on the CPU), the pose refinement on flow correspondences, and the triangulation kernel on the
  chosen Warp device (StageTimer; rsfm-dense-<device>.json).
- ``pcv``: the RSfM paper's comparison on rendered pcv frames through the fukushima housing (frontal and
  oblique passes): beam angle and point errors, refractive against conventional (rsfm-pcv.json, .md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

RESULTS_DIR = Path(__file__).resolve().parent / "results"
SHAPES = ("flat", "dome", "cylinder")
DEFAULT_TRIALS = 200
NOISE_FREE_TRIALS = 50
NOISE_PX = 0.5
OUTLIER_RATIO = 0.3
THRESHOLD_RAD = 1.5e-3  # about 2 px at f = 1297 px, for both estimators
MEGAPIXEL_SIZE = (1155, 866)  # the fukushima camera (1280 x 960) scaled to 1.0 megapixel


def _stats(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "median": float(np.median(v)), "mean": float(np.mean(v)), "p90": float(np.percentile(v, 90)),
            "max": float(np.max(v))}


def run_protocol(trials: int, pycolmap_trials: int, seed: int = 2024, progress: bool = True) -> dict:
    from pipeline.rsfm import ReconstructionError, ReconstructionWarning, relative_pose, synthetic
    from pipeline.rsfm.oracles import pycolmap_available, pycolmap_relative_pose

    has_pc = pycolmap_available() and pycolmap_trials > 0
    doc = {"protocol": {"camera": "1920x1080 pinhole, f = 1297.37 px", "points": synthetic.PROTOCOL_POINTS,
                        "depth_m": list(synthetic.PROTOCOL_DEPTH_M), "noise_px": NOISE_PX, "outliers": OUTLIER_RATIO,
                        "trials": trials, "noise_free_trials": NOISE_FREE_TRIALS, "threshold_rad": THRESHOLD_RAD,
                        "motion": f"baseline {synthetic.BASELINE_M} m, rotation up to {synthetic.ROTATION_MAX_DEG} deg"},
           "housings": {}}
    if has_pc:
        import pycolmap

        doc["pycolmap"] = {"version": pycolmap.__version__, "trials": min(pycolmap_trials, trials),
                           "encoding": "each water ray a virtual SIMPLE_PINHOLE camera (f = 1) at its origin, identity rotation"}
    for shape in SHAPES:
        rng = np.random.default_rng(seed + SHAPES.index(shape))
        ours = {"rot": [], "dir": [], "time": [], "fail": [], "inlier_acc": []}
        pc = {"rot": [], "dir": [], "time": [], "fail": 0}
        t0 = time.perf_counter()
        for k in range(trials):
            cam = synthetic.protocol_camera(shape, rng)
            tv = synthetic.two_view_rays(cam, rng, noise_px=NOISE_PX, outlier_ratio=OUTLIER_RATIO)
            start = time.perf_counter()
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", ReconstructionWarning)
                    res = relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, THRESHOLD_RAD, rng=k)
                ours["rot"].append(synthetic.rotation_error_deg(res.R, tv.R))
                ours["dir"].append(synthetic.direction_error_deg(res.t, tv.t))
                ours["inlier_acc"].append(float(np.mean(res.inliers == ~tv.outlier)))
            except ReconstructionError as exc:
                ours["fail"].append(str(exc))
            ours["time"].append(time.perf_counter() - start)
            if has_pc and k < pycolmap_trials:
                start = time.perf_counter()
                out = pycolmap_relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, THRESHOLD_RAD, seed=k)
                pc["time"].append(time.perf_counter() - start)
                if out is None:
                    pc["fail"] += 1
                else:
                    pc["rot"].append(synthetic.rotation_error_deg(out[0], tv.R))
                    pc["dir"].append(synthetic.direction_error_deg(out[1], tv.t))
            if progress and (k + 1) % 20 == 0:
                print(f"protocol {shape}: {k + 1}/{trials} trials, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        # Noise-free (same outlier share): exactness, metric scale included.
        nf = {"rot": [], "dir": [], "scale_rel": [], "metric": 0, "fail": 0}
        pcnf = {"rot": [], "scale_rel": [], "fail": 0}
        for k in range(NOISE_FREE_TRIALS):
            cam = synthetic.protocol_camera(shape, rng)
            tv = synthetic.two_view_rays(cam, rng, outlier_ratio=OUTLIER_RATIO)
            try:
                res = relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, THRESHOLD_RAD, rng=k, warn=False)
                nf["rot"].append(synthetic.rotation_error_deg(res.R, tv.R))
                nf["dir"].append(synthetic.direction_error_deg(res.t, tv.t))
                nf["scale_rel"].append(abs(np.linalg.norm(res.t) / np.linalg.norm(tv.t) - 1.0))
                nf["metric"] += int(res.metric_scale)
            except ReconstructionError:
                nf["fail"] += 1
            if has_pc and k < min(pycolmap_trials, NOISE_FREE_TRIALS) // 2:
                out = pycolmap_relative_pose(tv.origins1, tv.dirs1, tv.origins2, tv.dirs2, 1e-4, seed=k)
                if out is None:
                    pcnf["fail"] += 1
                else:
                    pcnf["rot"].append(synthetic.rotation_error_deg(out[0], tv.R))
                    pcnf["scale_rel"].append(abs(np.linalg.norm(out[1]) / np.linalg.norm(tv.t) - 1.0))
        entry = {
            "uw360": {"rotation_error_deg": _stats(ours["rot"]), "direction_error_deg": _stats(ours["dir"]),
                      "inlier_accuracy": _stats(ours["inlier_acc"]), "failures": len(ours["fail"]),
                      "failure_messages": ours["fail"][:5], "seconds_per_trial": _stats(ours["time"])},
            "uw360_noise_free": {"rotation_error_deg": _stats(nf["rot"]), "direction_error_deg": _stats(nf["dir"]),
                                 "scale_relative_error": _stats(nf["scale_rel"]), "metric_scale_trials": nf["metric"],
                                 "failures": nf["fail"]},
        }
        if has_pc:
            entry["pycolmap"] = {"rotation_error_deg": _stats(pc["rot"]), "direction_error_deg": _stats(pc["dir"]),
                                 "failures": pc["fail"], "seconds_per_trial": _stats(pc["time"])}
            entry["pycolmap_noise_free"] = {"rotation_error_deg": _stats(pcnf["rot"]),
                                            "scale_relative_error": _stats(pcnf["scale_rel"]), "failures": pcnf["fail"]}
        doc["housings"][shape] = entry
    return doc


def protocol_markdown(doc: dict) -> str:
    p = doc["protocol"]
    lines = ["# Refractive two-view relative pose: the published synthetic protocol", "",
             f"{p['camera']}; {p['points']} points at {p['depth_m'][0]:g}-{p['depth_m'][1]:g} m; {p['noise_px']} px noise; "
             f"{int(100 * p['outliers'])} % outliers; {p['trials']} trials per housing ({p['motion']}). Errors in degrees.",
             "", "| housing | estimator | trials | rotation median | rotation p90 | direction median | direction p90 | failures | s/trial |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for shape, e in doc["housings"].items():
        for name in ("uw360", "pycolmap"):
            if name not in e:
                continue
            r = e[name]
            lines.append(f"| {shape} | {name} | {r['rotation_error_deg'].get('n', 0)} | {r['rotation_error_deg'].get('median', float('nan')):.4f} | "
                         f"{r['rotation_error_deg'].get('p90', float('nan')):.4f} | {r['direction_error_deg'].get('median', float('nan')):.4f} | "
                         f"{r['direction_error_deg'].get('p90', float('nan')):.4f} | {r['failures']} | "
                         f"{r['seconds_per_trial']['median']:.3f} |")
    lines += ["", f"Noise-free trials ({p['noise_free_trials']} per housing, same outlier share): largest errors.", "",
              "| housing | estimator | rotation max | direction max | relative scale error max | metric-scale trials |",
              "| --- | --- | --- | --- | --- | --- |"]
    for shape, e in doc["housings"].items():
        r = e["uw360_noise_free"]
        lines.append(f"| {shape} | uw360 | {r['rotation_error_deg']['max']:.2e} | {r['direction_error_deg']['max']:.2e} | "
                     f"{r['scale_relative_error']['max']:.2e} | {r['metric_scale_trials']} / {r['rotation_error_deg']['n']} |")
        if "pycolmap_noise_free" in e and e["pycolmap_noise_free"]["rotation_error_deg"].get("n"):
            r = e["pycolmap_noise_free"]
            lines.append(f"| {shape} | pycolmap | {r['rotation_error_deg']['max']:.2e} | - | {r['scale_relative_error']['max']:.2e} | - |")
    if "pycolmap" in doc:
        lines += ["", f"pycolmap {doc['pycolmap']['version']} ({doc['pycolmap']['encoding']}), "
                      f"{doc['pycolmap']['trials']} trials per housing, RANSAC threshold {p['threshold_rad']} (normalised)."]
    return "\n".join(lines) + "\n"


def _render_pair(size, device, yaw_deg=35.0, supersample=2):
    from pipeline import presets
    from pipeline.rsfm import evaluate

    base = presets.make("fukushima").cameras[0]
    cam = base.scaled(size[0] / base.width) if size is not None else base
    return cam, evaluate.render_pcv_pair(cam, evaluate.pcv_pair_poses(yaw_deg=yaw_deg), supersample=supersample,
                                         device=device)


def run_dense(device: str, repeats: int, json_path: Path | None, render_device: str | None = None) -> dict:
    import warp as wp

    from pipeline.geometry import kernel_camera
    from pipeline.rsfm import features, relative_pose
    from pipeline.rsfm.dense import MAX_ERROR_FACTOR, angular_pixel_size
    from pipeline.rsfm.reconstruct import refine_on_flow
    from profiling.harness import StageTimer
    from uwkernels.triangulate import dense_triangulate

    cam, r = _render_pair(MEGAPIXEL_SIZE, render_device or device)
    img1, img2 = r["images"]
    T12 = np.linalg.inv(r["T_world_cam"][0]) @ r["T_world_cam"][1]
    pitch = angular_pixel_size(cam)
    thr = 2.0 * pitch
    e1, e2 = features.enhance(img1), features.enhance(img2)
    m = features.match_images(e1, e2)
    o1, d1, _ = cam.unproject(m.pixels1)
    o2, d2, _ = cam.unproject(m.pixels2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rp = relative_pose(o1, d1, o2, d2, thr)
    t = rp.t * np.linalg.norm(T12[:3, 3])
    Hm = features.homography_from_matches(m.pixels1[rp.inliers], m.pixels2[rp.inliers])
    state = {}

    def flows():
        state["flow"] = features.dense_flow(e1, e2, prewarp=Hm)
        state["back"] = features.dense_flow(e2, e1, prewarp=np.linalg.inv(Hm))

    def consistency():
        state["fb"] = features.flow_consistency(state["flow"], state["back"])

    def pose_refine():
        state["R"], state["t"], _ = refine_on_flow(cam, state["flow"], state["fb"], rp.R, t, thr)

    kcam = kernel_camera(cam)
    H, W = cam.height, cam.width
    out = (wp.empty((H, W), dtype=wp.vec3f, device=device), wp.empty((H, W), dtype=wp.float32, device=device),
           wp.empty((H, W), dtype=wp.uint8, device=device))
    flows()
    consistency()
    pose_refine()
    flow_dev = wp.array(state["flow"].astype(np.float32), dtype=wp.vec2f, device=device)
    sigma = 0.5 * pitch

    import os

    bands = os.cpu_count() or 1

    def triangulate():
        dense_triangulate(kcam, flow_dev, state["R"], state["t"], sigma, MAX_ERROR_FACTOR * sigma + 1e-6,
                          math.radians(0.5), out=out, row_bands=bands)

    def upload_triangulate_download():
        fd = wp.array(state["flow"].astype(np.float32), dtype=wp.vec2f, device=device)
        dense_triangulate(kcam, fd, state["R"], state["t"], sigma, MAX_ERROR_FACTOR * sigma + 1e-6, math.radians(0.5),
                          out=out, row_bands=bands)
        P = out[0].numpy()
        V = out[2].numpy().astype(bool) & state["fb"]
        return P[V]

    host_repeats = max(3, repeats // 4)
    timer = StageTimer(device, warmup=2, repeats=repeats)
    timer.time("triangulate_kernel", triangulate)
    host = StageTimer("cpu", warmup=1, repeats=host_repeats)
    host.time("enhance_both", lambda: (features.enhance(img1), features.enhance(img2)))
    host.time("dis_flow_both_ways", flows)
    host.time("forward_backward_check", consistency)
    host.time("pose_refine_on_flow", pose_refine)
    host.time("upload_triangulate_download", upload_triangulate_download)
    pts = upload_triangulate_download()
    stages = {s["stage"]: s["median_ms"] for s in host.results() + timer.results()}
    total_ms = (stages["enhance_both"] + stages["dis_flow_both_ways"] + stages["forward_backward_check"]
                + stages["pose_refine_on_flow"] + stages["upload_triangulate_download"])
    setting = {"benchmark": "rsfm-dense", "size": [W, H], "pixels": W * H, "device": device,
               "points": int(pts.shape[0]), "host_stages_on": "cpu (OpenCV)", "cpu_row_bands": bands,
               "total_two_view_dense_s": total_ms / 1e3,
               "note": "total = enhancement + DIS flow both ways + forward-backward check + pose refinement on flow "
                       "+ triangulation with upload/download (sparse matching and relative pose excluded)"}
    print(host.table())
    print(timer.table())
    print(f"dense two-view reconstruction of {W * H / 1e6:.2f} MP on {device}: {total_ms / 1e3:.3f} s "
          f"({pts.shape[0]} points)")
    if json_path is not None:
        # The kernel stage is timed on the device (events on CUDA); the host stages on the CPU clock.
        timer.to_json(json_path, dict(setting, host_stages=host.results()))
        print(f"wrote {json_path}")
    return setting


def run_pcv(device: str, scale: float, yaws=(0.0, 35.0), beam_angle_deg: float = 60.0) -> dict:
    from pipeline import presets
    from pipeline.rsfm import evaluate

    cam = presets.make("fukushima").cameras[0].scaled(scale)
    doc = {"camera": f"fukushima preset scaled {scale:g} ({cam.width}x{cam.height})", "device": device,
           "beam_angle_design_deg": beam_angle_deg, "passes": {}}
    for yaw in yaws:
        r = evaluate.render_pcv_pair(cam, evaluate.pcv_pair_poses(yaw_deg=yaw), beam_angle_deg=beam_angle_deg,
                                     device=device)
        doc["passes"][f"yaw_{yaw:g}"] = evaluate.pcv_beam_experiment(cam, r, device=device)
        print(f"pcv yaw {yaw:g}: done", file=sys.stderr)
    return doc


def pcv_markdown(doc: dict) -> str:
    lines = ["# Refractive against conventional reconstruction on rendered pcv frames", "",
             f"{doc['camera']} in the fukushima acrylic cylinder; two frames 0.3 m apart, 1.9 m from the beams "
             f"(design angle {doc['beam_angle_design_deg']:g} deg); coastal water. Beam angle by the trimmed principal "
             "axis of each beam's reconstructed points (beam masks eroded 8 px); 'vs true points' applies the same "
             "estimator to the true surface points of the same pixels. Point errors: RMS of |error| / distance, "
             "after a similarity alignment for all (the conventional clouds have no scale).", "",
             "| pass | pipeline | beam angle | vs design | vs true points | rotation err | direction err | points RMS rel (aligned) | median rel (aligned) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, p in doc["passes"].items():
        rows = [("refractive", p["refractive"])] + [(f"conventional ({m})", c) for m, c in p["conventional"].items()]
        for label, e in rows:
            lines.append(f"| {name} | {label} | {e['beam_angle_deg']:.3f} | {e['beam_angle_error_deg']:+.3f} | "
                         f"{e['beam_angle_error_vs_true_points_deg']:+.3f} | {e['rotation_error_deg']:.3f} | "
                         f"{e['direction_error_deg']:.3f} | {e['cloud']['aligned_rms_rel']:.4f} | "
                         f"{e['cloud']['aligned_median_rel']:.4f} |")
        m = p["matches"]
        lines.append(f"| {name} | matches | raw {m['raw']} ({m['raw_good']} good) | enhanced {m['enhanced']} "
                     f"({m['enhanced_good']} good) | | | | | |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m profiling.bench_rsfm", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("part", choices=("protocol", "dense", "pcv"))
    ap.add_argument("--trials", type=int, default=DEFAULT_TRIALS, help="protocol trials per housing (default: 200)")
    ap.add_argument("--pycolmap-trials", type=int, default=DEFAULT_TRIALS,
                    help="protocol trials per housing also run through pycolmap (0: none)")
    ap.add_argument("--device", default="cpu", help="Warp device for dense and pcv (default: cpu)")
    ap.add_argument("--repeats", type=int, default=20, help="timed runs of the triangulation kernel (dense)")
    ap.add_argument("--scale", type=float, default=0.5, help="pcv: camera scale (default: 0.5; 1 on a GPU)")
    ap.add_argument("--out", default=str(RESULTS_DIR), help="results folder (default: profiling/results)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    if args.part == "protocol":
        doc = run_protocol(args.trials, args.pycolmap_trials)
        (out / "rsfm-protocol.json").write_text(json.dumps(doc, indent=2) + "\n")
        (out / "rsfm-protocol.md").write_text(protocol_markdown(doc))
        print(protocol_markdown(doc))
    elif args.part == "dense":
        tag = "cpu" if args.device == "cpu" else wp.get_device(args.device).name.split()[1].lower() \
            if len(wp.get_device(args.device).name.split()) > 1 else "cuda"
        run_dense(args.device, args.repeats, out / f"rsfm-dense-{tag}.json")
    else:
        doc = run_pcv(args.device, args.scale)
        suffix = "" if args.scale == 0.5 else f"-scale{args.scale:g}"
        (out / f"rsfm-pcv{suffix}.json").write_text(json.dumps(doc, indent=2, default=float) + "\n")
        (out / f"rsfm-pcv{suffix}.md").write_text(pcv_markdown(doc))
        print(pcv_markdown(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
