"""What the calibrations optimise, kept apart from how: parameter packing and unpacking, residuals with
their Jacobians, and the one place that calls the solver (``solve``).

Two problems:

- ``AirProblem``: cameras in air (or lenses calibrated through their housing). Unknowns: each camera's
  free lens parameters, each non-reference camera's pose T_cam_rig and each board pose T_rig_board.
  Residual of corner m (pixels, 2 values): pi_c(T_cam_rig T_rig_board X_m) - u_m (UWA360CAM eq. 15,
  made robust by the solver's Huber loss). Jacobians are analytic: the lens's d_uv_d_point and
  d_uv_d_params from ``uwkernels.camera.lens_project_jacobians`` (float64, CPU), chained with the pose
  derivatives below. A single camera is the rig case with one camera whose T_cam_rig is fixed to I.
- ``RefractiveProblem``: one camera behind a housing. Unknowns: free lens parameters, free components of
  the camera-to-housing pose, and the board poses T_cam_board. Residual either the back-projection error
  of the Fukushima paper (its eq. 3: the corner's water ray, from ``Camera.unproject``, meets the board
  plane at X^; residual X^ - X in the board plane, metres) or the reprojection error through the housing
  (``Camera.project``, pixels). Jacobians are central differences (a few camera unknowns; each board
  pose's columns are formed for all views at once since every residual depends on one view only), kept
  in block form (camera columns, and each row's own six view columns) for ``solve_blocks``, which solves
  each Levenberg-Marquardt step on the reduced camera system (the views eliminated per 6x6 block).

Poses are perturbed on the left with a rotation vector: R = exp([phi]x) R0 (R0 the start), t free, so
d(R X + t)/dphi = -[R X]x J_l(phi) exactly (``se3.left_jacobian_so3``), d/dt = I.

Residuals that cannot be evaluated (a point beyond the lens's field of view, a ray missing the board,
total internal reflection) get the constant INVALID_RESIDUAL and a zero Jacobian row: the trust region
rejects a step that makes corners invalid, and a valid start never has any.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from ..errors import CalibrationError
from . import se3
from ..progress import message

# Residual value for corners that cannot be evaluated at the current parameters (pixels, or metres for
# back-projection residuals scaled by BACKPROJECTION_INVALID_M).
INVALID_RESIDUAL_PX = 100.0
BACKPROJECTION_INVALID_M = 0.1
# The lens models' domains (REFERENCE.md section 1): xi and lambda in (-1, 1), alpha in [0, 1), positive
# focal lengths. MARGIN keeps the optimised values strictly inside.
BOUND_MARGIN = 1e-6
MIN_FOCAL_PX = 1.0
# Problems with at most this many unknowns are solved with dense linear algebra (exact trust-region
# steps); larger ones with the sparse Jacobian and LSMR.
DENSE_MAX_UNKNOWNS = 400
DENSE_MAX_ENTRIES = 2.5e7
# LSMR tolerances for the large sparse problems: loose defaults stall the trust region far from the optimum.
LSMR_OPTIONS = {"atol": 1e-12, "btol": 1e-12, "maxiter": 2000}
# Stopping tolerances: relative change of cost, of the unknowns and gradient norm (least_squares ftol,
# xtol, gtol). Tight, so that noise-free data recover parameters to well below 1e-6 relative.
FTOL = 1e-10
XTOL = GTOL = 1e-12
MAX_EVALUATIONS = 2000
# Central-difference steps for RefractiveProblem: rotations (rad), translations (m), lens parameters
# (relative, with a floor for parameters near zero).
FD_STEP_ROT = 1e-6
FD_STEP_TRANS = 1e-7
FD_STEP_LENS_REL = 1e-7
FD_STEP_LENS_FLOOR = 1e-7
# How often (s) a running solve prints its state.
PROGRESS_INTERVAL_S = 2.0


def lens_bounds(model: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds (n,) of a model's parameters (PARAM_NAMES order)."""
    lo = np.full(n, -np.inf)
    hi = np.full(n, np.inf)
    lo[:2] = MIN_FOCAL_PX
    if model == "ds":
        lo[4], hi[4] = -1.0 + BOUND_MARGIN, 1.0 - BOUND_MARGIN
        lo[5], hi[5] = 0.0, 1.0 - BOUND_MARGIN
    elif model == "ts":
        lo[4], hi[4] = -1.0 + BOUND_MARGIN, 1.0 - BOUND_MARGIN
        lo[5], hi[5] = -1.0 + BOUND_MARGIN, 1.0 - BOUND_MARGIN
        lo[6], hi[6] = 0.0, 1.0 - BOUND_MARGIN
    return lo, hi


class LensParameterisation:
    """The unknowns that stand for a lens's free parameters.

    Parameters bounded on both sides (xi, lambda, alpha; ``lens_bounds``) are optimised through the
    logistic map p = lo + (hi - lo) * s(u), s(u) = 1 / (1 + exp(-u)), so the model stays in its domain
    without solver bounds; the others are optimised as they are. (With box bounds, the reflective trust
    region scales steps by the distance to the bounds, and Triple Sphere fits, whose xi, lambda and alpha
    are nearly redundant, then crawl: hundreds of evaluations where the unbounded solver needs a dozen.)
    """

    def __init__(self, model: str, n: int, free):
        lo, hi = lens_bounds(model, n)
        self.free = np.flatnonzero(np.asarray(free, dtype=bool))
        self.lo, self.hi = lo[self.free], hi[self.free]
        self.boxed = np.isfinite(self.lo) & np.isfinite(self.hi)

    @property
    def size(self) -> int:
        return int(self.free.size)

    def to_internal(self, p_free: np.ndarray) -> np.ndarray:
        u = np.asarray(p_free, dtype=np.float64).copy()
        b = self.boxed
        s = np.clip((u[b] - self.lo[b]) / (self.hi[b] - self.lo[b]), 1e-12, 1.0 - 1e-12)
        u[b] = np.log(s / (1.0 - s))
        return u

    def from_internal(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (free parameter values, d p / d u) for internal unknowns u."""
        p = np.asarray(u, dtype=np.float64).copy()
        dp = np.ones_like(p)
        b = self.boxed
        s = 1.0 / (1.0 + np.exp(-p[b]))
        span = self.hi[b] - self.lo[b]
        p[b] = self.lo[b] + span * s
        dp[b] = span * s * (1.0 - s)
        return p, dp


def _poses_from(block: np.ndarray, R0: np.ndarray):
    """(K, 6) [phi, t] blocks and (K, 3, 3) base rotations -> R (K, 3, 3), t (K, 3), J_l (K, 3, 3)."""
    if block.shape[0] == 0:
        return R0.copy(), np.zeros((0, 3)), R0.copy()
    E, J = se3.exp_so3_batch(block[:, :3])
    return E @ R0, block[:, 3:].copy(), J


def _pose_blocks(Ts) -> tuple[np.ndarray, np.ndarray]:
    Ts = np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4)
    x = np.zeros((Ts.shape[0], 6))
    x[:, 3:] = Ts[:, :3, 3]
    return x, Ts[:, :3, :3].copy()


@dataclasses.dataclass
class Lens:
    """One camera's lens in a problem: model, parameters (PARAM_NAMES order), image size, free mask."""

    model: str
    params: np.ndarray
    width: int
    height: int
    free: np.ndarray  # (n,) bool

    def kernel_camera(self, params=None):
        from uwkernels import lens as lens_mod
        from uwkernels.camera import KernelCamera

        p = self.params if params is None else params
        return KernelCamera(self.model, lens_mod.MODELS[self.model].pack(np.asarray(p, dtype=np.float64)),
                            self.width, self.height)


def project_with_jacobians(lens: Lens, params: np.ndarray, P: np.ndarray):
    """Lens-only projection of (N, 3) camera-frame points with float64 kernels on the CPU.

    Returns uv (N, 2), d_uv_d_point (N, 2, 3), d_uv_d_params (N, 2, n) (the model's parameters, in order),
    valid (N,) bool.
    """
    import warp as wp

    from uwkernels import camera as kc

    n = len(params)
    if P.shape[0] == 0:
        return np.zeros((0, 2)), np.zeros((0, 2, 3)), np.zeros((0, 2, n)), np.zeros(0, bool)
    uv, jp, jk, valid = kc.lens_project_jacobians(lens.kernel_camera(params),
                                                  wp.array(np.ascontiguousarray(P), dtype=wp.vec3d, device="cpu"))
    ok = valid.numpy().astype(bool) & np.all(np.isfinite(P), axis=1)
    return uv.numpy().astype(np.float64), jp.numpy().astype(np.float64), jk.numpy()[:, :, :n].astype(np.float64), ok


class AirProblem:
    """Joint reprojection problem over cameras in air (see the module docstring).

    lenses: list of Lens; T_cam_rig: list of 4x4 starts, one per camera; extrinsic_free: list of bool (the
    reference camera's pose is fixed); T_rig_board: (F, 4, 4) board pose starts, one per board placement
    ("frame"); observations: obs_cam (M,) int, obs_frame (M,) int, X (M, 3) board points (board frame, m),
    uv (M, 2) detected pixels.
    """

    def __init__(self, lenses, T_cam_rig, extrinsic_free, T_rig_board, obs_cam, obs_frame, X, uv):
        self.lenses = list(lenses)
        self.n_cams = len(self.lenses)
        self.obs_cam = np.asarray(obs_cam, dtype=np.int64)
        self.obs_frame = np.asarray(obs_frame, dtype=np.int64)
        self.X = np.asarray(X, dtype=np.float64)
        self.uv = np.asarray(uv, dtype=np.float64)
        self.M = self.X.shape[0]
        self.extrinsic_free = [bool(f) for f in extrinsic_free]
        self.ext_x0, self.ext_R0 = _pose_blocks(T_cam_rig)
        self.frm_x0, self.frm_R0 = _pose_blocks(T_rig_board)
        self.n_frames = self.frm_x0.shape[0]
        # Unknown layout: [lens 0 free, lens 1 free, ..., free extrinsics (6 each), frames (6 each)].
        offset = 0
        self.lens_cols = []
        self.lens_maps = [LensParameterisation(lens.model, len(lens.params), lens.free) for lens in self.lenses]
        for lmap in self.lens_maps:
            self.lens_cols.append(offset + np.arange(lmap.size))
            offset += lmap.size
        self.ext_cols = []
        for c in range(self.n_cams):
            if self.extrinsic_free[c]:
                self.ext_cols.append(offset + np.arange(6))
                offset += 6
            else:
                self.ext_cols.append(None)
        self.frame_offset = offset
        self.n = offset + 6 * self.n_frames
        self.cam_rows = [np.flatnonzero(self.obs_cam == c) for c in range(self.n_cams)]
        self._cache_x = None
        self._cache = None

    # --- packing --------------------------------------------------------------------------------------

    @property
    def x0(self) -> np.ndarray:
        x = np.zeros(self.n)
        for lens, lmap, cols in zip(self.lenses, self.lens_maps, self.lens_cols):
            x[cols] = lmap.to_internal(lens.params[lmap.free])
        for c in range(self.n_cams):
            if self.ext_cols[c] is not None:
                x[self.ext_cols[c]] = self.ext_x0[c]
        x[self.frame_offset:] = self.frm_x0.reshape(-1)
        return x

    def _lens_params(self, x):
        params, scales = [], []
        for lens, lmap, cols in zip(self.lenses, self.lens_maps, self.lens_cols):
            p = lens.params.copy()
            p[lmap.free], dp = lmap.from_internal(x[cols])
            params.append(p)
            scales.append(dp)
        return params, scales

    def unpack(self, x):
        """-> (list of lens parameter arrays, T_cam_rig (C, 4, 4), T_rig_board (F, 4, 4))."""
        params, _ = self._lens_params(x)
        ext = self.ext_x0.copy()
        for c in range(self.n_cams):
            if self.ext_cols[c] is not None:
                ext[c] = x[self.ext_cols[c]]
        R_c, t_c, _ = _poses_from(ext, self.ext_R0)
        R_f, t_f, _ = _poses_from(x[self.frame_offset:].reshape(-1, 6), self.frm_R0)
        T_cam_rig = np.stack([se3.pose(R, t) for R, t in zip(R_c, t_c)])
        T_rig_board = np.stack([se3.pose(R, t) for R, t in zip(R_f, t_f)]) if self.n_frames else np.zeros((0, 4, 4))
        return params, T_cam_rig, T_rig_board

    # --- residuals and Jacobian -----------------------------------------------------------------------

    def _evaluate(self, x):
        if self._cache_x is not None and np.array_equal(x, self._cache_x):
            return self._cache
        params, scales = self._lens_params(x)
        ext = self.ext_x0.copy()
        for c in range(self.n_cams):
            if self.ext_cols[c] is not None:
                ext[c] = x[self.ext_cols[c]]
        R_c, t_c, J_c = _poses_from(ext, self.ext_R0)
        R_f, t_f, J_f = _poses_from(x[self.frame_offset:].reshape(-1, 6), self.frm_R0)
        RfX = np.einsum("mij,mj->mi", R_f[self.obs_frame], self.X)
        P_rig = RfX + t_f[self.obs_frame]
        Rc = R_c[self.obs_cam]
        RcP = np.einsum("mij,mj->mi", Rc, P_rig)
        P_cam = RcP + t_c[self.obs_cam]

        res = np.full((self.M, 2), INVALID_RESIDUAL_PX)
        rows, cols, vals = [], [], []
        for c, lens in enumerate(self.lenses):
            m = self.cam_rows[c]
            if m.size == 0:
                continue
            uv, Jp, Jk, ok = project_with_jacobians(lens, params[c], P_cam[m])
            mo = m[ok]
            res[mo] = uv[ok] - self.uv[mo]
            Jp, Jk = Jp[ok], Jk[ok]
            r2 = np.stack([2 * mo, 2 * mo + 1], axis=1)  # (K, 2) residual rows
            blocks = []
            # Lens parameters.
            free = self.lens_maps[c].free
            if free.size:
                blocks.append((Jk[:, :, free] * scales[c], self.lens_cols[c]))
            # Camera pose T_cam_rig: d P_cam / d phi_c = -[R_c P_rig]x J_l(phi_c), d / d t_c = I.
            if self.ext_cols[c] is not None:
                A = -se3.skew(RcP[mo]) @ J_c[c]
                blocks.append((np.concatenate([Jp @ A, Jp], axis=2), self.ext_cols[c]))
            # Board pose T_rig_board: d P_cam / d phi_f = R_c (-[R_f X]x J_l(phi_f)), d / d t_f = R_c.
            f = self.obs_frame[mo]
            B = -se3.skew(RfX[mo]) @ J_f[f]
            JpR = Jp @ Rc[mo]
            Jf = np.concatenate([JpR @ B, JpR], axis=2)  # (K, 2, 6)
            fcols = self.frame_offset + 6 * f[:, None] + np.arange(6)[None, :]  # (K, 6)
            rows.append(np.repeat(r2[:, :, None], 6, axis=2).reshape(-1))
            cols.append(np.repeat(fcols[:, None, :], 2, axis=1).reshape(-1))
            vals.append(Jf.reshape(-1))
            for J, cc in blocks:
                k = J.shape[2]
                rows.append(np.repeat(r2[:, :, None], k, axis=2).reshape(-1))
                cols.append(np.broadcast_to(cc[None, None, :], (mo.size, 2, k)).reshape(-1))
                vals.append(J.reshape(-1))
        if rows:
            J = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                              shape=(2 * self.M, self.n))
        else:
            J = sp.csr_matrix((2 * self.M, self.n))
        self._cache_x = x.copy()
        self._cache = (res.reshape(-1), J)
        return self._cache

    def residuals(self, x) -> np.ndarray:
        return self._evaluate(x)[0]

    def jacobian(self, x):
        return self._evaluate(x)[1]

    def pixel_residuals(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(M, 2) reprojection residuals (pixels) and (M,) validity at x."""
        r = self.residuals(x).reshape(-1, 2)
        return r, ~np.all(r == INVALID_RESIDUAL_PX, axis=1)


# ------------------------------------------------------------------------------------------ refractive


HOUSING_DOF = ("rot_x", "rot_y", "rot_z", "trans_x", "trans_y", "trans_z")


def housing_perturbation(delta6: np.ndarray) -> np.ndarray:
    """E(delta) = [exp([omega]x), v] for delta = (omega, v), applied on the left in the housing frame."""
    return se3.pose(se3.exp_so3(delta6[:3]), delta6[3:])


class RefractiveProblem:
    """One housed camera and its board views (see the module docstring).

    camera: pipeline.rig.Camera with a housing (its lens parameters and T_housing_cam are the start);
    lens_free: (n,) bool; housing_free: indices into HOUSING_DOF of the pose components to estimate
    (left perturbation in the housing frame); T_cam_board: (V, 4, 4) board pose starts; obs_view (M,),
    X (M, 3), uv (M, 2); residual: "backprojection" (metres in the board plane) or "reprojection" (pixels).
    """

    def __init__(self, camera, lens_free, housing_free, T_cam_board, obs_view, X, uv, residual="backprojection"):
        if camera.housing is None:
            raise CalibrationError(f"camera {camera.name!r}: a refractive problem needs a housing")
        if residual not in ("backprojection", "reprojection"):
            raise ValueError(f"unknown residual {residual!r}")
        self.camera = camera
        self.residual_kind = residual
        self.lens_free = np.asarray(lens_free, dtype=bool)
        self.housing_free = np.asarray(sorted(housing_free), dtype=np.int64)
        self.T_housing_cam0 = camera.housing.T_housing_cam.copy()
        self.view_x0, self.view_R0 = _pose_blocks(T_cam_board)
        self.V = self.view_x0.shape[0]
        self.obs_view = np.asarray(obs_view, dtype=np.int64)
        self.X = np.asarray(X, dtype=np.float64)
        self.uv = np.asarray(uv, dtype=np.float64)
        self.M = self.X.shape[0]
        self.lens_map = LensParameterisation(camera.model, len(camera.params), self.lens_free)
        self.n_lens = self.lens_map.size
        self.n_housing = int(self.housing_free.size)
        self.view_offset = self.n_lens + self.n_housing
        self.n = self.view_offset + 6 * self.V
        self.invalid = BACKPROJECTION_INVALID_M if residual == "backprojection" else INVALID_RESIDUAL_PX
        self._cache_x = None
        self._cache = None
        self._rays_key = None
        self._ray_cache = None

    @property
    def x0(self) -> np.ndarray:
        x = np.zeros(self.n)
        x[:self.n_lens] = self.lens_map.to_internal(self.camera.params[self.lens_free])
        x[self.view_offset:] = self.view_x0.reshape(-1)
        return x

    def camera_at(self, x):
        """The pipeline Camera (lens parameters and housing pose) at x; None if the housing is invalid."""
        from ..rig import Camera, Housing

        params = self.camera.params.copy()
        params[self.lens_free] = self.lens_map.from_internal(x[:self.n_lens])[0]
        delta = np.zeros(6)
        delta[self.housing_free] = x[self.n_lens:self.view_offset]
        h = self.camera.housing
        try:
            housing = Housing(shape=h.shape, thickness=h.thickness, distance=h.distance, inner_radius=h.inner_radius,
                              n_air=h.n_air, n_housing=h.n_housing, n_water=h.n_water, half_length=h.half_length,
                              T_housing_cam=housing_perturbation(delta) @ self.T_housing_cam0)
            return Camera(model=self.camera.model, params=params, width=self.camera.width, height=self.camera.height,
                          housing=housing, name=self.camera.name, fov_deg=self.camera.fov_deg)
        except CalibrationError:
            return None

    def unpack(self, x):
        """-> (Camera at x, T_cam_board (V, 4, 4))."""
        R, t, _ = _poses_from(x[self.view_offset:].reshape(-1, 6), self.view_R0)
        return self.camera_at(x), np.stack([se3.pose(a, b) for a, b in zip(R, t)])

    def _rays(self, cam_x):
        key = cam_x.tobytes()
        if key != self._rays_key:
            cam = self.camera_at(cam_x)
            if cam is None:
                o = np.full((self.M, 3), np.nan)
                self._ray_cache = (o, o.copy(), np.zeros(self.M, bool))
            else:
                self._ray_cache = cam.unproject(self.uv)
            self._rays_key = key
        return self._ray_cache

    def _residual_at(self, cam_x, views):
        """Residuals (M, 2) for camera unknowns cam_x and view blocks (V, 6)."""
        R, t, _ = _poses_from(views, self.view_R0)
        Rv, tv = R[self.obs_view], t[self.obs_view]
        out = np.full((self.M, 2), self.invalid)
        if self.residual_kind == "backprojection":
            o, d, ok = self._rays(cam_x)
            # Fukushima eq. 3: the water ray o + s d meets the board plane z_board = 0 at X^.
            ob = np.einsum("mji,mj->mi", Rv, o - tv)
            db = np.einsum("mji,mj->mi", Rv, d)
            with np.errstate(divide="ignore", invalid="ignore"):
                s = -ob[:, 2] / db[:, 2]
            ok = ok & np.isfinite(s) & (s > 0)
            Xh = ob + s[:, None] * db
            out[ok] = Xh[ok, :2] - self.X[ok, :2]
            return out
        cam = self.camera_at(cam_x)
        if cam is None:
            return out
        P = np.einsum("mij,mj->mi", Rv, self.X) + tv
        uv, ok = cam.project(P)
        out[ok] = uv[ok] - self.uv[ok]
        return out

    def _steps(self, x):
        steps = np.empty(self.view_offset)
        u = x[:self.n_lens]
        steps[:self.n_lens] = np.where(self.lens_map.boxed, FD_STEP_LENS_FLOOR,
                                       np.maximum(FD_STEP_LENS_REL * np.abs(u), FD_STEP_LENS_FLOOR))
        for j, dof in enumerate(self.housing_free):
            steps[self.n_lens + j] = FD_STEP_ROT if dof < 3 else FD_STEP_TRANS
        return steps

    def _evaluate(self, x):
        """-> (residuals (2M,), Jg (2M, view_offset) camera columns, Jv (2M, 6) each row's own view columns)."""
        if self._cache_x is not None and np.array_equal(x, self._cache_x):
            return self._cache
        cam_x = x[:self.view_offset].copy()
        views = x[self.view_offset:].reshape(-1, 6).copy()
        r0 = self._residual_at(cam_x, views)
        valid = ~np.all(r0 == self.invalid, axis=1)

        def column(d):
            d[~valid] = 0.0
            d[~np.isfinite(d) | (np.abs(d) > 1e12)] = 0.0
            return d.reshape(-1)

        Jg = np.zeros((2 * self.M, self.view_offset))
        for j, h in enumerate(self._steps(x)):
            xp, xm = cam_x.copy(), cam_x.copy()
            xp[j] += h
            xm[j] -= h
            Jg[:, j] = column((self._residual_at(xp, views) - self._residual_at(xm, views)) / (2 * h))
        Jv = np.zeros((2 * self.M, 6))
        for k in range(6):
            h = FD_STEP_ROT if k < 3 else FD_STEP_TRANS
            vp, vm = views.copy(), views.copy()
            vp[:, k] += h
            vm[:, k] -= h
            Jv[:, k] = column((self._residual_at(cam_x, vp) - self._residual_at(cam_x, vm)) / (2 * h))
        self._cache_x = x.copy()
        self._cache = (r0.reshape(-1), Jg, Jv)
        return self._cache

    @property
    def row_view(self) -> np.ndarray:
        """(2M,) the view of each residual row."""
        return np.repeat(self.obs_view, 2)

    def residuals(self, x) -> np.ndarray:
        """The residuals alone (the Jacobian is formed by ``blocks`` or ``jacobian`` when asked for)."""
        if self._cache_x is not None and np.array_equal(x, self._cache_x):
            return self._cache[0]
        return self._residual_at(x[:self.view_offset].copy(), x[self.view_offset:].reshape(-1, 6)).reshape(-1)

    def blocks(self, x):
        """(residuals, Jg, Jv) at x: the Jacobian in its block form (see ``jacobian``)."""
        return self._evaluate(x)

    def jacobian(self, x):
        """The sparse (2M, n) Jacobian: dense camera columns, six columns per view."""
        _, Jg, Jv = self._evaluate(x)
        return _block_jacobian(Jg, Jv, self.row_view, self.view_offset, self.n)


def _block_jacobian(Jg, Jv, row_view, view_offset, n):
    m = Jg.shape[0]
    rows = np.concatenate([np.repeat(np.arange(m), Jg.shape[1]), np.repeat(np.arange(m), 6)])
    cols = np.concatenate([np.tile(np.arange(Jg.shape[1]), m),
                           (view_offset + 6 * row_view[:, None] + np.arange(6)[None, :]).reshape(-1)])
    return sp.csr_matrix((np.concatenate([Jg.reshape(-1), Jv.reshape(-1)]), (rows, cols)), shape=(m, n))


# ------------------------------------------------------------------------------------------------ solve


@contextlib.contextmanager
def single_threaded_blas():
    """Run the BLAS on one thread inside the block.

    The trust-region steps factor dense matrices of a few hundred columns, where OpenBLAS's threads cost
    more than they give: on a 2-core machine a 1188 x 72 SVD took 125 ms on two threads and 5 ms on one.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


@dataclasses.dataclass
class Solution:
    """The solver's outcome: unknowns x, residual vector, cost (robust, as minimised), status, evaluations;
    for block problems also the normal equations at the solution (``BlockNormalEquations``)."""

    x: np.ndarray
    residuals: np.ndarray
    cost: float
    status: int
    message: str
    nfev: int
    jacobian: object
    normal: object = None

    @property
    def converged(self) -> bool:
        return self.status > 0


def solve(problem, *, huber: float | None, label: str = "calibration", progress: bool = False,
          max_evaluations: int = MAX_EVALUATIONS, x0=None) -> Solution:
    """Minimise the problem's residuals (Huber loss of threshold ``huber`` in residual units, or plain least
    squares when None; no bounds: the lens domains are kept by ``LensParameterisation``). The only place
    uw360's calibrations call a solver.

    Problems with per-view blocks (``RefractiveProblem``: a few camera unknowns, six per view, each residual
    on one view) go to ``solve_blocks``, Levenberg-Marquardt on the reduced camera system; the others to
    scipy.optimize.least_squares (trust region reflective).

    Raises CalibrationError when the residuals or the solution are not finite.
    """
    x0 = problem.x0 if x0 is None else np.asarray(x0, dtype=np.float64)
    if hasattr(problem, "blocks"):
        return solve_blocks(problem, huber=huber, label=label, progress=progress, max_evaluations=max_evaluations,
                            x0=x0)
    n = problem.n
    m = 2 * problem.M
    dense = n <= DENSE_MAX_UNKNOWNS and n * m <= DENSE_MAX_ENTRIES
    state = {"last": time.perf_counter(), "evals": 0}

    def fun(x):
        r = problem.residuals(x)
        state["evals"] += 1
        if progress and time.perf_counter() - state["last"] > PROGRESS_INTERVAL_S:
            state["last"] = time.perf_counter()
            message(f"{label}: evaluation {state['evals']}, RMS residual {np.sqrt(np.mean(r ** 2) * 2):.4g}")
        return r

    def jac(x):
        J = problem.jacobian(x)
        return J.toarray() if dense else J

    r0 = problem.residuals(x0)
    if not np.all(np.isfinite(r0)):
        raise CalibrationError(f"{label}: the residuals at the start are not finite")
    kwargs = dict(jac=jac, method="trf", x_scale="jac", ftol=FTOL, xtol=XTOL, gtol=GTOL,
                  max_nfev=max_evaluations)
    if huber is not None:
        kwargs.update(loss="huber", f_scale=float(huber))
    if dense:
        kwargs["tr_solver"] = "exact"
    else:
        kwargs.update(tr_solver="lsmr", tr_options=dict(LSMR_OPTIONS))
    with single_threaded_blas():
        result = least_squares(fun, x0, **kwargs)
    if not np.all(np.isfinite(result.x)):
        raise CalibrationError(f"{label}: the optimisation diverged (non-finite parameters)")
    return Solution(result.x, result.fun, float(result.cost), int(result.status), str(result.message),
                    int(result.nfev), result.jac)


# ------------------------------------------------------------------------------- block Levenberg-Marquardt

# Levenberg-Marquardt damping (relative to the diagonal of J^T W J): start, and the largest before giving up.
LM_DAMPING_START = 1e-4
LM_DAMPING_MAX = 1e16
# Diagonal entries below this share of the largest are raised to it when damping (unknowns without data).
LM_DIAGONAL_FLOOR = 1e-12


def huber_weights(r: np.ndarray, huber: float | None) -> np.ndarray:
    """Per-residual IRLS weights of the Huber loss (1 inside the threshold, huber/|r| beyond)."""
    if huber is None:
        return np.ones_like(r)
    a = np.abs(r)
    return np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-300))


def robust_cost(r: np.ndarray, huber: float | None) -> float:
    """0.5 * sum of rho(r): r^2 inside the threshold, 2 huber |r| - huber^2 beyond (scipy's Huber cost)."""
    if huber is None:
        return 0.5 * float(r @ r)
    a = np.abs(r)
    return 0.5 * float(np.sum(np.where(a <= huber, r * r, 2.0 * huber * a - huber * huber)))


class BlockNormalEquations:
    """Gauss-Newton normal equations H = J^T W J, g = J^T W r of a problem whose unknowns are a few shared
    ones (columns Jg) and six per view (Jv, each row on its own view ``row_view``):
    H = [[A, B], [B^T, D]] with D block-diagonal (V, 6, 6) and B (V, ng, 6) per view."""

    def __init__(self, r, Jg, Jv, w, row_view, V):
        m, ng = Jg.shape
        self.ng, self.V = ng, V
        wJg, wJv = Jg * w[:, None], Jv * w[:, None]
        agg = sp.csr_matrix((np.ones(m), (row_view, np.arange(m))), shape=(V, m))
        self.A = Jg.T @ wJg
        self.ga = wJg.T @ r
        self.D = np.asarray(agg @ np.einsum("ri,rj->rij", wJv, Jv).reshape(m, 36)).reshape(V, 6, 6)
        self.B = np.asarray(agg @ np.einsum("ri,rj->rij", wJg, Jv).reshape(m, 6 * ng)).reshape(V, ng, 6)
        self.gv = np.asarray(agg @ (wJv * r[:, None]))

    def reduced(self, lam: float = 0.0):
        """The camera system after eliminating the views: (S, rhs, D^-1) with S = A - B D^-1 B^T and
        rhs = -ga + B D^-1 gv, each diagonal scaled by (1 + lam)."""
        dA = np.diag(self.A).copy()
        dD = np.diagonal(self.D, axis1=1, axis2=2).copy()
        top = max(float(dA.max(initial=0.0)), float(dD.max(initial=0.0)), 1e-300)
        A = self.A + lam * np.diag(np.maximum(dA, LM_DIAGONAL_FLOOR * top))
        D = self.D + lam * np.einsum("vi,ij->vij", np.maximum(dD, LM_DIAGONAL_FLOOR * top), np.eye(6))
        Dinv = np.linalg.inv(D)
        BDi = self.B @ Dinv
        S = A - np.einsum("vij,vkj->ik", BDi, self.B)
        rhs = -self.ga + np.einsum("vij,vj->i", BDi, self.gv)
        return S, rhs, Dinv

    def step(self, lam: float):
        """The damped Gauss-Newton step (d_shared (ng,), d_views (V, 6))."""
        S, rhs, Dinv = self.reduced(lam)
        if self.ng:
            try:
                dg = np.linalg.solve(S, rhs)
            except np.linalg.LinAlgError:
                dg = np.linalg.lstsq(S, rhs, rcond=None)[0]
        else:
            dg = np.zeros(0)
        dv = -np.einsum("vij,vj->vi", Dinv, self.gv + np.einsum("vji,j->vi", self.B, dg))
        return dg, dv

    def shared_information(self) -> np.ndarray:
        """J^T W J of the shared unknowns with the views eliminated (the inverse of their covariance / sigma^2)."""
        return self.reduced(0.0)[0]


def solve_blocks(problem, *, huber: float | None, label: str = "calibration", progress: bool = False,
                 max_evaluations: int = MAX_EVALUATIONS, x0=None) -> Solution:
    """Levenberg-Marquardt (Marquardt's diagonal scaling, Nielsen's damping update, Huber loss by iteratively
    reweighted least squares) for a problem with ``blocks(x)`` -> (r, Jg, Jv), ``row_view``, ``V`` and
    ``view_offset``: each step solves the small reduced camera system instead of the whole (ng + 6V) one.
    Stops when a step lowers the cost by less than FTOL relative, or moves the unknowns by less than XTOL
    relative, or at max_evaluations (status 0)."""
    x = problem.x0 if x0 is None else np.asarray(x0, dtype=np.float64).copy()
    row_view = problem.row_view
    V, ng = problem.V, problem.view_offset
    r, Jg, Jv = problem.blocks(x)
    if not np.all(np.isfinite(r)):
        raise CalibrationError(f"{label}: the residuals at the start are not finite")
    nfev = 1
    cost = robust_cost(r, huber)
    lam, nu = LM_DAMPING_START, 2.0
    status, msg = 0, "the maximum number of evaluations is exceeded"
    last = time.perf_counter()
    while nfev < max_evaluations:
        if cost == 0.0:
            status, msg = 1, "zero residuals"
            break
        w = huber_weights(r, huber)
        normal = BlockNormalEquations(r, Jg, Jv, w, row_view, V)
        accepted = False
        while nfev < max_evaluations:
            dg, dv = normal.step(lam)
            h = np.concatenate([dg, dv.reshape(-1)])
            small = np.linalg.norm(h) <= XTOL * (XTOL + np.linalg.norm(x))
            x_new = x + h
            r_new = problem.residuals(x_new)
            nfev += 1
            cost_new = robust_cost(r_new, huber) if np.all(np.isfinite(r_new)) else np.inf
            Jh = Jg @ dg + np.sum(Jv * dv[row_view], axis=1)
            predicted = -(normal.ga @ dg + np.sum(normal.gv * dv)) - 0.5 * float(np.sum(w * Jh * Jh))
            actual = cost - cost_new
            if actual > 0.0 and predicted > 0.0:
                rho = actual / predicted
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                accepted = True
                break
            lam *= nu
            nu *= 2.0
            if small or lam > LM_DAMPING_MAX:
                break
        if not accepted:
            if nfev < max_evaluations:
                status, msg = 3, "`xtol` termination condition is satisfied."
            break
        x = x_new
        previous = cost
        cost = cost_new
        r, Jg, Jv = problem.blocks(x)
        if progress and time.perf_counter() - last > PROGRESS_INTERVAL_S:
            last = time.perf_counter()
            message(f"{label}: evaluation {nfev}, RMS residual {np.sqrt(np.mean(r ** 2) * 2):.4g}")
        if previous - cost < FTOL * previous:
            status, msg = 2, "`ftol` termination condition is satisfied."
            break
        if small:
            status, msg = 3, "`xtol` termination condition is satisfied."
            break
    if not np.all(np.isfinite(x)):
        raise CalibrationError(f"{label}: the optimisation diverged (non-finite parameters)")
    return Solution(x, r, cost, status, msg, nfev, _block_jacobian(Jg, Jv, row_view, ng, problem.n),
                    BlockNormalEquations(r, Jg, Jv, huber_weights(r, huber), row_view, V))
