"""Stitching accuracy on rendered scenes with ground truth (issue: sphere-sweep stitching).

Renders the `tank` scene through the uwa360 rig and stitches it, then compares with the ground-truth
panorama rendered from the stitcher's panorama centre (in water, no housing):
- in_air: cameras without housing, no water, stitched with the exact in-air model;
- underwater_exact: cameras in the closed acrylic tube, clear water, stitched with the physical housing model;
- underwater_inair_ds: the same underwater frames stitched with a plain in-air Double Sphere model of each
  camera (a DS lens fitted to the camera's own lens in air, the housing ignored), what a user gets without
  a refractive model;
- underwater_vignetted_raw / _compensated: vignetting and per-camera gains on the underwater frames, stitched
  without and with the gains and vignetting estimated from the overlaps (pipeline.stitching.photometric).
Metrics: inverse-distance MAE and RMSE (1/m), share of pixels with inverse-distance error over 0.1 and 0.4,
coverage (also over the measured pixels alone, measured_*: those not inpainted), and PSNR / SSIM of the
colour panorama over the pixels the stitcher coloured.
Run: python -m profiling.eval_stitch --device cpu   (or cuda:0 for the published size)
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from pipeline.argtypes import COST_PRECISION_DEFAULT_TEXT

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def fit_ds_in_air(cam):
    """A Double Sphere camera fitted to ``cam``'s lens alone (in air), over its whole valid image."""
    from scipy.optimize import least_squares

    from pipeline.rig import Camera

    bare = dataclasses.replace(cam, housing=None)
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, 60), np.linspace(0, cam.height - 1, 45))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    _, rays, ok = bare.unproject(uv)
    uv, rays = uv[ok], rays[ok]
    p = dict(zip(("fx", "fy", "cx", "cy"), cam.params[:4]))
    xi0 = cam.params[4] if cam.model == "ts" else 0.0
    alpha0 = cam.params[6] if cam.model == "ts" else 0.6
    x0 = np.array([p["fx"] * (1 - alpha0), p["fy"] * (1 - alpha0), p["cx"], p["cy"], xi0, alpha0])

    def residual(x):
        c = Camera("ds", x, cam.width, cam.height, cam.T_rig_cam, None, cam.name, None, cam.fov_deg)
        uv2, ok2 = c.project(rays)
        r = uv2 - uv
        r[~ok2] = 50.0  # a ray the candidate cannot project counts as a large miss
        return r.ravel()

    sol = least_squares(residual, x0, x_scale=np.array([100, 100, 10, 10, 0.05, 0.05]),
                        bounds=([1, 1, -1e4, -1e4, -0.99, 0.0], [1e4, 1e4, 1e4, 1e4, 0.99, 0.999]))
    rms = float(np.sqrt(np.mean(sol.fun**2)))
    return Camera("ds", sol.x, cam.width, cam.height, cam.T_rig_cam, None, cam.name, None, cam.fov_deg), rms


def render(rig, scene, settings, device, T_world_rig):
    from pipeline.synth.render import SceneRenderer, to_png8

    r = SceneRenderer(scene, rig, settings, device).build()
    frames = r.render_cameras(T_world_rig)
    return r, [np.ascontiguousarray(to_png8(f.image)[..., ::-1]) for f in frames]


def truth_panorama(renderer, centre_world, width, height, device):
    from uwkernels import render as kr

    buf = kr.render_panorama(centre_world, np.eye(3), width, height, renderer.scene_arrays, renderer.options,
                             device=device, row_bands=renderer.row_bands)
    from pipeline.synth.render import to_png8

    distance = buf.distance.numpy().copy()
    distance[buf.valid.numpy() == 0] = 0.0
    return np.ascontiguousarray(to_png8(buf.image.numpy())[..., ::-1]), distance


def evaluate(rig, frames, truth_rgb, truth_dist, cfg, device, label):
    from pipeline.stitching import Stitcher, metrics

    t0 = time.perf_counter()
    st = Stitcher(rig, cfg, device).build()
    plan_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    out = st.stitch_numpy(frames)
    frame_s = time.perf_counter() - t1
    m = metrics.distance_metrics(out["distance"], truth_dist)
    # The same metrics over the pixels whose distance was measured (not inpainted).
    measured = metrics.distance_metrics(np.where(out["measured"], out["distance"], 0.0), truth_dist)
    m.update({f"measured_{k}": measured[k] for k in ("coverage", "inv_mae", "bad_0.1")})
    coloured = out["rgb"].sum(-1) > 0
    m.update(metrics.colour_metrics(out["rgb"], truth_rgb, coloured & (truth_dist > 0)))
    m.update(label=label, plan_s=round(plan_s, 2), frame_s=round(frame_s, 3))
    return m, out, st


def main(argv=None) -> int:
    import warp as wp

    from pipeline.stitching.options import add_kernel_options, kernel_overrides
    from profiling import report
    from uwkernels import coststore

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--scale", type=float, default=None, help="camera scale (default 0.25 CPU, 0.6 CUDA)")
    ap.add_argument("--matching", type=int, default=None)
    ap.add_argument("--candidates", type=int, default=32)
    ap.add_argument("--pano", default=None, help="WxH (default 512x256 CPU, 2048x1024 CUDA)")
    ap.add_argument("--supersample", type=int, default=2)
    ap.add_argument("--cost-precision", choices=tuple(coststore.PRECISIONS), default=None,
                    help=f"storage of the cost volume (StitchConfig.cost_precision; default: "
                         f"{COST_PRECISION_DEFAULT_TEXT})")
    add_kernel_options(ap)
    ap.add_argument("--inpaint-blend-ratio", type=float, default=None,
                    help="StitchConfig.inpaint_blend_ratio (default: StitchConfig's; 1: the farther side everywhere)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    cuda = args.device != "cpu"
    scale = args.scale or (0.6 if cuda else 0.2)
    matching = args.matching or (1024 if cuda else 160)
    pw, ph = (int(v) for v in (args.pano or ("2048x1024" if cuda else "384x192")).split("x"))

    from pipeline.presets import make
    from pipeline.rig import Rig
    from pipeline.stitching import StitchConfig, photometric
    from pipeline.synth import scenes
    from pipeline.synth.render import SynthSettings

    base = make("uwa360")
    rig = Rig([c.scaled(scale) for c in base.cameras], name="uwa360")
    rig_air = Rig([dataclasses.replace(c, housing=None) for c in rig.cameras], name="uwa360-air")
    scene = scenes.tank()
    T_world_rig = np.eye(4)
    cfg = StitchConfig(candidates=args.candidates, matching_size=matching, pano_width=pw, pano_height=ph,
                       cost_precision=args.cost_precision)
    if args.inpaint_blend_ratio is not None:
        cfg = dataclasses.replace(cfg, inpaint_blend_ratio=args.inpaint_blend_ratio)
    cfg = dataclasses.replace(cfg, **kernel_overrides(args))
    centre = rig.panorama_centre(cfg.references)
    results = []

    clean_air = SynthSettings(supersample=args.supersample, water="none")
    clear = SynthSettings(supersample=args.supersample, water="clear")
    vignetted = dataclasses.replace(clear, vignetting=True)

    r_air, frames_air = render(rig_air, scene, clean_air, args.device, T_world_rig)
    truth_air = truth_panorama(r_air, centre, pw, ph, args.device)
    results.append(evaluate(rig_air, frames_air, *truth_air, cfg, args.device, "in_air")[0])

    r_w, frames_w = render(rig, scene, clear, args.device, T_world_rig)
    truth_w = truth_panorama(r_w, centre, pw, ph, args.device)
    results.append(evaluate(rig, frames_w, *truth_w, cfg, args.device, "underwater_exact")[0])

    fitted = [fit_ds_in_air(c) for c in rig.cameras]
    rig_ds = Rig([f[0] for f in fitted], name="uwa360-inair-ds")
    m, _, _ = evaluate(rig_ds, frames_w, *truth_w, cfg, args.device, "underwater_inair_ds")
    m["ds_fit_rms_px"] = [round(f[1], 3) for f in fitted]
    results.append(m)

    r_v, frames_v = render(rig, scene, vignetted, args.device, T_world_rig)
    gains_true = np.array([[1.15, 1.0, 0.9], [0.9, 1.0, 1.1], [1.0, 1.1, 0.95], [0.95, 0.92, 1.05]])
    frames_v = [np.clip(f.astype(np.float64) * g[::-1], 0, 255).astype(np.uint8) for f, g in zip(frames_v, gains_true)]
    m_raw, _, st_raw = evaluate(rig, frames_v, *truth_w, cfg, args.device, "underwater_vignetted_raw")
    results.append(m_raw)
    gains, vig = photometric.estimate(st_raw, frames_v)
    cfg_c = dataclasses.replace(cfg, gains=tuple(map(tuple, gains)), vignetting=tuple(map(tuple, vig)))
    m_c, _, _ = evaluate(rig, frames_v, *truth_w, cfg_c, args.device, "underwater_vignetted_compensated")
    m_c["estimated_gains"] = np.round(gains, 3).tolist()
    m_c["estimated_vignetting"] = np.round(vig[0], 3).tolist()
    results.append(m_c)

    chosen = cfg.for_device(args.device, len(rig.cameras))  # the device's kernel choices, as the stitcher took them
    setting = dict(device=args.device, scale=scale, cameras=f"4x{rig.cameras[0].width}x{rig.cameras[0].height}",
                   matching=matching, candidates=args.candidates, pano=f"{pw}x{ph}", supersample=args.supersample,
                   scene="tank", rig_pose="identity",
                   cost_precision=chosen.cost_precision, image_precision=chosen.image_precision, sampler=chosen.sampler,
                   matching_order=chosen.matching_order, sweep_nodes=chosen.sweep_nodes,
                   inpaint_blend_ratio=cfg.inpaint_blend_ratio)
    keys = ["label", "coverage", "inv_mae", "inv_rmse", "bad_0.1", "bad_0.4", "measured_coverage", "measured_inv_mae",
            "measured_bad_0.1", "psnr", "ssim", "frame_s"]
    kind = "cpu" if args.device == "cpu" else wp.get_device(args.device).name.replace(" ", "-").lower()
    out = Path(args.out) if args.out else RESULTS_DIR / f"stitch-accuracy-{kind}.json"
    report.write(out, f"Stitching accuracy ({kind})", setting, {"results": results}, report.markdown_table(results, keys))
    return 0


if __name__ == "__main__":
    sys.exit(main())
