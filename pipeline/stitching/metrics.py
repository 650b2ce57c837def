"""Accuracy of a stitched panorama against ground truth: the metrics UWA360CAM and Meuleman et al. report.

Inverse-distance errors are in 1/m over pixels where both the estimate and the truth are known; the
coverage (share of truth pixels with an estimate) is reported beside them, since a method can look good
by leaving hard pixels out. PSNR and SSIM compare 8-bit colour panoramas over pixels the truth covers.
"""

from __future__ import annotations

import numpy as np

BAD_THRESHOLDS = (0.1, 0.4)  # inverse-distance error thresholds (1/m) of the published evaluation


def distance_metrics(estimate, truth) -> dict:
    """estimate, truth: (H, W) distances in metres, 0 or non-finite = unknown."""
    est = np.asarray(estimate, dtype=np.float64)
    gt = np.asarray(truth, dtype=np.float64)
    known_gt = np.isfinite(gt) & (gt > 0)
    known = known_gt & np.isfinite(est) & (est > 0)
    out = {"coverage": float(known.sum() / max(known_gt.sum(), 1)), "pixels": int(known.sum())}
    if not known.any():
        out.update(inv_mae=float("nan"), inv_rmse=float("nan"), **{f"bad_{t}": float("nan") for t in BAD_THRESHOLDS})
        return out
    err = np.abs(1.0 / est[known] - 1.0 / gt[known])
    out["inv_mae"] = float(err.mean())
    out["inv_rmse"] = float(np.sqrt(np.mean(err**2)))
    for t in BAD_THRESHOLDS:
        out[f"bad_{t}"] = float(np.mean(err > t))
    out["rel_median"] = float(np.median(np.abs(est[known] - gt[known]) / gt[known]))
    return out


def psnr(a, b, valid=None) -> float:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if valid is None:
        valid = np.ones(a.shape[:2], bool)
    mse = np.mean((a[valid] - b[valid]) ** 2)
    return float("inf") if mse == 0 else float(10.0 * np.log10(255.0**2 / mse))


def ssim(a, b, valid=None) -> float:
    """Mean SSIM (Wang et al. 2004: Gaussian window sigma 1.5, K1 0.01, K2 0.03) over channels and valid pixels."""
    import cv2

    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim == 2:
        a = a[..., None]
        b = b[..., None]
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    vals = []
    for ch in range(a.shape[2]):
        x, y = a[..., ch], b[..., ch]
        blur = lambda z: cv2.GaussianBlur(z, (11, 11), 1.5)
        mx, my = blur(x), blur(y)
        sxx = blur(x * x) - mx * mx
        syy = blur(y * y) - my * my
        sxy = blur(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
        vals.append(s if valid is None else s[valid])
    return float(np.mean(np.concatenate([v.ravel() for v in vals])))


def colour_metrics(estimate_bgr, truth_bgr, valid=None) -> dict:
    return {"psnr": psnr(estimate_bgr, truth_bgr, valid), "ssim": ssim(estimate_bgr, truth_bgr, valid)}
