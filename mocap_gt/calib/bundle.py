"""Joint refinement of a camera's intrinsics and one target pose per view (bundle adjustment
with the Schur complement on the intrinsics), and fitting a camera model to rays.

The parameter vector is the camera's intrinsics then distortion (camera.py's order), then
(rotation vector, translation) [rad, m] of T_cam_target for each view.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..core.camera import Camera

_N_INTR = {"pinhole-radtan": 8, "pinhole-equi": 8, "ds": 6, "eucm": 6, "pinhole-radtan8": 12}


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


# ---------------------------------------------------------------------------- bundle adjustment
class _Problem:
    """Joint refinement of intrinsics + one pose per view. Residuals: predicted - measured [px]."""

    def __init__(self, model, resolution, views, view_weights=None):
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
        # per-view weights (1 / relative corner variance): residual rows scaled by sqrt(w)
        w = np.ones(len(views)) if view_weights is None else np.asarray(view_weights, float)
        self.sw = np.repeat(np.sqrt(w)[self.view_of], 2)

    def residuals(self, x):
        """(2N,) weighted residuals sqrt(w_k) (predicted - measured) [px]."""
        return self.sw * self._proj(x[:self.n_intr], self._points(x[self.n_intr:].reshape(-1, 6)))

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
        return Ji * self.sw[:, None], Jp * self.sw[:, None]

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
        scipy's OptimizeResult: x, fun, success, status, message, nit, cov_intr (ni, ni) = the
        intrinsics block of (J^T J)^-1, E (K, ni, 6) = W_k V_k^-1, V_inv (K, 6, 6)."""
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
        # covariance of the intrinsics: inverse of the Schur complement (undamped); with the
        # per-view blocks E_k = W_k V_k^-1 and V_k^-1 the whole (J^T J)^-1 follows
        # (uncertainty.py propagates it to projections)
        Ji, Jp = self.jacobian(x)
        U, V, W, gi, gp = self.normal_equations(Ji, Jp, r)
        try:
            Vinv = np.linalg.inv(V)
            WVi = np.einsum("kij,kjl->kil", W, Vinv)
            cov = np.linalg.inv(U - np.einsum("kij,klj->il", WVi, W))
            # per-view reduced gradients g_k = J_i,k^T r_k - E_k J_p,k^T r_k: the sandwich
            # cov G cov (G = sum g_k g_k^T) is the intrinsics' covariance with views as
            # clusters, honest when a view's corner errors are correlated (blur, codec)
            gik = np.add.reduceat(Ji * r[:, None], 2 * self.offsets[:-1], axis=0)
            g = gik - np.einsum("kij,kj->ki", WVi, gp)
            K = len(g)
            cov_rob = cov @ (g.T @ g) @ cov * (K / max(K - ni, 1))
        except np.linalg.LinAlgError:
            cov = cov_rob = np.full((ni, ni), np.nan)
            WVi = np.full(W.shape, np.nan)
            Vinv = np.full(V.shape, np.nan)
        return SimpleNamespace(x=x, fun=r, success=status > 0, status=status, message=msg,
                               nit=it, cov_intr=cov, cov_intr_views=cov_rob, E=WVi, V_inv=Vinv)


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


def _run_ba(model, resolution, cam, views_obs, poses, max_iter=100, view_weights=None):
    prob = _Problem(model, resolution, views_obs, view_weights)
    x0 = np.concatenate([_pack(cam)] + [np.concatenate(p) for p in poses])
    sol = prob.solve(x0, max_iter=max_iter)
    cam = _unpack(model, sol.x[:prob.n_intr], resolution)
    P = sol.x[prob.n_intr:].reshape(-1, 6)
    poses = [(P[k, :3].copy(), P[k, 3:].copy()) for k in range(len(P))]
    return cam, poses, sol, prob


def view_information(model: str, resolution, cam: Camera, views: list, poses: list,
                     chunk: int = 40) -> np.ndarray:
    """(K, ni, ni) what each view tells about the intrinsics: its Fisher information with its
    own pose marginalised out, U_k - W_k V_k^-1 W_k^T (unit corner noise), at ``cam`` and the
    views' poses [(rvec, tvec)]. The information of a set of views is the sum."""
    out = []
    for k0 in range(0, len(views), chunk):
        vs, ps = views[k0:k0 + chunk], poses[k0:k0 + chunk]
        prob = _Problem(model, resolution, vs)
        x = np.concatenate([_pack(cam)] + [np.concatenate(p) for p in ps])
        Ji, Jp = prob.jacobian(x)
        starts = 2 * prob.offsets[:-1]
        U = np.add.reduceat(Ji[:, :, None] * Ji[:, None, :], starts, axis=0)
        _, V, W, _, _ = prob.normal_equations(Ji, Jp, np.zeros(len(Ji)))
        try:
            out.append(U - np.einsum("kij,kjl,kml->kim", W, np.linalg.pinv(V), W))
        except np.linalg.LinAlgError:
            out.append(np.zeros_like(U))
    return np.concatenate(out) if out else np.zeros((0, _N_INTR[model], _N_INTR[model]))
