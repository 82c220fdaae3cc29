"""SE(3) helpers and rotation averaging.

Conventions (see docs/conventions.md): 4x4 homogeneous transforms ``T_to_from`` so that
``p_to = T_to_from @ p_from``; metres and radians; quaternions in (w, x, y, z) order.
"""
from __future__ import annotations

import warnings

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from .errors import AmbiguousAverageError


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build a 4x4 transform from R (3, 3) and t (3,) [m]."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, float).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (4, 4) or a stack (N, 4, 4)."""
    T = np.asarray(T, float)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    Ti[..., 3, 3] = 1.0
    return Ti


def compose(*Ts: np.ndarray) -> np.ndarray:
    """Product left to right: compose(T_a_b, T_b_c) = T_a_c."""
    out = np.eye(4)
    for T in Ts:
        out = out @ T
    return out


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply T (4, 4) to points p (N, 3) [m]; returns (N, 3)."""
    p = np.asarray(p, float).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]


def quat_wxyz_to_R(q_wxyz) -> np.ndarray:
    """Rotation matrix (3, 3) from a quaternion (w, x, y, z) (normalised here)."""
    w, x, y, z = np.asarray(q_wxyz, float)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def R_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) with w >= 0 from a rotation matrix (3, 3)."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def T_from_xyz_quat(xyz, q_wxyz) -> np.ndarray:
    """4x4 transform from a translation (3,) [m] and quaternion (w, x, y, z)."""
    return make_T(quat_wxyz_to_R(q_wxyz), xyz)


def T_to_xyz_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(xyz (3,) [m], q_wxyz (4,)) of a 4x4 transform."""
    return T[:3, 3].copy(), R_to_quat_wxyz(T[:3, :3])


def so3_exp(w) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector w (3,) [rad], or matrices (N, 3, 3) of (N, 3).
    The one SO(3) exponential of the package: one rotation by cv2.Rodrigues (~10x faster than
    scipy's Rotation for a single rotation, which matters at several calls per frame), several
    by scipy (vectorised)."""
    w = np.asarray(w, np.float64)
    if w.ndim == 1 or w.shape == (3, 1):
        return cv2.Rodrigues(w.reshape(3, 1))[0]
    return Rotation.from_rotvec(w).as_matrix()


def so3_log(R) -> np.ndarray:
    """Rotation vector (3,) [rad] of a rotation matrix (3, 3), or (N, 3) of (N, 3, 3): the
    inverse of :func:`so3_exp` (angle in [0, pi])."""
    R = np.asarray(R, np.float64)
    if R.ndim == 2:
        return cv2.Rodrigues(np.ascontiguousarray(R))[0].ravel()
    return Rotation.from_matrix(R).as_rotvec()


def scaled_rotation(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    """exp(s * log(R1 R0^T)) (3, 3): the rotation R0 -> R1 (left, e.g. camera frame) scaled by s,
    for constant-rate inter- and extrapolation (s in units of the R0 -> R1 interval)."""
    return so3_exp(s * so3_log(R1 @ R0.T))


def T_from_rvec(rvec, tvec) -> np.ndarray:
    """4x4 transform from an OpenCV Rodrigues vector (3,) [rad] and translation (3,) [m]."""
    return make_T(so3_exp(np.asarray(rvec, float).reshape(3)), np.ravel(tvec))


def T_to_rvec(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rvec (3,) [rad], tvec (3,) [m]) of a 4x4 transform, as OpenCV's solvePnP returns."""
    return so3_log(T[:3, :3]), T[:3, 3].copy()


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam (4, 4) of an OpenCV camera (x right, y down, z forward) at ``eye`` (3,) [m]
    looking at ``target`` (3,) [m], image "up" (-y) towards ``up`` (3,) (world); the one look_at
    of the package (T_cam_world is ``invert(look_at(...))``)."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along up: any x
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)


def rotation_angle(R: np.ndarray) -> float:
    """Angle [rad] of a rotation matrix (3, 3), in [0, pi]."""
    # atan2(sin, cos) stays accurate near 0 and pi, where arccos(cos) loses half the digits
    c = (np.trace(R) - 1.0) / 2.0
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.arctan2(s, c))


def relative_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle [rad] of the rotation between two rotation matrices (3, 3), in [0, pi]."""
    return rotation_angle(Ra.T @ Rb)


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error [m], rotation error [rad]) between two poses of the same frame pair."""
    dt = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    dr = rotation_angle(T_est[:3, :3].T @ T_true[:3, :3])
    return dt, dr


def average_quaternions(q_wxyz: np.ndarray, weights=None, *, ambiguity_ratio: float = 1e-3,
                        raise_on_ambiguous: bool = False) -> np.ndarray:
    """Weighted eigenvector quaternion average (Markley, Cheng, Crassidis, Oshman 2007).

    The average is the eigenvector of the largest eigenvalue of M = sum_i w_i q_i q_i^T,
    which is the chordal L2 mean of the rotations and is invariant to the sign of each q_i.

    q_wxyz: (N, 4) quaternions (w, x, y, z); weights: (N,) non-negative or None (equal).
    Returns (4,) unit quaternion (w, x, y, z) with w >= 0.
    When the two largest eigenvalues differ by less than ``ambiguity_ratio`` of the largest,
    the average is ill-defined: a RuntimeWarning is issued (or AmbiguousAverageError raised).
    """
    q = np.asarray(q_wxyz, float).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w = np.ones(len(q)) if weights is None else np.asarray(weights, float).reshape(-1)
    if len(w) != len(q) or np.any(w < 0) or not np.any(w > 0):
        raise ValueError("weights must be non-negative, one per quaternion, not all zero")
    M = (q * w[:, None]).T @ q
    evals, evecs = np.linalg.eigh(M)  # ascending
    gap = (evals[-1] - evals[-2]) / max(evals[-1], 1e-300)
    if gap < ambiguity_ratio:
        msg = (f"quaternion average is ambiguous: top eigenvalues {evals[-1]:.6g} and "
               f"{evals[-2]:.6g} nearly equal")
        if raise_on_ambiguous:
            raise AmbiguousAverageError(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    out = evecs[:, -1]
    return out if out[0] >= 0 else -out


def average_poses(Ts: np.ndarray, weights=None) -> np.ndarray:
    """Weighted average of poses (N, 4, 4): weighted mean position, eigenvector quaternion mean."""
    Ts = np.asarray(Ts, float)
    w = np.ones(len(Ts)) if weights is None else np.asarray(weights, float)
    t = (Ts[:, :3, 3] * w[:, None]).sum(0) / w.sum()
    q = np.array([R_to_quat_wxyz(T[:3, :3]) for T in Ts])
    return make_T(quat_wxyz_to_R(average_quaternions(q, w)), t)
