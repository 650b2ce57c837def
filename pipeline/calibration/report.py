"""Calibration reports: error statistics per camera and per view, outlier flags, the JSON report and PNG
plots (residuals over the image, error per view), drawn with OpenCV.

Error figures are per corner: e = |u_predicted - u_detected| (pixels, a 2-D distance). RMS =
sqrt(mean(e^2)) (OpenCV's calibrateCamera figure) and mean = mean(e) (the UWA360CAM paper's Table II
figure) are both reported.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import FormatError

# A view is flagged as an outlier when its RMS exceeds both this multiple of the median view RMS and
# OUTLIER_VIEW_MIN_PX.
OUTLIER_VIEW_FACTOR = 3.0
OUTLIER_VIEW_MIN_PX = 1.0
# PNG plot sizes and residual magnification.
PLOT_WIDTH_PX = 1200
BAR_PLOT_SIZE = (1200, 500)
ARROW_GAIN = 50.0
_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
            (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def error_stats(errors) -> dict:
    """Statistics (pixels or the residual's unit) of per-corner error magnitudes (N,)."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return {"n": 0, "rms": None, "mean": None, "median": None, "p90": None, "max": None}
    return {"n": int(e.size), "rms": float(np.sqrt(np.mean(e * e))), "mean": float(np.mean(e)),
            "median": float(np.median(e)), "p90": float(np.percentile(e, 90)), "max": float(np.max(e))}


def view_table(names, view_index, errors, outlier_corners=None) -> list:
    """Per-view statistics with an outlier flag. view_index (N,) indexes names; errors (N,) per corner;
    outlier_corners (N,) bool marks corners left out of the final solve (their errors are not counted)."""
    errors = np.asarray(errors, dtype=np.float64)
    view_index = np.asarray(view_index)
    out_c = np.zeros(errors.size, bool) if outlier_corners is None else np.asarray(outlier_corners, bool)
    rows = []
    for v, name in enumerate(names):
        sel = view_index == v
        s = error_stats(errors[sel & ~out_c])
        s.update(view=name, outlier_corners=int((sel & out_c).sum()))
        rows.append(s)
    rms = np.array([r["rms"] for r in rows if r["rms"] is not None])
    med = float(np.median(rms)) if rms.size else 0.0
    for r in rows:
        r["outlier_view"] = bool(r["rms"] is not None and r["rms"] > max(OUTLIER_VIEW_FACTOR * med, OUTLIER_VIEW_MIN_PX))
    return rows


def write_json(path, doc: dict) -> None:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(_plain(doc), indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise FormatError(path, f"cannot write the report: {exc.strerror or exc}") from None


def _plain(x):
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def plot_residuals(path, width: int, height: int, corners, residuals, view_index, title: str) -> None:
    """PNG of the detected corners over the image area, each with its residual vector magnified
    ARROW_GAIN times, coloured by view."""
    import cv2

    scale = PLOT_WIDTH_PX / float(width)
    H = int(round(height * scale)) + 40
    img = np.full((H, PLOT_WIDTH_PX, 3), 255, np.uint8)
    cv2.rectangle(img, (0, 40), (PLOT_WIDTH_PX - 1, H - 1), (0, 0, 0), 1)
    corners = np.asarray(corners, dtype=np.float64)
    residuals = np.asarray(residuals, dtype=np.float64)
    for c, r, v in zip(corners, residuals, np.asarray(view_index)):
        if not np.all(np.isfinite(r)):
            continue
        colour = _PALETTE[int(v) % len(_PALETTE)][::-1]
        p0 = (int(round(c[0] * scale)), int(round(c[1] * scale)) + 40)
        p1 = (int(round((c[0] + ARROW_GAIN * r[0]) * scale)), int(round((c[1] + ARROW_GAIN * r[1]) * scale)) + 40)
        cv2.circle(img, p0, 2, colour, -1)
        cv2.line(img, p0, p1, colour, 1, cv2.LINE_AA)
    cv2.putText(img, f"{title}  (residuals x{ARROW_GAIN:g})", (8, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 1,
                cv2.LINE_AA)
    _write_png(path, img)


def plot_views(path, rows: list, title: str, unit: str = "px") -> None:
    """PNG bar chart of each view's RMS error; outlier views in red."""
    import cv2

    W, H = BAR_PLOT_SIZE
    img = np.full((H, W, 3), 255, np.uint8)
    top, bottom, left = 50, H - 60, 70
    values = [r["rms"] or 0.0 for r in rows]
    vmax = max(values + [1e-9]) * 1.1
    n = max(1, len(rows))
    bw = (W - left - 20) / n
    cv2.line(img, (left, bottom), (W - 10, bottom), (0, 0, 0), 1)
    cv2.line(img, (left, top), (left, bottom), (0, 0, 0), 1)
    for k in range(5):
        val = vmax * k / 4
        y = int(bottom - (bottom - top) * k / 4)
        cv2.putText(img, f"{val:.3g}", (5, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (r, v) in enumerate(zip(rows, values)):
        x0 = int(left + i * bw + 0.1 * bw)
        x1 = int(left + (i + 1) * bw - 0.1 * bw)
        y = int(bottom - (bottom - top) * v / vmax)
        colour = (40, 40, 214) if r.get("outlier_view") else (180, 119, 31)
        cv2.rectangle(img, (x0, y), (max(x0 + 1, x1), bottom), colour, -1)
        if n <= 40:
            label = str(r.get("view", i))[:10]
            cv2.putText(img, label, (x0, bottom + 15 + 12 * (i % 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1,
                        cv2.LINE_AA)
    cv2.putText(img, f"{title}: RMS error per view ({unit}); red = outlier view", (8, 28), cv2.FONT_HERSHEY_SIMPLEX,
                0.6, (0, 0, 0), 1, cv2.LINE_AA)
    _write_png(path, img)


def _write_png(path, img) -> None:
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise FormatError(path, "cannot write the plot (cv2.imwrite failed)")
