"""Image front end: underwater enhancement, sparse feature matching and dense optical flow (OpenCV).

- ``enhance``: the colour and contrast correction applied before matching (the RSfM paper enhanced its
  frames first): a grey-world white balance on robust channel means (water absorbs red first, so
  underwater frames are blue-green), then CLAHE local contrast on the lightness of CIE Lab.
- ``detect`` / ``match`` / ``match_images``: SIFT (or ORB) features, Lowe's ratio test and a mutual
  (cross) check.
- ``dense_flow``: DIS optical flow on grey images; ``flow_consistency``: forward-backward check.

Images are (H, W, 3) uint8 RGB or (H, W) uint8 grey; pixel coordinates have centres at integers.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Enhancement defaults: channel means over the 1st-99th percentile range, CLAHE clip limit and tile grid.
WB_PERCENTILES = (1.0, 99.0)
CLAHE_CLIP = 2.0
CLAHE_TILES = 8
# Matching defaults.
RATIO = 0.8
MAX_FEATURES = 8000
DIS_PRESETS = ("ultrafast", "fast", "medium")
_REMAP_ROW = 4096


def to_gray(image) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    if img.ndim == 2:
        return img if img.dtype == np.uint8 else np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB or (H, W) grey image, got shape {img.shape}")
    return cv2.cvtColor(np.ascontiguousarray(img, dtype=np.uint8), cv2.COLOR_RGB2GRAY)


def white_balance(image) -> np.ndarray:
    """Grey-world white balance: each channel scaled so that its mean over the central percentile range
    equals the mean of the three (uint8 RGB in and out)."""
    img = np.asarray(image, dtype=np.float32)
    means = []
    for c in range(3):
        ch = img[..., c]
        lo, hi = np.percentile(ch, WB_PERCENTILES)
        sel = ch[(ch >= lo) & (ch <= hi)]
        means.append(float(sel.mean()) if sel.size else float(ch.mean()))
    means = np.maximum(np.array(means), 1.0)
    gain = means.mean() / means
    return np.clip(img * gain + 0.5, 0, 255).astype(np.uint8)


def enhance(image, clip_limit: float = CLAHE_CLIP, tiles: int = CLAHE_TILES, balance: bool = True) -> np.ndarray:
    """Underwater colour and contrast correction: grey-world white balance (``balance``), then CLAHE on
    the L channel of CIE Lab (clip_limit, tiles x tiles grid). (H,W,3) uint8 RGB in and out; a grey image
    gets CLAHE only."""
    import cv2

    img = np.asarray(image)
    clahe = cv2.createCLAHE(clipLimit=float(clip_limit), tileGridSize=(int(tiles), int(tiles)))
    if img.ndim == 2:
        return clahe.apply(to_gray(img))
    rgb = white_balance(img) if balance else np.ascontiguousarray(img, dtype=np.uint8)
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB)
    lab[..., 0] = clahe.apply(np.ascontiguousarray(lab[..., 0]))
    return cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)


@dataclasses.dataclass
class Features:
    """keypoints (K,2) float64 pixels; descriptors (K, D) (float32 for SIFT, uint8 for ORB); method."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    method: str

    def __len__(self) -> int:
        return self.keypoints.shape[0]


def detect(image, method: str = "sift", max_features: int = MAX_FEATURES, mask=None) -> Features:
    """Detect and describe features. mask: optional (H,W) uint8, non-zero where features may lie."""
    import cv2

    gray = to_gray(image)
    if method == "sift":
        det = cv2.SIFT_create(nfeatures=int(max_features))
    elif method == "orb":
        det = cv2.ORB_create(nfeatures=int(max_features))
    else:
        raise ValueError(f"unknown feature method {method!r}; known: sift, orb")
    kps, desc = det.detectAndCompute(gray, None if mask is None else np.asarray(mask, dtype=np.uint8))
    pts = np.array([kp.pt for kp in kps], dtype=np.float64).reshape(-1, 2)
    if desc is None:
        desc = np.zeros((0, 128 if method == "sift" else 32), dtype=np.float32 if method == "sift" else np.uint8)
    return Features(pts, desc, method)


def match(f1: Features, f2: Features, ratio: float = RATIO, cross_check: bool = True) -> np.ndarray:
    """(M,2) int indices (into f1, f2) of matches that pass Lowe's ratio test (nearest / second nearest
    distance < ratio) and, with cross_check, are each other's nearest neighbours."""
    import cv2

    if len(f1) < 2 or len(f2) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    norm = cv2.NORM_L2 if f1.method == "sift" else cv2.NORM_HAMMING
    bf = cv2.BFMatcher(norm)
    knn = bf.knnMatch(f1.descriptors, f2.descriptors, k=2)
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    out = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    if cross_check and out.size:
        back = bf.match(f2.descriptors, f1.descriptors)
        best_back = np.full(len(f2), -1, dtype=np.int64)
        for m in back:
            best_back[m.queryIdx] = m.trainIdx
        out = out[best_back[out[:, 1]] == out[:, 0]]
    return out


@dataclasses.dataclass
class Matches:
    """pixels1, pixels2: (M,2) float64 matched pixels; idx: (M,2) indices into the two feature sets."""

    pixels1: np.ndarray
    pixels2: np.ndarray
    idx: np.ndarray
    features1: Features
    features2: Features

    def __len__(self) -> int:
        return self.idx.shape[0]


def match_images(image1, image2, method: str = "sift", ratio: float = RATIO, max_features: int = MAX_FEATURES,
                 mask1=None, mask2=None) -> Matches:
    """Features of both images and their ratio-tested, cross-checked matches."""
    f1 = detect(image1, method, max_features, mask1)
    f2 = detect(image2, method, max_features, mask2)
    idx = match(f1, f2, ratio)
    return Matches(f1.keypoints[idx[:, 0]], f2.keypoints[idx[:, 1]], idx, f1, f2)


def homography_from_matches(pixels1, pixels2, threshold_px: float = 3.0):
    """The homography (3,3) taking image-1 pixels to image-2 pixels that most matches (N,2) agree with
    (OpenCV RANSAC), or None with fewer than 8 matches or no consensus. A pre-warp for dense flow."""
    import cv2

    p1 = np.asarray(pixels1, dtype=np.float64).reshape(-1, 2)
    p2 = np.asarray(pixels2, dtype=np.float64).reshape(-1, 2)
    if p1.shape[0] < 8:
        return None
    Hm, _ = cv2.findHomography(p1, p2, cv2.RANSAC, float(threshold_px))
    return None if Hm is None else np.asarray(Hm, dtype=np.float64)


def dense_flow(image1, image2, preset: str = "medium", prewarp=None) -> np.ndarray:
    """(H,W,2) float32 DIS optical flow from image 1 to image 2: pixel (row, col) of image 1 moves to
    (col + flow[...,0], row + flow[...,1]) in image 2.

    prewarp: optional homography (3,3) taking image-1 pixels near their image-2 positions (for example
    ``homography_from_matches``). Image 2 is warped by it first, so DIS only has to find the residual
    (parallax) motion; frames far apart move by more than DIS's coarsest scale can follow. The result is
    composed back: flow(x) = H (x + f'(x)) - x.
    """
    import cv2

    if preset not in DIS_PRESETS:
        raise ValueError(f"unknown DIS preset {preset!r}; known: {', '.join(DIS_PRESETS)}")
    code = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}[preset]
    g1, g2 = to_gray(image1), to_gray(image2)
    if g1.shape != g2.shape:
        raise ValueError(f"the two images differ in size: {g1.shape[::-1]} and {g2.shape[::-1]}")
    dis = cv2.DISOpticalFlow_create(code)
    if prewarp is None:
        return dis.calc(g1, g2, None)
    Hm = np.asarray(prewarp, dtype=np.float64)
    H, W = g1.shape
    warped = cv2.warpPerspective(g2, Hm, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    res = dis.calc(g1, warped, None)
    rows, cols = np.mgrid[0:H, 0:W].astype(np.float32)
    x = cols + res[..., 0]
    y = rows + res[..., 1]
    den = Hm[2, 0] * x + Hm[2, 1] * y + Hm[2, 2]
    u = (Hm[0, 0] * x + Hm[0, 1] * y + Hm[0, 2]) / den
    v = (Hm[1, 0] * x + Hm[1, 1] * y + Hm[1, 2]) / den
    return np.stack([u - cols, v - rows], axis=-1).astype(np.float32)


def sample_flow(flow, pixels) -> np.ndarray:
    """Bilinear samples (N,2) of an (H,W,2) flow at pixels (N,2); NaN outside the image."""
    import cv2

    p = np.asarray(pixels, dtype=np.float32).reshape(-1, 2)
    H, W = flow.shape[:2]
    # cv2.remap takes maps of at most 32767 columns: lay the samples out in rows of ROW.
    n = p.shape[0]
    rows = max(1, -(-n // _REMAP_ROW))
    pad = np.full((rows * _REMAP_ROW, 2), -1.0, np.float32)
    pad[:n] = p
    mapx = pad[:, 0].reshape(rows, _REMAP_ROW)
    mapy = pad[:, 1].reshape(rows, _REMAP_ROW)
    out = cv2.remap(np.ascontiguousarray(flow, dtype=np.float32), mapx, mapy, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=(np.nan, np.nan))
    out = out.reshape(-1, 2)[:n]
    out = out.reshape(-1, 2).astype(np.float64)
    inside = (p[:, 0] >= 0) & (p[:, 1] >= 0) & (p[:, 0] <= W - 1) & (p[:, 1] <= H - 1)
    out[~inside] = np.nan
    return out


def flow_consistency(flow_fw, flow_bw, max_px: float = 1.0) -> np.ndarray:
    """(H,W) bool: pixels whose forward flow, followed by the backward flow at its target, returns within
    max_px pixels of where it started (and whose target lies inside the image)."""
    H, W = flow_fw.shape[:2]
    rows, cols = np.mgrid[0:H, 0:W]
    tgt = np.stack([cols + flow_fw[..., 0], rows + flow_fw[..., 1]], axis=-1).reshape(-1, 2)
    back = sample_flow(flow_bw, tgt).reshape(H, W, 2)
    err = np.hypot(flow_fw[..., 0] + back[..., 0], flow_fw[..., 1] + back[..., 1])
    return np.isfinite(err) & (err <= max_px)


def colors_at(image, pixels) -> np.ndarray:
    """(N,3) uint8 RGB of the nearest pixels (grey images repeated)."""
    img = np.asarray(image)
    p = np.rint(np.asarray(pixels)).astype(np.int64)
    p[:, 0] = np.clip(p[:, 0], 0, img.shape[1] - 1)
    p[:, 1] = np.clip(p[:, 1], 0, img.shape[0] - 1)
    c = img[p[:, 1], p[:, 0]]
    if img.ndim == 2:
        c = np.repeat(c[:, None], 3, axis=1)
    return np.asarray(c, dtype=np.uint8)
