"""How far a calibration can be trusted: projection-uncertainty maps, a split-halves cross-check
and a plain verdict.

The joint refinement (bundle.py) gives the Gauss-Newton covariance of all its parameters,
(J^T J)^-1 times the corner-noise variance s^2 measured from the residuals (sum r^2 / (m - n)).
Two maps of the 1-sigma projection uncertainty follow from it, both for the worst direction
(square root of the largest eigenvalue of the 2x2 covariance of the projected pixel):

* ``sigma_px`` (camera-fixed ray): a pixel q is unprojected with the estimate, and the spread
  of its projection under the intrinsics' marginal covariance (the poses marginalised out,
  i.e. their coupling with the intrinsics included) is propagated linearly. This is what
  :func:`~mocap_gt.calib.calibrate.model_disagreement` measures against a true camera, so it is
  the figure the verdict and the honesty check use.
* ``sigma_mrcal_px`` (mrcal's method): the point at a working distance along q's ray is carried
  into every view's target frame with the estimated poses, back with the perturbed poses
  (the mean over views) and projected with the perturbed intrinsics; the covariance of
  intrinsics and all poses, cross terms included, is propagated through that map. A change of
  the intrinsics that a common rotation of all target poses undoes (a principal-point shift
  against a camera rotation) does not count: that is how far the camera's projection of the
  world the target defined can be trusted.

Image cells no inlier corner of the used views fell in are marked uncovered: there the model
is extrapolated and the linear prediction says little.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from ..core.camera import Camera
from .bundle import _pack, _run_ba, _unpack

#: 95th percentile of the camera-fixed 1-sigma uncertainty over the image above which a
#: calibration is not good enough for millimetre labels [px] (issue 17)
VERDICT_P95_PX = 0.1


@dataclass(frozen=True)
class Covariance:
    """Covariance of a joint refinement. cov_intr: (ni, ni) intrinsics block of (J^T J)^-1 in
    camera.py's parameter order; E: (K, ni, 6) W_k V_k^-1; V_inv: (K, 6, 6) the pose blocks
    V_k^-1 (rotation vector [rad], translation [m], left perturbation as bundle.py); t: (K, 3)
    [m] translations of T_cam_target; noise_var: corner noise variance s^2 [px^2]."""

    cov_intr: np.ndarray
    E: np.ndarray
    V_inv: np.ndarray
    t: np.ndarray
    noise_var: float
    cov_views: np.ndarray | None = None

    @property
    def intrinsics(self) -> np.ndarray:
        """(ni, ni) covariance of the intrinsics [their units^2]: the larger (in the trace
        weighted by the white-noise one's inverse) of the white-noise covariance cov_intr *
        noise_var and the views-as-clusters sandwich ``cov_views`` (bundle.py)."""
        white = self.cov_intr * self.noise_var
        if self.cov_views is None or not np.all(np.isfinite(self.cov_views)):
            return white
        return self.cov_views if _ratio(self.cov_views, white) > 1 else white


def covariance_of(sol, poses) -> Covariance:
    """:class:`Covariance` of a bundle.py solution ``sol`` with its poses [(rvec, tvec)]: the
    noise variance is the residual variance sum(r^2) / (m - n)."""
    m, n = len(sol.fun), len(sol.x)
    s2 = float(np.sum(sol.fun ** 2) / max(m - n, 1))
    return Covariance(sol.cov_intr, sol.E, sol.V_inv, np.array([t for _, t in poses], float), s2,
                      getattr(sol, "cov_intr_views", None))


def _ratio(A: np.ndarray, B: np.ndarray) -> float:
    """trace(B^-1 A) / n: how much larger A is than B on average over parameter directions."""
    try:
        return float(np.trace(np.linalg.solve(B, A)) / len(A))
    except np.linalg.LinAlgError:
        return float("nan")


@dataclass(frozen=True)
class UncertaintyMap:
    """Projection uncertainty on a grid of pixels. u: (nx,), v: (ny,) [px]; sigma_px,
    sigma_mrcal_px: (ny, nx) 1-sigma worst direction [px] (NaN where the model has no ray);
    covered: (ny, nx) bool, the grid point's cell held a used corner; distance_m: working
    distance of the mrcal map [m]."""

    u: np.ndarray
    v: np.ndarray
    sigma_px: np.ndarray
    sigma_mrcal_px: np.ndarray
    covered: np.ndarray
    distance_m: float

    def percentile(self, q: float, which: str = "sigma_px", covered_only: bool = False) -> float:
        a = getattr(self, which)
        a = a[self.covered] if covered_only else a.ravel()
        a = a[np.isfinite(a)]
        return float(np.percentile(a, q)) if len(a) else float("nan")


def image_grid(resolution, nx: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """(u (nx,), v (ny,)) [px] pixel grid spanning the image, borders included, ~square cells."""
    w, h = resolution
    ny = max(2, int(round(nx * h / w)))
    return np.linspace(0, w - 1, nx), np.linspace(0, h - 1, ny)


def projection_jacobian(cam: Camera, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d uv / d intrinsics (N, 2, ni), d uv / d p (N, 2, 3)) of camera points p (N, 3) [m], by
    central differences (camera.py's models have no analytic derivatives)."""
    x = _pack(cam)
    ni = len(x)
    A = np.empty((len(p), 2, ni))
    for j in range(ni):
        h = 1e-6 * max(1.0, abs(x[j]))
        a, b = x.copy(), x.copy()
        a[j] += h
        b[j] -= h
        ua, _ = _unpack(cam.model, a, cam.resolution).project(p)
        ub, _ = _unpack(cam.model, b, cam.resolution).project(p)
        A[:, :, j] = (ua - ub) / (2 * h)
    Jp = np.empty((len(p), 2, 3))
    for c in range(3):
        h = 1e-7 * np.maximum(1.0, np.abs(p[:, 2]))
        pa, pb = p.copy(), p.copy()
        pa[:, c] += h
        pb[:, c] -= h
        Jp[:, :, c] = (cam.project(pa)[0] - cam.project(pb)[0]) / (2 * h[:, None])
    return A, Jp


def _worst_sigma(C: np.ndarray) -> np.ndarray:
    """(N,) square root of the largest eigenvalue of each 2x2 covariance C (N, 2, 2)."""
    a, b, d = C[:, 0, 0], 0.5 * (C[:, 0, 1] + C[:, 1, 0]), C[:, 1, 1]
    lam = 0.5 * (a + d) + np.sqrt(np.maximum(0.25 * (a - d) ** 2 + b * b, 0))
    return np.sqrt(np.maximum(lam, 0))


def _skew(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices of vectors q (..., 3)."""
    S = np.zeros(q.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -q[..., 2], q[..., 1], -q[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = q[..., 2], -q[..., 1], q[..., 0]
    return S


def projection_covariances(cam: Camera, cov: Covariance, uv: np.ndarray, distance: float):
    """(C_fixed (N, 2, 2), C_mrcal (N, 2, 2), ok (N,)) [px^2] at pixels uv (N, 2) [px]; see the
    module docstring. distance: working distance along each ray [m] (mrcal map only)."""
    rays, ok = cam.unproject(uv)
    rays = np.where(ok[:, None], rays, [0.0, 0.0, 1.0])
    p = rays * distance
    A, Jp = projection_jacobian(cam, p)
    S = cov.intrinsics
    C_fixed = np.einsum("nij,jk,nlk->nil", A, S, A)
    # mrcal: q' = project'(mean_k T'_k T_k^-1 p); with left pose perturbations
    # p'_k = p + M_k dp_k, M_k = [-[p - t_k]x, I]. Var = D S D^T + s^2/K^2 sum_k C_k V_k^-1 C_k^T
    # with D = A - J_p mean_k(M_k E_k^T) (cross terms of intrinsics and poses folded in)
    K = len(cov.t)
    Et = np.transpose(cov.E, (0, 2, 1))                      # (K, 6, ni)
    G1 = Et[:, :3].mean(0)                                    # (3, ni)
    G2 = (np.einsum("kij,kjl->kil", _skew(cov.t), Et[:, :3]) + Et[:, 3:]).mean(0)
    MG = -np.einsum("nij,jk->nik", _skew(p), G1) + G2         # (N, 3, ni)
    D = A - np.einsum("nij,njk->nik", Jp, MG)
    C_m = np.einsum("nij,jk,nlk->nil", D, S, D)
    Mw = -_skew(p[:, None, :] - cov.t[None])                  # (N, K, 3, 3) rotation part
    Vi = cov.V_inv
    Q = (np.einsum("nkij,kjl,nkml->nim", Mw, Vi[:, :3, :3], Mw)
         + np.einsum("nkij,kjl->nil", Mw, Vi[:, :3, 3:])
         + np.einsum("kij,nklj->nil", Vi[:, 3:, :3], Mw) + Vi[:, 3:, 3:].sum(0))
    C_m = C_m + cov.noise_var / K ** 2 * np.einsum("nij,njk,nlk->nil", Jp, Q, Jp)
    return C_fixed, C_m, ok


def covered_cells(result, u: np.ndarray, v: np.ndarray, cells=(16, 9)) -> np.ndarray:
    """(len(v), len(u)) bool: the grid point's cell of a ``cells`` = (nx, ny) partition of the
    image held at least one inlier corner of the used views."""
    w, h = result.camera.resolution
    uv = np.concatenate([vw.image_points[vw.inlier] for vw in result.views])
    H, _, _ = np.histogram2d(uv[:, 0], uv[:, 1], bins=cells, range=[[-0.5, w - 0.5], [-0.5, h - 0.5]])
    ix = np.clip(((u + 0.5) / w * cells[0]).astype(int), 0, cells[0] - 1)
    iy = np.clip(((v + 0.5) / h * cells[1]).astype(int), 0, cells[1] - 1)
    return (H[ix][:, iy] > 0).T


def working_distance(result) -> float:
    """Median distance [m] from the camera to the target's points over the used views."""
    d = [np.median(np.linalg.norm(vw.object_points @ vw.T_cam_target[:3, :3].T
                                  + vw.T_cam_target[:3, 3], axis=1)) for vw in result.views]
    return float(np.median(d))


def uncertainty_map(result, nx: int = 48, distance: float | None = None) -> UncertaintyMap:
    """:class:`UncertaintyMap` of a CalibrationResult (with ``covariance``)."""
    cam = result.camera
    u, v = image_grid(cam.resolution, nx)
    uu, vv = np.meshgrid(u, v)
    uv = np.stack([uu.ravel(), vv.ravel()], 1)
    dist = working_distance(result) if distance is None else float(distance)
    Cf, Cm, ok = projection_covariances(cam, result.covariance, uv, dist)
    sf, sm = _worst_sigma(Cf), _worst_sigma(Cm)
    sf[~ok] = np.nan
    sm[~ok] = np.nan
    shape = (len(v), len(u))
    return UncertaintyMap(u, v, sf.reshape(shape), sm.reshape(shape),
                          covered_cells(result, u, v), dist)


# ---------------------------------------------------------------------------- split halves
@dataclass(frozen=True)
class HalvesCheck:
    """Two calibrations from disjoint halves of the views (alternate views in time order).
    u, v: grid [px]; diff_px: (ny, nx) |B.project(A.unproject(q)) - q| [px]; sigma_px: (ny, nx)
    its predicted 1-sigma (worst direction of C_A + C_B); cameras: (A, B)."""

    u: np.ndarray
    v: np.ndarray
    diff_px: np.ndarray
    sigma_px: np.ndarray
    cameras: tuple

    @property
    def within_3sigma(self) -> float:
        """Fraction of the grid points where the halves agree within 3 predicted sigma."""
        ok = np.isfinite(self.diff_px) & np.isfinite(self.sigma_px)
        return float(np.mean(self.diff_px[ok] <= 3 * self.sigma_px[ok])) if ok.any() else float("nan")


def _half(result, idx, max_iter: int):
    vs = [result.views[i] for i in idx]
    obs = [SimpleNamespace(object_points=vw.object_points[vw.inlier],
                           image_points=vw.image_points[vw.inlier]) for vw in vs]
    poses = [(Rotation.from_matrix(vw.T_cam_target[:3, :3]).as_rotvec(),
              vw.T_cam_target[:3, 3].copy()) for vw in vs]
    cam, poses, sol, _ = _run_ba(result.camera.model, result.camera.resolution, result.camera,
                                 obs, poses, max_iter=max_iter)
    return cam, covariance_of(sol, poses)


def halves_check(result, nx: int = 48, max_iter: int = 200) -> HalvesCheck | None:
    """:class:`HalvesCheck` of a CalibrationResult; None with fewer than 2 x 5 views."""
    n = len(result.views)
    if n < 10:
        return None
    order = np.argsort([vw.time_s for vw in result.views])
    (ca, cova), (cb, covb) = (_half(result, order[k::2], max_iter) for k in (0, 1))
    u, v = image_grid(ca.resolution, nx)
    uu, vv = np.meshgrid(u, v)
    uv = np.stack([uu.ravel(), vv.ravel()], 1)
    rays, ok = ca.unproject(uv)
    q, ok2 = cb.project(np.where(ok[:, None], rays, [0.0, 0.0, 1.0]))
    d = np.linalg.norm(q - uv, axis=1)
    d[~(ok & ok2)] = np.nan
    Ca, _, _ = projection_covariances(ca, cova, uv, 1.0)
    Cb, _, _ = projection_covariances(cb, covb, uv, 1.0)
    s = _worst_sigma(Ca + Cb)
    s[~ok] = np.nan
    shape = (len(v), len(u))
    return HalvesCheck(u, v, d.reshape(shape), s.reshape(shape), (ca, cb))


# ---------------------------------------------------------------------------- verdict
_REGIONS = ("top-left", "top", "top-right", "left", "centre", "right", "bottom-left", "bottom",
            "bottom-right")


def _regions(mask: np.ndarray, frac: float = 0.0) -> list[str]:
    """Names of the 3x3 image regions where ``mask`` (ny, nx) holds at more than ``frac`` of
    the grid points."""
    ny, nx = mask.shape
    out = []
    for r in range(3):
        for c in range(3):
            if mask[r * ny // 3:(r + 1) * ny // 3, c * nx // 3:(c + 1) * nx // 3].mean() > frac:
                out.append(_REGIONS[3 * r + c])
    return out


def view_tilts_deg(result) -> np.ndarray:
    """(K, 2) [deg] tilt of each used view's target plane about the camera's x axis (top edge
    away from / towards the camera) and y axis (left/right edge away), signed."""
    n = np.array([vw.T_cam_target[:3, 2] for vw in result.views])
    n *= -np.sign(n[:, 2:3] + 1e-12)   # normal towards the camera
    return np.degrees(np.stack([np.arctan2(n[:, 1], -n[:, 2]), np.arctan2(n[:, 0], -n[:, 2])], 1))


def verdict(umap: UncertaintyMap, result, limit_px: float = VERDICT_P95_PX,
            min_tilt_deg: float = 30.0) -> tuple[bool, list[str]]:
    """(good enough, lines): whether the 95th percentile of the camera-fixed 1-sigma projection
    uncertainty over the whole image is at most ``limit_px``, and in plain words why not and
    what recording would fix it (the regions, the tilts the views lack)."""
    p95 = umap.percentile(95)
    good = bool(p95 <= limit_px)
    lines = []
    high = np.nan_to_num(umap.sigma_px, nan=np.inf) > limit_px
    unc = _regions(~umap.covered, 0.2)
    if good:
        lines.append(f"good enough for millimetre labels: 95 % of the image within {p95:.3f} px "
                     f"(1 sigma), limit {limit_px} px")
    else:
        lines.append(f"NOT good enough for millimetre labels: the 1-sigma projection uncertainty "
                     f"is {p95:.3f} px at the 95th percentile of the image (limit {limit_px} px)")
        where = _regions(high)
        if where:
            lines.append("  uncertain in the " + ", ".join(where) + " of the image: record views "
                         "with the target there (close to the image edge, filling the corners)")
    if unc:
        lines.append("  mostly never covered by the target: " + ", ".join(unc) + " (the model "
                     "is extrapolated there)")
    tilt = view_tilts_deg(result)
    for k, (axis, edge) in enumerate((("horizontal", "top/bottom"), ("vertical", "left/right"))):
        for sgn, word in ((1, "one way"), (-1, "the other way")):
            if not np.any(sgn * tilt[:, k] >= min_tilt_deg):
                if not good:
                    lines.append(f"  no view tilted >= {min_tilt_deg:.0f} deg about the {axis} axis "
                                 f"({edge} edge away from the camera, {word}): add views tilted "
                                 f"30-50 deg")
                break
    return good, lines


# ---------------------------------------------------------------------------- all of it
@dataclass(frozen=True)
class TrustReport:
    """Everything said about how far a calibration can be trusted: the map, the halves check
    (None with < 10 views), the verdict and its advice lines."""

    umap: UncertaintyMap
    halves: HalvesCheck | None
    good_enough: bool
    lines: tuple


def assess(result, nx: int = 48, distance: float | None = None) -> TrustReport:
    """:class:`TrustReport` of a CalibrationResult that has a ``covariance``."""
    umap = uncertainty_map(result, nx, distance)
    good, lines = verdict(umap, result)
    return TrustReport(umap, halves_check(result, nx), good, tuple(lines))


def trust_text_lines(result, trust: TrustReport) -> list[str]:
    """Lines appended to results-cam.txt after Kalibr's (a section of their own)."""
    m, hc = trust.umap, trust.halves
    cov_frac = float(np.mean(m.covered))
    out = ["", "", "Projection uncertainty (mocap_gt extension, not written by Kalibr)",
           "==================================================================", "",
           "  corner noise (residual std): %.4f [px]" % np.sqrt(result.covariance.noise_var),
           "  1-sigma projection uncertainty, camera-fixed ray, worst direction [px]: median %.4f,"
           " p95 %.4f, max %.4f; over the covered area p95 %.4f"
           % (m.percentile(50), m.percentile(95), np.nanmax(m.sigma_px),
              m.percentile(95, covered_only=True)),
           "  mrcal-style (through the target poses) at %.2f m [px]: median %.4f, p95 %.4f, max %.4f"
           % (m.distance_m, m.percentile(50, "sigma_mrcal_px"), m.percentile(95, "sigma_mrcal_px"),
              np.nanmax(m.sigma_mrcal_px)),
           "  image covered by the target's corners: %.0f %% of 16x9 cells" % (100 * cov_frac)]
    if hc is not None:
        out.append("  split halves: largest disagreement %.4f [px], p95 %.4f; within 3 predicted "
                   "sigma at %.1f %% of the image" % (np.nanmax(hc.diff_px),
                                                       np.nanpercentile(hc.diff_px, 95),
                                                       100 * hc.within_3sigma))
    out.append("  verdict: " + trust.lines[0])
    out += ["  " + ln.strip() for ln in trust.lines[1:]]
    return out


def trust_figures(result, trust: TrustReport) -> dict:
    """The ``projection_uncertainty`` and ``halves`` blocks of report.json."""
    m, hc = trust.umap, trust.halves

    def grid(a, nd=4):
        return [[None if not np.isfinite(x) else round(float(x), nd) for x in row] for row in a]

    out = {"projection_uncertainty": {
        "what": "1-sigma worst-direction projection uncertainty [px] on the grid u x v; "
                "sigma_px: camera-fixed ray (intrinsics' marginal covariance), sigma_mrcal_px: "
                "through the target poses at working_distance_m (mrcal's method)",
        "noise_px": float(np.sqrt(result.covariance.noise_var)),
        "u": [round(float(x), 2) for x in m.u], "v": [round(float(x), 2) for x in m.v],
        "sigma_px": grid(m.sigma_px), "sigma_mrcal_px": grid(m.sigma_mrcal_px),
        "covered": m.covered.astype(int).tolist(), "working_distance_m": m.distance_m,
        "p50_px": m.percentile(50), "p95_px": m.percentile(95),
        "max_px": float(np.nanmax(m.sigma_px)),
        "p95_covered_px": m.percentile(95, covered_only=True),
        "p95_mrcal_px": m.percentile(95, "sigma_mrcal_px"),
        "limit_p95_px": VERDICT_P95_PX, "good_enough": trust.good_enough,
        "verdict": trust.lines[0], "advice": [ln.strip() for ln in trust.lines[1:]],
        "covariance_intrinsics": result.covariance.intrinsics.tolist()}}
    if hc is not None:
        out["halves"] = {"max_px": float(np.nanmax(hc.diff_px)),
                         "p95_px": float(np.nanpercentile(hc.diff_px, 95)),
                         "within_3_sigma": hc.within_3sigma, "diff_px": grid(hc.diff_px),
                         "sigma_px": grid(hc.sigma_px),
                         "intrinsics": [list(c.intrinsics) + list(c.distortion) for c in hc.cameras]}
    return out
