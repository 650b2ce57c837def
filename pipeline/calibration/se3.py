"""Rotations and rigid poses for the calibration solvers (host side, float64 NumPy).

Poses are 4x4 float64 matrices T_a_b (frame b -> frame a, metres). The optimisers perturb a rotation on
the left, R = exp([phi]x) R0, with phi a rotation vector (radians): a minimal parameterisation that stays
far from the singularity at |phi| = pi because R0 is a good start.
"""

from __future__ import annotations

import numpy as np

# Below this angle (rad) the series forms of the SO(3) functions are used (their closed forms lose
# precision as theta -> 0).
SMALL_ANGLE_RAD = 1e-6


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices [v]x."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation vector (3,) -> rotation matrix (3, 3)."""
    phi = np.asarray(phi, dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < SMALL_ANGLE_RAD:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(theta) / theta * K + (1.0 - np.cos(theta)) / theta**2 * K @ K


def left_jacobian_so3(phi: np.ndarray) -> np.ndarray:
    """J_l(phi) with d/dphi [exp(phi) R0 X] = -[exp(phi) R0 X]x J_l(phi) (exact, not only at phi = 0)."""
    phi = np.asarray(phi, dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < SMALL_ANGLE_RAD:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return (np.eye(3) + (1.0 - np.cos(theta)) / theta**2 * K
            + (theta - np.sin(theta)) / theta**3 * K @ K)


def exp_so3_batch(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices exp([phi]x) and left Jacobians J_l(phi) of (K, 3) rotation vectors: (K, 3, 3) each."""
    phi = np.asarray(phi, dtype=np.float64).reshape(-1, 3)
    theta = np.linalg.norm(phi, axis=1)
    K = skew(phi)
    K2 = K @ K
    small = theta < SMALL_ANGLE_RAD
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(t) / t)
    b = np.where(small, 0.5, (1.0 - np.cos(t)) / t**2)
    c = np.where(small, 1.0 / 6.0, (t - np.sin(t)) / t**3)
    eye = np.eye(3)[None]
    R = eye + a[:, None, None] * K + b[:, None, None] * K2
    J = eye + b[:, None, None] * K + c[:, None, None] * K2
    return R, J


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> rotation vector (3,) (radians), robust near 0 and pi."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) and translation (3,) -> 4x4 pose."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 pose."""
    R, t = T[:3, :3], T[:3, 3]
    return pose(R.T, -R.T @ t)


def transform(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to (N, 3) points."""
    return X @ T[:3, :3].T + T[:3, 3]


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_a^T R_b in degrees."""
    # atan2 of the sine (from the skew part) and cosine keeps precision near 0 and pi, unlike arccos.
    D = R_a.T @ R_b
    s = 0.5 * np.linalg.norm([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
    c = 0.5 * (np.trace(D) - 1.0)
    return float(np.degrees(np.arctan2(s, c)))


def mean_rotation(Rs) -> np.ndarray:
    """Chordal L2 mean of rotations (the rotation nearest to their arithmetic mean, by SVD)."""
    M = np.sum(np.asarray(Rs, dtype=np.float64), axis=0)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def mean_pose(Ts) -> np.ndarray:
    """Chordal mean rotation and median translation of several 4x4 estimates of one pose."""
    Ts = np.asarray(Ts, dtype=np.float64)
    return pose(mean_rotation(Ts[:, :3, :3]), np.median(Ts[:, :3, 3], axis=0))


def euler_xyz_deg(R: np.ndarray) -> np.ndarray:
    """Angles (about X, Y, Z, degrees) with R = Rz @ Ry @ Rx (the Fukushima paper's Table 1 convention)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_euler("xyz", degrees=True)


def rotation_from_euler_xyz_deg(angles_deg) -> np.ndarray:
    """R = Rz @ Ry @ Rx from angles about X, Y, Z in degrees."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", angles_deg, degrees=True).as_matrix()


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation R with R @ a = b for unit vectors a, b (3,)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Antiparallel: half a turn about any axis orthogonal to a.
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return exp_so3(np.pi * axis)
    return exp_so3(v / s * np.arctan2(s, c))
