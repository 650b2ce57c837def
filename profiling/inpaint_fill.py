"""Where the stitcher's inpainted distances go wrong, and what other fill rules would give.

Stitches a case of `profiling/eval_stitch.py` with the uwa360 rig: `underwater_exact` (clear water) or, with
--in-air, `in_air`, on the tank scene or (--scene pcv) the flooded containment. Then marches every hole of
the measured depth buffer along its parallax path in float64 (the test suite's NumPy reference march, both
sides, first distance found within the stitcher's ``inpaint_steps``) and records each side's distance and
step. Reports, over the inpainted pixels and over all known pixels, the metrics of eval_stitch for these
fill rules:
  farther   the farther of the two sides' distances (background into occlusion holes; inpaint_blend_ratio 1)
  nearer    the nearer of the two
  interp    inverse distance interpolated by the two step counts where both sides found one, else the one
  blendR    interp where the farther side is less than R times the nearer, else farther (R in BLEND_RATIOS;
            the stitcher's rule, StitchConfig.inpaint_blend_ratio, is blend2 by default)
and, for the stitcher's rule (at --blend-ratio), the share of holes filled from one side or both and the
error per 15-degree latitude band. Where both sides found a distance, each rule's error by how far apart
the two sides are (the ratio of the farther to the nearer): a wide ratio is an occlusion edge or a fill
across two surfaces, where the farther rule is meant to win. An analysis, not a benchmark: nothing here is
timed.

    python -m profiling.inpaint_fill [--scene tank|pcv] [--in-air] [--scale 0.3 --matching 256 --pano 768x384]
                                     [--out DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

FAR = 3.0e38
RATIO_BINS = ((1.0, 1.05), (1.05, 1.3), (1.3, 2.0), (2.0, np.inf))
BLEND_RATIOS = (2.0, 2.5, 3.0)


def fill_rules(found, steps) -> dict:
    from tests.reference.stitch_ref import fill_holes  # the stitcher's rule in float64

    both = (found[0] > 0) & (found[1] > 0)
    farther = fill_holes(found, steps, 1.0)
    rules = {"farther": farther, "nearer": np.where(both, np.minimum(found[0], found[1]), farther),
             "interp": fill_holes(found, steps, np.inf)}
    for r in BLEND_RATIOS:
        rules[f"blend{r:g}"] = fill_holes(found, steps, r)
    return rules


def main(argv=None) -> int:
    import warp as wp

    from pipeline.presets import make
    from pipeline.rig import Rig
    from pipeline.stitching import StitchConfig, metrics
    from pipeline.synth import scenes
    from pipeline.synth.render import SynthSettings
    from profiling.eval_stitch import evaluate, render, truth_panorama
    from tests.reference import stitch_ref  # the float64 reference march of the test suite

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--scale", type=float, default=0.3)
    ap.add_argument("--matching", type=int, default=256)
    ap.add_argument("--candidates", type=int, default=32)
    ap.add_argument("--pano", default="768x384")
    ap.add_argument("--scene", choices=("tank", "pcv"), default="tank")
    ap.add_argument("--blend-ratio", type=float, default=None,
                    help="the stitcher's inpaint_blend_ratio (default: StitchConfig's)")
    ap.add_argument("--in-air", action="store_true", help="cameras without housing, no water (eval_stitch's in_air)")
    ap.add_argument("--out", default=None, help="folder for inpaint-fill-SCENE-CASE.json and .md (default: print only)")
    args = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    pw, ph = (int(v) for v in args.pano.split("x"))
    rig = Rig([c.scaled(args.scale) for c in make("uwa360").cameras], name="uwa360")
    case = "underwater_exact"
    if args.in_air:
        rig, case = Rig([dataclasses.replace(c, housing=None) for c in rig.cameras], name="uwa360-air"), "in_air"
    cfg = StitchConfig(candidates=args.candidates, matching_size=args.matching, pano_width=pw, pano_height=ph)
    if args.blend_ratio is not None:
        cfg = dataclasses.replace(cfg, inpaint_blend_ratio=args.blend_ratio)
    settings = SynthSettings(supersample=2, water="none" if args.in_air else "clear")
    renderer, frames = render(rig, getattr(scenes, args.scene)(), settings, args.device, np.eye(4))
    truth_rgb, truth = truth_panorama(renderer, rig.panorama_centre(cfg.references), pw, ph, args.device)
    m, out, st = evaluate(rig, frames, truth_rgb, truth, cfg, args.device, case)

    measured = out["measured"]
    depth = np.where(measured, out["distance"], FAR).astype(np.float32)
    rows, cols, found, steps = stitch_ref.march_parallax(depth, st.baselines.numpy(), st.axes.numpy(),
                                                         cfg.inpaint_steps, FAR)
    rules = fill_rules(found, steps)
    stitcher_rule = stitch_ref.fill_holes(found, steps, cfg.inpaint_blend_ratio)
    agree = float(np.mean(np.isclose(stitcher_rule, out["distance"][rows, cols], rtol=1e-5, atol=1e-6)))
    known = np.where(measured, out["distance"], 0.0)
    report = {"setting": dict(device=args.device, scale=args.scale, matching=args.matching, candidates=args.candidates,
                              pano=args.pano, inpaint_steps=cfg.inpaint_steps,
                              inpaint_blend_ratio=cfg.inpaint_blend_ratio, scene=args.scene, case=case),
              "stitcher": {k: m[k] for k in ("coverage", "inv_mae", "bad_0.1", "measured_coverage", "measured_inv_mae")},
              "reference_agrees_with_stitcher": agree, "rules": {}}
    for name, fill in rules.items():
        holes = np.zeros_like(known)
        holes[rows, cols] = fill
        full = known.copy()
        full[rows, cols] = fill
        report["rules"][name] = {"inpainted": {k: metrics.distance_metrics(holes, truth)[k] for k in ("coverage", "inv_mae", "bad_0.1")},
                                 "all": {k: metrics.distance_metrics(full, truth)[k] for k in ("coverage", "inv_mae", "bad_0.1")}}
    fill, tr = stitcher_rule, truth[rows, cols]
    ok = (fill > 0) & (tr > 0)
    err = np.abs(1.0 / np.where(ok, fill, 1.0) - 1.0 / np.where(ok, tr, 1.0))
    both = (found[0] > 0) & (found[1] > 0)
    report["sides"] = {name: {"share": float((ok & sel).sum() / max(ok.sum(), 1)), "inv_mae": float(err[ok & sel].mean())}
                       for name, sel in (("one", ~both), ("both", both))}
    ratio = stitch_ref.side_ratio(found)
    report["ratios"] = []
    for lo, hi in RATIO_BINS:
        sel = both & (tr > 0) & (ratio >= lo) & (ratio < hi)
        if sel.any():
            report["ratios"].append({"ratio": f"{lo:g}..{hi:g}", "share_of_both": float(sel.sum() / max((both & (tr > 0)).sum(), 1)),
                                     "inv_mae": {name: float(np.abs(1.0 / rule[sel] - 1.0 / tr[sel]).mean())
                                                 for name, rule in rules.items()}})
    lat = 90.0 - (rows + 0.5) * 180.0 / ph
    report["bands"] = []
    for lo in range(90, -90, -15):
        sel = ok & (lat < lo) & (lat >= lo - 15)
        if sel.any():
            report["bands"].append({"latitude": f"{lo}..{lo - 15}", "pixels": int(sel.sum()),
                                    "inv_mae": float(err[sel].mean()),
                                    "mean_steps": float(np.maximum(steps[0], steps[1])[sel].mean())})
    text = _markdown(report)
    print(text)
    if args.out:
        folder = Path(args.out)
        folder.mkdir(parents=True, exist_ok=True)
        stem = f"inpaint-fill-{args.scene}-{case}"
        (folder / f"{stem}.json").write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
        (folder / f"{stem}.md").write_text(text, encoding="utf-8")
    return 0


def _markdown(r) -> str:
    s = r["setting"]
    lines = [f"# Inpainting fill rules ({s['device']})", "", "```", json.dumps(s), "```", "",
             f"The float64 reference march reproduces the stitcher's inpainted distances on "
             f"{100 * r['reference_agrees_with_stitcher']:.1f} % of the holes (the plan's cubics follow the exact "
             f"path within 0.1 px). Metrics as in eval_stitch (inverse distance, 1/m).", "",
             "| rule | inpainted: coverage | inv_mae | bad_0.1 | all known: inv_mae | bad_0.1 |", "|---|---|---|---|---|---|"]
    for name, v in r["rules"].items():
        lines.append(f"| {name} | {v['inpainted']['coverage']:.3f} | {v['inpainted']['inv_mae']:.4f} | "
                     f"{v['inpainted']['bad_0.1']:.3f} | {v['all']['inv_mae']:.4f} | {v['all']['bad_0.1']:.4f} |")
    lines += ["", "Holes filled by the stitcher's rule, by how many sides found a distance:", "",
              "| sides | share | inv_mae |", "|---|---|---|"]
    lines += [f"| {k} | {v['share']:.3f} | {v['inv_mae']:.4f} |" for k, v in r["sides"].items()]
    names = list(r["rules"])
    lines += ["", "Holes where both sides found a distance, by the ratio of the farther side to the nearer "
              "(inverse MAE of each rule):", "", "| ratio | share | " + " | ".join(names) + " |",
              "|---|---|" + "---|" * len(names)]
    lines += [f"| {b['ratio']} | {b['share_of_both']:.3f} | " + " | ".join(f"{b['inv_mae'][n]:.4f}" for n in names) + " |"
              for b in r["ratios"]]
    lines += ["", "By latitude (the stitcher's rule):", "", "| latitude | pixels | inv_mae | mean steps marched |",
              "|---|---|---|---|"]
    lines += [f"| {b['latitude']} | {b['pixels']} | {b['inv_mae']:.4f} | {b['mean_steps']:.1f} |" for b in r["bands"]]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
