"""Float64 NumPy reference refraction through a camera housing (docs/REFERENCE.md section 2).

Surfaces are given in the housing frame H; T_housing_cam (4x4) maps camera points into H, so the camera
centre sits at T_housing_cam[:3, 3] in H.
    flat      inner plane z = distance, outer plane z = distance + thickness
    dome      inner sphere |X| = inner_radius, outer |X| = inner_radius + thickness, centred at H's origin
    cylinder  axis = H's x axis; inner radius inner_radius, outer inner_radius + thickness; with
              dims["half_length"] = L > 0 a closed tube: end-cap plugs (radius inner_radius) with inner
              faces x = +-L and outer faces x = +-(L + thickness), the wall running on past them
Rays start at the camera centre, hit the inner surface (forward; far root for dome and cylinder, since
the camera is inside), refract air -> housing, hit the outer surface, refract housing -> water.
"""

import numpy as np
from scipy.optimize import least_squares

SHAPES = ("flat", "dome", "cylinder")


def _rows(a):
    return np.asarray(a, dtype=np.float64).reshape(-1, 3)


def _unit(v):
    with np.errstate(all="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def refract(r, N, n1, n2):
    """Vector Snell's law r' = e*r - (e*c - sqrt(1 - e^2*(1 - c^2)))*N, e = n1/n2, c = N.r.

    r, N: (N,3) directions (normalised here); N is flipped where needed so that it points along the
    propagation (c >= 0). n1, n2: scalars or (N,) arrays. Returns (r_out (N,3) unit, valid (N,));
    total internal reflection (negative radicand) is invalid and gives NaN.
    """
    r = _unit(_rows(r))
    N = _unit(_rows(N))
    c = np.sum(N * r, axis=1)
    N = np.where((c < 0)[:, None], -N, N)
    c = np.abs(c)
    e = np.broadcast_to(np.asarray(n1, dtype=np.float64) / np.asarray(n2, dtype=np.float64), c.shape)
    rad = 1.0 - e * e * (1.0 - c * c)
    valid = np.isfinite(rad) & (rad >= 0)
    with np.errstate(invalid="ignore"):
        out = e[:, None] * r - (e * c - np.sqrt(rad))[:, None] * N
    out[~valid] = np.nan
    return out, valid


def snell_2d(theta_in, n1, n2):
    """Refraction angle from n1 sin(theta_in) = n2 sin(theta_out); NaN for total internal reflection."""
    s = np.asarray(n1, dtype=np.float64) / np.asarray(n2, dtype=np.float64) * np.sin(theta_in)
    with np.errstate(invalid="ignore"):
        return np.where(np.abs(s) <= 1.0, np.arcsin(np.clip(s, -1.0, 1.0)), np.nan)


def _surface_hit(shape, size, o, d, inner):
    """Forward intersection of rays o + s d (unit d, H frame) with one housing surface.

    size: the plane's z (flat) or the radius (dome, cylinder). Returns (point, outward normal, ok).
    """
    # The outer hit starts on the inner surface; for zero thickness s is 0 up to rounding.
    s_min_tol = 0.0 if inner else -1e-12 * (1.0 + abs(size))
    with np.errstate(all="ignore"):
        if shape == "flat":
            s = (size - o[:, 2]) / d[:, 2]
            ok = (d[:, 2] != 0) & np.isfinite(s)
            normal = np.broadcast_to(np.array([0.0, 0.0, 1.0]), o.shape)
        else:
            if shape == "dome":
                oo, dd = o, d
            else:  # cylinder about the x axis: the circle lives in the yz plane
                oo, dd = o[:, 1:], d[:, 1:]
            a = np.sum(dd * dd, axis=1)
            b = np.sum(oo * dd, axis=1)
            c = np.sum(oo * oo, axis=1) - size * size
            disc = b * b - a * c
            s = (-b + np.sqrt(disc)) / a  # far root
            ok = (a > 0) & (disc >= 0)
        ok = ok & ((s > 0) if inner else (s >= s_min_tol))
        s = np.where(ok, s, np.nan)
        X = o + s[:, None] * d
        if shape == "dome":
            normal = _unit(X)
        elif shape == "cylinder":
            normal = _unit(X * np.array([0.0, 1.0, 1.0]))
    return X, normal, ok


def _surfaces(shape, dims):
    if shape == "flat":
        inner = float(dims["distance"])
    elif shape in ("dome", "cylinder"):
        inner = float(dims["inner_radius"])
    else:
        raise ValueError(f"unknown housing shape {shape!r}")
    return inner, inner + float(dims["thickness"])


def trace(shape, dims, T_housing_cam, n_air, n_housing, n_water, dirs_cam):
    """Trace air rays from the camera centre (unit directions dirs_cam (N,3), camera frame) into water.

    Returns (origins (N,3) on the outer surface, unit directions (N,3), valid (N,)), camera frame;
    invalid rows (no forward hit, total internal reflection) are NaN.
    """
    T = np.asarray(T_housing_cam, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    d_cam = _unit(_rows(dirs_cam))
    s_in, s_out = _surfaces(shape, dims)

    d = d_cam @ R.T
    o = np.broadcast_to(t, d.shape)
    X1, N1, ok1 = _surface_hit(shape, s_in, o, d, inner=True)
    half = float(dims.get("half_length") or 0.0) if shape == "cylinder" else 0.0
    on_cap = np.zeros(len(d), dtype=bool)
    if half > 0:
        # A ray whose wall hit lies beyond a cap's inner face meets that face first.
        with np.errstate(all="ignore"):
            side = np.sign(d[:, 0]) * half
            s_cap = (side - o[:, 0]) / d[:, 0]
            cap_point = o + s_cap[:, None] * d
        on_cap = (d[:, 0] != 0) & (s_cap > 0) & (~ok1 | (np.abs(X1[:, 0]) > half))
        X1 = np.where(on_cap[:, None], cap_point, X1)
        N1 = np.where(on_cap[:, None], np.array([1.0, 0.0, 0.0]), N1)
        ok1 = ok1 | on_cap
    d1, ok2 = refract(d, N1, n_air, n_housing)
    X2, N2, ok3 = _surface_hit(shape, s_out, X1, d1, inner=False)
    if half > 0:
        # Out of a cap through its outer face, unless the ray reaches the wall (same acrylic) first.
        with np.errstate(all="ignore"):
            face = np.sign(d1[:, 0]) * (half + float(dims["thickness"]))
            s_face = (face - X1[:, 0]) / d1[:, 0]
            face_point = X1 + s_face[:, None] * d1
            through_face = on_cap & (s_face >= 0) & (np.hypot(face_point[:, 1], face_point[:, 2]) <= s_in)
        X2 = np.where(through_face[:, None], face_point, X2)
        N2 = np.where(through_face[:, None], np.array([1.0, 0.0, 0.0]), N2)
        ok3 = ok3 | through_face
    d2, ok4 = refract(d1, N2, n_housing, n_water)
    valid = ok1 & ok2 & ok3 & ok4 & np.all(np.isfinite(d_cam), axis=1)

    origins = (X2 - t) @ R
    dirs = d2 @ R
    origins[~valid] = np.nan
    dirs[~valid] = np.nan
    return origins, dirs, valid


def _tangent_basis(d):
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(d, e1)


def project_through(shape, dims, T_housing_cam, n_air, n_housing, n_water, X_cam, tol=1e-12):
    """Air direction (camera frame, unit) from the camera centre whose water ray passes through X_cam.

    Solved per point with scipy's Levenberg-Marquardt on two tangent-plane coordinates around X/|X|;
    the residual is w - unit(X - o) for the traced water ray (o, w), which is zero only when X lies
    ahead on the ray. Valid when the final trace is valid and |residual| < tol.
    Returns (dir_air (N,3), valid (N,)); invalid rows are NaN.
    """
    X = _rows(X_cam)
    out = np.full(X.shape, np.nan)
    valid = np.zeros(X.shape[0], dtype=bool)
    for i, x in enumerate(X):
        nx = np.linalg.norm(x)
        if not np.all(np.isfinite(x)) or nx == 0:
            continue
        d0 = x / nx
        e1, e2 = _tangent_basis(d0)

        def direction(ab, d0=d0, e1=e1, e2=e2):
            v = d0 + ab[0] * e1 + ab[1] * e2
            return v / np.linalg.norm(v)

        def residual(ab, x=x):
            o, w, ok = trace(shape, dims, T_housing_cam, n_air, n_housing, n_water, direction(ab)[None])
            if not ok[0]:
                return np.full(3, 2.0)
            v = x - o[0]
            return w[0] - v / np.linalg.norm(v)

        try:
            sol = least_squares(residual, np.zeros(2), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                                max_nfev=2000)
        except (ValueError, np.linalg.LinAlgError):
            continue
        d = direction(sol.x)
        res = residual(sol.x)
        o, w, ok = trace(shape, dims, T_housing_cam, n_air, n_housing, n_water, d[None])
        if ok[0] and np.linalg.norm(res) < tol:
            out[i] = d
            valid[i] = True
    return out, valid
