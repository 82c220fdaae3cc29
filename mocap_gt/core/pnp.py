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


# ----------------------------------------------------------------------------- rolling shutter
# Corner i is seen at its own time t_i (its sensor row's); the pose is sought at a reference
# time t_ref, the motion over the read-out is a constant twist xi (6,) = [w rad/s, v m/s] in the
# camera frame: p_i = Exp((t_i - t_ref) xi) (R X_i + t) (``geometry.se3_exp``). dt (N,) [s] =
# t_i - t_ref. Written by hand: OpenCV's PnP solvers and LM have no per-point time.

def rs_points(T: np.ndarray, obj: np.ndarray, dt: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) [m] of obj (N, 3) under T (4, 4) at t_ref moved to their times."""
    M = _motions(dt, twist)
    p = np.asarray(obj, float) @ T[:3, :3].T + T[:3, 3]
    return np.einsum("nij,nj->ni", M[:, :3, :3], p) + M[:, :3, 3]


def rs_residuals(T, obj, norm, dt, twist) -> np.ndarray:
    """Normalised residuals (2N,) of the rolling-shutter model (see above) vs norm (N, 2)."""
    p = rs_points(T, obj, dt, twist)
    z = np.where(p[:, 2] > 1e-9, p[:, 2], 1e-9)
    return (p[:, :2] / z[:, None] - np.asarray(norm, float)).ravel()


def rs_rss(T, obj, norm, dt, twist) -> float:
    """Residual sum of squares [normalised units^2] of :func:`rs_residuals`."""
    r = rs_residuals(T, obj, norm, dt, twist)
    return float(r @ r)


def _motions(dt, twist) -> np.ndarray:
    """Exp(dt_i twist) (N, 4, 4) of dt (N,) [s] and twist (6,)."""
    return geo.se3_exp(np.outer(np.asarray(dt, float), np.asarray(twist, float)).reshape(-1, 6))


def _rs_jacobian(T, obj, norm, dt, twist, M=None) -> tuple[np.ndarray, np.ndarray]:
    """(residuals (2N,), Jacobian (2N, 6)) of the rolling-shutter model in the (dtheta, dt)
    perturbation of T (module doc): q_i = M_i p_i, dq_i = R_Mi (-[R X_i]_x dtheta + dt).
    M: :func:`_motions` of (dt, twist) when already computed."""
    obj = np.asarray(obj, float)
    M = _motions(dt, twist) if M is None else M
    RX = obj @ T[:3, :3].T
    q = np.einsum("nij,nj->ni", M[:, :3, :3], RX + T[:3, 3]) + M[:, :3, 3]
    z = np.where(q[:, 2] > 1e-9, q[:, 2], 1e-9)
    n = len(q)
    D = np.zeros((n, 2, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0 / z
    D[:, 0, 2] = -q[:, 0] / z ** 2
    D[:, 1, 2] = -q[:, 1] / z ** 2
    DR = D @ M[:, :3, :3]
    J = np.concatenate([DR @ -geo._skew(RX), DR], axis=2).reshape(2 * n, 6)
    r = (q[:, :2] / z[:, None] - np.asarray(norm, float)).ravel()
    return r, J


def rs_pose_covariance(T, obj, norm, sigma2: float, dt, twist) -> np.ndarray:
    """:func:`pose_covariance` of the rolling-shutter model (the twist taken as known)."""
    _, J = _rs_jacobian(T, obj, norm, dt, twist)
    try:
        return sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.eye(6) * 1e6


def refine_rs(T: np.ndarray, obj: np.ndarray, norm: np.ndarray, dt: np.ndarray,
              twist: np.ndarray, iters: int = 30) -> np.ndarray:
    """T_cam_cube (4, 4) at t_ref minimising :func:`rs_residuals` from T (the twist fixed):
    Levenberg-Marquardt on the (dtheta, dt) perturbation, relinearised at each step."""
    lam = 1e-6
    obj, norm = np.asarray(obj, float), np.asarray(norm, float)
    M = _motions(dt, twist)
    r, J = _rs_jacobian(T, obj, norm, dt, twist, M)
    cost = float(r @ r)
    for _ in range(iters):
        H = J.T @ J
        g = J.T @ r
        try:
            d = -np.linalg.solve(H + lam * np.diag(np.diag(H)), g)
        except np.linalg.LinAlgError:
            break
        T_new = perturb(T, d)
        r_new, J_new = _rs_jacobian(T_new, obj, norm, dt, twist, M)
        c_new = float(r_new @ r_new)
        if c_new <= cost:
            converged = np.max(np.abs(d)) < 1e-12 or cost - c_new <= 1e-12 * cost
            T, r, J, cost = T_new, r_new, J_new, c_new
            lam = max(lam / 10.0, 1e-12)
            if converged:
                break
        else:
            lam *= 10.0
            if lam > 1e6:
                break
    return T


def refine_rs_velocity(T: np.ndarray, obj: np.ndarray, norm: np.ndarray, dt: np.ndarray,
                       twist: np.ndarray, sigma_norm: float, sigma_v: np.ndarray,
                       iters: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """(T (4, 4), twist (6,)): :func:`refine_rs` with the twist's translation velocity across
    the optical axis (v_x, v_y [m/s], camera frame) fitted too, around ``twist`` with a Gaussian
    prior of standard deviation ``sigma_v`` (2,) [m/s]; the corners' noise ``sigma_norm``
    [normalised units]. Changing v moves every point of the cube alike: this is the velocity of
    the cube across the image, which the shear of its rows fixes (a rotation velocity would need
    the cube's depth extent, a depth velocity its scale change over ~1-3 ms of rows: neither is
    fitted). Levenberg-Marquardt on (dtheta, dt, dv); the two dv columns by central differences
    (no closed form of d Exp / d xi written by hand for them)."""
    obj, norm = np.asarray(obj, float), np.asarray(norm, float)
    twist, sv = np.asarray(twist, float), np.asarray(sigma_v, float)
    dt = np.asarray(dt, float)

    def full(T_, dv):
        tw = twist + np.r_[0.0, 0.0, 0.0, dv, 0.0]
        r, J = _rs_jacobian(T_, obj, norm, dt, tw)
        h = 1e-4 * np.maximum(sv, 1e-3)
        Jv = np.stack([(rs_residuals(T_, obj, norm, dt, tw + np.r_[0, 0, 0, e * h[k], 0])
                        - rs_residuals(T_, obj, norm, dt, tw - np.r_[0, 0, 0, e * h[k], 0])) / (2 * h[k])
                       for k, e in enumerate(np.eye(2))], axis=1)
        ra = np.concatenate([r / sigma_norm, dv / sv])
        Ja = np.zeros((len(ra), 8))
        Ja[:len(r), :6], Ja[:len(r), 6:] = J / sigma_norm, Jv / sigma_norm
        Ja[len(r):, 6:] = np.diag(1.0 / sv)
        return ra, Ja

    lam, dv = 1e-6, np.zeros(2)
    r, J = full(T, dv)
    cost = float(r @ r)
    for _ in range(iters):
        H = J.T @ J
        try:
            d = -np.linalg.solve(H + lam * np.diag(np.diag(H)), J.T @ r)
        except np.linalg.LinAlgError:
            break
        T_new, dv_new = perturb(T, d[:6]), dv + d[6:]
        r_new, J_new = full(T_new, dv_new)
        c_new = float(r_new @ r_new)
        if c_new <= cost:
            converged = cost - c_new <= 1e-12 * cost
            T, dv, r, J, cost = T_new, dv_new, r_new, J_new, c_new
            lam = max(lam / 10.0, 1e-12)
            if converged:
                break
        else:
            lam *= 10.0
            if lam > 1e6:
                break
    return T, twist + np.r_[0.0, 0.0, 0.0, dv, 0.0]
