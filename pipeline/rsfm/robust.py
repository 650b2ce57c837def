"""Robust two-view relative pose of a housed camera from water-ray correspondences.

Method (the choice and why):

1. Hypotheses from the central approximation. The linear 17-point solver is degenerate for flat and dome
   ports and useless with noise on an off-axis cylinder (REFERENCE.md section 2), so RANSAC draws minimal
   samples of 5 correspondences, treats the water-ray directions as bearings from one centre and solves
   the 5-point essential matrix (OpenCV's solver, on the sample rotated so that its rays look along +z:
   any field of view works). Samples are scored by the angular Sampson error of E with a loose threshold
   (``central_factor`` times the final one), which absorbs the few-pixel error of the central
   approximation while rejecting gross mismatches; the iteration count adapts to the inlier ratio (MSAC).
   ``solver="linear17"`` instead draws 17-samples for the linear generalized solver (gec.linear17) and
   scores them by the generalized error; it raises for axial and central cameras.
2. The best E is decomposed and the decomposition chosen by cheirality. The baseline length is seeded by
   the generalized epipolar constraint with R and the direction fixed (linear in the length: a weighted
   median of the per-correspondence lengths) where that determines it; otherwise the refinement starts
   in the central limit (a baseline FAR_BASELINE_FACTOR times the spread of the ray origins), since a
   too short wrong baseline would exaggerate the housing's offsets and bias the pose.
3. Generalized refinement: the angular ray-to-ray error (``refine.sampson_angular``) over the pose with the
   baseline length held and a robust loss, then inliers re-chosen over all correspondences with the final
   threshold (lowered to 5 robust standard deviations where the data are cleaner) and cheirality, and a
   plain least-squares refinement on them, repeated until the inlier set is stable. Then the length: a
   nearly-L1 refinement with it free removes a stray mismatch that the central model let through, and a
   least-squares refinement with it free, started from the constraint's own length, is kept where the
   covariance says the length is determined (``MAX_SCALE_LOG_STD``). The residual is zero exactly at the
   true pose, so noise-free data give the exact pose, metric scale included.
4. Checks, each with its reason: too few correspondences or inliers (InsufficientMatchesError); a
   rotation explains the matches (pure rotation or too small a baseline: DegenerateConfigurationError);
   most points behind a camera; an unbounded pose covariance; metric scale not observable at this noise
   (``metric_scale`` False, t of unit length, a ReconstructionWarning); low parallax (a warning).
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from . import gec
from .errors import DegenerateConfigurationError, InsufficientMatchesError, ReconstructionWarning
from .plucker import as_rays, classify_rays, finite_rows, rotation_to_z
from .refine import central_sampson, refine_pose, sampson_angular
from .triangulation import triangulate

# Defaults. Angles in radians: about 2 px for focal lengths of 1000 - 1300 px.
DEFAULT_THRESHOLD_RAD = 1.5e-3
CENTRAL_FACTOR = 4.0  # the central approximation's threshold, in units of the final one
MIN_MATCHES = 15
MIN_INLIERS = 12
MIN_INLIER_RATIO = 0.15
CONFIDENCE = 0.999
MAX_ITERATIONS = 2000
MIN_ITERATIONS = 30
REFINE_ROUNDS = 4
# Metric scale counts as observed when the standard deviation of log|t| is below this (about 10 %).
MAX_SCALE_LOG_STD = 0.1
# Pure rotation: the rotation-only model's median residual (the angle between d1 and R d2) below the
# threshold and below this many times the epipolar model's median residual (for isotropic noise the
# ratio is about 2.5 when the views differ by a rotation alone). A median parallax below LOW_PARALLAX_DEG
# gives a warning (depths will be uncertain).
PURE_ROTATION_RATIO = 4.0
# After refinement: a median parallax below this many thresholds is an error (depth uncertainty above
# about 1 / factor of the distance), whatever the rotation-only fit says.
MIN_PARALLAX_FACTOR = 2.0
LOW_PARALLAX_DEG = 1.0
MIN_FRONT_RATIO = 0.5  # of the inliers must lie in front of both cameras
MAX_ROT_STD_DEG = 5.0
# The seed length from the generalized constraint is used when its relative standard deviation is below
# this; otherwise the refinement starts in the central limit, at this many times the spread of the ray
# origins.
SEED_SCALE_MAX_REL_STD = 0.05
FAR_BASELINE_FACTOR = 1e3
# The nearly-L1 cleaning step: soft-L1 scale in thresholds, evaluations, largest share of rows removed.
L1_F_SCALE = 1e-4
L1_NFEV = 300
L1_MAX_REMOVED = 0.05
# Inlier re-selection: at most ADAPTIVE_K robust standard deviations of the current inliers' errors.
ADAPTIVE_K = 5.0
MIN_ADAPTIVE_RAD = 1e-9
# The 5-point sample, rotated to look along +z, must have every ray this far in front (cosine).
MIN_SAMPLE_COS = 0.2

SOLVERS = ("central5", "linear17")


@dataclasses.dataclass
class RelativePose:
    """A two-view relative pose: X1 = R @ X2 + t (metres when ``metric_scale``, else |t| = 1).

    inliers: (N,) bool over the input rows. metric_scale: whether the housing's offsets determine the
    baseline length at this noise (scale_log_std: standard deviation of log|t|). rms_rad: RMS angular
    ray-to-ray error of the inliers. rot_std_deg, dir_std_deg: first-order standard deviations of the
    rotation and of the translation direction. median_parallax_deg: median angle between the rays of an
    inlier pair after rotation. iterations: RANSAC samples drawn. warnings: what is weak about the result.
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    metric_scale: bool
    scale_log_std: float
    rms_rad: float
    rot_std_deg: float
    dir_std_deg: float
    median_parallax_deg: float
    iterations: int
    solver: str
    ray_geometry: str
    warnings: list[str] = dataclasses.field(default_factory=list)

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def T_1_2(self) -> np.ndarray:
        """4x4 mapping frame-2 coordinates into frame 1."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T


def _five_point(d1s, d2s):
    """Essential matrices (list of 3x3, d1^T E d2 = 0) from 5 bearing pairs, via OpenCV's 5-point solver."""
    import cv2

    Q1 = rotation_to_z(d1s.mean(axis=0))
    Q2 = rotation_to_z(d2s.mean(axis=0))
    b1 = d1s @ Q1.T
    b2 = d2s @ Q2.T
    if b1[:, 2].min() < MIN_SAMPLE_COS or b2[:, 2].min() < MIN_SAMPLE_COS:
        return []
    x1 = np.ascontiguousarray(b1[:, :2] / b1[:, 2:])
    x2 = np.ascontiguousarray(b2[:, :2] / b2[:, 2:])
    try:
        # OpenCV's convention: points2^T E points1 = 0, so view 2 goes first. With exactly five points it
        # returns every real solution, stacked.
        E, _ = cv2.findEssentialMat(x2, x1, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=1e3)
    except cv2.error:
        return []
    if E is None or E.shape[0] % 3:
        return []
    return [Q1.T @ E[3 * i:3 * i + 3] @ Q2 for i in range(E.shape[0] // 3)]


def _needed_iterations(inlier_ratio: float, sample: int, confidence: float) -> int:
    w = inlier_ratio ** sample
    if w <= 0.0:
        return MAX_ITERATIONS
    if w >= 1.0:
        return 1
    return int(math.ceil(math.log(1.0 - confidence) / math.log(1.0 - w)))


def ransac_central(d1, d2, threshold, rng, confidence=CONFIDENCE, max_iterations=MAX_ITERATIONS,
                   min_iterations=MIN_ITERATIONS):
    """MSAC over 5-point essential matrices of unit bearings d1 (frame 1), d2 (frame 2), (N,3) each.

    Returns (E (3,3) or None, inlier mask (N,), iterations). threshold: angular Sampson bound (radians).
    """
    n = d1.shape[0]
    best_score, best_E, best_mask = np.inf, None, np.zeros(n, dtype=bool)
    thr2 = threshold * threshold
    needed, k = max_iterations, 0
    while k < max_iterations and (k < min_iterations or k < needed):
        k += 1
        idx = rng.choice(n, 5, replace=False)
        for E in _five_point(d1[idx], d2[idx]):
            E = E / np.linalg.norm(E)
            e2 = central_sampson(d1, d2, E) ** 2
            score = float(np.sum(np.minimum(e2, thr2)))
            if score < best_score:
                best_score, best_E, best_mask = score, E, e2 < thr2
                needed = _needed_iterations(best_mask.mean(), 5, confidence)
    return best_E, best_mask, k


def ransac_linear17(o1, d1, o2, d2, threshold, rng, confidence=CONFIDENCE, max_iterations=MAX_ITERATIONS,
                    min_iterations=MIN_ITERATIONS):
    """MSAC over linear 17-point solutions, scored by the generalized angular error.

    Returns ((R, t) or None, inlier mask, iterations). Raises DegenerateConfigurationError for axial or
    central ray sets (checked once on all rays, then on the first sample).
    """
    n = d1.shape[0]
    geo = classify_rays(o1, d1)
    if geo.kind != "non-central":
        gec.linear17(o1, d1, o2, d2)  # raises with the null-space dimension and the reason
    best_score, best, best_mask = np.inf, None, np.zeros(n, dtype=bool)
    thr2 = threshold * threshold
    needed, k = max_iterations, 0
    while k < max_iterations and (k < min_iterations or k < needed):
        k += 1
        idx = rng.choice(n, gec.MIN_CORRESPONDENCES, replace=False)
        try:
            sol = gec.linear17(o1[idx], d1[idx], o2[idx], d2[idx])
        except DegenerateConfigurationError:
            continue
        if not np.all(np.isfinite(sol.t)) or np.linalg.norm(sol.t) == 0.0:
            continue
        e2 = sampson_angular(o1, d1, o2, d2, sol.R, sol.t) ** 2
        score = float(np.sum(np.minimum(e2, thr2)))
        if score < best_score:
            best_score, best, best_mask = score, (sol.R, sol.t), e2 < thr2
            needed = _needed_iterations(best_mask.mean(), gec.MIN_CORRESPONDENCES, confidence)
    return best, best_mask, k


def decompose_essential(E):
    """The four (R, t_unit) with E ~ [t]x R."""
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = U[:, 2]
    return [(U @ W @ Vt, t), (U @ W @ Vt, -t), (U @ W.T @ Vt, t), (U @ W.T @ Vt, -t)]


def _front(o1, d1, o2, d2, R, t):
    X, valid = triangulate(o1, d1, o2, d2, R, t)
    return valid


def rotation_only(d1, d2):
    """The rotation R minimising sum |d1 - R d2|^2 (Kabsch), for a pure-rotation test."""
    H = d1.T @ d2
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def _angle(a, b):
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))


def _weighted_median(x, w):
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


def _seed_scale(o1, d1, o2, d2, R, t_hat):
    """The baseline length s of t = s t_hat (R fixed) from the generalized epipolar constraint, and its
    relative standard error. Each correspondence gives s a_i + b_i = 0 with a_i = d1 . (t_hat x R d2),
    b_i = d1^T R m2 + m1^T R d2; the estimate is the median of -b_i / a_i weighted by a_i^2 (the least
    squares weights), robust to the few mismatches an inlier set still holds, and its spread the
    weighted median absolute deviation."""
    m1 = np.cross(o1, d1)
    m2 = np.cross(o2, d2)
    Rd2 = d2 @ R.T
    a = np.sum(d1 * np.cross(t_hat, Rd2), axis=1)
    b = np.sum(d1 * (m2 @ R.T), axis=1) + np.sum(m1 * Rd2, axis=1)
    use = np.abs(a) > 1e-12
    if use.sum() < 3:
        return float("nan"), math.inf
    si = -b[use] / a[use]
    # Weights capped at their upper quartile, so that no single correspondence (a mismatch with a large
    # a_i, say) carries the median and a zero spread.
    w = a[use] ** 2
    w = np.minimum(w, np.quantile(w, 0.75))
    s = _weighted_median(si, w)
    mad = _weighted_median(np.abs(si - s), w)
    n_eff = float(w.sum() ** 2 / np.sum(w * w))
    if n_eff < 10.0:
        return s, math.inf
    std = 1.4826 * mad / math.sqrt(n_eff)
    return s, (std / abs(s) if s != 0.0 else math.inf)


def _inliers(o1, d1, o2, d2, R, t, threshold, current=None):
    """Correspondences with an angular error below the threshold, in front of both cameras. With the
    current inlier set given, the threshold is lowered to ADAPTIVE_K noise standard deviations where the
    data are cleaner than it assumes (1.4826 x the median error; never below MIN_ADAPTIVE_RAD): on
    noise-free data a mismatch that happens to fall within the threshold is still rejected."""
    e = np.abs(sampson_angular(o1, d1, o2, d2, R, t))
    thr = threshold
    if current is not None and current.sum() >= 5:
        thr = min(threshold, max(ADAPTIVE_K * 1.4826 * float(np.median(e[current])), MIN_ADAPTIVE_RAD))
    return (e < thr) & _front(o1, d1, o2, d2, R, t)


def relative_pose(origins1, dirs1, origins2, dirs2, threshold: float = DEFAULT_THRESHOLD_RAD, *,
                  solver: str = "central5", central_factor: float = CENTRAL_FACTOR, rng=None,
                  min_matches: int = MIN_MATCHES, min_inliers: int = MIN_INLIERS,
                  max_scale_log_std: float = MAX_SCALE_LOG_STD, baseline: float | None = None,
                  max_iterations: int = MAX_ITERATIONS, warn: bool = True) -> RelativePose:
    """Relative pose of two views of a housed camera from water-ray correspondences.

    origins1, dirs1, origins2, dirs2: (N,3) float64 water rays, each view in its own camera frame (as
    ``Camera.unproject`` returns them); rows with NaN are ignored (never inliers). threshold: inlier bound
    on the angular ray-to-ray error (radians; about 2 px / focal length). solver: "central5" (default)
    or "linear17" (see the module docstring). rng: a NumPy Generator or seed (default: seeded, so results
    repeat). baseline: a known |t| (m) to impose instead of estimating the scale. warn: issue the result's
    warnings as ReconstructionWarning.

    Returns a RelativePose with X1 = R @ X2 + t. Raises InsufficientMatchesError or
    DegenerateConfigurationError (with the reason) instead of returning a pose the data do not support.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; known: {', '.join(SOLVERS)}")
    if not (threshold > 0.0 and math.isfinite(threshold)):
        raise ValueError(f"threshold must be a positive angle in radians, got {threshold!r}")
    rng = np.random.default_rng(0 if rng is None else rng)
    o1, d1 = as_rays(origins1, dirs1, "view 1 rays")
    o2, d2 = as_rays(origins2, dirs2, "view 2 rays")
    if o1.shape != o2.shape:
        raise ValueError(f"the two views must have the same number of rays, got {o1.shape[0]} and {o2.shape[0]}")
    N = o1.shape[0]
    finite = finite_rows(o1, d1, o2, d2)
    idx_all = np.flatnonzero(finite)
    n = idx_all.size
    if n < min_matches:
        raise InsufficientMatchesError(
            f"too few correspondences for a relative pose: {n} with valid rays in both views "
            f"(of {N} given), at least {min_matches} needed")
    o1, d1, o2, d2 = o1[finite], d1[finite], o2[finite], d2[finite]
    geo = classify_rays(np.vstack([o1]), d1)
    notes: list[str] = []

    # 1. Hypotheses.
    if solver == "central5":
        E, mask0, iters = ransac_central(d1, d2, central_factor * threshold, rng, max_iterations=max_iterations)
        if E is None:
            raise DegenerateConfigurationError(
                "no 5-point sample gave an essential matrix: the rays do not constrain a relative pose "
                "(are all matches on a line, or do the views see different things?)", reason="no-hypothesis")
    else:
        sol, mask0, iters = ransac_linear17(o1, d1, o2, d2, threshold, rng, max_iterations=max_iterations)
        if sol is None:
            raise DegenerateConfigurationError("no 17-point sample gave a pose", reason="no-hypothesis")
    k0 = int(mask0.sum())
    if k0 < max(min_inliers, 5) or k0 < MIN_INLIER_RATIO * n:
        raise InsufficientMatchesError(
            f"too few inliers: only {k0} of {n} correspondences agree on a relative pose (at least "
            f"{max(min_inliers, int(math.ceil(MIN_INLIER_RATIO * n)))} needed); the matches are mostly wrong "
            "or the views overlap too little")

    # Pure rotation: a rotation alone explains the inliers when its residuals are at the noise level,
    # measured by the epipolar residuals of the same inliers (an essential matrix fits rotation-only data
    # with any translation, so it cannot tell by itself).
    R_rot = rotation_only(d1[mask0], d2[mask0])
    rot_res = float(np.median(_angle(d1[mask0], d2[mask0] @ R_rot.T)))
    if solver == "central5":
        epi_res = float(np.median(np.abs(central_sampson(d1[mask0], d2[mask0], E))))
    else:
        epi_res = float(np.median(np.abs(sampson_angular(o1[mask0], d1[mask0], o2[mask0], d2[mask0], *sol))))
    if rot_res < threshold and rot_res < PURE_ROTATION_RATIO * max(epi_res, 1e-12):
        raise DegenerateConfigurationError(
            f"pure rotation: a rotation of {math.degrees(_rot_angle(R_rot)):.2f} deg alone explains the "
            f"{k0} inlier matches (median residual {math.degrees(rot_res):.4f} deg, against "
            f"{math.degrees(epi_res):.4f} deg for the epipolar model); the baseline is too small for the "
            "scene depth and no translation or structure can be recovered", reason="pure-rotation")

    # 2. Seed: decomposition by cheirality; the baseline length from the generalized constraint when the
    # data determine it, else a long baseline (the central limit, where the housing's offsets are
    # negligible against it: a short wrong baseline would exaggerate them and bias the pose).
    if solver == "central5":
        best = None
        for R, t_hat in decompose_essential(E):
            nfront = int(_front(o1[mask0], d1[mask0], o2[mask0], d2[mask0], R, t_hat).sum())
            if best is None or nfront > best[0]:
                best = (nfront, R, t_hat)
        _, R, t_hat = best
        s_seed, s_rel_std = _seed_scale(o1[mask0], d1[mask0], o2[mask0], d2[mask0], R, t_hat)
    else:
        R, t_lin = sol
        s_seed = float(np.linalg.norm(t_lin))
        t_hat = t_lin / s_seed
        s_rel_std = 0.0
    far = FAR_BASELINE_FACTOR * max(geo.scale_m, 1e-3)
    if baseline is not None:
        s = float(baseline)
    elif geo.kind == "central":
        s = 1.0
    elif math.isfinite(s_seed) and s_seed > 0.0 and s_rel_std < SEED_SCALE_MAX_REL_STD:
        s = s_seed
    else:
        s = far
    t = s * t_hat
    free_scale = baseline is None and geo.kind != "central"

    # 3. Generalized refinement with the length held, inliers re-chosen over all correspondences.
    mask = mask0.copy()
    res = refine_pose(o1[mask], d1[mask], o2[mask], d2[mask], R, t, loss="soft_l1", f_scale=threshold,
                      fix_scale=True, tight=False)
    R, t = res.R, res.t
    for _ in range(REFINE_ROUNDS):
        new = _inliers(o1, d1, o2, d2, R, t, threshold, mask)
        if new.sum() < max(min_inliers, 5):
            break
        changed = not np.array_equal(new, mask)
        mask = new
        res = refine_pose(o1[mask], d1[mask], o2[mask], d2[mask], R, t, fix_scale=True)
        R, t = res.R, res.t
        if not changed:
            break
    # Then the length itself, kept only where the data determine it: with noise the free optimum of a
    # nearly central housing runs off to a tiny or huge baseline, and its covariance says so.
    scale_std = math.inf
    metric = baseline is not None
    if free_scale:
        # A nearly-L1 refinement with the length free: on noise-free data it reaches the exact pose even
        # with a stray mismatch left in the inlier set, which the adaptive threshold then removes. Only
        # removals of a few rows are accepted (with noise this step changes nothing).
        # First with the length held (a nearly central housing, whose length the L1 step cannot move),
        # then with it free.
        for hold in (True, False):
            r_l1 = refine_pose(o1[mask], d1[mask], o2[mask], d2[mask], R, t, loss="soft_l1",
                               f_scale=L1_F_SCALE * threshold, fix_scale=hold, tight=False, max_nfev=L1_NFEV)
            if not (np.all(np.isfinite(r_l1.t)) and np.all(np.isfinite(r_l1.R))):
                continue
            cleaned = _inliers(o1, d1, o2, d2, r_l1.R, r_l1.t, threshold, mask) & mask
            removed = int(mask.sum() - cleaned.sum())
            if 0 < removed <= L1_MAX_REMOVED * mask.sum() and cleaned.sum() >= max(min_inliers, 5):
                mask = cleaned
                res = refine_pose(o1[mask], d1[mask], o2[mask], d2[mask], R, t, fix_scale=True)
                R, t = res.R, res.t
        # Start from the constraint's own length on the clean inliers when it is well determined (a
        # refinement started in the central limit may not find its way back along the flat scale valley).
        s2, s2_std = _seed_scale(o1[mask], d1[mask], o2[mask], d2[mask], R, t / np.linalg.norm(t))
        t_b = t / np.linalg.norm(t) * s2 if (math.isfinite(s2) and s2 > 0 and s2_std < SEED_SCALE_MAX_REL_STD) else t
        def free_ok(rb_):
            return (rb_.success and rb_.scale_log_std < max_scale_log_std and np.all(np.isfinite(rb_.t))
                    and rb_.rms_rad <= res.rms_rad * (1.0 + 1e-6) + 1e-15)

        res_b = refine_pose(o1[mask], d1[mask], o2[mask], d2[mask], R, t_b, fix_scale=False)
        scale_std = res_b.scale_log_std
        ok_b = free_ok(res_b)
        if ok_b:
            # Near the true length now: a nearly-L1 pass separates a stray mismatch the least-squares fit
            # partly absorbed, before the inliers are re-chosen.
            r_l1 = refine_pose(o1[mask], d1[mask], o2[mask], d2[mask], res_b.R, res_b.t, loss="soft_l1",
                               f_scale=L1_F_SCALE * threshold, fix_scale=False, tight=False, max_nfev=L1_NFEV)
            pick = r_l1 if np.all(np.isfinite(r_l1.t)) and np.all(np.isfinite(r_l1.R)) else res_b
            new = _inliers(o1, d1, o2, d2, pick.R, pick.t, threshold, mask)
            if new.sum() >= max(min_inliers, 5):
                if not np.array_equal(new, mask):
                    mask = new
                    res_b = refine_pose(o1[mask], d1[mask], o2[mask], d2[mask], res_b.R, res_b.t, fix_scale=False)
                    scale_std = res_b.scale_log_std
                if scale_std < max_scale_log_std:
                    res, metric = res_b, True
        R, t = res.R, res.t
    k = int(mask.sum())
    if k < max(min_inliers, 5) or k < MIN_INLIER_RATIO * n:
        raise InsufficientMatchesError(
            f"too few inliers after generalized refinement: {k} of {n} correspondences (at least "
            f"{max(min_inliers, int(math.ceil(MIN_INLIER_RATIO * n)))} needed)")

    # 4. Checks.
    front = _front(o1[mask], d1[mask], o2[mask], d2[mask], R, t)
    if front.mean() < MIN_FRONT_RATIO:
        raise DegenerateConfigurationError(
            f"only {front.mean() * 100:.0f} % of the inliers triangulate in front of both cameras: the pose "
            "is not physically consistent with the matches", reason="cheirality")
    if not (math.isfinite(res.rot_std_deg) and res.rot_std_deg < MAX_ROT_STD_DEG and math.isfinite(res.dir_std_deg)):
        raise DegenerateConfigurationError(
            f"the matches do not constrain the pose (rotation std {res.rot_std_deg:.3g} deg, translation "
            f"direction std {res.dir_std_deg:.3g} deg): are they all on a line or in a tiny image region?",
            reason="unconstrained")
    if not metric:
        why = ("the rays are central (a camera without housing): a monocular pair has no scale"
               if geo.kind == "central" else
               f"metric scale is not observable at this noise (std of log|t| {scale_std:.2g}; the "
               "housing's offsets are too small for the scene distance)")
        notes.append(f"{why}; t is returned with unit length")
        t = t / np.linalg.norm(t)
    par = _angle(d1[mask], d2[mask] @ R.T)
    med_par = float(np.median(par))
    if med_par < MIN_PARALLAX_FACTOR * threshold:
        raise DegenerateConfigurationError(
            f"pure rotation or too small a baseline: after the rotation of {math.degrees(_rot_angle(R)):.2f} deg the "
            f"rays of the {k} inliers differ by a median {math.degrees(med_par):.3f} deg, about the noise level "
            f"({math.degrees(threshold):.3f} deg); depths would be uncertain by more than "
            f"{100.0 * threshold / max(med_par, 1e-12):.0f} %", reason="pure-rotation")
    if math.degrees(med_par) < LOW_PARALLAX_DEG:
        notes.append(f"low parallax (median {math.degrees(med_par):.2f} deg): triangulated depths are uncertain")
    if warn:
        for note in notes:
            warnings.warn(note, ReconstructionWarning, stacklevel=2)

    inliers = np.zeros(N, dtype=bool)
    inliers[idx_all[mask]] = True
    return RelativePose(R=R, t=t, inliers=inliers, metric_scale=bool(metric),
                        scale_log_std=float(scale_std), rms_rad=res.rms_rad, rot_std_deg=res.rot_std_deg,
                        dir_std_deg=res.dir_std_deg, median_parallax_deg=math.degrees(med_par), iterations=iters,
                        solver=solver, ray_geometry=geo.kind, warnings=notes)


def _rot_angle(R) -> float:
    return math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0)))
