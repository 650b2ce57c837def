"""Float64 NumPy reference lens models (docs/REFERENCE.md section 1).

Written from the equations only, vectorised over N points, to check the Warp kernels.

Parameter orders:
    pinhole  fx, fy, cx, cy, k1, k2, p1, p2, k3    (OpenCV radial-tangential)
    kb4      fx, fy, cx, cy, k1, k2, k3, k4
    ds       fx, fy, cx, cy, xi, alpha
    ts       fx, fy, cx, cy, xi, lambda, alpha

Validity regions (strict inequalities; a point exactly on the bound is invalid):
    pinhole  z > 0 and r = |(x/z, y/z)| below the first stationary point of r*(1 + k1 r^2 + k2 r^4 + k3 r^6)
             (tangential terms ignored for the bound).
    kb4      theta below the first stationary point of theta_d(theta), or below pi.
    ds, ts   z/|P| above the exact fold: the last sphere's unit point must satisfy m_z > -w1 with
             w1 = g if alpha <= 0.5 else 1/g (g = alpha/(1-alpha)): for g < 1 that is where the
             denominator vanishes, for g >= 1 where the unified map folds. The bound is carried back
             to the first sphere through the un-shift rule t = c*m_z + sqrt(c^2*m_z^2 - c^2 + 1),
             once for ds (c = xi), twice for ts (c = lambda, then c = xi). For ds this is the exact bound
             of REFERENCE.md, not the paper's conservative w2.
"""

import numpy as np

MODELS = ("pinhole", "kb4", "ds", "ts")
N_PARAMS = {"pinhole": 9, "kb4": 8, "ds": 6, "ts": 7}

# Relative step of the 5-point central difference: truncation O(h^4) and rounding O(eps/h) balance near
# eps^(1/5) ~ 7e-4; a somewhat smaller step keeps the stencil away from validity bounds.
_FD_STEP = 2e-4


def _params(model, params):
    if model not in N_PARAMS:
        raise ValueError(f"unknown lens model {model!r}")
    p = np.asarray(params, dtype=np.float64).reshape(-1)
    if p.size != N_PARAMS[model]:
        raise ValueError(f"{model} needs {N_PARAMS[model]} parameters, got {p.size}")
    return p


def _points(P):
    P = np.asarray(P, dtype=np.float64)
    return P.reshape(-1, 3)


def _pixels(uv):
    uv = np.asarray(uv, dtype=np.float64)
    return uv.reshape(-1, 2)


# ----------------------------------------------------------------------------------------------------
# Scalar helpers: stationary points, sphere bounds


def _first_positive_root(coeffs_low_to_high):
    """Smallest positive real root of a polynomial given by increasing powers, or inf."""
    c = np.asarray(coeffs_low_to_high, dtype=np.float64)
    nz = np.nonzero(c)[0]
    if nz.size == 0 or nz[-1] == 0:
        return np.inf
    roots = np.roots(c[: nz[-1] + 1][::-1])
    real = roots[np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))].real
    real = real[real > 0]
    return float(real.min()) if real.size else np.inf


def _pinhole_r_max(p):
    """Undistorted radius of the first stationary point of r*(1 + k1 r^2 + k2 r^4 + k3 r^6), or inf."""
    k1, k2, k3 = p[4], p[5], p[8]
    # d/dr [r + k1 r^3 + k2 r^5 + k3 r^7] = 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3, s = r^2
    s = _first_positive_root([1.0, 3 * k1, 5 * k2, 7 * k3])
    return np.sqrt(s)


def _kb4_theta_max(p):
    """First stationary point of theta_d(theta) on (0, pi), else pi."""
    k1, k2, k3, k4 = p[4:8]
    # d/dtheta [theta + k1 t^3 + k2 t^5 + k3 t^7 + k4 t^9] = 1 + 3k1 s + 5k2 s^2 + 7k3 s^3 + 9k4 s^4
    s = _first_positive_root([1.0, 3 * k1, 5 * k2, 7 * k3, 9 * k4])
    return float(min(np.sqrt(s), np.pi))


def _unshift_z(c, mz):
    """z of the unit point that a sphere shift by c along z carries onto the unit vector with z = mz."""
    t = c * mz + np.sqrt(c * c * mz * mz - c * c + 1.0)
    return t * mz - c


def _sphere_cos_bound(xi, lam, alpha):
    """cos of the largest valid off-axis angle of the ds (lam = 0) / ts sphere cascade."""
    if alpha <= 0.5:
        w1 = alpha / (1.0 - alpha)
    else:
        w1 = (1.0 - alpha) / alpha
    m = -w1
    m = _unshift_z(lam, m)
    m = _unshift_z(xi, m)
    return float(m)


def validity_angle(model, params):
    """Analytic largest valid off-axis angle (radians) of the validity region described above."""
    p = _params(model, params)
    if model == "pinhole":
        rm = _pinhole_r_max(p)
        return float(np.arctan(rm)) if np.isfinite(rm) else np.pi / 2
    if model == "kb4":
        return _kb4_theta_max(p)
    if model == "ds":
        return float(np.arccos(np.clip(_sphere_cos_bound(p[4], 0.0, p[5]), -1.0, 1.0)))
    return float(np.arccos(np.clip(_sphere_cos_bound(p[4], p[5], p[6]), -1.0, 1.0)))


# ----------------------------------------------------------------------------------------------------
# Projection


def _pinhole_distort(xn, yn, p):
    k1, k2, p1, p2, k3 = p[4], p[5], p[6], p[7], p[8]
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    return xd, yd


def _kb4_poly(theta, p):
    k1, k2, k3, k4 = p[4:8]
    t2 = theta * theta
    return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def _kb4_dpoly(theta, p):
    k1, k2, k3, k4 = p[4:8]
    t2 = theta * theta
    return 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))


def _project_raw(model, p, P):
    """The projection formulas evaluated wherever they are defined, without validity masking."""
    fx, fy, cx, cy = p[:4]
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    with np.errstate(all="ignore"):
        if model == "pinhole":
            xd, yd = _pinhole_distort(x / z, y / z, p)
            mx, my = xd, yd
        elif model == "kb4":
            r = np.hypot(x, y)
            theta = np.arctan2(r, z)
            # theta_d / r -> 1/z on the axis
            f = np.where(r > 0, _kb4_poly(theta, p) / r, 1.0 / z)
            mx, my = f * x, f * y
        elif model == "ds":
            xi, alpha = p[4], p[5]
            d1 = np.sqrt(x * x + y * y + z * z)
            k = xi * d1 + z
            d2 = np.sqrt(x * x + y * y + k * k)
            n = alpha * d2 + (1.0 - alpha) * k
            mx, my = x / n, y / n
        else:  # ts
            xi, lam, alpha = p[4], p[5], p[6]
            g = alpha / (1.0 - alpha)
            d0 = np.sqrt(x * x + y * y + z * z)
            k0 = xi * d0 + z
            d1 = np.sqrt(x * x + y * y + k0 * k0)
            k1 = k0 + lam * d1
            d2 = np.sqrt(x * x + y * y + k1 * k1)
            phi = k1 + g * d2
            mx, my = x / phi, y / phi
        return np.stack([fx * mx + cx, fy * my + cy], axis=1)


def _valid_points(model, p, P):
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    with np.errstate(all="ignore"):
        norm = np.sqrt(x * x + y * y + z * z)
        ok = np.all(np.isfinite(P), axis=1) & (norm > 0)
        if model == "pinhole":
            r = np.hypot(x / z, y / z)
            return ok & (z > 0) & (r < _pinhole_r_max(p))
        if model == "kb4":
            theta = np.arctan2(np.hypot(x, y), z)
            return ok & (theta < _kb4_theta_max(p))
        if model == "ds":
            bound = _sphere_cos_bound(p[4], 0.0, p[5])
        else:
            bound = _sphere_cos_bound(p[4], p[5], p[6])
        return ok & (z / norm > bound)


def project(model, params, P):
    """Project camera-frame points P (N,3) to pixels. Returns (uv (N,2), valid (N,)); invalid rows are NaN."""
    p = _params(model, params)
    P = _points(P)
    uv = _project_raw(model, p, P)
    valid = _valid_points(model, p, P) & np.all(np.isfinite(uv), axis=1)
    uv[~valid] = np.nan
    return uv, valid


# ----------------------------------------------------------------------------------------------------
# Unprojection


def _solve_increasing(f, df, y, lo, hi, iters=100):
    """Solve f(x) = y for x in [lo, hi] where f is increasing: Newton, falling back to bisection."""
    lo = np.array(lo, dtype=np.float64, copy=True)
    hi = np.array(hi, dtype=np.float64, copy=True)
    x = np.clip(y, lo, hi)
    with np.errstate(all="ignore"):
        for _ in range(iters):
            fx_ = f(x) - y
            lo = np.where(fx_ < 0, x, lo)
            hi = np.where(fx_ > 0, x, hi)
            xn = x - fx_ / df(x)
            bad = ~np.isfinite(xn) | (xn <= lo) | (xn >= hi)
            xn = np.where(bad, 0.5 * (lo + hi), xn)
            xn = np.where(fx_ == 0, x, xn)
            x = xn
    return x


def _unproject_pinhole(p, mx, my):
    r_max = _pinhole_r_max(p)
    k1, k2, k3 = p[4], p[5], p[8]
    rd = np.hypot(mx, my)

    def f(r):
        s = r * r
        return r * (1.0 + s * (k1 + s * (k2 + s * k3)))

    def df(r):
        s = r * r
        return 1.0 + s * (3 * k1 + s * (5 * k2 + s * 7 * k3))

    # radial-only inverse as the starting point of the full 2-D Newton
    if np.isfinite(r_max):
        hi = np.full_like(rd, r_max)
    else:
        hi = np.maximum(rd, 1.0)
        for _ in range(64):
            short = f(hi) < rd
            if not np.any(short):
                break
            hi = np.where(short, 2.0 * hi, hi)
    with np.errstate(all="ignore"):
        r0 = _solve_increasing(f, df, rd, np.zeros_like(rd), hi)
        scale = np.where(rd > 0, r0 / rd, 1.0)
    xn, yn = mx * scale, my * scale

    p1, p2 = p[6], p[7]
    with np.errstate(all="ignore"):
        for _ in range(50):
            xd, yd = _pinhole_distort(xn, yn, p)
            ex, ey = xd - mx, yd - my
            r2 = xn * xn + yn * yn
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2 * k2 + r2 * 3 * k3)  # d radial / d r2
            a = radial + 2 * xn * xn * dradial + 2 * p1 * yn + 6 * p2 * xn
            b = 2 * xn * yn * dradial + 2 * p1 * xn + 2 * p2 * yn
            c = 2 * xn * yn * dradial + 2 * p1 * xn + 2 * p2 * yn
            d = radial + 2 * yn * yn * dradial + 6 * p1 * yn + 2 * p2 * xn
            det = a * d - b * c
            xn = xn - (d * ex - b * ey) / det
            yn = yn - (-c * ex + a * ey) / det
        xd, yd = _pinhole_distort(xn, yn, p)
        res = np.hypot(xd - mx, yd - my)
        conv = np.isfinite(res) & (res <= 1e-13 * (1.0 + rd))
        conv &= np.hypot(xn, yn) < r_max
    rays = np.stack([xn, yn, np.ones_like(xn)], axis=1)
    return rays, conv


def _unproject_kb4(p, mx, my):
    theta_max = _kb4_theta_max(p)
    rd = np.hypot(mx, my)
    valid = rd < _kb4_poly(theta_max, p)
    theta = _solve_increasing(
        lambda t: _kb4_poly(t, p),
        lambda t: _kb4_dpoly(t, p),
        np.where(valid, rd, 0.0),
        np.zeros_like(rd),
        np.full_like(rd, theta_max),
    )
    with np.errstate(all="ignore"):
        s = np.where(rd > 0, np.sin(theta) / rd, 1.0)
    rays = np.stack([s * mx, s * my, np.cos(theta)], axis=1)
    valid &= theta < theta_max
    return rays, valid


def _unproject_ds(p, mx, my):
    xi, alpha = p[4], p[5]
    r2 = mx * mx + my * my
    if alpha > 0.5:
        valid = r2 < 1.0 / (2.0 * alpha - 1.0)
    else:
        valid = np.ones_like(r2, dtype=bool)
    with np.errstate(all="ignore"):
        mz = (1.0 - alpha * alpha * r2) / (alpha * np.sqrt(1.0 - (2.0 * alpha - 1.0) * r2) + 1.0 - alpha)
        s = (mz * xi + np.sqrt(mz * mz + (1.0 - xi * xi) * r2)) / (mz * mz + r2)
    rays = np.stack([s * mx, s * my, s * mz - xi], axis=1)
    return rays, valid


def _unproject_ts(p, mx, my):
    xi, lam, alpha = p[4], p[5], p[6]
    g = alpha / (1.0 - alpha)
    r2 = mx * mx + my * my
    disc = 1.0 + (1.0 - g * g) * r2
    valid = disc > 0 if alpha > 0.5 else np.ones_like(r2, dtype=bool)
    with np.errstate(all="ignore"):
        # unified-model inverse onto sphere 3, then un-shift by lambda (sphere 2) and by xi (sphere 1)
        gamma = (g + np.sqrt(disc)) / (1.0 + r2)
        m3z = gamma - g
        eta = lam * m3z + np.sqrt(lam * lam * (m3z * m3z - 1.0) + 1.0)
        m2z = eta * m3z - lam
        mu = xi * m2z + np.sqrt(xi * xi * (m2z * m2z - 1.0) + 1.0)
        s = mu * eta * gamma
    rays = np.stack([s * mx, s * my, mu * m2z - xi], axis=1)
    return rays, valid


def unproject(model, params, uv):
    """Unproject pixels uv (N,2) to unit rays. Returns (rays (N,3), valid (N,)); invalid rows are NaN."""
    p = _params(model, params)
    uv = _pixels(uv)
    fx, fy, cx, cy = p[:4]
    finite = np.all(np.isfinite(uv), axis=1)
    mx = np.where(finite, (uv[:, 0] - cx) / fx, 0.0)
    my = np.where(finite, (uv[:, 1] - cy) / fy, 0.0)
    fn = {"pinhole": _unproject_pinhole, "kb4": _unproject_kb4, "ds": _unproject_ds, "ts": _unproject_ts}
    rays, valid = fn[model](p, mx, my)
    with np.errstate(all="ignore"):
        rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    valid = valid & finite & np.all(np.isfinite(rays), axis=1)
    rays[~valid] = np.nan
    return rays, valid


# ----------------------------------------------------------------------------------------------------
# Finite-difference Jacobians (independent check of analytic derivatives)


def _central5(fun, x0, h):
    """Five-point central difference of fun along a perturbation h (same shape as x0)."""
    return (fun(x0 - 2 * h) - 8 * fun(x0 - h) + 8 * fun(x0 + h) - fun(x0 + 2 * h)) / 12.0


def d_uv_d_point(model, params, P):
    """d(u, v)/d(x, y, z), (N,2,3), by 5-point central differences with a step relative to |P|.

    Rows whose point is not valid are NaN.
    """
    p = _params(model, params)
    P = _points(P)
    valid = _valid_points(model, p, P)
    h = _FD_STEP * np.linalg.norm(P, axis=1)
    J = np.empty((P.shape[0], 2, 3))
    for i in range(3):
        step = np.zeros_like(P)
        step[:, i] = h
        J[:, :, i] = _central5(lambda Q: _project_raw(model, p, Q), P, step) / h[:, None]
    J[~valid] = np.nan
    return J


def d_uv_d_params(model, params, P):
    """d(u, v)/d(params), (N,2,len(params)), by 5-point central differences, step relative to max(|p|, 1).

    Rows whose point is not valid are NaN.
    """
    p = _params(model, params)
    P = _points(P)
    valid = _valid_points(model, p, P)
    J = np.empty((P.shape[0], 2, p.size))
    for j in range(p.size):
        h = _FD_STEP * max(abs(p[j]), 1.0)
        e = np.zeros_like(p)
        e[j] = h
        uv = [_project_raw(model, p + s * e, P) for s in (-2, -1, 1, 2)]
        J[:, :, j] = (uv[0] - 8 * uv[1] + 8 * uv[2] - uv[3]) / (12.0 * h)
    J[~valid] = np.nan
    return J


# ----------------------------------------------------------------------------------------------------
# Brute-force validity angle


def validity_angle_bruteforce(model, params, n=200000):
    """Off-axis angle (radians) where the radial map r(theta) = u - cx of the ray (sin t, 0, cos t) stops
    increasing, by a dense scan of n angles over [0, pi] ([0, pi/2) for pinhole, with the tangential
    coefficients zeroed as in the validity bound). Returns the end of the scan if r never stops increasing.
    """
    p = _params(model, params).copy()
    if model == "pinhole":
        p[6] = p[7] = 0.0
        t = np.linspace(0.0, np.pi / 2, n, endpoint=False)
        end = np.pi / 2
    else:
        t = np.linspace(0.0, np.pi, n)
        end = np.pi
    P = np.stack([np.sin(t), np.zeros_like(t), np.cos(t)], axis=1)
    r = _project_raw(model, p, P)[:, 0] - p[2]
    with np.errstate(invalid="ignore"):
        stop = ~(np.diff(r) > 0)
    idx = np.flatnonzero(stop)
    return float(t[idx[0]]) if idx.size else float(end)
