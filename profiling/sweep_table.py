"""How far a sweep table puts the matching's pixels from the sweep grid's.

The sweep grid holds one packed pixel per candidate and cell (4 bytes; 268 MB a frame at the published
setting, two thirds of the matching's bytes). A sweep table (``uwkernels.sweep``, StitchConfig.sweep_nodes)
stores the selected camera's pixel at K nodes per cell, uniform in inverse distance as the candidates are,
and interpolates each candidate between them (Catmull-Rom, as the blend table does). This builds the
stitcher's plan on the CPU with its grid, computes the nodes as the plan computes them
(``Stitcher.sweep_grid_into``), and compares the interpolated candidates with the exact grid: the pixel error
(px) where both give a pixel, and the candidates one gives and the other does not. Three rules ("ends"):
- "implemented": the table as the matching reads it: nodes unmasked, the candidates' pixels formed by the
  matching's own function (``sweep.table_pixels``: outer nodes extrapolated, an interval with one node missing
  continued from the other side), seen where the grid's visibility bits say so and the pixel is in the image;
- "extrapolate": nodes masked as the grid is, a candidate given only where both bracketing nodes are seen
  and its pixel falls in the mask (NumPy, ``catmull_rom``);
- "repeat": the same with the end node repeated in the end intervals, the blend table's rule before
  2026-12-24.
The grid itself rounds each pixel to 1 / pack_scale px (1/32 at 1216 px: ``sweep.pack_scale``), which sets the
scale of what is negligible. An analysis, not a benchmark: nothing here is timed. With K equal to the
candidates the table is the grid: every error is 0.

    python -m profiling.sweep_table [--setting published] [--matching 128] [--nodes 8 11 16 32] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def catmull_rom(nodes: np.ndarray, n: int, repeat_ends: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Candidates 0..n-1 of (K, ..., 2) node pixels (NaN: not seen), the nodes uniform in inverse distance over
    the same range as the candidates: ((n, ..., 2) pixels, (n, ...) valid), by the blend table's rule
    (``stitch._table_pixel``); repeat_ends: the end node repeated in the first and last interval instead of
    extrapolated, the rule before 2026-12-24."""
    k = nodes.shape[0]
    out = np.full((n,) + nodes.shape[1:], np.nan)
    ok = np.zeros((n,) + nodes.shape[1:-1], dtype=bool)
    for i in range(n):
        s = i * (k - 1) / (n - 1)
        i1 = min(int(s), k - 2)
        f = s - i1
        p1, p2 = nodes[i1], nodes[i1 + 1]
        # Past the first and the last node, and at nodes the camera cannot see: the inner two extrapolated.
        p0 = nodes[i1 - 1] if i1 > 0 else (nodes[0] if repeat_ends else np.full_like(p1, np.nan))
        p3 = nodes[i1 + 2] if i1 + 2 < k else (nodes[k - 1] if repeat_ends else np.full_like(p2, np.nan))
        p0 = np.where(np.isnan(p0), 2 * p1 - p2, p0)
        p3 = np.where(np.isnan(p3), 2 * p2 - p1, p3)
        c = 0.5 * (2 * p1 + (p2 - p0) * f + (2 * p0 - 5 * p1 + 4 * p2 - p3) * f * f
                   + (3 * p1 - p0 - 3 * p2 + p3) * f ** 3)
        valid = ~(np.isnan(p1[..., 0]) | np.isnan(p2[..., 0]))
        out[i] = np.where(valid[..., None], c, np.nan)
        ok[i] = valid
    return out, ok


def compare(exact: np.ndarray, table: np.ndarray, table_ok: np.ndarray, inside, step: float) -> dict:
    """exact (n, ..., 2) grid pixels (NaN: not seen); table pixels and validity; inside(pixels) -> bool, the
    image and mask test the grid applies; step: the grid's rounding step (px)."""
    seen = ~np.isnan(exact[..., 0])
    shown = table_ok & inside(table)
    both = seen & shown
    err = np.linalg.norm(table[both] - exact[both], axis=-1)
    return dict(candidates=int(seen.sum()), both=int(both.sum()),
                lost_share=float((seen & ~shown).sum() / max(seen.sum(), 1)),
                added_share=float((shown & ~seen).sum() / max(seen.sum(), 1)),
                err_median_px=float(np.median(err)), err_p99_px=float(np.quantile(err, 0.99)),
                err_p999_px=float(np.quantile(err, 0.999)), err_max_px=float(err.max()),
                over_step_share=float(np.mean(err > step)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--setting", default="published", help="a profiling.bench_stitch setting (its rig and "
                                                           "candidates; the matching grid is --matching)")
    ap.add_argument("--matching", type=int, default=128, help="matching grid size (cells sample the view)")
    ap.add_argument("--nodes", type=int, nargs="+", default=[8, 11, 16, 32])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import dataclasses

    import warp as wp

    from pipeline.stitching import Stitcher
    from profiling import report
    from profiling.bench_stitch import setting_config
    from uwkernels import sweep

    wp.config.quiet = True
    rig, cfg = setting_config(args.setting)
    cfg = dataclasses.replace(cfg, matching_size=args.matching, pano_width=256, pano_height=128)
    st = Stitcher(rig, dataclasses.replace(cfg, sweep_nodes=0), "cpu").build()  # the plan's sweep grid: the truth
    n, M = cfg.candidates, cfg.matching_size
    masks = st.masks.numpy().astype(bool)
    h, w = st.height, st.width

    def in_bounds(px):
        u, v = px[..., 0], px[..., 1]
        return (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)

    def inside_for(cams):
        def inside(px):
            ok = in_bounds(px)
            c = np.broadcast_to(cams, ok.shape)
            ui = np.clip(np.nan_to_num(np.floor(px[..., 0] + 0.5)), 0, w - 1).astype(int)  # in_image_mask's pixel
            vi = np.clip(np.nan_to_num(np.floor(px[..., 1] + 0.5)), 0, h - 1).astype(int)
            return ok & masks[np.maximum(c, 0), vi, ui] & (c >= 0)
        return inside

    rows = []
    for r, ref in zip(cfg.references, st.refs):
        exact = sweep.unpack_pixels(ref["sweep_uv"].numpy(), st.pack_scale)
        selected = ref["selected"].numpy()
        for k in args.nodes:
            grid = wp.full((k, M, M), sweep.PACKED_INVALID, dtype=wp.uint32, device="cpu")
            st.sweep_grid_into(ref, grid)
            # The nodes as the table would store them (packed like the grid).
            nodes = sweep.unpack_pixels(grid.numpy(), st.pack_scale)
            # the table as the matching reads it: nodes unmasked, the candidates' pixels formed by the kernel
            # (sweep.table_pixels), the grid's visibility, the image's bounds
            unmasked = wp.full((k, M, M), sweep.PACKED_INVALID, dtype=wp.uint32, device="cpu")
            st.sweep_grid_into(ref, unmasked, masked=False)
            uv = wp.empty((n, M, M), dtype=wp.vec2, device="cpu")
            formed = wp.empty((n, M, M), dtype=wp.uint8, device="cpu")
            wp.launch(sweep.table_pixels, dim=uv.shape, device="cpu", inputs=[unmasked, 1.0 / st.pack_scale],
                      outputs=[uv, formed])
            candidates = [("extrapolate", *catmull_rom(nodes, n)), ("repeat", *catmull_rom(nodes, n, repeat_ends=True)),
                          ("implemented", uv.numpy().astype(np.float64),
                           (formed.numpy() > 0) & ~np.isnan(exact[..., 0]))]
            for ends, table, ok in candidates:
                inside = in_bounds if ends == "implemented" else inside_for(selected)
                row = dict(reference=r, nodes=k, ends=ends,
                           **compare(exact, table, ok, inside, 1.0 / st.pack_scale))
                # the worst candidates: the error's 99th percentile per candidate (index 0: the farthest)
                err = np.linalg.norm(table - exact, axis=-1)
                row["p99_by_candidate_px"] = [round(float(np.nanquantile(e, 0.99)), 4) if np.isfinite(e).any()
                                              else None for e in err]
                rows.append(row)
                print(json.dumps({k2: v for k2, v in row.items() if k2 != "p99_by_candidate_px"}), file=sys.stderr)
    setting = dict(setting=args.setting, inputs=f"{len(rig.cameras)}x{w}x{h}", matching=M, candidates=n,
                   pack_scale=st.pack_scale)
    keys = ["reference", "nodes", "ends", "candidates", "err_median_px", "err_p99_px", "err_p999_px", "err_max_px",
            "over_step_share", "lost_share", "added_share"]
    out = Path(args.out) if args.out else RESULTS_DIR / f"sweep-table-{args.setting}.json"
    report.write(out, "Sweep table against the sweep grid", setting, {"rows": rows}, report.markdown_table(rows, keys))
    return 0


if __name__ == "__main__":
    sys.exit(main())
