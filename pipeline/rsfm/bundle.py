"""Refractive bundle adjustment: camera poses and points refined on the angular errors of water rays.

Each observation is a water ray (origin o, unit direction d, in its camera frame) of a point X (world
frame); with the camera's pose X_cam = R_cw X + t_cw, the residual is the tangent-plane part of the unit
direction from o to the point, r = E u / |u| with u = R_cw X + t_cw - o and E = [e1; e2] a basis
orthogonal to d: the sine of the angular error, split in two. Because the ray origins lie on the housing,
metric scale is part of the model (observable in principle; weakly in practice, REFERENCE.md section 2).

Gauge: ``fixed`` cameras keep their pose (the first camera by default, which fixes the world frame); the
scale is free unless ``scale_prior`` (two cameras and their centre distance, with a standard deviation)
holds it.

Solver: Levenberg-Marquardt on the analytic sparse Jacobian, dr/du = (E - r u^T/|u|)/|u|, du/dX = R,
du/dt = I, du/dw = -[R X]x for a left rotation increment exp([w]x) R, with the normal equations reduced
to the cameras by the Schur complement of the 3x3 point blocks (the classic bundle-adjustment structure;
SciPy's sparse least squares converged far more slowly on it). The Huber loss enters as iteratively
reweighted least squares. ``bundle_adjust_scipy`` runs the same residuals through
``scipy.optimize.least_squares`` with the Jacobian's sparsity pattern, as a cross-check.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .plucker import as_rays, tangent_basis
from .refine import rodrigues

LOSSES = ("linear", "huber")
LM_LAMBDA0 = 1e-3
LM_UP, LM_DOWN = 10.0, 3.0
LM_LAMBDA_MAX = 1e12
# A residual of a point behind its ray's origin (no sign flip can hide it).
BEHIND_RESIDUAL = 1.0


@dataclasses.dataclass
class Observations:
    """N ray observations: camera (N,) int, point (N,) int, origins (N,3), dirs (N,3) in the camera frame."""

    camera: np.ndarray
    point: np.ndarray
    origins: np.ndarray
    dirs: np.ndarray

    def __post_init__(self):
        self.camera = np.asarray(self.camera, dtype=np.int64)
        self.point = np.asarray(self.point, dtype=np.int64)
        self.origins, self.dirs = as_rays(self.origins, self.dirs, "observations")
        n = self.origins.shape[0]
        if self.camera.shape != (n,) or self.point.shape != (n,):
            raise ValueError(f"camera and point indices must have shape ({n},), got {self.camera.shape}, {self.point.shape}")

    def subset(self, keep) -> "Observations":
        return Observations(self.camera[keep], self.point[keep], self.origins[keep], self.dirs[keep])

    def __len__(self) -> int:
        return self.origins.shape[0]


@dataclasses.dataclass
class BundleResult:
    """T_world_cam: list of 4x4 camera poses (camera -> world); points (M,3) world. rms_*_rad: RMS of the
    residual components (radians) before and after; errors_rad (N,) final angular error of every
    observation; nfev: residual evaluations; success: converged within the iteration limit."""

    T_world_cam: list
    points: np.ndarray
    rms_before_rad: float
    rms_after_rad: float
    errors_rad: np.ndarray
    nfev: int
    success: bool


def _cam_from_world(T_world_cam):
    T = np.asarray(T_world_cam, dtype=np.float64)
    R = T[:3, :3].T
    return R, -R @ T[:3, 3]


def _world_from_cam(R, t):
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ t
    return T


def observation_errors(obs: Observations, T_world_cam, points) -> np.ndarray:
    """(N,) angle (radians, 0 to pi) between each observed ray and the direction from its origin to its
    point."""
    Rs, ts = zip(*(_cam_from_world(T) for T in T_world_cam))
    Rs, ts = np.stack(Rs), np.stack(ts)
    X = np.asarray(points)[obs.point]
    u = np.einsum("nij,nj->ni", Rs[obs.camera], X) + ts[obs.camera] - obs.origins
    c = np.linalg.norm(np.cross(obs.dirs, u), axis=1)
    s = np.sum(obs.dirs * u, axis=1)
    return np.arctan2(c, s)


def _residuals(obs, E, Rs, ts, X):
    """(N,2) residuals, and the pieces of their Jacobian: u, |u|, R X."""
    RX = np.einsum("nij,nj->ni", Rs[obs.camera], X[obs.point])
    u = RX + ts[obs.camera] - obs.origins
    nu = np.maximum(np.linalg.norm(u, axis=1), 1e-300)
    r = np.einsum("nkj,nj->nk", E, u) / nu[:, None]
    behind = np.sum(obs.dirs * u, axis=1) <= 0.0
    r[behind] = BEHIND_RESIDUAL
    return r, u, nu, RX, behind


def _prior_value(prior, Rs, ts, f_scale):
    a, b, dist, sigma = prior
    ca = -Rs[a].T @ ts[a]
    cb = -Rs[b].T @ ts[b]
    return (np.linalg.norm(ca - cb) - dist) / sigma * f_scale


def _robust_weights(r, loss, f_scale):
    """IRLS weights (N,) of the per-observation residual norms, and the robust cost."""
    n = np.linalg.norm(r, axis=1)
    if loss == "linear":
        return np.ones_like(n), 0.5 * float(np.sum(n * n))
    w = np.where(n <= f_scale, 1.0, f_scale / np.maximum(n, 1e-300))
    rho = np.where(n <= f_scale, 0.5 * n * n, f_scale * n - 0.5 * f_scale * f_scale)
    return w, float(np.sum(rho))


def bundle_adjust(obs: Observations, T_world_cam, points, *, fixed=(0,), scale_prior=None, loss: str = "huber",
                  f_scale: float = 1.5e-3, max_iterations: int = 50, tol: float = 1e-10) -> BundleResult:
    """Refine camera poses and points on the angular errors of the observations (module docstring).

    T_world_cam: sequence of K 4x4 poses (camera -> world, metres). points: (M,3) world. fixed: indices of
    cameras held fixed. scale_prior: (a, b, distance_m, sigma_m): the distance between the centres of
    cameras a and b as an extra residual (distance - distance_m) / sigma_m, scaled to the angular units by
    f_scale. loss: "huber" (scale f_scale, radians) or "linear". Stops when the relative cost decrease
    and the step fall below ``tol`` or after ``max_iterations``.
    """
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; known: {', '.join(LOSSES)}")
    K = len(T_world_cam)
    X = np.asarray(points, dtype=np.float64).copy()
    M = X.shape[0]
    N = len(obs)
    if N == 0:
        raise ValueError("bundle adjustment needs observations")
    if obs.camera.min() < 0 or obs.camera.max() >= K or obs.point.min() < 0 or obs.point.max() >= M:
        raise ValueError("observation indices out of range")
    fixed = set(int(i) for i in fixed)
    free = [k for k in range(K) if k not in fixed]
    slot = np.full(K, -1, dtype=np.int64)
    slot[free] = np.arange(len(free))
    nf = len(free)
    Rs, ts = zip(*(_cam_from_world(T) for T in T_world_cam))
    Rs, ts = np.stack(Rs), np.stack(ts)
    e1, e2 = tangent_basis(obs.dirs)
    E = np.stack([e1, e2], axis=1)  # (N,2,3)
    cs = slot[obs.camera]
    has = cs >= 0
    # Pairs of observations of one point by two free cameras: the off-diagonal blocks of the Schur
    # complement (fixed per problem).
    order = np.argsort(obs.point, kind="stable")
    pts_sorted = obs.point[order]
    starts = np.flatnonzero(np.r_[True, pts_sorted[1:] != pts_sorted[:-1]])
    ends = np.r_[starts[1:], N]
    pi, pj = [], []
    for s, e in zip(starts, ends):
        idx = order[s:e]
        idx = idx[has[idx]]
        if idx.size:
            a, b = np.meshgrid(idx, idx, indexing="ij")
            pi.append(a.ravel())
            pj.append(b.ravel())
    pi = np.concatenate(pi) if pi else np.zeros(0, np.int64)
    pj = np.concatenate(pj) if pj else np.zeros(0, np.int64)

    def total_cost(Rs_, ts_, X_):
        r, *_ = _residuals(obs, E, Rs_, ts_, X_)
        _, c = _robust_weights(r, loss, f_scale)
        if scale_prior is not None:
            c += 0.5 * float(_prior_value(scale_prior, Rs_, ts_, f_scale)) ** 2
        return c, r

    cost, r = total_cost(Rs, ts, X)
    rms0 = float(np.sqrt(np.mean(r * r)))
    lam = LM_LAMBDA0
    nfev = 1
    success = False
    for _ in range(max_iterations):
        r, u, nu, RX, behind = _residuals(obs, E, Rs, ts, X)
        w, _ = _robust_weights(r, loss, f_scale)
        uh = u / nu[:, None]
        dr_du = (E - r[:, :, None] * uh[:, None, :]) / nu[:, None, None]
        dr_du[behind] = 0.0
        Rn = Rs[obs.camera]
        J_X = dr_du @ Rn  # (N,2,3)
        S_RX = np.zeros((N, 3, 3))
        S_RX[:, 0, 1], S_RX[:, 0, 2] = -RX[:, 2], RX[:, 1]
        S_RX[:, 1, 0], S_RX[:, 1, 2] = RX[:, 2], -RX[:, 0]
        S_RX[:, 2, 0], S_RX[:, 2, 1] = -RX[:, 1], RX[:, 0]
        J_c = np.concatenate([-(dr_du @ S_RX), dr_du], axis=2)  # (N,2,6): [w, t]
        wr = w[:, None] * r
        # Point blocks V (M,3,3), camera blocks U (nf*6)^2, coupling W_i = J_c^T w J_X per observation.
        V = np.zeros((M, 3, 3))
        np.add.at(V, obs.point, np.einsum("nki,nkj->nij", J_X, w[:, None, None] * J_X))
        gX = np.zeros((M, 3))
        np.add.at(gX, obs.point, np.einsum("nki,nk->ni", J_X, wr))
        U = np.zeros((nf, 6, 6))
        np.add.at(U, cs[has], np.einsum("nki,nkj->nij", J_c[has], w[has, None, None] * J_c[has]))
        gc = np.zeros((nf, 6))
        np.add.at(gc, cs[has], np.einsum("nki,nk->ni", J_c[has], wr[has]))
        Wc = np.einsum("nki,nkj->nij", J_c, w[:, None, None] * J_X)  # (N,6,3)
        Ufull = np.zeros((6 * nf, 6 * nf))
        for k in range(nf):
            Ufull[6 * k:6 * k + 6, 6 * k:6 * k + 6] = U[k]
        gfull = gc.reshape(-1)
        if scale_prior is not None:
            # The prior's gradient over the free cameras' parameters, by central differences.
            jp = np.zeros(6 * nf)
            p0 = _prior_value(scale_prior, Rs, ts, f_scale)
            for k in scale_prior[:2]:
                if slot[k] < 0:
                    continue
                for j in range(6):
                    h = 1e-7
                    vals = []
                    for sgn in (1.0, -1.0):
                        Rk, tk = Rs.copy(), ts.copy()
                        dv = np.zeros(6)
                        dv[j] = sgn * h
                        Rk[k] = rodrigues(dv[:3]) @ Rs[k]
                        tk[k] = ts[k] + dv[3:]
                        vals.append(_prior_value(scale_prior, Rk, tk, f_scale))
                    jp[6 * slot[k] + j] = (vals[0] - vals[1]) / (2 * h)
            Ufull += np.outer(jp, jp)
            gfull = gfull + jp * p0

        improved = False
        while lam < LM_LAMBDA_MAX:
            Vd = V + lam * (np.einsum("mii->mi", V)[:, :, None] * np.eye(3) + 1e-12 * np.eye(3))
            Vinv = np.linalg.inv(Vd)
            Ud = Ufull + lam * np.diag(np.diag(Ufull) + 1e-12)
            # Schur complement S = U - sum W V^-1 W^T over observation pairs of a point; b likewise.
            if nf:
                Y = Wc @ Vinv[obs.point]  # (N,6,3)
                S = Ud.copy()
                if pi.size:
                    blocks = np.einsum("nij,nkj->nik", Y[pi], Wc[pj])
                    S4 = np.zeros((nf, nf, 6, 6))
                    np.add.at(S4, (cs[pi], cs[pj]), blocks)
                    S -= S4.transpose(0, 2, 1, 3).reshape(6 * nf, 6 * nf)
                yg = np.einsum("nij,nj->ni", Y[has], gX[obs.point[has]])
                bvec = -gfull.copy()
                bc = np.zeros((nf, 6))
                np.add.at(bc, cs[has], yg)
                bvec += bc.reshape(-1)
                try:
                    dc = np.linalg.solve(S, bvec)
                except np.linalg.LinAlgError:
                    lam *= LM_UP
                    continue
                dcb = dc.reshape(nf, 6)
                wtdc = np.zeros((M, 3))
                np.add.at(wtdc, obs.point[has], np.einsum("nij,ni->nj", Wc[has], dcb[cs[has]]))
            else:
                dcb = np.zeros((0, 6))
                wtdc = np.zeros((M, 3))
            dX = -np.einsum("mij,mj->mi", Vinv, gX + wtdc)
            Rn_, tn_ = Rs.copy(), ts.copy()
            for k in free:
                d6 = dcb[slot[k]]
                Rn_[k] = rodrigues(d6[:3]) @ Rs[k]
                tn_[k] = ts[k] + d6[3:]
            Xn_ = X + dX
            new_cost, _ = total_cost(Rn_, tn_, Xn_)
            nfev += 1
            if new_cost < cost:
                step = float(np.sqrt(np.sum(dX * dX) + np.sum(dcb * dcb)))
                scale = float(np.sqrt(np.sum(X * X) + np.sum(ts * ts))) + 1e-12
                rel = (cost - new_cost) / max(cost, 1e-300)
                Rs, ts, X, cost = Rn_, tn_, Xn_, new_cost
                lam = max(lam / LM_DOWN, 1e-12)
                improved = True
                if rel < tol or step < tol * scale:
                    success = True
                break
            lam *= LM_UP
        if not improved:
            success = True  # no step reduces the cost: at a minimum to working precision
            break
        if success:
            break
    r, *_ = _residuals(obs, E, Rs, ts, X)
    T_out = [_world_from_cam(Rs[k], ts[k]) for k in range(K)]
    errs = observation_errors(obs, T_out, X)
    return BundleResult(T_out, X, rms0, float(np.sqrt(np.mean(r * r))), errs, nfev, success)


def bundle_adjust_scipy(obs: Observations, T_world_cam, points, *, fixed=(0,), loss: str = "huber",
                        f_scale: float = 1.5e-3, max_nfev: int = 200) -> BundleResult:
    """The same problem through ``scipy.optimize.least_squares`` (finite differences over the Jacobian's
    sparsity pattern, trust-region reflective): slower, an independent check of ``bundle_adjust``."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    K = len(T_world_cam)
    X0 = np.asarray(points, dtype=np.float64)
    M = X0.shape[0]
    fixed = set(int(i) for i in fixed)
    free = [k for k in range(K) if k not in fixed]
    slot = {k: i for i, k in enumerate(free)}
    R0, t0 = zip(*(_cam_from_world(T) for T in T_world_cam))
    R0, t0 = np.stack(R0), np.stack(t0)
    e1, e2 = tangent_basis(obs.dirs)
    E = np.stack([e1, e2], axis=1)
    n_pose = 6 * len(free)

    def unpack(x):
        Rs, ts = R0.copy(), t0.copy()
        for k in free:
            i = slot[k]
            Rs[k] = rodrigues(x[6 * i:6 * i + 3]) @ R0[k]
            ts[k] = t0[k] + x[6 * i + 3:6 * i + 6]
        return Rs, ts, x[n_pose:].reshape(M, 3)

    def fun(x):
        r, *_ = _residuals(obs, E, *unpack(x))
        return r.ravel()

    S = lil_matrix((2 * len(obs), n_pose + 3 * M), dtype=np.int8)
    for i, (c, p) in enumerate(zip(obs.camera, obs.point)):
        for r2 in (2 * i, 2 * i + 1):
            S[r2, n_pose + 3 * p:n_pose + 3 * p + 3] = 1
            if int(c) in slot:
                S[r2, 6 * slot[int(c)]:6 * slot[int(c)] + 6] = 1
    x0 = np.concatenate([np.zeros(n_pose), X0.ravel()])
    r0 = fun(x0)
    res = least_squares(fun, x0, jac_sparsity=S.tocsr(), method="trf", tr_solver="lsmr", loss=loss, f_scale=f_scale,
                        max_nfev=max_nfev, xtol=1e-12, ftol=1e-12, gtol=1e-12,
                        tr_options=dict(atol=1e-12, btol=1e-12))
    Rs, ts, X = unpack(res.x)
    T_out = [_world_from_cam(Rs[k], ts[k]) for k in range(K)]
    return BundleResult(T_out, X, float(np.sqrt(np.mean(r0 ** 2))), float(np.sqrt(np.mean(res.fun ** 2))),
                        observation_errors(obs, T_out, X), int(res.nfev), bool(res.success))
