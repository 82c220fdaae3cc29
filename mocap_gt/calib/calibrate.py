"""Intrinsic calibration from target observations: view selection, initialisation, joint
refinement over camera.py's models, outlier-corner rejection, uncertainties.

Pipeline (:func:`calibrate_observations`):

1. keep usable views (enough tags, kalibr.md §3) and select at most ``max_views`` well-spread
   ones: each view is described by where the homography of its visible corners puts the four
   outer corners of the whole board (8 numbers, image-normalised: position, scale, tilt and
   roll); greedy farthest-point selection on that descriptor, views closer than
   ``min_view_distance`` to a selected one are near-duplicates and never used. This is a cheap
   stand-in for Kalibr's information-gain test (which re-optimises per candidate view).
2. initial focal length: principal point at the image centre ((w-1)/2, (h-1)/2); candidates from
   a sweep over an equidistant (f-theta) lens, scored by how well each view's back-projected
   corners fit a plane homography (works for wide GoPro lenses where Zhang's homography
   initialisation is biased by distortion), plus Zhang's (cv2.initCameraMatrix2D) for narrow
   lenses; each candidate is refined on a subset of views and the best kept.
3. per-view pose by PnP on normalised coordinates (rays within 80 degrees of the axis, like
   Kalibr), joint Levenberg-Marquardt refinement (scipy least_squares, sparse Jacobian) of
   intrinsics + all poses in the pinhole-equi model, conversion to the requested model by fitting
   it to the same rays, then the final joint refinement in the requested model.
4. outlier rejection as Kalibr: remove corners with |e_x| > 4 sigma_x or |e_y| > 4 sigma_y and
   refine again until none is removed. As in Kalibr (``--min-views-outlier``, default 20), the
   rule runs only when more than ``min_views_outlier`` views are used: with fewer the error
   statistics are too poor, and on the real LifeCam set (14 views, two with a smooth 1-2 px
   misfit, probably motion during the exposure) the rule trimmed whole regions of those views
   and moved the principal point by 10-15 px.
5. 1-sigma parameter uncertainties from the Gauss-Newton covariance (J^T J)^-1 scaled by the
   residual variance (Kalibr fixes the corner noise at 1 px instead).

Every corner counts equally; partial views are used like full ones.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import av
import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from ..core.camera import Camera
from ..core.errors import CalibrationError, InputError, VideoError
from ..core.geometry import T_from_rvec, transform_points
from ..io.video import IMAGE_EXTS, VideoReader, is_video, list_images, luma, read_image
from .target_detect import TargetDetector, is_aprilgrid, target_description

# pinhole-radtan8 (OpenCV's rational model) is an extension Kalibr does not read (camera.py)
SUPPORTED_MODELS = ("pinhole-radtan", "pinhole-equi", "ds", "eucm", "pinhole-radtan8")
_N_INTR = {"pinhole-radtan": 8, "pinhole-equi": 8, "ds": 6, "eucm": 6, "pinhole-radtan8": 12}


@dataclass(frozen=True)
class CalibrationOptions:
    model: str = "pinhole-radtan"
    max_views: int = 60            # views kept for the joint refinement
    min_views: int = 5             # fewer usable views -> CalibrationError
    min_view_distance: float = 0.01  # descriptor distance of near-duplicates (image-normalised)
    outlier_sigma: float = 4.0     # Kalibr: 4 sigma per axis
    outlier_rounds: int = 5
    min_views_outlier: int = 20    # Kalibr --min-views-outlier: the rule needs > this many views
    max_ray_angle_deg: float = 80.0  # PnP initialisation uses rays within this of the axis


@dataclass(frozen=True)
class ViewResult:
    """One view used in the refinement. T_cam_target (4, 4) [m]; point_ids (N,);
    image_points (N, 2) [px]; residuals (N, 2) = measured - predicted [px]; inlier (N,) bool."""

    frame: int
    time_s: float
    T_cam_target: np.ndarray
    point_ids: np.ndarray
    object_points: np.ndarray
    image_points: np.ndarray
    residuals: np.ndarray
    inlier: np.ndarray


@dataclass(frozen=True)
class CalibrationResult:
    camera: Camera
    sigma_intrinsics: tuple        # 1-sigma, same order as camera.intrinsics
    sigma_distortion: tuple        # 1-sigma, same order as camera.distortion
    views: tuple                   # ViewResult, the selected views
    reproj_mean: tuple             # (mx, my) [px], signed mean over inlier corners
    reproj_std: tuple              # (sx, sy) [px], population std
    reproj_rms: float              # [px], sqrt(mean(ex^2 + ey^2))
    n_usable: int                  # usable views before selection
    n_outliers: int                # corners removed
    stats: dict = field(default_factory=dict)  # reading/detection figures (filled by callers)
    outlier_rule: str = "applied"  # "applied" | "off (N views <= min_views_outlier)" | "off"


# ---------------------------------------------------------------------------- model packing
def _pack(cam: Camera) -> np.ndarray:
    return np.array(tuple(cam.intrinsics) + tuple(cam.distortion), float)


def _unpack(model: str, x, resolution) -> Camera:
    x = [float(v) for v in x]
    if model in ("pinhole-radtan", "pinhole-equi", "pinhole-radtan8"):
        return Camera(model, tuple(x[:4]), tuple(x[4:_N_INTR[model]]), tuple(resolution))
    return Camera(model, tuple(x[:6]), (), tuple(resolution))


def _bounds(model: str):
    n = _N_INTR[model]
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    f0 = 0 if model.startswith("pinhole") else 2
    lo[f0:f0 + 2] = 1e-3
    if model == "ds":
        lo[0], hi[0] = -0.99, 5.0      # xi
        lo[1], hi[1] = 0.0, 0.999      # alpha
    if model == "eucm":
        lo[0], hi[0] = 0.0, 0.999      # alpha
        lo[1], hi[1] = 1e-3, 50.0      # beta
    return lo, hi


# ---------------------------------------------------------------------------- view selection
def _homography(obs) -> np.ndarray | None:
    if obs.n_points < 4:
        return None
    H, _ = cv2.findHomography(obs.object_points[:, :2], obs.image_points, 0)
    return H


def view_descriptor(obs, board_outline: np.ndarray) -> np.ndarray | None:
    """(8,) image-normalised pixel positions of the board's 4 outer corners under the view's
    homography; None when no homography can be fitted."""
    H = _homography(obs)
    if H is None or not np.all(np.isfinite(H)):
        return None
    w, h = obs.image_size
    p = cv2.perspectiveTransform(board_outline.reshape(-1, 1, 2).astype(np.float64), H).reshape(4, 2)
    if not np.all(np.isfinite(p)):
        return None
    return (p / np.array([w, h], float)).ravel()


def board_outline(target) -> np.ndarray:
    """(4, 2) [m] outer corners of the target's points in the target plane."""
    if is_aprilgrid(target):
        pts = np.concatenate([np.asarray(v) for v in target.object_points().values()])
    else:
        pts = np.asarray(target.object_points()).reshape(-1, 3)
    x0, y0 = pts[:, :2].min(0)
    x1, y1 = pts[:, :2].max(0)
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def select_views(observations: list, target, max_views: int, min_distance: float) -> list[int]:
    """Indices of at most ``max_views`` well-spread observations (greedy farthest point on
    :func:`view_descriptor`, weighted by the square root of the corner count)."""
    outline = board_outline(target)
    desc, idx = [], []
    for i, o in enumerate(observations):
        d = view_descriptor(o, outline)
        if d is not None:
            desc.append(d)
            idx.append(i)
    if not idx:
        return []
    D = np.array(desc)
    npts = np.array([observations[i].n_points for i in idx], float)
    weight = np.sqrt(npts / npts.max())
    chosen = [int(np.argmax(npts))]
    mind = np.linalg.norm(D - D[chosen[0]], axis=1)
    while len(chosen) < max_views:
        score = mind * weight
        score[chosen] = -1
        k = int(np.argmax(score))
        if mind[k] < min_distance:
            break  # the rest are near-duplicates of chosen views
        chosen.append(k)
        mind = np.minimum(mind, np.linalg.norm(D - D[k], axis=1))
    return sorted(idx[k] for k in chosen)


# ---------------------------------------------------------------------------- initialisation
def _equi_backproject(uv, f, c):
    d = (uv - c) / f
    theta = np.linalg.norm(d, axis=1)
    ok = theta < np.deg2rad(85)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(theta > 1e-9, np.tan(theta) / np.where(theta > 1e-9, theta, 1), 1.0)
    return d * s[:, None], ok


def _equi_project(m, f, c):
    r = np.linalg.norm(m, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(r > 1e-9, np.arctan(r) / np.where(r > 1e-9, r, 1), 1.0)
    return m * s[:, None] * f + c


def focal_sweep(observations: list, resolution) -> float:
    """Focal length [px] of the f-theta lens whose back-projection makes the views' corners
    most planar-projective (median homography residual in pixels)."""
    w, h = resolution
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    cands = np.geomspace(0.15 * w, 3.0 * w, 48)
    scores = []
    for f in cands:
        errs = []
        for o in observations:
            m, ok = _equi_backproject(o.image_points, f, c)
            if ok.sum() < 8:
                errs.append(np.inf)
                continue
            H, _ = cv2.findHomography(o.object_points[ok, :2], m[ok], 0)
            if H is None:
                errs.append(np.inf)
                continue
            pm = cv2.perspectiveTransform(o.object_points[ok, :2].reshape(-1, 1, 2), H).reshape(-1, 2)
            errs.append(np.sqrt(np.mean(np.sum((_equi_project(pm, f, c) - o.image_points[ok]) ** 2, 1))))
        scores.append(np.median(errs))
    return float(cands[int(np.nanargmin(scores))])


def zhang_focal(observations: list, resolution) -> float | None:
    obj = [o.object_points.astype(np.float32) for o in observations]
    img = [o.image_points.astype(np.float32) for o in observations]
    try:
        K = cv2.initCameraMatrix2D(obj, img, tuple(int(v) for v in resolution), 1.0)
    except cv2.error:
        return None
    f = float(K[0, 0])
    return f if np.isfinite(f) and f > 0 else None


def _pnp(cam: Camera, obs, max_angle_deg: float):
    """(rvec, tvec) of T_cam_target from normalised coordinates (K = I), or None."""
    xy, ok = cam.normalize(obs.image_points)
    ok &= np.linalg.norm(np.nan_to_num(xy, nan=1e9), axis=1) < math.tan(math.radians(max_angle_deg))
    if ok.sum() < 4:
        return None
    obj = obs.object_points[ok]
    pts = xy[ok]
    try:
        good, rv, tv = cv2.solvePnP(obj, pts, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
        if not good:
            return None
        rv, tv = cv2.solvePnPRefineLM(obj, pts, np.eye(3), None, rv, tv)
    except cv2.error:
        return None
    if tv[2, 0] <= 0:
        return None
    return rv.ravel(), tv.ravel()


def _pose_views(cam: Camera, views: list, max_angle_deg: float) -> tuple[list, list]:
    """(poses, kept views): the views :func:`_pnp` can pose, with their (rvec, tvec)."""
    poses, keep = [], []
    for o in views:
        p = _pnp(cam, o, max_angle_deg)
        if p is not None:
            poses.append(p)
            keep.append(o)
    return poses, keep


def _target_in_cam(o, rv, tv) -> np.ndarray:
    """(N, 3) [m] target points of observation ``o`` in the camera frame of pose (rv, tv)."""
    return transform_points(T_from_rvec(rv, tv), o.object_points)


# ---------------------------------------------------------------------------- bundle adjustment
class _Problem:
    """Joint refinement of intrinsics + one pose per view. Residuals: predicted - measured [px]."""

    def __init__(self, model, resolution, views):
        """views: objects with object_points (N_k, 3) [m] and image_points (N_k, 2) [px]."""
        self.model = model
        self.resolution = tuple(resolution)
        self.n_intr = _N_INTR[model]
        self.lo, self.hi = _bounds(model)
        self.sizes = [len(v.object_points) for v in views]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)])
        self.obj_all = np.concatenate([v.object_points for v in views])
        self.uv_all = np.concatenate([v.image_points for v in views])
        self.view_of = np.repeat(np.arange(len(views)), self.sizes)

    def residuals(self, x):
        return self._proj(x[:self.n_intr], self._points(x[self.n_intr:].reshape(-1, 6)))

    def _points(self, poses) -> np.ndarray:
        """(N, 3) [m] target points in the camera frame of their view."""
        R = Rotation.from_rotvec(poses[:, :3]).as_matrix()[self.view_of]
        return np.einsum("nij,nj->ni", R, self.obj_all) + poses[self.view_of, 3:]

    def _proj(self, intr, p) -> np.ndarray:
        """(2N,) predicted - measured [px] (NaN -> large) for camera points p (N, 3)."""
        uv, _ = _unpack(self.model, intr, self.resolution).project(p)
        return np.nan_to_num((uv - self.uv_all).ravel(), nan=1e4, posinf=1e4, neginf=-1e4)

    def jacobian(self, x):
        """(J_intr (m, n_intr), J_pose (m, 6)) by central differences. The pose block is with
        respect to a left perturbation (d_omega, d_t): p = exp(d_omega) R X + t + d_t, so
        dp/d(d_omega) = -[p - t]_x, dp/d(d_t) = I, chained with d uv / d p (3 differences)."""
        ni = self.n_intr
        intr, poses = x[:ni], x[ni:].reshape(-1, 6)
        lo, hi = self.lo, self.hi
        p = self._points(poses)
        m = 2 * len(self.uv_all)
        Ji = np.empty((m, ni))
        for j in range(ni):
            h = 1e-6 * max(1.0, abs(intr[j]))
            a, b = intr.copy(), intr.copy()
            a[j] = min(a[j] + h, hi[j])
            b[j] = max(b[j] - h, lo[j])
            Ji[:, j] = (self._proj(a, p) - self._proj(b, p)) / (a[j] - b[j])
        Juv = np.empty((len(p), 2, 3))
        for c in range(3):
            h = 1e-7 * np.maximum(1.0, np.abs(p[:, 2]))
            pa, pb = p.copy(), p.copy()
            pa[:, c] += h
            pb[:, c] -= h
            Juv[:, :, c] = ((self._proj(intr, pa) - self._proj(intr, pb)).reshape(-1, 2)
                            / (2 * h[:, None]))
        q = p - poses[self.view_of, 3:]          # R X
        skew = np.zeros((len(p), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -q[:, 2], q[:, 1], -q[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = q[:, 2], -q[:, 1], q[:, 0]
        Jp_pts = np.concatenate([-skew, np.broadcast_to(np.eye(3), skew.shape)], axis=2)
        Jp = np.einsum("nij,njk->nik", Juv, Jp_pts).reshape(m, 6)
        return Ji, Jp

    @staticmethod
    def _update_poses(poses, dp):
        """Left-multiplicative update R <- exp(d_omega) R, t <- t + d_t (see jacobian)."""
        out = poses.copy()
        out[:, :3] = (Rotation.from_rotvec(dp[:, :3]) * Rotation.from_rotvec(poses[:, :3])).as_rotvec()
        out[:, 3:] += dp[:, 3:]
        return out

    def normal_equations(self, Ji, Jp, r):
        """Blocks of J^T J and J^T r: U (ni, ni), V (K, 6, 6), W (K, ni, 6), gi (ni,), gp (K, 6)."""
        starts = 2 * self.offsets[:-1]
        U = Ji.T @ Ji
        gi = Ji.T @ r
        V = np.add.reduceat(Jp[:, :, None] * Jp[:, None, :], starts, axis=0)
        W = np.add.reduceat(Ji[:, :, None] * Jp[:, None, :], starts, axis=0)
        gp = np.add.reduceat(Jp * r[:, None], starts, axis=0)
        return U, V, W, gi, gp

    def solve(self, x0, max_iter=100):
        """Levenberg-Marquardt with the Schur complement on the intrinsics (the classic
        bundle-adjustment reduction; written here because scipy's sparse least_squares spends
        most of its time in LSMR on this block structure). Returns a SimpleNamespace like
        scipy's OptimizeResult: x, fun, success, status, message, nit, cov_intr."""
        ni = self.n_intr
        lo, hi = self.lo, self.hi
        x = np.array(x0, float)
        x[:ni] = np.clip(x[:ni], lo, hi)
        r = self.residuals(x)
        cost = float(r @ r)
        lam = 1e-4
        status, msg, it = 0, "maximum number of iterations reached", 0
        for it in range(1, max_iter + 1):
            Ji, Jp = self.jacobian(x)
            U, V, W, gi, gp = self.normal_equations(Ji, Jp, r)
            improved = False
            for _ in range(12):
                Ud = U + lam * np.diag(np.diag(U) + 1e-12)
                Vd = V + lam * (np.einsum("kii->ki", V)[:, :, None] * np.eye(6) + 1e-12 * np.eye(6))
                try:
                    Vinv = np.linalg.inv(Vd)
                    WVi = np.einsum("kij,kjl->kil", W, Vinv)
                    S = Ud - np.einsum("kij,klj->il", WVi, W)
                    b = -gi + np.einsum("kij,kj->i", WVi, gp)
                    di = np.linalg.solve(S, b)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                dp = -np.einsum("kij,kj->ki", Vinv, gp + np.einsum("kji,j->ki", W, di))
                xn = x.copy()
                xn[:ni] = np.clip(x[:ni] + di, lo, hi)
                xn[ni:] = self._update_poses(x[ni:].reshape(-1, 6), dp).ravel()
                rn = self.residuals(xn)
                cn = float(rn @ rn)
                if cn < cost:
                    improved = True
                    rel = (cost - cn) / max(cost, 1e-30)
                    x, r, cost = xn, rn, cn
                    lam = max(lam / 5, 1e-9)
                    break
                lam *= 8
            if not improved:
                status, msg = 2, "no further decrease of the cost"
                break
            if rel < 1e-9:
                status, msg = 1, "converged (relative cost change < 1e-9)"
                break
        # covariance of the intrinsics: inverse of the Schur complement (undamped)
        Ji, Jp = self.jacobian(x)
        U, V, W, gi, gp = self.normal_equations(Ji, Jp, r)
        try:
            WVi = np.einsum("kij,kjl->kil", W, np.linalg.inv(V))
            cov = np.linalg.inv(U - np.einsum("kij,klj->il", WVi, W))
        except np.linalg.LinAlgError:
            cov = np.full((ni, ni), np.nan)
        return SimpleNamespace(x=x, fun=r, success=status > 0, status=status, message=msg,
                               nit=it, cov_intr=cov)


def _fit_model_to_rays(model: str, rays: np.ndarray, uv: np.ndarray, resolution, f0: float,
                       c0) -> Camera:
    """Camera of ``model`` best projecting the unit rays (N, 3) to the pixels uv (N, 2)."""
    if model.startswith("pinhole"):
        x0 = np.zeros(_N_INTR[model])
        x0[:4] = f0, f0, c0[0], c0[1]
    elif model == "ds":
        x0 = np.array([0.0, 0.5, f0 / 2, f0 / 2, c0[0], c0[1]])
    else:
        x0 = np.array([0.5, 1.0, f0 / 2, f0 / 2, c0[0], c0[1]])
    lo, hi = _bounds(model)
    x0 = np.clip(x0, lo + 1e-6 * np.isfinite(lo), hi - 1e-6 * np.isfinite(hi))

    def res(x):
        p, _ = _unpack(model, x, resolution).project(rays)
        return np.nan_to_num((p - uv).ravel(), nan=1e4, posinf=1e4, neginf=-1e4)

    sol = least_squares(res, x0, bounds=(lo, hi), method="trf", x_scale="jac", max_nfev=500)
    return _unpack(model, sol.x, resolution)


def _run_ba(model, resolution, cam, views_obs, poses, max_iter=100):
    prob = _Problem(model, resolution, views_obs)
    x0 = np.concatenate([_pack(cam)] + [np.concatenate(p) for p in poses])
    sol = prob.solve(x0, max_iter=max_iter)
    cam = _unpack(model, sol.x[:prob.n_intr], resolution)
    P = sol.x[prob.n_intr:].reshape(-1, 6)
    poses = [(P[k, :3].copy(), P[k, 3:].copy()) for k in range(len(P))]
    return cam, poses, sol, prob


def _initial_equi(observations: list, resolution, opts: CalibrationOptions):
    """Best pinhole-equi camera from the focal candidates, refined on (a subset of) the views."""
    w, h = resolution
    c = ((w - 1) / 2.0, (h - 1) / 2.0)
    sub = observations if len(observations) <= 20 else \
        [observations[i] for i in np.linspace(0, len(observations) - 1, 20).round().astype(int)]
    cands = [focal_sweep(sub, resolution)]
    fz = zhang_focal(sub, resolution)
    if fz is not None and 0.05 * w < fz < 20 * w:
        cands.append(fz)
    best = None
    for f in cands:
        cam = Camera("pinhole-equi", (f, f, c[0], c[1]), (0.0, 0.0, 0.0, 0.0), tuple(resolution))
        poses, keep = _pose_views(cam, sub, opts.max_ray_angle_deg)
        if len(keep) < 3:
            continue
        try:
            cam2, _, sol, _ = _run_ba("pinhole-equi", resolution, cam, keep, poses, max_iter=30)
        except (InputError, ValueError):
            continue
        cost = np.sqrt(np.mean(sol.fun ** 2))
        if best is None or cost < best[0]:
            best = (cost, cam2)
    if best is None:
        raise CalibrationError("focal-length initialisation failed (no candidate gave poses "
                               "for at least 3 views)")
    return best[1]


def _stats(residuals: list, inliers: list):
    e = np.concatenate([r[m] for r, m in zip(residuals, inliers)])
    return e.mean(0), e.std(0), float(np.sqrt(np.mean(np.sum(e ** 2, 1))))


def calibrate_observations(observations: list, target, resolution, options: CalibrationOptions
                           = CalibrationOptions()) -> CalibrationResult:
    """Calibrate ``options.model`` from TargetObservation's (all of one camera, ``resolution``
    (w, h) [px]). Raises CalibrationError when too few usable views exist or it diverges."""
    model = options.model
    if model not in SUPPORTED_MODELS:
        raise InputError(f"unsupported camera model '{model}' (expected one of "
                         f"{', '.join(SUPPORTED_MODELS)})")
    usable = [o for o in observations if o.usable and o.n_points >= 8]
    if len(usable) < options.min_views:
        raise CalibrationError(f"too few usable views: {len(usable)} found, at least "
                               f"{options.min_views} needed")
    sel = select_views(usable, target, options.max_views, options.min_view_distance)
    views = [usable[i] for i in sel]
    if len(views) < options.min_views:
        raise CalibrationError(f"too few distinct views: {len(views)} of {len(usable)} usable views "
                               f"differ, at least {options.min_views} needed")

    cam = _initial_equi(views, resolution, options)
    poses, views = _pose_views(cam, views, options.max_ray_angle_deg)
    if len(views) < options.min_views:
        raise CalibrationError(f"pose initialisation failed: {len(views)} views posed, "
                               f"{options.min_views} needed")
    cam, poses, _, _ = _run_ba("pinhole-equi", resolution, cam, views, poses)
    if model != "pinhole-equi":
        rays = []
        for o, (rv, tv) in zip(views, poses):
            p = _target_in_cam(o, rv, tv)
            rays.append(p / np.linalg.norm(p, axis=1, keepdims=True))
        cam = _fit_model_to_rays(model, np.concatenate(rays),
                                 np.concatenate([o.image_points for o in views]),
                                 resolution, cam.intrinsics[0], cam.intrinsics[2:4])

    # joint refinement with outlier rejection (corners removed for good, as Kalibr)
    masks = [np.ones(o.n_points, bool) for o in views]
    n_out = 0
    if options.outlier_rounds <= 0 or options.outlier_sigma <= 0:
        rounds, rule = 0, "off"
    elif len(views) <= options.min_views_outlier:
        rounds = 0
        rule = (f"off ({len(views)} views <= {options.min_views_outlier}, Kalibr's "
                f"--min-views-outlier)")
    else:
        rounds, rule = options.outlier_rounds, "applied"
    for rnd in range(rounds + 1):
        sub = [_subset(o, m) for o, m in zip(views, masks)]
        # 1000: the rational model (pinhole-radtan8) has a flat valley (numerator and
        # denominator coefficients trade off); on the LifeCam set without img1 LM needs 319
        cam, poses, sol, prob = _run_ba(model, resolution, cam, sub, poses, max_iter=1000)
        res = _all_residuals(cam, views, poses)
        if rnd == rounds:
            break
        sd = np.concatenate([r[m] for r, m in zip(res, masks)]).std(0)
        n_bad = 0
        for r, m in zip(res, masks):
            bad = m & ((np.abs(r[:, 0]) > options.outlier_sigma * sd[0])
                       | (np.abs(r[:, 1]) > options.outlier_sigma * sd[1]))
            m[bad] = False
            n_bad += int(bad.sum())
        n_out += n_bad
        if n_bad == 0:
            break
    if not sol.success and sol.status <= 0:
        raise CalibrationError(f"refinement did not converge ({sol.message})")

    sig = _sigmas(sol, prob)
    mean, std, rms = _stats(res, masks)
    vr = []
    for o, (rv, tv), r, m in zip(views, poses, res, masks):
        vr.append(ViewResult(o.frame, o.time_s, T_from_rvec(rv, tv), o.point_ids, o.object_points,
                             o.image_points, r, m.copy()))
    ni = len(cam.intrinsics)
    return CalibrationResult(cam, tuple(sig[:ni]), tuple(sig[ni:]), tuple(vr), tuple(mean),
                             tuple(std), rms, len(usable), n_out, outlier_rule=rule)


def _subset(o, m):
    return SimpleNamespace(object_points=o.object_points[m], image_points=o.image_points[m])


def _all_residuals(cam: Camera, views, poses) -> list:
    out = []
    for o, (rv, tv) in zip(views, poses):
        uv, _ = cam.project(_target_in_cam(o, rv, tv))
        out.append(o.image_points - uv)  # measured - predicted (Kalibr's sign)
    return out


def _sigmas(sol, prob) -> np.ndarray:
    """1-sigma of the intrinsic parameters: marginal covariance (Schur complement inverse)
    times the residual variance sum(r^2) / (m - n)."""
    m = len(sol.fun)
    n = len(sol.x)
    s2 = float(np.sum(sol.fun ** 2) / max(m - n, 1))
    return np.sqrt(np.maximum(np.diag(sol.cov_intr), 0) * s2)


# ---------------------------------------------------------------------------- model comparison
def model_disagreement(est: Camera, true: Camera, step_px: float = 8.0) -> float:
    """Largest pixel distance [px] between where ``true`` and ``est`` project the same ray, over
    a grid of pixels covering the whole image (``step_px`` apart, borders included): each
    grid pixel is unprojected with the true model and projected with the estimate. Pixels
    outside the true model's domain are skipped; rays the estimate cannot project count as inf."""
    if tuple(est.resolution) != tuple(true.resolution):
        raise InputError(f"resolutions differ: {est.resolution} vs {true.resolution}")
    w, h = true.resolution
    us = np.unique(np.concatenate([np.arange(0, w - 1, step_px), [w - 1]]))
    vs = np.unique(np.concatenate([np.arange(0, h - 1, step_px), [h - 1]]))
    uu, vv = np.meshgrid(us, vs)
    uv = np.stack([uu.ravel(), vv.ravel()], 1).astype(float)
    rays, ok = true.unproject(uv)
    uv2, ok2 = est.project(np.where(ok[:, None], rays, [0.0, 0.0, 1.0]))
    d = np.linalg.norm(uv2 - uv, axis=1)
    d[ok & ~ok2] = np.inf
    return float(np.max(d[ok])) if ok.any() else float("inf")


# ---------------------------------------------------------------------------- recordings
@dataclass(frozen=True)
class RecordingScan:
    """Detections of a whole recording. observations: one TargetObservation per examined
    frame; damage: messages about unreadable parts (None when clean)."""

    source: str
    kind: str                 # "video" | "images"
    resolution: tuple         # (w, h) [px]
    n_frames_total: int       # frames in the recording (0 if unknown)
    every: int                # stride used
    observations: tuple
    damage: str | None
    seconds: float


def _image_folder(path: Path) -> list[Path]:
    """Images of a folder; a Kalibr bagcreater layout (DIR/cam0/<ns>.png) is accepted too."""
    if not any(p.suffix.lower() in IMAGE_EXTS for p in path.iterdir()) and (path / "cam0").is_dir():
        path = path / "cam0"
    return list_images(path)


def _image_time(p: Path, index: int, fps: float = 30.0) -> float:
    """Kalibr-style nanosecond file names give the time [s]; otherwise index / fps."""
    stem = p.stem
    return int(stem) * 1e-9 if stem.isdigit() and len(stem) >= 10 else index / fps


def _count_keyframes(path, n_frames: int, probe_packets: int = 600) -> int:
    """Estimated key frames of the first video stream: key-frame packets among the first
    ``probe_packets`` packets (demuxing only, no decoding), scaled to ``n_frames``."""
    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            n = k = 0
            for p in c.demux(s):
                if not p.size:
                    continue
                n += 1
                k += bool(p.is_keyframe)
                if n >= probe_packets:
                    break
    except (av.error.FFmpegError, IndexError):
        return 0
    if n == 0:
        return 0
    return k if n < probe_packets or not n_frames else int(k * n_frames / n)


def _keyframes_by_seek(path, n_target: int, fps: float):
    """Yield (frame index, time [s], grey (H, W) uint8) of up to ``n_target`` key frames spread
    evenly over the video, by seeking to each (backward to the key frame at or before the
    target time) and decoding that one packet. Duplicates (two targets, one key frame) are
    skipped. Frame indices are round(t * fps) from the stream start."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "SLICE"  # frame threads would delay the single frame we decode
        tb = float(s.time_base) if s.time_base else 1.0 / fps
        start = s.start_time or 0
        dur = float(s.duration * tb) if s.duration else (c.duration or 0) / 1e6
        if dur <= 0:
            return
        seen = set()
        for j in range(n_target):
            t = j * dur / n_target + 0.5 / fps
            c.seek(start + int(t / tb), stream=s, backward=True, any_frame=False)
            got = None
            for packet in c.demux(s):
                for fr in packet.decode():
                    got = fr
                    break
                if got is not None or not packet.size:
                    break
            if got is None or got.pts is None or got.pts in seen:
                continue
            seen.add(got.pts)
            tt = float((got.pts - start) * tb)
            yield int(round(tt * fps)), tt, luma(got).copy()


def _keyframes(path, kstep: int, fps: float, damage: list):
    """Yield (frame index, time [s], grey (H, W) uint8) of every ``kstep``-th key frame,
    decoding only those packets (key frames decode on their own). Frame indices are
    round(t * fps) from the stream start. A decode error ends the sequence (-> ``damage``)."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        tb = float(s.time_base) if s.time_base else 1.0 / fps
        t0 = None
        k = -1
        try:
            for packet in c.demux(s):
                if packet.size and not packet.is_keyframe:
                    continue
                if packet.size:
                    k += 1
                    if k % kstep:
                        continue
                for fr in packet.decode():
                    if fr.pts is None:
                        continue
                    if t0 is None:
                        t0 = (s.start_time or 0) * tb
                    t = fr.pts * tb - t0
                    yield int(round(t * fps)), t, luma(fr).copy()
        except av.error.FFmpegError as e:
            damage.append(f"decode error after key frame {k}: {e}")


def scan_recording(source, target, *, every: int | None = None, max_frames: int | None = None,
                   max_auto_frames: int = 150, workers: int = 2, progress: bool = True,
                   min_tags: int | None = None, same_size: bool = True,
                   min_keyframes: int = 60) -> RecordingScan:
    """Decode ``source`` (video file, image folder or Kalibr ``cam0`` folder) with a stride and
    detect the target in each examined frame (``workers`` threads; OpenCV releases the GIL).

    every: stride; None = 1 for image folders and, for videos, automatic: when the video has at
    least ``min_keyframes`` key frames only key frames are decoded (every k-th, at most
    ``max_auto_frames``), else every frame is decoded and every n-th examined (at most
    ``max_auto_frames``). max_frames: stop after examining this many frames.
    A damaged/truncated video keeps the frames before the damage (reported in ``damage``).
    """
    src = Path(source)
    if not src.exists():
        raise InputError("recording not found", file=src)
    t0 = time.perf_counter()
    damage = []
    if src.is_dir():
        files = _image_folder(src)
        kind, n_total = "images", len(files)
        step = 1 if every is None else max(1, int(every))

        def frames():
            for i in range(0, len(files), step):
                try:
                    img = read_image(files[i])
                except VideoError:
                    damage.append(f"{files[i].name}: unreadable image skipped")
                    continue
                yield i, _image_time(files[i], i), img
    elif is_video(src) or src.is_file():
        reader = VideoReader(src)
        kind, n_total = "video", reader.info.n_frames
        fps = reader.info.fps or 30.0
        n_key = _count_keyframes(src, n_total) if every is None else 0
        if every is None and n_key >= min_keyframes:
            # fast path: decode key frames only (a GoPro writes one every 0.5 s); the others
            # would cost most of the decoding time and be near-duplicates anyway
            kind = "video (key frames)"
            kstep = max(1, math.ceil(n_key / max_auto_frames))
            step = max(1, round((n_total or n_key) / n_key)) * kstep

            def frames():
                last_t = None
                n_seek = min(n_key, max_auto_frames)
                seen = set()
                try:  # seeking reads only the key frames (not the ~1 GB of a GoPro file)
                    for i, t, img in _keyframes_by_seek(src, n_seek, fps):
                        seen.add(i)
                        last_t = t if last_t is None else max(last_t, t)
                        yield i, t, img
                except av.error.FFmpegError:
                    pass
                if len(seen) < 0.8 * n_seek:  # seeking did not work: demux through the file
                    for i, t, img in _keyframes(src, kstep, fps, damage):
                        if i not in seen:
                            last_t = t if last_t is None else max(last_t, t)
                            yield i, t, img
                msg = reader.truncation(last_t, step + 1.5)
                if msg:
                    damage.append(msg)
        else:
            if every is None:
                step = max(1, math.ceil(n_total / max_auto_frames)) if n_total else 1
            else:
                step = max(1, int(every))

            def frames():
                for fr in reader.frames(gray=True, stride=step):
                    yield fr.index, fr.time_s, fr.image
                if reader.damage:
                    damage.append(reader.damage)
    n_expect = (n_total + step - 1) // step if n_total else None
    if max_frames is not None and n_expect is not None:
        n_expect = min(n_expect, int(max_frames))

    local = threading.local()

    def detect(item):
        i, t, img = item
        if not hasattr(local, "det"):
            local.det = TargetDetector(target, min_tags=min_tags)
        return local.det.detect(img, frame=i, time_s=t)

    obs, resolution = [], None
    bar = tqdm(total=n_expect, unit="frame", desc="detecting target", disable=not progress,
               leave=False)
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        pending = []
        for k, item in enumerate(frames()):
            if max_frames is not None and k >= max_frames:
                break
            shape = (item[2].shape[1], item[2].shape[0])
            if resolution is None:
                resolution = shape
            elif shape != resolution and same_size:
                raise InputError(f"frame size {shape[0]}x{shape[1]} differs from the first frame's "
                                 f"{resolution[0]}x{resolution[1]}", file=src, frame=item[0])
            pending.append(pool.submit(detect, item))
            while len(pending) > 2 * workers:
                obs.append(pending.pop(0).result())
                bar.update(1)
        for f in pending:
            obs.append(f.result())
            bar.update(1)
    bar.close()
    if resolution is None:
        raise VideoError("no frame could be read" + (f" ({'; '.join(damage)})" if damage else ""),
                         file=src)
    return RecordingScan(str(src), kind, tuple(resolution), int(n_total), step, tuple(obs),
                         "; ".join(damage) if damage else None, time.perf_counter() - t0)


def calibrate_recording(source, target, options: CalibrationOptions = CalibrationOptions(), *,
                        every: int | None = None, max_frames: int | None = None,
                        workers: int = 2, progress: bool = True,
                        max_auto_frames: int = 150) -> CalibrationResult:
    """Scan a recording (:func:`scan_recording`) and calibrate (:func:`calibrate_observations`).

    Raises CalibrationError when no frame shows the target ("0 of N frames had the target ...")
    or too few usable views exist. The scan figures are in ``result.stats``."""
    scan = scan_recording(source, target, every=every, max_frames=max_frames, workers=workers,
                          progress=progress, max_auto_frames=max_auto_frames)
    n = len(scan.observations)
    n_with = sum(1 for o in scan.observations if o.n_points > 0)
    n_usable = sum(1 for o in scan.observations if o.usable)
    dmg = f" (recording damaged: {scan.damage})" if scan.damage else ""
    if n_with == 0:
        raise CalibrationError(f"0 of {n} frames had the target (expected "
                               f"{target_description(target)}){dmg}", file=source)
    if n_usable < options.min_views:
        need = (f"at least {max(target.tag_rows, target.tag_cols) + 1} tags"
                if is_aprilgrid(target) else "the whole board")
        raise CalibrationError(f"too few usable views: {n_usable} of {n} frames show {need} "
                               f"({n_with} show some of the target); at least {options.min_views} "
                               f"needed{dmg}", file=source)
    t0 = time.perf_counter()
    res = calibrate_observations(list(scan.observations), target, scan.resolution, options)
    stats = {"source": scan.source, "kind": scan.kind, "n_frames_total": scan.n_frames_total,
             "every": scan.every, "n_frames_examined": n, "n_frames_with_target": n_with,
             "n_views_usable": n_usable, "n_views_used": len(res.views),
             "damage": scan.damage, "seconds_scan": round(scan.seconds, 3),
             "seconds_calibrate": round(time.perf_counter() - t0, 3)}
    return dataclasses.replace(res, stats=stats)
