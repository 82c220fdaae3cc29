"""Eye-to-hand calibration: a fixed camera, a calibration target on the end-effector.

For every robot pose i the target is seen at ``T_cam_target_i = T_cam_base @ T_base_ee_i @ T_ee_target``.
The two constant unknowns, X = T_cam_base and Y = T_ee_target, start from OpenCV's
``calibrateRobotWorldHandEye`` (its A X = Z B form with "world" = target, "base" = end-effector,
"gripper" = robot base, "cam" = camera) and are refined jointly with scipy ``least_squares`` on:

* the reprojection of the target corners (when the corner observations are given; residuals in
  undistorted normalised coordinates times the focal length, so roughly pixels and valid for
  every camera model), or
* the pose residuals (translation [m] and rotation vector [rad] x ``rot_scale`` [m]).

Poses whose residual is far above the others (median + 3 x 1.4826 x MAD, and above a floor) are
rejected and the solve repeated.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from ..calib.target_detect import TargetDetector
from ..core.errors import CalibrationError, ConfigError, InputError
from ..core.geometry import (
    T_from_rvec,
    T_from_xyz_quat,
    T_to_rvec,
    invert,
    make_T,
    rotation_angle,
    transform_points,
)
from ..core.pnp import joint_pnp, planar_pnp
from ..io.fileio import atomic_write
from ..io.video import read_image
from .robot import read_csv_lines, read_yaml

MIN_POSES = 3


@dataclass(frozen=True)
class TargetObservation:
    """Corners of the target seen in one image: points (M, 3) [m] in the target frame and their
    undistorted normalised image coordinates (M, 2) (camera.normalize of OpenCV pixel centres)."""

    points_target: np.ndarray
    xy_norm: np.ndarray


@dataclass(frozen=True)
class HandEyeResult:
    T_cam_base: np.ndarray            # (4, 4) [m]
    T_ee_target: np.ndarray           # (4, 4) [m]
    inliers: tuple[bool, ...]         # per pose
    err_t: np.ndarray                 # (N,) [m] |t(X B_i Y) - t(A_i)|
    err_r: np.ndarray                 # (N,) [rad] angle(R_A_i^T R(X B_i Y))
    reproj_rms_px: np.ndarray | None  # (N,) [px] when observations were given
    method: str                       # "reprojection" | "pose"
    initial: dict = field(default_factory=dict)  # {"T_cam_base", "T_ee_target"} before refinement

    @property
    def n_inliers(self) -> int:
        return int(sum(self.inliers))


def _params_to_T(p):
    return T_from_rvec(p[:3], p[3:6])


def _T_to_params(T):
    return np.concatenate(T_to_rvec(T))


def initial_hand_eye(T_cam_target: np.ndarray, T_base_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form (X = T_cam_base, Y = T_ee_target) by cv2.calibrateRobotWorldHandEye (Shah)."""
    A = np.asarray(T_cam_target, float)
    B = np.asarray(T_base_ee, float)
    # OpenCV: T_cam_world_i @ T_world_base = T_cam_gripper @ T_gripper_base_i. Ours:
    # T_cam_target_i @ T_target_ee = T_cam_base @ T_base_ee_i, so world = target, base = ee,
    # gripper = robot base; it returns T_world_base = T_target_ee and T_cam_gripper = T_cam_base.
    R_tw, t_tw, R_gb, t_gb = cv2.calibrateRobotWorldHandEye(
        [a[:3, :3] for a in A], [a[:3, 3].reshape(3, 1) for a in A],
        [b[:3, :3] for b in B], [b[:3, 3].reshape(3, 1) for b in B],
        method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    T_target_ee = make_T(R_tw, t_tw.ravel())
    X = make_T(R_gb, t_gb.ravel())
    return X, invert(T_target_ee)


def pose_errors(X, Y, T_cam_target, T_base_ee) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose (translation [m], rotation [rad]) between X B_i Y and the measured target pose A_i."""
    pred = X @ np.asarray(T_base_ee) @ Y
    A = np.asarray(T_cam_target)
    et = np.linalg.norm(pred[:, :3, 3] - A[:, :3, 3], axis=1)
    er = np.array([rotation_angle(a[:3, :3].T @ p[:3, :3]) for a, p in zip(A, pred)])
    return et, er


def reproj_residuals(X, Y, B, obs, focal):
    """Per-pose reprojection residuals [px] of the target points under the eye-to-hand chain
    T_cam_target = X @ B_k @ Y (X: T_cam_base, B_k: T_base_ee (4, 4) [m], Y: T_ee_target);
    obs: TargetObservation per pose; focal: [px] per normalised unit. Returns a list of (2N,)."""
    out = []
    for b, o in zip(B, obs):
        p = transform_points(X @ b @ Y, o.points_target)
        z = np.where(p[:, 2] > 1e-6, p[:, 2], 1e-6)
        out.append(((p[:, :2] / z[:, None]) - o.xy_norm).ravel() * focal)
    return out


def _refine(X0, Y0, A, B, obs, focal, rot_scale):
    def fun(p):
        X, Y = _params_to_T(p[:6]), _params_to_T(p[6:])
        if obs is not None:
            return np.concatenate(reproj_residuals(X, Y, B, obs, focal))
        pred = X @ B @ Y
        dt = (pred[:, :3, 3] - A[:, :3, 3]).ravel()
        dr = Rotation.from_matrix(np.swapaxes(A[:, :3, :3], 1, 2) @ pred[:, :3, :3]).as_rotvec().ravel()
        return np.concatenate([dt, dr * rot_scale])
    sol = least_squares(fun, np.concatenate([_T_to_params(X0), _T_to_params(Y0)]), method="lm",
                        x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=2000)
    return _params_to_T(sol.x[:6]), _params_to_T(sol.x[6:])


def _outliers(err: np.ndarray, floor: float, k: float = 3.0) -> np.ndarray:
    """Boolean (N,) of values above max(floor, median + k * 1.4826 * MAD)."""
    med = np.median(err)
    mad = 1.4826 * np.median(np.abs(err - med))
    return err > max(floor, med + k * mad)


def solve_hand_eye(T_cam_target, T_base_ee, observations=None, *, focal: float = 1.0,
                   rot_scale: float = 0.1, reject: bool = True, floor_t: float = 1e-3,
                   floor_r: float = np.deg2rad(0.1), floor_px: float = 0.5,
                   max_rounds: int = 3) -> HandEyeResult:
    """Estimate T_cam_base and T_ee_target (eye-to-hand) from N pose pairs.

    T_cam_target: (N, 4, 4) [m] target in the camera (e.g. PnP of the target corners);
    T_base_ee: (N, 4, 4) [m] end-effector in the robot base (controller poses);
    observations: optional list of N :class:`TargetObservation` (refine on reprojection);
    focal: [px] scale of normalised residuals (the camera's fu); rot_scale: [m] per rad of
    rotation residual in the pose-only refinement. Outliers: a pose is rejected when its
    translation, rotation (pose mode) or RMS reprojection (reprojection mode) error exceeds
    median + 3 MAD and the floor (floor_t [m], floor_r [rad], floor_px [px]).
    """
    A = np.asarray(T_cam_target, float).reshape(-1, 4, 4)
    B = np.asarray(T_base_ee, float).reshape(-1, 4, 4)
    n = len(A)
    if len(B) != n:
        raise InputError(f"{n} target poses but {len(B)} robot poses")
    if observations is not None and len(observations) != n:
        raise InputError(f"{len(observations)} observations for {n} poses")
    if n < MIN_POSES:
        raise CalibrationError(f"hand-eye needs at least {MIN_POSES} poses, got {n}")
    keep = np.ones(n, bool)
    X0, Y0 = initial_hand_eye(A, B)
    X, Y = X0, Y0
    method = "reprojection" if observations is not None else "pose"
    rms = None
    for _ in range(max_rounds + 1):
        idx = np.flatnonzero(keep)
        if len(idx) < MIN_POSES:
            raise CalibrationError(f"only {len(idx)} poses left after outlier rejection")
        Xi, Yi = initial_hand_eye(A[idx], B[idx])
        obs = None if observations is None else [observations[i] for i in idx]
        X, Y = _refine(Xi, Yi, A[idx], B[idx], obs, focal, rot_scale)
        et, er = pose_errors(X, Y, A, B)
        if observations is not None:
            res = reproj_residuals(X, Y, B, observations, focal)
            rms = np.array([np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2) if len(r) else np.inf for r in res])
        if not reject:
            break
        if observations is not None:
            bad = _outliers(rms[keep], floor_px)
        else:
            bad = _outliers(et[keep], floor_t) | _outliers(er[keep], floor_r)
        if not bad.any():
            break
        keep[idx[bad]] = False
    if not np.all(np.isfinite(X)) or not np.all(np.isfinite(Y)):
        raise CalibrationError("hand-eye refinement diverged")
    return HandEyeResult(X, Y, tuple(bool(k) for k in keep), et, er, rms, method,
                         {"T_cam_base": X0, "T_ee_target": Y0})


def _flat(T):
    return [float(v) for v in np.asarray(T).reshape(-1)]


def handeye_summary(result: HandEyeResult) -> dict:
    """Pose count, inliers and the inliers' RMS errors (mm, deg; px with observations)."""
    inl = np.array(result.inliers)
    summ = {"poses": len(result.inliers), "inliers": int(inl.sum()),
            "rms_err_t_mm": float(np.sqrt(np.mean(result.err_t[inl] ** 2)) * 1000),
            "rms_err_r_deg": float(np.rad2deg(np.sqrt(np.mean(result.err_r[inl] ** 2))))}
    if result.reproj_rms_px is not None:
        summ["rms_reproj_px"] = float(np.sqrt(np.mean(result.reproj_rms_px[inl] ** 2)))
    return summ


def write_handeye_yaml(path: str | Path, result: HandEyeResult, *, im_ids=None, meta: dict | None = None):
    """YAML: T_cam_base, T_ee_target (16 floats row-major, m) and the per-pose residuals."""
    n = len(result.inliers)
    im_ids = list(range(n)) if im_ids is None else [int(i) for i in im_ids]
    poses = []
    for k in range(n):
        e = {"im_id": im_ids[k], "inlier": bool(result.inliers[k]),
             "err_t_mm": round(float(result.err_t[k]) * 1000, 4),
             "err_r_deg": round(float(np.rad2deg(result.err_r[k])), 5)}
        if result.reproj_rms_px is not None:
            e["reproj_rms_px"] = round(float(result.reproj_rms_px[k]), 4)
        poses.append(e)
    data = {"T_cam_base": _flat(result.T_cam_base), "T_ee_target": _flat(result.T_ee_target),
            "units": "metres; T row-major 4x4; T_cam_base maps robot-base points into the camera",
            "method": result.method, "summary": handeye_summary(result), "residuals": poses}
    if meta:
        data["meta"] = meta
    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder; give the hand-eye YAML file", file=path)
    with atomic_write(path) as f:
        yaml.safe_dump(data, f, sort_keys=False, default_flow_style=None, width=10000)


def read_handeye_yaml(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(T_cam_base, T_ee_target) (4, 4) [m] from a hand-eye YAML."""
    path = Path(path)
    if not path.exists():
        raise InputError("hand-eye YAML not found", file=path)
    data = read_yaml(path)
    out = []
    for key in ("T_cam_base", "T_ee_target"):
        v = data.get(key) if isinstance(data, dict) else None
        try:
            T = np.asarray(v, float).reshape(4, 4)
        except (TypeError, ValueError):
            raise ConfigError("expected 16 numbers (row-major 4x4)", file=path, key=key) from None
        if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ConfigError("not a rigid transform", file=path, key=key)
        out.append(T)
    return out[0], out[1]


def read_target_pose_csv(path: str | Path) -> tuple[list[int], np.ndarray]:
    """Target poses in the camera from a CSV ``im_id,t00..t33`` (translation [m]) or
    ``im_id,x,y,z,qw,qx,qy,qz`` ([m], quaternion w x y z). Returns (im_ids, (N, 4, 4))."""
    path = Path(path)
    if not path.exists():
        raise InputError("target pose CSV not found", file=path)
    reader = csv.DictReader(read_csv_lines(path))
    cols = [c.strip().lower() for c in (reader.fieldnames or [])]
    mat = [f"t{r}{c}" for r in range(4) for c in range(4)]
    quat = ["x", "y", "z", "qw", "qx", "qy", "qz"]
    if "im_id" not in cols or not (all(c in cols for c in mat) or all(c in cols for c in quat)):
        raise InputError("target pose CSV needs im_id and t00..t33 or x,y,z,qw,qx,qy,qz [m]", file=path)
    ids, Ts = [], []
    for n, row in enumerate(reader):
        row = {k.strip().lower(): v for k, v in row.items()}
        try:
            ids.append(int(row["im_id"]))
            if all(c in cols for c in mat):
                T = np.asarray([float(row[c]) for c in mat]).reshape(4, 4)
            else:
                T = T_from_xyz_quat([float(row[c]) for c in quat[:3]], [float(row[c]) for c in quat[3:]])
        except (TypeError, ValueError):
            raise InputError("not a number", file=path, line=n + 2) from None
        Ts.append(T)
    if not Ts:
        raise InputError("no rows", file=path)
    return ids, np.asarray(Ts)


def observe_target(image: np.ndarray, camera, target, detector=None, min_points: int = 8):
    """Detect the calibration target in one image and solve its pose.

    image: (H, W) or (H, W, 3) uint8 at the camera's resolution; camera: mocap_gt.core.camera.Camera;
    target: kalibr AprilGridTarget/CheckerboardTarget. Returns (T_cam_target (4, 4) [m],
    TargetObservation, rms [px]) or None when fewer than ``min_points`` corners are found.
    """
    det = (detector or TargetDetector(target)).detect(image)
    if det.n_points < min_points:
        return None
    xy, ok = camera.normalize(det.image_points)
    if ok.sum() < min_points:
        return None
    obj = det.object_points[ok]
    xy = xy[ok]
    sols = planar_pnp(obj, xy)
    if not sols:
        return None
    T, rss = joint_pnp(obj, xy, sols[0][0])
    f = float(camera.K[0, 0])
    rms = float(np.sqrt(rss / len(obj))) * f
    return T, TargetObservation(obj, xy), rms


def observe_target_images(paths, camera, target, *, progress: bool = True, min_points: int = 8):
    """observe_target over image files. Returns (indices of the paths with a pose, (K, 4, 4)
    T_cam_target [m], list of TargetObservation, (K,) PnP RMS [px])."""
    detector = TargetDetector(target)
    idx, Ts, obs, rms = [], [], [], []
    for k, p in enumerate(tqdm(list(paths), desc="target", unit="image", disable=not progress)):
        img = read_image(p)
        if (img.shape[1], img.shape[0]) != tuple(camera.resolution):
            raise InputError(f"image is {img.shape[1]}x{img.shape[0]}, camera is "
                             f"{camera.resolution[0]}x{camera.resolution[1]}", file=p)
        r = observe_target(img, camera, target, detector, min_points)
        if r is None:
            continue
        idx.append(k)
        Ts.append(r[0])
        obs.append(r[1])
        rms.append(r[2])
    return idx, np.asarray(Ts).reshape(-1, 4, 4), obs, np.asarray(rms)


def checkerboard_flip(target, axis: str = "z") -> np.ndarray:
    """(4, 4) half turn of a CheckerboardTarget about its centre: about the board normal ("z",
    what a reversed corner order does) or an in-plane axis ("x": rows reversed, "y": columns
    reversed; the board then seen from behind)."""
    cx = (target.cols - 1) * target.col_spacing / 2.0
    cy = (target.rows - 1) * target.row_spacing / 2.0
    sx, sy, sz = {"z": (-1, -1, 1), "x": (1, -1, -1), "y": (-1, 1, -1)}[axis]
    return np.array([[sx, 0, 0, cx - sx * cx], [0, sy, 0, cy - sy * cy], [0, 0, sz, 0], [0, 0, 0, 1.0]])


def unflip_checkerboard(T_cam_target: np.ndarray, T_base_ee: np.ndarray, target, observations=None):
    """Make the corner order of checkerboard views consistent.

    A checkerboard's corners may come in any of four orders (first corner at any board corner),
    which turn the solved target pose by a half turn about its centre (checkerboard_flip). Per
    view: (1) the half turn about x is applied if the board's front (+z) faces away from the
    camera; (2) of the pose and its half turn about z, the one whose relative rotation to view 0
    matches the robot's is kept: the angle of a relative motion is the same for the target and
    the end-effector (A_0^-1 A_i = Y^-1 B_0^-1 B_i Y). The board frame itself stays defined only
    up to the half turn about z (the first view's order). Returns (T_cam_target (N, 4, 4),
    observations with target points mapped accordingly, changed (N,) bool).
    """
    A = np.array(T_cam_target, float)
    B = np.asarray(T_base_ee, float)
    Fx, Fz = checkerboard_flip(target, "x"), checkerboard_flip(target, "z")
    G = [np.eye(4) for _ in A]
    for i in range(len(A)):
        if A[i, :3, 2] @ A[i, :3, 3] > 0:  # normal points away from the camera
            G[i] = G[i] @ Fx
    A0 = A[0] @ G[0]
    for i in range(1, len(A)):
        rb = rotation_angle(B[0, :3, :3].T @ B[i, :3, :3])
        ra = rotation_angle(A0[:3, :3].T @ (A[i] @ G[i])[:3, :3])
        rf = rotation_angle(A0[:3, :3].T @ (A[i] @ G[i] @ Fz)[:3, :3])
        if abs(rf - rb) < abs(ra - rb):
            G[i] = G[i] @ Fz
    changed = np.array([not np.allclose(g, np.eye(4)) for g in G])
    out = np.stack([a @ g for a, g in zip(A, G)])
    obs = None
    if observations is not None:
        # p_old = g @ p_new, so the points in the new frame are inv(g) @ p_old (g is an involution)
        obs = [TargetObservation(transform_points(g, o.points_target), o.xy_norm)
               for o, g in zip(observations, G)]
    return out, obs, changed
