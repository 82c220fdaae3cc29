"""Perspective-n-point on undistorted normalised image coordinates (K = I, any lens model).

Shared by the marker labeller (tag cube), the arm labeller (hand-eye, object on the flange) and
rig calibration. Poses are ``T_cam_<model>`` (4, 4) [m]; points (N, 3) [m] in the model frame;
``norm`` (N, 2) the undistorted normalised coordinates (x/z, y/z) of their images.

Covariance parametrisation (``pose_covariance``, ``perturb``): ``[dtheta (3) rad, dt (3) m]``
with ``R = exp(dtheta) R_hat`` (left, camera frame) and ``t = t_hat + dt``.
"""
from __future__ import annotations

import cv2
import numpy as np

from . import geometry as geo

_LM_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-14)


def residuals(T: np.ndarray, obj: np.ndarray, norm: np.ndarray) -> np.ndarray:
    """Normalised reprojection residuals (2N,) of obj (N, 3) [m] under T (4, 4) vs norm (N, 2)."""
    p = geo.transform_points(T, obj)
    z = np.where(p[:, 2] > 1e-9, p[:, 2], 1e-9)
    return (p[:, :2] / z[:, None] - norm).ravel()


def rss(T: np.ndarray, obj: np.ndarray, norm: np.ndarray) -> float:
    """Residual sum of squares [normalised units^2] of :func:`_residuals`."""
    r = residuals(T, obj, norm)
    return float(r @ r)








def perturb(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    """T with the left rotation perturbation d[:3] [rad] (camera frame) and translation d[3:] [m]."""
    out = T.copy()
    out[:3, :3] = geo.so3_exp(d[:3]) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + d[3:]
    return out


def pose_covariance(T: np.ndarray, obj: np.ndarray, norm: np.ndarray, sigma2: float) -> np.ndarray:
    """Covariance (6, 6) of the pose T (4, 4) fitted to obj (N, 3) / norm (N, 2), corner noise
    variance sigma2 [normalised units^2]: sigma2 * (J^T J)^-1 with J the Jacobian of the
    residuals in the (dtheta, dt) parametrisation of the module doc (see :func:`_perturb`),
    analytic: for p = R X + t, d p / d dtheta = -[R X]_x, d p / d dt = I, and the residual
    (p_x / p_z, p_y / p_z) has d/dp = [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]]."""
    RX = np.asarray(obj, float) @ T[:3, :3].T
    p = RX + T[:3, 3]
    z = np.where(p[:, 2] > 1e-9, p[:, 2], 1e-9)
    n = len(p)
    D = np.zeros((n, 2, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0 / z
    D[:, 0, 2] = -p[:, 0] / z ** 2
    D[:, 1, 2] = -p[:, 1] / z ** 2
    skew = np.zeros((n, 3, 3))          # -[RX]_x
    skew[:, 0, 1], skew[:, 0, 2] = RX[:, 2], -RX[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = -RX[:, 2], RX[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = RX[:, 1], -RX[:, 0]
    J = np.concatenate([D @ skew, D], axis=2).reshape(2 * n, 6)
    try:
        return sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.eye(6) * 1e6


def refine_lm(T: np.ndarray, obj: np.ndarray, norm: np.ndarray) -> np.ndarray:
    """Levenberg-Marquardt refinement (cv2.solvePnPRefineLM, K = I) of T_cam_cube (4, 4)."""
    rvec = geo.so3_log(T[:3, :3]).reshape(3, 1)
    tvec = T[:3, 3].reshape(3, 1).copy()
    rvec, tvec = cv2.solvePnPRefineLM(obj.astype(np.float64), norm.astype(np.float64), np.eye(3),
                                      None, rvec, tvec, _LM_CRITERIA)
    return geo.T_from_rvec(rvec, tvec)


def joint_pnp(obj: np.ndarray, norm: np.ndarray, T_init: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """One PnP over all corners: obj (N, 3) [m] in the cube frame, norm (N, 2) undistorted
    normalised image coordinates. SQPnP (global) then LM; with ``T_init`` (4, 4) LM starts there
    instead. Returns (T_cam_cube (4, 4), residual sum of squares [normalised units^2])."""
    obj = np.ascontiguousarray(obj, np.float64).reshape(-1, 3)
    norm = np.ascontiguousarray(norm, np.float64).reshape(-1, 2)
    if T_init is None:
        ok, rvec, tvec = cv2.solvePnP(obj, norm, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            raise ValueError("SQPnP failed")
        T_init = geo.T_from_rvec(rvec, tvec)
    T = refine_lm(T_init, obj, norm)
    return T, rss(T, obj, norm)


def planar_pnp(obj_plane: np.ndarray, norm: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """Both IPPE solutions for coplanar points obj_plane (N, 3) with z = 0 [m] (the plane's
    frame). Uses SOLVEPNP_IPPE_SQUARE for one square tag (4 points in IPPE order is not required
    here: the generic SOLVEPNP_IPPE takes any coplanar layout). Returns [(T_cam_plane, RSS), ...]
    sorted by RSS (normalised units^2)."""
    obj_plane = np.ascontiguousarray(obj_plane, np.float64).reshape(-1, 3)
    norm = np.ascontiguousarray(norm, np.float64).reshape(-1, 2)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj_plane, norm, np.eye(3), None,
                                            flags=cv2.SOLVEPNP_IPPE)
    out = []
    for rv, tv in zip(rvecs[:n], tvecs[:n]):
        T = geo.T_from_rvec(rv, tv)
        if T[2, 3] <= 0:
            continue
        out.append((T, rss(T, obj_plane, norm)))
    return sorted(out, key=lambda x: x[1])
